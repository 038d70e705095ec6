"""The harvesters backend for real, against the software GenTL producer viky.cti that the genicam wheel ships.

viky offers three devices (serials "0", "1", "2"; 400 x 400 by default; RGBa8 or Mono8; an
AcquisitionFrameRate) and no exposure, gain, trigger or temperature: the backend must run them
free, take the next frame, and say what is missing.
"""

from __future__ import annotations

from pathlib import Path

import genicam
import numpy as np
import pytest

from drivers.cameras import open_camera
from drivers.cameras.harvesters_backend import HarvestersCamera, list_devices
from drivers.errors import DeviceError, DeviceTimeout, FeatureUnavailable, IdentityError

VIKY = Path(genicam.__file__).parent / "viky.cti"
SERIALS = ("0", "1", "2")


@pytest.fixture(scope="module")
def cti() -> Path:
    assert VIKY.is_file(), f"the genicam wheel should ship {VIKY}"
    return VIKY


def url(cti: Path, serial: str) -> str:
    return f"gentl://{serial}?cti={cti}"


def test_viky_offers_three_devices(cti):
    assert sorted(d.serial for d in list_devices(cti)) == list(SERIALS)


@pytest.mark.parametrize("serial", SERIALS)
def test_each_device_opens_by_serial_and_says_what_it_lacks(cti, serial):
    with open_camera(url(cti, serial), name=f"v{serial}") as cam:
        info = cam.info
        assert info.serial == serial and info.model == "Viky" and info.vendor
        assert (info.width, info.height) == (400, 400)
        assert set(info.pixel_formats) == {"RGBa8", "Mono8"}
        assert cam.features == {"exposure": False, "gain": False, "pixel_format": True,
                                "software_trigger": False, "temperature": False, "frame_counter": True}
        assert cam.configure(exposure_us=5000.0, gain_db=2.0, strict=False) == ["exposure", "gain"]
        with pytest.raises(FeatureUnavailable, match=f"camera v{serial}: exposure"):
            cam.configure(exposure_us=5000.0)
        with pytest.raises(FeatureUnavailable, match="gain"):
            cam.configure(gain_db=2.0)
        with pytest.raises(FeatureUnavailable, match="pixel_format.*Mono12"):
            cam.configure(pixel_format="Mono12")
        assert cam.temperature_c() is None
        assert cam.link() is None  # a software producer: no GigE Vision stream channel in its node map
        frame = cam.capture(timeout_s=3.0)
        assert frame.image.shape == (400, 400) and frame.camera_serial == serial


def test_ten_frames_count_up_have_the_right_shape_and_are_copies(cti):
    with open_camera(url(cti, "0"), name="x", pixel_format="Mono8") as cam:
        frames, kept = [], []
        for _ in range(10):
            frame = cam.capture(timeout_s=3.0)
            if frames:  # the previous frame's array is untouched by this capture
                assert np.array_equal(frames[-1].image, kept[-1])
            frames.append(frame)
            kept.append(frame.image.copy())
    counters = [f.frame_counter for f in frames]
    assert all(b > a for a, b in zip(counters, counters[1:])), counters
    for frame, copy in zip(frames, kept):
        assert frame.image.dtype == np.uint8 and frame.image.shape == (400, 400)
        assert frame.image.flags.owndata and frame.image.flags.c_contiguous
        assert np.array_equal(frame.image, copy)  # still intact after the device was closed
        assert frame.pixel_format == "Mono8" and frame.counter_source == "device"
        assert frame.timestamp_source == "host"  # viky gives no buffer timestamps
        assert frame.exposure_us is None and frame.gain_db is None
        assert frame.metadata["incomplete_discarded"] == 0
    assert any(not np.array_equal(kept[0], k) for k in kept[1:])  # viky's ball moves: real, distinct frames


def test_rgba_frames_become_grey_and_say_so(cti):
    with open_camera(url(cti, "1")) as cam:
        assert cam.node_map.PixelFormat.value == "RGBa8"
        frame = cam.capture(3.0)
        assert frame.image.dtype == np.uint8 and frame.image.ndim == 2
        assert frame.pixel_format == "RGBa8" and frame.metadata["converted_from"] == "RGBa8"
        assert cam.configure(pixel_format="Mono8") == []
        mono = cam.capture(3.0)
    assert mono.pixel_format == "Mono8" and "converted_from" not in mono.metadata
    assert mono.frame_counter > frame.frame_counter  # the count goes on across the stream's restart


def test_a_timeout_is_a_device_timeout_naming_the_camera(cti):
    with open_camera(url(cti, "2"), name="z") as cam:
        cam.node_map.AcquisitionFrameRate.value = 1.0  # one frame a second
        cam.capture(timeout_s=3.0)  # just received one: the next is about 1 s away
        with pytest.raises(DeviceTimeout, match="camera z: no complete frame.*within 0.2 s"):
            cam.capture(timeout_s=0.2)


def test_three_devices_open_at_once_share_the_producer(cti):
    cams = [open_camera(url(cti, s), name=s) for s in SERIALS]
    try:
        frames = [cam.capture(3.0) for cam in cams]
        assert [f.camera_serial for f in frames] == list(SERIALS)
    finally:
        for cam in cams:
            cam.close()
    with open_camera(url(cti, "0")) as cam:  # the producer was reset and opens again
        assert cam.capture(3.0).image.shape == (400, 400)


def test_a_device_in_use_is_refused(cti):
    with open_camera(url(cti, "0")), pytest.raises(DeviceError, match="in use"):
        open_camera(url(cti, "0"))


def test_an_unknown_serial_is_an_identity_error_listing_the_devices(cti):
    with pytest.raises(IdentityError) as caught:
        open_camera(url(cti, "SN-404"), name="x")
    message = str(caught.value)
    assert message.startswith("camera x: no device with serial or user id 'SN-404'")
    for serial in SERIALS:
        assert f"serial '{serial}'" in message


def test_close_is_idempotent_and_a_closed_camera_refuses(cti):
    cam = HarvestersCamera("0", cti)
    with cam:
        cam.capture(3.0)
    cam.close()
    with pytest.raises(DeviceError, match="not open"):
        cam.capture(1.0)
    with pytest.raises(ValueError, match="timeout_s"), cam:
        cam.capture(-1)


def test_a_missing_producer_file_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        open_camera(f"gentl://0?cti={tmp_path / 'none.cti'}")


def test_without_cti_the_producers_of_genicam_gentl64_path_are_used(cti, monkeypatch):
    monkeypatch.setenv("GENICAM_GENTL64_PATH", str(cti.parent))
    with open_camera("gentl://1", name="y") as cam:
        assert cam.info.serial == "1"
    monkeypatch.setenv("GENICAM_GENTL64_PATH", "")
    with pytest.raises(FileNotFoundError, match="GENICAM_GENTL64_PATH"):
        open_camera("gentl://1")


def test_a_gige_node_map_gives_the_link_settings(monkeypatch):
    """viky.cti has no GigE Vision nodes: the node names a GigE producer's node map has, read through the
    same node reader the backend uses for every feature."""
    from drivers.cameras.harvesters_backend import HarvestersCamera

    node_map = {"GevSCPSPacketSize": 8192, "GevSCPD": 500, "GevTimestampTickFrequency": 125_000_000,
                "AcquisitionFrameRateAbs": 30.0, "PayloadSize": 1280 * 1024}
    cam = HarvestersCamera("0", None, name="x")
    monkeypatch.setattr(cam, "_read", lambda name, default=None: node_map.get(name, default))
    link = cam._link()
    assert (link.packet_size_bytes, link.packet_delay_ticks, link.frame_rate_hz, link.payload_bytes) == \
        (8192, 500, 30.0, 1280 * 1024)
    assert link.packet_delay_s == pytest.approx(4e-6) and link.nodes["frame_rate"] == "AcquisitionFrameRateAbs"
    del node_map["GevSCPSPacketSize"]
    assert cam._link() is None
