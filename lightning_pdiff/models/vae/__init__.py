"""Policy VAE: per-layer encoder, graph-hypernetwork decoder (:mod:`.torch_model`), loss (:mod:`.loss`) and
LightningModule (:mod:`.lightning_module`)."""

from lightning_pdiff.models.vae.lightning_module import PolicyReconstructor, VAEModule
from lightning_pdiff.models.vae.loss import VAELoss, VAELossTerms
from lightning_pdiff.models.vae.torch_model import (
    ArchiveNormalizer,
    GraphHyperNetwork,
    PolicyDecoder,
    PolicyEncoder,
    PolicyVAE,
    VAEOutput,
)

__all__ = [
    "ArchiveNormalizer",
    "GraphHyperNetwork",
    "PolicyDecoder",
    "PolicyEncoder",
    "PolicyReconstructor",
    "PolicyVAE",
    "VAELoss",
    "VAELossTerms",
    "VAEModule",
    "VAEOutput",
]
