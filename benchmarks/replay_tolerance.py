"""How far another CPU moves an archive's replay: every elite re-run on its stored seeds, per instruction set.

XLA compiles a rollout for the host's vector extensions, so an archive replays bit for bit only on the CPU that
made it. ``XLA_FLAGS=--xla_cpu_max_isa=AVX2`` (or ``SSE4_2``), set before JAX starts, makes XLA compile as for an
older CPU on this one: each ISA below runs in its own subprocess, replays *every* elite of each archive with the
generator's compiled batch (``batch_size`` policies, ``episodes`` episodes, the archive's horizon, its stored
``eval_seed``), and compares with the stored objectives and measures:

- the relative return error ``|replayed - stored| / |stored|``: median, 90th/99th percentile, max;
- the measure error (largest over the measures): median, 99th percentile, max;
- the share of elites that land in their stored cell, and the share alive at the last step.

The figures set the replay tests' tolerances (``tests/test_shipped_archive.py``, ``tests/test_long_archive.py``)
and docs/results.md's "Replays across machines"::

    python benchmarks/replay_tolerance.py --out reports/replay_tolerance
    python benchmarks/replay_tolerance.py --isa native SSE4_2 --archive data/walker2d_me_25x25.safetensors

``native`` is the host as it is (no flag). The last line printed is the JSON path.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARCHIVES = (ROOT / "data" / "walker2d_me_25x25.safetensors", ROOT / "data" / "walker2d_cma_50x50_t1000.safetensors")


def replay(archive_path: str) -> dict:
    """Replay every elite of one archive in this process; the error statistics (run inside a subprocess)."""
    import numpy as np

    from lightning_pdiff.archive import load_archive
    from lightning_pdiff.evaluation.evaluator import Evaluator
    from lightning_pdiff.platform import platform_info, same_platform

    a = load_archive(archive_path)
    cfg = a.metadata["generator_config"]
    t0 = time.perf_counter()
    ev = Evaluator(a.env.name, a.spec, num_policies=cfg["batch_size"], num_episodes=cfg["episodes"],
                   episode_length=a.env.episode_length, backend=a.env.backend)
    res = ev.evaluate(a.params, a.obs_mean, a.obs_var, seed=a.extras["eval_seed"])
    seconds = time.perf_counter() - t0
    rel = np.abs(res.objectives - a.objectives) / np.abs(a.objectives)
    merr = np.abs(res.measures - a.measures).max(axis=1)
    kept = a.grid.cell_index(res.measures) == a.grid.cell_index(a.measures)
    q = lambda x, p: float(np.quantile(x, p))  # noqa: E731
    return {
        "archive": Path(archive_path).name,
        "elites": len(a),
        "episode_length": a.env.episode_length,
        "episodes": cfg["episodes"],
        "same_platform_as_archive": same_platform(a.metadata.get("platform")),
        "exact_share": float(np.mean((res.objectives == a.objectives) & (res.measures == a.measures).all(axis=1))),
        "rel_return_error": {"median": q(rel, 0.5), "p90": q(rel, 0.9), "p99": q(rel, 0.99), "max": float(rel.max())},
        "measure_error": {"median": q(merr, 0.5), "p99": q(merr, 0.99), "max": float(merr.max())},
        "cell_kept": float(kept.mean()),
        "alive_at_end": float(np.mean(res.episode_lengths.min(axis=1) >= a.env.episode_length)),
        "seconds": round(seconds, 1),
        "cpu": platform_info()["cpu"],
        "rel_errors": rel.tolist(),
    }


def main(argv: list[str] | None = None) -> Path:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--isa", nargs="+", default=["native", "AVX2", "SSE4_2"],
                   help="instruction sets to compile for (`native`: no flag)")
    p.add_argument("--archive", nargs="+", default=[str(a) for a in ARCHIVES])
    p.add_argument("--out", default=str(ROOT / "reports" / "replay_tolerance"))
    p.add_argument("--_child", help=argparse.SUPPRESS)
    ns = p.parse_args(argv)
    if ns._child:
        print(json.dumps([replay(a) for a in ns.archive]))
        return Path()

    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for isa in ns.isa:
        env = dict(os.environ)
        flags = env.get("XLA_FLAGS", "")
        env["XLA_FLAGS"] = flags if isa == "native" else f"{flags} --xla_cpu_max_isa={isa}".strip()
        cmd = [sys.executable, __file__, "--_child", "1", "--archive", *ns.archive]
        done = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
        for r in json.loads(done.stdout.strip().splitlines()[-1]):
            r["isa"] = isa
            rows.append(r)
            e, m = r["rel_return_error"], r["measure_error"]
            print(f"{isa:7s} {r['archive']:40s} T={r['episode_length']:4d} exact {r['exact_share']:.3f}  rel return "
                  f"median {e['median']:.2e} p90 {e['p90']:.2e} p99 {e['p99']:.3f} max {e['max']:.3f}  measure "
                  f"median {m['median']:.4f} p99 {m['p99']:.3f} max {m['max']:.3f}  cell kept {r['cell_kept']:.3f}  "
                  f"alive {r['alive_at_end']:.3f}  ({r['seconds']} s)", flush=True)
    from lightning_pdiff.archive.files import write_atomic

    report = out / "report.json"
    write_atomic(report, json.dumps({"rows": rows}, separators=(",", ":")) + "\n")
    _plot(rows, out / "replay_tolerance.png")
    print(report)
    return report


def _plot(rows: list[dict], path: Path) -> None:
    """Cumulative share of elites against their relative return error, one panel per archive."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    archives = sorted({r["archive"] for r in rows}, key=lambda n: [r["archive"] for r in rows].index(n))
    fig, axes = plt.subplots(1, len(archives), figsize=(5.5 * len(archives), 4), squeeze=False)
    for ax, name in zip(axes[0], archives):
        for r in (r for r in rows if r["archive"] == name):
            err = np.sort(np.maximum(np.asarray(r["rel_errors"]), 1e-9))
            ax.plot(err, np.arange(1, len(err) + 1) / len(err),
                    label=f"{r['isa']} (cell kept {r['cell_kept']:.0%})")
        ax.set_xscale("log")
        ax.set_xlim(1e-8, 1)
        ax.set_xlabel("relative return error of the replay (1e-9: exact)")
        ax.set_ylabel("share of elites at or below")
        ax.set_title(f"{name} (T={r['episode_length']})", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    from lightning_pdiff.evaluation.plots import save_figure

    save_figure(fig, path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
