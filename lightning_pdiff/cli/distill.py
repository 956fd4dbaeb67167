"""``pdiff distill ARCHIVE --out DIR``: from an archive to a trained VAE and LDM, their reconstruct reports and a
summary, with the recipe of :mod:`lightning_pdiff.recipe`.

``DIR`` gets one run folder per stage (``vae/1_params``, ``vae/2_action10``, ``vae/3_action100``, ``ldm``: each
with its ``checkpoints/`` and TensorBoard logs ``version_N/``), the config each stage ran (``plan/``, ordinary
``pdiff fit`` configs), the LDM's reconstruct report (``report/report.json``), the VAE's (``report_vae/``; skip it
with ``--no-vae-report``), ``summary.json`` and the state file ``distill.json``.

Every fact of the archive (env, policy shapes, measure space) comes from the archive; an archive in another format
than the native one, or read with options (``--env``, ``--trust-pickle``, ...), is first written to
``DIR/archive.safetensors`` and the stages train on that. The reports use the protocol of the halfcheetah and ant
rows of docs/results.md: 2 episodes per policy, seed 0 (``--episodes``, ``--seeds``).

The same command again after a kill goes on: the state file, written whole or not at all after every stage and
every checkpoint, says which stages are finished (skipped) and which one was in flight (resumed from its
``last.ckpt``). A ``DIR`` made from another archive (its content SHA-256) or with other settings (recipe,
episodes, seeds, chunk size) is refused in one line (exit 2); ``--overwrite`` starts it again.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import shutil
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lightning_pdiff.archive.files import write_atomic
from lightning_pdiff.cli import interrupt
from lightning_pdiff.cli.options import add_read_options, read, read_options
from lightning_pdiff.recipe import StagePlan, load_recipe, make_plan

#: The state file in DIR.
STATE = "distill.json"
SUMMARY = "summary.json"
#: The archive the stages train on when the given one is not a native file read without options.
CONVERTED = "archive.safetensors"
#: Bumped when the state file changes its layout.
STATE_VERSION = 1


class DistillError(ValueError):
    """A refusal of ``pdiff distill``: the message names DIR and what to do."""


# ------------------------------------------------------------------------------------------ state
def read_state(out: Path) -> dict[str, Any] | None:
    path = out / STATE
    if not path.exists():
        return None
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise DistillError(f"{path}: cannot be read ({e}) (pass --overwrite to start {out} again, or another "
                           "--out)") from e
    if not isinstance(state, dict) or state.get("version") != STATE_VERSION:
        raise DistillError(f"{path}: not a state file of this pdiff distill (pass --overwrite to start {out} "
                           "again, or another --out)")
    return state


def write_state(out: Path, state: Mapping[str, Any]) -> None:
    write_atomic(out / STATE, json.dumps(state, indent=2) + "\n")


_UNSET = object()


def first_difference(a: Any, b: Any, where: str = "") -> tuple[str, Any, Any] | None:
    """The first key path where ``a`` and ``b`` differ and the two values there (``None``: equal; a missing key's
    value is ``_UNSET``)."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        for key in list(a) + [k for k in b if k not in a]:
            found = first_difference(a.get(key, _UNSET), b.get(key, _UNSET), f"{where}{key}.")
            if found:
                return found
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            found = first_difference(x, y, f"{where}{i}.")
            if found:
                return found
        return None
    return None if a == b else (where.rstrip("."), a, b)


def _short(value: Any) -> str:
    if value is _UNSET:
        return "unset"
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _settings(args: argparse.Namespace, recipe: dict[str, Any]) -> dict[str, Any]:
    """What a DIR is made with, besides its archive: a rerun must give the same."""
    return {"recipe": recipe, "episodes": args.episodes, "seeds": list(args.seeds), "chunk_size": args.chunk_size}


def check_dir(out: Path, state: dict[str, Any] | None, archive_sha: str, archive_path: str,
              settings: dict[str, Any]) -> None:
    """Refuse a DIR this command cannot go on in (one line; --overwrite or another --out)."""
    fix = "pass --overwrite to start it again, or another --out"
    if state is None:
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise DistillError(f"{out}: exists and is not a pdiff distill folder (no {STATE}) (choose another --out)")
        return
    made = state.get("archive", {})
    if made.get("content_sha256") != archive_sha:
        raise DistillError(
            f"{out}: made from another archive ({made.get('path')}, content SHA-256 "
            f"{str(made.get('content_sha256'))[:12]}..., not {archive_path}'s {archive_sha[:12]}...) ({fix})")
    diff = first_difference(state.get("settings"), settings)
    if diff:
        key, before, now = diff
        raise DistillError(f"{out}: made with other settings ({key} {_short(before)} there, {_short(now)} in this "
                           f"command) ({fix})")


def wipe(out: Path, state: dict[str, Any] | None) -> None:
    """``--overwrite``: remove what an earlier distill wrote in ``out`` (only a distill folder is touched)."""
    if state is None:
        return
    for child in out.iterdir():
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child)
        else:
            child.unlink()


# ------------------------------------------------------------------------------------------ the command
def resume_command(args: argparse.Namespace, read_only: bool = False) -> Any:
    """The command that goes on: the same command, its options as given (without --overwrite); ``read_only``: the
    list of the archive reading options given."""
    words = ["pdiff", "distill", str(args.archive), "--out", str(args.out)]
    plain = argparse.ArgumentParser(add_help=False)
    add_read_options(plain)
    reading = {a.dest for a in plain._actions}
    if read_only:
        words = []
    for action in args.distill_parser._actions:
        if not action.option_strings or action.dest in ("help", "out", "overwrite", "print_plan"):
            continue
        if read_only and action.dest not in reading:
            continue
        value = getattr(args, action.dest, action.default)
        if value == action.default:
            continue
        flag = action.option_strings[-1] if action.option_strings[-1].startswith("--") else action.option_strings[0]
        if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
            words.append(flag)
        elif isinstance(value, (list, tuple)):
            words += [flag, *map(str, value)]
        else:
            words += [flag, str(value)]
    return words if read_only else shlex.join(words)


def _reads_plainly(args: argparse.Namespace) -> bool:
    """Whether the archive is read with no reading option given (a native file is then trained on in place)."""
    plain = argparse.ArgumentParser(add_help=False)
    add_read_options(plain)
    return read_options(args) == read_options(plain.parse_args([]))


def print_plan(plans: list[StagePlan], num_elites: int, archive: str, convert: str | None = None) -> None:
    """Each stage as a ``pdiff fit`` config, as YAML documents (``yaml.safe_load_all`` reads them); ``convert``: the
    command that first writes the archive the stages train on."""
    if convert:
        print(f"# the stages train on {archive}; pdiff distill writes it first, as: {convert}")
    for plan in plans:
        file = f"{plan.index}_{plan.name.replace('/', '_')}.yaml"
        print(f"# stage {plan.index} of {len(plans)}: {plan.name}, {plan.trains}: {plan.steps:,} optimiser steps "
              f"({plan.epochs} epochs of at most {plan.steps_per_epoch} steps on the {num_elites:,} elites of "
              f"{archive}), rollouts and checkpoints every {plan.rollout_every_epochs} epochs")
        print(f"# save as {file} and run: pdiff fit --config {file}")
        print("---")
        print(plan.yaml(), end="")


def _fit(plan: StagePlan, config_file: Path, ckpt: Path | None, progress_cb: Any) -> Any:
    from lightning_pdiff.cli.lightning import build_cli

    args = ["fit", "--config", str(config_file)]
    if ckpt is not None:
        args += ["--ckpt_path", str(ckpt)]
    # LightningCLI warns when it gets args and sys.argv holds more (this command's own words).
    argv, sys.argv = sys.argv, sys.argv[:1]
    try:
        return build_cli(args, exit_on_error=False, callbacks=[progress_cb])
    finally:
        sys.argv = argv


def _report(checkpoint: Path, out: Path, args: argparse.Namespace) -> dict[str, Any]:
    """``pdiff evaluate reconstruct`` of ``checkpoint`` into ``out``; its report.json."""
    from lightning_pdiff.cli.main import build_tool_parser

    words = ["evaluate", "reconstruct", "--checkpoint", str(checkpoint), "--out", str(out),
             "--episodes", str(args.episodes), "--seeds", *map(str, args.seeds), "--overwrite"]
    if args.chunk_size is not None:
        words += ["--chunk-size", str(args.chunk_size)]
    words += ["--devices", str(args.report_devices)]
    if not sys.stderr.isatty():  # a log gets the plain report lines, not a bar redrawn in place
        words.append("--quiet")
    parsed = build_tool_parser().parse_args(words)
    parsed.func(parsed)
    return json.loads((out / "report.json").read_text())


#: The figures a summary carries from each report.
REPORT_KEYS = ("coverage_ratio", "noise_floor_coverage_ratio", "qd_ratio", "noise_floor_qd_ratio", "reward_ratio",
               "mean_error_in_measure", "compression_ratio")


def report_summary(report: Mapping[str, Any]) -> dict[str, Any]:
    s = {k: report[k] for k in REPORT_KEYS if k in report}
    for name in ("coverage", "qd"):
        ratio, floor = s.get(f"{name}_ratio"), s.get(f"noise_floor_{name}_ratio")
        if ratio is not None and floor:
            s[f"{name}_vs_noise_floor"] = ratio / floor
    return s


def cmd_distill(args: argparse.Namespace) -> int:
    if args.episodes <= 0:
        raise ValueError(f"--episodes: {args.episodes} is not a positive number of episodes (e.g. --episodes 2)")
    if args.threads <= 0:
        raise ValueError(f"--threads: {args.threads} is not a positive number of threads (e.g. --threads 1)")
    if args.chunk_size is not None and args.chunk_size <= 0:
        raise ValueError(f"--chunk-size: {args.chunk_size} is not a positive number of policies")
    started = time.monotonic()
    out: Path = args.out
    recipe = load_recipe(args.recipe)
    archive = read(args, args.archive)
    if archive.env is None:
        raise ValueError(f"{args.archive}: records no env, and the rollouts need one (pass --env NAME)")
    native = str(args.archive).endswith(".safetensors") and _reads_plainly(args)
    train_path = Path(args.archive) if native else out / CONVERTED
    plans = make_plan(recipe, train_path, len(archive), out)
    if args.print_plan:
        convert = None if native else shlex.join(["pdiff", "archive", "convert", str(args.archive), str(train_path),
                                                  *resume_command(args, read_only=True)])
        print_plan(plans, len(archive), str(train_path), convert)
        return 0

    sha = archive.content_sha256()
    settings = _settings(args, recipe)
    state = read_state(out)
    if args.overwrite:
        if state is None and out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise DistillError(f"{out}: exists and is not a pdiff distill folder (no {STATE}): --overwrite removes "
                               "only what pdiff distill wrote (choose another --out)")
        wipe(out, state)
        state = None
    check_dir(out, state, sha, str(args.archive), settings)

    import torch

    from lightning_pdiff.evaluation.fidelity import rollout_devices

    # Before anything runs JAX: the reports spread their rollouts over one CPU device per core.
    args.report_devices = rollout_devices(args.devices)
    # One intra-op thread unless asked: two train the action-loss stages x1.76 faster on an idle 2-core machine but
    # x0.35 as fast with the other core busy (docs/performance.md, "Distilling on two cores").
    torch.set_num_threads(args.threads)
    command = resume_command(args)
    progress = interrupt.current()
    progress.command = command
    if state is None:
        state = {"version": STATE_VERSION, "command": command,
                 "archive": {"path": str(args.archive), "content_sha256": sha, "elites": len(archive),
                             "env": archive.env.name, "trained_on": str(train_path)},
                 "settings": settings, "stages": {}, "reports": {}}
        out.mkdir(parents=True, exist_ok=True)
        write_state(out, state)
    if not native and not state.get("converted"):
        from lightning_pdiff.archive import save_archive

        save_archive(archive, out / CONVERTED, overwrite=True)
        state["converted"] = True
        write_state(out, state)
    del archive  # the fits read it themselves

    done_names = [p.name for p in plans if state["stages"].get(p.name, {}).get("done")]
    progress.keep(lambda: f"the finished stages {', '.join(done_names)} in {out}" if done_names else None,
                  key="distill")
    progress.go_on(f"run {command} (it skips the finished stages and goes on from the last checkpoint)")

    n = len(plans)
    for plan in plans:
        record = state["stages"].get(plan.name, {})
        if record.get("done"):
            print(f"stage {plan.index} of {n} ({plan.name}): finished before ({record['steps']:,} steps, "
                  f"{_dur(record['seconds'])}), skipped", flush=True)
            continue
        config_file = out / "plan" / f"{plan.index}_{plan.name.replace('/', '_')}.yaml"
        write_atomic(config_file, plan.yaml())
        ckpt = plan.last_checkpoint if plan.last_checkpoint.exists() else None
        if ckpt is not None:
            print(f"stage {plan.index} of {n} ({plan.name}): resuming from {ckpt} (step {_step_of(ckpt):,} of "
                  f"{plan.steps:,})", flush=True)
        else:
            print(f"stage {plan.index} of {n} ({plan.name}): {plan.trains}, {plan.steps:,} optimiser steps "
                  f"({plan.epochs} epochs of at most {plan.steps_per_epoch} steps)", flush=True)
        cb = _stage_progress(plan, n, plans, record.get("seconds", 0.0), out, state)
        cli = _fit(plan, config_file, ckpt, cb)
        state["stages"][plan.name] = {"done": True, "steps": int(cli.trainer.global_step), "seconds": cb.seconds(),
                                      "checkpoint": str(plan.last_checkpoint),
                                      "log_dir": cli.trainer.logger.log_dir if cli.trainer.logger else None}
        write_state(out, state)
        done_names.append(plan.name)
        progress.keep(None, key=interrupt.FIT_KEY)

    by_name = {p.name: p for p in plans}
    for report in recipe.get("reports") or []:
        if report.get("optional") and args.no_vae_report:
            continue
        name = report["out"]
        if state["reports"].get(name, {}).get("done"):
            print(f"report {out / name}: written before, skipped", flush=True)
            continue
        stage = by_name[report["stage"]]
        print(f"report {out / name}: pdiff evaluate reconstruct --checkpoint {stage.last_checkpoint} --episodes "
              f"{args.episodes} --seeds {' '.join(map(str, args.seeds))}", flush=True)
        t0 = time.monotonic()
        result = _report(stage.last_checkpoint, out / name, args)
        state["reports"][name] = {"done": True, "stage": stage.name, "seconds": time.monotonic() - t0,
                                  **report_summary(result)}
        write_state(out, state)

    summary = _summary(state, plans, command, time.monotonic() - started)
    write_atomic(out / SUMMARY, json.dumps(summary, indent=2) + "\n")
    _print_summary(summary, out)
    return 0


def _dur(seconds: float) -> str:
    from lightning_pdiff.cli.distill_progress import duration

    return duration(seconds)


def _step_of(ckpt: Path) -> int:
    import torch

    return int(torch.load(ckpt, map_location="cpu", weights_only=True).get("global_step", 0))


def _stage_progress(plan: StagePlan, n: int, plans: list[StagePlan], seconds_before: float, out: Path,
                    state: dict[str, Any]) -> Any:
    from lightning_pdiff.cli.distill_progress import StageProgress

    def on_checkpoint(seconds: float) -> None:  # the time a resumed stage carries on from
        state["stages"][plan.name] = {"done": False, "seconds": seconds}
        write_state(out, state)

    later = sum(p.steps for p in plans[plan.index:])
    return StageProgress(plan.index, n, plan.name, plan.steps, later, seconds_before, on_checkpoint)


def _summary(state: dict[str, Any], plans: list[StagePlan], command: str, seconds_this_run: float) -> dict[str, Any]:
    from lightning_pdiff.platform import cpu_info, package_versions

    stages = [{"name": p.name, "trains": p.trains, "steps_planned": p.steps, **state["stages"][p.name]}
              for p in plans]
    reports = dict(state["reports"])
    return {
        "command": command,
        "archive": state["archive"],
        "settings": {k: v for k, v in state["settings"].items() if k != "recipe"},
        "recipe": state["settings"]["recipe"].get("name"),
        "stages": stages,
        "reports": reports,
        "training_seconds": sum(s["seconds"] for s in stages),
        "report_seconds": sum(r.get("seconds", 0.0) for r in reports.values()),
        "wall_seconds_this_run": seconds_this_run,
        "machine": cpu_info().get("model"),
        "versions": package_versions(),
    }


def _print_summary(summary: dict[str, Any], out: Path) -> None:
    lines = ["", f"distilled {summary['archive']['path']} ({summary['archive']['elites']:,} elites, "
             f"{summary['archive']['env']}) into {out}:"]
    for s in summary["stages"]:
        lines.append(f"  {s['name']:<18} {s['steps']:>7,} steps  {_dur(s['seconds']):>7}")
    for name, r in summary["reports"].items():
        parts = [f"  {name:<18}"]
        if "coverage_ratio" in r:
            parts.append(f"coverage ratio {r['coverage_ratio']:.3f} vs noise floor "
                         f"{r.get('noise_floor_coverage_ratio', math.nan):.3f} "
                         f"({r.get('coverage_vs_noise_floor', math.nan):.2f}x)")
        if "qd_ratio" in r:
            parts.append(f"QD ratio {r['qd_ratio']:.3f} ({r.get('qd_vs_noise_floor', math.nan):.2f}x)")
        if "compression_ratio" in r:
            parts.append(f"compression {r['compression_ratio']:.2f} : 1")
        parts.append(_dur(r.get("seconds", 0.0)))
        lines.append("  ".join(parts))
    lines += [f"  training {_dur(summary['training_seconds'])}, reports {_dur(summary['report_seconds'])}",
              f"  TensorBoard: tensorboard --logdir {out}",
              f"  summary:     {out / SUMMARY}"]
    print("\n".join(lines), flush=True)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "distill",
        help="train the VAE and the LDM of an archive with the recipe, then its reconstruct reports",
        description="From an archive (any file `pdiff archive info` reads) to a VAE, an LDM, their reconstruct "
        "reports and DIR/summary.json, with the 1000-step recipe (lightning_pdiff/recipe.py) in optimiser steps. "
        "The same command again after a kill goes on where it stopped.",
    )
    p.add_argument("archive", help="the archive")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    p.add_argument("--episodes", type=int, default=2, help="episodes per policy in the reports (default 2)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="the reports' seeds (default 0)")
    p.add_argument("--chunk-size", type=int, help="policies per compiled rollout call in the reports "
                   "(default: the evaluation's)")
    p.add_argument("--recipe", type=Path, help="a recipe YAML instead of the default (lightning_pdiff/recipe.py)")
    p.add_argument("--print-plan", action="store_true",
                   help="print each stage as a `pdiff fit` config (YAML documents) and exit")
    p.add_argument("--overwrite", action="store_true", help="start DIR again, removing what pdiff distill wrote there")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1; 2 train x1.76 faster "
                   "on an idle 2-core machine and x0.35 as fast with another process on a core)")
    p.add_argument("--devices", type=int, help="JAX CPU devices the reports' rollouts are spread over (default: one "
                   "per usable core; the figures do not change)")
    p.add_argument("--no-vae-report", action="store_true", help="skip the VAE's reconstruct report")
    add_read_options(p)
    p.set_defaults(func=cmd_distill, distill_parser=p)

