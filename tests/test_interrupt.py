"""Ctrl-C, as a user meets it (issue 26): every long command stops with one line on stderr saying what was kept and
how to go on, exit code 130 and no traceback, and leaves no half-written file (SIGTERM, exit code 143: also
tests/test_sigterm.py).

A real SIGINT, and a real SIGTERM, go to a real ``pdiff archive generate`` process; ``pdiff fit`` is interrupted where
Ctrl-C would stop it (a ``KeyboardInterrupt`` inside the training loop, which Lightning handles itself)."""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lightning_pdiff.cli import interrupt
from lightning_pdiff.cli.main import main, run_command

TESTS = Path(__file__).resolve().parent
TINY_CONFIG = TESTS / "conf" / "vae_tiny.yaml"


def interrupted_line(err: str, progress_prefix: str | None = None, word: str = "interrupted") -> str:
    """The one line an interruption printed (stderr may also hold a progress bar, split on its carriage returns);
    ``word``: ``terminated`` after SIGTERM."""
    assert "Traceback" not in err, err
    lines = [line for part in err.split("\n") for line in part.split("\r") if line.strip()]
    if progress_prefix is not None:
        lines = [line for line in lines if not line.startswith(progress_prefix)]
    assert len(lines) == 1 and lines[0].startswith(f"pdiff: {word}: "), err
    return lines[0]


# ------------------------------------------------------------------------------------------------ the message
def test_the_line_joins_what_was_kept_and_asks_lazily():
    progress = interrupt.Progress()
    assert progress.line() == "pdiff: interrupted: nothing was kept; to go on, run the same command again"
    state = {"iteration": None}
    progress.keep(lambda: None if state["iteration"] is None else f"the checkpoint c.ckpt (iteration {state['iteration']})")
    progress.go_on(lambda: f"run {progress.command} with --resume" if state["iteration"] else None)
    assert "nothing was kept" in progress.line()
    state["iteration"] = 4
    progress.keep("the cache", key="cache")
    assert progress.line() == ("pdiff: interrupted: kept the checkpoint c.ckpt (iteration 4) and the cache; to go on, "
                               "run the same command with --resume")
    progress.keep(None, key="cache")
    progress.go_on("do this", default=True)  # a default gives way to the command's own advice
    assert progress.line().endswith("(iteration 4); to go on, run the same command with --resume")


def test_lightnings_exit_while_handling_ctrl_c_counts_as_ctrl_c():
    def lightning_style():
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            sys.exit(1)  # what Lightning 2.6 does after its graceful shutdown

    with pytest.raises(SystemExit) as e:
        lightning_style()
    assert interrupt.interrupted(e.value) and interrupt.interrupted(KeyboardInterrupt())
    assert not interrupt.interrupted(SystemExit(0)) and not interrupt.interrupted(ValueError())


def test_notes_outside_pdiff_go_nowhere():
    interrupt.current().keep("x")  # a library call outside a command: no error, nothing kept anywhere
    with interrupt.watch() as progress:
        assert interrupt.current() is progress
    assert interrupt.current() is not progress


# ---------------------------------------------------------------------------------------------- the dispatcher
def test_a_command_stopped_by_ctrl_c_exits_130_with_one_line(capsys):
    def command():
        interrupt.current().keep("the first half")
        # As Lightning leaves it after an interrupted fit: SIGINT ignored.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            sys.exit(1)

    before = signal.getsignal(signal.SIGINT)
    assert run_command(command) == 130
    assert interrupted_line(capsys.readouterr().err) == ("pdiff: interrupted: kept the first half; to go on, run the "
                                                         "same command again")
    assert signal.getsignal(signal.SIGINT) is before  # the caller gets its Ctrl-C back
    def ctrl_c():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # --debug: the traceback
        run_command(ctrl_c, debug=True)


@pytest.mark.parametrize("where", ["gc callback", "finaliser"])
def test_a_ctrl_c_swallowed_by_python_still_stops_the_next_step_and_prints_nothing_else(monkeypatch, capsys, where):
    """Python drops an exception raised inside a garbage-collector callback (JAX registers one) or an object's
    ``__del__`` (numba's and llvmlite's finalisers), printing "Exception ignored in: ..." and a traceback: a Ctrl-C
    that lands there must still stop a long loop at its next step, as ``pdiff archive generate`` once ran on without
    it, and the user sees only pdiff's one line."""
    import gc

    from lightning_pdiff import sigint

    # Python's own hook, which prints "Exception ignored in: ..." on stderr (pytest puts in one of its own).
    monkeypatch.setattr(sys, "unraisablehook", sys.__unraisablehook__)
    steps = []

    def press_ctrl_c_here(*args):
        signal.getsignal(signal.SIGINT)(signal.SIGINT, None)  # the handler, run where a real SIGINT may run it

    class Finaliser:
        def __del__(self):
            press_ctrl_c_here()

    def command():
        if where == "gc callback":
            def once(phase, info):
                gc.callbacks.remove(once)
                press_ctrl_c_here()

            gc.callbacks.append(once)
            gc.collect()
        else:
            Finaliser()  # dropped at once: its __del__ runs here
        steps.append("went on")  # Python went on after dropping the KeyboardInterrupt
        for step in range(3):
            sigint.check()
            steps.append(step)

    # As a fresh `pdiff` process has it (an earlier test in this process may have left SIGINT ignored).
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        assert run_command(command) == 130
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)
    assert steps == ["went on"]
    # interrupted_line: one line, no "Exception ignored" and no traceback.
    assert interrupted_line(capsys.readouterr().err).startswith("pdiff: interrupted: nothing was kept")
    assert sys.unraisablehook is sys.__unraisablehook__  # Python's own hook is back after the command
    sigint.check()  # nothing pending once the command is over


def test_reconstruct_keeps_the_cached_rollout_passes(tmp_path):
    from lightning_pdiff.cli.reconstruct import _cache

    args = argparse.Namespace(no_rollout_cache=False, rollout_cache=tmp_path / "cache")
    with interrupt.watch() as progress:
        cache = _cache(args)
        assert "nothing was kept" in progress.line()
        cache.put("a" * 64, {"x": np.zeros(2)})
        line = progress.line()
    assert f"kept 1 rollout pass(es) of the archive's own policies in the cache {tmp_path / 'cache'} (1 new)" in line
    assert line.endswith("run the same command: it reads the cached passes back instead of rolling them out again")


# --------------------------------------------------------------------------------------- real interruptions
GENERATE = ["archive", "generate", "--env", "hopper", "--grid", "10", "--batch-size", "4", "--episodes", "1",
            "--episode-length", "20", "--checkpoint-every", "1"]


@pytest.mark.slow
@pytest.mark.parametrize("signum, code, word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")])
def test_a_signal_stops_generate_keeping_its_checkpoint_and_resume_goes_on(tmp_path, signum, code, word):
    """Ctrl-C, and SIGTERM (Slurm's preemption, ``docker stop``), keep the checkpoint; ``--resume`` goes on from it."""
    from lightning_pdiff.archive import load_archive

    out = tmp_path / "hopper.safetensors"
    ckpt = tmp_path / "hopper.ckpt.safetensors"
    cmd = [sys.executable, "-m", "lightning_pdiff.cli.main", *GENERATE, "--iterations", "10000", "--out", str(out)]
    # A shell starts background jobs with SIGINT ignored, and Python keeps an ignored SIGINT ignored: give the child
    # the default disposition, as an interactive `pdiff` has, whatever runs this test.
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            preexec_fn=lambda: signal.signal(signum, signal.SIG_DFL))
    deadline = time.monotonic() + 300
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert ckpt.exists(), proc.communicate()[1] if proc.poll() is not None else "no checkpoint within 300 s"
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=300)  # a loaded machine may be inside a compile when the signal comes
    assert proc.returncode == code
    line = interrupted_line(err, progress_prefix="CMA-MAE", word=word)
    saved = load_archive(ckpt)
    iteration = saved.metadata["generator_state"]["iteration"]
    assert 1 <= iteration < 10000
    assert line == (f"pdiff: {word}: kept the checkpoint {ckpt} (iteration {iteration} of 10000, {len(saved)} "
                    "elites); to go on, run the same command with --resume")
    assert not out.exists()  # no archive where a finished one is expected
    assert sorted(p.name for p in tmp_path.iterdir()) == [ckpt.name]  # and no temporary file

    resumed = subprocess.run([*cmd[:-4], "--iterations", str(iteration + 2), "--out", str(out), "--resume"],
                             capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert resumed.stdout.splitlines()[0] == (f"resumed CMA-MAE from {ckpt} at iteration {iteration} of "
                                              f"{iteration + 2} ({len(saved)} elites)")
    assert load_archive(out).metadata["generator_state"]["iteration"] == iteration + 2


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:LightningCLI's args parameter")
def test_an_interrupted_fit_names_its_last_checkpoint(tmp_path, monkeypatch, capsys):
    """Lightning catches Ctrl-C in the training loop and exits with 1; pdiff makes that 130 and one line. The fit's
    FitInterruptNote (given here on the command line) names the checkpoint."""
    from lightning_pdiff.archive import PolicySpec, save_archive
    from lightning_pdiff.testing.fixtures import make_archive

    monkeypatch.chdir(tmp_path)
    archive = make_archive(30, PolicySpec(17, 6, (16, 16)), grid_dims=(10, 10), seed=0, episode_length=50)
    save_archive(archive, tmp_path / "a.safetensors")
    argv = ["fit", "--config", str(TINY_CONFIG), "--data.init_args.archive_path=a.safetensors",
            "--trainer.max_epochs=3", "--trainer.limit_train_batches=1", "--trainer.limit_val_batches=1",
            "--trainer.logger=false",
            "--trainer.callbacks+=lightning_pdiff.cli.interrupt_fit.FitInterruptNote",
            "--trainer.callbacks+=lightning_pdiff.testing.callbacks.InterruptAtEpoch",
            "--trainer.callbacks.init_args.epoch=1"]
    assert main(argv) == 130
    err = capsys.readouterr().err
    last = tmp_path / "logs" / "vae_tiny" / "checkpoints" / "last.ckpt"
    assert last.is_file()
    lines = [line for line in err.splitlines() if line.startswith("pdiff:") or "KeyboardInterrupt" in line]
    assert lines == [f"pdiff: interrupted: kept the checkpoint {last} (epoch 0); to go on, run the same command with "
                     "--ckpt_path last"] and "Traceback" not in err
