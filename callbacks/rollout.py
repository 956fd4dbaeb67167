"""Rollout evaluation during training: generated policies are run in Brax and compared with the originals.

Every ``every_n_epochs`` epochs, at the end of validation, :class:`RolloutEvaluation`

1. takes the CVT subset of the datamodule's archive (best elite of each of ``n_regions`` regions),
2. asks the module for one policy per subset elite through :class:`RolloutPolicySource` (the VAE reconstructs
   the elite; the LDM generates from its measures or its text label),
3. rolls out the originals and the generated policies in the same evaluator calls (same episodes, same reset
   keys, deterministic mean actions), and
4. logs ``rollout/reward_ratio``, ``rollout/measure_js_divergence``, ``rollout/mean_error_in_measure``,
   ``rollout/qd_score`` (and the originals' ``rollout/original_qd_score``) on every rank, plus a figure of
   original vs generated measures and a heatmap of the generated objectives on rank 0.

Under DDP the rollouts are shared out: the ``2m`` policies are cut into fixed-size slices, slice ``j`` is rolled
out by rank ``j % world_size`` on its own device, and the results are summed across ranks (every other rank
contributes zeros, so the sum is exact). Each policy sits at the same position of the same slice whatever the
number of processes, so the logged values equal a single-process run bit for bit. Every rank takes part in the
one collective, so none waits forever. The evaluator is built and compiled once, at the first evaluation. On a
GPU, JAX runs on the GPU of the rank's module and, when this callback is the first to start JAX in the process,
sees only that GPU (no context on the other ranks' GPUs).
"""

from __future__ import annotations

import logging
import math
from typing import Any, Protocol, runtime_checkable

import lightning as L
import numpy as np
import torch

from lightning_pdiff.archive import Archive, ArchiveError, cvt_subset
from lightning_pdiff.archive.archive import QD_OFFSETS_PER_STEP
from lightning_pdiff.data.datamodules import elite_batch

log = logging.getLogger(__name__)


@runtime_checkable
class RolloutPolicySource(Protocol):
    """What a LightningModule offers the rollout callback.

    ``rollout_policies`` gets the subset elites as a batch (the keys of
    :class:`~lightning_pdiff.data.ArchiveDataset` items, tensors on the module's device, plus ``label`` when the
    archive has labels) and returns ``(params (m, P), obs_mean (m, obs), obs_var (m, obs))`` in archive units,
    one generated policy per elite, deterministic for ``seed``.
    """

    def rollout_policies(
        self, elites: dict[str, Any], seed: int
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]: ...


class RolloutEvaluation(L.Callback):
    """Roll out generated policies for a CVT subset of the archive and log QD metrics.

    Args:
        every_n_epochs: Evaluate after validation of every n-th epoch.
        n_regions: CVT regions of the subset (the paper: 50).
        num_episodes: Episodes per policy (the paper: 50).
        episode_length: Steps per episode; default: the archive's.
        cvt_seed: Seed of the CVT centroids.
        seed: Seed of generation and of the episodes' reset keys.
        slice_size: Policies per evaluator call (fixed, so results do not depend on the number of processes).
        log_figures: Log the measure figure and heatmap to TensorBoard on rank 0.
    """

    def __init__(
        self,
        every_n_epochs: int = 10,
        n_regions: int = 50,
        num_episodes: int = 50,
        episode_length: int | None = None,
        cvt_seed: int = 0,
        seed: int = 0,
        slice_size: int = 25,
        log_figures: bool = True,
    ) -> None:
        super().__init__()
        if every_n_epochs <= 0 or n_regions <= 0 or num_episodes <= 0 or slice_size <= 0:
            raise ValueError("every_n_epochs, n_regions, num_episodes and slice_size must be positive")
        self.every_n_epochs = every_n_epochs
        self.n_regions = n_regions
        self.num_episodes = num_episodes
        self.episode_length = episode_length
        self.cvt_seed = cvt_seed
        self.seed = seed
        self.slice_size = slice_size
        self.log_figures = log_figures
        self._archive: Archive | None = None
        self._indices: np.ndarray | None = None
        self._evaluator: Any = None
        self.last_metrics: dict[str, float] = {}

    # ------------------------------------------------------------------ setup
    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if not isinstance(pl_module, RolloutPolicySource):
            raise TypeError(f"{type(pl_module).__name__} has no rollout_policies(elites, seed): cannot evaluate rollouts")
        dm = trainer.datamodule
        archive = getattr(dm, "archive", None)
        if not isinstance(archive, Archive):
            raise TypeError("RolloutEvaluation needs a datamodule with an `archive` (PolicyDataModule, LatentDataModule)")
        if archive.env is None or archive.env.backend == "brax-v1":
            raise ArchiveError(
                f"{archive.source}: its elites cannot be replayed on current Brax "
                f"({'no env recorded' if archive.env is None else 'made on Brax v1'}); remove the RolloutEvaluation "
                "callback to train on it"
            )
        from lightning_pdiff.envs import check_archive_fits, get_env_spec

        check_archive_fits(archive, get_env_spec(archive.env.name))
        self._archive = archive
        self._indices = cvt_subset(archive, self.n_regions, seed=self.cvt_seed)

    def _get_evaluator(self) -> Any:
        if self._evaluator is None:
            from lightning_pdiff.evaluation.evaluator import Evaluator

            env = self._archive.env
            self._evaluator = Evaluator(
                env.name, self._archive.spec, num_policies=self.slice_size, num_episodes=self.num_episodes,
                episode_length=self.episode_length or env.episode_length, backend=env.backend,
                chunk_size=self.slice_size,
            )
        return self._evaluator

    # ------------------------------------------------------------------ hook
    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or (trainer.current_epoch + 1) % self.every_n_epochs:
            return
        metrics, arrays = self.evaluate(trainer, pl_module)
        for name, value in metrics.items():
            # Same value on every rank (computed from the summed results): no sync needed, and monitorable.
            pl_module.log(f"rollout/{name}", value, on_step=False, on_epoch=True, sync_dist=False)
        self.last_metrics = metrics
        if self.log_figures and trainer.is_global_zero:
            self._log_figures(trainer, arrays)

    @torch.no_grad()
    def evaluate(self, trainer: L.Trainer, pl_module: L.LightningModule) -> tuple[dict[str, float], dict[str, np.ndarray]]:
        """Generate, roll out (shared across ranks), gather, and compute the metrics."""
        from lightning_pdiff.evaluation.metrics import mean_error_in_measure, measure_js_divergence, reward_ratio

        archive, idx = self._archive, self._indices
        batch = elite_batch(archive, idx, pl_module.device)
        was_training = pl_module.training
        pl_module.eval()
        try:
            gen_params, gen_mean, gen_var = pl_module.rollout_policies(batch, seed=self.seed)
        finally:
            pl_module.train(was_training)
        m = len(idx)
        params = torch.cat([batch["params"], gen_params.float()]).cpu()
        obs_mean = torch.cat([batch["obs_mean"], gen_mean.float()]).cpu()
        obs_var = torch.cat([batch["obs_var"], gen_var.float()]).cpu()

        k = archive.measure_dim
        # Columns: objective, mean length, nonfinite flag, k measures.
        out = torch.zeros(2 * m, 3 + k, dtype=torch.float64)
        rank, world = trainer.global_rank, trainer.world_size
        n_slices = math.ceil(2 * m / self.slice_size)
        mine = [j for j in range(n_slices) if j % world == rank]
        if mine:
            _pin_jax_to(pl_module.device)  # before the evaluator starts JAX
            evaluator = self._get_evaluator()
            with _jax_device_for(pl_module.device, trainer.local_rank):
                for j in mine:
                    s = slice(j * self.slice_size, min((j + 1) * self.slice_size, 2 * m))
                    res = evaluator.evaluate(params[s].contiguous(), obs_mean[s].contiguous(), obs_var[s].contiguous(),
                                             seed=self.seed)
                    out[s, 0] = torch.from_numpy(res.objectives)
                    out[s, 1] = torch.from_numpy(res.episode_lengths.mean(1).astype(np.float64))
                    out[s, 2] = torch.from_numpy(res.nonfinite.astype(np.float64))
                    out[s, 3:] = torch.from_numpy(res.measures)
        # NaN (a blown-up policy) would poison the sum: a finite placeholder goes through, the flag carries the fact.
        out = torch.nan_to_num(out, nan=0.0)
        if world > 1:
            out = trainer.strategy.reduce(out.to(pl_module.device), reduce_op="sum").cpu()
        out_np = out.numpy()
        out_np[out_np[:, 2] > 0, 3:] = np.nan
        out_np[out_np[:, 2] > 0, 0] = np.nan
        orig, gen = out_np[:m], out_np[m:]
        gen_obj = gen[:, 0]
        offset = QD_OFFSETS_PER_STEP.get(archive.env.name, 0.0)
        metrics = {
            "reward_ratio": reward_ratio(gen_obj, orig[:, 0]),
            "measure_js_divergence": measure_js_divergence(gen[:, 3:], orig[:, 3:]),
            "mean_error_in_measure": mean_error_in_measure(batch["measures"].cpu().numpy(), gen[:, 3:]),
            "qd_score": float(np.nansum(gen_obj + offset * gen[:, 1])),
            "original_qd_score": float(np.nansum(orig[:, 0] + offset * orig[:, 1])),
            "nonfinite_policies": float(gen[:, 2].sum()),
        }
        arrays = {
            "original_measures": orig[:, 3:],
            "generated_measures": gen[:, 3:],
            "generated_objectives": gen_obj,
            "original_objectives": orig[:, 0],
        }
        return metrics, arrays

    def _log_figures(self, trainer: L.Trainer, arrays: dict[str, np.ndarray]) -> None:
        experiment = getattr(trainer.logger, "experiment", None)
        if experiment is None or not hasattr(experiment, "add_figure"):
            return
        from lightning_pdiff.evaluation.plots import heatmap_figure, measure_scatter_figure

        step = trainer.global_step
        experiment.add_figure(
            "rollout/measures", measure_scatter_figure(arrays["original_measures"], arrays["generated_measures"]), step
        )
        if self._archive.measure_dim <= 2:
            ok = np.isfinite(arrays["generated_objectives"]) & np.isfinite(arrays["generated_measures"]).all(1)
            if ok.any():
                fig = heatmap_figure(
                    (arrays["generated_measures"][ok], arrays["generated_objectives"][ok], self._archive.grid),
                    title="Generated policies (CVT subset)",
                )
                experiment.add_figure("rollout/generated_heatmap", fig, step)


def _pin_jax_to(device: torch.device) -> None:
    """Let JAX see only the module's GPU, if JAX has not started its backends yet.

    JAX opens every visible GPU when it starts (a CUDA context and an allocator on each), so under DDP on one node
    with ``W`` GPUs each of the ``W`` processes would hold ``W`` contexts, on GPUs the other ranks train on.
    ``jax_cuda_visible_devices`` (what ``jax.distributed`` uses for the same purpose) restricts this process's
    JAX to the GPU torch trains on. Left alone: a module off CUDA, a user's own ``jax_cuda_visible_devices``, or a
    process whose JAX already started (then :class:`_jax_device_for` picks the matching device).
    """
    if device.type != "cuda" or device.index is None:
        return
    import jax

    try:
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized() or jax.config.read("jax_cuda_visible_devices") != "all":
            return
    except (ImportError, AttributeError, KeyError):  # an API moved: better all GPUs than a wrong one
        return
    jax.config.update("jax_cuda_visible_devices", str(device.index))


class _jax_device_for:
    """Run JAX on the accelerator of this process's module: the GPU torch uses (same CUDA ordinal), the only one
    JAX sees after :func:`_pin_jax_to`, else the ``local_rank``-th; on CPU JAX keeps its default device."""

    def __init__(self, device: torch.device, local_rank: int) -> None:
        import jax

        devices = [d for d in jax.devices() if d.platform != "cpu"]
        chosen = None
        if len(devices) == 1:
            chosen = devices[0]
        elif devices:
            same = [d for d in devices if device.type == "cuda" and getattr(d, "local_hardware_id", None) == device.index]
            chosen = same[0] if same else devices[local_rank % len(devices)]
        self._ctx = jax.default_device(chosen) if chosen is not None else None

    def __enter__(self) -> None:
        if self._ctx is not None:
            self._ctx.__enter__()

    def __exit__(self, *exc: Any) -> None:
        if self._ctx is not None:
            self._ctx.__exit__(*exc)
