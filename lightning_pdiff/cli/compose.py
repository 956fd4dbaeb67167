"""``pdiff evaluate compose``: sequential behaviour composition with a trained latent diffusion model.

Each episode is split into segments; every segment runs a policy newly generated for a random condition drawn
from the archive (elite measures, or distinct text labels after an optional filter), the Brax state carrying
over. An episode succeeds when it lasts at least ``--success-fraction`` of its steps. Writes ``DIR/report.json``
and ``DIR/measures_over_time.png``. See :mod:`lightning_pdiff.evaluation.compose` for the protocol.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lightning_pdiff.archive.files import WriteError, write_atomic
from lightning_pdiff.cli.archive import add_read_options, read, refuse_existing
from lightning_pdiff.cli.sample import add_text_encoder_option, finite_float

if TYPE_CHECKING:  # the heavy modules (torch, JAX) are imported when the command runs, not by `pdiff --help`
    from lightning_pdiff.archive import Archive
    from lightning_pdiff.evaluation.compose import CompositionResult, ConditionPool
    from lightning_pdiff.models.loading import LoadedModel

REPORT_NAME = "report.json"
PLOT_NAME = "measures_over_time.png"


def _check_settings(args: argparse.Namespace) -> None:
    """Refuse impossible settings before anything is loaded or compiled."""
    for name in ("segments", "segment_length", "envs", "trials", "plot_envs"):
        if getattr(args, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if not 0.0 < args.success_fraction <= 1.0:
        raise ValueError(f"--success-fraction must lie in (0, 1], got {args.success_fraction}")
    if args.num_steps is not None and args.num_steps <= 0:
        raise ValueError(f"--num-steps must be positive, got {args.num_steps}")
    if not 0 <= args.seed < 2**32:
        raise ValueError(f"--seed must lie in [0, 2**32), got {args.seed}")


def _archive_path(args: argparse.Namespace, loaded: LoadedModel) -> str:
    """``--archive``, else the archive recorded in the checkpoint (which must still exist)."""
    if args.archive is not None:
        return args.archive
    return loaded.training_archive()


def _condition_pool(args: argparse.Namespace, loaded: LoadedModel, archive: Archive) -> ConditionPool:
    from lightning_pdiff.evaluation.compose import ConditionPool, label_pool

    where = archive.source or "archive"
    if loaded.conditioning == "text":
        labels = label_pool(archive.labels, args.label_filter, args.label_exclude)
        return ConditionPool("text", labels=labels, protocol=args.protocol)
    if args.label_filter is not None or args.label_exclude is not None:
        raise ValueError(f"{loaded.path}: is conditioned on measures; --label-filter/--label-exclude need a text model")
    expected = int(loaded.model.hparams.measure_dim)
    if archive.measure_dim != expected:
        raise ValueError(f"{where}: has {archive.measure_dim} measures but {loaded.path} was trained on {expected}")
    return ConditionPool("measures", measures=archive.measures, protocol=args.protocol,
                         ranges=archive.grid.ranges)


def _env_and_backend(args: argparse.Namespace, archive: Archive) -> tuple[str, str]:
    """``--env``/``--backend`` if given, else what the archive records."""
    info = archive.env
    env = args.env or (info.name if info is not None else None)
    if env is None:
        raise ValueError(f"{archive.source or 'archive'}: does not record its env; pass --env")
    from lightning_pdiff.envs.locomotion import ENV_SPECS

    if env not in ENV_SPECS:
        raise ValueError(f"unknown env {env!r}; known: {sorted(ENV_SPECS)}")
    backend = args.backend or (info.backend if info is not None else "spring")
    return env, backend


def _finite(x: float | None) -> float | None:
    """JSON has no NaN: missing or non-finite values become ``null``."""
    return None if x is None or not math.isfinite(x) else float(x)


def _rates(result: CompositionResult) -> dict[str, Any]:
    """Success rate (mean, std and per trial) and mean episode length per trial of one composition run."""
    per_trial = result.success_rate_per_trial
    return {
        "success_rate": float(per_trial.mean()),
        "success_rate_std": float(per_trial.std()),
        "success_rate_per_trial": [float(x) for x in per_trial],
        "mean_length_per_trial": [float(x) for x in result.mean_length_per_trial],
    }


def _conditions_text(pool: ConditionPool) -> str:
    if pool.protocol == "paper":
        return ("one sequence per trial, uniform in the measure box" if pool.conditioning == "measures" else
                "one sequence of distinct labels per trial")
    return "archive elite measures" if pool.conditioning == "measures" else "archive distinct labels"


def _report(args: argparse.Namespace, loaded: LoadedModel, archive_path: str, env: str, backend: str,
            pool: ConditionPool, result: CompositionResult, elapsed: dict[str, float]) -> dict[str, Any]:
    """Everything ``report.json`` holds: the results, then what defines them (model, archive, settings)."""
    hp = loaded.model.hparams
    mem_per_segment = result.mem_per_segment()
    return {
        "protocol": result.protocol,
        **_rates(result),
        "num_trials": result.num_trials,
        "envs_per_trial": int(args.envs),
        "segments": result.segments,
        "segment_length": result.segment_length,
        "episode_length": result.episode_length,
        "success_fraction": result.success_fraction,
        "success_steps": result.success_steps,
        "mean_episode_length": float(result.episode_lengths.mean()),
        "mean_return": _finite(result.mean_return),
        "reached_per_segment": [float(x) for x in result.reached_per_segment],
        "nonfinite_episodes": int(result.nonfinite.sum()),
        "mean_error_in_measure": _finite(result.mem()),
        "mean_error_in_measure_per_segment": None if mem_per_segment is None else [_finite(x) for x in mem_per_segment],
        "conditioning": result.conditioning,
        "conditions": _conditions_text(pool),
        "num_conditions": len(pool),
        "labels": pool.labels,
        "label_filter": args.label_filter,
        "label_exclude": args.label_exclude,
        "checkpoint": str(loaded.path),
        "checkpoint_epoch": loaded.epoch,
        "archive": str(archive_path),
        "env": env,
        "backend": backend,
        "deterministic_actions": True,
        "seed": int(args.seed),
        "guidance_scale": float(hp.guidance_scale if args.guidance_scale is None else args.guidance_scale),
        "num_steps": int(hp.num_sampling_steps if args.num_steps is None else args.num_steps),
        "plot": PLOT_NAME,
        "compile_s": round(elapsed["compile"], 2),
        "run_s": round(elapsed["run"], 2),
    }


def cmd_compose(args: argparse.Namespace) -> int:
    """Run the composition protocol and write the report and the plot."""
    from lightning_pdiff.evaluation.compose import CompositionEvaluator, measures_over_time_figure, run_composition
    from lightning_pdiff.evaluation.plots import save_figure
    from lightning_pdiff.models.loading import load_generator

    _check_settings(args)
    out = Path(args.out)
    refuse_existing(out / REPORT_NAME, args.overwrite)
    loaded = load_generator(args.checkpoint, text_encoder=args.text_encoder)
    archive_path = _archive_path(args, loaded)
    archive = read(args, archive_path)
    pool = _condition_pool(args, loaded, archive)
    env, backend = _env_and_backend(args, archive)
    evaluator = CompositionEvaluator(env, loaded.model.policy_spec, args.envs, args.segments, args.segment_length,
                                     backend)
    start = time.perf_counter()
    evaluator.compile()
    compiled = time.perf_counter()
    result = run_composition(loaded.model, evaluator, pool, args.trials, args.success_fraction, args.seed,
                             args.guidance_scale, args.num_steps)
    elapsed = {"compile": compiled - start, "run": time.perf_counter() - compiled}
    report = _report(args, loaded, archive_path, env, backend, pool, result, elapsed)
    if args.with_baseline:
        from lightning_pdiff.evaluation.compose import ArchiveBaseline

        # The same seed: the same conditions and env resets, answered by the archive's own elites.
        baseline = run_composition(ArchiveBaseline(archive), evaluator, pool, args.trials, args.success_fraction,
                                   args.seed)
        report["archive_baseline"] = {
            **_rates(baseline),
            "mean_episode_length": float(baseline.episode_lengths.mean()),
            "reached_per_segment": [float(x) for x in baseline.reached_per_segment],
            "mean_error_in_measure": _finite(baseline.mem()),
            "answers": "nearest elite in measure space" if pool.conditioning == "measures" else
                       "an elite with the label",
        }
    try:
        out.mkdir(parents=True, exist_ok=True)
        save_figure(measures_over_time_figure(result, num_envs=args.plot_envs), out / PLOT_NAME)
    except OSError as e:
        raise WriteError(out / PLOT_NAME, e) from e
    write_atomic(out / REPORT_NAME, json.dumps(report, indent=1))
    mem = report["mean_error_in_measure"]
    print(
        f"composition success rate {report['success_rate']:.1%} +- {report['success_rate_std']:.1%} over "
        f"{report['num_trials']} trials of {args.envs} envs; mean episode length {report['mean_episode_length']:.0f}"
        f"/{report['episode_length']}" + ("" if mem is None else f"; MEM {mem:.3f}") + f"; wrote {out / REPORT_NAME}",
        file=sys.stderr,
    )
    if "archive_baseline" in report:
        b = report["archive_baseline"]
        print(f"archive baseline (same conditions and resets, the archive's own elites): success rate "
              f"{b['success_rate']:.1%} +- {b['success_rate_std']:.1%}; mean episode length "
              f"{b['mean_episode_length']:.0f}", file=sys.stderr)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compose",
        help="sequential behaviour composition: a newly generated policy every segment of an episode",
        description=__doc__.split("\n\n")[1].replace("``", ""),
    )
    p.add_argument("--checkpoint", required=True, help="latent diffusion model checkpoint (measure or text)")
    p.add_argument("--archive", help="archive supplying conditions, env and backend (default: the training one)")
    p.add_argument("--out", required=True, help="output folder for report.json and measures_over_time.png")
    p.add_argument("--overwrite", action="store_true", help="replace an existing report in --out")
    p.add_argument("--segments", type=int, default=4, help="segments per episode, one policy each")
    p.add_argument("--segment-length", type=int, default=250, help="steps per segment")
    p.add_argument("--envs", type=int, default=50, help="episodes per trial (run in parallel)")
    p.add_argument("--trials", type=int, default=10, help="trials (success rate is averaged over them)")
    p.add_argument("--success-fraction", type=float, default=0.8,
                   help="share of the episode a robot must survive for a success")
    p.add_argument("--label-filter", help="text models: only labels containing this substring (case-insensitive)")
    p.add_argument("--label-exclude", help="text models: drop labels containing this substring (case-insensitive)")
    p.add_argument("--seed", type=int, default=0, help="seed of the conditions, sampling noise and env resets")
    p.add_argument("--guidance-scale", type=finite_float,
                   help="classifier-free guidance scale (default: the model's)")
    p.add_argument("--num-steps", type=int, help="DDIM sampling steps (default: the model's)")
    p.add_argument("--plot-envs", type=int, default=4, help="episodes drawn in the plot")
    p.add_argument("--protocol", choices=["archive", "paper"], default="archive",
                   help="archive: conditions from archive elites, a new sequence per env, success per env; paper: "
                        "the research code's, one sequence per trial (measures uniform in the measure box, or "
                        "labels) shared by every env, a trial succeeds when its mean episode length exceeds "
                        "--success-fraction")
    p.add_argument("--with-baseline", action="store_true",
                   help="also run the archive baseline: the same conditions and resets answered by the archive's "
                        "own elites (nearest in measure space, or one with the label), reported beside the model")
    add_text_encoder_option(p)
    # --env/--backend name the env the episodes run in (default: the archive's), besides reading hints.
    add_read_options(p)
    p.set_defaults(func=cmd_compose)
