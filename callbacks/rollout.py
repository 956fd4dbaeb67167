"""Rollout evaluation during training: generated policies are run in Brax and compared with the originals.

Every ``every_n_epochs`` epochs, at the end of validation, :class:`RolloutEvaluation`

1. takes the CVT subset of the datamodule's archive (best elite of each of ``n_regions`` regions),
2. scores the module on it with :func:`~lightning_pdiff.evaluation.fidelity.rollout_and_score`, the function
   behind ``pdiff evaluate reconstruct``: one policy per subset elite from the module's ``make_policies``
   (:class:`~lightning_pdiff.models.protocols.PolicySource`: the VAE reconstructs the elite, the LDM generates
   from its measures or its text label), rolled out next to the originals (same episodes, same reset keys,
   deterministic mean actions), both inserted into an empty archive of the grid, and
3. logs every metric of :func:`~lightning_pdiff.evaluation.fidelity.score_rollouts` as ``rollout/<name>`` on
   every rank (``reward_ratio``, ``measure_js_divergence``, ``mean_error_in_measure``, ``qd_score``,
   ``original_qd_score``, ``qd_ratio``, ``coverage``, ``coverage_ratio``, ``nonfinite_policies``, ...), plus
   a figure of original vs generated measures and a heatmap of the generated objectives on rank 0, and
4. on rank 0, replays of ``log_replays`` generated policies (those of the subset's first elites), one deterministic
   episode each, as animated images ``rollout/replay_<i>`` (:mod:`lightning_pdiff.replay`; TensorBoard's image
   dashboard plays them), with what they cost in seconds as ``rollout/replay_seconds``. They use the ``recorded``
   rollout (:mod:`lightning_pdiff.evaluation.rollout`) with one policy per call, compiled once per fit.

The logged values are those ``reconstruction_report`` gives for the subset with ``chunk_size=slice_size``
and the same seed. The originals are rolled out at the first evaluation only (with the generated policies, in
the same evaluator calls); later evaluations reuse their results, which do not change.

Under DDP the rollouts are shared out: the policies are cut into fixed-size slices, slice ``j`` is rolled out by
rank ``j % world_size`` on its own device, and the results are summed across ranks (every other rank
contributes zeros, so the sum is exact). Each policy sits at the same position of the same slice whatever the
number of processes, so the logged values equal a single-process run bit for bit. Every rank takes part in the
one collective, so none waits forever. The evaluator is built and compiled once, at the first evaluation. On a
GPU, JAX runs on the GPU of the rank's module and, when this callback is the first to start JAX in the process,
sees only that GPU (no context on the other ranks' GPUs).
"""

from __future__ import annotations

import logging
from typing import Any

import lightning as L
import numpy as np
import torch

from lightning_pdiff.archive import Archive, ArchiveError, cvt_subset
from lightning_pdiff.data.datamodules import elite_batch  # noqa: F401  (re-exported by callbacks/__init__.py)
from lightning_pdiff.models.protocols import PolicySource

log = logging.getLogger(__name__)

#: The old name of :class:`~lightning_pdiff.models.protocols.PolicySource` (what a module offers this callback),
#: kept for imports.
RolloutPolicySource = PolicySource

#: Width and height of the replays logged to TensorBoard, pixels.
REPLAY_SIZE = (160, 106)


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
        log_replays: Generated policies whose replay (one episode) is logged to TensorBoard on rank 0 (0: none).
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
        log_replays: int = 2,
    ) -> None:
        super().__init__()
        if every_n_epochs <= 0 or n_regions <= 0 or num_episodes <= 0 or slice_size <= 0:
            raise ValueError("every_n_epochs, n_regions, num_episodes and slice_size must be positive")
        if log_replays < 0:
            raise ValueError(f"log_replays must be 0 or more, got {log_replays}")
        self.every_n_epochs = every_n_epochs
        self.n_regions = n_regions
        self.num_episodes = num_episodes
        self.episode_length = episode_length
        self.cvt_seed = cvt_seed
        self.seed = seed
        self.slice_size = slice_size
        self.log_figures = log_figures
        self.log_replays = int(log_replays)
        self._replay_evaluator: Any = None
        self._archive: Archive | None = None
        self._indices: np.ndarray | None = None
        self._subset: Archive | None = None
        self._evaluator: Any = None
        self._originals: Any = None  # the subset's own Rollouts, after the first evaluation
        self.last_metrics: dict[str, float] = {}

    # ------------------------------------------------------------------ setup
    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if not isinstance(pl_module, PolicySource):
            renamed = " (rollout_policies is now called make_policies)" if hasattr(pl_module, "rollout_policies") else ""
            raise TypeError(
                f"{type(pl_module).__name__} has no make_policies(elites, seed){renamed}: cannot evaluate rollouts"
            )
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
        self._subset = archive.select(self._indices)
        self._originals = None

    def _get_evaluator(self) -> Any:
        if self._evaluator is None:
            from lightning_pdiff.evaluation.fidelity import RolloutSettings, make_evaluator

            settings = RolloutSettings(num_episodes=self.num_episodes, episode_length=self.episode_length,
                                       chunk_size=self.slice_size)
            self._evaluator = make_evaluator(self._archive, settings)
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
        if self.log_replays and trainer.is_global_zero:
            seconds = self._log_replays(trainer, pl_module)
            if seconds is not None:
                # Rank 0 only (the others roll out no replay): not synced, and not for monitoring.
                pl_module.log("rollout/replay_seconds", seconds, on_step=False, on_epoch=True, rank_zero_only=True)

    @torch.no_grad()
    def evaluate(self, trainer: L.Trainer, pl_module: L.LightningModule) -> tuple[dict[str, float], dict[str, np.ndarray]]:
        """Generate, roll out (shared across ranks), gather, and compute the metrics (:func:`rollout_and_score`)."""
        from lightning_pdiff.evaluation.fidelity import rollout_and_score

        device = pl_module.device

        def sum_across_ranks(t: torch.Tensor) -> torch.Tensor:
            return trainer.strategy.reduce(t.to(device), reduce_op="sum")

        _pin_jax_to(device)  # before the evaluator starts JAX
        evaluator = self._get_evaluator()
        was_training = pl_module.training
        pl_module.eval()
        try:
            with _jax_device_for(device, trainer.local_rank):
                scored = rollout_and_score(
                    pl_module, self._subset, evaluator, self.seed, originals=self._originals,
                    generate_batch=len(self._subset), device=device, rank=trainer.global_rank,
                    world_size=trainer.world_size, sum_across_ranks=sum_across_ranks,
                )
        finally:
            pl_module.train(was_training)
        self._originals = scored.original_rollouts
        orig, gen = scored.original_rollouts, scored.generated_rollouts
        arrays = {
            "original_measures": orig.measures,
            "generated_measures": gen.measures,
            "generated_objectives": gen.objectives,
            "original_objectives": orig.objectives,
        }
        return dict(scored.metrics), arrays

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


    @torch.no_grad()
    def _log_replays(self, trainer: L.Trainer, pl_module: L.LightningModule) -> float | None:
        """Roll out and log the replays (module docstring, step 4); the seconds it took, or ``None`` without a
        TensorBoard logger."""
        import time

        experiment = getattr(trainer.logger, "experiment", None)
        if experiment is None or not hasattr(experiment, "_get_file_writer"):
            return None
        from lightning_pdiff.evaluation.evaluator import Evaluator
        from lightning_pdiff.evaluation.fidelity import source_policies
        from lightning_pdiff.replay import render_replays, tensorboard_image

        start = time.perf_counter()
        n = min(self.log_replays, len(self._subset))
        env = self._archive.env
        if self._replay_evaluator is None:
            self._replay_evaluator = Evaluator(env.name, self._archive.spec, num_policies=1, num_episodes=1,
                                               episode_length=self.episode_length or env.episode_length,
                                               backend=env.backend, chunk_size=1, record=True)
        was_training = pl_module.training
        pl_module.eval()
        try:
            policies = source_policies(pl_module, self._subset.select(np.arange(n)), self.seed,
                                       device=pl_module.device)
        finally:
            pl_module.train(was_training)
        with _jax_device_for(pl_module.device, trainer.local_rank):
            result = self._replay_evaluator.evaluate(*policies, seed=self.seed)
        writer = experiment._get_file_writer()
        # Small and at half the page's frame rate: a fit logs them at every evaluation.
        w, h = REPLAY_SIZE
        for i, replay in enumerate(render_replays(self._replay_evaluator.env, result, width=w, height=h, fmt="GIF",
                                                  frame_seconds=0.16)):
            writer.add_summary(tensorboard_image(f"rollout/replay_{i}", replay, w, h), trainer.global_step)
        return time.perf_counter() - start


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
