"""The documentation builds with ``mkdocs build --strict``: a broken link, a missing anchor, a page left out of the
nav or an API reference to a module that no longer exists fails the suite."""

from __future__ import annotations

import html
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
                           "-d", str(out)], cwd=out, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout + done.stderr
    return out


def _text(page: Path) -> str:
    return html.unescape(re.sub(r"<[^>]+>", "", page.read_text()))


def test_the_docs_build_strict_and_every_page_is_rendered(site):
    pages = {str(p.relative_to(ROOT / "docs").with_suffix("")) for p in (ROOT / "docs").rglob("*.md")}
    built = {str(p.parent.relative_to(site)) if p.parent != site else "index" for p in site.rglob("index.html")}
    expected = {"index" if p == "index" else p for p in pages}
    assert expected <= built, sorted(expected - built)


def test_the_cli_reference_is_every_commands_own_help(site):
    """The page is rendered from the parsers at build time, so it says what ``--help`` says."""
    from lightning_pdiff.cli.main import build_tool_parser

    text = _text(site / "reference" / "cli" / "index.html")
    assert "pdiff-cli-reference" not in text
    parser = build_tool_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, command in sub.choices.items():
        assert f"usage: pdiff {name}" in text, name
        for action in command._actions:
            for option in action.option_strings:
                assert option in text, (name, option)


def test_the_api_reference_renders_the_docstrings(site):
    from lightning_pdiff.evaluation import fidelity

    text = _text(site / "reference" / "api" / "index.html")
    first_line = fidelity.rollout_and_score.__doc__.strip().splitlines()[0].replace("`", "")
    assert " ".join(first_line.split()[:6]) in " ".join(text.split())
