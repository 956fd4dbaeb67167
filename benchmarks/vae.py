"""VAE speed: median train-step time at batch 32 and decode throughput at batch 256, with parameter counts.

A train step is what the Trainer runs per batch: encode, decode, loss, backward, gradient clipping at 1.0 and an
Adam step. Decoding is ``VAEModule.decode`` (latents to flat parameters and obs normalisers in archive units)
under ``torch.inference_mode``. Inputs are random in the archive's shapes (speed does not depend on the values).
The last line printed is ``train_step_s=<median> decode_per_s=<rate>``.

    python benchmarks/vae.py --spec walker2d --ghn-hidden 16
    python benchmarks/vae.py --spec humanoid --ghn-hidden 16

The research code's design, measured on a 2-core machine of this kind (torch 2.13, 2 threads, batch 32, GHN16):
train step 0.79 s (walker2d) and 2.08 s (humanoid); decode 481 and 155 policies/s at batch 256.

The train step is also timed with the encoder's patch layer run as the strided convolution it is equivalent to,
beside the default (``MatrixEncoder.patchify``: patches cut out and multiplied in one GEMM, channels-last output),
and the ratio printed. The 1000-step recipe's model (``--ghn-hidden 32 --latent-shape 16 4
4``, one thread) on a 2-core AMD EPYC: 0.096 s with the convolution, 0.065 s with the GEMM.

``--compile`` also times the step with the loss (encoder, decoder, both losses) under ``torch.compile`` (inductor).
It does not pay on the CPU: ``--threads 1 --ghn-hidden 32 --latent-shape 16 4 4 --compile`` gave 0.0725 s against
0.0710 eager (x0.98; 2-core AMD EPYC, torch 2.13.0+cpu, the other core busy), after 13 s compiling (139 s the
first time, on a cold inductor cache); the step is a few large GEMMs already, with little for fusion to save.

Where the time went there, and what this design does instead: every weight matrix was predicted at the largest
size and cut down (here each tile of rows has an exactly sized dictionary, so each decoder weight is used once per
policy and nothing is thrown away); new policy modules were built on every decode (here decoding is a few batched
GEMMs writing straight into the flat parameter vector); full-resolution CNNs ran over each matrix (here a patch
convolution shrinks each matrix to about 16 x 16 first). Adam uses the fused kernel.

On a shared CPU, OpenMP threads that spin while waiting for a descheduled partner can stretch a step several
times; ``OMP_WAIT_POLICY=PASSIVE`` (set before Python starts) shows the timings without that effect.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

#: Policy shapes of the benchmarked archives: ``(obs_dim, action_dim)``, hidden (128, 128).
SPECS: dict[str, tuple[int, int]] = {
    "walker2d": (17, 6),
    "humanoid": (244, 17),  # current Brax humanoid
    "humanoid_ppga": (227, 17),  # the paper's (PPGA's) humanoid
}

#: The research code's timings (see the module docstring), by spec.
RESEARCH_CODE = {"walker2d": (0.79, 481.0), "humanoid": (2.08, 155.0)}


def _timed(fn: Callable[[], Any], repeats: int, warmup: int = 2) -> list[float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


@contextlib.contextmanager
def _patch_by_convolution() -> Iterator[None]:
    """Every matrix encoder runs its patch layer as ``nn.Conv2d`` (the layer's own module) while inside."""
    import torch.nn.functional as F

    from lightning_pdiff.models.vae.torch_model import MatrixEncoder

    def by_conv(self: MatrixEncoder, w: Any) -> Any:
        x = w.unsqueeze(1)
        return self.patch(F.pad(x, self.pad) if any(self.pad) else x)

    gemm = MatrixEncoder.patchify
    MatrixEncoder.patchify = by_conv  # type: ignore[method-assign]
    try:
        yield
    finally:
        MatrixEncoder.patchify = gemm  # type: ignore[method-assign]


def main(args: Sequence[str] | None = None) -> tuple[float, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spec", choices=sorted(SPECS), default="walker2d")
    parser.add_argument("--ghn-hidden", type=int, default=16)
    parser.add_argument("--code-dim", type=int, default=None, help="decoder code size (default 8 * ghn-hidden)")
    parser.add_argument("--head-hidden", type=int, default=None, help="decoder head width (default 4 * ghn-hidden)")
    parser.add_argument("--latent-shape", type=int, nargs=3, default=None, help="e.g. 16 4 4 (default: the module's)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--decode-batch", type=int, default=256)
    parser.add_argument("--functional-weight", type=float, default=0.0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--compile", action="store_true", help="also time the step with the loss under torch.compile (minutes to compile)"
    )
    ns = parser.parse_args(args)

    import torch

    from lightning_pdiff.archive.spec import PolicySpec
    from lightning_pdiff.models.compression import count_parameters
    from lightning_pdiff.models.vae import VAEModule

    torch.set_num_threads(ns.threads)
    torch.manual_seed(ns.seed)
    obs, act = SPECS[ns.spec]
    spec = PolicySpec(obs, act)
    module = VAEModule.from_spec(
        spec,
        ghn_hidden=ns.ghn_hidden,
        **({"latent_shape": tuple(ns.latent_shape)} if ns.latent_shape else {}),
        code_dim=ns.code_dim,
        head_hidden=ns.head_hidden,
        normalize=True,
        functional_weight=ns.functional_weight,
        lr_schedule="constant",  # the step is timed without a trainer, so no schedule
    )
    # Plausible statistics so every normalisation op runs as in training.
    p = spec.num_params
    module.vae.normalizer.fit(torch.zeros(p), torch.full((p,), 0.1), torch.randn(64, obs), torch.rand(64, obs) + 0.5)
    b = ns.batch_size
    batch = {
        "params": 0.1 * torch.randn(b, spec.num_params),
        "obs_mean": torch.randn(b, obs),
        "obs_var": torch.rand(b, obs) + 0.5,
    }
    optimizer = module.configure_optimizers()

    def loss(batch: dict[str, Any]) -> Any:
        return module.compute_losses(batch).loss

    def step_with(loss_fn: Callable[[dict[str, Any]], Any]) -> Callable[[], None]:
        def train_step() -> None:
            optimizer.zero_grad(set_to_none=True)
            loss_fn(batch).backward()
            torch.nn.utils.clip_grad_norm_(module.parameters(), 1.0)
            optimizer.step()

        return train_step

    module.train()
    train_times = _timed(step_with(loss), ns.repeats)
    with _patch_by_convolution():
        conv_times = _timed(step_with(loss), ns.repeats)
    if ns.compile:
        compiled = step_with(torch.compile(loss))
        t0 = time.perf_counter()
        compiled()  # the first call compiles
        compile_s = time.perf_counter() - t0
        compiled_times = _timed(compiled, ns.repeats)

    z = torch.randn(ns.decode_batch, *module.latent_shape)
    module.eval()

    def decode() -> None:
        with torch.inference_mode():
            module.decode(z)

    decode_times = _timed(decode, ns.repeats)
    train_s = statistics.median(train_times)
    decode_rate = ns.decode_batch / statistics.median(decode_times)

    enc = count_parameters(module.vae.encoder)
    dec = module.decoder_num_params()
    # The CPU may be shared: the load average and OpenMP's wait policy say how far the timings can be trusted.
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(
        f"torch {torch.__version__}, threads={torch.get_num_threads()}, load average {load}, "
        f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}"
    )
    print(f"spec={ns.spec} ({spec.describe()}), policy params={spec.num_params:,}")
    print(
        f"ghn_hidden={ns.ghn_hidden} head_hidden={module.vae.decoder.hypernet.head_hidden} "
        f"code_dim={module.vae.decoder.hypernet.code_dim}"
    )
    print(f"params: encoder={enc:,} decoder={dec:,} total={enc + dec:,} (+{2 * spec.num_params:,} stat buffers)")
    print(
        f"train step (batch {b}): median {train_s:.4f} s, min {min(train_times):.4f} s over {ns.repeats}; "
        f"decode (batch {ns.decode_batch}): median {statistics.median(decode_times):.4f} s"
    )
    conv_s = statistics.median(conv_times)
    print(f"train step with the patch layer as a convolution: median {conv_s:.4f} s (x{conv_s / train_s:.2f} the default)")
    if ns.compile:
        comp_s = statistics.median(compiled_times)
        print(
            f"train step with the loss under torch.compile: median {comp_s:.4f} s (x{train_s / comp_s:.2f} the "
            f"default's speed), after {compile_s:.0f} s compiling"
        )
    ref = RESEARCH_CODE.get(ns.spec)
    if ref is not None:
        print(
            f"vs research code ({ref[0]} s, {ref[1]:.0f}/s): train step x{ref[0] / train_s:.1f} faster, "
            f"decode x{decode_rate / ref[1]:.1f} faster"
        )
    print(f"train_step_s={train_s:.4f} decode_per_s={decode_rate:.0f}")
    return train_s, decode_rate


if __name__ == "__main__":
    main()
