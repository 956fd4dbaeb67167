"""Feet-contact locomotion environments on Brax."""

from lightning_pdiff.envs.locomotion import (
    ENV_SPECS,
    EnvBuildError,
    LocomotionEnv,
    LocomotionEnvSpec,
    check_archive_fits,
    check_backend,
    foot_contact,
    get_env_spec,
    import_brax_envs,
    make_env,
    quiet_mjx_import,
)

__all__ = [
    "ENV_SPECS",
    "EnvBuildError",
    "LocomotionEnv",
    "LocomotionEnvSpec",
    "check_archive_fits",
    "check_backend",
    "foot_contact",
    "get_env_spec",
    "import_brax_envs",
    "make_env",
    "quiet_mjx_import",
]
