"""``pdiff``: one entry point for training (LightningCLI) and the archive/evaluation tools.

``pdiff fit|validate|test|predict ...`` goes to LightningCLI in subclass mode; every other first word
(``archive``, ...) is a plain argparse tool. Tool errors print one line naming the file and the problem.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from lightning_pdiff.archive import ArchiveError

LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")


def build_tool_parser() -> argparse.ArgumentParser:
    from lightning_pdiff.cli import archive, evaluate, quickstart, sample

    parser = argparse.ArgumentParser(
        prog="pdiff",
        description="Distil QD archives into generative models. Training: pdiff fit --config conf/...",
    )
    sub = parser.add_subparsers(dest="command", required=True)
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
    except (ArchiveError, FileExistsError, FileNotFoundError, ValueError) as e:
        print(f"pdiff: error: {e}", file=sys.stderr)
        return 2


def run_lightning(argv: Sequence[str] | None) -> None:
    """``None``: LightningCLI reads ``sys.argv`` itself (passing it too makes Lightning warn)."""
    from lightning_pdiff.cli.lightning import build_cli

    build_cli(None if argv is None else list(argv))


def main(args: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if args is None else args)
    if argv and argv[0] in LIGHTNING_COMMANDS:
        run_lightning(None if args is None else argv)
        return 0
    code = run_tool(argv)
    if args is None:
        sys.exit(code)
    return code


if __name__ == "__main__":
    main()
