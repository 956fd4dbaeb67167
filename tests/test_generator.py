"""The MAP-Elites generator: coverage rises, elites are reproducible, a killed run resumes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lightning_pdiff.archive import ArchiveError, load_archive
from lightning_pdiff.cli.main import main
from lightning_pdiff.qd.generator import ArchiveGenerator, GeneratorConfig, RunningObsStats

# One small shape for every test here, so the rollout compiles once.
CFG = GeneratorConfig(
    env="walker2d", grid_dims=(10, 10), iterations=6, batch_size=8, episodes=2, episode_length=100,
    seed=0, checkpoint_every=2, param_dtype="float16", algorithm="iso_line",
)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen") / "a.safetensors"
    gen = ArchiveGenerator(CFG, out, progress=False)
    gen.step()
    first = gen.archive.stats.coverage
    gen.run()
    return gen, first, out


def test_coverage_rises_and_archive_records_how_it_was_made(finished):
    gen, first, out = finished
    archive = load_archive(out)
    assert archive.coverage > first > 0
    assert archive.env.name == "walker2d" and archive.env.backend == "spring" and archive.env.episode_length == 100
    assert archive.metadata["generator_config"]["episodes"] == 2
    assert archive.metadata["generator_state"]["evaluations"] == 6 * 8
    assert len(np.unique(archive.extras["eval_seed"])) > 1  # fresh reset keys each iteration
    assert archive.traj_lengths.max() <= 100


def test_elites_reproduce_with_their_own_seeds_and_normalisers(finished):
    """Stored float16 parameters, seeds and normalisers give back the stored objectives and measures."""
    from lightning_pdiff.evaluation.evaluator import Evaluator

    gen, _, out = finished
    archive = load_archive(out)
    ev = Evaluator("walker2d", archive.spec, num_policies=8, num_episodes=2, episode_length=100)
    res = ev.evaluate(np.asarray(archive.params), archive.obs_mean, archive.obs_var, seed=archive.extras["eval_seed"])
    # Batch positions differ from generation, which moves results slightly on CPU XLA (see evaluator docs).
    np.testing.assert_allclose(res.objectives, archive.objectives, rtol=1e-3, atol=0.5)
    np.testing.assert_allclose(res.measures, archive.measures, atol=0.02)


def test_killed_run_resumes_from_its_checkpoint(tmp_path, monkeypatch, capsys):
    out = tmp_path / "r.safetensors"
    gen = ArchiveGenerator(CFG, out, progress=False)
    real_step = gen.step

    def dying_step():
        if gen.iteration == 5:
            raise KeyboardInterrupt
        real_step()

    monkeypatch.setattr(gen, "step", dying_step)
    with pytest.raises(KeyboardInterrupt):
        gen.run()
    ckpt = gen.checkpoint_path
    assert ckpt.exists() and not out.exists()
    saved = load_archive(ckpt)
    assert saved.metadata["generator_state"]["iteration"] == 4

    # The same command again without --resume once started over and wrote iteration 1 over this checkpoint.
    before = ckpt.read_bytes()
    command = ["archive", "generate", "--env", "walker2d", "--grid", "10", "10", "--iterations", "6", "--batch-size",
               "8", "--episodes", "2", "--episode-length", "100", "--checkpoint-every", "2", "--float16",
               "--algorithm", "iso_line", "--out", str(out)]
    capsys.readouterr()
    assert main(command) == 2
    assert capsys.readouterr().err == (f"pdiff: error: {ckpt}: the checkpoint of an unfinished run of {out} exists "
                                       "(pass --resume to go on from it, or --overwrite to start again and replace "
                                       "it)\n")
    assert ckpt.read_bytes() == before and not out.exists()
    assert ArchiveGenerator(CFG, out, overwrite=True, progress=False).iteration == 0  # --overwrite starts again

    resumed = ArchiveGenerator(CFG, out, resume=True, progress=False)
    assert resumed.iteration == 4 and len(resumed.archive) == len(saved)
    np.testing.assert_allclose(resumed.obs_stats.mean, saved.metadata["generator_state"]["obs_stats"]["mean"])
    final = resumed.run()
    assert resumed.iteration == 6 and resumed.evaluations == 6 * 8
    assert len(final) >= len(saved)  # MAP-Elites never loses a cell
    assert load_archive(out).metadata["generator_state"]["iteration"] == 6


def test_resume_refuses_a_checkpoint_with_other_settings(tmp_path, finished):
    gen, _, out = finished
    other = dataclasses.replace(CFG, seed=1)
    with pytest.raises(ArchiveError, match=r"different settings \(seed: 0 in the checkpoint, 1 now\)"):
        ArchiveGenerator(other, out.with_name("a.safetensors"), resume=True, overwrite=True, progress=False)


def test_running_obs_stats_merge_matches_numpy():
    rng = np.random.default_rng(0)
    chunks = [rng.normal(2.0, 3.0, (n, 4)) for n in (10, 50, 7)]
    stats = RunningObsStats(4)
    for c in chunks:
        stats.update(np.array([len(c)]), c.sum(0, keepdims=True), (c**2).sum(0, keepdims=True))
    allx = np.concatenate(chunks)
    np.testing.assert_allclose(stats.mean, allx.mean(0))
    np.testing.assert_allclose(stats.var, allx.var(0))


def test_history_platform_and_survival_are_recorded(finished):
    gen, _, out = finished
    archive = load_archive(out)
    history = archive.metadata["history"]
    assert [row["iteration"] for row in history] == [2, 4, 6]  # every checkpoint, and the end
    assert history[-1]["evaluations"] == 6 * 8 and history[-1]["elites"] == len(archive)
    assert all(a["coverage"] <= b["coverage"] for a, b in zip(history, history[1:]))
    alive = np.mean(archive.extras["min_length"] >= CFG.episode_length)
    assert history[-1]["alive_share"] == pytest.approx(alive)
    assert (archive.extras["min_length"] <= archive.traj_lengths).all()
    assert archive.metadata["platform"]["packages"]["brax"] and archive.metadata["platform"]["cpu"]["model"]


def test_resume_without_a_checkpoint_never_replaces_a_finished_archive(finished):
    """--resume with the checkpoint gone used to start over and swap the finished archive for a new one."""
    gen, _, out = finished
    copy = out.with_name("finished_copy.safetensors")
    copy.write_bytes(out.read_bytes())
    before = copy.read_bytes()
    with pytest.raises(FileExistsError, match="checkpoint .* is missing"):
        ArchiveGenerator(CFG, copy, resume=True, progress=False)
    assert copy.read_bytes() == before


def test_zero_iterations_is_refused():
    with pytest.raises(ValueError, match="at least 1"):
        dataclasses.replace(CFG, iterations=0)


def test_cma_mae_runs_resumes_and_says_so(tmp_path):
    """CMA-MAE (sep-CMA-ES emitters) on the same compiled shape: elites, history, and a resume from the
    checkpoint that rebuilds the emitters from the best elite."""
    cfg = dataclasses.replace(CFG, algorithm="cma_mae", num_emitters=2, iterations=4)
    out = tmp_path / "c.safetensors"
    gen = ArchiveGenerator(cfg, out, progress=False)
    assert gen.search_archive is not gen.archive  # soft thresholds live in their own archive
    gen.run()
    archive = load_archive(out)
    assert len(archive) > 0 and "CMA-MAE" in archive.metadata["generator"]
    assert archive.metadata["generator_config"]["es"] == "sep_cma_es"
    longer = dataclasses.replace(cfg, iterations=6)
    resumed = ArchiveGenerator(longer, out, resume=True, progress=False)
    assert resumed.iteration == 4 and len(resumed.archive) == len(archive)
    final = resumed.run()
    assert resumed.evaluations == 6 * 8 and len(final) >= len(archive)
    with pytest.raises(ValueError, match="multiple of --num-emitters"):
        dataclasses.replace(cfg, num_emitters=3)


def test_survivors_only_keeps_just_the_policies_alive_at_the_end(tmp_path):
    cfg = dataclasses.replace(CFG, algorithm="cma_mae", iterations=3, survivors_only=True)
    gen = ArchiveGenerator(cfg, tmp_path / "s.safetensors", progress=False)
    gen.run()
    archive = load_archive(tmp_path / "s.safetensors")
    assert len(archive) > 0 and (archive.extras["min_length"] == CFG.episode_length).all()
    assert archive.metadata["history"][-1]["alive_share"] == 1.0
    # The emitters saw every candidate, the fallen ones too.
    assert len(gen.search_archive) >= len(gen.archive)
    with pytest.raises(ValueError, match="needs --algorithm cma_mae"):
        dataclasses.replace(CFG, survivors_only=True)


@pytest.mark.parametrize("algorithm, name", [("cma_mae", "CMA-MAE"), ("iso_line", "MAP-Elites (Iso+LineDD)")])
def test_the_progress_bar_names_the_algorithm(tmp_path, monkeypatch, capsys, algorithm, name):
    cfg = dataclasses.replace(CFG, algorithm=algorithm, iterations=1)
    gen = ArchiveGenerator(cfg, tmp_path / "p.safetensors", progress=True)
    monkeypatch.setattr(gen, "step", lambda: setattr(gen, "iteration", gen.iteration + 1))  # no rollouts
    monkeypatch.setattr(gen, "save", lambda *a, **k: [])  # writes nothing
    gen.run()
    err = capsys.readouterr().err
    assert f"{name}: 100%" in err and ("MAP-Elites" in err) == (algorithm == "iso_line")


@pytest.mark.long
def test_two_devices_from_the_command_line_and_no_resume_with_one(tmp_path):
    """``pdiff archive generate --devices 2`` in a fresh process spreads each batch over two CPU devices and
    records it; the run cannot be resumed with one device (its numbers would differ), and says so in one line."""
    import subprocess
    import sys

    out = tmp_path / "two.safetensors"
    command = [sys.executable, "-m", "lightning_pdiff.cli.main", "archive", "generate", "--env", "walker2d",
               "--grid", "10", "10", "--iterations", "2", "--batch-size", "8", "--episodes", "2",
               "--episode-length", "100", "--algorithm", "iso_line", "--checkpoint-every", "1", "--out", str(out)]
    subprocess.run([*command, "--devices", "2"], check=True, capture_output=True, timeout=600)
    archive = load_archive(out)
    assert archive.metadata["generator_config"]["devices"] == 2 and len(archive) > 0
    again = subprocess.run([*command, "--iterations", "3", "--resume"], capture_output=True, text=True, timeout=600)
    assert again.returncode == 2 and "Traceback" not in again.stderr
    assert "devices: 2 in the checkpoint" in again.stderr
    assert load_archive(out).metadata["generator_config"]["devices"] == 2  # not replaced
