"""Zhang's method: reproduction of OpenCV's and Zhang's published results on their real data, a
noise-free synthetic check, input errors, and the ``mfns intrinsics`` command."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from cli import intrinsics_commands
from solver.dataset import CheckerboardSpec, Intrinsics
from solver.detection import detect_many
from solver.intrinsics import CalibrationError, calibrate_intrinsics, reprojection_errors

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
OPENCV_LEFT = sorted((DATA / "opencv-left").glob("left*.jpg"))
ZHANG = DATA / "zhang1998" / "points"

# The real data travels with every checkout (../shared/data); a missing folder is a failure, not a skip.
assert len(OPENCV_LEFT) == 13, f"expected 13 opencv-left images in {DATA / 'opencv-left'}"
assert (ZHANG / "Model.txt").exists(), f"expected Zhang's 1998 points in {ZHANG}"

# OpenCV's samples/data/left_intrinsics.yml (samples/cpp/calibration.cpp, CALIB_FIX_ASPECT_RATIO, 9x6, 25 mm)
REF_FX = 535.91573396163199
REF_CX, REF_CY = 342.28315473308373, 235.57082909788173
REF_DIST = [-0.26637260909660682, -0.038588898922304653, 0.0017831947042852964, -0.00028122100441115472,
            0.23839153080878486]
REF_RMS = 0.39259098975581364
REF_PER_VIEW = [0.192965463, 1.18204820, 0.173180386, 0.193417311, 0.159574091, 0.179683909, 0.230989486,
                0.241952404, 0.296267658, 0.167184874, 0.202002615, 0.381039530, 0.174401343]


@pytest.fixture(scope="module")
def left_images():
    return [(p.stem, cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)) for p in OPENCV_LEFT]


def _views(detections):
    return {k: (d.object_points, d.image_points) for k, d in detections.items() if d.ok}


# --- real data ------------------------------------------------------------------------

def test_reproduces_opencv_left_intrinsics_yml(left_images):
    """OpenCV's sample pipeline: findChessboardCorners, cornerSubPix half window 11 stopping at 0.1 px
    (the criteria of the sample that wrote the yml), calibrateCamera with CALIB_FIX_ASPECT_RATIO.
    Reached: fx 535.918 (+0.0004 %), cx/cy within 0.02 px, RMS 0.39287 (+0.07 %), per-view within 0.002 px."""
    board = CheckerboardSpec(inner_corners=(9, 6), square_mm=25.0)
    detections = detect_many(left_images, board, method="classic", subpix_window=11, subpix_eps=0.1)
    assert all(d.ok for d in detections.values())
    r = calibrate_intrinsics(_views(detections), (640, 480), fix_aspect_ratio=True)
    assert r.fx == pytest.approx(REF_FX, rel=5e-4) and r.fy == r.fx
    assert abs(r.fx / REF_FX - 1) < 5e-5                     # reached: 4e-6
    assert r.cx == pytest.approx(REF_CX, abs=0.1) and r.cy == pytest.approx(REF_CY, abs=0.1)
    assert r.rms_px == pytest.approx(REF_RMS, rel=0.01)
    assert abs(r.rms_px / REF_RMS - 1) < 0.002               # reached: 0.07 %
    per_view = [r.per_view_rms_px[p.stem] for p in OPENCV_LEFT]
    np.testing.assert_allclose(per_view, REF_PER_VIEW, atol=0.01)
    assert max(r.per_view_rms_px, key=r.per_view_rms_px.get) == "left02"
    np.testing.assert_allclose(r.dist[[0, 2, 3]], np.array(REF_DIST)[[0, 2, 3]], atol=2e-3)
    np.testing.assert_allclose(r.dist[[1, 4]], np.array(REF_DIST)[[1, 4]], atol=0.02)   # k2, k3 trade off
    assert r.image_size == (640, 480) and len(r.rvecs) == len(r.tvecs) == 13
    # OpenCV's per-view errors are the RMS of |residual| over each view's points
    res = reprojection_errors(r, _views(detections))
    assert np.sqrt(np.mean(np.sum(res["left02"] ** 2, axis=1))) == pytest.approx(r.per_view_rms_px["left02"], rel=1e-4)
    assert r.sigma and 0 < r.sigma["fx"] < 2 and r.sigma["fy"] == pytest.approx(r.sigma["fx"])


def test_opencv_left_with_the_station_defaults(left_images):
    """Our default cornerSubPix window (0.4 x the smallest corner spacing) keeps left02's corners from
    drifting: RMS 0.24 px instead of 0.39, fx within 0.2 % of Bouguet's 533.0 (his own extractor)."""
    board = CheckerboardSpec(inner_corners=(9, 6), square_mm=25.0)
    r = calibrate_intrinsics(_views(detect_many(left_images, board)), (640, 480), fix_aspect_ratio=True)
    assert r.rms_px < 0.3 and max(r.per_view_rms_px.values()) < 0.5
    assert r.per_view_rms_px["left02"] < 0.4                 # 1.18 px with the sample's window
    assert r.fx == pytest.approx(533.0, rel=2e-3)
    free = calibrate_intrinsics(_views(detect_many(left_images, board)), (640, 480))
    assert free.fx == pytest.approx(533.0, rel=3e-3) and free.fy == pytest.approx(533.15, rel=3e-3)


def _zhang_views():
    model = np.loadtxt(ZHANG / "Model.txt").reshape(-1, 2)
    obj = np.column_stack([model, np.zeros(len(model))])
    return {f"data{k}": (obj, np.loadtxt(ZHANG / f"data{k}.txt").reshape(-1, 2)) for k in range(1, 6)}


def test_reproduces_zhang_1998():
    """Zhang's published alpha 832.5, beta 832.53, u0 303.959, v0 206.585, k1 -0.228601, k2 0.190353 (with
    his skew 0.2045, which OpenCV cannot estimate). Reached with k1, k2 only: 832.207 / 832.243 (-0.035 %)."""
    r = calibrate_intrinsics(_zhang_views(), (640, 480), zero_tangent=True, fix_k3=True)
    assert r.fx == pytest.approx(832.5, rel=1e-3)
    assert r.fy == pytest.approx(832.53, rel=1e-3)
    assert r.cx == pytest.approx(303.959, abs=0.5) and r.cy == pytest.approx(206.585, abs=0.5)
    assert r.dist[0] == pytest.approx(-0.228601, abs=2e-3) and r.dist[1] == pytest.approx(0.190353, abs=5e-3)
    assert r.dist[2] == r.dist[3] == r.dist[4] == 0.0
    assert r.rms_px == pytest.approx(0.3369, abs=1e-3)                 # computed_results_opencv.txt
    assert r.sigma["p1"] is r.sigma["k3"] is None and 0 < r.sigma["fx"] < 3     # fixed: no σ, never 0
    np.testing.assert_allclose(r.tvecs["data1"], [-3.84019, 3.65164, 12.791], atol=0.05)   # inches, as given
    full = calibrate_intrinsics(_zhang_views(), (640, 480))
    assert full.fx == pytest.approx(832.5, rel=1e-3) and full.fy == pytest.approx(832.53, rel=1e-3)


# --- synthetic ------------------------------------------------------------------------

def _synthetic_views(K, dist, n_views=8, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    board = CheckerboardSpec(inner_corners=(11, 8), square_mm=20.0)
    obj = board.object_points()
    views = {}
    for k in range(n_views):
        rvec = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-np.pi, np.pi)])
        R = cv2.Rodrigues(rvec)[0]
        t = -R @ np.array([100.0, 70.0, 0]) + np.array([rng.uniform(-40, 40), rng.uniform(-30, 30), rng.uniform(450, 650)])
        img, _ = cv2.projectPoints(obj, rvec, t, K, dist)
        views[f"v{k}"] = (obj, img.reshape(-1, 2) + rng.normal(0, noise, (len(obj), 2)))
    return views


def test_noise_free_synthetic_views_are_recovered_exactly():
    K = np.array([[1250.0, 0, 652.0], [0, 1248.0, 507.0], [0, 0, 1]])
    dist = np.array([-0.21, 0.13, 0.0008, -0.0005, -0.02])
    r = calibrate_intrinsics(_synthetic_views(K, dist), (1280, 1024))
    np.testing.assert_allclose(r.K, K, atol=1e-4)
    np.testing.assert_allclose(r.dist, dist, atol=2e-4)        # k2, k3 correlate: LM stops just short
    assert r.rms_px < 1e-4                                  # float32 points: OpenCV wants CV_32F
    i = r.to_intrinsics()
    assert isinstance(i, Intrinsics) and i.skew == 0.0 and i.fx == pytest.approx(1250.0)
    np.testing.assert_allclose(i.camera_matrix(), r.K)
    noisy = calibrate_intrinsics(_synthetic_views(K, dist, noise=0.1, seed=2), (1280, 1024))
    assert set(noisy.sigma) == {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"}
    assert abs(noisy.fx - 1250.0) < 4 * noisy.sigma["fx"] + 0.5
    assert noisy.rms_px == pytest.approx(0.1 * np.sqrt(2), rel=0.15)


# --- errors ---------------------------------------------------------------------------

def test_input_errors():
    K = np.array([[900.0, 0, 320], [0, 900, 240], [0, 0, 1]])
    views = _synthetic_views(K, np.zeros(5), n_views=4)
    names = list(views)
    with pytest.raises(CalibrationError, match="at least 3 views"):
        calibrate_intrinsics({n: views[n] for n in names[:2]}, (640, 480))
    obj, img = views[names[0]]
    cases = [
        ({**views, "v0": (obj[:5], img[:5])}, "at least 6"),
        ({**views, "v0": (obj, img[:-1])}, "object points but"),
        ({**views, "v0": (obj + [0, 0, 1.0], img)}, "Z = 0"),
        ({**views, "v0": (obj[:11], img[:11])}, "collinear"),
        ({**views, "v0": (obj, img * np.nan)}, "non-finite"),
        ({**views, "v0": (obj[:, :1], img)}, r"\(N, 3\)"),
    ]
    for bad, match in cases:
        with pytest.raises(CalibrationError, match=match):
            calibrate_intrinsics(bad, (640, 480))
    with pytest.raises(CalibrationError, match="skew"):
        calibrate_intrinsics(views, (640, 480), fix_skew=False)
    with pytest.raises(CalibrationError, match="positive"):
        calibrate_intrinsics(views, (0, 480))
    # the same (noisy) view three times: nothing pins the focal length down; its σ says so
    noisy = _synthetic_views(K, np.zeros(5), n_views=1, noise=0.2)["v0"]
    with pytest.raises(CalibrationError, match="do not constrain"):
        calibrate_intrinsics({f"s{k}": noisy for k in range(3)}, (640, 480))


# --- CLI ------------------------------------------------------------------------------

def _app() -> typer.Typer:
    app = typer.Typer()

    @app.callback()
    def _main() -> None:
        """throwaway app, as cli/main.py registers the command"""

    intrinsics_commands.register(app)
    return app


def test_cli_json_on_opencv_left():
    args = ["intrinsics", *map(str, OPENCV_LEFT), "--board", "9x6", "--square", "25", "--fix-aspect-ratio", "--json"]
    result = CliRunner().invoke(_app(), args)
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)                      # exactly one JSON object on stdout
    assert {"fx", "fy", "cx", "cy", "dist", "rms_px", "per_view_rms_px", "rejected", "image_size"} <= set(out)
    assert out["fx"] == out["fy"] == pytest.approx(533.0, rel=2e-3)
    assert len(out["dist"]) == 5 and out["image_size"] == [640, 480] and out["rejected"] == {}
    assert set(out["per_view_rms_px"]) == {p.name for p in OPENCV_LEFT}
    assert out["rms_px"] < 0.3
    assert "detecting 13/13" in result.stderr


def test_cli_summary_and_rejections(tmp_path):
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 200, np.uint8))
    args = ["intrinsics", *map(str, OPENCV_LEFT[:5]), str(blank), "--board", "9x6", "--square", "25"]
    result = CliRunner().invoke(_app(), args)
    assert result.exit_code == 0, result.output
    for text in ("fx", "fy", "cx", "cy", "k1", "RMS", "left01.jpg", "rejected", "blank.png", "board not found"):
        assert text in result.stdout


def test_cli_errors(tmp_path):
    runner = CliRunner()
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image")
    result = runner.invoke(_app(), ["intrinsics", str(junk), "--board", "9x6", "--square", "25"])
    assert result.exit_code == 2 and "junk.png" in result.stderr and "not a decodable image" in result.stderr
    result = runner.invoke(_app(), ["intrinsics", str(tmp_path / "missing.png"), "--board", "9x6", "--square", "25"])
    assert result.exit_code == 2 and "missing.png" in result.stderr
    good = tmp_path / "a.png"
    cv2.imwrite(str(good), np.zeros((48, 64), np.uint8))
    result = runner.invoke(_app(), ["intrinsics", str(good), "--board", "9x9", "--square", "25"])
    assert result.exit_code == 2 and "180°" in result.stderr
    result = runner.invoke(_app(), ["intrinsics", str(good), "--board", "nine", "--square", "25"])
    assert result.exit_code == 2
    result = runner.invoke(_app(), ["intrinsics", str(good), "--board", "9x6", "--square", "25", "--json"])
    assert result.exit_code == 1
    out = json.loads(result.stdout)
    assert "at least 3 views" in out["error"] and out["rejected"] == {"a.png": "board not found or partial"}


def test_cli_refuses_mixed_image_sizes(tmp_path):
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((240, 320), np.uint8))
    shutil.copy(OPENCV_LEFT[0], tmp_path / "left01.jpg")
    result = CliRunner().invoke(_app(), ["intrinsics", str(tmp_path / "left01.jpg"), str(small),
                                         "--board", "9x6", "--square", "25"])
    assert result.exit_code == 2 and "differ in size" in result.stderr


# --- board shape and per-view noise (solver/board_shape.py) ---------------------------

def _warped_views(sag_mm, noise, seed, noisy_view_factor=1.0):
    """Synthetic views of a board bent by mrcal's two-parameter sag (s_x, s_y mm at the centre)."""
    from solver.board_shape import BoardExtent, warp

    K = np.array([[1250.0, 0, 652.0], [0, 1248.0, 507.0], [0, 0, 1]])
    dist = np.array([-0.21, 0.13, 0.0008, -0.0005, -0.02])
    flat = _synthetic_views(K, dist, n_views=10, noise=0.0, seed=seed)
    obj = next(iter(flat.values()))[0]
    bent = warp(obj, np.asarray(sag_mm), BoardExtent.of([obj]))
    rng = np.random.default_rng(seed + 100)
    views = {}
    for k, name in enumerate(flat):
        img0 = flat[name][1]
        # the same pose re-projected with the bent board: recover it from the flat projection
        ok, rvec, tvec = cv2.solvePnP(obj, img0, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
        assert ok
        img, _ = cv2.projectPoints(bent, rvec, tvec, K, dist)
        s = noise * (noisy_view_factor if k == 0 else 1.0)
        views[name] = (obj, img.reshape(-1, 2) + rng.normal(0, s, (len(obj), 2)))
    return views, K


def test_board_sag_is_recovered_within_its_sigma_and_a_flat_board_gives_none():
    views, K = _warped_views((0.4, -0.25), 0.05, seed=3)
    r = calibrate_intrinsics(views, (1280, 1024), board_sag=True)
    sag, s = np.array(r.board_sag_mm), np.array(r.board_sag_sigma_mm)
    assert np.all(np.abs(sag - [0.4, -0.25]) < 3 * s), (sag, s)      # reached: 0.405 ± 0.008, -0.256 ± 0.007
    assert np.all(s < 0.05)                                           # identified: 1σ 0.008 mm
    assert abs(r.fx - 1250.0) < 3 * r.sigma["fx"] and r.rms_px < 0.05 * np.sqrt(2) * 1.2
    flat_fit = calibrate_intrinsics(views, (1280, 1024))                # the same corners, board taken flat
    assert flat_fit.rms_px > 1.5 * r.rms_px                           # the bend shows in the residuals
    flat, _ = _warped_views((0.0, 0.0), 0.05, seed=4)
    f = calibrate_intrinsics(flat, (1280, 1024), board_sag=True)
    # reached: s_x 0.0006 ± 0.0070, s_y -0.0122 ± 0.0060 mm (0.1σ and 2.0σ from 0)
    assert np.all(np.abs(f.board_sag_mm) < 3 * np.array(f.board_sag_sigma_mm)), (f.board_sag_mm, f.board_sag_sigma_mm)
    res = reprojection_errors(f, flat)                                # residuals against the bent model
    assert np.sqrt(np.mean(np.concatenate([np.sum(e ** 2, axis=1) for e in res.values()]))) == pytest.approx(f.rms_px)


def test_per_view_noise_finds_the_noisy_view():
    views, _ = _warped_views((0.0, 0.0), 0.05, seed=5, noisy_view_factor=4.0)
    r = calibrate_intrinsics(views, (1280, 1024), per_view_noise=True)
    s = r.view_sigma_px
    assert s["v0"] == pytest.approx(0.2, rel=0.2)                      # the noisy view: 4 x 0.05 px
    assert all(v == pytest.approx(0.05, rel=0.2) for n, v in s.items() if n != "v0")
    assert r.board_sag_mm is None and abs(r.fx - 1250.0) < 3 * r.sigma["fx"]


def test_view_level_test_inflates_only_beyond_chance():
    from solver.intrinsics import view_test_scales

    assert view_test_scales({"fx": 1.3, "cx": 2.6}, 13) == {"fx": 1.0, "cx": 2.6}   # 1 % limit: z > 1.38
    assert view_test_scales({"fx": 1.3}, 13, level=0.2)["fx"] == 1.3               # 20 % limit: z > 1.15


def test_cli_board_sag_on_opencv_left():
    """OpenCV's sample board is not flat: a saddle of about ±0.16 mm, 6-8σ from 0 (mrcal finds ~0.2 mm)."""
    args = ["intrinsics", *map(str, OPENCV_LEFT), "--board", "9x6", "--square", "25", "--board-sag",
            "--no-systematic-check", "--json"]
    result = CliRunner().invoke(_app(), args)
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    sag = out["board_sag_mm"]
    assert sag["s_x"] == pytest.approx(0.165, abs=0.03) and sag["s_y"] == pytest.approx(-0.165, abs=0.03)
    assert abs(sag["s_x"]) > 4 * sag["sigma_s_x"] and abs(sag["s_y"]) > 4 * sag["sigma_s_y"]
    assert sag["extent_mm"] == [0.0, 200.0, 0.0, 125.0]
    assert out["view_sigma_px"] is None and out["rms_px"] < 0.24      # flat board: 0.2416 px
    assert out["sigma"]["fx"] == pytest.approx(np.sqrt(out["covariance"]["matrix"][0][0]))
