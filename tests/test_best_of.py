"""``pdiff sample --best-of K`` (Make-An-Agent's top-k protocol): K samples rolled out in one batch, the closest to
the request written, its measured measures and distance printed; a warning for a request far from every elite."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from lightning_pdiff.archive import load_archive
from lightning_pdiff.cli.main import main
from lightning_pdiff.deploy import load_policy
from lightning_pdiff.evaluation.best_of import FAR_FROM_ELITES, nearest_elite_distance, scaled_distance

SEED = 5
#: EVAL_ROLLOUT_ARGS' shape (tests/conftest.py): chunks of 4 policies, 2 episodes of 50 steps; K = 4 is one chunk.
K = 4
ROLLOUT = ("--best-of", str(K), "--episodes", "2", "--episode-length", "50", "--chunk-size", "4")


def best_of(tiny_models, out: Path, *extra: str, checkpoint: str = "ldm") -> int:
    return main(["sample", "--checkpoint", str(tiny_models[checkpoint]), "--seed", str(SEED), "--out", str(out),
                 *extra])


def test_distances_are_scaled_to_the_grid_bounds():
    d = scaled_distance(np.array([[0.5, 3.0]]), np.array([0.0, 1.0]), lower=(0.0, 0.0), upper=(1.0, 4.0))
    assert d == pytest.approx([np.hypot(0.5, 0.5)])
    elites = np.array([[0.1, 0.1], [0.9, 0.9]])
    assert nearest_elite_distance([0.8, 0.9], elites, (0, 0), (1, 1)) == pytest.approx(0.1)
    assert nearest_elite_distance([0.8, 0.9], elites[:0], (0, 0), (1, 1)) == float("inf")


@pytest.mark.slow
def test_best_of_k_writes_the_sample_whose_rollout_is_closest_and_says_so(tiny_models, tmp_path, capsys):
    from lightning_pdiff.evaluation.evaluator import Evaluator
    from lightning_pdiff.models.loading import load_model

    archive = load_archive(tiny_models["archive"])
    request = [float(m) for m in archive.measures[7]]  # an elite's own measures: not far from the elites
    out = tmp_path / "best.safetensors"
    assert best_of(tiny_models, out, "--measures", *map(str, request), *ROLLOUT) == 0
    captured = capsys.readouterr()
    assert "warning" not in captured.err
    line = [s for s in captured.out.splitlines() if s.startswith(f"best of {K}:")]
    assert len(line) == 1, captured.out
    found = re.search(r"policy (\d) measured measures ([\d.]+) ([\d.]+), distance ([\d.]+)", line[0])
    chosen, printed = int(found.group(1)), [float(found.group(2)), float(found.group(3))]

    policy = load_policy(out)
    record = policy.metadata["best_of"]
    assert record["k"] == K and record["chosen"] == chosen and "Make-An-Agent" in record["protocol"]
    assert record["distance"] == min(record["distances"]) == pytest.approx(float(found.group(4)), abs=5e-4)
    assert record["measured_measures"] == pytest.approx(printed, abs=5e-4)
    assert record["distance"] == pytest.approx(float(np.hypot(*(np.subtract(printed, request)))), abs=2e-3)

    # The file holds sample `chosen` of the K that one sampling pass with this seed gives ...
    generated = load_model(tiny_models["ldm"]).model.generate(measures=torch.tensor([request] * K), seed=SEED)
    assert torch.equal(policy.flat_params(), generated.params[chosen])
    # ... and rolled out again on the same episodes, it measures what was printed.
    ev = Evaluator("walker2d", policy.spec, num_policies=K, num_episodes=2, episode_length=50, chunk_size=4)
    again = ev.evaluate(policy.flat_params()[None].numpy(), policy.obs_mean[None].numpy(),
                        policy.obs_var[None].numpy(), seed=SEED)
    np.testing.assert_allclose(again.measures[0], record["measured_measures"], atol=1e-6)


@pytest.mark.slow
def test_a_request_far_from_every_elite_is_warned_about(tiny_models, tmp_path, capsys):
    archive = load_archive(tiny_models["archive"])
    # The point of a 21x21 lattice farthest from the 30 elites.
    lattice = np.stack(np.meshgrid(np.linspace(0, 1, 21), np.linspace(0, 1, 21)), -1).reshape(-1, 2)
    gaps = [nearest_elite_distance(p, archive.measures, (0, 0), (1, 1)) for p in lattice]
    far = lattice[int(np.argmax(gaps))]
    assert max(gaps) > FAR_FROM_ELITES
    out = tmp_path / "far.safetensors"
    assert best_of(tiny_models, out, "--measures", *map(str, far), *ROLLOUT) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"pdiff: warning: the request lies {max(gaps):.3f} from the nearest "
                                               "training elite")
    assert out.exists()


@pytest.mark.parametrize("extra, problem", [
    (("--best-of", "0"), "--best-of must be at least 1, got 0"),
    (("--best-of", "4", "--episodes", "0"), "--episodes must be at least 1, got 0"),
])
def test_bad_best_of_settings_are_refused_in_one_line(tiny_models, tmp_path, capsys, extra, problem):
    out = tmp_path / "p.safetensors"
    assert best_of(tiny_models, out, "--measures", "0.3", "0.6", *extra) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"pdiff: error: {problem}"] and not out.exists()


def test_best_of_needs_a_measure_request(tiny_models, tmp_path, capsys):
    out = tmp_path / "p.safetensors"
    assert best_of(tiny_models, out, "--text", "walk forward", "--best-of", "4", checkpoint="ldm_text") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pdiff: error: ") and "--best-of" in err[0] and "measures" in err[0]
    assert not out.exists()
