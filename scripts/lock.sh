#!/usr/bin/env bash
# Refresh requirements.lock: build a fresh venv at the newest versions pyproject.toml allows, run the whole test
# suite in it, and write the lock only if every test passes. Review the diff, then commit it with the suite's
# result. Extra arguments go to pytest (e.g. `bash scripts/lock.sh -x`).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
TORCH=${TORCH:-torch==2.13.0}   # the CPU wheel: a bare `torch` requirement pulls a multi-GB CUDA build
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$PY" -m venv "$work/venv"
py="$work/venv/bin/python"
pip=("$py" -m pip --disable-pip-version-check)
"${pip[@]}" install --quiet --upgrade pip
"${pip[@]}" install --quiet "$TORCH"
"${pip[@]}" install --quiet -e ".[test,docs]"
"${pip[@]}" check
lock="$work/requirements.lock"
{
    echo "# The tested set: every package of the venv the whole suite passed in, written by scripts/lock.sh on"
    echo "# $(date -u +%Y-%m-%d) ($("$py" --version), $(uname -m)). scripts/setup.sh installs exactly this."
    "${pip[@]}" freeze --all --exclude-editable | grep -vE '^(lightning-pdiff|lightning_pdiff)( |=|@)' | sort -f
} > "$lock"
echo "lock.sh: running the suite in $work/venv against the candidate lock"
PDIFF_LOCK="$lock" "$py" -m pytest -q -p no:cacheprovider "$@"
# Copied next to the lock and renamed over it: a full disk leaves the old lock whole.
cp "$lock" requirements.lock.new || { rm -f requirements.lock.new; exit 1; }
mv -f requirements.lock.new requirements.lock
echo "lock.sh: wrote requirements.lock ($(grep -c '==' requirements.lock) packages); git diff requirements.lock"
