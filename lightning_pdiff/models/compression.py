"""Compression ratio of a generative model over the archive it distils (the paper's GHN ablation table)."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

from torch import nn

from lightning_pdiff.archive.spec import PolicySpec

if TYPE_CHECKING:
    from lightning_pdiff.models.ldm import LatentDiffusionModule
    from lightning_pdiff.models.vae import VAEModule


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters of ``module`` (buffers are not counted)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


@dataclasses.dataclass(frozen=True)
class Compression:
    """Sizes of a model and the archive it replaces.

    Attributes:
        model_params: Decoder parameters plus, if given, the diffusion model's.
        archive_params: Parameters of all policies in the archive.
        ratio: ``archive_params / model_params``: the paper's "13:1" is ``ratio == 13``.
    """

    model_params: int
    archive_params: int
    ratio: float

    @property
    def model_fraction(self) -> float:
        """``model_params / archive_params`` (the paper's formula as written, the inverse of ``ratio``)."""
        return self.model_params / self.archive_params

    def report(self) -> dict[str, float | int]:
        """The keys a reconstruction report holds: ``compression_ratio``, ``model_parameters``,
        ``archive_parameters``."""
        return {"compression_ratio": self.ratio, "model_parameters": self.model_params,
                "archive_parameters": self.archive_params}


def compression_ratio(
    decoder_params: int,
    num_policies: int,
    spec: PolicySpec,
    diffusion_params: int = 0,
    include_obs_normalizer: bool = False,
) -> Compression:
    """Compression of an archive by a decoder (optionally plus a diffusion model).

    The paper divides the decoder's plus the diffusion model's parameters by the parameters of all policies in
    the archive and reports the inverse as "N:1"; :attr:`Compression.ratio` is that N.

    Args:
        decoder_params: Parameters of the decoder.
        num_policies: Elites in the archive.
        spec: Their architecture (``spec.num_params`` each).
        diffusion_params: Parameters of the diffusion model (0 for the decoder alone).
        include_obs_normalizer: Count each elite's obs normaliser (``2 * obs_dim``) as archive parameters too.

    Raises:
        ValueError: a count is not positive.
    """
    model = decoder_params + diffusion_params
    per_policy = spec.num_params + (2 * spec.obs_dim if include_obs_normalizer else 0)
    archive = num_policies * per_policy
    if model <= 0 or archive <= 0 or diffusion_params < 0:
        raise ValueError(f"need positive sizes, got model={model} ({diffusion_params} diffusion), archive={archive}")
    return Compression(model, archive, archive / model)


def model_compression(model: VAEModule | LatentDiffusionModule, num_policies: int, spec: PolicySpec
                      ) -> dict[str, float | int]:
    """:meth:`Compression.report` of a trained model over its archive, counted as the paper does: the decoder for
    a VAE, the decoder plus the diffusion network and conditioner for an LDM. A text LDM also gets
    ``compression_ratio_without_text_encoder`` (its pretrained encoder left out).

    Args:
        model: The VAE or latent diffusion module.
        num_policies: Elites in the archive.
        spec: Their architecture.
    """
    decoder = count_parameters(model.vae.decoder)
    diffusion_net = getattr(model, "diffusion", None)
    if diffusion_net is None:  # a VAE
        return compression_ratio(decoder, num_policies, spec).report()
    diffusion = count_parameters(diffusion_net)
    out = compression_ratio(decoder, num_policies, spec, diffusion_params=diffusion).report()
    if model.hparams.conditioning == "text":
        text = count_parameters(model.conditioner.encoder)
        out["compression_ratio_without_text_encoder"] = compression_ratio(
            decoder, num_policies, spec, diffusion_params=diffusion - text
        ).ratio
    return out
