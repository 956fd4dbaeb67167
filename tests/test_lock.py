"""requirements.lock (the tested set that scripts/setup.sh installs) agrees with pyproject.toml and is complete.

setup.sh installs the lock with ``--no-deps``, so a package missing from it, or a locked version outside a
pyproject range, would only show up on a fresh machine. These tests catch both here.
"""

from __future__ import annotations

from importlib import metadata
from pathlib import Path

import pytest
import tomllib
from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.version import Version

from lightning_pdiff.cli.doctor import LOCK, locked_versions, normalise

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def locked() -> dict[str, str]:
    versions = locked_versions(LOCK)
    assert versions, f"{LOCK} is missing or has no name==version lines"
    return versions


def _pyproject_requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    extras = project["optional-dependencies"]
    return reqs + [Requirement(r) for name in ("test", "docs") for r in extras[name]]


def _applies(req: Requirement, extras: tuple[str, ...] = ("",)) -> bool:
    if req.marker is None:
        return True
    return any(req.marker.evaluate({**default_environment(), "extra": e}) for e in extras)


def test_every_pyproject_dependency_is_locked_inside_its_range(locked):
    outside = []
    for req in _pyproject_requirements():
        if not _applies(req):
            continue
        version = locked.get(normalise(req.name))
        if version is None:
            outside.append(f"{req.name}: not in the lock")
        elif not req.specifier.contains(Version(version), prereleases=True):
            outside.append(f"{req.name}=={version} is outside pyproject's {req.specifier}")
    assert not outside, "requirements.lock and pyproject.toml disagree: " + "; ".join(outside)


def test_the_lock_is_complete(locked):
    """Every requirement of every locked package is locked too, at a version it accepts (what ``--no-deps``
    relies on). Read from the installed metadata, which is the lock's when setup.sh made the venv."""
    problems = []
    for name, version in locked.items():
        try:
            dist = metadata.distribution(name)
        except metadata.PackageNotFoundError:
            problems.append(f"{name}=={version} is locked but not installed (run bash scripts/setup.sh)")
            continue
        for line in dist.requires or []:
            req = Requirement(line)
            if not _applies(req):
                continue
            have = locked.get(normalise(req.name))
            if have is None:
                problems.append(f"{name} needs {req}, which is not locked")
            elif not req.specifier.contains(Version(have), prereleases=True):
                problems.append(f"{name} needs {req}, but the lock has {have}")
    assert not problems, "; ".join(problems[:10])


def test_the_lock_is_the_cpu_set_and_known_breakage_is_excluded(locked):
    assert locked["torch"].endswith("+cpu"), "the lock must hold torch's CPU wheel, not a CUDA build"
    assert not [n for n in locked if n.startswith("nvidia-")], "CUDA libraries in a CPU lock"
    # mujoco 4.1 breaks brax 0.14.2's spring pipeline (MjModel.geom_solmix is gone): pyproject must refuse it.
    reqs = {normalise(r.name): r for r in _pyproject_requirements()}
    assert not reqs["mujoco"].specifier.contains("4.1.0")
    assert not reqs["mujoco-mjx"].specifier.contains("4.1.0")


def test_setup_and_ci_install_through_the_lock():
    setup = (ROOT / "scripts" / "setup.sh").read_text()
    assert "LOCK=requirements.lock" in setup and setup.count("--no-deps") >= 4 and "-r \"$LOCK\"" in setup
    ci = (ROOT / ".ci" / "run").read_text()
    assert "bash scripts/setup.sh" in ci and ".venv/bin/python -m pytest -q" in ci
