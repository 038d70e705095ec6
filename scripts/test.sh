#!/usr/bin/env bash
# README command 2: install everything the tests need, then run the whole suite.
set -euo pipefail
cd "$(dirname "$0")/.."
# socat: Modbus RTU over a pty pair; mbpoll: a third-party Modbus master for interop tests;
# aravis-tools, gir1.2-aravis-0.8: the fake GigE Vision camera and Aravis itself; the -dev
# packages, pkg-config, gobject-introspection, gcc and python3-dev build PyGObject for the Aravis backend;
# chromium: the browser the UI tests drive through playwright.
MFNS_DEBS="${MFNS_DEBS:-socat mbpoll aravis-tools gir1.2-aravis-0.8 libgirepository1.0-dev libcairo2-dev pkg-config gobject-introspection gcc python3-dev chromium}" \
    scripts/setup-venv.sh test,aravis
# --dist loadgroup: a module marked xdist_group runs on one worker, so its service, station or browser starts once.
exec .venv/bin/python -m pytest -n 2 --dist loadgroup "$@"
