"""The caches only save time, so none of them stops a run: a damaged rollout-cache entry is a miss (named in a
warning) and is rewritten; a rollout cache or JAX compile cache that cannot be written is skipped with one
warning that says how to choose another; ``pdiff doctor`` reports both; ``PDIFF_JAX_CACHE`` naming a regular file
is refused in one line.

Tests run as root, where a chmod does not stop writes: an unwritable folder is a path through a regular file, or
a write that fails with EROFS (a read-only file system).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from lightning_pdiff.evaluation.rollout_cache import RolloutCache

REPO = Path(__file__).resolve().parents[1]
ENTRY = {"returns": np.arange(40, dtype=np.float32), "measures": np.linspace(0, 1, 20).reshape(10, 2)}


def _same(entry: dict | None) -> bool:
    return entry is not None and set(entry) == set(ENTRY) and all(np.array_equal(entry[k], ENTRY[k]) for k in ENTRY)


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


def _read_only(monkeypatch) -> None:
    """From now on every new file (the atomic writer's temporary, a write check's probe) fails as on a read-only
    mount."""

    def mkstemp(*args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)


# ------------------------------------------------------------------------------------------ damaged entries
def _truncate(data: bytes) -> bytes:
    return data[: len(data) // 2]


def _flip(where):
    """Flip the byte at ``where(data)`` (an offset, or a function of the file's bytes)."""
    def damage(data: bytes) -> bytes:
        b = bytearray(data)
        b[where(data) if callable(where) else where] ^= 0xFF
        return bytes(b)
    return damage


# What each damage makes np.load raise: a flipped byte in a stored array (its CRC no longer matches) BadZipFile,
# one in the zip directory's compression-method field NotImplementedError, in the leading "PK" ValueError (not a
# zip, nor an .npy), a truncated file BadZipFile, an empty one EOFError.
DAMAGES = {
    "flipped array byte": _flip(lambda data: data.index(b"\x93NUMPY") + 150),
    "flipped method byte": _flip(lambda data: data.index(b"PK\x01\x02") + 10),
    "flipped magic byte": _flip(0),
    "truncated": _truncate,
    "empty": lambda data: b"",
}


@pytest.mark.parametrize("damage", DAMAGES)
def test_a_damaged_entry_is_a_miss_named_in_a_warning_and_is_rewritten(tmp_path, caplog, damage):
    cache = RolloutCache(tmp_path / "rollouts")
    path = cache.put("k", ENTRY)
    assert _same(cache.get("k"))
    path.write_bytes(DAMAGES[damage](path.read_bytes()))
    caplog.set_level(logging.WARNING)
    later = RolloutCache(tmp_path / "rollouts")  # the next run
    assert later.get("k") is None and later.hits == 0
    [message] = _warnings(caplog)
    assert str(path) in message and "rewriting it" in message
    later.put("k", ENTRY)
    assert _same(RolloutCache(tmp_path / "rollouts").get("k"))


def test_every_single_flipped_byte_reads_as_the_entry_or_as_a_miss(tmp_path, caplog):
    """No flipped byte anywhere in an entry raises: get returns the entry unchanged, a miss, or (a flip in the
    zip directory that drops a member) fewer arrays, which the callers treat as a miss."""
    cache = RolloutCache(tmp_path)
    path = cache.put("k", ENTRY)
    good = path.read_bytes()
    caplog.set_level(logging.ERROR)  # hundreds of warnings, one per miss
    outcomes = set()
    for i in range(len(good)):
        path.write_bytes(_flip(i)(good))
        entry = cache.get("k")
        if entry is None:
            outcomes.add("miss")
        elif _same(entry):
            outcomes.add("same")
        else:
            assert set(entry) < set(ENTRY) and all(np.array_equal(entry[k], ENTRY[k]) for k in entry)
            outcomes.add("fewer arrays")
    assert "miss" in outcomes


# ------------------------------------------------------------------------------------------ unwritable cache
def test_a_cache_under_a_regular_file_is_reported_once_and_the_run_goes_on(tmp_path, caplog):
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("x")
    caplog.set_level(logging.WARNING)
    cache = RolloutCache(blocker / "rollouts")
    assert cache.put("a", ENTRY) is None and cache.put("b", ENTRY) is None
    assert cache.get("a") is None and cache.writes == 0
    [message] = _warnings(caplog)  # once, when the cache is made, before any rollout
    assert str(blocker / "rollouts") in message and "--rollout-cache" in message and "--no-rollout-cache" in message


def test_a_read_only_cache_still_serves_its_entries_and_stores_nothing(tmp_path, caplog, monkeypatch):
    folder = tmp_path / "rollouts"
    RolloutCache(folder).put("a", ENTRY)
    _read_only(monkeypatch)
    caplog.set_level(logging.WARNING)
    cache = RolloutCache(folder)
    assert _same(cache.get("a")) and cache.hits == 1
    assert cache.put("b", ENTRY) is None
    [message] = _warnings(caplog)
    assert str(folder) in message and "Read-only file system" in message


def test_a_write_that_fails_after_the_check_warns_once_and_keeps_the_rollouts(tmp_path, caplog, monkeypatch):
    """The folder passed the check, then the file system turns read-only: the finished pass is returned anyway
    (:func:`cached_rollouts`), with one warning naming the folder and the error, however many passes follow."""
    from lightning_pdiff.evaluation import fidelity

    cache = RolloutCache(tmp_path / "rollouts")
    assert cache.write_error is None
    _read_only(monkeypatch)
    done = fidelity.Rollouts(**{f.name: np.full(3, i, dtype=np.float32)
                                for i, f in enumerate(fidelity.dataclasses.fields(fidelity.Rollouts))})
    passes = []

    def rollout(evaluator, *policies_and_seed):
        passes.append(policies_and_seed[-1])
        return done

    monkeypatch.setattr(fidelity, "evaluate_policies", rollout)
    monkeypatch.setattr(fidelity, "rollout_key", lambda evaluator, policies, seed: f"key{seed}")
    caplog.set_level(logging.WARNING)
    for seed in (0, 1, 2):
        assert fidelity.cached_rollouts(cache, None, (None, None, None), seed) is done
    assert passes == [0, 1, 2] and cache.writes == 0
    [message] = _warnings(caplog)
    assert str(tmp_path / "rollouts") in message and "Read-only file system" in message


# ------------------------------------------------------------------------------------------ JAX compile cache
def test_the_compile_cache_folder_comes_from_the_environment(tmp_path, monkeypatch):
    from lightning_pdiff.evaluation import compile_cache as cc

    monkeypatch.delenv(cc.CACHE_ENV_VAR, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cc.chosen_cache_dir() == tmp_path / "xdg" / "lightning_pdiff" / "jax"
    monkeypatch.setenv(cc.CACHE_ENV_VAR, "0")
    assert cc.chosen_cache_dir() is None
    monkeypatch.setenv(cc.CACHE_ENV_VAR, str(tmp_path / "mine"))
    assert cc.chosen_cache_dir() == tmp_path / "mine"
    (tmp_path / "file").write_text("x")
    monkeypatch.setenv(cc.CACHE_ENV_VAR, str(tmp_path / "file"))
    with pytest.raises(ValueError, match=f"^PDIFF_JAX_CACHE={tmp_path / 'file'}: a file, not a folder"):
        cc.chosen_cache_dir()


def test_setup_compilation_cache_skips_an_unusable_folder_with_one_warning(tmp_path):
    """In a fresh process (JAX fixes its cache once): a home whose .cache is a file, then a read-only file system,
    are each skipped with one warning line naming the folder and the ways out, and the rollouts go on without a
    cache; PDIFF_JAX_CACHE naming a file is refused, naming the variable; a good folder is then used."""
    home = tmp_path / "home"
    home.mkdir()
    (home / ".cache").write_text("not a folder")
    good = tmp_path / "good"
    code = f"""
import errno, os, sys, tempfile, jax
from lightning_pdiff.evaluation import evaluator as m
print("== unusable home", file=sys.stderr, flush=True)
assert m.setup_compilation_cache() is None and not jax.config.jax_compilation_cache_dir
assert m.setup_compilation_cache() is None  # asked again: no second warning
print("== read-only", file=sys.stderr, flush=True)
m._cache_configured = False
os.environ["PDIFF_JAX_CACHE"] = {str(tmp_path / "ro")!r}
real = tempfile.mkstemp
def ro(*a, **k):
    raise OSError(errno.EROFS, os.strerror(errno.EROFS))
tempfile.mkstemp = ro
assert m.setup_compilation_cache() is None and not jax.config.jax_compilation_cache_dir
tempfile.mkstemp = real
print("== a file", file=sys.stderr, flush=True)
m._cache_configured = False
os.environ["PDIFF_JAX_CACHE"] = {str(home / ".cache")!r}
try:
    m.setup_compilation_cache()
except ValueError as e:
    print("refused:", e, file=sys.stderr, flush=True)
print("== good", file=sys.stderr, flush=True)
os.environ["PDIFF_JAX_CACHE"] = {str(good)!r}
assert str(m.setup_compilation_cache()) == {str(good)!r} == jax.config.jax_compilation_cache_dir
"""
    env = {k: v for k, v in os.environ.items() if k not in ("PDIFF_JAX_CACHE", "XDG_CACHE_HOME")}
    proc = subprocess.run([sys.executable, "-c", code], env={**env, "HOME": str(home)}, capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    sections = dict(part.split("\n", 1) for part in proc.stderr.split("== ")[1:])
    [home_warning] = sections["unusable home"].strip().splitlines()
    [ro_warning] = sections["read-only"].strip().splitlines()
    [refusal] = sections["a file"].strip().splitlines()
    assert sections["good"].strip() == ""
    assert str(home / ".cache" / "lightning_pdiff" / "jax") in home_warning
    assert str(tmp_path / "ro") in ro_warning and "Read-only file system" in ro_warning
    for line in (home_warning, ro_warning):
        assert "PDIFF_JAX_CACHE=DIR" in line and "XDG_CACHE_HOME" in line and "PDIFF_JAX_CACHE=0" in line
    assert refusal == f"refused: PDIFF_JAX_CACHE={home / '.cache'}: a file, not a folder (name a folder for the JAX " \
        "compile cache, or PDIFF_JAX_CACHE=0 to turn it off)"
    assert good.is_dir()


@pytest.fixture(scope="module")
def tiny_archive(tmp_path_factory) -> Path:
    from lightning_pdiff.archive import PolicySpec, save_archive
    from lightning_pdiff.testing.fixtures import make_archive

    archive = make_archive(8, PolicySpec(17, 6, (8,)), grid_dims=(4, 4), seed=0, episode_length=20)
    return save_archive(archive, tmp_path_factory.mktemp("archive") / "walker2d_tiny.safetensors")


@pytest.mark.slow  # a pdiff process that loads, fits PCA and builds the Brax env before the refusal
def test_a_rollout_command_refuses_a_compile_cache_that_is_a_file_in_one_line(tiny_archive, tmp_path):
    """``pdiff evaluate baseline`` with PDIFF_JAX_CACHE naming a file: exit 2, one line naming the variable, no
    traceback and no report (refused before the first compile)."""
    (tmp_path / "cache_file").write_text("x")
    out = tmp_path / "report"
    env = {**os.environ, "PDIFF_JAX_CACHE": str(tmp_path / "cache_file")}
    proc = subprocess.run([sys.executable, "-m", "lightning_pdiff.cli.main", "evaluate", "baseline", "--archive",
                           str(tiny_archive), "--method", "pca", "--components", "2", "--out", str(out),
                           "--episodes", "1", "--episode-length", "20", "--quiet", "--no-rollout-cache"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"pdiff: error: PDIFF_JAX_CACHE={tmp_path / 'cache_file'}: a file, not a folder (name a folder for the JAX "
        "compile cache, or PDIFF_JAX_CACHE=0 to turn it off)"]
    assert not (out / "report.json").exists()


# ------------------------------------------------------------------------------------------ pdiff doctor
def _doctor(monkeypatch, capsys, **env: str) -> tuple[int, dict, list[str]]:
    from lightning_pdiff.cli.main import main

    for name in ("PDIFF_JAX_CACHE", "XDG_CACHE_HOME", "PDIFF_CACHE_DIR"):
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    code = main(["doctor", "--json", "--no-brax"])
    captured = capsys.readouterr()
    return code, json.loads(captured.out)["caches"], captured.err.strip().splitlines()


def test_doctor_passes_writable_caches(tmp_path, monkeypatch, capsys):
    code, caches, err = _doctor(monkeypatch, capsys, XDG_CACHE_HOME=str(tmp_path / "xdg"))
    assert code == 0 and err == []
    assert caches["jax_compile"] == {"path": str(tmp_path / "xdg" / "lightning_pdiff" / "jax"), "problem": None,
                                     "fatal": False}
    assert caches["rollouts"]["path"] == str(tmp_path / "xdg" / "lightning_pdiff" / "rollouts")
    assert not (tmp_path / "xdg").exists()  # checked without creating anything


def test_doctor_warns_about_caches_it_cannot_write(tmp_path, monkeypatch, capsys):
    """A home whose .cache cannot hold folders: both caches are named in a warning with the way out; the
    doctor still passes (the commands run without them)."""
    home = tmp_path / "home"
    home.mkdir()
    (home / ".cache").write_text("x")
    code, caches, err = _doctor(monkeypatch, capsys, HOME=str(home))
    assert code == 0
    assert [line.split(":")[0] for line in err] == ["pdiff", "pdiff"] and all("warning" in line for line in err)
    assert str(home / ".cache" / "lightning_pdiff" / "jax") in err[0] and "PDIFF_JAX_CACHE=DIR" in err[0]
    assert str(home / ".cache" / "lightning_pdiff" / "rollouts") in err[1] and "PDIFF_CACHE_DIR" in err[1]
    assert caches["jax_compile"]["problem"] and caches["rollouts"]["problem"]


def test_doctor_warns_about_a_read_only_cache(tmp_path, monkeypatch, capsys):
    (tmp_path / "jax").mkdir()
    _read_only(monkeypatch)
    code, caches, err = _doctor(monkeypatch, capsys, PDIFF_JAX_CACHE=str(tmp_path / "jax"),
                                PDIFF_CACHE_DIR=str(tmp_path / "jax"))
    assert code == 0 and len(err) == 2 and all("Read-only file system" in line for line in err)


def test_doctor_fails_on_a_compile_cache_that_is_a_file(tmp_path, monkeypatch, capsys):
    (tmp_path / "f").write_text("x")
    code, caches, err = _doctor(monkeypatch, capsys, PDIFF_JAX_CACHE=str(tmp_path / "f"),
                                XDG_CACHE_HOME=str(tmp_path / "xdg"))
    assert code == 2 and caches["jax_compile"]["fatal"] is True
    assert err == [f"pdiff: error: PDIFF_JAX_CACHE={tmp_path / 'f'}: a file, not a folder (name a folder for the JAX "
                   "compile cache, or PDIFF_JAX_CACHE=0 to turn it off)"]


def test_doctor_in_a_read_only_home_subprocess(tmp_path):
    """``pdiff doctor --json`` as a user runs it, in a home where nothing can be cached: exit 0, the warnings."""
    home = tmp_path / "home"
    home.mkdir()
    (home / ".cache").write_text("x")
    env = {k: v for k, v in os.environ.items() if k not in ("PDIFF_JAX_CACHE", "XDG_CACHE_HOME", "PDIFF_CACHE_DIR")}
    proc = subprocess.run([sys.executable, "-m", "lightning_pdiff.cli.main", "doctor", "--json", "--no-brax"],
                          env={**env, "HOME": str(home)}, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    caches = json.loads(proc.stdout)["caches"]
    assert caches["jax_compile"]["path"] == str(home / ".cache" / "lightning_pdiff" / "jax")
    assert "is a file, not a folder" in caches["jax_compile"]["problem"]
    assert len(proc.stderr.strip().splitlines()) == 2
