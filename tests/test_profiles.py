"""Turntable profiles as data (drivers/profiles/*.toml, drivers/turntable_profile.py): the project's map is
the profile ``mfns``; the codecs are pymodbus's and agree with an independent ``struct`` encoding; unknown
keys and impossible combinations are refused naming the key; the station file names a profile (by name
or by a path relative to it); ``mfns sim --turntable-profile`` serves it and writes a station file that
names it.
"""

from __future__ import annotations

import asyncio
import copy
import signal
import struct
import subprocess
import time
import tomllib
from pathlib import Path

import pytest

from drivers.station_file import StationFileError, load_station, parse_station
from drivers.turntable import ModbusExceptionReply, Turntable, TurntableLimits
from drivers.turntable_profile import (
    PROFILE_DIR,
    FieldSpec,
    ProfileError,
    load_profile,
    parse_profile,
    profile_names,
    read_plan,
    write_plan,
)
from drivers.turntable_protocol import Coil, Holding, Input, StatusBit, encode_angle, encode_speed
from test_station_file import STATION

ROOT = Path(__file__).resolve().parents[1]
FOREIGN = ["float-coils", "counts-per-axis", "target-write"]


def raw(name: str) -> dict:
    return tomllib.loads((PROFILE_DIR / f"{name}.toml").read_text())


def refused(data: dict, key: str) -> str:
    with pytest.raises(ProfileError) as info:
        parse_profile(data, "test.toml")
    assert key in str(info.value), str(info.value)
    return str(info.value)


def test_shipped_profiles_load_and_mfns_is_hardware_md():
    assert set(profile_names()) >= {"mfns", *FOREIGN}
    p = load_profile("mfns")
    f = p.fields
    assert (f.target_main.table, f.target_main.address, f.target_aux.address) == ("holding", Holding.TARGET_MAIN,
                                                                                 Holding.TARGET_AUX)
    assert (f.speed_main.address, f.speed_aux.address, f.command.address, f.sequence.address) == (
        Holding.SPEED_MAIN, Holding.SPEED_AUX, Holding.COMMAND, Holding.SEQUENCE)
    assert (f.position_main.table, f.position_main.address, f.status.address, f.fault_code.address,
            f.model_id.address, f.firmware.address) == ("input", Input.POSITION_MAIN, Input.STATUS,
                                                        Input.FAULT_CODE, Input.MODEL_ID, Input.FIRMWARE)
    assert (f.laser.table, f.laser.address, f.estop.address) == ("coil", Coil.LASER, Coil.EMERGENCY_STOP)
    # the mfns codec is HARDWARE.md's: int32 high word first in 1e-4 degree and 1e-3 degree/s
    for deg in (0.0, 123.4567, -45.0001, 359.9999, -360.0):
        assert f.target_main.encode(deg) == encode_angle(deg) and f.position_aux.decode(encode_angle(deg)) == deg
    assert f.speed_main.encode(20.0) == encode_speed(20.0)
    # and its status bits are the project's
    for bit in StatusBit:
        assert p.decode_status(int(bit)) == bit and p.encode_status(bit) == int(bit)
    assert read_plan(p, ["position_main", "position_aux", "status", "fault_code"]) == [("input", 0, 6)]


def test_foreign_codecs_agree_with_struct():
    fc = load_profile("float-coils").fields
    hi, lo = struct.unpack(">HH", struct.pack(">f", 123.25))
    assert fc.position_main.encode(123.25) == [lo, hi]  # low word first
    assert fc.position_main.decode([lo, hi]) == 123.25
    cp = load_profile("counts-per-axis").fields
    counts = round(90.0 / (360.0 / 2**20))  # 2**20 counts a turn
    hi, lo = struct.unpack(">HH", struct.pack(">i", counts))
    swap = lambda r: ((r & 0xFF) << 8) | (r >> 8)  # noqa: E731
    assert cp.target_main.encode(90.0) == [swap(hi), swap(lo)]  # bytes of each register swapped
    assert cp.position_aux.decode([swap(hi), swap(lo)]) == pytest.approx(90.0, abs=1e-12)
    assert cp.speed_main.encode(6.0) == [swap(0), swap(100)]  # 6 deg/s = 1 rpm = 100 x 0.01 rpm
    tw = load_profile("target-write").fields
    hi, lo = struct.unpack(">HH", struct.pack(">i", -3600 * 45))
    assert tw.target_aux.encode(-45.0) == [lo, hi]  # arcseconds, low word first
    assert tw.fault_code.encode_raw(-3) == [0xFFFD]  # int16 fault codes
    with pytest.raises(ValueError):
        FieldSpec(table="holding", address=0, type="int16", scale=0.01, unit="deg").encode(400.0)


def test_foreign_status_bits_map_to_the_projects_flags():
    fc = load_profile("float-coils")
    assert fc.decode_status(1 << 8 | 1 << 0) == StatusBit.HOMED | StatusBit.IN_POSITION
    assert fc.decode_status(1 << 15 | 1 << 9) == StatusBit.FAULT | StatusBit.ESTOP_LATCHED
    cp = load_profile("counts-per-axis")
    assert cp.decode_status(0b01) == StatusBit(0)  # main homed, aux not: not homed
    assert cp.decode_status(0b11) == StatusBit.HOMED
    assert cp.encode_status(StatusBit(0), homed_axes={"aux"}) == 0b10
    assert cp.fault_kind(105).name == "NOT_HOMED" and cp.fault_kind(7) is None
    assert read_plan(load_profile("target-write"), ["position_main", "position_aux", "status", "fault_code"]) == [
        ("input", 0, 5), ("discrete", 32, 8)]


def test_writes_put_speeds_before_the_target_that_starts_the_move():
    p = load_profile("float-coils")
    chunks = write_plan(p, {n: p.field(n).encode(1.0) for n in ("target_main", "target_aux", "speed_main",
                                                                 "speed_aux")})
    assert [(c.address, c.names) for c in chunks] == [(110, ("speed_main", "speed_aux")),
                                                       (100, ("target_main", "target_aux"))]


@pytest.mark.parametrize("edit, key", [
    (lambda d: d.update(colour="red"), "colour"),
    (lambda d: d["fields"]["target_main"].update(tabel="holding"), "fields.target_main.tabel"),
    (lambda d: d["fields"]["target_main"].update(table="input"), "fields.target_main"),
    (lambda d: d["fields"]["position_main"].update(table="coil", type="uint16", unit="", scale=1.0),
     "fields.position_main"),
    (lambda d: d["fields"]["target_main"].update(unit="deg/s"), "fields.target_main.unit"),
    (lambda d: d["fields"]["speed_aux"].update(unit="furlong"), "fields.speed_aux.unit"),
    (lambda d: d["fields"]["target_aux"].update(type="int16"), "fields.target_aux"),  # 95 deg in 1e-4 > int16
    (lambda d: d["fields"]["target_aux"].update(address=1), "fields.target_aux"),  # overlaps target_main
    (lambda d: d["fields"]["laser"].update(table="discrete"), "fields.laser"),
    (lambda d: d["fields"]["status"].update(type="float32"), "fields.status"),
    (lambda d: d["fields"].pop("command"), "fields.command"),
    (lambda d: d["commands"]["codes"].pop("home"), "commands.codes.home"),
    (lambda d: d["commands"]["codes"].update(jump=9), "commands.codes.jump"),
    (lambda d: d["commands"]["codes"].update(stop=1), "commands.codes"),  # two actions share a code
    (lambda d: d["commands"].update(scheme="coils"), "commands.codes"),
    (lambda d: d["commands"].update(scheme="teleport"), "commands.scheme"),
    (lambda d: d.update(homing="per_axis"), "commands.codes.home"),
    (lambda d: d["status"].update(fault=0), "status"),  # bit 0 is homed already
    (lambda d: d["status"].pop("homed"), "status"),
    (lambda d: d["limits"].update(aux_deg=[10.0, -10.0]), "limits.aux_deg"),
    (lambda d: d["faults"].update(drive_fault=1), "faults"),
])
def test_impossible_profiles_are_refused_naming_the_key(edit, key):
    data = copy.deepcopy(raw("mfns"))
    edit(data)
    refused(data, key)


def test_coil_commands_may_not_sit_on_the_laser_coil():
    data = copy.deepcopy(raw("float-coils"))
    data["commands"]["coils"]["home"] = 20
    refused(data, "commands.coils.home")


def test_unknown_profile_names_the_key_and_the_shipped_ones(tmp_path):
    with pytest.raises(ProfileError, match=r"turntable.profile: no profile 'acme'.*mfns"):
        load_profile("acme")
    with pytest.raises(ProfileError, match="no such turntable profile"):
        load_profile(tmp_path / "missing.toml")


def test_the_station_file_names_a_profile_by_name_or_by_path(tmp_path):
    base = tomllib.loads(STATION)
    assert parse_station(base).turntable.profile == "mfns"
    named = copy.deepcopy(base)
    named["turntable"]["profile"] = "float-coils"
    assert parse_station(named).turntable.profile == "float-coils"
    bad = copy.deepcopy(base)
    bad["turntable"]["profile"] = "acme"
    with pytest.raises(StationFileError, match=r"turntable.profile: .*no profile 'acme'"):
        parse_station(bad)
    # the station's limits must lie within the controller's (counts-per-axis: main +-270 deg)
    beyond = copy.deepcopy(base)
    beyond["turntable"]["profile"] = "counts-per-axis"
    with pytest.raises(StationFileError, match=r"turntable.*main_limits_deg.*exceeds the controller's limits"):
        parse_station(beyond)
    # a profile file next to the station file, named by a relative path; an invalid one names its key
    (tmp_path / "profiles").mkdir()
    text = (PROFILE_DIR / "target-write.toml").read_text().replace('name = "target-write"', 'name = "our-table"')
    (tmp_path / "profiles" / "our-table.toml").write_text(text)
    station = STATION.replace('[turntable]\n', '[turntable]\nprofile = "profiles/our-table.toml"\n').replace(
        "aux_limits_deg = [-95.0, 95.0]", "aux_limits_deg = [-90.0, 90.0]")
    (tmp_path / "station.toml").write_text(station)
    sf = load_station(tmp_path / "station.toml")
    assert load_profile(sf.turntable.profile).name == "our-table"
    (tmp_path / "profiles" / "our-table.toml").write_text(text.replace("[limits]", "[limits]\nmain_dge = 1"))
    with pytest.raises(StationFileError, match="limits.main_dge"):
        load_station(tmp_path / "station.toml")


def test_mfns_sim_serves_a_foreign_profile_and_its_station_file_names_it(tmp_path):
    path = tmp_path / "sim.toml"
    proc = subprocess.Popen([str(ROOT / ".venv/bin/mfns"), "sim", "--scenario", "paper", "--modbus-port", "0",
                             "--control-port", "0", "--station-file", str(path), "--turntable-profile",
                             "counts-per-axis"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if line.startswith("station file:") or not line:
                break
        assert "turntable profile: counts-per-axis\n" in lines, lines
        sf = load_station(path)
        t = sf.turntable
        assert t.profile == "counts-per-axis" and t.expected_models == [0x00C3]
        assert t.main_limits_deg == (-270.0, 270.0)  # the scenario's +-360 within the controller's +-270
        limits = TurntableLimits(t.main_limits_deg, t.aux_limits_deg, t.max_speed_deg_s, t.accel_deg_s2, t.settle_s)

        async def scenario():
            async with Turntable.from_url(t.url, limits, profile=t.profile,
                                          expected_models=t.expected_models) as table:
                assert table.identity.model_id == 0x00C3
                status = await table.read_status()
                assert not status.fault and abs(status.main_deg) < 0.01
                # the mfns driver on this wire is refused at once: the identity is not where it looks
                with pytest.raises(ModbusExceptionReply, match="ILLEGAL DATA ADDRESS"):
                    async with Turntable.from_url(t.url, limits, request_timeout_s=0.5, retries=0):
                        pass
        asyncio.run(asyncio.wait_for(scenario(), 30.0))  # (leakcheck's run would see the simulator's process)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    unknown = subprocess.run([str(ROOT / ".venv/bin/mfns"), "sim", "--turntable-profile", "acme",
                              "--station-file", str(tmp_path / "x.toml")], capture_output=True, text=True, timeout=60)
    assert unknown.returncode == 2 and "no profile 'acme'" in unknown.stderr


def test_a_whole_cpc_run_on_a_foreign_profile_and_dialect_agrees_with_the_truth(finished_run):
    """float-coils (float32 low word first, coil commands) and inclino-g (g, CRLF, turned axes): the
    whole sequence, levelling to report, with the simulated technician, through the drivers only
    (the shared run of tests/conftest.py)."""
    import numpy as np

    from solver.dataset import load_dataset, load_result
    from solver.frames import rotation_error_body_deg

    assert finished_run["state"] == "done", finished_run["message"]
    wire = finished_run["wire"]
    assert wire["station_file"] == ["float-coils", "inclino-g"] and wire["profile"] == "float-coils"
    assert len(wire["turntable"]["move_requests"]) >= 3 * finished_run["frames_per_camera"]
    assert [1, True] in wire["turntable"]["commands"]  # moves accepted, given on the move coil
    assert {"ID", "RD"} <= set(wire["accelerometer_received"])  # the foreign dialect on the wire
    outputs = finished_run["outputs"]
    assert outputs["levelling"]["within_tolerance"] and outputs["laser_alignment"]["within_tolerance"]
    folder = finished_run["folder"]
    truth, result = load_dataset(folder / "dataset").truth_result(), load_result(folder / "result.json")
    for cid, cam in result.cameras.items():
        t = truth.cameras[cid]
        rot = rotation_error_body_deg(np.array(cam.rotation_cam_to_body), np.array(t.rotation_cam_to_body))
        pos = np.array(cam.position_in_body_mm) - np.array(t.position_in_body_mm)
        assert np.all(np.abs(rot) < 4 * np.array(cam.sigma.rotation_body_deg)), (cid, rot)
        assert np.all(np.abs(pos) < 4 * np.array(cam.sigma.position_in_body_mm)), (cid, pos)
    assert outputs["verify"]["max_rms_px"] < 0.3


def test_expected_models_default_to_the_profiles():
    base = tomllib.loads(STATION)
    assert parse_station(base).turntable.expected_models == [0x0902]  # mfns: a 902E-class table, as before
    foreign = copy.deepcopy(base)
    foreign["turntable"].update(profile="float-coils", aux_limits_deg=[-95.0, 95.0])
    assert parse_station(foreign).turntable.expected_models == [0x0A17]
    foreign["turntable"]["expected_models"] = [7]
    assert parse_station(foreign).turntable.expected_models == [7]
