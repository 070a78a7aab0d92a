// The cart's page: one WebSocket to `seedloc ui`, which relays the daemon's zenoh messages and commands.
// Lengths are millimetres in the estimate's frame (tracker, or the reference marker's name).
import * as THREE from "./vendor/three/three.module.min.js";
import { makeVideo } from "./overlay.js";

const $ = (id) => document.getElementById(id);
const K95 = Math.sqrt(7.814727903251178); // chi-square, 3 degrees of freedom, 95 %: semi-axes are K95·√λ
const PATH_MAX = 3000;
const fmt = (x, d = 2) => (x === null || x === undefined || !Number.isFinite(x) ? "—" : x.toFixed(d));
const vec = (v, d = 2) => (v ? `[${v.map((x) => fmt(x, d)).join(", ")}]` : "—");

// Read by tests and benchmarks: counts, the draw log, and what the tools' rows and 3-D markers show.
const page = { seeds: 0, lastSeq: null, lastSeedDrawnMs: null, tips: 0, drawLog: [], tools: {}, toolsDrawn: {} };
window.seedlocPage = page;

// ----- connection ---------------------------------------------------------------------------------------
let ws = null;
let role = "viewer";
let token = ""; // kept in memory only: re-sent after a reconnect, never put in a URL or in storage
let tokenAccepted = false;
let nextId = 1;
const pending = new Map();

function connect() {
  ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.binaryType = "arraybuffer"; // binary messages are camera frames (overlay.js)
  ws.onmessage = (ev) => {
    if (typeof ev.data !== "string") { video.frame(ev.data); return; }
    let m;
    try { m = JSON.parse(ev.data); } catch (e) { return; }
    handle(m);
  };
  ws.onclose = () => {
    setLink(false, "no connection to seedloc ui; retrying…");
    setRole("viewer", "view only: not connected");
    setTimeout(connect, 1000);
  };
}

function send(obj) {
  if (ws && ws.readyState === WebSocket.OPEN) { ws.send(JSON.stringify(obj)); return true; }
  return false;
}

function handle(m) {
  switch (m.type) {
    case "hello":
      $("node").textContent = `node ${m.node}`;
      tokenAccepted = m.token_accepted;
      setRole(m.role, m.why);
      if (token && m.role !== "operator") send({ type: "auth", token });
      video.hello();
      break;
    case "role":
      setRole(m.role, m.why);
      if (m.role !== "operator" && m.why) showReply(false, m.why);
      break;
    case "link": setLink(m.up, m.why); break;
    case "msg": onMessage(m.key, m.data, m.age_s || 0); break;
    case "reply": onReply(m); break;
    case "error": showReply(false, m.error); break;
  }
}

function setLink(up, why) {
  const el = $("link");
  el.textContent = up ? "daemon connected" : "no daemon";
  el.title = why || "";
  el.className = `badge ${up ? "ok" : "bad"}`;
  if (!up && why) $("guidance").textContent = why;
}

function setRole(r, why) {
  role = r;
  const el = $("role");
  el.textContent = r === "operator" ? "operator" : "view only";
  el.className = `badge ${r === "operator" ? "ok" : "warn"}`;
  const vo = $("viewonly");
  vo.hidden = r === "operator";
  vo.textContent = why || "view only";
  $("auth").hidden = r === "operator" || !tokenAccepted;
  for (const b of document.querySelectorAll("button.cmd")) b.disabled = r !== "operator";
}

// ----- commands -----------------------------------------------------------------------------------------
function command(verb, args) {
  const id = nextId++;
  const label = args && args.mode ? `${verb} ${args.mode}` : verb;
  pending.set(id, label);
  if (!send({ type: "cmd", id, verb, args: args || {} })) {
    pending.delete(id);
    showReply(false, `${label}: not sent, no connection to seedloc ui`);
    return;
  }
  showReply(null, `${label}: sent, waiting for the daemon…`);
}

function onReply(m) {
  const label = pending.get(m.id) || m.verb;
  pending.delete(m.id);
  if (m.ok) {
    const r = m.result || {};
    let text = `${label}: done`;
    if (r.state) text += `, state ${r.state}`;
    if (r.calibration) {
      const c = r.calibration;
      text += `; tip ${vec(c.tip_mm)} mm, τ ${fmt(1e3 * c.time_offset_s, 1)} ms`;
    }
    showReply(true, text);
    if (r.calibration) { // a calibration just solved: offer its plots to judge it by (calibration.js)
      const a = document.createElement("a");
      a.href = "/calibration"; a.id = "reply-calibration"; a.textContent = "check it: residuals and τ profile →";
      $("reply").append(" · ", a);
    }
  } else {
    showReply(false, `${label} refused: ${m.error}`);
  }
}

function showReply(ok, text) {
  const el = $("reply");
  el.textContent = text;
  el.className = `reply ${ok === true ? "ok" : ok === false ? "bad" : ""}`;
}

for (const b of document.querySelectorAll("button.cmd")) {
  b.addEventListener("click", () => command(b.dataset.verb, b.dataset.mode ? { mode: b.dataset.mode } : {}));
}
$("auth").addEventListener("submit", (ev) => {
  ev.preventDefault();
  token = $("token").value;
  $("token").value = "";
  if (token) send({ type: "auth", token });
});

// ----- the panel ----------------------------------------------------------------------------------------
const latest = { seed: null, status: null, guidance: null, calibration: null, seedAt: 0 };
const health = {};
const events = [];

function onMessage(key, d, ageS) {
  if (key === "seed") {
    latest.seed = d; latest.seedAt = performance.now() - 1e3 * ageS; // age: a page that opens late
    page.seeds += 1; page.lastSeq = d.seq;
    scene3d.seed(d); video.seed(d);
    panelSoon();
  } else if (key === "probe/tip") {
    page.tips += 1; scene3d.tip(d);
  } else if (key.startsWith("tool/")) {
    onTool(key.slice(5), d, ageS);
  } else if (key === "guidance") {
    latest.guidance = d; showGuidance(); scene3d.guidance(d);
  } else if (key === "status") {
    latest.status = d; showStatus();
  } else if (key === "calibration") {
    latest.calibration = d; showCalibration();
  } else if (key.startsWith("health/")) {
    health[key.slice(7)] = d; showHealth(); video.health(key.slice(7), d);
  } else if (key === "event") {
    events.unshift(d); events.length = Math.min(events.length, 12); showEvents();
    if (d.kind === "start" || d.kind === "reset") scene3d.clearPath();
  }
}

// The text follows at 10 Hz: 45 redraws a second of the panel cannot be read, and on a cart without a GPU
// they take the time the 3-D view needs.
let panelTimer = null;
function panelSoon() {
  if (panelTimer === null) panelTimer = setTimeout(() => { panelTimer = null; showSeed(); }, 100);
}

function showStatus() {
  const s = latest.status;
  $("state").textContent = s.state;
  $("state").classList.toggle("long", s.state.length > 10);
  $("state").title = s.message || "";
  if (s.calibration) showCalibration(); // its tip in use moves as the live filter refines it
  if (s.state !== shownState) { shownState = s.state; showGuidance(); showSeed(); }
}
let shownState = null;

function showSeed() {
  const d = latest.seed;
  const st = latest.status ? latest.status.state : null;
  if (!d) { $("r95").textContent = "—"; $("estimate").textContent = "no estimate yet"; return; }
  $("r95").innerHTML = '<span></span> <span class="unit">mm</span>';
  $("r95").firstChild.textContent = fmt(d.r95_mm);
  const fresh = performance.now() - latest.seedAt < 3000;
  const ready = d.stop_ready && acquiring() && fresh;
  const el = $("stop-ready");
  el.textContent = ready ? "STOP-READY" : !acquiring() ? `${st || "?"}: last estimate shown` :
    !fresh ? "no fresh estimate" : `not stop-ready (${d.state})`;
  el.className = `stop ${ready ? "yes" : "no"}`;
  $("estimate").textContent =
    `seed ${vec(d.position_mm)} mm (${d.frame}) · ${d.state} · ${d.n_used} used, ${d.n_rejected} rejected · ` +
    `residual ${fmt(d.residual_rms_mm)} mm · GDOP ${fmt(d.gdop, 1)} · ${d.coverage}/20 directions`;
}

const MODE_HINT = {
  idle: "Idle: press Localize or Track to start an acquisition.",
  "tip-calibration": "Tip calibration: circle the seed with the probe above it, then flipped below it; then press Solve tip.",
  "time-calibration": "Time calibration: move the probe to and fro over the seed; then press Solve τ.",
};
const acquiring = () => latest.status !== null && ["localizing", "tracking"].includes(latest.status.state);

function showGuidance() {
  const st = latest.status ? latest.status.state : null;
  const g = latest.guidance;
  if (g) {
    const cov = $("coverage");
    if (cov.children.length !== g.cells.length) {
      cov.replaceChildren(...g.cells.map(() => document.createElement("div")));
    }
    g.cells.forEach((n, i) => {
      const a = Math.min(1, n / 15);
      cov.children[i].style.background = n === 0 ? "#2a313b" : `rgba(74,163,255,${0.25 + 0.75 * a})`;
      cov.children[i].title = `ring ${Math.floor(i / 5) + 1}, sector ${(i % 5) + 1}: ${n} readings`;
    });
  }
  if (MODE_HINT[st]) { $("guidance").textContent = MODE_HINT[st]; return; }
  if (!g) return;
  const t = g.move_toward;
  $("guidance").textContent = g.stop_ready
    ? "Enough readings: the estimate is stop-ready."
    : `Move the probe toward (${t.map((x) => (x >= 0 ? "+" : "") + x.toFixed(2)).join(", ")}) from the seed` +
      ` · ${g.uncovered_cells.length} of 20 directions still empty`;
}

function showCalibration() {
  const c = latest.calibration || (latest.status && latest.status.calibration);
  if (!c) { $("calibration").textContent = "none: run a tip calibration"; return; }
  const when = c.date_unix_s ? new Date(1e3 * c.date_unix_s).toLocaleString() : "date unknown";
  // The tip the estimate uses, when the live filter has moved it off the calibration's (by 0.05 mm or more).
  const inUse = latest.status && latest.status.tip_in_use_mm;
  const refined = Array.isArray(inUse) && Array.isArray(c.tip_mm) &&
    inUse.some((x, i) => Math.abs(x - c.tip_mm[i]) >= 0.05);
  $("calibration").textContent =
    `tip ${vec(c.tip_mm)} mm (marker frame)` + (refined ? `, in use ${vec(inUse)} (refined by the readings)` : "") +
    ` · τ ${fmt(1e3 * c.time_offset_s, 1)} ms · ` +
    (c.residual_rms_mm !== undefined && c.residual_rms_mm !== null ? `residual ${fmt(c.residual_rms_mm)} mm · ` : "") +
    (c.date_unix_s ? `${when} · ` : "") + `from ${c.source}`;
}

function showHealth() {
  const rows = Object.keys(health).sort().map((name) => {
    const h = health[name];
    const row = document.createElement("div");
    row.className = "device";
    const age = h.last_sample_age_s === null ? "no samples" : `${fmt(h.last_sample_age_s, 1)} s ago`;
    row.innerHTML = "<b></b><span></span><span></span>";
    row.children[0].textContent = name;
    row.children[1].textContent = h.connected ? "up" : "DOWN";
    row.children[1].className = h.connected ? "up" : "down";
    row.children[2].textContent = `${fmt(h.rate_hz, 0)} Hz · ${h.errors} errors · ${h.reconnects} reconnects · ${age}`;
    if (h.last_error) {
      const e = document.createElement("div");
      e.className = "err"; e.textContent = `last error: ${h.last_error}`;
      row.append(e);
    }
    return row;
  });
  $("devices").replaceChildren(...rows);
}

function showEvents() {
  $("events").replaceChildren(...events.map((e) => {
    const li = document.createElement("li");
    const t = e.t_unix_s ? new Date(1e3 * e.t_unix_s).toLocaleTimeString() : "";
    const what = [e.mode, e.previous && `was ${e.previous}`, e.verb, e.device, e.message, e.error]
      .filter(Boolean).join(" · ");
    li.textContent = `${t} ${e.kind}${what ? ": " + what : ""}`;
    if (e.error || /fault|refused|bad|error/.test(e.kind)) li.className = "bad";
    return li;
  }));
}

// ----- navigated tools (tool/<name>, design §5.4) --------------------------------------------------------
// Each message is one pose of the tool; the daemon sends one per valid pose, so silence means the tracker
// has lost the tool (or the daemon is gone): after STALE_MS without one the tool is shown as stale.
const STALE_MS = 1000;
const Z95 = 1.959963984540054; // two-sided 95 % of a normal: distance ± Z95·sd
const tools = {}; // name → { d, at, stale }
const TOOL_BANDS = [[5, 0x7cff4f, "near"], [20, 0xff9e40, "mid"], [Infinity, 0xb388ff, "far"]]; // mm, colour
const STALE_COLOUR = 0x6b7683;
function toolColour(t) {
  if (t.stale) return STALE_COLOUR;
  const d = t.d.distance_mm;
  if (d === null || d === undefined) return 0x9aa5b1;
  return TOOL_BANDS.find(([mm]) => d <= mm)[1];
}

function onTool(name, d, ageS) {
  if (!Array.isArray(d.tip_mm) || d.tip_mm.length !== 3) return; // not a seedloc.tool/1 message
  const t = tools[name] || (tools[name] = { d, at: 0, stale: false });
  t.d = d; t.at = performance.now() - 1e3 * ageS;
  t.stale = performance.now() - t.at > STALE_MS;
  scene3d.tool(name, d, toolColour(t));
  toolsSoon();
}

let toolsTimer = null;
function toolsSoon() { // 10 Hz, as the rest of the panel: a 60-Hz number cannot be read
  if (toolsTimer === null) toolsTimer = setTimeout(() => { toolsTimer = null; showTools(); }, 100);
}

const pm = (sd) => { const x = Z95 * sd; return x < 1 ? x.toFixed(2) : x.toFixed(1); };

function showTools() {
  const el = $("tools");
  const names = Object.keys(tools).sort();
  el.hidden = names.length === 0;
  $("legend-tools").hidden = names.length === 0;
  if (el.children.length !== names.length || names.some((n, i) => el.children[i].dataset.tool !== n)) {
    el.replaceChildren(...names.map((n) => {
      const row = document.createElement("div");
      row.className = "tool"; row.dataset.tool = n;
      row.innerHTML = '<div class="tool-head"><span class="tool-name"></span><span class="tool-age"></span></div>' +
        '<div class="tool-dist"><span class="value"><span class="d"></span> <span class="unit">mm</span></span>' +
        '<span class="pm"></span></div><div class="tool-ahead small"></div>';
      row.querySelector(".tool-name").textContent = n;
      return row;
    }));
  }
  names.forEach((n, i) => {
    const t = tools[n], d = t.d, row = el.children[i];
    const known = d.distance_mm !== null && d.distance_mm !== undefined;
    row.classList.toggle("stale", t.stale);
    row.querySelector(".tool-name").style.color = `#${toolColour(t).toString(16).padStart(6, "0")}`;
    row.querySelector(".tool-age").textContent = t.stale
      ? `STALE: no pose for ${fmt((performance.now() - t.at) / 1e3, 0)} s` : "";
    row.querySelector(".d").textContent = known ? fmt(d.distance_mm, 1) : "—";
    row.querySelector(".pm").textContent = known && d.distance_sd_mm !== null
      ? `± ${pm(d.distance_sd_mm)} mm (95 %)` : known ? "" : "no estimate yet";
    row.querySelector(".tool-ahead").textContent = known && d.ahead_deg !== null
      ? `tip to seed centre · seed ${fmt(d.ahead_deg, 0)}° off the tool's axis` : "tip to seed centre";
    page.tools[n] = { distance_mm: d.distance_mm, distance_sd_mm: d.distance_sd_mm, ahead_deg: d.ahead_deg,
      frame_counter: d.frame_counter, stale: t.stale };
  });
}

setInterval(() => { // a tool the tracker stopped seeing must not look live
  let changed = false;
  for (const [name, t] of Object.entries(tools)) {
    const stale = performance.now() - t.at > STALE_MS;
    if (stale !== t.stale || stale) { changed = true; }
    if (stale !== t.stale) { t.stale = stale; scene3d.tool(name, t.d, toolColour(t)); }
  }
  if (changed) showTools();
}, 250);

setInterval(() => { // an estimate that stops arriving must not look live
  if (latest.seed && performance.now() - latest.seedAt > 3000) {
    $("estimate").textContent = `last estimate ${fmt((performance.now() - latest.seedAt) / 1e3, 0)} s ago · ` +
      `seed ${vec(latest.seed.position_mm)} mm`;
  }
}, 1000);

// ----- the 3-D view -------------------------------------------------------------------------------------
const scene3d = (() => {
  const canvas = $("scene");
  const renderer = new THREE.WebGLRenderer({ canvas, antialias: false });
  renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
  renderer.setClearColor(0x111418);
  const scene = new THREE.Scene();
  const camera = new THREE.PerspectiveCamera(40, 1, 0.05, 50000);
  const inset = new THREE.PerspectiveCamera(40, 1, 0.01, 1000);
  const camTarget = new THREE.Vector3();
  const label = $("inset-label");
  scene.add(new THREE.AmbientLight(0xffffff, 0.6));
  const sun = new THREE.DirectionalLight(0xffffff, 1.6);
  scene.add(sun);

  const ellipsoid = new THREE.Mesh(
    new THREE.SphereGeometry(1, 40, 20),
    new THREE.MeshPhongMaterial({ color: 0xff6b9a, transparent: true, opacity: 0.85, side: THREE.DoubleSide }),
  );
  ellipsoid.matrixAutoUpdate = false;
  ellipsoid.visible = false;
  scene.add(ellipsoid);
  const centre = new THREE.Mesh(new THREE.SphereGeometry(1, 12, 8), new THREE.MeshBasicMaterial({ color: 0xffffff }));
  centre.visible = false;
  scene.add(centre);

  const line = (color, n) => {
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.BufferAttribute(new Float32Array(3 * n), 3));
    g.setDrawRange(0, 0);
    const l = new THREE.Line(g, new THREE.LineBasicMaterial({ color }));
    l.frustumCulled = false;
    scene.add(l);
    return l;
  };
  const weak = line(0xf0b429, 2);
  // Seen through the ellipsoid it lies in: drawn after it (transparent objects come last), without depth.
  weak.material.depthTest = false;
  weak.material.transparent = true;
  weak.renderOrder = 2;
  const probe = line(0xd0d8e0, 2);
  const path = line(0x4aa3ff, PATH_MAX);
  const tipDot = new THREE.Mesh(new THREE.SphereGeometry(1, 16, 10), new THREE.MeshPhongMaterial({ color: 0x7fdbff }));
  tipDot.visible = false;
  scene.add(tipDot);
  const arrow = new THREE.ArrowHelper(new THREE.Vector3(0, 0, 1), new THREE.Vector3(), 1, 0x37c871);
  arrow.visible = false;
  scene.add(arrow);

  // Navigated tools: the tip as a ball, the shaft, and a line from the tip to the seed it was measured to,
  // all in the tool's distance colour; the name and distance as a label beside the tip (projected per frame).
  const toolObjs = {};
  const toolList = []; // their names, in the order they came
  const labels = $("tool-labels");
  function toolObj(name) {
    if (toolObjs[name]) return toolObjs[name];
    const dot = new THREE.Mesh(new THREE.SphereGeometry(1, 16, 10), new THREE.MeshBasicMaterial({ color: 0xffffff }));
    dot.name = `tool:${name}`;
    scene.add(dot);
    const toSeed = line(0xffffff, 2), shaft = line(0x8a96a3, 2);
    const label = document.createElement("div");
    label.className = "tool-label";
    labels.append(label);
    toolList.push(name);
    // shown: what the label shows now, so that a frame writes to the DOM only what changed.
    return (toolObjs[name] = { dot, toSeed, shaft, label, text: "", colour: 0xffffff, shown: { text: null, colour: null, xy: null, hidden: null } });
  }

  function tool(name, d, colour) {
    const o = toolObj(name), t = d.tip_mm, a = d.axis;
    o.colour = colour;
    for (const m of [o.dot.material, o.toSeed.material]) m.color.setHex(colour);
    o.dot.position.set(t[0], t[1], t[2]);
    if (a) setLine(o.shaft, [t, [t[0] - 120 * a[0], t[1] - 120 * a[1], t[2] - 120 * a[2]]]);
    const L = d.distance_mm, u = d.direction;
    if (L !== null && L !== undefined && u) { // to the seed this distance was measured to
      setLine(o.toSeed, [t, [t[0] + L * u[0], t[1] + L * u[1], t[2] + L * u[2]]]);
    } else {
      o.toSeed.geometry.setDrawRange(0, 0);
    }
    o.text = L !== null && L !== undefined ? `${name} · ${fmt(L, 1)} mm` : name;
    grow(o.dot.position);
    redraw();
  }

  const projected = new THREE.Vector3();
  function placeLabels(w, h) {
    for (const name of toolList) {
      const o = toolObjs[name], was = o.shown;
      const v = projected.copy(o.dot.position).project(camera);
      const x = ((v.x + 1) / 2) * w, y = ((1 - v.y) / 2) * h;
      const shown = v.z < 1 && x >= 0 && x <= w && y >= 0 && y <= h;
      if (was.hidden !== !shown) o.label.hidden = was.hidden = !shown;
      if (was.text !== o.text) o.label.textContent = was.text = o.text;
      if (was.colour !== o.colour) { o.label.style.color = `#${o.colour.toString(16).padStart(6, "0")}`; was.colour = o.colour; }
      const xy = `translate(${Math.round(x + 10)}px, ${Math.round(y - 10)}px)`;
      if (was.xy !== xy) o.label.style.transform = was.xy = xy;
      const drawn = page.toolsDrawn[name] || (page.toolsDrawn[name] = {});
      drawn.visible = o.dot.visible; drawn.shown = shown; drawn.x = x; drawn.y = y; drawn.colour = o.colour;
      drawn.in_scene = o.dot.parent === scene;
    }
  }

  let nPath = 0;
  let seedPos = null;
  let r95 = 1;
  const lo = new THREE.Vector3(Infinity, Infinity, Infinity);
  const hi = new THREE.Vector3(-Infinity, -Infinity, -Infinity);
  let framing = "all";
  let az = 0.8, el = 0.5, zoom = 1;
  let dirty = true;

  function setLine(l, pts) {
    const a = l.geometry.attributes.position;
    pts.forEach((p, i) => a.setXYZ(i, p[0], p[1], p[2]));
    a.needsUpdate = true;
    l.geometry.setDrawRange(0, pts.length);
  }

  function seed(d) {
    const p = d.position_mm, C = d.covariance_mm2;
    seedPos = new THREE.Vector3(p[0], p[1], p[2]);
    r95 = Math.max(d.r95_mm || 1, 0.05);
    const { values, vectors } = eigSym3(C);
    const s = values.map((v) => K95 * Math.sqrt(Math.max(v, 0)) || 1e-3);
    const m = new THREE.Matrix4();
    m.set(
      vectors[0][0] * s[0], vectors[0][1] * s[1], vectors[0][2] * s[2], p[0],
      vectors[1][0] * s[0], vectors[1][1] * s[1], vectors[1][2] * s[2], p[1],
      vectors[2][0] * s[0], vectors[2][1] * s[1], vectors[2][2] * s[2], p[2],
      0, 0, 0, 1,
    );
    ellipsoid.matrix.copy(m);
    ellipsoid.matrixWorldNeedsUpdate = true;
    ellipsoid.visible = true;
    const w = d.weak_axis, L = 1.5 * r95;
    setLine(weak, [[p[0] - L * w[0], p[1] - L * w[1], p[2] - L * w[2]], [p[0] + L * w[0], p[1] + L * w[1], p[2] + L * w[2]]]);
    centre.position.copy(seedPos); centre.visible = true;
    grow(seedPos);
    redraw();
    page.lastSeedDrawnMs = null;
    page.pendingSeq = d.seq;
    page.pendingAt = performance.now();
  }

  function tip(d) {
    const t = d.tip_mm, a = d.axis;
    const pos = path.geometry.attributes.position;
    if (nPath === PATH_MAX) { // keep the newest: shift by a tenth at a time
      const k = PATH_MAX / 10;
      pos.array.copyWithin(0, 3 * k);
      nPath -= k;
    }
    pos.setXYZ(nPath++, t[0], t[1], t[2]);
    pos.needsUpdate = true;
    path.geometry.setDrawRange(0, nPath);
    tipDot.position.set(t[0], t[1], t[2]); tipDot.visible = true;
    setLine(probe, [t, [t[0] - 120 * a[0], t[1] - 120 * a[1], t[2] - 120 * a[2]]]);
    grow(tipDot.position);
    redraw();
  }

  function guidance(g) {
    if (!seedPos || g.stop_ready) { arrow.visible = false; redraw(); return; }
    const v = new THREE.Vector3(...g.move_toward).normalize();
    const L = Math.max(0.25 * extent(), 10);
    arrow.position.copy(seedPos); arrow.setDirection(v); arrow.setLength(L, 0.2 * L, 0.1 * L);
    arrow.visible = true;
    redraw();
  }

  function clearPath() {
    nPath = 0; path.geometry.setDrawRange(0, 0); lo.set(Infinity, Infinity, Infinity); hi.set(-Infinity, -Infinity, -Infinity);
    if (seedPos) grow(seedPos);
    for (const name of toolList) grow(toolObjs[name].dot.position);
    redraw();
  }
  function grow(v) { lo.min(v); hi.max(v); }
  function extent() { return Number.isFinite(lo.x) ? lo.distanceTo(hi) : 100; }

  const dir = new THREE.Vector3();
  let scaleText = "";
  function place() {
    let radius;
    if (framing === "seed" && seedPos) { camTarget.copy(seedPos); radius = Math.max(4 * r95, 2); }
    else if (Number.isFinite(lo.x)) { camTarget.copy(lo).add(hi).multiplyScalar(0.5); radius = Math.max(extent() / 2, 10); }
    else { camTarget.set(0, 0, 0); radius = 100; }
    const target = camTarget;
    const dist = (zoom * radius) / Math.sin(THREE.MathUtils.degToRad(camera.fov / 2));
    dir.set(Math.cos(el) * Math.cos(az), Math.cos(el) * Math.sin(az), Math.sin(el));
    camera.position.copy(target).addScaledVector(dir, dist);
    camera.up.set(0, 0, 1);
    camera.lookAt(target);
    camera.near = Math.max(dist / 1000, 0.01); camera.far = dist * 10 + 1000;
    camera.updateProjectionMatrix();
    sun.position.copy(camera.position);
    const mm = radius * 2;
    const text = `view ≈ ${mm >= 10 ? mm.toFixed(0) : mm.toFixed(1)} mm across · drag to turn, wheel to zoom`;
    if (text !== scaleText) $("scale").textContent = scaleText = text; // a DOM write only when it changed
    return radius;
  }

  function placeInset() { // same direction as the main view, framed on the ellipsoid
    const r = Math.max(1.2 * r95, 0.05);
    dir.copy(camera.position).sub(camTarget).normalize();
    const dist = r / Math.sin(THREE.MathUtils.degToRad(inset.fov / 2));
    inset.position.copy(seedPos).addScaledVector(dir, dist);
    inset.up.set(0, 0, 1);
    inset.lookAt(seedPos);
    inset.near = dist / 100; inset.far = dist * 100;
    inset.updateProjectionMatrix();
    return r;
  }

  function resize() {
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== Math.floor(w * renderer.getPixelRatio()) || canvas.height !== Math.floor(h * renderer.getPixelRatio())) {
      renderer.setSize(w, h, false);
      camera.aspect = w / Math.max(h, 1);
      dirty = true;
    }
  }

  // Drawn on demand: a change asks for one animation frame, which draws everything changed since. Nothing
  // runs while nothing changes, and 45 estimates and 60 tips a second still cost at most one draw a frame.
  let frameAsked = false;
  function redraw() {
    dirty = true;
    if (!frameAsked) { frameAsked = true; requestAnimationFrame(frame); }
  }
  let insetText = "", insetSize = -1;

  function frame() {
    frameAsked = false;
    resize();
    if (dirty) {
      const w = canvas.clientWidth, h = canvas.clientHeight;
      const radius = place();
      centre.scale.setScalar(radius * 0.012);
      tipDot.scale.setScalar(Math.max(radius * 0.015, 0.2));
      for (const name of toolList) toolObjs[name].dot.scale.setScalar(Math.max(radius * 0.018, 0.25));
      renderer.setScissorTest(false);
      renderer.setViewport(0, 0, w, h);
      renderer.render(scene, camera);
      placeLabels(w, h);
      // The 95 % ellipsoid is often under a millimetre in a view of the whole path: a close-up of the seed
      // in the corner shows it at a scale where its shape and the weak axis can be read.
      const s = Math.floor(Math.min(w, h) * 0.38);
      if (seedPos && s > 60) {
        const r = placeInset();
        centre.scale.setScalar(r * 0.03);
        for (const name of toolList) toolObjs[name].dot.scale.setScalar(r * 0.04);
        renderer.setScissorTest(true);
        renderer.setScissor(w - s - 8, 8, s, s);
        renderer.setViewport(w - s - 8, 8, s, s);
        renderer.setClearColor(0x1b2027);
        renderer.clear();
        renderer.render(scene, inset);
        renderer.setClearColor(0x111418);
        renderer.setScissorTest(false);
        const mm = 2 * r;
        const text = `seed close-up · ${mm >= 10 ? mm.toFixed(0) : mm.toFixed(2)} mm across`;
        if (text !== insetText) label.textContent = insetText = text;
        if (s !== insetSize) { label.style.bottom = `${s + 12}px`; label.style.width = `${s}px`; insetSize = s; }
        if (label.hidden) label.hidden = false;
      } else if (!label.hidden) {
        label.hidden = true;
      }
      dirty = false;
      if (page.pendingSeq !== undefined && page.drawnSeq !== page.pendingSeq) {
        page.lastSeedDrawnMs = performance.now();
        page.drawnSeq = page.pendingSeq;
        // Wall-clock ms at which each estimate was first on screen (benchmarks/ui.py reads it).
        page.drawLog.push([page.drawnSeq, performance.timeOrigin + page.lastSeedDrawnMs, performance.timeOrigin + page.pendingAt]);
        if (page.drawLog.length > 20000) page.drawLog.splice(0, 10000);
      }
    }
  }
  redraw();
  // The view's size can change without a window resize (the video panel appears, the panel's width).
  new ResizeObserver(() => redraw()).observe(canvas);

  let drag = null;
  canvas.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener("pointerup", () => { drag = null; });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    az -= (e.clientX - drag[0]) * 0.01;
    el = Math.min(1.5, Math.max(-1.5, el + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY]; redraw();
  });
  canvas.addEventListener("wheel", (e) => { e.preventDefault(); zoom = Math.min(20, Math.max(0.05, zoom * Math.exp(e.deltaY * 0.001))); redraw(); }, { passive: false });
  $("frame-all").addEventListener("click", () => { framing = "all"; zoom = 1; redraw(); });
  $("frame-seed").addEventListener("click", () => { framing = "seed"; zoom = 1; redraw(); });
  window.addEventListener("resize", redraw);

  return { seed, tip, tool, guidance, clearPath };
})();

// Eigen-decomposition of a symmetric 3×3 matrix (cyclic Jacobi): values and the vectors as columns.
function eigSym3(A) {
  const a = A.map((r) => r.slice());
  const v = [[1, 0, 0], [0, 1, 0], [0, 0, 1]];
  for (let sweep = 0; sweep < 50; sweep++) {
    const off = a[0][1] ** 2 + a[0][2] ** 2 + a[1][2] ** 2;
    if (off <= 1e-24 * (a[0][0] ** 2 + a[1][1] ** 2 + a[2][2] ** 2) || off === 0) break;
    for (const [p, q] of [[0, 1], [0, 2], [1, 2]]) {
      if (a[p][q] === 0) continue;
      const theta = (a[q][q] - a[p][p]) / (2 * a[p][q]);
      const t = (theta >= 0 ? 1 : -1) / (Math.abs(theta) + Math.sqrt(theta * theta + 1));
      const c = 1 / Math.sqrt(t * t + 1), s = t * c;
      for (let k = 0; k < 3; k++) { const x = a[k][p], y = a[k][q]; a[k][p] = c * x - s * y; a[k][q] = s * x + c * y; }
      for (let k = 0; k < 3; k++) { const x = a[p][k], y = a[q][k]; a[p][k] = c * x - s * y; a[q][k] = s * x + c * y; }
      for (let k = 0; k < 3; k++) { const x = v[k][p], y = v[k][q]; v[k][p] = c * x - s * y; v[k][q] = s * x + c * y; }
    }
  }
  return { values: [a[0][0], a[1][1], a[2][2]], vectors: v };
}
window.seedlocEig = eigSym3; // checked against numpy by the tests

const video = makeVideo(send); // the camera video and the AR overlay
connect();
