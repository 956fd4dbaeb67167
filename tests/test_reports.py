"""The committed Table 2 reports agree with each other and with what the README quotes from them."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODELS = ("ldm", "vae", "pca64")
# env -> (the paper's Table 2 pair, the archive's elites): each env's reports sit in reports/<env>_1000/
ENVS = {"halfcheetah": ("0.974 / 0.975", 1073), "ant": ("0.738 / 0.741", 2002)}


def _report(env: str, name: str) -> dict:
    return json.loads((ROOT / "reports" / f"{env}_1000" / name / "report.json").read_text())


@pytest.mark.parametrize("env", ENVS)
@pytest.mark.parametrize("model", MODELS)
def test_each_merged_report_is_the_merge_of_its_seed_reports(env, model):
    """Re-running one seed without merging again would leave the README quoting a stale mean."""
    merged = _report(env, f"{model}_e2_c64_s012")
    assert merged["seeds"] == [0, 1, 2]
    for seed, entry in zip(merged["seeds"], merged["per_seed"], strict=True):
        single = _report(env, f"{model}_e2_c64_s{seed}")
        assert single["seeds"] == [seed] and entry["seed"] == seed
        for key in ("qd_ratio", "coverage_ratio", "noise_floor_coverage_ratio"):
            assert entry[key] == pytest.approx(single[key], abs=0, rel=1e-12), (env, model, seed, key)
        assert single["num_episodes"] == 2 and single["num_elites"] == merged["num_elites"] == ENVS[env][1]


@pytest.mark.parametrize("env", ENVS)
def test_the_readme_table_2_row_quotes_the_merged_reports(env):
    paper, _ = ENVS[env]
    readme = (ROOT / "README.md").read_text()
    (row,) = [line for line in readme.splitlines() if line.startswith(f"| {env} | {paper} |")]
    pairs = re.findall(r"(\d\.\d{3}) / (\d\.\d{3})", row)
    ldm, pca = _report(env, "ldm_e2_c64_s012"), _report(env, "pca64_e2_c64_s012")
    expected = [tuple(paper.split(" / ")),
                (f"{ldm['qd_ratio']:.3f}", f"{ldm['coverage_ratio']:.3f}"),
                (f"{pca['qd_ratio']:.3f}", f"{pca['coverage_ratio']:.3f}"),
                (f"{ldm['noise_floor_qd_ratio']:.3f}", f"{ldm['noise_floor_coverage_ratio']:.3f}")]
    assert pairs == expected
