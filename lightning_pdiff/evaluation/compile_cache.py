"""Where JAX's persistent compilation cache lives, and whether it can be used (no JAX import, so that
``pdiff doctor`` checks it in a moment).

The folder is ``$PDIFF_JAX_CACHE`` if set (``0`` turns the cache off), else
``$XDG_CACHE_HOME/lightning_pdiff/jax`` (``~/.cache/lightning_pdiff/jax`` when XDG is unset).
:func:`lightning_pdiff.evaluation.evaluator.setup_compilation_cache` turns it on; a folder that cannot be created
or written is skipped there with one warning, since the cache only saves compile time.
"""

from __future__ import annotations

import os
from pathlib import Path

from lightning_pdiff.archive.files import folder_problem

#: Env var naming the persistent compilation cache folder; ``0`` disables the cache.
CACHE_ENV_VAR = "PDIFF_JAX_CACHE"

#: How to choose another folder, or none.
ADVICE = (f"choose another folder with {CACHE_ENV_VAR}=DIR or XDG_CACHE_HOME=DIR, or turn the cache off with "
          f"{CACHE_ENV_VAR}=0")


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/lightning_pdiff/jax`` (``~/.cache/lightning_pdiff/jax`` when XDG is unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "lightning_pdiff" / "jax"


def chosen_cache_dir() -> Path | None:
    """The compile cache folder the environment asks for, ``None`` when it is turned off.

    Raises:
        ValueError: ``$PDIFF_JAX_CACHE`` names an existing file that is not a folder.
    """
    choice = os.environ.get(CACHE_ENV_VAR)
    if choice == "0":
        return None
    if choice:
        path = Path(choice)
        if path.exists() and not path.is_dir():
            raise ValueError(f"{CACHE_ENV_VAR}={choice}: a file, not a folder (name a folder for the JAX compile "
                             f"cache, or {CACHE_ENV_VAR}=0 to turn it off)")
        return path
    return default_cache_dir()


def cache_problem(path: Path, create: bool = True) -> str | None:
    """``None`` if the compile cache can live in ``path``, else the one-line warning that names it and says
    what to do (``create``: make the folder, as the cache's set-up does)."""
    problem = folder_problem(path, create=create)
    if problem is None:
        return None
    why = problem.strerror or str(problem)
    return f"JAX compile cache {path}: cannot write it ({why}); compiling without it ({ADVICE})"
