"""Feet-contact locomotion environments on current Brax.

The behaviour descriptor of an episode is, for each foot, the fraction of steps (up to the first ``done``) in
which that foot touches something: the measure PPGA and QDax use. A foot touches when some contact involving its link
has a non-positive distance. The contact set is computed once per env step, from the state after the step, with
Brax's own ``brax.contact.get``: what ``debug=True`` would store, without Brax's ``debug=True`` computing it again
after every physics sub-step (4 per env step on walker2d), which cost 12% of a rollout.

:data:`ENV_SPECS` holds the facts about each env (measure size, feet links, observation and action sizes on
Brax 0.14, QD-score offset); :func:`make_env` builds a :class:`LocomotionEnv`, a thin functional wrapper with
``reset``/``step`` that clips actions to ``[-1, 1]`` and returns the feet contacts of each step.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import jax
import jax.numpy as jnp

from lightning_pdiff.archive.archive import ENV_SHAPES, QD_OFFSETS_PER_STEP, Archive, ArchiveError
from lightning_pdiff.platform import EnvBuildError, check_xla_flags, install_hint

#: Brax pipelines whose state has a ``Contact`` with ``link_idx``/``dist`` that the feet measure can read.
CONTACT_BACKENDS: tuple[str, ...] = ("spring", "generalized", "positional")

#: Backends that build and step but whose contact set is useless for measures.
CONTACTLESS_BACKENDS: tuple[str, ...] = ("positional",)

#: The PPGA/QDax trainable-only backend name: archives from Brax v1 cannot be replayed on current Brax.
BRAX_V1 = "brax-v1"


@dataclasses.dataclass(frozen=True)
class LocomotionEnvSpec:
    """Facts about one feet-contact locomotion env.

    Attributes:
        name: Brax env name.
        feet: Link indices of the feet in the Brax system, one measure per foot.
        foot_names: Link names of the feet (``""`` where the MJCF leaves the link unnamed, e.g. ant).
        obs_dim: Observation size on current Brax.
        action_dim: Action size.
        qd_offset: Per-step QD-score offset (PPGA convention).
    """

    name: str
    feet: tuple[int, ...]
    foot_names: tuple[str, ...]
    obs_dim: int
    action_dim: int
    qd_offset: float

    @property
    def measure_dim(self) -> int:
        """Number of measures: one contact fraction per foot."""
        return len(self.feet)


#: Feet links and their names of each env. Ant's lower legs are unnamed in Brax's MJCF; they are the children of
#: the aux_1..aux_4 hip links.
_FEET: dict[str, tuple[tuple[int, ...], tuple[str, ...]]] = {
    "walker2d": ((3, 6), ("foot", "foot_left")),
    "halfcheetah": ((3, 6), ("bfoot", "ffoot")),
    "hopper": ((3,), ("foot",)),
    "humanoid": ((4, 6), ("right_shin", "left_shin")),
    "ant": ((2, 4, 6, 8), ("", "", "", "")),
}

# Observation and action sizes from the archive package's table (archives are checked against it on read without
# Brax); sizes and link names are checked against brax 0.14.2 by tests/test_envs.py.
ENV_SPECS: dict[str, LocomotionEnvSpec] = {
    name: LocomotionEnvSpec(name, feet, names, ENV_SHAPES[name][0], ENV_SHAPES[name][1], QD_OFFSETS_PER_STEP[name])
    for name, (feet, names) in _FEET.items()
}


def get_env_spec(name: str) -> LocomotionEnvSpec:
    """The :class:`LocomotionEnvSpec` of a registered env.

    Raises:
        KeyError: for an unknown env name (the message lists the known ones).
    """
    try:
        return ENV_SPECS[name]
    except KeyError:
        raise KeyError(f"unknown locomotion env {name!r}; known: {sorted(ENV_SPECS)}") from None


def check_backend(backend: str, allow_contactless: bool = False) -> None:
    """Refuse a backend the feet measure cannot use.

    Args:
        backend: Brax pipeline name.
        allow_contactless: Accept ``positional``, which almost never registers contact (its measures are ~0).

    Raises:
        ValueError: for ``brax-v1``, ``mjx`` or unknown backends, and for ``positional`` unless allowed.
    """
    if backend == BRAX_V1:
        raise ValueError("Brax v1 is not available on current Brax: PPGA archives can be trained on, not replayed")
    if backend not in CONTACT_BACKENDS:
        raise ValueError(
            f"backend {backend!r} is not supported for feet-contact measures; use one of {list(CONTACT_BACKENDS)}"
        )
    if backend in CONTACTLESS_BACKENDS and not allow_contactless:
        raise ValueError(
            f"the {backend!r} backend almost never registers foot contact, so its measures are meaningless; "
            "use 'spring' or 'generalized', or pass allow_contactless=True if you only need returns"
        )


#: Lines that mujoco-mjx prints to stdout on import when its optional GPU backend (warp) is absent.
_EXPECTED_IMPORT_NOISE = ("Failed to import warp:", "Failed to import mujoco_warp:")


def quiet_mjx_import() -> None:
    """Import ``mujoco.mjx.warp`` once with its "Failed to import warp" lines dropped, so that no later import of
    Brax prints them: Brax imports mujoco-mjx, whose optional GPU backend (warp) prints them when it is absent, and
    the spring and generalized pipelines never use it. Anything else it prints passes on, to the stream it was
    printed to. Call it before anything that imports Brax; a second call does nothing.
    """
    import contextlib
    import io
    import sys

    if "mujoco.mjx.warp" in sys.modules:
        return
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            import mujoco.mjx.warp  # noqa: F401
    except Exception:  # noqa: BLE001, S110 - a failing mjx import shows where Brax is imported, with its versions
        pass
    finally:
        for captured, stream in ((out, sys.stdout), (err, sys.stderr)):
            rest = [ln for ln in captured.getvalue().splitlines() if not ln.startswith(_EXPECTED_IMPORT_NOISE)]
            if rest:
                print("\n".join(rest), file=stream)


def import_brax_envs() -> Any:
    """``brax.envs``, imported without mujoco-mjx's "Failed to import warp" lines (:func:`quiet_mjx_import`).
    Every Brax import of this project goes through here or through :func:`quiet_mjx_import`.

    Raises:
        EnvBuildError: brax (or mujoco, jax under it) cannot be imported; the message names the versions.
        XlaFlagsError: ``XLA_FLAGS`` caps XLA at an instruction set it does not know (checked first, before Brax
            or JAX compiles anything).
    """
    check_xla_flags()
    quiet_mjx_import()
    try:
        from brax import envs as brax_envs
    except Exception as e:  # noqa: BLE001 - any import failure here is an install problem
        raise EnvBuildError(install_hint(f"importing brax failed ({type(e).__name__}: {e})")) from e
    return brax_envs


def foot_contact(contact: Any, feet: tuple[int, ...]) -> jax.Array:
    """Which feet touch something, from a Brax contact set.

    Args:
        contact: A ``brax.base.Contact`` (``link_idx``, ``dist``), e.g. from ``brax.contact.get(sys, x)``.
        feet: Link indices of the feet.

    Returns:
        ``(len(feet),)`` bool.
    """
    touching = contact.dist <= 0
    links = contact.link_idx[1]
    return jnp.stack([jnp.any((links == foot) & touching) for foot in feet])


class LocomotionEnv:
    """A Brax locomotion env that clips actions and reports feet contacts.

    Functional like Brax itself: :meth:`reset` and :meth:`step` are pure and can be jitted and vmapped.
    There is no auto-reset: after ``done`` the underlying env keeps stepping, and callers mask those steps.

    Args:
        name: A key of :data:`ENV_SPECS`.
        backend: Brax pipeline (``spring`` by default: fast on CPU and registers contact).
        episode_length: Steps per episode (used by callers; the env itself never truncates).
        allow_contactless: Accept the ``positional`` backend although its measures are meaningless.
        **brax_kwargs: Passed to ``brax.envs.get_environment`` (e.g. reward weights).
    """

    def __init__(
        self,
        name: str,
        backend: str = "spring",
        episode_length: int = 1000,
        allow_contactless: bool = False,
        **brax_kwargs: Any,
    ) -> None:
        check_xla_flags()  # before Brax or JAX starts: XLA would ignore a cap it does not know
        # Imported here so importing this module (e.g. for ENV_SPECS) does not load Brax's physics stack.
        brax_envs = import_brax_envs()

        self.spec = get_env_spec(name)
        check_backend(backend, allow_contactless)
        if episode_length <= 0:
            raise ValueError(f"episode_length must be positive, got {episode_length}")
        self.backend = backend
        self.episode_length = int(episode_length)
        with warnings.catch_warnings():
            # Brax's notice that it is unmaintained, raised on every env build: the project runs on Brax on purpose
            # (docs/getting-started.md, "Installing"), so repeating it in every run and test only hides other warnings.
            warnings.filterwarnings("ignore", message="Brax System, piplines", category=UserWarning)
            try:
                self.brax_env = brax_envs.get_environment(name, backend=backend, **brax_kwargs)
                # Shapes only: Brax's own `observation_size` runs an eager, op-by-op reset (~20 s on CPU).
                self._state_shape = jax.eval_shape(self.brax_env.reset, jax.ShapeDtypeStruct((2,), jnp.uint32))
                self._contact_shape = jax.eval_shape(self.contact, self._state_shape.pipeline_state.x)
            except TypeError:
                raise  # a bad keyword argument of the caller's, not an install problem
            except Exception as e:  # noqa: BLE001 - e.g. mujoco 4.1's MjModel without geom_solmix
                raise EnvBuildError(
                    install_hint(f"brax could not build {name} ({backend}): {type(e).__name__}: {e}")
                ) from e

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def obs_dim(self) -> int:
        return int(self._state_shape.obs.shape[-1])

    @property
    def state_bytes(self) -> int:
        """Bytes of one env state and its contact set (what a ``debug=True`` Brax state holds; the evaluator's chunk
        size is derived from it, so it stays the figure the archives were generated with)."""
        leaves = jax.tree.leaves((self._state_shape, self._contact_shape))
        return int(sum(x.size * x.dtype.itemsize for x in leaves))

    @property
    def action_dim(self) -> int:
        return int(self.brax_env.action_size)

    @property
    def measure_dim(self) -> int:
        return self.spec.measure_dim

    @property
    def dt(self) -> float:
        """Seconds of simulated time per env step."""
        return float(self.brax_env.dt)

    def reset(self, key: jax.Array) -> Any:
        """A fresh Brax ``State`` from a PRNG key."""
        return self.brax_env.reset(key)

    def step(self, state: Any, action: jax.Array) -> tuple[Any, jax.Array]:
        """One step with the action clipped to ``[-1, 1]``.

        Returns:
            The next Brax ``State`` and the ``(measure_dim,)`` bool feet contacts of that state.
        """
        nxt = self.brax_env.step(state, jnp.clip(action, -1.0, 1.0))
        return nxt, foot_contact(self.contact(nxt.pipeline_state.x), self.spec.feet)

    def contact(self, x: Any) -> Any:
        """The contact set of link transforms ``x`` (``brax.contact.get``; what Brax's ``debug=True`` stores)."""
        from brax import contact

        return contact.get(self.brax_env.sys, x)


def make_env(
    name: str, backend: str = "spring", episode_length: int = 1000, allow_contactless: bool = False, **kwargs: Any
) -> LocomotionEnv:
    """Build a :class:`LocomotionEnv` (see its arguments)."""
    return LocomotionEnv(name, backend, episode_length, allow_contactless, **kwargs)


def check_archive_fits(archive: Archive, env_spec: LocomotionEnvSpec) -> None:
    """Check that an archive's policies can be rolled out in an env.

    Args:
        archive: The archive to replay.
        env_spec: The env to replay it in.

    Raises:
        ArchiveError: when the archive was made on Brax v1 (PPGA archives: trainable, not replayable), on another
            env, or its policies' observation/action sizes or measure count differ from the env's.
    """
    where = archive.source or "archive"
    info = archive.env
    if info is not None and info.backend == BRAX_V1:
        raise ArchiveError(
            f"{where}: made on Brax v1 ({info.name}), which current Brax cannot replay (observations differ); "
            "its elites can be used for training but not re-evaluated"
        )
    if info is not None and info.name != env_spec.name:
        raise ArchiveError(f"{where}: made on env {info.name!r}, cannot be evaluated on {env_spec.name!r}")
    problems = []
    if archive.spec.obs_dim != env_spec.obs_dim:
        problems.append(f"observation size {archive.spec.obs_dim} != env's {env_spec.obs_dim}")
    if archive.spec.action_dim != env_spec.action_dim:
        problems.append(f"action size {archive.spec.action_dim} != env's {env_spec.action_dim}")
    if archive.measure_dim != env_spec.measure_dim:
        problems.append(f"{archive.measure_dim} measures != env's {env_spec.measure_dim} feet")
    if problems:
        raise ArchiveError(f"{where}: policies do not fit {env_spec.name}: " + "; ".join(problems))
