"""The latent diffusion network: a conditional UNet on ``(C, H, W)`` latents (:class:`ConditionalUNet`), its blocks,
and the options that make it the research code's network (:data:`RESEARCH_UNET`).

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

Sampling evaluates the network through :class:`~lightning_pdiff.models.ldm.sampling.SamplingUNet`, the same
function with the work that does not change across a sampling run's steps done once; training uses the modules'
forward. :class:`~lightning_pdiff.models.ldm.diffusion.LatentDiffusion` joins the network to a conditioner and a
noise schedule.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import nn

from lightning_pdiff.models.ldm.conditioners import Condition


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
        one_key: Every call attends to a single key (self-attention on a 1x1 map, cross-attention to a one-token
            condition). Softmax over one key is 1, so the output is that key's value whatever the queries: the
            query projection can never get a gradient and is held fixed (``requires_grad`` off), since DDP waits
            for a gradient of every trainable parameter. It stays in the state dict (checkpoints, and the research
            network's parameter count), and a call with more keys is refused rather than run with a fixed query.
    """

    def __init__(self, dim: int, context_dim: int, num_heads: int, one_key: bool = False) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"num_heads={num_heads} does not divide the attention width {dim}")
        self.num_heads = num_heads
        self.one_key = one_key
        self.to_q = nn.Linear(dim, dim, bias=False)
        self.to_kv = nn.Linear(context_dim, 2 * dim, bias=False)
        self.to_out = nn.Linear(dim, dim)
        if one_key:
            self.to_q.requires_grad_(False)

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
        if self.one_key and context.shape[1] != 1:
            raise ValueError(
                f"this attention was built for one key (its query projection is fixed), got {context.shape[1]}"
            )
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
    """Pre-norm self-attention, cross-attention to the condition, and a GELU feed-forward, each residual.

    Args:
        dim: Token size (the map's channels).
        d_cond: Condition token size.
        num_heads: Attention heads.
        one_position: The map is 1x1: self-attention has one key (see :class:`Attention`'s ``one_key``).
        one_token_condition: Every condition is one token: cross-attention has one key, and its pre-norm
            (``norm2``), which then only gives the queries their shape, is held fixed too.
    """

    def __init__(
        self, dim: int, d_cond: int, num_heads: int, one_position: bool = False, one_token_condition: bool = False
    ) -> None:
        super().__init__()
        self.norm1, self.self_attn = nn.LayerNorm(dim), Attention(dim, dim, num_heads, one_key=one_position)
        self.norm2 = nn.LayerNorm(dim)
        self.cross_attn = Attention(dim, d_cond, num_heads, one_key=one_token_condition)
        if one_token_condition:
            self.norm2.requires_grad_(False)
        self.norm3 = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def forward(self, x: torch.Tensor, cond: Condition) -> torch.Tensor:
        """``(B, N, dim)`` -> ``(B, N, dim)``."""
        h = self.norm1(x)
        x = x + self.self_attn(h, h)
        x = x + self.cross_attn(self.norm2(x), cond.tokens, cond.mask)
        return x + self.ff(self.norm3(x))


class SpatialTransformer(nn.Module):
    """Transformer blocks over the ``H * W`` positions of a feature map, conditioned by cross-attention
    (``one_position``, ``one_token_condition``: see :class:`TransformerBlock`)."""

    def __init__(
        self,
        channels: int,
        d_cond: int,
        num_heads: int,
        norm_groups: int,
        depth: int = 1,
        zero_init: bool = True,
        one_position: bool = False,
        one_token_condition: bool = False,
    ) -> None:
        super().__init__()
        self.norm = _group_norm(norm_groups, channels)
        self.proj_in = nn.Linear(channels, channels)
        self.blocks = nn.ModuleList(
            TransformerBlock(channels, d_cond, num_heads, one_position, one_token_condition) for _ in range(depth)
        )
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
            (False) sees the condition only through the middle transformer's cross-attention, which learns the
            measure -> policy map more slowly (docs/results.md, "How the 250-step LDM reached its coverage").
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
        one_token_condition: Every condition is one token (measure conditioning, guided or not). Attention over
            one key does not read its queries, so the cross-attention's query projection and pre-norm are held
            fixed (as the self-attention's query projection always is on a 1x1 middle map, e.g. at paper sizes):
            every trainable parameter then gets a gradient in every step, which DDP requires without
            ``find_unused_parameters``. The fixed parameters stay in the state dict.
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
        one_token_condition: bool = False,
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
        self.mid_attn = SpatialTransformer(
            ch, d_cond, num_heads, norm_groups, transformer_depth, zero_init,
            one_position=sizes[-1] == 1, one_token_condition=one_token_condition,
        )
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
