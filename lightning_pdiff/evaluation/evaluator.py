"""Batched, jitted Brax rollouts of flat-parameter MLP policies with feet-contact measures.

One function ``jit(vmap(policies)(vmap(episodes)(lax.scan(steps))))`` (the ``scored`` variant of the rollout core,
:mod:`lightning_pdiff.evaluation.rollout`, or its ``recorded`` variant with ``record=True``) is compiled once per
``(env, backend, chunk, episodes, episode length, policy spec, deterministic)`` and kept in that module's one cache,
so constructing several :class:`Evaluator` objects with the same settings, or calling one many times, never
retraces. Batches larger than the compiled chunk are split; a short last chunk is padded to the chunk size.

Episodes end at their first ``done``: the return sums rewards up to and including that step, the measures are
the per-foot fractions of those steps with the foot in contact, and the length counts them (at most ``T``).

Numerics: within one compiled chunk size a policy's result does not depend on its batch position or on the other
policies in the batch. The compiled chunk size itself matters: XLA generates different code for other shapes, so
the same policies evaluated in chunks of another size differ in the last bits, which chaotic dynamics amplify
(docs/evaluation.md). Compare policies evaluated with the same chunk size. The chunk size depends only on
``num_policies``, ``num_episodes``, the env and the memory budget, so the same settings always give the same numbers.

Several host devices (``devices=2``, :func:`use_host_devices`): the chunks are dispatched in turn to the CPU
devices JAX was started with, each device's calls made from a Python thread of its own (the CPU client runs a call
in the thread that makes it), so two cores roll out two chunks at once. The batch is then cut into chunks of
``ceil(num_policies / devices)``, and every result is the one a single device gives at that chunk size
(``chunk_size=...``), bit for bit (``benchmarks/devices.py`` times it).
"""

from __future__ import annotations

# XLA_PYTHON_CLIENT_PREALLOCATE=false (torch and JAX sharing a GPU) is set once, in lightning_pdiff/__init__.py,
# which runs before this module and before any other that imports JAX.
import concurrent.futures  # noqa: E402
import dataclasses  # noqa: E402
import logging  # noqa: E402
import threading  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from lightning_pdiff import sigint  # noqa: E402
from lightning_pdiff.archive.spec import PolicySpec  # noqa: E402
from lightning_pdiff.evaluation.compile_cache import CACHE_ENV_VAR as CACHE_ENV_VAR  # noqa: E402
from lightning_pdiff.evaluation.compile_cache import cache_problem, chosen_cache_dir  # noqa: E402
from lightning_pdiff.evaluation.compile_cache import default_cache_dir as default_cache_dir  # noqa: E402
from lightning_pdiff.evaluation.rollout import RolloutKey, compiled_rollout  # noqa: E402
from lightning_pdiff.evaluation.rollout import clear_compiled_rollouts as clear_compiled_rollouts  # noqa: E402
from lightning_pdiff.evaluation.rollout import env_for_policies as env_for_policies  # noqa: E402
from lightning_pdiff.evaluation.rollout import mlp_layers as mlp_layers  # noqa: E402
from lightning_pdiff.evaluation.rollout import mlp_mean_action as mlp_mean_action  # noqa: E402
from lightning_pdiff.evaluation.rollout import reset_keys as reset_keys  # noqa: E402
from lightning_pdiff.evaluation.rollout import shared_env as shared_env  # noqa: E402
from lightning_pdiff.evaluation.rollout import torso_pitch as torso_pitch  # noqa: E402

# CACHE_ENV_VAR, default_cache_dir and the rollout core's helpers (imported above with `as`) are re-exported:
# callers name them from this module.

log = logging.getLogger(__name__)

ArrayLike = torch.Tensor | np.ndarray | jax.Array

# Rough peak bytes of one env in the rollout, in multiples of its state size (scan carries, physics temporaries).
# XLA's memory analysis on walker2d/spring, 64 policies x 4 episodes: temporaries ~13 states per env; the margin
# is for heavier envs (not measured).
_STATE_BYTES_FACTOR = 16

#: Steps per block of an early-stopping rollout: the loop checks "is any episode alive?" once per block.
EARLY_STOP_BLOCK = 50

_cache_lock = threading.Lock()
_cache_configured = False


def setup_compilation_cache() -> Path | None:
    """Turn on JAX's persistent compilation cache once per process (idempotent).

    The folder is ``$PDIFF_JAX_CACHE`` if set (``0`` disables the cache), else :func:`default_cache_dir`. A cache
    folder the user already configured through ``jax.config`` is left alone. A folder that cannot be created or
    written (a read-only home, a path through a file) is skipped with one warning that names it and says how to
    choose another: the rollouts compile without the cache. Must run before the first compile: JAX fixes its
    cache when it first compiles.

    Returns:
        The cache folder in use, or ``None`` when disabled or skipped.

    Raises:
        ValueError: ``$PDIFF_JAX_CACHE`` names a regular file (asked again on the next call).
    """
    global _cache_configured
    with _cache_lock:
        current = jax.config.jax_compilation_cache_dir
        if _cache_configured or current:
            return Path(current) if current else None
        path = chosen_cache_dir()
        _cache_configured = True
        if path is None:
            return None
        problem = cache_problem(path)
        if problem is not None:
            log.warning("%s", problem)
            return None
        jax.config.update("jax_compilation_cache_dir", str(path))
        return path


@dataclasses.dataclass
class EvalResult:
    """Rollout results for ``B`` policies, ``E`` episodes each (numpy arrays).

    Attributes:
        objectives: ``(B,)`` mean episode return (NaN for non-finite policies).
        measures: ``(B, k)`` mean over episodes of the per-foot contact fractions (NaN for non-finite policies).
        episode_returns: ``(B, E)`` return of each episode.
        episode_measures: ``(B, E, k)`` contact fractions of each episode.
        episode_lengths: ``(B, E)`` steps until the first ``done`` (at most the episode length).
        obs_count: ``(B,)`` number of raw observations the policy acted on, summed over episodes (0 when
            non-finite, so a running normaliser is not poisoned).
        obs_sum: ``(B, obs_dim)`` float64 sum of those raw observations.
        obs_sumsq: ``(B, obs_dim)`` float64 sum of their squares.
        nonfinite: ``(B,)`` True where an action, reward or observation was NaN/Inf before the episode ended.
        forward_distance: ``(B, E)`` x displacement of the torso (link 0) from reset to the first ``done``, m.
        dt: Simulated seconds per step (forward speed = distance / (length * dt)).
        torso_height: ``(B, E)`` mean height of the torso (link 0) over the alive steps, m (``posture=True``
            evaluators only, else ``None``).
        torso_pitch: ``(B, E)`` its mean pitch, radians, positive nose down (``posture=True`` only).
        qpos: ``(B, E, T + 1, nq)`` float32 joint positions of the reset state and after every step, for replays
            (``record=True`` evaluators only, else ``None``); an episode's replay is its first ``length + 1``.
    """

    objectives: np.ndarray
    measures: np.ndarray
    episode_returns: np.ndarray
    episode_measures: np.ndarray
    episode_lengths: np.ndarray
    obs_count: np.ndarray
    obs_sum: np.ndarray
    obs_sumsq: np.ndarray
    nonfinite: np.ndarray
    forward_distance: np.ndarray
    dt: float
    torso_height: np.ndarray | None = None
    torso_pitch: np.ndarray | None = None
    qpos: np.ndarray | None = None

    @property
    def forward_speed(self) -> np.ndarray:
        """``(B,)`` mean forward speed over episodes, m/s (NaN for non-finite policies)."""
        speed = self.forward_distance / (np.maximum(self.episode_lengths, 1) * self.dt)
        out = speed.mean(axis=1)
        out[self.nonfinite] = np.nan
        return out

    def __len__(self) -> int:
        return len(self.objectives)


def use_host_devices(n: int) -> list[Any]:
    """The first ``n`` JAX devices, asking JAX for ``n`` CPU devices (``jax_num_cpu_devices``) when it has fewer.

    The CPU device count is fixed when JAX first runs something, so call this before any rollout or array.

    Raises:
        RuntimeError: JAX is already running with fewer than ``n`` devices.
    """
    if n < 1:
        raise ValueError(f"devices must be at least 1, got {n}")
    if jax.config.jax_num_cpu_devices < n:
        try:
            jax.config.update("jax_num_cpu_devices", n)
        except RuntimeError:  # backends already started: whatever they have must do
            pass
    devices = jax.devices()
    if len(devices) < n:
        raise RuntimeError(
            f"{n} devices asked for but JAX has {len(devices)} ({devices[0].platform}): on a CPU, start a new "
            f"process and set the count before the first rollout (use_host_devices({n}), or "
            f"XLA_FLAGS=--xla_force_host_platform_device_count={n})")
    return devices[:n]


def to_jax(x: ArrayLike, name: str, shape: tuple[int, ...]) -> jax.Array:
    """A float32 jax array, zero-copy from a contiguous float32 torch tensor (copies otherwise)."""
    if isinstance(x, torch.Tensor):
        t = x.detach()
        if t.dtype != torch.float32:
            t = t.float()
        t = t.contiguous()
        try:
            arr = jax.dlpack.from_dlpack(t)
        except (RuntimeError, TypeError, ValueError, BufferError):
            # e.g. a device JAX was not built for: go through host memory.
            arr = jnp.asarray(t.cpu().numpy())
    else:
        arr = jnp.asarray(x, dtype=jnp.float32)
    if tuple(arr.shape) != shape:
        raise ValueError(f"{name} has shape {tuple(arr.shape)}, expected {shape}")
    return arr


def policy_seeds(seed: int | np.ndarray, batch: int) -> np.ndarray:
    """``(batch,)`` uint32 seeds from one int (shared by every policy) or per-policy integers in ``[0, 2**32)``."""
    s = np.asarray(seed)
    if s.ndim == 0:
        s = np.full(batch, int(s), dtype=np.int64)
    if s.shape != (batch,):
        raise ValueError(f"seed must be an int or an array of shape ({batch},), got shape {s.shape}")
    if not np.issubdtype(s.dtype, np.integer):
        raise ValueError(f"seeds must be integers, got dtype {s.dtype}")
    if (s < 0).any() or (s >= 2**32).any():
        raise ValueError("seeds must lie in [0, 2**32)")
    return s.astype(np.uint32)


def choose_chunk(num_policies: int, num_episodes: int, state_bytes: int, num_params: int,
                 memory_budget_mb: float) -> int:
    """Policies per compiled call: as many as fit the memory budget, at most ``num_policies``, at least 1.

    Args:
        num_policies: Batch size the caller expects to pass.
        num_episodes: Episodes per policy.
        state_bytes: Bytes of one env state.
        num_params: Flat parameter count of a policy.
        memory_budget_mb: Memory the rollout may use, in MiB.
    """
    per_policy = num_episodes * state_bytes * _STATE_BYTES_FACTOR + 3 * 4 * num_params
    fit = int(memory_budget_mb * 2**20 // per_policy)
    return max(1, min(num_policies, fit))


class Evaluator:
    """Rolls out batches of flat-parameter MLP policies in a feet-contact Brax env.

    Args:
        env: Env name (a key of :data:`lightning_pdiff.envs.ENV_SPECS`).
        spec: Layout of the policies.
        num_policies: Batch size compiled for (larger batches are chunked, smaller ones padded).
        num_episodes: Episodes per policy ``E``; their reset keys come from the seed.
        episode_length: Steps per episode ``T``.
        backend: Brax pipeline (``spring``, ``generalized``; ``positional`` only with ``allow_contactless``).
        deterministic: Act with the mean action; otherwise sample ``mean + exp(logstd) * noise``.
        memory_budget_mb: Memory one compiled call may use; bounds the chunk size.
        chunk_size: Policies per compiled call, overriding the budget-based choice.
        allow_contactless: Accept the ``positional`` backend (measures will be ~0).
        early_stop: Step in blocks of :data:`EARLY_STOP_BLOCK` and stop a compiled chunk once every episode in it
            is done, so a batch costs as many steps as its longest-lived episode, not ``episode_length``. The
            results are those of the full-length rollout (steps after ``done`` add nothing either way).
        posture: Also report each episode's mean torso height and pitch (:attr:`EvalResult.torso_height`,
            :attr:`EvalResult.torso_pitch`), e.g. for behaviour labels.
        devices: JAX devices to spread the chunks over (:func:`use_host_devices`; the module docstring says what
            it changes). Without ``chunk_size``, the chunk is chosen for ``ceil(num_policies / devices)``, or
            for ``num_policies`` with ``split_chunk=False`` (the one-device chunk: the same results as one device).
        record: Also keep every step's joint positions (:attr:`EvalResult.qpos`; the ``recorded`` variant of
            :mod:`lightning_pdiff.evaluation.rollout`, which scans every step: ``early_stop`` and ``posture``
            do not apply).

    Raises:
        ValueError: when the env's observation/action sizes differ from ``spec``, or the backend is refused.
        RuntimeError: JAX has fewer than ``devices`` devices.
    """

    def __init__(
        self,
        env: str,
        spec: PolicySpec,
        num_policies: int,
        num_episodes: int,
        episode_length: int = 1000,
        backend: str = "spring",
        deterministic: bool = True,
        memory_budget_mb: float = 1024.0,
        chunk_size: int | None = None,
        allow_contactless: bool = False,
        early_stop: bool = True,
        posture: bool = False,
        devices: int = 1,
        record: bool = False,
        split_chunk: bool = True,
    ) -> None:
        if num_policies <= 0 or num_episodes <= 0 or episode_length <= 0:
            raise ValueError("num_policies, num_episodes and episode_length must be positive")
        if not spec.has_logstd and not deterministic:
            raise ValueError("stochastic evaluation needs policies with actor_logstd")
        # Before the env: building one runs JAX, which fixes the CPU device count (use_host_devices refuses < 1).
        self.devices = 1 if devices == 1 else len(use_host_devices(int(devices)))
        self.env = env_for_policies(env, backend, spec, allow_contactless)
        self.spec = spec
        self.num_episodes = int(num_episodes)
        self.episode_length = int(episode_length)
        self.deterministic = bool(deterministic)
        if chunk_size is None:
            chunk_size = choose_chunk(
                -(-num_policies // self.devices) if split_chunk else num_policies, num_episodes, self.env.state_bytes,
                spec.num_params,
                memory_budget_mb
            )
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        self.chunk_size = int(chunk_size)
        if record and posture:
            raise ValueError("a recorded rollout does not sum the posture: pass record or posture, not both")
        self._key = RolloutKey("recorded" if record else "scored", env, backend, self.chunk_size, spec,
                               self.num_episodes, self.episode_length, deterministic=self.deterministic,
                               allow_contactless=allow_contactless,
                               stop_block=EARLY_STOP_BLOCK if early_stop and not record else None,
                               posture=bool(posture))

    @property
    def measure_dim(self) -> int:
        return self.env.measure_dim

    def compile(self) -> None:
        """Compile now (otherwise the first :meth:`evaluate` does)."""
        for d in range(self.devices):
            compiled_rollout(self._key, d)

    def evaluate(
        self,
        params: ArrayLike,
        obs_mean: ArrayLike | None,
        obs_var: ArrayLike | None,
        seed: int | np.ndarray = 0,
    ) -> EvalResult:
        """Roll out every policy for ``num_episodes`` episodes.

        Args:
            params: ``(B, num_params)`` flat policy parameters (torch tensors are read zero-copy when contiguous
                float32).
            obs_mean: ``(B, obs_dim)`` observation-normaliser means (``None``: zeros).
            obs_var: ``(B, obs_dim)`` observation-normaliser variances (``None``: ones).
            seed: One seed (every policy gets the same ``E`` reset keys, so policies are compared on common random
                numbers) or ``(B,)`` per-policy seeds. Policy ``i`` with seed ``s`` behaves the same whichever
                way ``s`` was given.

        Returns:
            The :class:`EvalResult`.
        """
        sigint.check()  # a Ctrl-C that a garbage-collector callback swallowed since the last call
        b = int(params.shape[0])
        o = self.spec.obs_dim
        flat = to_jax(params, "params", (b, self.spec.num_params))
        mean = jnp.zeros((b, o)) if obs_mean is None else to_jax(obs_mean, "obs_mean", (b, o))
        var = jnp.ones((b, o)) if obs_var is None else to_jax(obs_var, "obs_var", (b, o))
        seeds = jnp.asarray(policy_seeds(seed, b))
        fns = [compiled_rollout(self._key, d) for d in range(self.devices)]
        devices = jax.devices()[: self.devices]

        c = self.chunk_size
        chunks = []
        for s in range(0, b, c):
            n = min(c, b - s)
            parts = [flat[s : s + n], mean[s : s + n], var[s : s + n], seeds[s : s + n]]
            if n < c:
                # Pad with finite dummies (zero policy, unit variance) so the compiled shape is reused.
                fills = (0.0, 0.0, 1.0, 0)
                parts = [
                    jnp.concatenate([p, jnp.full((c - n, *p.shape[1:]), f, p.dtype)]) for p, f in zip(parts, fills)
                ]
            chunks.append((n, parts))
        if self.devices == 1:
            # Dispatch every chunk before reading any back, so host-side slicing overlaps the rollouts.
            outs = [(n, fns[0](*parts)) for n, parts in chunks]
        else:
            # One thread per device, each running its share of the chunks (chunk i on device i % devices): the
            # CPU client runs a call in the thread that makes it, so calls from one thread would run in turn.
            def run_on(d: int) -> list[tuple[int, Any]]:
                mine = [(n, jax.device_put(parts, devices[d]) if d else parts) for n, parts in chunks[d :: self.devices]]
                return [(n, jax.block_until_ready(fns[d](*parts))) for n, parts in mine]

            with concurrent.futures.ThreadPoolExecutor(self.devices) as pool:
                shares = list(pool.map(run_on, range(self.devices)))
            outs = [shares[i % self.devices][i // self.devices] for i in range(len(chunks))]
        host = {name: np.concatenate([np.asarray(out[name])[:n] for n, out in outs]) for name in outs[0][1]}
        return self._summarise(host)

    def _summarise(self, h: dict[str, np.ndarray]) -> EvalResult:
        lengths = h["length"].astype(np.int64)
        bad_ep = h["bad"]
        nonfinite = bad_ep.any(axis=1)
        ep_returns = np.where(bad_ep, np.nan, h["ret"]).astype(np.float64)
        # length >= 1 always: the first step is taken while alive.
        ep_measures = h["contacts"].astype(np.float64) / np.maximum(lengths, 1)[..., None]
        ep_measures[bad_ep] = np.nan
        objectives = ep_returns.mean(axis=1)
        measures = ep_measures.mean(axis=1)
        objectives[nonfinite] = np.nan
        measures[nonfinite] = np.nan
        obs_sum = h["obs_sum"].astype(np.float64).sum(axis=1)
        obs_sumsq = h["obs_sumsq"].astype(np.float64).sum(axis=1)
        obs_count = lengths.sum(axis=1)
        obs_sum[nonfinite] = 0.0
        obs_sumsq[nonfinite] = 0.0
        obs_count[nonfinite] = 0
        if nonfinite.any():
            idx = np.flatnonzero(nonfinite)
            log.warning("%d of %d policies produced NaN/Inf (indices %s); their results are NaN",
                        len(idx), len(nonfinite), idx[:20].tolist())
        return EvalResult(
            objectives=objectives,
            measures=measures,
            episode_returns=ep_returns,
            episode_measures=ep_measures,
            episode_lengths=lengths,
            obs_count=obs_count,
            obs_sum=obs_sum,
            obs_sumsq=obs_sumsq,
            nonfinite=nonfinite,
            forward_distance=np.where(bad_ep, np.nan, h["forward_distance"]).astype(np.float64),
            dt=self.env.dt,
            qpos=h.get("qpos"),
            **self._posture(h, lengths, bad_ep),
        )

    @staticmethod
    def _posture(h: dict[str, np.ndarray], lengths: np.ndarray, bad_ep: np.ndarray) -> dict[str, np.ndarray]:
        if "height_sum" not in h:
            return {}
        steps = np.maximum(lengths, 1)
        return {name: np.where(bad_ep, np.nan, h[f"{key}_sum"] / steps).astype(np.float64)
                for name, key in (("torso_height", "height"), ("torso_pitch", "pitch"))}
