"""Archive reconstruction fidelity: the paper's Table 2 protocol, with a noise floor.

:func:`reconstruction_report` takes anything that turns a batch of elites into policies (a VAE reconstructs
them, an LDM generates from their measures or labels, a baseline projects them) and, for every seed:

1. rolls out the original elites with one set of reset keys;
2. rolls out the source's policies with the same keys, in the same run (common random numbers);
3. rolls out the originals again with a second, disjoint set of keys: the *noise floor*, what re-evaluation
   alone does to cell-based metrics;
4. inserts each set into an empty archive of the original grid (best per cell) and forms QD-score and coverage
   ratios against step 1, plus reward ratio, MEM and Jensen-Shannon measure divergence.

Per-seed values and their mean and standard deviation go into one JSON-ready dict; figures (objective CDF and
side-by-side heatmaps of the first seed) are built by :func:`report_figures`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np
import torch
from tqdm.auto import tqdm

from lightning_pdiff.archive import Archive
from lightning_pdiff.data.datamodules import elite_batch
from lightning_pdiff.evaluation.metrics import measure_js_divergence, reward_ratio
from lightning_pdiff.evaluation.reconstruction import (
    ReconstructionResult,
    compare_reconstructions,
    reconstruct_archive,
)
from lightning_pdiff.evaluation.rollout_cache import RolloutCache, rollout_key

#: Added to a seed to get the noise floor's reset keys (disjoint from every seed's own keys for small seeds).
NOISE_FLOOR_SEED_OFFSET = 1_000_003


class ReconstructionSource(Protocol):
    """Turns elites (a batch in the DataModules' format) into policies ``(params, obs_mean, obs_var)``.

    The VAE, the LDM and the baselines all have this method (it is what the rollout callback calls too).
    """

    def rollout_policies(self, elites: Mapping[str, Any], seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        ...


@dataclasses.dataclass(frozen=True)
class RolloutSettings:
    """How every policy is evaluated.

    Attributes:
        num_episodes: Episodes per policy (paper: 50).
        episode_length: Steps per episode (None: the archive's).
        backend: Brax backend (None: the archive's).
        chunk_size: Policies per compiled rollout call (None: chosen from a memory budget).
        generate_batch: Elites passed to the source at once.
    """

    num_episodes: int = 50
    episode_length: int | None = None
    backend: str | None = None
    chunk_size: int | None = None
    generate_batch: int = 512


@dataclasses.dataclass
class Rollouts:
    """Per-policy results of one evaluation pass: mean objective, mean episode length, measures, non-finite flag."""

    objectives: np.ndarray
    lengths: np.ndarray
    measures: np.ndarray
    nonfinite: np.ndarray


@dataclasses.dataclass
class SeedResult:
    """One seed's three reconstructions and the scalar metrics derived from them."""

    seed: int
    original: ReconstructionResult
    generated: ReconstructionResult
    noise_floor: ReconstructionResult
    metrics: dict[str, float]


def make_evaluator(archive: Archive, settings: RolloutSettings) -> Any:
    """The Brax evaluator for ``archive``'s env, compiled lazily for ``settings``' shape."""
    from lightning_pdiff.evaluation.evaluator import Evaluator

    return Evaluator(
        archive.env.name,
        archive.spec,
        num_policies=settings.chunk_size or len(archive),
        num_episodes=settings.num_episodes,
        episode_length=settings.episode_length or archive.env.episode_length,
        backend=settings.backend or archive.env.backend,
        chunk_size=settings.chunk_size,
    )


def evaluate_policies(
    evaluator: Any, params: torch.Tensor, obs_mean: torch.Tensor, obs_var: torch.Tensor, seed: int
) -> Rollouts:
    """Roll every policy out with the same ``seed``'s reset keys; non-finite results become NaN."""
    res = evaluator.evaluate(params.float().contiguous(), obs_mean.float().contiguous(),
                             obs_var.float().contiguous(), seed=seed)
    obj = np.asarray(res.objectives, np.float64).copy()
    meas = np.asarray(res.measures, np.float64).copy()
    bad = np.asarray(res.nonfinite, bool) | ~np.isfinite(obj) | ~np.isfinite(meas).all(1)
    obj[bad] = np.nan
    meas[bad] = np.nan
    return Rollouts(obj, np.asarray(res.episode_lengths, np.float64).mean(1), meas, bad)


def archive_policies(archive: Archive) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The archive's own policies ``(params, obs_mean, obs_var)``, in archive order."""
    batch = elite_batch(archive, np.arange(len(archive)))
    return batch["params"], batch["obs_mean"], batch["obs_var"]


def cached_rollouts(
    cache: RolloutCache, evaluator: Any, policies: tuple[torch.Tensor, torch.Tensor, torch.Tensor], seed: int
) -> Rollouts:
    """:func:`evaluate_policies`, read from ``cache`` when it holds this exact rollout, and stored there if not."""
    key = rollout_key(evaluator, policies, seed)
    hit = cache.get(key)
    fields = [f.name for f in dataclasses.fields(Rollouts)]
    if hit is not None and all(name in hit for name in fields):
        return Rollouts(**{name: hit[name] for name in fields})
    out = evaluate_policies(evaluator, *policies, seed)
    cache.put(key, dataclasses.asdict(out))
    return out


def source_policies(
    source: ReconstructionSource, archive: Archive, seed: int, batch_size: int = 512
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The source's policy for every elite of ``archive``, in archive order."""
    parts = []
    for s in range(0, len(archive), batch_size):
        rows = np.arange(s, min(s + batch_size, len(archive)))
        params, mean, var = source.rollout_policies(elite_batch(archive, rows), seed=seed)
        parts.append((params.detach().cpu().float(), mean.detach().cpu().float(), var.detach().cpu().float()))
    params, mean, var = (torch.cat(p) for p in zip(*parts))
    if params.shape != (len(archive), archive.spec.num_params):
        raise ValueError(
            f"the model produced parameters of shape {tuple(params.shape)} for {len(archive)} elites of "
            f"{archive.spec.describe()}: it was trained on a different policy architecture"
        )
    return params, mean, var


def _reconstruct(archive: Archive, r: Rollouts) -> ReconstructionResult:
    return reconstruct_archive(
        r.objectives, r.measures, archive.grid, target_measures=archive.measures, traj_lengths=r.lengths,
        env_name=archive.env.name,
    )


def _seed_metrics(
    original: ReconstructionResult, generated: ReconstructionResult, noise: ReconstructionResult,
    orig: Rollouts, gen: Rollouts, noisy: Rollouts,
) -> dict[str, float]:
    cmp, floor = compare_reconstructions(generated, original), compare_reconstructions(noise, original)

    def qd(r: ReconstructionResult) -> float:
        return float(r.qd_score_ppga if r.qd_score_ppga is not None else r.qd_score_pyribs)

    def qd_ratio(c: Any) -> float:
        return float(c.qd_ratio_ppga if c.qd_ratio_ppga is not None else c.qd_ratio_pyribs)

    return {
        "qd_score": qd(generated),
        "coverage": generated.coverage,
        "original_qd_score": qd(original),
        "original_coverage": original.coverage,
        "qd_ratio": qd_ratio(cmp),
        "qd_ratio_pyribs": float(cmp.qd_ratio_pyribs),
        "coverage_ratio": cmp.coverage_ratio,
        "reward_ratio": reward_ratio(gen.objectives, orig.objectives),
        "mean_error_in_measure": float(generated.mem) if generated.mem is not None else math.nan,
        "original_mean_error_in_measure": float(original.mem) if original.mem is not None else math.nan,
        "measure_js_divergence": measure_js_divergence(gen.measures, orig.measures),
        "noise_floor_qd_ratio": qd_ratio(floor),
        "noise_floor_coverage_ratio": floor.coverage_ratio,
        "noise_floor_reward_ratio": reward_ratio(noisy.objectives, orig.objectives),
        "nonfinite_policies": float(gen.nonfinite.sum()),
    }


def evaluate_seed(
    source: ReconstructionSource, archive: Archive, evaluator: Any, seed: int, settings: RolloutSettings,
    bar: tqdm | None = None, cache: RolloutCache | None = None,
) -> SeedResult:
    """Steps 1-4 of the module docstring for one seed (the same seed drives the source's sampling).

    ``bar`` advances by one after each of the three rollout passes. With a ``cache``, the two passes of the
    archive's own policies (originals and noise floor) are read from it when present and stored otherwise.
    """
    originals = archive_policies(archive)

    def rollout(what: str, policies: tuple[torch.Tensor, torch.Tensor, torch.Tensor], keys_seed: int,
                cached: bool = False) -> Rollouts:
        if bar is not None:
            bar.set_postfix_str(f"seed {seed}: {what}")
        if cached and cache is not None:
            out = cached_rollouts(cache, evaluator, policies, keys_seed)
        else:
            out = evaluate_policies(evaluator, *policies, keys_seed)
        if bar is not None:
            bar.update(1)
        return out

    orig = rollout("originals", originals, seed, cached=True)
    gen = rollout("model policies", source_policies(source, archive, seed, settings.generate_batch), seed)
    noisy = rollout("noise floor", originals, seed + NOISE_FLOOR_SEED_OFFSET, cached=True)
    o, g, n = _reconstruct(archive, orig), _reconstruct(archive, gen), _reconstruct(archive, noisy)
    return SeedResult(seed, o, g, n, _seed_metrics(o, g, n, orig, gen, noisy))


def reconstruction_report(
    source: ReconstructionSource, archive: Archive, seeds: Sequence[int] = (0,),
    settings: RolloutSettings = RolloutSettings(), extra: Mapping[str, Any] | None = None,
    show_progress: bool = True, cache: RolloutCache | None = None,
) -> tuple[dict[str, Any], list[SeedResult]]:
    """Evaluate ``source`` on ``archive`` over ``seeds`` (``cache``: see :func:`evaluate_seed`).

    Returns:
        ``(report, results)``: ``report`` holds every metric's mean over seeds under its own name, its standard
        deviation as ``<name>_std`` (population std; 0 for one seed), the per-seed values under ``per_seed``,
        the settings, and ``extra``; ``results`` the per-seed reconstructions (for figures).
    """
    if not seeds:
        raise ValueError("need at least one seed")
    evaluator = make_evaluator(archive, settings)
    results = []
    with tqdm(total=3 * len(seeds), desc="reconstruct", disable=not show_progress, unit="pass") as bar:
        for seed in seeds:
            results.append(evaluate_seed(source, archive, evaluator, int(seed), settings, bar, cache))
    report = summarise(results)
    report.update({
        "num_elites": len(archive),
        "grid_dims": list(archive.grid.dims),
        "env": archive.env.name,
        "backend": settings.backend or archive.env.backend,
        "num_episodes": settings.num_episodes,
        "episode_length": settings.episode_length or archive.env.episode_length,
        "seeds": [int(s) for s in seeds],
        "noise_floor_seed_offset": NOISE_FLOOR_SEED_OFFSET,
        "qd_score_convention": "ppga" if results[0].original.qd_score_ppga is not None else "pyribs",
    })
    if extra:
        report.update(extra)
    return report, results


def summarise(results: Sequence[SeedResult]) -> dict[str, Any]:
    """Mean, ``_std`` and ``per_seed`` of every metric over seeds."""
    names = list(results[0].metrics)
    out: dict[str, Any] = {}
    for name in names:
        values = np.array([r.metrics[name] for r in results], np.float64)
        out[name] = float(np.mean(values))
        out[f"{name}_std"] = float(np.std(values))
    out["per_seed"] = [{"seed": r.seed, **r.metrics} for r in results]
    return out


def report_figures(result: SeedResult, name: str = "generated") -> dict[str, Any]:
    """Figures of one seed: ``cdf`` (original, model, noise floor on shared thresholds) and ``heatmaps``
    (original vs model; archives with more than two measures show measures 0 and 1)."""
    from lightning_pdiff.evaluation.metrics import objective_cdf
    from lightning_pdiff.evaluation.plots import cdf_figure, side_by_side_heatmaps

    recs = {"original (re-evaluated)": result.original, name: result.generated,
            "noise floor (originals, new keys)": result.noise_floor}
    all_obj = np.concatenate([r.archive.data("objective") for r in recs.values()])
    thresholds = np.linspace(np.nanmin(all_obj), np.nanmax(all_obj), 200) if len(all_obj) else None
    cdfs = {
        label: objective_cdf(r.archive.data("objective"), r.grid.num_cells, thresholds) for label, r in recs.items()
    }
    dims = None if result.original.grid.measure_dim <= 2 else (0, 1)
    return {
        "cdf": cdf_figure(cdfs, title="Archive CDF"),
        "heatmaps": side_by_side_heatmaps(result.original, result.generated, dims=dims,
                                          titles=("Original (re-evaluated)", name)),
    }
