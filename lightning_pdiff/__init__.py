"""lightning_pdiff: distil a Quality-Diversity archive of policies into one generative model."""

import os as _os

# JAX (the Brax rollouts) shares the process, and often the GPU, with torch. By default it would take 75% of
# the GPU's memory when first imported, which can happen in any submodule (envs, evaluation), so the setting
# must be made here, before any of them. A user's own value wins.
_os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

__version__ = "0.1.0"


def __getattr__(name: str):
    """``lightning_pdiff.load_policy``, imported on first use so ``import lightning_pdiff`` stays light."""
    if name == "load_policy":
        from lightning_pdiff.deploy import load_policy

        return load_policy
    raise AttributeError(f"module 'lightning_pdiff' has no attribute {name!r}")
