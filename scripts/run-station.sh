#!/usr/bin/env bash
# README command 1: install, then run the station. Extra arguments go to `mfns`.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup-venv.sh
mkdir -p var
# Without arguments: the simulated paper station on 127.0.0.1, its station file under ./var/.
if [ $# -eq 0 ]; then set -- sim --scenario paper --station-file var/sim-station.toml; fi
exec .venv/bin/mfns "$@"
