"""Uploading a capture folder as a zip and solving it: a good one, corrupt images, and hostile zips."""

from __future__ import annotations

import io
import json
import shutil
import stat
import zipfile

import pytest

from service.settings import Role
from service_helpers import ServiceThread, brisk
from simulators.station import StationThread


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    with StationThread(brisk("paper", 8), 8) as st, \
            ServiceThread(tmp_path_factory.mktemp("uploads"), [st.station_file()], max_upload_bytes=300_000_000) as s:
        yield s


def zipped(folder, *, top="capture", extra=None, mangle=None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                rel = path.relative_to(folder).as_posix()
                data = path.read_bytes()
                if mangle is not None:
                    data = mangle(rel, data)
                z.writestr(f"{top}/{rel}" if top else rel, data)
        for name, data in (extra or {}).items():
            z.writestr(name, data)
    return buf.getvalue()


def post(c, body, method="joint"):
    return c.post("/api/uploads/solve", params={"method": method}, content=body,
                  headers={"Content-Type": "application/zip"}, timeout=300)


def test_an_uploaded_capture_is_solved_and_corrupt_frames_are_rejected_with_the_reason(svc, rendered_capture):
    folder = rendered_capture("paper", 1)
    manifest = json.loads((folder / "manifest.json").read_text())
    victims = [f["file"] for f in manifest["frames"][:2]]

    def mangle(rel, data):
        if rel == victims[0]:
            return data[: len(data) // 3]  # truncated
        if rel == victims[1]:
            return b"not a png at all" * 100
        return data

    with svc.client(Role.technician) as c:
        good = post(c, zipped(folder, top=None))
        assert good.status_code == 200, good.text
        result = good.json()
        assert set(result["cameras"]) == {"x", "y", "z"} and result["rejected_frames"] == {}
        bad = post(c, zipped(folder, mangle=mangle))
        assert bad.status_code == 200, bad.text
        rejected = bad.json()["rejected_frames"]
        ids = {f["file"]: f["id"] for f in manifest["frames"]}
        assert set(rejected) == {ids[v] for v in victims}
        assert all("sha256" in reason or "image" in reason or "PNG" in reason for reason in rejected.values()), rejected
        assert bad.headers["X-Rejected-Frames"] == "2"


@pytest.mark.parametrize("name", ["../escape.txt", "/etc/passwd-copy", "a/../../b", "C:evil"])
def test_a_zip_entry_outside_the_folder_is_refused_before_anything_is_written(svc, tmp_path, name):
    with svc.client(Role.technician) as c:
        r = post(c, zipped(tmp_path, top=None, extra={"manifest.json": "{}", name: "x"}))
    assert r.status_code == 422 and "relative paths" in r.json()["message"]
    uploads = svc.settings.runs_root.parent / "uploads"
    assert not (uploads.parent / "escape.txt").exists()


def test_symlinks_garbage_bombs_and_wrong_types_are_refused(svc, tmp_path):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        info = zipfile.ZipInfo("manifest.json")
        info.external_attr = (stat.S_IFLNK | 0o777) << 16
        z.writestr(info, "/etc/passwd")
    with svc.client(Role.technician) as c:
        r = post(c, buf.getvalue())
        assert r.status_code == 422 and "symbolic link" in r.json()["message"]
        r = post(c, b"PK\x03\x04 this is no zip")
        assert r.status_code == 422 and "not a zip" in r.json()["message"]
        bomb = io.BytesIO()  # 700 MB of zeros, under a megabyte zipped; the service's limit unpacked is 600 MB
        with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z, z.open("manifest.json", "w", force_zip64=True) as f:
            for _ in range(700):
                f.write(bytes(1_000_000))
        r = post(c, bomb.getvalue())
        assert r.status_code == 422 and "unpacks to" in r.json()["message"], r.text
        r = c.post("/api/uploads/solve", content=b"{}", headers={"Content-Type": "application/json"})
        assert r.status_code == 415
        r = post(c, zipped(tmp_path, top=None, extra={"manifest.json": '{"format": "nope"}'}))
        assert r.status_code == 422 and "manifest" in r.json()["message"]
    with svc.client(Role.viewer) as c:
        assert post(c, b"").status_code == 403


# --- issue 14: hostile uploads answer 422 with the reason, bounded, without server paths --------

def _patched_png_header(data: bytes, width: int, height: int) -> bytes:
    """The same PNG with its IHDR claiming ``width`` x ``height`` (the pixels stay small)."""
    return data[:16] + width.to_bytes(4, "big") + height.to_bytes(4, "big") + data[24:]


def _capture_zip(folder, *, frames=None, manifest_edit=None) -> bytes:
    """The capture zipped, with ``frames`` {file: new bytes} (their sha256 updated in the manifest)."""
    import hashlib

    manifest = json.loads((folder / "manifest.json").read_text())
    frames = frames or {}
    for f in manifest["frames"]:
        if f["file"] in frames:
            f["sha256"] = hashlib.sha256(frames[f["file"]]).hexdigest()
    if manifest_edit is not None:
        manifest_edit(manifest)
    text = json.dumps(manifest)
    return zipped(folder, mangle=lambda rel, data: text.encode() if rel == "manifest.json" else frames.get(rel, data))


def _no_server_path(svc, message: str) -> None:
    root = str(svc.settings.runs_root.parent)
    assert root not in message and "uploads/" not in message and "/tmp" not in message, message


def test_a_frame_whose_header_claims_32768_squared_is_rejected_before_it_is_decoded(svc, rendered_capture):
    import resource

    folder = rendered_capture("paper", 1)
    manifest = json.loads((folder / "manifest.json").read_text())
    victim = manifest["frames"][0]["file"]
    huge = _patched_png_header((folder / victim).read_bytes(), 32768, 32768)
    peak_before_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with svc.client(Role.technician) as c:
        r = post(c, _capture_zip(folder, frames={victim: huge}))
    assert r.status_code == 200, r.text
    reason = r.json()["rejected_frames"][manifest["frames"][0]["id"]]
    assert "32768 x 32768" in reason and "1280 x 1024" in reason, reason
    _no_server_path(svc, reason)
    # a decoded 32768² frame alone is 1 GiB; the peak of this whole process grew far less
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak_before_kb < 300_000


def test_a_manifest_declaring_cameras_of_another_size_than_its_images_is_refused_naming_it(svc, rendered_capture):
    folder = rendered_capture("paper", 1)

    def declare_huge(m):
        for cam in m["cameras"]:
            cam["width"] = cam["height"] = 32768

    with svc.client(Role.technician) as c:
        r = post(c, _capture_zip(folder, manifest_edit=declare_huge))
    assert r.status_code == 422, r.text
    message = r.json()["message"]
    assert "declared 32768 x 32768" in message and "1280 x 1024" in message, message
    _no_server_path(svc, message)


def test_a_manifest_of_100000_nested_brackets_is_refused_as_json(svc, tmp_path):
    with svc.client(Role.technician) as c:
        r = post(c, zipped(tmp_path, top=None, extra={"manifest.json": "[" * 100_000 + "]" * 100_000}))
    assert r.status_code == 422 and "nested too deeply" in r.json()["message"], r.text
    _no_server_path(svc, r.json()["message"])


def test_a_zip_entry_with_a_crc_mismatch_is_refused_naming_the_entry(svc, tmp_path):
    payload = b"x" * 5000
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        z.writestr("manifest.json", "{}")
        z.writestr("images/x/f.png", payload)
    data = bytearray(buf.getvalue())
    at = data.index(payload)
    data[at + 100] ^= 0xFF  # one byte of the entry changed: its CRC no longer matches
    with svc.client(Role.technician) as c:
        r = post(c, bytes(data))
    assert r.status_code == 422, r.text
    assert "images/x/f.png" in r.json()["message"] and "corrupt" in r.json()["message"]
    _no_server_path(svc, r.json()["message"])


def test_a_zip_past_the_compression_ratio_is_refused_before_anything_is_written(svc):
    bomb = io.BytesIO()  # 50 MB of zeros in about 50 kB: far under the size limit, far over the ratio
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("manifest.json", "{}")
        with z.open("images/x/zero.png", "w") as f:
            for _ in range(50):
                f.write(bytes(1_000_000))
    uploads = svc.settings.runs_root.parent / "uploads"
    with svc.client(Role.technician) as c:
        r = post(c, bomb.getvalue())
    assert r.status_code == 422 and "times" in r.json()["message"] and "images/x/zero.png" in r.json()["message"]
    assert not any(uploads.rglob("zero.png"))
