"""lightning_pdiff: distil a Quality-Diversity archive of policies into one generative model."""

import os as _os

# JAX (the Brax rollouts) shares the process, and often the GPU, with torch. By default it would take 75% of
# the GPU's memory when first imported, which can happen in any submodule (envs, evaluation), so the setting
# must be made here, before any of them. A user's own value wins.
_os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

__version__ = "0.1.0"


class _CallbacksFinder:
    """Finds the callbacks package where the import system alone would not.

    * ``lightning_pdiff.callbacks`` in a source tree used without installing it (the repository root on
      ``sys.path``, as on a machine with no editable install): it is the top-level folder ``callbacks/``, which
      pyproject's ``package-dir`` maps into the package only when installed.
    * ``callbacks``, its old top-level name (configs may still say ``class_path: callbacks.RolloutEvaluation``):
      an alias with a DeprecationWarning (``callbacks/__init__.py``).

    Asked right after the path finders: a real package named ``callbacks`` on ``sys.path`` still wins, and the
    source tree's folder wins over an editable install of another checkout.
    """

    def __init__(self, source_folder: str | None) -> None:
        self.source_folder = source_folder

    def find_spec(self, fullname: str, path=None, target=None):
        if fullname not in ("callbacks", f"{__name__}.callbacks"):  # asked about every module not found before
            return None
        from importlib.util import find_spec, spec_from_file_location

        if fullname == f"{__name__}.callbacks" and self.source_folder is not None:
            init = _os.path.join(self.source_folder, "__init__.py")
            return spec_from_file_location(fullname, init, submodule_search_locations=[self.source_folder])
        if fullname == "callbacks":
            spec = find_spec(f"{__name__}.callbacks")
            if spec is not None and spec.origin is not None:
                return spec_from_file_location(fullname, spec.origin, submodule_search_locations=[])
        return None


def _install_callbacks_finder() -> None:
    import sys

    if any(type(f).__name__ == _CallbacksFinder.__name__ for f in sys.meta_path):
        return
    here = _os.path.dirname(_os.path.abspath(__file__))
    root = _os.path.dirname(here)
    folder = _os.path.join(root, "callbacks")
    source_tree = (not _os.path.isdir(_os.path.join(here, "callbacks"))
                   and _os.path.isfile(_os.path.join(root, "pyproject.toml"))
                   and _os.path.isfile(_os.path.join(folder, "__init__.py")))
    from importlib.machinery import PathFinder

    after = max((i + 1 for i, f in enumerate(sys.meta_path) if f is PathFinder), default=len(sys.meta_path))
    sys.meta_path.insert(after, _CallbacksFinder(folder if source_tree else None))


_install_callbacks_finder()


def __getattr__(name: str):
    """``lightning_pdiff.load_policy``, imported on first use so ``import lightning_pdiff`` stays light."""
    if name == "load_policy":
        from lightning_pdiff.deploy import load_policy

        return load_policy
    raise AttributeError(f"module 'lightning_pdiff' has no attribute {name!r}")
