"""The distribution ships one import package (the callbacks inside it) and the console script."""

import importlib.metadata
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest


def test_distribution_declares_packages_and_script():
    dist = importlib.metadata.distribution("lightning-pdiff")
    scripts = {ep.name: ep.value for ep in dist.entry_points if ep.group == "console_scripts"}
    assert scripts["pdiff"] == "lightning_pdiff.cli.main:main"


ROOT = Path(__file__).resolve().parents[1]


def _run(code: str, cwd: Path, **env: str) -> subprocess.CompletedProcess:
    environ = {**os.environ, **env}
    return subprocess.run([sys.executable, "-W", "always::DeprecationWarning", "-c", code], cwd=cwd,
                          capture_output=True, text=True, check=True, env=environ)


def test_callbacks_import_under_the_package_outside_the_checkout(tmp_path):
    # Run from an unrelated directory so the checkout is not on sys.path by accident.
    code = ("import lightning_pdiff.callbacks as c, os; from lightning_pdiff.callbacks import RolloutEvaluation; "
            "print(c.__name__, os.path.basename(os.path.dirname(c.__file__)))")
    assert _run(code, tmp_path).stdout.split() == ["lightning_pdiff.callbacks", "callbacks"]


def test_the_old_name_is_an_alias_with_a_deprecation_warning(tmp_path):
    code = ("import lightning_pdiff, lightning_pdiff.callbacks.rollout as new, callbacks; "
            "from callbacks.rollout import elite_batch; "
            "print(callbacks.RolloutEvaluation is new.RolloutEvaluation, elite_batch is new.elite_batch)")
    done = _run(code, tmp_path)
    assert done.stdout.split() == ["True", "True"]  # one class, not the same file loaded twice
    assert "DeprecationWarning" in done.stderr and "lightning_pdiff.callbacks" in done.stderr
    # From the repository root the folder itself is found by its old name: the same alias.
    assert _run(code.replace("import lightning_pdiff, ", "import "), ROOT).stdout.split() == ["True", "True"]


def test_the_source_tree_maps_callbacks_without_an_install(tmp_path):
    """A checkout on PYTHONPATH without installing (as scripts/gpu_check.sh runs on the device)."""
    tree = tmp_path / "tree"
    for name in ("lightning_pdiff", "callbacks"):
        shutil.copytree(ROOT / name, tree / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tree)
    code = "import lightning_pdiff.callbacks as c; print(c.__file__)"
    out = _run(code, tmp_path, PYTHONPATH=str(tree)).stdout.strip()
    assert out == str(tree / "callbacks" / "__init__.py")


@pytest.mark.slow
def test_the_wheel_installs_callbacks_inside_the_package(tmp_path):
    """A non-editable build (in a copy, so the checkout gets no build/ folder): every package folder of the tree
    is in the wheel, the callbacks as lightning_pdiff/callbacks, and nothing at the top level but the package."""
    src = tmp_path / "src"
    for name in ("lightning_pdiff", "callbacks"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", str(src), "-w", str(tmp_path / "w")],
                   check=True, capture_output=True, cwd=tmp_path)
    (wheel,) = (tmp_path / "w").glob("*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    top = {n.split("/")[0] for n in names}
    assert top == {"lightning_pdiff", "lightning_pdiff-0.1.0.dist-info"}, top
    tree = {str(p.parent.relative_to(ROOT)) for p in (ROOT / "lightning_pdiff").rglob("__init__.py")}
    expected = {f"{d}/__init__.py" for d in tree} | {"lightning_pdiff/callbacks/__init__.py",
                                                      "lightning_pdiff/callbacks/rollout.py"}
    assert expected <= names, sorted(expected - names)
    site = tmp_path / "site"
    subprocess.run([*pip, "install", "--no-deps", "--target", str(site), str(wheel)], check=True,
                   capture_output=True, cwd=tmp_path)
    code = "import lightning_pdiff.callbacks as c; from lightning_pdiff.callbacks import RolloutEvaluation; print(c.__file__)"
    out = _run(code, tmp_path, PYTHONPATH=str(site)).stdout.strip()
    assert out == str(site / "lightning_pdiff" / "callbacks" / "__init__.py")


def test_jax_does_not_preallocate_the_gpu_whatever_is_imported_first(tmp_path):
    code = ("import lightning_pdiff.envs, os, jax; "
            "print(os.environ['XLA_PYTHON_CLIENT_PREALLOCATE'])")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True,
                         env={k: v for k, v in __import__("os").environ.items() if k != "XLA_PYTHON_CLIENT_PREALLOCATE"})
    assert out.stdout.strip().splitlines()[-1] == "false"


def test_the_tree_is_lint_clean():
    """ruff (pyflakes, pycodestyle, import order, pyupgrade, bugbear; pyproject [tool.ruff]) finds nothing."""
    import shutil
    from pathlib import Path

    ruff = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    if ruff is None:
        raise AssertionError("ruff is not installed: `bash scripts/setup.sh` installs it (requirements.lock)")
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([ruff, "check", "--no-cache", str(root)], capture_output=True, text=True, cwd=root)
    assert done.returncode == 0, done.stdout + done.stderr


#: What a clone may weigh (issue 25): every user downloads it, and a remote GPU run copies it (64 MiB at most).
TRACKED_TREE_LIMIT_BYTES = 60_000_000


def test_the_tracked_tree_stays_under_60_mb():
    """The files git tracks (a clone's working tree) stay under the limit; the biggest are named if it fails."""
    root = Path(__file__).resolve().parents[1]
    git = shutil.which("git")
    if git is None or not (root / ".git").exists():
        pytest.skip("not a git checkout")
    listed = subprocess.run([git, "ls-files", "-z"], capture_output=True, cwd=root, check=True).stdout
    sizes = {}
    for name in listed.decode().split("\0"):
        if name and (root / name).is_file():  # a tracked file deleted in the working tree weighs nothing
            sizes[name] = (root / name).stat().st_size
    total = sum(sizes.values())
    biggest = sorted(sizes.items(), key=lambda kv: -kv[1])[:5]
    assert total <= TRACKED_TREE_LIMIT_BYTES, (
        f"the tracked tree is {total / 1e6:.1f} MB, over {TRACKED_TREE_LIMIT_BYTES / 1e6:.0f} MB; biggest: "
        + ", ".join(f"{n} {s / 1e6:.1f} MB" for n, s in biggest)
    )
