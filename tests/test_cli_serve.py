"""`mfns serve` out of the box: no station file, no tokens configured. It starts the simulated
paper station itself, keeps its runs under ./var/, and prints the URL and the tokens it made."""

from __future__ import annotations

import os
import re
import subprocess
import time
from pathlib import Path

import httpx

from service_helpers import free_port

ROOT = Path(__file__).resolve().parents[1]



def test_serve_without_arguments_runs_the_simulated_station_and_prints_url_and_tokens(tmp_path):
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("MFNS_")}
    proc = subprocess.Popen([str(ROOT / ".venv/bin/mfns"), "serve", "--port", str(port), "--sim-modbus-port", "0",
                             "--sim-control-port", "0", "--log-level", "warning"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not any(line.startswith("admin token:") for line in lines):
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line.rstrip("\n"))
        text = "\n".join(lines)
        assert f"http://127.0.0.1:{port}/" in text, text
        tokens = dict(re.findall(r"^(technician|admin) token: (\S+)$", text, re.M))
        assert set(tokens) == {"technician", "admin"} and tokens["technician"] != tokens["admin"]
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                health = httpx.get(url + "/api/health", timeout=2).json()
                break
            except httpx.HTTPError:
                time.sleep(0.2)
        assert health["stations"] == ["sim-paper"]  # its scenario, not its (random) port
        who = httpx.get(url + "/api/whoami", headers={"Authorization": f"Bearer {tokens['admin']}"}).json()
        assert who == {"name": "admin", "role": "admin"}
        assert httpx.get(url + "/", timeout=5).status_code == 200  # the UI
        assert (tmp_path / "var" / "runs.sqlite").is_file() and (tmp_path / "var" / "sim-station.toml").is_file()
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=60)
    # uvicorn shuts down on SIGTERM, then re-raises it: -15 is a clean stop here
    assert proc.returncode in (0, -15) and "Traceback" not in err, err[-2000:]


def _start_serve(tmp_path, port: int, env: dict) -> tuple[subprocess.Popen, str]:
    """``mfns serve`` with the simulated station on any free ports; its admin token once it answers."""
    proc = subprocess.Popen([str(ROOT / ".venv/bin/mfns"), "serve", "--port", str(port), "--sim-modbus-port", "0",
                             "--sim-control-port", "0", "--sim-brisk", "--log-level", "warning"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    token = None
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and token is None:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith("admin token:"):
            token = line.split(":", 1)[1].strip()
    assert token, "mfns serve printed no admin token"
    url = f"http://127.0.0.1:{port}"
    while time.monotonic() < deadline:
        try:
            httpx.get(url + "/api/health", timeout=2)
            break
        except httpx.HTTPError:
            time.sleep(0.2)
    return proc, token


def test_after_kill_9_and_a_restart_on_other_ports_the_run_is_interrupted_and_can_be_aborted(tmp_path):
    """Issue 14.2: with --sim-control-port 0 the port changes at each start; the station's name does not."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MFNS_")}
    port = free_port()
    proc, token = _start_serve(tmp_path, port, env)
    url = f"http://127.0.0.1:{port}"
    try:
        auth = {"Authorization": f"Bearer {token}"}
        run_id = httpx.post(url + "/api/runs", json={"config": {"skip": ["levelling", "laser_alignment"]}},
                            headers=auth).json()["id"]
        deadline = time.monotonic() + 60
        while httpx.get(f"{url}/api/runs/{run_id}", headers=auth).json()["state"] != "waiting_for_operator":
            assert time.monotonic() < deadline, "the run never waited for the operator"
            time.sleep(0.2)
        first_name = httpx.get(url + "/api/health").json()["stations"]
    finally:
        proc.kill()
        proc.wait(30)
        proc.stdout.close()
    port = free_port()
    proc, token = _start_serve(tmp_path, port, env)
    url = f"http://127.0.0.1:{port}"
    try:
        auth = {"Authorization": f"Bearer {token}"}
        assert httpx.get(url + "/api/health").json()["stations"] == first_name == ["sim-paper"]
        run = httpx.get(f"{url}/api/runs/{run_id}", headers=auth).json()
        assert run["state"] == "interrupted" and "waiting_for_operator" in run["message"]
        r = httpx.post(f"{url}/api/runs/{run_id}/abort", headers=auth)
        assert r.status_code == 200, r.text
        deadline = time.monotonic() + 60
        while httpx.get(f"{url}/api/runs/{run_id}", headers=auth).json()["state"] != "aborted":
            assert time.monotonic() < deadline, "the interrupted run was never aborted"
            time.sleep(0.2)
    finally:
        proc.terminate()
        proc.wait(60)
        proc.stdout.close()
