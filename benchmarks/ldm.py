"""Latent diffusion speed: median training-step time (measure and text conditioning) and DDIM sampling time.

Builds a walker2d-shaped fixture archive (PPGA 2x128 policies, 19,596 parameters) and a paper-size VAE
checkpoint, then times, at paper sizes (UNet base 64, (1, 2, 4), 600 cosine steps):

* a LatentDiffusionModule training step at batch 32 inside ``Trainer.fit`` (latents cached at fit start), with
  measure conditioning and with text conditioning (a random encoder of Flan-T5-Small's shape and the byte
  tokenizer, or ``--text-encoder DIR`` for a real local one), fine-tuned end to end;
* the bare UNet step (loss, backward, fused AdamW) for comparison with the research code's UNet alone, and at
  larger batches (``--batch-sizes``): on one thread of a 2-core AMD EPYC, batch 128 gave 1.86x and batch 256 2.50x
  the latents per CPU second of batch 32 here (4x4x4 latents); the 1000-step recipe's own UNet (16x4x4 latents,
  timed from its checkpoint) cost 1.62 ms per latent at batch 32, 0.94 at 128 and 0.85 at 256, which is why
  ``conf/walker2d_1000/ldm.yaml`` trains at 128;
* sampling 50 latents with 100 DDIM steps (eta 0), without guidance and with guidance (two passes per step),
  through the sampling path (:class:`~lightning_pdiff.models.ldm.sampling.SamplingUNet`), and once through the
  module's forward at every step (the reference path, ``fast=False``) for comparison.

The measure-conditioned timings run twice, same VAE, data and training settings: for the module defaults (our UNet
and the measured recipe, ``[default]``) and for the paper replica, the research code's UNet with the paper's
settings (``[replica]``, ``unet_options=RESEARCH_UNET`` and ``PAPER_SETTINGS`` as in ``conf/paper/``;
``--skip-replica`` leaves it out), then their ratios.

The research code on a 2-core machine of this kind: 0.33 s per step (it re-encoded every batch through the VAE;
its UNet alone 0.10 s) and 2.1 s for 50 latents x 100 DDIM steps.

Then the sampler table: 50 latents with DDIM and with DPM-Solver++(2M) at 100, 50, 20, 10 and 5 steps on one
thread, and with ``--checkpoint LDM.ckpt`` (a trained measure model) the latent recall of each over its training
archive (:mod:`lightning_pdiff.evaluation.latents`). The second-to-last line is
``train_step_s=<median measure-conditioned step> ddim_50x100_s=<unguided sampling time>`` of the default UNet,
with the replica's ``replica_train_step_s=... replica_ddim_50x100_s=...``; the last,
``default_sampler_50_s=<time>``: 50 latents with the default sampler and steps (the checkpoint's, else the
module's defaults, the measured recipe).

    python benchmarks/ldm.py --steps 30 --repeats 3 [--threads 0] [--checkpoint runs/.../last.ckpt]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch

from lightning_pdiff.archive import PolicySpec, save_archive
from lightning_pdiff.data import LatentDataModule, PolicyDataModule
from lightning_pdiff.models.compression import count_parameters
from lightning_pdiff.models.ldm import RESEARCH_UNET, LatentDiffusionModule
from lightning_pdiff.models.ldm.lightning_module import PAPER_SETTINGS
from lightning_pdiff.models.vae import VAEModule
from lightning_pdiff.testing.fixtures import make_archive

#: Flan-T5-Small's encoder shape (weights are not reachable offline; the timing only needs the shape).
FLAN_T5_SMALL_SHAPE = dict(
    vocab_size=32128, d_model=512, d_kv=64, d_ff=1024, num_layers=8, num_heads=6, feed_forward_proj="gated-gelu"
)


class StepTimer(L.Callback):
    """Wall time of every training batch (forward, backward, optimiser step, logging)."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self._t0 = 0.0

    def on_train_batch_start(self, *args: Any) -> None:
        self._t0 = time.perf_counter()

    def on_train_batch_end(self, *args: Any) -> None:
        self.times.append(time.perf_counter() - self._t0)


def _trainer(max_steps: int, callbacks: list[L.Callback] | None = None) -> L.Trainer:
    return L.Trainer(
        max_steps=max_steps,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=0,
        callbacks=callbacks,
    )


def _timed_wall_cpu(fn: Callable[[], Any], repeats: int) -> tuple[float, float]:
    """Median wall time and median process CPU time of ``fn`` after one warm-up call. On a shared machine the
    CPU time is what the run would take on an idle core (with one thread)."""
    fn()
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def _fit_steps(model: LatentDiffusionModule, dm: LatentDataModule, steps: int, warmup: int) -> float:
    timer = StepTimer()
    _trainer(steps + warmup, [timer]).fit(model, dm)
    return statistics.median(timer.times[warmup:])


def _bare_unet_step(model: LatentDiffusionModule, repeats: int, batch: int = 32) -> tuple[float, float]:
    """Loss + backward + fused AdamW on random latents at ``batch``: the UNet alone, no Lightning loop."""
    opt = torch.optim.AdamW(model.diffusion.parameters(), lr=1e-3, fused=True)
    z, m = torch.randn(batch, *model.latent_shape), torch.rand(batch, 2)
    model.train()

    def step() -> None:
        loss = model.diffusion.loss(z, m)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return _timed_wall_cpu(step, repeats)


def _time_unet(
    name: str, model: LatentDiffusionModule, dm: LatentDataModule, measures: torch.Tensor, ns: argparse.Namespace
) -> dict[str, float]:
    """Train-step, bare-step and sampling times of one measure-conditioned model, printed with ``name``."""
    unet_n, cond_n = count_parameters(model.unet), count_parameters(model.conditioner)
    print(f"[{name}] params: unet={unet_n:,} measure_conditioner={cond_n:,}")
    c0 = time.process_time()
    step = _fit_steps(model, dm, ns.steps, ns.warmup)
    fit_cpu = time.process_time() - c0
    print(f"[{name}] train step, measures, batch 32 (Trainer.fit, cached latents): median {step:.4f} s "
          f"(the whole fit, including setup and encoding the archive once: {fit_cpu:.1f} s process CPU)")
    bare, bare_cpu = _bare_unet_step(model, ns.steps)
    print(f"[{name}] bare UNet step (loss + backward + fused AdamW), batch 32: median {bare:.4f} s "
          f"(process CPU {bare_cpu:.4f} s)")
    for batch in ns.batch_sizes:
        if batch != 32:
            wall, cpu = _bare_unet_step(model, ns.steps, batch)
            print(f"[{name}] bare UNet step, batch {batch}: median {wall:.4f} s (process CPU {cpu:.4f} s), "
                  f"{1e3 * cpu / batch:.3f} ms per latent, x{(bare_cpu / 32) / (cpu / batch):.2f} the latents per "
                  "CPU second of batch 32")
    model.eval()
    sample_s, sample_cpu = _timed_wall_cpu(
        lambda: model.sample_latents(measures, num_steps=100, guidance_scale=1.0, sampler="ddim"), ns.repeats
    )
    guided_s, guided_cpu = _timed_wall_cpu(
        lambda: model.sample_latents(measures, num_steps=100, guidance_scale=2.0, sampler="ddim"), ns.repeats
    )
    plain_s, plain_cpu = _timed_wall_cpu(
        lambda: model.diffusion.sample(measures, model.latent_shape, 1.0, 100, 0.0, fast=False, sampler="ddim"),
        ns.repeats,
    )
    print(f"[{name}] sample 50 latents x 100 DDIM steps: wall {sample_s:.3f} s (process CPU {sample_cpu:.3f} s)")
    print(f"[{name}]   module forward at every step (fast=False): wall {plain_s:.3f} s (process CPU {plain_cpu:.3f} s)")
    print(f"[{name}]   with guidance (2 passes per step, batched): wall {guided_s:.3f} s "
          f"(process CPU {guided_cpu:.3f} s)")
    return dict(params=unet_n + cond_n, step=step, bare=bare, sample=sample_s, plain=plain_s)


def main(args: Sequence[str] | None = None) -> tuple[float, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30, help="timed training steps per conditioning")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3, help="sampling runs (median)")
    parser.add_argument("--elites", type=int, default=512)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[32, 64, 128, 256],
                        help="the bare UNet step is also timed at these batch sizes (cost per latent)")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (0: torch's choice). One by default: on cores shared with other jobs a second OpenMP "
        "thread mostly waits for a descheduled peer, which made steps 4x and sampling 15x slower here",
    )
    parser.add_argument("--text-encoder", default=None, help="a local encoder folder instead of the random T5")
    parser.add_argument("--skip-text", action="store_true")
    parser.add_argument("--skip-replica", action="store_true", help="time only our default UNet")
    parser.add_argument("--checkpoint", help="a trained measure LDM: the sampler table also reports its latent recall "
                                             "over its training archive (without: times only)")
    parser.add_argument("--archive", help="the archive for --checkpoint's recall (default: the one it records)")
    ns = parser.parse_args(args)
    if ns.threads > 0:
        torch.set_num_threads(ns.threads)
    torch.manual_seed(0)

    with tempfile.TemporaryDirectory(prefix="pdiff_ldm_bench_") as tmp:
        d = Path(tmp)
        spec = PolicySpec(obs_dim=17, action_dim=6, hidden_sizes=(128, 128))
        archive = make_archive(ns.elites, spec=spec, grid_dims=(50, 50), seed=0, labels=True)
        archive_path = save_archive(archive, d / "walker2d.safetensors")
        vae = VAEModule.from_spec(spec, ghn_hidden=16)  # paper sizes: GHN16, (4, 4, 4) latent
        trainer = _trainer(1)
        trainer.fit(vae, PolicyDataModule(str(archive_path), batch_size=32))
        trainer.save_checkpoint(d / "vae.ckpt")

        dm = LatentDataModule(str(archive_path), batch_size=32)
        measures = torch.rand(50, 2, generator=torch.Generator().manual_seed(0))
        print(f"threads={torch.get_num_threads()} policy_params={spec.num_params} elites={ns.elites}")
        model = LatentDiffusionModule(str(d / "vae.ckpt"), measure_dim=2)
        print(f"params: vae_frozen={count_parameters(model.vae):,} (not trained here)")
        default = _time_unet("default", model, dm, measures, ns)
        decode_s, decode_cpu = _timed_wall_cpu(lambda: model.vae.decode(torch.randn(50, *model.latent_shape)), 3)
        print(f"VAE decoding of 50 latents: wall {decode_s:.3f} s (process CPU {decode_cpu:.3f} s)")
        step_measures, sample_s = default["step"], default["sample"]
        default_s = sampler_table(ns, model)
        if not ns.skip_replica:
            torch.manual_seed(0)
            replica_model = LatentDiffusionModule(
                str(d / "vae.ckpt"), measure_dim=2, unet_options=RESEARCH_UNET, **PAPER_SETTINGS
            )
            replica = _time_unet("replica", replica_model, dm, measures, ns)
            del replica_model
            print(
                "replica / default: params x{:.2f}, train step x{:.2f}, bare step x{:.2f}, sampling x{:.2f}, "
                "plain-forward sampling x{:.2f}".format(
                    *(replica[k] / default[k] for k in ("params", "step", "bare", "sample", "plain"))
                )
            )

        if not ns.skip_text:
            text_dm = LatentDataModule(str(archive_path), batch_size=32, use_labels=True)
            if ns.text_encoder:
                text_model = LatentDiffusionModule(
                    str(d / "vae.ckpt"), conditioning="text", text_encoder=ns.text_encoder, local_files_only=True
                )
                source = ns.text_encoder
            else:
                text_model = LatentDiffusionModule(
                    str(d / "vae.ckpt"), conditioning="text", text_encoder_config=FLAN_T5_SMALL_SHAPE
                )
                source = "random T5 of Flan-T5-Small's shape, byte tokenizer"
            enc_n = count_parameters(text_model.conditioner.encoder)
            total = count_parameters(text_model.conditioner)
            print(f"params: text_conditioner={total:,} (encoder {enc_n:,}; {source})")
            step_text = _fit_steps(text_model, text_dm, ns.steps, ns.warmup)
            print(f"train step, text, batch 32 (encoder fine-tuned): median {step_text:.4f} s")

    last = f"train_step_s={step_measures:.4f} ddim_50x100_s={sample_s:.3f}"
    if not ns.skip_replica:
        last += f" replica_train_step_s={replica['step']:.4f} replica_ddim_50x100_s={replica['sample']:.3f}"
    print(last)
    print(f"default_sampler_50_s={default_s:.4f}")
    return step_measures, sample_s


#: The sampler table's rows: (sampler, steps).
SAMPLER_ROWS = [(kind, n) for kind in ("ddim", "dpm_solver") for n in (100, 50, 20, 10, 5)]


def sampler_table(ns: argparse.Namespace, untrained: LatentDiffusionModule) -> float:
    """Time for 50 latents (one thread, median of ``--repeats``) and, with ``--checkpoint``, latent recall over
    the model's training archive, for DDIM and DPM-Solver++(2M) at 100, 50, 20, 10 and 5 steps. Without a
    checkpoint the times are those of ``untrained`` (speed does not depend on the weights). Returns the time of
    the model's default sampler and steps (``sampler``, ``num_sampling_steps``)."""
    from lightning_pdiff.evaluation.latents import latent_recall

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model, archive = untrained, None
        if ns.checkpoint:
            from lightning_pdiff.archive import load_archive
            from lightning_pdiff.models.loading import load_model

            loaded = load_model(ns.checkpoint)
            model = loaded.model
            archive = load_archive(ns.archive or loaded.training_archive())
            measures = torch.from_numpy(np.asarray(archive.measures[:50], dtype=np.float32))
            print(f"sampler table, {ns.checkpoint}: 50 latents on 1 thread; recall over all {len(archive)} elites")
        else:
            measures = torch.rand(50, 2, generator=torch.Generator().manual_seed(0))
            print("sampler table, untrained default UNet: 50 latents on 1 thread (--checkpoint adds recall)")
        print(f"{'sampler':11s} {'steps':>5s} {'50 latents s':>12s} {'recall':>7s} {'median rel err':>14s}")
        times = {}
        for kind, n in SAMPLER_ROWS:
            times[(kind, n)] = _timed_wall_cpu(
                lambda n=n, kind=kind: model.sample_latents(measures=measures, num_steps=n, sampler=kind, seed=0),
                ns.repeats)[0]
            row = f"{kind:11s} {n:5d} {times[(kind, n)]:12.4f}"
            if archive is not None:
                rec = latent_recall(model, archive, num_steps=n, sampler=kind)
                row += f" {rec['recall']:7.3f} {rec['median_relative_error']:14.3f}"
            print(row)
        # The checkpoint's, else the untrained module's: the measured recipe's (the module defaults).
        default = (str(model.hparams.get("sampler", "ddim")), int(model.hparams.num_sampling_steps))
        if default not in times:
            times[default] = _timed_wall_cpu(lambda: model.sample_latents(
                measures=measures, num_steps=default[1], sampler=default[0], seed=0), ns.repeats)[0]
        print(f"default sampler: {default[0]}, {default[1]} steps")
        return times[default]
    finally:
        torch.set_num_threads(threads)


if __name__ == "__main__":
    main()
