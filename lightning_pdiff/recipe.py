"""The distillation recipe as data: its stages, each an ordinary ``pdiff fit`` config with a budget in optimiser steps.

:data:`DEFAULT_RECIPE` is the measured 1000-step recipe (docs/training.md): three VAE stages (the parameter loss,
then the action loss at weight 10 and at weight 100, each starting from the stage before) and the measure LDM on
the last VAE's latents. ``pdiff distill --recipe FILE`` reads another recipe of the same shape from YAML.

A recipe says nothing about the archive: :func:`make_plan` fills in the archive, the run folders and the
checkpoints one stage hands to the next, and turns each stage's step budget into the trainer settings of that
archive. The budgets are optimiser steps, so an archive of 600 elites and one of 2,000 train for the same number of
steps (an epoch of a 2,000-elite archive is more steps than one of a 600-elite archive). The rollout cadence and the
checkpoint cadence, which follow ``rollout.every_n_epochs`` in every fit, are given in steps too and rounded to
whole epochs of that archive. For the shipped 1,235-elite walker2d archive the plan is ``conf/walker2d_1000/``'s
configs, step for step (``tests/test_distill.py`` holds them equal).

A recipe (YAML, or the dict below)::

    name: 1000-step
    seed_everything: 0
    stages:
      - name: vae/1_params             # the run folder, under --out
        trains: the VAE on the parameter loss
        steps: 11700                   # optimiser steps
        rollout_every_steps: 3900      # rollouts and checkpoints, rounded to whole epochs
        inputs:                        # config key -> the stage whose last.ckpt it gets
          {}
        config: {model: ..., data: ..., trainer: ..., checkpoint: ...}   # a `pdiff fit` config, without paths
    reports:                           # reconstruct reports: output folder under --out -> stage
      - {out: report, stage: ldm}
      - {out: report_vae, stage: vae/3_action100, optional: true}
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

#: The 1000-step recipe's VAE checkpoint choice: the best by the whole archive's action error, which ranks
#: checkpoints as the whole archive's coverage does (docs/training.md).
_ACTION_CHECKPOINT = {
    "monitor": "val/action_rel_error",
    "mode": "min",
    "filename": "epoch{epoch:04d}-action_err{val/action_rel_error:.4f}",
}


#: The rollouts during training (TensorBoard's ``rollout/*`` curves; no stage hands on a checkpoint they choose):
#: 2 episodes per policy, the reports' protocol, instead of a fit's 10. At 1000 steps a rollout of the 50 regions
#: then takes about 12 s on one core instead of 37 s (docs/performance.md, "Distilling on two cores").
_ROLLOUT = {"num_episodes": 2}


def _vae_stage(name: str, trains: str, steps: int, extra: dict[str, Any], inputs: dict[str, str]) -> dict[str, Any]:
    return {
        "name": name,
        "trains": trains,
        "steps": steps,
        "rollout_every_steps": 3_900,
        "inputs": inputs,
        "config": {
            "model": {"class_path": "lightning_pdiff.models.vae.VAEModule",
                      "init_args": {"latent_shape": [16, 4, 4], **extra}},
            "data": {"class_path": "lightning_pdiff.data.PolicyDataModule",
                     "init_args": {"batch_size": 32, "val_fraction": 0.0}},
            "trainer": {"gradient_clip_val": 1.0},
            "checkpoint": dict(_ACTION_CHECKPOINT),
            "rollout": dict(_ROLLOUT),
        },
    }


#: The 1000-step recipe of ``conf/walker2d_1000/``, its epochs turned into the optimiser steps they were on the
#: shipped walker2d archive (1,235 elites: 39 steps per epoch at batch 32, 10 at batch 128): stage 1 300 epochs =
#: 11,700 steps, stage 2 100 epochs = 3,900, stage 3 250 epochs = 9,750, the LDM 500 epochs = 5,000; rollouts every
#: 100 VAE epochs = 3,900 steps and every 250 LDM epochs = 2,500 steps.
DEFAULT_RECIPE: dict[str, Any] = {
    "name": "1000-step",
    "seed_everything": 0,
    "stages": [
        _vae_stage("vae/1_params", "the VAE on the parameter loss", 11_700, {}, {}),
        _vae_stage("vae/2_action10", "the VAE with the action loss at weight 10", 3_900,
                   {"functional_weight": 10.0, "lr": 3.0e-4}, {"model.init_args.init_weights": "vae/1_params"}),
        _vae_stage("vae/3_action100", "the VAE with the action loss at weight 100", 9_750,
                   {"functional_weight": 100.0, "lr": 3.0e-4}, {"model.init_args.init_weights": "vae/2_action10"}),
        {
            "name": "ldm",
            "trains": "the measure-conditioned LDM on stage 3's latents",
            "steps": 5_000,
            "rollout_every_steps": 2_500,
            "inputs": {"model.init_args.vae_checkpoint": "vae/3_action100"},
            "config": {
                "model": {"class_path": "lightning_pdiff.models.ldm.LatentDiffusionModule",
                          "init_args": {"conditioning": "measures", "lr": 2.0e-3}},
                "data": {"class_path": "lightning_pdiff.data.LatentDataModule",
                         "init_args": {"batch_size": 128, "val_fraction": 0.0}},
                "rollout": dict(_ROLLOUT),
            },
        },
    ],
    "reports": [
        {"out": "report", "stage": "ldm"},
        {"out": "report_vae", "stage": "vae/3_action100", "optional": True},
    ],
}


class RecipeError(ValueError):
    """A recipe that cannot be planned; the message names the file and the stage."""


@dataclasses.dataclass(frozen=True)
class StagePlan:
    """One stage of a plan: what it trains, for how long on this archive, and its ``pdiff fit`` config.

    Attributes:
        index: 1-based position.
        name: The run folder under the output folder (``vae/1_params``).
        trains: What it trains, in words.
        steps: Optimiser steps (``trainer.max_steps``).
        steps_per_epoch: Optimiser steps of one epoch of this archive.
        epochs: The epochs that hold ``steps`` (the last one may stop part way); ``trainer.max_epochs`` is -1,
            so that ``max_steps`` alone stops the fit.
        rollout_every_epochs: ``rollout.every_n_epochs``: the rollout and checkpoint cadence in this archive's epochs.
        root: ``trainer.default_root_dir``.
        config: The whole ``pdiff fit`` config.
    """

    index: int
    name: str
    trains: str
    steps: int
    steps_per_epoch: int
    epochs: int
    rollout_every_epochs: int
    root: Path
    config: dict[str, Any]

    @property
    def last_checkpoint(self) -> Path:
        """The ``last.ckpt`` the stage writes (and a rerun resumes from)."""
        return self.root / "checkpoints" / "last.ckpt"

    def yaml(self) -> str:
        """The config as a YAML document a user can save and run with ``pdiff fit --config``."""
        return yaml.safe_dump(self.config, sort_keys=False)


def load_recipe(path: str | Path | None) -> dict[str, Any]:
    """:data:`DEFAULT_RECIPE` (``None``) or the recipe in a YAML file, checked (:func:`check_recipe`)."""
    if path is None:
        return copy.deepcopy(DEFAULT_RECIPE)
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise RecipeError(f"{path}: cannot be read ({e.strerror or e}) (pass an existing recipe YAML)") from e
    try:
        recipe = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise RecipeError(f"{path}: not YAML ({str(e).splitlines()[0]}) (fix the file)") from e
    check_recipe(recipe, str(path))
    # YAML aliases (`trainer: *trainer`) load as one object in several places: each stage gets its own copy, so that
    # changing one stage changes no other.
    return json.loads(json.dumps(recipe))


def _require(cond: bool, source: str, problem: str) -> None:
    if not cond:
        raise RecipeError(f"{source}: {problem} (see lightning_pdiff/recipe.py for a recipe's layout)")


def check_recipe(recipe: Any, source: str = "recipe") -> None:
    """Refuse a recipe :func:`make_plan` cannot plan, naming the stage and the key."""
    _require(isinstance(recipe, Mapping) and isinstance(recipe.get("stages"), list) and recipe["stages"], source,
             "needs a non-empty list `stages`")
    names: list[str] = []
    for i, stage in enumerate(recipe["stages"], 1):
        _require(isinstance(stage, Mapping), source, f"stage {i} is not a mapping")
        name = stage.get("name")
        where = f"stage {i} ({name})" if name else f"stage {i}"
        _require(isinstance(name, str) and name and not Path(name).is_absolute() and ".." not in Path(name).parts,
                 source, f"{where}: `name` must be a relative folder name such as vae/1_params")
        _require(name not in names, source, f"{where}: the name is used twice")
        for key in ("steps", "rollout_every_steps"):
            value = stage.get(key)
            _require(isinstance(value, int) and not isinstance(value, bool) and value > 0, source,
                     f"{where}: `{key}` must be a positive number of optimiser steps")
        config = stage.get("config")
        _require(isinstance(config, Mapping), source, f"{where}: `config` must be a pdiff fit config")
        for section in ("model", "data"):
            _require(isinstance(config.get(section), Mapping) and "class_path" in config[section], source,
                     f"{where}: config.{section} needs a class_path")
        batch = (config["data"].get("init_args") or {}).get("batch_size")
        _require(isinstance(batch, int) and batch > 0, source,
                 f"{where}: config.data.init_args.batch_size must be given (a positive number: it turns the step "
                 "budget into epochs)")
        for key in ("max_epochs", "max_steps", "default_root_dir"):
            _require(key not in (config.get("trainer") or {}), source,
                     f"{where}: config.trainer.{key} is set by the plan (give `steps`, not epochs)")
        _require("archive_path" not in (config["data"].get("init_args") or {}), source,
                 f"{where}: config.data.init_args.archive_path is set by the plan")
        _require("every_n_epochs" not in (config.get("rollout") or {}), source,
                 f"{where}: config.rollout.every_n_epochs is set by the plan (give `rollout_every_steps`)")
        inputs = stage.get("inputs") or {}
        _require(isinstance(inputs, Mapping), source, f"{where}: `inputs` must map config keys to stage names")
        for key, before in inputs.items():
            _require(before in names, source, f"{where}: input {key} names {before!r}, not a stage before it")
        names.append(name)
    for report in recipe.get("reports") or []:
        _require(isinstance(report, Mapping) and report.get("stage") in names and isinstance(report.get("out"), str),
                 source, f"report {report!r} needs `out` (a folder) and `stage` (one of {', '.join(names)})")


def steps_per_epoch(num_elites: int, batch_size: int, val_fraction: float = 0.0,
                    limit_train_batches: int | float | None = None) -> int:
    """Optimiser steps of one epoch: the training split's batches, as
    :class:`~lightning_pdiff.data.datamodules.ArchiveDataModule` splits and batches the archive (no batch dropped)."""
    n_val = max(1, math.ceil(num_elites * val_fraction)) if val_fraction > 0 else 0
    batches = max(1, math.ceil((num_elites - n_val) / batch_size))
    if isinstance(limit_train_batches, int) and not isinstance(limit_train_batches, bool):
        batches = min(batches, limit_train_batches)
    return batches


def _set(config: dict[str, Any], dotted: str, value: Any) -> None:
    node = config
    *parents, last = dotted.split(".")
    for key in parents:
        node = node.setdefault(key, {})
    node[last] = value


def make_plan(recipe: Mapping[str, Any], archive_path: str | Path, num_elites: int, out: str | Path) -> list[StagePlan]:
    """The recipe's stages for an archive of ``num_elites`` elites, their run folders under ``out``.

    Each stage trains ``steps`` optimiser steps whatever the archive's size (``trainer.max_steps``, with no bound on
    epochs), with rollouts and checkpoints every ``rollout_every_steps`` steps rounded to whole
    epochs (at least one, at most the stage's epochs).
    """
    check_recipe(recipe)
    out = Path(out)
    roots = {stage["name"]: out / stage["name"] for stage in recipe["stages"]}
    plans: list[StagePlan] = []
    for i, stage in enumerate(recipe["stages"], 1):
        config: dict[str, Any] = {}
        if "seed_everything" in recipe:
            config["seed_everything"] = recipe["seed_everything"]
        config.update(copy.deepcopy(dict(stage["config"])))
        data_args = config["data"].setdefault("init_args", {})
        trainer = config.setdefault("trainer", {})
        per_epoch = steps_per_epoch(num_elites, data_args["batch_size"], data_args.get("val_fraction", 0.1),
                                    trainer.get("limit_train_batches"))
        epochs = math.ceil(stage["steps"] / per_epoch)
        every = min(epochs, max(1, round(stage["rollout_every_steps"] / per_epoch)))
        data_args["archive_path"] = str(archive_path)
        for key, before in (stage.get("inputs") or {}).items():
            _set(config, key, str(roots[before] / "checkpoints" / "last.ckpt"))
        # max_steps alone stops the fit: a fit resumed from a last.ckpt written at a validation's end (the rollout
        # cadence) can count one epoch more than it trained (Lightning 2.6), and a bound on epochs would then end it
        # one epoch short.
        trainer.update({"max_steps": stage["steps"], "max_epochs": -1,
                        "default_root_dir": str(roots[stage["name"]])})
        config.setdefault("rollout", {})["every_n_epochs"] = every
        plans.append(StagePlan(i, stage["name"], stage.get("trains") or stage["name"], stage["steps"], per_epoch,
                               epochs, every, roots[stage["name"]], config))
    return plans
