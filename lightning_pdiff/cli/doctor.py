"""``pdiff doctor``: the versions that decide what a run computes, whether Brax builds an env here, and whether
the caches can be written.

A broken install (e.g. a mujoco release that brax does not support) otherwise shows up minutes into a run as a
JAX traceback; this says it in a second, with the fix. The cache folders (JAX's compile cache, the evaluation's
rollout cache) are checked without creating anything: one that cannot be written is a warning (the commands go
on without it, only slower), ``PDIFF_JAX_CACHE`` naming a regular file an error (the rollout commands refuse it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

#: The lock of the tested set, at the repository root (absent when installed from a wheel). ``PDIFF_LOCK``
#: names another one (scripts/lock.sh tests a candidate lock that way before writing it).
LOCK = Path(os.environ.get("PDIFF_LOCK") or Path(__file__).resolve().parents[2] / "requirements.lock")


def locked_versions(path: Path = LOCK) -> dict[str, str]:
    """``{distribution (normalised): version}`` of every ``name==version`` line of a lock file."""
    import re

    out: dict[str, str] = {}
    if not path.is_file():
        return out
    for line in path.read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9_.-]+)==([^\s;#]+)", line.strip())
        if m:
            out[normalise(m.group(1))] = m.group(2)
    return out


def normalise(name: str) -> str:
    """PEP 503 name normalisation (``Mujoco_MJX`` -> ``mujoco-mjx``)."""
    import re

    return re.sub(r"[-_.]+", "-", name).lower()


def check_env(name: str = "walker2d") -> str | None:
    """``None`` if Brax builds ``name`` here, else the one-line problem."""
    from lightning_pdiff.envs import EnvBuildError, make_env

    try:
        make_env(name)
    except EnvBuildError as e:
        return str(e)
    return None


def check_caches() -> dict[str, dict]:
    """``{cache: {"path", "problem", "fatal"}}`` for the JAX compile cache and the default rollout cache.

    ``path`` is ``None`` for a cache turned off; ``problem`` is the one-line warning or error, ``None`` when the
    folder can be written (or made); ``fatal`` marks a setting the commands refuse.
    """
    from lightning_pdiff.archive.files import folder_problem
    from lightning_pdiff.evaluation import compile_cache, rollout_cache

    out: dict[str, dict] = {}
    try:
        jax_dir = compile_cache.chosen_cache_dir()
    except ValueError as e:
        out["jax_compile"] = {"path": os.environ.get(compile_cache.CACHE_ENV_VAR), "problem": str(e), "fatal": True}
    else:
        problem = None if jax_dir is None else compile_cache.cache_problem(jax_dir, create=False)
        out["jax_compile"] = {"path": None if jax_dir is None else str(jax_dir), "problem": problem, "fatal": False}
    rollouts = rollout_cache.default_cache_dir()
    error = folder_problem(rollouts, create=False)
    problem = None if error is None else (
        f"rollout cache {rollouts}: cannot write it ({error.strerror or error}); evaluations roll the archive out "
        f"again every time ({rollout_cache.ADVICE})")
    out["rollouts"] = {"path": str(rollouts), "problem": problem, "fatal": False}
    return out


def report(check_brax: bool = True) -> dict:
    from lightning_pdiff import __version__
    from lightning_pdiff.platform import platform_info

    info = platform_info()
    locked = locked_versions()
    out = {"lightning_pdiff": __version__, **info, "lock": str(LOCK) if locked else None}
    if locked:
        out["differs_from_lock"] = {
            name: {"installed": version, "locked": locked.get(normalise(name))}
            for name, version in info["packages"].items()
            if locked.get(normalise(name)) not in (None, version)
        }
    out["caches"] = check_caches()
    if check_brax:
        problem = check_env()
        out["brax_env_builds"] = problem is None
        out["brax_problem"] = problem
    return out


def cmd_doctor(args: argparse.Namespace) -> int:
    out = report(check_brax=not args.no_brax)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"lightning_pdiff {out['lightning_pdiff']} (Python {out['python']}, {out['cpu']['model']})")
        for name, version in out["packages"].items():
            flag = ""
            if name in out.get("differs_from_lock", {}):
                flag = f"   (lock: {out['differs_from_lock'][name]['locked']})"
            print(f"  {name:13s} {version or 'not installed'}{flag}")
        if "brax_env_builds" in out:
            print("  brax env      " + ("builds (walker2d, spring)" if out["brax_env_builds"] else "DOES NOT BUILD"))
        for name, label in (("jax_compile", "jax cache"), ("rollouts", "rollout cache")):
            cache = out["caches"][name]
            state = "off" if cache["path"] is None else "NOT USABLE" if cache["problem"] else "writable"
            print(f"  {label:13s} {cache['path'] or ''}{' ' if cache['path'] else ''}({state})")
    ok = out.get("brax_env_builds", True)
    if not ok:
        print(f"pdiff: error: {out['brax_problem']}", file=sys.stderr)
    for cache in out["caches"].values():
        if cache["problem"]:
            print(f"pdiff: {'error' if cache['fatal'] else 'warning'}: {cache['problem']}", file=sys.stderr)
            ok = ok and not cache["fatal"]
    return 0 if ok else 2


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("doctor", help="print the versions that matter, check that a Brax env builds and that the "
                       "caches can be written")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-brax", action="store_true", help="skip building a Brax env (versions only)")
    p.set_defaults(func=cmd_doctor)
