"""The committed Table 2 reports agree with each other and with what the README quotes from them."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HALFCHEETAH = ROOT / "reports" / "halfcheetah_1000"
MODELS = ("ldm", "vae", "pca64")


def _report(name: str) -> dict:
    return json.loads((HALFCHEETAH / name / "report.json").read_text())


@pytest.mark.parametrize("model", MODELS)
def test_each_merged_report_is_the_merge_of_its_seed_reports(model):
    """Re-running one seed without merging again would leave the README quoting a stale mean."""
    merged = _report(f"{model}_e2_c64_s012")
    assert merged["seeds"] == [0, 1, 2]
    for seed, entry in zip(merged["seeds"], merged["per_seed"], strict=True):
        single = _report(f"{model}_e2_c64_s{seed}")
        assert single["seeds"] == [seed] and entry["seed"] == seed
        for key in ("qd_ratio", "coverage_ratio", "noise_floor_coverage_ratio"):
            assert entry[key] == pytest.approx(single[key], abs=0, rel=1e-12), (model, seed, key)
        assert single["num_episodes"] == 2 and single["num_elites"] == merged["num_elites"] == 1073


def test_the_readme_table_2_row_quotes_the_halfcheetah_reports():
    readme = (ROOT / "README.md").read_text()
    (row,) = [line for line in readme.splitlines() if line.startswith("| halfcheetah | 0.974 / 0.975 |")]
    pairs = re.findall(r"(\d\.\d{3}) / (\d\.\d{3})", row)
    ldm, pca = _report("ldm_e2_c64_s012"), _report("pca64_e2_c64_s012")
    expected = [("0.974", "0.975"),  # the paper's
                (f"{ldm['qd_ratio']:.3f}", f"{ldm['coverage_ratio']:.3f}"),
                (f"{pca['qd_ratio']:.3f}", f"{pca['coverage_ratio']:.3f}"),
                (f"{ldm['noise_floor_qd_ratio']:.3f}", f"{ldm['noise_floor_coverage_ratio']:.3f}")]
    assert pairs == expected
