#!/usr/bin/env bash
# README command 1: install, then run the station. Extra arguments go to `mfns`.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup-venv.sh
mkdir -p var
# Without arguments: the service and its UI on http://127.0.0.1:8000/ with the simulated paper
# station in-process; runs in ./var/runs.sqlite and ./var/runs/. It prints the tokens to log in with.
if [ $# -eq 0 ]; then set -- serve; fi
exec .venv/bin/mfns "$@"
