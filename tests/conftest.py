"""Shared fixtures, each made once per test run and shared by every xdist worker: a simulated capture
rendered from the truth, and a whole CPC run on a station that speaks a foreign turntable profile
and accelerometer dialect."""

from __future__ import annotations

import asyncio
import fcntl
import hashlib
import json
from pathlib import Path

import pytest

from simulators.capture import write_capture
from simulators.scene import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def _code_fingerprint() -> str:
    """Changes whenever the renderer, the scenarios or the capture planner change."""
    h = hashlib.sha256()
    for pattern in ("simulators/*.py", "simulators/scenarios/*.toml", "solver/planning.py", "solver/dataset.py"):
        for p in sorted(ROOT.glob(pattern)):
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


@pytest.fixture(scope="session")
def rendered_capture(tmp_path_factory):
    """``rendered_capture(scenario, seed)`` -> path of a rendered capture folder (DATASET.md, with truth).

    Rendered once per test run: the folder lives beside pytest's per-worker temp dirs and a
    file lock makes the other xdist workers wait for it instead of rendering it again.
    """
    shared = tmp_path_factory.getbasetemp().parent / f"captures-{_code_fingerprint()}"
    shared.mkdir(exist_ok=True)

    def get(scenario: str = "paper", seed: int = 1) -> Path:
        out = shared / f"{scenario}-{seed}"
        with open(shared / f"{scenario}-{seed}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not (out / "manifest.json").exists():
                write_capture(load_scenario(scenario, seed), out, seed=seed)
        return out

    return get


FINISHED_RUN_FRAMES = 8
"""Turntable frames per camera of the shared whole run (the default is 11: fewer keep the suite short)."""


@pytest.fixture(scope="session")
def finished_run(tmp_path_factory):
    """A whole CPC run, levelling to report with the simulated technician, on the paper station (brisk
    table, seed 5) whose turntable speaks the foreign profile ``float-coils`` (float32, low word first,
    coil commands) and whose accelerometer speaks ``inclino-g``, through the drivers only.

    Returns a dict: ``folder`` (the run's folder), ``run_id``, ``outputs`` (each step's outputs),
    ``frames_per_camera``, ``state``, ``message``, ``requested_by`` and ``wire`` (what the simulated devices saw: the
    turntable server's log, its profile, the accelerometer's command lines). Run once per test run
    (a file lock makes the other workers wait for it) and shared: read it, never change it.
    """
    shared = tmp_path_factory.getbasetemp().parent / "finished-run"
    shared.mkdir(exist_ok=True)
    summary = shared / "summary.json"
    with open(shared / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not summary.exists():
            summary.write_text(json.dumps(_whole_foreign_run(shared)))
    return {**json.loads(summary.read_text()), "folder": shared / json.loads(summary.read_text())["run_id"]}


def _whole_foreign_run(root: Path) -> dict:
    from cli.run_commands import run_sequence
    from procedures.store import SqliteRunStore
    from simulators.station import StationThread
    from simulators.technician import SimulatedTechnician

    with StationThread(load_scenario("paper").with_brisk_turntable(), 5, turntable_profile="float-coils",
                       accelerometer_dialect="inclino-g") as station:
        sf = station.station_file()
        store = SqliteRunStore(root / "runs.sqlite")
        run_id = store.create_run({"station": sf.name, "turntable_frames_per_camera": FINISHED_RUN_FRAMES},
                                  station=sf.name, requested_by="operator-test")
        tech = lambda confirm: SimulatedTechnician(station.control_url, station.scenario, confirm, seed=5)  # noqa: E731
        state = asyncio.run(asyncio.wait_for(run_sequence(sf, store, root, run_id, tech), 900))
        wire = {"turntable": station.turntable_server.log(), "profile": station.turntable_server.profile.name,
                "station_file": [sf.turntable.profile, sf.accelerometer.dialect],
                "accelerometer_received": station.accelerometer.received}
        run = store.get_run(run_id)
        return {"run_id": run_id, "frames_per_camera": FINISHED_RUN_FRAMES, "state": state, "message": run.message, "requested_by": run.requested_by,
                "outputs": store.step_outputs(run_id), "wire": wire}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):  # noqa: ANN001, ANN201
    """When a browser test fails, say what the person would have seen: the page's address and text,
    its errors, and the end of the service's log (a timeout alone names only the element it waited for)."""
    outcome = yield
    report = outcome.get_result()
    if report.when != "call" or not report.failed:
        return
    page = item.funcargs.get("page")
    service = item.funcargs.get("service")
    if page is not None:
        try:
            text = page.evaluate("() => (document.querySelector('main') || document.body).innerText")
            report.sections.append(("page at the failure", f"{page.url}\n{text[-4000:]}\nerrors: {getattr(page, 'errors', [])}"))
        except Exception as exc:  # noqa: BLE001 - the page itself may be what broke
            report.sections.append(("page at the failure", f"could not be read: {exc}"))
    log = getattr(service, "log", None)
    if isinstance(log, Path) and log.exists():
        report.sections.append(("end of the service's log", "\n".join(log.read_text(errors="replace").splitlines()[-60:])))
