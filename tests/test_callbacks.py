"""RolloutEvaluation in real ``pdiff fit`` runs (console entry point in a subprocess, tiny walker2d archive):
what reaches TensorBoard, resuming a killed fit, resuming with ``weights_only``, and DDP on 2 CPU processes (the
VAE, a measure-conditioned LDM, and a text LDM with its encoder fine-tuned or frozen).

Every run uses tests/conf/vae_tiny.yaml or tests/conf/ldm_tiny.yaml, so every process compiles (or loads from the
persistent JAX cache) the same rollout: chunks of 4 policies, 2 episodes of 50 steps.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from conftest import TINY_T5
from lightning.pytorch.core.saving import load_hparams_from_yaml
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import plugin_data_pb2

from lightning_pdiff.archive import PolicySpec, save_archive
from lightning_pdiff.testing.fixtures import make_archive

pytestmark = pytest.mark.slow

TESTS = Path(__file__).resolve().parent
TINY_CONFIG = TESTS / "conf" / "vae_tiny.yaml"
LDM_CONFIG = TESTS / "conf" / "ldm_tiny.yaml"
N_ELITES, BATCH, VAL_FRACTION = 30, 8, 0.2  # the archive below; batch and split as in the tiny config
RUN = Path("logs") / "vae_tiny"  # the tiny config's trainer.default_root_dir: version_N/ and checkpoints/
STEPS_PER_EPOCH = math.ceil((N_ELITES - math.ceil(N_ELITES * VAL_FRACTION)) / BATCH)
#: Every rollout/* metric (lightning_pdiff.evaluation.fidelity.score_rollouts).
ROLLOUT_METRICS = (
    "reward_ratio", "measure_js_divergence", "mean_error_in_measure", "qd_score", "original_qd_score",
    "nonfinite_policies", "coverage", "original_coverage", "qd_ratio", "qd_ratio_pyribs", "coverage_ratio",
    "original_mean_error_in_measure", "cell_hit_rate",
)
#: Generous on 2 busy cores: a process spends ~20 s importing and loading the compiled rollout.
TIMEOUT_S = 420


@pytest.fixture(scope="module")
def archive_path(tmp_path_factory) -> Path:
    """30 real (16, 16) walker2d actors, episode length 50."""
    archive = make_archive(N_ELITES, PolicySpec(17, 6, (16, 16)), grid_dims=(10, 10), seed=0, episode_length=50)
    return save_archive(archive, tmp_path_factory.mktemp("archive") / "walker2d_tiny.safetensors")


def _env(**extra: str) -> dict[str, str]:
    # One torch thread per process: 2 shared cores, and the same CPU kernels in single- and multi-process runs.
    path = os.pathsep.join(p for p in (str(TESTS), os.environ.get("PYTHONPATH")) if p)
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": path, **extra}


def _command(subcommand: str, archive: Path, *extra: str, config: Path = TINY_CONFIG) -> list[str]:
    return [
        sys.executable, "-m", "lightning_pdiff.cli.main", subcommand, "--config", str(config),
        f"--data.init_args.archive_path={archive}", *extra,
    ]


def _start(cwd: Path, cmd: list[str], log_name: str, env: dict[str, str] | None = None) -> tuple[subprocess.Popen, Path]:
    log = cwd / log_name
    with open(log, "w") as f:
        # Own process group, so a hung DDP run (rank 0 and the rank it launched) can be killed as a whole.
        proc = subprocess.Popen(cmd, cwd=cwd, env=env or _env(), stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)
    return proc, log


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def _run(cwd: Path, cmd: list[str], log_name: str, timeout: float = TIMEOUT_S,
         env: dict[str, str] | None = None) -> tuple[int, str]:
    """Run ``cmd`` in ``cwd`` (environment ``env``, default :func:`_env`) to completion: (exit code, output); a test
    failure if it hangs."""
    cwd.mkdir(parents=True, exist_ok=True)
    proc, log = _start(cwd, cmd, log_name, env)
    try:
        rc = proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        _kill_group(proc)
        pytest.fail(f"{' '.join(cmd[3:5])} hung for {timeout} s (deadlock?):\n{log.read_text()[-3000:]}")
    return rc, log.read_text()


def pdiff(cwd: Path, cmd: list[str], log_name: str = "pdiff.log", timeout: float = TIMEOUT_S,
          env: dict[str, str] | None = None) -> str:
    """Run ``cmd`` in ``cwd``; its output, or a test failure with the output's tail."""
    rc, out = _run(cwd, cmd, log_name, timeout, env)
    if rc != 0:
        pytest.fail(f"{' '.join(cmd[3:5])} exited with {rc}:\n{out[-4000:]}")
    return out


def events(version_dir: Path) -> EventAccumulator:
    ea = EventAccumulator(str(version_dir), size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    ea.Reload()
    return ea


def checkpoint_position(path: Path) -> tuple[int, int]:
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    return ckpt["epoch"], ckpt["global_step"]


# ------------------------------------------------------------------------------------------ one plain fit
@pytest.fixture(scope="module")
def fitted(tmp_path_factory, archive_path) -> Path:
    """A finished 2-epoch fit (rollouts after both validations); its working directory."""
    run = tmp_path_factory.mktemp("fit")
    pdiff(run, _command("fit", archive_path))
    return run


def test_fit_logs_rollout_metrics_and_figures(fitted):
    ea = events(fitted / RUN / "version_0")
    scalars = ea.Tags()["scalars"]
    values = {}
    for name in ROLLOUT_METRICS:
        assert f"rollout/{name}" in scalars
        values[name] = np.array([e.value for e in ea.Scalars(f"rollout/{name}")])
        assert len(values[name]) == 2, f"rollout/{name}: expected one value per epoch"
        assert np.isfinite(values[name]).all(), f"rollout/{name}: {values[name]}"
    assert (values["reward_ratio"] > 0).all()
    assert ((values["measure_js_divergence"] >= 0) & (values["measure_js_divergence"] <= math.log(2) + 1e-6)).all()
    assert (values["mean_error_in_measure"] >= 0).all()
    assert (values["qd_score"] > 0).all() and (values["nonfinite_policies"] == 0).all()
    # The originals are rolled out with the same reset keys every time: their score is reproducible.
    assert values["original_qd_score"][0] == values["original_qd_score"][1]
    for tag in ("rollout/measures", "rollout/generated_heatmap"):
        assert tag in ea.Tags()["images"]
        images = ea.Images(tag)
        assert len(images) == 2 and all(im.width > 0 and im.height > 0 for im in images)
    # Replays of two generated policies at each evaluation: animated GIFs (TensorBoard plays them), with their cost.
    for tag in ("rollout/replay_0", "rollout/replay_1"):
        images = ea.Images(tag)
        assert len(images) == 2 and all(im.encoded_image_string[:6] == b"GIF89a" for im in images)
    assert "rollout/replay_2" not in ea.Tags()["images"]
    assert len(ea.Scalars("rollout/replay_seconds")) == 2
    # The usual training metrics are there too.
    assert {"train/loss", "val/loss"} <= set(scalars)


def test_fit_saves_resolved_config_and_hyperparameters(fitted, archive_path):
    version = fitted / RUN / "version_0"
    text = (version / "config.yaml").read_text()
    assert "${" not in text
    config = yaml.safe_load(text)
    assert config["model"]["init_args"]["ghn_hidden"] == 8
    assert config["data"]["init_args"]["archive_path"] == str(archive_path)
    assert config["rollout"]["every_n_epochs"] == 1 and config["trainer"]["default_root_dir"] == str(RUN)

    hparams = load_hparams_from_yaml(version / "hparams.yaml")
    # Model arguments, the sizes linked in from the archive, and the data module's arguments.
    assert (hparams["obs_dim"], hparams["action_dim"], list(hparams["hidden_sizes"])) == (17, 6, [16, 16])
    assert hparams["ghn_hidden"] == 8 and hparams["archive_path"] == str(archive_path)

    content = events(version).PluginTagToContent("hparams")
    session = [plugin_data_pb2.HParamsPluginData.FromString(c) for c in content.values()]
    logged = {k: v for s in session if s.HasField("session_start_info") for k, v in s.session_start_info.hparams.items()}
    assert logged["ghn_hidden"].number_value == 8 and logged["lr"].number_value == pytest.approx(1e-3)


def test_validate_from_an_explicit_checkpoint_file(fitted, archive_path):
    """A VAE checkpoint file re-feeds its hyperparameters; links the VAE does not take (measure_dim) are not among them."""
    rc, out = _run(fitted, _command("validate", archive_path, "--trainer.logger=false",
                                    f"--ckpt_path={fitted / RUN / 'checkpoints' / 'last.ckpt'}"), "validate_file.log")
    assert rc == 0, out[-4000:]
    assert "rollout/reward_ratio" in out


# ------------------------------------------------------------------------------------------ kill and resume
def test_killed_fit_resumes_from_its_last_checkpoint(tmp_path, archive_path):
    last = tmp_path / RUN / "checkpoints" / "last.ckpt"
    proc, log = _start(tmp_path, _command("fit", archive_path, "--trainer.max_epochs=1000"), "killed.log")
    try:
        deadline = time.monotonic() + TIMEOUT_S
        # Checkpoints are written atomically (temporary file, then rename): once it exists it is whole.
        while not last.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        _kill_group(proc)
    assert last.exists(), f"no checkpoint before the kill:\n{log.read_text()[-3000:]}"
    assert proc.returncode == -signal.SIGKILL, f"the fit ended by itself, not killed midway:\n{log.read_text()[-3000:]}"
    epoch, step = checkpoint_position(last)
    assert epoch < 999 and step == (epoch + 1) * STEPS_PER_EPOCH

    out = pdiff(tmp_path, _command("fit", archive_path, f"--trainer.max_epochs={epoch + 2}", "--ckpt_path=last"),
                "resumed.log")
    assert f"Restoring states from the checkpoint path at {last}" in out
    assert checkpoint_position(last) == (epoch + 1, (epoch + 2) * STEPS_PER_EPOCH)
    # The resumed run logs to a new version and trains exactly one more epoch, with a rollout after it.
    resumed = max((tmp_path / RUN).glob("version_*"), key=lambda p: int(p.name.split("_")[1]))
    assert resumed.name != "version_0"
    ea = events(resumed)
    assert {e.value for e in ea.Scalars("epoch")} == {float(epoch + 1)}
    assert min(e.step for e in ea.Scalars("train/loss")) == (epoch + 1) * STEPS_PER_EPOCH
    assert len(ea.Scalars("rollout/reward_ratio")) == 1


def test_the_last_checkpoint_holds_the_final_epoch_off_the_rollout_cadence(tmp_path, archive_path):
    """3 epochs at a rollout (and checkpoint) cadence of 2: last.ckpt is the third epoch, not the second, and
    ``--ckpt_path last`` goes on from there."""
    checkpoints = tmp_path / RUN / "checkpoints"
    pdiff(tmp_path, _command("fit", archive_path, "--trainer.max_epochs=3", "--rollout.every_n_epochs=2"))
    assert checkpoint_position(checkpoints / "last.ckpt")[1] == 3 * STEPS_PER_EPOCH
    assert [p.name for p in checkpoints.glob("latest-*.ckpt")] == ["latest-epoch0002.ckpt"]
    run = next((tmp_path / RUN).glob("version_*"))
    assert len(events(run).Scalars("rollout/reward_ratio")) == 1  # after epoch 2 only: the cadence is unchanged

    out = pdiff(tmp_path, _command("fit", archive_path, "--trainer.max_epochs=4", "--rollout.every_n_epochs=2",
                                   "--ckpt_path=last"), "resumed.log")
    assert f"Restoring states from the checkpoint path at {checkpoints / 'last.ckpt'}" in out
    assert checkpoint_position(checkpoints / "last.ckpt")[1] == 4 * STEPS_PER_EPOCH


def test_resume_restores_the_checkpoint_with_weights_only(tmp_path, fitted, archive_path):
    """``--ckpt_path last`` is read with ``torch.load(weights_only=True)``: TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD, which
    turns off every load that leaves ``weights_only`` unset (and warns), changes nothing."""
    shutil.copytree(fitted / "logs", tmp_path / "logs")
    checkpoints = tmp_path / RUN / "checkpoints"
    assert checkpoint_position(checkpoints / "last.ckpt") == (1, 2 * STEPS_PER_EPOCH)
    out = pdiff(tmp_path, _command("fit", archive_path, "--trainer.max_epochs=3", "--ckpt_path=last"),
                "resumed.log", env=_env(TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD="1"))
    assert f"Restored all states from the checkpoint at {checkpoints / 'last.ckpt'}" in out
    assert "weights_only" not in out, out[-3000:]
    # One more epoch. (Lightning writes it as last-v1.ckpt here: the copied checkpoint names another folder.)
    assert checkpoint_position(checkpoints / "latest-epoch0002.ckpt") == (2, 3 * STEPS_PER_EPOCH)


# ------------------------------------------------------------------------------------------ DDP
def _probe_records(folder: Path) -> dict[tuple[str, int, int], dict]:
    """``(fn, epoch, rank) -> record`` from tests/ddp_probe.py's files."""
    records = {}
    for path in folder.glob("*.json"):
        r = json.loads(path.read_text())
        records[(r["fn"], r["epoch"], r["rank"])] = r
    return records


PROBE = '{"class_path": "ddp_probe.RolloutProbe", "init_args": {"out_dir": "probe"}}'


def _check_ddp_rollouts(run: Path, epochs: int) -> None:
    """The probe's records of a 2-process fit of ``epochs`` epochs and of a single-process ``validate`` of its last
    checkpoint: each epoch's rollout metrics are the same on both ranks, the single process's equal the last
    epoch's bit for bit, and TensorBoard (rank 0) holds the logged values."""
    records = _probe_records(run / "probe")
    assert set(records) == {("fit", e, r) for e in range(epochs) for r in (0, 1)} | {("validate", 0, 0)}
    for epoch in range(epochs):
        rank0, rank1 = records[("fit", epoch, 0)], records[("fit", epoch, 1)]
        assert rank0["world_size"] == rank1["world_size"] == 2
        assert set(rank0["computed"]) == set(ROLLOUT_METRICS)
        assert rank0["computed"] == rank1["computed"], f"epoch {epoch}: ranks disagree"
        # Rank 0 alone renders the replays and logs what they cost; every other value is logged by both ranks.
        shared = {k: v for k, v in rank0["logged"].items() if k != "rollout/replay_seconds"}
        assert shared == rank1["logged"], f"epoch {epoch}: ranks logged different values"
        assert "rollout/replay_seconds" in rank0["logged"]
        for name, value in rank0["computed"].items():
            assert rank0["logged"][f"rollout/{name}"] == float(np.float32(value))
    single, last = records[("validate", 0, 0)], records[("fit", epochs - 1, 0)]
    assert single["world_size"] == 1
    # Bit for bit: each policy sits at the same position of the same fixed-size slice with 1 or 2 processes.
    assert single["computed"] == last["computed"]
    ea = events(max(run.glob("logs/*/version_0")))
    for name, value in last["logged"].items():
        assert ea.Scalars(name)[-1].value == value


@pytest.mark.long
def test_ddp_rollouts_are_identical_on_both_ranks_and_equal_single_process(tmp_path, archive_path):
    pdiff(tmp_path, _command("fit", archive_path, "--trainer.strategy=ddp", "--trainer.devices=2",
                             f"--trainer.callbacks+={PROBE}"), "ddp_fit.log")
    # The same last checkpoint, validated by one process (current_epoch 0 there, so every_n_epochs 1 fires).
    pdiff(tmp_path, _command("validate", archive_path, "--trainer.logger=false", "--ckpt_path=last",
                             f"--trainer.callbacks+={PROBE}"), "single_validate.log")
    assert checkpoint_position(tmp_path / RUN / "checkpoints" / "last.ckpt")[0] == 1
    _check_ddp_rollouts(tmp_path, epochs=2)


#: tests/conf/ldm_tiny.yaml as a text LDM on a tiny random T5, fine-tuned end to end (the default text_lr). A frozen
#: encoder (text_lr 0) passes too (+2.5 min on 2 busy cores); what DDP needs of it is in test_ldm.py's
#: test_every_trainable_parameter_gets_a_gradient_in_every_step.
TEXT_LDM = ("--model.init_args.conditioning=text", f"--model.init_args.text_encoder_config={json.dumps(TINY_T5)}",
            "--data.init_args.use_labels=true")


@pytest.mark.long
@pytest.mark.parametrize("extra", [pytest.param((), id="measures"), pytest.param(TEXT_LDM, id="text")])
def test_ldm_ddp_rollouts_equal_single_process(tmp_path, tiny_models, extra):
    """A 1-epoch LDM fit on 2 processes (DDP refuses to train when a trainable parameter gets no gradient, e.g. the
    UNet's queries of attention over one key), then its checkpoint validated by one process."""
    args = (f"--model.init_args.vae_checkpoint={tiny_models['vae']}", *extra, f"--trainer.callbacks+={PROBE}")
    archive = tiny_models["archive"]
    pdiff(tmp_path, _command("fit", archive, *args, "--trainer.strategy=ddp", "--trainer.devices=2",
                             config=LDM_CONFIG), "ddp_fit.log")
    pdiff(tmp_path, _command("validate", archive, *args, "--trainer.logger=false", "--ckpt_path=last",
                             config=LDM_CONFIG), "single_validate.log")
    _check_ddp_rollouts(tmp_path, epochs=1)
