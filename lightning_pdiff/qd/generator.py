"""A QD archive generator on current Brax: pyribs asks for candidate policies, the jitted
:class:`~lightning_pdiff.evaluation.evaluator.Evaluator` scores them.

Two algorithms (``algorithm``):

- ``iso_line``: MAP-Elites with Iso+LineDD (``GridArchive`` + ``IsoLineEmitter``); the first batch is
  PPGA-initialised actors (orthogonal weights, last layer gain 0.01), after that mutations of elites.
- ``cma_mae``: CMA-MAE with a scalable evolution strategy (Tjanaka et al., "Training Diverse High-Dimensional
  Controllers by Scaling CMA-MAE"): ``num_emitters`` ``EvolutionStrategyEmitter`` s (``es``: ``sep_cma_es``,
  ``lm_ma_es`` or ``openai_es``; improvement ranking, restarts) on an archive with soft thresholds
  (``learning_rate``, ``threshold_min``); the elites come from a plain result archive. The ES starts from one
  PPGA-initialised actor.

Choices that define the archive (all recorded in its metadata):

- Policies have PPGA's layout (2x128 tanh MLP + ``actor_logstd``).
- Each candidate is scored by the mean over ``episodes`` episodes from distinct reset keys, deterministic mean
  action. Elites picked on a single episode are mostly lucky (a single-episode walker2d archive kept 86% of its
  reward on fresh episodes); averaging several makes the archive reproducible. The seed an elite was evaluated
  with is stored per elite (``extras["eval_seed"]``),
  so re-evaluating it with the same episodes gives back its stored objective and measures.
- Observation normaliser: one running mean/variance over every observation seen so far (the way PPGA's
  running ``obs_rms`` accumulates). Candidates of iteration ``t`` are evaluated with the statistics as they stood
  after iteration ``t - 1`` (the very first batch with the identity: mean 0, var 1), and each elite stores the
  normaliser it was evaluated with. Elites from different iterations therefore carry different normalisers,
  just as PPGA's do.
- Checkpoints (every ``checkpoint_every`` iterations, and at the end) are native archives holding the elites plus
  the generator's state (iteration, normaliser, counters); ``resume=True`` continues from one. The random
  stream after a resume is reseeded from ``(seed, iteration)``, so a resumed run is as valid as, but not
  bit-identical to, an uninterrupted one. For ``cma_mae`` the ES states are not saved: a resumed run restarts
  its emitters from the best elite, and the soft thresholds are rebuilt by inserting the elites once.
- Rollouts stop once every episode of a batch is done (``Evaluator(early_stop=True)``), so long episodes cost
  what the policies survive, not the horizon.
- ``metadata["history"]`` has one row per checkpoint (evaluations, coverage, QD score, mean objective, share of
  elites alive at the last step, seconds), the figures to compare algorithms at equal evaluation budgets;
  ``metadata["platform"]`` the package versions and CPU the elites were evaluated on (replays are bit-exact
  only on the same platform).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from lightning_pdiff import sigint
from lightning_pdiff.archive import Archive, ArchiveError, EnvInfo, GridSpec, PolicySpec, load_archive, save_archive
from lightning_pdiff.archive.archive import QD_OFFSETS_PER_STEP, qd_score

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class GeneratorConfig:
    """Settings of one MAP-Elites run (see module docstring for what they mean)."""

    env: str = "walker2d"
    grid_dims: tuple[int, ...] = (25, 25)
    iterations: int = 100
    batch_size: int = 128
    episodes: int = 4
    episode_length: int = 250
    backend: str = "spring"
    seed: int = 0
    #: CMA-MAE is the default: at an equal budget it reaches more cells and a higher QD score than Iso+LineDD, with
    #: policies that mostly survive the episode (docs/results.md, "Archives and the generator").
    algorithm: Literal["iso_line", "cma_mae"] = "cma_mae"
    iso_sigma: float = 0.005
    line_sigma: float = 0.05
    #: CMA-MAE settings (``algorithm="cma_mae"``): the ES, its initial step size, how many emitters share the
    #: batch, the archive's threshold learning rate and its floor (an objective every policy beats).
    es: Literal["sep_cma_es", "lm_ma_es", "openai_es"] = "sep_cma_es"
    sigma0: float = 0.02
    num_emitters: int = 2
    learning_rate: float = 0.01
    threshold_min: float = 0.0
    #: CMA-MAE only: keep as elites only candidates whose every episode lasts ``episode_length`` steps (the
    #: emitters still learn from every candidate). Without it, new cells fill with policies that fall: on
    #: walker2d at 1000 steps the share alive fell from 0.70 to 0.62 between 5k and 15k evaluations.
    survivors_only: bool = False
    hidden_sizes: tuple[int, ...] = (128, 128)
    checkpoint_every: int = 25
    #: Storage dtype of the written archive. With ``float16`` every candidate is rounded to float16 *before* it
    #: is evaluated, so the stored parameters are exactly the ones whose objective and measures are stored
    #: (elites are fragile: a relative change of 5e-4, float16's precision, moves many out of their cell).
    param_dtype: Literal["float32", "float16"] = "float32"
    #: Host (CPU) devices the rollouts are spread over, one core each (``Evaluator(devices=...)``). The batch is
    #: then evaluated in ``batch_size / devices`` chunks, whose numbers differ in the last bits from one chunk of
    #: ``batch_size``, so a run does not resume with another count.
    devices: int = 1

    def __post_init__(self) -> None:
        if self.iterations < 1:
            raise ValueError(f"--iterations must be at least 1, got {self.iterations}")
        if self.batch_size < 1 or self.episodes < 1 or self.episode_length < 1:
            raise ValueError("--batch-size, --episodes and --episode-length must be positive")
        if self.devices < 1:
            raise ValueError(f"--devices must be at least 1, got {self.devices}")
        if self.survivors_only and self.algorithm != "cma_mae":
            raise ValueError("--survivors-only needs --algorithm cma_mae (Iso+LineDD mutates elites, and a young "
                             "archive has no survivors to mutate)")
        if self.algorithm == "cma_mae" and (self.num_emitters < 1 or self.batch_size % self.num_emitters):
            raise ValueError(
                f"--batch-size {self.batch_size} must be a positive multiple of --num-emitters {self.num_emitters}"
            )

    @property
    def algorithm_name(self) -> str:
        """The algorithm in a few words, for progress bars and messages (``"CMA-MAE"``, ``"MAP-Elites (Iso+LineDD)"``)."""
        return "MAP-Elites (Iso+LineDD)" if self.algorithm == "iso_line" else "CMA-MAE"

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["grid_dims"] = list(self.grid_dims)
        d["hidden_sizes"] = list(self.hidden_sizes)
        if self.algorithm == "iso_line":  # the CMA-MAE settings do not apply; keep older checkpoints resumable
            for k in ("algorithm", "es", "sigma0", "num_emitters", "learning_rate", "threshold_min"):
                d.pop(k)
        if not self.survivors_only:
            d.pop("survivors_only")
        if self.devices == 1:  # as before the setting existed: older checkpoints stay resumable
            d.pop("devices")
        return d


#: The smallest variance the running normaliser reports.
VAR_FLOOR = 1e-8


class RunningObsStats:
    """Running mean/variance of raw observations (parallel-moments merge, float64)."""

    def __init__(self, obs_dim: int) -> None:
        self.count = 0.0
        self.mean = np.zeros(obs_dim)
        self.var = np.ones(obs_dim)

    def update(self, count: np.ndarray, total: np.ndarray, total_sq: np.ndarray) -> None:
        """Merge per-policy sums: ``count (B,)``, ``total (B, obs)``, ``total_sq (B, obs)``."""
        n = float(np.sum(count))
        if n <= 0:
            return
        b_mean = total.sum(0) / n
        # Floored: an observation that never changes must not get a zero variance (archives refuse those).
        b_var = np.maximum(total_sq.sum(0) / n - b_mean**2, VAR_FLOOR)
        if self.count == 0:
            self.count, self.mean, self.var = n, b_mean, b_var
            return
        tot = self.count + n
        delta = b_mean - self.mean
        m2 = self.var * self.count + b_var * n + delta**2 * self.count * n / tot
        self.mean = self.mean + delta * n / tot
        self.var = m2 / tot
        self.count = tot

    def state(self) -> dict[str, Any]:
        return {"count": self.count, "mean": self.mean.tolist(), "var": self.var.tolist()}

    def load(self, state: dict[str, Any]) -> None:
        self.count = float(state["count"])
        self.mean = np.asarray(state["mean"], dtype=np.float64)
        self.var = np.asarray(state["var"], dtype=np.float64)


def initial_policies(spec: PolicySpec, n: int, seed: int) -> np.ndarray:
    """``(n, P)`` PPGA-initialised actors: orthogonal weights (gain sqrt 2, last layer 0.01), zero biases and
    log-std."""
    rng = np.random.default_rng(seed)
    out = np.zeros((n, spec.num_params), np.float32)
    weights = [t for t in spec.tensors if t.kind == "weight"]
    for i in range(n):
        for j, t in enumerate(weights):
            gain = 0.01 if j == len(weights) - 1 else math.sqrt(2.0)
            rows, cols = t.shape
            a = rng.standard_normal((max(rows, cols), min(rows, cols)))
            q, r = np.linalg.qr(a)
            q *= np.sign(np.diag(r))
            w = q if rows >= cols else q.T
            out[i, t.start : t.stop] = (gain * w[:rows, :cols]).ravel()
    return out


def eval_seed(seed: int, iteration: int) -> int:
    """The evaluator seed of a run's iteration: distinct, reproducible reset keys per iteration (below 2**32)."""
    return int((seed * 1_000_003 + iteration * 7_919 + 1) % (2**32 - 1))


def checkpoint_path_of(out: Path) -> Path:
    """Where a run writing ``out`` keeps its checkpoint: ``out`` without ``.safetensors``, plus
    ``.ckpt.safetensors``."""
    return out.with_name(out.name.removesuffix(".safetensors") + ".ckpt.safetensors")


def refuse_unfinished_run(out: Path, checkpoint: Path, resume: bool, overwrite: bool) -> bool:
    """Whether a run writing ``out`` resumes from ``checkpoint``, refusing what would lose work.

    A resumed run replaces the archive it is continuing; anything else needs ``overwrite``. Without its checkpoint,
    ``resume`` would start over and replace a finished archive, so that is refused too. A fresh run would write its
    first checkpoint over the one an unfinished (killed) run left: refused without ``resume`` or ``overwrite``.

    Raises:
        FileExistsError: one line naming the file and what to pass.
    """
    resuming = resume and checkpoint.exists()
    if out.exists() and not overwrite and not resuming:
        extra = f" and its checkpoint {checkpoint} is missing, so --resume cannot continue it" if resume else ""
        raise FileExistsError(f"{out}: already exists{extra} (pass --overwrite to replace it)")
    if checkpoint.exists() and not resume and not overwrite:
        raise FileExistsError(
            f"{checkpoint}: the checkpoint of an unfinished run of {out} exists (pass --resume to go on from it, or "
            "--overwrite to start again and replace it)")
    return resuming


def settings_difference(saved: dict[str, Any], wanted: dict[str, Any]) -> str:
    """The settings in which a checkpoint (``saved``) and a run (``wanted``) differ, for a refusal (``""``: none)."""
    changed = sorted(k for k in saved.keys() | wanted.keys() if saved.get(k) != wanted.get(k))
    return ", ".join(f"{k}: {saved.get(k, 'unset')!r} in the checkpoint, {wanted.get(k, 'unset')!r} now"
                     for k in changed[:3]) + (f", and {len(changed) - 3} more" if len(changed) > 3 else "")


class ArchiveGenerator:
    """Runs MAP-Elites and writes a native archive.

    Args:
        config: The run's settings.
        out: Final archive path.
        resume: Continue from ``<out>.ckpt.safetensors`` if it exists.
        overwrite: Allow replacing an existing ``out``, and starting again where the checkpoint of an unfinished run
            exists (the new run's first checkpoint replaces it). Without ``resume`` or ``overwrite`` an existing
            checkpoint is refused: a fresh run would write over it.
        progress: Show a tqdm progress bar with coverage and QD score.
    """

    def __init__(
        self, config: GeneratorConfig, out: str | Path, resume: bool = False, overwrite: bool = False,
        progress: bool = True,
    ) -> None:
        self.config = config
        self.out = Path(out)
        self.checkpoint_path = checkpoint_path_of(self.out)
        resuming = refuse_unfinished_run(self.out, self.checkpoint_path, resume, overwrite)
        from lightning_pdiff.envs import get_env_spec
        from lightning_pdiff.evaluation.evaluator import Evaluator

        self.progress = progress
        env_spec = get_env_spec(config.env)
        if len(config.grid_dims) != env_spec.measure_dim:
            raise ValueError(
                f"{config.env} has {env_spec.measure_dim} measures but the grid has {len(config.grid_dims)} dims"
            )
        self.spec = PolicySpec(env_spec.obs_dim, env_spec.action_dim, config.hidden_sizes)
        self.grid = GridSpec.unit(config.grid_dims)
        self.evaluator = Evaluator(
            config.env, self.spec, num_policies=config.batch_size, num_episodes=config.episodes,
            episode_length=config.episode_length, backend=config.backend, devices=config.devices,
        )
        self.obs_stats = RunningObsStats(self.spec.obs_dim)
        self.iteration = 0
        #: ``(iteration, elites)`` of the checkpoint on disk that a resume continues from (``None``: none yet).
        self.checkpointed: tuple[int, int] | None = None
        self.evaluations = 0
        self.elapsed = 0.0
        self.history: list[dict[str, float]] = []
        n_init = config.batch_size if config.algorithm == "iso_line" else 1
        self._build_pyribs(seed=config.seed, initial=initial_policies(self.spec, n_init, config.seed))
        if resuming:
            self._restore(self.checkpoint_path)
        elif resume:
            log.warning("no checkpoint at %s: starting a new run", self.checkpoint_path)

    # ------------------------------------------------------------------ pyribs objects
    def _build_pyribs(self, seed: int, initial: np.ndarray | None) -> None:
        """The archives (once) and a fresh scheduler. ``initial``: the first solutions (``None`` on resume)."""
        from ribs.archives import GridArchive
        from ribs.emitters import EvolutionStrategyEmitter, IsoLineEmitter
        from ribs.schedulers import Scheduler

        cfg = self.config
        obs = self.spec.obs_dim

        def grid_archive(**kwargs: Any) -> GridArchive:
            return GridArchive(
                solution_dim=self.spec.num_params, dims=self.grid.dims, ranges=self.grid.ranges, seed=seed,
                solution_dtype=np.float32,
                extra_fields={
                    "obs_mean": ((obs,), np.float32),
                    "obs_var": ((obs,), np.float32),
                    "traj_length": ((), np.int32),
                    "min_length": ((), np.int32),
                    "eval_seed": ((), np.int64),
                },
                **kwargs,
            )

        if not hasattr(self, "archive"):
            #: The elites (what is written out).
            self.archive = grid_archive()
            #: What the emitters rank against: the elites themselves, or CMA-MAE's soft-threshold archive.
            self.search_archive = self.archive if cfg.algorithm == "iso_line" else grid_archive(
                learning_rate=cfg.learning_rate, threshold_min=cfg.threshold_min)
        if cfg.algorithm == "iso_line":
            emitters = [IsoLineEmitter(
                self.archive, iso_sigma=cfg.iso_sigma, line_sigma=cfg.line_sigma,
                x0=None if initial is not None else np.zeros(self.spec.num_params),
                initial_solutions=initial, batch_size=cfg.batch_size, seed=seed,
            )]
            self.scheduler = Scheduler(self.archive, emitters)
            return
        x0 = initial[0] if initial is not None else self._best_elite()
        emitters = [
            EvolutionStrategyEmitter(
                self.search_archive, x0=x0, sigma0=cfg.sigma0, ranker="imp", es=cfg.es, selection_rule="mu",
                restart_rule="basic", batch_size=cfg.batch_size // cfg.num_emitters, seed=seed + i,
            )
            for i in range(cfg.num_emitters)
        ]
        # survivors_only: step() fills the elites itself, with the candidates alive at the end of every episode.
        result = None if cfg.survivors_only else self.archive
        self.scheduler = Scheduler(self.search_archive, emitters, result_archive=result)

    def _best_elite(self) -> np.ndarray:
        d = self.archive.data(["solution", "objective"])
        return np.asarray(d["solution"][int(np.argmax(d["objective"]))], dtype=np.float64)

    def _restore(self, path: Path) -> None:
        ckpt = load_archive(path, mmap=False)
        state = ckpt.metadata.get("generator_state")
        # A run may be extended (more iterations) or checkpoint more often; anything else changes its meaning.
        free = ("iterations", "checkpoint_every")
        saved = {k: v for k, v in (ckpt.metadata.get("generator_config") or {}).items() if k not in free}
        wanted = {k: v for k, v in self.config.to_dict().items() if k not in free}
        if state is None:
            raise ArchiveError(f"{path}: is not a generator checkpoint (no generator_state); refusing to resume "
                               "from it (pass --overwrite to start a new run in its place)")
        if saved != wanted:
            shown = settings_difference(saved, wanted)
            raise ArchiveError(f"{path}: checkpoint was made with different settings ({shown}); refusing to resume "
                               "from it (rerun with the checkpoint's settings, or pass --overwrite to start afresh)")
        fields = dict(
            obs_mean=ckpt.obs_mean, obs_var=ckpt.obs_var, traj_length=ckpt.traj_lengths,
            # Checkpoints from before min_length was recorded: the mean length is the best estimate.
            min_length=ckpt.extras.get("min_length", ckpt.traj_lengths),
            eval_seed=ckpt.extras["eval_seed"],
        )
        self.archive.add(ckpt.params, ckpt.objectives, ckpt.measures, **fields)
        if self.search_archive is not self.archive:
            self.search_archive.add(ckpt.params, ckpt.objectives, ckpt.measures, **fields)
        self.iteration = int(state["iteration"])
        self.evaluations = int(state["evaluations"])
        self.elapsed = float(state["elapsed_s"])
        self.obs_stats.load(state["obs_stats"])
        self.history = list(ckpt.metadata.get("history") or [])
        # The archive is non-empty now, so the emitter mutates elites; reseed its stream for this point.
        self._build_pyribs(seed=self.config.seed + 1_000 * self.iteration, initial=None)
        self.checkpointed = (self.iteration, len(ckpt))
        log.info("resumed %s at iteration %d with %d elites", path, self.iteration, len(ckpt))

    # ------------------------------------------------------------------ the loop
    def step(self) -> None:
        """One ask / evaluate / tell iteration."""
        solutions = self.scheduler.ask().astype(np.float32)
        if self.config.param_dtype == "float16":
            # pyribs keeps the unrounded solutions; they round to these same values when the archive is written.
            solutions = solutions.astype(np.float16).astype(np.float32)
        b = len(solutions)
        mean = np.broadcast_to(self.obs_stats.mean.astype(np.float32), (b, self.spec.obs_dim))
        var = np.broadcast_to(self.obs_stats.var.astype(np.float32), (b, self.spec.obs_dim))
        seed = eval_seed(self.config.seed, self.iteration)
        res = self.evaluator.evaluate(solutions, mean, var, seed=seed)
        objective = res.objectives.copy()
        measures = np.nan_to_num(res.measures, nan=0.0)
        # A policy that blew up must not become an elite: score it below anything the archive holds.
        objective[res.nonfinite] = -1e30
        fields = dict(
            obs_mean=np.array(mean),
            obs_var=np.array(var),
            traj_length=np.rint(res.episode_lengths.mean(1)).astype(np.int32),
            min_length=res.episode_lengths.min(1).astype(np.int32),
            eval_seed=np.full(b, seed, dtype=np.int64),
        )
        self.scheduler.tell(objective, measures, **fields)
        if self.config.survivors_only:
            # The emitters learned from every candidate (search archive); the elites are the survivors alone.
            keep = (fields["min_length"] >= self.config.episode_length) & ~res.nonfinite
            if keep.any():
                self.archive.add(solutions[keep], objective[keep], measures[keep],
                                 **{k: v[keep] for k, v in fields.items()})
        self.obs_stats.update(res.obs_count, res.obs_sum, res.obs_sumsq)
        self.iteration += 1
        self.evaluations += b

    def run(self) -> Archive:
        """Iterate up to ``config.iterations`` (counting iterations done before a resume), then write ``out``
        (parameters stored as ``config.param_dtype``)."""
        from tqdm.auto import tqdm

        cfg = self.config
        t0 = time.perf_counter() - self.elapsed
        # Closed however the loop ends, so that a message after an interruption starts on a line of its own.
        with tqdm(total=cfg.iterations, initial=self.iteration, disable=not self.progress, desc=cfg.algorithm_name,
                  unit="it", dynamic_ncols=True) as bar:
            while self.iteration < cfg.iterations:
                sigint.check()  # a Ctrl-C or SIGTERM that a garbage-collector callback swallowed during the last step
                self.step()
                self.elapsed = time.perf_counter() - t0
                row = self.stats()
                bar.update(1)
                bar.set_postfix(elites=row["elites"], coverage=f"{row['coverage']:.3f}", qd=f"{row['qd_score']:.4g}",
                                alive=f"{row['alive_share']:.2f}", best=f"{row['objective_max']:.1f}")
                if cfg.checkpoint_every and self.iteration % cfg.checkpoint_every == 0:
                    self.history.append(row)
                    self._checkpoint()
        if not self.history or self.history[-1]["iteration"] != self.iteration:
            self.history.append(self.stats())
        self._checkpoint()
        final = self.save(self.out, overwrite=True, param_dtype=cfg.param_dtype)
        return final

    def _checkpoint(self) -> None:
        saved = self.save(self.checkpoint_path, overwrite=True)
        if len(saved):  # an empty archive is not written
            self.checkpointed = (self.iteration, len(saved))

    def stats(self) -> dict[str, float]:
        """The run's figures now: evaluations, elites, coverage, QD score (PPGA offset), mean / max objective,
        share of elites whose every episode lasted ``episode_length`` steps, seconds."""
        row = {"iteration": self.iteration, "evaluations": self.evaluations, "elapsed_s": round(self.elapsed, 1),
               "elites": 0, "coverage": 0.0, "qd_score": 0.0, "objective_mean": float("nan"),
               "objective_max": float("nan"), "alive_share": 0.0}
        if self.archive.empty:
            return row
        d = self.archive.data(["objective", "min_length"])
        obj = d["objective"].astype(np.float64)
        row.update(elites=int(len(obj)), coverage=float(self.archive.stats.coverage), qd_score=self.qd_score(),
                   objective_mean=float(obj.mean()), objective_max=float(obj.max()),
                   alive_share=float(np.mean(d["min_length"] >= self.config.episode_length)))
        return row

    def qd_score(self) -> float:
        """PPGA-convention QD score of the current archive (objective + per-step offset x trajectory length)."""
        if self.archive.empty:
            return 0.0
        d = self.archive.data(["objective", "traj_length"])
        return qd_score(d["objective"], d["traj_length"], QD_OFFSETS_PER_STEP.get(self.config.env, 0.0))

    # ------------------------------------------------------------------ export
    def to_archive(self) -> Archive:
        """The current elites as an :class:`Archive`, ordered by grid cell."""
        d = self.archive.data()
        keep = d["objective"] > -1e29
        order = np.argsort(d["index"][keep], kind="stable")

        def pick(name: str) -> np.ndarray:
            return np.asarray(d[name])[keep][order]

        from lightning_pdiff.platform import platform_info

        algorithm = ("MAP-Elites (pyribs GridArchive + IsoLineEmitter, Iso+LineDD)" if self.config.algorithm ==
                     "iso_line" else f"CMA-MAE (pyribs EvolutionStrategyEmitter, {self.config.es})")
        return Archive(
            params=pick("solution").astype(np.float32),
            measures=pick("measures").astype(np.float32),
            objectives=pick("objective").astype(np.float32),
            obs_mean=pick("obs_mean"),
            obs_var=pick("obs_var"),
            spec=self.spec,
            grid=self.grid,
            env=EnvInfo(self.config.env, self.config.backend, self.config.episode_length),
            traj_lengths=pick("traj_length").astype(np.int32),
            extras={"eval_seed": pick("eval_seed").astype(np.int64), "min_length": pick("min_length")},
            metadata={
                "generator": f"lightning_pdiff {algorithm}",
                "platform": platform_info(),
                "history": self.history,
                "generator_config": self.config.to_dict(),
                "generator_state": {
                    "iteration": self.iteration,
                    "evaluations": self.evaluations,
                    "elapsed_s": round(self.elapsed, 3),
                    "obs_stats": self.obs_stats.state(),
                },
                "evaluation": {
                    "episodes": self.config.episodes,
                    "episode_length": self.config.episode_length,
                    "deterministic": True,
                    "objective": "mean return over the episodes",
                    "measures": "mean per-foot contact fraction over the episodes",
                    "reset_keys": "Evaluator(seed=extras['eval_seed']) of each elite",
                },
            },
            source=str(self.out),
        )

    def save(self, path: Path, overwrite: bool = True, param_dtype: str = "float32") -> Archive:
        archive = self.to_archive()
        if len(archive):
            save_archive(archive, path, overwrite=overwrite, param_dtype=param_dtype)  # type: ignore[arg-type]
        return archive


def generate(
    env: str = "walker2d",
    grid_dims: Sequence[int] = (25, 25),
    out: str | Path = "archive.safetensors",
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    **kwargs: Any,
) -> Archive:
    """Run MAP-Elites with :class:`GeneratorConfig` settings and write the archive to ``out``."""
    cfg = GeneratorConfig(env=env, grid_dims=tuple(grid_dims), **kwargs)
    gen = ArchiveGenerator(cfg, out, resume=resume, overwrite=overwrite, progress=progress)
    return gen.run()
