"""``pdiff evaluate reconstruct`` / ``baseline`` end to end on tiny trained models, the reconstruction protocol's
invariants, the PCA baseline, and clear errors for bad checkpoints and archives."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import EVAL_ROLLOUT_ARGS
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from lightning_pdiff.archive import load_archive
from lightning_pdiff.cli.main import main
from lightning_pdiff.evaluation.baselines import PCABaseline
from lightning_pdiff.evaluation.fidelity import RolloutSettings, reconstruction_report
from lightning_pdiff.models.loading import CheckpointError, load_model

REPORT_KEYS = (
    "qd_score", "coverage", "original_qd_score", "original_coverage", "qd_ratio", "coverage_ratio",
    "mean_error_in_measure", "reward_ratio", "compression_ratio", "noise_floor_coverage_ratio",
    "noise_floor_qd_ratio", "measure_js_divergence",
)
#: The shape conftest.EVAL_ROLLOUT_ARGS compiles.
SETTINGS = RolloutSettings(num_episodes=2, episode_length=50, chunk_size=4)


def _run(*argv: str) -> int:
    return main(list(argv))


def _report(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())


def _label_file(archive: Path, folder: Path) -> Path:
    """``pdiff archive label`` of the tiny archive (2 episodes): the labels JSON and its thresholds beside it."""
    labels = folder / "labels.json"
    assert _run("archive", "label", str(archive), "--out", str(labels), "--episodes", "2") == 0
    return labels


class Identity:
    """A "model" that returns the elites themselves."""

    def make_policies(self, elites, seed):
        return elites["params"], elites["obs_mean"], elites["obs_var"]


def test_the_originals_reconstruct_themselves_exactly(tiny_models):
    archive = load_archive(tiny_models["archive"])
    report, results = reconstruction_report(Identity(), archive, seeds=(0,), settings=SETTINGS, show_progress=False)
    # Same policies, same reset keys, same compiled batch shape: every ratio is exactly 1.
    assert report["qd_ratio"] == report["coverage_ratio"] == report["reward_ratio"] == report["cell_hit_rate"] == 1.0
    assert report["mean_error_in_measure"] == report["original_mean_error_in_measure"]
    assert report["measure_js_divergence"] == 0.0
    r = results[0]
    np.testing.assert_array_equal(r.generated.elite_rows, r.original.elite_rows)
    # The noise floor uses other keys: it is a different evaluation of the same policies.
    assert report["noise_floor_coverage_ratio"] > 0


def test_reconstruct_measure_ldm_end_to_end(tiny_models, tmp_path, capsys):
    out = tmp_path / "ldm"
    assert _run("evaluate", "reconstruct", "--checkpoint", str(tiny_models["ldm"]), "--out", str(out), "--seeds", "0",
                "1", "--num-steps", "5", "--quiet", *EVAL_ROLLOUT_ARGS) == 0
    report = _report(out)
    for key in REPORT_KEYS:
        assert np.isfinite(report[key]), key
        if key != "compression_ratio":  # a property of the model, not of a seed
            assert np.isfinite(report[f"{key}_std"]), key
    assert [s["seed"] for s in report["per_seed"]] == [0, 1]
    for key in ("qd_ratio", "coverage_ratio", "reward_ratio"):
        values = [s[key] for s in report["per_seed"]]
        assert report[key] == pytest.approx(np.mean(values)) and report[f"{key}_std"] == pytest.approx(np.std(values))
    for s in report["per_seed"]:
        assert s["coverage"] == pytest.approx(s["coverage_ratio"] * s["original_coverage"])
    assert 0 < report["original_coverage"] <= 30 / 100
    assert report["model"] == "ldm" and report["conditioning"] == "measures"
    assert report["num_episodes"] == 2 and report["episode_length"] == 50 and report["num_elites"] == 30
    assert report["archive"] == str(tiny_models["archive"])  # taken from the checkpoint
    # Compression: the archive's parameters over the decoder's and diffusion model's.
    assert report["compression_ratio"] == pytest.approx(report["archive_parameters"] / report["model_parameters"])
    assert report["archive_parameters"] == 30 * load_archive(tiny_models["archive"]).spec.num_params
    for png in ("cdf.png", "heatmaps.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    events = EventAccumulator(str(next((out / "tensorboard").glob("events.*"))))
    events.Reload()
    assert events.Scalars("reconstruct/qd_ratio")[0].value == pytest.approx(report["qd_ratio"], rel=1e-6)
    assert {"reconstruct/cdf", "reconstruct/heatmaps"} <= set(events.Tags()["images"])
    assert "coverage_ratio" in capsys.readouterr().out


def test_reconstruct_vae_and_text_ldm(tiny_models, tmp_path):
    for name in ("vae", "ldm_text"):
        out = tmp_path / name
        assert _run("evaluate", "reconstruct", "--checkpoint", str(tiny_models[name]), "--out", str(out),
                    "--num-steps", "5", "--no-tensorboard", "--quiet", *EVAL_ROLLOUT_ARGS) == 0
        report = _report(out)
        assert all(np.isfinite(report[k]) for k in REPORT_KEYS)
        assert not (out / "tensorboard").exists()
    assert _report(tmp_path / "ldm_text")["conditioning"] == "text"
    assert "compression_ratio_without_text_encoder" in _report(tmp_path / "ldm_text")
    assert _report(tmp_path / "vae")["model"] == "vae"


def test_pca_baseline_round_trip_and_report(tiny_models, tmp_path):
    archive = load_archive(tiny_models["archive"])
    full = PCABaseline(archive, components=len(archive) - 1)
    batch = {k: torch.from_numpy(np.asarray(v, np.float32)) for k, v in
             (("params", archive.params), ("obs_mean", archive.obs_mean), ("obs_var", archive.obs_var))}
    params, mean, var = full.make_policies(batch)
    # N - 1 components span the centred data of N elites: reconstruction is exact up to float32 rounding.
    torch.testing.assert_close(params, batch["params"], atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(var, batch["obs_var"], atol=1e-4, rtol=1e-4)
    assert full.explained_variance_ratio == pytest.approx(1.0)
    small = PCABaseline(archive, components=2)
    err_small = (small.make_policies(batch)[0] - batch["params"]).pow(2).mean()
    assert small.explained_variance_ratio < 1.0 and err_small > 1e3 * (params - batch["params"]).pow(2).mean()

    out = tmp_path / "pca"
    assert _run("evaluate", "baseline", "--archive", str(tiny_models["archive"]), "--method", "pca",
                "--components", "4", "--out", str(out), "--quiet", "--no-tensorboard", *EVAL_ROLLOUT_ARGS) == 0
    report = _report(out)
    assert all(np.isfinite(report[k]) for k in REPORT_KEYS)
    assert report["model"] == "pca4" and report["components"] == 4
    # Basis (k + 1) x D plus a k-number code per elite, D = P + 2 * obs.
    d = archive.spec.num_params + 2 * archive.spec.obs_dim
    assert report["model_parameters"] == 5 * d + 30 * 4


def test_bad_inputs_give_clear_errors_and_nothing_is_overwritten(tiny_models, tmp_path, capsys):
    out = tmp_path / "o"
    common = ("--out", str(out), "--quiet", *EVAL_ROLLOUT_ARGS)
    missing = tmp_path / "nope.ckpt"
    assert _run("evaluate", "reconstruct", "--checkpoint", str(missing), *common) == 2
    assert f"{missing}: no such checkpoint" in capsys.readouterr().err
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"not a checkpoint at all")
    assert _run("evaluate", "reconstruct", "--checkpoint", str(garbage), *common) == 2
    assert f"{garbage}: not a readable PyTorch checkpoint" in capsys.readouterr().err
    assert _run("evaluate", "reconstruct", "--checkpoint", str(tiny_models["vae"]), "--archive",
                str(tmp_path / "missing.safetensors"), *common) == 2
    assert "missing.safetensors" in capsys.readouterr().err
    assert _run("evaluate", "baseline", "--archive", str(tiny_models["archive"]), "--components", "30",
                *common) == 2
    assert "components must be in [1, 29]" in capsys.readouterr().err
    assert not out.exists()

    out.mkdir()
    (out / "report.json").write_text("keep me")
    assert _run("evaluate", "baseline", "--archive", str(tiny_models["archive"]), "--components", "4", *common) == 2
    assert "already exists" in capsys.readouterr().err and (out / "report.json").read_text() == "keep me"


class Payload:
    """An arbitrary object: unpickling it would mean importing and running code named by the file."""


def test_load_model_refuses_unsafe_foreign_and_diverged_checkpoints(tiny_models, tmp_path):
    ckpt = torch.load(tiny_models["vae"], map_location="cpu", weights_only=True)
    unsafe = tmp_path / "unsafe.ckpt"
    torch.save({**ckpt, "extra": Payload()}, unsafe)
    with pytest.raises(CheckpointError, match="not unpickled"):
        load_model(unsafe)

    foreign = tmp_path / "foreign.ckpt"
    torch.save({**ckpt, "hyper_parameters": {**ckpt["hyper_parameters"], "_class_path": "os.system"}}, foreign)
    with pytest.raises(CheckpointError, match="os.system, which is not a lightning_pdiff model"):
        load_model(foreign)

    nan = tmp_path / "nan.ckpt"
    state = dict(ckpt["state_dict"])
    name = next(k for k, v in state.items() if v.is_floating_point() and v.numel() > 1)
    state[name] = state[name].clone()
    state[name][0] = float("nan")
    torch.save({**ckpt, "state_dict": state}, nan)
    with pytest.raises(CheckpointError, match=f"weight {name} has 1 non-finite"):
        load_model(nan)

    loaded = load_model(tiny_models["ldm"])
    assert loaded.kind == "ldm" and loaded.conditioning == "measures"
    assert loaded.archive_path == str(tiny_models["archive"]) and not loaded.model.training


def test_the_rollout_cache_skips_the_archives_own_passes_and_changes_nothing(tiny_models, tmp_path, monkeypatch):
    from lightning_pdiff.evaluation import fidelity
    from lightning_pdiff.evaluation.rollout_cache import RolloutCache

    archive = load_archive(tiny_models["archive"])
    calls = []
    real = fidelity.evaluate_policies
    monkeypatch.setattr(fidelity, "evaluate_policies", lambda *a, **k: calls.append(a[-1]) or real(*a, **k))
    cache = RolloutCache(tmp_path / "cache")
    first, _ = reconstruction_report(Identity(), archive, (0, 1), SETTINGS, show_progress=False, cache=cache)
    assert len(calls) == 6 and len(list((tmp_path / "cache").glob("*.npz"))) == 4  # originals + noise, 2 seeds
    calls.clear()
    second, _ = reconstruction_report(Identity(), archive, (0, 1), SETTINGS, show_progress=False, cache=cache)
    assert calls == [0, 1]  # only the model's policies were rolled out
    assert second["per_seed"] == first["per_seed"]
    # A damaged entry is a miss (rolled out again and rewritten), never an error or a wrong result.
    for f in (tmp_path / "cache").glob("*.npz"):
        f.write_bytes(b"not an npz")
    calls.clear()
    third, _ = reconstruction_report(Identity(), archive, (0,), SETTINGS, show_progress=False, cache=cache)
    assert len(calls) == 3 and third["per_seed"][0] == first["per_seed"][0]
    # Other policies (a changed archive) are other keys.
    other = load_archive(tiny_models["archive"])
    other.params = np.array(other.params)
    other.params[0] += 0.5
    calls.clear()
    reconstruction_report(Identity(), other, (0,), SETTINGS, show_progress=False, cache=cache)
    assert len(calls) == 3


@pytest.mark.parametrize("kind", ["vae", "ldm"])
def test_the_rollout_callback_logs_what_the_reconstruction_report_gives_on_its_subset(tiny_models, kind):
    """Training-time and offline scoring are one path: RolloutEvaluation in ``validate`` logs exactly the report's
    numbers for the callback's CVT subset, model and seed (the LDM samples with that seed too)."""
    import lightning as L

    from lightning_pdiff.archive import cvt_subset
    from lightning_pdiff.callbacks import RolloutEvaluation
    from lightning_pdiff.cli.reconstruct import GeneratorSource
    from lightning_pdiff.data import LatentDataModule, PolicyDataModule
    from lightning_pdiff.models.protocols import PolicySource

    model = load_model(tiny_models[kind]).model
    assert isinstance(model, PolicySource)
    data = (PolicyDataModule if kind == "vae" else LatentDataModule)(str(tiny_models["archive"]), batch_size=8)
    seed = 3
    # The shape of SETTINGS: 4 policies per compiled chunk, 2 episodes of 50 steps.
    callback = RolloutEvaluation(every_n_epochs=1, n_regions=4, num_episodes=2, episode_length=50, seed=seed,
                                 slice_size=4, log_figures=False)
    trainer = L.Trainer(accelerator="cpu", devices=1, logger=False, callbacks=[callback], enable_progress_bar=False,
                        enable_model_summary=False, limit_val_batches=1)
    trainer.validate(model, datamodule=data, verbose=False)
    computed = callback.last_metrics
    logged = {k.removeprefix("rollout/"): float(v) for k, v in trainer.callback_metrics.items()
              if k.startswith("rollout/")}

    archive = load_archive(tiny_models["archive"])
    subset = archive.select(cvt_subset(archive, 4, seed=0))
    source = model if kind == "vae" else GeneratorSource(model, None, None)  # the model's own sampling defaults
    report, _ = reconstruction_report(source, subset, seeds=(seed,), settings=SETTINGS, show_progress=False)
    offline = report["per_seed"][0]

    expected = {"reward_ratio", "measure_js_divergence", "mean_error_in_measure", "qd_score", "original_qd_score",
                "qd_ratio", "coverage", "coverage_ratio", "cell_hit_rate", "nonfinite_policies"}
    assert expected <= set(computed) <= set(offline)
    assert set(logged) == set(computed)
    for name, value in computed.items():
        assert value == offline[name], name
        assert logged[name] == float(np.float32(value)), name
    assert np.isfinite(list(computed.values())).all()
    # A later evaluation reuses the originals' rollouts instead of repeating them, and scores the same.
    again, _ = callback.evaluate(trainer, model)
    assert again == computed


class ToyEvaluator:
    """Stands in for the Brax evaluator: a policy's "return" is the sum of its parameters, its measures the first
    two, and it records which policies each call received."""

    chunk_size, measure_dim = 3, 2

    def __init__(self):
        self.calls = []

    def evaluate(self, params, obs_mean, obs_var, seed=0):
        import types

        p = params.double().numpy()
        self.calls.append(p[:, 0].copy())
        obj = p.sum(1) + seed
        return types.SimpleNamespace(objectives=obj, measures=p[:, :2], episode_lengths=np.full((len(p), 2), 5),
                                     nonfinite=~np.isfinite(obj))


def test_rollouts_shared_across_ranks_equal_one_process():
    from lightning_pdiff.evaluation.fidelity import evaluate_policies

    params = torch.arange(20.0).reshape(10, 2)
    params[4, 1] = float("nan")  # a blown-up policy
    obs = torch.ones(10, 1)
    single = evaluate_policies(ToyEvaluator(), params, obs, obs, 7)
    assert np.isnan(single.objectives[4]) and np.isnan(single.measures[4]).all() and single.nonfinite.sum() == 1

    # Three ranks: each rolls out its share and contributes zeros elsewhere; the all-reduce sums the buffers.
    buffers, evaluators = [], [ToyEvaluator() for _ in range(3)]
    for rank, ev in enumerate(evaluators):
        evaluate_policies(ev, params, obs, obs, 7, rank=rank, world_size=3,
                          sum_across_ranks=lambda t: buffers.append(t.clone()) or t)
    total = sum(buffers)
    shared = evaluate_policies(ToyEvaluator(), params, obs, obs, 7, rank=0, world_size=3,
                               sum_across_ranks=lambda t: total)
    for name in ("objectives", "lengths", "measures", "nonfinite"):
        np.testing.assert_array_equal(getattr(shared, name), getattr(single, name))
    # Slice j of the chunk size went to rank j % 3, in one call per rank: every policy was rolled out once.
    firsts = [np.concatenate(ev.calls) for ev in evaluators]
    np.testing.assert_array_equal(firsts[0], [0, 2, 4, 18])
    np.testing.assert_array_equal(firsts[1], [6, 8, 10])
    np.testing.assert_array_equal(firsts[2], [12, 14, 16])


def test_text_reconstruct_reports_label_accuracy_beside_the_archives_own(tiny_models, tmp_path, capsys):
    labels = _label_file(tiny_models["archive"], tmp_path)
    out = tmp_path / "text"
    assert _run("evaluate", "reconstruct", "--checkpoint", str(tiny_models["ldm_text"]), "--out", str(out),
                "--labels", str(labels), "--label-episodes", "2", "--num-steps", "5", "--no-tensorboard", "--quiet",
                *EVAL_ROLLOUT_ARGS) == 0
    report = _report(out)
    for key in ("label_accuracy", "noise_floor_label_accuracy"):
        assert 0.0 <= report[key] <= 1.0
        per = report[f"{key}_per_label"]
        assert sum(v["count"] for v in per.values()) == 30
        # The overall figure is the count-weighted mean of the per-label ones.
        assert report[key] == pytest.approx(sum(v["accuracy"] * v["count"] for v in per.values()) / 30)
    assert report["label_episodes"] == 2
    assert "label_accuracy" in capsys.readouterr().out


def test_a_vae_reports_label_accuracy_too_the_ceiling_of_its_text_model(tiny_models, tmp_path):
    labels = _label_file(tiny_models["archive"], tmp_path)
    out = tmp_path / "vae"
    assert _run("evaluate", "reconstruct", "--checkpoint", str(tiny_models["vae"]), "--out", str(out),
                "--labels", str(labels), "--label-episodes", "2", "--no-tensorboard", "--quiet",
                *EVAL_ROLLOUT_ARGS) == 0
    report = _report(out)
    assert report["model"] == "vae" and report["label_episodes"] == 2
    assert sum(v["count"] for v in report["label_accuracy_per_label"].values()) == 30
    assert 0.0 <= report["label_accuracy"] <= 1.0 and 0.0 <= report["noise_floor_label_accuracy"] <= 1.0
    # Without --labels a VAE's report has no label accuracy.
    plain = tmp_path / "plain"
    assert _run("evaluate", "reconstruct", "--checkpoint", str(tiny_models["vae"]), "--out", str(plain),
                "--no-tensorboard", "--quiet", *EVAL_ROLLOUT_ARGS) == 0
    assert "label_accuracy" not in _report(plain)


def test_label_accuracy_refuses_labels_it_cannot_score_before_any_rollout(tiny_models, tmp_path, capsys):
    hand = tmp_path / "hand.json"
    hand.write_text(json.dumps({str(i): "dance the tango" for i in range(30)}))
    out = tmp_path / "text"
    assert _run("evaluate", "reconstruct", "--checkpoint", str(tiny_models["ldm_text"]), "--out", str(out),
                "--labels", str(hand), "--quiet", *EVAL_ROLLOUT_ARGS) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(hand) in err[0] and "never writes" in err[0]
    assert not (out / "report.json").exists()


def test_cell_hit_rate_counts_policies_landing_in_their_originals_cell():
    from lightning_pdiff.archive import GridSpec
    from lightning_pdiff.evaluation.fidelity import Rollouts, cell_hit_rate

    grid = GridSpec((10, 10), (0.0, 0.0), (1.0, 1.0))
    archive = type("A", (), {"grid": grid})()
    orig_m = np.array([[0.05, 0.05], [0.55, 0.55], [0.95, 0.15], [0.35, 0.75]])
    # Elite 0 stays in its cell, elite 1 moves one cell (toward the centre of nothing in particular), elite 2 stays,
    # elite 3's policy is non-finite: 2 hits of 4.
    gen_m = np.array([[0.06, 0.09], [0.45, 0.55], [0.91, 0.12], [np.nan, np.nan]])

    def rollouts(m, bad):
        return Rollouts(np.zeros(4), np.zeros(4), m, np.array(bad))

    got = cell_hit_rate(archive, rollouts(orig_m, [False] * 4), rollouts(gen_m, [False, False, False, True]))
    assert got == 0.5


def test_text_via_measures_reconstructs_from_labels_and_scores_them(tiny_models, tmp_path, capsys):
    """--text-via-measures: a measure LDM conditioned on each elite's label through the archive's label prior."""
    labels = _label_file(tiny_models["archive"], tmp_path)
    out = tmp_path / "via"
    assert _run("evaluate", "reconstruct", "--checkpoint", str(tiny_models["ldm"]), "--out", str(out),
                "--labels", str(labels), "--text-via-measures", "--label-episodes", "2", "--num-steps", "5",
                "--no-tensorboard", "--quiet", *EVAL_ROLLOUT_ARGS) == 0
    report = _report(out)
    assert report["model"] == "ldm" and report["conditioning"] == "text_via_measures"
    assert sum(v["count"] for v in report["label_accuracy_per_label"].values()) == 30
    assert 0.0 <= report["label_accuracy"] <= 1.0 and 0.0 < report["coverage_ratio"]
    capsys.readouterr()
    # Refused, one line each, before any rollout: without labels, and for a model that is not a measure LDM.
    for checkpoint, extra, expected in (
        (tiny_models["ldm"], (), "needs --labels"),
        (tiny_models["vae"], ("--labels", str(labels)), "this is a VAE"),
        (tiny_models["ldm_text"], ("--labels", str(labels)), "this is a text-conditioned LDM"),
    ):
        refused = tmp_path / f"refused_{checkpoint.stem}"
        assert _run("evaluate", "reconstruct", "--checkpoint", str(checkpoint), "--out", str(refused),
                    "--text-via-measures", *extra, "--quiet", *EVAL_ROLLOUT_ARGS) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expected in err[0], err
        assert not refused.exists() or not (refused / "report.json").exists()


@pytest.mark.long
def test_two_rollout_devices_give_the_one_device_report(tiny_models, tmp_path):
    """``--devices 2`` (a fresh process with two JAX CPU devices, two chunks rolled out at once) writes the report
    ``--devices 1`` writes in this one-device process, figure for figure: without --chunk-size, the chunk stays
    the one a single device chooses."""
    import os
    import subprocess
    import sys

    common = ["evaluate", "reconstruct", "--checkpoint", str(tiny_models["ldm"]), "--seeds", "0", "--no-tensorboard",
              "--quiet", "--no-rollout-cache", "--episodes", "2", "--episode-length", "50"]
    assert _run(*common, "--out", str(tmp_path / "one"), "--devices", "1") == 0
    proc = subprocess.run([sys.executable, "-m", "lightning_pdiff.cli.main", *common, "--out", str(tmp_path / "two"),
                           "--devices", "2"], capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    one, two = _report(tmp_path / "one"), _report(tmp_path / "two")
    for key in REPORT_KEYS:
        assert one[key] == two[key], key
