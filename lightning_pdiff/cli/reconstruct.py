"""``pdiff evaluate reconstruct`` and ``pdiff evaluate baseline``: placeholder, being written."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    sub.add_parser("reconstruct", help="rebuild the archive from generated policies (not written yet)")
    sub.add_parser("baseline", help="the same report for a PCA baseline (not written yet)")
