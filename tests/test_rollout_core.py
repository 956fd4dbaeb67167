"""One rollout core (lightning_pdiff.evaluation.rollout): every Brax rollout is a variant of one builder, compiled
into one cache; the recorded variant keeps each step's joint positions for replays."""

from __future__ import annotations

import numpy as np
import pytest

from lightning_pdiff.archive import PolicySpec
from lightning_pdiff.evaluation import rollout

SPEC = PolicySpec(17, 6, (16, 16))


def test_the_key_names_a_variant_and_only_its_options():
    assert rollout.RolloutKey("composed", "walker2d", "spring", 4, SPEC, segments=3).segments == 3
    with pytest.raises(ValueError, match="variant must be one of"):
        rollout.RolloutKey("replayed", "walker2d", "spring", 4, SPEC)
    with pytest.raises(ValueError, match="scored rollout only"):
        rollout.RolloutKey("recorded", "walker2d", "spring", 4, SPEC, stop_block=50)


def test_no_other_module_keeps_a_compile_cache_of_its_own():
    from lightning_pdiff import deploy
    from lightning_pdiff.evaluation import compose, compose_rollout, evaluator

    for module in (evaluator, compose, compose_rollout, deploy):
        assert not hasattr(module, "_COMPILED"), module.__name__
    assert evaluator.clear_compiled_rollouts is rollout.clear_compiled_rollouts


@pytest.mark.slow
def test_a_recorded_evaluation_keeps_every_step_of_each_episode():
    """The shape every replay test compiles: 1 policy per call, 1 episode of 50 steps."""
    from lightning_pdiff.evaluation.evaluator import Evaluator
    from lightning_pdiff.testing.fixtures import make_archive

    archive = make_archive(2, SPEC, seed=1, episode_length=50)
    ev = Evaluator("walker2d", SPEC, num_policies=1, num_episodes=1, episode_length=50, chunk_size=1, record=True)
    result = ev.evaluate(archive.params, archive.obs_mean, archive.obs_var, seed=0)
    nq = ev.env.brax_env.sys.mj_model.nq
    assert result.qpos.shape == (2, 1, 51, nq)
    assert np.isfinite(result.qpos).all()
    assert not np.array_equal(result.qpos[:, :, 0], result.qpos[:, :, -1]), "the robot moves"
    assert ((result.episode_lengths >= 1) & (result.episode_lengths <= 50)).all()
    assert any(k.variant == "recorded" for k, _ in rollout._COMPILED)
    with pytest.raises(ValueError, match="record or posture"):
        Evaluator("walker2d", SPEC, num_policies=1, num_episodes=1, episode_length=50, record=True, posture=True)
