#!/usr/bin/env bash
# Re-resolve the locked dependency sets from pyproject.toml (see docs/dependencies.md):
#   requirements.lock                  base + train + postgres + dev: scripts/bootstrap.sh, CI, `make demo`
#   docker/requirements-worker.lock    base + postgres: docker/Dockerfile
#   docker/requirements-train.lock     base + train + postgres: docker/Dockerfile.train
# Each lists every package with its exact version and sha256 hashes, plus pip and the build backend
# (pyproject's [build-system] requires), so the project itself installs without build isolation.
# torch is left out of all three (pinned by version in constraints.txt; see docs/dependencies.md).
#
#   scripts/lock.sh                        keep every pin that pyproject.toml still allows; add or drop
#                                          what its dependencies changed
#   scripts/lock.sh --upgrade              every package to the newest release pyproject.toml allows
#   scripts/lock.sh --upgrade-package NAME one package (and what it needs) only; may be repeated
#
# Needs a registry and the torch CPU wheel of constraints.txt in $TORCH_WHEELS (default /opt/wheels),
# so that torch's dependencies are resolved for the CPU build (no CUDA packages). The Docker locks are
# resolved with requirements.lock as constraints: a package has the same version in all three files.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
UV_VERSION=0.13.15
TORCH_WHEELS=${TORCH_WHEELS:-/opt/wheels}

"$PY" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' || {
  echo "lock.sh: resolve with Python 3.11 (the Docker images' and CI's); set PYTHON=" >&2
  exit 1
}
torch=$(sed -n 's/^torch==\([^ ]*\).*/\1/p' constraints.txt)
compgen -G "$TORCH_WHEELS/torch-$torch+cpu-*.whl" >/dev/null || {
  echo "lock.sh: no torch-$torch+cpu wheel in $TORCH_WHEELS (set TORCH_WHEELS)" >&2
  exit 1
}

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$PY" -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install -q "uv==$UV_VERSION"
# pip and the build backend (given on stdin: they appear unannotated or "via -c requirements.lock").
tools=$("$PY" -c 'import tomllib; print("pip", *tomllib.load(open("pyproject.toml", "rb"))["build-system"]["requires"])')

compile() {  # OUTPUT [uv options...]
  local out=$1
  shift
  tr ' ' '\n' <<<"$tools" | "$tmp/venv/bin/uv" pip compile -q pyproject.toml - -c constraints.txt \
    --python "$PY" --find-links "$TORCH_WHEELS" --generate-hashes --no-emit-package torch \
    --custom-compile-command scripts/lock.sh -o "$out" "$@"
  sed -i '2a\
# Every package but torch, exact version and sha256 hashes (pip and setuptools: installer, build backend).\
# torch (train extra) is pinned by version in constraints.txt and installed on its own: docs/dependencies.md.' "$out"
}
compile requirements.lock --all-extras "$@"
compile docker/requirements-worker.lock --extra postgres -c requirements.lock
compile docker/requirements-train.lock --extra train --extra postgres -c requirements.lock
if grep -qiE '^(nvidia-|triton==)' requirements.lock docker/requirements-*.lock; then
  echo "lock.sh: CUDA packages in a lock: torch did not resolve to the CPU wheel" >&2
  exit 1
fi
echo "locked: $(grep -c '^[a-z0-9]' requirements.lock) packages in requirements.lock (+ torch==$torch)"
