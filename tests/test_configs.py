"""Every shipped config parses through the real CLI (``pdiff fit --config ... --print_config``), alone and with
each trainer preset, without instantiating anything: no archive is read and no VAE checkpoint is needed. The
per-env configs print the measured recipe, and the shared callbacks come from the CLI, not from copies."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import pytest
import yaml

from lightning_pdiff.cli.lightning import build_cli

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
PRESETS = sorted((CONF / "trainer").glob("*.yaml"))
MODEL_CONFIGS = sorted(p for p in CONF.rglob("*.yaml") if p.parent.name != "trainer")
ENVS = ("ant", "halfcheetah", "hopper", "humanoid", "walker2d")
TINY = REPO / "tests" / "conf" / "vae_tiny.yaml"

#: The measured recipe of the 250-step archive (docs/training.md, "The module defaults"; figures in docs/results.md).
RECIPE = {
    "vae": {
        "model": {"latent_shape": [4, 4, 4], "ghn_hidden": 32, "normalize": True, "kl_coef": 1e-6,
                  "functional_weight": 0.0, "lr": 1e-3, "lr_schedule": "cosine", "lr_final_fraction": 0.01},
        "data": {"batch_size": 32, "val_fraction": 0.0},
        "trainer": {"max_epochs": 1000, "gradient_clip_val": 1.0, "log_every_n_steps": 10},
        "rollout": {"every_n_epochs": 50, "n_regions": 50, "num_episodes": 10},
        "checkpoint": {"monitor": "rollout/reward_ratio", "mode": "max"},
    },
    "ldm": {
        "model": {"conditioning": "measures", "condition_embedding": True, "measure_fourier_features": 64,
                  "measure_fourier_scale": 10.0, "model_channels": 64, "channel_mult": [1, 2, 4], "num_res_blocks": 1,
                  "num_heads": 4, "d_cond": 256, "num_train_steps": 600, "beta_schedule": "cosine",
                  "prediction_type": "sample", "cond_dropout": 0.1, "lr": 1e-3, "lr_schedule": "cosine",
                  "lr_final_fraction": 0.01, "sampler": "dpm_solver", "num_sampling_steps": 5, "eta": 0.0,
                  "guidance_scale": 1.0},
        "data": {"batch_size": 32, "val_fraction": 0.0},
        "trainer": {"max_epochs": 1000, "log_every_n_steps": 10},
        "rollout": {"every_n_epochs": 250, "n_regions": 50, "num_episodes": 10},
        "checkpoint": {"monitor": "rollout/mean_error_in_measure", "mode": "min"},
    },
}

# build_cli(args) under pytest also sees pytest's own sys.argv: Lightning warns about having both.
pytestmark = pytest.mark.filterwarnings("ignore:LightningCLI's args parameter")


def print_config(*args: str) -> tuple[int, str]:
    """``pdiff fit ARGS --print_config`` in process: (exit code, printed YAML)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exc:
        build_cli(["fit", *args, "--print_config"])
    return exc.value.code or 0, out.getvalue()


def printed(*args: str) -> dict:
    code, text = print_config(*args)
    assert code == 0
    assert "${" not in text, "omegaconf interpolation left unresolved"
    return yaml.safe_load(text)


def test_the_shipped_tree_is_complete():
    names = {p.relative_to(CONF).as_posix() for p in MODEL_CONFIGS}
    assert names == {f"{e}/{k}.yaml" for e in ENVS for k in ("vae", "ldm", "ldm_text")} | {
        "quickstart/vae.yaml", "quickstart/ldm.yaml",
        "walker2d_1000/vae.yaml", "walker2d_1000/vae_action.yaml", "walker2d_1000/vae_action100.yaml",  # 3 stages
        "walker2d_1000/ldm.yaml", "walker2d_1000/ldm_text.yaml",
    } | {
        f"paper/{e}/{k}.yaml" for e in ENVS for k in ("vae", "ldm")  # the paper's settings and networks
    }
    assert [p.stem for p in PRESETS] == ["cpu", "ddp", "gpu"]


@pytest.mark.parametrize("path", MODEL_CONFIGS, ids=lambda p: p.relative_to(CONF).as_posix())
def test_no_config_copies_the_shared_callbacks(path):
    """Rollouts, checkpoints and the logger come from the CLI (lightning_pdiff/cli/lightning.py), once."""
    trainer = yaml.safe_load(path.read_text())["trainer"]
    assert "logger" not in trainer
    assert not [c for c in trainer.get("callbacks") or [] if c["class_path"].endswith(("Evaluation", "ModelCheckpoint"))]


@pytest.mark.parametrize("kind", ["vae", "ldm", "ldm_text"])
def test_the_envs_differ_only_in_their_names(kind, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    walker = printed("--config", str(CONF / "walker2d" / f"{kind}.yaml"))
    for env in ENVS:
        cfg = printed("--config", str(CONF / env / f"{kind}.yaml"))
        text = yaml.safe_dump(cfg).replace(f"data/{env}.safetensors", "data/walker2d_me_25x25.safetensors")
        assert yaml.safe_load(text.replace(f"data/{env}_labels", "data/walker2d_labels").replace(
            f"runs/{env}/", "runs/walker2d/")) == walker, env


@pytest.mark.parametrize("env", ENVS)
@pytest.mark.parametrize("kind", ["vae", "ldm"])
def test_print_config_shows_the_measured_recipe(env, kind, tmp_path, monkeypatch):
    """``pdiff fit --config conf/<env>/{vae,ldm}.yaml --print_config``: the measured recipe, for every env."""
    monkeypatch.chdir(tmp_path)
    cfg = printed("--config", str(CONF / env / f"{kind}.yaml"))
    recipe = RECIPE[kind]
    for section in ("data", "model"):
        args = cfg[section]["init_args"]
        assert {k: args[k] for k in recipe[section]} == recipe[section], section
    for section in ("trainer", "rollout", "checkpoint"):
        assert {k: cfg[section][k] for k in recipe[section]} == recipe[section], section
    assert cfg["trainer"]["default_root_dir"] == f"runs/{env}/{kind}"
    if kind == "ldm":
        assert cfg["model"]["init_args"]["vae_checkpoint"] == f"runs/{env}/vae/checkpoints/last.ckpt"


@pytest.mark.parametrize("preset", [None, *PRESETS], ids=lambda p: "alone" if p is None else p.stem)
@pytest.mark.parametrize("config", MODEL_CONFIGS, ids=lambda p: p.relative_to(CONF).as_posix())
def test_config_parses_without_instantiating(config: Path, preset: Path | None, tmp_path, monkeypatch):
    # A scratch working directory: relative paths in the configs (VAE checkpoints, archives) point at nothing.
    monkeypatch.chdir(tmp_path)
    cfg = printed("--config", str(config), *(["--config", str(preset)] if preset else []))
    assert cfg["model"]["class_path"].startswith("lightning_pdiff.models.")
    assert cfg["data"]["class_path"].startswith("lightning_pdiff.data.")
    if preset is not None:
        for key, value in yaml.safe_load(preset.read_text())["trainer"].items():
            assert cfg["trainer"][key] == value, f"{preset.name} did not set trainer.{key}"
    # Its own run folder, and the best checkpoint by a rollout metric (or the whole archive's action error, which
    # the VAEs log every epoch), named with its value.
    assert cfg["trainer"]["default_root_dir"].startswith("runs/")
    monitor = cfg["checkpoint"]["monitor"]
    assert monitor.startswith("rollout/") or (monitor == "val/action_rel_error" and "vae" in config.stem)
    assert "{" + monitor in cfg["checkpoint"]["filename"]
    assert cfg["last_checkpoint"]["monitor"] is None and cfg["last_checkpoint"]["save_last"]
    if "ldm" in config.stem:
        vae = cfg["model"]["init_args"]["vae_checkpoint"]
        assert vae.endswith("last.ckpt") and not Path(vae).exists()


def test_the_1000_step_configs_keep_the_paths_their_runs_use(tmp_path, monkeypatch):
    """conf/walker2d_1000/ is how the published 1000-step rows were trained (`pdiff distill` runs the same stages,
    tests/test_distill.py holds them equal)."""
    recipe = "walker2d_1000"
    monkeypatch.chdir(tmp_path)
    kinds = [p.stem for p in sorted((CONF / recipe).glob("*.yaml"))]
    assert {"vae", "vae_action", "vae_action100", "ldm"} <= set(kinds)
    for kind in kinds:
        cfg = printed("--config", str(CONF / recipe / f"{kind}.yaml"))
        assert cfg["trainer"]["default_root_dir"] == f"runs/{recipe}/{kind}"  # -> .../checkpoints/last.ckpt
        args = cfg["model"]["init_args"]
        previous = {"vae_action": "vae", "vae_action100": "vae_action"}
        if kind in previous:  # stages 2 and 3 start from the stage before, with the action loss
            assert args["init_weights"] == f"runs/{recipe}/{previous[kind]}/checkpoints/last.ckpt"
            assert args["functional_weight"] > 0 and args["latent_shape"] == [16, 4, 4]
        elif kind.startswith("ldm"):  # the LDMs encode with stage 3's VAE
            assert args["vae_checkpoint"] == f"runs/{recipe}/vae_action100/checkpoints/last.ckpt"
        if kind.startswith("vae"):
            assert cfg["checkpoint"]["monitor"] == "val/action_rel_error" and cfg["checkpoint"]["mode"] == "min"


@pytest.fixture(scope="module")
def tiny_archive(tmp_path_factory) -> Path:
    from lightning_pdiff.archive import PolicySpec, save_archive
    from lightning_pdiff.testing.fixtures import make_archive

    archive = make_archive(30, PolicySpec(17, 6, (16, 16)), grid_dims=(10, 10), seed=0, episode_length=50)
    return save_archive(archive, tmp_path_factory.mktemp("archive") / "walker2d_tiny.safetensors")


def test_the_run_folder_holds_the_checkpoints_and_logs(tiny_archive, tmp_path, monkeypatch):
    """Built (not run) from the tiny config: where a fit writes, and what it checkpoints when."""
    from lightning.pytorch.callbacks import ModelCheckpoint

    from lightning_pdiff.callbacks import RolloutEvaluation

    monkeypatch.chdir(tmp_path)
    cli = build_cli(["--config", str(TINY), f"--data.init_args.archive_path={tiny_archive}",
                     "--trainer.default_root_dir=runs/x/vae", "--rollout.every_n_epochs=3"], run=False)
    trainer = cli.trainer
    [rollout] = [cb for cb in trainer.callbacks if isinstance(cb, RolloutEvaluation)]
    best, latest = [cb for cb in trainer.callbacks if isinstance(cb, ModelCheckpoint)]
    assert rollout.every_n_epochs == 3
    # Validation runs only on those epochs too: with val_fraction 0 it is a pass over the whole archive, a quarter
    # of a 1000-step recipe's time when it ran every epoch.
    assert trainer.check_val_every_n_epoch == 3
    for cb in (best, latest):
        assert Path(cb.dirpath) == tmp_path / "runs" / "x" / "vae" / "checkpoints"
        assert cb._every_n_epochs == 3  # at the rollout cadence: the monitored metric exists on those epochs
    # last.ckpt is the latest epoch: Lightning writes it only from a callback that saves, and a monitored one saves
    # only on improvement.
    assert (best.monitor, best.mode, best.save_last) == ("rollout/reward_ratio", "max", False)
    assert latest.monitor is None and latest.save_last and latest.save_top_k == 1
    assert Path(trainer.logger.log_dir) == Path("runs/x/vae/version_0")
    # Data -> model links the model takes are among its hyperparameters (checkpoints re-feed them); others are not.
    assert (cli.model.hparams["obs_dim"], cli.model.hparams["action_dim"]) == (17, 6)
    assert "measure_dim" not in cli.model.hparams


def test_the_logged_hyperparameters_are_the_models_own(tiny_archive, tmp_path, monkeypatch):
    """TensorBoard's hparams.yaml is the model's ``hparams_initial`` (a copy Lightning takes in
    save_hyperparameters, before the CLI drops the links a model has no argument for): a VAE has no measure_dim."""
    monkeypatch.chdir(tmp_path)
    cli = build_cli(["--config", str(TINY), f"--data.init_args.archive_path={tiny_archive}"], run=False)
    logged = cli.model.hparams_initial
    assert logged["obs_dim"] == 17 and "measure_dim" not in logged
    assert dict(logged) == dict(cli.model.hparams)  # what the checkpoint records


def test_the_usual_trainer_switches_turn_the_shared_parts_off(tiny_archive, tmp_path, monkeypatch):
    """``--trainer.enable_checkpointing=false`` writes no checkpoint, ``--trainer.logger=false`` logs nothing (and so
    drops the learning-rate monitor, which Lightning refuses without a logger); the rollouts stay."""
    from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint

    from lightning_pdiff.callbacks import RolloutEvaluation

    monkeypatch.chdir(tmp_path)
    cli = build_cli(["--config", str(TINY), f"--data.init_args.archive_path={tiny_archive}",
                     "--trainer.enable_checkpointing=false", "--trainer.logger=false"], run=False)
    kinds = {type(cb) for cb in cli.trainer.callbacks}
    assert RolloutEvaluation in kinds and ModelCheckpoint not in kinds and LearningRateMonitor not in kinds
    assert cli.config.trainer.enable_checkpointing is False  # as given, in the config the run saves


def test_tiny_test_config_parses(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = printed("--config", str(TINY), "--data.init_args.archive_path", "missing.safetensors")
    assert cfg["data"]["init_args"]["archive_path"] == "missing.safetensors"
    assert cfg["rollout"]["every_n_epochs"] == 1


def test_a_misspelt_argument_is_refused(tmp_path, monkeypatch, capsys):
    """The check above is real: the parser validates every key against the classes' signatures."""
    monkeypatch.chdir(tmp_path)
    bad = tmp_path / "bad.yaml"
    bad.write_text((CONF / "quickstart" / "vae.yaml").read_text().replace("ghn_hidden:", "ghn_hiden:"))
    code, _ = print_config("--config", str(bad))
    assert code != 0
    assert "ghn_hiden" in capsys.readouterr().err
    bad.write_text((CONF / "walker2d" / "ldm.yaml").read_text().replace("every_n_epochs:", "every_n_epoch:"))
    code, _ = print_config("--config", str(bad))
    assert code != 0
    assert "every_n_epoch" in capsys.readouterr().err
