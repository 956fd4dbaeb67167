"""One rollout core: every Brax rollout of the project is built here and compiled once per shape, into one cache.

A :class:`RolloutKey` names the variant and the shapes:

* ``scored`` (:class:`~lightning_pdiff.evaluation.evaluator.Evaluator`): ``jit(vmap(policies)(vmap(episodes)(
  lax.scan(steps))))`` summing each episode's return, feet contacts, observations and length until its first
  ``done``, optionally in blocks that stop once every episode of the batch is done (``stop_block``), optionally
  with the torso's posture (``posture``).
* ``recorded``: the scored rollout with the joint positions of every step kept as well (``qpos``), for replays
  (:mod:`lightning_pdiff.replay`: ``pdiff sample --render``, ``pdiff explore``, the fit's TensorBoard replays).
  Its sums are those of the scored rollout's program; the extra output makes it another program, so its last bits
  may differ from a scored evaluation of the same policy (compare scored with scored).
* ``composed`` (:class:`~lightning_pdiff.evaluation.compose.CompositionEvaluator`): one episode per env, a new
  policy every segment, the Brax state carried over without a reset.

:func:`compiled_rollout` AOT-compiles a key once per process and device (and through JAX's persistent
compilation cache, once per machine); a call with another shape fails loudly instead of silently retracing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Literal

import jax
import jax.numpy as jnp

from lightning_pdiff.archive.spec import OBS_NORM_EPS, PolicySpec
from lightning_pdiff.envs.locomotion import LocomotionEnv, make_env
from lightning_pdiff.platform import check_xla_flags

Variant = Literal["scored", "recorded", "composed"]
VARIANTS: tuple[str, ...] = ("scored", "recorded", "composed")


@dataclasses.dataclass(frozen=True)
class RolloutKey:
    """What a compiled rollout is specialised to.

    Attributes:
        variant: ``scored``, ``recorded`` or ``composed`` (module docstring).
        env: Env name.
        backend: Brax pipeline.
        chunk: Policies (scored, recorded) or envs (composed) per compiled call ``B``.
        spec: Layout of the policies.
        num_episodes: Episodes per policy ``E`` (scored, recorded; 1 for composed).
        episode_length: Steps per episode; for ``composed``, steps per segment.
        segments: Segments per composed episode ``S`` (1 otherwise).
        deterministic: Act with the mean action (composed rollouts always do).
        allow_contactless: Accept the ``positional`` backend.
        stop_block: Scored only: step in blocks of this many steps and stop once the batch is done.
        posture: Scored only: also sum the torso's height and pitch.
    """

    variant: Variant
    env: str
    backend: str
    chunk: int
    spec: PolicySpec
    num_episodes: int = 1
    episode_length: int = 1000
    segments: int = 1
    deterministic: bool = True
    allow_contactless: bool = False
    stop_block: int | None = None
    posture: bool = False

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"rollout variant must be one of {list(VARIANTS)}, got {self.variant!r}")
        if self.variant != "scored" and (self.stop_block is not None or self.posture):
            raise ValueError("stop_block and posture are options of the scored rollout only")


_ENVS: dict[tuple[str, str, bool], LocomotionEnv] = {}
_COMPILED: dict[tuple[RolloutKey, int], Callable[..., Any]] = {}


def clear_compiled_rollouts() -> None:
    """Forget compiled rollouts (the persistent cache on disk is kept). For benchmarks and tests."""
    _COMPILED.clear()


def shared_env(name: str, backend: str, allow_contactless: bool = False) -> LocomotionEnv:
    """The process's one :class:`LocomotionEnv` per (name, backend) (rollouts compiled for it are cached).

    Raises:
        XlaFlagsError: ``XLA_FLAGS`` caps XLA at an instruction set it does not know; checked on every call, so a
            process that built its env earlier refuses the flag too.
    """
    check_xla_flags()
    key = (name, backend, allow_contactless)
    if key not in _ENVS:
        _ENVS[key] = make_env(name, backend, allow_contactless=allow_contactless)
    return _ENVS[key]


def env_for_policies(name: str, backend: str, spec: PolicySpec, allow_contactless: bool = False) -> LocomotionEnv:
    """:func:`shared_env`, checked to fit ``spec``'s observation and action sizes.

    Raises:
        ValueError: the policies do not fit the env.
    """
    env = shared_env(name, backend, allow_contactless)
    if (spec.obs_dim, spec.action_dim) != (env.obs_dim, env.action_dim):
        raise ValueError(
            f"{spec.describe()} does not fit {name} ({backend}): the env has obs={env.obs_dim}, act={env.action_dim}"
        )
    return env


def reset_keys(seed: int | jax.Array, num_episodes: int) -> tuple[jax.Array, jax.Array]:
    """The per-episode PRNG keys the evaluator derives from one seed.

    Args:
        seed: A seed in ``[0, 2**32)``.
        num_episodes: ``E``.

    Returns:
        ``(reset_keys, noise_keys)``, each ``(E, 2)``: episode ``i`` starts from ``env.reset(reset_keys[i])`` and,
        in stochastic mode, draws step ``t``'s action noise from ``fold_in(noise_keys[i], t)``.
    """
    episode_keys = jax.random.split(jax.random.PRNGKey(jnp.asarray(seed, jnp.uint32)), num_episodes)
    both = jax.vmap(jax.random.split)(episode_keys)
    return both[:, 0], both[:, 1]


def mlp_layers(spec: PolicySpec, flat: jax.Array) -> tuple[jax.Array | None, list[tuple[jax.Array, jax.Array]]]:
    """Split one flat vector into ``actor_logstd`` and ``(W^T [in, out], b)`` per layer (static slices)."""
    logstd = None
    layers: list[tuple[jax.Array, jax.Array]] = []
    named = {t.name: t for t in spec.tensors}
    if spec.has_logstd:
        t = named["actor_logstd"]
        logstd = flat[t.start : t.stop]
    for i in range(spec.num_layers):
        w = named[f"actor_mean.{2 * i}.weight"]
        b = named[f"actor_mean.{2 * i}.bias"]
        # Transposed once per rollout, outside the step loop, so each step is a plain obs @ W^T.
        layers.append((flat[w.start : w.stop].reshape(w.shape).T, flat[b.start : b.stop]))
    return logstd, layers


def mlp_mean_action(layers: list[tuple[jax.Array, jax.Array]], activation: str, h: jax.Array) -> jax.Array:
    """The actor's mean action for a normalised observation ``h``: ``layers`` from :func:`mlp_layers` (or any
    ``(W^T, b)`` pairs), ``activation`` between them (``"tanh"`` or ``"relu"``), none after the last."""
    act_fn = jnp.tanh if activation == "tanh" else jax.nn.relu
    for i, (wt, b) in enumerate(layers):
        h = h @ wt + b
        if i < len(layers) - 1:
            h = act_fn(h)
    return h


def _run_until_done(step: Callable[..., Any], init: dict[str, Any], episode_length: int,
                    block: int) -> dict[str, Any]:
    """``lax.scan(step, init, arange(episode_length))``, but in blocks of ``block`` steps that stop once the
    episode is done.

    Under ``vmap`` the loop runs while *any* episode of the batch is alive: a compiled call costs as many steps as
    its longest-lived episode, not ``episode_length``. Steps after ``done`` add exactly zero in ``step`` (the
    ``alive`` mask), so stopping early changes no result. Steps past ``episode_length`` in the last block are
    masked the same way, by clearing ``alive`` for them.
    """
    n_blocks = -(-episode_length // block)

    def masked_step(c: dict[str, Any], t: jax.Array) -> tuple[dict[str, Any], None]:
        c = dict(c, alive=c["alive"] & (t < episode_length))
        return step(c, t)

    def body(carry: tuple[jax.Array, dict[str, Any]]) -> tuple[jax.Array, dict[str, Any]]:
        i, c = carry
        ts = i * block + jnp.arange(block, dtype=jnp.uint32)
        c, _ = jax.lax.scan(masked_step if n_blocks * block != episode_length else step, c, ts)
        return i + 1, c

    def cond(carry: tuple[jax.Array, dict[str, Any]]) -> jax.Array:
        i, c = carry
        return (i < n_blocks) & c["alive"]

    _, final = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.uint32), init))
    return final


def torso_pitch(quat: jax.Array) -> jax.Array:
    """Pitch (rotation about the y axis, radians, positive nose down) of a ``(w, x, y, z)`` unit quaternion."""
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    return jnp.arcsin(jnp.clip(2.0 * (w * y - z * x), -1.0, 1.0))


def _build_scored_rollout(env: LocomotionEnv, spec: PolicySpec, num_episodes: int, episode_length: int,
                          deterministic: bool, stop_block: int | None = None, posture: bool = False,
                          record: bool = False) -> Callable[..., Any]:
    """The un-jitted batched rollout ``(params (B,P), mean (B,o), var (B,o), seeds (B,) uint32) -> dict``.

    ``stop_block``: step in blocks of that many steps and stop once every episode of the batch is done
    (:func:`_run_until_done`); ``None`` scans all ``episode_length`` steps. ``posture``: also sum the torso's
    height and pitch over the alive steps (a separate program: the default one is left exactly as it was).
    ``record`` (the ``recorded`` variant, with ``stop_block=None``): also return ``qpos`` ``(B, E, T + 1, nq)``,
    the joint positions of the reset state and after every step, for replays; the sums are computed as without it.
    """
    k = env.measure_dim

    def one_policy(flat: jax.Array, mean: jax.Array, var: jax.Array, seed: jax.Array) -> dict[str, jax.Array]:
        logstd, layers = mlp_layers(spec, flat)
        inv_std = 1.0 / jnp.sqrt(var + OBS_NORM_EPS)
        std = None if logstd is None or deterministic else jnp.exp(logstd)
        episode_reset_keys, episode_noise_keys = reset_keys(seed, num_episodes)

        def policy(obs: jax.Array, noise_key: jax.Array, t: jax.Array) -> jax.Array:
            h = mlp_mean_action(layers, spec.activation, (obs - mean) * inv_std)
            if std is not None:
                h = h + std * jax.random.normal(jax.random.fold_in(noise_key, t), h.shape)
            return h

        def one_episode(reset_key: jax.Array, noise_key: jax.Array) -> dict[str, jax.Array]:
            state = env.reset(reset_key)
            obs_dim = state.obs.shape[-1]
            init = dict(
                state=state,
                alive=jnp.array(True),
                ret=jnp.zeros(()),
                contacts=jnp.zeros((k,)),
                length=jnp.zeros((), jnp.int32),
                obs_sum=jnp.zeros((obs_dim,)),
                obs_sumsq=jnp.zeros((obs_dim,)),
                bad=jnp.array(False),
                x_start=state.pipeline_state.x.pos[0, 0],
                x_end=state.pipeline_state.x.pos[0, 0],
            )

            def step(c: dict[str, Any], t: jax.Array) -> tuple[dict[str, Any], None]:
                obs = c["state"].obs
                action = policy(obs, noise_key, t)
                nxt, contact = env.step(c["state"], action)
                alive = c["alive"]
                finite = jnp.all(jnp.isfinite(action)) & jnp.isfinite(nxt.reward) & jnp.all(jnp.isfinite(obs))
                # `where`, not multiplication by a mask: steps after done (or NaN garbage) must add exactly 0.
                return dict(
                    state=nxt,
                    alive=alive & (nxt.done == 0),
                    ret=c["ret"] + jnp.where(alive, nxt.reward, 0.0),
                    contacts=c["contacts"] + jnp.where(alive, contact.astype(jnp.float32), 0.0),
                    length=c["length"] + alive.astype(jnp.int32),
                    obs_sum=c["obs_sum"] + jnp.where(alive, obs, 0.0),
                    obs_sumsq=c["obs_sumsq"] + jnp.where(alive, obs * obs, 0.0),
                    bad=c["bad"] | (alive & ~finite),
                    x_start=c["x_start"],
                    x_end=jnp.where(alive, nxt.pipeline_state.x.pos[0, 0], c["x_end"]),
                ), None

            run_step = step
            if posture:
                init.update(height_sum=jnp.zeros(()), pitch_sum=jnp.zeros(()))

                def run_step(c: dict[str, Any], t: jax.Array) -> tuple[dict[str, Any], None]:
                    new, _ = step(c, t)
                    x = new["state"].pipeline_state.x
                    new["height_sum"] = c["height_sum"] + jnp.where(c["alive"], x.pos[0, 2], 0.0)
                    new["pitch_sum"] = c["pitch_sum"] + jnp.where(c["alive"], torso_pitch(x.rot[0]), 0.0)
                    return new, None

            if record:
                def recorded_step(c: dict[str, Any], t: jax.Array) -> tuple[dict[str, Any], jax.Array]:
                    new, _ = run_step(c, t)
                    return new, new["state"].pipeline_state.q

                final, qs = jax.lax.scan(recorded_step, init, jnp.arange(episode_length, dtype=jnp.uint32))
                final["qpos"] = jnp.concatenate([state.pipeline_state.q[None], qs])
            elif stop_block is None:
                final, _ = jax.lax.scan(run_step, init, jnp.arange(episode_length, dtype=jnp.uint32))
            else:
                final = _run_until_done(run_step, init, episode_length, stop_block)
            final.pop("state")
            final.pop("alive")
            final["forward_distance"] = final.pop("x_end") - final.pop("x_start")
            return final

        return jax.vmap(one_episode)(episode_reset_keys, episode_noise_keys)

    return jax.vmap(one_policy)


def _build_composed_rollout(key: RolloutKey) -> Callable[..., Any]:
    """The un-jitted rollout ``(params (B,S,P), mean (B,S,o), var (B,S,o), seeds (B,) uint32) -> dict``.

    ``key.chunk`` envs (``B``), ``key.segments`` segments (``S``) of ``key.episode_length`` steps each. The outputs
    are per ``(env, segment)``, summed over the steps taken alive: ``ret``, ``contacts`` (``(B, S,
    k)`` steps with each foot down), ``length`` (alive steps) and ``nonfinite_steps`` (steps with a NaN/Inf
    action, reward or observation).
    """
    env = shared_env(key.env, key.backend, False)
    zero_sums = dict(ret=jnp.zeros(()), contacts=jnp.zeros((env.measure_dim,)), length=jnp.zeros((), jnp.int32),
                     nonfinite_steps=jnp.zeros((), jnp.int32))

    def segment(carry: tuple[Any, jax.Array], policy: tuple[jax.Array, jax.Array, jax.Array]):
        flat, mean, var = policy
        _, layers = mlp_layers(key.spec, flat)
        inv_std = 1.0 / jnp.sqrt(var + OBS_NORM_EPS)

        def step(c: tuple[Any, jax.Array, dict[str, jax.Array]], _: None):
            state, alive, sums = c
            action = mlp_mean_action(layers, key.spec.activation, (state.obs - mean) * inv_std)
            nxt, contact = env.step(state, action)
            finite = jnp.all(jnp.isfinite(action)) & jnp.isfinite(nxt.reward) & jnp.all(jnp.isfinite(state.obs))
            values = dict(ret=nxt.reward, contacts=contact.astype(jnp.float32), length=jnp.ones((), jnp.int32),
                          nonfinite_steps=(~finite).astype(jnp.int32))
            # `where`, not a multiplication by the mask: steps after done (possibly NaN) must add exactly 0.
            sums = jax.tree.map(lambda total, x: total + jnp.where(alive, x, jnp.zeros_like(x)), sums, values)
            return (nxt, alive & (nxt.done == 0), sums), None

        (state, alive, sums), _ = jax.lax.scan(step, (*carry, zero_sums), None, length=key.episode_length)
        # The Brax state and the alive flag carry into the next segment: no reset between policies.
        return (state, alive), sums

    def one_env(flat: jax.Array, mean: jax.Array, var: jax.Array, seed: jax.Array) -> dict[str, jax.Array]:
        # The reset of the evaluator's single episode for this seed, so the two can be compared directly.
        reset_key = reset_keys(seed, 1)[0][0]
        _, per_segment = jax.lax.scan(segment, (env.reset(reset_key), jnp.array(True)), (flat, mean, var))
        return per_segment

    return jax.vmap(one_env)


def build_rollout(key: RolloutKey) -> Callable[..., Any]:
    """The un-jitted rollout of ``key``'s variant: ``(params, mean, var, seeds (B,) uint32) -> dict`` with
    ``params`` ``(B, P)`` (scored, recorded) or ``(B, S, P)`` (composed), and ``mean``/``var`` shaped alike."""
    if key.variant == "composed":
        return _build_composed_rollout(key)
    env = shared_env(key.env, key.backend, key.allow_contactless)
    return _build_scored_rollout(env, key.spec, key.num_episodes, key.episode_length, key.deterministic,
                                 key.stop_block, key.posture, record=key.variant == "recorded")


def compiled_rollout(key: RolloutKey, device: int = 0) -> Callable[..., Any]:
    """The AOT-compiled rollout for ``key`` on ``jax.devices()[device]`` (compiled on first request, then reused).
    Device 0's program is compiled without a placement, as it always was (the same persistent-cache entry)."""
    fn = _COMPILED.get((key, device))
    if fn is None:
        from lightning_pdiff.evaluation.evaluator import setup_compilation_cache

        setup_compilation_cache()
        rollout = build_rollout(key)
        b, o, p = key.chunk, key.spec.obs_dim, key.spec.num_params
        lead = (b, key.segments) if key.variant == "composed" else (b,)
        placed = {} if device == 0 else {"sharding": jax.sharding.SingleDeviceSharding(jax.devices()[device])}
        shapes = (
            jax.ShapeDtypeStruct((*lead, p), jnp.float32, **placed),
            jax.ShapeDtypeStruct((*lead, o), jnp.float32, **placed),
            jax.ShapeDtypeStruct((*lead, o), jnp.float32, **placed),
            jax.ShapeDtypeStruct((b,), jnp.uint32, **placed),
        )
        # Compiled ahead of time: a call with another shape fails loudly instead of silently retracing.
        fn = jax.jit(rollout).lower(*shapes).compile()
        _COMPILED[(key, device)] = fn
    return fn
