"""How compressible is an archive? The principal-component spectrum of its elites, and what each rank costs in actions.

A model that compresses an archive keeps what the elites share and loses what each one carries alone. This
benchmark measures how much of an archive is shared. Per archive it computes:

- the spectrum of the elites' parameters, each parameter in units of its std over the archive (``z``), from the
  N x N Gram matrix: the share of variance in the top k components, for k = 1, 2, 4, ... N-1;
- the **tail against pure noise**. If every elite carried its own independent noise on top of a shared
  low-rank part, the eigenvalues past the shared part would spread like those of a noise matrix: for N x P
  independent noise, from ``(1 - sqrt(N/P))^2`` to ``(1 + sqrt(N/P))^2`` times the mean (Marchenko-Pastur), a
  narrow band when N << P. The benchmark draws that reference: a Gaussian matrix of the tail's shape
  (N - k0 elites) with each column's variance equal to what the top k0 components leave of that parameter
  (standardising makes the noise uneven across parameters, which widens the band). It prints the reference's
  largest-to-smallest eigenvalue ratio beside the archive's ratio of eigenvalue k0 + 1 to eigenvalue N - 1, where
  k0 is where the shared part is taken to end (``--tail-from``). Close ratios say the tail is noise, and a
  compressing model cannot keep noise;
- the action error of PCA-k reconstructions (``benchmarks/archive_tolerance.py``'s ``action_rel_error``: each
  elite's mean actions on 32 states from its own normaliser), which says how many components a policy needs to
  act like itself.

Written: ``spectrum.json`` and ``spectrum.png`` (cumulative variance and PCA-k action error per archive)::

    python benchmarks/archive_spectrum.py data/walker2d_cma_50x50_t1000.safetensors \\
        data/walker2d_me_25x25.safetensors --out reports/tolerance/spectrum
"""

from __future__ import annotations

import argparse
import importlib.util
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

RANKS = (16, 64, 128, 256, 512, 768, 1024)


def _tolerance_module() -> Any:
    path = Path(__file__).with_name("archive_tolerance.py")
    spec = importlib.util.spec_from_file_location("archive_tolerance", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def spectrum(params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(eigenvalues (descending, summing to 1), eigenvectors (N, N), z (N, P))`` of the standardised elites."""
    p = np.asarray(params, np.float64)
    z = (p - p.mean(0)) / np.maximum(p.std(0), 1e-8)
    val, vec = np.linalg.eigh(z @ z.T)
    order = np.argsort(val)[::-1]
    val = np.clip(val[order], 0.0, None)
    return val / val.sum(), vec[:, order], z


def noise_reference_ratio(column_std: np.ndarray, rows: int, seed: int = 0) -> float:
    """Largest over smallest nonzero eigenvalue of a centred ``rows x len(column_std)`` Gaussian matrix whose
    column ``j`` has standard deviation ``column_std[j]``: the spread that independent noise alone gives."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((rows, len(column_std))) * column_std
    x -= x.mean(0)
    val = np.sort(np.linalg.eigvalsh(x @ x.T))[::-1][: rows - 1]
    return float(val[0] / max(val[-1], 1e-300))


def tail_ratios(ev: np.ndarray, vec: np.ndarray, z: np.ndarray, k0: int) -> tuple[float, float]:
    """``(archive's eigenvalue k0+1 over its last nonzero one, the same ratio for the noise reference)``."""
    n = len(z)
    u = vec[:, :k0]
    residual = z - u @ (u.T @ z)
    measured = float(ev[k0] / max(ev[n - 2], 1e-300))
    return measured, noise_reference_ratio(residual.std(0), n - k0)


def analyse(path: str, tail_from: int, ranks: Sequence[int]) -> dict[str, Any]:
    from lightning_pdiff.archive import load_archive

    tol = _tolerance_module()
    archive = load_archive(path)
    n, p = archive.params.shape
    ev, vec, z = spectrum(archive.params)
    std = np.maximum(np.asarray(archive.params, np.float64).std(0), 1e-8)
    mean = np.asarray(archive.params, np.float64).mean(0)
    last = n - 1  # centring leaves N - 1 nonzero components
    k0 = min(tail_from, last - 2)
    measured, noise = tail_ratios(ev, vec, z, k0)
    out: dict[str, Any] = {
        "archive": path, "elites": n, "parameters": p,
        "episode_length": archive.env.episode_length if archive.env else None,
        "cumulative_variance": {str(k): float(ev[:k].sum()) for k in sorted({1, 2, 4, 8, *ranks, last}) if k <= last},
        "tail_from": k0,
        "tail_ratio": measured,
        "noise_ratio": noise,
        "tail_share": float(ev[k0:].sum()),
        "pca_action_error": {},
    }
    normalisers = [(np.asarray(archive.obs_mean), np.asarray(archive.obs_var))]
    for k in [k for k in ranks if k < last] + [last]:
        u = vec[:, :k]
        rebuilt = mean + (u @ (u.T @ z)) * std
        src = tol.Recorded(None)
        src.rebuilt, src.normalisers = [rebuilt.astype(np.float32)], normalisers
        out["pca_action_error"][str(k)] = tol.action_errors(archive, src)["action_rel_error"]
    return out


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("archives", nargs="+")
    ap.add_argument("--tail-from", type=int, default=128, help="where the shared part is taken to end (k0)")
    ap.add_argument("--ranks", type=int, nargs="+", default=list(RANKS))
    ap.add_argument("--out", required=True)
    ns = ap.parse_args(argv)
    results = []
    for path in ns.archives:
        r = analyse(path, ns.tail_from, ns.ranks)
        results.append(r)
        cum = " ".join(f"{k}:{v:.3f}" for k, v in r["cumulative_variance"].items())
        act = " ".join(f"{k}:{v:.3f}" for k, v in r["pca_action_error"].items())
        print(f"{path}: {r['elites']} elites x {r['parameters']} parameters")
        print(f"  variance in the top k components   {cum}")
        print(f"  PCA-k action_rel_error             {act}")
        print(f"  tail: {r['tail_share']:.3f} of the variance past component {r['tail_from']}; eigenvalue ratio "
              f"{r['tail_ratio']:.2f} over it, against {r['noise_ratio']:.2f} for independent noise of that shape", flush=True)
    from lightning_pdiff.archive.files import write_atomic

    out = Path(ns.out)
    write_atomic(out / "spectrum.json", json.dumps(results, indent=1))
    _plot(results, out / "spectrum.png")
    return results


def _plot(results: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for r in results:
        label = f"{Path(r['archive']).stem} (N={r['elites']})"
        left = [(int(k), 1 - v) for k, v in r["cumulative_variance"].items() if 1 - v > 1e-9]
        a.plot(*zip(*left), "o-", label=label)
        kk = [int(k) for k in r["pca_action_error"]]
        b.plot(kk, list(r["pca_action_error"].values()), "o-", label=label)
    a.set_xscale("log")
    a.set_yscale("log")
    a.set_xlabel("principal components kept (k)")
    a.set_ylabel("variance left out (std units)")
    b.set_xlabel("principal components kept (k)")
    b.set_ylabel("PCA-k relative action error")
    b.axhline(0.03, color="red", ls="--", lw=0.8, label="0.03 (iso noise that keeps ~0.9 coverage)")
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    from lightning_pdiff.evaluation.plots import save_figure

    save_figure(fig, path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
