"""The jitted evaluator on a real Brax env (walker2d, spring, 4 policies x 2 episodes x 100 steps).

Most tests share one compiled rollout (module-scoped fixtures); chunking and stochastic mode share a second one
(chunks of 2, sampled actions). The persistent JAX cache makes reruns much faster than the first run.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
import torch

from lightning_pdiff.archive.spec import PolicySpec, normalize_obs
from lightning_pdiff.evaluation.evaluator import EvalResult, Evaluator, choose_chunk, reset_keys, to_jax

ENV, B, E, T = "walker2d", 4, 2, 100

# A policy's result may not depend on its position in the batch (measured here: bit-identical); the tolerance
# leaves room for other CPUs' vector widths. Results DO move with the compiled chunk size (see evaluator docs).
POSITION_RTOL = 1e-3
MEASURE_ATOL = 0.02


@pytest.fixture(scope="module")
def spec() -> PolicySpec:
    return PolicySpec(17, 6)


@pytest.fixture(scope="module")
def evaluator(spec: PolicySpec) -> Evaluator:
    ev = Evaluator(ENV, spec, num_policies=B, num_episodes=E, episode_length=T)
    ev.compile()
    return ev


@pytest.fixture(scope="module")
def chunked_stochastic(spec: PolicySpec) -> Evaluator:
    """Another compiled shape: chunks of 2 policies, sampled actions."""
    return Evaluator(ENV, spec, num_policies=B, num_episodes=E, episode_length=T, deterministic=False, chunk_size=2)


def _with_logstd(spec: PolicySpec, params: torch.Tensor, value: float) -> torch.Tensor:
    out = params.clone()
    logstd = spec.tensor("actor_logstd")
    out[:, logstd.start : logstd.stop] = value
    return out


@pytest.fixture(scope="module")
def policies(spec: PolicySpec) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Zero policy; a random actor with a real normaliser; a constant action that falls; a 3x-scaled actor."""
    torch.manual_seed(0)
    params = torch.zeros(B, spec.num_params)
    params[1] = torch.cat([p.detach().flatten() for p in spec.build_actor().parameters()])
    b2 = spec.tensor("actor_mean.4.bias")
    params[2, b2.start : b2.stop] = torch.tensor([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
    params[3] = 3 * torch.cat([p.detach().flatten() for p in spec.build_actor().parameters()])
    mean = torch.zeros(B, 17)
    var = torch.ones(B, 17)
    mean[1] = 0.1 * torch.randn(17)
    var[1] = 0.5 + torch.rand(17)
    return params, mean, var


@pytest.fixture(scope="module")
def result(evaluator: Evaluator, policies: tuple[torch.Tensor, ...]) -> EvalResult:
    return evaluator.evaluate(*policies, seed=0)


def _assert_close(a: EvalResult, b: EvalResult, rows: np.ndarray | slice = slice(None)) -> None:
    np.testing.assert_allclose(a.objectives, b.objectives[rows], rtol=POSITION_RTOL)
    np.testing.assert_allclose(a.measures, b.measures[rows], atol=MEASURE_ATOL)
    np.testing.assert_allclose(a.episode_returns, b.episode_returns[rows], rtol=POSITION_RTOL)


def test_shapes_and_ranges(result: EvalResult) -> None:
    assert result.objectives.shape == (B,) and result.measures.shape == (B, 2)
    assert result.episode_returns.shape == (B, E) and result.episode_measures.shape == (B, E, 2)
    assert result.obs_sum.shape == result.obs_sumsq.shape == (B, 17)
    assert not result.nonfinite.any()
    assert ((result.measures >= 0) & (result.measures <= 1)).all()
    assert ((result.episode_lengths >= 1) & (result.episode_lengths <= T)).all()
    np.testing.assert_allclose(result.objectives, result.episode_returns.mean(1))
    np.testing.assert_allclose(result.measures, result.episode_measures.mean(1))
    # Observation statistics cover exactly the steps until done; sum of squares >= (sum)^2 / n.
    np.testing.assert_array_equal(result.obs_count, result.episode_lengths.sum(1))
    assert (result.obs_sumsq * result.obs_count[:, None] >= result.obs_sum**2 * (1 - 1e-6)).all()
    # The constant-action policy falls before the time limit: episodes end at their first done.
    assert (result.episode_lengths[2] < T).all() and (result.episode_lengths[0] == T).all()


def test_measures_differ_between_clearly_different_policies(result: EvalResult) -> None:
    # Zero policy: stands on both feet; the alternating constant action kicks one leg up.
    assert np.abs(result.measures[0] - result.measures[2]).max() > 0.3
    assert (result.measures[0] > 0.3).all()  # both feet links register contact (feet indices are right)


def test_matches_a_step_by_step_reference(evaluator: Evaluator, policies: tuple[torch.Tensor, ...],
                                          result: EvalResult, spec: PolicySpec) -> None:
    """A plain Python loop over the env with the torch policy gives the same returns, lengths and measures."""
    params, mean, var = policies
    env = evaluator.env
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    keys, _ = reset_keys(0, E)
    for i in (1, 2):
        obs_sum = np.zeros(17)
        for e in range(E):
            state = reset(keys[e])
            ret, contacts, n = 0.0, np.zeros(2), 0
            for _ in range(T):
                obs = torch.from_numpy(np.array(state.obs))
                action = spec.actions(params[i : i + 1], normalize_obs(obs, mean[i], var[i])[None, None])[0, 0]
                state, contact = step(state, jax.numpy.asarray(action.numpy()))
                ret, contacts, n = ret + float(state.reward), contacts + np.asarray(contact), n + 1
                obs_sum += obs.numpy()
                if float(state.done):
                    break
            assert result.episode_lengths[i, e] == n
            np.testing.assert_allclose(result.episode_returns[i, e], ret, rtol=1e-4)
            np.testing.assert_allclose(result.episode_measures[i, e], contacts / n, atol=1.5 / n)
        np.testing.assert_array_equal(result.obs_count[i], result.episode_lengths[i].sum())
        np.testing.assert_allclose(result.obs_sum[i], obs_sum, rtol=1e-3, atol=1e-2)


def test_same_seed_reproduces_and_other_seeds_differ(evaluator: Evaluator, policies: tuple, result: EvalResult) -> None:
    again = evaluator.evaluate(*policies, seed=0)
    np.testing.assert_array_equal(again.episode_returns, result.episode_returns)
    np.testing.assert_array_equal(again.episode_measures, result.episode_measures)
    other = evaluator.evaluate(*policies, seed=1)
    assert not np.allclose(other.episode_returns, result.episode_returns)


def test_common_random_numbers_and_per_policy_seeds(evaluator: Evaluator, policies: tuple,
                                                    result: EvalResult) -> None:
    params, mean, var = policies
    # Every policy gets the same reset keys: two copies of one policy score identically.
    same = evaluator.evaluate(params[[1, 1, 1, 1]], mean[[1, 1, 1, 1]], var[[1, 1, 1, 1]], seed=0)
    assert (same.episode_returns == same.episode_returns[0]).all()
    # A seed array: each policy behaves as if evaluated with its own seed as a single int.
    np.testing.assert_array_equal(evaluator.evaluate(*policies, seed=np.zeros(B, np.int64)).episode_returns,
                                  result.episode_returns)
    mixed = evaluator.evaluate(*policies, seed=np.array([0, 1, 0, 1]))
    one = evaluator.evaluate(*policies, seed=1)
    np.testing.assert_array_equal(mixed.episode_returns[[0, 2]], result.episode_returns[[0, 2]])
    np.testing.assert_array_equal(mixed.episode_returns[[1, 3]], one.episode_returns[[1, 3]])
    with pytest.raises(ValueError, match="seed"):
        evaluator.evaluate(*policies, seed=np.array([0, 1]))
    with pytest.raises(ValueError, match=r"\[0, 2\*\*32\)"):
        evaluator.evaluate(*policies, seed=-1)


def test_result_does_not_depend_on_batch_position(evaluator: Evaluator, policies: tuple, result: EvalResult) -> None:
    perm = np.array([3, 0, 2, 1])
    params, mean, var = policies
    moved = evaluator.evaluate(params[perm], mean[perm], var[perm], seed=0)
    _assert_close(moved, result, perm)


def test_torch_and_numpy_inputs_agree(evaluator: Evaluator, policies: tuple, result: EvalResult) -> None:
    as_numpy = evaluator.evaluate(*(t.numpy() for t in policies), seed=0)
    np.testing.assert_array_equal(as_numpy.episode_returns, result.episode_returns)
    np.testing.assert_array_equal(as_numpy.obs_sum, result.obs_sum)
    as_double = evaluator.evaluate(*(t.double() for t in policies), seed=0)
    np.testing.assert_array_equal(as_double.episode_returns, result.episode_returns)
    # A contiguous float32 tensor is read in place through DLPack (torch's CPU allocations are 64-byte aligned).
    params = policies[0]
    assert to_jax(params, "params", tuple(params.shape)).unsafe_buffer_pointer() == params.data_ptr()


def test_chunked_and_padded_batches(spec: PolicySpec, evaluator: Evaluator, chunked_stochastic: Evaluator,
                                    policies: tuple, result: EvalResult) -> None:
    params, mean, var = policies
    # A smaller batch is padded to the compiled chunk: same numbers as in the full batch.
    _assert_close(evaluator.evaluate(params[:3], mean[:3], var[:3], seed=0), result, slice(0, 3))
    # A larger batch runs as a full chunk plus a padded one.
    idx = np.array([0, 1, 2, 3, 1, 2])
    _assert_close(evaluator.evaluate(params[idx], mean[idx], var[idx], seed=0), result, idx)
    # Chunks of 2 (another compiled shape) agree with the unchunked batch of 4. That evaluator samples actions;
    # with logstd -30 the noise (~1e-13) is far below float32 resolution of the actions, so it acts as the mean.
    quiet = _with_logstd(spec, params, -30.0)
    _assert_close(chunked_stochastic.evaluate(quiet, mean, var, seed=0), result)


def test_nan_policy_is_reported_and_isolated(evaluator: Evaluator, policies: tuple, result: EvalResult,
                                             caplog: pytest.LogCaptureFixture) -> None:
    params, mean, var = (t.clone() for t in policies)
    params[2, 100] = float("nan")
    with caplog.at_level(logging.WARNING, logger="lightning_pdiff.evaluation.evaluator"):
        bad = evaluator.evaluate(params, mean, var, seed=0)
    assert bad.nonfinite.tolist() == [False, False, True, False]
    assert np.isnan(bad.objectives[2]) and np.isnan(bad.measures[2]).all()
    assert bad.obs_count[2] == 0 and (bad.obs_sum[2] == 0).all()
    assert "1 of 4 policies" in caplog.text and "[2]" in caplog.text
    ok = np.array([0, 1, 3])
    np.testing.assert_array_equal(bad.episode_returns[ok], result.episode_returns[ok])
    np.testing.assert_array_equal(bad.obs_sum[ok], result.obs_sum[ok])


def test_stochastic_mode(spec: PolicySpec, chunked_stochastic: Evaluator, policies: tuple,
                         result: EvalResult) -> None:
    params, mean, var = policies
    noisy_params = _with_logstd(spec, params, 0.0)  # unit noise: different episodes, still reproducible
    noisy = chunked_stochastic.evaluate(noisy_params, mean, var, seed=0)
    assert np.abs(noisy.episode_returns - result.episode_returns).min() > 1e-3
    again = chunked_stochastic.evaluate(noisy_params, mean, var, seed=0)
    np.testing.assert_array_equal(again.episode_returns, noisy.episode_returns)
    other = chunked_stochastic.evaluate(noisy_params, mean, var, seed=1)
    assert not np.allclose(other.episode_returns, noisy.episode_returns)


def test_rejects_a_spec_that_does_not_fit() -> None:
    with pytest.raises(ValueError, match="does not fit walker2d"):
        Evaluator(ENV, PolicySpec(11, 3), num_policies=2, num_episodes=1)
    with pytest.raises(ValueError, match="contact"):
        Evaluator(ENV, PolicySpec(17, 6), num_policies=2, num_episodes=1, backend="positional")


def test_chunk_follows_the_memory_budget() -> None:
    assert choose_chunk(64, 4, 3000, 20_000, memory_budget_mb=1024) == 64
    small = choose_chunk(64, 50, 3000, 20_000, memory_budget_mb=16)
    assert 1 <= small < 64
    assert choose_chunk(64, 50, 3000, 20_000, memory_budget_mb=0.001) == 1


def test_cache_and_gpu_memory_settings(tmp_path: os.PathLike[str]) -> None:
    """In a fresh process: the GPU preallocation default, PDIFF_JAX_CACHE=0 and a chosen cache folder."""
    code = (
        "import os, jax\n"
        "from lightning_pdiff.evaluation import evaluator as m\n"
        "assert os.environ['XLA_PYTHON_CLIENT_PREALLOCATE'] == 'false'\n"
        "os.environ['PDIFF_JAX_CACHE'] = '0'\n"
        "assert m.setup_compilation_cache() is None and jax.config.jax_compilation_cache_dir is None\n"
        "m._cache_configured = False\n"
        f"os.environ['PDIFF_JAX_CACHE'] = {str(tmp_path)!r}\n"
        f"assert str(m.setup_compilation_cache()) == {str(tmp_path)!r}\n"
        f"assert jax.config.jax_compilation_cache_dir == {str(tmp_path)!r}\n"
        "os.environ.pop('PDIFF_JAX_CACHE'); os.environ['XDG_CACHE_HOME'] = '/x'\n"
        "assert str(m.default_cache_dir()) == '/x/lightning_pdiff/jax'\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_PYTHON_CLIENT_PREALLOCATE", "PDIFF_JAX_CACHE")}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=120)


@pytest.mark.long
def test_early_stop_gives_the_full_length_results(spec: PolicySpec, policies: tuple) -> None:
    """Stopping once every episode is done (the default) changes no number: the same policies scanned for all
    ``T`` steps give the same returns, lengths, measures and observation sums. ``T = 75`` is not a multiple of
    the 50-step block, so the steps past ``T`` in the last block must be masked too; the constant-action
    policy falls before ``T`` and the others do not."""
    t = 75
    full = Evaluator(ENV, spec, num_policies=B, num_episodes=E, episode_length=t, early_stop=False)
    early = Evaluator(ENV, spec, num_policies=B, num_episodes=E, episode_length=t)
    a, b = full.evaluate(*policies, seed=3), early.evaluate(*policies, seed=3)
    assert (a.episode_lengths[2] < t).all() and (a.episode_lengths[0] == t).all()
    np.testing.assert_array_equal(b.episode_lengths, a.episode_lengths)
    np.testing.assert_allclose(b.episode_returns, a.episode_returns, rtol=1e-6)
    np.testing.assert_allclose(b.episode_measures, a.episode_measures, atol=1e-7)
    np.testing.assert_allclose(b.obs_sum, a.obs_sum, rtol=1e-6)
    np.testing.assert_allclose(b.forward_distance, a.forward_distance, rtol=1e-5, atol=1e-6)


DEVICES_CODE = """
import numpy as np, torch
from lightning_pdiff.archive.spec import PolicySpec
from lightning_pdiff.evaluation.evaluator import Evaluator, use_host_devices
assert len(use_host_devices(2)) == 2
spec = PolicySpec(17, 6)
torch.manual_seed(0)
params = torch.stack([torch.cat([p.detach().flatten() for p in spec.build_actor().parameters()]) for _ in range(5)])
two = Evaluator("walker2d", spec, num_policies=5, num_episodes=2, episode_length=60, devices=2)
one = Evaluator("walker2d", spec, num_policies=5, num_episodes=2, episode_length=60, chunk_size=3)
assert two.chunk_size == 3, two.chunk_size  # ceil(5 / 2): one chunk per device, the second padded
a, b = two.evaluate(params, None, None, seed=4), one.evaluate(params, None, None, seed=4)
for name in ("episode_returns", "episode_measures", "episode_lengths", "obs_sum"):
    np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
assert len(set(a.objectives.tolist())) == 5  # five different policies, none lost to padding
"""


@pytest.mark.long
def test_two_host_devices_give_the_single_device_results_at_their_chunk_size() -> None:
    """In a fresh process with two CPU devices: a batch spread over both is, bit for bit, one device's result
    at the same chunk size."""
    subprocess.run([sys.executable, "-c", DEVICES_CODE], check=True, timeout=600)


def test_devices_beyond_what_jax_started_with_are_refused(spec: PolicySpec) -> None:
    """This process's JAX is already running on one CPU device: asking for two says how to get them."""
    if len(jax.devices()) > 1:
        pytest.skip("this process has several devices")
    with pytest.raises(RuntimeError, match="xla_force_host_platform_device_count=2"):
        Evaluator(ENV, spec, num_policies=B, num_episodes=E, episode_length=T, devices=2)
