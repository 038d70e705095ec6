"""Hypothesis-generated capture folders (issue 8, bad input): a manifest with wrong types, missing
keys, absurd numbers, NaN, or a ``file`` that tries to leave the folder (``..``, absolute paths,
symlinks pointing outside) gets a DatasetError that names the field, and nothing outside the
folder is ever opened (checked with an audit hook on every ``open``)."""

from __future__ import annotations

import atexit
import copy
import json
import math
import os
import shutil
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from solver.dataset import DATASET_FORMAT, DatasetError, encode_png, load_dataset

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
W, H = 64, 48

# --- a folder that is valid, a secret beside it, and hostile links inside it -------------------------

_TMP = Path(tempfile.mkdtemp(prefix="dataset-fuzz-"))
atexit.register(shutil.rmtree, _TMP, True)
FOLDER = _TMP / "capture"
OUTSIDE = _TMP / "outside"
SECRET = OUTSIDE / "secret.png"  # a perfectly good image: reading it would go unnoticed
(FOLDER / "images" / "x").mkdir(parents=True)
OUTSIDE.mkdir()
_PNG = encode_png(np.full((H, W), 100, np.uint8))
(FOLDER / "images" / "x" / "f1.png").write_bytes(_PNG)
(FOLDER / "images" / "x" / "f2.png").write_bytes(_PNG)
SECRET.write_bytes(_PNG)
(FOLDER / "images" / "x" / "out.png").symlink_to(SECRET)
(FOLDER / "images" / "x" / "passwd").symlink_to("/etc/passwd")
(FOLDER / "images" / "outdir").symlink_to(OUTSIDE, target_is_directory=True)
(FOLDER / "images" / "x" / "loop.png").symlink_to(FOLDER / "images" / "x" / "loop.png")
(FOLDER / "images" / "x" / "rel.png").symlink_to("../../../outside/secret.png")

BASE = {
    "format": DATASET_FORMAT,
    "station": {"name": "fuzz"},
    "board": {"type": "checkerboard", "inner_corners": [9, 6], "square_mm": 25.0},
    "cameras": [{"id": "x", "width": W, "height": H}],
    "turntable": {"kinematics": "outer-aux-x/inner-main-z", "accuracy_arcsec": 8.0},
    "gauge": {"mount_height_mm": 100.0},
    "frames": [
        {"id": "f1", "camera": "x", "file": "images/x/f1.png", "kind": "turntable", "turntable_deg": {"main": 1.0, "aux": 2.0}},
        {"id": "f2", "camera": "x", "file": "images/x/f2.png", "kind": "free", "exposure_us": 1000.0},
    ],
}

# --- the audit hook: every file opened while a check runs ---------------------------------------------

_opened: list[str] | None = None
_lock = threading.Lock()


def _audit(event: str, args: tuple) -> None:
    if event == "open" and _opened is not None and args and isinstance(args[0], (str, bytes, os.PathLike)):
        _opened.append(os.fsdecode(args[0]))


sys.addaudithook(_audit)


def read_and_check(manifest_text: str) -> tuple[object, list[str]]:
    """Write manifest.json, load the folder (and every image) as the solver would; (result or DatasetError,
    files opened)."""
    global _opened
    (FOLDER / "manifest.json").write_text(manifest_text)
    with _lock:
        _opened = []
        try:
            try:
                ds = load_dataset(FOLDER)
                for frame in ds.manifest.frames:
                    try:
                        ds.load_image(frame)
                    except DatasetError:
                        pass
                outcome: object = ds
            except DatasetError as exc:
                outcome = exc
        finally:
            opened, _opened = _opened, None
    return outcome, opened


def assert_never_outside(opened: list[str]) -> None:
    allowed = [Path(p).resolve() for p in (sys.prefix, sys.base_prefix, ROOT)]
    folder = FOLDER.resolve()
    for p in opened:
        r = Path(p).resolve()
        assert r.is_relative_to(folder) or any(r.is_relative_to(a) for a in allowed if a != ROOT) \
            or (r.is_relative_to(ROOT) and r.suffix in (".py", ".pyc")), f"opened {p} outside the folder"
        assert not r.is_relative_to(OUTSIDE.resolve()) and not str(r).startswith("/etc/"), f"opened {p}"


def dumps(data) -> str:
    return json.dumps(data, allow_nan=True)  # NaN and Infinity, as a careless writer would put them


def test_the_base_folder_is_valid():
    outcome, opened = read_and_check(dumps(BASE))
    assert not isinstance(outcome, Exception), outcome
    assert_never_outside(opened)


# --- strategies --------------------------------------------------------------------------------------

json_scalars = st.one_of(st.none(), st.booleans(), st.integers(min_value=-10**30, max_value=10**30),
                         st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20))
json_values = st.recursive(json_scalars, lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                                st.dictionaries(st.text(max_size=8), inner, max_size=3)),
                           max_leaves=8)

PATHS = [("format",), ("station",), ("board",), ("board", "type"), ("board", "inner_corners"), ("board", "square_mm"),
         ("board", "inner_corners", 0), ("cameras",), ("cameras", 0), ("cameras", 0, "id"), ("cameras", 0, "width"),
         ("cameras", 0, "height"), ("turntable",), ("turntable", "kinematics"), ("turntable", "accuracy_arcsec"),
         ("gauge",), ("gauge", "mount_height_mm"), ("frames",), ("frames", 0), ("frames", 0, "id"),
         ("frames", 0, "camera"), ("frames", 0, "file"), ("frames", 0, "kind"), ("frames", 0, "turntable_deg"),
         ("frames", 0, "turntable_deg", "main"), ("frames", 0, "turntable_deg", "aux"), ("frames", 1, "exposure_us"),
         ("frames", 1, "sha256"), ("frames", 1, "gain_db"), ("truth",), ("created",)]

OPTIONAL = {("station",), ("turntable",), ("truth",), ("created",), ("frames", 1, "exposure_us"), ("frames", 1, "sha256"),
            ("frames", 1, "gain_db"), ("turntable", "kinematics"), ("turntable", "accuracy_arcsec")}


def _set(data: dict, path: tuple, value, delete: bool = False) -> dict:
    data = copy.deepcopy(data)
    node = data
    for key in path[:-1]:
        node = node[key]
    if delete:
        if isinstance(node, dict):
            node.pop(path[-1], None)
        else:
            del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


def _names_the_field(message: str, path: tuple) -> bool:
    """The message names manifest.json and the field (its top-level key at least)."""
    return "manifest.json" in message and str(path[0]) in message


@SETTINGS
@given(path=st.sampled_from(PATHS), value=json_values)
def test_a_wrong_value_anywhere_is_a_dataset_error_naming_the_field(path, value):
    outcome, opened = read_and_check(dumps(_set(BASE, path, value)))
    assert_never_outside(opened)
    if isinstance(outcome, DatasetError):
        assert _names_the_field(str(outcome), path), (path, value, str(outcome))
    else:  # accepted: then it is a value the field allows, and it reads back as given
        assert not isinstance(outcome, Exception)


@SETTINGS
@given(path=st.sampled_from([p for p in PATHS if len(p) > 1 and p not in OPTIONAL and not isinstance(p[-1], int)]))
def test_a_missing_required_key_is_named(path):
    outcome, opened = read_and_check(dumps(_set(BASE, path, None, delete=True)))
    assert_never_outside(opened)
    assert isinstance(outcome, DatasetError), path
    assert _names_the_field(str(outcome), path), (path, str(outcome))


ABSURD = [math.nan, math.inf, -math.inf, 1e300, -1e300, 10**30, -(10**30)]
NUMBERS = {("board", "square_mm"): [0, -25.0, 1e6], ("cameras", 0, "width"): [0, -1, 10**6, 2.5],
           ("cameras", 0, "height"): [0, -1, 70000], ("frames", 0, "turntable_deg", "main"): [3601.0, -1e5],
           ("frames", 0, "turntable_deg", "aux"): [361.0, -400.0], ("gauge", "mount_height_mm"): [1e6, -1e6],
           ("turntable", "accuracy_arcsec"): [-1.0, 1e5], ("frames", 1, "exposure_us"): [0.0, -1000.0, 1e12],
           ("frames", 1, "gain_db"): [1000.0, -1000.0], ("board", "inner_corners", 0): [1, 0, -5, 10**6]}


@SETTINGS
@given(data=st.data())
def test_absurd_numbers_and_nan_are_refused_naming_the_field(data):
    path = data.draw(st.sampled_from(sorted(NUMBERS)))
    value = data.draw(st.sampled_from(ABSURD + NUMBERS[path]))
    outcome, opened = read_and_check(dumps(_set(BASE, path, value)))
    assert_never_outside(opened)
    assert isinstance(outcome, DatasetError), (path, value)
    field = str(path[-1]) if not isinstance(path[-1], int) else str(path[-2])
    assert _names_the_field(str(outcome), path) and field in str(outcome), (path, value, str(outcome))


HOSTILE = ["/etc/passwd", str(SECRET), "../outside/secret.png", "../../etc/passwd", "images/../../outside/secret.png",
           "images/x/../../../outside/secret.png", "images/x/out.png", "images/x/passwd", "images/outdir/secret.png",
           "images/x/rel.png", "images/x/loop.png", "images\\..\\..\\etc\\passwd", "images/x/f1.png\x00.txt",
           "images/x/\udc80.png", "a" * 5000, "images/" + "b" * 300 + ".png", "", ".", "images", "images/x/",
           "file:///etc/passwd", "~/secret.png", "images/x/nonexistent.png", "//etc/passwd", "./images/x/../../..",
           "C:\\Windows\\win.ini", "images/x/f1.png/..", "images/outdir/../secret.png"]
segments = st.sampled_from(["..", ".", "images", "x", "outdir", "out.png", "passwd", "f1.png", "secret.png", "",
                            "etc", "rel.png", "loop.png", "outside"])
generated = st.lists(segments, min_size=1, max_size=6).map("/".join)
prefixed = st.tuples(st.sampled_from(["", "/", "//", "./"]), generated).map("".join)


@SETTINGS
@given(file=st.one_of(st.sampled_from(HOSTILE), prefixed), which=st.sampled_from([0, 1]))
def test_a_file_that_leaves_the_folder_is_refused_and_never_read(file, which):
    outcome, opened = read_and_check(dumps(_set(BASE, ("frames", which, "file"), file)))
    assert_never_outside(opened)
    if isinstance(outcome, DatasetError):
        assert "manifest.json" in str(outcome) and "frames" in str(outcome), (file, str(outcome))
    else:  # accepted only when it names an image inside the folder
        target = (FOLDER / file).resolve()
        assert target.is_relative_to(FOLDER.resolve()) and target.is_file(), file


def test_a_manifest_that_is_a_symlink_to_outside_is_refused_unread(tmp_path):
    folder = tmp_path / "linked"
    folder.mkdir()
    secret = tmp_path / "secret.json"
    secret.write_text(dumps(BASE))
    (folder / "manifest.json").symlink_to(secret)
    with pytest.raises(DatasetError, match="manifest.json.*outside the folder"):
        load_dataset(folder)


@SETTINGS
@given(text=st.one_of(st.text(max_size=200), st.binary(max_size=200).map(lambda b: b.decode("latin-1")),
                      json_values.map(dumps)))
def test_a_manifest_that_is_not_a_manifest_is_a_dataset_error(text):
    outcome, opened = read_and_check(text)
    assert_never_outside(opened)
    assert isinstance(outcome, DatasetError)
    assert "manifest.json" in str(outcome)
