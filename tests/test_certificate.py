"""The certificate (solver/certificate.py) of a whole simulated run (the shared one of conftest.py), checked against result.json and
covariance.json. The run's report.html is copied to tests/artifacts/certificate/ for a human to look at."""

from __future__ import annotations

import json
import re
import shutil
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from solver.certificate import certificate_html

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "tests" / "artifacts" / "certificate"


class _Cells(HTMLParser):
    """Rows with data-parameter (optionally data-camera), their data-value cells in order; and the
    ids and texts of the page, to check it is self-contained."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: dict[tuple[str, str], list[str]] = {}
        self.tables: dict[str, list] = {}
        self._row: tuple[str, str] | None = None
        self._table: list[str] = []
        self.external: list[str] = []
        self.scripts = 0
        self.svgs = 0

    def handle_starttag(self, tag, attrs):  # noqa: ANN001
        a = dict(attrs)
        if tag == "table":
            self._table.append(a.get("id", ""))
        if tag == "tr" and "data-parameter" in a:
            self._row = (self._table[-1] if self._table else "", a["data-parameter"])
            self.rows[self._row] = []
        if tag == "td" and self._row is not None and "data-value" in a:
            self.rows[self._row].append(a["data-value"])
        if tag in ("img", "link", "script", "iframe") or (tag == "a" and a.get("href", "").startswith("http")):
            self.external.append(tag)
        if tag == "script":
            self.scripts += 1
        if tag == "svg":
            self.svgs += 1

    def handle_endtag(self, tag):  # noqa: ANN001
        if tag == "tr":
            self._row = None
        if tag == "table" and self._table:
            self._table.pop()


def _value(text: str) -> float | None:
    return None if text == "null" else float(text)


@pytest.fixture(scope="module")
def run_folder(finished_run):
    """The shared whole run (tests/conftest.py): its certificate, copied for a human to look at."""
    assert finished_run["state"] == "done", finished_run["message"]
    folder = finished_run["folder"]
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    for name in ("report.html", "result.json", "covariance.json"):
        shutil.copy(folder / name, ARTIFACTS / name)
    return folder, finished_run["run_id"], finished_run["outputs"]


def test_the_runs_certificate_carries_result_json_and_its_uncertainty(run_folder):
    folder, run_id, outputs = run_folder
    page = (folder / "report.html").read_text(encoding="utf-8")
    result = json.loads((folder / "result.json").read_text())
    cov = json.loads((folder / "covariance.json").read_text())
    cells = _Cells()
    cells.feed(page)
    assert cells.external == [] and cells.scripts == 0          # self-contained, prints anywhere
    assert cells.svgs == 1 + len(result["cameras"])               # residuals, one heatmap per camera
    assert run_id in page and "operator-test" in page
    for ident in outputs["preparation"]["identities"].values():   # device identities (serials, firmware)
        for v in ident.values():
            if isinstance(v, str) and v:
                assert v in page
    budget = {row["name"]: row for row in cov["budget"]["parameters"]}
    for cid, cam in result["cameras"].items():
        for n, axis in enumerate("xyz"):
            name = f"{cid}.r_bk^b.{axis}"
            value, sigma, U = (_value(v) for v in cells.rows[("camera-table", name)])
            assert value == cam["position_in_body_mm"][n]
            assert sigma == cam["sigma"]["position_in_body_mm"][n]
            assert U == budget[name]["U"]
            parts = budget[name]["budget"]
            # the corner-noise, reading and correlated-corner parts together are exactly result.json's σ;
            # U adds the rest, k = 2
            assert np.sqrt(parts["corner_noise"] ** 2 + parts["turntable_readings"] ** 2
                           + (parts["corner_correlated"] or 0.0) ** 2) == pytest.approx(sigma, rel=1e-6)
            total = np.sqrt(sum(v * v for v in parts.values() if v is not None))
            assert U == pytest.approx(2.0 * total, rel=1e-12) and U >= 2.0 * sigma
            assert parts["board_flatness"] is None                 # not evaluated, and not claimed as 0
        for n, axis in enumerate(("X_b", "Y_b", "Z_b")):
            name = f"{cid}.C_k^b.{axis}"
            sigma, U = (_value(v) for v in cells.rows[("camera-table", name)])   # its value is the Euler angles
            assert sigma == cam["sigma"]["rotation_body_deg"][n] and U == pytest.approx(2 * sigma, rel=1e-9)
        fx = [_value(v) for v in cells.rows[("camera-table", f"{cid}.fx")]]
        assert fx[:2] == [cam["intrinsics"]["fx"], cam["sigma"]["fx"]]
    for n, axis in enumerate("xyz"):
        value, sigma, U = (_value(v) for v in cells.rows[("turntable-table", f"r_wt^w.{axis}")])
        assert value == result["turntable"]["origin_in_world_mm"][n]
        assert sigma == result["turntable"]["sigma"]["origin_in_world_mm"][n]
    held = outputs["verify"]["held_back_rms_px"]
    for fid, rms in held.items():
        assert re.search(rf"<td>{re.escape(fid)}</td><td class=\"num\" data-value=\"{re.escape(repr(rms))}\"", page)
    lev = outputs["levelling"]
    assert f"tilt {lev['tilt_arcsec']:.1f} arcsec" in page
    main, aux = lev["pose_deg"]
    assert f"board measured at turntable pose (main {main:.4f}, aux {aux:.4f}) deg" in page   # as read back
    assert f"trace angle {outputs['laser_alignment']['trace_angle_deg']:.4f} deg" in page
    # pass/fail: this run is within the station's tolerances, held-back poses reproject well
    assert 'id=\'verdict\'>Overall: <span class="pass">pass</span>' in page
    assert "fail</span>" not in page


def test_a_certificate_says_fail_and_what_it_does_not_know(run_folder):
    folder, run_id, outputs = run_folder
    result = json.loads((folder / "result.json").read_text())
    bad_verify = {"held_back_rms_px": {k: 0.9 for k in outputs["verify"]["held_back_rms_px"]}}
    page = certificate_html(result, None, {"run_id": run_id, "verify": bad_verify,
                                           "levelling": dict(outputs["levelling"], within_tolerance=False,
                                                             override="board clamp stuck")})
    assert 'Overall: <span class="fail">fail</span>' in page
    assert "accepted by the operator: board clamp stuck" in page
    assert "No covariance: this result carries no expanded uncertainty" in page
    assert "identities not recorded" in page and "Operator</th><td>not recorded" in page
