"""``pdiff archive grow``: the LDM fills cells of its own archive; origins recorded, evaluations counted exactly,
a killed run resumes, an unfinished run is not started over, bad input is refused in one line."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from lightning_pdiff.archive import ArchiveError, load_archive, save_archive
from lightning_pdiff.archive.native import ORIGINS, elite_origins
from lightning_pdiff.cli.main import main
from lightning_pdiff.qd.generator import eval_seed
from lightning_pdiff.qd.grow import choose_targets, frontier_cells, weak_cells
from lightning_pdiff.testing.fixtures import make_archive

#: The tiny archive's episodes are 50 steps: with 2 episodes and chunks of 4 this is EVAL_ROLLOUT_ARGS' compiled
#: shape (tests/conftest.py).
GROW = ["archive", "grow", "--batch-size", "4", "--episodes", "2", "--chunk-size", "4", "--checkpoint-every", "1"]


def grow_args(tiny_models, out, evaluations: int, *extra: str, checkpoint: str = "ldm", archive=None) -> list[str]:
    return [*GROW, "--checkpoint", str(tiny_models[checkpoint]), "--archive", str(archive or tiny_models["archive"]),
            "--evaluations", str(evaluations), "--out", str(out), *extra]


@pytest.fixture(scope="module")
def start_path(tiny_models, tmp_path_factory):
    """The tiny LDM's training archive without its elites in the middle of the grid (both measures in [0.25, 0.75]):
    the tiny model's policies stand for 50 steps, their measures near (0.46, 0.48), so they land in the emptied middle
    and the archive grows."""
    archive = load_archive(tiny_models["archive"])
    keep = np.flatnonzero(~((archive.measures > 0.25) & (archive.measures < 0.75)).all(1))
    return save_archive(archive.select(keep), tmp_path_factory.mktemp("start") / "start.safetensors")


def cells(archive) -> set[int]:
    return set(archive.cell_indices().tolist())


# ------------------------------------------------------------------------------------------ target cells
def test_target_strategies_ask_for_empty_cells_where_they_say():
    rng = np.random.default_rng(0)
    dims = (5, 5)
    filled = np.array([6, 7, 8])  # row 1, columns 1-3
    ring = {0, 1, 2, 3, 4, 5, 9, 10, 11, 12, 13, 14}
    assert set(frontier_cells(filled, dims).tolist()) == ring
    for strategy, allowed in (("frontier", ring), ("uniform", set(range(25)) - {6, 7, 8})):
        asked = choose_targets(filled, dims, 200, strategy, rng)
        assert len(asked) == 200 and set(asked.tolist()) == allowed
    # neighbours: the nearest empty cell of a random elite, here always one of the 8 cells next to the row.
    asked = set(choose_targets(filled, dims, 300, "neighbours", rng).tolist())
    assert asked <= {1, 2, 3, 5, 9, 11, 12, 13} and len(asked) >= 6
    assert len(choose_targets(np.arange(25), dims, 4, "uniform", rng)) == 0  # a full grid has nothing to ask for
    assert len(set(choose_targets(np.array([], np.int64), dims, 100, "frontier", rng).tolist())) > 10  # no elite


def test_weak_cells_are_the_low_objectives_and_the_fallen():
    got = weak_cells(np.array([10, 11, 12, 13]), np.array([1.0, 5.0, 9.0, 7.0]), np.array([50, 50, 50, 20]), 50, 0.25)
    assert sorted(got.tolist()) == [10, 13]


def test_origins_are_optional_per_elite_codes_in_the_native_file(tmp_path):
    archive = make_archive(6, grid_dims=(10, 10), seed=1)
    assert elite_origins(archive) == ["archive"] * 6  # files without the field: every elite is the archive's
    archive.extras["origin"] = np.array([0, 1, 2, 1, 0, 2], np.uint8)
    back = load_archive(save_archive(archive, tmp_path / "a.safetensors"))
    assert elite_origins(back) == [ORIGINS[i] for i in (0, 1, 2, 1, 0, 2)]
    archive.extras["origin"] = np.array([0, 1, 7, 1, 0, 2], np.uint8)
    with pytest.raises(ArchiveError, match="codes outside"):
        elite_origins(archive)


def test_archive_info_counts_the_origins(tmp_path, capsys):
    archive = make_archive(6, grid_dims=(10, 10), seed=1)
    plain = save_archive(archive, tmp_path / "plain.safetensors")
    archive.extras["origin"] = np.array([0, 1, 2, 1, 0, 1], np.uint8)
    grown = save_archive(archive, tmp_path / "grown.safetensors")
    assert main(["archive", "info", str(grown)]) == 0
    assert "origins       archive 2, model 3, emitter 1 " in capsys.readouterr().out
    assert main(["archive", "info", str(grown), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["origins"] == {"archive": 2, "model": 3, "emitter": 1}
    assert main(["archive", "info", str(plain)]) == 0
    assert "origins" not in capsys.readouterr().out  # a file that records none


# ------------------------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def grown(tiny_models, start_path, tmp_path_factory):
    """10 evaluations (batches of 4, 4 and 2) of the tiny LDM on a part of its own archive."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("grow") / "grown.safetensors"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(grow_args(tiny_models, out, 10, archive=start_path)) == 0
    return out, printed.getvalue()


@pytest.mark.slow
def test_grow_counts_exactly_keeps_every_cell_and_records_origins(start_path, grown):
    out, printed = grown
    start, archive = load_archive(start_path), load_archive(out).validate()
    assert len(archive) > len(start)
    state = archive.metadata["grow_state"]
    assert state["evaluations"] == 10
    assert [row["evaluations"] for row in archive.metadata["history"]] == [4, 8, 10]
    assert [row["step_source"] for row in archive.metadata["history"]] == ["model"] * 3
    assert cells(start) <= cells(archive)  # a grown archive never loses a cell
    assert state["totals"]["new_cells"] == len(archive) - len(start)
    origins = np.array(elite_origins(archive))
    assert set(origins) <= {"archive", "model"} and archive.metadata["origins"] == list(ORIGINS)
    # The starting elites still there are the starting archive's, bit for bit.
    kept = np.flatnonzero(origins == "archive")
    by_cell = {c: i for i, c in enumerate(start.cell_indices())}
    rows = [by_cell[c] for c in archive.cell_indices()[kept]]
    np.testing.assert_array_equal(np.asarray(archive.params)[kept], np.asarray(start.params)[rows])
    replaced = len(start) - len(kept)
    assert replaced <= state["totals"]["improved"]
    # Survivors only, evaluated with the iteration's reset keys.
    made = origins == "model"
    assert (archive.extras["min_length"][made] == 50).all()
    assert set(archive.extras["eval_seed"][made].tolist()) <= {eval_seed(0, i) for i in range(3)}
    assert 0 <= state["totals"]["hits"] <= state["totals"]["empty_requests"] <= 10
    line = printed.strip().splitlines()[-1]
    assert line.startswith(f"wrote {out}: {len(archive)} elites ({len(kept)} from the archive, {int(made.sum())} "
                           "from the model, 0 from the emitters)")
    assert f"10 evaluations: {state['totals']['new_cells']} new cells" in line


@pytest.mark.slow
def test_model_elites_reproduce_with_their_seed_and_decoded_normaliser(grown):
    from lightning_pdiff.evaluation.evaluator import Evaluator

    out, _ = grown
    archive = load_archive(out)
    made = np.flatnonzero(np.array(elite_origins(archive)) == "model")[:4]
    assert len(made)
    ev = Evaluator("walker2d", archive.spec, num_policies=4, num_episodes=2, episode_length=50, chunk_size=4)
    res = ev.evaluate(np.asarray(archive.params)[made], archive.obs_mean[made], archive.obs_var[made],
                      seed=archive.extras["eval_seed"][made])
    np.testing.assert_allclose(res.objectives, archive.objectives[made], rtol=1e-3, atol=0.5)
    np.testing.assert_allclose(res.measures, archive.measures[made], atol=0.02)


@pytest.mark.slow
def test_mix_alternates_the_model_with_cma_mae_emitters(tiny_models, start_path, tmp_path):
    out = tmp_path / "mixed.safetensors"
    assert main(grow_args(tiny_models, out, 16, "--mix", archive=start_path)) == 0
    archive = load_archive(out)
    history = archive.metadata["history"]
    assert [row["step_source"] for row in history] == ["model", "cma_mae"] * 2
    assert archive.metadata["grow_state"]["evaluations"] == 16
    assert set(elite_origins(archive)) <= {"archive", "model", "emitter"}
    assert cells(load_archive(start_path)) <= cells(archive)


@pytest.mark.slow
def test_a_killed_run_resumes_and_a_fresh_run_over_its_checkpoint_is_refused(tiny_models, tmp_path, capsys):
    run, logs = tmp_path / "run", tmp_path / "logs"
    run.mkdir()
    logs.mkdir()
    out, ckpt = run / "g.safetensors", run / "g.ckpt.safetensors"
    cmd = [sys.executable, "-m", "lightning_pdiff.cli.main", *grow_args(tiny_models, out, 100_000)]
    with open(logs / "stderr", "w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, cwd=tmp_path)
        deadline = time.monotonic() + 600
        while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        alive = proc.poll() is None
        proc.send_signal(signal.SIGKILL)  # no handler runs: only what was on disk survives
        proc.wait(timeout=60)
    assert alive and ckpt.exists(), (logs / "stderr").read_text()[-2000:]
    saved = load_archive(ckpt)
    done = saved.metadata["grow_state"]["evaluations"]
    assert done >= 4 and done % 4 == 0 and not out.exists()

    # The same command without --resume would start over and write over the checkpoint: refused.
    before = ckpt.read_bytes()
    capsys.readouterr()
    assert main(grow_args(tiny_models, out, done + 6)) == 2
    assert capsys.readouterr().err == (f"pdiff: error: {ckpt}: the checkpoint of an unfinished run of {out} exists "
                                       "(pass --resume to go on from it, or --overwrite to start again and replace "
                                       "it)\n")
    assert ckpt.read_bytes() == before

    assert main(grow_args(tiny_models, out, done + 6, "--resume")) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0] == f"resumed growing from {ckpt} at {done} of {done + 6} evaluations ({len(saved)} elites)"
    final = load_archive(out)
    assert final.metadata["grow_state"]["evaluations"] == done + 6
    assert [row["evaluations"] for row in final.metadata["history"]][-2:] == [done + 4, done + 6]
    assert cells(saved) <= cells(final)


# ------------------------------------------------------------------------------------------------ refusals
@pytest.mark.parametrize("extra, checkpoint, problem", [
    (("--weak-share", "1.5"), "ldm", "pdiff: error: --weak-share and --weak-quantile must lie in [0, 1]"),
    (("--targets", "edges"), "ldm", "pdiff: error: --targets: invalid choice: 'edges' (choose from"),
    ((), "vae", "is a VAE checkpoint, which cannot sample policies on its own"),
    ((), "ldm_text", "is a text-conditioned LDM; growing asks for the measures of cells"),
])
def test_bad_input_is_one_line_and_exit_2(tiny_models, tmp_path, capsys, extra, checkpoint, problem):
    out = tmp_path / "g.safetensors"
    assert main(grow_args(tiny_models, out, 8, *extra, checkpoint=checkpoint)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pdiff: error: ") and problem in err[0], err
    assert list(tmp_path.iterdir()) == []


def test_zero_evaluations_and_a_missing_archive_are_refused(tiny_models, tmp_path, capsys):
    out = tmp_path / "g.safetensors"
    assert main(grow_args(tiny_models, out, 0)) == 2
    assert capsys.readouterr().err == "pdiff: error: --evaluations must be at least 1, got 0\n"
    args = grow_args(tiny_models, out, 8)
    args[args.index("--archive") + 1] = str(tmp_path / "missing.safetensors")
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.safetensors" in err[0]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_sigterm_keeps_the_checkpoint_and_says_how_to_go_on(tiny_models, tmp_path):
    out, ckpt = tmp_path / "g.safetensors", tmp_path / "g.ckpt.safetensors"
    cmd = [sys.executable, "-m", "lightning_pdiff.cli.main", *grow_args(tiny_models, out, 100_000)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            preexec_fn=lambda: signal.signal(signal.SIGTERM, signal.SIG_DFL))
    deadline = time.monotonic() + 600
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert ckpt.exists() and proc.poll() is None
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=600)  # a loaded machine may be inside a rollout when the signal comes
    assert proc.returncode == 143 and "Traceback" not in err
    lines = [s for part in err.split("\n") for s in part.split("\r") if s.strip() and not s.startswith("grow")]
    saved = load_archive(ckpt)
    done = saved.metadata["grow_state"]["evaluations"]
    assert lines == [f"pdiff: terminated: kept the checkpoint {ckpt} ({done} of 100000 evaluations, {len(saved)} "
                     "elites); to go on, run the same command with --resume"]
    assert not out.exists()
