"""LightningModule training the policy VAE on a :class:`~lightning_pdiff.data.PolicyDataModule`."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Literal

import lightning as L
import numpy as np
import torch

from lightning_pdiff.archive.spec import PolicySpec
from lightning_pdiff.data.datamodules import ArchiveDataModule, record_archive
from lightning_pdiff.models.checkpoints import (
    CheckpointError,
    check_checkpoint_finite,
    check_finite,
    read_checkpoint,
    restoring_from,
    state_mismatch,
)
from lightning_pdiff.models.compression import count_parameters
from lightning_pdiff.models.hparams import checkpoint_arguments
from lightning_pdiff.models.optim import LRSchedule, scheduled
from lightning_pdiff.models.protocols import Policies, PolicySource
from lightning_pdiff.models.vae.loss import VAELoss, VAELossTerms
from lightning_pdiff.models.vae.torch_model import DecoderType, EncoderType, PolicyVAE

if TYPE_CHECKING:
    from lightning.pytorch.utilities.types import OptimizerLRScheduler

#: A DataModule batch: ``params (B, P)``, ``obs_mean``/``obs_var (B, obs)`` and other keys the VAE ignores.
Batch = Mapping[str, Any]

#: The paper's values of the :class:`VAEModule` arguments whose defaults are the measured recipe; every
#: ``conf/paper/<env>/vae.yaml`` spells them out. They were the defaults before, so a checkpoint that predates
#: one of these arguments was trained with its value here (:meth:`VAEModule.checkpoint_arguments`).
PAPER_SETTINGS: dict[str, Any] = {"ghn_hidden": 16, "lr": 1e-4, "lr_schedule": "constant"}


#: The old name of :class:`~lightning_pdiff.models.protocols.PolicySource` (what the VAE offers the rollout
#: callback and the reconstruction report), kept for imports.
PolicyReconstructor = PolicySource


class VAEModule(L.LightningModule):
    """Trains :class:`~lightning_pdiff.models.vae.torch_model.PolicyVAE`.

    The defaults are the measured recipe (docs/training.md, "The module defaults"), which ``conf/<env>/vae.yaml``
    use: the GHN32 decoder, per-parameter archive normalisation, Adam 1e-3 decayed along a cosine to 1e-5.
    The paper's settings (GHN16, Adam 1e-4 at a constant rate, normalisation per env, the research code's encoder
    and decoder) are spelled out in ``conf/paper/<env>/vae.yaml``, which replicates the paper.

    Built from plain typed arguments so LightningCLI can create it from YAML; :meth:`from_spec` builds it from a
    :class:`PolicySpec`. Gradient clipping belongs to the Trainer: the configs set ``gradient_clip_val: 1.0``
    (the paper's clipping).

    In :meth:`setup` the module copies the data module's normalisation statistics (``param_stats`` of the
    training split, and the obs normalisers' centre and scale) into buffers, unless they are already fitted, e.g.
    after loading a checkpoint. Checkpoints therefore decode without the data.

    Logged per stage (``train``/``val``): ``loss``, ``recon``, ``obs``, ``kl``, ``functional``,
    ``action_rel_error``. Validation decodes the posterior mean, training a posterior sample.

    Args:
        obs_dim: Policy observation size.
        action_dim: Policy action size.
        hidden_sizes: Policy hidden widths.
        activation: Policy hidden nonlinearity.
        has_logstd: Whether the flat vectors start with ``actor_logstd``.
        latent_shape: Shape of one latent.
        ghn_hidden: Graph-hypernetwork node state size (8/16/32; paper: 16).
        head_hidden: Decoder head width (default ``4 * ghn_hidden``).
        code_dim: Decoder code size (default ``8 * ghn_hidden``).
        gnn_rounds: Message-passing forward + backward sweeps.
        encoder_hidden: Encoder feature size (paper: 64).
        encoder_channels: Conv channels of the per-matrix encoders.
        normalize: Per-parameter z-scoring of the archive (paper: on for humanoid and ant, off for walker2d and
            halfcheetah).
        encoder_type: ``"patch"`` (ours) or ``"research"`` (the research code's encoder; ``conf/paper/``).
        decoder_type: ``"tiled"`` (ours) or ``"research"`` (the research code's decoder; ``conf/paper/``).
        kl_coef: KL weight (paper: 1e-6).
        functional_weight: Weight of the action-error term (0: logged only).
        functional_states: States drawn per policy for the action error.
        lr: Adam learning rate (paper: 1e-4).
        lr_schedule: ``"cosine"``: decay per step to ``lr_final_fraction * lr`` at the end of training (see
            :mod:`lightning_pdiff.models.optim`), or ``"constant"`` (paper).
        lr_warmup_steps: Linear warm-up steps of the cosine schedule.
        lr_final_fraction: Share of ``lr`` left at the end of the cosine schedule.
        init_weights: A VAE checkpoint (from ``pdiff fit``) of the same architecture to start from: its weights and
            normalisation statistics are loaded, while the optimiser, the schedule and the epoch count start
            afresh. For fine-tuning a trained VAE with another loss (e.g. ``functional_weight``); resuming an
            interrupted run is ``--ckpt_path`` instead. Checkpoints of the fine-tuned model do not need the file.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_sizes: tuple[int, ...] = (128, 128),
        activation: Literal["tanh", "relu"] = "tanh",
        has_logstd: bool = True,
        latent_shape: tuple[int, ...] = (4, 4, 4),
        ghn_hidden: int = 32,
        head_hidden: int | None = None,
        code_dim: int | None = None,
        gnn_rounds: int = 1,
        encoder_hidden: int = 64,
        encoder_channels: int = 32,
        normalize: bool = True,
        encoder_type: EncoderType = "patch",
        decoder_type: DecoderType = "tiled",
        kl_coef: float = 1e-6,
        functional_weight: float = 0.0,
        functional_states: int = 32,
        lr: float = 1e-3,
        lr_schedule: LRSchedule = "cosine",
        lr_warmup_steps: int = 0,
        lr_final_fraction: float = 0.01,
        init_weights: str | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        self._spec = PolicySpec(obs_dim, action_dim, tuple(hidden_sizes), activation, has_logstd)
        self.vae = PolicyVAE(
            self._spec,
            latent_shape=latent_shape,
            ghn_hidden=ghn_hidden,
            head_hidden=head_hidden,
            code_dim=code_dim,
            gnn_rounds=gnn_rounds,
            encoder_hidden=encoder_hidden,
            encoder_channels=encoder_channels,
            normalize=normalize,
            encoder_type=encoder_type,
            decoder_type=decoder_type,
        )
        self.loss_fn = VAELoss(self._spec, kl_coef, functional_weight, functional_states)
        self.lr = lr
        if init_weights is not None:
            self._start_from(init_weights)

    def _start_from(self, path: str) -> None:
        """Load the weights of the VAE checkpoint ``path`` (``init_weights``); every problem names the file."""
        ckpt = read_checkpoint(path, what="VAE checkpoint")
        state = ckpt["state_dict"]
        mismatch = state_mismatch(self.state_dict(), state)
        if mismatch:
            raise CheckpointError(f"{path}: init_weights does not fit this model's architecture: {mismatch}")
        check_finite(path, state)
        self.load_state_dict(state)

    @classmethod
    def checkpoint_arguments(cls, hparams: Mapping[str, Any]) -> dict[str, Any]:
        """The constructor arguments a checkpoint's hyperparameters describe: its entries that are arguments
        (without e.g. LightningCLI's private ``_instantiator``), and for an argument of :data:`PAPER_SETTINGS` that
        the checkpoint predates, the value it was trained with rather than today's default."""
        args = checkpoint_arguments(cls, hparams, PAPER_SETTINGS)
        args.pop("init_weights", None)  # the checkpoint holds the weights; the starting file may be gone
        return args

    @classmethod
    def from_spec(cls, spec: PolicySpec, **kwargs: Any) -> VAEModule:
        """A module for ``spec``'s architecture; ``kwargs`` are the other constructor arguments."""
        return cls(
            obs_dim=spec.obs_dim,
            action_dim=spec.action_dim,
            hidden_sizes=spec.hidden_sizes,
            activation=spec.activation,
            has_logstd=spec.has_logstd,
            **kwargs,
        )

    @property
    def policy_spec(self) -> PolicySpec:
        return self._spec

    @property
    def latent_shape(self) -> tuple[int, ...]:
        return self.vae.latent_shape

    # ------------------------------------------------------------------ checkpoints
    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Refuse NaN/Inf weights or optimizer states wherever a checkpoint is loaded (``--ckpt_path`` resume,
        ``load_from_checkpoint``): training on would spread them to every weight."""
        check_checkpoint_finite(restoring_from(self), checkpoint)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Record the training archive's path as given and its absolute path (see
        :attr:`~lightning_pdiff.data.ArchiveDataModule.archive_record`)."""
        record_archive(self, checkpoint)

    # ------------------------------------------------------------------ normalisation statistics
    def setup(self, stage: str) -> None:
        """Fetch the normalisation statistics from ``trainer.datamodule`` unless they are already fitted.

        Raises:
            RuntimeError: ``normalize=True`` and the trainer has no archive data module to take them from. With
                ``normalize=False`` and no data module, the obs normalisers keep identity statistics (for good).
        """
        norm = self.vae.normalizer
        if norm.is_fitted:
            return
        datamodule = self.trainer.datamodule
        if isinstance(datamodule, ArchiveDataModule):
            self.fit_normalization(datamodule)
        elif norm.normalize_params:
            raise RuntimeError(
                "VAEModule(normalize=True) needs the archive's statistics: train with a PolicyDataModule, or call "
                "fit_normalization(datamodule) before fitting"
            )
        else:
            # Fixed from now on, so a resumed run cannot switch statistics halfway.
            norm.fitted.fill_(True)

    def fit_normalization(self, datamodule: ArchiveDataModule) -> None:
        """Copy the training split's statistics into the normaliser buffers.

        Args:
            datamodule: Supplies ``param_stats`` and the training elites' obs normalisers.
        """
        if datamodule.policy_spec != self._spec:
            raise ValueError(
                f"the data's policies ({datamodule.policy_spec.describe()}) differ from the model's "
                f"({self._spec.describe()})"
            )
        stats = datamodule.param_stats
        rows = np.sort(datamodule.train_indices)
        archive = datamodule.archive
        self.vae.normalizer.fit(
            stats.mean.to(self.device),
            stats.std.to(self.device),
            torch.from_numpy(np.asarray(archive.obs_mean[rows], dtype=np.float32)).to(self.device),
            torch.from_numpy(np.asarray(archive.obs_var[rows], dtype=np.float32)).to(self.device),
        )

    # ------------------------------------------------------------------ encoding and decoding
    def encode(
        self, params: torch.Tensor, obs_mean: torch.Tensor | None = None, obs_var: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, P)`` archive-unit parameters (and normalisers) -> ``(mean, logvar)``, each ``(B, *latent_shape)``."""
        return self.vae.encode(params, obs_mean, obs_var)

    def decode(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(B, *latent_shape)`` -> ``(params (B, P), obs_mean (B, obs), obs_var (B, obs))`` in archive units."""
        return self.vae.decode(z)

    def reconstruct(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Decode the posterior mean of a batch's policies: ``(params, obs_mean, obs_var)`` in archive units."""
        mean, _ = self.vae.encode(batch["params"], batch["obs_mean"], batch["obs_var"])
        return self.vae.decode(mean)

    @torch.no_grad()
    def make_policies(self, elites: Batch, seed: int) -> Policies:
        """:class:`~lightning_pdiff.models.protocols.PolicySource`: the reconstructions of ``elites`` (posterior
        means, so ``seed`` is unused)."""
        return self.reconstruct(elites)

    def decoder_num_params(self) -> int:
        """Parameters needed to decode a latent (hypernetwork and obs decoder; not the 2P normaliser buffers)."""
        return count_parameters(self.vae.decoder)

    # ------------------------------------------------------------------ training
    def compute_losses(self, batch: Batch, sample: bool = True) -> VAELossTerms:
        """Loss terms of a batch (no logging: also used by the benchmark)."""
        params, obs_mean, obs_var = batch["params"], batch["obs_mean"], batch["obs_var"]
        out = self.vae(params, obs_mean, obs_var, sample=sample)
        decoded = self.vae.normalizer.denormalize(out.params_n)
        return self.loss_fn(out, params, decoded, obs_mean, obs_var)

    def _log_terms(self, stage: str, terms: VAELossTerms, batch_size: int) -> None:
        # Training logs per step, evaluation per epoch, so every metric keeps its plain name (``train/loss``).
        train = stage == "train"
        self.log_dict(
            {f"{stage}/{k}": v.detach() for k, v in terms.as_dict().items()},
            on_step=train,
            on_epoch=not train,
            batch_size=batch_size,
            sync_dist=not train,
        )

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        terms = self.compute_losses(batch, sample=True)
        self._log_terms("train", terms, batch["params"].shape[0])
        return terms.loss

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        terms = self.compute_losses(batch, sample=False)
        self._log_terms("val", terms, batch["params"].shape[0])

    def test_step(self, batch: Batch, batch_idx: int) -> None:
        terms = self.compute_losses(batch, sample=False)
        self._log_terms("test", terms, batch["params"].shape[0])

    def configure_optimizers(self) -> OptimizerLRScheduler:
        """Adam, with the ``lr_schedule``; the fused kernel where this torch supports it on the device (CPU since
        torch 2.4): the decoder's dictionaries make the update a large share of a step, and the per-tensor loop
        costs several times more."""
        try:
            optimizer = torch.optim.Adam(self.parameters(), lr=self.lr, fused=True)
        except RuntimeError:
            optimizer = torch.optim.Adam(self.parameters(), lr=self.lr)
        return scheduled(self, optimizer)
