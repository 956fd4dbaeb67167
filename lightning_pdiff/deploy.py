"""A generated policy as a standalone file, and the plain torch module that runs it.

``pdiff sample`` writes one policy per file so it can be used without this project's models, Lightning or JAX:
:func:`load_policy` needs only torch and safetensors. The file is a standard safetensors file (format version 1):

- tensors ``actor_mean.<i>.weight`` / ``actor_mean.<i>.bias`` (and ``actor_logstd`` when the archive's actors
  have one), named as in :meth:`PolicySpec.build_actor`'s state dict, plus the observation normaliser
  ``obs_mean`` and ``obs_var`` ``(obs_dim,)``; all float32;
- ``__metadata__``: ``{"format": "lightning_pdiff.policy", "format_version": "1", "spec": <PolicySpec JSON>,
  "metadata": <JSON>}``, where the free-form metadata records how the policy was made (env, condition, seed,
  guidance, source checkpoint).

:func:`render_episode_html` rolls one episode of a loaded policy in Brax and writes an offline HTML replay
(:mod:`lightning_pdiff.replay`); it is the only function here that imports JAX, and only when called.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save as safetensors_bytes

from lightning_pdiff.archive import files
from lightning_pdiff.archive.spec import PolicySpec, normalize_obs

if TYPE_CHECKING:  # a policy file is read with torch and safetensors only: no Lightning, no JAX
    from lightning_pdiff.models.loading import LoadedModel
    from lightning_pdiff.models.protocols import GeneratedPolicies

FORMAT_NAME = "lightning_pdiff.policy"
FORMAT_VERSION = 1
NORMALISER_TENSORS = ("obs_mean", "obs_var")


class PolicyFileError(ValueError):
    """A policy file that cannot be used; the message names the file and the problem."""


class DeployedPolicy(torch.nn.Module):
    """A generated policy as a plain torch module: raw observations in, deterministic actions out.

    Its state dict has exactly the tensors of the policy file: the actor (``actor_mean.*``, ``actor_logstd``) and
    the observation normaliser buffers ``obs_mean`` / ``obs_var``.

    Args:
        spec: The actor's architecture.
        metadata: How the policy was made (free-form, JSON-serialisable).

    Attributes:
        spec: The :class:`PolicySpec`.
        metadata: The metadata dict.
    """

    def __init__(self, spec: PolicySpec, metadata: Mapping[str, Any] | None = None) -> None:
        super().__init__()
        actor = spec.build_actor()
        # The actor's own submodules, so parameter names match the PPGA layout without an extra prefix.
        self.actor_mean = actor.actor_mean
        if spec.has_logstd:
            self.actor_logstd = actor.actor_logstd
        self.register_buffer("obs_mean", torch.zeros(spec.obs_dim))
        self.register_buffer("obs_var", torch.ones(spec.obs_dim))
        self.spec = spec
        self.metadata: dict[str, Any] = dict(metadata or {})

    @classmethod
    def from_flat(
        cls,
        spec: PolicySpec,
        params: torch.Tensor,
        obs_mean: torch.Tensor,
        obs_var: torch.Tensor,
        metadata: Mapping[str, Any] | None = None,
    ) -> DeployedPolicy:
        """Build the module from a flat PPGA-layout vector ``(num_params,)`` and its normaliser ``(obs_dim,)``."""
        policy = cls(spec, metadata)
        policy.load_state_dict(_policy_tensors(spec, params, obs_mean, obs_var))
        return policy.eval()

    def forward(self, obs: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Mean action for raw (unnormalised) observations.

        Args:
            obs: ``(obs_dim,)`` or ``(batch, obs_dim)`` observations as the env returns them.

        Returns:
            ``(action_dim,)`` or ``(batch, action_dim)`` actions clipped to ``[-1, 1]``, as the env clips them.
        """
        x = torch.as_tensor(obs, dtype=self.obs_mean.dtype, device=self.obs_mean.device)
        if x.dim() not in (1, 2) or x.shape[-1] != self.spec.obs_dim:
            raise ValueError(
                f"expected observations of shape ({self.spec.obs_dim},) or (batch, {self.spec.obs_dim}), "
                f"got {tuple(x.shape)}"
            )
        return self.actor_mean(normalize_obs(x, self.obs_mean, self.obs_var)).clamp(-1.0, 1.0)

    def flat_params(self) -> torch.Tensor:
        """The actor's parameters as one ``(num_params,)`` vector in the PPGA layout."""
        return self.spec.flatten(dict(self.state_dict()))


# ------------------------------------------------------------------------------------------------- writing
def _policy_tensors(
    spec: PolicySpec, params: torch.Tensor, obs_mean: torch.Tensor, obs_var: torch.Tensor
) -> dict[str, torch.Tensor]:
    """The file's tensors (float32, contiguous, on the CPU) from a flat vector and its normaliser."""
    flat = torch.as_tensor(params).detach().reshape(-1).float().cpu()
    tensors = {name: t.contiguous().clone() for name, t in spec.unflatten(flat).items()}
    for name, value in zip(NORMALISER_TENSORS, (obs_mean, obs_var)):
        v = torch.as_tensor(value).detach().reshape(-1).float().cpu()
        if v.shape != (spec.obs_dim,):
            raise ValueError(f"{name} has {v.numel()} values, but {spec.describe()} needs {spec.obs_dim}")
        tensors[name] = v.contiguous().clone()
    return tensors


def _problems(tensors: Mapping[str, torch.Tensor]) -> list[str]:
    """Why these tensors cannot act (non-finite values, a negative variance); empty when they can."""
    out = []
    for name, t in tensors.items():
        bad = int((~torch.isfinite(t)).sum())
        if bad:
            out.append(f"{name} has {bad} non-finite values (NaN/Inf)")
    var = tensors.get("obs_var")
    if var is not None and bool((var < 0).any()):
        out.append("obs_var has negative values")
    return out


def save_policy(
    path: str | os.PathLike,
    spec: PolicySpec,
    params: torch.Tensor,
    obs_mean: torch.Tensor,
    obs_var: torch.Tensor,
    metadata: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write one policy as a standalone policy file (see the module docstring for the format).

    Args:
        path: Output file (``.safetensors`` by convention).
        spec: The policy's architecture.
        params: ``(num_params,)`` flat PPGA-layout parameters.
        obs_mean: ``(obs_dim,)`` observation-normaliser means.
        obs_var: ``(obs_dim,)`` observation-normaliser variances.
        metadata: JSON-serialisable facts about the policy (env, condition, seed, ...).
        overwrite: Replace an existing file.

    Returns:
        The path written.

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is false.
        ValueError: wrong sizes, non-finite values or a negative variance (nothing is written).
        WriteError: the file cannot be written (full disk, read-only folder, ...); ``path`` is left as it was.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists (pass overwrite=True to replace it)")
    tensors = _policy_tensors(spec, params, obs_mean, obs_var)
    problems = _problems(tensors)
    if problems:
        shown = "; ".join(problems[:2]) + (f"; and {len(problems) - 2} more" if len(problems) > 2 else "")
        raise ValueError(f"{path}: refusing to write an unusable policy ({shown}) (the model produced non-finite "
                         "parameters for this condition: try another seed or guidance scale)")
    header = {
        "format": FORMAT_NAME,
        "format_version": str(FORMAT_VERSION),
        "spec": json.dumps(spec.to_dict()),
        "metadata": json.dumps(dict(metadata or {})),
    }
    files.write_atomic(path, safetensors_bytes(tensors, metadata=header))
    return path


# ------------------------------------------------------------------------------------- from a checkpoint
def policy_condition(loaded: LoadedModel, measures: Sequence[float] | None = None,
                     text: str | None = None) -> dict[str, Any]:
    """``{"measures": [k floats]}`` or ``{"text": str}``, checked against the model's conditioning.

    Raises:
        ValueError: the other kind of condition, another number of measures, or an empty text.
    """
    conditioning = loaded.conditioning
    hparams = loaded.model.hparams
    if conditioning == "measures":
        if measures is None:
            raise ValueError(f"{loaded.path}: is conditioned on measures: pass --measures with "
                             f"{hparams.measure_dim} values, not --text")
        if len(measures) != hparams.measure_dim:
            raise ValueError(f"{loaded.path}: expects {hparams.measure_dim} measures, got {len(measures)} "
                             f"({' '.join(map(str, measures))})")
        return {"measures": [float(m) for m in measures]}
    if text is None:
        raise ValueError(f"{loaded.path}: is conditioned on text: pass --text \"...\", not --measures")
    if not text.strip():
        raise ValueError("--text is empty")
    return {"text": text}


def generate_policy(loaded: LoadedModel, condition: Mapping[str, Any], seed: int = 0,
                    guidance_scale: float | None = None, num_steps: int | None = None,
                    sampler: str | None = None) -> GeneratedPolicies:
    """One policy for a :func:`policy_condition` (``None`` settings: the model's)."""
    kwargs = dict(guidance_scale=guidance_scale, num_steps=num_steps, sampler=sampler, seed=seed)
    if "measures" in condition:
        return loaded.model.generate(measures=torch.tensor([condition["measures"]], dtype=torch.float32), **kwargs)
    return loaded.model.generate(texts=[condition["text"]], **kwargs)


def policy_metadata(loaded: LoadedModel, condition: Mapping[str, Any], env: Mapping[str, Any], seed: int = 0,
                    guidance_scale: float | None = None, num_steps: int | None = None,
                    sampler: str | None = None) -> dict[str, Any]:
    """What a policy file records about how :func:`generate_policy` made the policy."""
    from lightning_pdiff import __version__

    return {
        "env": dict(env),
        "conditioning": loaded.conditioning,
        "condition": dict(condition),
        "seed": seed,
        **loaded.model.sampling_settings(guidance_scale, num_steps, sampler),
        "checkpoint": str(Path(loaded.path).resolve()),
        "checkpoint_epoch": loaded.epoch,
        "archive": loaded.archive_path,
        "lightning_pdiff_version": __version__,
    }


# ------------------------------------------------------------------------------------------------- reading
def _read_file(path: Path) -> tuple[dict[str, str], dict[str, torch.Tensor]]:
    """The header metadata and every tensor of a safetensors file."""
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such policy file")
    if path.is_dir():
        raise PolicyFileError(f"{path}: is a directory, not a policy file")
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
            tensors = {name: f.get_tensor(name) for name in f.keys()}
    except (SafetensorError, OSError) as e:
        raise PolicyFileError(f"{path}: not a readable safetensors file (truncated or corrupt?): {e}") from None
    return header, tensors


def _parse_header(path: Path, header: Mapping[str, str]) -> tuple[PolicySpec, dict[str, Any]]:
    """Check the format name and version; return the policy spec and the metadata."""
    if header.get("format") != FORMAT_NAME:
        found = header.get("format")
        what = f"a {found!r} file" if found else "a safetensors file without a lightning_pdiff header"
        raise PolicyFileError(f"{path}: is {what}, not a {FORMAT_NAME} file (written by `pdiff sample`)")
    version = header.get("format_version")
    if version != str(FORMAT_VERSION):
        raise PolicyFileError(
            f"{path}: policy format version {version!r}, but this lightning_pdiff reads version {FORMAT_VERSION}"
        )
    try:
        spec = PolicySpec.from_dict(json.loads(header["spec"]))
        metadata = json.loads(header.get("metadata", "{}"))
    except (KeyError, TypeError, ValueError) as e:
        raise PolicyFileError(f"{path}: the policy spec or metadata in the header is unreadable: {e}") from None
    if not isinstance(metadata, dict):
        raise PolicyFileError(f"{path}: the header's metadata is not a JSON object")
    return spec, metadata


def _check_tensors(path: Path, spec: PolicySpec, tensors: Mapping[str, torch.Tensor]) -> None:
    """The file must hold exactly the spec's tensors plus the normaliser, with the right shapes, all usable."""
    expected = {t.name: t.shape for t in spec.tensors}
    expected.update({name: (spec.obs_dim,) for name in NORMALISER_TENSORS})
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        raise PolicyFileError(
            f"{path}: tensors do not match {spec.describe()}: missing {missing or 'none'}, "
            f"unexpected {extra or 'none'}"
        )
    for name, shape in expected.items():
        t = tensors[name]
        if tuple(t.shape) != tuple(shape):
            raise PolicyFileError(f"{path}: {name} has shape {tuple(t.shape)}, expected {tuple(shape)}")
        if not t.is_floating_point():
            raise PolicyFileError(f"{path}: {name} has dtype {t.dtype}, expected floating point")
    problems = _problems(tensors)
    if problems:
        raise PolicyFileError(f"{path}: unusable policy: " + "; ".join(problems))


def load_policy(path: str | os.PathLike) -> DeployedPolicy:
    """Open a policy file written by ``pdiff sample`` (or :func:`save_policy`) as a plain torch module.

    Needs only torch and safetensors. The module is on the CPU in eval mode; ``.to(device)`` moves it.

    Example::

        policy = lightning_pdiff.load_policy("policy.safetensors")
        action = policy(torch.as_tensor(obs))  # (obs_dim,) raw observation -> (action_dim,) in [-1, 1]

    Raises:
        FileNotFoundError: no such file.
        PolicyFileError: not a safetensors file, another format or version, tensors that do not fit the stored
            spec, or NaN/Inf values.
    """
    path = Path(path)
    header, tensors = _read_file(path)
    spec, metadata = _parse_header(path, header)
    _check_tensors(path, spec, tensors)
    policy = DeployedPolicy(spec, metadata)
    policy.load_state_dict({name: t.float() for name, t in tensors.items()})
    return policy.eval()


# ----------------------------------------------------------------------------------------------- rendering
@dataclasses.dataclass(frozen=True)
class RenderedEpisode:
    """The episode :func:`render_episode_html` replayed.

    Attributes:
        path: The HTML file written.
        episode_return: Sum of rewards up to and including the first ``done`` (the evaluator's return).
        length: Steps up to and including the first ``done`` (at most the episode length).
        env: Env name, backend and episode length used.
        measures: Feet-contact fractions over those steps.
    """

    path: Path
    episode_return: float
    length: int
    env: dict[str, Any]
    measures: tuple[float, ...] = ()


def _env_settings(
    policy: DeployedPolicy, env: str | None, backend: str | None, episode_length: int | None
) -> dict[str, Any]:
    """The env to replay in: the arguments where given, else what the policy file records."""
    recorded = policy.metadata.get("env") or {}
    name = env or recorded.get("name")
    if not name:
        raise ValueError("the policy file does not record its env: pass the env name")
    length = int(episode_length or recorded.get("episode_length") or 1000)
    if length <= 0:
        raise ValueError(f"episode length must be positive, got {length}")
    backend = str(backend or recorded.get("backend") or "spring")
    return {"name": str(name), "backend": backend, "episode_length": length}


def render_episode_html(
    policy: DeployedPolicy,
    path: str | os.PathLike,
    env: str | None = None,
    backend: str | None = None,
    episode_length: int | None = None,
    seed: int = 0,
    overwrite: bool = False,
) -> RenderedEpisode:
    """Roll one deterministic episode of ``policy`` in Brax and write an offline HTML replay of it.

    The episode is the evaluator's first episode for ``seed`` (the ``recorded`` rollout of
    :mod:`lightning_pdiff.evaluation.rollout`, one policy, one episode), drawn until its first ``done`` by
    :mod:`lightning_pdiff.replay` into an animated image inside the page: the page loads nothing from anywhere
    else. Compiles one JAX function (slow on CPU; the persistent compilation cache makes repeats fast).

    Args:
        policy: A loaded policy.
        path: The HTML file to write.
        env: Env name (default: the one the policy file records).
        backend: Brax pipeline (default: recorded, else ``spring``).
        episode_length: Steps at most (default: recorded, else 1000).
        seed: Seed of the start state, in ``[0, 2**32)``.
        overwrite: Replace an existing file.

    Returns:
        The :class:`RenderedEpisode` (return and length).

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is false.
        ValueError: no env known, or the policy does not fit the env.
    """
    from lightning_pdiff.evaluation.evaluator import Evaluator
    from lightning_pdiff.replay import render_replays, replay_page

    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists (pass overwrite=True to replace it)")
    settings = _env_settings(policy, env, backend, episode_length)
    evaluator = Evaluator(settings["name"], policy.spec, num_policies=1, num_episodes=1,
                          episode_length=settings["episode_length"], backend=settings["backend"], chunk_size=1,
                          record=True)
    with torch.no_grad():
        result = evaluator.evaluate(policy.flat_params()[None], policy.obs_mean[None], policy.obs_var[None],
                                    seed=seed)
    replay = render_replays(evaluator.env, result)[0]
    condition = policy.metadata.get("condition") or {}
    asked = condition.get("measures") or condition.get("text")
    title = f"{settings['name']}: one episode (seed {seed})" + (f", asked for {asked}" if asked else "")
    page = replay_page(title, [("policy", replay)])
    files.write_atomic(path, page.encode("utf-8"))
    return RenderedEpisode(path, replay.episode_return, replay.length, settings, replay.measures)
