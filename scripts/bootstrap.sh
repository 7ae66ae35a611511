#!/usr/bin/env bash
# Create the project environment in .venv/ from nothing (idempotent).
# torch is pinned to the CPU build (constraints.txt); a local wheel directory is used when present.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.gnmap-installed
want=$(cat pyproject.toml constraints.txt | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
extra=()
[ -d /opt/wheels ] && extra+=(--find-links /opt/wheels)
.venv/bin/python -m pip install -q --upgrade pip "${extra[@]}"
.venv/bin/python -m pip install -q -c constraints.txt "${extra[@]}" -e ".[train,postgres,dev]"
echo "$want" > "$stamp"
