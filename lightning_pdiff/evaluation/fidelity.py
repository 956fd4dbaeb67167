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

Steps 1, 2 and 4 are :func:`rollout_and_score`, the one scoring path of the package: the training callback
(``lightning_pdiff.callbacks.RolloutEvaluation``) calls it on the archive's CVT subset every few epochs, sharing the
rollouts out across DDP ranks (:func:`evaluate_policies`), so what it logs equals this report on that subset.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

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
from lightning_pdiff.models.protocols import Policies, PolicySource

#: Added to a seed to get the noise floor's reset keys (disjoint from every seed's own keys for small seeds).
NOISE_FLOOR_SEED_OFFSET = 1_000_003


#: The old name of :class:`~lightning_pdiff.models.protocols.PolicySource`, kept for imports.
ReconstructionSource = PolicySource


@dataclasses.dataclass(frozen=True)
class RolloutSettings:
    """How every policy is evaluated.

    Attributes:
        num_episodes: Episodes per policy (paper: 50).
        episode_length: Steps per episode (None: the archive's).
        backend: Brax backend (None: the archive's).
        chunk_size: Policies per compiled rollout call (None: at most 64 on a CPU, within a memory budget; from the
            memory budget alone on an accelerator).
        generate_batch: Elites passed to the source at once.
        devices: JAX devices the chunks are spread over (two CPU devices: two cores roll out two chunks at once).
            The chunk size stays the one a single device compiles, so the results equal one device's bit for bit.
    """

    num_episodes: int = 50
    episode_length: int | None = None
    backend: str | None = None
    chunk_size: int | None = None
    generate_batch: int = 512
    devices: int = 1


@dataclasses.dataclass
class Rollouts:
    """Per-policy results of one evaluation pass: mean objective, mean episode length, measures, non-finite flag
    (a non-finite policy has NaN objective and measures)."""

    objectives: np.ndarray
    lengths: np.ndarray
    measures: np.ndarray
    nonfinite: np.ndarray

    def __len__(self) -> int:
        return len(self.objectives)

    def split(self, n: int) -> tuple[Rollouts, Rollouts]:
        """The first ``n`` policies' results and the rest's."""
        fields = [getattr(self, f.name) for f in dataclasses.fields(self)]
        return Rollouts(*(a[:n] for a in fields)), Rollouts(*(a[n:] for a in fields))


@dataclasses.dataclass
class Scored:
    """A source's policies for a set of elites, rolled out next to the originals with the same keys, and scored.

    Attributes:
        metrics: :func:`score_rollouts`' metrics.
        original: The re-evaluated originals inserted into an empty archive of the grid.
        generated: The source's policies inserted the same way.
        original_rollouts: Per-policy results of the originals, in elite order.
        generated_rollouts: Per-policy results of the source's policies, in elite order.
    """

    metrics: dict[str, float]
    original: ReconstructionResult
    generated: ReconstructionResult
    original_rollouts: Rollouts
    generated_rollouts: Rollouts


@dataclasses.dataclass
class SeedResult:
    """One seed's three reconstructions and the scalar metrics derived from them."""

    seed: int
    original: ReconstructionResult
    generated: ReconstructionResult
    noise_floor: ReconstructionResult
    metrics: dict[str, float]


#: Policies per compiled rollout call on a CPU when none is asked for (at most; the memory budget may allow fewer):
#: ``benchmarks/chunk.py`` measured chunks of 64 faster than the memory budget's larger ones (docs/results.md,
#: "Benchmarks"). On an accelerator the memory budget alone decides.
CPU_CHUNK = 64


def default_chunk(num_policies: int) -> int:
    """The batch the evaluator is compiled for when no chunk size is asked for: at most :data:`CPU_CHUNK` on a
    CPU, ``num_policies`` (then bounded by the memory budget) on an accelerator."""
    import jax

    return min(CPU_CHUNK, num_policies) if jax.default_backend() == "cpu" else num_policies


def usable_cores() -> int:
    """The cores this process may run on (``taskset`` and cgroup CPU sets count; at least 1)."""
    import os

    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def rollout_devices(requested: int | None = None) -> int:
    """The JAX devices an evaluation spreads its chunks over.

    ``None`` (the default of ``--devices``): on a CPU one device per usable core (:func:`usable_cores`), as many as
    JAX can still be given; JAX fixes its CPU device count when it first runs, so a process that has rolled out
    already keeps the devices it has. On an accelerator, 1. A number: exactly that many (1 always works).

    Raises:
        ValueError: ``requested`` is not positive, or JAX has started with fewer devices (the ``--devices`` line).
    """
    from lightning_pdiff.evaluation.evaluator import use_host_devices

    if requested is not None:
        if requested <= 0:
            raise ValueError(f"--devices: {requested} is not a positive number of devices (e.g. --devices 2)")
        try:
            return 1 if requested == 1 else len(use_host_devices(requested))
        except RuntimeError as e:
            raise ValueError(f"--devices {requested}: {e}") from e
    import jax

    cores = usable_cores()
    if cores > 1 and jax.config.jax_num_cpu_devices < cores:
        try:
            jax.config.update("jax_num_cpu_devices", cores)
        except RuntimeError:  # JAX has started: keep what it has
            pass
    devices = jax.devices()
    if devices[0].platform != "cpu":
        return 1
    return max(1, min(cores, len(devices)))


def make_evaluator(archive: Archive, settings: RolloutSettings) -> Any:
    """The Brax evaluator for ``archive``'s env, compiled lazily for ``settings``' shape (without a chunk size:
    :func:`default_chunk`'s, within the memory budget)."""
    from lightning_pdiff.evaluation.evaluator import Evaluator

    return Evaluator(
        archive.env.name,
        archive.spec,
        num_policies=settings.chunk_size or default_chunk(len(archive)),
        num_episodes=settings.num_episodes,
        episode_length=settings.episode_length or archive.env.episode_length,
        backend=settings.backend or archive.env.backend,
        chunk_size=settings.chunk_size,
        devices=settings.devices,
        # The one-device chunk on any number of devices: --devices changes the wall time, not the numbers.
        split_chunk=False,
    )


def evaluate_policies(
    evaluator: Any, params: torch.Tensor, obs_mean: torch.Tensor, obs_var: torch.Tensor, seed: int, *,
    rank: int = 0, world_size: int = 1, sum_across_ranks: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> Rollouts:
    """Roll every policy out with the same ``seed``'s reset keys; non-finite results become NaN.

    Across ``world_size`` processes, the policies are cut into slices of the evaluator's compiled chunk size;
    slice ``j`` is rolled out by rank ``j % world_size``, every other rank contributes zeros, and
    ``sum_across_ranks`` (an all-reduce sum every rank calls once) gives every rank all results. Each policy sits
    at the same position of the same compiled chunk whatever the number of processes, so the results equal a
    single-process run bit for bit.
    """
    n = int(params.shape[0])
    if world_size > 1 and sum_across_ranks is None:
        raise ValueError("rolling out across ranks needs sum_across_ranks")
    c = int(evaluator.chunk_size)
    rows = np.arange(n) if world_size == 1 else np.concatenate(
        [np.arange(s, min(s + c, n)) for j, s in enumerate(range(0, n, c)) if j % world_size == rank] or [[]]
    ).astype(np.int64)
    # Columns: objective, mean length, nonfinite flag, measures (a buffer that can be summed across ranks).
    out = torch.zeros(n, 3 + evaluator.measure_dim, dtype=torch.float64)
    if len(rows):
        # This rank's slices in one call: each starts at a multiple of the chunk size, so chunks line up.
        idx = torch.from_numpy(rows)
        res = evaluator.evaluate(params[idx].float().contiguous(), obs_mean[idx].float().contiguous(),
                                 obs_var[idx].float().contiguous(), seed=seed)
        obj = np.asarray(res.objectives, np.float64)
        meas = np.asarray(res.measures, np.float64)
        bad = np.asarray(res.nonfinite, bool) | ~np.isfinite(obj) | ~np.isfinite(meas).all(1)
        out[idx, 0] = torch.from_numpy(obj)
        out[idx, 1] = torch.from_numpy(np.asarray(res.episode_lengths, np.float64).mean(1))
        out[idx, 2] = torch.from_numpy(bad.astype(np.float64))
        out[idx, 3:] = torch.from_numpy(meas)
    # NaN (a blown-up policy) would poison the sum: a finite placeholder goes through, the flag carries the fact.
    out = torch.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)
    if world_size > 1:
        out = sum_across_ranks(out).cpu().to(torch.float64)
    arr = out.numpy().copy()
    bad = arr[:, 2] > 0
    arr[bad, 0] = np.nan
    arr[bad, 3:] = np.nan
    return Rollouts(arr[:, 0], arr[:, 1], arr[:, 3:], bad)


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
    source: PolicySource, archive: Archive, seed: int, batch_size: int = 512, device: torch.device | str = "cpu"
) -> Policies:
    """The source's policy for every elite of ``archive``, in archive order, on the CPU (the elites are handed to
    the source on ``device``)."""
    parts = []
    for s in range(0, len(archive), batch_size):
        rows = np.arange(s, min(s + batch_size, len(archive)))
        params, mean, var = source.make_policies(elite_batch(archive, rows, device), seed=seed)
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


def _qd(r: ReconstructionResult) -> float:
    return float(r.qd_score_ppga if r.qd_score_ppga is not None else r.qd_score_pyribs)


def _qd_ratio(c: Any) -> float:
    return float(c.qd_ratio_ppga if c.qd_ratio_ppga is not None else c.qd_ratio_pyribs)


def score_rollouts(archive: Archive, orig: Rollouts, gen: Rollouts) -> Scored:
    """Score a source's rollouts against the originals' (same elites of ``archive``, same keys).

    Both sets are inserted into an empty archive of ``archive``'s grid (best per cell; PPGA QD score with the
    env's offset). Metrics: ``qd_score``, ``coverage``, ``original_qd_score``, ``original_coverage``,
    ``qd_ratio`` (PPGA convention where known), ``qd_ratio_pyribs``, ``coverage_ratio``, ``reward_ratio`` (a
    non-finite policy earns 0), ``mean_error_in_measure`` (to the elites' recorded measures),
    ``original_mean_error_in_measure``, ``measure_js_divergence``, ``cell_hit_rate`` (:func:`cell_hit_rate`) and
    ``nonfinite_policies``.
    """
    original, generated = _reconstruct(archive, orig), _reconstruct(archive, gen)
    cmp = compare_reconstructions(generated, original)
    metrics = {
        "qd_score": _qd(generated),
        "coverage": generated.coverage,
        "original_qd_score": _qd(original),
        "original_coverage": original.coverage,
        "qd_ratio": _qd_ratio(cmp),
        "qd_ratio_pyribs": float(cmp.qd_ratio_pyribs),
        "coverage_ratio": cmp.coverage_ratio,
        "reward_ratio": reward_ratio(gen.objectives, orig.objectives),
        "mean_error_in_measure": float(generated.mem) if generated.mem is not None else math.nan,
        "original_mean_error_in_measure": float(original.mem) if original.mem is not None else math.nan,
        "measure_js_divergence": measure_js_divergence(gen.measures, orig.measures),
        "cell_hit_rate": cell_hit_rate(archive, orig, gen),
        "nonfinite_policies": float(gen.nonfinite.sum()),
    }
    return Scored(metrics, original, generated, orig, gen)


def cell_hit_rate(archive: Archive, orig: Rollouts, gen: Rollouts) -> float:
    """Share of elites whose source policy lands in the grid cell its original lands in, both rolled out with the
    same reset keys (a non-finite policy misses).

    Unlike coverage, this sees a model that pulls policies toward the archive's centre on a spread-out subset:
    fifty policies from fifty distant regions never collide in a cell, so their coverage ratio stays near 1 while
    each one lands in a neighbour of its own cell.
    """
    ok = ~(orig.nonfinite | gen.nonfinite) & np.isfinite(gen.measures).all(1) & np.isfinite(orig.measures).all(1)
    if not ok.any():
        return 0.0
    hit = archive.grid.cell_index(gen.measures[ok]) == archive.grid.cell_index(orig.measures[ok])
    return float(hit.sum() / len(ok))


def rollout_and_score(
    source: PolicySource, archive: Archive, evaluator: Any, seed: int, *, originals: Rollouts | None = None,
    generate_batch: int = 512, device: torch.device | str = "cpu", rank: int = 0, world_size: int = 1,
    sum_across_ranks: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> Scored:
    """The one scoring path: ``source``'s policy for every elite of ``archive``, rolled out with reset keys
    ``seed`` (the same seed drives the source's sampling) next to the originals, non-finite results masked,
    scored by :func:`score_rollouts`.

    Args:
        source: What makes the policies (elites are handed to it on ``device``, ``generate_batch`` at a time).
        archive: The elites (a whole archive, or a subset made with :meth:`Archive.select`).
        evaluator: The compiled rollout (:func:`make_evaluator`).
        seed: Sampling seed and reset-key seed.
        originals: The originals' rollouts with this evaluator and seed, when already known (a cache); without
            them the originals are rolled out in the same evaluator calls as the source's policies.
        rank, world_size, sum_across_ranks: Share the rollouts out across processes (:func:`evaluate_policies`).
    """
    generated = source_policies(source, archive, seed, generate_batch, device)
    shard = dict(rank=rank, world_size=world_size, sum_across_ranks=sum_across_ranks)
    if originals is None:
        both = [torch.cat([a, b]) for a, b in zip(archive_policies(archive), generated)]
        originals, gen = evaluate_policies(evaluator, *both, seed, **shard).split(len(archive))
    else:
        if len(originals) != len(archive):
            raise ValueError(f"{len(originals)} original rollouts for {len(archive)} elites")
        gen = evaluate_policies(evaluator, *generated, seed, **shard)
    return score_rollouts(archive, originals, gen)


def evaluate_seed(
    source: PolicySource, archive: Archive, evaluator: Any, seed: int, settings: RolloutSettings,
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
    if bar is not None:
        bar.set_postfix_str(f"seed {seed}: model policies")
    scored = rollout_and_score(source, archive, evaluator, seed, originals=orig, generate_batch=settings.generate_batch)
    if bar is not None:
        bar.update(1)
    noisy = rollout("noise floor", originals, seed + NOISE_FLOOR_SEED_OFFSET, cached=True)
    noise = _reconstruct(archive, noisy)
    floor = compare_reconstructions(noise, scored.original)
    metrics = dict(scored.metrics)
    nonfinite = metrics.pop("nonfinite_policies")
    metrics.update({
        "noise_floor_qd_ratio": _qd_ratio(floor),
        "noise_floor_coverage_ratio": floor.coverage_ratio,
        "noise_floor_reward_ratio": reward_ratio(noisy.objectives, orig.objectives),
        "noise_floor_cell_hit_rate": cell_hit_rate(archive, orig, noisy),
        "nonfinite_policies": nonfinite,
    })
    return SeedResult(seed, scored.original, scored.generated, noise, metrics)


def reconstruction_report(
    source: PolicySource, archive: Archive, seeds: Sequence[int] = (0,),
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
