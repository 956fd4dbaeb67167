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


#: Where the shipped archive's replay was checked bit for bit (it predates the generator's platform record):
#: the rollout packages and the CPU. XLA compiles for the host, so elsewhere only a tolerance holds.
SHIPPED_VERIFIED_ON = {
    "packages": {"jax": "0.10.2", "jaxlib": "0.10.2", "brax": "0.14.2", "mujoco": "4.0.1", "mujoco-mjx": "3.17.0",
                 "numpy": "2.4.6"},
    "cpu": {"model": "Intel(R) Xeon(R) Processor",
            "vector_flags": ["sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_bf16", "amx_tile"]},
}

#: Replay tolerance on another platform. Measured here with a different compiled batch shape (chunks of 16
#: instead of 64), which changes XLA's code as another CPU does: over these 64 elites the median relative return
#: error was 3.7e-6, the largest 0.22% (another machine reported 0.2%), measures moved by at most 0.0086 and
#: 89% of the elites kept their cell. The bounds leave about a factor of 10 (cells: 0.75).
OTHER_PLATFORM = dict(median_rel=1e-4, max_rel=0.02, measure_atol=0.05, cell_kept=0.75)


def _assert_replays(archive, res, exact: bool) -> None:
    if exact:
        np.testing.assert_allclose(res.objectives, archive.objectives, rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(res.measures, archive.measures, atol=1e-5)
        return
    rel = np.abs(res.objectives - archive.objectives) / np.abs(archive.objectives)
    assert np.median(rel) <= OTHER_PLATFORM["median_rel"] and rel.max() <= OTHER_PLATFORM["max_rel"], rel
    np.testing.assert_allclose(res.measures, archive.measures, atol=OTHER_PLATFORM["measure_atol"])
    kept = np.mean(archive.grid.cell_index(res.measures) == archive.grid.cell_index(archive.measures))
    assert kept >= OTHER_PLATFORM["cell_kept"], kept


def test_elites_replay_to_their_stored_results_in_any_batch_position(shipped):
    """Same compiled batch shape as the generator (64): every position reproduces the stored values.

    Measured on all 366 elites, on the platform above: bit-identical with batch 64 in archive order (generation
    evaluated them in other orders and batches). A *different* compiled shape (batch 16) changes results at
    float precision, which the chaotic dynamics amplify (see OTHER_PLATFORM): compare like with like, in one
    evaluator, as the callbacks and reconstruction do. On another platform the tolerance applies.
    """
    from lightning_pdiff.evaluation.evaluator import Evaluator
    from lightning_pdiff.platform import same_platform

    exact = same_platform(shipped.metadata.get("platform") or SHIPPED_VERIFIED_ON)
    batch = shipped.metadata["generator_config"]["batch_size"]
    rows = np.linspace(0, len(shipped) - 1, batch).astype(int)
    sub = shipped.select(rows)
    ev = Evaluator("walker2d", sub.spec, num_policies=batch, num_episodes=4, episode_length=250)
    seeds = sub.extras["eval_seed"]
    _assert_replays(sub, ev.evaluate(sub.params, sub.obs_mean, sub.obs_var, seed=seeds), exact)
    rev = slice(None, None, -1)
    flipped = ev.evaluate(sub.params[rev].copy(), sub.obs_mean[rev].copy(), sub.obs_var[rev].copy(),
                          seed=seeds[rev].copy())
    _assert_replays(sub.select(np.arange(batch)[rev]), flipped, exact)


def test_a_different_compiled_shape_stays_inside_the_other_platform_tolerance(shipped):
    """The stand-in for another CPU that OTHER_PLATFORM was measured with: chunks of 16 policies."""
    from lightning_pdiff.evaluation.evaluator import Evaluator

    sub = shipped.select(np.linspace(0, len(shipped) - 1, 64).astype(int))
    ev = Evaluator("walker2d", sub.spec, num_policies=64, num_episodes=4, episode_length=250, chunk_size=16)
    res = ev.evaluate(sub.params, sub.obs_mean, sub.obs_var, seed=sub.extras["eval_seed"])
    assert not np.array_equal(res.objectives, sub.objectives)  # it really is another compiled program
    _assert_replays(sub, res, exact=False)
