"""Rollout throughput against chunk size: one large compiled call per batch against several small ones.

``pdiff evaluate`` chooses its chunk (policies per compiled call) from a memory budget, which on a 1,000-elite
archive at a few episodes is the whole archive in one call. This benchmark rolls the same ``--policies`` random
PPGA-shaped actors out on one device with the budget's chunk and with each ``--chunks`` size, called in turn after
a warm-up each, and prints steps/s side by side. A smaller chunk changes the last bits of the results (another
compiled program), never the protocol.

    python benchmarks/chunk.py --env halfcheetah --policies 256 --episodes 2 --chunks 64 128

The last line printed is ``speedup=<budget chunk wall time / best small chunk's>``.

Measured on a 2-core AMD EPYC (AVX2; jax 0.10.2, the lock), the command above with ``--repeats 1``, on a core
shared with the test suite (so the absolute steps/s are about half an idle core's; the three were called in
turn): budget chunk (256) 192.0 s, 2,667 steps/s; chunk 128 150.0 s, 3,413 steps/s; chunk 64 120.4 s, 4,252
steps/s; speedup x1.594. The largest change of one random actor's return between two chunk sizes was 136 (of
returns in the hundreds to thousands): at 1000 steps the last-bit differences grow, as between two CPUs.
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Sequence


def main(args: Sequence[str] | None = None) -> float:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="halfcheetah")
    parser.add_argument("--policies", type=int, default=256)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--episode-length", type=int, default=1000)
    parser.add_argument("--chunks", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--repeats", type=int, default=2)
    ns = parser.parse_args(args)

    import numpy as np
    from _evaluators import nudged_actors, print_header, time_in_turn

    from lightning_pdiff.archive.spec import PolicySpec
    from lightning_pdiff.envs import get_env_spec
    from lightning_pdiff.evaluation.evaluator import Evaluator

    env_spec = get_env_spec(ns.env)
    spec = PolicySpec(env_spec.obs_dim, env_spec.action_dim)
    b = ns.policies
    params = nudged_actors(spec, b)
    common = dict(num_policies=b, num_episodes=ns.episodes, episode_length=ns.episode_length)
    evaluators = {"budget": Evaluator(ns.env, spec, **common)}
    for c in ns.chunks:
        evaluators[f"chunk{c}"] = Evaluator(ns.env, spec, chunk_size=c, **common)

    results, walls, compile_s = time_in_turn(evaluators, params, ns.repeats)

    steps = print_header(ns, results["budget"])
    for name, ev in evaluators.items():
        wall = statistics.median(walls[name])
        moved = float(np.nanmax(np.abs(results[name].objectives - results["budget"].objectives)))
        print(f"{name:9s} chunk={ev.chunk_size:4d}  {wall:7.2f} s/batch  {steps / wall:9,.0f} steps/s  "
              f"(median of {ns.repeats}; compile {compile_s[name]:.0f} s; largest return change {moved:.3g})")
    best = min(statistics.median(walls[f"chunk{c}"]) for c in ns.chunks)
    speedup = statistics.median(walls["budget"]) / best
    print(f"speedup={speedup:.3f}")
    return speedup


if __name__ == "__main__":
    main()
