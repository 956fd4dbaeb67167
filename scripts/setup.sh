#!/usr/bin/env bash
# Create .venv (if needed) and install exactly the tested set of packages (requirements.lock), then
# lightning_pdiff itself (editable, no dependency resolution). A fresh machine gets what CI tested.
#
#   bash scripts/setup.sh          CPU: the locked set, torch's CPU wheel included
#   bash scripts/setup.sh --gpu    GPU: the locked set without torch (install your CUDA torch build first,
#                                  or pip takes PyPI's CUDA build), plus JAX's CUDA 13 plugin (the `cuda` extra)
#
# scripts/lock.sh refreshes requirements.lock (fresh venv at the newest allowed versions, full suite, written
# only if it passes).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
LOCK=requirements.lock
[ -x .venv/bin/python ] || "$PY" -m venv .venv
pip=(.venv/bin/python -m pip --disable-pip-version-check)
if [ "${1:-}" = "--gpu" ]; then
    constraints=$(mktemp)
    trap 'rm -f "$constraints"' EXIT
    grep -vE '^(torch|nvidia-[a-z0-9_-]+|triton)==' "$LOCK" > "$constraints"
    "${pip[@]}" install --quiet -c "$constraints" -e ".[test,cuda]"
else
    # --no-deps: the lock is complete (tests/test_lock.py checks it against pyproject.toml), so pip resolves
    # nothing and installs the pinned files only; `pip check` proves the set is consistent.
    "${pip[@]}" install --quiet --no-deps -r "$LOCK"
    "${pip[@]}" install --quiet --no-deps --no-build-isolation -e ".[test]"
fi
"${pip[@]}" check
