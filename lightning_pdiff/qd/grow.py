"""Grow an archive with the model distilled from it: ask the LDM for policies at the measures of the cells the archive
lacks (and of cells whose elite is weak), evaluate them, keep the survivors.

Each iteration proposes ``batch_size`` candidates from one *source* (``GrowConfig.sources`` is cycled):

- ``model``: the measure-conditioned LDM, asked for the centres of target cells (below), decoded by its VAE; each
  policy carries the observation normaliser the VAE decodes for it.
- ``cma_mae``: CMA-MAE emitters (pyribs ``EvolutionStrategyEmitter``, improvement ranking, soft thresholds), started
  from the archive's best elite and restarting from its elites, as ``pdiff archive generate --algorithm cma_mae``
  continues a run; ``--mix`` alternates them with the model.
- ``iso_line``: Iso+LineDD mutations of the elites (``IsoLineEmitter``); for the benchmark.
- ``vae_random``: random latents (Gaussian with the training latents' spread) decoded by the VAE; for the benchmark.

The emitters' candidates are evaluated with the generator's running observation normaliser (the starting
archive's, from its ``generator_state`` when it has one, else pooled from its elites' normalisers, and updated with
every observation since), as :mod:`lightning_pdiff.qd.generator` evaluates its own.

Target cells of the model (``targets``), from the archive as it stands before each iteration:

- ``neighbours``: for an elite drawn at random, the empty cell nearest to its cell (grid distance, ties at random):
  empty cells next to dense regions are asked for more often;
- ``frontier``: uniform over the empty cells that touch a filled one (any of the ``3^k - 1`` neighbours);
- ``uniform``: uniform over all empty cells.

A share ``weak_share`` of each model batch asks for the cells of weak elites instead: those below the
``weak_quantile`` quantile of the objectives, or that fell before the episode's end. With no empty target left, the
whole batch goes to weak cells.

Rules, those of the generator with ``survivors_only``: every candidate is scored by the mean over ``episodes``
episodes from the iteration's reset keys (``extras["eval_seed"]``), and only candidates alive at the end of every
episode, with finite results, enter the archive (pyribs ``GridArchive``: a better objective replaces a cell's
elite). The starting elites keep their stored objectives.

Each elite's origin is recorded (``extras["origin"]``, :data:`lightning_pdiff.archive.native.ORIGINS`): the
starting archive, the model, or an emitter; an elite of an earlier grown archive keeps its own.

The *hit rate* is the share of requests for an empty cell whose policy survived and landed in that very cell.
``metadata["history"]`` holds one row per iteration (evaluations, coverage, QD score, new cells, hits, requests),
the curves of ``benchmarks/grow.py``. Checkpoints (every ``checkpoint_every`` iterations and at the end) are
native archives with the run's state; ``resume=True`` continues one, with the random streams reseeded from
``(seed, iteration)`` (valid, not bit-identical to an uninterrupted run), the CMA-MAE emitters restarted from the
best elite.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np

from lightning_pdiff import sigint
from lightning_pdiff.archive import Archive, ArchiveError, load_archive, save_archive
from lightning_pdiff.archive.archive import QD_OFFSETS_PER_STEP, qd_score
from lightning_pdiff.archive.native import ORIGINS, elite_origins
from lightning_pdiff.qd.generator import (
    RunningObsStats,
    checkpoint_path_of,
    eval_seed,
    refuse_unfinished_run,
    settings_difference,
)

log = logging.getLogger(__name__)

Source = Literal["model", "cma_mae", "iso_line", "vae_random"]
#: The origin each source's elites record.
SOURCE_ORIGIN = {"model": "model", "vae_random": "model", "cma_mae": "emitter", "iso_line": "emitter"}
TARGETS = ("neighbours", "frontier", "uniform")


@dataclasses.dataclass(frozen=True)
class GrowConfig:
    """Settings of one growing run (the module docstring says what they mean)."""

    #: Candidates to evaluate in all (the last batch is cut to it, so the count is exact).
    evaluations: int
    batch_size: int = 64
    episodes: int = 2
    targets: Literal["neighbours", "frontier", "uniform"] = "neighbours"
    weak_share: float = 0.25
    weak_quantile: float = 0.25
    sources: tuple[str, ...] = ("model",)
    seed: int = 0
    checkpoint_every: int = 10
    #: LDM sampling settings (``None``: the model's).
    guidance_scale: float | None = None
    num_steps: int | None = None
    sampler: str | None = None
    #: CMA-MAE (``cma_mae`` source) and Iso+LineDD (``iso_line``) settings, the generator's defaults.
    es: str = "sep_cma_es"
    sigma0: float = 0.02
    num_emitters: int = 2
    learning_rate: float = 0.01
    threshold_min: float = 0.0
    iso_sigma: float = 0.005
    line_sigma: float = 0.05
    #: Rollout layout (``Evaluator`` arguments); they change the last bits of the results, not their meaning.
    chunk_size: int | None = None
    devices: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "sources", tuple(self.sources))
        if self.evaluations < 1:
            raise ValueError(f"--evaluations must be at least 1, got {self.evaluations}")
        if self.batch_size < 1 or self.episodes < 1:
            raise ValueError("--batch-size and --episodes must be positive")
        if self.checkpoint_every < 1:
            raise ValueError(f"--checkpoint-every must be at least 1, got {self.checkpoint_every}")
        if self.targets not in TARGETS:
            raise ValueError(f"--targets {self.targets!r}: choose one of {', '.join(TARGETS)}")
        if not 0.0 <= self.weak_share <= 1.0 or not 0.0 <= self.weak_quantile <= 1.0:
            raise ValueError("--weak-share and --weak-quantile must lie in [0, 1]")
        unknown = [s for s in self.sources if s not in SOURCE_ORIGIN]
        if not self.sources or unknown:
            raise ValueError(f"unknown sources {unknown} (choose from {', '.join(SOURCE_ORIGIN)})")
        if not {"model", "vae_random"} & set(self.sources) and self.evaluations % self.batch_size:
            raise ValueError(f"--evaluations {self.evaluations} must be a multiple of --batch-size {self.batch_size} "
                             "when only emitters propose (their batches are whole)")
        if "cma_mae" in self.sources and (self.num_emitters < 1 or self.batch_size % self.num_emitters):
            raise ValueError(f"--batch-size {self.batch_size} must be a positive multiple of the {self.num_emitters} "
                             "CMA-MAE emitters")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["sources"] = list(self.sources)
        return d


#: Settings a resumed run may change: its budget, how often it checkpoints, the rollout layout.
FREE_SETTINGS = ("evaluations", "checkpoint_every", "chunk_size", "devices")


# ------------------------------------------------------------------------------------------ target cells
def cell_centres(cells: np.ndarray, dims: tuple[int, ...], lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """``(n, k)`` measures at the centres of the flat ``cells``."""
    coords = np.stack(np.unravel_index(np.asarray(cells, np.int64), dims), 1).astype(np.float64)
    return lower + (coords + 0.5) * (upper - lower) / np.asarray(dims)


def frontier_cells(filled: np.ndarray, dims: tuple[int, ...]) -> np.ndarray:
    """Flat indices of the empty cells with a filled neighbour (any of the ``3^k - 1`` around it)."""
    occupied = np.zeros(int(np.prod(dims)), bool)
    occupied[np.asarray(filled, np.int64)] = True
    grid = occupied.reshape(dims)
    padded = np.pad(grid, 1)
    near = np.zeros_like(grid)
    for shift in itertools.product((0, 1, 2), repeat=len(dims)):
        near |= padded[tuple(slice(s, s + d) for s, d in zip(shift, dims))]
    return np.flatnonzero(near & ~grid)


def choose_targets(filled: np.ndarray, dims: tuple[int, ...], n: int, strategy: str,
                   rng: np.random.Generator) -> np.ndarray:
    """``n`` empty cells to ask for (flat indices, repeats allowed; fewer, possibly none, when no empty cell fits).

    Args:
        filled: Flat indices of the filled cells.
        dims: The grid.
        n: Requests.
        strategy: ``neighbours``, ``frontier`` or ``uniform`` (module docstring). Without a filled cell, the first
            two fall back to ``uniform``.
        rng: The random stream.
    """
    total = int(np.prod(dims))
    filled = np.unique(np.asarray(filled, np.int64))
    empty = np.setdiff1d(np.arange(total), filled)
    if n <= 0 or not len(empty):
        return np.zeros(0, np.int64)
    if strategy == "uniform" or not len(filled):
        return rng.choice(empty, n)
    if strategy == "frontier":
        return rng.choice(frontier_cells(filled, dims), n)
    if strategy != "neighbours":
        raise ValueError(f"unknown target strategy {strategy!r} (choose one of {', '.join(TARGETS)})")
    empty_xy = np.stack(np.unravel_index(empty, dims), 1).astype(np.float64)
    seeds = np.stack(np.unravel_index(rng.choice(filled, n), dims), 1).astype(np.float64)
    dist = ((seeds[:, None] - empty_xy[None]) ** 2).sum(-1)
    dist += rng.uniform(0.0, 1e-3, dist.shape)  # ties at random (grid distances differ by at least 1e-3 apart)
    return empty[np.argmin(dist, axis=1)]


def weak_cells(cells: np.ndarray, objectives: np.ndarray, min_length: np.ndarray, episode_length: int,
               quantile: float) -> np.ndarray:
    """Flat indices of the cells whose elite is weak: below the ``quantile`` quantile of the objectives, or fell
    before step ``episode_length``."""
    if not len(cells):
        return np.zeros(0, np.int64)
    low = objectives < np.quantile(objectives, quantile) if quantile > 0 else np.zeros(len(cells), bool)
    return np.asarray(cells, np.int64)[low | (min_length < episode_length)]


# ------------------------------------------------------------------------------------------------- the run
class ArchiveGrower:
    """Grows ``archive_path`` with the LDM at ``checkpoint`` and writes the result to ``out``.

    Args:
        config: The run's settings.
        archive_path: The starting archive (native or any readable format; it must record its env).
        checkpoint: A measure-conditioned LDM checkpoint trained on archives of these policies.
        out: The grown archive to write.
        resume: Continue from ``<out>.ckpt.safetensors``.
        overwrite: Replace ``out``, and start again over an unfinished run's checkpoint (without ``resume`` or
            ``overwrite`` such a checkpoint is refused, as ``pdiff archive generate`` refuses it).
        progress: A tqdm progress bar.
        allow_env_mismatch: Run a model trained on another env (warns).
        read_options: :func:`~lightning_pdiff.archive.load_archive` arguments for the starting archive.

    Raises:
        FileExistsError: ``out`` exists, or an unfinished run's checkpoint does (above).
        ValueError: a model that is not a measure LDM of these policies, an archive without env, bad settings.
        ArchiveError: the archive cannot be read, or a checkpoint of other settings or inputs.
    """

    def __init__(self, config: GrowConfig, archive_path: str | Path, checkpoint: str | Path, out: str | Path,
                 resume: bool = False, overwrite: bool = False, progress: bool = True,
                 allow_env_mismatch: bool = False, **read_options: Any) -> None:
        self.config = config
        self.out = Path(out)
        self.checkpoint_path = checkpoint_path_of(self.out)
        resuming = refuse_unfinished_run(self.out, self.checkpoint_path, resume, overwrite)
        from lightning_pdiff.evaluation.evaluator import Evaluator
        from lightning_pdiff.models.loading import load_generator, model_archive

        self.progress = progress
        self.loaded = load_generator(checkpoint)
        if self.loaded.conditioning != "measures":
            raise ValueError(f"{checkpoint}: is a {self.loaded.conditioning}-conditioned LDM; growing asks for the "
                             "measures of cells, so it needs a measure-conditioned one")
        path, start = model_archive(self.loaded, str(archive_path), allow_env_mismatch=allow_env_mismatch,
                                    **read_options)
        start = start.validate()
        if start.env is None:
            raise ValueError(f"{path}: records no env, and growing evaluates policies in it (pass --env, "
                             "--backend and --episode-length for such a file)")
        if start.measure_dim != self.loaded.model.hparams.measure_dim:
            raise ValueError(f"{path}: has {start.measure_dim} measures, the model {checkpoint} "
                             f"{self.loaded.model.hparams.measure_dim}")
        self.start = start
        self.start_path = str(path)
        self.env = start.env
        self.spec = start.spec
        self.grid = start.grid
        self.inputs = {"archive": self.start_path, "archive_content_sha256": start.content_sha256(),
                       "checkpoint": str(Path(checkpoint).resolve())}
        self.evaluator = Evaluator(self.env.name, self.spec, num_policies=config.batch_size,
                                   num_episodes=config.episodes, episode_length=self.env.episode_length,
                                   backend=self.env.backend, chunk_size=config.chunk_size, devices=config.devices)
        self.obs_stats = _starting_obs_stats(start)
        self.iteration = 0
        self.evaluations = 0
        self.elapsed = 0.0
        self.history: list[dict[str, Any]] = []
        self.totals = {"new_cells": 0, "hits": 0, "empty_requests": 0, "weak_requests": 0, "improved": 0}
        #: ``(evaluations, elites)`` of the checkpoint on disk that a resume continues from (``None``: none yet).
        self.checkpointed: tuple[int, int] | None = None
        self._build_archives()
        if resuming:
            self._restore(self.checkpoint_path)
        else:
            if resume:
                log.warning("no checkpoint at %s: starting a new run", self.checkpoint_path)
            self._insert(start.params, start.objectives, start.measures, _elite_fields(start))
        self.start_row = self._start_row()
        self._build_emitters()

    # ------------------------------------------------------------------ pyribs objects
    def _grid_archive(self, **kwargs: Any) -> Any:
        from ribs.archives import GridArchive

        obs = self.spec.obs_dim
        return GridArchive(
            solution_dim=self.spec.num_params, dims=self.grid.dims, ranges=self.grid.ranges, seed=self.config.seed,
            solution_dtype=np.float32,
            extra_fields={"obs_mean": ((obs,), np.float32), "obs_var": ((obs,), np.float32),
                          "traj_length": ((), np.int32), "min_length": ((), np.int32), "eval_seed": ((), np.int64),
                          "origin": ((), np.uint8)},
            **kwargs,
        )

    def _build_archives(self) -> None:
        #: The elites (what is written out).
        self.archive = self._grid_archive()
        #: CMA-MAE's soft-threshold archive, which its emitters rank against (``cma_mae`` source only).
        self.search_archive = self._grid_archive(learning_rate=self.config.learning_rate,
                                                 threshold_min=self.config.threshold_min) \
            if "cma_mae" in self.config.sources else None

    def _insert(self, params: np.ndarray, objectives: np.ndarray, measures: np.ndarray,
                fields: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        info = self.archive.add(np.asarray(params, np.float32), objectives, measures, **fields)
        if self.search_archive is not None:
            self.search_archive.add(np.asarray(params, np.float32), objectives, measures, **fields)
        return info

    def _best_elite(self) -> np.ndarray:
        d = self.archive.data(["solution", "objective"])
        return np.asarray(d["solution"][int(np.argmax(d["objective"]))], dtype=np.float64)

    def _build_emitters(self) -> None:
        """The emitters of the ``cma_mae`` and ``iso_line`` sources, seeded for the current iteration."""
        from ribs.emitters import EvolutionStrategyEmitter, IsoLineEmitter
        from ribs.schedulers import Scheduler

        cfg = self.config
        seed = cfg.seed + 1_000 * self.iteration
        self.scheduler = None
        if "cma_mae" in cfg.sources:
            x0 = self._best_elite()
            emitters = [
                EvolutionStrategyEmitter(self.search_archive, x0=x0, sigma0=cfg.sigma0, ranker="imp", es=cfg.es,
                                         selection_rule="mu", restart_rule="basic",
                                         batch_size=cfg.batch_size // cfg.num_emitters, seed=seed + i)
                for i in range(cfg.num_emitters)
            ]
            self.scheduler = Scheduler(self.search_archive, emitters, result_archive=None)
        self.iso_line = IsoLineEmitter(self.archive, iso_sigma=cfg.iso_sigma, line_sigma=cfg.line_sigma,
                                       x0=np.zeros(self.spec.num_params), batch_size=cfg.batch_size, seed=seed) \
            if "iso_line" in cfg.sources else None

    # ------------------------------------------------------------------ checkpoints
    def _restore(self, path: Path) -> None:
        ckpt = load_archive(path, mmap=False)
        state = ckpt.metadata.get("grow_state")
        if state is None:
            raise ArchiveError(f"{path}: is not a grow checkpoint (no grow_state); refusing to resume from it (pass "
                               "--overwrite to start a new run in its place)")
        saved = {k: v for k, v in (ckpt.metadata.get("grow_config") or {}).items() if k not in FREE_SETTINGS}
        wanted = {k: v for k, v in self.config.to_dict().items() if k not in FREE_SETTINGS}
        for what, old, new in (("settings", saved, wanted), ("inputs", ckpt.metadata.get("grow_inputs") or {},
                                                              self.inputs)):
            changed = settings_difference(old, new)
            if changed:
                raise ArchiveError(f"{path}: checkpoint was made with different {what} ({changed}); refusing to "
                                   "resume from it (rerun with the checkpoint's, or pass --overwrite to start afresh)")
        if int(state["evaluations"]) > self.config.evaluations:
            raise ValueError(f"{path}: the checkpoint holds {state['evaluations']} evaluations, more than "
                             f"--evaluations {self.config.evaluations} (ask for at least as many)")
        self._insert(ckpt.params, ckpt.objectives, ckpt.measures, _elite_fields(ckpt))
        self.iteration = int(state["iteration"])
        self.evaluations = int(state["evaluations"])
        self.elapsed = float(state["elapsed_s"])
        self.totals = {k: int(v) for k, v in state["totals"].items()}
        self.obs_stats.load(state["obs_stats"])
        self.history = list(ckpt.metadata.get("history") or [])
        self.checkpointed = (self.evaluations, len(ckpt))
        log.info("resumed %s at iteration %d with %d elites", path, self.iteration, len(ckpt))

    def _checkpoint(self) -> None:
        saved = self.save(self.checkpoint_path)
        self.checkpointed = (self.evaluations, len(saved))

    # ------------------------------------------------------------------ the loop
    def source(self) -> str:
        """The source of the next iteration (``sources`` cycled; a last batch shorter than ``batch_size`` is the
        model's, whose batch size is free)."""
        cfg = self.config
        chosen = cfg.sources[self.iteration % len(cfg.sources)]
        short = cfg.evaluations - self.evaluations < cfg.batch_size
        if short and chosen in ("cma_mae", "iso_line"):
            return "model" if "model" in cfg.sources else "vae_random"
        return chosen

    def step(self) -> dict[str, Any]:
        """One propose / evaluate / insert iteration; returns its row of :attr:`history`."""
        cfg = self.config
        n = min(cfg.batch_size, cfg.evaluations - self.evaluations)
        source = self.source()
        seed = eval_seed(cfg.seed, self.iteration)
        rng = np.random.default_rng([cfg.seed, self.iteration])
        requested = np.full(n, -1, np.int64)  # the empty cell each candidate was asked for (-1: none)
        weak = 0
        if source == "model":
            cells, requested, weak = self._targets(n, rng)
            measures = cell_centres(cells, self.grid.dims, np.asarray(self.grid.lower), np.asarray(self.grid.upper))
            params, mean, var = self._generate(measures=measures, seed=seed)
        elif source == "vae_random":
            params, mean, var = self._generate(latents=n, seed=seed)
        else:
            if source == "cma_mae":
                params = self.scheduler.ask().astype(np.float32)
            else:
                params = self.iso_line.ask().astype(np.float32)
            mean = np.broadcast_to(self.obs_stats.mean.astype(np.float32), (n, self.spec.obs_dim)).copy()
            var = np.broadcast_to(self.obs_stats.var.astype(np.float32), (n, self.spec.obs_dim)).copy()
        res = self.evaluator.evaluate(params, mean, var, seed=seed)
        objective = np.where(res.nonfinite, -1e30, res.objectives)
        measures_out = np.nan_to_num(res.measures, nan=0.0)
        fields = dict(obs_mean=mean, obs_var=var, traj_length=np.rint(res.episode_lengths.mean(1)).astype(np.int32),
                      min_length=res.episode_lengths.min(1).astype(np.int32), eval_seed=np.full(n, seed, np.int64),
                      origin=np.full(n, ORIGINS.index(SOURCE_ORIGIN[source]), np.uint8))
        if source == "cma_mae":  # the emitters learn from every candidate (soft-threshold archive)
            self.scheduler.tell(objective, measures_out, **fields)
        keep = (fields["min_length"] >= self.env.episode_length) & ~res.nonfinite
        status = np.zeros(n, np.int32)
        filled_before = len(self.archive)
        if keep.any():
            info = self.archive.add(params[keep], objective[keep], measures_out[keep],
                                    **{k: v[keep] for k, v in fields.items()})
            status[keep] = info["status"]
            if self.search_archive is not None and source != "cma_mae":
                self.search_archive.add(params[keep], objective[keep], measures_out[keep],
                                        **{k: v[keep] for k, v in fields.items()})
        landed = self.archive.index_of(measures_out)
        hits = int(np.sum((requested >= 0) & keep & (landed == requested)))
        self.obs_stats.update(res.obs_count, res.obs_sum, res.obs_sumsq)
        self.iteration += 1
        self.evaluations += n
        # Candidates of one batch landing in the same new cell are all "new" to pyribs: count the cells instead.
        step = {"source": source, "new_cells": len(self.archive) - filled_before, "improved": int(np.sum(status == 1)),
                "hits": hits, "empty_requests": int(np.sum(requested >= 0)), "weak_requests": weak,
                "survivors": int(keep.sum())}
        for key in self.totals:
            self.totals[key] += step[key]
        return step

    def _targets(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, int]:
        """``(cells (n,), requested (n,), weak)``: the cells to ask for, which of them were empty (else -1), and how
        many asked for a weak elite's cell."""
        d = self.archive.data(["index", "objective", "min_length"])
        filled = np.asarray(d["index"], np.int64)
        weak_pool = weak_cells(filled, np.asarray(d["objective"], np.float64), np.asarray(d["min_length"]),
                               self.env.episode_length, self.config.weak_quantile)
        n_weak = int(round(n * self.config.weak_share)) if len(weak_pool) else 0
        empty = choose_targets(filled, self.grid.dims, n - n_weak, self.config.targets, rng)
        n_weak = n - len(empty)
        pool = weak_pool if len(weak_pool) else filled
        weak = rng.choice(pool, n_weak) if n_weak else np.zeros(0, np.int64)
        cells = np.concatenate([empty, weak]).astype(np.int64)
        requested = np.concatenate([empty, np.full(n_weak, -1)]).astype(np.int64)
        return cells, requested, n_weak

    def _generate(self, seed: int, measures: np.ndarray | None = None,
                  latents: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Decoded policies: the LDM's for ``measures (n, k)``, or ``latents`` random latents through the VAE."""
        import torch

        model = self.loaded.model
        with torch.no_grad():
            if measures is not None:
                out = model.generate(measures=torch.as_tensor(measures, dtype=torch.float32), seed=seed,
                                     guidance_scale=self.config.guidance_scale, num_steps=self.config.num_steps,
                                     sampler=self.config.sampler)
                parts = (out.params, out.obs_mean, out.obs_var)
            else:
                g = torch.Generator().manual_seed(seed)
                z = torch.randn((latents, *model.latent_shape), generator=g) / model.latent_scale.cpu()
                parts = model.vae.decode(z.to(model.latent_scale.device))
        return tuple(np.ascontiguousarray(p.detach().cpu().numpy(), dtype=np.float32) for p in parts)

    def run(self) -> Archive:
        """Iterate until ``config.evaluations`` candidates are evaluated (counting those before a resume), then
        write ``out``."""
        from tqdm.auto import tqdm

        cfg = self.config
        t0 = time.perf_counter() - self.elapsed
        with tqdm(total=cfg.evaluations, initial=self.evaluations, disable=not self.progress, desc="grow",
                  unit="eval", dynamic_ncols=True) as bar:
            while self.evaluations < cfg.evaluations:
                sigint.check()  # a Ctrl-C or SIGTERM that a garbage-collector callback swallowed
                before = self.evaluations
                step = self.step()
                self.elapsed = time.perf_counter() - t0
                row = {**self.stats(), **{f"step_{k}": v for k, v in step.items()}}
                self.history.append(row)
                bar.update(self.evaluations - before)
                bar.set_postfix(elites=row["elites"], coverage=f"{row['coverage']:.3f}", new=row["new_cells"],
                                hits=row["hits"])
                if self.iteration % cfg.checkpoint_every == 0:
                    self._checkpoint()
        self._checkpoint()
        return self.save(self.out)

    # ------------------------------------------------------------------ figures
    def stats(self) -> dict[str, Any]:
        """The run's figures now: iteration, evaluations, elites, coverage, QD score (PPGA offset), share alive at
        the last step, the running totals (new cells, hits, requests), seconds."""
        d = self.archive.data(["objective", "traj_length", "min_length"])
        offset = QD_OFFSETS_PER_STEP.get(self.env.name, 0.0)
        obj = np.asarray(d["objective"], np.float64)
        return {"iteration": self.iteration, "evaluations": self.evaluations, "elapsed_s": round(self.elapsed, 1),
                "elites": int(len(obj)), "coverage": float(self.archive.stats.coverage),
                "qd_score": qd_score(obj, d["traj_length"], offset) if len(obj) else 0.0,
                "alive_share": float(np.mean(d["min_length"] >= self.env.episode_length)) if len(obj) else 0.0,
                **self.totals}

    def _start_row(self) -> dict[str, Any]:
        if self.history:
            return dict(self.history[0].get("start", {}))
        return {k: v for k, v in self.stats().items() if k in ("elites", "coverage", "qd_score", "alive_share")}

    @property
    def hit_rate(self) -> float:
        """Share of the requests for an empty cell whose policy survived and landed in that cell (NaN: none)."""
        asked = self.totals["empty_requests"]
        return self.totals["hits"] / asked if asked else float("nan")

    # ------------------------------------------------------------------ export
    def to_archive(self) -> Archive:
        """The current elites as an :class:`Archive`, ordered by grid cell."""
        from lightning_pdiff.platform import platform_info

        d = self.archive.data()
        order = np.argsort(d["index"], kind="stable")

        def pick(name: str) -> np.ndarray:
            return np.asarray(d[name])[order]

        if self.history:
            self.history[0]["start"] = self.start_row
        metadata = {
            "generator": "lightning_pdiff archive grow (" + ", ".join(self.config.sources) + ")",
            "origins": list(ORIGINS),
            "platform": platform_info(),
            "history": self.history,
            "grow_config": self.config.to_dict(),
            "grow_inputs": self.inputs,
            "grow_state": {"iteration": self.iteration, "evaluations": self.evaluations,
                           "elapsed_s": round(self.elapsed, 3), "obs_stats": self.obs_stats.state(),
                           "totals": dict(self.totals), "hit_rate": self.hit_rate, "start": self.start_row},
            "grown_from": {"path": self.start_path, "metadata": _without_history(self.start.metadata)},
            "evaluation": {"episodes": self.config.episodes, "episode_length": self.env.episode_length,
                           "deterministic": True, "objective": "mean return over the episodes",
                           "measures": "mean per-foot contact fraction over the episodes",
                           "survivors_only": True,
                           "reset_keys": "Evaluator(seed=extras['eval_seed']) of each elite (-1: not recorded)"},
        }
        return Archive(
            params=pick("solution").astype(np.float32), measures=pick("measures").astype(np.float32),
            objectives=pick("objective").astype(np.float32), obs_mean=pick("obs_mean"), obs_var=pick("obs_var"),
            spec=self.spec, grid=self.grid, env=self.env, traj_lengths=pick("traj_length").astype(np.int32),
            extras={"eval_seed": pick("eval_seed").astype(np.int64), "min_length": pick("min_length"),
                    "origin": pick("origin").astype(np.uint8)},
            metadata=metadata, source=str(self.out),
        )

    def save(self, path: Path) -> Archive:
        archive = self.to_archive()
        save_archive(archive, path, overwrite=True)
        return archive


def _without_history(metadata: dict[str, Any]) -> dict[str, Any]:
    """A starting archive's metadata as the grown one records it: without its (long) history rows."""
    return {k: v for k, v in metadata.items() if k != "history"}


def _elite_fields(archive: Archive) -> dict[str, np.ndarray]:
    """The per-elite fields the grower's pyribs archives hold, for the elites of a file (values it does not record:
    the mean length for the shortest one, the episode length for both, -1 for the seed)."""
    n = len(archive)
    full = np.full(n, archive.env.episode_length if archive.env else 0, np.int32)
    traj = archive.traj_lengths if archive.traj_lengths is not None else full
    codes = {name: i for i, name in enumerate(ORIGINS)}
    return {"obs_mean": np.asarray(archive.obs_mean, np.float32), "obs_var": np.asarray(archive.obs_var, np.float32),
            "traj_length": np.asarray(traj, np.int32),
            "min_length": np.asarray(archive.extras.get("min_length", traj), np.int32),
            "eval_seed": np.asarray(archive.extras.get("eval_seed", np.full(n, -1)), np.int64),
            "origin": np.array([codes[o] for o in elite_origins(archive)], np.uint8)}


def _starting_obs_stats(archive: Archive) -> RunningObsStats:
    """The emitters' running normaliser: the generator's, where the archive records it, else its elites' pooled."""
    stats = RunningObsStats(archive.spec.obs_dim)
    state = (archive.metadata.get("generator_state") or {}).get("obs_stats")
    if state is None:
        state = (archive.metadata.get("grow_state") or {}).get("obs_stats")
    if state is not None and len(state.get("mean", ())) == archive.spec.obs_dim:
        stats.load(state)
        return stats
    mean = np.asarray(archive.obs_mean, np.float64)
    pooled_mean = mean.mean(0)
    pooled_var = np.asarray(archive.obs_var, np.float64).mean(0) + mean.var(0)
    stats.load({"count": float(len(archive)), "mean": pooled_mean.tolist(), "var": pooled_var.tolist()})
    return stats
