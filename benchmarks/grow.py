"""Growing an archive at equal evaluations from the same start: the LDM emitter against CMA-MAE, Iso+LineDD and
random VAE latents.

Every method runs :class:`lightning_pdiff.qd.grow.ArchiveGrower` from the same archive with the same budget, batch
size, episodes and rules (the generator's: mean over the episodes, only candidates alive at the end of every episode
enter the archive), and differs only in who proposes the candidates:

- ``ldm_<targets>``: the LDM asked for the centres of target cells (``neighbours``, ``frontier``, ``uniform``);
- ``cma_mae``: CMA-MAE emitters continuing from the archive's elites (soft thresholds, restarts from elites);
- ``iso_line``: Iso+LineDD mutations of the archive's elites;
- ``vae_random``: random latents (the training latents' spread) decoded by the VAE;
- ``mix``: the LDM (``neighbours``) alternating with CMA-MAE (``pdiff archive grow --mix``).

It writes ``OUT/report.json`` (per method: new cells, new cells per evaluation, coverage, QD score, hit rate, the
share of the new elites alive at the last step, at the final budget and at ``--compare-at``; the ratio of each
method's new cells per evaluation to CMA-MAE's; the command, platform and versions) and ``OUT/grow.png`` (coverage
and QD score against evaluations), and keeps each run's archive under ``OUT/runs/`` (a killed benchmark goes on
from their checkpoints when run again). The issue's goal: at least 2x CMA-MAE's new cells per evaluation over the
first 6,400 evaluations::

    python benchmarks/grow.py --checkpoint runs/walker2d_1000/ldm/checkpoints/last.ckpt \\
        --archive data/walker2d_cma_50x50_t1000.safetensors --evaluations 6400 --batch-size 64 \\
        --out reports/grow_walker2d_1000

A small run (a few minutes on 2 cores) that checks the wiring, not the goal::

    python benchmarks/grow.py --checkpoint runs/walker2d_1000/ldm/checkpoints/last.ckpt \\
        --archive data/walker2d_cma_50x50_t1000.safetensors --evaluations 128 --batch-size 32 \\
        --episode-length 100 --methods ldm_neighbours cma_mae --out runs/grow_small
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

METHODS: dict[str, dict[str, Any]] = {
    "ldm_neighbours": {"sources": ("model",), "targets": "neighbours"},
    "ldm_frontier": {"sources": ("model",), "targets": "frontier"},
    "ldm_uniform": {"sources": ("model",), "targets": "uniform"},
    "cma_mae": {"sources": ("cma_mae",)},
    "iso_line": {"sources": ("iso_line",)},
    "vae_random": {"sources": ("vae_random",)},
    "mix": {"sources": ("model", "cma_mae"), "targets": "neighbours"},
}


def row_at(history: list[dict[str, Any]], evaluations: int) -> dict[str, Any] | None:
    """The last history row at or below ``evaluations`` (``None``: none yet)."""
    rows = [r for r in history if r["evaluations"] <= evaluations]
    return rows[-1] if rows else None


def summary(archive: Any, start: dict[str, Any], budget: int) -> dict[str, Any]:
    """A method's figures at ``budget`` evaluations (from its history) and at its end (from its elites)."""
    from lightning_pdiff.archive.native import elite_origins

    history = archive.metadata["history"]
    at = row_at(history, budget) or {"evaluations": 0, "coverage": start["coverage"], "qd_score": start["qd_score"],
                                     "new_cells": 0, "hits": 0, "empty_requests": 0}
    end = history[-1]
    origins = np.array(elite_origins(archive))
    new = origins != "archive"
    lengths = np.asarray(archive.extras["min_length"])
    return {
        "evaluations": end["evaluations"],
        "new_cells": end["new_cells"],
        "new_cells_per_evaluation": end["new_cells"] / end["evaluations"],
        "coverage": end["coverage"],
        "qd_score": end["qd_score"],
        "hit_rate": end["hits"] / end["empty_requests"] if end["empty_requests"] else None,
        "new_elites": int(new.sum()),
        "new_elites_alive_share": float(np.mean(lengths[new] >= archive.env.episode_length)) if new.any() else None,
        "at_budget": {"evaluations": at["evaluations"], "new_cells": at["new_cells"],
                      "new_cells_per_evaluation": at["new_cells"] / at["evaluations"] if at["evaluations"] else 0.0,
                      "coverage": at["coverage"], "qd_score": at["qd_score"],
                      "hit_rate": at["hits"] / at["empty_requests"] if at["empty_requests"] else None},
    }


def plot(runs: dict[str, list[dict[str, Any]]], start: dict[str, Any], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lightning_pdiff.evaluation.plots import save_figure

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, history in runs.items():
        ev = [0] + [r["evaluations"] for r in history]
        for ax, field in zip(axes, ("coverage", "qd_score")):
            ax.plot(ev, [start[field]] + [r[field] for r in history], label=name)
    for ax, label in zip(axes, ("coverage", "QD score (PPGA offset)")):
        ax.set_xlabel("evaluations")
        ax.set_ylabel(label)
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="the measure-conditioned LDM")
    parser.add_argument("--archive", required=True, help="the starting archive")
    parser.add_argument("--evaluations", type=int, default=6400)
    parser.add_argument("--compare-at", type=int, default=6400, help="budget of the new-cells ratio (default 6400)")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--episode-length", type=int,
                        help="evaluate at another episode length than the archive's (its elites keep their scores)")
    parser.add_argument("--methods", nargs="+", choices=list(METHODS), default=list(METHODS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--devices", type=int, default=1)
    parser.add_argument("--out", required=True, type=Path, help="folder: report.json, grow.png, runs/")
    ns = parser.parse_args(argv)

    from lightning_pdiff.archive import load_archive
    from lightning_pdiff.archive.files import write_atomic
    from lightning_pdiff.platform import platform_info
    from lightning_pdiff.qd.grow import ArchiveGrower, GrowConfig

    if ns.episode_length:
        # The archive's recorded env wins over episode_length= on read: rewrite its env into a copy.
        import dataclasses

        from lightning_pdiff.archive import save_archive

        source = load_archive(ns.archive)
        copy = ns.out / "runs" / f"start_t{ns.episode_length}.safetensors"
        if not copy.exists():
            copy.parent.mkdir(parents=True, exist_ok=True)
            save_archive(dataclasses.replace(source, env=dataclasses.replace(source.env,
                                                                             episode_length=ns.episode_length)), copy)
        archive_path = str(copy)
    else:
        archive_path = ns.archive
    results: dict[str, Any] = {}
    histories: dict[str, list[dict[str, Any]]] = {}
    start: dict[str, Any] = {}
    for name in ns.methods:
        settings = METHODS[name]
        config = GrowConfig(evaluations=ns.evaluations, batch_size=ns.batch_size, episodes=ns.episodes,
                            seed=ns.seed, devices=ns.devices, **settings)
        out = ns.out / "runs" / f"{name}.safetensors"
        print(f"{name}: growing {archive_path} by {ns.evaluations} evaluations into {out}", file=sys.stderr)
        grower = ArchiveGrower(config, archive_path, ns.checkpoint, out, resume=True, overwrite=True)
        grown = grower.run()
        start = grower.start_row
        histories[name] = grown.metadata["history"]
        results[name] = summary(grown, start, ns.compare_at)
        r = results[name]
        print(f"{name}: {r['new_cells']} new cells in {r['evaluations']} evaluations "
              f"({r['new_cells_per_evaluation']:.4f} per evaluation), coverage {start['coverage']:.3f} -> "
              f"{r['coverage']:.3f}, QD score {start['qd_score']:.4g} -> {r['qd_score']:.4g}, hit rate "
              f"{r['hit_rate'] if r['hit_rate'] is None else round(r['hit_rate'], 3)}")
    ratios = {}
    if "cma_mae" in results and results["cma_mae"]["at_budget"]["new_cells_per_evaluation"] > 0:
        base = results["cma_mae"]["at_budget"]["new_cells_per_evaluation"]
        ratios = {name: r["at_budget"]["new_cells_per_evaluation"] / base for name, r in results.items()}
    report = {
        "command": "python benchmarks/grow.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "archive": ns.archive,
        "checkpoint": ns.checkpoint,
        "start": start,
        "settings": {"evaluations": ns.evaluations, "batch_size": ns.batch_size, "episodes": ns.episodes,
                     "episode_length": ns.episode_length, "seed": ns.seed, "compare_at": ns.compare_at},
        "methods": results,
        "new_cells_per_evaluation_over_cma_mae": ratios,
        "goal": "new cells per evaluation at least 2x CMA-MAE's over the first 6,400 evaluations, new elites alive "
                "at the last step",
        "platform": platform_info(),
    }
    write_atomic(ns.out / "report.json", json.dumps(report, indent=1))
    title = f"{Path(ns.archive).name}, {ns.evaluations} evaluations, batch {ns.batch_size}, {ns.episodes} episodes"
    plot(histories, start, ns.out / "grow.png", title)
    print(" ".join(f"{n}_new_cells_per_eval_over_cma_mae={v:.3f}" for n, v in ratios.items()))
    print(f"wrote {ns.out / 'report.json'} and {ns.out / 'grow.png'}")
    return report


if __name__ == "__main__":
    main()
