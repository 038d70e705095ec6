"""Issue 14.9: a station file is validated where it enters: a name that could be a path, a camera
of a size no image could have."""

from __future__ import annotations

import pytest

from drivers.station_file import StationFileError, dump_station, load_station, parse_station
from simulators.station import StationThread
from service_helpers import brisk


@pytest.fixture(scope="module")
def good() -> dict:
    with StationThread(brisk("paper", 2), 2) as st:
        return st.station_file().model_dump(mode="json", exclude_none=True)


@pytest.mark.parametrize("name", ["../../evil", "a/b", "", ".hidden", "x" * 65, "sp ace", "evil\\x"])
def test_a_station_name_that_could_be_a_path_is_refused_naming_the_key(good, name, tmp_path):
    with pytest.raises(StationFileError, match=r"lab\.toml: name"):
        parse_station({**good, "name": name}, "lab.toml")


@pytest.mark.parametrize("name", ["sim-paper", "lab-a", "bench_1", "A1.b"])
def test_ordinary_station_names_are_accepted(good, name):
    assert parse_station({**good, "name": name}).name == name


@pytest.mark.parametrize("key,value", [("width", 1_000_000_000), ("height", 70_000), ("width", 0)])
def test_a_camera_of_an_impossible_size_is_refused_naming_the_camera(good, key, value):
    data = {**good, "cameras": {cid: dict(c) for cid, c in good["cameras"].items()}}
    data["cameras"]["x"][key] = value
    with pytest.raises(StationFileError, match=rf"lab\.toml: cameras\.x\.{key}"):
        parse_station(data, "lab.toml")


def test_the_written_file_round_trips(good, tmp_path):
    path = tmp_path / "lab.toml"
    path.write_text(dump_station(parse_station(good)))
    assert load_station(path).name == good["name"]
