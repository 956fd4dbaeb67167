"""One generator batch on one CPU device against two: what ``pdiff archive generate --devices 2`` buys.

The batch is the generator's (``--policies`` candidates x ``--episodes`` episodes of ``--episode-length`` steps,
deterministic, early stop on, random PPGA-shaped actors). Three evaluators roll it out in one process, called in
turn after a warm-up each:

- ``one``: one device, the batch as one chunk (``--devices 1``, today's default);
- ``one_half``: one device, chunks of half the batch, one after the other;
- ``two``: two CPU devices (``jax_num_cpu_devices=2``), one half-batch chunk on each, at once.

``two`` must equal ``one_half`` bit for bit (same compiled program per chunk); both differ from ``one`` in the
last bits (another chunk size: ``lightning_pdiff/evaluation/evaluator.py``). Run it with both cores free, e.g.

    python benchmarks/devices.py --env halfcheetah
    python benchmarks/devices.py --env ant

The last line printed is ``speedup=<one / two wall time>``.

Measured on a 2-core AMD EPYC (AVX2; jax 0.10.2, the lock), ``--env halfcheetah --repeats 2``, the other core's
long run paused: ``one`` 13.34 s per batch (9,599 steps/s), ``one_half`` 16.21 s, ``two`` 7.59 s (16,867 steps/s),
``two == one_half`` bit for bit, speedup x1.757. Timings move by a fifth between runs on this shared machine (an
earlier run gave ``one`` 17.0 s and ``one_half`` 13.4 s). Before each device got its own calling thread, the two
devices ran one after the other (``two`` 13.8 s against ``one_half`` 13.4 s): the CPU client runs a call in the thread
that makes it.
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Sequence


def main(args: Sequence[str] | None = None) -> float:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="halfcheetah")
    parser.add_argument("--policies", type=int, default=64, help="the generator's --batch-size")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--episode-length", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    ns = parser.parse_args(args)

    import numpy as np
    from _evaluators import nudged_actors, print_header, time_in_turn

    from lightning_pdiff.archive.spec import PolicySpec
    from lightning_pdiff.envs import get_env_spec
    from lightning_pdiff.evaluation.evaluator import Evaluator, use_host_devices

    use_host_devices(2)  # before anything runs JAX
    env_spec = get_env_spec(ns.env)
    spec = PolicySpec(env_spec.obs_dim, env_spec.action_dim)
    b, e, t = ns.policies, ns.episodes, ns.episode_length
    half = -(-b // 2)
    params = nudged_actors(spec, b)
    common = dict(num_policies=b, num_episodes=e, episode_length=t)
    evaluators = {
        "one": Evaluator(ns.env, spec, **common),
        "one_half": Evaluator(ns.env, spec, chunk_size=half, **common),
        "two": Evaluator(ns.env, spec, devices=2, **common),
    }
    results, walls, compile_s = time_in_turn(evaluators, params, ns.repeats)

    steps = print_header(ns, results["one"])
    for name, ev in evaluators.items():
        wall = statistics.median(walls[name])
        print(f"{name:9s} devices={ev.devices} chunk={ev.chunk_size:3d}  {wall:7.2f} s/batch  "
              f"{steps / wall:9,.0f} steps/s  (median of {ns.repeats}; compile {compile_s[name]:.0f} s)")
    same = all(np.array_equal(getattr(results["two"], f), getattr(results["one_half"], f), equal_nan=True)
               for f in ("episode_returns", "episode_measures", "episode_lengths"))
    moved = float(np.nanmax(np.abs(results["one"].objectives - results["one_half"].objectives)))
    print(f"two == one_half bit for bit: {same}; largest return change from one to one_half: {moved:.4g}")
    speedup = statistics.median(walls["one"]) / statistics.median(walls["two"])
    print(f"two_over_one_half={statistics.median(walls['one_half']) / statistics.median(walls['two']):.3f}")
    print(f"speedup={speedup:.3f}")
    return speedup


if __name__ == "__main__":
    main()
