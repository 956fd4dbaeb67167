"""SIGTERM (Slurm's preemption, ``docker stop``, ``timeout``) stops a command as Ctrl-C does (issue 37): what can be
kept is kept, one line on stderr (``pdiff: terminated: kept ...; to go on, ...``), exit code 143 and no traceback.

The real runs send a real SIGTERM to a real ``pdiff`` process once its output says it is where the signal should
land; nothing waits a fixed time. SIGTERM to ``pdiff archive generate`` is in tests/test_interrupt.py, beside
Ctrl-C's."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from test_interrupt import interrupted_line

from lightning_pdiff import sigint
from lightning_pdiff.cli import interrupt
from lightning_pdiff.cli.main import run_command

TESTS = Path(__file__).resolve().parent
TINY_CONFIG = TESTS / "conf" / "vae_tiny.yaml"
#: Only against a hang: what the test decides never depends on it.
SAFETY_S = 900


def terminated_line(err: str, progress_prefix: str | None = None) -> str:
    """The one line a SIGTERM printed (stderr may also hold a progress bar)."""
    return interrupted_line(err, progress_prefix, word="terminated")


@pytest.fixture
def default_sigterm():
    """SIGTERM as a fresh ``pdiff`` process has it (the system's default), whatever ran before in this process."""
    before = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    yield
    signal.signal(signal.SIGTERM, before)


# ---------------------------------------------------------------------------------------------- the dispatcher
def test_sigterm_stops_a_command_with_143_and_one_line(default_sigterm, capsys):
    def command():
        interrupt.current().keep("the first half")
        signal.getsignal(signal.SIGTERM)(signal.SIGTERM, None)  # the handler, run where a real SIGTERM runs it
        raise AssertionError("not stopped")

    assert run_command(command) == 143
    assert terminated_line(capsys.readouterr().err) == ("pdiff: terminated: kept the first half; to go on, run the "
                                                        "same command again")
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # the default is back after the command


def test_a_sigterm_lightning_took_stops_the_next_step_or_the_end(default_sigterm, capsys):
    """While Lightning's own handler is installed (a fit), it calls pdiff's: nothing is raised on the spot (Lightning
    stops at the end of the batch), but a long loop stops at its next step, and a command that finishes anyway still
    exits 143."""
    steps = []

    def lightnings_handler(ours: Callable) -> Callable:
        return lambda signum, frame: ours(signum, frame)

    def command(loop: bool):
        ours = signal.getsignal(signal.SIGTERM)
        signal.signal(signal.SIGTERM, lightnings_handler(ours))
        signal.getsignal(signal.SIGTERM)(signal.SIGTERM, None)  # returns: Lightning takes it from here
        signal.signal(signal.SIGTERM, ours)  # Lightning's teardown
        steps.append("after the signal")
        for step in range(3 if loop else 0):
            sigint.check()
            steps.append(step)

    assert run_command(lambda: command(loop=True)) == 143
    assert steps == ["after the signal"]
    assert terminated_line(capsys.readouterr().err).startswith("pdiff: terminated: nothing was kept")
    assert run_command(lambda: command(loop=False)) == 143
    assert terminated_line(capsys.readouterr().err).startswith("pdiff: terminated: nothing was kept")


def test_lightnings_sigterm_exception_exits_143_and_ctrl_c_still_130(capsys):
    from lightning.pytorch.utilities.exceptions import SIGTERMException

    def lightning_stops_the_fit():
        raise SIGTERMException  # a SystemExit whose code is None: it used to end pdiff with 0

    assert run_command(lightning_stops_the_fit) == 143
    assert terminated_line(capsys.readouterr().err).startswith("pdiff: terminated: ")

    def lightning_after_our_terminated():
        try:
            raise sigint.Terminated
        except KeyboardInterrupt:
            sys.exit(1)  # what Lightning 2.6 does after its graceful shutdown

    assert run_command(lightning_after_our_terminated) == 143
    capsys.readouterr()

    def ctrl_c():
        raise KeyboardInterrupt

    assert run_command(ctrl_c) == 130
    assert capsys.readouterr().err.startswith("pdiff: interrupted: ")
    assert not interrupt.interrupted(SystemExit(0)) and not interrupt.terminated(KeyboardInterrupt())


# --------------------------------------------------------------------------------------- real signals
def _start(cmd: list[str], cwd: Path, env: dict[str, str] | None = None) -> tuple[subprocess.Popen, Path, Path]:
    """Start ``cmd`` with SIGINT and SIGTERM at their defaults (as an interactive ``pdiff`` has them, whatever runs
    this test); its stdout and stderr go to files read while it runs."""
    out, err = cwd / "stdout.txt", cwd / "stderr.txt"

    def defaults():
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    with open(out, "w") as o, open(err, "w") as e:
        proc = subprocess.Popen(cmd, stdout=o, stderr=e, cwd=cwd, env={**os.environ, **(env or {})},
                                preexec_fn=defaults)
    return proc, out, err


def _wait_for(proc: subprocess.Popen, ready: Callable[[], bool], err: Path) -> None:
    """Until ``ready()``; a failure if the process ends first (the safety deadline only guards against a hang)."""
    deadline = time.monotonic() + SAFETY_S
    while not ready():
        if proc.poll() is not None:
            pytest.fail(f"exited with {proc.returncode} before it was ready:\n{err.read_text()[-3000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"not ready after {SAFETY_S} s:\n{err.read_text()[-3000:]}")
        time.sleep(0.05)


def _terminate(proc: subprocess.Popen) -> int:
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=SAFETY_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise


FIT = ["--trainer.max_epochs=3", "--trainer.limit_train_batches=2", "--trainer.limit_val_batches=1",
       "--trainer.logger=false"]


@pytest.mark.slow
def test_sigterm_to_fit_keeps_the_current_state_as_last_ckpt_and_resume_goes_on(tmp_path):
    """Lightning 2.6 turns SIGTERM into a ``SystemExit`` without a code: pdiff used to exit 0, keeping nothing past
    the last epoch's checkpoint. Now the state at the signal (epoch 1, after its first batch) is ``last.ckpt``."""
    from lightning_pdiff.archive import PolicySpec, save_archive
    from lightning_pdiff.testing.fixtures import make_archive

    archive = make_archive(30, PolicySpec(17, 6, (16, 16)), grid_dims=(10, 10), seed=0, episode_length=50)
    save_archive(archive, tmp_path / "a.safetensors")
    cmd = [sys.executable, "-m", "lightning_pdiff.cli.main", "fit", "--config", str(TINY_CONFIG),
           "--data.init_args.archive_path=a.safetensors", *FIT]
    marker = "waiting for SIGTERM"
    proc, out, err = _start([*cmd, "--trainer.callbacks+=lightning_pdiff.testing.callbacks.WaitForSigterm",
                             "--trainer.callbacks.init_args.epoch=1"], tmp_path, {"OMP_NUM_THREADS": "1"})
    _wait_for(proc, lambda: marker in out.read_text(), err)
    assert _terminate(proc) == 143
    last = tmp_path / "logs" / "vae_tiny" / "checkpoints" / "last.ckpt"
    text = err.read_text()
    # Lightning's start-up lines come before; its own "[rank: 0] Received SIGTERM: 15" is not printed.
    said = [line for line in text.splitlines() if line.startswith("pdiff:") or "SIGTERM" in line]
    assert said == [f"pdiff: terminated: kept the checkpoint {last} (epoch 1); to go on, run the same command with "
                    "--ckpt_path last"] and "Traceback" not in text, text
    kept = torch.load(last, map_location="cpu", weights_only=True)
    assert (kept["epoch"], kept["global_step"]) == (1, 3)  # epoch 0's 2 steps and the one step of epoch 1

    resumed = subprocess.run([*cmd, "--ckpt_path", "last"], capture_output=True, text=True, cwd=tmp_path,
                             timeout=SAFETY_S, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"Restored all states from the checkpoint at {last}" in resumed.stdout + resumed.stderr
    final = torch.load(last, map_location="cpu", weights_only=True)
    assert final["global_step"] == 6  # 3 epochs of 2 steps: the resumed fit did the 3 left, not 6 of its own


@pytest.mark.slow
def test_sigterm_to_an_evaluation_command_exits_143_with_one_line(tmp_path):
    from conftest import EVAL_ROLLOUT_ARGS

    from lightning_pdiff.archive import PolicySpec, save_archive
    from lightning_pdiff.testing.fixtures import make_archive

    archive = make_archive(30, PolicySpec(17, 6, (16, 16)), grid_dims=(10, 10), seed=0, episode_length=50)
    save_archive(archive, tmp_path / "a.safetensors")
    report = tmp_path / "pca" / "report.json"
    # 600 rollout passes (200 seeds), of which the signal comes during the first few.
    cmd = [sys.executable, "-m", "lightning_pdiff.cli.main", "evaluate", "baseline", "--archive", "a.safetensors",
           "--components", "4", "--out", "pca", "--no-tensorboard", "--seeds", *map(str, range(200)),
           *EVAL_ROLLOUT_ARGS]
    proc, _, err = _start(cmd, tmp_path, {"PDIFF_CACHE_DIR": str(tmp_path / "cache")})
    _wait_for(proc, lambda: "reconstruct:" in err.read_text(), err)  # its progress bar: the rollouts have begun
    assert _terminate(proc) == 143
    line = terminated_line(err.read_text(), progress_prefix="reconstruct:")
    assert line.endswith("; to go on, run the same command again") or "in the cache" in line
    assert not report.exists()
