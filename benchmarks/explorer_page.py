"""How big the explorer page is and how long it takes to build, with screenshots of it in headless Chromium.

Runs ``pdiff explore`` on ``--archive`` (and ``--checkpoint``), then opens the page from ``file://`` in Debian's
headless Chromium (:mod:`lightning_pdiff.testing.browser`), clicks its first precomputed cell and saves two small
PNG screenshots into ``--figures``: the whole page after the click, and a crop of the replay. Prints one JSON line
with the command, the machine, the page's size and build time::

    python benchmarks/explorer_page.py --archive data/walker2d_cma_50x50_t1000.safetensors --out runs/explore \\
        --figures docs/figures
"""

from __future__ import annotations

import argparse
import io
import json
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def _small_png(png: bytes, path: Path, width: int | None = None, colours: int = 192) -> int:
    """Write ``png`` as a palette PNG (``width`` pixels wide if given); its size in bytes."""
    from PIL import Image

    img = Image.open(io.BytesIO(png)).convert("RGB")
    if width is not None and img.width > width:
        img = img.resize((width, round(img.height * width / img.width)), Image.LANCZOS)
    from lightning_pdiff.archive.files import write_atomic

    buf = io.BytesIO()
    img.quantize(colours, method=Image.Quantize.FASTOCTREE).save(buf, format="PNG", optimize=True)
    write_atomic(path, buf.getvalue())
    return len(buf.getvalue())


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--archive", required=True)
    parser.add_argument("--checkpoint")
    parser.add_argument("--out", required=True, help="the page's folder")
    parser.add_argument("--cells", type=int, default=50)
    parser.add_argument("--chunk-size", type=int, default=8)
    parser.add_argument("--figures", type=Path, help="write explorer.png and explorer_replay.png here")
    parser.add_argument("--name", default="explorer", help="file name stem of the screenshots")
    args = parser.parse_args(argv)

    from lightning_pdiff.cli.main import main as pdiff
    from lightning_pdiff.platform import cpu_info, package_versions

    command = ["explore", "--archive", args.archive, "--out", args.out, "--cells", str(args.cells),
               "--chunk-size", str(args.chunk_size), "--overwrite"]
    if args.checkpoint:
        command += ["--checkpoint", args.checkpoint]
    start = time.perf_counter()
    if pdiff(command) != 0:
        sys.exit(2)
    seconds = time.perf_counter() - start
    folder = Path(args.out)
    sizes = {p.relative_to(folder).as_posix(): p.stat().st_size for p in folder.rglob("*") if p.is_file()}
    images = [s for n, s in sizes.items() if n.endswith(".webp")]
    report: dict[str, Any] = {
        "command": "pdiff " + shlex.join(command),
        "machine": cpu_info()["model"], "packages": package_versions(("jax", "brax", "mujoco", "pillow")),
        "build_seconds": round(seconds, 1), "total_bytes": sum(sizes.values()), "page_bytes": sizes["index.html"],
        "images": len(images), "image_bytes_mean": round(sum(images) / max(1, len(images))),
    }
    if args.figures is not None:
        from lightning_pdiff.testing.browser import Browser, explorer_walkthrough

        with Browser(width=1000, height=560) as browser:
            seen = explorer_walkthrough(browser, folder / "index.html")
            report["browser_errors"] = browser.errors
        report["figures"] = {
            f"{args.name}.png": _small_png(seen["page"], args.figures / f"{args.name}.png", width=800),
            f"{args.name}_replay.png": _small_png(seen["second"], args.figures / f"{args.name}_replay.png"),
        }
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
