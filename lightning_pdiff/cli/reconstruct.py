"""``pdiff evaluate reconstruct``, ``pdiff evaluate baseline`` and ``pdiff evaluate merge``: archive reconstruction
reports.

The first two write ``DIR/report.json`` (metrics averaged over ``--seeds``, with ``_std`` and ``per_seed``),
``DIR/cdf.png``, ``DIR/heatmaps.png`` and the same to TensorBoard under ``DIR/tensorboard``; ``merge`` writes the
``DIR/report.json`` of reports of one evaluation run over different seeds
(:func:`~lightning_pdiff.evaluation.report_merge.merge_reports`)::

    pdiff evaluate reconstruct --checkpoint runs/walker2d/ldm/checkpoints/last.ckpt --out reports/ldm
    pdiff evaluate baseline --archive data/walker2d_me_25x25.safetensors --method pca --components 64 --out reports/pca64
    pdiff evaluate merge reports/ldm_s0 reports/ldm_s1 --out reports/ldm_seeds01
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lightning_pdiff.archive.files import WriteError, write_atomic
from lightning_pdiff.cli import interrupt
from lightning_pdiff.cli.options import (
    add_env_mismatch_option,
    add_read_options,
    add_sampling_options,
    add_text_encoder_option,
    add_text_via_measures_option,
    check_sampling,
    read,
    read_options,
    refuse_existing,
    text_via_measures,
)

if TYPE_CHECKING:  # imported when a command runs, not by `pdiff --help`
    import torch

    from lightning_pdiff.evaluation.fidelity import RolloutSettings, SeedResult
    from lightning_pdiff.evaluation.rollout_cache import RolloutCache
    from lightning_pdiff.models.ldm import LatentDiffusionModule
    from lightning_pdiff.models.ldm.label_prior import TextViaMeasures
    from lightning_pdiff.models.protocols import PolicySource

REPORT = "report.json"


def _add_rollout_options(p: argparse.ArgumentParser) -> None:
    """Evaluation options; ``--episode-length`` and ``--backend`` (from :func:`add_read_options`) also override
    the archive's for the rollouts."""
    p.add_argument("--out", required=True, type=Path, help="output folder (report.json, cdf.png, heatmaps.png)")
    p.add_argument("--episodes", type=int, default=50, help="episodes per policy (default 50, as the paper)")
    p.add_argument("--chunk-size", type=int,
                   help="policies per compiled rollout call (default: 64 on a CPU, the fastest measured, within the "
                   "memory budget; on a GPU what the memory budget allows)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0],
                   help="repeat with each seed (reset keys and sampling); report mean and std")
    p.add_argument("--devices", type=int,
                   help="JAX devices the rollouts are spread over (default: on a CPU one per usable core, which "
                   "rolls chunks out side by side; the figures do not change)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing report in --out")
    p.add_argument("--no-tensorboard", action="store_true", help="do not write TensorBoard events")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--rollout-cache", type=Path, metavar="DIR",
                   help="where the archive's own rollouts (originals, noise floor) are cached between runs "
                   "(default $PDIFF_CACHE_DIR, else ~/.cache/lightning_pdiff/rollouts)")
    p.add_argument("--no-rollout-cache", action="store_true",
                   help="roll the archive's own policies out again instead of reading the cache")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reconstruct",
        help="condition on every filled cell, roll out, rebuild the archive and compare with the originals",
        description="Archive reconstruction (the paper's Table 2) with a noise floor: the originals re-evaluated "
        "with a second set of reset keys.",
    )
    p.add_argument("--checkpoint", required=True, type=Path, help="a VAE or LDM checkpoint from pdiff fit")
    p.add_argument("--archive", help="archive to reconstruct (default: the one the model was trained on)")
    p.add_argument("--labels", type=Path,
                   help="labels JSON {elite index: label}: a text model's conditions; for any model, the labels "
                   "its label accuracy is scored against (a VAE's is the ceiling its text LDM can reach)")
    p.add_argument("--label-episodes", type=int, default=4,
                   help="with --labels: episodes per policy for the label accuracy (each generated policy's "
                   "behaviour labelled with the thresholds `pdiff archive label` wrote beside --labels); 0 skips it")
    add_text_encoder_option(p)
    add_text_via_measures_option(p)
    add_sampling_options(p)
    _add_rollout_options(p)
    add_read_options(p)
    add_env_mismatch_option(p)
    p.set_defaults(func=cmd_reconstruct)

    b = sub.add_parser(
        "baseline",
        help="the reconstruction report for a non-generative baseline (PCA of the archive)",
        description="Reconstruct every elite from a PCA code with as many numbers as the VAE latent (default "
        "64) and evaluate exactly as `reconstruct` does.",
    )
    b.add_argument("--archive", required=True, help="the archive")
    b.add_argument("--method", choices=["pca"], default="pca", help="baseline (pca)")
    b.add_argument("--components", type=int, default=64, help="PCA components (default 64 = a 4x4x4 latent)")
    b.add_argument("--keep-normalizer", action="store_true",
                   help="give each reconstruction its elite's own obs normaliser instead of encoding it too")
    _add_rollout_options(b)
    add_read_options(b)
    b.set_defaults(func=cmd_baseline)

    m = sub.add_parser(
        "merge",
        help="merge reconstruct (or baseline) reports of one evaluation run over different seeds",
        description="One report.json over the seeds of all REPORTs, as one run with all their --seeds would have "
        "written it (no figures). The reports must be of the same model, archive and settings, and share no seed.",
    )
    m.add_argument("reports", nargs="+", type=Path, metavar="REPORT", help="a report.json, or the folder holding it")
    m.add_argument("--out", required=True, type=Path, help="output folder (report.json)")
    m.add_argument("--overwrite", action="store_true", help="replace an existing report in --out")
    m.set_defaults(func=cmd_merge)


# ---------------------------------------------------------------------------------------------- sources
class GeneratorSource:
    """A diffusion model's ``make_policies`` with chosen sampling settings (a
    :class:`~lightning_pdiff.models.protocols.PolicySource`; the report calls it with a seed)."""

    def __init__(self, model: LatentDiffusionModule | TextViaMeasures, guidance_scale: float | None, num_steps: int | None,
                 sampler: str | None = None) -> None:
        self.model, self.guidance_scale, self.num_steps, self.sampler = model, guidance_scale, num_steps, sampler

    def make_policies(self, elites: Mapping[str, Any], seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.model.make_policies(elites, seed, self.guidance_scale, self.num_steps, self.sampler)


# ---------------------------------------------------------------------------------------------- output
def _json_default(x: Any) -> Any:
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def write_outputs(out: Path, report: dict[str, Any], results: list[SeedResult], name: str, tensorboard: bool) -> None:
    """``report.json``, ``cdf.png``, ``heatmaps.png`` and (optionally) TensorBoard events under ``out``."""
    from lightning_pdiff.evaluation.fidelity import report_figures
    from lightning_pdiff.evaluation.plots import save_figure

    _make_folder(out)
    figures = report_figures(results[0], name)
    for fig_name, fig in figures.items():
        try:
            save_figure(fig, out / f"{fig_name}.png")
        except OSError as e:
            raise WriteError(out / f"{fig_name}.png", e) from e
    if tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        with SummaryWriter(str(out / "tensorboard")) as writer:
            for key, value in report.items():
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    writer.add_scalar(f"reconstruct/{key}", value, 0)
            for fig_name, fig in figures.items():
                writer.add_figure(f"reconstruct/{fig_name}", fig, 0)
    _write_report(out, report)


def _settings(args: argparse.Namespace) -> RolloutSettings:
    from lightning_pdiff.evaluation.fidelity import RolloutSettings, rollout_devices

    if args.episodes <= 0:
        raise ValueError(f"--episodes must be positive, got {args.episodes}")
    return RolloutSettings(args.episodes, args.episode_length, args.backend, args.chunk_size,
                           devices=rollout_devices(args.devices))


def _cache(args: argparse.Namespace) -> RolloutCache | None:
    """The rollout cache, noted as what Ctrl-C keeps: the passes of the archive's own policies done so far."""
    from lightning_pdiff.evaluation.rollout_cache import RolloutCache, default_cache_dir

    if args.no_rollout_cache:
        return None
    cache = RolloutCache(args.rollout_cache or default_cache_dir())

    def kept() -> str | None:
        if not cache.hits + cache.writes:
            return None
        return (f"{cache.hits + cache.writes} rollout pass(es) of the archive's own policies in the cache "
                f"{cache.directory} ({cache.writes} new)")

    progress = interrupt.current()
    progress.keep(kept)
    progress.go_on(lambda: f"run {progress.command}: it reads the cached passes back instead of rolling them out "
                   "again" if cache.hits + cache.writes else None)
    return cache


def _make_folder(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise WriteError(out, e) from e


def _write_report(out: Path, report: Mapping[str, Any]) -> None:
    """``out/report.json``, written atomically (a reader never sees half of it)."""
    _make_folder(out)
    write_atomic(out / REPORT, json.dumps(report, indent=2, default=_json_default) + "\n")


def _print_summary(out: Path, report: Mapping[str, Any], written: tuple[str, ...] = (REPORT, "cdf.png", "heatmaps.png")
                   ) -> None:
    keys = ("qd_ratio", "coverage_ratio", "reward_ratio", "mean_error_in_measure", "measure_js_divergence",
            "noise_floor_qd_ratio", "noise_floor_coverage_ratio", "compression_ratio", "label_accuracy",
            "noise_floor_label_accuracy")
    width = max(map(len, keys))
    for k in keys:
        if k in report:
            std = report.get(f"{k}_std")
            extra = f"  (std {std:.4f})" if std and len(report.get("seeds", [])) > 1 else ""
            print(f"{k:<{width}}  {report[k]:.4f}{extra}")
    print("wrote " + ", ".join(str(out / name) for name in written))


# ---------------------------------------------------------------------------------------------- commands
def cmd_reconstruct(args: argparse.Namespace) -> int:
    from lightning_pdiff.data.datamodules import load_labels_json
    from lightning_pdiff.evaluation.fidelity import reconstruction_report
    from lightning_pdiff.models.compression import model_compression
    from lightning_pdiff.models.loading import check_conditions, load_model, model_archive

    refuse_existing(args.out / REPORT, args.overwrite)
    check_sampling(args.num_steps)
    settings = _settings(args)
    loaded = load_model(args.checkpoint, text_encoder=args.text_encoder)
    archive_path, archive = model_archive(loaded, args.archive, allow_env_mismatch=args.allow_env_mismatch,
                                          **read_options(args))
    model = loaded.model
    if args.labels is not None:
        archive.labels = load_labels_json(args.labels, len(archive))
    check_conditions(loaded, archive, archive_path)
    thresholds = None
    if args.label_episodes > 0 and args.labels is not None:
        from lightning_pdiff.evaluation.label_accuracy import check_scorable
        from lightning_pdiff.qd.labels import read_thresholds, thresholds_path

        # Before any rollout: fail early.
        if args.label_episodes < 0:
            raise ValueError(f"--label-episodes must be >= 0, got {args.label_episodes}")
        check_scorable(archive.env.name, archive.labels, str(args.labels))
        thresholds = read_thresholds(thresholds_path(args.labels))
    conditioning = loaded.conditioning
    if args.text_via_measures:
        source: PolicySource = GeneratorSource(text_via_measures(loaded, archive, args.labels), args.guidance_scale,
                                               args.num_steps, args.sampler)
        name, conditioning = "LDM (text via measures)", "text_via_measures"
    elif loaded.kind == "ldm":
        source = GeneratorSource(model, args.guidance_scale, args.num_steps, args.sampler)
        name = f"LDM ({loaded.conditioning})"
    else:
        source, name = model, "VAE reconstruction"
    extra = {
        "model": loaded.kind,
        "conditioning": conditioning,
        "checkpoint": str(args.checkpoint),
        "archive": str(archive_path),
        "guidance_scale": args.guidance_scale if loaded.kind == "ldm" else None,
        "num_steps": args.num_steps if loaded.kind == "ldm" else None,
        "sampler": args.sampler if loaded.kind == "ldm" else None,
        **model_compression(model, len(archive), archive.spec),
    }
    cache = _cache(args)
    report, results = reconstruction_report(source, archive, args.seeds, settings, extra, not args.quiet, cache)
    if thresholds is not None:
        from lightning_pdiff.evaluation.fidelity import source_policies
        from lightning_pdiff.evaluation.label_accuracy import label_accuracy

        seed = args.seeds[0]
        policies = source_policies(source, archive, seed, settings.generate_batch)
        report.update(label_accuracy(archive, archive.labels, thresholds, policies, args.label_episodes, seed=seed,
                                     cache=cache))
    write_outputs(args.out, report, results, name, not args.no_tensorboard)
    _print_summary(args.out, report)
    return 0


def cmd_baseline(args: argparse.Namespace) -> int:
    from lightning_pdiff.evaluation.baselines import PCABaseline
    from lightning_pdiff.evaluation.fidelity import reconstruction_report
    from lightning_pdiff.models.compression import Compression

    refuse_existing(args.out / REPORT, args.overwrite)
    settings = _settings(args)
    archive = read(args, args.archive)
    pca = PCABaseline(archive, args.components, include_normalizer=not args.keep_normalizer)
    stored = pca.stored_numbers(len(archive))
    archive_params = len(archive) * archive.spec.num_params
    extra = {
        "model": f"pca{args.components}",
        "archive": str(args.archive),
        "components": args.components,
        "explained_variance_ratio": pca.explained_variance_ratio,
        "normalizer_encoded": not args.keep_normalizer,
        # Unlike a generative model, PCA needs every elite's code as well as its basis.
        **Compression(stored, archive_params, archive_params / stored).report(),
    }
    report, results = reconstruction_report(pca, archive, args.seeds, settings, extra, not args.quiet, _cache(args))
    write_outputs(args.out, report, results, f"PCA-{args.components}", not args.no_tensorboard)
    _print_summary(args.out, report)
    return 0


def cmd_merge(args: argparse.Namespace) -> int:
    from lightning_pdiff.evaluation.report_merge import merge_reports, read_report

    refuse_existing(args.out / REPORT, args.overwrite)
    merged = merge_reports([read_report(path) for path in args.reports])
    _write_report(args.out, merged)
    print(f"seeds {', '.join(map(str, merged['seeds']))} from {len(args.reports)} reports")
    _print_summary(args.out, merged, written=(REPORT,))
    return 0
