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

#: Replay tolerance on another platform, per horizon, for the 64-elite subsets the replay tests roll out. Measured
#: by ``benchmarks/replay_tolerance.py`` (reports/replay_tolerance): every elite of each archive replayed on an AMD
#: EPYC with AVX2 and no AVX-512 (the archives were made on an Intel Xeon with AVX-512), natively and under
#: ``XLA_FLAGS=--xla_cpu_max_isa=SSE4_2``.
#:
#: - 250 steps (366 elites): median relative return error 6.6e-6 / 1.4e-5 (native / SSE4_2), 90th percentile
#:   3.0e-4 / 5.0e-4, largest 0.7% / 2.5%; measures median 0.0010, largest 0.011; 91% / 90% keep their cell. On the
#:   test's subset: median 7.5e-6 / 6.3e-6, largest 0.2%, measures within 0.009, 92% / 89% keep their cell.
#: - 1000 steps (1,235 elites): median 4.1e-3, 90th percentile 3.4e-2 / 3.7e-2, largest 35% / 32% (a single
#:   walker's return can move by a third: the dynamics are chaotic over 1000 steps); measures median 0.0075,
#:   largest 0.20 / 0.22; only 47% / 46% keep their cell. On the subset: median 4.8e-3 / 5.8e-3, 90th percentile
#:   0.046, measures median 0.0077, 36% / 41% keep their cell, 91% alive at step 1000.
#:
#: At 1000 steps nothing holds per elite, so the guarantee is statistical: the median and 90th percentile of the
#: return error, the median measure error, and the share that keep their cell. The bounds leave a factor of about
#: 3-10 over the worst figure measured (cells: 0.75 of 0.89 at 250 steps, 0.2 of 0.36 at 1000, where a
#: 64-elite share has a standard error of about 0.06). ``None``: no bound.
OTHER_PLATFORM = {
    250: dict(median_rel=1e-4, p90_rel=5e-3, max_rel=0.02, measure_median=0.01, measure_atol=0.05, cell_kept=0.75),
    1000: dict(median_rel=0.02, p90_rel=0.15, max_rel=None, measure_median=0.03, measure_atol=None, cell_kept=0.2),
}


def _assert_replays(archive, res, exact: bool) -> None:
    if exact:
        np.testing.assert_allclose(res.objectives, archive.objectives, rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(res.measures, archive.measures, atol=1e-5)
        return
    tol = OTHER_PLATFORM[archive.env.episode_length]
    rel = np.abs(res.objectives - archive.objectives) / np.abs(archive.objectives)
    merr = np.abs(res.measures - archive.measures).max(axis=1)
    kept = np.mean(archive.grid.cell_index(res.measures) == archive.grid.cell_index(archive.measures))
    found = dict(median_rel=np.median(rel), p90_rel=np.quantile(rel, 0.9), max_rel=rel.max(),
                 measure_median=np.median(merr), measure_atol=merr.max())
    over = {k: v for k, v in found.items() if tol[k] is not None and v > tol[k]}
    assert not over, f"replay outside the other-platform tolerance {tol}: {over}"
    assert kept >= tol["cell_kept"], f"only {kept:.2f} of the elites kept their cell (tolerance {tol['cell_kept']})"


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
    """Another compiled shape (chunks of 16 policies instead of 64) changes XLA's code as another CPU does."""
    from lightning_pdiff.evaluation.evaluator import Evaluator

    sub = shipped.select(np.linspace(0, len(shipped) - 1, 64).astype(int))
    ev = Evaluator("walker2d", sub.spec, num_policies=64, num_episodes=4, episode_length=250, chunk_size=16)
    res = ev.evaluate(sub.params, sub.obs_mean, sub.obs_var, seed=sub.extras["eval_seed"])
    assert not np.array_equal(res.objectives, sub.objectives)  # it really is another compiled program
    _assert_replays(sub, res, exact=False)


_REPLAY_CHILD = """
import json, sys
import numpy as np
from lightning_pdiff.archive import load_archive
from lightning_pdiff.evaluation.evaluator import Evaluator
from lightning_pdiff.platform import same_platform
a = load_archive(sys.argv[1])
sub = a.select(np.linspace(0, len(a) - 1, 64).astype(int))
ev = Evaluator("walker2d", sub.spec, num_policies=64, num_episodes=4, episode_length=250)
r = ev.evaluate(sub.params, sub.obs_mean, sub.obs_var, seed=sub.extras["eval_seed"])
print(json.dumps({"objectives": r.objectives.tolist(), "measures": r.measures.tolist(),
                  "same_platform": same_platform(a.metadata.get("platform"))}))
"""


def test_a_narrower_instruction_set_stays_inside_the_other_platform_tolerance(shipped, tmp_path):
    """XLA compiling for SSE4.2 only (``--xla_cpu_max_isa``, as on an old CPU): the platform record no longer
    matches, and the replay stays inside the other-platform tolerance."""
    import json
    import os
    import subprocess
    import sys
    import types

    env = {**os.environ, "XLA_FLAGS": "--xla_cpu_max_isa=SSE4_2", "PDIFF_JAX_CACHE": str(tmp_path)}
    done = subprocess.run([sys.executable, "-c", _REPLAY_CHILD, str(SHIPPED)], env=env, capture_output=True,
                          text=True, check=True)
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert got["same_platform"] is False
    sub = shipped.select(np.linspace(0, len(shipped) - 1, 64).astype(int))
    res = types.SimpleNamespace(objectives=np.asarray(got["objectives"]), measures=np.asarray(got["measures"]))
    _assert_replays(sub, res, exact=False)
