"""Feet-contact locomotion environments on Brax."""

from lightning_pdiff.envs.locomotion import (
    ENV_SPECS,
    LocomotionEnv,
    LocomotionEnvSpec,
    check_archive_fits,
    check_backend,
    foot_contact,
    get_env_spec,
    make_env,
)

__all__ = [
    "ENV_SPECS",
    "LocomotionEnv",
    "LocomotionEnvSpec",
    "check_archive_fits",
    "check_backend",
    "foot_contact",
    "get_env_spec",
    "make_env",
]
