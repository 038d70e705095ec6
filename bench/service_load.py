"""Load on the service while a run captures (issue 8's load figures).

Three processes on 127.0.0.1, as on a station: the simulated station (`mfns sim`, paper scenario
at its real turntable speed), the service (`mfns serve --station`), and this client. Two runs of
the same configuration: one without load, one with 50 SSE subscribers and 20 API reads a second
for 60 s (tests/load_client.py). Printed: events lost or reordered per subscriber, read latency
percentiles, and the turntable-capture step's duration in both runs.

    .venv/bin/python bench/service_load.py [--frames 8] [--subscribers 50] [--rate 20] [--seconds 60]

Targets (issue 8): nothing lost or reordered, p99 < 100 ms, capture time within 10 %.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from datetime import datetime
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from load_client import load  # noqa: E402

TOKEN = "bench-admin-token-0123456789"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_http(url: str, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if httpx.get(url, timeout=2).status_code < 500:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise SystemExit(f"{url} did not come up")


def capture_seconds(client: httpx.Client, run_id: str) -> float:
    events = client.get(f"/api/runs/{run_id}/events", params={"limit": 10000}).json()
    t = {e["type"]: datetime.fromisoformat(e["time"]) for e in events
         if e["type"] in ("step_started", "step_finished") and e["payload"].get("step") == "turntable_capture"}
    return (t["step_finished"] - t["step_started"]).total_seconds()


def one_run(client: httpx.Client, url: str, config: dict, load_args: dict | None) -> tuple[str, float, object]:
    run_id = client.post("/api/runs", json={"config": config}).json()["id"]
    result: dict = {}
    loader = None
    if load_args is not None:
        station = client.get("/api/stations").json()[0]["name"]
        reads = [f"/api/runs/{run_id}", f"/api/stations/{station}/devices", "/api/runs?limit=20",
                 f"/api/runs/{run_id}/events?after=0&limit=50", f"/api/stations/{station}"]
        loader = threading.Thread(target=lambda: result.update(figures=asyncio.run(
            load(url, TOKEN, run_id, reads, **load_args))), daemon=True)
        loader.start()
    deadline = time.monotonic() + 60
    while not client.get(f"/api/runs/{run_id}").json()["prompt"] and time.monotonic() < deadline:
        time.sleep(0.2)
    client.post(f"/api/runs/{run_id}/confirm", json={"step": "preparation", "inputs": {}})
    while client.get(f"/api/runs/{run_id}").json()["state"] not in ("done", "failed", "aborted"):
        time.sleep(0.5)
    if loader is not None:
        loader.join(900)
    return run_id, capture_seconds(client, run_id), result.get("figures")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=8, help="turntable frames per camera")
    ap.add_argument("--subscribers", type=int, default=50)
    ap.add_argument("--rate", type=float, default=20.0, help="API reads per second")
    ap.add_argument("--seconds", type=float, default=60.0, help="how long the reads go on")
    args = ap.parse_args()
    mfns = str(ROOT / ".venv/bin/mfns")
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        sf = tmp_path / "station.toml"
        sim = subprocess.Popen([mfns, "sim", "--scenario", "paper", "--station-file", str(sf), "--modbus-port", "0",
                                "--control-port", "0"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port = free_port()
        env = {**os.environ, "MFNS_TOKENS": json.dumps([{"name": "bench", "role": "admin", "token": TOKEN}]),
               "MFNS_DB": str(tmp_path / "runs.sqlite"), "MFNS_RUNS_ROOT": str(tmp_path / "runs")}
        service = None
        try:
            deadline = time.monotonic() + 60
            while not sf.exists() and time.monotonic() < deadline:
                time.sleep(0.2)
            service = subprocess.Popen([mfns, "serve", "--station", str(sf), "--port", str(port), "--log-level",
                                        "warning"], env=env, cwd=tmp_path, stdout=subprocess.DEVNULL,
                                       stderr=subprocess.DEVNULL)
            url = f"http://127.0.0.1:{port}"
            wait_http(url + "/api/health")
            config = {"skip": ["levelling", "laser_alignment", "free_frames"], "turntable_frames_per_camera": args.frames}
            with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60) as client:
                client.post(f"/api/stations/{client.get('/api/stations').json()[0]['name']}/home")
                _, quiet_s, _ = one_run(client, url, config, None)
                run_id, loaded_s, figures = one_run(client, url, config, {
                    "subscribers": args.subscribers, "rate_per_s": args.rate, "duration_s": args.seconds,
                    "timeout_s": 900})
                stored = [e["seq"] for e in client.get(f"/api/runs/{run_id}/events", params={"limit": 10000}).json()]
        finally:
            for p in (service, sim):
                if p is not None:
                    p.terminate()
                    p.wait(60)
    intact = sum(seqs == stored for seqs in figures.sequences)
    ok = [s for s in figures.statuses if s == 200]
    print(f"subscribers: {len(figures.sequences)}, each with all {len(stored)} events in order: {intact}")
    print(f"reads: {len(figures.statuses)} ({len(ok)} answered 200), errors {len(figures.errors)}")
    print(f"read latency: p50 {figures.percentile_ms(50):.1f} ms, p95 {figures.percentile_ms(95):.1f} ms, "
          f"p99 {figures.percentile_ms(99):.1f} ms, max {1000 * max(figures.latencies_s):.1f} ms")
    print(f"turntable capture: {quiet_s:.1f} s unloaded, {loaded_s:.1f} s loaded ({100 * (loaded_s / quiet_s - 1):+.1f} %)")
    met = intact == len(figures.sequences) and figures.percentile_ms(99) < 100 and abs(loaded_s / quiet_s - 1) <= 0.10
    print("targets met" if met else "targets NOT met")
    sys.exit(0 if met else 1)


if __name__ == "__main__":
    main()
