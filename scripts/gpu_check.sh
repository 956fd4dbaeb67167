#!/usr/bin/env bash
# GPU check (issue 17): one command, at most 8 minutes on one H100, that
#   1. installs what the device's image lacks from wheels carried with the run (.whl/, if present),
#   2. runs the GPU-marked tests (pytest -m gpu),
#   3. times a VAE and an LDM training epoch on the GPU at paper sizes (batch 32 and the largest batch that fits),
#   4. times the Brax evaluator on JAX-CUDA (walker2d and humanoid, 1,000 and 4,000 envs, steps/s),
#   5. runs a short `pdiff fit` (VAE, then LDM) with the rollout callback in one process, torch and JAX sharing the
#      GPU (JAX must not pre-allocate it),
#   6. writes one JSON of the figures: $OUT/gpu_check.json on the device machine (it comes back with the run),
#      else runs/gpu_check/gpu_check.json; one log per part beside it. --out FILE chooses another place.
# Without a CUDA GPU (this CPU machine) it runs anyway: parts 3 and 4 are skipped and listed under "skipped" in the
# JSON with the reason, the GPU tests skip themselves, and part 5 runs a CPU-sized smoke version. Exit code 0
# unless the wheels cannot be installed (--fail-on-error: also when a part failed). benchmarks/gpu_check.py does the
# work; its docstring says what each part measures.
#
#   bash scripts/gpu_check.sh                   # everything, within PDIFF_GPU_CHECK_S (default 480) seconds
#   bash scripts/gpu_check.sh --parts env tests # some parts
#
# Wheels. The device image has Python 3.12 with torch, JAX 0.11 (CUDA 13), lightning, transformers, safetensors,
# tensorboard, pandas, scipy, scikit-learn, numba, flax, optax, orbax, chex, etils, ... but not brax, mujoco,
# ribs, jsonargparse or omegaconf. Once, on a machine with PyPI, in the repo root (the folder is ignored by git
# through .git/info/exclude, and travels only when a run carries it):
#
#   echo /.whl/ >> .git/info/exclude
#   python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#     --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
#     --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl \
#     brax==0.14.2 mujoco==4.0.1 mujoco-core==4.0.1 mujoco-mjx==3.17.0 trimesh==5.2.5 jaxopt==0.8.5 \
#     ribs==0.12.2 numpy-groupies==0.17.2 array-api-compat==1.16.0 shapely==2.2.0 \
#     jsonargparse==4.54.0 docstring-parser==0.18.0 typeshed-client==2.15.0 omegaconf==2.4.0
#
# (22 MB: the versions of requirements.lock, shapely that of the venv; this is every distribution a run of this check
# imports that the image lacks, found from sys.modules after a CPU run; glfw, which mujoco tries for rendering, is
# left out on purpose: without it mujoco skips its GL context). Then one device run, with the workplace's device
# tool, from the repo root:
#
#   run(command="bash scripts/gpu_check.sh", carry=[".whl"], timeout_s=540)
#
# The wheels are installed with --no-deps into $PDIFF_SITE (default /tmp/site), which goes first on PYTHONPATH;
# $PDIFF_WHEELS (default .whl) names another folder. The image's JAX (0.11) is used as it is: the check records
# the versions it ran with (parts.env.versions).
set -uo pipefail
cd "$(dirname "$0")/.."
START=$(date +%s)
TOTAL_S=${PDIFF_GPU_CHECK_S:-480}

PY=${PYTHON:-}
if [ -z "$PY" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi

WHEELS=${PDIFF_WHEELS:-.whl}
SITE=${PDIFF_SITE:-/tmp/site}
if compgen -G "$WHEELS/*.whl" > /dev/null; then
  n=$(ls "$WHEELS"/*.whl | wc -l)
  echo "[gpu_check] installing $n wheel(s) from $WHEELS into $SITE"
  if ! "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" \
      "$WHEELS"/*.whl; then
    echo "[gpu_check] could not install the wheels in $WHEELS" >&2
    exit 1
  fi
  export PYTHONPATH="$SITE${PYTHONPATH:+:$PYTHONPATH}"
  export PDIFF_SITE_USED="$SITE"
else
  echo "[gpu_check] no wheels in $WHEELS: using the installed packages"
fi
# The repo itself (the device machine has no editable install), before anything else.
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
# torch and JAX share the GPU: JAX allocates as it goes (lightning_pdiff sets this too; said here for every process).
export XLA_PYTHON_CLIENT_PREALLOCATE=false
export PYTHONUNBUFFERED=1

ELAPSED=$(( $(date +%s) - START ))
BUDGET=$(( TOTAL_S - ELAPSED - 20 ))
exec "$PY" benchmarks/gpu_check.py --budget-s "$BUDGET" "$@"
