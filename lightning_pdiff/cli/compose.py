"""``pdiff evaluate compose``: sequential behaviour composition with a trained latent diffusion model.

Each episode is split into segments; every segment runs a policy newly generated for a random condition drawn
from the archive (elite measures, or distinct text labels after an optional filter), the Brax state carrying
over. An episode succeeds when it lasts at least ``--success-fraction`` of its steps. Writes ``DIR/report.json``
and ``DIR/measures_over_time.png``. See :mod:`lightning_pdiff.evaluation.compose` for the protocol.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from lightning_pdiff.archive.files import WriteError, write_atomic
from lightning_pdiff.cli.options import (
    add_env_mismatch_option,
    add_read_options,
    add_sampling_options,
    add_text_encoder_option,
    add_text_via_measures_option,
    check_sampling,
    read_options,
    refuse_existing,
    text_via_measures,
)

REPORT_NAME = "report.json"
PLOT_NAME = "measures_over_time.png"


def _check_settings(args: argparse.Namespace) -> None:
    """Refuse impossible settings before anything is loaded or compiled."""
    for name in ("segments", "segment_length", "envs", "trials", "plot_envs"):
        if getattr(args, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if not 0.0 < args.success_fraction <= 1.0:
        raise ValueError(f"--success-fraction must lie in (0, 1], got {args.success_fraction}")
    check_sampling(args.num_steps, args.seed)


def cmd_compose(args: argparse.Namespace) -> int:
    """Run the composition protocol and write the report and the plot."""
    from lightning_pdiff.evaluation.compose import (
        ArchiveBaseline,
        CompositionEvaluator,
        baseline_report,
        composition_env,
        composition_report,
        condition_pool,
        measures_over_time_figure,
        run_composition,
    )
    from lightning_pdiff.evaluation.plots import save_figure
    from lightning_pdiff.models.loading import check_env, load_generator, model_archive

    _check_settings(args)
    out = Path(args.out)
    refuse_existing(out / REPORT_NAME, args.overwrite)
    loaded = load_generator(args.checkpoint, text_encoder=args.text_encoder)
    archive_path, archive = model_archive(loaded, args.archive, check_policies=False,
                                          allow_env_mismatch=args.allow_env_mismatch, **read_options(args))
    if args.labels is not None:
        from lightning_pdiff.data.datamodules import load_labels_json

        archive.labels = load_labels_json(args.labels, len(archive))
    generator = loaded.model
    if args.text_via_measures:
        generator = text_via_measures(loaded, archive, args.labels)
    pool = condition_pool(archive, loaded, args.protocol, args.label_filter, args.label_exclude,
                          conditioning="text" if args.text_via_measures else None)
    env, backend = composition_env(archive, args.env, args.backend)
    if archive.env is None or env != archive.env.name:  # --env names the env the episodes run in
        check_env(loaded, env, "--env", args.allow_env_mismatch)
    evaluator = CompositionEvaluator(env, loaded.model.policy_spec, args.envs, args.segments, args.segment_length,
                                     backend)
    start = time.perf_counter()
    evaluator.compile()
    compiled = time.perf_counter()
    result = run_composition(generator, evaluator, pool, args.trials, args.success_fraction, args.seed,
                             args.guidance_scale, args.num_steps, sampler=args.sampler)
    elapsed = {"compile": compiled - start, "run": time.perf_counter() - compiled}
    report = composition_report(
        result, pool, loaded, archive=archive_path, env=env, backend=backend, envs_per_trial=args.envs,
        seed=args.seed, guidance_scale=args.guidance_scale, num_steps=args.num_steps, sampler=args.sampler,
        label_filter=args.label_filter,
        label_exclude=args.label_exclude, plot=PLOT_NAME, elapsed=elapsed,
    )
    report["text_via_measures"] = bool(args.text_via_measures)
    if args.with_baseline:
        # The same seed: the same conditions and env resets, answered by the archive's own elites.
        baseline = run_composition(ArchiveBaseline(archive), evaluator, pool, args.trials, args.success_fraction,
                                   args.seed)
        report["archive_baseline"] = baseline_report(baseline, pool)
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
    p.add_argument("--labels", type=Path,
                   help="text models: labels JSON {elite index: label} (e.g. from `pdiff archive label`) instead of "
                   "the archive's own")
    p.add_argument("--out", required=True, help="output folder for report.json and measures_over_time.png")
    p.add_argument("--overwrite", action="store_true", help="replace an existing report in --out")
    p.add_argument("--segments", type=int, default=4, help="segments per episode, one policy each")
    p.add_argument("--segment-length", type=int, default=250, help="steps per segment")
    p.add_argument("--envs", type=int, default=50, help="episodes per trial (run in parallel)")
    p.add_argument("--trials", type=int, default=10, help="trials (success rate is averaged over them)")
    p.add_argument("--success-fraction", type=float, default=0.8,
                   help="share of the episode a robot must survive for a success")
    add_text_via_measures_option(p)
    p.add_argument("--label-filter", help="text models: only labels containing this substring (case-insensitive)")
    p.add_argument("--label-exclude", help="text models: drop labels containing this substring (case-insensitive)")
    p.add_argument("--seed", type=int, default=0, help="seed of the conditions, sampling noise and env resets")
    add_sampling_options(p)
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
    add_env_mismatch_option(p)
    p.set_defaults(func=cmd_compose)
