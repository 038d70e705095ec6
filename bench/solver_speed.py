"""Whole-process wall time and peak memory of ``mfns solve`` beside OpenCV's pipeline, same frames, one run.

Stations (rendered once into bench/out/, then reused; delete the folder to render again):
- ``paper``: the paper's capture, 3 cameras x (11 turntable + 10 free) = 63 frames, 1280 x 1024;
- ``paper-201``: the same station with 3 x (34 turntable + 33 free) = 201 frames.

For each station, each repeat runs as its own process (what a user waits for):
- ``mfns solve --method joint`` (detection, Zhang, closed-form start, joint solve, result files);
- the OpenCV pipeline a user would write (``--opencv-pipeline``): per camera, every frame read
  and detected serially with findChessboardCorners + cornerSubPix (the same flags and subpixel
  window as solver/detection.py), calibrateCamera on all its frames, solvePnP per turntable frame,
  calibrateRobotWorldHandEye on the turntable frames with the recorded readings.
Also ``mfns --help`` (start-up alone), and per station where ``mfns solve`` spends its time, stage by
stage in fresh processes (``--breakdown``: interpreter, imports, manifest, read + decode + detect,
Zhang, start, joint solve with covariance, result files, covariance.json), CPU of all threads and wall.
The load average is printed at the start and the end: on a shared machine wall times scale with it,
so ours and the peer's run interleaved and their ratio is the figure; CPU time is the steadier one.

The project's own modules are byte-compiled first (``compileall`` into their ``__pycache__``), as
``pip install`` does for an installed package and as NumPy's and OpenCV's already are: an editable
install in an environment with PYTHONDONTWRITEBYTECODE set (this one) otherwise compiles cli/ and
solver/ from source in every process, about 0.05 s of CPU per ``mfns solve`` (import of the solver
0.20 s against 0.15-0.17 s, measured at load 6-9); ``--no-compile`` measures without it.

Targets (issue 15): ``mfns solve`` of the 63-frame station at or under the OpenCV pipeline's wall
time; ``mfns --help`` under 0.5 s; the joint solve well under 1 s; the 201-frame station under
3x the 63-frame time and under 500 MB peak; the last lines say which are met.

    .venv/bin/python bench/solver_speed.py [--repeat 5] [--stations paper paper-201] [--no-compile]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# As cli/main.py does for mfns: the solver's small matrices on one BLAS thread (this process's
# in-process breakdown; the child processes set their own).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "bench" / "out"

STATIONS = {"paper": (11, 10), "paper-201": (34, 33)}
"""Station name -> (turntable frames, free frames) per camera."""


# --- the peer: OpenCV's pipeline ----------------------------------------------------------

def opencv_pipeline(folder: Path) -> None:
    """Detection, calibrateCamera, solvePnP and calibrateRobotWorldHandEye per camera, serial, as a user writes it."""
    import json

    import cv2
    import numpy as np

    # Only OpenCV and NumPy, as the user's script would: the same flags, subpixel window rule and
    # stopping step as solver/detection.py, and C_b^t of CONVENTIONS.md written out.
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK

    def half_window(grid: np.ndarray) -> int:
        steps = np.concatenate([np.linalg.norm(np.diff(grid, axis=1), axis=2).ravel(),
                                np.linalg.norm(np.diff(grid, axis=0), axis=2).ravel()])
        return int(np.clip(round(0.4 * np.percentile(steps, 5)), 2, 11))

    def C_b_t(main_deg: float, aux_deg: float, kinematics: str) -> np.ndarray:
        m, a = np.radians(main_deg), np.radians(aux_deg)
        Rz = np.array([[np.cos(m), -np.sin(m), 0.0], [np.sin(m), np.cos(m), 0.0], [0.0, 0.0, 1.0]])
        Rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
        return Rx @ Rz if kinematics.startswith("outer-aux-x") else Rz @ Rx

    manifest = json.loads((folder / "manifest.json").read_text())
    board = manifest["board"]
    cols, rows = board["inner_corners"] if "inner_corners" in board else (board["columns"], board["rows"])
    square = board["square_mm"]
    obj = np.zeros((cols * rows, 3), np.float32)
    obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
    h = manifest["gauge"].get("mount_height_mm") or 0.0
    kinematics = manifest["turntable"]["kinematics"]
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 1e-4)
    for cam in manifest["cameras"]:
        frames = [f for f in manifest["frames"] if f["camera"] == cam["id"]]
        obj_pts, img_pts, used = [], [], []
        for f in frames:
            gray = cv2.imread(str(folder / f["file"]), cv2.IMREAD_GRAYSCALE)
            found, corners = cv2.findChessboardCorners(gray, (cols, rows), flags=flags)
            if not found:
                continue
            half = half_window(corners.reshape(rows, cols, 2).astype(np.float64))
            corners = cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), criteria)
            obj_pts.append(obj)
            img_pts.append(corners)
            used.append(f)
        rms, K, dist, _, _ = cv2.calibrateCamera(obj_pts, img_pts, (cam["width"], cam["height"]), None, None)
        R_w2c, t_w2c, R_b2g, t_b2g = [], [], [], []
        for f, o, p in zip(used, obj_pts, img_pts):
            if f["kind"] != "turntable":
                continue
            _, rvec, tvec = cv2.solvePnP(o, p, K, dist)
            R_w2c.append(cv2.Rodrigues(rvec)[0])
            t_w2c.append(tvec)
            C = C_b_t(f["turntable_deg"]["main"], f["turntable_deg"]["aux"], kinematics)   # body -> turntable
            R_b2g.append(C.T)
            t_b2g.append((-C.T @ (C @ np.array([0.0, 0.0, h]))).reshape(3, 1))
        R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(R_w2c, t_w2c, R_b2g, t_b2g)
        print(f"camera {cam['id']}: {len(used)} frames, RMS {rms:.3f} px, camera in body "
              f"{np.round((-R_gc.T @ t_gc).ravel(), 2)} mm")


# --- stations -----------------------------------------------------------------------------

def station(name: str) -> Path:
    """The rendered capture folder of a station, rendered on first use."""
    folder = OUT / name
    if (folder / "manifest.json").exists():
        return folder
    from simulators.capture import write_capture
    from simulators.scene import load_scenario

    tt, free = STATIONS[name]
    sc = load_scenario("paper", 1)
    sc = sc.model_copy(update={"capture": sc.capture.model_copy(update={"turntable_frames": tt, "free_frames": free})})
    t = time.perf_counter()
    write_capture(sc, folder, seed=1)
    print(f"rendered {name} into {folder} in {time.perf_counter() - t:.0f} s")
    return folder


def run_process(cmd: list[str]) -> tuple[float, float, float]:
    """Wall time (s), peak resident memory (MB) and CPU time (user + system, s) of one child process.

    Raises if it fails."""
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode(errors="replace")
    proc.stderr.close()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {err[-2000:]}")
    return wall, usage.ru_maxrss / 1024.0, usage.ru_utime + usage.ru_stime


def mfns() -> list[str]:
    script = Path(sys.executable).parent / "mfns"
    return [str(script)] if script.exists() else [sys.executable, "-m", "cli.main"]


STAGES = (("load_dataset (manifest validated)", "solver.dataset", "load_dataset"),
          ("read + decode + detect (threads)", "solver.pipeline", "detect_dataset"),
          ("Zhang per camera", "solver.calibrate", "calibrate_intrinsics"),
          ("closed-form start", "solver.calibrate", "initial_rig"),
          ("joint solve + covariance", "solver.calibrate", "solve_joint"),
          ("result document", "solver.calibrate", "joint_result"),
          ("result.json + exports", "solver.dataset", "to_json"),
          ("result.json + exports", "solver.exports", "opencv_yaml"),
          ("result.json + exports", "solver.exports", "kalibr_camchain"),
          ("result.json + exports", "solver.dataset", "write_atomic"),
          ("covariance.json (projection σ, budget)", "solver.uncertainty", "write_covariance_beside"),
          ("summary table", "cli.solve_commands", "summary_table"))
"""(stage, module, function): the leaves of ``mfns solve`` timed by ``--breakdown`` (outermost call only)."""
SOLVER_MODULES = ("solver.dataset", "solver.exports", "solver.initial", "solver.intrinsics", "solver.paper_method",
                  "solver.pipeline", "solver.uncertainty")
"""What ``mfns solve`` imports once it runs (cli/solve_commands.py)."""


def cpu_s() -> float:
    """CPU time of this process so far, every thread, user + system, s."""
    import resource
    u = resource.getrusage(resource.RUSAGE_SELF)
    return u.ru_utime + u.ru_stime


def breakdown(folder: Path) -> None:
    """``mfns solve --method joint`` run in this fresh process, stage by stage: CPU s (all threads) and wall s.

    Interpreter start-up is the CPU spent before this function runs (Python, site, this script's
    own imports: os, argparse, subprocess). The solver's modules are imported here before the run,
    to time them (``mfns solve`` imports them while its threads decode the first frames).
    """
    import importlib

    start_cpu, t0 = cpu_s(), time.perf_counter()
    totals: dict[str, list[float]] = {"interpreter start": [start_cpu, 0.0]}

    def mark(stage: str, c: float, t: float) -> tuple[float, float]:
        totals[stage] = [cpu_s() - c, time.perf_counter() - t]
        return cpu_s(), time.perf_counter()

    import cli.main
    cli.main.load_command("solve")
    c, t = mark("import cli.main, the solve command (typer)", start_cpu, t0)
    import numpy  # noqa: F401
    import cv2  # noqa: F401
    c, t = mark("import NumPy, OpenCV", c, t)
    for module in SOLVER_MODULES:
        importlib.import_module(module)
    mark("import the solver (pydantic models)", c, t)
    depth = [0]

    def timed(stage: str, inner):  # noqa: ANN001, ANN202
        def wrapper(*a, **kw):  # noqa: ANN002, ANN003, ANN202
            depth[0] += 1
            c, t = cpu_s(), time.perf_counter()
            try:
                return inner(*a, **kw)
            finally:
                depth[0] -= 1
                if depth[0] == 0:
                    row = totals.setdefault(stage, [0.0, 0.0])
                    row[0] += cpu_s() - c
                    row[1] += time.perf_counter() - t
        return wrapper

    for stage, module, name in STAGES:
        mod = importlib.import_module(module)
        setattr(mod, name, timed(stage, getattr(mod, name)))
    c1, t1 = cpu_s(), time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        try:
            cli.main.app(["solve", str(folder), "--method", "joint", "--out", tmp], prog_name="mfns")
        except SystemExit as exc:
            if exc.code:
                raise
    run_cpu, run_wall = cpu_s() - c1, time.perf_counter() - t1
    staged = [stage for stage, _, _ in STAGES]
    inner_cpu = sum(v[0] for k, v in totals.items() if k in staged)
    inner_wall = sum(v[1] for k, v in totals.items() if k in staged)
    totals["other (typer's parsing, prefetch start, glue)"] = [run_cpu - inner_cpu, run_wall - inner_wall]
    print("BREAKDOWN=" + __import__("json").dumps(totals))


def print_breakdown(folder: Path, repeat: int) -> dict[str, tuple[float, float]]:
    """Median over ``repeat`` fresh processes of each stage's CPU and wall time; returns them by stage."""
    import json

    runs = []
    for _ in range(repeat):
        out = subprocess.run([sys.executable, __file__, "--breakdown", str(folder)], cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout
        runs.append(json.loads(out.rsplit("BREAKDOWN=", 1)[1]))
    print(f"  where mfns solve spends its time (median of {repeat} processes; CPU of all threads, wall):")
    total, out = 0.0, {}
    for stage in runs[0]:
        cpu = statistics.median(r[stage][0] for r in runs)
        wall = statistics.median(r[stage][1] for r in runs)
        total += cpu
        out[stage] = (cpu, wall)
        print(f"    {stage:48} {cpu:6.3f} s CPU  {wall:6.3f} s wall")
    print(f"    {'sum':48} {total:6.3f} s CPU")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--stations", nargs="+", default=list(STATIONS), choices=list(STATIONS))
    ap.add_argument("--no-compile", action="store_true", help="do not byte-compile the project's modules first")
    ap.add_argument("--opencv-pipeline", type=Path, metavar="FOLDER", help=argparse.SUPPRESS)
    ap.add_argument("--breakdown", type=Path, metavar="FOLDER", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.breakdown:
        breakdown(args.breakdown)
        return
    if args.opencv_pipeline:
        opencv_pipeline(args.opencv_pipeline)
        return
    folders = {name: station(name) for name in args.stations}
    if not args.no_compile:
        import compileall
        ok = all(compileall.compile_dir(ROOT / package, quiet=1) for package in ("cli", "solver"))
        print(f"byte-compiled cli/ and solver/ first, as an installed package is{'' if ok else ' (some failed)'}")
    from solver.image_prefetch import _inflate
    print(f"PNG inflate of the frames: {'ISA-L (isal)' if _inflate.__name__ != 'zlib' else 'zlib (isal not installed)'}")
    load_before = os.getloadavg()
    print(f"load average (1, 5, 15 min) at the start: {', '.join(f'{v:.1f}' for v in load_before)} "
          f"on {os.cpu_count()} cores: wall times scale with it, compare ratios within this run")
    verdicts: list[tuple[str, bool]] = []
    helps = [run_process(mfns() + ["--help"]) for _ in range(args.repeat)]
    help_wall = statistics.median(h[0] for h in helps)
    help_cpu = statistics.median(h[2] for h in helps)
    print(f"mfns --help: median {help_wall:.2f} s wall, {help_cpu:.2f} s CPU over {args.repeat}")
    # One thread: on an idle machine its wall time is its CPU time; on a loaded one the wall time is not its own.
    verdicts.append((f"CLI start-up under 0.5 s: mfns --help {help_cpu:.2f} s CPU (its wall time on an idle machine; "
                     f"{help_wall:.2f} s wall at this load)", help_cpu < 0.5))
    medians = {}
    for name, folder in folders.items():
        with tempfile.TemporaryDirectory() as tmp:
            rows = []
            for _ in range(args.repeat):      # interleaved, so load changes hit both alike
                rows.append((run_process(mfns() + ["solve", str(folder), "--method", "joint", "--out", tmp]),
                             run_process([sys.executable, __file__, "--opencv-pipeline", str(folder)])))
        ours = statistics.median(r[0][0] for r in rows)
        peer = statistics.median(r[1][0] for r in rows)
        ratio = statistics.median(r[0][0] / r[1][0] for r in rows)     # pairwise: each pair ran back to back
        ours_mb = max(r[0][1] for r in rows)
        peer_mb = max(r[1][1] for r in rows)
        ours_cpu = statistics.median(r[0][2] for r in rows)
        peer_cpu = statistics.median(r[1][2] for r in rows)
        n_frames = len(json.loads((folder / "manifest.json").read_text())["frames"])
        medians[name] = (ours, n_frames, ours_mb, ours_cpu)
        print(f"{name} ({n_frames} frames), whole process, median of {args.repeat} interleaved pairs:")
        print(f"  mfns solve --method joint  {ours:6.2f} s wall  {ours_cpu:6.2f} s CPU  peak {ours_mb:5.0f} MB   "
              f"(runs: {', '.join(f'{r[0][0]:.2f}' for r in rows)})")
        print(f"  OpenCV pipeline            {peer:6.2f} s wall  {peer_cpu:6.2f} s CPU  peak {peer_mb:5.0f} MB   "
              f"(runs: {', '.join(f'{r[1][0]:.2f}' for r in rows)})")
        print(f"  mfns / OpenCV: {ours / peer:.2f} in median wall time ({ratio:.2f} median of the pairs' ratios), "
              f"{ours_cpu / peer_cpu:.2f} in CPU time")
        stages = print_breakdown(folder, max(3, args.repeat // 2))
        if name == "paper":
            verdicts.append((f"63 frames at or under the OpenCV pipeline's wall time: {ours / peer:.2f}x", ours <= peer))
            joint = stages["joint solve + covariance"]
            verdicts.append((f"joint solve well under 1 s (0.5 s of CPU): {joint[0]:.2f} s CPU, {joint[1]:.2f} s wall "
                             "at this load", joint[0] < 0.5))
    if "paper" in medians and "paper-201" in medians:
        (t63, n63, _, c63), (t201, n201, mb201, c201) = medians["paper"], medians["paper-201"]
        print(f"{n201} vs {n63} frames: {t201 / t63:.2f}x the wall time, {c201 / c63:.2f}x the CPU time "
              f"for {n201 / n63:.2f}x the frames")
        verdicts.append((f"{n201} frames under 3x the {n63}-frame time, wall (moves with the load between the two "
                         f"stations' runs): {t201 / t63:.2f}x", t201 / t63 < 3.0))
        verdicts.append((f"{n201} frames under 3x the {n63}-frame time, CPU: {c201 / c63:.2f}x", c201 / c63 < 3.0))
        verdicts.append((f"{n201} frames under 500 MB peak: {mb201:.0f} MB", mb201 < 500.0))
    load_after = os.getloadavg()
    print(f"load average at the end: {', '.join(f'{v:.1f}' for v in load_after)}")
    print("targets (issue 15):")
    for text, met in verdicts:
        print(f"  {'met    ' if met else 'NOT met'}  {text}")


if __name__ == "__main__":
    main()
