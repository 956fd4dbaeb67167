"""The committed reports agree with each other, and every figure the docs' results page (and the README's Table 2)
quotes from a report equals that report."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results.md"
MODELS = ("ldm", "vae", "pca64")
# env -> the archive's elites: each env's Table 2 reports sit in reports/<env>_1000/
ENVS = {"halfcheetah": 1073, "ant": 2002}
#: Table 2's rows, by the archive their third cell names: the paper's pair, the LDM's report, PCA-64's report.
TABLE_2 = {
    "walker2d_me_25x25": ("0.962 / 0.976", "walker2d_250/ldm_seeds0-2", "walker2d_250/pca64_seeds0-2"),
    "walker2d_cma_50x50_t1000": ("0.962 / 0.976", "walker2d_1000/ldm_recipe_seeds0-2", "walker2d_1000/pca64_seed0"),
    "halfcheetah_cma_50x50_t1000": ("0.974 / 0.975", "halfcheetah_1000/ldm_seeds0-2", "halfcheetah_1000/pca64_seeds0-2"),
    "ant_cma_10x4_t1000": ("0.738 / 0.741", "ant_1000/ldm_seeds0-2", "ant_1000/pca64_seeds0-2"),
}


def _report(path: str) -> dict:
    return json.loads((ROOT / "reports" / path / "report.json").read_text())


def _pct(value: float, shown: str) -> str:
    decimals = len(shown.split(".")[1]) if "." in shown else 0
    return f"{100 * value:.{decimals}f}"


#: A results table's column -> how its cell is read off the report (None: the report has no such figure).
COLUMNS = {
    "QD ratio": lambda r: r["qd_ratio"],
    "coverage ratio": lambda r: r["coverage_ratio"],
    "reward ratio": lambda r: r["reward_ratio"],
    "MEM": lambda r: r.get("mean_error_in_measure"),
    "JS div.": lambda r: r["measure_js_divergence"],
    "compression": lambda r: r["compression_ratio"],
    "noise floor QD": lambda r: r["noise_floor_qd_ratio"],
    "noise floor coverage": lambda r: r["noise_floor_coverage_ratio"],
    "cell hit rate": lambda r: r.get("cell_hit_rate"),
    "label accuracy": lambda r: r["label_accuracy"],
    "archive's label accuracy": lambda r: r["noise_floor_label_accuracy"],
    "success": lambda r: r["success_rate"],
    "mean length": lambda r: r["mean_episode_length"],
    "archive success": lambda r: (r.get("archive_baseline") or {}).get("success_rate"),
    "archive mean length": lambda r: (r.get("archive_baseline") or {}).get("mean_episode_length"),
    "trials": lambda r: r["num_trials"],
    "episodes": lambda r: r["num_episodes"],
    "seeds": lambda r: r["seeds"],
    "coverage / floor": lambda r: r["coverage_ratio"] / r["noise_floor_coverage_ratio"],
    "QD / floor": lambda r: r["qd_ratio"] / r["noise_floor_qd_ratio"],
}
#: Columns that are not figures of a report.
FREE = {"machine", "report", "model", "recipe", "distill wall time"}


def _std_key(column: str) -> str:
    keys = {"QD ratio": "qd_ratio", "coverage ratio": "coverage_ratio", "reward ratio": "reward_ratio",
            "MEM": "mean_error_in_measure", "JS div.": "measure_js_divergence", "noise floor QD": "noise_floor_qd_ratio",
            "noise floor coverage": "noise_floor_coverage_ratio", "cell hit rate": "cell_hit_rate"}
    return keys[column] + "_std"


def _shown(value, cell: str) -> str:
    """``value`` written as ``cell`` writes it (its decimals, a percent, a ratio ``x : 1``, a seed range)."""
    if isinstance(value, list):
        return str(value[0]) if len(value) == 1 else f"{value[0]}-{value[-1]}"
    if cell.endswith("%"):
        return _pct(value, cell[:-1]) + "%"
    if cell.endswith(" : 1"):
        return _shown(value, cell[:-4]) + " : 1"
    decimals = len(cell.split(".")[1]) if "." in cell else 0
    return f"{value:.{decimals}f}"


def _tables(text: str) -> list[list[list[str]]]:
    tables, current = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            current.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif current:
            tables.append(current)
            current = []
    return tables


def _report_rows():
    """(header, row) of every results table that names a report per row."""
    for table in _tables(RESULTS.read_text()):
        header = table[0]
        if header[-1] != "report":
            continue
        for row in table[2:]:
            yield header, row


def test_every_results_row_with_a_report_quotes_it():
    checked = 0
    for header, row in _report_rows():
        (path,) = re.findall(r"`reports/([^`]+)`", row[-1])
        report = _report(path)
        for column, cell in zip(header[1:], row[1:], strict=True):
            if column in FREE:
                continue
            assert column in COLUMNS, f"docs/results.md: a report table has the unknown column {column!r}"
            cell = cell.replace("**", "")
            value = COLUMNS[column](report)
            if cell == "-":
                assert value is None, (path, column, value)
                continue
            assert value is not None, (path, column)
            mean, _, std = cell.partition(" +- ")
            assert _shown(value, mean) == mean, (path, column, value, cell)
            if std:
                assert _shown(report[_std_key(column)], std) == std, (path, column, cell)
            checked += 1
    assert checked > 300, checked


def test_each_row_with_a_report_names_its_machine():
    for header, row in _report_rows():
        machine = dict(zip(header, row, strict=True)).get("machine")
        assert machine in ("AMD EPYC", "Intel Xeon"), row


@pytest.mark.parametrize("page", ["docs/results.md", "README.md"])
def test_table_2_quotes_its_reports(page):
    text = (ROOT / page).read_text()
    rows = [line for line in text.splitlines() if line.startswith("| ") and " / " in line]
    for archive, (paper, ldm_path, pca_path) in TABLE_2.items():
        (row,) = [line for line in rows if archive in line and f"| {paper} |" in line]
        pairs = re.findall(r"(\d\.\d{3}) / (\d\.\d{3})", row)
        ldm, pca = _report(ldm_path), _report(pca_path)
        expected = [tuple(paper.split(" / ")),
                    (f"{ldm['qd_ratio']:.3f}", f"{ldm['coverage_ratio']:.3f}"),
                    (f"{pca['qd_ratio']:.3f}", f"{pca['coverage_ratio']:.3f}"),
                    (f"{ldm['noise_floor_qd_ratio']:.3f}", f"{ldm['noise_floor_coverage_ratio']:.3f}")]
        assert pairs == expected, (page, archive)


@pytest.mark.parametrize("env", ENVS)
@pytest.mark.parametrize("model", MODELS)
def test_each_merged_report_is_the_merge_of_its_seed_reports(env, model):
    """Re-running one seed without merging again would leave the docs quoting a stale mean."""
    merged = _report(f"{env}_1000/{model}_seeds0-2")
    assert merged["seeds"] == [0, 1, 2]
    assert merged["merged_from"] == [f"reports/{env}_1000/{model}_seed{s}/report.json" for s in merged["seeds"]]
    for seed, entry in zip(merged["seeds"], merged["per_seed"], strict=True):
        single = _report(f"{env}_1000/{model}_seed{seed}")
        assert single["seeds"] == [seed] and entry["seed"] == seed
        for key in ("qd_ratio", "coverage_ratio", "noise_floor_coverage_ratio"):
            assert entry[key] == pytest.approx(single[key], abs=0, rel=1e-12), (env, model, seed, key)
        assert single["num_episodes"] == 2 and single["num_elites"] == merged["num_elites"] == ENVS[env]


def test_the_docs_cite_every_kept_report_and_every_cited_report_exists():
    """reports/ holds what the docs cite, no more: a report nobody cites is a diary entry."""
    docs = "\n".join(p.read_text() for p in (ROOT / "docs").rglob("*.md"))
    cited = set(re.findall(r"reports/([\w.-]+(?:/[\w.-]+)*)", docs))
    cited = {c.rstrip(".") for c in cited}
    kept = {str(p.parent.relative_to(ROOT / "reports")) for p in (ROOT / "reports").rglob("*") if p.is_file()}
    missing = sorted(c for c in cited if not (ROOT / "reports" / c).exists())
    assert not missing, f"the docs cite reports that do not exist: {missing}"
    uncited = sorted(k for k in kept if not any(k == c or k.startswith(c + "/") or c.startswith(k + "/") for c in cited))
    assert not uncited, f"reports no docs page cites: {uncited}"
