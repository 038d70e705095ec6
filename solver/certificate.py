"""The calibration certificate: one printable, self-contained ``report.html`` (no external files,
no scripts; prints to PDF from any browser).

``certificate_html(result, covariance, run)`` is a pure function: ``result`` is result.json as a
dict, ``covariance`` covariance.json as a dict (or None: then no U and no uncertainty plots, and
it says so), ``run`` what the run knows (keys below, all optional). It holds station and device
identities, operator and date, the levelling and laser alignment results with the pose they were
measured at, per camera the parameters with expanded uncertainty U (k = 2) and its budget,
verification on held-back poses, the residual and projection-uncertainty plots (inline SVG) and
pass/fail against the station's tolerances.

``run`` keys: ``run_id``, ``station``, ``operator``, ``date``, ``identities`` (device -> dict or
text), ``levelling``, ``laser_alignment``, ``verify`` (the steps' outputs), ``tolerances``
(``levelling_arcsec``, ``laser_trace_deg``, ``verify_rms_px``), ``plan`` (the turntable capture's
``plan`` output with its ``predicted`` bound, when the information planner chose the poses).

Every number a test checks carries ``data-value`` (the value as written in result.json or
covariance.json, full precision) so a reader need not parse the rounded text.
"""

from __future__ import annotations

import html
import json
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

VERIFY_MAX_RMS_PX = 0.3
"""Held-back poses must reproject within this RMS, px, unless the station's tolerances say otherwise."""
PAPER_BAR = {"deg": 0.1, "mm": 0.6}
"""The paper's calibration errors (1σ): 0.1 deg per rotation, 0.6 mm per position; U is held to 2x."""
SOURCE_LABELS = {"corner_noise": "corner noise", "turntable_readings": "turntable readings",
                 "corner_correlated": "correlated corner errors", "board_scale": "board scale",
                 "board_flatness": "board flatness", "gauge_h": "gauge h"}

_CSS = """
body { font: 11pt/1.35 "DejaVu Sans", Arial, sans-serif; color: #111; margin: 18mm; }
h1 { font-size: 17pt; margin: 0 0 2mm; } h2 { font-size: 13pt; margin: 6mm 0 2mm; border-bottom: 1px solid #999; }
table { border-collapse: collapse; margin: 2mm 0; font-size: 9.5pt; }
th, td { border: 1px solid #bbb; padding: 1mm 2mm; text-align: left; vertical-align: top; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
.pass { color: #064; font-weight: bold; } .fail { color: #a00; font-weight: bold; }
.note { color: #444; font-size: 9pt; } .verdict { font-size: 14pt; margin: 3mm 0; }
.plots { display: flex; flex-wrap: wrap; gap: 4mm; } figure { margin: 0; } figcaption { font-size: 9pt; color: #444; }
@media print { body { margin: 10mm; } h2 { break-after: avoid; } table, figure { break-inside: avoid; } }
"""


def _e(v: Any) -> str:
    return html.escape(str(v), quote=True)


def _num(v: float | None, digits: int, value: float | None = None) -> str:
    """A right-aligned cell; ``data-value`` keeps full precision. Null shows as "not estimated"."""
    if v is None:
        return '<td class="num" data-value="null">not estimated</td>'
    dv = v if value is None else value
    return f'<td class="num" data-value="{dv!r}">{v:.{digits}f}</td>'


def _verdict(ok: bool | None, text_ok: str = "pass", text_fail: str = "fail") -> str:
    if ok is None:
        return '<span class="note">not checked</span>'
    return f'<span class="{"pass" if ok else "fail"}">{text_ok if ok else text_fail}</span>'


def _pose(p: Any) -> str:
    """A turntable pose (main, aux) as read back, degrees; "not recorded" when the run has none."""
    if not p or len(p) != 2:
        return "not recorded"
    return f"(main {float(p[0]):.4f}, aux {float(p[1]):.4f}) deg"


def _poses(ps: Any) -> str:
    if not ps:
        return "not recorded"
    return "; ".join(f"({float(a):.3f}, {float(b):.3f})" for a, b in ps) + " deg (main, aux) as read back"


def _kv_table(rows: list[tuple[str, str]]) -> str:
    return "<table>" + "".join(f"<tr><th>{_e(k)}</th><td>{v}</td></tr>" for k, v in rows) + "</table>"


def _budget_rows(covariance: dict | None) -> dict[str, dict]:
    if not covariance or "budget" not in covariance:
        return {}
    return {row["name"]: row for row in covariance["budget"]["parameters"]}


# --- plots ---------------------------------------------------------------------------------

def residual_plot_svg(per_frame: dict[str, float], width: int = 640, height: int = 180) -> str:
    """Per-frame RMS residual (px per coordinate), one bar per frame, grouped by camera (frame id prefix)."""
    items = sorted(per_frame.items())
    if not items:
        return "<p class='note'>no residuals</p>"
    top = max(v for _, v in items) * 1.15 or 1.0
    pad_l, pad_b = 44, 22
    bw = (width - pad_l - 6) / len(items)
    colors = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e"]
    cams = sorted({k.split("-")[0] for k, _ in items})
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" role="img" '
           f'aria-label="residual per frame">']
    for t in range(5):
        v = top * t / 4
        y = height - pad_b - (height - pad_b - 8) * t / 4
        out.append(f'<line x1="{pad_l}" x2="{width - 4}" y1="{y:.1f}" y2="{y:.1f}" stroke="#ddd"/>'
                   f'<text x="{pad_l - 4}" y="{y + 3:.1f}" font-size="9" text-anchor="end">{v:.3f}</text>')
    for n, (fid, v) in enumerate(items):
        h = (height - pad_b - 8) * v / top
        color = colors[cams.index(fid.split("-")[0]) % len(colors)]
        out.append(f'<rect x="{pad_l + n * bw:.1f}" y="{height - pad_b - h:.1f}" width="{max(bw - 1, 0.5):.1f}" '
                   f'height="{h:.1f}" fill="{color}"><title>{_e(fid)}: {v:.4f} px</title></rect>')
    legend = "  ".join(f"camera {c}" for c in cams)
    out.append(f'<text x="{pad_l}" y="{height - 6}" font-size="10">frames ({_e(legend)}; colours in that order), '
               f'RMS px per coordinate</text></svg>')
    return "".join(out)


def _heat(v: float, vmax: float) -> str:
    t = max(0.0, min(1.0, v / vmax)) if vmax > 0 else 0.0
    r, g, b = int(255 * t), int(80 + 150 * (1 - t)), int(255 * (1 - t))
    return f"rgb({r},{g},{b})"


def projection_heatmap_svg(pu: dict, cell: int = 16) -> str:
    """Projection 1σ over the image grid: colour per sample, observed samples with a dark border,
    samples outside the valid-intrinsics region crossed."""
    sigma = pu["sigma_px"]
    rows, cols = len(sigma), len(sigma[0])
    vmax = pu["threshold_px"]                       # red at the valid-intrinsics threshold and beyond
    w, h = max(cols * cell, 330), rows * cell + 30
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" role="img" '
           f'aria-label="projection uncertainty">']
    for i in range(rows):
        for j in range(cols):
            v = sigma[i][j]
            x, y = j * cell, i * cell
            stroke = ' stroke="#000" stroke-width="1.5"' if pu["observed"][i][j] else ""
            out.append(f'<rect x="{x}" y="{y}" width="{cell}" height="{cell}" fill="{_heat(v, vmax)}"{stroke}>'
                       f'<title>({pu["grid_x_px"][j]:.0f}, {pu["grid_y_px"][i]:.0f}) px: {v:.4f} px</title></rect>')
            if not pu["valid"][i][j]:
                out.append(f'<path d="M{x + 3} {y + 3}L{x + cell - 3} {y + cell - 3}M{x + cell - 3} {y + 3}'
                           f'L{x + 3} {y + cell - 3}" stroke="#fff" stroke-width="1.2"/>')
    out.append(f'<text x="0" y="{h - 17}" font-size="9">blue 0 to red {vmax:g} px and more; outlined: boards seen;</text>'
               f'<text x="0" y="{h - 5}" font-size="9">crossed: 1σ &gt; {pu["threshold_px"]:g} px (outside the '
               'valid-intrinsics region)</text></svg>')
    return "".join(out)


# --- the document ---------------------------------------------------------------------------

def _camera_table(result: dict, budget: dict[str, dict]) -> tuple[str, bool | None]:
    """Per camera: value, 1σ (result.json) and U (k = 2) for the pose and fx, fy, cx, cy."""
    head = ("<table id='camera-table'><tr><th>camera</th><th>parameter</th><th>value</th><th>1σ</th>"
            "<th>U (k=2)</th><th>unit</th><th>U within 2x the paper's bar</th></tr>")
    body, all_ok = [], True if budget else None
    for cid, cam in result["cameras"].items():
        sig = cam.get("sigma") or {}
        rows = []
        for n, axis in enumerate(("X_b", "Y_b", "Z_b")):
            rows.append((f"rotation about {axis}", f"{cid}.C_k^b.{axis}", None,
                         (sig.get("rotation_body_deg") or [None] * 3)[n], "deg", 5))
        for n, axis in enumerate("xyz"):
            rows.append((f"r_bk^b {axis}", f"{cid}.r_bk^b.{axis}", cam["position_in_body_mm"][n],
                         (sig.get("position_in_body_mm") or [None] * 3)[n], "mm", 4))
        for key in ("fx", "fy", "cx", "cy"):
            rows.append((key, f"{cid}.{key}", cam["intrinsics"][key], sig.get(key), "px", 3))
        euler = ", ".join(f"{v:.4f}" for v in cam["euler_213_deg"])
        for n, (label, name, value, s, unit, digits) in enumerate(rows):
            b = budget.get(name)
            U = None if b is None else b["U"]
            ok = None
            if U is not None and unit in PAPER_BAR:
                ok = U <= 2 * PAPER_BAR[unit]
                all_ok = all_ok and ok
            first = (f"<th rowspan='{len(rows)}'>{_e(cid)}<br><span class='note'>Euler 2-1-3 {euler} deg</span></th>"
                     if n == 0 else "")
            value_cell = "<td class='num note'>see Euler</td>" if value is None else _num(value, digits)
            body.append(f"<tr data-camera='{_e(cid)}' data-parameter='{_e(name)}'>{first}<td>{_e(label)}</td>"
                        f"{value_cell}{_num(s, digits + 1)}{_num(U, digits + 1)}<td>{unit}</td>"
                        f"<td>{_verdict(ok) if unit in PAPER_BAR else ''}</td></tr>")
    return head + "".join(body) + "</table>", all_ok


def _budget_table(covariance: dict) -> str:
    b = covariance["budget"]
    inp = b["inputs"]
    head = ("<table id='budget-table'><tr><th>parameter</th><th>unit</th>"
            + "".join(f"<th>{_e(SOURCE_LABELS[s])} (1σ)</th>" for s in SOURCE_LABELS)
            + f"<th>combined u</th><th>U (k={b['k']:g})</th></tr>")
    rows = []
    for row in b["parameters"]:
        if row["name"].split(".")[-1] in ("k1", "k2", "p1", "p2", "k3"):
            continue
        digits = 5 if row["unit"] == "deg" else 4 if row["unit"] == "mm" else 3
        rows.append(f"<tr data-parameter='{_e(row['name'])}'><td>{_e(row['name'])}</td><td>{_e(row['unit'])}</td>"
                    + "".join(_num(row["budget"].get(s), digits) for s in SOURCE_LABELS)
                    + _num(row["u"], digits) + _num(row["U"], digits) + "</tr>")
    notes = (f"<p class='note'>Inputs: corner noise {inp['corner_sigma_px']:.4f} px per coordinate (estimated from the "
             f"residuals); turntable readings 1σ {inp['turntable_reading_sigma_arcsec']:g} arcsec (the turntable's "
             f"stated accuracy, a prior in the solve); board scale {inp['board_scale_ppm']:.0f} ppm "
             f"({_e(inp['board_scale_source'])}); board flatness: {_e(inp['board_flatness_source'])}; gauge h 1σ "
             f"{inp['gauge_sigma_mm']:g} mm ({_e(inp['gauge_source'])}). Linear propagation from the covariance; "
             "the corner-noise and reading parts split the solve's covariance exactly.</p>")
    return head + "".join(rows) + "</table>" + notes


def _alignment_section(run: dict, tolerances: dict) -> tuple[str, list[tuple[str, bool | None]]]:
    lev, las = run.get("levelling") or {}, run.get("laser_alignment") or {}
    checks = []
    rows = []
    if lev:
        tol = lev.get("tolerance_arcsec") or tolerances.get("levelling_arcsec", "?")
        ok = bool(lev.get("within_tolerance"))
        rows.append(("Levelling (Z_t against Z_w)",
                     f"tilt {lev.get('tilt_arcsec', float('nan')):.1f} arcsec (about X {lev.get('about_x_arcsec', float('nan')):.1f}, "
                     f"about Y {lev.get('about_y_arcsec', float('nan')):.1f}); tolerance {tol} arcsec; "
                     f"board measured at turntable pose {_pose(lev.get('pose_deg'))}, mounting surface "
                     f"tilt {', '.join(f'{v:.4f}' for v in lev.get('surface_tilt_deg', []))} deg measured at "
                     f"{_pose(lev.get('surface_pose_deg'))}; "
                     f"{lev.get('iterations', '?')} adjustment(s) " + _verdict(ok)
                     + (f"; accepted by the operator: {_e(lev['override'])}" if lev.get("override") else "")))
        checks.append(("levelling within tolerance", ok))
    if las:
        ok = bool(las.get("within_tolerance"))
        tol = las.get("tolerance_deg") or tolerances.get("laser_trace_deg", "?")
        rows.append(("Laser alignment (board heading)",
                     f"trace angle {las.get('trace_angle_deg', float('nan')):.4f} deg; tolerance {tol} deg; measured by camera "
                     f"{_e(las.get('camera', '?'))} over the sweep poses {_poses(las.get('sweep_pose_deg'))}; "
                     f"{las.get('iterations', '?')} adjustment(s) " + _verdict(ok)
                     + (f"; accepted by the operator: {_e(las['override'])}" if las.get("override") else "")))
        checks.append(("laser trace within tolerance", ok))
    if not rows:
        return "<p class='note'>No levelling or alignment results in this run.</p>", checks
    return _kv_table(rows), checks


def _plan_section(plan: dict | None) -> str:
    """The capture plan the run followed (turntable frames, hand-held frames or none, motion time)
    and, when the information planner chose it, its final predicted 1σ of every extrinsic against
    the target (deg, mm), each with ``data-value``."""
    if not plan:
        return "<p class='note'>The capture plan was not recorded in this run.</p>"
    per_camera = ", ".join(f"{_e(c)} {n}" for c, n in (plan.get("per_camera") or {}).items())
    free = plan.get("free_frames") or 0
    rows = [("Planner", _e(plan.get("planner", "?"))),
            ("Turntable frames", f"<span data-value='{plan.get('turntable_frames')!r}'>{plan.get('turntable_frames')}</span>"
             + (f" ({per_camera})" if per_camera else "")),
            ("Hand-held frames", f"<span data-value='{free!r}'>{free}</span>" + (" (hands-free)" if not free else "")),
            ("Motion time", f"<span data-value='{plan.get('motion_s')!r}'>{float(plan.get('motion_s') or 0):.1f}</span> s "
             "(planned moves from the zero pose, both axes on the table's trapezoid, plus settling)")]
    predicted = plan.get("predicted")
    if not predicted:
        return _kv_table(rows) + ("<p class='note'>No predicted σ: this capture followed today's sweeps, which are "
                                  "not chosen by their information (<code>mfns plan</code> gives the bound of a plan).</p>")
    worst = predicted.get("worst_ratio")
    met = predicted.get("met")
    rows.append(("Predicted σ against the target", (
        f"worst σ / target <span id='plan-worst-ratio' data-value='{worst!r}'>"
        f"{'–' if worst is None else f'{worst:.3f}'}</span>"
        + (f" ({_e(predicted['worst'])})" if predicted.get("worst") else "") + "; "
        + _verdict(met, "every target met", "targets missed"))))
    sigma, target = predicted.get("sigma") or {}, predicted.get("target") or {}
    body = "".join(
        f"<tr data-parameter='{_e(k)}'><td>{_e(k)}</td>{_num(v, 5)}{_num(target.get(k), 5)}"
        f"{_num(None if v is None or not target.get(k) else v / target[k], 3)}"
        f"<td>{'deg' if k.endswith('_deg') else 'mm'}</td></tr>" for k, v in sigma.items())
    proj, ptarget = predicted.get("projection_px") or {}, predicted.get("projection_target_px") or {}
    body += "".join(
        f"<tr data-parameter='{_e(c)}.projection'><td>camera {_e(c)}: projection uncertainty over the observed area</td>"
        f"{_num(v, 4)}{_num(ptarget.get(c), 4)}{_num(None if v is None or not ptarget.get(c) else v / ptarget[c], 3)}"
        "<td>px</td></tr>" for c, v in proj.items())
    short = "".join(f"<li>{_e(x)}</li>" for x in predicted.get("shortfall") or [])
    return (_kv_table(rows)
            + "<table id='plan-table'><tr><th>component</th><th>predicted 1σ</th><th>target 1σ</th><th>ratio</th>"
            f"<th>unit</th></tr>{body}</table>"
            + (f"<p>The turntable alone misses:</p><ul id='plan-shortfall'>{short}</ul>" if short else ""))


def certificate_html(result: dict, covariance: dict | None, run: dict | None = None) -> str:
    """The certificate of one calibration as a self-contained HTML string (see the module docstring)."""
    run = run or {}
    tolerances = dict(run.get("tolerances") or {})
    verify_limit = float(tolerances.get("verify_rms_px", VERIFY_MAX_RMS_PX))
    budget = _budget_rows(covariance)
    ids = run.get("identities") or {}
    id_rows = [(k, _e(", ".join(f"{a}: {b}" for a, b in v.items()) if isinstance(v, dict) else v)) for k, v in ids.items()]
    header = _kv_table([
        ("Station", _e(run.get("station", "not recorded"))), ("Run", _e(run.get("run_id", "not recorded"))),
        ("Operator", _e(run.get("operator", "not recorded"))), ("Date", _e(run.get("date", "not recorded"))),
        ("Method", _e(result.get("method"))), ("Dataset (manifest sha256)", _e((result.get("dataset") or {}).get("sha256", "?"))),
        ("Gauge", _e(", ".join(f"{k} {v}" for k, v in (result.get("gauge") or {}).items() if v is not None))),
    ] + (id_rows or [("Devices", "identities not recorded")]))
    align, checks = _alignment_section(run, tolerances)
    cam_table, cams_ok = _camera_table(result, budget)
    if cams_ok is not None:
        checks.append(("U within 2x the paper's bar (0.1 deg, 0.6 mm at 1σ)", cams_ok))
    tt = result["turntable"]
    tsig = tt.get("sigma") or {}
    tt_rows = "".join(
        f"<tr data-parameter='r_wt^w.{a}'><td>r_wt^w {a}</td>{_num(tt['origin_in_world_mm'][n], 4)}"
        f"{_num((tsig.get('origin_in_world_mm') or [None] * 3)[n], 5)}"
        f"{_num((budget.get(f'r_wt^w.{a}') or {}).get('U'), 5)}<td>mm</td></tr>" for n, a in enumerate("xyz"))
    tt_table = ("<table id='turntable-table'><tr><th>parameter</th><th>value</th><th>1σ</th><th>U (k=2)</th><th>unit</th></tr>"
                f"<tr><td>C_t^w Euler 2-1-3</td><td class='num'>{', '.join(f'{v:.4f}' for v in tt['euler_213_deg'])}</td>"
                f"<td class='num'>{', '.join('–' if v is None else f'{v:.5f}' for v in (tsig.get('euler_213_deg') or [None] * 3))}</td>"
                f"<td></td><td>deg</td></tr>{tt_rows}</table>")
    ver = run.get("verify") or {}
    held = ver.get("held_back_rms_px") or {}
    if held:
        ver_ok = max(held.values()) <= verify_limit
        checks.append((f"held-back poses reproject within {verify_limit:g} px RMS", ver_ok))
        ver_html = ("<table id='verify-table'><tr><th>held-back frame</th><th>RMS (px)</th></tr>"
                    + "".join(f"<tr><td>{_e(k)}</td>{_num(v, 4)}</tr>" for k, v in sorted(held.items()))
                    + f"</table><p>Largest {max(held.values()):.4f} px against {verify_limit:g} px: {_verdict(ver_ok)}</p>")
    else:
        ver_html = "<p class='note'>No held-back poses were taken in this run.</p>"
    residuals = result.get("residuals") or {}
    plots = [f"<figure>{residual_plot_svg(residuals.get('per_frame') or {})}<figcaption>Residual per frame: "
             f"corner RMS {residuals.get('rms_px', float('nan')):.4f} px per coordinate, corner σ "
             f"{residuals.get('sigma_px', float('nan')):.4f} px.</figcaption></figure>"]
    if covariance:
        for cid, pu in (covariance.get("projection_uncertainty") or {}).items():
            plots.append(f"<figure data-camera='{_e(cid)}'>{projection_heatmap_svg(pu)}<figcaption>Camera {_e(cid)}: "
                         f"projection 1σ of a body-fixed point at {pu['distance_mm']:.0f} mm; median "
                         f"{pu['median_observed_px']:.4f} px, max {pu['max_observed_px']:.4f} px where the boards were; "
                         f"valid-intrinsics region (≤ {pu['threshold_px']:g} px) {100 * pu['valid_fraction']:.0f} % "
                         "of the image.</figcaption></figure>")
    budget_html = _budget_table(covariance) if covariance and "budget" in covariance else (
        "<p class='note'>No covariance: this result carries no expanded uncertainty.</p>")
    overall = all(ok for _, ok in checks if ok is not None) if checks else None
    verdict_rows = "".join(f"<tr><td>{_e(what)}</td><td>{_verdict(ok)}</td></tr>" for what, ok in checks)
    warnings = "".join(f"<li>{_e(w)}</li>" for w in result.get("warnings") or [])
    title = f"Calibration certificate, {run.get('station', 'MFNS')} {run.get('run_id', '')}".strip()
    return (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>"
        f"<h1>{_e(title)}</h1><p class='note'>Multiple Field-of-View Navigation System: camera installation "
        "by the CPC method (Shi et al., Sensors 2017, 17, 655), joint estimator. Frames and units: "
        "CONVENTIONS.md; angles in degrees, lengths in mm, pixels in OpenCV's convention.</p>"
        f"<p class='verdict' id='verdict'>Overall: {_verdict(overall)}</p>"
        f"<h2>Identities</h2>{header}"
        f"<h2>Levelling and laser alignment</h2>{align}"
        f"<h2>Cameras (U: expanded uncertainty, k = 2)</h2>{cam_table}"
        f"<h2>Turntable in the world</h2>{tt_table}"
        f"<h2>Uncertainty budget</h2>{budget_html}"
        f"<h2>Capture plan</h2>{_plan_section(run.get('plan'))}"
        f"<h2>Verification on held-back poses</h2>{ver_html}"
        f"<h2>Residuals and projection uncertainty</h2><div class='plots'>{''.join(plots)}</div>"
        f"<h2>Pass / fail</h2><table id='checks'>{verdict_rows}</table>"
        + (f"<h2>Warnings</h2><ul>{warnings}</ul>" if warnings else "")
        + "</body></html>"
    )


def certificate_from_folder(folder: str | os.PathLike[str], *, run_id: str, station: dict, operator: str | None,
                            outputs: dict[str, dict]) -> str:
    """The certificate of a run's folder: its result.json and covariance.json (if any), the station
    file as a dict (name, tolerances), who requested the run, and the steps' outputs so far
    (preparation's device identities, levelling, laser_alignment, verify). Dated now (UTC)."""
    root = Path(folder)
    result = json.loads((root / "result.json").read_text(encoding="utf-8"))
    cov_path = root / "covariance.json"
    covariance = json.loads(cov_path.read_text(encoding="utf-8")) if cov_path.exists() else None
    run = {"run_id": run_id, "station": station.get("name", "?"), "operator": operator or "not recorded",
           "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
           "identities": (outputs.get("preparation") or {}).get("identities") or {},
           "levelling": outputs.get("levelling"), "laser_alignment": outputs.get("laser_alignment"),
           "verify": outputs.get("verify"), "tolerances": station.get("tolerances") or {}}
    capture = outputs.get("turntable_capture") or {}
    if capture.get("plan"):
        run["plan"] = {**capture["plan"], "predicted": capture.get("predicted")}
    return certificate_html(result, covariance, run)


__all__ = ["certificate_from_folder", "certificate_html", "residual_plot_svg", "projection_heatmap_svg"]
