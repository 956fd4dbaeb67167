"""Constructor arguments from a checkpoint's recorded hyperparameters, across changes of the defaults."""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any


def checkpoint_arguments(cls: type, hparams: Mapping[str, Any], older_defaults: Mapping[str, Any]) -> dict[str, Any]:
    """The arguments of ``cls`` that ``hparams`` records (without e.g. LightningCLI's private ``_instantiator``),
    plus, for every argument of ``older_defaults`` the checkpoint predates, the default it was trained with rather
    than today's."""
    accepted = inspect.signature(cls.__init__).parameters
    recorded = {k: v for k, v in hparams.items() if k in accepted and k != "self"}
    return {**{k: v for k, v in older_defaults.items() if k not in recorded}, **recorded}
