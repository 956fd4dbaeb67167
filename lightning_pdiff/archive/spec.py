"""The policy architecture stored in an archive, and its flat parameter layout.

Archives produced by PPGA store each policy as one flat float vector: ``torch.cat([p.flatten() for p in
actor.parameters()])`` over an actor module made of a ``actor_mean`` MLP (Linear - Tanh - ... - Linear) and an
``actor_logstd`` parameter of shape ``(1, action_dim)``. ``nn.Module.parameters()`` yields a module's own
parameters before those of its submodules, so the layout is::

    actor_logstd (1, act) | W0 (h0, obs) | b0 (h0,) | W1 (h1, h0) | b1 (h1,) | ... | Wn (act, hn) | bn (act,)

Weights are ``[out, in]`` row-major. :class:`PolicySpec` describes that layout without building any module, so
flat vectors can be split into named tensors (and back) for a whole batch at once.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import numpy as np
import torch

Activation = Literal["tanh", "relu"]

#: Added to the variance before the square root when observations are normalised (the form of PPGA's
#: ``NormalizeObservation``). One definition, used by the evaluator, the policy export and the VAE.
OBS_NORM_EPS = 1e-8


@dataclasses.dataclass(frozen=True)
class ParamTensor:
    """One tensor of the flat layout: its name, shape and slice ``[start, stop)`` in the flat vector."""

    name: str
    shape: tuple[int, ...]
    start: int

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @property
    def stop(self) -> int:
        return self.start + self.size

    @property
    def kind(self) -> Literal["weight", "bias", "logstd"]:
        if self.name == "actor_logstd":
            return "logstd"
        return "weight" if self.name.endswith("weight") else "bias"


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """Architecture of every policy in an archive (an MLP actor, PPGA layout).

    Args:
        obs_dim: Observation size.
        action_dim: Action size.
        hidden_sizes: Widths of the hidden layers.
        activation: Hidden-layer nonlinearity (no output nonlinearity: the env clips actions to [-1, 1]).
        has_logstd: Whether the flat vector starts with ``actor_logstd`` of shape ``(1, action_dim)``.
    """

    obs_dim: int
    action_dim: int
    hidden_sizes: tuple[int, ...] = (128, 128)
    activation: Activation = "tanh"
    has_logstd: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        if self.obs_dim <= 0 or self.action_dim <= 0 or any(h <= 0 for h in self.hidden_sizes):
            raise ValueError(f"PolicySpec sizes must be positive, got {self}")
        if self.activation not in ("tanh", "relu"):
            raise ValueError(f"unknown activation {self.activation!r} (expected 'tanh' or 'relu')")

    # ------------------------------------------------------------------ layout
    @property
    def layer_sizes(self) -> tuple[int, ...]:
        """``(obs_dim, *hidden_sizes, action_dim)``."""
        return (self.obs_dim, *self.hidden_sizes, self.action_dim)

    @property
    def num_layers(self) -> int:
        return len(self.hidden_sizes) + 1

    @property
    def tensors(self) -> tuple[ParamTensor, ...]:
        """Every parameter tensor in flat-layout order."""
        out: list[ParamTensor] = []
        start = 0
        if self.has_logstd:
            out.append(ParamTensor("actor_logstd", (1, self.action_dim), start))
            start += self.action_dim
        sizes = self.layer_sizes
        for i in range(self.num_layers):
            # nn.Sequential indices: Linear at 0, 2, 4, ... with activations in between.
            prefix = f"actor_mean.{2 * i}"
            w = ParamTensor(f"{prefix}.weight", (sizes[i + 1], sizes[i]), start)
            start = w.stop
            b = ParamTensor(f"{prefix}.bias", (sizes[i + 1],), start)
            start = b.stop
            out.extend((w, b))
        return tuple(out)

    @property
    def num_params(self) -> int:
        """Length of the flat solution vector."""
        return self.tensors[-1].stop

    def tensor(self, name: str) -> ParamTensor:
        for t in self.tensors:
            if t.name == name:
                return t
        raise KeyError(f"no parameter named {name!r} in {self}")

    # ------------------------------------------------------------ conversion
    def unflatten(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Split flat vectors into named tensors (views, no copy).

        Args:
            flat: ``(..., num_params)``.

        Returns:
            ``{name: (..., *shape)}`` in layout order.
        """
        if flat.shape[-1] != self.num_params:
            raise ValueError(
                f"flat parameter vector has length {flat.shape[-1]}, but {self.describe()} needs {self.num_params}"
            )
        lead = flat.shape[:-1]
        return {t.name: flat[..., t.start : t.stop].reshape(*lead, *t.shape) for t in self.tensors}

    def flatten(self, tensors: dict[str, torch.Tensor]) -> torch.Tensor:
        """Inverse of :meth:`unflatten`: ``{name: (..., *shape)}`` to ``(..., num_params)``."""
        missing = [t.name for t in self.tensors if t.name not in tensors]
        if missing:
            raise KeyError(f"missing parameter tensors {missing} for {self.describe()}")
        parts = []
        for t in self.tensors:
            x = tensors[t.name]
            if tuple(x.shape[x.dim() - len(t.shape) :]) != t.shape:
                raise ValueError(f"{t.name} has shape {tuple(x.shape)}, expected (..., {', '.join(map(str, t.shape))})")
            parts.append(x.reshape(*x.shape[: x.dim() - len(t.shape)], t.size))
        return torch.cat(parts, dim=-1)

    def build_actor(self) -> torch.nn.Module:
        """A plain torch actor module whose ``parameters()`` concatenate to this layout (PPGA's module shape)."""
        return _Actor(self)

    def actions(self, flat: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Mean actions of a batch of policies, batched with no Python loop over policies.

        Args:
            flat: ``(B, num_params)`` policy parameters.
            obs: ``(B, N, obs_dim)`` already-normalised observations (``N`` states per policy).

        Returns:
            ``(B, N, action_dim)`` pre-clipping mean actions.
        """
        named = self.unflatten(flat)
        act = torch.tanh if self.activation == "tanh" else torch.relu
        h = obs
        for i in range(self.num_layers):
            w = named[f"actor_mean.{2 * i}.weight"]
            b = named[f"actor_mean.{2 * i}.bias"]
            h = torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2))
            if i < self.num_layers - 1:
                h = act(h)
        return h

    # ---------------------------------------------------------- description
    def describe(self) -> str:
        hidden = "x".join(map(str, self.hidden_sizes))
        return f"policy obs={self.obs_dim} act={self.action_dim} hidden={hidden} ({self.activation})"

    def to_dict(self) -> dict[str, Any]:
        return {
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "hidden_sizes": list(self.hidden_sizes),
            "activation": self.activation,
            "has_logstd": self.has_logstd,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicySpec:
        return cls(
            obs_dim=int(d["obs_dim"]),
            action_dim=int(d["action_dim"]),
            hidden_sizes=tuple(int(h) for h in d.get("hidden_sizes", (128, 128))),
            activation=d.get("activation", "tanh"),
            has_logstd=bool(d.get("has_logstd", True)),
        )

    @classmethod
    def infer(
        cls,
        num_params: int,
        obs_dim: int,
        hidden_sizes: tuple[int, ...] = (128, 128),
        has_logstd: bool = True,
        activation: Activation = "tanh",
    ) -> PolicySpec:
        """The spec whose flat length is ``num_params`` given the obs size and hidden widths.

        Raises:
            ValueError: when no whole action size fits.
        """
        hs = tuple(hidden_sizes)
        fixed = obs_dim * hs[0] + hs[0] + sum(hs[i] * hs[i + 1] + hs[i + 1] for i in range(len(hs) - 1))
        per_action = hs[-1] + 1 + (1 if has_logstd else 0)
        rest = num_params - fixed
        if rest <= 0 or rest % per_action:
            raise ValueError(
                f"a solution of length {num_params} does not fit an MLP with obs={obs_dim}, hidden={hs}"
                f"{' and actor_logstd' if has_logstd else ''}"
            )
        return cls(obs_dim, rest // per_action, hs, activation, has_logstd)


def normalize_obs(obs: torch.Tensor, mean: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """``(obs - mean) / sqrt(var + OBS_NORM_EPS)``, the one observation normalisation used everywhere."""
    return (obs - mean) / torch.sqrt(var + OBS_NORM_EPS)


class _Actor(torch.nn.Module):
    """PPGA's actor: ``actor_mean`` MLP plus an ``actor_logstd`` parameter."""

    def __init__(self, spec: PolicySpec) -> None:
        super().__init__()
        layers: list[torch.nn.Module] = []
        sizes = spec.layer_sizes
        for i in range(spec.num_layers):
            layers.append(torch.nn.Linear(sizes[i], sizes[i + 1]))
            if i < spec.num_layers - 1:
                layers.append(torch.nn.Tanh() if spec.activation == "tanh" else torch.nn.ReLU())
        self.actor_mean = torch.nn.Sequential(*layers)
        if spec.has_logstd:
            self.actor_logstd = torch.nn.Parameter(torch.zeros(1, spec.action_dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor_mean(obs)
