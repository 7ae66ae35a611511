#!/usr/bin/env bash
# Create the project environment in .venv/ from nothing (idempotent), from the locked versions:
#   1. every package of requirements.lock, exact version, hash-checked (pip and setuptools included);
#   2. torch, pinned by version in constraints.txt (the CPU build; a local wheel directory is used when
#      present), on its own: see docs/dependencies.md for why it has no hash;
#   3. the project itself, editable, without dependencies and built by the locked setuptools;
#   4. the web page of `gnmap view`, from web/package-lock.json (scripts/build_web.sh, its own stamp).
# The stamp hashes the inputs of 1-3: changing any of them (e.g. `scripts/lock.sh`) reinstalls.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.gnmap-installed
want=$(cat pyproject.toml constraints.txt requirements.lock scripts/bootstrap.sh | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  extra=()
  [ -d /opt/wheels ] && extra+=(--find-links /opt/wheels)
  install=(.venv/bin/python -m pip install -q "${extra[@]}")
  "${install[@]}" --require-hashes --no-deps -r requirements.lock
  # torch's own dependencies are in the lock, so this adds torch alone (on a machine without the CPU
  # wheel, PyPI's build and the CUDA packages it pins).
  "${install[@]}" -c constraints.txt "torch==$(sed -n 's/^torch==//p' constraints.txt)"
  "${install[@]}" --no-deps --no-build-isolation --check-build-dependencies -e .
  .venv/bin/python -m pip check
  echo "$want" > "$stamp"
fi
# 4. the review page of `gnmap view` (web/ -> web/dist/; skipped with a note where npm is absent)
scripts/build_web.sh
