"""mujoco-mjx's "Failed to import warp" lines (its optional GPU backend, which the project never uses) stay out of
every command's output."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("first", ["import_brax_envs", "quiet_mjx_import"])
def test_importing_brax_through_the_project_prints_no_warp_line(first):
    """Either import point first, then Brax's own modules (a replay imports ``brax.io`` before building an env)."""
    code = (
        f"from lightning_pdiff.envs import {first}\n"
        f"{first}()\n"
        "from brax.io import html\n"
        "import brax.envs, mujoco.mjx\n"
        "print('done')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert "done" in out.stdout
    assert "warp" not in out.stdout and "warp" not in out.stderr, out.stdout + out.stderr


def test_every_brax_import_in_the_package_goes_through_the_quiet_import():
    """A module that imports Brax itself, before an env is built, calls ``quiet_mjx_import`` first in that function;
    ``envs/locomotion.py`` is the import point."""
    offenders = []
    for path in sorted((ROOT / "lightning_pdiff").rglob("*.py")) + sorted((ROOT / "callbacks").rglob("*.py")):
        if path.name == "locomotion.py":
            continue
        text = path.read_text(encoding="utf-8")
        for m in re.finditer(r"^(\s*)(from brax\b|import brax\b)", text, flags=re.M):
            before = text[: m.start()]
            function_start = before.rfind("\ndef ")
            if function_start < 0 or ("quiet_mjx_import()" not in before[function_start:]
                                      and "import_brax_envs()" not in before[function_start:]
                                      and "make_env(" not in before[function_start:]):
                offenders.append(f"{path.relative_to(ROOT)}: {m.group(0).strip()}")
    assert not offenders, offenders
