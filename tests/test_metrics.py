"""Evaluation metrics: hand computations, the JS approximation against Monte Carlo, accumulating Metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from lightning_pdiff.archive.archive import QD_OFFSETS_PER_STEP, GridSpec
from lightning_pdiff.evaluation.metrics import (
    JS_MAX,
    MeanErrorInMeasure,
    MeasureJSDivergence,
    RewardRatio,
    coverage,
    fit_gaussian,
    gaussian_js_divergence,
    gaussian_kl_divergence,
    mean_error_in_measure,
    measure_js_divergence,
    objective_cdf,
    qd_score,
    reward_ratio,
)
from lightning_pdiff.testing.fixtures import make_archive


# ------------------------------------------------------------------------------------------- reward ratio
def test_reward_ratio_by_hand_and_nan_policies_count_as_nan_value():
    orig = np.array([2.0, 2.0, 2.0])
    assert reward_ratio([1.0, 2.0, 3.0], orig) == pytest.approx(6 / 6)
    # A blown-up policy earns nan_value: 0 by default, the env's minimum when asked.
    assert reward_ratio([1.0, np.nan, 3.0], orig) == pytest.approx(4 / 6)
    assert reward_ratio([1.0, np.inf, 3.0], orig, nan_value=-5.0) == pytest.approx(-1 / 6)
    assert reward_ratio(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([2.0, 2.0, 2.0])) == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("gen", "orig", "match"),
    [
        ([1.0, 2.0], [1.0, 2.0, 3.0], "shape"),
        ([1.0, 2.0], [1.0, np.nan], "finite"),
        ([1.0, 2.0], [1.0, -1.0], "positive"),
    ],
)
def test_reward_ratio_rejects_meaningless_inputs(gen, orig, match):
    with pytest.raises(ValueError, match=match):
        reward_ratio(gen, orig)


# --------------------------------------------------------------------------------------------------- MEM
def test_mean_error_in_measure_by_hand_drops_nonfinite_rows():
    target = np.array([[0.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    achieved = np.array([[3.0, 4.0], [1.0, 1.0], [np.nan, 0.0]])
    assert mean_error_in_measure(target, achieved) == pytest.approx((5.0 + 0.0) / 2)
    assert math.isnan(mean_error_in_measure([[0.0]], [[np.nan]]))
    # One-dimensional measures given as (N,) vectors.
    assert mean_error_in_measure([0.1, 0.5], [0.4, 0.5]) == pytest.approx(0.15)


# ------------------------------------------------------------------------------ QD score and coverage
def test_qd_score_both_conventions_by_hand():
    obj, lengths = np.array([1.0, -2.0, 4.0]), np.array([10, 20, 30])
    assert qd_score(obj, lengths, offset_per_step=0.5) == pytest.approx((1 + 5) + (-2 + 10) + (4 + 15))
    assert qd_score(obj, convention="pyribs") == pytest.approx(3.0)
    assert qd_score(obj, convention="pyribs", pyribs_offset=-2.0) == pytest.approx(3.0 + 3 * 2.0)
    # A zero offset needs no lengths (humanoid).
    assert qd_score(obj, offset_per_step=QD_OFFSETS_PER_STEP["humanoid"]) == pytest.approx(3.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({}, "offset_per_step"),
        ({"offset_per_step": 1.0}, "trajectory lengths"),
        ({"convention": "qdax"}, "convention"),
    ],
)
def test_qd_score_refuses_to_guess(kwargs, match):
    with pytest.raises(ValueError, match=match):
        qd_score([1.0, 2.0], **kwargs)


def test_coverage_by_hand():
    grid = GridSpec.unit((2, 2))
    m = np.array([[0.1, 0.1], [0.2, 0.3], [0.9, 0.1], [1.0, 1.0], [np.nan, 0.5]])
    # Cells (0,0), (0,0), (1,0), (1,1) (the upper bound lands in the edge cell); the NaN row is dropped.
    assert coverage(m, grid) == pytest.approx(3 / 4)


def test_qd_score_and_coverage_agree_with_archive():
    a = make_archive(6, grid_dims=(4, 4), seed=3)
    offset = QD_OFFSETS_PER_STEP["walker2d"]
    assert qd_score(a.objectives, a.traj_lengths, offset) == pytest.approx(a.qd_score("ppga"))
    assert qd_score(a.objectives, convention="pyribs", pyribs_offset=-7.0) == pytest.approx(
        a.qd_score("pyribs", offset=-7.0)
    )
    assert coverage(a.measures, a.grid) == pytest.approx(a.coverage)


def test_objective_cdf_by_hand():
    cdf = objective_cdf([3.0, 1.0, 2.0], num_cells=10, thresholds=[0.0, 1.0, 2.5, 3.0])
    # Cells with objective strictly above x: 3, 2, 1, 0 out of 10.
    np.testing.assert_allclose(cdf.percent_cells, [30.0, 20.0, 10.0, 0.0])
    default = objective_cdf([3.0, 1.0, 2.0], num_cells=10, num_thresholds=5)
    assert len(default.thresholds) == 5
    assert default.percent_cells[0] == pytest.approx(30.0)  # starts at the coverage, in percent
    assert default.percent_cells[-1] == 0.0
    assert np.all(np.diff(default.percent_cells) <= 0)


# ------------------------------------------------------------------------------------------ JS divergence
def test_gaussian_kl_by_hand_1d():
    # KL(N(0, 1) || N(1, 4)) = ln 2 + (1 + 1) / 8 - 1/2.
    assert gaussian_kl_divergence([0.0], [[1.0]], [1.0], [[4.0]]) == pytest.approx(math.log(2) + 0.25 - 0.5)


def test_gaussian_js_by_hand_1d_both_mixtures():
    d = 1.0
    # Moment matched: S_M = 1 + d^2/4, so JS = 0.5 ln(1 + d^2/4).
    assert gaussian_js_divergence([0.0], [[1.0]], [d], [[1.0]]) == pytest.approx(0.5 * math.log(1 + d**2 / 4))
    # Research code's average covariance: each KL to N(d/2, 1) is (d/2)^2 / 2, so JS = d^2 / 8.
    assert gaussian_js_divergence([0.0], [[1.0]], [d], [[1.0]], mixture="average") == pytest.approx(d**2 / 8)


def test_moment_matched_js_equals_entropy_form():
    rng = np.random.default_rng(0)
    a, b = 0.4 * rng.normal(size=(3, 3)), 0.4 * rng.normal(size=(3, 3))
    sp, sq = a @ a.T + np.eye(3), b @ b.T + np.eye(3)
    mp, mq = rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.3
    sm = 0.5 * (sp + sq) + 0.25 * np.outer(mp - mq, mp - mq)
    logdet = lambda s: np.linalg.slogdet(s)[1]  # noqa: E731
    expected = 0.5 * logdet(sm) - 0.25 * logdet(sp) - 0.25 * logdet(sq)
    assert expected < JS_MAX  # so no clipping is involved
    assert gaussian_js_divergence(mp, sp, mq, sq) == pytest.approx(expected, rel=1e-10)


def _monte_carlo_js(mp, sp, mq, sq, n: int = 100_000, seed: int = 0) -> tuple[float, float]:
    """True JS between two Gaussians by sampling each and evaluating the exact mixture density; (value, SE)."""
    rng = np.random.default_rng(seed)
    p, q = multivariate_normal(mp, sp), multivariate_normal(mq, sq)

    def log_ratio(x: np.ndarray, own: multivariate_normal) -> np.ndarray:
        lp, lq = p.logpdf(x), q.logpdf(x)
        return own.logpdf(x) - (np.logaddexp(lp, lq) - math.log(2))

    a = log_ratio(rng.multivariate_normal(mp, sp, n), p)
    b = log_ratio(rng.multivariate_normal(mq, sq, n), q)
    return 0.5 * (a.mean() + b.mean()), 0.5 * math.sqrt(a.var() / n + b.var() / n)


I2 = np.eye(2)
MC_CASES = {
    # Equal covariances, means 0.5, 1 and 2 standard deviations apart: the approximation is tight.
    "shift_0.5sd": (np.zeros(2), I2, np.array([0.5, 0.0]), I2, 0.03),
    "shift_1sd": (np.zeros(2), I2, np.array([1.0, 0.0]), I2, 0.03),
    "shift_2sd": (np.zeros(2), I2, np.array([2.0, 0.0]), I2, 0.05),
    # Different spreads (a generator that collapses or widens behaviours): looser, still an upper bound.
    "scale_2": (np.zeros(2), I2, np.zeros(2), 2.0 * I2, 0.15),
    "measure_like": (
        np.array([0.5, 0.5]),
        np.array([[0.02, 0.01], [0.01, 0.02]]),
        np.array([0.55, 0.45]),
        np.array([[0.03, -0.005], [-0.005, 0.01]]),
        0.30,
    ),
    "one_dim": (np.zeros(1), np.eye(1), np.array([0.3]), 0.7 * np.eye(1), 0.10),
}


@pytest.mark.parametrize("case", list(MC_CASES))
def test_moment_matched_js_agrees_with_monte_carlo_and_bounds_it(case):
    mp, sp, mq, sq, rel_tol = MC_CASES[case]
    mc, se = _monte_carlo_js(mp, sp, mq, sq)
    approx = gaussian_js_divergence(mp, sp, mq, sq)
    assert approx >= mc - 4 * se  # an upper bound on the true JS
    assert approx - mc <= rel_tol * mc + 4 * se
    # The research code's choice is never tighter.
    assert gaussian_js_divergence(mp, sp, mq, sq, mixture="average") >= approx - 1e-12


def test_js_is_clipped_to_ln2_when_gaussians_separate():
    mc, _ = _monte_carlo_js(np.zeros(2), I2, np.array([12.0, 0.0]), I2, n=20_000)
    assert mc == pytest.approx(JS_MAX, abs=1e-3)
    # Unclipped, 0.5 ln(1 + 36) > ln 2.
    assert gaussian_js_divergence(np.zeros(2), I2, np.array([12.0, 0.0]), I2) == JS_MAX
    assert gaussian_js_divergence(np.zeros(2), I2, np.array([12.0, 0.0]), I2, mixture="average") == JS_MAX


def test_measure_js_zero_for_identical_sets_symmetric_and_bounded():
    rng = np.random.default_rng(1)
    x, y = rng.uniform(size=(60, 2)), rng.beta(2, 5, size=(40, 2))
    assert measure_js_divergence(x, x) == pytest.approx(0.0, abs=1e-12)
    assert measure_js_divergence(x, y) == pytest.approx(measure_js_divergence(y, x), rel=1e-12)
    assert 0.0 < measure_js_divergence(x, y) <= JS_MAX
    # Value = the closed form between the ML fits (divisor N) regularised by cov_eps.
    (mx, sx), (my, sy) = fit_gaussian(x), fit_gaussian(y)
    np.testing.assert_allclose(sx, np.cov(x.T, bias=True) + 1e-6 * I2)
    assert measure_js_divergence(x, y) == pytest.approx(gaussian_js_divergence(mx, sx, my, sy))


def test_measure_js_degenerate_sets():
    rng = np.random.default_rng(2)
    spread = rng.uniform(size=(50, 2))
    point = np.full((30, 2), 0.5)
    # Collapsed measures against spread ones: maximal divergence, as for a point mass against a density.
    assert measure_js_divergence(point, spread) == JS_MAX
    # The same point twice: identical; two different points: maximal.
    assert measure_js_divergence(point, point.copy()) == pytest.approx(0.0, abs=1e-12)
    assert measure_js_divergence(point, np.full((3, 2), 0.6)) == JS_MAX
    # One row per set is enough to fit; no finite row gives NaN.
    assert measure_js_divergence(point[:1], point[:1]) == pytest.approx(0.0, abs=1e-12)
    assert math.isnan(measure_js_divergence(np.full((2, 2), np.nan), spread))
    # Non-finite rows are dropped before fitting.
    with_nan = np.vstack([spread, [[np.nan, 0.1]]])
    assert measure_js_divergence(with_nan, point) == measure_js_divergence(spread, point)


# ----------------------------------------------------------------------------------- torchmetrics classes
def _halves(*arrays: np.ndarray) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    first = [torch.as_tensor(a[: len(a) // 2 + 1]) for a in arrays]
    second = [torch.as_tensor(a[len(a) // 2 + 1 :]) for a in arrays]
    return first, second


def _check_metric(metric_cls, expected: float, *arrays: np.ndarray, **kwargs) -> None:
    """Two updates == one update on the concatenation == a rank merge (the DDP reduction) == the function."""
    first, second = _halves(*arrays)
    two = metric_cls(**kwargs)
    two.update(*first)
    two.update(*second)
    one = metric_cls(**kwargs)
    one.update(*[torch.as_tensor(a) for a in arrays])
    rank0, rank1 = metric_cls(**kwargs), metric_cls(**kwargs)
    rank0.update(*first)
    rank1.update(*second)
    rank0.merge_state(rank1)
    for m in (two, one, rank0):
        assert float(m.compute()) == pytest.approx(expected, rel=1e-12)
    two.reset()
    two.update(*first)
    assert float(two.compute()) != pytest.approx(expected, rel=1e-6)


def test_reward_ratio_metric_accumulates():
    rng = np.random.default_rng(3)
    gen, orig = rng.uniform(50, 100, 9), rng.uniform(80, 120, 9)
    gen[4] = np.nan
    _check_metric(RewardRatio, reward_ratio(gen, orig, nan_value=10.0), gen, orig, nan_value=10.0)


def test_measure_js_metric_accumulates():
    rng = np.random.default_rng(4)
    gen, orig = rng.uniform(0.2, 0.9, (11, 2)), rng.uniform(0, 1, (11, 2))
    _check_metric(MeasureJSDivergence, measure_js_divergence(gen, orig), gen, orig)


def test_mem_metric_accumulates():
    rng = np.random.default_rng(5)
    target, achieved = rng.uniform(size=(9, 2)), rng.uniform(size=(9, 2))
    achieved[2, 0] = np.nan
    _check_metric(MeanErrorInMeasure, mean_error_in_measure(target, achieved), target, achieved)
