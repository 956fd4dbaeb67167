"""Every shipped config parses through the real CLI (``pdiff fit --config ... --print_config``), alone and with
each trainer preset, without instantiating anything: no archive is read and no VAE checkpoint is needed."""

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
TINY = REPO / "tests" / "conf" / "vae_tiny.yaml"

# build_cli(args) under pytest also sees pytest's own sys.argv: Lightning warns about having both.
pytestmark = pytest.mark.filterwarnings("ignore:LightningCLI's args parameter")


def print_config(*args: str) -> tuple[int, str]:
    """``pdiff fit ARGS --print_config`` in process: (exit code, printed YAML)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exc:
        build_cli(["fit", *args, "--print_config"])
    return exc.value.code or 0, out.getvalue()


def test_the_shipped_tree_is_complete():
    envs = {"ant", "halfcheetah", "hopper", "humanoid", "walker2d"}
    names = {p.relative_to(CONF).as_posix() for p in MODEL_CONFIGS}
    assert names == {f"{e}/{k}.yaml" for e in envs for k in ("vae", "ldm", "ldm_text")} | {
        "quickstart/vae.yaml", "quickstart/ldm.yaml",
        # the CPU-hour runs of the README's fidelity table
        "walker2d/vae_cpu.yaml", "walker2d/ldm_cpu.yaml", "walker2d/ldm_cpu_fourier.yaml",
    } | {f"paper/{e}/{k}.yaml" for e in envs for k in ("vae", "ldm")}  # the research code's networks
    assert [p.stem for p in PRESETS] == ["cpu", "ddp", "gpu"]


@pytest.mark.parametrize("path", MODEL_CONFIGS, ids=lambda p: p.relative_to(CONF).as_posix())
def test_last_ckpt_is_the_latest_epoch_not_the_best(path):
    # Lightning 2.6 writes a callback's last.ckpt only when that callback saves a checkpoint; a monitored one saves
    # only on improvement, so its last.ckpt would be its best epoch and `--ckpt_path last` would resume from there.
    callbacks = yaml.safe_load(path.read_text())["trainer"]["callbacks"]
    checkpoints = [c["init_args"] for c in callbacks if c["class_path"].endswith("ModelCheckpoint")]
    writers = [c for c in checkpoints if c.get("save_last")]
    assert len(writers) == 1 and writers[0].get("monitor") is None
    assert writers[0].get("save_top_k", 1) != 0


@pytest.mark.parametrize("preset", [None, *PRESETS], ids=lambda p: "alone" if p is None else p.stem)
@pytest.mark.parametrize("config", MODEL_CONFIGS, ids=lambda p: p.relative_to(CONF).as_posix())
def test_config_parses_without_instantiating(config: Path, preset: Path | None, tmp_path, monkeypatch):
    # A scratch working directory: relative paths in the configs (VAE checkpoints, archives) point at nothing.
    monkeypatch.chdir(tmp_path)
    args = ["--config", str(config)] + (["--config", str(preset)] if preset else [])
    code, printed = print_config(*args)
    assert code == 0
    assert "${" not in printed, "omegaconf interpolation left unresolved"
    cfg = yaml.safe_load(printed)
    assert cfg["model"]["class_path"].startswith("lightning_pdiff.models.")
    assert cfg["data"]["class_path"].startswith("lightning_pdiff.data.")
    if preset is not None:
        for key, value in yaml.safe_load(preset.read_text())["trainer"].items():
            assert cfg["trainer"][key] == value, f"{preset.name} did not set trainer.{key}"
    rollout = next(c["init_args"] for c in cfg["trainer"]["callbacks"] if c["class_path"].endswith("Evaluation"))
    checkpoints = [c["init_args"] for c in cfg["trainer"]["callbacks"] if c["class_path"].endswith("ModelCheckpoint")]
    # The checkpoints follow the rollout cadence: one monitors a rollout metric (the best epoch), one keeps the latest.
    assert [c["every_n_epochs"] for c in checkpoints] == [rollout["every_n_epochs"]] * 2
    assert checkpoints[0]["monitor"].startswith("rollout/") and checkpoints[1]["monitor"] is None
    if "ldm" in config.stem:
        vae = cfg["model"]["init_args"]["vae_checkpoint"]
        assert vae.endswith("last.ckpt") and not Path(vae).exists()


def test_tiny_test_config_parses(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, printed = print_config("--config", str(TINY), "--data.init_args.archive_path", "missing.safetensors")
    assert code == 0
    cfg = yaml.safe_load(printed)
    assert cfg["data"]["init_args"]["archive_path"] == "missing.safetensors"
    assert cfg["trainer"]["callbacks"][1]["init_args"]["every_n_epochs"] == 1


def test_a_misspelt_argument_is_refused(tmp_path, monkeypatch, capsys):
    """The check above is real: the parser validates every key against the classes' signatures."""
    monkeypatch.chdir(tmp_path)
    bad = tmp_path / "bad.yaml"
    bad.write_text((CONF / "walker2d" / "vae.yaml").read_text().replace("ghn_hidden:", "ghn_hiden:"))
    code, _ = print_config("--config", str(bad))
    assert code != 0
    assert "ghn_hiden" in capsys.readouterr().err
