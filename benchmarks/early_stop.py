"""Early-stopping rollouts: the evaluator stopping once every episode of a batch is done, against the same
evaluator scanning all ``T`` steps, on the same policies in one run.

Two batches: PPGA-initialised actors (they fall within a few dozen steps, as most candidates of a young archive
do) and the shipped archive's elites (they survive its 250 steps and fall before 1000), at ``T = 1000``.
Results are checked equal; the last line is ``early_stop_speedup_young=<x> early_stop_speedup_elites=<y>``
(full-scan time over early-stop time). A compiled batch runs as long as its longest-lived episode, so one
survivor among 128 episodes keeps the whole batch stepping.

    python benchmarks/early_stop.py --policies 64 --episodes 2 --episode-length 1000
"""

from __future__ import annotations

import argparse
import statistics
import sys
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from rollout import _timed_pair  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(args: Sequence[str] | None = None) -> float:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", type=int, default=64)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--episode-length", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    ns = parser.parse_args(args)

    import numpy as np

    from lightning_pdiff.archive import load_archive
    from lightning_pdiff.evaluation.evaluator import Evaluator
    from lightning_pdiff.qd.generator import initial_policies

    archive = load_archive(ROOT / "data" / "walker2d_me_25x25.safetensors")
    b, e, t = ns.policies, ns.episodes, ns.episode_length
    sub = archive.select(np.linspace(0, len(archive) - 1, b).astype(int))
    batches = {
        "young (PPGA-initialised actors)": (initial_policies(sub.spec, b, 0), np.zeros_like(sub.obs_mean),
                                            np.ones_like(sub.obs_var)),
        "shipped 250-step elites": (np.asarray(sub.params), sub.obs_mean, sub.obs_var),
    }
    kw = dict(num_policies=b, num_episodes=e, episode_length=t)
    full = Evaluator("walker2d", sub.spec, early_stop=False, **kw)
    early = Evaluator("walker2d", sub.spec, early_stop=True, **kw)
    full.compile()
    early.compile()
    print(f"walker2d spring, {b} policies x {e} episodes, T={t}")
    speedups = []
    for name, (params, mean, var) in batches.items():
        a, c = full.evaluate(params, mean, var, seed=0), early.evaluate(params, mean, var, seed=0)
        np.testing.assert_array_equal(a.episode_lengths, c.episode_lengths)
        np.testing.assert_allclose(a.episode_returns, c.episode_returns, rtol=1e-6)
        times = _timed_pair(lambda p=params, m=mean, v=var: full.evaluate(p, m, v, seed=0),
                            lambda p=params, m=mean, v=var: early.evaluate(p, m, v, seed=0), ns.repeats)
        fs, es = statistics.median(times["a_wall"]), statistics.median(times["b_wall"])
        speedups.append(fs / es)
        print(f"{name:34s} longest episode {a.episode_lengths.max():4d} steps, mean {a.episode_lengths.mean():6.1f}: "
              f"full scan {fs:.3f} s, early stop {es:.3f} s, speedup {fs / es:.2f}x (results equal)")
    print(f"early_stop_speedup_young={speedups[0]:.2f} early_stop_speedup_elites={speedups[1]:.2f}")
    return speedups[1]


if __name__ == "__main__":
    main()
