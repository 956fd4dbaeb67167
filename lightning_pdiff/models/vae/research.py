"""The research code's policy VAE networks, replicated: ``encoder_type="research"`` and ``decoder_type="research"``
of :class:`~lightning_pdiff.models.vae.torch_model.PolicyVAE` (``conf/paper/``).

They are the VAE of ``autoencoders/policy/hypernet.py`` and ``models/hyper/ghn_modules.py`` of
``SumeetBatra/diffusion_models``, written for whole batches. The layers and their sizes are the research code's;
what differs (all of it without parameters, except the log-std branch of the encoder) is listed in the classes.
The research VAE has no ``actor_logstd`` (its actors were deterministic); the replica encodes it with one more
vector MLP and decodes it without adding parameters.

Notation as in :mod:`~lightning_pdiff.models.vae.torch_model`: ``B`` policies, ``P = spec.num_params``,
``L = prod(latent_shape)``, ``obs = spec.obs_dim``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from lightning_pdiff.archive.spec import ParamTensor, PolicySpec


def _relu_mlp(sizes: Sequence[int], last_activation: bool) -> nn.Sequential:
    """Linear layers ``sizes[0] -> ... -> sizes[-1]`` with ReLU between them (and after the last if asked)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if last_activation or i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def research_max_side(spec: PolicySpec) -> int:
    """Side of the square matrix the research decoder predicts for every weight: 256 when the observation has
    more than 128 entries, else 128 (its rule for 128-wide policies)."""
    return 256 if spec.obs_dim > 128 else 128


def research_unused_decoder_parameters(spec: PolicySpec, hidden: int) -> int:
    """Parameters the research decoder allocates but never uses in its forward pass, left out of the replica:
    a node-type embedding ``Embedding(3, hidden)`` and the class-layer predictor of its conv decoder,
    ``Conv2d(max_side, 2 * action_dim, 1)``."""
    classes = 2 * spec.action_dim
    return 3 * hidden + research_max_side(spec) * classes + classes


def _tiled_index(rows: int, cols: int, max_rows: int, max_cols: int) -> torch.Tensor:
    """Flat indices into a row-major ``(max_rows, max_cols)`` prediction of a ``(rows, cols)`` tensor: the top-left
    block, repeated along a side that is longer than the prediction's (the research code's slice-or-tile)."""
    r = torch.arange(rows) % max_rows
    c = torch.arange(cols) % max_cols
    return (r[:, None] * max_cols + c[None, :]).flatten()


class ResearchGraphHyperNetwork(nn.Module):
    """The research code's graph hypernetwork decoder (``MLP_GHN``), batched over policies.

    Graph: the chain ``input -> W0 -> b0 -> ... -> Wn -> bn`` (an input node plus one node per tensor). Node
    features: ``Linear(1, hidden)`` of the node's width (the tensor's output size, 0 for the input node)
    concatenated with ``Linear(L, hidden)`` of ``z``, so node states have ``2 * hidden`` numbers. One gated-graph
    sweep forward and one backward (a message MLP ``Linear-ReLU-Linear-ReLU`` and a GRU cell, both shared by every
    node and both directions; a sweep's first node gets a zero message), then LayerNorm. Heads, shared by all
    nodes of a kind:

    * weights: ``2h -> 8h -> 16h -> max_side ** 2`` (``h = hidden``), the top-left ``(out, in)`` block of the
      predicted ``max_side x max_side`` matrix, tiled along a side longer than ``max_side``;
    * biases: ``2h -> 4h -> max_side``, the first ``size`` entries; the last layer's bias through one more
      ``ReLU - Linear(max_side, 2 * action_dim)``, its first ``action_dim`` entries;
    * ``actor_logstd`` (not in the research VAE): the bias head on the input node's state (which the research
      code computes and never reads), first ``action_dim`` entries; no parameters added.

    Only the used rows of the weight head's last layer are evaluated for each matrix (the same numbers as
    predicting the whole matrix and slicing it). The research decoder's parameter count is this module's plus
    :func:`research_unused_decoder_parameters`.

    Args:
        spec: Policy architecture.
        latent_numel: ``L``.
        hidden: The research code's ``ghn_hid`` (GHN8/16/32).
        max_side: Side of the predicted weight matrices (default :func:`research_max_side`).
        rounds: Forward + backward sweeps (research: 1).
    """

    def __init__(
        self, spec: PolicySpec, latent_numel: int, hidden: int = 16, max_side: int | None = None, rounds: int = 1
    ) -> None:
        super().__init__()
        if rounds < 1:
            raise ValueError(f"rounds must be at least 1, got {rounds}")
        self.spec, self.hidden, self.rounds = spec, hidden, rounds
        width = 2 * hidden
        side = max_side or research_max_side(spec)
        self.max_side = side
        # The chain W0, b0, ..., Wn, bn: the flat layout's order without actor_logstd (torch_model.graph_nodes).
        self.nodes = [t for t in spec.tensors if t.kind != "logstd"]
        self.num_nodes = len(self.nodes) + 1  # the input node first
        widths = [0.0] + [float(t.shape[0]) for t in self.nodes]
        self.register_buffer("node_width", torch.tensor(widths).view(-1, 1), persistent=False)
        self.shape_embed = nn.Linear(1, hidden)
        self.latent_embed = nn.Linear(latent_numel, hidden)
        self.message = _relu_mlp([width, width, width], last_activation=True)
        self.gru = nn.GRUCell(width, width)
        self.norm = nn.LayerNorm(width)
        self.weight_trunk = _relu_mlp([width, 4 * width, 8 * width], last_activation=True)
        self.weight_out = nn.Linear(8 * width, side * side)
        self.vector_head = _relu_mlp([width, 2 * width, side], last_activation=False)
        self.last_bias_head = nn.Sequential(nn.ReLU(), nn.Linear(side, 2 * spec.action_dim))

        last_bias = f"actor_mean.{2 * (spec.num_layers - 1)}.bias"
        # (graph node, tensor, index buffer name) per output, index into the head's prediction.
        self.outputs: list[tuple[int, ParamTensor, str]] = []
        for k, t in enumerate(self.nodes, start=1):
            if t.kind == "weight":
                index = _tiled_index(t.shape[0], t.shape[1], side, side)
            elif t.name == last_bias:
                index = torch.arange(t.size) % (2 * spec.action_dim)
            else:
                index = torch.arange(t.size) % side
            self.outputs.append((k, t, self._index(t.name, index)))
        if spec.has_logstd:
            t = next(t for t in spec.tensors if t.kind == "logstd")
            self.outputs.append((0, t, self._index(t.name, torch.arange(t.size) % side)))
        self._last_bias = last_bias

    def _index(self, name: str, index: torch.Tensor) -> str:
        buffer = "index_" + name.replace(".", "_")
        self.register_buffer(buffer, index, persistent=False)
        return buffer

    def node_states(self, z: torch.Tensor) -> torch.Tensor:
        """``(B, L)`` -> ``(B, num_nodes, 2 * hidden)`` node states after message passing and LayerNorm."""
        b, n = z.shape[0], self.num_nodes
        shape = self.shape_embed(self.node_width).expand(b, n, self.hidden)
        latent = self.latent_embed(z).unsqueeze(1).expand(b, n, self.hidden)
        h = list(torch.cat([shape, latent], dim=-1).unbind(1))
        zero = h[0].new_zeros(h[0].shape)
        for _ in range(self.rounds):
            for i in range(n):  # forward: node i hears from node i - 1, already updated in this sweep
                h[i] = self.gru(self.message(h[i - 1]) if i > 0 else zero, h[i])
            for i in reversed(range(n)):  # backward: from node i + 1
                h[i] = self.gru(self.message(h[i + 1]) if i < n - 1 else zero, h[i])
        return self.norm(torch.stack(h, dim=1))

    def forward(
        self, z: torch.Tensor, out_scale: torch.Tensor | None = None, out_shift: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Flat parameters ``(B, P)`` (PPGA layout) of the policies encoded by ``z`` ``(B, L)``; with
        ``out_scale`` and ``out_shift`` (both ``(P,)``), ``out_shift + out_scale * output``."""
        if (out_scale is None) != (out_shift is None):
            raise ValueError("pass both out_scale and out_shift, or neither")
        h = self.node_states(z)
        weight_nodes = [k for k, t, _ in self.outputs if t.kind == "weight"]
        trunk = dict(zip(weight_nodes, self.weight_trunk(h[:, weight_nodes]).unbind(1)))
        vector_nodes = [k for k, t, _ in self.outputs if t.kind != "weight"]
        vectors = dict(zip(vector_nodes, self.vector_head(h[:, vector_nodes]).unbind(1)))
        parts = {}
        for k, t, buffer in self.outputs:
            index = getattr(self, buffer)
            if t.kind == "weight":
                w, bias = self.weight_out.weight, self.weight_out.bias
                parts[t.name] = F.linear(trunk[k], w.index_select(0, index), bias.index_select(0, index))
            elif t.name == self._last_bias:
                parts[t.name] = self.last_bias_head(vectors[k]).index_select(1, index)
            else:
                parts[t.name] = vectors[k].index_select(1, index)
        flat = torch.cat([parts[t.name] for t in self.spec.tensors], dim=1)
        return flat if out_scale is None else torch.addcmul(out_shift, flat, out_scale)


class ResearchObsNormalizerDecoder(nn.Module):
    """The research code's obs-normaliser decoder: two MLPs ``L -> hidden -> hidden -> obs`` (ReLU), one for the
    mean and one for the log-std; here they predict the centred, scaled features of :class:`.ArchiveNormalizer`."""

    def __init__(self, latent_numel: int, obs_dim: int, hidden: int = 64) -> None:
        super().__init__()
        self.mean = _relu_mlp([latent_numel, hidden, hidden, obs_dim], last_activation=False)
        self.log_std = _relu_mlp([latent_numel, hidden, hidden, obs_dim], last_activation=False)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """``(B, L)`` -> ``(B, 2 * obs)``."""
        return torch.cat([self.mean(z), self.log_std(z)], dim=-1)


#: Channels of the research encoder's conv blocks (block ``i`` maps ``[i]`` to ``[i + 1]`` channels).
RESEARCH_ENCODER_CHANNELS = (1, 32, 64, 64, 128, 256, 256, 512, 512, 512)


class ResearchMatrixEncoder(nn.Module):
    """The research code's CNN over one ``(out, in)`` weight matrix: blocks of padded Conv3x3 - BatchNorm - ReLU -
    MaxPool(2) with :data:`RESEARCH_ENCODER_CHANNELS`, as many as the matrix's sides allow (at most eight), at
    full resolution; the flattened map is the feature vector (:attr:`out_features` numbers)."""

    def __init__(self, shape: tuple[int, int]) -> None:
        super().__init__()
        rows, cols = shape
        layers: list[nn.Module] = []
        ch = RESEARCH_ENCODER_CHANNELS
        for i in range(len(ch) - 2):
            if rows // 2 < 1 or cols // 2 < 1:
                break
            layers += [nn.Conv2d(ch[i], ch[i + 1], 3, padding=1), nn.BatchNorm2d(ch[i + 1]), nn.ReLU(), nn.MaxPool2d(2)]
            rows, cols = rows // 2, cols // 2
        if not layers:
            raise ValueError(f"a {shape} matrix is too small for the research encoder's first block")
        self.blocks = nn.Sequential(*layers)
        self.out_features = layers[-4].out_channels * rows * cols

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        """``(B, out, in)`` -> ``(B, out_features)``."""
        return self.blocks(w.unsqueeze(1)).flatten(1)


class ResearchPolicyEncoder(nn.Module):
    """The research code's encoder (``ModelEncoder``): a :class:`ResearchMatrixEncoder` per weight matrix, a
    ``Linear-ReLU`` x 3 MLP of width ``hidden`` per bias vector and for the obs normaliser's mean and its spread
    (here the centred, scaled mean and log-std of :class:`.ArchiveNormalizer`, the research code fed the raw mean
    and variance), all concatenated and mapped by one linear layer to the posterior mean and log-variance.

    Differs from the research encoder by one more vector MLP, for ``actor_logstd`` (the research policies had
    none): ``64 * action_dim + 64 + 2 * 64 * 65`` parameters plus its ``64 * 2 L`` columns of the output layer at
    ``hidden=64``.

    Args:
        spec: Policy architecture.
        latent_numel: ``L``.
        hidden: The research code's ``enc_fc_hid`` (64).
    """

    def __init__(self, spec: PolicySpec, latent_numel: int, hidden: int = 64) -> None:
        super().__init__()
        self.obs_dim = spec.obs_dim
        self.weights = [t for t in spec.tensors if t.kind == "weight"]
        self.vectors = [t for t in spec.tensors if t.kind != "weight"]
        self.matrix_encoders = nn.ModuleList(ResearchMatrixEncoder((t.shape[0], t.shape[1])) for t in self.weights)
        self.vector_encoders = nn.ModuleList(
            _relu_mlp([t.size, hidden, hidden, hidden], last_activation=True) for t in self.vectors
        )
        self.obs_encoders = nn.ModuleList(
            _relu_mlp([spec.obs_dim, hidden, hidden, hidden], last_activation=True) for _ in range(2)
        )
        total = sum(e.out_features for e in self.matrix_encoders) + hidden * (len(self.vectors) + 2)
        self.to_latent = nn.Linear(total, 2 * latent_numel)

    def forward(self, params_n: torch.Tensor, obs_features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, P)`` parameters in network units, ``(B, 2 * obs)`` obs features -> ``(mean, logvar)``, each
        ``(B, L)``."""
        b = params_n.shape[0]
        feats = [
            enc(params_n[:, t.start : t.stop].reshape(b, *t.shape))
            for t, enc in zip(self.weights, self.matrix_encoders)
        ]
        feats += [enc(params_n[:, t.start : t.stop]) for t, enc in zip(self.vectors, self.vector_encoders)]
        feats += [enc(x) for enc, x in zip(self.obs_encoders, obs_features.split(self.obs_dim, dim=1))]
        mean, logvar = self.to_latent(torch.cat(feats, dim=1)).chunk(2, dim=1)
        return mean, logvar
