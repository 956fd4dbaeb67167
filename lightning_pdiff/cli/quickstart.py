"""``pdiff quickstart``: train the VAE, then the LDM on it, on the shipped walker2d archive (CPU-sized).

It runs the two Lightning fits that ``conf/quickstart/vae.yaml`` and ``conf/quickstart/ldm.yaml`` describe (the
second gets the first's last checkpoint), then prints the final rollout metrics of both and where the
TensorBoard logs and checkpoints are. The same fits by hand::

    pdiff fit --config conf/quickstart/vae.yaml
    pdiff fit --config conf/quickstart/ldm.yaml --model.init_args.vae_checkpoint runs/quickstart/vae/checkpoints/last.ckpt
"""

from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path
from typing import TYPE_CHECKING

from lightning_pdiff.cli import interrupt

if TYPE_CHECKING:  # imported when the command runs: building the `pdiff` parser must not load Lightning
    from lightning.pytorch import Trainer
    from lightning.pytorch.cli import LightningCLI

METRICS = ("reward_ratio", "measure_js_divergence", "mean_error_in_measure")


def _fit(config: str, extra: list[str]) -> LightningCLI:
    from lightning_pdiff.cli.lightning import build_cli

    return build_cli(["fit", "--config", config, *extra], exit_on_error=False)


def _rollout_metrics(cli: LightningCLI) -> dict[str, float]:
    from lightning_pdiff.callbacks import RolloutEvaluation

    for cb in cli.trainer.callbacks:
        if isinstance(cb, RolloutEvaluation):
            return dict(cb.last_metrics)
    return {}


def last_checkpoint(trainer: Trainer) -> str:
    """The ``last.ckpt`` a fit wrote (:func:`~lightning_pdiff.cli.interrupt_fit.last_checkpoint`).

    Raises:
        RuntimeError: it wrote none.
    """
    from lightning_pdiff.cli.interrupt_fit import last_checkpoint as written

    path = written(trainer)
    if path is None:
        raise RuntimeError("the fit wrote no last.ckpt: give one ModelCheckpoint save_last: true")
    return path


def cmd_quickstart(args: argparse.Namespace) -> int:
    import torch

    from lightning_pdiff.archive.files import write_atomic

    # Two intra-op threads stall on models this small while other processes (JAX's rollouts among them) load the
    # machine, and gain little when it is idle: one thread is the safe default (docs/results.md, "Benchmarks").
    torch.set_num_threads(args.threads)
    extra = [f"--data.init_args.archive_path={args.archive}"] if args.archive else []
    # Ctrl-C during the VAE's fit: quickstart starts over. During the LDM's: the VAE is trained, and its fit by
    # hand goes on from there.
    progress = interrupt.current()
    progress.go_on("run the same command again (quickstart starts over)")
    vae = _fit(args.vae_config, extra)
    vae_ckpt = last_checkpoint(vae.trainer)
    ldm_args = [*extra, f"--model.init_args.vae_checkpoint={vae_ckpt}"]
    progress.keep(f"the trained VAE {vae_ckpt}", key="vae")
    progress.keep(None, key=interrupt.FIT_KEY)  # the VAE fit's own note, said above
    progress.go_on(None)
    progress.command = shlex.join(["pdiff", "fit", "--config", args.ldm_config, *ldm_args])
    ldm = _fit(args.ldm_config, ldm_args)
    ldm_ckpt = last_checkpoint(ldm.trainer)
    summary = {
        "vae": {"checkpoint": vae_ckpt, "log_dir": vae.trainer.logger.log_dir, **_rollout_metrics(vae)},
        "ldm": {"checkpoint": ldm_ckpt, "log_dir": ldm.trainer.logger.log_dir, **_rollout_metrics(ldm)},
    }
    root = Path(ldm.trainer.logger.save_dir)
    write_atomic(root / "summary.json", json.dumps(summary, indent=2))
    lines = ["", "quickstart finished (rollouts of the CVT subset, originals and generated policies side by side):"]
    for name in ("vae", "ldm"):
        s = summary[name]
        values = "  ".join(f"{m} {s[m]:.4f}" for m in METRICS if m in s)
        lines.append(f"  {name.upper():4s} {values}")
    lines += [
        f"  checkpoints: {vae_ckpt}",
        f"               {ldm_ckpt}",
        f"  TensorBoard: tensorboard --logdir {root}",
        f"  summary:     {root / 'summary.json'}",
    ]
    print("\n".join(lines))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("quickstart", help="train the VAE then the LDM on the shipped walker2d archive (2-core CPU)")
    p.add_argument("--vae-config", default="conf/quickstart/vae.yaml")
    p.add_argument("--ldm-config", default="conf/quickstart/ldm.yaml")
    p.add_argument("--archive", help="train on another archive instead of the configs' one")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1 is fastest for these sizes)")
    p.set_defaults(func=cmd_quickstart)
