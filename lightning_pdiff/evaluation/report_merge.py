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
    "num_elites", "grid_dims", "guidance_scale", "num_steps", "sampler", "components", "noise_floor_seed_offset",
)


def read_report(path: str | Path) -> dict[str, Any]:
    """A report.json (``path`` may be the file or its folder); errors name the file."""
    path = Path(path)
    if path.is_dir():
        path = path / "report.json"
    if not path.exists():
        raise ValueError(f"{path}: no such report (pass the report.json of a pdiff evaluate reconstruct or baseline "
                         "run, or its folder)")
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a JSON report ({e})") from e
    except OSError as e:
        raise ValueError(f"{path}: cannot read a report ({e.strerror or e})") from e
    if not isinstance(report, dict) or not isinstance(report.get("per_seed"), list) or not report["per_seed"]:
        raise ValueError(f"{path}: not a reconstruct report (no per_seed rows)")
    for row in report["per_seed"]:
        if not isinstance(row, dict) or "seed" not in row:
            raise ValueError(f"{path}: not a reconstruct report (a per_seed row without its seed)")
        bad = sorted(k for k, v in row.items() if isinstance(v, bool) or not isinstance(v, (int, float)))
        if bad:
            raise ValueError(f"{path}: per_seed row of seed {row['seed']!r} holds values that are not numbers "
                             f"({', '.join(bad)})")
    report["_path"] = str(path)
    return report


def merge_reports(reports: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One report over the seeds of all ``reports``.

    Messages name the report (its ``_path``, as :func:`read_report` records it) and the problem.

    Raises:
        ValueError: the reports differ in a :data:`SAME_EVALUATION` entry or in the metrics of their per-seed rows,
            or share a seed.
    """
    if not reports:
        raise ValueError("nothing to merge")
    first = reports[0]
    first_name = first.get("_path", "the first report")
    for r in reports[1:]:
        for key in SAME_EVALUATION:
            if r.get(key) != first.get(key):
                raise ValueError(f"{r.get('_path', 'a report')}: {key} is {r.get(key)!r}, but "
                                 f"{first_name} has {first.get(key)!r} (a report of another evaluation)")
    metrics = set(first["per_seed"][0])
    owner: dict[Any, str] = {}  # seed -> the report it came from
    for i, r in enumerate(reports):
        name = r.get("_path", f"report {i + 1}")
        for row in r["per_seed"]:
            if set(row) != metrics:
                differ = sorted(set(row) ^ metrics)
                raise ValueError(f"{name}: its per-seed rows hold other metrics than {first_name}'s "
                                 f"({', '.join(map(str, differ))})")
            seed = row["seed"]
            if seed in owner:
                where = "given twice" if owner[seed] == name else f"also in {owner[seed]}"
                raise ValueError(f"{name}: seed {seed} is {where}: the reports share seeds, and each seed may be "
                                 "merged once")
            owner[seed] = name
    rows = sorted((row for r in reports for row in r["per_seed"]), key=lambda row: row["seed"])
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
