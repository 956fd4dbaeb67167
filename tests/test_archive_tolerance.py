"""The yardsticks of benchmarks/archive_tolerance.py: each perturbation measures as what it is."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tol():
    spec = importlib.util.spec_from_file_location("archive_tolerance", ROOT / "benchmarks" / "archive_tolerance.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def params():
    # 200 "elites" of 500 parameters spread along 5 directions, plus a little isotropic spread.
    rng = np.random.default_rng(0)
    return (rng.standard_normal((200, 5)) @ rng.standard_normal((5, 500)) * 0.1
            + 0.01 * rng.standard_normal((200, 500)) + rng.standard_normal(500)).astype(np.float32)


def _rebuilt(tol, params, kind, scale, components=5):
    g = tol.ArchiveGeometry(params, components)
    src = tol.Perturbed(kind, scale, g, seed=0)
    elites = {"params": torch.from_numpy(params), "obs_mean": torch.zeros(len(params), 3),
              "obs_var": torch.ones(len(params), 3)}
    out = src.make_policies(elites, seed=0)
    assert out[0].shape == params.shape and torch.equal(out[1], elites["obs_mean"])  # normalisers are kept
    return g.yardsticks(params, np.concatenate(src.rebuilt))


def test_shrinkage_has_slope_one_minus_s_and_no_residual(tol, params):
    y = _rebuilt(tol, params, "shrink", 0.1)
    assert y["slope"] == pytest.approx(0.9, abs=1e-4) and y["residual"] < 1e-3


def test_isotropic_noise_has_its_size_and_keeps_the_slope(tol, params):
    y = _rebuilt(tol, params, "iso", 0.1)
    assert y["rms_error"] == pytest.approx(0.1, rel=0.02) and y["slope"] == pytest.approx(1.0, abs=0.01)
    assert y["pca_share"] < 0.05  # 5 of 500 directions


def test_principal_direction_noise_stays_inside_them_at_the_same_size(tol, params):
    y = _rebuilt(tol, params, "pca", 0.1)
    assert y["rms_error"] == pytest.approx(0.1, rel=1e-3) and y["pca_share"] > 0.999


def test_action_error_is_zero_for_the_originals_and_grows_with_the_noise(tol):
    from lightning_pdiff.archive.spec import PolicySpec
    from lightning_pdiff.testing.fixtures import make_archive

    archive = make_archive(n=24, spec=PolicySpec(obs_dim=5, action_dim=2, hidden_sizes=(8, 8)), seed=0)
    g = tol.ArchiveGeometry(archive.params, 4)
    errors = []
    for scale in (0.0, 0.03, 0.3):
        src = tol.Perturbed("iso", scale, g, seed=0)
        tol._policies_only(src, archive, seed=0)
        errors.append(tol.action_errors(archive, src)["action_rel_error"])
    assert errors[0] == 0.0 and 0 < errors[1] < errors[2]


def test_monitor_tracking_ranks_like_the_whole_archive():
    spec = importlib.util.spec_from_file_location("monitor_tracking", ROOT / "benchmarks" / "monitor_tracking.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    whole = [0.60, 0.66, 0.70, 0.77]
    assert mod.spearman([0.21, 0.20, 0.195, 0.19], whole) == pytest.approx(-1.0)  # an error that falls: -1
    assert mod.spearman([0.9, 1.0, 0.95, 1.0], whole) == pytest.approx(3 / 22.5**0.5)  # a tie: ranks 0, 2.5, 1, 2.5
    assert np.isnan(mod.spearman([1.0, 1.0, 1.0, 1.0], whole)) and np.isnan(mod.spearman([1, 2], [1, 2]))


def test_spectrum_tells_independent_noise_from_shared_structure():
    spec = importlib.util.spec_from_file_location("archive_spectrum", ROOT / "benchmarks" / "archive_spectrum.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rng = np.random.default_rng(0)
    n, p = 200, 3000
    shared = rng.standard_normal((n, 4)) @ rng.standard_normal((4, p))
    noisy = shared + 0.3 * rng.standard_normal((n, p))
    ev, vec, z = mod.spectrum(noisy)
    measured, noise = mod.tail_ratios(ev, vec, z, k0=8)
    assert measured == pytest.approx(noise, rel=0.15)  # the tail past the shared part is noise
    # A tail with structure of its own (40 more shared directions, decaying) spreads far wider than noise.
    decaying = rng.standard_normal((n, 40)) * np.geomspace(1, 0.01, 40) @ rng.standard_normal((40, p))
    ev2, vec2, z2 = mod.spectrum(shared + decaying + 1e-3 * rng.standard_normal((n, p)))
    measured2, noise2 = mod.tail_ratios(ev2, vec2, z2, k0=8)
    assert measured2 > 20 * noise2
