"""The env a model, an archive or XLA is told about is checked before anything is rolled out (issue 37).

* A checkpoint trained on one env meets an archive (or ``--env``) of another with the same shapes (walker2d and
  halfcheetah: 17 observations, 6 actions, 2 measures): every command that takes both refuses in one line, exit 2,
  naming both files and both envs, before any env is built; ``--allow-env-mismatch`` goes on with a warning.
* ``--episode-length`` 0 or negative is refused by every command that has the option.
* ``XLA_FLAGS=--xla_cpu_max_isa=<value XLA does not know>`` is refused before Brax or JAX starts.

The commands run in process (``lightning_pdiff.cli.main.main``) on the tiny models of ``conftest.tiny_models``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from conftest import EVAL_ROLLOUT_ARGS
from test_bad_input import error_line

from lightning_pdiff.archive import load_archive, save_archive
from lightning_pdiff.cli.main import main
from lightning_pdiff.envs import locomotion
from lightning_pdiff.platform import (
    XLA_MAX_ISA_AARCH64,
    XLA_MAX_ISA_X86,
    XlaFlagsError,
    accepted_max_isa,
    check_xla_flags,
)


@pytest.fixture
def no_env_builds(monkeypatch):
    """Fail the test if anything builds a Brax env (and so would compile a rollout)."""
    def refuse():
        raise AssertionError("a Brax env was built")

    monkeypatch.setattr(locomotion, "import_brax_envs", refuse)


def relabelled(src: Path, dst: Path, env: str) -> Path:
    """A copy of the archive ``src`` whose recorded env is ``env`` (nothing else changed)."""
    archive = load_archive(src)
    return save_archive(dataclasses.replace(archive, env=dataclasses.replace(archive.env, name=env)), dst)


@pytest.fixture
def cheetah(tiny_models, tmp_path) -> Path:
    """The walker2d archive the tiny models were trained on, recorded as halfcheetah (the same shapes)."""
    return relabelled(tiny_models["archive"], tmp_path / "cheetah.safetensors", "halfcheetah")


def mismatch_argv(command: str, checkpoint: str, archive: str, out: Path) -> list[str]:
    if command == "reconstruct":
        return ["evaluate", "reconstruct", "--checkpoint", checkpoint, "--archive", archive, "--out", str(out),
                *EVAL_ROLLOUT_ARGS, "--no-tensorboard", "--quiet"]
    if command == "compose":
        return ["evaluate", "compose", "--checkpoint", checkpoint, "--archive", archive, "--out", str(out),
                "--segments", "2", "--segment-length", "5", "--envs", "2", "--trials", "1"]
    return ["evaluate", "latents", "--checkpoint", checkpoint, "--archive", archive, "--json"]


# ------------------------------------------------------------------------------------ checkpoint vs archive
@pytest.mark.parametrize("command, model", [("reconstruct", "vae"), ("reconstruct", "ldm"), ("compose", "ldm"),
                                            ("latents", "ldm")])
def test_an_archive_of_another_env_is_refused_before_any_rollout(tiny_models, cheetah, tmp_path, capsys,
                                                                  no_env_builds, command, model):
    checkpoint = str(tiny_models[model])
    assert main(mismatch_argv(command, checkpoint, str(cheetah), tmp_path / "out")) == 2
    line = error_line(capsys)
    assert str(cheetah) in line and checkpoint in line
    assert "records env halfcheetah" in line and "trained on walker2d" in line
    assert "--allow-env-mismatch" in line
    assert not (tmp_path / "out").exists()


def test_the_training_archive_itself_is_not_refused(tiny_models, capsys, no_env_builds):
    assert main(mismatch_argv("latents", str(tiny_models["ldm"]), str(tiny_models["archive"]), Path())) == 0
    assert "warning" not in capsys.readouterr().err


def test_allow_env_mismatch_goes_on_with_a_warning(tiny_models, cheetah, capsys):
    argv = mismatch_argv("latents", str(tiny_models["ldm"]), str(cheetah), Path())
    assert main([*argv, "--allow-env-mismatch"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out.strip().splitlines()[-1])["num_elites"] == 30
    warning = [line for line in captured.err.splitlines() if line.startswith("pdiff: warning: ")]
    assert len(warning) == 1 and str(cheetah) in warning[0] and "walker2d" in warning[0]
    assert "halfcheetah" in warning[0] and "--allow-env-mismatch" in warning[0]


@pytest.mark.parametrize("argv, source", [
    (["sample", "--measures", "0.3", "0.7", "--env", "halfcheetah", "--out", "{out}/p.safetensors"], "--env"),
    (["evaluate", "compose", "--env", "halfcheetah", "--out", "{out}", "--trials", "1"], "--env"),
])
def test_env_option_of_another_env_is_refused(tiny_models, tmp_path, capsys, no_env_builds, argv, source):
    checkpoint = str(tiny_models["ldm"])
    argv = [a.replace("{out}", str(tmp_path / "out")) for a in argv]
    assert main([*argv, "--checkpoint", checkpoint]) == 2
    line = error_line(capsys)
    assert "--env halfcheetah" in line and checkpoint in line and "trained on walker2d" in line
    assert "--allow-env-mismatch" in line
    assert not (tmp_path / "out").exists()


def _edited_checkpoint(src: Path, dst: Path, edit) -> Path:
    ckpt = torch.load(src, weights_only=True)
    edit(ckpt)
    torch.save(ckpt, dst)
    return dst


def test_a_checkpoint_without_the_env_record_takes_its_training_archives(tiny_models, cheetah, tmp_path, capsys,
                                                                         no_env_builds):
    """Older checkpoints record only the training archive's path: its header tells the env."""
    old = _edited_checkpoint(tiny_models["ldm"], tmp_path / "old.ckpt", lambda c: c["archive"].pop("env"))
    assert main(mismatch_argv("latents", str(old), str(cheetah), Path())) == 2
    line = error_line(capsys)
    assert "trained on walker2d" in line and f"its training archive {tiny_models['archive']}" in line


def test_no_env_known_for_the_checkpoint_means_no_refusal(tiny_models, cheetah, tmp_path, capsys):
    """A checkpoint that records no env and whose training archive is gone: the archive's env is used."""
    def orphan(ckpt):
        gone = str(tmp_path / "moved.safetensors")
        ckpt["datamodule_hyper_parameters"]["archive_path"] = gone
        ckpt["archive"] = {"path": gone, "absolute": gone}

    old = _edited_checkpoint(tiny_models["ldm"], tmp_path / "orphan.ckpt", orphan)
    assert main(mismatch_argv("latents", str(old), str(cheetah), Path())) == 0
    assert "warning" not in capsys.readouterr().err


def test_new_checkpoints_record_the_training_env(tiny_models):
    for model in ("vae", "ldm", "ldm_text"):
        assert torch.load(tiny_models[model], weights_only=True)["archive"]["env"] == "walker2d"


# ------------------------------------------------------------------------------------------ --episode-length
def episode_length_commands(tiny_models, tmp_path: Path) -> list[list[str]]:
    archive, ckpt, out = str(tiny_models["archive"]), str(tiny_models["ldm"]), str(tmp_path / "out")
    return [
        ["archive", "info", archive],
        ["archive", "convert", archive, str(tmp_path / "c.safetensors")],
        ["archive", "label", archive, "--out", str(tmp_path / "l.json")],
        ["archive", "generate", "--out", str(tmp_path / "g.safetensors")],
        ["evaluate", "reconstruct", "--checkpoint", ckpt, "--out", out],
        ["evaluate", "baseline", "--archive", archive, "--out", out],
        ["evaluate", "compose", "--checkpoint", ckpt, "--out", out],
        ["evaluate", "latents", "--checkpoint", ckpt],
        ["sample", "--checkpoint", ckpt, "--measures", "0.3", "0.7", "--out", str(tmp_path / "p.safetensors")],
    ]


@pytest.mark.parametrize("length", ["0", "-5"])
def test_episode_length_must_be_positive_everywhere(tiny_models, tmp_path, capsys, no_env_builds, length):
    for argv in episode_length_commands(tiny_models, tmp_path):
        assert main([*argv, "--episode-length", length]) == 2, argv
        line = error_line(capsys)
        assert "--episode-length" in line and "positive" in line, line
    assert not any(tmp_path.iterdir())


def test_episode_length_zero_is_refused_by_the_library_too(tiny_models):
    with pytest.raises(ValueError, match="episode_length: 0 is not a positive number"):
        load_archive(tiny_models["archive"], episode_length=0)


# ----------------------------------------------------------------------------------------- XLA_FLAGS
@pytest.mark.parametrize("flags", ["--xla_cpu_max_isa=AVX3", "--xla_cpu_max_isa=garbage",
                                   "--xla_force_host_platform_device_count=2 --xla_cpu_max_isa=", ])
def test_unknown_max_isa_is_refused(flags):
    with pytest.raises(XlaFlagsError) as e:
        check_xla_flags(flags, machine="x86_64")
    message = str(e.value)
    assert message.startswith("XLA_FLAGS: --xla_cpu_max_isa=") and "\n" not in message
    assert all(isa in message for isa in XLA_MAX_ISA_X86)


def test_known_max_isa_in_any_case():
    for isa in XLA_MAX_ISA_X86:
        assert check_xla_flags(f"--xla_cpu_max_isa={isa.lower()}", machine="x86_64") == isa
        assert check_xla_flags(f"--xla_cpu_max_isa={isa}", machine="AMD64") == isa
    for isa in XLA_MAX_ISA_AARCH64:
        assert check_xla_flags(f"--xla_cpu_max_isa={isa.lower()}", machine="aarch64") == isa
    assert check_xla_flags("--xla_force_host_platform_device_count=2", machine="x86_64") is None
    assert check_xla_flags("", machine="x86_64") is None
    # XLA acts on an ISA of the CPU's own family only.
    with pytest.raises(XlaFlagsError, match="NEON"):
        check_xla_flags("--xla_cpu_max_isa=NEON", machine="x86_64")
    with pytest.raises(XlaFlagsError, match="AVX2"):
        check_xla_flags("--xla_cpu_max_isa=AVX2", machine="arm64")


def test_a_process_that_built_its_env_refuses_bad_xla_flags_too(monkeypatch):
    """The envs are built once per process: a command run after another in the same process (the suite's workers,
    a notebook) must still refuse the flag, not roll out on the env built before."""
    from lightning_pdiff.evaluation.rollout import shared_env

    env = shared_env("walker2d", "spring")
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=AVX3")
    with pytest.raises(XlaFlagsError, match="AVX3"):
        shared_env("walker2d", "spring")
    monkeypatch.delenv("XLA_FLAGS")
    assert shared_env("walker2d", "spring") is env


def test_bad_xla_flags_are_refused_before_brax_starts(monkeypatch, tmp_path, tiny_models, capsys, no_env_builds):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=AVX3")
    with pytest.raises(XlaFlagsError):
        locomotion.make_env("walker2d")
    # A command that rolls out: refused in one line, exit 2, before any env is built (no_env_builds).
    argv = ["evaluate", "baseline", "--archive", str(tiny_models["archive"]), "--components", "4",
            "--out", str(tmp_path / "out"), *EVAL_ROLLOUT_ARGS, "--no-tensorboard", "--quiet", "--no-rollout-cache"]
    assert main(argv) == 2
    line = error_line(capsys)
    assert "XLA_FLAGS" in line and "AVX3" in line and all(isa in line for isa in accepted_max_isa())
    # pdiff doctor reports the platform, which names the cap: the same refusal.
    assert main(["doctor", "--no-brax"]) == 2
    assert "XLA_FLAGS: --xla_cpu_max_isa=AVX3" in error_line(capsys)
