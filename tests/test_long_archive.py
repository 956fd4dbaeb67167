"""The shipped 1000-step walker2d archive (CMA-MAE, 50x50): what it promises, and that its elites replay."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lightning_pdiff.archive import load_archive

LONG = Path(__file__).resolve().parents[1] / "data" / "walker2d_cma_50x50_t1000.safetensors"

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def long_archive():
    return load_archive(LONG)


def test_long_archive_facts(long_archive):
    a = long_archive
    assert LONG.stat().st_size < 64 * 2**20
    assert (a.env.name, a.env.backend, a.env.episode_length) == ("walker2d", "spring", 1000)
    assert len(a) >= 1000 and a.grid.dims == (50, 50)
    assert a.metadata["generator_config"]["episodes"] >= 2
    assert a.metadata["generator_config"]["algorithm"] == "cma_mae"
    assert a.alive_at_end >= 0.7
    assert a.metadata["platform"]["packages"]["brax"]
    history = a.metadata["history"]
    assert history[-1]["evaluations"] == a.metadata["generator_state"]["evaluations"]


def test_long_archive_elites_replay_with_their_stored_seeds(long_archive):
    """64 elites (the generator's compiled batch) across the archive: equal to the stored objectives and
    measures on the platform that made it; elsewhere within the 1000-step tolerance, which is statistical (median
    and 90th percentile of the return error, median measure error, share that keep their cell: see
    test_shipped_archive.OTHER_PLATFORM); and alive at step 1000."""
    from test_shipped_archive import _assert_replays

    from lightning_pdiff.evaluation.evaluator import Evaluator
    from lightning_pdiff.platform import same_platform

    a = long_archive
    cfg = a.metadata["generator_config"]
    sub = a.select(np.linspace(0, len(a) - 1, cfg["batch_size"]).astype(int))
    ev = Evaluator("walker2d", sub.spec, num_policies=cfg["batch_size"], num_episodes=cfg["episodes"],
                   episode_length=1000)
    res = ev.evaluate(sub.params, sub.obs_mean, sub.obs_var, seed=sub.extras["eval_seed"])
    _assert_replays(sub, res, exact=same_platform(a.metadata.get("platform")))
    assert np.mean(res.episode_lengths.min(axis=1) >= 1000) >= 0.7
