"""The sampling path of :class:`~lightning_pdiff.models.ldm.unet.ConditionalUNet`: :class:`SamplingUNet`.

A sampling run calls the same network at every step on one batch with one condition. The classes here evaluate
ConditionalUNet's function (its own parameters, read when a sampler is built; nothing is saved) with the work that
does not change across steps done once, and in a layout that suits these tiny maps: activations are
``(B, H * W, C)`` ("NHWC"), so the 3x3 convs run on channels-last views, per-position linear maps (skip
projections, the 2x2 (transposed) convs) are single matmuls, and the dense layers of the 2x2 and 1x1 levels are
the MapLinear weights with their rows and columns permuted into that order. In detail:

* time: the SiLU-activated time embedding and every ResBlock's projection of it, for all the sampler's steps,
  folded into the bias of the layer it is added to;
* condition: cross-attention to a single token (one measure token, or a guided batch of them) is the value of
  that token for every query (as in ``Attention.forward``), so ``to_out(value)`` is computed once; with a 1x1
  middle, self-attention is over one position and ``to_out . value`` is one matrix;
* GroupNorm (+ SiLU): the group statistics are two small matmuls with a group-averaging matrix (two-pass: the
  mean, then the mean square deviation); oneDNN's GroupNorm on these maps is mostly per-group overhead;
* the input and output 3x3 convs (4 latent channels in or out) as one dense matmul each, and the ResBlock skip
  projections accumulated into the output layer's matmul;
* the research layout's layers (:data:`~lightning_pdiff.models.ldm.unet.RESEARCH_UNET`): padded 3x3 convs on 2x2
  and 1x1 maps, 3x3 stride-2 convs and nearest upsampling + 3x3 conv on maps of at most 4x4, as the dense
  matrices of those linear maps.

Everything is exact in real arithmetic; in float32 the outputs match the module's forward to rounding.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from lightning_pdiff.models.ldm.conditioners import Condition
from lightning_pdiff.models.ldm.unet import (
    ConditionalUNet,
    MapLinear,
    NearestUpsample,
    ResBlock,
    SpatialTransformer,
    TransformerBlock,
    pooled_condition,
    timestep_embedding,
)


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
    """``nn.Linear`` as ``addmm`` with a contiguous ``(in, out)`` weight: MKL runs these small-batch matmuls faster
    in that layout than with the transposed view that ``F.linear`` passes it."""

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


def dropout_active(module: nn.Module) -> bool:
    """Whether any dropout layer of ``module`` is in training mode with a nonzero rate (the sampling path has none)."""
    return any(isinstance(m, nn.Dropout) and m.p > 0 and m.training for m in module.modules())


class SamplingUNet:
    """A :class:`ConditionalUNet` evaluated for one sampling run: one batch of conditions and a known set of
    steps, with everything that does not change across steps precomputed (see the module notes).

    ``net(x, t)`` equals ``unet(x, torch.tensor([t]), cond)`` to float rounding, in less time on CPU
    (``benchmarks/ldm.py`` measures both). It copies what it needs of the network's parameters when built
    (nothing is cached on the module, and the state dict is untouched), so build a new one after changing them.

    Args:
        unet: The network, in eval mode (or without active dropout).
        cond: The conditions of the batch, ``B`` rows (guided sampling: the conditional and null rows together).
        timesteps: The steps it will be called at.
    """

    def __init__(self, unet: ConditionalUNet, cond: Condition, timesteps: Sequence[int]) -> None:
        if dropout_active(unet):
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
