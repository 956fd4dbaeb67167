"""The latent diffusion network: a conditional UNet on ``(C, H, W)`` latents, and :class:`LatentDiffusion`, which
joins it to a conditioner and a noise schedule (training loss, guided sampling).

The UNet follows the paper's: per resolution level one ResBlock (two spatial layers, GroupNorm + SiLU, plus a
projection of the sinusoidal time embedding), halving the map between levels, a middle of
ResBlock - spatial transformer (self-attention, cross-attention to the condition tokens, feed-forward) - ResBlock,
and a mirrored upsampling path with skip connections. Paper sizes: base 64 channels, multipliers (1, 2, 4),
4 heads, ``d_cond`` 256, on the VAE's ``(4, 4, 4)`` latent (4x4 -> 2x2 -> 1x1).

Where it departs from the research code, it is for CPU speed at these tiny map sizes: 3x3 convs only on maps
larger than 2x2 (:class:`MapLinear` below that), 2x2 stride-2 (transposed) convs to change resolution, halving
the channels on the way up, instead of 3x3 convs after nearest upsampling, and one up block per level instead of
two. At paper sizes that is 4.0 M parameters and 7.0 M multiply-adds per latent; the same layout with 3x3 convs
throughout and nearest upsampling needs about 18 M.

The research code's UNet (``ConditionalUNet(channels=64, n_res_blocks=1, channel_multipliers=[1, 2, 4], n_heads=4,
d_cond=256, attention_levels=[])``) is available as options, all of which default to the design above
(:data:`RESEARCH_UNET` sets them; ``conf/paper/`` uses it): skips from every input-side layer and one more up block
per level than down (``skip_connections="all"``), a middle of one ResBlock and the transformer
(``mid_res_blocks=1``), 3x3 stride-2 convs down and nearest upsampling + 3x3 conv up at constant width
(``resample="3x3"``), padded 3x3 convs at every map size (``spatial_layers="conv3x3"``) and PyTorch's default
initialisation (``zero_init=False``). At paper sizes that is 9,801,284 parameters, the research network's 9,868,444
less its measure MLP (66,560, our :class:`~lightning_pdiff.models.ldm.conditioners.MeasureConditioner`) and its
600 learned per-step loss log-variances (a term of its training objective, not of the network).

Sampling evaluates the network through :class:`SamplingUNet`, the same function with the work that does not change
across a sampling run's steps done once (see the notes above it); training uses the modules' forward.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import nn

from lightning_pdiff.diffusion.schedulers import DDIMScheduler, DPMSolverScheduler, NoiseSchedule, sample_loop
from lightning_pdiff.models.ldm.conditioners import Condition, Conditioner

#: The samplers :meth:`LatentDiffusion.sample` offers.
SamplerKind = Literal["ddim", "dpm_solver"]


def timestep_embedding(timesteps: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal embedding of diffusion steps.

    Args:
        timesteps: ``(B,)`` steps (integers or floats).
        dim: Embedding size (even).
        max_period: Longest wavelength.

    Returns:
        ``(B, dim)``: ``[cos(t * f_i), sin(t * f_i)]`` for ``dim / 2`` geometric frequencies ``f_i``.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=timesteps.device, dtype=torch.float32) / half)
    args = timesteps.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=1)
    return F.pad(emb, (0, dim % 2))


def _group_norm(groups: int, channels: int) -> nn.GroupNorm:
    if channels % groups:
        raise ValueError(f"norm_groups={groups} does not divide {channels} channels; choose sizes that it divides")
    return nn.GroupNorm(groups, channels, eps=1e-6)


def _zero(module: nn.Module) -> nn.Module:
    """Zero a layer's parameters: residual branches then start as the identity, which keeps early training stable."""
    for p in module.parameters():
        nn.init.zeros_(p)
    return module


class MapLinear(nn.Module):
    """A fully connected layer over a whole feature map: ``(B, C, H, W) -> (B, C', H', W')``.

    On a 2x2 or 1x1 map a zero-padded 3x3 conv is mostly padding (a 1x1 map only ever meets the centre tap),
    and oneDNN runs such convs several times slower per useful multiply than one matmul. This layer is that
    matmul; it can express every such conv (and more: the VAE's latent grid is a reshaped vector, so there is no
    translation symmetry to keep).

    Args:
        in_channels: ``C``.
        out_channels: ``C'``.
        in_size: ``H = W`` of the input.
        out_size: ``H' = W'`` of the output (default ``in_size``).
    """

    def __init__(self, in_channels: int, out_channels: int, in_size: int, out_size: int | None = None) -> None:
        super().__init__()
        self.out_channels = out_channels
        self.out_size = in_size if out_size is None else out_size
        self.linear = nn.Linear(in_channels * in_size**2, out_channels * self.out_size**2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(x.flatten(1)).view(x.shape[0], self.out_channels, self.out_size, self.out_size)


class ChannelLinear(nn.Linear):
    """A 1x1 conv as one matmul over the channel dim: ``(B, C, H, W) -> (B, C', H, W)`` (faster than oneDNN's
    1x1 conv on these small maps)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.movedim(1, -1)).movedim(-1, 1)


def _map_layer(in_channels: int, out_channels: int, size: int, dense_small_maps: bool = True) -> nn.Module:
    """A 3x3 conv on maps larger than 2x2, else :class:`MapLinear` (a padded 3x3 conv at every size unless
    ``dense_small_maps``)."""
    if size <= 2 and dense_small_maps:
        return MapLinear(in_channels, out_channels, size)
    return nn.Conv2d(in_channels, out_channels, 3, padding=1)


def _maybe_zero(module: nn.Module, zero: bool) -> nn.Module:
    return _zero(module) if zero else module


class ResBlock(nn.Module):
    """Two spatial layers with GroupNorm + SiLU; the time embedding is added between them.

    Args:
        in_channels: Input channels.
        out_channels: Output channels (a per-position linear map, i.e. a 1x1 conv, maps the skip path when they
            differ).
        emb_dim: Time-embedding size (the block receives it SiLU-activated).
        norm_groups: GroupNorm groups.
        size: Height and width of the feature map: 3x3 convs above 2, :class:`MapLinear` layers at 2 and 1.
        dropout: Dropout before the second layer.
        dense_small_maps: :class:`MapLinear` on 2x2 and 1x1 maps (False: padded 3x3 convs at every size).
        zero_init: Start the second layer at zero, so the block starts as its skip path.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        emb_dim: int,
        norm_groups: int,
        size: int,
        dropout: float = 0.0,
        dense_small_maps: bool = True,
        zero_init: bool = True,
    ) -> None:
        super().__init__()
        self.in_layers = nn.Sequential(
            _group_norm(norm_groups, in_channels),
            nn.SiLU(),
            _map_layer(in_channels, out_channels, size, dense_small_maps),
        )
        self.emb_proj = nn.Linear(emb_dim, out_channels)
        self.out_layers = nn.Sequential(
            _group_norm(norm_groups, out_channels),
            nn.SiLU(),
            nn.Dropout(dropout),
            _maybe_zero(_map_layer(out_channels, out_channels, size, dense_small_maps), zero_init),
        )
        self.skip = nn.Identity() if in_channels == out_channels else ChannelLinear(in_channels, out_channels)

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        """``(B, in, H, W)``, ``(B or 1, emb_dim)`` SiLU-activated time embedding -> ``(B, out, H, W)``."""
        h = self.in_layers(x) + self.emb_proj(emb)[:, :, None, None]
        return self.skip(x) + self.out_layers(h)


class Attention(nn.Module):
    """Multi-head attention from ``(B, Nq, dim)`` queries to ``(B, Nk, context_dim)`` keys/values.

    Args:
        dim: Query (and output) size.
        context_dim: Key/value input size.
        num_heads: Heads; ``dim`` must be divisible by it.
    """

    def __init__(self, dim: int, context_dim: int, num_heads: int) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"num_heads={num_heads} does not divide the attention width {dim}")
        self.num_heads = num_heads
        self.to_q = nn.Linear(dim, dim, bias=False)
        self.to_kv = nn.Linear(context_dim, 2 * dim, bias=False)
        self.to_out = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, context: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Attend.

        Args:
            x: ``(B, Nq, dim)``.
            context: ``(B, Nk, context_dim)``.
            mask: ``(B, Nk)`` bool, True for keys that may be attended (each row needs at least one).

        Returns:
            ``(B, Nq, dim)``.
        """
        b, nq, d = x.shape
        if context.shape[1] == 1:
            # Softmax over a single key is 1: the output is that key's value for every query (self-attention on
            # a 1x1 map, cross-attention to one measure token). Exact, and it skips the query/key projections.
            v = F.linear(context, self.to_kv.weight[d:])
            return self.to_out(v).expand(b, nq, d)
        h = self.num_heads
        q = self.to_q(x).view(b, nq, h, d // h).transpose(1, 2)
        k, v = self.to_kv(context).view(b, context.shape[1], 2, h, d // h).permute(2, 0, 3, 1, 4)
        attn_mask = None if mask is None else mask[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        return self.to_out(out.transpose(1, 2).reshape(b, nq, d))


class TransformerBlock(nn.Module):
    """Pre-norm self-attention, cross-attention to the condition, and a GELU feed-forward, each residual."""

    def __init__(self, dim: int, d_cond: int, num_heads: int) -> None:
        super().__init__()
        self.norm1, self.self_attn = nn.LayerNorm(dim), Attention(dim, dim, num_heads)
        self.norm2, self.cross_attn = nn.LayerNorm(dim), Attention(dim, d_cond, num_heads)
        self.norm3 = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def forward(self, x: torch.Tensor, cond: Condition) -> torch.Tensor:
        """``(B, N, dim)`` -> ``(B, N, dim)``."""
        h = self.norm1(x)
        x = x + self.self_attn(h, h)
        x = x + self.cross_attn(self.norm2(x), cond.tokens, cond.mask)
        return x + self.ff(self.norm3(x))


class SpatialTransformer(nn.Module):
    """Transformer blocks over the ``H * W`` positions of a feature map, conditioned by cross-attention."""

    def __init__(
        self, channels: int, d_cond: int, num_heads: int, norm_groups: int, depth: int = 1, zero_init: bool = True
    ) -> None:
        super().__init__()
        self.norm = _group_norm(norm_groups, channels)
        self.proj_in = nn.Linear(channels, channels)
        self.blocks = nn.ModuleList(TransformerBlock(channels, d_cond, num_heads) for _ in range(depth))
        self.proj_out = _maybe_zero(nn.Linear(channels, channels), zero_init)

    def forward(self, x: torch.Tensor, cond: Condition) -> torch.Tensor:
        """``(B, C, H, W)`` -> ``(B, C, H, W)``."""
        b, c, hgt, wid = x.shape
        h = self.proj_in(self.norm(x).flatten(2).transpose(1, 2))
        for block in self.blocks:
            h = block(h, cond)
        return x + self.proj_out(h).transpose(1, 2).reshape(b, c, hgt, wid)


class NearestUpsample(nn.Module):
    """Double a map by nearest-neighbour interpolation, then a padded 3x3 conv (the research code's up layer)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2, mode="nearest"))


def _downsample(channels: int, size: int, resample: str = "2x2", dense_small_maps: bool = True) -> nn.Module:
    """Halve a ``size x size`` map: a 2x2 stride-2 conv, or :class:`MapLinear` from a 2x2 map (``"2x2"``); a
    padded 3x3 stride-2 conv (``"3x3"``)."""
    if resample == "3x3":
        return nn.Conv2d(channels, channels, 3, stride=2, padding=1)
    if size <= 2 and dense_small_maps:
        return MapLinear(channels, channels, 2, 1)
    return nn.Conv2d(channels, channels, 2, stride=2)


def _upsample(
    in_channels: int, out_channels: int, size: int, resample: str = "2x2", dense_small_maps: bool = True
) -> nn.Module:
    """Double a ``size x size`` map: a 2x2 stride-2 transposed conv, or :class:`MapLinear` from a 1x1 map
    (``"2x2"``); :class:`NearestUpsample` (``"3x3"``)."""
    if resample == "3x3":
        return NearestUpsample(in_channels, out_channels)
    if size <= 1 and dense_small_maps:
        return MapLinear(in_channels, out_channels, 1, 2)
    return nn.ConvTranspose2d(in_channels, out_channels, 2, stride=2)


SkipConnections = Literal["blocks", "all"]
Resample = Literal["2x2", "3x3"]
SpatialLayers = Literal["auto", "conv3x3"]

#: The options that make :class:`ConditionalUNet` the research code's network (``algorithm/train.py`` of
#: ``SumeetBatra/diffusion_models``); with the paper's sizes (the defaults) it has the research UNet's parameter
#: count less its measure MLP and loss log-variances (see the module notes).
RESEARCH_UNET: dict[str, Any] = dict(
    skip_connections="all", mid_res_blocks=1, resample="3x3", spatial_layers="conv3x3", zero_init=False
)


def pooled_condition(cond: Condition) -> torch.Tensor:
    """``(B, d_cond)``: the mean of each row's unmasked condition tokens."""
    weights = cond.mask.to(cond.tokens.dtype).unsqueeze(-1)
    return (cond.tokens * weights).sum(1) / weights.sum(1).clamp_min(1.0)


class ConditionalUNet(nn.Module):
    """Noise-prediction UNet on latents, conditioned on a time step and a sequence of condition tokens.

    Maps larger than 2x2 use 3x3 convs, 2x2 stride-2 convs down and 2x2 stride-2 transposed convs up (the
    original UNet's "up-convolution"); 2x2 and 1x1 maps use :class:`MapLinear` layers throughout.

    Args:
        in_channels: Latent channels ``C`` (the VAE's ``(4, 4, 4)`` latent: 4).
        sample_size: Latent height and width (4); must be divisible by ``2 ** (len(channel_mult) - 1)``.
        model_channels: Base width (paper: 64).
        channel_mult: Width multiplier per resolution level (paper: (1, 2, 4)).
        num_res_blocks: ResBlocks per level and direction (paper: 1).
        num_heads: Attention heads in the middle transformer (paper: 4).
        d_cond: Condition token size (paper: 256).
        norm_groups: GroupNorm groups; must divide every width, including the skip concatenations.
        transformer_depth: Transformer blocks in the middle (paper: 1).
        dropout: Dropout inside the ResBlocks.
        condition_embedding: Also add a projection of the condition (its tokens' masked mean) to the time
            embedding, so every ResBlock sees it, as class-conditional diffusion UNets do. The paper's UNet
            (False) sees the condition only through the middle transformer's cross-attention; on the shipped
            walker2d archive that learned the measure -> policy map about 2.5 times more slowly (see README).
        skip_connections: ``"blocks"``: a skip from each down ResBlock to its mirror, ``num_res_blocks`` up blocks
            per level; ``"all"`` (the research code, as LDM/ADM UNets): skips also from the input layer and every
            downsampling layer, ``num_res_blocks + 1`` up blocks per level.
        mid_res_blocks: ResBlocks in the middle: 2 (before and after the transformer), or 1 (before it: the
            research code).
        resample: ``"2x2"``: 2x2 stride-2 convs down, 2x2 stride-2 transposed convs up that halve the width to the
            next level's; ``"3x3"`` (the research code): 3x3 stride-2 convs down, nearest upsampling + 3x3 conv up
            at constant width.
        spatial_layers: ``"auto"``: 3x3 convs on maps larger than 2x2, :class:`MapLinear` on 2x2 and 1x1 maps;
            ``"conv3x3"`` (the research code): padded 3x3 convs at every size.
        zero_init: Zero-initialise the layers that end residual branches (ResBlocks' second layers, the
            transformer's output projection) and the output layer; False keeps PyTorch's default initialisation
            (the research code).
    """

    def __init__(
        self,
        in_channels: int = 4,
        sample_size: int = 4,
        model_channels: int = 64,
        channel_mult: Sequence[int] = (1, 2, 4),
        num_res_blocks: int = 1,
        num_heads: int = 4,
        d_cond: int = 256,
        norm_groups: int = 32,
        transformer_depth: int = 1,
        dropout: float = 0.0,
        condition_embedding: bool = False,
        skip_connections: SkipConnections = "blocks",
        mid_res_blocks: int = 2,
        resample: Resample = "2x2",
        spatial_layers: SpatialLayers = "auto",
        zero_init: bool = True,
    ) -> None:
        super().__init__()
        if not channel_mult or min(channel_mult) < 1 or num_res_blocks < 1 or model_channels < 1:
            raise ValueError("channel_mult, num_res_blocks and model_channels must be positive")
        for name, value, allowed in (
            ("skip_connections", skip_connections, ("blocks", "all")),
            ("mid_res_blocks", mid_res_blocks, (1, 2)),
            ("resample", resample, ("2x2", "3x3")),
            ("spatial_layers", spatial_layers, ("auto", "conv3x3")),
        ):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        factor = 2 ** (len(channel_mult) - 1)
        if sample_size < factor or sample_size % factor:
            raise ValueError(
                f"sample_size {sample_size} cannot be halved {len(channel_mult) - 1} times "
                f"(channel_mult={tuple(channel_mult)}); use fewer levels"
            )
        self.in_channels = in_channels
        self.sample_size = sample_size
        self.model_channels = model_channels
        emb_dim = 4 * model_channels
        self.time_embed = nn.Sequential(nn.Linear(model_channels, emb_dim), nn.SiLU(), nn.Linear(emb_dim, emb_dim))
        self.cond_embed = nn.Linear(d_cond, emb_dim) if condition_embedding else None
        widths = [model_channels * m for m in channel_mult]
        sizes = [sample_size // 2**i for i in range(len(widths))]
        dense = spatial_layers == "auto"
        self.skip_connections = skip_connections
        self.conv_in = _map_layer(in_channels, model_channels, sample_size, dense)

        def res_block(c_in: int, c_out: int, size: int) -> ResBlock:
            return ResBlock(c_in, c_out, emb_dim, norm_groups, size, dropout, dense, zero_init)

        self.down_blocks = nn.ModuleList()
        self.downsamples = nn.ModuleList()
        ch = model_channels
        # Widths of the skips, in the order the down path makes them (the up path takes them last first).
        skip_widths = [ch] if skip_connections == "all" else []
        for i, w in enumerate(widths):
            blocks = nn.ModuleList()
            for _ in range(num_res_blocks):
                blocks.append(res_block(ch, w, sizes[i]))
                ch = w
                skip_widths.append(ch)
            self.down_blocks.append(blocks)
            if i < len(widths) - 1:
                self.downsamples.append(_downsample(ch, sizes[i], resample, dense))
                if skip_connections == "all":
                    skip_widths.append(ch)
            else:
                self.downsamples.append(nn.Identity())

        self.mid_in = res_block(ch, ch, sizes[-1])
        self.mid_attn = SpatialTransformer(ch, d_cond, num_heads, norm_groups, transformer_depth, zero_init)
        self.mid_out = res_block(ch, ch, sizes[-1]) if mid_res_blocks == 2 else None

        self.up_blocks = nn.ModuleList()
        self.upsamples = nn.ModuleList()
        up_per_level = num_res_blocks + (skip_connections == "all")
        for i in reversed(range(len(widths))):
            w = widths[i]
            blocks = nn.ModuleList()
            for _ in range(up_per_level):
                # Each up block takes the latest skip not yet taken, deepest first.
                blocks.append(res_block(ch + skip_widths.pop(), w, sizes[i]))
                ch = w
            self.up_blocks.append(blocks)
            if i == 0:
                self.upsamples.append(nn.Identity())
            elif resample == "3x3":
                self.upsamples.append(_upsample(ch, ch, sizes[i], resample, dense))
            else:
                # Halving the channels on the way up (as the original UNet's up-convolution does) keeps the next
                # level's concatenation, its most expensive input, at twice that level's width.
                self.upsamples.append(_upsample(ch, widths[i - 1], sizes[i], resample, dense))
                ch = widths[i - 1]
        assert not skip_widths

        self.out = nn.Sequential(
            _group_norm(norm_groups, ch),
            nn.SiLU(),
            _maybe_zero(_map_layer(ch, in_channels, sample_size, dense), zero_init),
        )

    @property
    def skips_after_downsampling(self) -> bool:
        """Whether the input layer and the downsampling layers also feed skips (``skip_connections="all"``)."""
        return self.skip_connections == "all"

    def forward(self, x: torch.Tensor, timesteps: torch.Tensor, cond: Condition) -> torch.Tensor:
        """Predict the model output (noise, for epsilon prediction) at ``(x_t, t)`` under ``cond``.

        Args:
            x: ``(B, C, H, W)`` noisy latents, ``H = W = sample_size``.
            timesteps: ``(B,)`` diffusion steps, or ``(1,)`` for one step shared by the batch (sampling), which
                computes the time embedding once.
            cond: Condition tokens ``(B, N, d_cond)`` with mask ``(B, N)``.

        Returns:
            ``(B, C, H, W)``.
        """
        if x.dim() != 4 or tuple(x.shape[1:]) != (self.in_channels, self.sample_size, self.sample_size):
            raise ValueError(
                f"expected latents (B, {self.in_channels}, {self.sample_size}, {self.sample_size}), "
                f"got {tuple(x.shape)}"
            )
        emb = self.time_embed(timestep_embedding(timesteps, self.model_channels).to(x.dtype))
        if self.cond_embed is not None:
            emb = emb + self.cond_embed(pooled_condition(cond))
        # SiLU once here rather than in every block's projection of the same embedding.
        emb = F.silu(emb)
        h = self.conv_in(x)
        every = self.skips_after_downsampling
        skips = [h] if every else []
        for blocks, down in zip(self.down_blocks, self.downsamples):
            for block in blocks:
                h = block(h, emb)
                skips.append(h)
            if not isinstance(down, nn.Identity):
                h = down(h)
                if every:
                    skips.append(h)
        h = self.mid_attn(self.mid_in(h, emb), cond)
        if self.mid_out is not None:
            h = self.mid_out(h, emb)
        for blocks, up in zip(self.up_blocks, self.upsamples):
            for block in blocks:
                h = block(torch.cat([h, skips.pop()], dim=1), emb)
            h = up(h)
        return self.out(h)


# ---------------------------------------------------------------------------------------------- sampling path
# Sampling calls the same network 100 times on one batch with one condition. The classes below evaluate
# ConditionalUNet's function (its own parameters, read when a sampler is built; nothing is saved) with the work that
# does not change across steps done once, and in a layout that suits these tiny maps: activations are
# ``(B, H * W, C)`` ("NHWC"), so the 3x3 convs run on channels-last views, per-position linear maps (skip
# projections, the 2x2 (transposed) convs) are single matmuls, and the dense layers of the 2x2 and 1x1 levels are
# the MapLinear weights with their rows and columns permuted into that order. In detail:
#
# * time: the SiLU-activated time embedding and every ResBlock's projection of it, for all the sampler's steps,
#   folded into the bias of the layer it is added to;
# * condition: cross-attention to a single token (one measure token, or a guided batch of them) is the value of
#   that token for every query (as in Attention.forward), so to_out(value) is computed once; with a 1x1 middle,
#   self-attention is over one position and to_out . value is one matrix;
# * GroupNorm (+ SiLU): the group statistics are two small matmuls with a group-averaging matrix (two-pass: the
#   mean, then the mean square deviation); oneDNN's GroupNorm costs ~0.1 ms per call on these maps, mostly
#   per-group overhead;
# * the input and output 3x3 convs (4 latent channels in or out) as one dense matmul each, and the ResBlock skip
#   projections accumulated into the output layer's matmul;
# * the research layout's layers (RESEARCH_UNET): padded 3x3 convs on 2x2 and 1x1 maps, 3x3 stride-2 convs and
#   nearest upsampling + 3x3 conv on maps of at most 4x4, as the dense matrices of those linear maps.
#
# Everything is exact in real arithmetic; in float32 the outputs match the module's forward to rounding.


def _positions_first(t: torch.Tensor) -> torch.Tensor:
    """``(B, C, H, W)`` -> contiguous ``(B, H * W, C)`` (a view of channels-last tensors)."""
    return t.permute(0, 2, 3, 1).reshape(t.shape[0], -1, t.shape[1]).contiguous()


def _sc_order(t: torch.Tensor, channels: int) -> torch.Tensor:
    """A ``(..., C * S)`` vector in MapLinear's (channel, position) order -> (position, channel) order."""
    return t.unflatten(-1, (channels, -1)).transpose(-1, -2).flatten(-2)


class _GroupNormAct:
    """``nn.GroupNorm`` (then SiLU, if asked) on ``(B, S, C)`` activations.

    Per-row reductions over a few elements and broadcasts over the innermost dim are slow on CPU, so the group
    statistics go through per-channel sums over the positions (a reduction of the outer dim) and two small
    matmuls: with the ``(C, G)`` group-averaging matrix to the groups, and with the ``(G, C)`` one-hot matrix back
    to the channels (times the GroupNorm weight, for the scale). Two passes, as ``nn.GroupNorm``: the mean, then
    the mean square deviation from it.
    """

    def __init__(self, norm: nn.GroupNorm, positions: int, silu: bool) -> None:
        groups, channels = norm.num_groups, norm.num_channels
        one_hot = F.one_hot(torch.arange(channels, device=norm.weight.device) // (channels // groups), groups)
        one_hot = one_hot.to(norm.weight.dtype)
        self.average = one_hot / (positions * channels // groups)  # (C, G)
        self.expand = one_hot.t().contiguous()  # (G, C)
        self.scale = self.expand * norm.weight.detach() if norm.affine else self.expand
        self.bias = norm.bias.detach() if norm.affine else None
        self.eps = torch.full((groups,), norm.eps, dtype=one_hot.dtype, device=one_hot.device)
        self.silu, self.positions = silu, positions

    def _channel_sums(self, x: torch.Tensor) -> torch.Tensor:
        return x.sum(1) if self.positions > 1 else x.view(x.shape[0], -1)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        mean = torch.mm(torch.mm(self._channel_sums(x), self.average), self.expand)
        centred = x - mean.unsqueeze(1)
        var = torch.addmm(self.eps, self._channel_sums(centred.square()), self.average)  # plus eps
        scale = torch.mm(var.rsqrt_(), self.scale).unsqueeze(1)
        y = centred.mul_(scale) if self.bias is None else torch.addcmul(self.bias, centred, scale)
        return F.silu(y, inplace=True) if self.silu else y


class _Dense:
    """A linear map of whole ``(B, S, C)`` maps as one matmul: ``x.view(B, -1) @ weight_t + bias``."""

    def __init__(self, weight_t: torch.Tensor, bias: torch.Tensor | None, out_channels: int) -> None:
        self.weight_t, self.bias, self.out_channels = weight_t, bias, out_channels

    @classmethod
    def of(cls, layer: MapLinear, in_channels: int, nchw_in: bool = False, nchw_out: bool = False) -> _Dense:
        """A MapLinear, its input and output in (position, channel) order unless NCHW ones are asked for."""
        w = layer.linear.weight.detach()
        c_out = layer.out_channels
        w = w.view(c_out, w.shape[0] // c_out, in_channels, w.shape[1] // in_channels)  # (Cout, So, Cin, Si)
        weight_t = w.permute(*((2, 3) if nchw_in else (3, 2)), *((0, 1) if nchw_out else (1, 0)))
        bias = layer.linear.bias.detach()
        return cls(weight_t.reshape(w.shape[2] * w.shape[3], -1), bias if nchw_out else _sc_order(bias, c_out), c_out)

    @classmethod
    def of_conv(cls, conv: nn.Conv2d, size: int, nchw_in: bool, nchw_out: bool) -> _Dense:
        """A padded 3x3 conv on a ``size x size`` map as one dense matrix (exact: each entry is one weight or 0),
        for inputs and outputs in NCHW or (position, channel) order: the sum over taps of a 0/1 matrix that says
        which input position each output position reads through that tap, times the tap's weights."""
        s, w = size * size, conv.weight.detach()
        k = w.shape[2] * w.shape[3]
        # taps[t, i, o] = 1 where output position o reads input position i through tap t: the taps' conv of
        # every one-hot input map.
        one_hot = torch.eye(s, dtype=w.dtype, device=w.device).view(s, 1, size, size)
        taps = F.conv2d(one_hot, torch.eye(k, dtype=w.dtype, device=w.device).view(k, 1, *w.shape[2:]), None, 1,
                        conv.padding).view(s, k, s).transpose(0, 1)
        dense = torch.einsum("tio,dct->icod", taps, w.flatten(2))  # (S_in, C_in, S_out, C_out)
        dense = dense.permute(*((1, 0) if nchw_in else (0, 1)), *((3, 2) if nchw_out else (2, 3)))
        bias = conv.bias.detach()
        bias = bias.repeat_interleave(s) if nchw_out else bias.repeat(s)
        return cls(dense.reshape(s * conv.in_channels, -1), bias, conv.out_channels)

    @classmethod
    def of_linear_map(cls, layer: nn.Module, in_channels: int, size: int) -> _Dense:
        """Any linear layer of ``(B, C, size, size)`` maps (here: a strided conv, nearest upsampling + conv) as one
        dense matrix between (position, channel) orders, read off the layer's response to every one-hot map."""
        p = next(layer.parameters())
        n = in_channels * size * size
        basis = torch.eye(n, dtype=p.dtype, device=p.device).view(n, in_channels, size, size)
        zero = layer(basis.new_zeros(1, in_channels, size, size))  # the bias, (1, C', H', W')
        response = layer(basis) - zero  # (n, C', H', W'), rows in NCHW input order
        c_out = response.shape[1]
        response = response.view(in_channels, size * size, c_out, -1)  # (Cin, Si, Cout, So)
        weight_t = response.permute(1, 0, 3, 2).reshape(n, -1)  # rows (Si, Cin), columns (So, Cout)
        return cls(weight_t.contiguous(), _sc_order(zero.flatten(), c_out), c_out)

    def __call__(self, x: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        b = x.shape[0]
        out = torch.addmm(self.bias if bias is None else bias, x.reshape(b, -1), self.weight_t)
        return out.view(b, -1, self.out_channels)


class _Conv3x3:
    """A padded conv on ``(B, S, C)`` activations through a channels-last view."""

    def __init__(self, conv: nn.Conv2d, size: int) -> None:
        self.weight = conv.weight.detach().contiguous(memory_format=torch.channels_last)
        self.bias, self.size, self.padding = conv.bias.detach(), size, conv.padding
        self.out_channels = conv.out_channels

    def __call__(self, x: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        b, s = x.shape[0], self.size
        nchw = x.view(b, s, s, -1).permute(0, 3, 1, 2)
        return _positions_first(F.conv2d(nchw, self.weight, self.bias if bias is None else bias, 1, self.padding))


def _spatial(layer: nn.Module, in_channels: int, size: int) -> _Dense | _Conv3x3:
    if isinstance(layer, MapLinear):
        return _Dense.of(layer, in_channels)
    if size <= 2:  # a padded conv on a 2x2 or 1x1 map is mostly padding: its dense matrix has fewer multiplies
        return _Dense.of_conv(layer, size, nchw_in=False, nchw_out=False)
    return _Conv3x3(layer, size)


class _Resample:
    """A 2x2 stride-2 conv (``up=False``) or transposed conv (``up=True``) on ``(B, S, C)`` activations: one matmul
    over the positions' 2x2 blocks, and a copy to move the blocks to or from their places in the map."""

    def __init__(self, conv: nn.Conv2d | nn.ConvTranspose2d, size: int, up: bool) -> None:
        w = conv.weight.detach()
        self.size, self.up, self.out_channels = size, up, conv.out_channels
        if up:  # (Cin, Cout, dy, dx) -> (Cin, (dy, dx, Cout))
            self.weight_t, self.bias = w.permute(0, 2, 3, 1).flatten(1).contiguous(), conv.bias.detach().repeat(4)
        else:  # (Cout, Cin, dy, dx) -> ((dy, dx, Cin), Cout)
            self.weight_t, self.bias = w.permute(2, 3, 1, 0).flatten(0, 2).contiguous(), conv.bias.detach()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        b, c, n = x.shape[0], x.shape[2], self.size // 2 if not self.up else self.size
        if self.up:  # (B, n * n, C) -> rows of 2x2 output blocks -> (B, 2n * 2n, Cout)
            blocks = torch.addmm(self.bias, x.reshape(-1, c), self.weight_t)
            blocks = blocks.view(b, n, n, 2, 2, self.out_channels).transpose(2, 3)
            return blocks.reshape(b, 4 * n * n, self.out_channels)
        blocks = x.view(b, n, 2, n, 2, c).transpose(2, 3).reshape(b * n * n, 4 * c)
        return torch.addmm(self.bias, blocks, self.weight_t).view(b, n * n, self.out_channels)


class _NCHWLayer:
    """Any layer of NCHW maps on ``(B, S, C)`` activations, through a channels-last view."""

    def __init__(self, layer: nn.Module, size: int) -> None:
        self.layer, self.size = layer, size

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        b, s = x.shape[0], self.size
        return _positions_first(self.layer(x.view(b, s, s, -1).permute(0, 3, 1, 2)))


def _resampler(layer: nn.Module, in_channels: int, size: int, up: bool) -> Callable[[torch.Tensor], torch.Tensor]:
    if isinstance(layer, nn.Identity):
        return lambda x: x
    if isinstance(layer, MapLinear):
        return _Dense.of(layer, in_channels)
    if isinstance(layer, NearestUpsample) or tuple(getattr(layer, "kernel_size", (2, 2))) != (2, 2):
        # The research layout's resampling: dense on the small maps of a latent UNet, else the layer itself.
        if size * (2 if up else 1) <= 4:
            return _Dense.of_linear_map(layer, in_channels, size)
        return _NCHWLayer(layer, size)
    return _Resample(layer, size, up)


class _ResBlockStep:
    """A ResBlock on ``(B, S, C)`` activations, its time projection precomputed for every sampling step.

    ``emb`` is the ``(steps, E)`` SiLU-activated embedding shared by the batch, or ``None`` when every row has its
    own (a network with ``condition_embedding``): then each call gets that step's ``(B, E)`` embedding and the
    projection is one small matmul per call.
    """

    def __init__(self, block: ResBlock, in_channels: int, size: int, emb: torch.Tensor | None) -> None:
        positions = size * size
        self.norm1 = _GroupNormAct(block.in_layers[0], positions, silu=True)
        self.layer1 = _spatial(block.in_layers[2], in_channels, size)
        self.norm2 = _GroupNormAct(block.out_layers[0], positions, silu=True)
        self.layer2 = _spatial(block.out_layers[3], self.layer1.out_channels, size)
        dense = isinstance(self.layer1, _Dense)
        self.bias1: list[torch.Tensor] | None = None
        self.emb_proj = _Linear.of(block.emb_proj)
        if emb is not None:
            # The time projection is added right after layer1: into its bias, one row per step.
            proj = F.linear(emb, block.emb_proj.weight, block.emb_proj.bias)
            self.bias1 = list((proj.repeat(1, positions) if dense else proj).add_(self.layer1.bias).unbind(0))
        self.skip_weight_t = None
        if not isinstance(block.skip, nn.Identity):  # accumulated into the output layer's result, biases summed
            self.skip_weight_t = block.skip.weight.detach().t().contiguous()
            skip_bias = block.skip.bias.detach()
            self.layer2.bias = self.layer2.bias + (skip_bias.repeat(positions) if dense else skip_bias)

    def __call__(self, x: torch.Tensor, step: int, emb: torch.Tensor | None = None) -> torch.Tensor:
        if self.bias1 is not None:
            h = self.layer1(self.norm1(x), self.bias1[step])
        else:  # per-row embeddings: add each row's projection to every position
            h = self.layer1(self.norm1(x)).add_(self.emb_proj(emb).unsqueeze(1))
        out = self.layer2(self.norm2(h))
        if self.skip_weight_t is None:
            return out.add_(x)
        out.view(-1, out.shape[2]).addmm_(x.reshape(-1, x.shape[2]), self.skip_weight_t)
        return out


class _Linear:
    """``nn.Linear`` as ``addmm`` with a contiguous ``(in, out)`` weight: MKL runs these small-batch matmuls about
    a fifth faster in that layout than with the transposed view that ``F.linear`` passes it."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor | None) -> None:
        self.weight_t = weight.detach().t().contiguous()
        self.bias = None if bias is None else bias.detach()

    @classmethod
    def of(cls, linear: nn.Linear) -> _Linear:
        return cls(linear.weight, linear.bias)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        rows = x.reshape(-1, x.shape[-1])
        out = torch.mm(rows, self.weight_t) if self.bias is None else torch.addmm(self.bias, rows, self.weight_t)
        return out.view(*x.shape[:-1], -1)


def _layer_norm(norm: nn.LayerNorm, x: torch.Tensor) -> torch.Tensor:
    return F.layer_norm(x, norm.normalized_shape, norm.weight, norm.bias, norm.eps)


class _TransformerBlockStep:
    """A TransformerBlock for one condition: cross-attention to a single token is that token's projected value
    for every query, computed once; self-attention over a single position is ``to_out(value(x))``, one matrix."""

    def __init__(self, block: TransformerBlock, positions: int, cond: Condition) -> None:
        self.block, self.cond = block, cond
        d = block.norm1.normalized_shape[0]
        self.cross = None
        if cond.tokens.shape[1] == 1:
            attn = block.cross_attn
            self.cross = attn.to_out(F.linear(cond.tokens, attn.to_kv.weight[d:]))  # (B, 1, d)
        self.self_attn = None
        if positions == 1:
            sa = block.self_attn
            self.self_attn = _Linear(sa.to_out.weight @ sa.to_kv.weight[d:], sa.to_out.bias)
        self.ff_in, self.ff_out = _Linear.of(block.ff[0]), _Linear.of(block.ff[2])
        self.gelu = block.ff[1].approximate

    def __call__(self, h: torch.Tensor) -> torch.Tensor:
        block = self.block
        if self.self_attn is None:
            n = block.norm1(h)
            h = h + block.self_attn(n, n)
        else:
            h = self.self_attn(_layer_norm(block.norm1, h)).add_(h)
        if self.cross is None:
            h = h + block.cross_attn(block.norm2(h), self.cond.tokens, self.cond.mask)
        else:
            h = h.add_(self.cross)
        ff = self.ff_out(F.gelu(self.ff_in(_layer_norm(block.norm3, h)), approximate=self.gelu))
        return ff.add_(h)


class _TransformerStep:
    """A SpatialTransformer on ``(B, S, C)`` activations (already its token layout) for one condition."""

    def __init__(self, st: SpatialTransformer, positions: int, cond: Condition) -> None:
        self.norm = _GroupNormAct(st.norm, positions, silu=False)
        self.proj_in, self.proj_out = _Linear.of(st.proj_in), _Linear.of(st.proj_out)
        self.blocks = [_TransformerBlockStep(block, positions, cond) for block in st.blocks]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        h = self.proj_in(self.norm(x))
        for block in self.blocks:
            h = block(h)
        return self.proj_out(h).add_(x)


def _dropout_active(module: nn.Module) -> bool:
    return any(isinstance(m, nn.Dropout) and m.p > 0 and m.training for m in module.modules())


class SamplingUNet:
    """A :class:`ConditionalUNet` evaluated for one sampling run: one batch of conditions and a known set of
    steps, with everything that does not change across steps precomputed (see the notes above).

    ``net(x, t)`` equals ``unet(x, torch.tensor([t]), cond)`` to float rounding, and on CPU takes about 0.6 of its
    time. It copies what it needs of the network's parameters when built (nothing is cached on the module, and
    the state dict is untouched), so build a new one after changing them.

    Args:
        unet: The network, in eval mode (or without active dropout).
        cond: The conditions of the batch, ``B`` rows (guided sampling: the conditional and null rows together).
        timesteps: The steps it will be called at.
    """

    def __init__(self, unet: ConditionalUNet, cond: Condition, timesteps: Sequence[int]) -> None:
        if _dropout_active(unet):
            raise ValueError("the sampling path has no dropout: put the network in eval mode")
        p = next(unet.parameters())
        self.batch_size = cond.batch_size
        self.steps = {t: i for i, t in enumerate(dict.fromkeys(int(t) for t in timesteps))}  # step -> table row
        size, ch = unet.sample_size, unet.in_channels
        self.in_shape = (ch, size, size)
        with torch.no_grad():
            t = torch.tensor(list(self.steps), device=p.device)
            time = unet.time_embed(timestep_embedding(t, unet.model_channels).to(p.dtype))
            # With condition_embedding every row has its own embedding: SiLU(time[step] + cond), formed per call.
            self.cond_emb = None if unet.cond_embed is None else unet.cond_embed(pooled_condition(cond))
            self.time_emb = time
            emb = F.silu(time) if self.cond_emb is None else None
            self.conv_in = self._input_layer(unet.conv_in, size)
            self.every_skip = unet.skips_after_downsampling
            self.down: list[tuple[list[_ResBlockStep], Callable[[torch.Tensor], torch.Tensor] | None]] = []
            for blocks, down in zip(unet.down_blocks, unet.downsamples):
                steps = [_ResBlockStep(block, block.in_layers[0].num_channels, size, emb) for block in blocks]
                last = isinstance(down, nn.Identity)
                resampler = None if last else _resampler(down, blocks[-1].emb_proj.out_features, size, up=False)
                self.down.append((steps, resampler))
                size = size if last else size // 2
            ch = unet.mid_in.emb_proj.out_features
            self.mid_in = _ResBlockStep(unet.mid_in, ch, size, emb)
            self.mid_attn = _TransformerStep(unet.mid_attn, size * size, cond)
            self.mid_out = None if unet.mid_out is None else _ResBlockStep(unet.mid_out, ch, size, emb)
            self.up: list[tuple[list[_ResBlockStep], Callable[[torch.Tensor], torch.Tensor]]] = []
            for blocks, up in zip(unet.up_blocks, unet.upsamples):
                steps = [_ResBlockStep(block, block.in_layers[0].num_channels, size, emb) for block in blocks]
                self.up.append((steps, _resampler(up, blocks[-1].emb_proj.out_features, size, up=True)))
                size = size if isinstance(up, nn.Identity) else size * 2
            self.out_norm = _GroupNormAct(unet.out[0], size * size, silu=True)
            self.out_layer = self._output_layer(unet.out[2], unet.out[0].num_channels, size)

    @staticmethod
    def _small(conv: nn.Conv2d, size: int) -> bool:
        """Whether a conv runs faster as a dense matmul: oneDNN is slow with few channels (the latent side), and
        on a map of at most 16 positions the dense matrix has at most 16 / 9 times the conv's multiplies."""
        return size * size <= 16 and min(conv.in_channels, conv.out_channels) < 16

    @classmethod
    def _input_layer(cls, layer: nn.Module, size: int) -> Callable[[torch.Tensor], torch.Tensor]:
        """NCHW latents -> ``(B, S, C)``."""
        if isinstance(layer, MapLinear):
            return _Dense.of(layer, layer.linear.in_features // size**2, nchw_in=True)
        if cls._small(layer, size):
            return _Dense.of_conv(layer, size, nchw_in=True, nchw_out=False)
        return lambda x: _positions_first(layer(x))

    @classmethod
    def _output_layer(cls, layer: nn.Module, channels: int, size: int) -> Callable[[torch.Tensor], torch.Tensor]:
        """``(B, S, C)`` -> NCHW, in any shape that views as the output's."""
        if isinstance(layer, MapLinear):
            return _Dense.of(layer, channels, nchw_out=True)
        if cls._small(layer, size):
            return _Dense.of_conv(layer, size, nchw_in=False, nchw_out=True)
        conv = _Conv3x3(layer, size)
        return lambda h: conv(h).transpose(1, 2).contiguous()

    def __call__(self, x: torch.Tensor, timestep: int) -> torch.Tensor:
        """``(B, C, H, W)`` latents at ``timestep`` (one of the steps given at construction) -> model output."""
        if tuple(x.shape) != (self.batch_size, *self.in_shape):
            raise ValueError(f"expected latents {(self.batch_size, *self.in_shape)}, got {tuple(x.shape)}")
        step = self.steps.get(timestep)
        if step is None:
            raise ValueError(f"timestep {timestep} is not one of the {len(self.steps)} this network was built for")
        emb = None if self.cond_emb is None else F.silu(self.time_emb[step] + self.cond_emb)
        h = self.conv_in(x)
        skips = [h] if self.every_skip else []
        for blocks, down in self.down:
            for block in blocks:
                h = block(h, step, emb)
                skips.append(h)
            if down is not None:
                h = down(h)
                if self.every_skip:
                    skips.append(h)
        h = self.mid_attn(self.mid_in(h, step, emb))
        if self.mid_out is not None:
            h = self.mid_out(h, step, emb)
        for blocks, up in self.up:
            for block in blocks:
                h = block(torch.cat([h, skips.pop()], dim=2), step, emb)
            h = up(h)
        return self.out_layer(self.out_norm(h)).view(x.shape)


class LatentDiffusion(nn.Module):
    """A conditional diffusion model over latents: network, conditioner and noise schedule, with the training loss
    and classifier-free-guided DDIM sampling.

    Args:
        unet: The denoising network.
        conditioner: Turns raw conditions into condition tokens; owns the null condition.
        schedule: The training noise schedule (its arguments also define the sampler's).
        cond_dropout: Share of training conditions replaced by the null condition. Zero leaves the null condition
            untrained, and guidance is then refused.
    """

    def __init__(
        self, unet: ConditionalUNet, conditioner: Conditioner, schedule: NoiseSchedule, cond_dropout: float = 0.1
    ) -> None:
        super().__init__()
        if not 0.0 <= cond_dropout < 1.0:
            raise ValueError(f"cond_dropout must be in [0, 1), got {cond_dropout}")
        self.unet = unet
        self.conditioner = conditioner
        self.schedule = schedule
        self.cond_dropout = cond_dropout
        # Counts optimisation passes that trained the null condition; saved, so a checkpoint knows whether
        # guidance means anything.
        self.register_buffer("null_condition_updates", torch.zeros((), dtype=torch.long))

    null_condition_updates: torch.Tensor

    @property
    def null_condition_trained(self) -> bool:
        return bool(self.null_condition_updates > 0)

    def loss(self, latents: torch.Tensor, conditions: Any, generator: torch.Generator | None = None) -> torch.Tensor:
        """Denoising loss of a batch: MSE between the network output and the schedule's target at random steps.

        In training mode a ``cond_dropout`` share of the conditions is replaced by the null condition.

        Args:
            latents: ``(B, C, H, W)`` clean, scaled latents.
            conditions: Raw conditions for the conditioner (``(B, k)`` measures or ``B`` texts).
            generator: Source of the steps, noise and dropout (a validation pass passes a seeded one).

        Returns:
            Scalar loss.
        """
        b = latents.shape[0]
        cond = self.conditioner(conditions)
        if cond.batch_size != b:
            raise ValueError(f"{cond.batch_size} conditions for {b} latents")
        if self.training and self.cond_dropout > 0:
            dropped = _rand(b, latents, generator) < self.cond_dropout
            cond = self.conditioner.drop(cond, dropped)
            self.null_condition_updates += dropped.any().long()  # a tensor op: no device sync
        t = self.schedule.sample_timesteps(b, latents.device, generator)
        noise = _randn(latents, generator)
        noisy = self.schedule.add_noise(latents, noise, t)
        target = self.schedule.training_target(latents, noise, t)
        return F.mse_loss(self.unet(noisy, t, cond), target)

    def sampler(self, eta: float = 0.0, kind: SamplerKind = "ddim") -> DDIMScheduler | DPMSolverScheduler:
        """A sampler over this model's training schedule: DDIM (``eta`` its noise) or DPM-Solver++(2M)."""
        s = self.schedule
        if kind == "dpm_solver":
            if eta != 0.0:
                raise ValueError(f"the DPM-Solver sampler is deterministic; eta={eta} applies to DDIM only")
            return DPMSolverScheduler(s.num_train_steps, s.beta_schedule, s.beta_start, s.beta_end, s.prediction_type)
        if kind != "ddim":
            raise ValueError(f"unknown sampler {kind!r} (expected 'ddim' or 'dpm_solver')")
        return DDIMScheduler(s.num_train_steps, s.beta_schedule, s.beta_start, s.beta_end, s.prediction_type, eta)

    @torch.no_grad()
    def sample(
        self,
        conditions: Any,
        latent_shape: Sequence[int],
        guidance_scale: float = 1.0,
        num_steps: int = 100,
        eta: float = 0.0,
        generator: torch.Generator | None = None,
        fast: bool = True,
        sampler: SamplerKind = "ddim",
    ) -> torch.Tensor:
        """Sample latents with DDIM or DPM-Solver++(2M), optionally with classifier-free guidance.

        With ``guidance_scale = s`` the network output is ``out(null) + s * (out(cond) - out(null))``: 1 is plain
        conditional sampling (one pass per step), larger values push samples towards the condition (two passes per
        step, batched together).

        Args:
            conditions: ``B`` raw conditions.
            latent_shape: ``(C, H, W)``.
            guidance_scale: Classifier-free guidance scale.
            num_steps: DDIM steps (paper: 100).
            eta: DDIM noise scale (paper: 0, deterministic given the initial noise).
            generator: Source of the initial noise (and of the step noise when ``eta > 0``).
            fast: Evaluate the network through a :class:`SamplingUNet` (the same function, with the per-run
                constants precomputed); False calls the module's forward at every step. Ignored (False) while
                dropout is active.
            sampler: ``"ddim"`` (the paper's) or ``"dpm_solver"`` (DPM-Solver++(2M): as accurate in far fewer
                steps; ``eta`` must be 0).

        Returns:
            ``(B, C, H, W)`` latents in the scaled units the model was trained on.

        Raises:
            RuntimeError: Guidance was asked for but the null condition was never trained.
        """
        if guidance_scale != 1.0 and not self.null_condition_trained:
            raise RuntimeError(
                f"guidance_scale={guidance_scale} needs a trained null condition, but this model never trained one "
                "(train with cond_dropout > 0), so guidance would extrapolate from an untrained output; use "
                "guidance_scale=1"
            )
        cond = self.conditioner(conditions)
        b = cond.batch_size
        device = self.conditioner.device
        if guidance_scale != 1.0:
            cond = Condition.cat([cond, self.conditioner.null(b, cond.tokens.shape[1])])
        scheduler = self.sampler(eta, sampler)
        scheduler.set_timesteps(num_steps)
        if fast and not _dropout_active(self.unet):
            net = SamplingUNet(self.unet, cond, scheduler.timesteps.tolist())

            def model(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
                return net(x, int(t[0]))

        else:

            def model(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
                return self.unet(x, t[:1], cond)  # every row is at the same step: one time embedding

        def denoise(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            if guidance_scale == 1.0:
                return model(x, t)
            out_cond, out_null = model(torch.cat([x, x]), t).chunk(2)
            return out_null + guidance_scale * (out_cond - out_null)

        noise = _randn(torch.empty(b, *latent_shape, device=device), generator)
        with torch.inference_mode():  # a little less bookkeeping per op than no_grad
            latents = sample_loop(scheduler, denoise, noise, num_steps, generator)
        return latents.clone()  # a normal tensor: callers may modify it in place or use it in autograd


def _rand(n: int, like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    gen_device = generator.device if generator is not None else like.device
    return torch.rand(n, generator=generator, device=gen_device).to(like.device)


def _randn(like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    gen_device = generator.device if generator is not None else like.device
    return torch.randn(like.shape, generator=generator, device=gen_device, dtype=like.dtype).to(like.device)
