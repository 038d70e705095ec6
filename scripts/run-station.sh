#!/usr/bin/env bash
# README command 1: install, then run the station. Extra arguments go to `mfns`.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup-venv.sh
mkdir -p var
if [ $# -eq 0 ]; then set -- --help; fi
exec .venv/bin/mfns "$@"
