"""``pdiff evaluate compose`` end to end on the tiny trained models, and the composed rollout itself.

Two compiled shapes in the whole file: the composed rollout (walker2d, (16, 16) actors, 4 envs x 2 segments x 25
steps), shared by both commands and the carry-over test, and the evaluator's single 50-step episode it is
compared with. Error cases fail before anything compiles.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lightning_pdiff.archive import load_archive
from lightning_pdiff.archive.spec import PolicySpec
from lightning_pdiff.cli.main import main
from lightning_pdiff.evaluation.compose import CompositionEvaluator, CompositionResult, label_pool

ENVS, SEGMENTS, SEGMENT_LENGTH = 4, 2, 25
TINY_RUN = ("--segments", str(SEGMENTS), "--segment-length", str(SEGMENT_LENGTH), "--envs", str(ENVS),
            "--trials", "2", "--num-steps", "5", "--plot-envs", "2")
REPORT_KEYS = {
    "success_rate", "success_rate_std", "success_rate_per_trial", "num_trials", "envs_per_trial", "segments",
    "segment_length", "success_fraction", "mean_episode_length", "mean_error_in_measure", "checkpoint", "archive",
    "seed", "guidance_scale", "num_steps", "env", "backend", "conditioning", "labels",
}


def _compose(*argv: str) -> int:
    return main(["evaluate", "compose", *argv])


@pytest.fixture(scope="module")
def measure_run(tiny_models, tmp_path_factory) -> tuple[int, Path]:
    """The measure LDM, archive taken from the checkpoint."""
    out = tmp_path_factory.mktemp("compose_measures")
    return _compose("--checkpoint", str(tiny_models["ldm"]), "--out", str(out), *TINY_RUN), out


@pytest.fixture(scope="module")
def text_run(tiny_models, tmp_path_factory) -> tuple[int, Path]:
    """The text LDM with a label filter, archive passed explicitly."""
    out = tmp_path_factory.mktemp("compose_text")
    code = _compose("--checkpoint", str(tiny_models["ldm_text"]), "--archive", str(tiny_models["archive"]),
                    "--out", str(out), "--label-filter", "WALK", "--seed", "3", *TINY_RUN)
    return code, out


def _check_common(report: dict, out: Path) -> None:
    assert REPORT_KEYS <= set(report)
    assert (report["num_trials"], report["envs_per_trial"]) == (2, ENVS)
    assert (report["segments"], report["segment_length"], report["episode_length"]) == (SEGMENTS, SEGMENT_LENGTH, 50)
    assert report["success_fraction"] == 0.8 and report["success_steps"] == 40
    per_trial = report["success_rate_per_trial"]
    assert len(per_trial) == 2 and all(0.0 <= r <= 1.0 for r in per_trial)
    # With 4 envs a trial's rate is a multiple of 1/4.
    assert all(r * ENVS == int(r * ENVS) for r in per_trial)
    assert report["success_rate"] == pytest.approx(np.mean(per_trial))
    assert report["success_rate_std"] == pytest.approx(np.std(per_trial))
    assert 1 <= report["mean_episode_length"] <= 50
    assert report["reached_per_segment"][0] == 1.0 and 0.0 <= report["reached_per_segment"][1] <= 1.0
    assert report["num_steps"] == 5 and (report["env"], report["backend"]) == ("walker2d", "spring")
    png = out / report["plot"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_measure_model_report(measure_run, tiny_models) -> None:
    code, out = measure_run
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    _check_common(report, out)
    assert report["conditioning"] == "measures" and report["labels"] is None
    assert Path(report["archive"]) == Path(tiny_models["archive"])  # recorded in the checkpoint
    assert report["num_conditions"] == 30
    # Contact fractions and requested measures lie in [0, 1]^2: an L2 error is at most sqrt(2).
    assert 0.0 <= report["mean_error_in_measure"] <= np.sqrt(2)
    assert len(report["mean_error_in_measure_per_segment"]) == SEGMENTS


def test_text_model_report_with_label_filter(text_run, tiny_models) -> None:
    code, out = text_run
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    _check_common(report, out)
    archive_labels = set(load_archive(tiny_models["archive"]).labels)
    expected = sorted(t for t in archive_labels if "walk" in t)
    assert report["conditioning"] == "text" and report["labels"] == expected
    assert report["label_filter"] == "WALK" and report["seed"] == 3
    assert report["mean_error_in_measure"] is None


def test_existing_report_is_refused(measure_run, tiny_models, capsys) -> None:
    _, out = measure_run
    before = (out / "report.json").read_text()
    err = _error(capsys, "--checkpoint", str(tiny_models["ldm"]), "--out", str(out), *TINY_RUN)
    assert "report.json" in err and "--overwrite" in err
    assert (out / "report.json").read_text() == before


def test_composed_episode_carries_state_over(tiny_models) -> None:
    """One policy repeated in every segment must give the same episode as one continuous rollout of it."""
    from lightning_pdiff.evaluation.evaluator import Evaluator

    spec = PolicySpec(17, 6, (16, 16))
    archive = load_archive(tiny_models["archive"])
    params = np.zeros((ENVS, spec.num_params), np.float32)
    params[:2] = archive.params[:2]
    bias = spec.tensor("actor_mean.4.bias")
    params[2, bias.start : bias.stop] = -1.0  # a constant action that falls in the second segment
    params[3, bias.start : bias.stop] = 1.0
    mean, var = np.zeros((ENVS, 17), np.float32), np.ones((ENVS, 17), np.float32)
    mean[:2], var[:2] = archive.obs_mean[:2], archive.obs_var[:2]
    seeds = np.arange(1, ENVS + 1)

    repeat = lambda x: np.repeat(x[:, None], SEGMENTS, axis=1)  # noqa: E731
    composed = CompositionEvaluator("walker2d", spec, ENVS, SEGMENTS, SEGMENT_LENGTH).evaluate(
        torch.from_numpy(repeat(params)), repeat(mean), repeat(var), seeds
    )
    single = Evaluator("walker2d", spec, ENVS, 1, SEGMENTS * SEGMENT_LENGTH, chunk_size=ENVS).evaluate(
        params, mean, var, seeds
    )
    lengths = composed.episode_lengths
    np.testing.assert_array_equal(lengths, single.episode_lengths[:, 0])
    assert ((lengths > SEGMENT_LENGTH) & (lengths < 2 * SEGMENT_LENGTH)).any(), "no episode ends in segment 2"
    # Float32 sums of 25 + 25 steps instead of 50: equal up to rounding.
    np.testing.assert_allclose(composed.returns, single.episode_returns[:, 0], rtol=1e-5)
    contacts = np.nansum(composed.segment_measures * composed.segment_lengths[..., None], axis=1)
    np.testing.assert_allclose(contacts / lengths[:, None], single.episode_measures[:, 0], atol=1e-6)
    # A segment never reached alive has no measure.
    dead = composed.segment_lengths == 0
    assert np.isnan(composed.segment_measures[dead]).all() and np.isfinite(composed.segment_measures[~dead]).all()


def test_success_needs_the_rounded_fraction_of_steps() -> None:
    lengths = np.array([[[250, 250, 250, 50], [250, 250, 250, 49], [250, 250, 250, 250], [250, 0, 0, 0]]])
    result = CompositionResult(
        conditioning="measures",
        requested=np.full((1, 4, 4, 2), 0.5),
        segment_measures=np.where(lengths[..., None] > 0, np.full((1, 4, 4, 2), 0.5), np.nan),
        segment_lengths=lengths,
        segment_returns=np.ones((1, 4, 4)),
        nonfinite=np.array([[False, False, True, False]]),
        segment_length=250,
        success_fraction=0.8,
    )
    assert result.success_steps == 800
    assert dataclasses.replace(result, segment_length=25, success_fraction=0.07).success_steps == 7  # not 8
    assert result.success.tolist() == [[True, False, False, False]]  # the third went non-finite
    assert result.reached_per_segment.tolist() == [1.0, 0.75, 0.75, 0.75]
    assert result.mem() == 0.0 and result.mem_per_segment() == [0.0] * 4


def test_label_pool_filters_distinct_labels() -> None:
    labels = ["walk quickly", "walk quickly", "fall slowly", "hop Quickly"]
    assert label_pool(labels) == ["fall slowly", "hop Quickly", "walk quickly"]
    assert label_pool(labels, include="quickly") == ["hop Quickly", "walk quickly"]
    assert label_pool(labels, exclude="fall") == ["hop Quickly", "walk quickly"]
    with pytest.raises(ValueError, match="no archive label matches"):
        label_pool(labels, include="run")
    with pytest.raises(ValueError, match="no text labels"):
        label_pool(None)


# ------------------------------------------------------------------------------------------------ errors
def _error(capsys, *argv: str) -> str:
    assert _compose(*argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("pdiff: error: ")
    return err


def test_missing_checkpoint(tmp_path, capsys) -> None:
    missing = tmp_path / "nope.ckpt"
    assert str(missing) in _error(capsys, "--checkpoint", str(missing), "--out", str(tmp_path / "o"))


def test_corrupt_checkpoint(tmp_path, capsys) -> None:
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    assert str(bad) in _error(capsys, "--checkpoint", str(bad), "--out", str(tmp_path / "o"))


def test_vae_checkpoint_is_refused(tiny_models, tmp_path, capsys) -> None:
    err = _error(capsys, "--checkpoint", str(tiny_models["vae"]), "--out", str(tmp_path / "o"))
    assert str(tiny_models["vae"]) in err and "VAE" in err and "latent diffusion" in err


def test_missing_archive(tiny_models, tmp_path, capsys) -> None:
    missing = tmp_path / "gone.safetensors"
    err = _error(capsys, "--checkpoint", str(tiny_models["ldm"]), "--archive", str(missing), "--out", str(tmp_path))
    assert str(missing) in err


def test_missing_recorded_archive(tiny_models, tmp_path, capsys) -> None:
    ckpt = torch.load(tiny_models["ldm"], map_location="cpu", weights_only=True)
    gone = str(tmp_path / "moved.safetensors")
    ckpt["datamodule_hyper_parameters"]["archive_path"] = gone
    moved = tmp_path / "ldm_moved.ckpt"
    torch.save(ckpt, moved)
    err = _error(capsys, "--checkpoint", str(moved), "--out", str(tmp_path / "o"))
    assert gone in err and "--archive" in err


def test_label_filter_matching_nothing(tiny_models, tmp_path, capsys) -> None:
    err = _error(capsys, "--checkpoint", str(tiny_models["ldm_text"]), "--label-filter", "backflip",
                 "--out", str(tmp_path / "o"))
    assert "'backflip'" in err


def test_label_filter_needs_a_text_model(tiny_models, tmp_path, capsys) -> None:
    err = _error(capsys, "--checkpoint", str(tiny_models["ldm"]), "--label-filter", "walk",
                 "--out", str(tmp_path / "o"))
    assert "text model" in err


def test_unknown_env_and_contactless_backend(tiny_models, tmp_path, capsys) -> None:
    base = ("--checkpoint", str(tiny_models["ldm"]), "--out", str(tmp_path / "o"))
    assert "'moonwalker'" in _error(capsys, *base, "--env", "moonwalker")
    assert "positional" in _error(capsys, *base, "--backend", "positional")


@pytest.mark.parametrize("option,value", [("--segments", "0"), ("--success-fraction", "1.5")])
def test_impossible_settings(option, value, tmp_path, capsys) -> None:
    assert option in _error(capsys, "--checkpoint", "any.ckpt", option, value, "--out", str(tmp_path))


def test_paper_protocol_shares_one_uniform_sequence_and_judges_the_trial_by_its_mean_length() -> None:
    from lightning_pdiff.evaluation.compose import ConditionPool

    pool = ConditionPool("measures", measures=np.zeros((3, 2)), protocol="paper",
                         ranges=np.array([[0.0, 1.0], [0.5, 0.75]]))
    draws = np.stack([pool.draw(np.random.default_rng(s), (50, 4)) for s in range(200)])
    assert draws.shape == (200, 50, 4, 2)
    assert (draws == draws[:, :1]).all()  # every env of a trial gets the same sequence
    assert (draws[..., 1] >= 0.5).all() and (draws[..., 1] <= 0.75).all()
    # Uniform in the box, not the elites' (all-zero) measures.
    assert abs(draws[:, 0, :, 0].mean() - 0.5) < 0.05 and draws[:, 0, :, 0].std() > 0.25
    text = ConditionPool("text", labels=["a", "b", "c"], protocol="paper")
    t = text.draw(np.random.default_rng(0), (5, 4))
    assert (t == t[:1]).all() and set(t.ravel()) <= {"a", "b", "c"}

    # Trial 0: mean length 825 > 800 although one env failed; trial 1: mean 775, though 3 of 4 envs succeeded.
    lengths = np.array([[1000, 1000, 1000, 300], [1000, 1000, 1000, 100]])
    per_segment = np.minimum(np.maximum(lengths[..., None] - 250 * np.arange(4), 0), 250)
    result = CompositionResult(
        conditioning="measures", requested=np.full((2, 4, 4, 2), 0.5),
        segment_measures=np.full((2, 4, 4, 2), 0.5), segment_lengths=per_segment,
        segment_returns=np.ones((2, 4, 4)), nonfinite=np.zeros((2, 4), bool), segment_length=250,
        success_fraction=0.8, protocol="paper",
    )
    np.testing.assert_array_equal(result.mean_length_per_trial, [825.0, 775.0])
    assert result.success_rate_per_trial.tolist() == [1.0, 0.0]
    archive_view = dataclasses.replace(result, protocol="archive")
    assert archive_view.success_rate_per_trial.tolist() == [0.75, 0.75]


def test_archive_baseline_answers_with_the_nearest_or_a_labelled_elite(tiny_models) -> None:
    from lightning_pdiff.evaluation.compose import ArchiveBaseline

    archive = load_archive(tiny_models["archive"])
    baseline = ArchiveBaseline(archive)
    target = np.asarray(archive.measures[[3, 0, 5]]) + 1e-4
    out = baseline.generate(measures=target)
    np.testing.assert_array_equal(out.params.numpy(), np.asarray(archive.params)[[3, 0, 5]])
    np.testing.assert_array_equal(out.obs_var.numpy(), np.asarray(archive.obs_var)[[3, 0, 5]])
    label = archive.labels[2]
    rows = baseline.rows_for(texts=[label] * 8, seed=1)
    assert all(archive.labels[r] == label for r in rows)
    with pytest.raises(ValueError, match="no archive elite has the label"):
        baseline.generate(texts=["not a label of this archive"])


def test_paper_protocol_with_the_archive_baseline(tiny_models, tmp_path) -> None:
    out = tmp_path / "paper"
    assert _compose("--checkpoint", str(tiny_models["ldm"]), "--out", str(out), "--protocol", "paper",
                    "--with-baseline", *TINY_RUN) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["protocol"] == "paper" and "uniform in the measure box" in report["conditions"]
    # A paper-protocol trial either succeeds or not; the rate is the share of trials.
    assert all(r in (0.0, 1.0) for r in report["success_rate_per_trial"])
    assert [r == 1.0 for r in report["success_rate_per_trial"]] == [
        m > 0.8 * 50 for m in report["mean_length_per_trial"]]
    base = report["archive_baseline"]
    assert len(base["mean_length_per_trial"]) == 2 and base["answers"] == "nearest elite in measure space"
    assert 1 <= base["mean_episode_length"] <= 50


def test_compose_help_names_the_paper_protocol_and_the_baseline(capsys) -> None:
    assert main(["evaluate", "compose", "--help"]) == 0
    text = capsys.readouterr().out
    assert "--protocol" in text and "{archive,paper}" in text and "--with-baseline" in text


def test_labels_file_replaces_the_archives_labels(tiny_models, tmp_path) -> None:
    """--labels (e.g. from `pdiff archive label`) is the label set composition draws from."""
    labels = tmp_path / "labels.json"
    labels.write_text(json.dumps({str(i): ("hop in place" if i % 2 else "walk forward slowly") for i in range(30)}))
    out = tmp_path / "out"
    assert _compose("--checkpoint", str(tiny_models["ldm_text"]), "--labels", str(labels), "--out", str(out),
                    "--label-exclude", "hop", *TINY_RUN) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["labels"] == ["walk forward slowly"]


def test_text_via_measures_composes_labels_with_a_measure_model(tiny_models, tmp_path) -> None:
    """--text-via-measures: the measure LDM answers each requested label through the archive's label prior."""
    labels = tmp_path / "labels.json"
    labels.write_text(json.dumps({str(i): ("hop in place" if i % 2 else "walk forward slowly") for i in range(30)}))
    out = tmp_path / "out"
    assert _compose("--checkpoint", str(tiny_models["ldm"]), "--labels", str(labels), "--text-via-measures",
                    "--out", str(out), "--with-baseline", *TINY_RUN) == 0
    report = json.loads((out / "report.json").read_text())
    _check_common(report, out)
    assert report["conditioning"] == "text" and report["text_via_measures"] is True
    assert report["labels"] == ["hop in place", "walk forward slowly"]
    assert report["archive_baseline"]["answers"] == "an elite with the label"
