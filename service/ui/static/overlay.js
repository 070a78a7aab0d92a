// The camera video with the seed drawn over it (the AR overlay, docs/ui.md). Frames come from seedloc ui as
// binary WebSocket messages: a u32 big-endian header length, the frame's JSON metadata
// (seedloc.camera-frame/1: size, K scaled to it, distortion, estimate → camera transform), then the JPEG.
// The seed is the latest `seed` message. Projection is OpenCV's model (cv2.projectPoints): pixel (0, 0)'s
// centre at (0, 0), distortion k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [τx τy]]]].

const K95 = Math.sqrt(7.814727903251178); // chi-square, 3 degrees of freedom, 95 %
const OUTLINE_POINTS = 120;
const STALE_S = 3;
export const COLOURS = { centre: [255, 47, 160], outline: "#ff6b9a", ring: "#000000" };

// ----- the maths (checked against cv2.projectPoints by tests/unit/service/ui/test_overlay.py) -------------
const mul3 = (A, B) => A.map((r) => [0, 1, 2].map((j) => r[0] * B[0][j] + r[1] * B[1][j] + r[2] * B[2][j]));
const mv3 = (A, v) => A.map((r) => r[0] * v[0] + r[1] * v[1] + r[2] * v[2]);
const T3 = (A) => [0, 1, 2].map((i) => [A[0][i], A[1][i], A[2][i]]);

function tiltMatrix(tx, ty) { // cv::detail::computeTiltProjectionMatrix
  const cx = Math.cos(tx), sx = Math.sin(tx), cy = Math.cos(ty), sy = Math.sin(ty);
  const rx = [[1, 0, 0], [0, cx, sx], [0, -sx, cx]];
  const ry = [[cy, 0, -sy], [0, 1, 0], [sy, 0, cy]];
  const rxy = mul3(ry, rx);
  const pz = [[rxy[2][2], 0, -rxy[0][2]], [0, rxy[2][2], -rxy[1][2]], [0, 0, 1]];
  return mul3(pz, rxy);
}

// Distorted pixel [u, v] of a point in the camera frame (mm), or null behind the camera.
export function project(p, K, dist) {
  if (!(p[2] > 1e-9)) return null;
  const d = new Array(14).fill(0);
  dist.forEach((x, i) => { if (i < 14) d[i] = x; });
  const [k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, tx, ty] = d;
  const x = p[0] / p[2], y = p[1] / p[2];
  const r2 = x * x + y * y, r4 = r2 * r2, r6 = r4 * r2;
  const radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6);
  let xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4;
  let yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r4;
  if (tx !== 0 || ty !== 0) {
    const v = mv3(tiltMatrix(tx, ty), [xd, yd, 1]);
    xd = v[0] / v[2]; yd = v[1] / v[2];
  }
  return [K[0][0] * xd + K[0][1] * yd + K[0][2], K[1][1] * yd + K[1][2]];
}

function cholesky3(A) { // lower L with L Lᵀ = A; null if A is not positive definite
  const L = [[0, 0, 0], [0, 0, 0], [0, 0, 0]];
  for (let i = 0; i < 3; i++) {
    for (let j = 0; j <= i; j++) {
      let s = A[i][j];
      for (let k = 0; k < j; k++) s -= L[i][k] * L[j][k];
      if (i === j) { if (!(s > 0)) return null; L[i][i] = Math.sqrt(s); } else L[i][j] = s / L[j][j];
    }
  }
  return L;
}

// The seed centre and the outline of its 95 % ellipsoid in the image: the ellipsoid's silhouette seen
// from the camera centre, projected point by point (so distortion is applied exactly). In the ellipsoid's
// unit-sphere coordinates u (x = m + L u, L Lᵀ = K95² Σ) the rays from the camera touch the sphere on the
// circle u · c = 1, where c is the camera centre in those coordinates; that circle is the silhouette.
// seedMm and covMm2 are in the estimate's frame; T = {R, t_mm} maps it to the camera.
export function overlayGeometry(seedMm, covMm2, T, K, dist, n = OUTLINE_POINTS) {
  const m = mv3(T.R, seedMm).map((x, i) => x + T.t_mm[i]);
  const centre = project(m, K, dist);
  const S = mul3(mul3(T.R, covMm2), T3(T.R)).map((r) => r.map((x) => K95 * K95 * x));
  let L = cholesky3(S);
  if (L === null) { // a degenerate covariance: a touch of isotropic width (1e-9 of its size) makes it drawable
    const tr = Math.max(S[0][0] + S[1][1] + S[2][2], 1e-12);
    L = cholesky3(S.map((r, i) => r.map((x, j) => x + (i === j ? 1e-9 * tr : 0))));
  }
  if (L === null) return { centre, outline: null, why: "covariance not usable" };
  // c = L⁻¹ (0 − m), by forward substitution.
  const c = [0, 0, 0];
  for (let i = 0; i < 3; i++) {
    let s = -m[i];
    for (let k = 0; k < i; k++) s -= L[i][k] * c[k];
    c[i] = s / L[i][i];
  }
  const q = c[0] * c[0] + c[1] * c[1] + c[2] * c[2];
  if (q <= 1) return { centre, outline: null, why: "the camera is inside the 95 % ellipsoid" };
  const o = c.map((x) => x / q), rho = Math.sqrt(1 - 1 / q);
  const cn = c.map((x) => x / Math.sqrt(q));
  const a = Math.abs(cn[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
  const e1n = [a[1] * cn[2] - a[2] * cn[1], a[2] * cn[0] - a[0] * cn[2], a[0] * cn[1] - a[1] * cn[0]];
  const l1 = Math.hypot(...e1n);
  const e1 = e1n.map((x) => x / l1);
  const e2 = [cn[1] * e1[2] - cn[2] * e1[1], cn[2] * e1[0] - cn[0] * e1[2], cn[0] * e1[1] - cn[1] * e1[0]];
  const outline = [];
  for (let k = 0; k < n; k++) {
    const th = (2 * Math.PI * k) / n, ct = Math.cos(th), st = Math.sin(th);
    const u = [0, 1, 2].map((i) => o[i] + rho * (ct * e1[i] + st * e2[i]));
    const x = mv3(L, u).map((v, i) => v + m[i]);
    const px = project(x, K, dist);
    if (px === null) return { centre, outline: null, why: "the ellipsoid reaches behind the camera" };
    outline.push(px);
  }
  return { centre, outline, why: "" };
}

// ----- the panel ------------------------------------------------------------------------------------
export function parseFrame(buf) {
  const view = new DataView(buf);
  const n = view.getUint32(0, false);
  const meta = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  return { meta, jpeg: new Uint8Array(buf, 4 + n) };
}

// The video panel: shown when a device's URL is a camera; asks the server for frames only while shown and
// the page is visible. `send` sends a JSON message to the server.
export function makeVideo(send) {
  const $ = (id) => document.getElementById(id);
  const section = $("video"), canvas = $("video-canvas"), label = $("video-label");
  const ctx = canvas.getContext("2d");
  const state = { frames: 0, frameAt: 0, skipped: 0, drawn: 0, decoding: false, pending: null, bitmap: null, meta: null, seed: null,
                  seedAt: 0, camera: false, on: false, last: null, drawLog: [] };
  window.seedlocOverlay = { state, project, overlayGeometry }; // read by tests and benchmarks/overlay.py

  function want() {
    const on = state.camera && document.visibilityState === "visible";
    if (on !== state.on) { state.on = on; send({ type: "video", on }); }
  }
  document.addEventListener("visibilitychange", want);

  const cameras = {}; // device name → its URL is a camera's
  function health(name, h) {
    cameras[name] = typeof h.url === "string" && h.url.startsWith("camera+");
    const camera = Object.values(cameras).some(Boolean);
    if (camera === state.camera) return;
    state.camera = camera;
    section.hidden = !camera;
    document.querySelector("main").classList.toggle("with-video", camera);
    window.dispatchEvent(new Event("resize")); // the 3-D view's size changed
    want();
  }

  function hello() { if (state.on) send({ type: "video", on: true }); } // a new connection: ask again

  function frame(buf) {
    let f;
    try { f = parseFrame(buf); } catch (e) { return; }
    state.frames += 1; state.frameAt = performance.now();
    if (state.pending) state.skipped += 1;
    state.pending = f; // a frame that arrives while the previous one decodes replaces the one waiting
    if (!state.decoding) decodeNext();
  }

  async function decodeNext() {
    const f = state.pending;
    state.pending = null;
    if (!f) return;
    state.decoding = true;
    try {
      const bmp = await createImageBitmap(new Blob([f.jpeg], { type: "image/jpeg" }));
      if (state.bitmap) state.bitmap.close();
      state.bitmap = bmp; state.meta = f.meta;
      draw();
    } catch (e) {
      label.textContent = "a camera frame could not be decoded";
    } finally {
      state.decoding = false;
      if (state.pending) decodeNext();
    }
  }

  function seed(d) { state.seed = d; state.seedAt = performance.now(); if (state.bitmap) drawSoon(); }
  let soon = false;
  function drawSoon() { if (!soon) { soon = true; requestAnimationFrame(() => { soon = false; draw(); }); } }

  function draw() {
    const meta = state.meta, bmp = state.bitmap;
    if (!meta || !bmp) return;
    if (canvas.width !== meta.width || canvas.height !== meta.height) {
      canvas.width = meta.width; canvas.height = meta.height;
    }
    ctx.drawImage(bmp, 0, 0, meta.width, meta.height);
    const d = state.seed;
    let text = `camera ${meta.width}×${meta.height} · frame ${meta.index}`;
    state.last = null;
    if (!d) text += " · no estimate yet";
    else if (d.frame !== meta.frame) text += ` · the estimate is in frame ${d.frame}, the video in ${meta.frame}`;
    else if (!meta.estimate_to_camera) text += " · reference marker not seen in this frame: no overlay";
    else {
      const g = overlayGeometry(d.position_mm, d.covariance_mm2, meta.estimate_to_camera, meta.K, meta.dist);
      state.last = { seq: d.seq, index: meta.index, ...g };
      const stale = (performance.now() - state.seedAt) / 1e3 > STALE_S;
      ctx.save();
      ctx.translate(0.5, 0.5); // OpenCV puts pixel (0, 0)'s centre at (0, 0), the canvas at (0.5, 0.5)
      if (g.outline) {
        ctx.beginPath();
        g.outline.forEach(([u, v], i) => (i ? ctx.lineTo(u, v) : ctx.moveTo(u, v)));
        ctx.closePath();
        ctx.lineWidth = 2;
        ctx.setLineDash(stale ? [6, 6] : []);
        ctx.strokeStyle = COLOURS.outline;
        ctx.stroke();
        ctx.setLineDash([]);
      }
      if (g.centre) {
        ctx.beginPath();
        ctx.arc(g.centre[0], g.centre[1], 5.5, 0, 2 * Math.PI);
        ctx.fillStyle = COLOURS.ring; ctx.fill();
        ctx.beginPath();
        ctx.arc(g.centre[0], g.centre[1], 4, 0, 2 * Math.PI);
        ctx.fillStyle = `rgb(${COLOURS.centre.join(",")})`; ctx.fill();
      }
      ctx.restore();
      text += ` · seed r95 ${Number.isFinite(d.r95_mm) ? d.r95_mm.toFixed(2) : "—"} mm` +
        (g.why ? ` · ${g.why}` : "") + (stale ? " · estimate older than 3 s (dashed)" : "");
    }
    label.textContent = text;
    state.drawn += 1;
    // Wall-clock ms at which each frame was on the canvas, with its capture time (benchmarks/overlay.py).
    state.drawLog.push([meta.index, performance.timeOrigin + performance.now(), 1e3 * meta.t_unix_s]);
    if (state.drawLog.length > 20000) state.drawLog.splice(0, 10000);
  }

  setInterval(() => { // a camera that stops sending must not look live
    if (!state.on) return;
    const age = (performance.now() - state.frameAt) / 1e3;
    if (age > 2) label.textContent = state.meta ? `no camera frame for ${age.toFixed(0)} s (last: frame ${state.meta.index})`
      : "waiting for camera frames…";
  }, 1000);

  return { health, hello, frame, seed };
}
