"""The tracked tree speaks of the project, not of how it was made, and stays small enough to clone and copy."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Words of a work diary, which mean nothing to a reader of the project (each written so that it does not match
#: its own definition here).
DIARY = re.compile(r"stop [0-9]|(?:this|another|previous)\s+session", re.IGNORECASE)
#: What a clone may weigh: every user downloads it, and a remote GPU run copies it. data/ holds most of it.
TRACKED_TREE_LIMIT_BYTES = 50_000_000


def _tracked() -> list[Path]:
    git = shutil.which("git")
    if git is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    listed = subprocess.run([git, "ls-files", "-z"], capture_output=True, cwd=ROOT, check=True).stdout.decode()
    return [ROOT / name for name in listed.split("\0") if name and (ROOT / name).is_file()]


def test_no_tracked_file_reads_like_a_work_diary():
    found = []
    for path in _tracked():
        data = path.read_bytes()
        if b"\0" in data[:8192]:  # binary: archives, figures
            continue
        for number, line in enumerate(data.decode("utf-8", errors="replace").splitlines(), 1):
            if DIARY.search(line):
                found.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()[:120]}")
    assert not found, "diary words in the tracked tree:\n" + "\n".join(found)


def test_the_diary_pattern_catches_what_it_is_for():
    # Each sample is split in two literals, so that this file's own text does not match.
    for line in ("measured in Stop " "34", "this " "session's wall times", "another  " "session's clone", "Previous " "session"):
        assert DIARY.search(line), line
    for line in ("scope='session'", "a test session's folder", "stop 'the run'"):
        assert not DIARY.search(line), line


def test_the_tracked_tree_stays_under_50_mb():
    """``git ls-files -z | xargs -0 du -cb``, in Python; the biggest files are named if it fails."""
    sizes = {str(p.relative_to(ROOT)): p.stat().st_size for p in _tracked()}
    total = sum(sizes.values())
    biggest = sorted(sizes.items(), key=lambda kv: -kv[1])[:5]
    assert total <= TRACKED_TREE_LIMIT_BYTES, (
        f"the tracked tree is {total / 1e6:.1f} MB, over {TRACKED_TREE_LIMIT_BYTES / 1e6:.0f} MB; biggest: "
        + ", ".join(f"{n} {s / 1e6:.1f} MB" for n, s in biggest))


def test_the_figures_the_docs_show_are_page_sized():
    """A figure on a docs page needs tens of kB, not the hundreds a full-resolution plot takes."""
    figures = sorted((ROOT / "docs").rglob("*.png"))
    assert figures
    heavy = [f"{p.relative_to(ROOT)} {p.stat().st_size / 1e3:.0f} kB" for p in figures if p.stat().st_size > 80_000]
    assert not heavy, heavy
    assert not list((ROOT / "reports").rglob("*.png")), "figures live in docs/figures, reports hold the numbers"
