"""The capture folder and result document of ../shared/design/DATASET.md (solver/dataset.py).

Every bad input must give a DatasetError whose message names the file and the field.
"""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import pytest

from solver.dataset import (
    DATASET_FORMAT, CharucoSpec, CheckerboardSpec, Dataset, DatasetError, DatasetWriter, Frame, Manifest,
    ResultDocument, encode_png, frame_file, load_dataset, load_result, parse_manifest, to_json,
)
from solver.frames import Kinematics

W, H = 64, 48


def _manifest_dict() -> dict[str, Any]:
    """A valid manifest as DATASET.md shows it (small images)."""
    return {
        "format": "mfns-dataset/1",
        "created": "2026-12-12T08:00:00Z",
        "station": {"name": "bench-1", "turntable_model": "902E-1"},
        "board": {"type": "checkerboard", "inner_corners": [11, 8], "square_mm": 20.0},
        "cameras": [{"id": "x", "width": W, "height": H}, {"id": "z", "width": W, "height": H}],
        "turntable": {"kinematics": "outer-aux-x/inner-main-z", "accuracy_arcsec": 8.0},
        "gauge": {"mount_height_mm": 107.8},
        "frames": [
            {"id": "z-free-01", "camera": "z", "file": "images/z/z-free-01.png", "kind": "free"},
            {"id": "z-tt-01", "camera": "z", "file": "images/z/z-tt-01.png", "kind": "turntable",
             "turntable_deg": {"main": 15.0, "aux": 0.0}},
            {"id": "x-tt-01", "camera": "x", "file": "images/x/x-tt-01.png", "kind": "turntable",
             "turntable_deg": {"main": -90.0, "aux": -90.5}, "exposure_us": 1200.0, "note": "facing"},
        ],
    }


def _image(seed: int = 0, dtype=np.uint8) -> np.ndarray:
    top = 255 if dtype == np.uint8 else 65535
    return np.random.default_rng(seed).integers(0, top + 1, size=(H, W), dtype=dtype)


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    assert ok
    return buf.tobytes()


def _write_folder(root: Path, data: Any, images: bool = True, raw: str | None = None) -> Path:
    """A capture folder with ``data`` as manifest.json and a valid grey PNG for every safe ``file``."""
    root.mkdir(parents=True, exist_ok=True)
    if images and isinstance(data, dict):
        for n, frame in enumerate(data.get("frames", [])):
            file = frame.get("file", "")
            if file and not file.startswith("/") and ".." not in file and "\\" not in file:
                path = root / file
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(_png(_image(n)))
    (root / "manifest.json").write_text(raw if raw is not None else json.dumps(data), encoding="utf-8")
    return root


# --- a valid folder -----------------------------------------------------------------

def test_writer_reader_round_trip(tmp_path):
    data = _manifest_dict()
    frames = data.pop("frames")
    manifest = Manifest.model_validate({**data, "frames": []})
    writer = DatasetWriter(tmp_path / "run", manifest)
    images = {}
    for n, f in enumerate(frames):
        dtype = np.uint16 if n == 1 else np.uint8  # 8-bit and 16-bit grey
        images[f["id"]] = _image(n, dtype)
        stored = writer.add_frame(Frame.model_validate(f), images[f["id"]])
        assert stored.sha256 == hashlib.sha256((tmp_path / "run" / f["file"]).read_bytes()).hexdigest()
    path = writer.finish()
    assert path == tmp_path / "run" / "manifest.json"
    # Written atomically: no temporary files left beside the real ones.
    assert not [p for p in (tmp_path / "run").rglob("*") if p.name.endswith(".tmp")]

    on_disk = json.loads(path.read_text())
    assert on_disk["format"] == DATASET_FORMAT
    assert [f["id"] for f in on_disk["frames"]] == [f["id"] for f in frames]
    assert all(len(f["sha256"]) == 64 for f in on_disk["frames"])

    dataset = load_dataset(tmp_path / "run")
    assert dataset.manifest == writer.manifest
    m = dataset.manifest
    assert m.gauge.mount_height_mm == 107.8 and m.gauge.body_origin_world_z_mm is None
    assert m.turntable.kinematics is Kinematics.OUTER_AUX_X
    assert m.camera("z").width == W
    assert [f.id for f in m.frames_of("z")] == ["z-free-01", "z-tt-01"]
    assert [f.id for f in m.frames_of("z", "turntable")] == ["z-tt-01"]
    assert m.frames[2].turntable_deg.main == -90.0 and m.frames[2].turntable_deg.aux == -90.5
    assert m.frames[2].exposure_us == 1200.0 and m.frames[2].note == "facing"
    for frame in m.frames:
        image = dataset.load_image(frame)
        assert image.dtype == images[frame.id].dtype
        np.testing.assert_array_equal(image, images[frame.id])
        assert frame.sha256 == hashlib.sha256(dataset.image_path(frame).read_bytes()).hexdigest()


def test_hand_written_folder_from_dataset_md(tmp_path):
    """A folder built by hand from another rig, without hashes, is valid."""
    dataset = load_dataset(_write_folder(tmp_path, _manifest_dict()))
    assert isinstance(dataset, Dataset)
    assert all(f.sha256 is None for f in dataset.manifest.frames)
    assert dataset.load_image(dataset.manifest.frames[0]).shape == (H, W)
    assert dataset.truth_result() is None and dataset.truth_frames() == {}


def test_caliper_gauge_and_defaults(tmp_path):
    data = _manifest_dict()
    data["gauge"] = {"body_origin_world_z_mm": -576.91}
    del data["turntable"], data["created"], data["station"]
    m = load_dataset(_write_folder(tmp_path, data)).manifest
    assert m.gauge.body_origin_world_z_mm == -576.91 and m.gauge.mount_height_mm is None
    assert m.turntable.kinematics is Kinematics.OUTER_AUX_X and m.turntable.accuracy_arcsec == 8.0
    assert m.created  # the reader fills it


def test_frame_file_layout():
    assert frame_file("z", "z-tt-01") == "images/z/z-tt-01.png"


def test_unknown_keys_are_kept(tmp_path):
    data = _manifest_dict()
    data["operator"] = "li"
    data["station"]["room"] = "B12"
    data["board"]["printed_by"] = "lab"
    data["cameras"][0]["serial"] = "DH-0042"
    data["turntable"]["controller"] = "v2"
    data["gauge"]["caliper_id"] = "C7"
    data["frames"][1]["lens_temp_c"] = 21.5
    data["frames"][1]["turntable_deg"]["raw"] = [1, 2]
    data["frames"][0]["accelerometer"] = {"x": 0.0, "y": 0.0, "z": 9.81}
    m = load_dataset(_write_folder(tmp_path / "in", data)).manifest
    assert m.model_extra["operator"] == "li"
    assert m.station["room"] == "B12"
    assert m.board.model_extra["printed_by"] == "lab"
    assert m.cameras[0].model_extra["serial"] == "DH-0042"
    assert m.turntable.model_extra["controller"] == "v2"
    assert m.gauge.model_extra["caliper_id"] == "C7"
    assert m.frames[1].model_extra["lens_temp_c"] == 21.5
    assert m.frames[1].turntable_deg.model_extra["raw"] == [1, 2]
    assert m.frames[0].model_extra["accelerometer"]["z"] == 9.81
    # ... and a writer passes them on.
    out = json.loads(to_json(m))
    assert out["operator"] == "li" and out["frames"][1]["lens_temp_c"] == 21.5
    assert out["cameras"][0]["serial"] == "DH-0042" and out["board"]["printed_by"] == "lab"


def test_writer_may_add_keys(tmp_path):
    data = _manifest_dict()
    data["frames"] = []
    manifest = Manifest.model_validate(data)
    writer = DatasetWriter(tmp_path, manifest)
    writer.add_frame(Frame(id="z-free-01", camera="z", file=frame_file("z", "z-free-01"), kind="free",
                           station_software="0.1"), _image())
    writer.finish()
    m = load_dataset(tmp_path).manifest
    assert m.frames[0].model_extra["station_software"] == "0.1"


def test_truth_round_trip(tmp_path):
    from simulators.scene import load_scenario  # tests may import simulators

    scenario = load_scenario("paper")
    truth = scenario.truth_result().model_dump(mode="json")
    truth["frames"] = {"z-tt-01": {"turntable_deg": {"main": 15.0005, "aux": 0.0}, "rvec": [0.1, 0.2, 0.3],
                                   "tvec_mm": [1.0, 2.0, 460.0]}}
    data = _manifest_dict()
    data["truth"] = truth
    dataset = load_dataset(_write_folder(tmp_path, data))
    result = dataset.truth_result()
    assert isinstance(result, ResultDocument)
    assert result == scenario.truth_result()
    frames = dataset.truth_frames()
    assert frames["z-tt-01"].turntable_deg.main == 15.0005
    assert frames["z-tt-01"].tvec_mm == (1.0, 2.0, 460.0)


def test_result_document_round_trip(tmp_path):
    from simulators.scene import load_scenario

    result = load_scenario("paper").truth_result()
    path = tmp_path / "result.json"
    path.write_bytes(to_json(result))
    assert load_result(path) == result


def test_bad_result_names_file_and_field(tmp_path):
    from simulators.scene import load_scenario

    doc = load_scenario("paper").truth_result().model_dump(mode="json")
    doc["cameras"]["z"]["position_in_body_mm"] = [1.0, 2.0]
    path = tmp_path / "result.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(DatasetError) as err:
        load_result(path)
    assert "result.json" in str(err.value) and "cameras.z.position_in_body_mm" in str(err.value)
    path.write_text("{not json")
    with pytest.raises(DatasetError, match="result.json"):
        load_result(path)


# --- bad manifests ------------------------------------------------------------------

def _set(path: str, value: Any) -> Callable[[dict], None]:
    """A mutation that sets ``data[a][b]...`` (``path`` dotted; numbers index lists)."""
    keys = [int(k) if k.isdigit() else k for k in path.split(".")]

    def mutate(data: dict) -> None:
        target = data
        for k in keys[:-1]:
            target = target[k]
        target[keys[-1]] = value
    return mutate


def _delete(path: str) -> Callable[[dict], None]:
    keys = [int(k) if k.isdigit() else k for k in path.split(".")]

    def mutate(data: dict) -> None:
        target = data
        for k in keys[:-1]:
            target = target[k]
        del target[keys[-1]]
    return mutate


def _duplicate_frame_id(data: dict) -> None:
    data["frames"][2]["id"] = "z-free-01"


BAD_MANIFESTS = {
    "unknown camera id": (_set("frames.1.camera", "q"), ["frames[1]", "camera", "'q'"]),
    "turntable frame without readings": (_delete("frames.1.turntable_deg"), ["frames.1", "turntable_deg"]),
    "turntable reading without aux": (_delete("frames.1.turntable_deg.aux"), ["frames.1.turntable_deg.aux"]),
    "turntable reading not finite": (_set("frames.1.turntable_deg.main", float("nan")), ["frames.1.turntable_deg.main"]),
    "two gauges": (_set("gauge", {"mount_height_mm": 107.8, "body_origin_world_z_mm": -576.9}),
                   ["gauge", "mount_height_mm", "body_origin_world_z_mm"]),
    "empty gauge": (_set("gauge", {}), ["gauge", "mount_height_mm"]),
    "no gauge": (_delete("gauge"), ["gauge"]),
    "unsupported format": (_set("format", "mfns-dataset/2"), ["format", "mfns-dataset/2"]),
    "no format": (_delete("format"), ["format"]),
    "duplicate frame ids": (_duplicate_frame_id, ["frames[2]", "duplicate", "z-free-01"]),
    "duplicate camera ids": (_set("cameras.1.id", "x"), ["camera ids", "unique"]),
    "parent in file": (_set("frames.0.file", "../x.png"), ["frames.0.file", "../x.png"]),
    "parent inside file": (_set("frames.0.file", "images/../../x.png"), ["frames.0.file"]),
    "absolute file": (_set("frames.0.file", "/etc/passwd"), ["frames.0.file", "/etc/passwd"]),
    "backslash file": (_set("frames.0.file", "images\\..\\..\\x.png"), ["frames.0.file"]),
    "empty file": (_set("frames.0.file", ""), ["frames.0.file"]),
    "unknown kind": (_set("frames.0.kind", "handheld"), ["frames.0.kind"]),
    "bad frame id": (_set("frames.0.id", "a/b"), ["frames.0.id"]),
    "bad sha256": (_set("frames.0.sha256", "xyz"), ["frames.0.sha256"]),
    "unknown board type": (_set("board", {"type": "circles", "square_mm": 20.0}), ["board"]),
    "checkerboard too small": (_set("board.inner_corners", [1, 8]), ["board.checkerboard.inner_corners"]),
    "checkerboard square not positive": (_set("board.square_mm", 0.0), ["board.checkerboard.square_mm"]),
    "charuco marker too big": (_set("board", {"type": "charuco", "squares": [12, 9], "square_mm": 20.0,
                                              "marker_mm": 20.0}), ["board.charuco", "marker_mm"]),
    "charuco unknown dictionary": (_set("board", {"type": "charuco", "squares": [12, 9], "square_mm": 20.0,
                                                  "marker_mm": 15.0, "dictionary": "DICT_9X9_7"}),
                                   ["board.charuco", "dictionary", "DICT_9X9_7"]),
    "no cameras": (_set("cameras", []), ["cameras"]),
    "camera without width": (_delete("cameras.0.width"), ["cameras.0.width"]),
    "bad kinematics": (_set("turntable.kinematics", "sideways"), ["turntable.kinematics"]),
}


@pytest.mark.parametrize("case", list(BAD_MANIFESTS))
def test_bad_manifest_names_file_and_field(tmp_path, case):
    mutate, expected = BAD_MANIFESTS[case]
    data = _manifest_dict()
    mutate(data)
    root = _write_folder(tmp_path, data)
    with pytest.raises(DatasetError) as err:
        load_dataset(root)
    message = str(err.value)
    assert str(root / "manifest.json") in message
    for word in expected:
        assert word in message, (word, message)


def test_parse_manifest_names_its_source():
    data = _manifest_dict()
    data["format"] = "other"
    with pytest.raises(DatasetError, match=r"^upload\.json: format"):
        parse_manifest(data, "upload.json")
    with pytest.raises(DatasetError, match="top level"):
        parse_manifest([data], "upload.json")


def test_charuco_dictionary_must_be_a_dictionary(tmp_path):
    # Was a bug (fixed): CharucoSpec._marker_fits (solver/dataset.py) accepts any attribute name of cv2.aruco as
    # a dictionary (hasattr(cv2.aruco, name)), so "ArucoDetector", "CharucoBoard" or
    # "detectMarkers" pass validation and the mistake only shows at detection time, not as a
    # DatasetError naming board.dictionary. Only the predefined DICT_* names are dictionaries.
    data = _manifest_dict()
    data["board"] = {"type": "charuco", "squares": [12, 9], "square_mm": 20.0, "marker_mm": 15.0,
                     "dictionary": "ArucoDetector"}
    with pytest.raises(DatasetError) as err:
        load_dataset(_write_folder(tmp_path, data))
    assert "dictionary" in str(err.value)


NOT_FINITE = {
    "mount height NaN": (_set("gauge", {"mount_height_mm": float("nan")}), ["gauge.mount_height_mm"]),
    "mount height inf": (_set("gauge", {"mount_height_mm": float("inf")}), ["gauge.mount_height_mm"]),
    "caliper NaN": (_set("gauge", {"body_origin_world_z_mm": float("nan")}), ["gauge.body_origin_world_z_mm"]),
    "square inf": (_set("board.square_mm", float("inf")), ["board.checkerboard.square_mm"]),
}


@pytest.mark.parametrize("case", list(NOT_FINITE))
def test_non_finite_numbers_are_refused(tmp_path, case):
    # Was a bug (fixed): solver/dataset.py, Gauge (mount_height_mm, body_origin_world_z_mm: plain float | None)
    # and CheckerboardSpec.square_mm (only gt=0) accept NaN / Infinity, which Python's json
    # writes and reads by default (json.dumps(float("nan")) == "NaN"). The manifest loads and
    # the one outside number of the gauge, or the board's scale, poisons every later result.
    # TurntableReading shows the intent (allow_inf_nan=False); these fields lack it.
    mutate, expected = NOT_FINITE[case]
    data = _manifest_dict()
    mutate(data)
    root = _write_folder(tmp_path, data)
    with pytest.raises(DatasetError) as err:
        load_dataset(root)
    for word in expected:
        assert word in str(err.value)


def test_malformed_json(tmp_path):
    root = _write_folder(tmp_path, _manifest_dict(), raw='{"format": "mfns-dataset/1", "frames": [')
    with pytest.raises(DatasetError) as err:
        load_dataset(root)
    assert str(root / "manifest.json") in str(err.value) and "JSON" in str(err.value)


def test_manifest_not_an_object(tmp_path):
    root = _write_folder(tmp_path, [_manifest_dict()])
    with pytest.raises(DatasetError, match="manifest.json: top level must be a JSON object"):
        load_dataset(root)


def test_manifest_not_utf8(tmp_path):
    (tmp_path / "manifest.json").write_bytes(b'{"format": "\xff\xfe"}')
    with pytest.raises(DatasetError, match="manifest.json"):
        load_dataset(tmp_path)


def test_missing_manifest(tmp_path):
    with pytest.raises(DatasetError, match="manifest.json: missing"):
        load_dataset(tmp_path)


def test_missing_image(tmp_path):
    root = _write_folder(tmp_path, _manifest_dict())
    (root / "images/z/z-tt-01.png").unlink()
    with pytest.raises(DatasetError) as err:
        load_dataset(root)
    message = str(err.value)
    assert str(root / "manifest.json") in message
    assert "frames[1].file" in message and "images/z/z-tt-01.png" in message
    # Without the check the folder opens, and the image itself then fails, naming it.
    dataset = load_dataset(root, check_images=False)
    with pytest.raises(DatasetError) as err:
        dataset.load_image(dataset.manifest.frames[1])
    assert str(root / "images/z/z-tt-01.png") in str(err.value) and "z-tt-01" in str(err.value)


def test_image_through_symlink_outside_folder(tmp_path):
    outside = tmp_path / "elsewhere.png"
    outside.write_bytes(_png(_image()))
    root = _write_folder(tmp_path / "run", _manifest_dict())
    target = root / "images/z/z-free-01.png"
    target.unlink()
    target.symlink_to(outside)
    with pytest.raises(DatasetError) as err:
        load_dataset(root)
    assert "frames[0].file" in str(err.value) and "outside" in str(err.value)


# --- bad images ---------------------------------------------------------------------

def _folder_with(tmp_path: Path, image_bytes: bytes, sha256: str | None = None) -> tuple[Dataset, Path]:
    data = _manifest_dict()
    if sha256:
        data["frames"][1]["sha256"] = sha256
    root = _write_folder(tmp_path, data)
    path = root / "images/z/z-tt-01.png"
    path.write_bytes(image_bytes)
    return load_dataset(root), path


def test_corrupt_image(tmp_path):
    dataset, path = _folder_with(tmp_path, b"\x89PNG\r\n\x1a\n this is not a png")
    with pytest.raises(DatasetError) as err:
        dataset.load_image(dataset.manifest.frames[1])
    assert str(path) in str(err.value) and "z-tt-01" in str(err.value)


def test_sha256_mismatch(tmp_path):
    good = _png(_image(1))
    dataset, path = _folder_with(tmp_path, _png(_image(2)), sha256=hashlib.sha256(good).hexdigest())
    frame = dataset.manifest.frames[1]
    with pytest.raises(DatasetError) as err:
        dataset.load_image(frame)
    assert str(path) in str(err.value) and "sha256" in str(err.value) and "z-tt-01" in str(err.value)
    # Checking can be skipped on purpose; a matching hash loads.
    assert dataset.load_image(frame, verify_hash=False).shape == (H, W)
    path.write_bytes(good)
    np.testing.assert_array_equal(dataset.load_image(frame), _image(1))


def test_colour_image(tmp_path):
    colour = np.dstack([_image(1), _image(2), _image(3)])
    dataset, path = _folder_with(tmp_path, _png(colour))
    with pytest.raises(DatasetError) as err:
        dataset.load_image(dataset.manifest.frames[1])
    assert str(path) in str(err.value) and "3 channels" in str(err.value)


def test_encode_png_wants_grey_integers():
    assert cv2.imdecode(np.frombuffer(encode_png(_image()), np.uint8), cv2.IMREAD_UNCHANGED).shape == (H, W)
    for bad in (np.zeros((H, W, 3), np.uint8), np.zeros((H, W), np.float32), np.zeros((H, W), np.int16)):
        with pytest.raises(ValueError):
            encode_png(bad)


def test_writer_refuses_invalid_manifest(tmp_path):
    data = _manifest_dict()
    data["frames"] = []
    writer = DatasetWriter(tmp_path, Manifest.model_validate(data))
    writer.add_frame(Frame(id="q-1", camera="q", file=frame_file("q", "q-1"), kind="free"), _image())
    with pytest.raises(DatasetError, match="unknown camera id"):
        writer.finish()
    assert not (tmp_path / "manifest.json").exists()


# --- board specs --------------------------------------------------------------------

def test_checkerboard_object_points_layout():
    spec = CheckerboardSpec(inner_corners=(11, 8), square_mm=15.0)
    assert spec.type == "checkerboard" and spec.origin_square == "black"
    assert (spec.columns, spec.rows) == (11, 8)
    pts = spec.object_points()
    assert pts.shape == (88, 3) and pts.dtype == np.float64
    for j in range(8):
        for i in range(11):
            np.testing.assert_array_equal(pts[j * 11 + i], [i * 15.0, j * 15.0, 0.0])
    # Same order as OpenCV's corner detectors report (row by row, along the columns first).
    assert np.all(np.diff(pts[:11, 0]) == 15.0) and np.all(pts[:11, 1] == 0.0)


def test_checkerboard_non_square_count():
    pts = CheckerboardSpec(inner_corners=(3, 2), square_mm=2.5).object_points()
    np.testing.assert_array_equal(pts, [[0, 0, 0], [2.5, 0, 0], [5, 0, 0], [0, 2.5, 0], [2.5, 2.5, 0], [5, 2.5, 0]])


def test_checkerboard_origin_square():
    data = _manifest_dict()
    data["board"]["origin_square"] = "white"
    assert parse_manifest(data).board.origin_square == "white"
    data["board"]["origin_square"] = "red"
    with pytest.raises(DatasetError, match="board.checkerboard.origin_square"):
        parse_manifest(data)


def test_charuco_spec():
    data = _manifest_dict()
    data["board"] = {"type": "charuco", "squares": [12, 9], "square_mm": 20.0, "marker_mm": 15.0,
                     "dictionary": "DICT_5X5_100"}
    board = parse_manifest(data).board
    assert isinstance(board, CharucoSpec)
    assert board.inner_corners == (11, 8)
    assert board.dictionary == "DICT_5X5_100"
    del data["board"]["dictionary"]
    assert parse_manifest(data).board.dictionary == "DICT_5X5_100"  # the default


def test_charuco_object_points_are_opencvs():
    spec = CharucoSpec(type="charuco", squares=(7, 5), square_mm=20.0, marker_mm=15.0, dictionary="DICT_5X5_100")
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_100)
    board = cv2.aruco.CharucoBoard((7, 5), 20.0, 15.0, dictionary)
    np.testing.assert_allclose(spec.object_points(), np.asarray(board.getChessboardCorners()).reshape(-1, 3))


def test_manifest_copies_are_independent():
    a = parse_manifest(_manifest_dict())
    b = parse_manifest(copy.deepcopy(_manifest_dict()))
    assert a == b
    b.frames.pop()
    assert a != b
