"""Latent diffusion model: the conditional UNet (:mod:`.unet`), its sampling path (:mod:`.sampling`), the
diffusion engine with the training loss and guided sampling (:mod:`.diffusion`), measure and text conditioners
(:mod:`.conditioners`), and the LightningModule (:mod:`.lightning_module`)."""

from lightning_pdiff.models.ldm.conditioners import (
    Condition,
    Conditioner,
    MeasureConditioner,
    TextConditioner,
    TextEncoderUnavailableError,
    load_text_encoder,
)
from lightning_pdiff.models.ldm.diffusion import LatentDiffusion, SamplerKind
from lightning_pdiff.models.ldm.lightning_module import LatentDiffusionModule
from lightning_pdiff.models.ldm.sampling import SamplingUNet
from lightning_pdiff.models.ldm.unet import RESEARCH_UNET, ConditionalUNet, MapLinear, timestep_embedding

__all__ = [
    "ConditionalUNet",
    "Condition",
    "Conditioner",
    "LatentDiffusion",
    "LatentDiffusionModule",
    "MapLinear",
    "MeasureConditioner",
    "RESEARCH_UNET",
    "SamplerKind",
    "SamplingUNet",
    "TextConditioner",
    "TextEncoderUnavailableError",
    "load_text_encoder",
    "timestep_embedding",
]
