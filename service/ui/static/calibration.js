// The calibration result page: the last tip or time calibration's residuals and τ profile, drawn on plain
// canvases, so a person at the cart can judge whether to trust it. The data come from /calibration.json
// (the ui relays the daemon's `calibration/detail` queryable); a new `calibration` message on the
// page's WebSocket fetches them again. Lengths in mm, times in s since the acquisition's start, τ in ms.

const $ = (id) => document.getElementById(id);
const fmt = (x, d = 2) => (x === null || x === undefined || !Number.isFinite(x) ? "—" : x.toFixed(d));
const vec = (v, d = 2) => (v ? `[${v.map((x) => fmt(x, d)).join(", ")}]` : "—");
const COLOURS = { bg: "#1b2027", grid: "#2a313b", axis: "#6b7683", text: "#c9d1da", dim: "#9aa5b1",
  used: "rgba(74,163,255,0.75)", rejected: "#ef5350", rms: "#f0b429", zero: "rgba(232,236,241,0.55)",
  tau: "#37c871", tauBand: "rgba(55,200,113,0.22)", cost: "#4aa3ff" };

const state = { loads: 0, draws: 0, error: null, detail: null }; // read by tests
window.seedlocCalibration = state;

// ----- data ---------------------------------------------------------------------------------------------
async function load() {
  let body, status;
  try {
    const r = await fetch("/calibration.json", { cache: "no-store" });
    status = r.status;
    body = await r.json();
  } catch (e) {
    showError(`cannot read the calibration from seedloc ui${status ? ` (HTTP ${status})` : ""}`);
    return;
  }
  state.loads += 1;
  if (status !== 200 || !body || body.error) { showError(body && body.error ? body.error : `HTTP ${status}`); return; }
  state.error = null;
  state.detail = body;
  render();
}

function showError(text) {
  state.error = text;
  state.detail = null;
  const v = $("cal-verdict");
  v.className = "verdict none";
  v.textContent = `No calibration result to show: ${text}${/[.?!]$/.test(text) ? "" : "."} ` +
    "After Solve tip or Solve τ on the live page, its plots appear here.";
  $("cal-figures").replaceChildren();
  document.querySelector("main.cal").classList.add("empty"); // no blank plots
}

// A new calibration arrives as a small `calibration` message on the WebSocket; its plots are fetched then.
function newest(c) { return Math.max(c.date_unix_s || 0, c.time_calibrated_unix_s || 0); }
function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.onmessage = (ev) => {
    let m;
    try { m = JSON.parse(ev.data); } catch (e) { return; }
    if (m.type === "hello") $("node").textContent = `node ${m.node} · calibration result`;
    if (m.type === "link" && m.up && !state.detail) load(); // the daemon is (back): ask again
    if (m.type === "msg" && m.key === "calibration" && m.data) {
      const shown = state.detail ? state.detail.date_unix_s : 0;
      if (newest(m.data) > shown + 1e-6) load();
    }
  };
  ws.onclose = () => setTimeout(connect, 2000);
}

// ----- the numbers --------------------------------------------------------------------------------------
function render() {
  const d = state.detail;
  document.querySelector("main.cal").classList.remove("empty");
  const v = $("cal-verdict");
  if (d.verdict.ok) {
    v.className = "verdict ok";
    v.textContent = "✓ Nothing looks wrong: residuals at the configured noise, τ identified, few outliers.";
  } else {
    v.className = "verdict bad";
    v.textContent = "⚠ Check before trusting this calibration:";
    const ul = document.createElement("ul");
    for (const p of d.verdict.problems) { const li = document.createElement("li"); li.textContent = p; ul.append(li); }
    v.append(ul);
  }
  const r = d.residuals;
  const tauSd = d.time_offset_sd_s === null ? "" : ` ± ${fmt(1e3 * d.time_offset_sd_s, 1)}`;
  const ident = d.time_offset_sd_s === null ? " (given, not solved)" : d.time_offset_identified === false ?
    " (NOT identified)" : " (identified)";
  const figures = [
    ["kind", "fig-kind", d.kind.replace("-", " ")],
    ["date", "fig-date", new Date(1e3 * d.date_unix_s).toLocaleString()],
    ["tip (mm, marker frame)", "fig-tip", vec(d.tip_mm)],
    ["tip sd (mm)", "fig-tip-sd", d.tip_sd_mm ? vec(d.tip_sd_mm, 3) : "— (not measured here)"],
    ["time offset τ", "fig-tau", `${fmt(1e3 * d.time_offset_s, 1)}${tauSd} ms${ident}`],
    ["residual RMS", "fig-rms", `${fmt(d.residual_rms_mm)} mm (noise ${fmt(d.range_noise_mm)} mm)`],
    ["readings", "fig-counts", `${d.n_used} used · ${d.n_rejected} rejected`],
    ["poses left out", "fig-gated",
      d.n_gated_poses == null ? "— (not counted here)" : `${d.n_gated_poses} as gross pose errors`],
    ["acquisition", "fig-duration",
      `${fmt(d.duration_s, 1)} s${r.shown < r.n ? ` · ${r.shown} of ${r.n} readings plotted` : ""}`],
  ];
  $("cal-figures").replaceChildren(...figures.map(([label, id, text]) => {
    const div = document.createElement("div");
    const dt = document.createElement("dt"); dt.textContent = label;
    const dd = document.createElement("dd"); dd.id = id; dd.textContent = text;
    div.append(dt, dd);
    return div;
  }));
  draw();
}

// ----- plots --------------------------------------------------------------------------------------------
function setup(cv) {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(cv.clientWidth, 50), h = Math.max(cv.clientHeight, 50);
  cv.width = Math.round(w * dpr); cv.height = Math.round(h * dpr);
  const ctx = cv.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  return { ctx, w, h };
}

function ticks(lo, hi, n) {
  const raw = (hi - lo) / n;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const e = raw / mag;
  const step = (e >= 7.5 ? 10 : e >= 3.5 ? 5 : e >= 1.5 ? 2 : 1) * mag;
  const out = [];
  for (let v = Math.ceil(lo / step - 1e-9) * step; v <= hi + step * 1e-9; v += step) out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  const digits = Math.max(0, -Math.floor(Math.log10(step) + 1e-9));
  return out.map((v) => [v, v.toFixed(digits)]);
}

function padRange(lo, hi, frac = 0.04) {
  if (!(hi > lo)) { const c = Number.isFinite(lo) ? lo : 0; return [c - 1, c + 1]; }
  const p = (hi - lo) * frac;
  return [lo - p, hi + p];
}

// Axes with ticks, grid and labels; returns the data → pixel maps and the plotting box.
function axes(cv, o) {
  const { ctx, w, h } = setup(cv);
  const m = { l: 64, r: o.y2 ? 60 : 14, t: 12, b: 48 };
  const box = { x0: m.l, x1: w - m.r, y0: m.t, y1: h - m.b };
  const X = (x) => box.x0 + ((x - o.x[0]) / (o.x[1] - o.x[0])) * (box.x1 - box.x0);
  const Y = (y) => box.y1 - ((y - o.y[0]) / (o.y[1] - o.y[0])) * (box.y1 - box.y0);
  const Y2 = o.y2 ? (y) => box.y1 - ((y - o.y2[0]) / (o.y2[1] - o.y2[0])) * (box.y1 - box.y0) : null;
  ctx.fillStyle = COLOURS.bg; ctx.fillRect(0, 0, w, h);
  ctx.font = "13px system-ui, 'DejaVu Sans', sans-serif";
  ctx.lineWidth = 1;
  ctx.textAlign = "center"; ctx.textBaseline = "top";
  for (const [v, label] of ticks(o.x[0], o.x[1], Math.max(3, Math.floor((box.x1 - box.x0) / 70)))) {
    const px = Math.round(X(v)) + 0.5;
    ctx.strokeStyle = COLOURS.grid; ctx.beginPath(); ctx.moveTo(px, box.y0); ctx.lineTo(px, box.y1); ctx.stroke();
    ctx.fillStyle = COLOURS.dim; ctx.fillText(label, px, box.y1 + 5);
  }
  ctx.textAlign = "right"; ctx.textBaseline = "middle";
  for (const [v, label] of ticks(o.y[0], o.y[1], Math.max(3, Math.floor((box.y1 - box.y0) / 45)))) {
    const py = Math.round(Y(v)) + 0.5;
    ctx.strokeStyle = COLOURS.grid; ctx.beginPath(); ctx.moveTo(box.x0, py); ctx.lineTo(box.x1, py); ctx.stroke();
    ctx.fillStyle = COLOURS.dim; ctx.fillText(label, box.x0 - 6, py);
  }
  if (o.y2) {
    ctx.textAlign = "left";
    for (const [v, label] of ticks(o.y2[0], o.y2[1], Math.max(3, Math.floor((box.y1 - box.y0) / 45)))) {
      ctx.fillStyle = COLOURS.rms; ctx.fillText(label, box.x1 + 6, Y2(v));
    }
  }
  ctx.strokeStyle = COLOURS.axis;
  ctx.strokeRect(box.x0 + 0.5, box.y0 + 0.5, box.x1 - box.x0, box.y1 - box.y0);
  ctx.fillStyle = COLOURS.text; ctx.font = "14px system-ui, 'DejaVu Sans', sans-serif";
  ctx.textAlign = "center"; ctx.textBaseline = "bottom";
  ctx.fillText(o.xlabel, (box.x0 + box.x1) / 2, h - 4);
  const vertical = (text, x, colour) => {
    ctx.save(); ctx.translate(x, (box.y0 + box.y1) / 2); ctx.rotate(-Math.PI / 2);
    ctx.fillStyle = colour; ctx.textBaseline = "top"; ctx.fillText(text, 0, 0); ctx.restore();
  };
  vertical(o.ylabel, 4, COLOURS.text);
  if (o.y2) {
    ctx.save(); ctx.translate(w - 4, (box.y0 + box.y1) / 2); ctx.rotate(Math.PI / 2);
    ctx.fillStyle = COLOURS.rms; ctx.textBaseline = "top"; ctx.fillText(o.y2label, 0, 0); ctx.restore();
  }
  return { ctx, X, Y, Y2, box };
}

function clipTo(ctx, box) {
  ctx.save(); ctx.beginPath(); ctx.rect(box.x0, box.y0, box.x1 - box.x0, box.y1 - box.y0); ctx.clip();
}

// Residuals against x (time or range): used as dots, rejected as crosses; off-scale ones as triangles at the
// edge, so a gross outlier does not squash the readings that matter into one line.
function residualPlot(cv, xs, xlabel) {
  const d = state.detail, r = d.residuals;
  const rej = new Set(r.rejected);
  const inl = r.resid_mm.filter((v, i) => v !== null && !rej.has(i));
  const rms = d.residual_rms_mm || 0;
  const big = inl.reduce((a, v) => Math.max(a, Math.abs(v)), 0);
  const lim = Math.max(4 * rms, 1.15 * big, 0.05);
  const xv = xs.filter((v) => v !== null);
  const xr = padRange(Math.min(...xv), Math.max(...xv), 0.02);
  const { ctx, X, Y, box } = axes(cv, { x: xr, y: [-lim, lim], xlabel, ylabel: "range residual (mm)" });
  clipTo(ctx, box);
  ctx.strokeStyle = COLOURS.zero; ctx.beginPath(); ctx.moveTo(box.x0, Y(0)); ctx.lineTo(box.x1, Y(0)); ctx.stroke();
  ctx.setLineDash([6, 4]); ctx.strokeStyle = COLOURS.rms;
  for (const y of [rms, -rms]) { ctx.beginPath(); ctx.moveTo(box.x0, Y(y)); ctx.lineTo(box.x1, Y(y)); ctx.stroke(); }
  ctx.setLineDash([]);
  ctx.fillStyle = COLOURS.used;
  for (let i = 0; i < xs.length; i++) {
    if (rej.has(i) || xs[i] === null || r.resid_mm[i] === null) continue;
    ctx.fillRect(X(xs[i]) - 1.5, Y(r.resid_mm[i]) - 1.5, 3, 3);
  }
  ctx.strokeStyle = COLOURS.rejected; ctx.fillStyle = COLOURS.rejected; ctx.lineWidth = 1.6;
  for (const i of r.rejected) {
    const v = r.resid_mm[i];
    if (xs[i] === null || v === null) continue;
    const px = X(xs[i]);
    if (Math.abs(v) > lim) { // off the scale: a triangle at the edge, pointing the way it went
      const py = v > 0 ? box.y0 + 1 : box.y1 - 1, s = v > 0 ? 1 : -1;
      ctx.beginPath(); ctx.moveTo(px, py); ctx.lineTo(px - 4, py + 7 * s); ctx.lineTo(px + 4, py + 7 * s); ctx.fill();
    } else {
      const py = Y(v);
      ctx.beginPath(); ctx.moveTo(px - 3.5, py - 3.5); ctx.lineTo(px + 3.5, py + 3.5);
      ctx.moveTo(px - 3.5, py + 3.5); ctx.lineTo(px + 3.5, py - 3.5); ctx.stroke();
    }
  }
  ctx.restore();
}

function tauPlot(cv) {
  const d = state.detail, p = d.tau_profile;
  const pts = p.tau_s.map((t, i) => [t, p.cost[i], p.rms_mm[i]]).filter(([t, c]) => t !== null && c !== null);
  const tau = 1e3 * d.time_offset_s, sd = d.time_offset_sd_s === null ? null : 1e3 * d.time_offset_sd_s;
  if (!pts.length) { // τ was not solved: say so on the canvas rather than leave it blank
    const { ctx, w, h } = setup(cv);
    ctx.fillStyle = COLOURS.bg; ctx.fillRect(0, 0, w, h);
    ctx.fillStyle = COLOURS.dim; ctx.font = "16px system-ui, sans-serif"; ctx.textAlign = "center";
    ctx.fillText(`τ was not solved here: ${fmt(tau, 1)} ms was given`, w / 2, h / 2);
    return;
  }
  const ts = pts.map(([t]) => 1e3 * t);
  const costs = pts.map(([, c]) => c);
  const rmss = pts.map(([, , r]) => r).filter((v) => v !== null);
  const y2 = rmss.length ? padRange(0, Math.max(...rmss) * 1.1, 0) : null;
  const { ctx, X, Y, Y2, box } = axes(cv, {
    x: padRange(Math.min(...ts, tau), Math.max(...ts, tau), 0.03), y: [0, Math.max(...costs, 1) * 1.06],
    xlabel: "candidate τ (ms)", ylabel: "Δ cost (−log-likelihood)", y2, y2label: y2 ? "residual RMS (mm)" : "",
  });
  clipTo(ctx, box);
  if (sd !== null) { // ± sd, at least 3 px so a sharp minimum still shows its band
    const x0 = X(tau - sd), x1 = X(tau + sd), wpx = Math.max(x1 - x0, 3);
    ctx.fillStyle = COLOURS.tauBand; ctx.fillRect((x0 + x1) / 2 - wpx / 2, box.y0, wpx, box.y1 - box.y0);
  }
  ctx.strokeStyle = COLOURS.tau; ctx.lineWidth = 2;
  ctx.beginPath(); ctx.moveTo(X(tau), box.y0); ctx.lineTo(X(tau), box.y1); ctx.stroke();
  if (Y2) {
    ctx.strokeStyle = COLOURS.rms; ctx.setLineDash([6, 4]); ctx.lineWidth = 1.5; ctx.beginPath();
    pts.forEach(([t, , r], i) => { if (r !== null) (i ? ctx.lineTo : ctx.moveTo).call(ctx, X(1e3 * t), Y2(r)); });
    ctx.stroke(); ctx.setLineDash([]);
  }
  ctx.strokeStyle = COLOURS.cost; ctx.fillStyle = COLOURS.cost; ctx.lineWidth = 2.2; ctx.beginPath();
  pts.forEach(([t, c], i) => (i ? ctx.lineTo : ctx.moveTo).call(ctx, X(1e3 * t), Y(c)));
  ctx.stroke();
  for (const [t, c] of pts) { ctx.beginPath(); ctx.arc(X(1e3 * t), Y(c), 3, 0, 2 * Math.PI); ctx.fill(); }
  ctx.restore();
  // The label at the top centre, where a profile is lowest, on its own background over the τ line.
  ctx.font = "600 14px system-ui, 'DejaVu Sans', sans-serif";
  const label = `τ = ${fmt(tau, 1)}${sd === null ? "" : ` ± ${fmt(sd, 1)}`} ms`;
  const tw = ctx.measureText(label).width, cx = (box.x0 + box.x1) / 2;
  ctx.fillStyle = "rgba(27,32,39,0.85)"; ctx.fillRect(cx - tw / 2 - 5, box.y0 + 4, tw + 10, 20);
  ctx.fillStyle = COLOURS.tau; ctx.textAlign = "center"; ctx.textBaseline = "top";
  ctx.fillText(label, cx, box.y0 + 7);
}

function draw() {
  if (!state.detail) return;
  const r = state.detail.residuals;
  residualPlot($("plot-time"), r.t_s, "time since the start of the acquisition (s)");
  residualPlot($("plot-range"), r.d_mm, "measured range (mm)");
  tauPlot($("plot-tau"));
  state.draws += 1;
}

let resizeTimer = null;
window.addEventListener("resize", () => {
  clearTimeout(resizeTimer);
  resizeTimer = setTimeout(draw, 100);
});
$("reload").addEventListener("click", load);
load();
connect();
