"""Rollout throughput: the Evaluator (real MLP policies, deterministic) against a raw Brax random-action rollout.

Both run the same env, backend, number of envs (policies x episodes) and episode length as one
``jit(vmap(scan))``, in the same process. ``--same-work`` gives the raw rollout the work the evaluator has to do
besides stepping the physics, and nothing else: the same MLP policies acting on normalised observations and the
feet contacts of every step (``brax.contact.get``), summed; the ratio then measures the evaluator's own overhead
(masks after ``done``, the normaliser sums, the finiteness checks, chunking and the copies to the host).

Compile times are measured on a cold persistent cache (a fresh temp
folder) and on a warm one (in-memory caches cleared, same folder). The last line printed is ``ratio=<x>``,
evaluator steps/s over raw steps/s.

    python benchmarks/rollout.py --env walker2d --policies 64 --episodes 4 --episode-length 250 --backend spring
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from typing import Any


def _timed_pair(a: Callable[[], Any], b: Callable[[], Any], repeats: int) -> dict[str, list[float]]:
    """Wall and process-CPU times of ``a`` and ``b``, called alternately after one warm-up call each.

    Alternating the two keeps a changing background load (other processes on a shared machine) from favouring
    one of them. Both functions must block until their results are ready.
    """
    a()
    b()
    out: dict[str, list[float]] = {"a_wall": [], "b_wall": [], "a_cpu": [], "b_cpu": []}
    for _ in range(repeats):
        for name, fn in (("a", a), ("b", b)):
            w0, c0 = time.perf_counter(), time.process_time()
            fn()
            out[f"{name}_wall"].append(time.perf_counter() - w0)
            out[f"{name}_cpu"].append(time.process_time() - c0)
    return out


def main(args: Sequence[str] | None = None) -> float:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="walker2d")
    parser.add_argument("--policies", type=int, default=64)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--episode-length", type=int, default=250)
    parser.add_argument("--backend", default="spring")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--raw-debug", action="store_true",
                        help="build the raw env with debug=True too (contacts in the state)")
    parser.add_argument("--same-work", action="store_true",
                        help="the raw rollout acts with the same MLP policies and computes the feet contacts")
    ns = parser.parse_args(args)

    # A fresh cache folder, set before anything compiles (JAX fixes its cache at the first compile).
    cache_dir = tempfile.mkdtemp(prefix="pdiff_jax_cache_")
    os.environ["PDIFF_JAX_CACHE"] = cache_dir

    import jax
    import jax.numpy as jnp
    import numpy as np
    import torch

    from lightning_pdiff.envs import import_brax_envs

    brax_envs = import_brax_envs()

    from brax import contact as brax_contact

    from lightning_pdiff.archive.spec import PolicySpec
    from lightning_pdiff.envs import ENV_SPECS, foot_contact
    from lightning_pdiff.evaluation import evaluator as ev_mod
    from lightning_pdiff.platform import xla_max_isa

    ev_mod.setup_compilation_cache()
    b, e, t = ns.policies, ns.episodes, ns.episode_length
    steps = b * e * t

    # ---- raw Brax rollout: random actions, one scan per env, vmapped over all b * e envs.
    raw_env = brax_envs.get_environment(ns.env, backend=ns.backend, debug=ns.raw_debug)
    spec = PolicySpec(raw_env.observation_size, raw_env.action_size)
    torch.manual_seed(0)
    params = torch.stack([
        torch.cat([p.detach().flatten() for p in spec.build_actor().parameters()]) for _ in range(b)
    ]).contiguous()
    obs_mean = torch.zeros(b, spec.obs_dim)
    obs_var = torch.ones(b, spec.obs_dim)
    feet = ENV_SPECS[ns.env].feet

    def raw_rollout(keys: jax.Array, flat: jax.Array) -> tuple[jax.Array, jax.Array]:
        def one(key: jax.Array, policy: jax.Array) -> tuple[jax.Array, jax.Array]:
            reset_key, act_key = jax.random.split(key)
            state = raw_env.reset(reset_key)
            _, layers = ev_mod.mlp_layers(spec, policy)

            def step(carry: tuple[Any, jax.Array, jax.Array], i: jax.Array) -> tuple[Any, None]:
                s, ret, contacts = carry
                if ns.same_work:
                    a = jnp.clip(ev_mod.mlp_mean_action(layers, spec.activation, s.obs), -1.0, 1.0)
                else:
                    a = jax.random.uniform(jax.random.fold_in(act_key, i), (raw_env.action_size,), minval=-1, maxval=1)
                s = raw_env.step(s, a)
                if ns.same_work:
                    touching = foot_contact(brax_contact.get(raw_env.sys, s.pipeline_state.x), feet)
                    contacts = contacts + touching.astype(jnp.float32)
                return (s, ret + s.reward, contacts), None

            init = (state, jnp.zeros(()), jnp.zeros((len(feet),)))
            (_, ret, contacts), _ = jax.lax.scan(step, init, jnp.arange(t))
            return ret, contacts

        # Episode e of policy p is env p * episodes + e, as in the evaluator.
        return jax.vmap(one)(keys, jnp.repeat(flat, e, axis=0))

    keys = jax.random.split(jax.random.PRNGKey(0), b * e)
    flat_params = jnp.asarray(params.numpy())

    def compile_raw() -> tuple[Any, float]:
        t0 = time.perf_counter()
        fn = jax.jit(raw_rollout).lower(keys, flat_params).compile()
        return fn, time.perf_counter() - t0

    # ---- evaluator with the same (PPGA-initialised shape) MLP policies and per-policy normalisers.

    def compile_eval() -> tuple[Any, float]:
        t0 = time.perf_counter()
        evaluator = ev_mod.Evaluator(ns.env, spec, num_policies=b, num_episodes=e, episode_length=t,
                                     backend=ns.backend, deterministic=True, early_stop=False)
        evaluator.compile()
        return evaluator, time.perf_counter() - t0

    raw_fn, raw_cold = compile_raw()
    evaluator, eval_cold = compile_eval()
    # Warm cache: drop every in-memory compiled function, keep the folder.
    ev_mod.clear_compiled_rollouts()
    jax.clear_caches()
    raw_fn, raw_warm = compile_raw()
    evaluator, eval_warm = compile_eval()

    times = _timed_pair(
        lambda: jax.block_until_ready(raw_fn(keys, flat_params)),
        lambda: evaluator.evaluate(params, obs_mean, obs_var, seed=0),
        ns.repeats,
    )
    raw_s, eval_s = statistics.median(times["a_wall"]), statistics.median(times["b_wall"])
    raw_cpu, eval_cpu = statistics.median(times["a_cpu"]), statistics.median(times["b_cpu"])
    result = evaluator.evaluate(params, obs_mean, obs_var, seed=0)

    print(f"env={ns.env} backend={ns.backend} policies={b} episodes={e} episode_length={t} envs={b * e} "
          f"chunk={evaluator.chunk_size} jax={jax.__version__} device={jax.devices()[0].platform} "
          f"raw_debug={ns.raw_debug} same_work={ns.same_work} xla_cpu_max_isa={xla_max_isa() or 'native'}")
    print(f"compile cold cache: evaluator {eval_cold:.1f} s, raw {raw_cold:.1f} s")
    print(f"compile warm cache: evaluator {eval_warm:.1f} s, raw {raw_warm:.1f} s")
    for name, wall, cpu in (("raw:      ", raw_s, raw_cpu), ("evaluator:", eval_s, eval_cpu)):
        print(f"{name} {wall:.3f} s/call  {steps / wall:,.0f} steps/s  (median of {ns.repeats}; CPU {cpu:.3f} s)")
    print(f"CPU-time ratio {raw_cpu / eval_cpu:.3f}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"evaluator sanity: mean return {np.nanmean(result.objectives):.1f}, "
          f"mean length {result.episode_lengths.mean():.1f}, mean measures {np.nanmean(result.measures, 0).round(3)}")
    ratio = raw_s / eval_s
    print(f"ratio={ratio:.3f}")
    return ratio


if __name__ == "__main__":
    main()
