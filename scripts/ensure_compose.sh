#!/usr/bin/env bash
# Debian's docker-compose, for the suite's check of docker/compose.yaml (`docker-compose config`
# validates and resolves the file without a Docker engine); installed once, as root.
set -euo pipefail
if command -v docker-compose >/dev/null 2>&1; then exit 0; fi
if [ "$(id -u)" != 0 ]; then
  echo "docker-compose missing and not root: install it with apt-get" >&2
  exit 1
fi
apt-get update -q
DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends docker-compose
