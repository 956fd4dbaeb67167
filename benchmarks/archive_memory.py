"""Loading a large native archive does not copy it into RAM.

Writes a humanoid-sized archive (default 2,000 policies x 47,906 parameters, ~380 MB of float32), then in a fresh
process measures the private (anonymous) resident memory after loading it, after one pass of a PolicyDataModule over it, and after
np.load-style full reading, side by side. The last line printed is ``load_private_rss_over_file=<ratio>``.

    python benchmarks/archive_memory.py [--policies 2000]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

CHILD = r"""
import resource, sys, numpy as np
def rss_mb():
    with open("/proc/self/status") as f:
        for line in f:
            # Private (anonymous) memory: pages of a memory-mapped file are page cache, shared and reclaimable.
            if line.startswith("RssAnon"):
                return int(line.split()[1]) / 1024
from lightning_pdiff.archive import load_archive
from lightning_pdiff.data import PolicyDataModule
path, mode = sys.argv[1], sys.argv[2]
base = rss_mb()
if mode == "load":
    a = load_archive(path)
    print(f"{rss_mb() - base:.1f}")
elif mode == "loader":
    dm = PolicyDataModule(path, batch_size=64)
    dm.setup("fit")
    for batch in dm.train_dataloader():
        pass
    print(f"{rss_mb() - base:.1f}")
else:
    a = load_archive(path)
    full = np.array(a.params)
    print(f"{rss_mb() - base:.1f}")
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policies", type=int, default=2000)
    args = p.parse_args()
    from lightning_pdiff.archive import PolicySpec, save_archive
    from lightning_pdiff.testing.fixtures import make_archive

    spec = PolicySpec(227, 17)
    small = make_archive(64, spec, grid_dims=(50, 50), env="humanoid", backend="brax-v1", seed=0)  # PPGA's humanoid
    n = args.policies
    reps = -(-n // 64)
    big = small.select(np.tile(np.arange(64), reps)[:n])
    big.measures = np.random.default_rng(0).uniform(0, 1, (n, 2)).astype(np.float32)
    with tempfile.TemporaryDirectory() as d:
        path = save_archive(big, Path(d) / "big.safetensors")
        size_mb = path.stat().st_size / 2**20
        del big
        res = {}
        for mode in ("load", "loader", "copy"):
            out = subprocess.run([sys.executable, "-c", CHILD, str(path), mode], capture_output=True, text=True,
                                 check=True)
            res[mode] = float(out.stdout.strip().splitlines()[-1])
    print(f"archive: {n} policies x {spec.num_params} params, {size_mb:.0f} MB on disk")
    print(f"private RSS growth: load {res['load']:.0f} MB | one DataModule epoch {res['loader']:.0f} MB | "
          f"full in-memory copy {res['copy']:.0f} MB")
    print(f"load_private_rss_over_file={res['load'] / size_mb:.3f}")


if __name__ == "__main__":
    main()
