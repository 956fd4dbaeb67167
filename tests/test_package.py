"""The distribution ships both import packages and the console script."""

import importlib.metadata
import subprocess
import sys


def test_distribution_declares_packages_and_script():
    dist = importlib.metadata.distribution("lightning-pdiff")
    scripts = {ep.name: ep.value for ep in dist.entry_points if ep.group == "console_scripts"}
    assert scripts["pdiff"] == "lightning_pdiff.cli.main:main"


def test_callbacks_import_outside_the_checkout(tmp_path):
    # Run from an unrelated directory so the checkout is not on sys.path by accident.
    code = "import callbacks, lightning_pdiff, os; print(os.path.dirname(callbacks.__file__))"
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    assert "callbacks" in out.stdout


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
