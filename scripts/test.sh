#!/usr/bin/env bash
# Run the whole test suite (lint included) with a throw-away PREFECT_HOME.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/ensure_postgres.sh || echo "warning: PostgreSQL is not reachable; its tests will be skipped" >&2
export PREFECT_HOME="$(mktemp -d)"
trap 'rm -rf "$PREFECT_HOME"' EXIT
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/python -m pytest -q -p no:cacheprovider "$@"
