"""`mfns render` and `mfns validate`: a simulated capture per DATASET.md, truth included."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.main import app
from simulators.scene import load_scenario
from solver.dataset import load_dataset
from solver.frames import rvec_tvec_to_pose
from solver.planning import board_view


def test_cli_render_then_validate(tmp_path):
    out = tmp_path / "random-2"
    run = CliRunner().invoke(app, ["render", "--scenario", "random", "--seed", "2", str(out)])
    assert run.exit_code == 0, run.output
    check = CliRunner().invoke(app, ["validate", str(out)])
    assert check.exit_code == 0, check.output
    assert "33 turntable and 30 free frames, truth included" in check.output


@pytest.mark.parametrize("scenario", ["paper", "paper-misaligned"])
def test_rendered_captures_validate(rendered_capture, scenario):
    run = CliRunner().invoke(app, ["validate", str(rendered_capture(scenario, 1))])
    assert run.exit_code == 0, run.output


def test_cli_render_refuses_an_unknown_scenario_and_a_used_folder(tmp_path):
    run = CliRunner().invoke(app, ["render", "--scenario", "nope", str(tmp_path / "a")])
    assert run.exit_code == 2 and "unknown scenario" in run.output
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "x").write_text("")
    run = CliRunner().invoke(app, ["render", str(tmp_path / "b")])
    assert run.exit_code == 2 and "not empty" in run.output


def test_validate_names_what_is_wrong(rendered_capture, tmp_path):
    src = rendered_capture("paper", 1)
    manifest = json.loads((src / "manifest.json").read_text())
    manifest["frames"][0]["camera"] = "q"
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    run = CliRunner().invoke(app, ["validate", str(tmp_path)])
    assert run.exit_code == 1 and "unknown camera id 'q'" in run.output


def test_capture_follows_section_4_2_with_the_truth(rendered_capture):
    ds = load_dataset(rendered_capture("paper", 1))
    m = ds.manifest
    sc = load_scenario("paper")
    truth = ds.truth_frames()
    geometry = sc.geometry()
    errors_arcsec = []
    for cam in ("x", "y", "z"):
        assert len(m.frames_of(cam, "turntable")) == 11 and len(m.frames_of(cam, "free")) == 10
        for f in m.frames_of(cam, "turntable"):
            t = truth[f.id].turntable_deg
            errors_arcsec += [(t.main - f.turntable_deg.main) * 3600, (t.aux - f.turntable_deg.aux) * 3600]
            assert board_view(geometry, cam, f.turntable_deg.main, f.turntable_deg.aux).visible
            C_k_w, r_wk_w = rvec_tvec_to_pose(truth[f.id].rvec, truth[f.id].tvec_mm)
            C_true, r_true = sc.camera_pose(cam, t.main, t.aux)
            assert np.allclose(C_k_w, C_true, atol=1e-12) and np.allclose(r_wk_w, r_true, atol=1e-9)
        for f in m.frames:
            assert f.sha256 and len(f.sha256) == 64
    # The recorded readings carry the turntable's 8 arcsec reading error (66 draws).
    assert 5.0 < np.std(errors_arcsec) < 11.5
    assert ds.truth_result().gauge.mount_height_mm == pytest.approx(107.8)
    assert m.cameras[1].model_extra["nominal_euler_213_deg"] == [90.0, 0.0, 0.0]
