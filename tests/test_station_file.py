"""The station file: devices by URL, limits, nominal geometry; every error names the key."""

from __future__ import annotations

import pytest

from drivers.station_file import StationFileError, dump_station, load_station, parse_station
from drivers.urls import parse_device_url
from solver.planning import plan_camera

STATION = """
name = "bench-1"

[turntable]
url = "modbus-rtu:///dev/ttyUSB0?baud=115200&unit=1"
mount_height_mm = 107.8
main_limits_deg = [-360.0, 360.0]
aux_limits_deg = [-95.0, 95.0]

[accelerometer]
url = "serial:///dev/ttyACM0?baud=115200"

[cameras.x]
url = "gentl://DH1310-X?cti=/opt/daheng/GxGVTL.cti"
nominal_euler_213_deg = [0.0, -90.0, 0.0]
nominal_position_mm = [76.0, -37.0, 79.0]
[cameras.x.nominal_intrinsics]
fx = 1600.0
fy = 1600.0
cx = 639.5
cy = 511.5

[cameras.y]
url = "gentl://DH1310-Y?cti=/opt/daheng/GxGVTL.cti"
nominal_euler_213_deg = [90.0, 0.0, 0.0]
nominal_position_mm = [-33.0, 76.0, 77.0]
[cameras.y.nominal_intrinsics]
fx = 1600.0
fy = 1600.0
cx = 639.5
cy = 511.5

[cameras.z]
url = "gentl://DH1310-Z?cti=/opt/daheng/GxGVTL.cti"
nominal_euler_213_deg = [0.0, 0.0, 0.0]
nominal_position_mm = [34.0, 31.0, 120.0]
[cameras.z.nominal_intrinsics]
fx = 1610.0
fy = 1610.0
cx = 639.5
cy = 511.5

[board]
type = "checkerboard"
inner_corners = [11, 8]
square_mm = 15.0

[board_placement]
r_wt_w_mm = [50.0, 30.0, -680.0]
"""


def write(tmp_path, text):
    p = tmp_path / "station.toml"
    p.write_text(text)
    return p


def test_a_full_station_file_loads_and_plans(tmp_path):
    station = load_station(write(tmp_path, STATION))
    assert station.turntable.expected_models == [0x0902]
    assert parse_device_url(station.cameras["x"].url).host == "DH1310-X"
    geometry = station.geometry()
    assert len(plan_camera(geometry, "z").readings_deg) == 11


def test_round_trip_through_toml(tmp_path):
    station = load_station(write(tmp_path, STATION))
    again = load_station(write(tmp_path, dump_station(station)))
    assert again == station


@pytest.mark.parametrize("edit, key", [
    (("mount_height_mm = 107.8", "mount_hieght_mm = 107.8"), "turntable.mount_hieght_mm"),
    (("mount_height_mm = 107.8", "mount_height_mm = -1.0"), "turntable.mount_height_mm"),
    (('url = "serial:///dev/ttyACM0?baud=115200"', 'url = "serial://"'), "accelerometer.url"),
    (('url = "modbus-rtu:///dev/ttyUSB0?baud=115200&unit=1"', 'url = "http://x"'), "turntable.url"),
    (("aux_limits_deg = [-95.0, 95.0]", "aux_limits_deg = [95.0, -95.0]"), "turntable"),
    (("square_mm = 15.0", "square_mm = nan"), "board.square_mm"),
])
def test_errors_name_the_file_and_the_key(tmp_path, edit, key):
    path = write(tmp_path, STATION.replace(*edit))
    with pytest.raises(StationFileError) as err:
        load_station(path)
    assert str(path) in str(err.value) and key in str(err.value)


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(StationFileError, match="no such station file"):
        load_station(tmp_path / "nope.toml")
    with pytest.raises(StationFileError, match="TOML"):
        load_station(write(tmp_path, "name = [unclosed"))
    with pytest.raises(StationFileError, match="cameras"):
        parse_station({"name": "x"})
