"""What best-of-K sampling buys: the measure error of ``pdiff sample --best-of K`` against K.

For ``--requests`` elites of the LDM's training archive (drawn with ``--seed``), the LDM is asked for their measures
K times (:func:`lightning_pdiff.evaluation.best_of.best_of`, one batch of K per request) and the kept policy's
distance to the request is recorded (measures scaled to the grid bounds). K = 1 is plain sampling. Prints the
mean and median error per K, and the share of kept policies alive at the last step; writes ``--out`` (JSON) with
the command, platform and per-request figures::

    python benchmarks/best_of.py --checkpoint runs/walker2d_1000/ldm/checkpoints/last.ckpt --ks 1 4 16 \\
        --requests 32 --episodes 4 --out reports/best_of_walker2d_1000.json
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="a measure-conditioned LDM")
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--requests", type=int, default=32, help="elites whose measures are requested")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="JSON report to write")
    ns = parser.parse_args(argv)

    from lightning_pdiff.archive.files import write_atomic
    from lightning_pdiff.evaluation.best_of import best_of
    from lightning_pdiff.evaluation.evaluator import Evaluator
    from lightning_pdiff.models.loading import load_generator, model_archive
    from lightning_pdiff.platform import platform_info

    loaded = load_generator(ns.checkpoint)
    _, archive = model_archive(loaded)
    rng = np.random.default_rng(ns.seed)
    rows = rng.choice(len(archive), min(ns.requests, len(archive)), replace=False)
    env = archive.env
    per_k: dict[str, Any] = {}
    for k in ns.ks:
        ev = Evaluator(env.name, archive.spec, num_policies=k, num_episodes=ns.episodes,
                       episode_length=env.episode_length, backend=env.backend)
        errors, alive = [], []
        for i, row in enumerate(rows):
            request = [float(m) for m in archive.measures[row]]
            chosen = best_of(loaded.model, request, k, ev, archive.grid.lower, archive.grid.upper, seed=ns.seed + i)
            errors.append(float(chosen.distances[chosen.chosen]))
            alive.append(bool(chosen.alive[chosen.chosen]))
        e = np.asarray(errors)
        per_k[str(k)] = {"mean_error": float(np.mean(e)), "median_error": float(np.median(e)),
                         "alive_share": float(np.mean(alive)), "errors": errors}
        print(f"K={k:3d}: mean measure error {np.mean(e):.4f}, median {np.median(e):.4f}, "
              f"{np.mean(alive):.1%} alive at step {env.episode_length} ({len(rows)} requests, {ns.episodes} episodes)")
    report = {"command": "python benchmarks/best_of.py " + " ".join(sys.argv[1:] if argv is None else argv),
              "checkpoint": ns.checkpoint, "archive": archive.source, "requests": [int(r) for r in rows],
              "episodes": ns.episodes, "per_k": per_k, "platform": platform_info()}
    if ns.out:
        write_atomic(ns.out, json.dumps(report, indent=1))
        print(f"wrote {ns.out}")
    return report


if __name__ == "__main__":
    main()
