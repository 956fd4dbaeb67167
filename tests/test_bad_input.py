"""Bad input and faults, as a user meets them (issue 14): every case gets one line on stderr,
``pdiff: error: <file or option>: <what is wrong> (<what to do>)``, exit code 2 and no traceback; nothing that
existed is replaced; NaN/Inf weights are refused wherever a checkpoint is loaded, resume included; text checkpoints
carry their encoder and open offline without contacting a model hub.

The commands run in process (``lightning_pdiff.cli.main.main``); one test runs the console script to see the real
stderr of ``pdiff fit`` (Lightning's own logging included)."""

from __future__ import annotations

import errno
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import TINY_T5, TINY_UNET
from safetensors import safe_open
from safetensors.numpy import save_file as save_numpy

from lightning_pdiff.archive import ArchiveError, load_archive, save_archive
from lightning_pdiff.cli.main import main
from lightning_pdiff.models.loading import CheckpointError, load_model

# LightningCLI(args=...) under pytest also sees pytest's own sys.argv: Lightning warns about having both.
pytestmark = pytest.mark.filterwarnings("ignore:LightningCLI's args parameter")


def error_line(capsys) -> str:
    """The one line a refusal printed (and nothing else on stderr)."""
    err = capsys.readouterr().err
    lines = err.strip("\n").splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got:\n{err}"
    assert lines[0].startswith("pdiff: error: ") and "Traceback" not in err
    return lines[0]


def refused(capsys, argv: list[str]) -> str:
    """``pdiff ARGV`` exits 2 with one line on stderr; returns that line."""
    assert main(argv) == 2
    return error_line(capsys)


# ------------------------------------------------------------------------------------------- fit configs
VAE_YAML = """\
seed_everything: 0
model:
  class_path: lightning_pdiff.models.vae.VAEModule
  init_args: {ghn_hidden: 8, encoder_channels: 4, encoder_hidden: 16, lr: 1.0e-3}
data:
  class_path: lightning_pdiff.data.PolicyDataModule
  init_args: {archive_path: ARCHIVE, batch_size: 8}
trainer:
  accelerator: cpu
  max_steps: 1
  logger: false
  enable_checkpointing: false
  enable_progress_bar: false
  enable_model_summary: false
"""

LDM_YAML = """\
seed_everything: 0
model:
  class_path: lightning_pdiff.models.ldm.LatentDiffusionModule
  init_args:
    vae_checkpoint: VAE
    conditioning: CONDITIONING
    measure_hidden: 16
    num_train_steps: 100
    model_channels: {model_channels}
    channel_mult: [1, 2]
    norm_groups: {norm_groups}
    num_heads: {num_heads}
    d_cond: {d_cond}
    local_files_only: true
data:
  class_path: lightning_pdiff.data.LatentDataModule
  init_args: {{archive_path: ARCHIVE, batch_size: 8, use_labels: LABELS}}
trainer:
  accelerator: cpu
  max_steps: 1
  logger: false
  enable_checkpointing: false
  enable_progress_bar: false
  enable_model_summary: false
""".format(**TINY_UNET)


@pytest.fixture
def vae_yaml(tmp_path, tiny_models, monkeypatch) -> Path:
    monkeypatch.chdir(tmp_path)  # whatever a fit writes stays in the test's folder
    path = tmp_path / "vae.yaml"
    path.write_text(VAE_YAML.replace("ARCHIVE", str(tiny_models["archive"])))
    return path


def ldm_yaml(tmp_path: Path, tiny_models, vae: Path, conditioning: str = "measures") -> Path:
    path = tmp_path / "ldm.yaml"
    text = LDM_YAML.replace("VAE", str(vae)).replace("ARCHIVE", str(tiny_models["archive"]))
    path.write_text(text.replace("CONDITIONING", conditioning).replace("LABELS", str(conditioning == "text").lower()))
    return path


def truncated_copy(src: Path, dst: Path) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: len(data) // 2])
    return dst


# ------------------------------------------------------------------------- 2. pdiff fit: data and config errors
@pytest.mark.parametrize(
    "case, problem",
    [
        ("missing", "missing.safetensors: no such file"),
        ("truncated", "truncated.safetensors: file is truncated"),
        ("pickled", "trust_pickle"),
        ("batch_size", "batch_size"),
        ("val_fraction", "val_fraction"),
    ],
)
def test_fit_data_errors_are_one_line(vae_yaml, tmp_path, tiny_models, archive_files, capsys, case, problem):
    override = {
        "missing": f"--data.init_args.archive_path={tmp_path / 'missing.safetensors'}",
        "truncated": "--data.init_args.archive_path="
        + str(truncated_copy(tiny_models["archive"], tmp_path / "truncated.safetensors")),
        "pickled": f"--data.init_args.archive_path={archive_files['ppga']}",
        "batch_size": "--data.init_args.batch_size=-4",
        "val_fraction": "--data.init_args.val_fraction=1.5",
    }[case]
    line = refused(capsys, ["fit", "--config", str(vae_yaml), override])
    assert problem in line and "Union" not in line
    if case in ("batch_size", "val_fraction"):
        assert "data.init_args." in line  # the option to change
    if case == "pickled":
        assert str(archive_files["ppga"]) in line


def test_fit_with_a_missing_text_encoder_is_one_line(tmp_path, tiny_models, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    missing = tmp_path / "no_such_encoder"
    config = ldm_yaml(tmp_path, tiny_models, tiny_models["vae"], conditioning="text")
    line = refused(capsys, ["fit", "--config", str(config), f"--model.init_args.text_encoder={missing}"])
    assert str(missing) in line and "save_pretrained" in line


@pytest.mark.parametrize(
    "args, problem",
    [
        (["--data.init_args.batch_size=abc"], "data.init_args.batch_size"),
        (["--config", "nothere.yaml"], "nothere.yaml"),
        (["--data.init_args.batch_sze=3"], "batch_sze"),
    ],
)
def test_fit_parse_errors_are_one_line(vae_yaml, capsys, args, problem):
    line = refused(capsys, ["fit", "--config", str(vae_yaml), *args])
    assert problem in line and "pdiff fit --help" in line


def test_debug_shows_the_traceback(vae_yaml, tmp_path, capsys, monkeypatch):
    missing = f"--data.init_args.archive_path={tmp_path / 'missing.safetensors'}"
    with pytest.raises(Exception, match="no such file"):
        main(["fit", "--config", str(vae_yaml), missing, "--debug"])
    with pytest.raises(ArchiveError, match="no such file"):
        main(["archive", "info", str(tmp_path / "missing.safetensors"), "--debug"])
    monkeypatch.setenv("PDIFF_DEBUG", "1")
    with pytest.raises(ArchiveError, match="no such file"):
        main(["archive", "info", str(tmp_path / "missing.safetensors")])


def test_console_fit_prints_exactly_one_line(tmp_path, tiny_models):
    """The real process: Lightning's own logging (the seed line) must not come before the error."""
    config = tmp_path / "vae.yaml"
    config.write_text(VAE_YAML.replace("ARCHIVE", "missing.safetensors"))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "lightning_pdiff.cli.main", "fit", "--config", str(config)],
                          capture_output=True, text=True, cwd=tmp_path, env=env)
    assert proc.returncode == 2
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("pdiff: error: missing.safetensors: no such file"), proc.stderr


# ------------------------------------------------------------------------ 3. text checkpoints carry their encoder
@pytest.fixture(scope="module")
def text_encoder_dir(tmp_path_factory) -> Path:
    """A locally saved encoder folder (tiny random T5 and the byte tokenizer), as save_pretrained writes it."""
    from transformers import ByT5Tokenizer, T5Config, T5EncoderModel

    d = tmp_path_factory.mktemp("encoder") / "tiny_t5"
    torch.manual_seed(0)
    T5EncoderModel(T5Config(**TINY_T5)).save_pretrained(d)
    ByT5Tokenizer().save_pretrained(d)
    return d


@pytest.fixture(scope="module")
def carried_text_ckpt(tiny_models, text_encoder_dir, tmp_path_factory) -> Path:
    """A text LDM trained from a local encoder folder, which is then deleted."""
    import lightning as L

    from lightning_pdiff.data import LatentDataModule
    from lightning_pdiff.models.ldm import LatentDiffusionModule

    d = tmp_path_factory.mktemp("text_ldm")
    encoder = d / "encoder"
    shutil.copytree(text_encoder_dir, encoder)
    L.seed_everything(0, verbose=False)
    ldm = LatentDiffusionModule(str(tiny_models["vae"]), conditioning="text", text_encoder=str(encoder),
                                local_files_only=True, num_train_steps=100, num_sampling_steps=4, **TINY_UNET)
    trainer = L.Trainer(max_steps=2, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=1)
    trainer.fit(ldm, LatentDataModule(str(tiny_models["archive"]), batch_size=8, use_labels=True))
    trainer.save_checkpoint(d / "text.ckpt")
    shutil.rmtree(encoder)
    return d / "text.ckpt"


@pytest.fixture
def no_network(monkeypatch) -> list:
    """Every attempt to open a connection is recorded and refused."""
    attempts: list = []

    def refuse(*args, **kwargs):
        attempts.append(args)
        raise OSError(errno.ENETUNREACH, "network disabled by the test")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "getaddrinfo", refuse)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    return attempts


def edited_checkpoint(src: Path, dst: Path, text_encoder: str, carried: bool = True) -> Path:
    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    ckpt["hyper_parameters"]["text_encoder"] = text_encoder
    if not carried:  # as written before checkpoints carried the encoder's files
        ckpt["state_dict"] = {k: v for k, v in ckpt["state_dict"].items() if not k.endswith("_extra_state")}
    torch.save(ckpt, dst)
    return dst


def sample_text(ckpt: Path, out: Path, *extra: str) -> list[str]:
    return ["sample", "--checkpoint", str(ckpt), "--text", "walk forward", "--env", "walker2d", "--out", str(out),
            *extra]


def test_text_checkpoint_samples_offline_without_its_encoder_folder(carried_text_ckpt, tmp_path, no_network):
    from lightning_pdiff.deploy import load_policy

    out = tmp_path / "p.safetensors"
    assert main(sample_text(carried_text_ckpt, out)) == 0
    assert load_policy(out).metadata["condition"] == {"text": "walk forward"}
    assert no_network == []
    loaded = load_model(carried_text_ckpt)
    # The model reports the encoder it was trained with, not the temporary folder it was rebuilt from.
    assert loaded.model.hparams.text_encoder.endswith("encoder")
    assert not Path(loaded.model.hparams.text_encoder).exists()


def test_an_untrusted_text_checkpoint_never_contacts_a_hub(carried_text_ckpt, tmp_path, no_network, capsys):
    named = edited_checkpoint(carried_text_ckpt, tmp_path / "named.ckpt", "attacker/any-repo")
    assert main(sample_text(named, tmp_path / "p.safetensors")) == 0
    old = edited_checkpoint(carried_text_ckpt, tmp_path / "old.ckpt", "attacker/any-repo", carried=False)
    line = refused(capsys, sample_text(old, tmp_path / "q.safetensors"))
    assert str(old) in line and "attacker/any-repo" in line and "--text-encoder" in line
    assert no_network == []
    assert not (tmp_path / "q.safetensors").exists()


def test_text_encoder_option_overrides_the_checkpoints(carried_text_ckpt, text_encoder_dir, tmp_path, no_network,
                                                       capsys):
    old = edited_checkpoint(carried_text_ckpt, tmp_path / "old.ckpt", "google/flan-t5-small", carried=False)
    assert main(sample_text(old, tmp_path / "p.safetensors", "--text-encoder", str(text_encoder_dir))) == 0
    line = refused(capsys, sample_text(old, tmp_path / "q.safetensors", "--text-encoder", str(tmp_path / "nope")))
    assert "--text-encoder" in line and "nope" in line
    assert no_network == []


# ------------------------------------------------------------------------------------- 4. NaN on load, resume too
def nan_copy(src: Path, dst: Path, where: str = "state_dict") -> tuple[Path, str]:
    """A copy of a checkpoint with one NaN in one tensor (a weight, or an optimizer moment)."""
    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    if where == "state_dict":
        state = ckpt["state_dict"]
        name = next(k for k, v in state.items() if torch.is_tensor(v) and v.is_floating_point() and v.numel() > 4)
        state[name] = state[name].clone()
        state[name].view(-1)[3] = float("nan")
    else:
        moments = ckpt["optimizer_states"][0]["state"]
        index = next(iter(moments))
        moments[index]["exp_avg"] = moments[index]["exp_avg"].clone()
        moments[index]["exp_avg"].view(-1)[0] = float("nan")
        name = "exp_avg"
    torch.save(ckpt, dst)
    return dst, name


@pytest.mark.parametrize("where", ["state_dict", "optimizer"])
def test_resuming_from_a_checkpoint_with_one_nan_is_refused(vae_yaml, tiny_models, tmp_path, capsys, where):
    bad, name = nan_copy(tiny_models["vae"], tmp_path / "ck_with_one_nan.ckpt", where)
    line = refused(capsys, ["fit", "--config", str(vae_yaml), "--ckpt_path", str(bad)])
    assert str(bad) in line and name in line and "NaN" in line


def test_every_checkpoint_load_refuses_nan(tiny_models, tmp_path):
    """The module hook: Trainer.fit(ckpt_path=...) (e.g. ``--ckpt_path last``) and load_from_checkpoint."""
    import lightning as L

    from lightning_pdiff.data import PolicyDataModule
    from lightning_pdiff.models.vae import VAEModule

    bad, name = nan_copy(tiny_models["vae"], tmp_path / "nan.ckpt")
    with pytest.raises(CheckpointError, match=name):
        VAEModule.load_from_checkpoint(bad)
    model = VAEModule(**{k: v for k, v in torch.load(bad, weights_only=True)["hyper_parameters"].items()
                         if not k.startswith("_")})
    trainer = L.Trainer(max_steps=30, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False)
    with pytest.raises(CheckpointError, match=f"{bad}: weight {name}"):
        trainer.fit(model, PolicyDataModule(str(tiny_models["archive"]), batch_size=8), ckpt_path=bad)


def test_an_ldm_on_a_nan_vae_is_refused_naming_the_tensor(tmp_path, tiny_models, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    bad, name = nan_copy(tiny_models["vae"], tmp_path / "nan_vae.ckpt")
    line = refused(capsys, ["fit", "--config", str(ldm_yaml(tmp_path, tiny_models, bad))])
    assert str(bad) in line and name in line and "same latent" not in line


# ------------------------------------------------------------------------------------------ 5. write failures
def test_convert_to_a_directory_is_refused_before_any_work(archive_files, tmp_path, capsys, monkeypatch):
    import lightning_pdiff.cli.archive as cli_archive

    def no_reading(*args, **kwargs):
        raise AssertionError("the archive was read before the destination was checked")

    monkeypatch.setattr(cli_archive, "read", no_reading)
    (tmp_path / "dst").mkdir()
    line = refused(capsys, ["archive", "convert", str(archive_files["native"]), str(tmp_path / "dst"), "--overwrite"])
    assert str(tmp_path / "dst") in line and "directory" in line


def test_read_only_destination_is_refused_up_front(archive_files, tmp_path, capsys, monkeypatch):
    dst = tmp_path / "ro" / "out.safetensors"
    dst.parent.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == dst.parent else real_access(p, mode))
    line = refused(capsys, ["archive", "convert", str(archive_files["native"]), str(dst)])
    assert str(dst) in line and "writ" in line


@pytest.mark.parametrize("failure", [errno.ENOSPC, errno.EROFS, errno.EACCES])
def test_a_failed_write_is_one_line_and_replaces_nothing(archive_files, tmp_path, capsys, monkeypatch, failure):
    import lightning_pdiff.archive.files as files

    dst = tmp_path / "keep.safetensors"
    dst.write_bytes(b"precious")

    def fail(*args, **kwargs):
        raise OSError(failure, os.strerror(failure))

    monkeypatch.setattr(files.os, "replace", fail)
    line = refused(capsys, ["archive", "convert", str(archive_files["native"]), str(dst), "--overwrite"])
    assert str(dst) in line and os.strerror(failure).lower() in line.lower()
    assert dst.read_bytes() == b"precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.safetensors"]  # no temporary file left


def test_sample_write_failure_is_one_line(tiny_models, tmp_path, capsys, monkeypatch):
    import lightning_pdiff.archive.files as files

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(files.os, "replace", full)
    out = tmp_path / "p.safetensors"
    line = refused(capsys, ["sample", "--checkpoint", str(tiny_models["ldm"]), "--measures", "0.3", "0.6",
                            "--out", str(out)])
    assert str(out) in line and "space" in line and not out.exists()


# --------------------------------------------------------------------------- 6. the checkpoint's archive path
@pytest.fixture(scope="module")
def relative_run(tiny_models, tmp_path_factory) -> dict[str, Path]:
    """An LDM trained in its own folder on ``data/a.safetensors`` (a path relative to that folder)."""
    import lightning as L

    from lightning_pdiff.data import LatentDataModule
    from lightning_pdiff.models.ldm import LatentDiffusionModule

    run = tmp_path_factory.mktemp("relative_run")
    (run / "data").mkdir()
    shutil.copy(tiny_models["archive"], run / "data" / "a.safetensors")
    here = os.getcwd()
    os.chdir(run)
    try:
        L.seed_everything(0, verbose=False)
        ldm = LatentDiffusionModule(str(tiny_models["vae"]), measure_hidden=16, num_train_steps=100,
                                    num_sampling_steps=4, **TINY_UNET)
        trainer = L.Trainer(max_steps=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                            enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=1)
        trainer.fit(ldm, LatentDataModule("data/a.safetensors", batch_size=8))
        trainer.save_checkpoint(run / "ldm.ckpt")
    finally:
        os.chdir(here)
    return {"run": run, "ckpt": run / "ldm.ckpt", "archive": run / "data" / "a.safetensors"}


def test_the_training_archive_is_found_from_another_folder(relative_run, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", "latents", "--checkpoint", str(relative_run["ckpt"]), "--json"]) == 0
    assert load_model(relative_run["ckpt"]).archive_path == "data/a.safetensors"


def test_a_missing_training_archive_says_it_is_the_recorded_one(relative_run, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    moved = tmp_path / "moved.safetensors"
    shutil.move(relative_run["archive"], moved)
    try:
        line = refused(capsys, ["evaluate", "latents", "--checkpoint", str(relative_run["ckpt"])])
        assert "data/a.safetensors" in line and "recorded" in line and "--archive" in line
        assert str(relative_run["archive"]) in line  # the absolute path it was also looked for at
        assert main(["evaluate", "latents", "--checkpoint", str(relative_run["ckpt"]), "--archive", str(moved),
                     "--json"]) == 0
    finally:
        shutil.move(moved, relative_run["archive"])


# ------------------------------------------------------------------------------- 7. messages that name the cause
def rewrite_native(src: Path, dst: Path, arrays=None, metadata=None) -> Path:
    with safe_open(str(src), framework="np") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if arrays:
        arrays(tensors)
    if metadata:
        metadata(meta)
    save_numpy(tensors, str(dst), metadata=meta)
    return dst


def test_a_non_numeric_format_version_names_the_file(tiny_models, tmp_path, capsys):
    bad = rewrite_native(tiny_models["archive"], tmp_path / "v.safetensors",
                         metadata=lambda m: m.update(format_version="abc"))
    line = refused(capsys, ["archive", "info", str(bad)])
    assert str(bad) in line and "format_version" in line and "'abc'" in line


def test_a_non_numeric_csv_cell_names_the_column_and_row(archive_files, tmp_path, capsys):
    df = pd.read_csv(archive_files["csv"])
    df["solution_5"] = df["solution_5"].astype(object)
    df.loc[7, "solution_5"] = "abc"
    bad = tmp_path / "cell.csv"
    df.to_csv(bad, index=False)
    line = refused(capsys, ["archive", "info", str(bad), "--grid-dims", "10", "10"])
    assert str(bad) in line and "solution_5" in line and "row 7" in line and "'abc'" in line


def test_a_missing_measure_column_is_named(archive_files, tmp_path, capsys):
    bad = tmp_path / "one_measure.csv"
    pd.read_csv(archive_files["csv"]).drop(columns=["measures_1"]).to_csv(bad, index=False)
    line = refused(capsys, ["archive", "info", str(bad), "--grid-dims", "10", "10"])
    assert str(bad) in line and "measures_1" in line


def test_a_state_dict_mismatch_names_the_tensors(tiny_models, tmp_path):
    ckpt = torch.load(tiny_models["vae"], map_location="cpu", weights_only=True)
    state = ckpt["state_dict"]
    dropped = next(k for k in state if k.endswith("weight"))
    reshaped = next(k for k, v in state.items() if k.endswith("bias") and k != dropped and v.dim() == 1)
    del state[dropped]
    state[reshaped] = torch.zeros(state[reshaped].numel() + 1)
    state["vae.stray"] = torch.zeros(1)
    bad = tmp_path / "mismatch.ckpt"
    torch.save(ckpt, bad)
    with pytest.raises(CheckpointError) as e:
        load_model(bad)
    msg = str(e.value)
    assert "\n" not in msg and str(bad) in msg
    assert dropped in msg and reshaped in msg and "vae.stray" in msg


def test_an_unknown_env_is_one_line_before_any_work(tmp_path, capsys):
    out = tmp_path / "a.safetensors"
    line = refused(capsys, ["archive", "generate", "--env", "walker3d", "--out", str(out), "--iterations", "1"])
    assert "--env" in line and "walker3d" in line and "walker2d" in line
    assert not out.exists()


# ---------------------------------------------------------------------------------------------- 9. permissions
def test_written_files_get_the_usual_permissions(tiny_models, tmp_path):
    from lightning_pdiff.archive.files import write_atomic

    old = os.umask(0o022)
    try:
        policy = tmp_path / "p.safetensors"
        assert main(["sample", "--checkpoint", str(tiny_models["ldm"]), "--measures", "0.3", "0.6",
                     "--out", str(policy)]) == 0
        write_atomic(tmp_path / "report.json", '{"a": 1}')  # what every report and labels file goes through
        archive = save_archive(load_archive(tiny_models["archive"]), tmp_path / "a.safetensors")
    finally:
        os.umask(old)
    for path in (policy, tmp_path / "report.json", archive):
        assert path.stat().st_mode & 0o777 == 0o644, path


# ------------------------------------------------------------------------------------- 10. --measures nan
@pytest.mark.parametrize("value", ["nan", "inf"])
def test_non_finite_measures_are_refused_before_sampling(tiny_models, tmp_path, capsys, monkeypatch, value):
    import lightning_pdiff.models.loading as loading

    def no_loading(*args, **kwargs):
        raise AssertionError("the checkpoint was opened before the measures were checked")

    monkeypatch.setattr(loading, "load_generator", no_loading)
    out = tmp_path / "p.safetensors"
    line = refused(capsys, ["sample", "--checkpoint", str(tiny_models["ldm"]), "--measures", value, "0.5",
                            "--out", str(out)])
    assert "--measures" in line and value in line and not out.exists()


# --------------------------------------------------------------------------------------- 11. archive validation
def test_integer_params_in_a_native_archive_are_refused(tiny_models, tmp_path, capsys):
    def to_int(t: dict) -> None:
        t["params"] = t["params"].astype(np.int32)

    bad = rewrite_native(tiny_models["archive"], tmp_path / "int.safetensors", arrays=to_int)
    line = refused(capsys, ["archive", "info", str(bad)])
    assert str(bad) in line and "params" in line and "int32" in line


def test_zero_observation_variance_is_refused(tiny_models, tmp_path, capsys):
    def zero_var(t: dict) -> None:
        t["obs_var"] = t["obs_var"].copy()
        t["obs_var"][4, 2] = 0.0

    bad = rewrite_native(tiny_models["archive"], tmp_path / "var.safetensors", arrays=zero_var)
    line = refused(capsys, ["archive", "info", str(bad)])
    assert str(bad) in line and "obs_var" in line and "row 4" in line


# ------------------------------------------------------------------------------------------ 12. --grid-dims
def test_grid_dims_before_the_file_is_one_line_saying_where_it_goes(archive_files, capsys):
    csv = str(archive_files["csv"])
    line = refused(capsys, ["archive", "info", "--grid-dims", "10", "10", csv])
    assert "--grid-dims" in line and csv in line and f"pdiff archive info {csv} --grid-dims" in line
    assert main(["archive", "info", csv, "--grid-dims", "10", "10"]) == 0
    capsys.readouterr()


def test_argparse_errors_are_one_line(capsys):
    line = refused(capsys, ["sample", "--measures", "0.5"])
    assert "--checkpoint" in line and "pdiff sample --help" in line


# ------------------------------------------------------------------------- 13. an env that the policies do not fit
def _record_env(name: str):
    def edit(meta: dict) -> None:
        doc = json.loads(meta["archive"])
        doc["env"]["name"] = name
        meta["archive"] = json.dumps(doc)

    return edit


def test_policies_that_do_not_fit_the_recorded_env_are_refused_on_read(tiny_models, tmp_path, capsys):
    """Walker2d-shaped policies in a file that says hopper: `archive info` names the file, hopper and both sizes."""
    bad = rewrite_native(tiny_models["archive"], tmp_path / "hopper.safetensors", metadata=_record_env("hopper"))
    line = refused(capsys, ["archive", "info", str(bad)])
    assert str(bad) in line and "records env hopper" in line
    assert "obs 17, act 6, 2 measures" in line and "hopper has obs 11, act 3, 1 measure" in line
    assert "halfcheetah and walker2d" in line  # the envs those policies do fit
    # The same policies recorded as halfcheetah (17 observations, 6 actions, 2 feet on current Brax) are read.
    ok = rewrite_native(tiny_models["archive"], tmp_path / "cheetah.safetensors", metadata=_record_env("halfcheetah"))
    assert main(["archive", "info", str(ok)]) == 0
    capsys.readouterr()
