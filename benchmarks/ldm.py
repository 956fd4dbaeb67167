"""Latent diffusion speed: median training-step time (measure and text conditioning) and DDIM sampling time.

Builds a walker2d-shaped fixture archive (PPGA 2x128 policies, 19,596 parameters) and a paper-size VAE
checkpoint, then times, at paper sizes (UNet base 64, (1, 2, 4), 600 cosine steps):

* a LatentDiffusionModule training step at batch 32 inside ``Trainer.fit`` (latents cached at fit start), with
  measure conditioning and with text conditioning (a random encoder of Flan-T5-Small's shape and the byte
  tokenizer, or ``--text-encoder DIR`` for a real local one), fine-tuned end to end;
* the bare UNet step (loss, backward, fused AdamW) for comparison with the research code's UNet alone;
* sampling 50 latents with 100 DDIM steps (eta 0), without guidance and with guidance (two passes per step),
  through the sampling path (:class:`~lightning_pdiff.models.ldm.unet.SamplingUNet`), and once through the
  module's forward at every step (the reference path, ``fast=False``) for comparison.

The research code on a 2-core machine of this kind: 0.33 s per step (it re-encoded every batch through the VAE;
its UNet alone 0.10 s) and 2.1 s for 50 latents x 100 DDIM steps. The last line printed is
``train_step_s=<median measure-conditioned step> ddim_50x100_s=<unguided sampling time>``.

    python benchmarks/ldm.py --steps 30 --repeats 3 [--threads 0]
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
import torch

from lightning_pdiff.archive import PolicySpec, save_archive
from lightning_pdiff.data import LatentDataModule, PolicyDataModule
from lightning_pdiff.models.compression import count_parameters
from lightning_pdiff.models.ldm import LatentDiffusionModule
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


def _timed(fn: Callable[[], Any], repeats: int) -> float:
    """Median wall time of ``fn`` after one warm-up call."""
    return _timed_wall_cpu(fn, repeats)[0]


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


def _bare_unet_step(model: LatentDiffusionModule, repeats: int) -> float:
    """Loss + backward + fused AdamW on random latents at batch 32: the UNet alone, no Lightning loop."""
    opt = torch.optim.AdamW(model.diffusion.parameters(), lr=1e-3, fused=True)
    z, m = torch.randn(32, *model.latent_shape), torch.rand(32, 2)
    model.train()

    def step() -> None:
        loss = model.diffusion.loss(z, m)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return _timed(step, repeats)


def main(args: Sequence[str] | None = None) -> tuple[float, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30, help="timed training steps per conditioning")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3, help="sampling runs (median)")
    parser.add_argument("--elites", type=int, default=512)
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (0: torch's choice). One by default: on cores shared with other jobs a second OpenMP "
        "thread mostly waits for a descheduled peer, which made steps 4x and sampling 15x slower here",
    )
    parser.add_argument("--text-encoder", default=None, help="a local encoder folder instead of the random T5")
    parser.add_argument("--skip-text", action="store_true")
    ns = parser.parse_args(args)
    if ns.threads > 0:
        torch.set_num_threads(ns.threads)
    torch.manual_seed(0)

    with tempfile.TemporaryDirectory(prefix="pdiff_ldm_bench_") as tmp:
        d = Path(tmp)
        spec = PolicySpec(obs_dim=17, action_dim=6, hidden_sizes=(128, 128))
        archive = make_archive(ns.elites, spec=spec, grid_dims=(50, 50), seed=0, labels=True)
        archive_path = save_archive(archive, d / "walker2d.safetensors")
        vae = VAEModule.from_spec(spec)  # paper sizes: GHN16, (4, 4, 4) latent
        trainer = _trainer(1)
        trainer.fit(vae, PolicyDataModule(str(archive_path), batch_size=32))
        trainer.save_checkpoint(d / "vae.ckpt")

        dm = LatentDataModule(str(archive_path), batch_size=32)
        model = LatentDiffusionModule(str(d / "vae.ckpt"), measure_dim=2)
        unet_n, cond_n = count_parameters(model.unet), count_parameters(model.conditioner)
        vae_n = count_parameters(model.vae)
        print(f"threads={torch.get_num_threads()} policy_params={spec.num_params} elites={ns.elites}")
        print(f"params: unet={unet_n:,} measure_conditioner={cond_n:,} vae_frozen={vae_n:,} (not trained here)")

        c0 = time.process_time()
        step_measures = _fit_steps(model, dm, ns.steps, ns.warmup)
        fit_cpu = time.process_time() - c0
        print(f"train step, measures, batch 32 (Trainer.fit, cached latents): median {step_measures:.4f} s "
              f"(the whole fit, including setup and encoding the archive once: {fit_cpu:.1f} s process CPU)")
        bare = _bare_unet_step(model, ns.steps)
        print(f"bare UNet step (loss + backward + fused AdamW), batch 32: median {bare:.4f} s")

        measures = torch.rand(50, 2, generator=torch.Generator().manual_seed(0))
        model.eval()
        sample_s, sample_cpu = _timed_wall_cpu(
            lambda: model.sample_latents(measures, num_steps=100, guidance_scale=1.0), ns.repeats
        )
        guided_s, guided_cpu = _timed_wall_cpu(
            lambda: model.sample_latents(measures, num_steps=100, guidance_scale=2.0), ns.repeats
        )
        decode_s, decode_cpu = _timed_wall_cpu(lambda: model.vae.decode(torch.randn(50, *model.latent_shape)), 3)
        plain_s, plain_cpu = _timed_wall_cpu(
            lambda: model.diffusion.sample(measures, model.latent_shape, 1.0, 100, 0.0, fast=False), ns.repeats
        )
        print(f"sample 50 latents x 100 DDIM steps: wall {sample_s:.3f} s (process CPU {sample_cpu:.3f} s)")
        print(f"  module forward at every step (fast=False): wall {plain_s:.3f} s (process CPU {plain_cpu:.3f} s)")
        print(f"  with guidance (2 passes per step, batched): wall {guided_s:.3f} s (process CPU {guided_cpu:.3f} s)")
        print(f"VAE decoding of 50 latents: wall {decode_s:.3f} s (process CPU {decode_cpu:.3f} s)")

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

    print(f"train_step_s={step_measures:.4f} ddim_50x100_s={sample_s:.3f}")
    return step_measures, sample_s


if __name__ == "__main__":
    main()
