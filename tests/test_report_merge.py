"""Reports of one model over different seeds merge into the report of one multi-seed run."""

import json

import numpy as np
import pytest

from lightning_pdiff.cli.main import main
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


# --------------------------------------------------------------------------------- pdiff evaluate merge
def _write(folder, report):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "report.json").write_text(json.dumps(report))
    return folder


def test_merge_command_writes_the_merged_report(tmp_path, capsys):
    a = _write(tmp_path / "s0", _report((0,), (0.9,)))
    b = _write(tmp_path / "s12", _report((1, 2), (0.8, 0.7)))
    out = tmp_path / "merged"
    assert main(["evaluate", "merge", str(a), str(b / "report.json"), "--out", str(out)]) == 0
    written = json.loads((out / "report.json").read_text())
    assert written == merge_reports([read_report(a), read_report(b)])
    assert written["seeds"] == [0, 1, 2] and written["qd_ratio"] == pytest.approx(0.8)
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]  # no temporary file left beside it
    assert "seeds 0, 1, 2 from 2 reports" in capsys.readouterr().out
    # An existing report is kept unless --overwrite says otherwise.
    assert main(["evaluate", "merge", str(a), str(b), "--out", str(out)]) == 2
    assert "report.json" in capsys.readouterr().err
    assert main(["evaluate", "merge", str(a), str(b), "--out", str(out), "--overwrite"]) == 0


@pytest.mark.parametrize("case", ["missing", "other evaluation", "repeated seed", "same report twice", "not json"])
def test_merge_command_refuses_bad_input_in_one_line(tmp_path, capsys, case):
    a = _write(tmp_path / "s0", _report((0,), (0.9,)))
    b = tmp_path / "s1"
    problem = {
        "missing": "no such report",
        "other evaluation": "num_episodes is 50",
        "repeated seed": "seed 0 is also in",
        "same report twice": "seed 0 is given twice",
        "not json": "not a JSON report",
    }[case]
    if case == "other evaluation":
        _write(b, _report((1,), (0.8,), num_episodes=50))
    elif case == "repeated seed":
        _write(b, _report((0, 1), (0.8, 0.7)))
    elif case == "same report twice":
        b = a
    elif case == "not json":
        b.mkdir()
        (b / "report.json").write_text("{")
    out = tmp_path / "merged"
    assert main(["evaluate", "merge", str(a), str(b), "--out", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in lines[0]
    named = b if case == "missing" else b / "report.json"  # the path given, or the report in the folder given
    assert lines[0].startswith(f"pdiff: error: {named}: ") and problem in lines[0]
    assert not out.exists()
