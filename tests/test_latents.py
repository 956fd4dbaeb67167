"""`pdiff evaluate latents`: the latent recall of a measure-conditioned LDM."""

from __future__ import annotations

import json

import pytest
import torch

from lightning_pdiff.archive import load_archive
from lightning_pdiff.cli.main import main
from lightning_pdiff.evaluation.latents import archive_latents, latent_recall, recall_statistics
from lightning_pdiff.models.loading import load_generator


def test_recall_statistics_by_hand():
    own = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 3.0]])
    # Exact samples: full recall, no error.
    exact = recall_statistics(own.clone(), own)
    assert exact["recall"] == 1.0 and exact["median_relative_error"] == 0.0
    # Row 0 sampled on elite 1's latent, the others slightly off their own.
    sampled = torch.tensor([[1.0, 0.0], [1.2, 0.0], [0.0, 2.0]])
    r = recall_statistics(sampled, own)
    assert r["recall"] == pytest.approx(2 / 3)
    # Relative errors: 1/1 (gap of elite 0: 1), 0.2/1, 1/3 (gap of elite 2: 3) -> median 1/3.
    assert r["median_relative_error"] == pytest.approx(1 / 3)
    assert r["median_neighbour_gap"] == pytest.approx(1.0) and r["num_elites"] == 3
    with pytest.raises(ValueError, match="N >= 2"):
        recall_statistics(own[:1], own[:1])


def test_latent_recall_of_a_model_that_returns_each_elites_own_latent(tiny_models, monkeypatch):
    loaded = load_generator(tiny_models["ldm"])
    archive = load_archive(str(tiny_models["archive"]))
    own = archive_latents(loaded.model, archive).reshape(len(archive), *loaded.model.latent_shape)
    # A perfect generator: each elite's measures give that elite's own latent.
    monkeypatch.setattr(loaded.model, "sample_latents", lambda measures, **kw: own[: len(measures)])
    assert latent_recall(loaded.model, archive)["recall"] == 1.0
    # One that swaps every elite's latent for its neighbour's in the file.
    monkeypatch.setattr(loaded.model, "sample_latents", lambda measures, **kw: own.roll(1, 0))
    assert latent_recall(loaded.model, archive)["recall"] == 0.0


def test_cli_reports_json_and_refuses_text_models(tiny_models, capsys):
    assert main(["evaluate", "latents", "--checkpoint", str(tiny_models["ldm"]), "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["num_elites"] == 30 and 0.0 <= report["recall"] <= 1.0 and report["median_relative_error"] > 0
    assert main(["evaluate", "latents", "--checkpoint", str(tiny_models["ldm_text"])]) == 2
    assert "measure-conditioned" in capsys.readouterr().err
    assert main(["evaluate", "latents", "--checkpoint", str(tiny_models["vae"])]) == 2


def test_cli_sampling_options_reach_the_sampler(tiny_models, capsys, sampler_calls):
    argv = ["evaluate", "latents", "--checkpoint", str(tiny_models["ldm"]), "--json"]
    assert main([*argv, "--num-steps", "3", "--sampler", "ddim"]) == 0
    assert sampler_calls == [(3, "ddim")]
    sampler_calls.clear()
    assert main(argv) == 0  # the model's own settings (the tiny LDM: 10 DPM-Solver steps)
    assert sampler_calls == [(10, "dpm_solver")]
    capsys.readouterr()
    assert main([*argv, "--num-steps", "0"]) == 2
    assert "--num-steps must be positive" in capsys.readouterr().err
