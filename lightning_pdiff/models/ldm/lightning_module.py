"""LightningModule training the latent diffusion model on a :class:`~lightning_pdiff.data.LatentDataModule`.

The policy VAE comes from a trained checkpoint and stays frozen: its posterior means are the diffusion model's
data, and its decoder turns sampled latents back into policies. Everything sampling needs (VAE weights and
normaliser, latent scale, UNet, conditioner, schedule arguments) is saved in this module's checkpoint, so
``LatentDiffusionModule.load_from_checkpoint(path).generate(...)`` works without the VAE file or the archive.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any, Literal

import lightning as L
import numpy as np
import torch

from lightning_pdiff.archive.archive import Archive
from lightning_pdiff.archive.spec import PolicySpec
from lightning_pdiff.data.datamodules import ArchiveDataModule, record_archive
from lightning_pdiff.diffusion.schedulers import BetaSchedule, DDPMScheduler, PredictionType
from lightning_pdiff.models.checkpoints import (
    REFITTED_BUFFERS,
    check_checkpoint_finite,
    check_finite,
    read_checkpoint,
    restoring_from,
)
from lightning_pdiff.models.hparams import checkpoint_arguments
from lightning_pdiff.models.ldm.conditioners import (
    DEFAULT_TEXT_ENCODER,
    Conditioner,
    MeasureConditioner,
    TextConditioner,
)
from lightning_pdiff.models.ldm.diffusion import LatentDiffusion, SamplerKind
from lightning_pdiff.models.ldm.unet import ConditionalUNet
from lightning_pdiff.models.optim import LRSchedule, scheduled
from lightning_pdiff.models.protocols import GeneratedPolicies, Policies
from lightning_pdiff.models.vae.lightning_module import VAEModule
from lightning_pdiff.models.vae.torch_model import PolicyVAE

if TYPE_CHECKING:
    from lightning.pytorch.utilities.types import OptimizerLRScheduler

Batch = Mapping[str, Any]

#: The paper's values of the :class:`LatentDiffusionModule` arguments whose defaults are the measured recipe;
#: every ``conf/paper/<env>/ldm.yaml`` spells them out. They were the defaults before, so a checkpoint that
#: predates one of these arguments was trained with its value here
#: (:meth:`LatentDiffusionModule.checkpoint_arguments`).
PAPER_SETTINGS: dict[str, Any] = {
    "condition_embedding": False,
    "measure_fourier_features": 0,
    "prediction_type": "epsilon",
    "lr_schedule": "constant",
    "sampler": "ddim",
    "num_sampling_steps": 100,
}


class LatentDiffusionModule(L.LightningModule):
    """Latent diffusion over a frozen policy VAE, conditioned on measures or text labels.

    Latents: at the start of fitting the VAE encodes the training (and validation) elites once, taking posterior
    means, and keeps them in memory (``cache_latents``; 64 floats per elite); with ``cache_latents=False`` each
    batch is encoded as it comes. The latent scale factor ``1 / std`` is computed over the whole training split
    (the research code used one batch of 32) and saved in the checkpoint.

    Classifier-free guidance: a ``cond_dropout`` share of training conditions is replaced by a learned null
    condition. The model counts the optimisation passes that trained it and refuses ``guidance_scale != 1`` when
    there were none.

    Logged: ``train/loss``, ``val/loss`` (validation draws its steps and noise from a seeded generator, so the
    value is comparable across epochs).

    The defaults are the measured recipe (docs/training.md, "The module defaults"), which ``conf/<env>/ldm.yaml``
    use: Fourier features of the measures, the condition also in the UNet's time embedding, clean-latent
    prediction, a cosine learning-rate decay, and DPM-Solver++(2M) sampling in 5 steps. The paper's settings
    (raw measures, cross-attention only, noise prediction, a constant rate, 100 DDIM steps, the research code's
    UNet) are spelled out in ``conf/paper/<env>/ldm.yaml``, which replicates the paper.

    Args:
        vae_checkpoint: Checkpoint of a trained :class:`~lightning_pdiff.models.vae.VAEModule`.
        conditioning: ``"measures"`` (batch key ``measures``) or ``"text"`` (batch key ``label``).
        measure_dim: Number of measures (measure conditioning).
        model_channels: UNet base width (paper: 64).
        channel_mult: UNet width multipliers per level (paper: (1, 2, 4)).
        num_res_blocks: ResBlocks per level (paper: 1).
        num_heads: Attention heads (paper: 4).
        d_cond: Condition token size (paper: 256).
        norm_groups: GroupNorm groups of the UNet.
        transformer_depth: Transformer blocks in the UNet middle (paper: 1).
        dropout: Dropout in the UNet ResBlocks.
        condition_embedding: Add the condition to the UNet's time embedding too (see
            :class:`~lightning_pdiff.models.ldm.unet.ConditionalUNet`); False is the paper's UNet.
        unet_options: Further :class:`~lightning_pdiff.models.ldm.unet.ConditionalUNet` arguments (None: our
            layout); ``conf/paper/`` passes ``RESEARCH_UNET``'s, the research code's network.
        measure_hidden: Hidden width of the measure encoder (paper: 256).
        measure_fourier_features: Random Fourier features of the measures fed to the measure encoder (0: raw
            measures, the paper's encoder); see
            :class:`~lightning_pdiff.models.ldm.conditioners.MeasureConditioner`.
        measure_fourier_scale: Their frequencies' standard deviation, in cycles per unit of measure.
        num_train_steps: Diffusion steps ``T`` (paper: 600).
        beta_schedule: ``"cosine"`` (paper) or ``"linear"``.
        beta_start: First beta of the linear schedule.
        beta_end: Last beta of the linear schedule.
        prediction_type: ``"sample"`` (the clean latent), ``"epsilon"`` (paper) or ``"v_prediction"``.
        cond_dropout: Share of training conditions replaced by the null condition (0: no guidance possible).
        lr: AdamW learning rate of the UNet and conditioner heads (paper: 1e-3).
        weight_decay: AdamW weight decay.
        lr_schedule: ``"cosine"``: decay per step to ``lr_final_fraction`` of each group's rate at the end of
            training (see :mod:`lightning_pdiff.models.optim`), or ``"constant"`` (paper).
        lr_warmup_steps: Linear warm-up steps of the cosine schedule.
        lr_final_fraction: Share of the rates left at the end of the cosine schedule.
        text_encoder: Hub id or local folder of the text encoder (text conditioning); see
            :class:`~lightning_pdiff.models.ldm.conditioners.TextConditioner`.
        text_encoder_config: ``T5Config`` arguments for a random text encoder instead (tests, smoke runs).
        text_lr: Learning rate of the text encoder, fine-tuned end to end; ``0`` freezes it (no gradients, eval mode,
            each distinct label encoded once and cached: a text step then costs what a measure step costs).
        text_max_length: Longest tokenised label.
        local_files_only: Load the text encoder without touching the network.
        cache_latents: Encode the elites once at the start of fitting (else per batch).
        encode_batch_size: Elites per VAE pass when encoding the archive.
        num_sampling_steps: Default sampling steps of :meth:`generate` (paper: 100).
        eta: Default DDIM eta of :meth:`generate` (paper: 0).
        sampler: Default sampler of :meth:`generate`: ``"dpm_solver"`` (DPM-Solver++(2M), as accurate as DDIM in
            far fewer steps; see ``benchmarks/ldm.py``) or ``"ddim"`` (paper).
        guidance_scale: Default classifier-free guidance scale of :meth:`generate`.
        vae_hparams: Filled in from ``vae_checkpoint`` and saved, so a checkpoint of this module rebuilds the
            VAE without the VAE file (its weights are in this module's state). Leave unset.
    """

    def __init__(
        self,
        vae_checkpoint: str,
        conditioning: Literal["measures", "text"] = "measures",
        measure_dim: int = 2,
        model_channels: int = 64,
        channel_mult: tuple[int, ...] = (1, 2, 4),
        num_res_blocks: int = 1,
        num_heads: int = 4,
        d_cond: int = 256,
        norm_groups: int = 32,
        transformer_depth: int = 1,
        dropout: float = 0.0,
        condition_embedding: bool = True,
        unet_options: dict[str, Any] | None = None,
        measure_hidden: int = 256,
        measure_fourier_features: int = 64,
        measure_fourier_scale: float = 10.0,
        num_train_steps: int = 600,
        beta_schedule: BetaSchedule = "cosine",
        beta_start: float = 1e-4,
        beta_end: float = 0.02,
        prediction_type: PredictionType = "sample",
        cond_dropout: float = 0.1,
        lr: float = 1e-3,
        weight_decay: float = 0.01,
        lr_schedule: LRSchedule = "cosine",
        lr_warmup_steps: int = 0,
        lr_final_fraction: float = 0.01,
        text_encoder: str = DEFAULT_TEXT_ENCODER,
        text_encoder_config: dict[str, Any] | None = None,
        text_lr: float = 1e-4,
        text_max_length: int = 64,
        local_files_only: bool = False,
        cache_latents: bool = True,
        encode_batch_size: int = 512,
        num_sampling_steps: int = 5,
        eta: float = 0.0,
        guidance_scale: float = 1.0,
        vae_hparams: dict[str, Any] | None = None,
        sampler: SamplerKind = "dpm_solver",
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        if conditioning not in ("measures", "text"):
            raise ValueError(f"conditioning must be 'measures' or 'text', got {conditioning!r}")
        if vae_hparams is None:
            # Read the VAE's own hyperparameters from its file: when LightningCLI builds this module, a nested
            # `VAEModule.load_from_checkpoint` would record *this* module's config as the VAE's `hparams`.
            try:
                ckpt = read_checkpoint(vae_checkpoint, what="VAE checkpoint")
            except FileNotFoundError:
                raise FileNotFoundError(
                    f"{vae_checkpoint}: no such VAE checkpoint (train one first: pdiff fit --config conf/<env>/vae.yaml)"
                ) from None
            # A NaN VAE would only show up later, as a latent scale that cannot be fitted.
            check_finite(vae_checkpoint, ckpt["state_dict"])
            vae_hparams = VAEModule.checkpoint_arguments(ckpt.get("hyper_parameters", {}))
            self.hparams["vae_hparams"] = vae_hparams
            vae_module = VAEModule(**vae_hparams)
            vae_module.load_state_dict(ckpt["state_dict"])
        else:
            vae_module = VAEModule(**VAEModule.checkpoint_arguments(vae_hparams))
        self.vae: PolicyVAE = vae_module.vae
        self.vae.requires_grad_(False)
        self.vae.eval()
        shape = tuple(self.vae.latent_shape)
        if len(shape) != 3 or shape[1] != shape[2]:
            raise ValueError(f"the UNet needs square (C, H, H) latents; the VAE's latent shape is {shape}")
        self.latent_shape: tuple[int, int, int] = (shape[0], shape[1], shape[2])

        conditioner: Conditioner
        if conditioning == "measures":
            conditioner = MeasureConditioner(
                measure_dim, d_cond, measure_hidden, measure_fourier_features, measure_fourier_scale
            )
        else:
            conditioner = TextConditioner(text_encoder, d_cond, text_max_length, text_encoder_config, local_files_only,
                                          freeze=text_lr == 0)
        unet = ConditionalUNet(
            in_channels=shape[0],
            sample_size=shape[1],
            model_channels=model_channels,
            channel_mult=channel_mult,
            num_res_blocks=num_res_blocks,
            num_heads=num_heads,
            d_cond=d_cond,
            norm_groups=norm_groups,
            transformer_depth=transformer_depth,
            dropout=dropout,
            condition_embedding=condition_embedding,
            one_token_condition=conditioning == "measures",
            **(unet_options or {}),
        )
        schedule = DDPMScheduler(num_train_steps, beta_schedule, beta_start, beta_end, prediction_type)
        self.diffusion = LatentDiffusion(unet, conditioner, schedule, cond_dropout)
        # NaN until fitted: multiplies VAE latents into the unit-variance units the UNet is trained on.
        self.register_buffer("latent_scale", torch.tensor(float("nan")))
        self._latent_cache: torch.Tensor | None = None

    latent_scale: torch.Tensor

    @classmethod
    def checkpoint_arguments(cls, hparams: Mapping[str, Any]) -> dict[str, Any]:
        """The constructor arguments a checkpoint's hyperparameters describe: its entries that are arguments
        (without e.g. LightningCLI's private ``_instantiator``), and for an argument of :data:`PAPER_SETTINGS` that
        the checkpoint predates, the value it was trained with rather than today's default."""
        return checkpoint_arguments(cls, hparams, PAPER_SETTINGS)

    # ------------------------------------------------------------------ facts
    @property
    def policy_spec(self) -> PolicySpec:
        return self.vae.spec

    @property
    def conditioner(self) -> Conditioner:
        return self.diffusion.conditioner

    @property
    def unet(self) -> ConditionalUNet:
        return self.diffusion.unet

    def train(self, mode: bool = True) -> LatentDiffusionModule:
        super().train(mode)
        self.vae.eval()  # frozen: BatchNorm statistics must not move
        return self

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Refuse NaN/Inf weights or optimizer states wherever a checkpoint is loaded (``--ckpt_path`` resume,
        ``load_from_checkpoint``): training on would spread them to every weight. An unfitted latent scale is
        accepted, since fitting refits it."""
        check_checkpoint_finite(restoring_from(self), checkpoint, unfitted_ok=REFITTED_BUFFERS)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Record the training archive's path as given and its absolute path (see
        :attr:`~lightning_pdiff.data.ArchiveDataModule.archive_record`)."""
        record_archive(self, checkpoint)

    def on_fit_start(self) -> None:
        # Lightning warns about every module in eval mode when training starts; the frozen VAE is meant to be.
        # Only that exact count is silenced, so any other module left in eval mode is still reported.
        n = sum(1 for _ in self.vae.modules())
        warnings.filterwarnings(
            "ignore", message=rf"Found {n} module\(s\) in eval mode at the start of training"
        )
        self.prepare_latents(self.trainer.datamodule)

    # ------------------------------------------------------------------ latents
    def _check_data(self, datamodule: Any) -> ArchiveDataModule:
        if not isinstance(datamodule, ArchiveDataModule):
            raise TypeError(
                "LatentDiffusionModule needs an ArchiveDataModule (e.g. LatentDataModule) to encode the archive, got "
                f"{type(datamodule).__name__}"
            )
        if datamodule.policy_spec != self.policy_spec:
            raise ValueError(
                f"the archive's policies ({datamodule.policy_spec.describe()}) differ from the VAE's "
                f"({self.policy_spec.describe()})"
            )
        if self.hparams.conditioning == "measures" and datamodule.measure_dim != self.hparams.measure_dim:
            raise ValueError(
                f"the archive has {datamodule.measure_dim} measures but the model was built for "
                f"measure_dim={self.hparams.measure_dim}"
            )
        if self.hparams.conditioning == "text" and not datamodule.with_labels:
            raise ValueError("text conditioning needs a LatentDataModule with use_labels=True")
        if not self.hparams.cache_latents and not datamodule.with_policies:
            raise ValueError("cache_latents=False encodes every batch's policies, but the data module leaves them out "
                             "(set data.init_args.load_policies: true, or model.init_args.cache_latents: true)")
        return datamodule

    def encode_rows(self, archive: Archive, rows: np.ndarray) -> Iterator[tuple[np.ndarray, torch.Tensor]]:
        """The VAE's posterior means of ``archive``'s ``rows``: ``(rows, means (n, C, H, W))`` chunk by chunk, rows
        read in sorted order (memmap friendly), in the VAE's units (no latent scale)."""
        rows = np.sort(np.asarray(rows))
        step = self.hparams.encode_batch_size
        for s in range(0, len(rows), step):
            r = rows[s : s + step]
            params, obs_mean, obs_var = (
                torch.from_numpy(np.asarray(a[r], dtype=np.float32)).to(self.device)
                for a in (archive.params, archive.obs_mean, archive.obs_var)
            )
            mean, _ = self.vae.encode(params, obs_mean, obs_var)
            yield r, mean

    @torch.no_grad()
    def prepare_latents(self, datamodule: ArchiveDataModule) -> None:
        """Fit the latent scale over the training split (unless already set, e.g. from a checkpoint) and, with
        ``cache_latents``, encode the training and validation elites once. Called when fitting starts."""
        dm = self._check_data(datamodule)
        need_scale = not bool(torch.isfinite(self.latent_scale))
        need_cache = self.hparams.cache_latents and self._latent_cache is None
        if not (need_scale or need_cache):
            return
        rows = np.union1d(dm.train_indices, dm.val_indices) if need_cache else np.asarray(dm.train_indices)
        cache = None
        if need_cache:
            cache = torch.full((len(dm.archive), *self.latent_shape), float("nan"), device=self.device)
        total = torch.zeros((), dtype=torch.float64, device=self.device)
        total_sq = torch.zeros((), dtype=torch.float64, device=self.device)
        count = 0
        for r, mean in self.encode_rows(dm.archive, rows):
            if cache is not None:
                cache[torch.from_numpy(r).to(self.device)] = mean
            in_train = torch.from_numpy(np.isin(r, dm.train_indices)).to(self.device)
            m = mean[in_train].double()
            total += m.sum()
            total_sq += m.square().sum()
            count += m.numel()
        if need_scale:
            var = total_sq / count - (total / count) ** 2
            std = float(var.clamp_min(0.0).sqrt())
            if not std > 1e-12:
                raise RuntimeError(
                    "the VAE maps every training elite to the same latent; the latent scale is undefined"
                )
            self.latent_scale.fill_(1.0 / std)
        self._latent_cache = cache

    def batch_latents(self, batch: Batch) -> torch.Tensor:
        """Scaled posterior-mean latents ``(B, C, H, W)`` of a batch's elites."""
        if self.hparams.cache_latents:
            if self._latent_cache is None:
                self.prepare_latents(self.trainer.datamodule)
            assert self._latent_cache is not None
            z = self._latent_cache[batch["index"].to(self._latent_cache.device)]
            if not bool(torch.isfinite(z).all()):
                raise RuntimeError("a batch holds elites outside the encoded train/val split")
        else:
            with torch.no_grad():
                z, _ = self.vae.encode(batch["params"], batch["obs_mean"], batch["obs_var"])
        return z * self.latent_scale

    # ------------------------------------------------------------------ training
    def _conditions(self, batch: Batch) -> torch.Tensor | Sequence[str]:
        return batch[self.conditioner.batch_key]

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        z = self.batch_latents(batch)
        loss = self.diffusion.loss(z, self._conditions(batch))
        self.log("train/loss", loss, on_step=True, on_epoch=True, prog_bar=True, batch_size=z.shape[0])
        return loss

    def _eval_loss(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        z = self.batch_latents(batch)
        generator = torch.Generator().manual_seed(batch_idx)
        return self.diffusion.loss(z, self._conditions(batch), generator=generator)

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        loss = self._eval_loss(batch, batch_idx)
        self.log("val/loss", loss, on_epoch=True, prog_bar=True, batch_size=len(batch["index"]), sync_dist=True)

    def test_step(self, batch: Batch, batch_idx: int) -> None:
        loss = self._eval_loss(batch, batch_idx)
        self.log("test/loss", loss, on_epoch=True, batch_size=len(batch["index"]), sync_dist=True)

    def configure_optimizers(self) -> OptimizerLRScheduler:
        text_params = []
        if isinstance(self.conditioner, TextConditioner):
            text_params = list(self.conditioner.encoder.parameters())
        text_ids = {id(p) for p in text_params}
        # Every parameter but the text encoder's, also those held fixed because they can never get a gradient (the
        # UNet's queries of one-key attention, an untrained null token): AdamW skips a parameter without a gradient,
        # and the group keeps the layout of checkpoints written before they were fixed (a resume matches
        # optimizer states to parameters by position).
        main = [p for p in self.diffusion.parameters() if id(p) not in text_ids]
        text_params = [p for p in text_params if p.requires_grad]  # none when the encoder is frozen
        groups: list[dict[str, Any]] = [{"params": main, "lr": self.hparams.lr}]
        if text_params:
            groups.append({"params": text_params, "lr": self.hparams.text_lr})
        # The fused kernel is several times faster than the per-tensor loop on CPU, where the step is a large
        # share of a training step.
        fused = self.device.type in ("cpu", "cuda")
        optimizer = torch.optim.AdamW(groups, lr=self.hparams.lr, weight_decay=self.hparams.weight_decay, fused=fused)
        return scheduled(self, optimizer)

    # ------------------------------------------------------------------ sampling
    def _raw_conditions(
        self, measures: torch.Tensor | np.ndarray | Sequence[Sequence[float]] | None, texts: Sequence[str] | None
    ) -> torch.Tensor | list[str]:
        if self.hparams.conditioning == "measures":
            if measures is None or texts is not None:
                raise ValueError("this model is conditioned on measures: pass measures=(B, k) and no texts")
            m = torch.as_tensor(measures if torch.is_tensor(measures) else np.asarray(measures, dtype=np.float32))
            m = m.to(self.device, torch.float32)
            if m.dim() != 2 or m.shape[1] != self.hparams.measure_dim:
                raise ValueError(f"measures must have shape (B, {self.hparams.measure_dim}), got {tuple(m.shape)}")
            return m
        if texts is None or measures is not None:
            raise ValueError("this model is conditioned on text: pass texts=[...] and no measures")
        if isinstance(texts, str):
            raise TypeError("texts must be a list of strings, not one string")
        return list(texts)

    @contextlib.contextmanager
    def _eval_mode(self) -> Iterator[None]:
        was_training = self.training
        self.eval()
        try:
            yield
        finally:
            self.train(was_training)

    def sampling_settings(self, guidance_scale: float | None = None, num_steps: int | None = None,
                          sampler: SamplerKind | None = None) -> dict[str, Any]:
        """``{"guidance_scale", "num_steps", "sampler"}`` that :meth:`generate` uses for these arguments: each
        ``None`` stands for the model's own setting (what a report or a policy file records)."""
        return {
            "guidance_scale": float(self.hparams.guidance_scale if guidance_scale is None else guidance_scale),
            "num_steps": int(self.hparams.num_sampling_steps if num_steps is None else num_steps),
            "sampler": str(self.hparams.get("sampler", "ddim") if sampler is None else sampler),
        }

    @torch.no_grad()
    def sample_latents(
        self,
        measures: torch.Tensor | np.ndarray | Sequence[Sequence[float]] | None = None,
        texts: Sequence[str] | None = None,
        *,
        guidance_scale: float | None = None,
        num_steps: int | None = None,
        sampler: SamplerKind | None = None,
        eta: float | None = None,
        seed: int | None = 0,
        batch_size: int = 1024,
    ) -> torch.Tensor:
        """Sample VAE latents for conditions (arguments as :meth:`generate`).

        Returns:
            ``(B, C, H, W)`` latents in the VAE's units (the scale factor divided back out).
        """
        if not bool(torch.isfinite(self.latent_scale)):
            raise RuntimeError("the latent scale is not fitted: train the model (or call prepare_latents) first")
        conditions = self._raw_conditions(measures, texts)
        settings = self.sampling_settings(guidance_scale, num_steps, sampler)
        gs, steps, kind = settings["guidance_scale"], settings["num_steps"], settings["sampler"]
        eta = self.hparams.eta if eta is None else eta
        # A CPU generator: the same seed gives the same noise on every device.
        generator = torch.Generator().manual_seed(seed) if seed is not None else None
        chunks = []
        with self._eval_mode():
            for s in range(0, len(conditions), batch_size):
                chunk = conditions[s : s + batch_size]
                chunks.append(self.diffusion.sample(chunk, self.latent_shape, gs, steps, eta, generator,
                                                    sampler=kind))
        return torch.cat(chunks) / self.latent_scale

    @torch.no_grad()
    def generate(
        self,
        measures: torch.Tensor | np.ndarray | Sequence[Sequence[float]] | None = None,
        texts: Sequence[str] | None = None,
        *,
        guidance_scale: float | None = None,
        num_steps: int | None = None,
        sampler: SamplerKind | None = None,
        eta: float | None = None,
        seed: int | None = 0,
        batch_size: int = 1024,
    ) -> GeneratedPolicies:
        """Generate one policy per condition: diffusion sampling in latent space, then the VAE decoder.

        The conditions are the only positional arguments; the sampling settings are keywords.

        Args:
            measures: ``(B, k)`` target measures (measure-conditioned models).
            texts: ``B`` text labels (text-conditioned models).
            guidance_scale: Classifier-free guidance scale (default: the ``guidance_scale`` hyperparameter).
            num_steps: Sampling steps (default: ``num_sampling_steps``).
            sampler: ``"dpm_solver"`` or ``"ddim"`` (default: the ``sampler`` hyperparameter).
            eta: DDIM eta (default: the ``eta`` hyperparameter; DPM-Solver takes 0 only).
            seed: Seed of the sampling noise (None: fresh randomness). The same seed, conditions and settings
                give the same policies.
            batch_size: Conditions per sampling pass.

        Returns:
            Flat PPGA-layout parameters ``(B, P)`` with obs means and variances ``(B, obs)``, archive units.
        """
        latents = self.sample_latents(
            measures, texts, guidance_scale=guidance_scale, num_steps=num_steps, sampler=sampler, eta=eta, seed=seed,
            batch_size=batch_size,
        )
        parts = [self.vae.decode(z) for z in latents.split(batch_size)]
        params, obs_mean, obs_var = (torch.cat(p) for p in zip(*parts))
        return GeneratedPolicies(params, obs_mean, obs_var)

    def make_policies(
        self,
        elites: Mapping[str, Any],
        seed: int,
        guidance_scale: float | None = None,
        num_steps: int | None = None,
        sampler: SamplerKind | None = None,
    ) -> Policies:
        """:class:`~lightning_pdiff.models.protocols.PolicySource`: one generated policy per elite, conditioned on
        its measures or its label (for the rollout callback and the reconstruction report).

        Args:
            elites: A batch in the DataModules' format (``measures``; ``label`` for text conditioning).
            seed: Sampling seed.
            guidance_scale: As :meth:`generate` (default: the model's).
            num_steps: As :meth:`generate` (default: the model's).
            sampler: As :meth:`generate` (default: the model's).

        Returns:
            ``(params (m, P), obs_mean (m, obs), obs_var (m, obs))`` in archive units.
        """
        conditions = elites[self.conditioner.batch_key]
        kind = "measures" if self.hparams.conditioning == "measures" else "texts"
        out = self.generate(**{kind: conditions}, guidance_scale=guidance_scale, num_steps=num_steps, sampler=sampler,
                            seed=seed)
        return out.params, out.obs_mean, out.obs_var
