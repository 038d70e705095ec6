"""Wall time of the turntable capture against the turntable's pure motion time.

Runs preparation and the turntable capture on the simulated paper station at the table's real
speed limits (20 deg/s, 10 deg/s^2, 0.3 s settle) and prints: the capture step's wall time,
the pure motion time of the same moves (trapezoidal profiles of the slower axis plus settle),
and their ratio. The issue's target is a ratio within 1.2.

    .venv/bin/python bench/capture_timing.py
"""

from __future__ import annotations

import asyncio
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cli.run_commands import run_sequence  # noqa: E402
from drivers.turntable import profile_time  # noqa: E402
from procedures.cpc import planned_turntable_frames  # noqa: E402
from procedures.store import SqliteRunStore  # noqa: E402
from simulators.scene import load_scenario  # noqa: E402
from simulators.station import StationThread  # noqa: E402
from simulators.technician import SimulatedTechnician  # noqa: E402

SKIP = ["levelling", "laser_alignment", "free_frames", "solve", "verify", "report"]


def motion_time(station_file) -> float:
    tt = station_file.turntable
    here, total = (0.0, 0.0), 0.0
    for _, _, main, aux in planned_turntable_frames(station_file):
        total += max(profile_time(abs(main - here[0]), tt.max_speed_deg_s, tt.accel_deg_s2),
                     profile_time(abs(aux - here[1]), tt.max_speed_deg_s, tt.accel_deg_s2)) + tt.settle_s
        here = (main, aux)
    return total


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp, StationThread(load_scenario("paper"), 1) as station:
        sf = station.station_file()
        store = SqliteRunStore(Path(tmp) / "runs.sqlite")
        run_id = store.create_run({"skip": SKIP}, station=sf.name, requested_by="bench")
        t0 = time.perf_counter()
        tech = lambda confirm: SimulatedTechnician(station.control_url, station.scenario, confirm)  # noqa: E731
        state = asyncio.run(run_sequence(sf, store, Path(tmp), run_id, tech))
        wall = time.perf_counter() - t0
        step = next(s for s in store.steps(run_id) if s.name == "turntable_capture")
        capture = (step.finished - step.started).total_seconds()
        motion = motion_time(sf)
        n = len(store.frames(run_id))
        print(f"run {state}: {n} turntable frames; whole run {wall:.1f} s")
        print(f"capture step wall time {capture:.1f} s; pure motion time of its moves {motion:.1f} s; "
              f"ratio {capture / motion:.2f} (target <= 1.2)")
        print(f"time per frame beyond the motion: {(capture - motion) / n:.2f} s")


if __name__ == "__main__":
    main()
