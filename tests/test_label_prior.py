"""Text through measures (:mod:`lightning_pdiff.models.ldm.label_prior`): the label prior draws only measures of
elites carrying the label, and the generator is exactly the measure LDM on those measures. No rollouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lightning_pdiff.archive import load_archive
from lightning_pdiff.models.ldm.label_prior import LabelMeasurePrior, TextViaMeasures
from lightning_pdiff.models.loading import load_model

LABELS = ["walk fast", "hop", "walk fast", "stand", "hop", "walk fast"]
MEASURES = np.array([[0.1, 0.2], [0.5, 0.5], [0.3, 0.4], [0.9, 0.9], [0.6, 0.4], [0.2, 0.1]], dtype=np.float32)


def test_the_prior_draws_the_measures_of_elites_with_the_label_and_every_one_of_them() -> None:
    prior = LabelMeasurePrior(LABELS, MEASURES)
    assert prior.labels == ["hop", "stand", "walk fast"]
    drawn = prior.sample(["walk fast"] * 200, seed=0)
    walkers = {tuple(MEASURES[i]) for i in (0, 2, 5)}
    assert {tuple(row) for row in drawn} == walkers  # all three, and nothing else
    np.testing.assert_array_equal(prior.sample(["stand", "hop"], seed=1)[0], MEASURES[3])
    np.testing.assert_array_equal(prior.sample(LABELS, seed=4), prior.sample(LABELS, seed=4))


def test_the_prior_refuses_a_label_no_elite_carries_and_bad_inputs() -> None:
    prior = LabelMeasurePrior(LABELS, MEASURES)
    with pytest.raises(ValueError, match="'run backwards'.*3 labels"):
        prior.sample(["hop", "run backwards"])
    with pytest.raises(ValueError, match="6 labels for measures of shape"):
        LabelMeasurePrior(LABELS, MEASURES[:5])
    bad = MEASURES.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        LabelMeasurePrior(LABELS, bad)


def test_text_via_measures_is_the_measure_ldm_on_the_priors_draws(tiny_models) -> None:
    archive = load_archive(tiny_models["archive"])
    model = load_model(tiny_models["ldm"]).model
    prior = LabelMeasurePrior(archive.labels, archive.measures)
    gen = TextViaMeasures(model, prior)
    texts = [archive.labels[i] for i in (0, 3, 7, 0)]
    out = gen.generate(texts=texts, num_steps=5, seed=11)
    direct = model.generate(measures=torch.from_numpy(prior.sample(texts, seed=11)), num_steps=5, seed=11)
    torch.testing.assert_close(out.params, direct.params)
    torch.testing.assert_close(out.obs_var, direct.obs_var)
    # make_policies (what reconstruct calls) reads the elites' labels.
    params, _, _ = gen.make_policies({"label": texts}, seed=11, num_steps=5)
    torch.testing.assert_close(params, out.params)
    with pytest.raises(ValueError, match="labels"):
        gen.make_policies({"measures": torch.zeros(2, 2)}, seed=0)
    with pytest.raises(ValueError, match="texts only"):
        gen.generate(measures=torch.zeros(2, 2))


def test_text_via_measures_needs_a_measure_model(tiny_models) -> None:
    archive = load_archive(tiny_models["archive"])
    text_model = load_model(tiny_models["ldm_text"]).model
    with pytest.raises(ValueError, match="measure-conditioned"):
        TextViaMeasures(text_model, LabelMeasurePrior(archive.labels, archive.measures))
    three = LabelMeasurePrior(archive.labels, np.zeros((len(archive), 3), dtype=np.float32))
    with pytest.raises(ValueError, match="3 measures"):
        TextViaMeasures(load_model(tiny_models["ldm"]).model, three)
