"""Shared by the evaluator benchmarks (``devices.py``, ``chunk.py``): the actors they roll out and the timed loop."""

from __future__ import annotations

import time
from typing import Any


def nudged_actors(spec: Any, count: int) -> Any:
    """``count`` PPGA-initialised actors, each nudged as an emitter's candidates are, so that they differ."""
    import numpy as np
    import torch

    from lightning_pdiff.qd.generator import initial_policies

    rng = np.random.default_rng(0)
    noise = rng.standard_normal((count, spec.num_params)).astype(np.float32)
    params = initial_policies(spec, count, seed=0) + 0.02 * noise
    return torch.from_numpy(params.astype(np.float32))


def time_in_turn(evaluators: dict[str, Any], params: Any, repeats: int) -> tuple[dict, dict, dict]:
    """Compile each evaluator, warm each up, then time ``repeats`` calls of each in turn.

    Calling them in turn keeps a changing background load from favouring one. Returns the warm-up results, the
    wall times of the timed calls and the compile times, each keyed by the evaluators' names.
    """
    compile_s = {}
    for name, ev in evaluators.items():
        t0 = time.perf_counter()
        ev.compile()
        compile_s[name] = time.perf_counter() - t0
    results = {name: ev.evaluate(params, None, None, seed=0) for name, ev in evaluators.items()}
    walls: dict[str, list[float]] = {name: [] for name in evaluators}
    for _ in range(repeats):
        for name, ev in evaluators.items():
            t0 = time.perf_counter()
            ev.evaluate(params, None, None, seed=0)
            walls[name].append(time.perf_counter() - t0)
    return results, walls, compile_s


def print_header(ns: Any, result: Any) -> int:
    """Print the run's settings and platform; return the env steps one batch took (``result``'s)."""
    import os

    from lightning_pdiff.platform import xla_max_isa

    steps = int(result.episode_lengths.sum())
    print(f"env={ns.env} policies={ns.policies} episodes={ns.episodes} episode_length={ns.episode_length} "
          f"steps={steps:,} xla_cpu_max_isa={xla_max_isa() or 'native'} cores={os.cpu_count()}")
    return steps
