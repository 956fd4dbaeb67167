"""Networks of the policy VAE: archive normaliser, per-layer encoder, graph-hypernetwork decoder.

Notation: ``B`` policies, ``P = spec.num_params``, ``L = prod(latent_shape)``, ``obs = spec.obs_dim``.

Everything works on whole batches of policies: no loop runs over policies, and no module is built after
``__init__``. The loops that remain run over the few parameter tensors of the policy architecture (one per layer)
or over the nodes of its fixed graph (seven for a two-hidden-layer actor).

The decoder follows the paper's conditional graph hypernetwork (one node per parameter tensor, node features from
the tensor's shape plus an embedding of ``z``, GRU message passing in forward and backward sweeps), but emits
weights differently from the research code. There, a shared head predicted every matrix at the largest size and
cut it down. Here a shared head emits one code per tile (a block of whole rows) of every weight matrix, and each
tile position expands its code through its own small linear dictionary, so every predicted number is used. The
head runs on all tiles of all matrices of all policies as one matmul, and each matrix's dictionary expansion is
one ``baddbmm`` whose result is copied once, straight into the flat parameter vector.

The research code's own encoder and decoder (``encoder_type="research"``, ``decoder_type="research"``;
``conf/paper/``) are in :mod:`~lightning_pdiff.models.vae.research`; their names are importable from here too.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from lightning_pdiff.archive.spec import OBS_NORM_EPS, ParamTensor, PolicySpec
from lightning_pdiff.models.vae.research import (  # noqa: F401  (the replica's names, re-exported)
    RESEARCH_ENCODER_CHANNELS,
    ResearchGraphHyperNetwork,
    ResearchMatrixEncoder,
    ResearchObsNormalizerDecoder,
    ResearchPolicyEncoder,
    research_max_side,
    research_unused_decoder_parameters,
)

#: Initial log-variance of the encoder's posterior (std ~0.14).
LOGVAR_INIT = -4.0

#: Number of static features describing one graph node (see :func:`node_features`).
NODE_FEATURES = 6

#: PolicyVAE's encoder and decoder choices: ours, or the research code's networks (:mod:`.research`).
EncoderType = Literal["patch", "research"]
DecoderType = Literal["tiled", "research"]


def obs_log_std(obs_var: torch.Tensor) -> torch.Tensor:
    """``log(sqrt(var + OBS_NORM_EPS))``: the log of the divisor :func:`~lightning_pdiff.archive.normalize_obs` uses."""
    return 0.5 * torch.log(obs_var + OBS_NORM_EPS)


def obs_var_from_log_std(log_std: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`obs_log_std` (clamped at 0), so ``sqrt(var + eps)`` is exactly ``exp(log_std)``."""
    return (torch.exp(2.0 * log_std) - OBS_NORM_EPS).clamp_min(0.0)


def _mlp(in_features: int, hidden: int, out_features: int, last_activation: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Linear(in_features, hidden), nn.SiLU(), nn.Linear(hidden, out_features)]
    if last_activation:
        layers.append(nn.SiLU())
    return nn.Sequential(*layers)


# ---------------------------------------------------------------------------------------------- normalisation
class ArchiveNormalizer(nn.Module):
    """Statistics that map policies between archive units and the units the networks see.

    Parameters are z-scored per parameter with the training split's mean and std when ``normalize_params`` (the
    paper's archive normalisation); otherwise they pass through unchanged. Observation normalisers are always
    centred and scaled per observation (their means and log-stds vary over orders of magnitude across an archive).
    All statistics are buffers created here, so a checkpoint restores them and decoding never needs the data.

    Args:
        spec: Policy architecture.
        normalize_params: Z-score parameters with the fitted statistics.
    """

    def __init__(self, spec: PolicySpec, normalize_params: bool = True) -> None:
        super().__init__()
        self.normalize_params = normalize_params
        p, obs = spec.num_params, spec.obs_dim
        self.register_buffer("param_mean", torch.zeros(p))
        self.register_buffer("param_std", torch.ones(p))
        self.register_buffer("obs_mean_center", torch.zeros(obs))
        self.register_buffer("obs_mean_scale", torch.ones(obs))
        self.register_buffer("obs_log_std_center", torch.zeros(obs))
        self.register_buffer("obs_log_std_scale", torch.ones(obs))
        # A buffer, not an attribute, so a restored checkpoint remembers that it was fitted.
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    param_mean: torch.Tensor
    param_std: torch.Tensor
    obs_mean_center: torch.Tensor
    obs_mean_scale: torch.Tensor
    obs_log_std_center: torch.Tensor
    obs_log_std_scale: torch.Tensor
    fitted: torch.Tensor

    @property
    def is_fitted(self) -> bool:
        return bool(self.fitted)

    @torch.no_grad()
    def fit(
        self,
        param_mean: torch.Tensor,
        param_std: torch.Tensor,
        obs_mean: torch.Tensor,
        obs_var: torch.Tensor,
    ) -> None:
        """Set the statistics.

        Args:
            param_mean: ``(P,)`` per-parameter mean of the training split (ignored unless ``normalize_params``).
            param_std: ``(P,)`` per-parameter std, positive (ignored unless ``normalize_params``).
            obs_mean: ``(N, obs)`` observation-normaliser means of the training elites.
            obs_var: ``(N, obs)`` their variances.
        """
        if self.normalize_params:
            if param_mean.shape != self.param_mean.shape or param_std.shape != self.param_std.shape:
                raise ValueError(
                    f"parameter statistics have shapes {tuple(param_mean.shape)}/{tuple(param_std.shape)}, "
                    f"expected ({self.param_mean.numel()},)"
                )
            if not torch.all(param_std > 0):
                raise ValueError("parameter std must be positive everywhere")
            self.param_mean.copy_(param_mean)
            self.param_std.copy_(param_std)
        m = obs_mean.double()
        ls = obs_log_std(obs_var.double())
        self.obs_mean_center.copy_(m.mean(0))
        self.obs_mean_scale.copy_(_safe_std(m))
        self.obs_log_std_center.copy_(ls.mean(0))
        self.obs_log_std_scale.copy_(_safe_std(ls))
        self.fitted.fill_(True)

    def normalize(self, params: torch.Tensor) -> torch.Tensor:
        """``(B, P)`` archive units -> network units."""
        if not self.normalize_params:
            return params
        return (params - self.param_mean) / self.param_std

    def denormalize(self, params_n: torch.Tensor) -> torch.Tensor:
        """``(B, P)`` network units -> archive units."""
        if not self.normalize_params:
            return params_n
        return torch.addcmul(self.param_mean, params_n, self.param_std)

    def obs_features(self, obs_mean: torch.Tensor, obs_var: torch.Tensor) -> torch.Tensor:
        """``(B, obs)`` mean and variance -> ``(B, 2 * obs)`` centred, scaled ``[mean, log_std]``."""
        m = (obs_mean - self.obs_mean_center) / self.obs_mean_scale
        ls = (obs_log_std(obs_var) - self.obs_log_std_center) / self.obs_log_std_scale
        return torch.cat([m, ls], dim=-1)

    def obs_from_features(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Inverse of :meth:`obs_features`: ``(B, 2 * obs)`` -> ``(mean, log_std)``, each ``(B, obs)``."""
        m, ls = features.chunk(2, dim=-1)
        return (
            torch.addcmul(self.obs_mean_center, m, self.obs_mean_scale),
            torch.addcmul(self.obs_log_std_center, ls, self.obs_log_std_scale),
        )


def _safe_std(x: torch.Tensor) -> torch.Tensor:
    std = x.std(0, unbiased=False)
    return torch.where(std < 1e-6, torch.ones_like(std), std)


# ---------------------------------------------------------------------------------------------- encoder
class MatrixEncoder(nn.Module):
    """A small CNN over one weight matrix, seen as a one-channel image ``(out, in)``.

    The research code ran full-resolution Conv3x3 blocks over every matrix. Here the first layer is a patch
    convolution (kernel = stride) that brings each side to about ``grid`` cells, so the 3x3 blocks that follow run
    on a map of at most ``grid x grid`` whatever the layer width; the result is pooled to ``pooled x pooled``.

    Args:
        shape: ``(out, in)`` of the matrix.
        out_features: Size of the feature vector.
        channels: Conv channels.
        grid: Target side length after the patch convolution.
        pooled: Side length of the pooled map.
        blocks: Number of Conv3x3 (stride 2 on sides that allow it) + SiLU blocks.
    """

    def __init__(
        self,
        shape: tuple[int, int],
        out_features: int,
        channels: int = 32,
        grid: int = 16,
        pooled: int = 4,
        blocks: int = 2,
    ) -> None:
        super().__init__()
        rows, cols = shape
        stride = (max(1, rows // grid), max(1, cols // grid))
        # Zero-pad right/bottom to a whole number of patches so no row or column is dropped.
        self.pad = (0, -cols % stride[1], 0, -rows % stride[0])
        self.patch = nn.Conv2d(1, channels, kernel_size=stride, stride=stride)
        size = (math.ceil(rows / stride[0]), math.ceil(cols / stride[1]))
        layers: list[nn.Module] = []
        for _ in range(blocks):
            st = tuple(2 if n >= 2 * pooled else 1 for n in size)
            layers += [nn.Conv2d(channels, channels, 3, stride=st, padding=1), nn.SiLU()]
            size = (math.ceil(size[0] / st[0]), math.ceil(size[1] / st[1]))
        self.blocks = nn.Sequential(*layers)
        out_size = (min(pooled, size[0]), min(pooled, size[1]))
        self.pool = nn.AdaptiveAvgPool2d(out_size)
        self.proj = nn.Linear(channels * out_size[0] * out_size[1], out_features)

    def patchify(self, w: torch.Tensor) -> torch.Tensor:
        """The patch convolution as one GEMM: ``(B, out, in)`` -> ``(B, channels, rows', cols')``.

        Kernel = stride, so each output cell is a dot product with one disjoint patch: cutting the matrix into
        patches and multiplying by ``self.patch``'s weights gives the convolution's result (to float rounding) in
        one matrix multiply, whose backward is far cheaper on a CPU than a strided convolution's. The result is laid
        out channels-last, which the 3x3 convolutions after it also run faster on.
        """
        x = F.pad(w, self.pad) if any(self.pad) else w
        b, rows, cols = x.shape
        kh, kw = self.patch.kernel_size
        channels = self.patch.out_channels
        patches = x.reshape(b, rows // kh, kh, cols // kw, kw).transpose(2, 3).reshape(-1, kh * kw)
        y = torch.addmm(self.patch.bias, patches, self.patch.weight.reshape(channels, kh * kw).t())
        return y.reshape(b, rows // kh, cols // kw, channels).permute(0, 3, 1, 2)

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        """``(B, out, in)`` -> ``(B, out_features)``."""
        x = F.silu(self.patchify(w))
        x = self.pool(self.blocks(x))
        return F.silu(self.proj(x.flatten(1)))


class PolicyEncoder(nn.Module):
    """The paper's encoder: a CNN per weight matrix, an MLP per bias (and log-std), an MLP for the obs
    normaliser, all features concatenated and projected to the latent mean and log-variance.

    Args:
        spec: Policy architecture.
        latent_numel: ``L``.
        hidden: Feature size of every per-tensor encoder (paper: 64).
        obs_hidden: Feature size of the obs-normaliser encoder (paper: 64).
        channels: Conv channels of the matrix encoders.
    """

    def __init__(
        self, spec: PolicySpec, latent_numel: int, hidden: int = 64, obs_hidden: int = 64, channels: int = 32
    ) -> None:
        super().__init__()
        self.weights = [t for t in spec.tensors if t.kind == "weight"]
        self.vectors = [t for t in spec.tensors if t.kind != "weight"]
        self.matrix_encoders = nn.ModuleList(
            MatrixEncoder((t.shape[0], t.shape[1]), hidden, channels) for t in self.weights
        )
        self.vector_encoders = nn.ModuleList(_mlp(t.size, hidden, hidden) for t in self.vectors)
        self.obs_encoder = _mlp(2 * spec.obs_dim, obs_hidden, obs_hidden)
        total = hidden * (len(self.weights) + len(self.vectors)) + obs_hidden
        self.to_latent = nn.Linear(total, 2 * latent_numel)
        # With the paper's KL weight (1e-6) the posterior ends up nearly deterministic; starting its std at
        # exp(LOGVAR_INIT / 2) instead of ~1 keeps early samples from drowning the code.
        with torch.no_grad():
            self.to_latent.bias[latent_numel:].fill_(LOGVAR_INIT)

    def forward(self, params_n: torch.Tensor, obs_features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Latent posterior of a batch of policies.

        Args:
            params_n: ``(B, P)`` parameters in network units.
            obs_features: ``(B, 2 * obs)`` from :meth:`ArchiveNormalizer.obs_features`.

        Returns:
            ``(mean, logvar)``, each ``(B, L)``.
        """
        b = params_n.shape[0]
        feats = [
            enc(params_n[:, t.start : t.stop].reshape(b, *t.shape))
            for t, enc in zip(self.weights, self.matrix_encoders)
        ]
        feats += [enc(params_n[:, t.start : t.stop]) for t, enc in zip(self.vectors, self.vector_encoders)]
        feats.append(self.obs_encoder(obs_features))
        mean, logvar = self.to_latent(torch.cat(feats, dim=1)).chunk(2, dim=1)
        return mean, logvar


# ---------------------------------------------------------------------------------------------- decoder
def graph_nodes(spec: PolicySpec) -> list[ParamTensor]:
    """Nodes of the policy's architecture graph, one per parameter tensor, in computation order.

    ``W0, b0, W1, b1, ..., Wn, bn`` then ``actor_logstd`` (the action distribution, after the last layer); the
    graph is the chain through them.
    """
    by_name = {t.name: t for t in spec.tensors}
    nodes: list[ParamTensor] = []
    for i in range(spec.num_layers):
        nodes += [by_name[f"actor_mean.{2 * i}.weight"], by_name[f"actor_mean.{2 * i}.bias"]]
    if spec.has_logstd:
        nodes.append(by_name["actor_logstd"])
    return nodes


def node_features(spec: PolicySpec) -> torch.Tensor:
    """Static features of every graph node from its tensor's shape: ``(num_nodes, NODE_FEATURES)``.

    Per node: ``log2(1 + rows) / 8``, ``log2(1 + cols) / 8`` (0 for vectors), a one-hot of weight / bias / log-std
    and the layer depth over the number of layers (log-std sits after the last layer).
    """
    feats = []
    for t in graph_nodes(spec):
        rows = t.shape[0] if t.kind != "logstd" else t.shape[1]
        cols = t.shape[1] if t.kind == "weight" else 0
        depth = spec.num_layers if t.kind == "logstd" else int(t.name.split(".")[1]) // 2
        kind = [float(t.kind == k) for k in ("weight", "bias", "logstd")]
        feats.append([math.log2(1 + rows) / 8, math.log2(1 + cols) / 8, *kind, depth / spec.num_layers])
    return torch.tensor(feats, dtype=torch.float32)


class GatedGraphSweeps(nn.Module):
    """Gated graph message passing on a chain: a forward sweep then a backward sweep, ``rounds`` times.

    In a sweep each node receives a message from the neighbour the sweep has just updated and updates its state with
    a GRU cell, so information crosses the whole graph in one sweep (as in GHN's forward/backward propagation).

    Args:
        hidden: Node state size.
        rounds: Number of forward + backward passes.
    """

    def __init__(self, hidden: int, rounds: int = 1) -> None:
        super().__init__()
        if rounds < 1:
            raise ValueError(f"rounds must be at least 1, got {rounds}")
        self.rounds = rounds
        self.forward_message = nn.Linear(hidden, hidden)
        self.backward_message = nn.Linear(hidden, hidden)
        self.forward_gru = nn.GRUCell(hidden, hidden)
        self.backward_gru = nn.GRUCell(hidden, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, N, hidden)`` initial node states -> ``(B, N, hidden)`` final states."""
        h = list(x.unbind(1))
        n = len(h)
        for _ in range(self.rounds):
            for i in range(1, n):
                h[i] = self.forward_gru(F.silu(self.forward_message(h[i - 1])), h[i])
            for i in range(n - 2, -1, -1):
                h[i] = self.backward_gru(F.silu(self.backward_message(h[i + 1])), h[i])
        return torch.stack(h, dim=1)


def row_block_rows(rows: int, cols: int, tile_numel: int) -> int:
    """Rows per tile of a ``(rows, cols)`` matrix: the divisor of ``rows`` whose block size is nearest (in log
    scale) to ``tile_numel``, so the tiles are equal, contiguous chunks of the row-major matrix."""
    divisors = [k for k in range(1, rows + 1) if rows % k == 0]
    return min(divisors, key=lambda k: (abs(math.log(k * cols / tile_numel)), k))


class GraphHyperNetwork(nn.Module):
    """Conditional graph hypernetwork: latent ``z`` -> every parameter of a policy, in network units.

    1. Node features: an embedding of each node's static shape features plus a per-node embedding of ``z``.
    2. :class:`GatedGraphSweeps` over the chain graph.
    3. Weight matrices are cut into tiles of whole rows (a tile is ``k`` output units' incoming weights, about
       ``tile_numel`` numbers, a contiguous chunk of the flat layout). A head shared by every weight matrix maps
       ``(node state, tile embedding)`` to a code of ``code_dim`` per tile, and each tile position expands its
       code through its own linear dictionary: ``tile = base + code @ dictionary``. Biases share a second head
       (one code per bias vector, a dictionary per bias); log-std has its own.

    Args:
        spec: Policy architecture.
        latent_numel: ``L``.
        hidden: Node state size (the paper's GHN8/16/32).
        head_hidden: Hidden width of the heads (default ``4 * hidden``, the research decoder's first width).
        code_dim: Code size per tile / vector (default ``8 * hidden``, its last width); the dictionaries hold
            ``code_dim * P`` numbers, most of the decoder's parameters.
        rounds: Forward + backward sweeps.
        tile_numel: Target number of weights per tile.
    """

    def __init__(
        self,
        spec: PolicySpec,
        latent_numel: int,
        hidden: int = 16,
        head_hidden: int | None = None,
        code_dim: int | None = None,
        rounds: int = 1,
        tile_numel: int = 1024,
    ) -> None:
        super().__init__()
        self.spec = spec
        head_hidden = head_hidden or 4 * hidden
        code_dim = code_dim or 8 * hidden
        self.hidden, self.head_hidden, self.code_dim = hidden, head_hidden, code_dim
        nodes = graph_nodes(spec)
        self.num_nodes = len(nodes)
        self.register_buffer("node_features", node_features(spec), persistent=False)
        self.shape_embed = nn.Linear(NODE_FEATURES, hidden)
        self.latent_embed = nn.Linear(latent_numel, self.num_nodes * hidden)
        self.gnn = GatedGraphSweeps(hidden, rounds)

        # Weight matrices: (graph node, tensor, tiles, weights per tile) for each.
        self.weight_nodes: list[tuple[int, ParamTensor, int, int]] = []
        for i, t in enumerate(nodes):
            if t.kind == "weight":
                k = row_block_rows(t.shape[0], t.shape[1], tile_numel)
                self.weight_nodes.append((i, t, t.shape[0] // k, k * t.shape[1]))
        self.tile_splits = [n for _, _, n, _ in self.weight_nodes]
        self.register_buffer(
            "tile_node",
            torch.repeat_interleave(torch.arange(len(self.tile_splits)), torch.tensor(self.tile_splits)),
            persistent=False,
        )
        self.register_buffer(
            "weight_node_index", torch.tensor([i for i, *_ in self.weight_nodes]), persistent=False
        )
        self.tile_state = nn.Linear(hidden, head_hidden)
        # (tiles, 1, head_hidden): broadcasts over the batch in the (tiles, B, .) layout the dictionaries use.
        self.tile_embed = nn.Parameter(torch.randn(sum(self.tile_splits), 1, head_hidden))
        self.tile_code = nn.Linear(head_hidden, code_dim)
        scale = 0.5 / math.sqrt(code_dim)
        self.tile_dict = nn.ParameterList(
            nn.Parameter(torch.randn(n, code_dim, numel) * scale) for _, _, n, numel in self.weight_nodes
        )
        # (n, 1, numel) broadcasts over the batch in baddbmm.
        self.tile_base = nn.ParameterList(
            nn.Parameter(torch.zeros(n, 1, numel)) for _, _, n, numel in self.weight_nodes
        )

        # Biases (shared head) and log-std (own head).
        self.vector_nodes = [(i, t) for i, t in enumerate(nodes) if t.kind != "weight"]
        self.bias_head = _mlp(hidden, head_hidden, code_dim)
        self.logstd_head = _mlp(hidden, head_hidden, code_dim) if spec.has_logstd else None
        self.vector_dict = nn.ParameterList(
            nn.Parameter(torch.randn(code_dim, t.size) * scale) for _, t in self.vector_nodes
        )
        self.vector_base = nn.ParameterList(nn.Parameter(torch.zeros(t.size)) for _, t in self.vector_nodes)

    def _vector_head(self, t: ParamTensor) -> nn.Module:
        if t.kind == "logstd":
            if self.logstd_head is None:
                raise RuntimeError("this policy spec has no actor_logstd")
            return self.logstd_head
        return self.bias_head

    @property
    def num_tiles(self) -> int:
        """Tiles per policy over all weight matrices."""
        return sum(self.tile_splits)

    def forward(
        self, z: torch.Tensor, out_scale: torch.Tensor | None = None, out_shift: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Flat parameters of the policies encoded by ``z``.

        Args:
            z: ``(B, L)`` latents.
            out_scale: Optional ``(P,)`` per-parameter scale of the output (e.g. the archive std).
            out_shift: Optional ``(P,)`` per-parameter shift, applied with ``out_scale``.

        Returns:
            ``(B, P)`` PPGA layout: network units, or ``out_shift + out_scale * output`` when both are given.
        """
        if (out_scale is None) != (out_shift is None):
            raise ValueError("pass both out_scale and out_shift, or neither")
        b = z.shape[0]
        h = self.gnn(self.shape_embed(self.node_features) + self.latent_embed(z).view(b, self.num_nodes, self.hidden))
        # One head matmul over every tile of every weight matrix of every policy, laid out (tiles, B, .).
        node_state = self.tile_state(h[:, self.weight_node_index]).transpose(0, 1)  # (n_weights, B, head_hidden)
        pre = self.tile_embed + node_state[self.tile_node]  # (tiles, B, head_hidden)
        codes = F.silu(self.tile_code(F.silu(pre))).split(self.tile_splits, dim=0)
        weights = list(zip(self.weight_nodes, codes, self.tile_dict, self.tile_base))
        vectors = [
            (t, self._vector_head(t), h[:, i], dictionary, base)
            for (i, t), dictionary, base in zip(self.vector_nodes, self.vector_dict, self.vector_base)
        ]

        if torch.is_grad_enabled():
            # Concatenation, not slice assignment: autograd would copy the whole (B, P) gradient once per slice.
            parts = {
                t.name: torch.baddbmm(base, code, dictionary).transpose(0, 1).reshape(b, t.size)
                for (_, t, _, _), code, dictionary, base in weights
            }
            parts.update({t.name: torch.addmm(base, head(x), d) for t, head, x, d, base in vectors})
            flat = torch.cat([parts[t.name] for t in self.spec.tensors], dim=1)
            return flat if out_scale is None else torch.addcmul(out_shift, flat, out_scale)

        # Without autograd every GEMM writes straight into its slice of the flat vector (out= kernels, which
        # autograd does not support), and the output affine is applied in place: no copies.
        flat = z.new_empty(b, self.spec.num_params)
        for (_, t, n, numel), code, dictionary, base in weights:
            torch.baddbmm(base, code, dictionary, out=flat[:, t.start : t.stop].view(b, n, numel).transpose(0, 1))
        for t, head, x, d, base in vectors:
            torch.addmm(base, head(x), d, out=flat[:, t.start : t.stop])
        if out_scale is not None:
            assert out_shift is not None
            flat.mul_(out_scale).add_(out_shift)
        return flat


class ObsNormalizerDecoder(nn.Module):
    """``z`` -> observation normaliser (centred, scaled ``[mean, log_std]``), the paper's ``d_n``.

    The last layer starts at zero, so an untrained decoder predicts the archive's average normaliser.
    """

    def __init__(self, latent_numel: int, obs_dim: int, hidden: int = 64) -> None:
        super().__init__()
        self.net = _mlp(latent_numel, hidden, 2 * obs_dim, last_activation=False)
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """``(B, L)`` -> ``(B, 2 * obs)``."""
        return self.net(z)


class PolicyDecoder(nn.Module):
    """The VAE decoder: graph hypernetwork for the policy parameters plus the obs-normaliser decoder.

    ``decoder_type="research"`` builds the research code's networks instead (:class:`ResearchGraphHyperNetwork`,
    :class:`ResearchObsNormalizerDecoder`), which take no ``head_hidden`` or ``code_dim``.
    """

    def __init__(
        self,
        spec: PolicySpec,
        latent_numel: int,
        ghn_hidden: int = 16,
        head_hidden: int | None = None,
        code_dim: int | None = None,
        gnn_rounds: int = 1,
        obs_hidden: int = 64,
        decoder_type: DecoderType = "tiled",
    ) -> None:
        super().__init__()
        self.hypernet: GraphHyperNetwork | ResearchGraphHyperNetwork
        self.obs_decoder: ObsNormalizerDecoder | ResearchObsNormalizerDecoder
        if decoder_type == "tiled":
            self.hypernet = GraphHyperNetwork(spec, latent_numel, ghn_hidden, head_hidden, code_dim, gnn_rounds)
            self.obs_decoder = ObsNormalizerDecoder(latent_numel, spec.obs_dim, obs_hidden)
        elif decoder_type == "research":
            if head_hidden is not None or code_dim is not None:
                raise ValueError("the research decoder has fixed head widths: leave head_hidden and code_dim unset")
            self.hypernet = ResearchGraphHyperNetwork(spec, latent_numel, ghn_hidden, rounds=gnn_rounds)
            self.obs_decoder = ResearchObsNormalizerDecoder(latent_numel, spec.obs_dim, obs_hidden)
        else:
            raise ValueError(f"decoder_type must be 'tiled' or 'research', got {decoder_type!r}")

    def forward(
        self, z: torch.Tensor, out_scale: torch.Tensor | None = None, out_shift: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, L)`` -> ``(params (B, P), obs features (B, 2 * obs))``.

        The parameters are in network units, or ``out_shift + out_scale * params`` when both are given (see
        :meth:`GraphHyperNetwork.forward`); the obs features are always in network units.
        """
        return self.hypernet(z, out_scale, out_shift), self.obs_decoder(z)


# ---------------------------------------------------------------------------------------------- the VAE
@dataclasses.dataclass
class VAEOutput:
    """One pass of :class:`PolicyVAE` over a batch.

    Attributes:
        latent_mean: ``(B, L)`` posterior mean.
        latent_logvar: ``(B, L)`` posterior log-variance.
        z: ``(B, L)`` latent that was decoded (a posterior sample, or the mean).
        params_n: ``(B, P)`` decoded parameters, network units.
        target_n: ``(B, P)`` input parameters, network units.
        obs_mean: ``(B, obs)`` decoded normaliser mean, archive units.
        obs_log_std: ``(B, obs)`` decoded ``log(sqrt(var + eps))``.
    """

    latent_mean: torch.Tensor
    latent_logvar: torch.Tensor
    z: torch.Tensor
    params_n: torch.Tensor
    target_n: torch.Tensor
    obs_mean: torch.Tensor
    obs_log_std: torch.Tensor


class PolicyVAE(nn.Module):
    """Encoder, decoder and normalisation statistics of the policy VAE; the public API speaks archive units.

    Args:
        spec: Policy architecture of the archive.
        latent_shape: Shape of one latent (paper: ``(4, 4, 4)``).
        ghn_hidden: Graph-hypernetwork node state size (paper: 8/16/32; 16 in the main results).
        head_hidden: Decoder head width (default ``4 * ghn_hidden``).
        code_dim: Decoder code size (default ``8 * ghn_hidden``).
        gnn_rounds: Forward + backward message-passing sweeps.
        encoder_hidden: Per-tensor encoder feature size and obs-normaliser hidden size (paper: 64).
        encoder_channels: Conv channels of the per-matrix encoders.
        normalize: Per-parameter z-scoring of the archive (paper: on for humanoid and ant).
        encoder_type: ``"patch"`` (:class:`PolicyEncoder`) or ``"research"`` (:class:`ResearchPolicyEncoder`, the
            research code's full-resolution CNNs; ``encoder_channels`` unused).
        decoder_type: ``"tiled"`` (:class:`GraphHyperNetwork`) or ``"research"`` (:class:`ResearchGraphHyperNetwork`
            and :class:`ResearchObsNormalizerDecoder`, the research code's decoder).
    """

    def __init__(
        self,
        spec: PolicySpec,
        latent_shape: Sequence[int] = (4, 4, 4),
        ghn_hidden: int = 16,
        head_hidden: int | None = None,
        code_dim: int | None = None,
        gnn_rounds: int = 1,
        encoder_hidden: int = 64,
        encoder_channels: int = 32,
        normalize: bool = True,
        encoder_type: EncoderType = "patch",
        decoder_type: DecoderType = "tiled",
    ) -> None:
        super().__init__()
        self.spec = spec
        self.latent_shape = tuple(int(s) for s in latent_shape)
        latent_numel = math.prod(self.latent_shape)
        self.normalizer = ArchiveNormalizer(spec, normalize)
        self.encoder: PolicyEncoder | ResearchPolicyEncoder
        if encoder_type == "patch":
            self.encoder = PolicyEncoder(spec, latent_numel, encoder_hidden, encoder_hidden, encoder_channels)
        elif encoder_type == "research":
            self.encoder = ResearchPolicyEncoder(spec, latent_numel, encoder_hidden)
        else:
            raise ValueError(f"encoder_type must be 'patch' or 'research', got {encoder_type!r}")
        self.decoder = PolicyDecoder(
            spec, latent_numel, ghn_hidden, head_hidden, code_dim, gnn_rounds, encoder_hidden, decoder_type
        )

    def _obs_features(
        self, params: torch.Tensor, obs_mean: torch.Tensor | None, obs_var: torch.Tensor | None
    ) -> torch.Tensor:
        if obs_mean is None or obs_var is None:
            if obs_mean is not None or obs_var is not None:
                raise ValueError("pass both obs_mean and obs_var, or neither")
            # Zeros are the centre of the fitted statistics: the archive's average normaliser.
            return params.new_zeros(params.shape[0], 2 * self.spec.obs_dim)
        return self.normalizer.obs_features(obs_mean, obs_var)

    def encode(
        self, params: torch.Tensor, obs_mean: torch.Tensor | None = None, obs_var: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Latent posterior of policies.

        Args:
            params: ``(B, P)`` flat parameters, archive units.
            obs_mean: ``(B, obs)`` normaliser means; with ``obs_var`` omitted too, the archive's average.
            obs_var: ``(B, obs)`` normaliser variances.

        Returns:
            ``(mean, logvar)``, each ``(B, *latent_shape)``.
        """
        mean, logvar = self.encoder(self.normalizer.normalize(params), self._obs_features(params, obs_mean, obs_var))
        shape = (params.shape[0], *self.latent_shape)
        return mean.view(shape), logvar.view(shape)

    def decode(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Policies from latents.

        Args:
            z: ``(B, *latent_shape)`` (or ``(B, L)``).

        Returns:
            ``(params (B, P), obs_mean (B, obs), obs_var (B, obs))`` in archive units, PPGA layout.
        """
        norm = self.normalizer
        if norm.normalize_params:
            params, obs_feat = self.decoder(z.reshape(z.shape[0], -1), norm.param_std, norm.param_mean)
        else:
            params, obs_feat = self.decoder(z.reshape(z.shape[0], -1))
        obs_mean, log_std = norm.obs_from_features(obs_feat)
        return params, obs_mean, obs_var_from_log_std(log_std)

    def forward(
        self, params: torch.Tensor, obs_mean: torch.Tensor, obs_var: torch.Tensor, sample: bool = True
    ) -> VAEOutput:
        """Encode and decode a batch (the training pass).

        Args:
            params: ``(B, P)`` archive units.
            obs_mean: ``(B, obs)``.
            obs_var: ``(B, obs)``.
            sample: Decode a reparameterised posterior sample (training) or the posterior mean.
        """
        target_n = self.normalizer.normalize(params)
        mean, logvar = self.encoder(target_n, self.normalizer.obs_features(obs_mean, obs_var))
        z = mean + torch.exp(0.5 * logvar) * torch.randn_like(mean) if sample else mean
        params_n, obs_feat = self.decoder(z)
        dec_mean, dec_log_std = self.normalizer.obs_from_features(obs_feat)
        return VAEOutput(mean, logvar, z, params_n, target_n, dec_mean, dec_log_std)
