"""Archive generators compared at equal evaluation budgets, from the histories their archives record.

Each archive written by ``pdiff archive generate`` keeps one row per checkpoint in ``metadata["history"]``
(evaluations, elites, coverage, QD score, mean objective, share of elites alive at the last step). This prints
those figures side by side at the budgets every run reached, writes a figure of them against evaluations, and
ends with ``<name>_over_<first>_qd=<ratio>`` for each further run at the largest common budget.

    python benchmarks/generators.py runs/archives/w1000_iso_line.safetensors \\
        runs/archives/w1000_cma_mae.safetensors --budgets 2500 5000 10000 --plot reports/generators.png
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

FIELDS = ("elites", "coverage", "qd_score", "objective_mean", "alive_share")


def row_at(history: list[dict], evaluations: int) -> dict | None:
    """The last checkpoint row at or below ``evaluations`` (None when the run had not checkpointed yet)."""
    rows = [r for r in history if r["evaluations"] <= evaluations]
    return rows[-1] if rows else None


def main(args: Sequence[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("archives", nargs="+", help="archives (or their .ckpt.safetensors checkpoints)")
    parser.add_argument("--budgets", type=int, nargs="+", default=[2_500, 5_000, 10_000])
    parser.add_argument("--plot", help="write a PNG of the histories here")
    ns = parser.parse_args(args)

    from lightning_pdiff.archive import load_archive

    runs = {}
    for path in ns.archives:
        archive = load_archive(path)
        cfg = archive.metadata["generator_config"]
        name = cfg.get("algorithm", "iso_line") + (f"({cfg['es']})" if cfg.get("algorithm") == "cma_mae" else "")
        runs[name] = archive.metadata["history"]
    common = min(h[-1]["evaluations"] for h in runs.values())
    budgets = sorted({b for b in ns.budgets if b <= common} | {common})
    header = f"{'evaluations':>11s} {'run':22s} " + " ".join(f"{f:>14s}" for f in FIELDS)
    print(header)
    for b in budgets:
        for name, history in runs.items():
            r = row_at(history, b)
            if r is None:
                continue
            print(f"{r['evaluations']:>11d} {name:22s} " + " ".join(f"{r[f]:>14.4g}" for f in FIELDS))
    if ns.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
        for name, history in runs.items():
            ev = [r["evaluations"] for r in history]
            for ax, field in zip(axes, ("elites", "qd_score", "objective_mean", "alive_share")):
                ax.plot(ev, [r[field] for r in history], label=name)
                ax.set_title(field.replace("_", " "))
                ax.set_xlabel("evaluations")
        axes[0].legend()
        fig.tight_layout()
        from lightning_pdiff.evaluation.plots import save_figure

        save_figure(fig, ns.plot, dpi=110)
        print(f"wrote {ns.plot}")
    names = list(runs)
    ratios = {}
    for name in names[1:]:
        a, b = row_at(runs[names[0]], common), row_at(runs[name], common)
        ratios[name] = b["qd_score"] / a["qd_score"]
    print(" ".join(f"{n}_over_{names[0]}_qd={r:.3f}" for n, r in ratios.items()))
    return ratios


if __name__ == "__main__":
    main()
