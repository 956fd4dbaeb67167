"""``pdiff distill``: a tiny archive end to end (DIR's contents, the summary, the reports), a rerun that skips what is
finished, a resume after SIGKILL in the middle of a stage, the refusal of a DIR made from another archive or with
other settings, ``--print-plan`` as configs ``pdiff fit`` accepts, and step budgets that do not depend on the
archive's size (the recipe's plan for the shipped archive is ``conf/walker2d_1000/``'s configs, epoch for epoch)."""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from lightning_pdiff.archive import PolicySpec, save_archive
from lightning_pdiff.cli.main import main
from lightning_pdiff.recipe import DEFAULT_RECIPE, load_recipe, make_plan, steps_per_epoch
from lightning_pdiff.testing.fixtures import make_archive

REPO = Path(__file__).resolve().parents[1]
TINY_RECIPE = REPO / "tests" / "conf" / "distill_tiny.yaml"
SHIPPED = REPO / "data" / "walker2d_cma_50x50_t1000.safetensors"
#: The reports' rollouts at the shape every evaluation test compiles (tests/conftest.py's EVAL_ROLLOUT_ARGS: chunks
#: of 4, 2 episodes, the archive's 50 steps).
TINY_ARGS = ["--recipe", str(TINY_RECIPE), "--chunk-size", "4", "--episodes", "2"]
SAFETY_S = 600  # only against a hang: nothing waits for a fixed time

# build_cli(args) under pytest also sees pytest's own sys.argv: Lightning warns about having both.
pytestmark = pytest.mark.filterwarnings("ignore:LightningCLI's args parameter")


def tiny_archive(path: Path, seed: int = 0) -> Path:
    archive = make_archive(30, PolicySpec(17, 6, (16, 16)), grid_dims=(10, 10), seed=seed, episode_length=50)
    return save_archive(archive, path)


def distill(*args: str) -> tuple[int, str, str]:
    """``pdiff distill ARGS`` in this process: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["distill", *args])
    return code, out.getvalue(), err.getvalue()


def pdiff_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("pdiff:")]


# ------------------------------------------------------------------------------------------ the plan
def test_step_budgets_do_not_depend_on_the_archive_size(tmp_path):
    """600 and 2,000 elites: the same optimiser steps per stage, in more or fewer epochs."""
    small = make_plan(DEFAULT_RECIPE, "a.safetensors", 600, tmp_path)
    large = make_plan(DEFAULT_RECIPE, "b.safetensors", 2_000, tmp_path)
    assert [p.steps for p in small] == [p.steps for p in large] == [11_700, 3_900, 9_750, 5_000]
    for plans in (small, large):
        for p in plans:
            assert p.config["trainer"]["max_steps"] == p.steps
            # The epochs that hold the budget; max_steps alone stops the fit.
            assert p.config["trainer"]["max_epochs"] == -1
            assert p.epochs * p.steps_per_epoch >= p.steps > (p.epochs - 1) * p.steps_per_epoch
    assert [p.epochs for p in small] == [616, 206, 514, 1000]  # 19 steps an epoch at batch 32, 5 at batch 128
    assert [p.epochs for p in large] == [186, 62, 155, 313]  # 63 and 16
    # The rollout and checkpoint cadence, in steps, is the same too (to the nearest epoch).
    for s, b in zip(small, large, strict=True):
        every = {"ldm": 2_500}.get(s.name, 3_900)
        for p in (s, b):
            assert abs(p.rollout_every_epochs * p.steps_per_epoch - every) <= p.steps_per_epoch / 2


@pytest.mark.parametrize("n", [600, 1_235, 2_000])
def test_steps_per_epoch_is_the_data_modules(n, tmp_path):
    """The plan's epoch length is the training loader's, at each batch size and split of the recipes."""
    from lightning_pdiff.data import PolicyDataModule

    path = save_archive(make_archive(n, PolicySpec(17, 6, (16, 16)), grid_dims=(50, 50), env=None),
                        tmp_path / "a.safetensors")
    for batch, val_fraction in ((32, 0.0), (128, 0.0), (8, 0.2)):
        dm = PolicyDataModule(str(path), batch_size=batch, val_fraction=val_fraction)
        assert steps_per_epoch(n, batch, val_fraction) == len(dm.train_dataloader())


def test_the_plan_of_the_shipped_archive_is_the_1000_step_configs(tmp_path, monkeypatch):
    """The shipped 1,235-elite archive trains as conf/walker2d_1000/ did: every setting, step and cadence the same;
    only the run folders differ, the budget, in steps (max_steps) where the configs count epochs, and the
    training rollouts' episodes."""
    from test_configs import printed

    from lightning_pdiff.archive import load_archive

    monkeypatch.chdir(tmp_path)
    n = len(load_archive(SHIPPED))
    assert n == 1_235
    folders = {"vae/1_params": "vae", "vae/2_action10": "vae_action", "vae/3_action100": "vae_action100", "ldm": "ldm"}
    for plan in make_plan(DEFAULT_RECIPE, "data/walker2d_cma_50x50_t1000.safetensors", n, "runs/walker2d_1000"):
        assert plan.steps == plan.epochs * plan.steps_per_epoch  # whole epochs on this archive
        file = tmp_path / f"{plan.index}.yaml"
        file.write_text(plan.yaml())
        ours = printed("--config", str(file))
        assert ours["trainer"].pop("max_steps") == plan.steps
        assert ours["trainer"].pop("max_epochs") == -1  # max_steps alone stops the fit
        text = yaml.safe_dump(ours)
        for new, old in folders.items():
            text = text.replace(f"runs/walker2d_1000/{new}/", f"runs/walker2d_1000/{old}/").replace(
                f"runs/walker2d_1000/{new}\n", f"runs/walker2d_1000/{old}\n")
        shipped = printed("--config", str(REPO / "conf" / "walker2d_1000" / f"{folders[plan.name]}.yaml"))
        assert shipped["trainer"].pop("max_steps") == -1
        assert shipped["trainer"].pop("max_epochs") == plan.epochs
        # The rollouts during training use the reports' 2 episodes; they choose no checkpoint a stage hands on.
        ours = yaml.safe_load(text)
        assert ours["rollout"].pop("num_episodes") == 2 and shipped["rollout"].pop("num_episodes") == 10
        assert ours == shipped, plan.name


def test_print_plan_prints_configs_pdiff_fit_accepts(tmp_path, monkeypatch):
    from test_configs import printed

    monkeypatch.chdir(tmp_path)
    tiny_archive(tmp_path / "a.safetensors")
    code, out, err = distill("a.safetensors", "--out", "d", "--print-plan")
    assert code == 0, err
    assert not (tmp_path / "d").exists()  # nothing trained, nothing written
    docs = [d for d in yaml.safe_load_all(out) if d]
    assert len(docs) == 4
    for i, doc in enumerate(docs):
        file = tmp_path / f"{i}.yaml"
        file.write_text(yaml.safe_dump(doc))
        cfg = printed("--config", str(file))
        assert cfg["data"]["init_args"]["archive_path"] == "a.safetensors"
        assert cfg["trainer"]["default_root_dir"].startswith("d/")
        assert cfg["trainer"]["max_steps"] == DEFAULT_RECIPE["stages"][i]["steps"]
    # Each stage starts from the one before.
    assert docs[1]["model"]["init_args"]["init_weights"] == "d/vae/1_params/checkpoints/last.ckpt"
    assert docs[3]["model"]["init_args"]["vae_checkpoint"] == "d/vae/3_action100/checkpoints/last.ckpt"
    assert "# stage 1 of 4: vae/1_params" in out


def test_an_archive_of_another_format_is_converted_first(archive_files, tmp_path, monkeypatch):
    """A pyribs pickle (read with --trust-pickle --env, as pdiff archive info reads it): the stages train on the
    native copy pdiff distill writes into DIR, and the plan says how it is made."""
    monkeypatch.chdir(tmp_path)
    code, out, err = distill(str(archive_files["pyribs"]), "--trust-pickle", "--env", "walker2d", "--out", "d",
                             "--print-plan")
    assert code == 0, err
    assert out.splitlines()[0] == (f"# the stages train on d/archive.safetensors; pdiff distill writes it first, as: "
                                   f"pdiff archive convert {archive_files['pyribs']} d/archive.safetensors "
                                   "--trust-pickle --env walker2d")
    docs = [d for d in yaml.safe_load_all(out) if d]
    assert {d["data"]["init_args"]["archive_path"] for d in docs} == {"d/archive.safetensors"}


def qdax_npz(path: Path, n: int = 30) -> Path:
    """A QDax repertoire as an .npz, as a QDax 0.5 user stores one (genotypes, fitnesses, descriptors, centroids):
    every cell of a 10x10 Euclidean grid a row, the empty ones at fitness -inf, the MLP genotypes in flax's
    ravelled order (the inverse of :func:`lightning_pdiff.archive.qdax.genotype_permutation`)."""
    import numpy as np

    from lightning_pdiff.archive.qdax import genotype_permutation

    spec = PolicySpec(17, 6, (16, 16), has_logstd=False)
    archive = make_archive(n, spec, grid_dims=(10, 10), seed=1, episode_length=50)
    cells = archive.grid.cell_index(archive.measures)
    centres = (np.stack(np.meshgrid(np.arange(10), np.arange(10), indexing="ij"), -1).reshape(-1, 2) + 0.5) / 10
    genotypes = np.zeros((100, spec.num_params), np.float32)
    genotypes[cells] = archive.params[:, np.argsort(genotype_permutation(spec))]
    fitnesses = np.full((100, 1), -np.inf, np.float32)
    fitnesses[cells, 0] = archive.objectives
    descriptors = centres.astype(np.float32)
    descriptors[cells] = archive.measures
    np.savez(path, genotypes=genotypes, fitnesses=fitnesses, descriptors=descriptors, centroids=centres)
    return path


@pytest.mark.slow
@pytest.mark.parametrize("source", [pytest.param("ppga", marks=pytest.mark.long),
                                    pytest.param("pyribs", marks=pytest.mark.long), "qdax"])
def test_a_ppga_pyribs_or_qdax_archive_distils_with_one_command(source, archive_files, tmp_path, monkeypatch):
    """The one command on each foreign format, read with the options `pdiff archive info` takes: every stage
    trains on the native copy in DIR, and the LDM's report covers the source's elites."""
    monkeypatch.chdir(tmp_path)
    if source == "qdax":
        path = qdax_npz(tmp_path / "repertoire.npz")
        reading = ["--env", "walker2d", "--hidden-sizes", "16", "16", "--activation", "tanh", "--final-activation",
                   "none", "--episode-length", "50"]
        elites = 30
    else:
        path = archive_files[source]
        # A PPGA pickle is read as Brax v1's (the research code's), which current Brax cannot replay: a PPGA run on
        # current Brax states its pipeline.
        reading = ["--trust-pickle", "--env", "walker2d", "--episode-length", "50", "--backend", "spring"]
        elites = 40
    code, out, err = distill(str(path), *reading, "--out", "d", *TINY_ARGS, "--no-vae-report")
    assert code == 0, err[-3000:]
    summary = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert summary["archive"]["elites"] == elites and summary["archive"]["trained_on"] == "d/archive.safetensors"
    report = json.loads((tmp_path / "d" / "report" / "report.json").read_text())
    assert report["num_elites"] == elites and report["env"] == "walker2d" and report["episode_length"] == 50
    assert 0 < summary["reports"]["report"]["coverage_ratio"] <= 1.5
    assert not (tmp_path / "d" / "report_vae").exists()


def test_a_bad_recipe_is_refused_in_one_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    tiny_archive(tmp_path / "a.safetensors")
    recipe = load_recipe(TINY_RECIPE)
    recipe["stages"][0]["config"]["trainer"]["max_epochs"] = 3
    (tmp_path / "r.yaml").write_text(yaml.safe_dump(recipe))
    code, _, err = distill("a.safetensors", "--out", "d", "--recipe", "r.yaml", "--print-plan")
    assert code == 2
    assert pdiff_lines(err) == [
        "pdiff: error: r.yaml: stage 1 (vae/1_params): config.trainer.max_epochs is set by the plan (give `steps`, "
        "not epochs) (see lightning_pdiff/recipe.py for a recipe's layout)"]


def test_a_progress_line_says_the_stage_its_time_so_far_and_left(monkeypatch):
    from lightning_pdiff.cli import distill_progress
    from lightning_pdiff.cli.distill_progress import StageProgress

    clock = [1000.0]
    monkeypatch.setattr(distill_progress.time, "monotonic", lambda: clock[0])
    cb = StageProgress(2, 4, "vae/2_action10", 3_900, later_steps=14_750, seconds_before=60.0)
    cb._start, cb._start_step = clock[0], 600  # resumed at step 600, after a minute in an earlier run
    clock[0] += 120.0  # 600 steps in 2 min: 0.2 s a step
    assert cb.line(1_200) == ("stage 2 of 4 (vae/2_action10): step 1,200 of 3,900, 3m00s so far, about 9m00s left "
                              "in the stage, 58m10s in all")
    assert distill_progress.duration(3_725) == "1h02m"


# ------------------------------------------------------------------------------------------ end to end
@pytest.fixture(scope="module")
def distilled(tmp_path_factory):
    """The tiny recipe on a 30-elite archive, run once in this process: (folder, archive, stdout)."""
    root = tmp_path_factory.mktemp("distill")
    archive = tiny_archive(root / "a.safetensors")
    cwd = os.getcwd()
    os.chdir(root)
    try:
        code, out, err = distill("a.safetensors", "--out", "d", *TINY_ARGS)
    finally:
        os.chdir(cwd)
    assert code == 0, err[-3000:]
    return root, archive, out


@pytest.mark.slow
def test_a_tiny_archive_end_to_end(distilled):
    root, archive, out = distilled
    d = root / "d"
    recipe = load_recipe(TINY_RECIPE)
    for stage in recipe["stages"]:
        run = d / stage["name"]
        last = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
        assert last["global_step"] == stage["steps"]
        assert list(run.glob("version_*/events.out.tfevents.*")), f"no TensorBoard logs in {run}"
        assert (d / "plan" / f"{recipe['stages'].index(stage) + 1}_{stage['name'].replace('/', '_')}.yaml").exists()
    for name, model in (("report", "ldm"), ("report_vae", "vae")):
        report = json.loads((d / name / "report.json").read_text())
        assert report["model"] == model and report["num_episodes"] == 2 and report["seeds"] == [0]
    summary = json.loads((d / "summary.json").read_text())
    assert [s["name"] for s in summary["stages"]] == ["vae/1_params", "vae/2_action", "ldm"]
    assert [s["steps"] for s in summary["stages"]] == [6, 9, 4]
    assert all(s["done"] and s["seconds"] > 0 for s in summary["stages"])
    ldm = summary["reports"]["report"]
    assert ldm["coverage_vs_noise_floor"] == pytest.approx(ldm["coverage_ratio"] / ldm["noise_floor_coverage_ratio"])
    assert ldm["compression_ratio"] > 0 and "qd_vs_noise_floor" in ldm
    assert summary["archive"]["content_sha256"] and summary["archive"]["elites"] == 30
    assert summary["command"] == f"pdiff distill a.safetensors --out d --chunk-size 4 --recipe {TINY_RECIPE}"
    # The progress lines: stage k of n, what it trains, its steps; then the printed summary.
    assert "stage 1 of 3 (vae/1_params): the tiny VAE on the parameter loss, 6 optimiser steps" in out
    assert "stage 3 of 3 (ldm) trained: step 4 of 4" in out
    assert "coverage ratio" in out and "vs noise floor" in out and "compression" in out


@pytest.mark.slow
def test_the_same_command_again_skips_what_is_finished(distilled, monkeypatch):
    root, _, _ = distilled
    monkeypatch.chdir(root)
    code, out, err = distill("a.safetensors", "--out", "d", *TINY_ARGS)
    assert code == 0, err
    assert "stage 1 of 3 (vae/1_params): finished before (6 steps" in out
    assert "stage 3 of 3 (ldm): finished before (4 steps" in out
    assert "report d/report: written before, skipped" in out
    assert "fit started" not in out


@pytest.mark.slow
def test_a_folder_of_another_archive_or_other_settings_is_refused(distilled, monkeypatch):
    root, _, _ = distilled
    monkeypatch.chdir(root)
    tiny_archive(root / "other.safetensors", seed=1)
    code, out, err = distill("other.safetensors", "--out", "d", *TINY_ARGS)
    assert code == 2 and "fit started" not in out
    [line] = pdiff_lines(err)
    assert line.startswith("pdiff: error: d: made from another archive (a.safetensors, content SHA-256 ")
    assert line.endswith("(pass --overwrite to start it again, or another --out)") and "other.safetensors" in line

    code, _, err = distill("a.safetensors", "--out", "d", *TINY_ARGS[:4], "--episodes", "3")
    assert code == 2
    assert pdiff_lines(err) == ["pdiff: error: d: made with other settings (episodes 2 there, 3 in this command) "
                                "(pass --overwrite to start it again, or another --out)"]
    recipe = load_recipe(TINY_RECIPE)
    recipe["stages"][1]["steps"] = 12
    (root / "longer.yaml").write_text(yaml.safe_dump(recipe))
    code, _, err = distill("a.safetensors", "--out", "d", "--recipe", "longer.yaml", *TINY_ARGS[2:])
    assert code == 2
    assert pdiff_lines(err) == ["pdiff: error: d: made with other settings (recipe.stages.1.steps 9 there, 12 in this "
                                "command) (pass --overwrite to start it again, or another --out)"]
    # A folder pdiff distill did not make is never written to, not even with --overwrite.
    (root / "mine").mkdir()
    (root / "mine" / "notes.txt").write_text("keep")
    code, _, err = distill("a.safetensors", "--out", "mine", "--overwrite", *TINY_ARGS)
    assert code == 2 and (root / "mine" / "notes.txt").read_text() == "keep"
    assert pdiff_lines(err)[0].startswith("pdiff: error: mine: exists and is not a pdiff distill folder")


# ------------------------------------------------------------------------------------------ interrupted
def _recipe_with(tmp_path: Path, stage: int, callback: dict) -> Path:
    recipe = load_recipe(TINY_RECIPE)
    recipe["stages"][stage]["config"]["trainer"]["callbacks"] = [callback]
    path = tmp_path / "recipe.yaml"
    path.write_text(yaml.safe_dump(recipe))
    return path


@pytest.mark.slow
def test_a_rerun_after_sigkill_in_the_middle_of_a_stage_goes_on(tmp_path, monkeypatch):
    """Killed (-9) in stage 2 after its first last.ckpt (step 3 of 9): the rerun skips stage 1, says it resumes
    stage 2 from that checkpoint, and every stage ends at its step budget."""
    monkeypatch.chdir(tmp_path)
    tiny_archive(tmp_path / "a.safetensors")
    from test_sigterm import _wait_for

    marker = "waiting to be killed"
    recipe = _recipe_with(tmp_path, 1, {"class_path": "lightning_pdiff.testing.callbacks.HangAtStep",
                                        "init_args": {"step": 5, "marker": marker}})
    args = ["a.safetensors", "--out", "d", "--recipe", str(recipe), *TINY_ARGS[2:]]
    out, err = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    with open(out, "w") as o, open(err, "w") as e:
        proc = subprocess.Popen([sys.executable, "-m", "lightning_pdiff.cli.main", "distill", *args], stdout=o,
                                stderr=e, cwd=tmp_path, env={**os.environ, "OMP_NUM_THREADS": "1"})
    last = tmp_path / "d" / "vae" / "2_action" / "checkpoints" / "last.ckpt"
    try:
        _wait_for(proc, lambda: last.exists() and marker in out.read_text(), err)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=SAFETY_S)
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 3
    state = json.loads((tmp_path / "d" / "distill.json").read_text())
    assert state["stages"]["vae/1_params"]["done"] and not state["stages"]["vae/2_action"]["done"]

    code, text, stderr = distill(*args)
    assert code == 0, stderr[-3000:]
    assert "stage 1 of 3 (vae/1_params): finished before (6 steps" in text
    assert f"stage 2 of 3 (vae/2_action): resuming from {Path('d/vae/2_action/checkpoints/last.ckpt')} (step 3 of 9)" \
        in text
    assert text.count("fit started") == 2  # stages 2 and 3 only
    for name, steps in (("vae/1_params", 6), ("vae/2_action", 9), ("ldm", 4)):
        ckpt = tmp_path / "d" / name / "checkpoints" / "last.ckpt"
        assert torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"] == steps, name
    summary = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert [s["steps"] for s in summary["stages"]] == [6, 9, 4]


@pytest.mark.slow
def test_ctrl_c_exits_130_with_the_command_that_goes_on(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    tiny_archive(tmp_path / "a.safetensors")
    recipe = _recipe_with(tmp_path, 0, {"class_path": "lightning_pdiff.testing.callbacks.InterruptAtEpoch",
                                        "init_args": {"epoch": 1}})
    code, _, err = distill("a.safetensors", "--out", "d", "--recipe", str(recipe), *TINY_ARGS[2:])
    assert code == 130
    [line] = pdiff_lines(err)
    last = tmp_path / "d" / "vae" / "1_params" / "checkpoints" / "last.ckpt"
    assert line.startswith(f"pdiff: interrupted: kept the checkpoint {last} (epoch 0); to go on, ")
    assert line.endswith(f"to go on, run pdiff distill a.safetensors --out d --chunk-size 4 --recipe {recipe} (it "
                         "skips the finished stages and goes on from the last checkpoint)")
    assert "Traceback" not in err
