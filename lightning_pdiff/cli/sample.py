"""``pdiff sample``: placeholder, being written."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    sub.add_parser("sample", help="generate one policy and write it as a standalone file (not written yet)")
