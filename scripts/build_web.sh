#!/usr/bin/env bash
# The review page of `gnmap view` (docs/operations.md, "Reviewing a release"): web/ -> web/dist/,
# from the locked npm packages (web/package-lock.json: exact versions, integrity-checked), bundled
# by esbuild. Redone only when the lock, the sources or this script changed (a stamp in dist/).
# Without npm it prints a note and builds nothing; `gnmap view` then says how to build it.
set -euo pipefail
cd "$(dirname "$0")/../web"
# npm phones nowhere: no audit, no funding notes, no update check (web/.npmrc says it too)
export npm_config_update_notifier=false npm_config_audit=false npm_config_fund=false
if ! command -v npm >/dev/null 2>&1 || ! command -v node >/dev/null 2>&1; then
  echo "note: node/npm not found: the review page of 'gnmap view' is not built" \
    "(install Node.js 18+ with npm, then run scripts/build_web.sh)" >&2
  exit 0
fi
stamp=dist/.gnmap-built
want=$(cat package.json package-lock.json .npmrc build.mjs src/* ../scripts/build_web.sh | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
npm ci --no-audit --no-fund --loglevel=error
node build.mjs
echo "$want" > "$stamp"
