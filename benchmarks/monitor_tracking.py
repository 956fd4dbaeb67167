"""Which logged metric tracks the whole archive? A run's checkpoints scored on every elite, beside what it logged.

The rollout callback scores a CVT subset of about 50 elites; whole-archive scores cost a full rollout pass per
checkpoint. This benchmark takes the rows ``benchmarks/archive_tolerance.py --checkpoint ...`` wrote for the
checkpoints of one run (``model <run>/checkpoints/latest-epochNNNN.ckpt``), reads the run's TensorBoard scalars
at those epochs, and prints, per logged metric, its values beside the whole-archive coverage ratio and their
Spearman rank correlation (sign included: a metric to minimise should correlate negatively). A monitor for
checkpoint selection should rank the checkpoints as the whole archive does.

    python benchmarks/monitor_tracking.py --report reports/tolerance/walker2d_1000/report.json \\
        --run runs/walker2d_1000/vae_lat256 --plot reports/tolerance/walker2d_1000/monitor.png
"""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

METRICS = ("val/action_rel_error", "val/recon", "rollout/coverage_ratio", "rollout/qd_ratio",
           "rollout/cell_hit_rate", "rollout/mean_error_in_measure", "rollout/reward_ratio")
_EPOCH = re.compile(r"epoch(\d+)")


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rank correlation (average ranks for ties); nan for fewer than 3 points or a constant input."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 3:
        return float("nan")

    def ranks(v: np.ndarray) -> np.ndarray:
        order = np.argsort(v, kind="stable")
        r = np.empty(len(v))
        r[order] = np.arange(len(v))
        for value in np.unique(v):  # ties share their mean rank
            r[v == value] = r[v == value].mean()
        return r

    rx, ry = ranks(x), ranks(y)
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def scalars_by_epoch(run: Path, tags: Sequence[str]) -> dict[str, dict[int, float]]:
    """``{tag: {epoch: value}}`` from every TensorBoard event file under ``run`` (the last value of an epoch)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: dict[str, dict[int, float]] = {t: {} for t in tags}
    for events in sorted(run.rglob("events.out.tfevents.*")):
        acc = EventAccumulator(str(events.parent), size_guidance={"scalars": 0})
        acc.Reload()
        have = set(acc.Tags()["scalars"])
        if "epoch" not in have:
            continue
        epoch_at = {e.step: int(e.value) for e in acc.Scalars("epoch")}
        steps = sorted(epoch_at)
        for tag in tags:
            if tag not in have:
                continue
            for e in acc.Scalars(tag):
                # The epoch a value belongs to: the latest epoch marker at or before its step.
                i = np.searchsorted(steps, e.step, side="right") - 1
                if i >= 0:
                    out[tag][epoch_at[steps[i]]] = float(e.value)
    return out


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--report", required=True, help="archive_tolerance.py's report.json")
    p.add_argument("--run", nargs="+", required=True, help="run folders (trainer.default_root_dir)")
    p.add_argument("--plot", help="write a figure of each metric against the whole-archive coverage ratio")
    ns = p.parse_args(argv)

    report_rows = json.loads(Path(ns.report).read_text())["rows"]
    points: list[tuple[str, int, dict[str, Any]]] = []  # (run, epoch, row)
    logged: dict[str, dict[str, dict[int, float]]] = {}
    for run in map(Path, ns.run):
        for r in report_rows:
            m = _EPOCH.search(Path(r["name"]).name)
            if r["name"].startswith("model ") and Path(r["name"][6:]).parent.parent == run and m:
                points.append((str(run), int(m.group(1)), r))
        logged[str(run)] = scalars_by_epoch(run, METRICS)
    points.sort(key=lambda t: (ns.run.index(t[0]), t[1]))
    if len(points) < 3:
        raise SystemExit(f"{ns.report}: {len(points)} checkpoint rows of {', '.join(ns.run)} (need 3 or more)")
    labels = [f"{Path(run).name}@{epoch + 1}" for run, epoch, _ in points]
    whole = [r["coverage_ratio"] for _, _, r in points]
    print(f"{len(points)} checkpoints: {', '.join(labels)}")
    print(f"{'whole-archive coverage ratio':32s} " + " ".join(f"{v:7.3f}" for v in whole))
    result: dict[str, Any] = {"checkpoints": labels, "whole_archive_coverage_ratio": whole, "metrics": {}}
    for tag in METRICS:
        vals = [logged[run][tag].get(epoch, float("nan")) for run, epoch, _ in points]
        ok = [i for i, v in enumerate(vals) if np.isfinite(v)]
        rho = spearman([vals[i] for i in ok], [whole[i] for i in ok])
        result["metrics"][tag] = {"values": vals, "spearman": rho}
        print(f"{tag:32s} " + " ".join(f"{v:7.3f}" for v in vals) + f"   spearman {rho:+.2f}")
    if ns.plot:
        _plot(result, Path(ns.plot))
    return result


def _plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = ("val/action_rel_error", "val/recon", "rollout/coverage_ratio")
    fig, axes = plt.subplots(1, len(shown), figsize=(4 * len(shown), 3.6))
    whole = result["whole_archive_coverage_ratio"]
    for ax, tag in zip(axes, shown):
        m = result["metrics"][tag]
        ax.plot(m["values"], whole, "o")
        for name, x, y in zip(result["checkpoints"], m["values"], whole):
            ax.annotate(name, (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel(f"{tag} (logged)")
        ax.set_ylabel("whole-archive coverage ratio")
        ax.set_title(f"Spearman {m['spearman']:+.2f}", fontsize=9)
        ax.grid(alpha=0.3)
    fig.suptitle("checkpoints (run@epoch) scored on every elite, against what their runs logged", fontsize=9)
    fig.tight_layout()
    from lightning_pdiff.evaluation.plots import save_figure

    save_figure(fig, path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
