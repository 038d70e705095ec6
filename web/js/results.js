// The results of a run: per-camera table with 1σ, the method=paper figures beside the joint
// ones, residual plots (per frame, per camera, vectors over the image) beside each camera's
// projection uncertainty over the image (covariance.json), and the station's history of
// calibrations (the drift of each parameter over time, with 1σ bars).

import { ApiError, get } from "./api.js";
import { act, button, clear, fmt, fmtTime, h, messageBox } from "./dom.js";
import { PALETTE, barChart, errorPlot, niceCeil, uncertaintyMap, vectorField } from "./plot.js";
import { downloads } from "./run.js";
import { stateBadge } from "./runs.js";

const PARAMS = [
  ["euler_213_deg.0", "Euler 2-1-3, 1st angle (°)"], ["euler_213_deg.1", "Euler 2-1-3, 2nd angle (°)"],
  ["euler_213_deg.2", "Euler 2-1-3, 3rd angle (°)"], ["position_in_body_mm.0", "position x in body (mm)"],
  ["position_in_body_mm.1", "position y in body (mm)"], ["position_in_body_mm.2", "position z in body (mm)"],
  ["fx", "fx (px)"], ["fy", "fy (px)"], ["cx", "cx (px)"], ["cy", "cy (px)"],
];

async function optional(path) {
  try { return await get(path); } catch (e) {
    if (e instanceof ApiError && e.status === 404) return { missing: e.message };
    throw e;
  }
}

/** value and σ of a parameter of a camera of a result document ("euler_213_deg.1", "fx", ...). */
function param(cam, key) {
  if (!cam) return [NaN, NaN];
  const [name, i] = key.split(".");
  const sig = cam.sigma || {};
  if (i !== undefined) return [cam[name]?.[Number(i)], sig[name]?.[Number(i)]];
  const v = cam.intrinsics ? cam.intrinsics[name] : cam[name];
  return [v, sig[name]];
}

/** Is this camera's 2-1-3 Euler triple near gimbal lock (|φ| within 5° of 90°, CONVENTIONS.md)? */
export function nearGimbalLock(cam) {
  const phi = cam?.euler_213_deg?.[0];
  return Number.isFinite(phi) && Math.abs(Math.abs(phi) - 90) < GIMBAL_MARGIN_DEG;
}
const GIMBAL_MARGIN_DEG = 5;

/** Width of the plots over the image (SVG units): the residual vectors and the projection uncertainty share it. */
const OVER_IMAGE_W = 560;

/**
 * The top of the projection-uncertainty colour scale shared by the cameras (px): twice the
 * valid-intrinsics threshold, or 1.25 x the largest 1σ where the boards were if larger, rounded
 * up to 1, 2, 2.5 or 5 x 10^k. Values above it take the top colour (the extrapolated corners).
 */
export function projectionScale(list) {
  const top = Math.max(...list.map((pu) => Math.max(2 * (pu.threshold_px || 0), 1.25 * (pu.max_observed_px || 0))), 0);
  return niceCeil(top || Math.max(...list.flatMap((pu) => pu.sigma_px.flat())));
}

/**
 * What makes a projection_uncertainty entry unusable (docs/FORMATS.md), or null: a grid of at
 * least 2 x 2 increasing samples, sigma_px / observed / valid of rows x columns, every 1σ a finite
 * number ≥ 0, a positive threshold, and `valid` what the threshold says of `sigma_px`.
 */
export function projectionProblem(pu) {
  const gx = pu?.grid_x_px, gy = pu?.grid_y_px;
  const increasing = (g) => Array.isArray(g) && g.length >= 2 && g.every((v, i) => Number.isFinite(v) && (i === 0 || v > g[i - 1]));
  if (!increasing(gx) || !increasing(gy)) return "its grid_x_px / grid_y_px are not two increasing lists of pixels";
  const shaped = (m) => Array.isArray(m) && m.length === gy.length && m.every((r) => Array.isArray(r) && r.length === gx.length);
  for (const key of ["sigma_px", "observed", "valid"]) {
    if (!shaped(pu[key])) return `its ${key} is not ${gy.length} rows of ${gx.length} samples (the grid's)`;
  }
  if (!pu.sigma_px.flat().every((v) => typeof v === "number" && Number.isFinite(v) && v >= 0)) return "a 1σ in sigma_px is not a finite number ≥ 0";
  if (!(pu.threshold_px > 0)) return "its threshold_px is not a positive number";
  if (pu.sigma_px.some((r, i) => r.some((v, j) => (v <= pu.threshold_px) !== (pu.valid[i][j] === true)))) return "its valid cells are not those with 1σ ≤ threshold_px";
  return null;
}

/** The image size of a camera (px): its residual vectors', else from the grid (its last sample is width - 1, height - 1). */
function imageSize(pu, vectors, cid) {
  const v = Object.values(vectors || {}).find((e) => e.camera === cid && e.width);
  if (v) return [v.width, v.height];
  return [Math.round(pu.grid_x_px[pu.grid_x_px.length - 1] + 1), Math.round(pu.grid_y_px[pu.grid_y_px.length - 1] + 1)];
}

const pm = (v, s, d) => (Number.isFinite(s) && s > 0 ? `${fmt(v, d)} ± ${fmt(s, d + 1)}` : fmt(v, d));
const digits = (key) => (key.startsWith("euler") ? 4 : key.startsWith("position") ? 3 : 2);

export async function resultsPage(el, runId) {
  const box = messageBox();
  const id = encodeURIComponent(runId);
  const run = await get(`/runs/${id}`);
  clear(el, h("div", { class: "page-head" }, h("h2", {}, "Results of run ", h("span", { class: "mono" }, runId)), stateBadge(run.state),
    h("a", { href: `#/run/${id}`, class: "btn" }, "The run's steps")), box);
  const joint = await optional(`/runs/${id}/result`);
  if (joint.missing) { box.error(joint.missing); return; }
  const hasCovariance = (run.files || []).includes("covariance.json");
  const [paper, residuals, history, covariance] = await Promise.all([optional(`/runs/${id}/result?method=paper`),
    optional(`/runs/${id}/residuals`), get(`/stations/${encodeURIComponent(run.station)}/history`).catch((e) => ({ missing: e.message })),
    hasCovariance ? optional(`/runs/${id}/files/covariance.json`).catch((e) => ({ missing: `covariance.json could not be read (${e.message})` }))
      : { missing: "this run has no covariance.json (a method=paper result, or a run from before it was written)" }]);
  const cams = Object.keys(joint.cameras || {});

  // --- the per-camera table ----------------------------------------------------------------
  // The σ about the body axes leads: it stays sound where the Euler angles do not (near gimbal lock).
  const locked = cams.filter((c) => nearGimbalLock(joint.cameras[c]));
  const summary = h("table", { class: "table results", id: "result-table" },
    h("caption", {}, `method=joint · ${joint.dataset?.frames_used ?? "?"} frames · fit RMS ${fmt(joint.residuals?.rms_px, 4)} px · corner σ ${fmt(joint.residuals?.sigma_px, 4)} px`),
    h("thead", {}, h("tr", {}, ["Camera", "Rotation 1σ about the body X, Y, Z axes (°)", "Euler 2-1-3 φ, θ, ψ (°) ± 1σ", "Position in body (mm) ± 1σ", "fx, fy (px) ± 1σ", "cx, cy (px) ± 1σ", "Fit RMS (px)"].map((t) => h("th", { scope: "col" }, t)))),
    h("tbody", {}, cams.map((c) => {
      const k = joint.cameras[c], sg = k.sigma || {};
      const lock = locked.includes(c);
      return h("tr", { dataset: { camera: c, gimbal: lock ? "near" : "" } }, h("th", { scope: "row" }, c),
        h("td", { class: "num lead" }, (sg.rotation_body_deg || []).map((v) => fmt(v, 5)).join("\n") || "–"),
        h("td", { class: ["num", lock ? "ill" : ""], title: lock ? "near gimbal lock: see the note under the table" : null },
          k.euler_213_deg.map((v, i) => pm(v, sg.euler_213_deg?.[i], 4)).join("\n"), lock ? h("span", { class: "ill-mark" }, " †") : null),
        h("td", { class: "num" }, k.position_in_body_mm.map((v, i) => pm(v, sg.position_in_body_mm?.[i], 3)).join("\n")),
        h("td", { class: "num" }, [pm(k.intrinsics.fx, sg.fx, 2), pm(k.intrinsics.fy, sg.fy, 2)].join("\n")),
        h("td", { class: "num" }, [pm(k.intrinsics.cx, sg.cx, 2), pm(k.intrinsics.cy, sg.cy, 2)].join("\n")),
        h("td", { class: "num" }, fmt(k.intrinsics.rms_px, 4)));
    })));
  const tt = joint.turntable || {};
  const turntable = h("p", { class: "muted", id: "turntable-result" },
    `Turntable in the world (C_t^w): Euler 2-1-3 ${(tt.euler_213_deg || []).map((v, i) => pm(v, tt.sigma?.euler_213_deg?.[i], 4)).join(", ")} °; `,
    `origin ${(tt.origin_in_world_mm || []).map((v, i) => pm(v, tt.sigma?.origin_in_world_mm?.[i], 3)).join(", ")} mm.`);
  const gimbalNote = locked.length ? h("p", { class: "note", id: "gimbal-note" }, "† ", locked.map((c) => `camera ${c}: φ = ${fmt(joint.cameras[c].euler_213_deg[0], 2)}°`).join(", "),
    `, within ${GIMBAL_MARGIN_DEG}° of 90°: the 2-1-3 Euler angles are near gimbal lock there (θ and ψ turn about nearly the same axis, so their σ are large and trade off); the σ about the body axes is the measure to read.`) : null;
  const warnings = (joint.warnings || []).length ? h("ul", { class: "warnings" }, joint.warnings.map((w) => h("li", {}, w))) : null;

  // --- method=paper beside method=joint ------------------------------------------------------
  const compare = h("section", { class: "compare", id: "compare" }, h("h3", {}, "method=paper beside method=joint"));
  if (paper.missing) compare.append(h("p", { class: "muted" }, paper.missing));
  else {
    compare.append(h("p", { class: "hint" }, "The paper's chain (Appendix A) is kept as the baseline; the joint estimator is the result. ",
      ...(paper.warnings || []).map((w) => `${w}. `)));
    compare.append(h("div", { class: "compare-grid" }, cams.map((c) => h("table", { class: "table compact", id: `compare-${c}` },
      h("caption", {}, `camera ${c}`),
      h("thead", {}, h("tr", {}, ["", "joint ± 1σ", "paper", "paper − joint"].map((t) => h("th", { scope: "col" }, t)))),
      h("tbody", {}, [
        // the rotation errors first: the rotation taking joint's C_k^b to paper's, about the body axes,
        // and its angle; the Euler differences below are differences of angles, not rotation errors
        h("tr", { class: "rotation-apart" }, h("th", { scope: "row" }, "rotation paper vs joint, about body X, Y, Z (°)"), h("td", {}, ""),
          h("td", {}, ""), h("td", { class: "num" }, rotationAbout(joint.cameras[c].rotation_cam_to_body, paper.cameras?.[c]?.rotation_cam_to_body).map((v) => fmt(v, 4)).join("\n"))),
        h("tr", { class: "rotation-apart" }, h("th", { scope: "row" }, "angle of that rotation (°)"), h("td", {}, ""),
          h("td", {}, ""), h("td", { class: "num" }, fmt(angleBetween(joint.cameras[c].rotation_cam_to_body,
            paper.cameras?.[c]?.rotation_cam_to_body), 4))),
        ...PARAMS.map(([key, label]) => {
          const [v, sg] = param(joint.cameras[c], key), [p, ps] = param(paper.cameras?.[c], key), d = digits(key);
          const ill = key.startsWith("euler") && nearGimbalLock(joint.cameras[c]);
          return h("tr", { class: ill ? "ill" : null }, h("th", { scope: "row" }, label), h("td", { class: "num" }, pm(v, sg, d)),
            h("td", { class: "num" }, pm(p, ps, d)),
            ill ? h("td", { class: "num muted", title: `${fmt(p - v, d)}°: near gimbal lock a difference of Euler angles is no rotation error` }, "† n/a")
              : h("td", { class: "num" }, fmt(p - v, d)));
        })])))),
    locked.length ? h("p", { class: "note", id: "compare-gimbal-note" }, `† ${locked.map((c) => `camera ${c}`).join(", ")}: near gimbal lock θ and ψ trade off, so paper − joint of the Euler angles can be degrees while the two rotations differ by a fraction of one; read the rotation rows above.`) : null);
    compare.append(h("div", { class: "plot-card" }, h("h4", {}, "RMS reprojection per camera, joint and paper (px)"),
      barChart(cams.flatMap((c, i) => [
        { label: `${c} joint`, value: joint.cameras[c].intrinsics.rms_px, color: PALETTE[i % PALETTE.length] },
        { label: `${c} paper`, value: paper.cameras?.[c]?.intrinsics?.rms_px ?? NaN, color: "#8a8a8a" }]), { label: "RMS per camera, joint and paper", ylabel: "px", h: 200 })));
  }

  // --- residuals: the fit's (what the table says) and the re-prediction from the recorded readings ---
  const res = h("section", { class: "residuals", id: "residuals" }, h("h3", {}, "Residuals"));
  const colour = (c) => PALETTE[Math.max(0, cams.indexOf(c)) % PALETTE.length];
  const kindOf = (f) => (f.includes("-free-") ? "free" : "turntable");
  const SOURCES = {
    fit: {
      label: "Fit residual (result.json)",
      explain: "The solver's own residuals at the solution (turntable frames with their estimated corrections, free frames with their estimated board poses): the figures of the table above.",
      perFrame: Object.fromEntries(Object.entries(joint.residuals?.per_frame || {}).map(([f, r]) => [f, { camera: f.split("-")[0], rms_px: r, kind: kindOf(f) }])),
      perCamera: Object.fromEntries(cams.map((c) => [c, joint.cameras[c].intrinsics.rms_px])),
      overall: joint.residuals?.rms_px,
      overallLabel: "the fit's overall RMS",
    },
  };
  if (!residuals.missing && residuals.per_frame) {
    const pts = Object.values(residuals.vectors || {}).flatMap((v) => v.points);
    const overall = pts.length ? Math.sqrt(pts.reduce((a, q) => a + q[2] ** 2 + q[3] ** 2, 0) / (2 * pts.length)) : NaN;
    SOURCES.predicted = {
      label: "Re-prediction from the recorded readings",
      explain: "Each turntable frame predicted from the result and its recorded turntable reading alone (no per-frame correction): what a user of the calibration would see. Free frames have no prediction without their board pose and keep their fit figure (grey).",
      perFrame: residuals.per_frame,
      perCamera: residuals.per_camera || {},
      overall,
      overallLabel: "RMS of the re-predicted turntable frames",
    };
  }
  const sourceSel = h("select", { id: "residual-source" }, Object.entries(SOURCES).map(([k, v]) => h("option", { value: k }, v.label)));
  const resHost = h("div", {});
  const drawResiduals = () => {
    const src = SOURCES[sourceSel.value];
    const predicted = sourceSel.value === "predicted";
    const frames = Object.entries(src.perFrame).sort(([a, x], [b, y]) => (x.camera + a).localeCompare(y.camera + b));
    clear(resHost, h("p", { class: "hint", id: "residual-explain" }, src.explain),
      h("div", { class: "plot-row", dataset: { source: sourceSel.value } },
        h("div", { class: "plot-card wide", id: "plot-per-frame" }, h("h4", {}, `RMS per frame (px), ${src.label.toLowerCase()}: ${frames.length} frames, coloured by camera`),
          barChart(frames.map(([f, r]) => ({ label: f, value: r.rms_px, color: predicted && r.kind === "free" ? "#9aa3ad" : colour(r.camera),
            title: `${f} (${r.kind}${predicted && r.kind === "free" ? ", fit figure" : ""}): ${fmt(r.rms_px, 4)} px` })),
          { label: `RMS per frame, ${src.label}`, ylabel: "px", w: 760, h: 220, refLine: src.overall }),
          h("p", { class: "legend" }, cams.map((c) => h("span", { class: `key key-${cams.indexOf(c) % PALETTE.length}` }, `camera ${c}`)),
            predicted ? h("span", { class: "key key-free" }, "free frame (fit figure)") : null,
            ` · dashed line: ${src.overallLabel}, ${fmt(src.overall, 4)} px`)),
        h("div", { class: "plot-card", id: "plot-per-camera" }, h("h4", {}, `RMS per camera (px), ${src.label.toLowerCase()}`),
          barChart(Object.entries(src.perCamera).sort(([a], [b]) => cams.indexOf(a) - cams.indexOf(b)).map(([c, v]) => ({ label: c, value: v, color: colour(c), title: `camera ${c}: ${fmt(v, 4)} px` })),
            { label: `RMS per camera, ${src.label}`, ylabel: "px", w: 320, h: 220 }),
          h("p", { class: "hint", id: "per-camera-values" }, Object.entries(src.perCamera).map(([c, v]) => `${c} ${fmt(v, 4)}`).join(" · "), " px",
            predicted ? " (turntable frames only)" : " (the table's Fit RMS column)"))));
  };
  sourceSel.addEventListener("change", drawResiduals);
  res.append(h("div", { class: "toolbar" }, h("label", { for: "residual-source" }, "Show"), sourceSel,
    SOURCES.predicted ? null : h("span", { class: "muted" }, `re-prediction not available: ${residuals.missing || "no residuals for this run"}`)), resHost);
  drawResiduals();
  // --- over the image, per camera: the residual vectors beside the projection uncertainty (same frame and scale) ---
  const vecHost = h("div", { class: "plot-card", id: "plot-vectors" });
  const uncHost = h("div", { class: "plot-card", id: "plot-uncertainty" });
  const camSel = h("select", { id: "vec-camera" }, cams.map((c) => h("option", { value: c }, `camera ${c}`)));
  const frameSel = h("select", { id: "vec-frame" });
  const vectors = residuals.missing ? null : residuals.vectors;
  const projection = covariance.missing ? null : covariance.projection_uncertainty || null;
  const fillFrames = () => clear(frameSel, h("option", { value: "" }, "all its frames"),
    Object.entries(vectors || {}).filter(([, v]) => v.camera === camSel.value).map(([f]) => h("option", { value: f }, f)));
  const drawVectors = () => {
    const head = h("h4", {}, "Residual vectors over the image, re-predicted from the recorded readings");
    if (!vectors) { clear(vecHost, head, h("p", { class: "muted" }, residuals.missing || "no residual vectors in this result")); return; }
    const entries = Object.entries(vectors).filter(([f, v]) => v.camera === camSel.value && (!frameSel.value || f === frameSel.value));
    if (!entries.length) { clear(vecHost, head, h("p", { class: "muted" }, "no residuals for this choice")); return; }
    const { width, height } = entries[0][1];
    const pts = entries.flatMap(([, v]) => v.points);
    clear(vecHost, head, h("p", { class: "hint" }, "Turntable frames only: predicted minus detected corner, from the result and the frame's recorded turntable reading."),
      vectorField(width, height, pts, { label: `residual vectors of camera ${camSel.value}`, w: OVER_IMAGE_W }),
      h("p", { class: "hint" }, `${pts.length} corners over the ${width} × ${height} image; each arrow is the residual, magnified.`));
  };
  // one colour scale for every camera, so switching cameras compares like with like
  const vmax = projection ? projectionScale(Object.values(projection).filter((pu) => !projectionProblem(pu))) : 1;
  const drawUncertainty = () => {
    const cid = camSel.value, pu = projection?.[cid];
    const head = h("h4", {}, `Projection uncertainty of camera ${cid} over the image (1σ, px)`);
    const wrong = pu ? projectionProblem(pu) : null;
    if (!pu || wrong) {  // never a heatmap of numbers that do not fit their grid
      clear(uncHost, head, h("p", { class: wrong ? "message error" : "muted", id: "uncertainty-missing" }, wrong
        ? `covariance.json's projection uncertainty of camera ${cid} is not drawn: ${wrong}`
        : covariance.missing ? `no projection uncertainty: ${covariance.missing}` : `covariance.json has no projection uncertainty for camera ${cid}`));
      return;
    }
    const [width, height] = imageSize(pu, vectors, cid);
    clear(uncHost, head,
      h("p", { class: "hint" }, `Where a point fixed in the body at ${fmt(pu.distance_mm, 0)} mm from the camera lands, as a 1σ in px `,
        "(from this camera's intrinsics, C_k^b and r_bk^b with their correlations; covariance.json)."),
      uncertaintyMap(width, height, pu, { vmax, w: OVER_IMAGE_W, label: `projection uncertainty of camera ${cid}` }),
      h("p", { class: "uncertainty-summary", id: "uncertainty-summary", dataset: { camera: cid } },
        "Median where the boards were: ", h("b", { id: "uncertainty-median", dataset: { value: String(pu.median_observed_px) } }, `${fmt(pu.median_observed_px, 4)} px`),
        ` (max ${fmt(pu.max_observed_px, 4)} px) · valid-intrinsics region (1σ ≤ ${pu.threshold_px} px): `,
        h("b", { id: "uncertainty-valid", dataset: { value: String(pu.valid_fraction) } }, `${fmt(100 * pu.valid_fraction, 0)} %`), " of the image"),
      h("p", { class: "legend" }, h("span", { class: "key key-valid" }, `solid outline: valid-intrinsics region (1σ ≤ ${pu.threshold_px} px)`),
        h("span", { class: "key key-observed" }, "dashed: where the boards were")));
  };
  const drawOverImage = () => { drawVectors(); drawUncertainty(); };
  camSel.addEventListener("change", () => { fillFrames(); drawOverImage(); });
  frameSel.addEventListener("change", drawVectors);
  fillFrames();
  res.append(h("h3", { id: "over-image" }, "Over the image, per camera: residuals beside the projection uncertainty"),
    h("div", { class: "toolbar" }, h("label", { for: "vec-camera" }, "Camera"), camSel, h("label", { for: "vec-frame" }, "Frame"), frameSel),
    h("div", { class: "plot-row over-image" }, vecHost, uncHost),
    projection ? h("table", { class: "table compact", id: "uncertainty-table" },
      h("caption", {}, "Projection uncertainty per camera (covariance.json): 1σ of a body-fixed point's projection, px"),
      h("thead", {}, h("tr", {}, ["Camera", "Median where the boards were", "Max there", "Max over the image", "Valid-intrinsics region", "Depth of the point"].map((t) => h("th", { scope: "col" }, t)))),
      h("tbody", {}, Object.entries(projection).map(([c, pu]) => projectionProblem(pu)
        ? h("tr", { dataset: { camera: c } }, h("th", { scope: "row" }, c), h("td", { colspan: 5, class: "bad" }, `not shown: ${projectionProblem(pu)}`))
        : h("tr", { dataset: { camera: c } }, h("th", { scope: "row" }, c),
        h("td", { class: "num", dataset: { value: String(pu.median_observed_px) } }, fmt(pu.median_observed_px, 4)), h("td", { class: "num" }, fmt(pu.max_observed_px, 4)),
        h("td", { class: "num" }, fmt(pu.max_px, 4)), h("td", { class: "num" }, `${fmt(100 * pu.valid_fraction, 0)} % (1σ ≤ ${pu.threshold_px} px)`),
        h("td", { class: "num" }, `${fmt(pu.distance_mm, 0)} mm`))))) : null);
  drawOverImage();

  // --- history and drift -------------------------------------------------------------------
  const hist = h("section", { class: "history", id: "history" }, h("h3", {}, `History of ${run.station}: drift of each parameter (1σ bars)`));
  if (history.missing) hist.append(h("p", { class: "muted" }, history.missing));
  else {
    const sel = h("select", { id: "drift-param" }, PARAMS.map(([k, l]) => h("option", { value: k }, l)));
    const plots = h("div", { class: "plot-row" });
    const draw = () => {
      clear(plots, cams.map((c, i) => {
        const points = history.filter((e) => e.cameras[c]).map((e) => {
          const [v, sg] = param({ ...e.cameras[c], intrinsics: e.cameras[c] }, sel.value);
          return { x: Date.parse(e.finished), y: v, err: sg, title: `${e.run_id}: ${fmt(v, 4)} ± ${fmt(sg, 4)}${e.run_id === runId ? " (this run)" : ""}` };
        }).filter((p) => Number.isFinite(p.y));
        return h("div", { class: "plot-card", dataset: { camera: c } }, h("h4", {}, `camera ${c}`),
          points.length ? errorPlot([{ name: c, color: PALETTE[i % PALETTE.length], points }], { label: `drift of camera ${c}`, time: true, xlabel: "finished", w: 380, h: 220 })
            : h("p", { class: "muted" }, "no finished calibration yet"));
      }));
    };
    sel.addEventListener("change", draw);
    hist.append(h("div", { class: "toolbar" }, h("label", { for: "drift-param" }, "Parameter"), sel,
      h("span", { class: "muted" }, `${history.length} finished calibration${history.length === 1 ? "" : "s"} of this station`)), plots);
    hist.append(h("table", { class: "table compact", id: "history-table" }, h("thead", {}, h("tr", {}, ["Run", "Finished", "RMS (px)"].map((t) => h("th", { scope: "col" }, t)))),
      h("tbody", {}, [...history].reverse().slice(0, 10).map((e) => h("tr", {}, h("td", {}, h("a", { href: `#/results/${encodeURIComponent(e.run_id)}` }, e.run_id)),
        h("td", {}, fmtTime(e.finished)), h("td", {}, fmt(e.rms_px, 4)))))));
    draw();
  }

  el.append(h("section", {}, h("h3", {}, "Per camera, with 1σ"), summary, gimbalNote, turntable, warnings), compare, res, hist, downloads(runId, box, run.files?.length ? run.files : undefined, joint),
    h("div", { class: "actions" }, button("Reload", (ev) => act(ev.currentTarget, box, () => resultsPage(el, runId)))));
}


/**
 * The rotation taking A to B (3 x 3 row lists, camera to body) as a rotation vector about the
 * body axes, degrees: B = exp([δ]×) A, δ = log(B Aᵀ) (DATASET.md's rotation_body_deg convention).
 */
function rotationAbout(A, B) {
  if (!A || !B) return [NaN, NaN, NaN];
  const R = [0, 1, 2].map((i) => [0, 1, 2].map((j) => B[i].reduce((a, _, k) => a + B[i][k] * A[j][k], 0)));
  const c = Math.max(-1, Math.min(1, (R[0][0] + R[1][1] + R[2][2] - 1) / 2));
  const angle = Math.acos(c);
  const v = [R[2][1] - R[1][2], R[0][2] - R[2][0], R[1][0] - R[0][1]];
  const k = angle < 1e-9 ? 0.5 : angle / (2 * Math.sin(angle));
  return v.map((x) => (x * k * 180) / Math.PI);
}

/** The angle (degrees) of the rotation taking A to B (3 x 3 row lists): acos((tr(AᵀB) − 1) / 2). */
function angleBetween(A, B) {
  if (!A || !B) return NaN;
  let tr = 0;
  for (let i = 0; i < 3; i++) for (let k = 0; k < 3; k++) tr += A[k][i] * B[k][i];
  return Math.acos(Math.max(-1, Math.min(1, (tr - 1) / 2))) * 180 / Math.PI;
}
