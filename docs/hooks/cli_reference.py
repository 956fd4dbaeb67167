"""MkDocs hook: renders every ``pdiff`` argparse command's ``--help`` into the CLI reference page at build time."""

from __future__ import annotations

import argparse
import os

MARKER = "<!-- pdiff-cli-reference -->"
WIDTH = "110"


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _sections(parser: argparse.ArgumentParser, words: list[str], depth: int) -> list[str]:
    title = "#" * depth + " `" + " ".join(words) + "`"
    out = [title, "", "```text", parser.format_help().rstrip(), "```", ""]
    for name, sub in _subcommands(parser).items():
        out += _sections(sub, [*words, name], depth + 1)
    return out


def render() -> str:
    """The Markdown of every command's help, the tool's own first, each subcommand a heading under its parent."""
    from lightning_pdiff.cli.main import build_tool_parser

    before = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = WIDTH  # argparse wraps to the terminal; the page gets one fixed width
    try:
        return "\n".join(_sections(build_tool_parser(), ["pdiff"], 2))
    finally:
        if before is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = before


def on_page_markdown(markdown: str, page, config, files) -> str:
    if MARKER not in markdown:
        return markdown
    return markdown.replace(MARKER, render())
