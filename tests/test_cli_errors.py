"""Issue 14.6/14.7: every CLI error is one line naming the problem and the file (or the port, or
the variable); no traceback reaches a user. The real ``mfns`` in a subprocess."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MFNS = str(ROOT / ".venv/bin/mfns")


def mfns(*args: str, env: dict | None = None, cwd: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if not k.startswith("MFNS_")}
    return subprocess.run([MFNS, *args], env={**base, **(env or {})}, cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


def one_line(done: subprocess.CompletedProcess) -> str:
    assert done.returncode != 0
    assert "Traceback" not in done.stderr and "Traceback" not in done.stdout, done.stderr[-3000:]
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, done.stderr
    return lines[0]


@pytest.fixture
def nested(tmp_path) -> Path:
    folder = tmp_path / "nested"
    folder.mkdir()
    (folder / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
    return folder


def test_solve_on_a_deeply_nested_manifest_is_one_line_naming_the_file(nested, tmp_path):
    line = one_line(mfns("solve", str(nested), "--out", str(tmp_path / "out")))
    assert str(nested / "manifest.json") in line and "nested too deeply" in line


def test_validate_on_a_deeply_nested_manifest_is_one_line_naming_the_file(nested):
    line = one_line(mfns("validate", str(nested)))
    assert str(nested / "manifest.json") in line and "nested too deeply" in line


def test_navigate_with_a_deeply_nested_result_names_the_file_without_a_traceback(tmp_path):
    result = tmp_path / "result.json"
    result.write_text("[" * 100_000 + "]" * 100_000)
    beacons = tmp_path / "beacons.csv"
    beacons.write_text("id,x_mm,y_mm,z_mm\n1,0,0,0\n")
    done = mfns("navigate", "--result", str(result), "--beacons", str(beacons), "--frame", f"x={tmp_path / 'x.png'}")
    assert done.returncode != 0 and "Traceback" not in done.stderr, done.stderr[-3000:]
    assert "result.json" in done.stderr and ("nested too deeply" in done.stderr or "not valid JSON" in done.stderr)


def test_solve_on_cameras_declared_32768_squared_names_the_size_mismatch(tmp_path, rendered_capture):
    folder = tmp_path / "capture"
    shutil.copytree(rendered_capture("paper", 1), folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    for cam in manifest["cameras"]:
        cam["width"] = cam["height"] = 32768
    (folder / "manifest.json").write_text(json.dumps(manifest))
    line = one_line(mfns("solve", str(folder), "--out", str(tmp_path / "out")))
    assert str(folder / "manifest.json") in line and "declared 32768 x 32768" in line and "1280 x 1024" in line
    assert "usable frames" not in line


def test_serve_with_tokens_that_are_not_json_is_one_line_naming_the_variable(tmp_path):
    line = one_line(mfns("serve", env={"MFNS_TOKENS": "not json"}, cwd=tmp_path, timeout=60))
    assert "MFNS_TOKENS" in line and "JSON" in line


@pytest.fixture
def busy_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def test_serve_on_a_busy_port_is_one_line_naming_the_port_and_the_option(tmp_path, busy_port):
    line = one_line(mfns("serve", "--port", str(busy_port), cwd=tmp_path, timeout=60))
    assert f"port {busy_port}" in line and "--port" in line
    line = one_line(mfns("serve", "--port", "0", "--sim-modbus-port", str(busy_port), cwd=tmp_path, timeout=60))
    assert f"port {busy_port}" in line and "--sim-modbus-port" in line


def test_sim_on_a_busy_port_is_one_line_naming_the_port_and_the_option(tmp_path, busy_port):
    line = one_line(mfns("sim", "--control-port", str(busy_port), "--modbus-port", "0",
                         "--station-file", str(tmp_path / "s.toml"), timeout=60))
    assert f"port {busy_port}" in line and "--control-port" in line
