"""How accurate must a model be? Every elite perturbed on purpose, scored like a model's reconstruction.

Each row replaces every elite's parameters by a perturbed copy and scores the result with ``pdiff evaluate
reconstruct``'s protocol (:func:`lightning_pdiff.evaluation.fidelity.reconstruction_report`: fresh reset keys from
the seed, the originals re-rolled with the same keys, best per cell into the archive's grid, a noise floor from
a second set of keys). The observation normalisers are kept. Perturbations, at several scales ``s``:

- ``iso``: isotropic noise, ``p + s * std * N(0, 1)`` with ``std`` the per-parameter standard deviation over the
  archive;
- ``shrink``: toward the archive mean, ``mean + (1 - s) * (p - mean)``, what a regression to the mean does;
- ``pca``: noise along the archive's top ``--pca-components`` principal directions (drawn with the archive's
  own variances along them), rescaled to the same size as ``iso`` at that scale.

A model's reconstructions (``--checkpoint``, a VAE or an LDM) go on the same axes, their error measured with the
same yardsticks, every one in units of the per-parameter standard deviation:

- ``rms_error``: root mean square of ``(p_hat - p) / std`` over parameters and elites;
- ``slope``: the least-squares slope of ``(p_hat - mean) / std`` on ``(p - mean) / std`` (1: no pull toward the
  centre; ``shrink`` at ``s`` has slope ``1 - s``);
- ``residual``: the RMS of what that slope leaves, ``(p_hat - mean) - slope * (p - mean)``, in std units;
- ``pca_share``: the share of the error's energy inside the top principal directions.

And one yardstick in action space, which the parameter ones can mislead about (a 1000-step episode amplifies
what an elite does, not how far its weights moved):

- ``action_rel_error``: ``||a_hat - a|| / ||a||`` of the rebuilt against the original policies' mean actions,
  over 32 states per elite drawn from its own observation normaliser (the VAE's ``train/action_rel_error``
  measures the same thing on fresh draws); ``action_rel_error_median`` is the median of the per-elite ratios.

Rows computed before a yardstick existed get it filled in on the next run, without rollouts (every perturbation
is seeded, and a VAE's reconstruction is deterministic).

Written: ``report.json`` (one row per perturbation or model: the yardsticks and the reconstruct metrics) and
``tolerance.png`` (coverage ratio and QD ratio against ``rms_error``, the noise floor as a band). Rollouts of the
archive's own policies are cached (``--rollout-cache``), so a second run only pays for new rows::

    python benchmarks/archive_tolerance.py --archive data/walker2d_me_25x25.safetensors --episodes 10 \\
        --out reports/tolerance/walker2d_250
    python benchmarks/archive_tolerance.py --archive data/walker2d_cma_50x50_t1000.safetensors --episodes 4 \\
        --out reports/tolerance/walker2d_1000 --checkpoint runs/walker2d_1000/vae/checkpoints/last.ckpt
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

DEFAULT_SCALES = {"iso": (0.03, 0.1, 0.3), "shrink": (0.05, 0.1, 0.3), "pca": (0.03, 0.1, 0.3)}
METRICS = ("coverage_ratio", "qd_ratio", "reward_ratio", "mean_error_in_measure", "cell_hit_rate",
           "noise_floor_coverage_ratio", "noise_floor_qd_ratio", "noise_floor_cell_hit_rate")


class ArchiveGeometry:
    """Per-parameter mean and std of an archive's parameters, and its top principal directions (in std units)."""

    def __init__(self, params: np.ndarray, components: int) -> None:
        p = np.asarray(params, np.float64)
        self.mean = p.mean(0)
        self.std = np.maximum(p.std(0), 1e-8)
        z = (p - self.mean) / self.std
        k = int(min(components, len(p) - 1))
        # Principal directions from the N x N Gram matrix (N elites << P parameters).
        eigval, eigvec = np.linalg.eigh(z @ z.T)
        order = np.argsort(eigval)[::-1][:k]
        sv = np.sqrt(np.clip(eigval[order], 1e-30, None))
        self.basis = (eigvec[:, order] / sv).T @ z  # (k, P), orthonormal rows
        self.sd_along = sv / np.sqrt(len(p))  # the archive's spread along each direction, std units

    def yardsticks(self, original: np.ndarray, rebuilt: np.ndarray) -> dict[str, float]:
        """The error of ``rebuilt`` against ``original`` in std units (module docstring)."""
        x = (np.asarray(original, np.float64) - self.mean) / self.std
        y = (np.asarray(rebuilt, np.float64) - self.mean) / self.std
        err = y - x
        slope = float((x * y).sum() / max((x * x).sum(), 1e-30))
        inside = err @ self.basis.T
        return {
            "rms_error": float(np.sqrt(np.mean(err**2))),
            "slope": slope,
            "residual": float(np.sqrt(np.mean((y - slope * x) ** 2))),
            "pca_share": float((inside**2).sum() / max((err**2).sum(), 1e-30)),
        }


class Perturbed:
    """A :class:`~lightning_pdiff.models.protocols.PolicySource` that perturbs each elite (module docstring)."""

    def __init__(self, kind: str, scale: float, geometry: ArchiveGeometry, seed: int = 0) -> None:
        if kind not in DEFAULT_SCALES:
            raise ValueError(f"unknown perturbation {kind!r}; choose from {sorted(DEFAULT_SCALES)}")
        self.kind, self.scale, self.g, self.seed = kind, float(scale), geometry, int(seed)
        self.rebuilt: list[np.ndarray] = []
        self.normalisers: list[tuple[np.ndarray, np.ndarray]] = []

    def perturb(self, params: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        g, s = self.g, self.scale
        p = params.astype(np.float64)
        if self.kind == "shrink":
            return g.mean + (1.0 - s) * (p - g.mean)
        if self.kind == "iso":
            return p + s * g.std * rng.standard_normal(p.shape)
        z = (rng.standard_normal((len(p), len(g.sd_along))) * g.sd_along) @ g.basis
        z *= s / np.sqrt(np.mean(z**2, axis=1, keepdims=True))  # same RMS size as iso at this scale
        return p + z * g.std

    @torch.no_grad()
    def make_policies(self, elites: Mapping[str, Any], seed: int = 0) -> tuple[torch.Tensor, ...]:
        rng = np.random.default_rng([self.seed, seed, len(self.rebuilt)])
        params = elites["params"].cpu().numpy()
        out = self.perturb(params, rng).astype(np.float32)
        self.rebuilt.append(out)
        obs_mean, obs_var = elites["obs_mean"].float().cpu(), elites["obs_var"].float().cpu()
        self.normalisers.append((obs_mean.numpy(), obs_var.numpy()))
        return torch.from_numpy(out), obs_mean, obs_var


class Recorded:
    """A model's :class:`PolicySource`, keeping what it made (to measure its error like a perturbation's)."""

    def __init__(self, source: Any) -> None:
        self.source = source
        self.rebuilt: list[np.ndarray] = []
        self.normalisers: list[tuple[np.ndarray, np.ndarray]] = []

    def make_policies(self, elites: Mapping[str, Any], seed: int = 0) -> tuple[torch.Tensor, ...]:
        out = self.source.make_policies(elites, seed)
        self.rebuilt.append(out[0].detach().cpu().float().numpy())
        self.normalisers.append((out[1].detach().cpu().float().numpy(), out[2].detach().cpu().float().numpy()))
        return out


@torch.no_grad()
def action_errors(archive: Any, source: Perturbed | Recorded, num_states: int = 32, seed: int = 0) -> dict[str, float]:
    """``action_rel_error`` and ``action_rel_error_median`` of what ``source`` rebuilt (module docstring)."""
    from lightning_pdiff.models.vae.loss import policy_actions, sample_states

    spec = archive.spec
    rebuilt = torch.from_numpy(np.concatenate(source.rebuilt)).float()
    mean_hat = torch.from_numpy(np.concatenate([m for m, _ in source.normalisers])).float()
    var_hat = torch.from_numpy(np.concatenate([v for _, v in source.normalisers])).float()
    params = torch.as_tensor(np.asarray(archive.params), dtype=torch.float32)
    obs_mean = torch.as_tensor(np.asarray(archive.obs_mean), dtype=torch.float32)
    obs_var = torch.as_tensor(np.asarray(archive.obs_var), dtype=torch.float32)
    gen = torch.Generator().manual_seed(seed)
    states = sample_states(obs_mean, obs_var, num_states, gen)
    a = policy_actions(spec, params, obs_mean, obs_var, states)
    a_hat = policy_actions(spec, rebuilt, mean_hat, var_hat, states)
    err = (a_hat - a).square().flatten(1).sum(1)
    norm = a.square().flatten(1).sum(1).clamp_min(1e-12)
    return {"action_rel_error": float((err.sum() / norm.sum()).sqrt()),
            "action_rel_error_median": float((err / norm).sqrt().median())}


def _policies_only(source: Perturbed | Recorded, archive: Any, seed: int) -> None:
    """Have ``source`` rebuild the whole archive as ``reconstruction_report`` does (same batches), no rollouts."""
    from lightning_pdiff.evaluation.fidelity import source_policies

    source_policies(source, archive, seed)


def run_row(name: str, source: Any, archive: Any, geometry: ArchiveGeometry, settings: Any, seed: int,
            cache: Any) -> dict[str, Any]:
    from lightning_pdiff.evaluation.fidelity import reconstruction_report

    t0 = time.perf_counter()
    report, _ = reconstruction_report(source, archive, seeds=(seed,), settings=settings, show_progress=False,
                                      cache=cache)
    row = {"name": name, **{m: report[m] for m in METRICS}, "seconds": round(time.perf_counter() - t0, 1)}
    row.update(geometry.yardsticks(archive.params, np.concatenate(source.rebuilt)))
    row.update(action_errors(archive, source))
    stored = getattr(source.source, "stored_numbers", None) if isinstance(source, Recorded) else None
    if stored is not None:
        row["compression_ratio"] = len(archive) * archive.spec.num_params / stored(len(archive))
    return row


def main(argv: Sequence[str] | None = None) -> Path:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--archive", required=True)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--kinds", nargs="+", default=list(DEFAULT_SCALES), choices=list(DEFAULT_SCALES))
    p.add_argument("--scales", type=float, nargs="+", help="the same scales for every kind (default: per kind)")
    p.add_argument("--pca-components", type=int, default=64)
    p.add_argument("--checkpoint", nargs="*", default=[], help="VAE or LDM checkpoints to put on the same axes")
    p.add_argument("--pca-codes", type=int, nargs="*", default=[], metavar="K",
                   help="rows of PCA-K reconstructions (the linear compression frontier: each elite kept as K "
                        "numbers, the basis stored once), with their compression ratio")
    p.add_argument("--rollout-cache", default=None, help="folder (default: the rollout cache's own default)")
    p.add_argument("--out", required=True)
    p.add_argument("--fill-only", action="store_true",
                   help="only fill in yardsticks missing from the rows already in report.json (no rollouts)")
    ns = p.parse_args(argv)

    from lightning_pdiff.archive import load_archive
    from lightning_pdiff.archive.files import write_atomic
    from lightning_pdiff.evaluation.fidelity import RolloutSettings
    from lightning_pdiff.evaluation.rollout_cache import RolloutCache, default_cache_dir

    archive = load_archive(ns.archive)
    geometry = ArchiveGeometry(archive.params, ns.pca_components)
    settings = RolloutSettings(num_episodes=ns.episodes)
    cache = RolloutCache(ns.rollout_cache or default_cache_dir())
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    report_path = out / "report.json"
    done = json.loads(report_path.read_text())["rows"] if report_path.exists() else []
    have = {r["name"] for r in done}
    rows = list(done)

    # Models first, then the perturbations from the smallest scale up: a run cut short keeps the rows that matter.
    jobs: list[tuple[str, Any]] = [(f"model {c}", lambda c=c: Recorded(_model_source(c))) for c in ns.checkpoint]
    for k in sorted(ns.pca_codes):
        jobs.append((f"pca-code {k}", lambda k=k: Recorded(_pca_source(archive, k))))
    scales = sorted({(s, kind) for kind in ns.kinds for s in (ns.scales or DEFAULT_SCALES[kind])})
    for s, kind in scales:
        jobs.append((f"{kind} {s:g}", lambda kind=kind, s=s: Perturbed(kind, s, geometry, ns.seed)))
    def write_report() -> None:
        report = {"archive": str(ns.archive), "elites": len(archive), "episode_length": archive.env.episode_length,
                  "episodes": ns.episodes, "seed": ns.seed, "pca_components": ns.pca_components, "rows": rows}
        write_atomic(report_path, json.dumps(report, indent=1))

    makers = dict(jobs)
    for row in rows:  # yardsticks added since a row was computed
        if "action_rel_error" not in row and row["name"] in makers:
            source = makers[row["name"]]()
            _policies_only(source, archive, ns.seed)
            row.update(action_errors(archive, source))
            print(f"{row['name']:40s} action_rel_error {row['action_rel_error']:.4f} (filled in)", flush=True)
            write_report()
    for name, make in jobs:
        if name in have or ns.fill_only:
            continue
        row = run_row(name, make(), archive, geometry, settings, ns.seed, cache)
        rows.append(row)
        print(f"{name:40s} rms_error {row['rms_error']:.3f} slope {row['slope']:.3f} residual {row['residual']:.3f} "
              f"pca_share {row['pca_share']:.2f} | coverage_ratio {row['coverage_ratio']:.3f} qd_ratio "
              f"{row['qd_ratio']:.3f} reward_ratio {row['reward_ratio']:.3f} cell_hit_rate {row['cell_hit_rate']:.3f} "
              f"| noise floor {row['noise_floor_coverage_ratio']:.3f} ({row['seconds']} s)", flush=True)
        write_report()
    _plot(rows, archive, out / "tolerance.png")
    print(report_path)
    return report_path


def _pca_source(archive: Any, components: int) -> Any:
    """``pdiff evaluate baseline``'s PCA-k reconstruction (each elite's normaliser encoded too)."""
    from lightning_pdiff.evaluation.baselines import PCABaseline

    return PCABaseline(archive, components)


def _model_source(checkpoint: str) -> Any:
    """The policy source ``pdiff evaluate reconstruct`` uses for a checkpoint (an LDM samples with its defaults)."""
    from lightning_pdiff.models.loading import load_model

    return load_model(checkpoint).model


def _plot(rows: list[dict[str, Any]], archive: Any, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # Top: against the parameter error; bottom: against the action error (rows that have it).
    fig, grid = plt.subplots(2, 2, figsize=(11, 8))
    floors = {"coverage_ratio": np.mean([r["noise_floor_coverage_ratio"] for r in rows]),
              "qd_ratio": np.mean([r["noise_floor_qd_ratio"] for r in rows])}
    axes_of = [(ax, metric, x, label) for (x, label), line in zip(
        (("rms_error", "RMS parameter error (per-parameter std units)"),
         ("action_rel_error", "relative action error ||a_hat - a|| / ||a||")), grid)
        for ax, metric in zip(line, ("coverage_ratio", "qd_ratio"))]
    for ax, metric, x, xlabel in axes_of:
        have = [r for r in rows if x in r]
        for kind, marker in (("iso", "o-"), ("shrink", "s-"), ("pca", "^-")):
            pts = sorted((r[x], r[metric]) for r in have if r["name"].startswith(kind + " "))
            if pts:
                ax.plot(*zip(*pts), marker, label=kind)
        codes = sorted((int(r["name"].split()[1]), r[x], r[metric]) for r in have if r["name"].startswith("pca-code "))
        if codes:
            ax.plot([c[1] for c in codes], [c[2] for c in codes], "D--", color="purple", label="PCA-k codes")
            for k, xv, yv in codes:
                ax.annotate(f"k={k}", (xv, yv), fontsize=7, xytext=(4, -10), textcoords="offset points")
        for r in have:
            if r["name"].startswith("model "):
                ax.plot(r[x], r[metric], "k*", markersize=12)
                ckpt = Path(r["name"][6:])
                ax.annotate(f"{ckpt.parent.parent.name}/{ckpt.stem}", (r[x], r[metric]),
                            fontsize=7, xytext=(4, 4), textcoords="offset points")
        ax.axhline(floors[metric], color="grey", ls=":", label="noise floor")
        ax.axhline(0.9, color="red", ls="--", lw=0.8, label="0.9")
        ax.set_xscale("log")
        ticks = [0.01, 0.03, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0]
        lo, hi = ax.get_xlim()
        ax.set_xticks([t for t in ticks if lo <= t <= hi], [f"{t:g}" for t in ticks if lo <= t <= hi])
        ax.minorticks_off()
        ax.set_xlabel(xlabel)
        ax.set_ylabel(metric.replace("_", " "))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{Path(str(archive.metadata.get('name', ''))).name or archive.env.name}: {len(archive)} elites, "
                 f"T={archive.env.episode_length}", fontsize=10)
    fig.tight_layout()
    from lightning_pdiff.evaluation.plots import save_figure

    save_figure(fig, path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
