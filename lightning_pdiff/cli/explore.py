"""``pdiff explore``: an offline page of an archive's heatmap and its policies' replays
(:mod:`lightning_pdiff.explore`)::

    pdiff explore --archive data/walker2d_cma_50x50_t1000.safetensors --out runs/explore
    pdiff explore --archive A --checkpoint runs/walker2d_1000/ldm/checkpoints/last.ckpt --out runs/explore --serve

Open ``DIR/index.html`` in a browser (from ``file://``: it needs no network). ``--serve`` then serves it on
localhost, where a click on a cell without a precomputed replay rolls it out, and, with an LDM, a click on an empty
cell samples a policy for it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lightning_pdiff.cli import interrupt
from lightning_pdiff.cli.options import (
    add_env_mismatch_option,
    add_read_options,
    add_sampling_options,
    check_sampling,
    read,
)


def cmd_explore(args: argparse.Namespace) -> int:
    from lightning_pdiff.archive.files import check_destination
    from lightning_pdiff.envs import check_archive_fits, check_backend, get_env_spec
    from lightning_pdiff.explore import PAGE, Explorer, build_explorer, serve

    check_sampling(args.num_steps, args.seed)
    if args.cells < 0:
        raise ValueError(f"--cells must be 0 or more, got {args.cells}")
    if args.chunk_size < 1:
        raise ValueError(f"--chunk-size must be at least 1, got {args.chunk_size}")
    if not 0 <= args.port < 65536:
        raise ValueError(f"--port must lie in [0, 65536), got {args.port}")
    out = Path(args.out)
    check_destination(out / PAGE, args.overwrite)
    archive = read(args, args.archive)
    if archive.env is None:
        raise ValueError(f"{args.archive}: does not record its env (pass --env)")
    env = {"name": archive.env.name, "backend": archive.env.backend, "episode_length": archive.env.episode_length}
    check_backend(env["backend"])
    check_archive_fits(archive, get_env_spec(env["name"]))
    loaded = None
    if args.checkpoint is not None:
        from lightning_pdiff.models.loading import check_env, load_generator

        loaded = load_generator(args.checkpoint)
        if loaded.model.policy_spec != archive.spec:
            raise ValueError(f"{args.archive}: its policies ({archive.spec.describe()}) differ from the model's "
                             f"({loaded.model.policy_spec.describe()}) in {args.checkpoint}")
        check_env(loaded, env["name"], args.archive, args.allow_env_mismatch)
    sampling = {k: getattr(args, k) for k in ("guidance_scale", "num_steps", "sampler")}
    explorer = Explorer(archive, env, loaded, seed=args.seed, chunk_size=args.chunk_size, sampling=sampling)
    built = build_explorer(explorer, out, cells=args.cells, overwrite=args.overwrite)
    interrupt.current().keep(f"the page {built.path}")
    print(f"wrote {built.path}: {len(archive):,} elites, {built.cells} cells with precomputed replays "
          f"({built.replays} images), {built.total_bytes / 1024:.0f} KiB in all, built in {built.seconds:.1f} s; "
          f"open it in a browser (no network needed)")
    if args.serve:
        def ready(address: tuple[str, int]) -> None:
            print(f"serving {out} at http://{address[0]}:{address[1]}/{PAGE} (Ctrl-C stops)", flush=True)

        interrupt.current().go_on("open the page, or run the same command with --serve again")
        serve(explorer, out, args.port, ready=ready)
    sys.stdout.flush()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("explore", help="write an offline page of an archive's heatmap and its policies' replays")
    p.add_argument("--archive", required=True, help="the archive to show")
    p.add_argument("--checkpoint", help="a measure-conditioned LDM: its policy for each precomputed cell is shown "
                   "beside the elite, and the cells its policies land in are marked")
    p.add_argument("--out", required=True, help="folder to write (index.html, replays/)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing page in --out")
    p.add_argument("--cells", type=int, default=50,
                   help="CVT regions whose best elites get precomputed replays (default 50; 0: none)")
    p.add_argument("--seed", type=int, default=0, help="the replays' reset seed and the LDM's sampling seed")
    p.add_argument("--chunk-size", type=int, default=8, help="policies per compiled rollout call (default 8)")
    p.add_argument("--serve", action="store_true",
                   help="then serve the page on localhost: a click on any cell rolls it out, and with an LDM a "
                   "click on an empty cell samples a policy for its measures")
    p.add_argument("--port", type=int, default=8765, help="with --serve: the port (default 8765; 0: any free one)")
    add_sampling_options(p)
    add_read_options(p)
    add_env_mismatch_option(p)
    p.set_defaults(func=cmd_explore)
