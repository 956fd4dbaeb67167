"""Reports of one model over different seeds merge into the report of one multi-seed run."""

import json

import numpy as np
import pytest

from lightning_pdiff.evaluation.report_merge import merge_reports, read_report


def _report(seeds, qd, **settings):
    rows = [{"seed": s, "qd_ratio": q, "coverage_ratio": q / 2} for s, q in zip(seeds, qd)]
    base = {"model": "ldm", "checkpoint": "c.ckpt", "archive": "a.safetensors", "num_episodes": 10,
            "episode_length": 1000, "compression_ratio": 4.7, "per_seed": rows, "seeds": list(seeds)}
    base.update(settings)
    return base


def test_merging_per_seed_reports_equals_one_run_over_all_seeds(tmp_path):
    paths = []
    for i, (seeds, qd) in enumerate([((2,), (0.7,)), ((0, 1), (0.9, 0.8))]):
        d = tmp_path / f"r{i}"
        d.mkdir()
        (d / "report.json").write_text(json.dumps(_report(seeds, qd)))
        paths.append(d)
    merged = merge_reports([read_report(p) for p in paths])
    assert merged["seeds"] == [0, 1, 2]
    assert merged["qd_ratio"] == pytest.approx(0.8) and merged["qd_ratio_std"] == pytest.approx(np.std([0.9, 0.8, 0.7]))
    assert merged["coverage_ratio"] == pytest.approx(0.4)
    assert merged["compression_ratio"] == 4.7 and "_path" not in merged
    assert len(merged["merged_from"]) == 2


def test_reports_of_different_evaluations_or_repeated_seeds_do_not_merge(tmp_path):
    with pytest.raises(ValueError, match="num_episodes"):
        merge_reports([_report((0,), (0.9,)), _report((1,), (0.8,), num_episodes=50)])
    with pytest.raises(ValueError, match="share seeds"):
        merge_reports([_report((0,), (0.9,)), _report((0,), (0.8,))])
    bad = tmp_path / "report.json"
    bad.write_text("{}")
    with pytest.raises(ValueError, match="not a reconstruct report"):
        read_report(tmp_path)
