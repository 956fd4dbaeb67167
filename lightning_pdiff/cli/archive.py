"""``pdiff archive ...``: inspect and convert archive files."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from lightning_pdiff.archive import save_archive
from lightning_pdiff.archive.files import check_destination, write_atomic
from lightning_pdiff.cli import interrupt
from lightning_pdiff.cli.options import PositiveInts, add_read_options, env_name, read, refuse_existing


def cmd_info(args: argparse.Namespace) -> int:
    archive = read(args, args.path)
    summary = archive.summary()
    from lightning_pdiff.archive.qdax import archive_files

    files = archive_files(args.path)
    summary["file_bytes"] = sum(f.stat().st_size for f in files)
    summary["sha256"] = file_sha256(*files)
    summary["content_sha256"] = archive.content_sha256()
    origins = None
    if "origin" in archive.extras:  # recorded by `pdiff archive grow`
        from collections import Counter

        from lightning_pdiff.archive.native import ORIGINS, elite_origins

        counts = Counter(elite_origins(archive))
        origins = {name: counts.get(name, 0) for name in ORIGINS}
        summary["origins"] = origins
    if args.json:
        print(json.dumps(summary))
        return 0
    env = summary["env"]
    lines = [
        f"archive       {args.path}",
        f"elites        {summary['num_elites']}  (coverage {summary['coverage']:.1%} of a "
        f"{'x'.join(map(str, summary['grid_dims']))} grid)",
        f"measures      {summary['measure_dim']} dims",
        f"policy        obs {summary['obs_dim']}, act {summary['action_dim']}, hidden "
        f"{'x'.join(map(str, summary['hidden_sizes']))} ({summary['activation']}), {summary['num_params']:,} parameters",
        f"objective     min {summary['objective_min']:.2f}  mean {summary['objective_mean']:.2f}  "
        f"max {summary['objective_max']:.2f}",
        f"QD score      {summary['qd_score_pyribs']:,.1f} (sum of objectives)"
        + (f", {summary['qd_score_ppga']:,.1f} (PPGA offset)" if summary["qd_score_ppga"] is not None else ""),
        f"env           {env['name']} / {env['backend']} / {env['episode_length']} steps" if env else "env           unknown",
        f"labels        {'yes' if summary['has_labels'] else 'no'}",
        *(["origins       " + ", ".join(f"{name} {count:,}" for name, count in origins.items())
           + " (where each elite came from: the starting archive, the model, a QD emitter)"] if origins else []),
        f"size          {summary['file_bytes']:,} bytes on disk, {summary['array_bytes']:,} bytes as float32",
        f"sha256        {summary['sha256']} " + (
            "(the file; it also records the generator's timings)" if len(files) == 1 else
            f"(the files {', '.join(f.name for f in files)}, one after another)"),
        f"content       {summary['content_sha256']} (SHA-256 of the elites, measures, objectives and normalisers:"
        " equal for a bit-exact regeneration)",
    ]
    print("\n".join(lines))
    return 0


def file_sha256(*paths: str | Path, block: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes (hex), or of several files' bytes one after another. An archive file also holds the
    generator's wall-clock history, so a regenerated archive is checked with :meth:`Archive.content_sha256`
    instead."""
    import hashlib

    h = hashlib.sha256()
    for path in paths:
        with open(path, "rb") as f:
            while chunk := f.read(block):
                h.update(chunk)
    return h.hexdigest()


def cmd_convert(args: argparse.Namespace) -> int:
    dst = Path(args.dst)
    refuse_existing(dst, args.overwrite)
    archive = read(args, args.src)
    save_archive(archive, dst, overwrite=args.overwrite, param_dtype="float16" if args.float16 else "float32",
                 compress=args.compress)
    print(f"wrote {dst}: {len(archive)} elites, {archive.spec.num_params} parameters each", file=sys.stderr)
    return 0


def cmd_generate(args: argparse.Namespace) -> int:
    from lightning_pdiff.qd.generator import ArchiveGenerator, GeneratorConfig

    check_destination(args.out, overwrite=True)  # --resume/--overwrite decide about an existing file
    config = GeneratorConfig(
        env=args.env,
        grid_dims=tuple(args.grid),
        iterations=args.iterations,
        param_dtype="float16" if args.float16 else "float32",
        batch_size=args.batch_size,
        episodes=args.episodes,
        episode_length=args.episode_length,
        backend=args.backend,
        seed=args.seed,
        algorithm=args.algorithm,
        iso_sigma=args.iso_sigma,
        line_sigma=args.line_sigma,
        es=args.es,
        sigma0=args.sigma0,
        num_emitters=args.num_emitters,
        learning_rate=args.learning_rate,
        threshold_min=args.threshold_min,
        survivors_only=args.survivors_only,
        checkpoint_every=args.checkpoint_every,
        devices=args.devices,
    )
    gen = ArchiveGenerator(config, args.out, resume=args.resume, overwrite=args.overwrite)
    if gen.checkpointed is not None:
        iteration, elites = gen.checkpointed
        print(f"resumed {config.algorithm_name} from {gen.checkpoint_path} at iteration {iteration} of "
              f"{config.iterations} ({elites} elites)", flush=True)

    _keep_checkpoint(gen, lambda iteration, elites: f"iteration {iteration} of {config.iterations}, {elites} elites")
    archive = gen.run()
    state = archive.metadata["generator_state"]
    alive = archive.metadata["history"][-1]["alive_share"]
    print(
        f"wrote {args.out}: {len(archive)} elites, coverage {archive.coverage:.3f}, "
        f"QD score {archive.qd_score('ppga'):.1f} (PPGA offset), {alive:.1%} alive at step "
        f"{args.episode_length}, {state['evaluations']} evaluations in {state['elapsed_s']:.0f} s"
    )
    return 0


def _keep_checkpoint(run: Any, describe: Callable[[int, int], str]) -> None:
    """Ctrl-C or SIGTERM keeps ``run``'s checkpoint (``run.checkpointed``: ``None``, or two numbers that
    ``describe`` words): say which, and that ``--resume`` goes on from it."""
    progress = interrupt.current()
    progress.keep(lambda: None if run.checkpointed is None else
                  f"the checkpoint {run.checkpoint_path} ({describe(*run.checkpointed)})")
    progress.go_on(lambda: f"run {progress.command} with --resume" if run.checkpointed else None)


def cmd_grow(args: argparse.Namespace) -> int:
    from lightning_pdiff.archive.native import elite_origins
    from lightning_pdiff.cli.options import check_sampling, read_options
    from lightning_pdiff.qd.grow import ArchiveGrower, GrowConfig

    check_destination(args.out, overwrite=True)  # --resume/--overwrite decide about an existing file
    check_sampling(args.num_steps, args.seed)
    config = GrowConfig(
        evaluations=args.evaluations, batch_size=args.batch_size, episodes=args.episodes, targets=args.targets,
        weak_share=args.weak_share, weak_quantile=args.weak_quantile,
        sources=("model", "cma_mae") if args.mix else ("model",), seed=args.seed,
        checkpoint_every=args.checkpoint_every, guidance_scale=args.guidance_scale, num_steps=args.num_steps,
        sampler=args.sampler, num_emitters=args.num_emitters, sigma0=args.sigma0, chunk_size=args.chunk_size,
        devices=args.devices,
    )
    grower = ArchiveGrower(config, args.archive, args.checkpoint, args.out, resume=args.resume,
                           overwrite=args.overwrite, allow_env_mismatch=args.allow_env_mismatch,
                           **read_options(args))
    if grower.checkpointed is not None:
        done, elites = grower.checkpointed
        print(f"resumed growing from {grower.checkpoint_path} at {done} of {config.evaluations} evaluations "
              f"({elites} elites)", flush=True)
    _keep_checkpoint(grower, lambda done, elites: f"{done} of {config.evaluations} evaluations, {elites} elites")
    archive = grower.run()
    start, t = grower.start_row, grower.totals
    counts = {o: 0 for o in ("archive", "model", "emitter")}
    for origin in elite_origins(archive):
        counts[origin] += 1
    print(
        f"wrote {args.out}: {len(archive)} elites ({counts['archive']} from the archive, {counts['model']} from the "
        f"model, {counts['emitter']} from the emitters), coverage {archive.coverage:.3f} (was {start['coverage']:.3f}), "
        f"QD score {archive.qd_score('ppga'):.1f} (was {start['qd_score']:.1f}, PPGA offset); {grower.evaluations} "
        f"evaluations: {t['new_cells']} new cells, {t['improved']} better elites, hit rate {grower.hit_rate:.3f} "
        f"({t['hits']} of {t['empty_requests']} requested empty cells filled by their policy)"
    )
    return 0


def _kept_without(labels: Path, thresholds: Path) -> None:
    """Ctrl-C between the two writes keeps the labels alone: say so (the rerun must replace them)."""
    progress = interrupt.current()
    progress.keep(f"{labels}, but not its thresholds {thresholds}")
    progress.go_on(f"run {progress.command} with --overwrite")


def cmd_label(args: argparse.Namespace) -> int:
    import dataclasses
    from collections import Counter

    from lightning_pdiff.data import save_labels_json
    from lightning_pdiff.qd.labels import label_archive

    out = Path(args.out)
    meta = out.with_suffix(".thresholds.json")
    refuse_existing(out, args.overwrite)
    refuse_existing(meta, args.overwrite)
    archive = read(args, args.archive)
    if args.from_json:
        from lightning_pdiff.data.datamodules import read_partial_labels
        from lightning_pdiff.qd.labels import propagate_labels

        given = read_partial_labels(args.from_json, len(archive))
        labels = propagate_labels(np.asarray(archive.measures), given)
        save_labels_json(labels, out)
        _kept_without(out, meta)
        write_atomic(meta, json.dumps({"propagated_from": str(args.from_json), "hand_labelled": len(given)}))
    else:
        labels, thresholds = label_archive(archive, episodes=args.episodes, seed=args.seed, level=args.level)
        save_labels_json(labels, out)
        _kept_without(out, meta)
        write_atomic(meta, json.dumps(dataclasses.asdict(thresholds), indent=1))
    counts = Counter(labels).most_common(8)
    print(f"wrote {out}: {len(labels)} labels, {len(set(labels))} distinct; most common:")
    for text, n in counts:
        print(f"  {n:5d}  {text}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("archive", help="inspect, convert and generate archives")
    asub = p.add_subparsers(dest="archive_command", required=True)

    info = asub.add_parser("info", help="summarise an archive file")
    info.add_argument("path")
    info.add_argument("--json", action="store_true", help="print one JSON object")
    add_read_options(info)
    info.set_defaults(func=cmd_info)

    conv = asub.add_parser("convert", help="convert any readable archive into the native format")
    conv.add_argument("src")
    conv.add_argument("dst")
    conv.add_argument("--overwrite", action="store_true", help="replace DST if it exists")
    conv.add_argument("--float16", action="store_true", help="store parameters as float16 (half the size)")
    conv.add_argument("--compress", action="store_true",
                      help="compress the parameters losslessly (LZMA of parameter-major byte planes: a quarter to a "
                           "third smaller, about 80 s per 50 MB to write, 2 s to read)")
    add_read_options(conv)
    conv.set_defaults(func=cmd_convert)

    gen = asub.add_parser("generate", help="make a real archive on Brax (MAP-Elites Iso+LineDD, or CMA-MAE)")
    gen.add_argument("--env", type=env_name, default="walker2d")
    gen.add_argument("--grid", action=PositiveInts, default=[25, 25], metavar="N", help="cells per measure")
    gen.add_argument("--iterations", type=int, default=100)
    gen.add_argument("--batch-size", type=int, default=128, help="candidates per iteration")
    gen.add_argument("--episodes", type=int, default=4, help="episodes per candidate (scored by the mean)")
    gen.add_argument("--episode-length", type=int, default=250)
    gen.add_argument("--backend", default="spring")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--algorithm", choices=["iso_line", "cma_mae"], default="cma_mae",
                     help="CMA-MAE with a scalable ES (default: 2.3x Iso+LineDD's QD score at equal budget on "
                          "walker2d, 1000 steps), or MAP-Elites with Iso+LineDD (the shipped 25x25 archive's)")
    gen.add_argument("--iso-sigma", type=float, default=0.005, help="iso_line: isotropic mutation")
    gen.add_argument("--line-sigma", type=float, default=0.05, help="iso_line: line mutation")
    gen.add_argument("--es", choices=["sep_cma_es", "lm_ma_es", "openai_es"], default="sep_cma_es",
                     help="cma_mae: the evolution strategy")
    gen.add_argument("--sigma0", type=float, default=0.02, help="cma_mae: the ES's initial step size")
    gen.add_argument("--num-emitters", type=int, default=2, help="cma_mae: emitters sharing the batch")
    gen.add_argument("--learning-rate", type=float, default=0.01, help="cma_mae: archive threshold learning rate")
    gen.add_argument("--threshold-min", type=float, default=0.0, help="cma_mae: the archive's lowest threshold")
    gen.add_argument("--survivors-only", action="store_true",
                     help="cma_mae: keep as elites only candidates alive at the end of every episode")
    gen.add_argument("--checkpoint-every", type=int, default=25, help="iterations between checkpoints")
    gen.add_argument("--devices", type=int, default=1,
                     help="CPU devices (cores) to spread each batch over, e.g. 2 on a 2-core machine (the batch "
                          "then runs in BATCH/DEVICES chunks: numbers differ in the last bits from --devices 1)")
    gen.add_argument("--out", required=True)
    gen.add_argument("--resume", action="store_true",
                     help="continue from OUT's checkpoint (OUT without .safetensors, plus .ckpt.safetensors)")
    gen.add_argument("--overwrite", action="store_true",
                     help="replace OUT if it exists, and start again where OUT's checkpoint exists (the new run's "
                          "first checkpoint replaces it); without --resume or --overwrite an existing checkpoint "
                          "is refused")
    gen.add_argument("--float16", action="store_true",
                     help="store parameters as float16 (candidates are rounded before evaluation)")
    gen.set_defaults(func=cmd_generate)

    from lightning_pdiff.cli.options import add_env_mismatch_option, add_sampling_options

    grow = asub.add_parser(
        "grow", help="fill the cells an archive lacks with policies its LDM generates for them (survivors only)",
        description="Ask a measure-conditioned LDM for policies at the measures of empty cells (and of cells whose "
        "elite is weak), evaluate them as `archive generate` does (mean over --episodes, only policies alive at the "
        "end of every episode enter), and write the grown archive with each elite's origin (archive, model, "
        "emitter). Checkpoints and --resume as `archive generate`.")
    grow.add_argument("--checkpoint", required=True, help="a measure-conditioned LDM checkpoint (pdiff fit)")
    grow.add_argument("--archive", required=True, help="the archive to grow (it must record its env)")
    grow.add_argument("--evaluations", type=int, required=True, help="candidates to evaluate in all (exact)")
    grow.add_argument("--out", required=True, help="the grown archive (native format)")
    grow.add_argument("--batch-size", type=int, default=64, help="candidates per iteration")
    grow.add_argument("--episodes", type=int, default=2, help="episodes per candidate (scored by the mean)")
    grow.add_argument("--targets", choices=["neighbours", "frontier", "uniform"], default="neighbours",
                      help="which empty cells to ask for: the nearest empty cell of a random elite (neighbours), the "
                      "empty cells touching filled ones (frontier), or any empty cell (uniform)")
    grow.add_argument("--weak-share", type=float, default=0.25,
                      help="share of each batch asked at the cells of weak elites (default 0.25)")
    grow.add_argument("--weak-quantile", type=float, default=0.25,
                      help="an elite is weak below this quantile of the objectives, or when it fell (default 0.25)")
    grow.add_argument("--mix", action="store_true",
                      help="alternate the model's batches with CMA-MAE emitters started from the best elite")
    grow.add_argument("--num-emitters", type=int, default=2, help="--mix: CMA-MAE emitters sharing a batch")
    grow.add_argument("--sigma0", type=float, default=0.02, help="--mix: the ES's initial step size")
    grow.add_argument("--seed", type=int, default=0, help="seed of the targets, the sampling and the reset keys")
    add_sampling_options(grow)
    grow.add_argument("--checkpoint-every", type=int, default=10, help="iterations between checkpoints")
    grow.add_argument("--chunk-size", type=int, help="policies per compiled rollout call (default: from memory)")
    grow.add_argument("--devices", type=int, default=1, help="CPU devices to spread each batch over")
    grow.add_argument("--resume", action="store_true", help="continue from OUT's checkpoint (OUT.ckpt.safetensors)")
    grow.add_argument("--overwrite", action="store_true",
                      help="replace OUT, and start again over an unfinished run's checkpoint; without --resume or "
                      "--overwrite an existing checkpoint is refused")
    add_env_mismatch_option(grow)
    add_read_options(grow)
    grow.set_defaults(func=cmd_grow)

    lab = asub.add_parser("label", help="label every elite with a text description of its behaviour (rollouts)")
    lab.add_argument("archive")
    lab.add_argument("--out", required=True, help="labels JSON ({elite index: label})")
    lab.add_argument("--episodes", type=int, default=4)
    lab.add_argument("--seed", type=int, default=0)
    lab.add_argument("--level", choices=("fine", "coarse"), default="fine",
                     help="fine: speed quintiles, gait and posture; coarse: direction, speed terciles and gait")
    lab.add_argument("--from-json", metavar="HAND.json",
                     help="hand-written labels {elite index: label} for some elites; every other elite gets the "
                          "label of the nearest labelled elite in measure space (no rollouts)")
    lab.add_argument("--overwrite", action="store_true")
    add_read_options(lab)
    lab.set_defaults(func=cmd_label)
