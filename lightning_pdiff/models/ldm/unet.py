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
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from lightning_pdiff.diffusion.schedulers import DDIMScheduler, NoiseSchedule, sample_loop
from lightning_pdiff.models.ldm.conditioners import Condition, Conditioner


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


def _map_layer(in_channels: int, out_channels: int, size: int) -> nn.Module:
    """A 3x3 conv on maps larger than 2x2, else :class:`MapLinear`."""
    if size <= 2:
        return MapLinear(in_channels, out_channels, size)
    return nn.Conv2d(in_channels, out_channels, 3, padding=1)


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
    """

    def __init__(
        self, in_channels: int, out_channels: int, emb_dim: int, norm_groups: int, size: int, dropout: float = 0.0
    ) -> None:
        super().__init__()
        self.in_layers = nn.Sequential(
            _group_norm(norm_groups, in_channels), nn.SiLU(), _map_layer(in_channels, out_channels, size)
        )
        self.emb_proj = nn.Linear(emb_dim, out_channels)
        self.out_layers = nn.Sequential(
            _group_norm(norm_groups, out_channels),
            nn.SiLU(),
            nn.Dropout(dropout),
            _zero(_map_layer(out_channels, out_channels, size)),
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

    def __init__(self, channels: int, d_cond: int, num_heads: int, norm_groups: int, depth: int = 1) -> None:
        super().__init__()
        self.norm = _group_norm(norm_groups, channels)
        self.proj_in = nn.Linear(channels, channels)
        self.blocks = nn.ModuleList(TransformerBlock(channels, d_cond, num_heads) for _ in range(depth))
        self.proj_out = _zero(nn.Linear(channels, channels))

    def forward(self, x: torch.Tensor, cond: Condition) -> torch.Tensor:
        """``(B, C, H, W)`` -> ``(B, C, H, W)``."""
        b, c, hgt, wid = x.shape
        h = self.proj_in(self.norm(x).flatten(2).transpose(1, 2))
        for block in self.blocks:
            h = block(h, cond)
        return x + self.proj_out(h).transpose(1, 2).reshape(b, c, hgt, wid)


def _downsample(channels: int, size: int) -> nn.Module:
    """Halve a ``size x size`` map: a 2x2 stride-2 conv, or :class:`MapLinear` from a 2x2 map."""
    return MapLinear(channels, channels, 2, 1) if size <= 2 else nn.Conv2d(channels, channels, 2, stride=2)


def _upsample(in_channels: int, out_channels: int, size: int) -> nn.Module:
    """Double a ``size x size`` map: a 2x2 stride-2 transposed conv, or :class:`MapLinear` from a 1x1 map."""
    if size <= 1:
        return MapLinear(in_channels, out_channels, 1, 2)
    return nn.ConvTranspose2d(in_channels, out_channels, 2, stride=2)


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
    ) -> None:
        super().__init__()
        if not channel_mult or min(channel_mult) < 1 or num_res_blocks < 1 or model_channels < 1:
            raise ValueError("channel_mult, num_res_blocks and model_channels must be positive")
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
        widths = [model_channels * m for m in channel_mult]
        sizes = [sample_size // 2**i for i in range(len(widths))]
        self.conv_in = _map_layer(in_channels, model_channels, sample_size)

        self.down_blocks = nn.ModuleList()
        self.downsamples = nn.ModuleList()
        ch = model_channels
        for i, w in enumerate(widths):
            blocks = nn.ModuleList()
            for _ in range(num_res_blocks):
                blocks.append(ResBlock(ch, w, emb_dim, norm_groups, sizes[i], dropout))
                ch = w
            self.down_blocks.append(blocks)
            self.downsamples.append(_downsample(ch, sizes[i]) if i < len(widths) - 1 else nn.Identity())

        self.mid_in = ResBlock(ch, ch, emb_dim, norm_groups, sizes[-1], dropout)
        self.mid_attn = SpatialTransformer(ch, d_cond, num_heads, norm_groups, transformer_depth)
        self.mid_out = ResBlock(ch, ch, emb_dim, norm_groups, sizes[-1], dropout)

        self.up_blocks = nn.ModuleList()
        self.upsamples = nn.ModuleList()
        for i in reversed(range(len(widths))):
            w = widths[i]
            blocks = nn.ModuleList()
            for _ in range(num_res_blocks):
                # Each up block takes the skip of the matching down block, deepest first.
                blocks.append(ResBlock(ch + w, w, emb_dim, norm_groups, sizes[i], dropout))
                ch = w
            self.up_blocks.append(blocks)
            if i > 0:
                # Halving the channels on the way up (as the original UNet's up-convolution does) keeps the next
                # level's concatenation, its most expensive input, at twice that level's width.
                self.upsamples.append(_upsample(ch, widths[i - 1], sizes[i]))
                ch = widths[i - 1]
            else:
                self.upsamples.append(nn.Identity())

        self.out = nn.Sequential(
            _group_norm(norm_groups, ch), nn.SiLU(), _zero(_map_layer(ch, in_channels, sample_size))
        )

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
        # SiLU once here rather than in every block's projection of the same embedding.
        emb = F.silu(self.time_embed(timestep_embedding(timesteps, self.model_channels).to(x.dtype)))
        h = self.conv_in(x)
        skips = []
        for blocks, down in zip(self.down_blocks, self.downsamples):
            for block in blocks:
                h = block(h, emb)
                skips.append(h)
            h = down(h)
        h = self.mid_out(self.mid_attn(self.mid_in(h, emb), cond), emb)
        for blocks, up in zip(self.up_blocks, self.upsamples):
            for block in blocks:
                h = block(torch.cat([h, skips.pop()], dim=1), emb)
            h = up(h)
        return self.out(h)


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

    def sampler(self, eta: float = 0.0) -> DDIMScheduler:
        """A DDIM sampler over this model's training schedule."""
        s = self.schedule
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
    ) -> torch.Tensor:
        """Sample latents with DDIM, optionally with classifier-free guidance.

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

        def denoise(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            t = t[:1]  # every row is at the same step: one time embedding for the batch
            if guidance_scale == 1.0:
                return self.unet(x, t, cond)
            out_cond, out_null = self.unet(torch.cat([x, x]), t, cond).chunk(2)
            return out_null + guidance_scale * (out_cond - out_null)

        noise = _randn(torch.empty(b, *latent_shape, device=device), generator)
        return sample_loop(self.sampler(eta), denoise, noise, num_steps, generator)


def _rand(n: int, like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    gen_device = generator.device if generator is not None else like.device
    return torch.rand(n, generator=generator, device=gen_device).to(like.device)


def _randn(like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    gen_device = generator.device if generator is not None else like.device
    return torch.randn(like.shape, generator=generator, device=gen_device, dtype=like.dtype).to(like.device)
