#!/usr/bin/env bash
# Create .venv (if needed) and install exactly the tested set of packages (requirements.lock), then
# lightning_pdiff itself (editable, no dependency resolution). A fresh machine gets what CI tested.
#
#   bash scripts/setup.sh          CPU: the locked set, torch's CPU wheel included
#   bash scripts/setup.sh --gpu    GPU: the locked set without torch (install your CUDA torch build first,
#                                  or pip takes PyPI's CUDA build), plus JAX's CUDA 13 plugin (the `cuda` extra)
#
# The CPU install uses uv (pinned, bootstrapped into the venv with pip; several times faster than pip here,
# see README) and falls back to pip if uv cannot be had; PDIFF_INSTALLER=pip forces pip.
# scripts/lock.sh refreshes requirements.lock (fresh venv at the newest allowed versions, full suite, written
# only if it passes).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
LOCK=requirements.lock
UV_VERSION=0.13.8
[ -x .venv/bin/python ] || "$PY" -m venv .venv
pip=(.venv/bin/python -m pip --disable-pip-version-check)

if [ "${1:-}" = "--gpu" ]; then
    constraints=$(mktemp)
    trap 'rm -f "$constraints"' EXIT
    grep -vE '^(torch|nvidia-[a-z0-9_-]+|triton)==' "$LOCK" > "$constraints"
    "${pip[@]}" install --quiet -c "$constraints" -e ".[test,docs,cuda]"
    "${pip[@]}" check
    exit 0
fi

# torch's CPU wheel (torch==2.13.0+cpu) is not on PyPI: this machine keeps it in /opt/wheels; elsewhere it
# comes from PyTorch's CPU index.
if [ -d /opt/wheels ]; then
    torch_src=(--find-links /opt/wheels)
else
    torch_src=(--extra-index-url https://download.pytorch.org/whl/cpu)
fi
if [ "${PDIFF_INSTALLER:-uv}" = uv ] && "${pip[@]}" install --quiet "uv==$UV_VERSION" 2>/dev/null; then
    uv=(.venv/bin/uv pip --quiet)
    [ -d /opt/wheels ] || uv_index=(--index-strategy unsafe-best-match)
    # --no-deps: the lock is complete (tests/test_lock.py checks it against pyproject.toml), so nothing is
    # resolved and only the pinned files are installed; `check` proves the set is consistent.
    "${uv[@]}" install --python .venv/bin/python --no-deps "${torch_src[@]}" ${uv_index[@]+"${uv_index[@]}"} -r "$LOCK"
    "${uv[@]}" install --python .venv/bin/python --no-deps --no-build-isolation -e ".[test,docs]"
    "${uv[@]}" check --python .venv/bin/python
else
    "${pip[@]}" install --quiet --no-deps "${torch_src[@]}" -r "$LOCK"
    "${pip[@]}" install --quiet --no-deps --no-build-isolation -e ".[test,docs]"
    "${pip[@]}" check
fi
