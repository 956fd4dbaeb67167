"""The composition report (JSON) and its measures-over-time figure."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.figure import Figure

from lightning_pdiff.evaluation.compose_pools import ConditionPool
from lightning_pdiff.evaluation.compose_trials import CompositionResult

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from lightning_pdiff.models.loading import LoadedModel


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


def composition_report(result: CompositionResult, pool: ConditionPool, loaded: LoadedModel, *, archive: str,
                       env: str, backend: str, envs_per_trial: int, seed: int,
                       guidance_scale: float | None = None, num_steps: int | None = None, sampler: str | None = None,
                       label_filter: str | None = None, label_exclude: str | None = None, plot: str | None = None,
                       elapsed: Mapping[str, float] | None = None) -> dict[str, Any]:
    """A composition run as JSON-ready values: the results, then what defines them (model, archive, settings;
    ``None`` sampling settings are reported as the model's defaults they stand for). ``elapsed`` holds the
    ``compile`` and ``run`` seconds."""
    mem_per_segment = result.mem_per_segment()
    elapsed = elapsed or {}
    return {
        "protocol": result.protocol,
        **_rates(result),
        "num_trials": result.num_trials,
        "envs_per_trial": int(envs_per_trial),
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
        "label_filter": label_filter,
        "label_exclude": label_exclude,
        "checkpoint": str(loaded.path),
        "checkpoint_epoch": loaded.epoch,
        "archive": str(archive),
        "env": env,
        "backend": backend,
        "deterministic_actions": True,
        "seed": int(seed),
        **loaded.model.sampling_settings(guidance_scale, num_steps, sampler),
        "plot": plot,
        "compile_s": round(elapsed.get("compile", 0.0), 2),
        "run_s": round(elapsed.get("run", 0.0), 2),
    }


def baseline_report(baseline: CompositionResult, pool: ConditionPool) -> dict[str, Any]:
    """The archive baseline's run (:class:`ArchiveBaseline`), as reported beside the model's."""
    return {
        **_rates(baseline),
        "mean_episode_length": float(baseline.episode_lengths.mean()),
        "reached_per_segment": [float(x) for x in baseline.reached_per_segment],
        "mean_error_in_measure": _finite(baseline.mem()),
        "answers": "nearest elite in measure space" if pool.conditioning == "measures" else "an elite with the label",
    }


# ---------------------------------------------------------------------------------------------------- plot
def _draw_env_panel(ax: Axes, result: CompositionResult, trial: int, env: int,
                    measure_names: Sequence[str]) -> None:
    """Requested (dashed) and achieved (solid) per-segment measures of one episode against time."""
    seg_len = result.segment_length
    edges = np.arange(result.segments + 1) * seg_len
    colours = [f"C{j}" for j in range(len(measure_names))]
    achieved = result.segment_measures[trial, env]
    for j, (name, colour) in enumerate(zip(measure_names, colours)):
        ax.stairs(achieved[:, j], edges, baseline=None, color=colour, linewidth=2, label=f"{name} achieved")
        if result.conditioning == "measures":
            ax.stairs(result.requested[trial, env, :, j], edges, baseline=None, color=colour, linestyle="--",
                      label=f"{name} requested")
    top = 1.02
    if result.conditioning == "text":
        # The requested labels sit above the contact fractions, inside the axes, staggered so long ones of
        # neighbouring segments do not overlap.
        top = 1.35
        for s in range(result.segments):
            ax.text((s + 0.5) * seg_len, 1.26 if s % 2 else 1.1, str(result.requested[trial, env, s]),
                    ha="center", va="center", fontsize=6)
    end = int(result.episode_lengths[trial, env])
    if end < result.episode_length:
        ax.axvline(end, color="k", linewidth=1, linestyle=":", label="episode ended")
    for x in edges[1:-1]:
        ax.axvline(x, color="0.85", linewidth=0.8, zorder=0)
    ax.set_xlim(0, result.episode_length)
    ax.set_ylim(-0.02, top)
    ax.set_title(f"env {env}: {'success' if result.success[trial, env] else 'failure'}", fontsize=9)
    ax.set_xlabel("step")


def _draw_summary_panel(ax: Axes, result: CompositionResult) -> None:
    """Share of episodes alive at each segment's start and, for measure models, MEM per segment."""
    s = np.arange(result.segments)
    ax.plot(s, result.reached_per_segment, marker="o", label="alive at segment start")
    mem = result.mem_per_segment()
    if mem is not None:
        ax.plot(s, mem, marker="s", label="MEM (L2) of the segment")
    ax.set_xticks(s)
    ax.set_xlabel("segment")
    ax.set_ylim(bottom=0.0)
    ax.set_title(f"all {result.num_trials} trials", fontsize=9)
    ax.legend(fontsize=7)


def measures_over_time_figure(result: CompositionResult, *, trial: int = 0, num_envs: int = 4,
                              measure_names: Sequence[str] | None = None) -> Figure:
    """Requested vs achieved per-segment measures over time for a few episodes, plus a summary panel.

    Args:
        result: A composition run.
        trial: Which trial's episodes to show.
        num_envs: How many episodes (the first ones of the trial).
        measure_names: Names of the measures (default ``foot 0``, ``foot 1``, ...).
    """
    k = result.segment_measures.shape[-1]
    names = list(measure_names) if measure_names is not None else [f"foot {j}" for j in range(k)]
    shown = min(num_envs, result.segment_lengths.shape[1])
    fig = Figure(figsize=(3.2 * (shown + 1), 3.8), layout="constrained")
    axes = fig.subplots(1, shown + 1, squeeze=False)[0]
    for env, ax in enumerate(axes[:shown]):
        _draw_env_panel(ax, result, trial, env, names)
    axes[0].set_ylabel("contact fraction in segment")
    handles = {}
    for ax in axes[:shown]:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    fig.legend(handles.values(), handles.keys(), loc="outside lower center", ncols=len(handles), fontsize=7)
    _draw_summary_panel(axes[-1], result)
    fig.suptitle(f"Composition: {result.segments} x {result.segment_length} steps, a new policy per segment "
                 f"(trial {trial})", fontsize=10)
    return fig
