"""The service soaked (issue 14): bursts of concurrent GETs and dropped SSE streams while a run
captures, under a small open-file limit.

Three processes on 127.0.0.1: the simulated station (`mfns sim`, paper scenario), the service
(`mfns serve --station`, RLIMIT_NOFILE set as `ulimit -n` would) and this client. After
``--warmup`` bursts the service's fds, RSS and threads are the baseline; then ``--bursts``
bursts of ``--requests`` GETs (``--concurrency`` at a time, a connection each), each followed by
``--streams`` SSE streams opened and dropped, while a run captures. Printed per burst: fds, RSS
and threads once settled, and the 5xx count; at the end, the worst against the baseline.

    .venv/bin/python bench/service_soak.py [--bursts 20] [--requests 300] [--nofile 256]

Targets (issue 14): no 5xx, fds and RSS within 10 % of the baseline after each burst.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
import tempfile
import time
from pathlib import Path
import subprocess

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from service_helpers import free_port  # noqa: E402
from soak_client import SOAK_TOKEN, post_burst, soak, start_service, wait_up  # noqa: E402
from procedures.store import ALLOWED, RunState  # noqa: E402



def capturing(client: httpx.Client, run_id: str) -> bool:
    steps = client.get(f"/api/runs/{run_id}").json()["steps"]
    return any(s["name"] == "turntable_capture" and s["state"] == "running" for s in steps)


def post_bursts(c: httpx.Client, url: str, run_id: str, bursts: int, n: int):  # noqa: ANN201
    """``bursts`` bursts of ``n`` POSTs on the capturing run (pause, resume), scheduled runs and
    refused bodies; after each, the run is resumed if a pause was left."""
    from soak_client import BurstFigures
    total = BurstFigures()
    mix = [(f"/api/runs/{run_id}/pause", None), (f"/api/runs/{run_id}/resume", None),
           ("/api/runs", {"config": {"skip": ["levelling"]}, "scheduled_for": "2999-01-01T00:00:00Z"}),
           ("/api/runs", {"config": {"turntable_frames_per_camera": -1}}),
           (f"/api/runs/{run_id}/redo", {"step": "no-such-step"})]
    for _ in range(bursts):
        b = post_burst(url, [mix[i % len(mix)] for i in range(n)])
        total.statuses += b.statuses
        total.errors += b.errors
        if c.get(f"/api/runs/{run_id}").json()["state"] == "paused":
            c.post(f"/api/runs/{run_id}/resume")
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bursts", type=int, default=20)
    ap.add_argument("--requests", type=int, default=300)
    ap.add_argument("--concurrency", type=int, default=100)
    ap.add_argument("--streams", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--frames", type=int, default=60, help="turntable frames per camera of the run that captures "
                    "meanwhile (enough to last the soak; it is aborted at the end)")
    ap.add_argument("--no-run", action="store_true", help="no run captures meanwhile (it waits for the operator)")
    ap.add_argument("--nofile", type=int, default=256, help="the service's open-file limit")
    ap.add_argument("--idle", type=float, default=0.0, help="seconds of quiet after each burst (over 10: the "
                    "server's idle worker threads end and new ones serve the next burst)")
    ap.add_argument("--post-bursts", type=int, default=0, help="then this many bursts of --requests POSTs (pause "
                    "and resume of the capturing run from many clients, runs scheduled for later, bodies to refuse), "
                    "50 at a time; the run's transitions are checked afterwards")
    ap.add_argument("--show-log", action="store_true", help="print the start of the service log")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        sf = work / "station.toml"
        sim = subprocess.Popen([str(ROOT / ".venv/bin/mfns"), "sim", "--scenario", "paper", "--station-file", str(sf),
                                "--modbus-port", "0", "--control-port", "0"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        service = None
        try:
            deadline = time.monotonic() + 60
            while not sf.exists() and time.monotonic() < deadline:
                time.sleep(0.2)
            port = free_port()
            service = start_service(sf, work, port, nofile=args.nofile, log=work / "service.log")
            url = f"http://127.0.0.1:{port}"
            wait_up(url)
            with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {SOAK_TOKEN}"}, timeout=60) as c:
                name = c.get("/api/stations").json()[0]["name"]
                config = {"skip": ["levelling", "laser_alignment", "free_frames"],
                          "turntable_frames_per_camera": args.frames}
                run_id = c.post("/api/runs", json={"config": config}).json()["id"]
                deadline = time.monotonic() + 60
                while not c.get(f"/api/runs/{run_id}").json()["prompt"] and time.monotonic() < deadline:
                    time.sleep(0.2)
                if not args.no_run:  # else the run waits for the operator all along: nothing captures
                    c.post(f"/api/runs/{run_id}/confirm", json={"step": "preparation", "inputs": {}})
                while not args.no_run and not capturing(c, run_id) and time.monotonic() < deadline:
                    time.sleep(0.2)
                paths = ["/api/health", "/api/runs?limit=20", f"/api/runs/{run_id}", f"/api/stations/{name}",
                         f"/api/runs/{run_id}/events?after=0&limit=50", f"/api/runs/no-such-run-{'x' * 40}"]
                t0 = time.monotonic()
                figures = soak(url, service.pid, paths, f"/api/runs/{run_id}/events/stream", bursts=args.bursts,
                               requests=args.requests, concurrency=args.concurrency, streams=args.streams,
                               warmup=args.warmup, idle_s=args.idle, report=lambda row: print(
                                   f"burst {row['burst']:3d}: fds {row['fds']:4d}  RSS {row['rss_kb'] / 1024:6.1f} MB"
                                   f"  threads {row['threads']:3d}  5xx {row['5xx']}  client errors {row['errors']}"
                                   f"  fds over the baseline: {row['extra_fds'] or 'none'}",
                                   flush=True))
                elapsed = time.monotonic() - t0
                posts = post_bursts(c, url, run_id, args.post_bursts, args.requests)
                run = c.get(f"/api/runs/{run_id}").json()
                state = run["state"] + (f" ({run['message']})" if run["state"] == "failed" else "")
                still = capturing(c, run_id)
                if state not in ("done", "failed", "aborted"):
                    c.post(f"/api/runs/{run_id}/abort")
                if args.post_bursts:
                    deadline = time.monotonic() + 60
                    while c.get(f"/api/runs/{run_id}").json()["state"] not in ("done", "failed", "aborted") and \
                            time.monotonic() < deadline:
                        time.sleep(0.2)
                    events = c.get(f"/api/runs/{run_id}/events", params={"limit": 10_000}).json()
                    states = [RunState(e["payload"]["state"]) for e in events if e["type"] == "state"]
                    wrong = [(a.value, b.value) for a, b in zip(states, states[1:]) if b not in ALLOWED[a]]
                    gaps = [e["seq"] for e in events] != list(range(1, len(events) + 1))
                    for r in c.get("/api/runs", params={"limit": 1000}).json():
                        if r["state"] == "queued" and r["scheduled_for"]:
                            c.post(f"/api/runs/{r['id']}/abort")
            alive = service.poll() is None
        finally:
            for p in (service, sim):
                if p is not None:
                    p.terminate()
                    p.wait(60)
        log_text = (work / "service.log").read_text(errors="replace")
        log_lines = log_text.count("\n")
        send_warnings = log_text.count("socket.send() raised exception")
        if args.show_log:
            print(log_text[-3000:])
    print(f"baseline: fds {figures.baseline_fds}, RSS {figures.baseline_rss_kb / 1024:.1f} MB, "
          f"threads {figures.baseline_threads} (ulimit -n {args.nofile})")
    print(f"{args.bursts} bursts x ({args.requests} GETs + {args.streams} SSE) in {elapsed:.0f} s; "
          f"{len(figures.statuses)} answers, 5xx {figures.server_errors}, client errors {len(figures.errors)}"
          f"{' e.g. ' + figures.errors[0] if figures.errors else ''}")
    print(f"worst after a burst: fds {100 * figures.worst('fds'):+.1f} %, RSS {100 * figures.worst('rss_kb'):+.1f} %, "
          f"threads {100 * figures.worst('threads'):+.1f} %; run {state}{' (capturing)' if still else ''}; service alive {alive}; "
          f"service log {log_lines} lines, {send_warnings} 'socket.send() raised exception' "
          f"({send_warnings / max(1, (args.bursts + args.warmup) * args.streams):.2f} per dropped stream)")
    if args.post_bursts:
        print(f"{args.post_bursts} bursts x {args.requests} POSTs: {len(posts.statuses)} answers "
              f"{dict(sorted(Counter(posts.statuses).items()))}, 5xx {len(posts.server_errors)}, client errors "
              f"{len(posts.errors)}; the run then {len(states)} state events, disallowed transitions {wrong or 'none'}, "
              f"seq gaps {'yes' if gaps else 'none'}")
    met = (figures.server_errors == 0 and (not args.post_bursts or (not posts.server_errors and not posts.errors
                                                                   and not wrong and not gaps)) and not figures.errors and figures.worst("fds") <= 0.10
           and figures.worst("rss_kb") <= 0.10 and alive)
    print("targets met" if met else "targets NOT met")
    sys.exit(0 if met else 1)


if __name__ == "__main__":
    main()
