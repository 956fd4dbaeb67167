"""``pdiff evaluate compose``: placeholder, being written."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    sub.add_parser("compose", help="sequential behaviour composition (not written yet)")
