"""Scale: training costs on memory-mapped humanoid archives of 1k, 4k and 10k elites, side by side in one run.

For each archive size a fresh process (pinned to the parent's CPUs, one torch thread) trains on a native
``.safetensors`` archive memory-mapped from disk and measures:

- the **VAE epoch** (batch 32, ``PolicyDataModule``, Lightning ``Trainer``: every training elite once) with a GHN16
  and a GHN32 decoder, after a 3-step warm-up fit;
- the **LDM's latent cache** (``LatentDiffusionModule.prepare_latents``: the frozen GHN16 VAE encodes every elite
  once) and the **LDM epoch** (paper UNet, batch 32, ``LatentDataModule``);
- the **rollout callback** (``callbacks.RolloutEvaluation``, CVT subset of 50 regions): its setup (the CVT
  subset) and one evaluation (reconstruct the subset with the VAE, roll originals and reconstructions out in
  Brax); the evaluation runs three times and the faster of the last two is reported (the first one traces the
  rollout and loads it from the persistent JAX cache, where the parent process compiled it);
- per phase: wall time, CPU time, bytes read from disk, and peak memory of the process, private (``RssAnon``,
  what the process allocated) and total (``VmHWM``, private plus the touched pages of the memory-mapped archive,
  which are reclaimable page cache). See ``benchmarks/_procstats.py``.

Every timed epoch (and the latent cache) starts with the archive's pages dropped from the page cache, so its
bytes read are what it needs from disk when the archive does not fit in RAM. Archives hold real PPGA-shaped
actors (``lightning_pdiff.testing.fixtures.make_archive``: 64 distinct actors, tiled; values do not change the
speed) with uniform random measures on a 100 x 100 grid, for the current Brax humanoid (244 obs, 17 actions,
50,082 parameters per policy, 196 kB).

Printed: one row per size, then the growth factors from the smallest to the largest size (time per elite
should stay constant; the rollout's time and the memory should not grow). The last line is
``epoch_s_per_1k_elites_growth=<worst largest/smallest ratio of per-elite epoch time over VAE16, VAE32 and LDM>
rss_growth=<largest/smallest ratio of the process's peak private RSS>``. The epoch time there is the training
process's CPU time (``--growth-clock wall`` for wall time; both are printed): it is single-threaded and loads its
data in-process, so CPU time is all its work except waiting for the disk, which the bytes-read columns show
separately; on a CPU shared with other jobs its wall time moves with their load (two runs here: x0.87-1.36 wall,
x0.98-1.13 CPU for the same code).

    python benchmarks/scale.py                                  # 1000 4000 10000 elites, 1 epoch each
    python benchmarks/scale.py --sizes 200 400 --rollout-length 20   # a quick look
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import _procstats as ps  # noqa: E402

#: Per-elite epoch timings whose growth the last line reports (the worst of them).
EPOCH_KEYS = ("vae16_epoch", "vae32_epoch", "ldm_epoch")


# ----------------------------------------------------------------------------------------------------- child
def _epoch_timer(archive_path: str, mapped: list[Any]) -> Any:
    """A callback recording a :class:`~_procstats.Phase` per training epoch, each started on a cold page cache."""
    import lightning as L

    class EpochTimer(L.Callback):
        def __init__(self) -> None:
            self.epochs: list[dict[str, float]] = []
            self._phase: ps.Phase | None = None
            self.batches = 0

        def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
            ps.drop_file_cache(archive_path, *mapped)
            self.batches = 0
            self._phase = ps.Phase().__enter__()

        def on_train_batch_end(self, *args: Any) -> None:
            self.batches += 1

        def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
            assert self._phase is not None
            self._phase.__exit__(None, None, None)
            self.epochs.append({**self._phase.result(), "batches": self.batches})

    return EpochTimer()


def _trainer(callbacks: list[Any], **kwargs: Any) -> Any:
    import lightning as L

    return L.Trainer(
        accelerator="cpu", devices=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
        enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0, callbacks=callbacks, **kwargs,
    )


def child(ns: argparse.Namespace) -> dict[str, Any]:
    """Every measurement for one archive (runs in its own process)."""
    import gc
    import warnings

    import torch

    torch.set_num_threads(ns.threads)
    warnings.filterwarnings("ignore", message=".*does not have many workers.*")
    warnings.filterwarnings("ignore", message=".*(val_dataloader|validation_step|limit_val_batches).*")
    import lightning as L

    from lightning_pdiff.callbacks import RolloutEvaluation
    from lightning_pdiff.data import LatentDataModule, PolicyDataModule
    from lightning_pdiff.models.ldm import LatentDiffusionModule
    from lightning_pdiff.models.vae import VAEModule

    path = ns.child
    out: dict[str, Any] = {"file_mb": ps.file_mb(path), "baseline_private_mb": ps.status_kb("RssAnon") / 1024}
    whole = ps.Phase().__enter__()

    with ps.Phase() as p:
        dm = PolicyDataModule(path, batch_size=ns.batch_size, val_fraction=ns.val_fraction)
    out["load"] = p.result()
    archive = dm.archive
    maps = [archive.params]  # every mapping of the file in this process (pages dropped before each timed phase)
    out["elites"] = len(archive)
    out["train_elites"] = len(dm.train_indices)
    with ps.Phase() as p:
        _ = dm.param_stats
    out["param_stats"] = p.result()

    ckpt = Path(ns.work) / f"vae16_{len(archive)}.ckpt"
    for ghn in ns.ghn:
        L.seed_everything(0, verbose=False)
        module = VAEModule.from_spec(archive.spec, ghn_hidden=ghn, normalize=True)
        # Warm-up (allocator, fused Adam, first-call dispatch), so the timed epoch is the steady state.
        _trainer([], max_steps=3, gradient_clip_val=1.0).fit(module, dm)
        timer = _epoch_timer(path, maps)
        rollout = RolloutEvaluation(every_n_epochs=10**9, n_regions=ns.regions, num_episodes=ns.rollout_episodes,
                                    episode_length=ns.rollout_length, log_figures=False)
        callbacks = [timer] + ([rollout] if ghn == ns.ghn[0] else [])
        trainer = _trainer(callbacks, max_epochs=ns.epochs, gradient_clip_val=1.0)
        trainer.fit(module, dm)
        out[f"vae{ghn}_epoch"] = _best(timer.epochs)
        if ghn == ns.ghn[0]:
            trainer.save_checkpoint(ckpt)
            if ns.rollout:
                with ps.Phase() as p:
                    rollout.setup(trainer, module, "fit")
                out["rollout_setup"] = p.result()
                out["rollout_subset"] = len(rollout._indices)
                with ps.Phase() as p:
                    rollout.evaluate(trainer, module)
                out["rollout_first"] = p.result()
                warm = []
                for _ in range(2):  # the faster of two (a shared CPU)
                    with ps.Phase() as p:
                        rollout.evaluate(trainer, module)
                    warm.append(p.result())
                out["rollout"] = min(warm, key=lambda r: r["wall_s"])
        del module, trainer

    if ns.ldm:
        # An LDM training process holds one data module: the VAE's goes (with its mapping of the file) first.
        measure_dim = archive.measure_dim
        del dm, archive, maps, rollout, callbacks, timer
        gc.collect()
        L.seed_everything(0, verbose=False)
        ldm_dm = LatentDataModule(path, batch_size=ns.batch_size, val_fraction=ns.val_fraction)
        ldm = LatentDiffusionModule(str(ckpt), conditioning="measures", measure_dim=measure_dim)
        maps = [ldm_dm.archive.params]
        ps.drop_file_cache(path, *maps)
        with ps.Phase() as p:
            ldm.prepare_latents(ldm_dm)
        out["ldm_latents"] = p.result()
        _trainer([], max_steps=3).fit(ldm, ldm_dm)
        timer = _epoch_timer(path, maps)
        _trainer([timer], max_epochs=ns.epochs).fit(ldm, ldm_dm)
        out["ldm_epoch"] = _best(timer.epochs)
    whole.__exit__(None, None, None)
    out["process"] = whole.result()
    out["process"]["peak_total_mb"] = ps.status_kb("VmHWM") / 1024
    return out


def _best(epochs: list[dict[str, float]]) -> dict[str, float]:
    """The fastest epoch (on a shared CPU, the least disturbed); its peaks are the largest over epochs."""
    best = dict(min(epochs, key=lambda e: e["wall_s"]))
    best["private_mb"] = max(e["private_mb"] for e in epochs)
    best["total_mb"] = max(e["total_mb"] for e in epochs)
    best["read_mb"] = max(e["read_mb"] for e in epochs)
    best["epochs"] = len(epochs)
    return best


# ----------------------------------------------------------------------------------------------------- parent
def build_archives(sizes: Sequence[int], work: Path, seed: int = 0) -> dict[int, Path]:
    """Native humanoid archives of each size in ``work``, flushed and dropped from the page cache."""
    import numpy as np

    from lightning_pdiff.archive import PolicySpec, save_archive
    from lightning_pdiff.envs import get_env_spec
    from lightning_pdiff.testing.fixtures import make_archive

    env = get_env_spec("humanoid")
    spec = PolicySpec(env.obs_dim, env.action_dim)
    base = make_archive(64, spec, grid_dims=(100, 100), seed=seed, env="humanoid", episode_length=1000)
    paths = {}
    rng = np.random.default_rng(seed)
    for n in sizes:
        big = base.select(np.tile(np.arange(len(base)), -(-n // len(base)))[:n])
        big.measures = rng.uniform(0.0, 1.0, (n, 2)).astype(np.float32)
        big.objectives = rng.normal(3000.0, 500.0, n).astype(np.float32)
        paths[n] = save_archive(big, work / f"humanoid_{n}.safetensors")
        ps.sync_and_drop(paths[n])
        del big
    return paths


def _compile_rollout(ns: argparse.Namespace) -> float:
    """Compile the callback's rollout once, into the persistent JAX cache, before the measured processes: each of
    them then loads it the same way, instead of the first one compiling (seconds and a gigabyte, whatever the
    archive's size)."""
    from lightning_pdiff.archive import PolicySpec
    from lightning_pdiff.callbacks import RolloutEvaluation
    from lightning_pdiff.envs import get_env_spec
    from lightning_pdiff.evaluation.evaluator import Evaluator

    env = get_env_spec("humanoid")
    slice_size = RolloutEvaluation().slice_size
    t = time.perf_counter()
    Evaluator("humanoid", PolicySpec(env.obs_dim, env.action_dim), num_policies=slice_size,
              num_episodes=ns.rollout_episodes, episode_length=ns.rollout_length, chunk_size=slice_size).compile()
    return time.perf_counter() - t


def _fmt_row(n: int, r: dict[str, Any]) -> str:
    def per_k(key: str) -> str:
        if key not in r:
            return "-"
        return f"{r[key]['wall_s']:.1f} ({1000 * r[key]['wall_s'] / r['train_elites']:.2f})"

    roll = f"{r['rollout']['wall_s']:.2f}" if "rollout" in r else "-"
    lat = "-"
    if "ldm_latents" in r:
        lat = f"{r['ldm_latents']['wall_s']:.1f} ({1000 * r['ldm_latents']['wall_s'] / r['elites']:.2f})"
    epoch_reads = "/".join(f"{r[k]['read_mb']:.0f}" for k in EPOCH_KEYS if k in r)
    return (
        f"| {n:,} | {r['file_mb']:,.0f} | {per_k('vae16_epoch')} | {per_k('vae32_epoch')} | {lat} | "
        f"{per_k('ldm_epoch')} | {roll} | {r['process']['private_mb']:,.0f} | {r['process']['peak_total_mb']:,.0f} | "
        f"{epoch_reads} |"
    )


def main(argv: Sequence[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 4000, 10000])
    parser.add_argument("--ghn", type=int, nargs="+", default=[16, 32], help="decoder widths (the first feeds the LDM)")
    parser.add_argument("--epochs", type=int, default=1, help="timed epochs per model (the fastest is reported)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--regions", type=int, default=50)
    parser.add_argument("--rollout-episodes", type=int, default=2)
    parser.add_argument("--rollout-length", type=int, default=100, help="steps per episode of the rollout callback")
    parser.add_argument("--no-rollout", dest="rollout", action="store_false")
    parser.add_argument("--no-ldm", dest="ldm", action="store_false")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--growth-clock", choices=("cpu", "wall"), default="cpu",
                        help="which time the last line's per-elite growth uses (default: the process's CPU time)")
    parser.add_argument("--work", type=Path, default=None, help="folder for the archives (default: a temp folder)")
    parser.add_argument("--json", type=Path, default=None, help="also write every figure to this JSON file")
    parser.add_argument("--child-setup", type=Path, default=None,
                        help="a Python file each measuring process runs first (to A/B a candidate change)")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--child-out", default=None, help=argparse.SUPPRESS)
    ns = parser.parse_args(argv)

    if ns.child is not None:
        if ns.child_setup is not None:
            import runpy

            runpy.run_path(str(ns.child_setup))
        from lightning_pdiff.archive.files import write_atomic

        res = child(ns)
        write_atomic(ns.child_out, json.dumps(res))
        return {}

    import torch

    sizes = sorted(ns.sizes)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="pdiff_scale_", dir=ns.work) as d:
        work = Path(d)
        paths = build_archives(sizes, work)
        build_s = time.perf_counter() - t0
        compile_s = _compile_rollout(ns) if ns.rollout else 0.0
        results: dict[int, dict[str, Any]] = {}
        repo = HERE.parent
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(repo), os.environ.get("PYTHONPATH")])),
                   OMP_NUM_THREADS=str(ns.threads))
        for n in sizes:
            out = work / f"result_{n}.json"
            cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(paths[n]), "--child-out", str(out),
                   "--work", str(work), "--sizes", str(n)]
            for flag, value in (("--ghn", ns.ghn),):
                cmd += [flag, *map(str, value)]
            cmd += ["--epochs", str(ns.epochs), "--batch-size", str(ns.batch_size), "--val-fraction",
                    str(ns.val_fraction), "--regions", str(ns.regions), "--rollout-episodes", str(ns.rollout_episodes),
                    "--rollout-length", str(ns.rollout_length), "--threads", str(ns.threads)]
            cmd += [] if ns.rollout else ["--no-rollout"]
            cmd += [] if ns.ldm else ["--no-ldm"]
            cmd += [] if ns.child_setup is None else ["--child-setup", str(ns.child_setup.resolve())]
            subprocess.run(cmd, check=True, cwd=repo, env=env)
            results[n] = json.loads(out.read_text())
            print(f"[{n} elites done, {time.perf_counter() - t0:.0f} s]", file=sys.stderr, flush=True)

    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"torch {torch.__version__}, {ns.threads} thread(s), CPUs {sorted(os.sched_getaffinity(0))}, "
          f"load average {load}; archives built in {build_s:.0f} s, rollout compiled in {compile_s:.0f} s, total "
          f"{time.perf_counter() - t0:.0f} s")
    if ns.child_setup is not None:
        print(f"each measuring process first ran {ns.child_setup}")
    print(f"humanoid policies, {results[sizes[0]]['file_mb'] / results[sizes[0]]['elites'] * 1024:.0f} kB each; "
          f"batch {ns.batch_size}; val_fraction {ns.val_fraction}; {ns.epochs} timed epoch(s) per model; rollout: "
          f"{ns.regions}-region CVT subset, {ns.rollout_episodes} episodes x {ns.rollout_length} steps")
    print()
    print("| elites | file MB | VAE GHN16 epoch s (per 1k) | VAE GHN32 epoch s (per 1k) | LDM latent cache s (per 1k) "
          "| LDM epoch s (per 1k) | rollout callback s / eval | peak private RSS MB | peak total RSS MB "
          "| MB read per epoch (VAE16/VAE32/LDM) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for n in sizes:
        print(_fmt_row(n, results[n]))

    lo, hi = results[sizes[0]], results[sizes[-1]]
    growth: dict[str, float] = {}

    def per_elite(r: dict[str, Any], key: str, count: str) -> float:
        return r[key]["wall_s"] / r[count]

    for key in EPOCH_KEYS:
        if key in lo:
            growth[key] = per_elite(hi, key, "train_elites") / per_elite(lo, key, "train_elites")
            growth[key + "_cpu"] = (hi[key]["cpu_s"] / hi["train_elites"]) / (lo[key]["cpu_s"] / lo["train_elites"])
            growth[key + "_read_per_elite"] = (
                (hi[key]["read_mb"] / hi["train_elites"]) / max(lo[key]["read_mb"] / lo["train_elites"], 1e-12)
            )
    if "ldm_latents" in lo:
        growth["ldm_latents"] = per_elite(hi, "ldm_latents", "elites") / per_elite(lo, "ldm_latents", "elites")
    if "rollout" in lo:
        growth["rollout"] = hi["rollout"]["wall_s"] / lo["rollout"]["wall_s"]
        growth["rollout_setup"] = hi["rollout_setup"]["wall_s"] / max(lo["rollout_setup"]["wall_s"], 1e-9)
    growth["rss_private"] = hi["process"]["private_mb"] / lo["process"]["private_mb"]
    growth["rss_total"] = hi["process"]["peak_total_mb"] / lo["process"]["peak_total_mb"]
    phases = [k for k in ("param_stats", *EPOCH_KEYS, "ldm_latents", "rollout") if k in lo]
    print()
    print(f"growth {sizes[-1]:,} / {sizes[0]:,} elites (x{sizes[-1] / sizes[0]:.0f} the archive):")
    for key in EPOCH_KEYS:
        if key in growth:
            print(f"  {key}: time per elite x{growth[key]:.3f} (CPU time x{growth[key + '_cpu']:.3f}), "
                  f"bytes read per elite x{growth[key + '_read_per_elite']:.3f}")
    if "ldm_latents" in growth:
        print(f"  ldm_latents: time per elite x{growth['ldm_latents']:.3f}")
    if "rollout" in growth:
        print(f"  rollout callback: time per evaluation x{growth['rollout']:.3f} (subset "
              f"{lo['rollout_subset']} vs {hi['rollout_subset']} elites), setup x{growth['rollout_setup']:.2f} "
              f"({lo['rollout_setup']['wall_s']:.2f} s vs {hi['rollout_setup']['wall_s']:.2f} s)")
    print(f"  peak private RSS x{growth['rss_private']:.3f} ({lo['process']['private_mb']:.0f} -> "
          f"{hi['process']['private_mb']:.0f} MB); peak total RSS (with mapped archive pages) "
          f"x{growth['rss_total']:.3f} ({lo['process']['peak_total_mb']:.0f} -> {hi['process']['peak_total_mb']:.0f} MB)")
    print("  peak private RSS by phase (MB): " + "; ".join(
        f"{k} " + " / ".join(f"{results[n][k]['private_mb']:.0f}" for n in sizes) for k in phases))
    if ns.json is not None:
        from lightning_pdiff.archive.files import write_atomic

        write_atomic(ns.json, json.dumps({"sizes": sizes, "results": {str(n): results[n] for n in sizes},
                                          "growth": growth}, indent=1))
    wall_worst = max(growth[k] for k in EPOCH_KEYS if k in growth)
    cpu_worst = max(growth[k + "_cpu"] for k in EPOCH_KEYS if k in growth)
    worst = cpu_worst if ns.growth_clock == "cpu" else wall_worst
    print(f"worst per-elite epoch growth: CPU time x{cpu_worst:.3f}, wall time x{wall_worst:.3f} (the last line: "
          f"{ns.growth_clock} time)")
    print(f"epoch_s_per_1k_elites_growth={worst:.3f} rss_growth={growth['rss_private']:.3f}")
    return growth


if __name__ == "__main__":
    main()
