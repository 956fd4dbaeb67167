"""``pdiff``: one entry point for training (LightningCLI) and the archive/evaluation tools.

``pdiff fit|validate|test|predict ...`` goes to LightningCLI in subclass mode; every other first word
(``archive``, ...) is a plain argparse tool. Tool errors print one line naming the file and the problem.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from lightning_pdiff.archive import ArchiveError
from lightning_pdiff.platform import EnvBuildError

LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")


def build_tool_parser() -> argparse.ArgumentParser:
    from lightning_pdiff import __version__
    from lightning_pdiff.cli import archive, doctor, evaluate, quickstart, sample
    from lightning_pdiff.platform import package_versions

    parser = argparse.ArgumentParser(
        prog="pdiff",
        description="Distil QD archives into generative models. Training: pdiff fit --config conf/...",
    )
    versions = ", ".join(f"{k} {v or '-'}" for k, v in package_versions().items())
    parser.add_argument("--version", action="version", version=f"lightning_pdiff {__version__} ({versions})")
    sub = parser.add_subparsers(dest="command", required=True)
    doctor.register(sub)
    archive.register(sub)
    evaluate.register(sub)
    sample.register(sub)
    quickstart.register(sub)
    return parser


def run_tool(argv: Sequence[str]) -> int:
    parser = build_tool_parser()
    args = parser.parse_args(list(argv))
    try:
        return int(args.func(args) or 0)
    except (ArchiveError, FileExistsError, FileNotFoundError, ValueError, EnvBuildError) as e:
        print(f"pdiff: error: {e}", file=sys.stderr)
        return 2


def run_lightning(argv: Sequence[str] | None) -> int:
    """``None``: LightningCLI reads ``sys.argv`` itself (passing it too makes Lightning warn)."""
    from lightning_pdiff.cli.lightning import build_cli

    try:
        build_cli(None if argv is None else list(argv))
    except EnvBuildError as e:
        print(f"pdiff: error: {e}", file=sys.stderr)
        return 2
    return 0


def main(args: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if args is None else args)
    if argv and argv[0] in LIGHTNING_COMMANDS:
        code = run_lightning(None if args is None else argv)
        if args is None and code:
            sys.exit(code)
        return code
    code = run_tool(argv)
    if args is None:
        sys.exit(code)
    return code


if __name__ == "__main__":
    main()
