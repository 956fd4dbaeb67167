"""The shipped walker2d archive is real: its elites replay to their stored objectives and measures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lightning_pdiff.archive import load_archive

SHIPPED = Path(__file__).resolve().parents[1] / "data" / "walker2d_me_25x25.safetensors"

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def shipped():
    return load_archive(SHIPPED)


def test_shipped_archive_facts(shipped):
    assert SHIPPED.stat().st_size < 25 * 2**20
    assert shipped.params.dtype == np.float32  # stored as float16, restored to float32
    assert (shipped.env.name, shipped.env.backend, shipped.env.episode_length) == ("walker2d", "spring", 250)
    assert shipped.metadata["generator_config"]["episodes"] == 4
    assert len(shipped) > 300 and shipped.coverage > 0.5


def test_elites_replay_to_their_stored_results_in_any_batch_position(shipped):
    """Same compiled batch shape as the generator (64): every position reproduces the stored values.

    Measured on all 366 elites: bit-identical with batch 64 in archive order (generation evaluated them in other
    orders and batches). A *different* compiled shape (batch 16) changes results at float precision, which the
    chaotic dynamics amplify to up to 3% of return (60% of elites move by more than 1e-3): compare like with
    like, in one evaluator, as the callbacks and reconstruction do.
    """
    from lightning_pdiff.evaluation.evaluator import Evaluator

    batch = shipped.metadata["generator_config"]["batch_size"]
    rows = np.linspace(0, len(shipped) - 1, batch).astype(int)
    sub = shipped.select(rows)
    ev = Evaluator("walker2d", sub.spec, num_policies=batch, num_episodes=4, episode_length=250)
    seeds = sub.extras["eval_seed"]
    res = ev.evaluate(sub.params, sub.obs_mean, sub.obs_var, seed=seeds)
    np.testing.assert_allclose(res.objectives, sub.objectives, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(res.measures, sub.measures, atol=1e-5)
    rev = slice(None, None, -1)
    flipped = ev.evaluate(sub.params[rev].copy(), sub.obs_mean[rev].copy(), sub.obs_var[rev].copy(),
                          seed=seeds[rev].copy())
    np.testing.assert_allclose(flipped.objectives[rev], sub.objectives, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(flipped.measures[rev], sub.measures, atol=1e-5)
