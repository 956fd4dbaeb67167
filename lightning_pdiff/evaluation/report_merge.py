"""Merge ``pdiff evaluate reconstruct`` reports of the same model and settings run over different seeds.

Seeds are independent, so a long evaluation can run one seed per process (or per machine) and be merged into the
report one ``--seeds 0 1 2`` run would have written: the per-seed rows side by side, every metric's mean and
population standard deviation over all seeds.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: Report entries that must agree for two reports to be of the same evaluation.
SAME_EVALUATION = (
    "model", "conditioning", "checkpoint", "archive", "env", "backend", "num_episodes", "episode_length",
    "num_elites", "grid_dims", "guidance_scale", "num_steps", "components", "noise_floor_seed_offset",
)


def read_report(path: str | Path) -> dict[str, Any]:
    """A report.json (``path`` may be the file or its folder); errors name the file."""
    path = Path(path)
    if path.is_dir():
        path = path / "report.json"
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read a report ({e})") from e
    if not isinstance(report, dict) or not isinstance(report.get("per_seed"), list) or not report["per_seed"]:
        raise ValueError(f"{path}: not a reconstruct report (no per_seed rows)")
    report["_path"] = str(path)
    return report


def merge_reports(reports: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One report over the seeds of all ``reports``.

    Raises:
        ValueError: the reports differ in a :data:`SAME_EVALUATION` entry, or share a seed.
    """
    if not reports:
        raise ValueError("nothing to merge")
    first = reports[0]
    for r in reports[1:]:
        for key in SAME_EVALUATION:
            if r.get(key) != first.get(key):
                raise ValueError(f"{r.get('_path', 'a report')}: {key} is {r.get(key)!r}, but "
                                 f"{first.get('_path', 'the first report')} has {first.get(key)!r}")
    rows = [row for r in reports for row in r["per_seed"]]
    seeds = [row["seed"] for row in rows]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"the reports share seeds ({sorted(seeds)}): each seed may be merged once")
    rows.sort(key=lambda row: row["seed"])
    merged = {k: v for k, v in first.items() if k != "_path"}
    for name in rows[0]:
        if name == "seed":
            continue
        values = np.array([row[name] for row in rows], np.float64)
        merged[name] = float(np.mean(values))
        merged[f"{name}_std"] = float(np.std(values))
    merged["per_seed"] = rows
    merged["seeds"] = [row["seed"] for row in rows]
    merged["merged_from"] = [r.get("_path") for r in reports]
    return merged
