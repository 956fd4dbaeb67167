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


class Identity:
    """A "model" that returns the elites themselves."""

    def rollout_policies(self, elites, seed):
        return elites["params"], elites["obs_mean"], elites["obs_var"]


def test_the_originals_reconstruct_themselves_exactly(tiny_models):
    archive = load_archive(tiny_models["archive"])
    report, results = reconstruction_report(Identity(), archive, seeds=(0,), settings=SETTINGS, show_progress=False)
    # Same policies, same reset keys, same compiled batch shape: every ratio is exactly 1.
    assert report["qd_ratio"] == report["coverage_ratio"] == report["reward_ratio"] == 1.0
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
    params, mean, var = full.rollout_policies(batch)
    # N - 1 components span the centred data of N elites: reconstruction is exact up to float32 rounding.
    torch.testing.assert_close(params, batch["params"], atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(var, batch["obs_var"], atol=1e-4, rtol=1e-4)
    assert full.explained_variance_ratio == pytest.approx(1.0)
    small = PCABaseline(archive, components=2)
    err_small = (small.rollout_policies(batch)[0] - batch["params"]).pow(2).mean()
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
