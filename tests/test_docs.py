"""The documentation builds with ``mkdocs build --strict``: a broken link, a missing anchor, a page left out of the
nav or an API reference to a module that no longer exists fails the suite."""

from __future__ import annotations

import html
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _build(out: Path) -> None:
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
                           "-d", str(out)], cwd=out, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout + done.stderr


def _text(page: Path) -> str:
    return html.unescape(re.sub(r"<[^>]+>", "", page.read_text()))


def _every_page_is_rendered(site: Path) -> None:
    pages = {str(p.relative_to(ROOT / "docs").with_suffix("")) for p in (ROOT / "docs").rglob("*.md")}
    built = {str(p.parent.relative_to(site)) if p.parent != site else "index" for p in site.rglob("index.html")}
    assert pages <= built, sorted(pages - built)


def _the_cli_reference_is_every_commands_own_help(site: Path) -> None:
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


def _the_api_reference_renders_the_docstrings(site: Path) -> None:
    from lightning_pdiff.evaluation import fidelity

    text = _text(site / "reference" / "api" / "index.html")
    first_line = fidelity.rollout_and_score.__doc__.strip().splitlines()[0].replace("`", "")
    assert " ".join(first_line.split()[:6]) in " ".join(text.split())


def test_the_docs_build_strict_with_the_cli_and_api_references_generated(tmp_path):
    """One build (it takes a while), then what a reader of the site relies on."""
    _build(tmp_path)
    _every_page_is_rendered(tmp_path)
    _the_cli_reference_is_every_commands_own_help(tmp_path)
    _the_api_reference_renders_the_docstrings(tmp_path)


def _anchors(page: Path) -> set[str]:
    """The ids MkDocs' toc gives a page's headings (lower case, punctuation dropped, spaces as dashes)."""
    headings = re.findall(r"^#+ (.+)$", page.read_text(), flags=re.MULTILINE)
    return {re.sub(r"[\s]+", "-", re.sub(r"[^\w\s-]", "", h.strip().lower())) for h in headings}


def test_every_link_of_the_readme_leads_to_a_page_and_heading_that_exist():
    """The README is read on the forge, outside the docs build: its links into docs/ are checked here."""
    links = re.findall(r"\]\(([^)#\s]+)(?:#([^)\s]+))?\)", (ROOT / "README.md").read_text())
    assert links
    for target, anchor in links:
        if "://" in target:
            continue
        page = ROOT / target
        assert page.is_file(), target
        if anchor:
            assert anchor in _anchors(page), (target, anchor)
