"""Latent diffusion model: conditional UNet and :class:`LatentDiffusion` (:mod:`.unet`), measure and text
conditioners (:mod:`.conditioners`), and the LightningModule (:mod:`.lightning_module`)."""

from lightning_pdiff.models.ldm.conditioners import (
    Condition,
    Conditioner,
    MeasureConditioner,
    TextConditioner,
    TextEncoderUnavailableError,
    load_text_encoder,
)
from lightning_pdiff.models.ldm.lightning_module import LatentDiffusionModule
from lightning_pdiff.models.ldm.unet import ConditionalUNet, LatentDiffusion, MapLinear, timestep_embedding

__all__ = [
    "ConditionalUNet",
    "Condition",
    "Conditioner",
    "LatentDiffusion",
    "LatentDiffusionModule",
    "MapLinear",
    "MeasureConditioner",
    "TextConditioner",
    "TextEncoderUnavailableError",
    "load_text_encoder",
    "timestep_embedding",
]
