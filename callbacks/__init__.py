"""Lightning callbacks of lightning_pdiff: ``from lightning_pdiff.callbacks import RolloutEvaluation``.

The source is the top-level folder ``callbacks/`` of the repository, installed as ``lightning_pdiff.callbacks``
(pyproject's ``package-dir``); nothing named ``callbacks`` is installed. The old name still imports, with a
DeprecationWarning, once ``lightning_pdiff`` is imported (its finder, which ``pdiff`` and old configs rely on) or
where this folder is on ``sys.path`` (the repository root as the working folder): ``callbacks`` and its submodules
become aliases of ``lightning_pdiff.callbacks``'s, so no class exists twice.
"""

if __name__ == "callbacks":  # the old top-level name
    import importlib as _importlib
    import pkgutil as _pkgutil
    import sys as _sys
    import warnings as _warnings

    _warnings.warn(
        "the package `callbacks` is now `lightning_pdiff.callbacks` (configs: class_path: "
        "lightning_pdiff.callbacks.RolloutEvaluation); the old name will go",
        DeprecationWarning,
        stacklevel=2,
    )
    _package = _importlib.import_module("lightning_pdiff.callbacks")
    for _module in _pkgutil.iter_modules(_package.__path__):
        _sys.modules[f"callbacks.{_module.name}"] = _importlib.import_module(f"{_package.__name__}.{_module.name}")
    _sys.modules[__name__] = _package
else:
    from .rollout import RolloutEvaluation, RolloutPolicySource, elite_batch

    __all__ = ["RolloutEvaluation", "RolloutPolicySource", "elite_batch"]
