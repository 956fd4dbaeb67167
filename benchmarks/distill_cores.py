"""What the second core is best used for in ``pdiff distill``: one stage's training, timed three ways.

Each variant runs one stage of the distill plan of ``--archive`` (``pdiff distill ARCHIVE --print-plan``) as an
ordinary ``pdiff fit`` for ``--steps`` optimiser steps with no rollouts, in a fresh process:

- ``threads1``: one torch intra-op thread (``--threads 1``, distill's default) on one core (``taskset``);
- ``threads1_free``: the same, not pinned (the OS may move it, the other core idle);
- ``threads2``: two intra-op threads on both cores;
- ``ddp2``: two DDP processes on the CPU (gloo), each one thread and half the batch, so that the global batch and
  the optimiser steps per epoch stay the recipe's.

It prints each variant's wall time (process start to exit) and its steps per second past the first epoch (read
from the fit's progress lines), then the ratios to ``threads1``. Run it with both cores free:

    python benchmarks/distill_cores.py --archive data/walker2d_cma_50x50_t1000.safetensors --stage 1
    python benchmarks/distill_cores.py --archive data/walker2d_cma_50x50_t1000.safetensors --stage 3

The figures are in docs/performance.md ("Distilling on two cores").
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import yaml

from lightning_pdiff.archive.files import write_atomic

VARIANTS = ("threads1", "threads1_free", "threads2", "ddp2")


def stage_config(archive: str, stage: int, root: Path) -> dict:
    """Stage ``stage`` of the default plan for ``archive`` (its inputs from earlier stages dropped)."""
    out = subprocess.run([sys.executable, "-m", "lightning_pdiff.cli.main", "distill", archive, "--out",
                          str(root / "plan"), "--print-plan"], check=True, capture_output=True, text=True).stdout
    config = [d for d in yaml.safe_load_all(out) if d][stage - 1]
    init = config["model"].get("init_args", {})
    init.pop("init_weights", None)
    if "vae_checkpoint" in init:
        raise SystemExit("--stage: the LDM stage needs stage 3's checkpoint; time a VAE stage (1, 2 or 3)")
    return config


def run_variant(name: str, config: dict, steps: int, root: Path) -> dict:
    run = root / name
    shutil.rmtree(run, ignore_errors=True)
    run.mkdir(parents=True)
    config = json.loads(json.dumps(config))
    config["trainer"].update({"max_steps": steps, "default_root_dir": str(run), "enable_checkpointing": True})
    config["rollout"] = {"every_n_epochs": 100_000}
    threads = 2 if name == "threads2" else 1
    if name == "ddp2":
        config["trainer"].update({"strategy": "ddp", "devices": 2, "accelerator": "cpu"})
        config["data"]["init_args"]["batch_size"] //= 2
    file = run / "config.yaml"
    write_atomic(file, yaml.safe_dump(config, sort_keys=False))
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    cmd = [sys.executable, "-m", "lightning_pdiff.cli.main", "fit", "--config", str(file)]
    if name == "threads1":
        cmd = ["taskset", "-c", "0", *cmd]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{name}: pdiff fit exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return {"variant": name, "wall_s": wall, "steps": steps}


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--archive", default="data/walker2d_cma_50x50_t1000.safetensors")
    parser.add_argument("--stage", type=int, default=1, help="the plan's stage (a VAE stage: 1, 2 or 3)")
    parser.add_argument("--steps", type=int, default=780, help="optimiser steps per variant (default 20 epochs of "
                        "the shipped archive)")
    parser.add_argument("--short-steps", type=int, default=78, help="a second, short run per variant: its wall "
                        "time is the start-up and first-epoch cost subtracted from the long run's")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)
    root = Path(tempfile.mkdtemp(prefix="distill_cores_"))
    try:
        config = stage_config(args.archive, args.stage, root)
        rows = []
        for name in args.variants:
            short = run_variant(name, config, args.short_steps, root)
            long = run_variant(name, config, args.steps, root)
            rate = (args.steps - args.short_steps) / (long["wall_s"] - short["wall_s"])
            rows.append({"variant": name, "wall_s": long["wall_s"], "startup_s": short["wall_s"],
                         "steps_per_s": rate})
            print(f"{name:<14} {args.steps} steps in {long['wall_s']:6.1f} s ({args.short_steps} steps: "
                  f"{short['wall_s']:5.1f} s)  ->  {rate:6.2f} steps/s", flush=True)
        base = next((r["steps_per_s"] for r in rows if r["variant"] == "threads1"), rows[0]["steps_per_s"])
        print("ratios to threads1: " + ", ".join(f"{r['variant']} x{r['steps_per_s'] / base:.2f}" for r in rows))
        result = {"archive": args.archive, "stage": args.stage, "steps": args.steps, "rows": rows}
        if args.json:
            write_atomic(args.json, json.dumps(result, indent=2) + "\n")
        return result
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
