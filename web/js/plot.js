// Plots drawn as SVG by hand (no libraries): axes, bars, points with 1σ bars, residual vectors,
// and the station views (bubble level, laser trace on the board, turntable dials, coverage map).
// Every mark a plot draws carries the class "mark", so a test can tell a drawn plot from an empty one.

const NS = "http://www.w3.org/2000/svg";
export const PALETTE = ["#1f6fb2", "#d9661f", "#2a9d4b", "#9b3fb5", "#b8912a", "#c2185b"];

export function s(tag, attrs = {}, ...children) {
  const el = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== undefined && v !== null) el.setAttribute(k, String(v));
  for (const c of children.flat()) if (c) el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return el;
}

export function svg(width, height, { label, cls = "" } = {}) {
  return s("svg", { viewBox: `0 0 ${width} ${height}`, class: `plot ${cls}`, role: "img", "aria-label": label || "plot",
    preserveAspectRatio: "xMidYMid meet" });
}

function niceStep(span, n = 5) {
  const raw = span / n, mag = 10 ** Math.floor(Math.log10(raw || 1));
  const f = raw / mag;
  return (f < 1.5 ? 1 : f < 3 ? 2 : f < 7 ? 5 : 10) * mag;
}

export function ticks(lo, hi, n = 5) {
  if (!(hi > lo)) return [lo];
  const step = niceStep(hi - lo, n), out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  return out;
}

function extent(values, pad = 0.05) {
  const v = values.filter(Number.isFinite);
  if (!v.length) return [0, 1];
  let lo = Math.min(...v), hi = Math.max(...v);
  if (lo === hi) { const d = Math.abs(lo) * 0.1 || 1; lo -= d; hi += d; }
  const d = (hi - lo) * pad;
  return [lo - d, hi + d];
}

function tickLabel(v) {
  const a = Math.abs(v);
  if (a === 0) return "0";
  if (a >= 1e4 || a < 1e-3) return v.toExponential(1);
  return String(Number(v.toPrecision(4)));
}

/** Tick labels with as many decimals as the tick step needs. */
function stepLabel(list) {
  if (list.length < 2) return tickLabel;
  const step = Math.abs(list[1] - list[0]);
  const big = Math.max(...list.map(Math.abs));
  if (big >= 1e5 || (big > 0 && big < 1e-4)) return (v) => (v === 0 ? "0" : v.toExponential(1));
  const decimals = Math.min(8, Math.max(0, Math.ceil(-Math.log10(step) + 1e-9)));
  return (v) => v.toFixed(decimals);
}

/** Axes in a w x h box; returns {g, x(), y()} scales. */
export function axes(root, { w, h, xr, yr, xlabel = "", ylabel = "", left = 64, bottom = 38, top = 12, right = 12,
  xfmt = tickLabel, xticks, yfmt = tickLabel }) {
  const X = (v) => left + ((v - xr[0]) / (xr[1] - xr[0])) * (w - left - right);
  const Y = (v) => h - bottom - ((v - yr[0]) / (yr[1] - yr[0])) * (h - top - bottom);
  const ylist = ticks(yr[0], yr[1]);
  const xlist = xticks || ticks(xr[0], xr[1], xfmt === tickLabel ? 5 : 3);
  if (yfmt === tickLabel) yfmt = stepLabel(ylist);
  if (xfmt === tickLabel) xfmt = stepLabel(xlist);
  const g = s("g", { class: "axes" });
  g.append(s("rect", { x: left, y: top, width: w - left - right, height: h - top - bottom, class: "frame" }));
  for (const t of ylist) {
    g.append(s("line", { x1: left, x2: w - right, y1: Y(t), y2: Y(t), class: "grid" }));
    g.append(s("text", { x: left - 6, y: Y(t) + 4, class: "tick", "text-anchor": "end" }, yfmt(t)));
  }
  for (const t of xlist) {
    g.append(s("line", { x1: X(t), x2: X(t), y1: top, y2: h - bottom, class: "grid" }));
    g.append(s("text", { x: X(t), y: h - bottom + 16, class: "tick", "text-anchor": "middle" }, xfmt(t)));
  }
  g.append(s("text", { x: (left + w - right) / 2, y: h - 4, class: "axis-label", "text-anchor": "middle" }, xlabel));
  g.append(s("text", { x: 14, y: (top + h - bottom) / 2, class: "axis-label", "text-anchor": "middle",
    transform: `rotate(-90 14 ${(top + h - bottom) / 2})` }, ylabel));
  root.append(g);
  return { g, X, Y };
}

/** Bars: items [{label, value, color, title}] (labels under the bars when there are few). */
export function barChart(items, { w = 560, h = 240, ylabel = "", label = "bar chart", xlabel = "", refLine } = {}) {
  const root = svg(w, h, { label, cls: "bars" });
  const top = Math.max(...items.map((i) => i.value).filter(Number.isFinite), refLine || 0, 1e-9) * 1.1;
  const { X, Y } = axes(root, { w, h, xr: [0, Math.max(items.length, 1)], yr: [0, top], ylabel, xlabel, xticks: [] });
  const bw = (X(1) - X(0)) * 0.8;
  items.forEach((it, i) => {
    const y = Y(Math.max(it.value, 0));
    const r = s("rect", { x: X(i) + bw * 0.125, y, width: bw, height: Math.max(Y(0) - y, 0.5), fill: it.color || PALETTE[0],
      class: "mark" }, s("title", {}, it.title || `${it.label}: ${tickLabel(it.value)}`));
    root.append(r);
    if (items.length <= 12) {
      root.append(s("text", { x: X(i) + bw * 0.625, y: h - 24, class: "tick", "text-anchor": "middle" }, it.label));
    }
  });
  if (refLine) root.append(s("line", { x1: X(0), x2: X(items.length), y1: Y(refLine), y2: Y(refLine), class: "ref" }));
  return root;
}

/** Series of points with 1σ error bars: [{name, color, points:[{x, y, err, title}]}]; x numbers (time in ms with time:true). */
export function errorPlot(series, { w = 560, h = 240, xlabel = "", ylabel = "", label = "plot", time = false } = {}) {
  const root = svg(w, h, { label, cls: "errors" });
  const pts = series.flatMap((se) => se.points);
  let xr = extent(pts.map((p) => p.x), 0.08);
  if (time && new Set(pts.map((p) => p.x)).size <= 1 && pts.length) xr = [pts[0].x - 3600e3, pts[0].x + 3600e3];
  const yr = extent(pts.flatMap((p) => [p.y - (p.err || 0), p.y + (p.err || 0)]), 0.1);
  const xfmt = time ? (v) => new Date(v).toLocaleTimeString(undefined, { hour: "2-digit", minute: "2-digit" }) : undefined;
  const { X, Y } = axes(root, { w, h, xr, yr, xlabel, ylabel, ...(xfmt ? { xfmt } : {}) });
  series.forEach((se, k) => {
    const color = se.color || PALETTE[k % PALETTE.length];
    const sorted = [...se.points].sort((a, b) => a.x - b.x);
    if (sorted.length > 1) {
      root.append(s("polyline", { points: sorted.map((p) => `${X(p.x)},${Y(p.y)}`).join(" "), fill: "none",
        stroke: color, class: "series" }));
    }
    for (const p of sorted) {
      if (p.err) {
        root.append(s("line", { x1: X(p.x), x2: X(p.x), y1: Y(p.y - p.err), y2: Y(p.y + p.err), stroke: color, class: "errbar" }));
        for (const e of [p.y - p.err, p.y + p.err]) {
          root.append(s("line", { x1: X(p.x) - 4, x2: X(p.x) + 4, y1: Y(e), y2: Y(e), stroke: color, class: "errbar" }));
        }
      }
      root.append(s("circle", { cx: X(p.x), cy: Y(p.y), r: 4, fill: color, class: "mark" },
        s("title", {}, p.title || `${se.name}: ${tickLabel(p.y)} ± ${tickLabel(p.err || 0)}`)));
    }
  });
  legend(root, series.map((se, k) => ({ name: se.name, color: se.color || PALETTE[k % PALETTE.length] })), w);
  return root;
}

function legend(root, entries, w) {
  entries.forEach((e, i) => {
    const x = w - 16 - (entries.length - i) * 70;
    root.append(s("rect", { x, y: 16, width: 10, height: 10, fill: e.color }));
    root.append(s("text", { x: x + 14, y: 25, class: "tick" }, e.name));
  });
}

/** Residual vectors [[u, v, du, dv], ...] over a width x height image, magnified by `scale`. */
export function vectorField(width, height, points, { scale, label = "residual vectors", w = 560 } = {}) {
  const hpx = Math.round((w * height) / width);
  const root = svg(w, hpx, { label, cls: "vectors" });
  const k = w / width;
  root.append(s("rect", { x: 0, y: 0, width: w, height: hpx, class: "image" }));
  const mags = points.map((p) => Math.hypot(p[2], p[3])).filter(Number.isFinite).sort((a, b) => a - b);
  const typical = mags.length ? mags[Math.floor(mags.length * 0.9)] || mags[mags.length - 1] : 1;
  const mag = scale || (typical > 0 ? (0.04 * width) / typical : 100);
  for (const [u, v, du, dv] of points) {
    root.append(s("line", { x1: u * k, y1: v * k, x2: (u + du * mag) * k, y2: (v + dv * mag) * k, class: "mark vector" }));
    root.append(s("circle", { cx: u * k, cy: v * k, r: 1.2, class: "vector-foot" }));
  }
  root.append(s("text", { x: 8, y: hpx - 8, class: "tick on-image" }, `arrows × ${Math.round(mag)}`));
  root.dataset.magnification = String(Math.round(mag));
  return root;
}

/** A bubble level: tilt about X and Y (arcsec) against the tolerance circle. */
export function bubbleLevel(xArcsec, yArcsec, tolArcsec, { w = 300 } = {}) {
  const root = svg(w, w, { label: `bubble level: ${tickLabel(xArcsec)}″ about X, ${tickLabel(yArcsec)}″ about Y`, cls: "level" });
  const c = w / 2, R = w / 2 - 20;
  const full = Math.max(tolArcsec * 4, Math.hypot(xArcsec, yArcsec) * 1.15);
  // a logarithmic radius: the bubble is visible from degrees down to arcseconds
  const r = (a) => (R * Math.log1p(a / tolArcsec)) / Math.log1p(full / tolArcsec);
  root.append(s("circle", { cx: c, cy: c, r: R, class: "vial" }));
  root.append(s("circle", { cx: c, cy: c, r: r(tolArcsec), class: "tolerance" }));
  root.append(s("line", { x1: c - R, x2: c + R, y1: c, y2: c, class: "grid" }));
  root.append(s("line", { x1: c, x2: c, y1: c - R, y2: c + R, class: "grid" }));
  const mag = Math.hypot(xArcsec, yArcsec), rr = r(mag);
  // the bubble sits on the high side: tilt about Y moves it along X, tilt about X along Y
  const bx = mag ? c + (rr * yArcsec) / mag : c, by = mag ? c - (rr * -xArcsec) / mag : c;
  root.append(s("circle", { cx: bx, cy: by, r: 14, class: `mark bubble ${mag <= tolArcsec ? "ok" : "off"}` }));
  root.append(s("text", { x: c + R - 4, y: c - 6, class: "tick", "text-anchor": "end" }, "+X"));
  root.append(s("text", { x: c + 6, y: c - R + 14, class: "tick" }, "+Y"));
  root.append(s("text", { x: c, y: w - 4, class: "tick", "text-anchor": "middle" }, `circle: tolerance ${tickLabel(tolArcsec)}″ (log scale)`));
  return root;
}

/** The laser trace on the board (board frame, mm), its fitted line and the grid lines it should follow. */
export function laserTrace(points, { angleDeg = 0, squareMm = 15, boardMm, w = 420, h = 320 } = {}) {
  const root = svg(w, h, { label: `laser trace, ${tickLabel(angleDeg)}° off the board's Y grid lines`, cls: "laser" });
  const xs = points.map((p) => p[0]), ys = points.map((p) => p[1]);
  let xr = boardMm ? [0, boardMm[0]] : [Math.floor((Math.min(...xs) - 30) / squareMm) * squareMm, Math.ceil((Math.max(...xs) + 30) / squareMm) * squareMm];
  let yr = boardMm ? [0, boardMm[1]] : [Math.floor((Math.min(...ys) - 10) / squareMm) * squareMm, Math.ceil((Math.max(...ys) + 10) / squareMm) * squareMm];
  // equal scale on both axes
  const pad = 24, k = Math.min((w - 2 * pad) / (xr[1] - xr[0]), (h - 2 * pad) / (yr[1] - yr[0]));
  const ox = (w - k * (xr[1] - xr[0])) / 2, oy = (h - k * (yr[1] - yr[0])) / 2;
  const X = (x) => ox + (x - xr[0]) * k, Y = (y) => h - oy - (y - yr[0]) * k;
  root.append(s("rect", { x: X(xr[0]), y: Y(yr[1]), width: k * (xr[1] - xr[0]), height: k * (yr[1] - yr[0]), class: "board" }));
  for (let x = xr[0]; x <= xr[1] + 1e-6; x += squareMm) root.append(s("line", { x1: X(x), x2: X(x), y1: Y(yr[0]), y2: Y(yr[1]), class: "gridline" }));
  for (let y = yr[0]; y <= yr[1] + 1e-6; y += squareMm) root.append(s("line", { x1: X(xr[0]), x2: X(xr[1]), y1: Y(y), y2: Y(y), class: "gridline" }));
  if (points.length >= 2) {
    // the trace as fitted here (x = a + b y, least squares), drawn over the board's height
    const n = points.length, my = ys.reduce((a, b) => a + b, 0) / n, mx = xs.reduce((a, b) => a + b, 0) / n;
    const syy = ys.reduce((a, y) => a + (y - my) ** 2, 0), sxy = points.reduce((a, [x, y]) => a + (x - mx) * (y - my), 0);
    const b = syy > 0 ? sxy / syy : 0;
    const [y0, y1] = yr;
    root.append(s("line", { x1: X(mx), x2: X(mx), y1: Y(y0), y2: Y(y1), class: "target-line" }));
    root.append(s("line", { x1: X(mx + b * (y0 - my)), x2: X(mx + b * (y1 - my)), y1: Y(y0), y2: Y(y1), class: "trace-fit" }));
  }
  for (const [x, y] of points) root.append(s("circle", { cx: X(x), cy: Y(y), r: 5, class: "mark spot" }));
  return root;  // the caller says what it shows, in a figcaption (text in the SVG would be cut at its width)
}

/** A turntable axis dial: the actual angle (needle) and the target (hollow marker), limits shaded. */
export function dial(name, actualDeg, targetDeg, { limits, w = 200 } = {}) {
  const root = svg(w, w, { label: `${name} axis: actual ${tickLabel(actualDeg ?? NaN)}°, target ${tickLabel(targetDeg ?? NaN)}°`, cls: "dial" });
  const c = w / 2, R = w / 2 - 16;
  root.append(s("circle", { cx: c, cy: c, r: R, class: "dial-face" }));
  for (let a = 0; a < 360; a += 30) {
    const t = (a * Math.PI) / 180;
    root.append(s("line", { x1: c + Math.sin(t) * (R - 8), y1: c - Math.cos(t) * (R - 8), x2: c + Math.sin(t) * R,
      y2: c - Math.cos(t) * R, class: "grid" }));
  }
  const at = (deg, r) => { const t = (deg * Math.PI) / 180; return [c + Math.sin(t) * r, c - Math.cos(t) * r]; };
  if (Number.isFinite(targetDeg)) {
    const [x, y] = at(targetDeg, R - 4);
    root.append(s("circle", { cx: x, cy: y, r: 7, class: "mark target" }, s("title", {}, `target ${tickLabel(targetDeg)}°`)));
  }
  if (Number.isFinite(actualDeg)) {
    const [x, y] = at(actualDeg, R - 14);
    root.append(s("line", { x1: c, y1: c, x2: x, y2: y, class: "mark needle" }, s("title", {}, `actual ${tickLabel(actualDeg)}°`)));
  }
  root.append(s("circle", { cx: c, cy: c, r: 4, class: "hub" }));
  root.append(s("text", { x: c, y: c + R / 2, class: "dial-label", "text-anchor": "middle" }, name));
  return root;
}

/** The coverage map of the image (rows x cols of 0/1) over the camera's aspect ratio. */
export function coverageMap(map, { width = 1280, height = 1024, w = 320 } = {}) {
  const hpx = Math.round((w * height) / width);
  const root = svg(w, hpx, { label: "coverage of the image by the board's corners", cls: "coverage" });
  const rows = map.length, cols = rows ? map[0].length : 0;
  for (let r = 0; r < rows; r++) {
    for (let c = 0; c < cols; c++) {
      root.append(s("rect", { x: (c * w) / cols, y: (r * hpx) / rows, width: w / cols - 1, height: hpx / rows - 1,
        class: map[r][c] ? "mark covered" : "cell" }));
    }
  }
  return root;
}

// --- projection uncertainty over the image, and the predicted σ's sparkline -----------------------

/** A perceptually ordered colour map (viridis, 9 stops), low values dark. */
export const HEAT_STOPS = ["#440154", "#482878", "#3e4a89", "#31688e", "#26828e", "#1f9e89", "#35b779", "#6ece58", "#fde725"];

/** The colour of t in [0, 1] (clamped): linear between HEAT_STOPS, as "rgb(r, g, b)". */
export function heatColour(t) {
  const x = Math.max(0, Math.min(1, Number.isFinite(t) ? t : 1)) * (HEAT_STOPS.length - 1);
  const i = Math.min(HEAT_STOPS.length - 2, Math.floor(x)), f = x - i;
  const rgb = (hex) => [1, 3, 5].map((k) => parseInt(hex.slice(k, k + 2), 16));
  const [a, b] = [rgb(HEAT_STOPS[i]), rgb(HEAT_STOPS[i + 1])];
  return `rgb(${a.map((v, k) => Math.round(v + (b[k] - v) * f)).join(", ")})`;
}

/** The smallest of 1, 2, 2.5, 5 x 10^k at or above v (v > 0): a colour bar's top. */
export function niceCeil(v) {
  if (!(v > 0)) return 1;
  const mag = 10 ** Math.floor(Math.log10(v));
  for (const f of [1, 2, 2.5, 5, 10]) if (f * mag >= v * (1 - 1e-12)) return f * mag;
  return 10 * mag;
}

/** Cell edges along one axis: half way between grid samples, the image's edges at the ends (px). */
function cellEdges(grid, size) {
  const e = [0];
  for (let i = 1; i < grid.length; i++) e.push((grid[i - 1] + grid[i]) / 2);
  e.push(size);
  return e;
}

/** The outline of the cells where mask[r][c] is true, as an SVG path (cell edges, in plot units). */
function maskOutline(mask, xe, ye) {
  const rows = mask.length, cols = rows ? mask[0].length : 0, at = (r, c) => r >= 0 && c >= 0 && r < rows && c < cols && mask[r][c];
  const d = [];
  for (let r = 0; r < rows; r++) {
    for (let c = 0; c < cols; c++) {
      if (!mask[r][c]) continue;
      if (!at(r - 1, c)) d.push(`M${xe[c]} ${ye[r]}H${xe[c + 1]}`);
      if (!at(r + 1, c)) d.push(`M${xe[c]} ${ye[r + 1]}H${xe[c + 1]}`);
      if (!at(r, c - 1)) d.push(`M${xe[c]} ${ye[r]}V${ye[r + 1]}`);
      if (!at(r, c + 1)) d.push(`M${xe[c + 1]} ${ye[r]}V${ye[r + 1]}`);
    }
  }
  return d.join("");
}

/**
 * One camera's projection uncertainty (covariance.json's projection_uncertainty.<id>: the 1σ in
 * px of where a body-fixed point lands, sampled on grid_x_px x grid_y_px) over its width x height
 * image, in the same frame and scale as vectorField (w plot units across the image): one cell per
 * sample, coloured on 0..vmax px (clamped above), carrying the file's value in data-sigma; the
 * valid-intrinsics region (σ <= threshold_px, the file's `valid`) outlined solid, the area the
 * boards covered (`observed`) dashed, and a colour bar in px under the image with the threshold marked.
 */
export function uncertaintyMap(width, height, pu, { vmax, w = 560, label = "projection uncertainty" } = {}) {
  const hpx = Math.round((w * height) / width), k = w / width, barTop = hpx + 14, barH = 12, total = hpx + 52;
  const root = svg(w, total, { label, cls: "uncertainty" });
  const top = vmax > 0 ? vmax : niceCeil(Math.max(...pu.sigma_px.flat()));
  const xe = cellEdges(pu.grid_x_px, width).map((v) => v * k), ye = cellEdges(pu.grid_y_px, height).map((v) => v * k);
  root.dataset.vmax = String(top);
  root.dataset.threshold = String(pu.threshold_px);
  pu.sigma_px.forEach((row, r) => row.forEach((v, c) => {
    root.append(s("rect", { x: xe[c], y: ye[r], width: xe[c + 1] - xe[c], height: ye[r + 1] - ye[r], fill: heatColour(v / top),
      class: "mark cell", "data-row": r, "data-col": c, "data-sigma": v, "data-observed": pu.observed[r][c], "data-valid": pu.valid[r][c],
      "data-x": pu.grid_x_px[c], "data-y": pu.grid_y_px[r] },
    s("title", {}, `(${Math.round(pu.grid_x_px[c])}, ${Math.round(pu.grid_y_px[r])}) px: 1σ ${v.toFixed(4)} px${pu.observed[r][c] ? ", where the boards were" : ""}${pu.valid[r][c] ? "" : `, above ${pu.threshold_px} px`}`)));
  }));
  root.append(s("rect", { x: 0, y: 0, width: w, height: hpx, class: "image-frame" }));
  const observed = maskOutline(pu.observed, xe, ye), valid = maskOutline(pu.valid, xe, ye);
  if (observed) root.append(s("path", { d: observed, class: "observed-outline" }));
  if (valid) {
    root.append(s("path", { d: valid, class: "valid-outline-halo" }));
    root.append(s("path", { d: valid, class: "valid-outline", "data-threshold": pu.threshold_px }));
  }
  // the colour bar: n swatches, each carrying the value at its centre (px)
  const n = 40, left = 40, right = w - 40, sw = (right - left) / n;
  const bar = s("g", { class: "colour-bar", "data-vmax": top });
  for (let i = 0; i < n; i++) {
    const v = ((i + 0.5) / n) * top;
    bar.append(s("rect", { x: left + i * sw, y: barTop, width: sw + 0.5, height: barH, fill: heatColour(v / top), class: "swatch", "data-value": v }));
  }
  const X = (v) => left + (Math.min(v, top) / top) * (right - left);
  for (const t of ticks(0, top, 4)) {
    bar.append(s("line", { x1: X(t), x2: X(t), y1: barTop + barH, y2: barTop + barH + 4, class: "grid-dark" }));
    bar.append(s("text", { x: X(t), y: barTop + barH + 15, class: "tick", "text-anchor": "middle" }, tickLabel(t)));
  }
  if (pu.threshold_px <= top) {
    bar.append(s("line", { x1: X(pu.threshold_px), x2: X(pu.threshold_px), y1: barTop - 3, y2: barTop + barH + 3, class: "threshold-mark" },
      s("title", {}, `valid-intrinsics threshold ${pu.threshold_px} px`)));
  }
  bar.append(s("text", { x: right + 4, y: barTop + barH - 1, class: "tick" }, "px"));
  bar.append(s("text", { x: left - 4, y: barTop + barH - 1, class: "tick", "text-anchor": "end" }, "1σ"));
  bar.append(s("text", { x: right, y: barTop - 3, class: "tick", "text-anchor": "end" }, `≥ ${tickLabel(top)} px: the top colour`));
  root.append(bar);
  return root;
}

/**
 * A small line of values over their index (frames), on a log scale when they span more than a
 * decade, with a dashed reference line (the target, 1); each point carries data-value.
 */
export function sparkline(values, { w = 320, h = 80, ref = 1, label = "sparkline" } = {}) {
  const root = svg(w, h, { label, cls: "sparkline" });
  const finite = values.filter((v) => Number.isFinite(v) && v > 0);
  if (!finite.length) return root;
  let lo = Math.min(...finite, ref), hi = Math.max(...finite, ref);
  const log = hi / lo > 10;
  const f = log ? Math.log10 : (v) => v;
  if (f(hi) === f(lo)) { hi *= 1.5; lo /= 1.5; }
  const pad = 6, left = 36, n = values.length;
  const X = (i) => left + (n > 1 ? (i / (n - 1)) * (w - left - pad) : (w - left - pad) / 2);
  const Y = (v) => h - pad - ((f(v) - f(lo)) / (f(hi) - f(lo))) * (h - 2 * pad);
  root.dataset.scale = log ? "log" : "linear";
  root.append(s("line", { x1: left, x2: w - pad, y1: Y(ref), y2: Y(ref), class: "ref" }, s("title", {}, `target: ${ref}`)));
  root.append(s("text", { x: left - 4, y: Y(ref) + 4, class: "tick", "text-anchor": "end" }, tickLabel(ref)));
  root.append(s("text", { x: left - 4, y: pad + 8, class: "tick", "text-anchor": "end" }, tickLabel(Number(hi.toPrecision(2)))));
  const pts = values.map((v, i) => [X(i), Number.isFinite(v) && v > 0 ? Y(v) : null]).filter(([, y]) => y !== null);
  if (pts.length > 1) root.append(s("polyline", { points: pts.map(([x, y]) => `${x},${y}`).join(" "), fill: "none", class: "series spark" }));
  values.forEach((v, i) => {
    if (!(Number.isFinite(v) && v > 0)) return;
    root.append(s("circle", { cx: X(i), cy: Y(v), r: i === n - 1 ? 3.5 : 2, class: `mark spark-point${i === n - 1 ? " last" : ""}`,
      "data-value": v, "data-index": i }, s("title", {}, `frame ${i + 1}: ${tickLabel(v)}`)));
  });
  return root;
}
