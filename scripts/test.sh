#!/usr/bin/env bash
# README command 2: install everything the tests need, then run the whole suite.
set -euo pipefail
cd "$(dirname "$0")/.."
MFNS_DEBS="${MFNS_DEBS:-}" scripts/setup-venv.sh test
exec .venv/bin/python -m pytest -n 2 "$@"
