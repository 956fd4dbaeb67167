"""GPU check: one short run that answers whether training, rollouts and both together work on a GPU, and how fast.

Run it through ``scripts/gpu_check.sh`` (which installs carried wheels first). Parts, in order, each in its own
process with its own time limit inside one overall budget (default 450 s), so a hung or slow part costs only its
share and every finished part is in the JSON:

``env``
    versions, torch's and JAX's devices, whether JAX pre-allocates.
``tests``
    the GPU-marked tests (``pytest -m gpu`` over the test files that use the marker).
``train``
    a VAE (humanoid policies, GHN16, the paper's model) and an LDM (the paper's UNet) training epoch on a
    memory-mapped 2,500-elite humanoid archive (the paper's 50 x 50 grid, full) at batch 32 and at the largest
    batch that fits: the largest is found by doubling synthetic training steps from 64 until the GPU runs out of
    memory (capped at 16,384 for the VAE, 65,536 for the LDM), then an epoch is timed at ``min(largest, training
    elites)``.
``evaluator``
    the Brax evaluator on JAX-CUDA: walker2d and humanoid, 1,000 and 4,000 envs (50 episodes per policy, 1,000
    steps, no early stop), compile time and steps/s.
``fit``
    ``pdiff fit`` of the quickstart VAE for 2 epochs and then of an LDM on it for 1 epoch, each with the rollout
    callback (50-region CVT subset, 50 episodes, every epoch) in the training process, so torch and JAX share
    the GPU; a probe callback records both frameworks' GPU memory (JAX must not have pre-allocated).

Without a CUDA GPU the ``train`` and ``evaluator`` parts are skipped (the JSON says so under ``skipped``), the
GPU tests skip themselves, and ``fit`` runs a CPU-sized smoke version (tiny subset, few steps) so the command
itself is exercised. ``--smoke`` also runs ``train`` and ``evaluator`` at toy sizes on whatever device there is.

    python benchmarks/gpu_check.py --out runs/gpu_check/gpu_check.json [--budget-s 450] [--parts env tests]

The JSON: ``{"device", "cuda", "smoke", "budget_s", "wall_s", "parts": {name: figures}, "skipped": {name:
reason}, "failed": {name: reason}, "logs": {name: path}}``; written again after every part.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
#: The environment each part starts with: this process's own at start, before importing lightning_pdiff (to write
#: its JSON) set XLA_PYTHON_CLIENT_PREALLOCATE here, so that the env part sees whether the package sets it itself.
START_ENV = dict(os.environ)

PARTS = ("env", "tests", "train", "evaluator", "fit")
#: Parts that only make sense on a CUDA GPU (run at toy sizes on CPU with --smoke).
GPU_PARTS = ("train", "evaluator")
#: Each part's time limit (seconds) on a GPU; the sum stays inside the default budget.
PART_LIMITS = {"env": 40, "tests": 90, "train": 110, "evaluator": 120, "fit": 90}
#: Below this many seconds left a part is not started.
MIN_START_S = 15
SEARCH_CAP = 65536
#: The VAE's search stops lower: a batch of 16,384 humanoid policies is already 3.3 GB of input.
VAE_SEARCH_CAP = 16384


# ------------------------------------------------------------------------------------------------ helpers
class PartResult:
    """A part's figures, written to its JSON file after every update (so a killed part leaves what it had)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data: dict[str, Any] = {}

    def __setitem__(self, key: str, value: Any) -> None:
        from lightning_pdiff.archive.files import write_atomic

        self.data[key] = value
        write_atomic(self.path, json.dumps(self.data, indent=1, default=str))

    def __getitem__(self, key: str) -> Any:
        return self.data[key]


def is_oom(e: BaseException) -> bool:
    """Whether ``e`` is the GPU (or allocator) running out of memory."""
    import torch

    oom = getattr(torch, "OutOfMemoryError", None) or torch.cuda.OutOfMemoryError
    return isinstance(e, oom) or (isinstance(e, RuntimeError) and "out of memory" in str(e).lower())


def largest_batch(try_batch: Callable[[int], None], start: int = 64, cap: int = SEARCH_CAP,
                  on_oom: Callable[[], None] | None = None) -> tuple[int, bool]:
    """The largest power-of-two batch from ``start`` up to ``cap`` for which ``try_batch`` does not run out of
    memory: ``(batch, hit_cap)``; ``(start // 2, False)`` when even ``start`` does not fit. Other errors propagate.
    """
    ok, b = start // 2, start
    while b <= cap:
        try:
            try_batch(b)
        except Exception as e:  # noqa: BLE001 - only OOM is expected; anything else is re-raised
            if not is_oom(e):
                raise
            if on_oom is not None:
                on_oom()
            return ok, False
        ok, b = b, b * 2
    return ok, True


def _sync(device: Any) -> None:
    import torch

    if getattr(device, "type", device) == "cuda":
        torch.cuda.synchronize()


def _median_time(fn: Callable[[], None], device: Any, repeats: int = 5, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _cuda_memory() -> dict[str, float]:
    from _gpu_probe import cuda_memory

    return cuda_memory()


def _jax_memory() -> dict[str, Any]:
    from _gpu_probe import jax_memory

    return jax_memory()


# ------------------------------------------------------------------------------------------------ parts
def part_env(res: PartResult, ns: argparse.Namespace) -> None:
    import torch

    import lightning_pdiff  # noqa: F401  (sets XLA_PYTHON_CLIENT_PREALLOCATE before JAX starts)
    from lightning_pdiff.platform import package_versions

    res["python"] = sys.version.split()[0]
    res["versions"] = package_versions()
    res["torch_cuda"] = torch.version.cuda
    res["cuda_available"] = torch.cuda.is_available()
    if torch.cuda.is_available():
        p = torch.cuda.get_device_properties(0)
        res["gpu"] = {"name": p.name, "count": torch.cuda.device_count(), "memory_mb": p.total_memory / 2**20,
                      "capability": f"{p.major}.{p.minor}"}
    res["XLA_PYTHON_CLIENT_PREALLOCATE"] = os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE")
    import jax.numpy as jnp

    jnp.ones(8).block_until_ready()  # start JAX's backend
    res["jax"] = _jax_memory()
    if torch.cuda.is_available():
        res["after_jax_start"] = _cuda_memory()
    res["site"] = os.environ.get("PDIFF_SITE_USED")


def part_tests(res: PartResult, ns: argparse.Namespace) -> None:
    files = sorted(str(p.relative_to(REPO)) for p in (REPO / "tests").glob("test_*.py")
                   if re.search(r"mark\.gpu\b|GPU_MARK\b", p.read_text()))
    res["files"] = files
    if not files:
        res["summary"] = "no test file uses the gpu marker"
        return
    cmd = [sys.executable, "-m", "pytest", "-q", "-m", "gpu", "-n", "0", "-p", "no:cacheprovider", "-rs", *files]
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=max(ns.limit_s - 5, 10))
    res["wall_s"] = time.perf_counter() - t
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    summary = next((ln for ln in reversed(lines) if re.search(r"\d+ (passed|failed|skipped|error|deselected)", ln)
                    or "no tests ran" in ln), lines[-1] if lines else "")
    res["summary"] = summary.strip("= ")
    res["counts"] = {k: int(n) for n, k in re.findall(r"(\d+) (passed|failed|skipped|errors?|deselected)", summary)}
    res["returncode"] = proc.returncode
    res["skip_reasons"] = sorted({ln.split("] ", 1)[-1] for ln in lines if ln.startswith("SKIPPED")})[:10]
    res["output_tail"] = "\n".join(proc.stdout.splitlines()[-40:]) + ("\n" + proc.stderr[-2000:] if proc.stderr else "")
    if proc.returncode not in (0, 5):
        raise RuntimeError(f"GPU tests failed: {res['summary']}")


def _timed_epoch_trainer(device: Any, **kwargs: Any) -> tuple[Any, Any]:
    import lightning as L

    class EpochTimer(L.Callback):
        def __init__(self) -> None:
            self.seconds: list[float] = []
            self.batches = 0

        def on_train_epoch_start(self, trainer: Any, pl_module: Any) -> None:
            _sync(pl_module.device)
            self._t = time.perf_counter()

        def on_train_batch_end(self, *args: Any) -> None:
            self.batches += 1

        def on_train_epoch_end(self, trainer: Any, pl_module: Any) -> None:
            _sync(pl_module.device)
            self.seconds.append(time.perf_counter() - self._t)

    timer = EpochTimer()
    trainer = L.Trainer(
        accelerator="gpu" if getattr(device, "type", device) == "cuda" else "cpu", devices=1, precision="32-true",
        logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
        num_sanity_val_steps=0, limit_val_batches=0, callbacks=[timer], **kwargs,
    )
    return trainer, timer


def part_train(res: PartResult, ns: argparse.Namespace) -> None:
    import warnings

    import torch

    warnings.filterwarnings("ignore", message=".*(does not have many workers|val_dataloader|validation_step).*")
    import lightning as L
    from scale import build_archives

    from lightning_pdiff.data import LatentDataModule, PolicyDataModule
    from lightning_pdiff.models.ldm import LatentDiffusionModule
    from lightning_pdiff.models.vae import VAEModule

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    smoke = ns.smoke or device.type != "cuda"
    elites = 200 if smoke else 2500
    cap, vae_cap = (256, 256) if smoke else (SEARCH_CAP, VAE_SEARCH_CAP)
    workers = 0 if smoke else min(8, max(1, (os.cpu_count() or 2) // 2))
    res["device"] = str(device)
    res["elites"] = elites
    res["num_workers"] = workers
    work = Path(tempfile.mkdtemp(prefix="pdiff_gpu_check_"))
    t = time.perf_counter()
    path = str(build_archives([elites], work)[elites])
    res["archive_build_s"] = time.perf_counter() - t

    def empty() -> None:
        if device.type == "cuda":
            torch.cuda.empty_cache()

    # ---- VAE
    L.seed_everything(0, verbose=False)
    dm = PolicyDataModule(path, batch_size=32, val_fraction=0.1, num_workers=workers)
    vae = VAEModule.from_spec(dm.policy_spec, ghn_hidden=16, normalize=True)
    res["vae_parameters"] = sum(p.numel() for p in vae.parameters())
    trainer, _ = _timed_epoch_trainer(device, max_steps=3, gradient_clip_val=1.0)
    trainer.fit(vae, dm)  # warm-up; also fits the normaliser
    trainer, timer = _timed_epoch_trainer(device, max_epochs=1, gradient_clip_val=1.0)
    trainer.fit(vae, dm)
    ckpt = work / "vae.ckpt"
    trainer.save_checkpoint(ckpt)
    n_train = len(dm.train_indices)
    res["vae_batch32"] = {"epoch_s": timer.seconds[0], "batches": timer.batches,
                          "policies_per_s": n_train / timer.seconds[0]}

    vae = vae.to(device).train()
    opt = torch.optim.Adam(vae.parameters(), lr=1e-4)
    spec = dm.policy_spec

    def vae_step(b: int) -> None:
        batch = {"params": 0.1 * torch.randn(b, spec.num_params, device=device),
                 "obs_mean": torch.randn(b, spec.obs_dim, device=device),
                 "obs_var": torch.rand(b, spec.obs_dim, device=device) + 0.5}
        opt.zero_grad(set_to_none=True)
        vae.compute_losses(batch).loss.backward()
        opt.step()
        _sync(device)

    def vae_try(b: int) -> None:
        vae_step(b)
        vae_step(b)

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    largest, hit_cap = largest_batch(vae_try, cap=vae_cap, on_oom=lambda: (opt.zero_grad(set_to_none=True), empty()))
    empty()
    step_s = _median_time(lambda: vae_step(largest), device, repeats=3)
    big = {"largest_batch": largest, "hit_search_cap": hit_cap, "step_s": step_s, "policies_per_s": largest / step_s,
           **_cuda_memory()}
    opt = None  # frees the optimiser state (the closures above are not called again)
    empty()
    b = min(largest, n_train)
    dm_big = PolicyDataModule(path, batch_size=b, val_fraction=0.1, num_workers=workers)
    trainer, timer = _timed_epoch_trainer(device, max_epochs=1, gradient_clip_val=1.0)
    trainer.fit(vae, dm_big)
    big.update({"epoch_batch": b, "epoch_s": timer.seconds[0], "epoch_batches": timer.batches})
    res["vae_largest"] = big
    vae = trainer = dm = dm_big = None  # frees them (the closures above are not called again)
    empty()

    # ---- LDM
    L.seed_everything(0, verbose=False)
    ldm_dm = LatentDataModule(path, batch_size=32, val_fraction=0.1, num_workers=workers)
    ldm = LatentDiffusionModule(str(ckpt), conditioning="measures", measure_dim=ldm_dm.measure_dim).to(device)
    res["ldm_parameters"] = sum(p.numel() for p in ldm.diffusion.parameters())
    t = time.perf_counter()
    ldm.prepare_latents(ldm_dm)
    _sync(device)
    res["ldm_latent_cache_s"] = time.perf_counter() - t
    trainer, _ = _timed_epoch_trainer(device, max_steps=3)
    trainer.fit(ldm, ldm_dm)
    trainer, timer = _timed_epoch_trainer(device, max_epochs=1)
    trainer.fit(ldm, ldm_dm)
    res["ldm_batch32"] = {"epoch_s": timer.seconds[0], "batches": timer.batches,
                          "latents_per_s": n_train / timer.seconds[0]}

    ldm = ldm.to(device).train()
    opt = torch.optim.AdamW(ldm.diffusion.parameters(), lr=1e-3)
    shape = ldm.latent_shape

    def ldm_step(b: int) -> None:
        z = torch.randn(b, *shape, device=device)
        m = torch.rand(b, ldm_dm.measure_dim, device=device)
        opt.zero_grad(set_to_none=True)
        ldm.diffusion.loss(z, m).backward()
        opt.step()
        _sync(device)

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    largest, hit_cap = largest_batch(lambda b: (ldm_step(b), ldm_step(b)), cap=cap,
                                     on_oom=lambda: (opt.zero_grad(set_to_none=True), empty()))
    empty()
    step_s = _median_time(lambda: ldm_step(largest), device, repeats=3)
    big = {"largest_batch": largest, "hit_search_cap": hit_cap, "step_s": step_s, "latents_per_s": largest / step_s,
           **_cuda_memory()}
    opt = None  # frees the optimiser state (the closures above are not called again)
    empty()
    b = min(largest, n_train)
    ldm_dm_big = LatentDataModule(path, batch_size=b, val_fraction=0.1, num_workers=workers)
    trainer, timer = _timed_epoch_trainer(device, max_epochs=1)
    trainer.fit(ldm, ldm_dm_big)
    big.update({"epoch_batch": b, "epoch_s": timer.seconds[0], "epoch_batches": timer.batches})
    res["ldm_largest"] = big


def part_evaluator(res: PartResult, ns: argparse.Namespace) -> None:
    import jax
    import numpy as np

    from lightning_pdiff.archive import PolicySpec
    from lightning_pdiff.envs import get_env_spec
    from lightning_pdiff.evaluation.evaluator import Evaluator
    from lightning_pdiff.testing.fixtures import make_archive

    deadline = time.monotonic() + ns.limit_s - 10
    smoke = ns.smoke or jax.default_backend() == "cpu"
    res["jax_backend"] = jax.default_backend()
    res["jax_devices"] = [str(d) for d in jax.devices()]
    episodes, length = (2, 20) if smoke else (50, 1000)
    configs = [("walker2d", 4), ("humanoid", 4)] if smoke else [
        ("walker2d", 1000), ("walker2d", 4000), ("humanoid", 1000), ("humanoid", 4000)]
    res["episodes_per_policy"] = episodes
    res["episode_length"] = length
    runs = []
    for env_name, n_envs in configs:
        if runs and time.monotonic() > deadline - 30:
            res["not_run"] = [f"{e} x {n}" for e, n in configs[len(runs):]]
            break
        env = get_env_spec(env_name)
        spec = PolicySpec(env.obs_dim, env.action_dim)
        policies = max(1, n_envs // episodes)
        a = make_archive(policies, spec, grid_dims=(100, 100), seed=0, env=env_name, episode_length=length)
        ev = Evaluator(env_name, spec, num_policies=policies, num_episodes=episodes, episode_length=length,
                       chunk_size=policies, early_stop=False)
        t = time.perf_counter()
        ev.evaluate(a.params, a.obs_mean, a.obs_var, seed=0)
        first = time.perf_counter() - t
        times = []
        for seed in (1, 2):
            t = time.perf_counter()
            r = ev.evaluate(a.params, a.obs_mean, a.obs_var, seed=seed)
            times.append(time.perf_counter() - t)
        best = min(times)
        steps = policies * episodes * length
        runs.append({"env": env_name, "envs": policies * episodes, "policies": policies, "steps": steps,
                     "compile_and_first_s": first, "rollout_s": best, "steps_per_s": steps / best,
                     "finite_returns": int(np.isfinite(r.objectives).sum())})
        res["runs"] = runs
    res["memory"] = _jax_memory()


def _fit_config(kind: str, work: Path, accelerator: str, smoke: bool, vae_ckpt: Path | None) -> Path:
    """A ``pdiff fit`` config: the quickstart model on the shipped walker2d archive, the rollout callback every
    epoch (the paper's 50 regions x 50 episodes on a GPU), a last.ckpt, and the probe."""
    import yaml

    rollout = {"every_n_epochs": 1, "n_regions": 5 if smoke else 50, "num_episodes": 1 if smoke else 50}
    if smoke:
        rollout["episode_length"] = 20
    trainer: dict[str, Any] = {
        "accelerator": accelerator, "devices": 1, "precision": "32-true", "max_epochs": 2 if kind == "vae" else 1,
        # The run folder: TensorBoard logs in WORK/KIND/version_0, checkpoints (last.ckpt) in WORK/KIND/checkpoints.
        "log_every_n_steps": 1, "default_root_dir": str(work / kind), "enable_progress_bar": False,
        "callbacks": [
            {"class_path": "_gpu_probe.FitProbe", "init_args": {"out": str(work / f"{kind}_probe.jsonl")}},
        ],
    }
    if smoke:
        trainer.update(limit_train_batches=2, limit_val_batches=1)
    if kind == "vae":
        trainer["gradient_clip_val"] = 1.0
        model = {"class_path": "lightning_pdiff.models.vae.VAEModule",
                 "init_args": {"ghn_hidden": 8 if smoke else 16, "normalize": True, "lr": 1e-3}}
        data = {"class_path": "lightning_pdiff.data.PolicyDataModule"}
    else:
        init: dict[str, Any] = {"vae_checkpoint": str(vae_ckpt), "conditioning": "measures",
                                "num_sampling_steps": 5 if smoke else 100}
        if smoke:
            init.update(model_channels=8, channel_mult=[1, 2], norm_groups=4, num_heads=2, d_cond=16)
        model = {"class_path": "lightning_pdiff.models.ldm.LatentDiffusionModule", "init_args": init}
        data = {"class_path": "lightning_pdiff.data.LatentDataModule"}
    data["init_args"] = {"archive_path": str(REPO / "data" / "walker2d_me_25x25.safetensors"), "batch_size": 32,
                         "val_fraction": 0.1}
    # `rollout`: the shared RolloutEvaluation of every fit (lightning_pdiff/cli/lightning.py).
    cfg = {"seed_everything": 0, "model": model, "data": data, "trainer": trainer, "rollout": rollout}
    from lightning_pdiff.archive.files import write_atomic

    return write_atomic(work / f"{kind}.yaml", yaml.safe_dump(cfg, sort_keys=False))


def part_fit(res: PartResult, ns: argparse.Namespace) -> None:
    import torch

    cuda = torch.cuda.is_available()
    smoke = ns.smoke or not cuda
    accelerator = "gpu" if cuda else "cpu"
    work = Path(tempfile.mkdtemp(prefix="pdiff_gpu_fit_"))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), str(HERE),
                                                                    os.environ.get("PYTHONPATH")])))
    res["smoke"] = smoke
    res["accelerator"] = accelerator
    deadline = time.monotonic() + ns.limit_s - 5
    vae_ckpt = work / "vae" / "checkpoints" / "last.ckpt"
    for kind in ("vae", "ldm"):
        cfg = _fit_config(kind, work, accelerator, smoke, vae_ckpt)
        cmd = [sys.executable, "-m", "lightning_pdiff.cli.main", "fit", "--config", str(cfg)]
        left = deadline - time.monotonic()
        if left < MIN_START_S:
            res[f"{kind}_skipped"] = f"time budget ({left:.0f} s left)"
            break
        t = time.perf_counter()
        proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=left)
        probe = work / f"{kind}_probe.jsonl"
        records = [json.loads(x) for x in probe.read_text().splitlines()] if probe.exists() else []
        out: dict[str, Any] = {"command": " ".join(["pdiff", *cmd[3:]]), "returncode": proc.returncode,
                               "wall_s": time.perf_counter() - t, "epochs": records}
        if records:
            last = records[-1]
            out["one_process"] = len({r["pid"] for r in records}) == 1
            out["rollout_metrics"] = last.get("rollout")
            if "gpu_total_mb" in last:
                out["gpu_used_fraction"] = last["gpu_used_mb"] / last["gpu_total_mb"]
                # JAX's default pre-allocation takes 75% of the GPU at its first use.
                out["jax_preallocated"] = out["gpu_used_fraction"] > 0.6
        if proc.returncode != 0:
            out["stderr_tail"] = proc.stderr[-3000:]
        res[kind] = out
        if proc.returncode != 0:
            raise RuntimeError(f"pdiff fit ({kind}) exited with {proc.returncode}")


PART_FUNCS = {"env": part_env, "tests": part_tests, "train": part_train, "evaluator": part_evaluator,
              "fit": part_fit}


# ------------------------------------------------------------------------------------------------ driver
def _default_out() -> Path:
    out = os.environ.get("OUT")
    if out and Path(out).is_dir():
        return Path(out) / "gpu_check.json"
    return REPO / "runs" / "gpu_check" / "gpu_check.json"


def _cuda_available() -> bool:
    proc = subprocess.run([sys.executable, "-c", "import torch; print(int(torch.cuda.is_available()))"],
                          capture_output=True, text=True, timeout=600)
    return proc.stdout.strip().endswith("1")


def drive(ns: argparse.Namespace) -> dict[str, Any]:
    t0 = time.monotonic()
    out = ns.out or _default_out()
    out.parent.mkdir(parents=True, exist_ok=True)
    cuda = _cuda_available()
    scale = ns.limit_scale if ns.limit_scale is not None else (1.0 if cuda else 3.0)
    report: dict[str, Any] = {
        "device": "cuda" if cuda else "cpu", "cuda": cuda, "smoke": bool(ns.smoke or not cuda),
        "budget_s": ns.budget_s, "parts": {}, "skipped": {}, "failed": {}, "logs": {}, "part_wall_s": {},
    }

    def save() -> None:
        from lightning_pdiff.archive.files import write_atomic

        report["wall_s"] = time.monotonic() - t0
        write_atomic(out, json.dumps(report, indent=1, default=str))

    save()
    parts = [p for p in PARTS if p in ns.parts]
    for i, part in enumerate(parts):
        left = ns.budget_s - (time.monotonic() - t0)
        if part in GPU_PARTS and not cuda and not ns.smoke:
            report["skipped"][part] = "no CUDA GPU (torch.cuda.is_available() is False); --smoke runs a toy version"
            save()
            continue
        if left < MIN_START_S:
            report["skipped"][part] = f"time budget: {left:.0f} s of {ns.budget_s:.0f} s left"
            save()
            continue
        # Keep at least MIN_START_S for each later part that will run.
        later = sum(MIN_START_S for p in parts[i + 1:] if cuda or ns.smoke or p not in GPU_PARTS)
        limit = max(MIN_START_S, min(PART_LIMITS[part] * scale, left - later))
        part_out = out.parent / f"gpu_check_{part}.part.json"
        log = out.parent / f"gpu_check_{part}.log"
        part_out.unlink(missing_ok=True)
        cmd = [sys.executable, str(Path(__file__).resolve()), "--part", part, "--part-out", str(part_out),
               "--limit-s", f"{limit:.0f}"] + (["--smoke"] if ns.smoke else [])
        print(f"[gpu_check] {part}: up to {limit:.0f} s ({left:.0f} s of the budget left)", flush=True)
        ts = time.monotonic()
        with open(log, "w") as f:
            try:
                proc = subprocess.run(cmd, cwd=REPO, env=START_ENV, stdout=f, stderr=subprocess.STDOUT,
                                      timeout=limit)
                rc: int | None = proc.returncode
            except subprocess.TimeoutExpired:
                rc = None
        report["part_wall_s"][part] = time.monotonic() - ts
        report["logs"][part] = str(log)
        report["parts"][part] = json.loads(part_out.read_text()) if part_out.exists() else {}
        part_out.unlink(missing_ok=True)
        if rc is None:
            report["failed"][part] = f"timed out after {limit:.0f} s (the figures it had are kept)"
        elif rc != 0:
            tail = log.read_text().strip().splitlines()[-1:] if log.exists() else []
            report["failed"][part] = f"exit code {rc}: {tail[0] if tail else ''}"
        save()
        status = "ok" if rc == 0 else report["failed"].get(part, "")
        print(f"[gpu_check] {part}: {status} ({report['part_wall_s'][part]:.0f} s)", flush=True)
    save()
    print(f"[gpu_check] device {report['device']}; ran {sorted(report['parts'])}; skipped "
          f"{ {k: v for k, v in report['skipped'].items()} }; failed {sorted(report['failed'])}; "
          f"{report['wall_s']:.0f} s; JSON: {out}", flush=True)
    return report


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None,
                        help="JSON file (default: $OUT/gpu_check.json where $OUT is a folder, else "
                             "runs/gpu_check/gpu_check.json)")
    parser.add_argument("--budget-s", type=float, default=450.0, help="overall time for the parts")
    parser.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    parser.add_argument("--smoke", action="store_true", help="toy sizes; run the GPU parts on CPU too")
    parser.add_argument("--limit-scale", type=float, default=None,
                        help="multiply every part's time limit (default 1 with a CUDA GPU, 3 without: a CPU is slow)")
    parser.add_argument("--fail-on-error", action="store_true", help="exit 1 if a part failed or timed out")
    parser.add_argument("--part", choices=PARTS, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--part-out", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--limit-s", type=float, default=60.0, help=argparse.SUPPRESS)
    ns = parser.parse_args(argv)
    if ns.part is not None:
        import torch

        torch.set_num_threads(max(1, min(8, (os.cpu_count() or 1) // 2)))
        PART_FUNCS[ns.part](PartResult(ns.part_out), ns)
        return 0
    report = drive(ns)
    return 1 if ns.fail_on_error and report["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
