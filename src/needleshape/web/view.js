// Browser view of a needleshape live session: plain canvas, no libraries (the lab PC may be offline).
// Connects to ws://<same host>/shapes?max_hz=30, draws the latest shape at display rate.
"use strict";

const TIP_COLOR = "rgb(220,30,30)";
const RADIUS_COLOR = "rgb(20,110,200)";
// the session's command token, embedded in this page by the server; pages of other origins cannot read it
const TOKEN = (document.querySelector('meta[name="needleshape-token"]') || {}).content || "";
const state = {
  latest: null, status: null, messages: 0, connected: false,
  zMax: 10, yMax: 2, xMax: 2, cMax: 1e-3,
  yaw: -0.6, pitch: 0.35, drawnTip: null, ws: null,
};
window.needleView = state; // for tests and the curious

function el(id) { return document.getElementById(id); }

function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(`${proto}//${location.host}/shapes?max_hz=30&points=121&curvature=1`);
  state.ws = ws;
  ws.onopen = () => { state.connected = true; renderStatus(); };
  ws.onclose = () => { state.connected = false; renderStatus(); setTimeout(connect, 1000); };
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "shape") { state.latest = msg; state.messages += 1; }
    else if (msg.type === "reply" || msg.type === "error") {
      state.reply = msg;
      pill(el("reply"), msg.type === "error" ? "refused: " + msg.message : msg.command + ": ok", msg.type === "error" ? "bad" : "ok");
    }
    else if (msg.type === "status") {
      state.status = msg;
      // a fixed z axis (the needle's length) so that the drawing shows the insertion progressing
      if (msg.needle_length_mm) state.zFixed = msg.needle_length_mm;
      renderStatus();
    }
  };
}

function pill(node, text, cls) { node.textContent = text; node.className = "pill " + (cls || ""); }

function renderStatus() {
  const s = state.status;
  if (!state.connected) { pill(el("conn"), "page disconnected", "bad"); return; }
  if (!s) { pill(el("conn"), "connected", "ok"); return; }
  pill(el("conn"), s.connected ? "interrogator connected" : "interrogator disconnected", s.connected ? "ok" : "bad");
  pill(el("stale"), s.stale ? "STALE" : "live", s.stale ? "bad" : "ok");
  pill(el("ref"), "reference " + s.reference, s.reference === "ready" ? "ok" : "warn");
}

function fmt(v, d) { return v === null || v === undefined ? "–" : Number(v).toFixed(d); }

function renderText(m) {
  el("depth").textContent = fmt(m.depth_mm, 1) + (state.status && state.status.depth_stale ? " (held)" : "");
  el("tip").textContent = m.tip_mm ? m.tip_mm.map((v) => fmt(v, 2)).join(", ") : "–";
  el("radius").textContent = fmt(m.tip_radius95_mm, 2);
  el("kc").textContent = m.kappa_c_per_mm ? m.kappa_c_per_mm.map((v) => v.toExponential(2)).join(", ") : "–";
  el("latency").textContent = fmt(m.latency_ms, 2);
  el("count").textContent = String(m.index);
  pill(el("flags"), "flags: " + (m.flags.length ? m.flags.join(", ") : "none"), m.flags.length ? "warn" : "ok");
}

// -- 2D plots -----------------------------------------------------------------------------------------
function axes(ctx, w, h, pad, xlo, xhi, ylo, yhi, xlabel, ylabel) {
  ctx.clearRect(0, 0, w, h);
  ctx.strokeStyle = "#bbb"; ctx.fillStyle = "#555"; ctx.lineWidth = 1; ctx.font = "11px sans-serif";
  ctx.strokeRect(pad, pad, w - 2 * pad, h - 2 * pad);
  const X = (x) => pad + (x - xlo) / (xhi - xlo) * (w - 2 * pad);
  const Y = (y) => h - pad - (y - ylo) / (yhi - ylo) * (h - 2 * pad);
  if (ylo < 0 && yhi > 0) { ctx.beginPath(); ctx.moveTo(pad, Y(0)); ctx.lineTo(w - pad, Y(0)); ctx.stroke(); }
  ctx.fillText(`${xlabel} ${xlo.toPrecision(3)}…${xhi.toPrecision(3)}`, pad, h - 6);
  ctx.fillText(`${ylabel} ±${Math.max(Math.abs(ylo), Math.abs(yhi)).toPrecision(3)}`, pad + 2, pad - 6 + 14);
  return [X, Y];
}

function polyline(ctx, pts, X, Y, color, width) {
  ctx.strokeStyle = color; ctx.lineWidth = width; ctx.beginPath();
  pts.forEach((p, i) => (i ? ctx.lineTo(X(p[0]), Y(p[1])) : ctx.moveTo(X(p[0]), Y(p[1]))));
  ctx.stroke();
}

function dot(ctx, x, y, r, color) { ctx.fillStyle = color; ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.fill(); }

function planePlot(id, m, comp, limKey) {
  const c = el(id), ctx = c.getContext("2d"), w = c.width, h = c.height, pad = 24;
  const pts = m.points_mm.map((p) => [p[2], p[comp]]);
  const lim = state[limKey];
  const [X, Y] = axes(ctx, w, h, pad, 0, state.zMax, -lim, lim, "z (mm)", comp === 1 ? "y (mm)" : "x (mm)");
  if (!pts.length) return null;
  polyline(ctx, pts, X, Y, "#333", 2);
  const t = pts[pts.length - 1];
  const px = [X(t[0]), Y(t[1])];
  // the 95 % region of the tip: a circle of that radius in mm (an ellipse on the screen, the two
  // axes of a plane having different scales), labelled
  const r = m.tip_radius95_mm;
  let radiusPx = null;
  if (typeof r === "number" && isFinite(r) && r > 0) {
    radiusPx = [Math.abs(X(t[0] + r) - X(t[0])), Math.abs(Y(t[1] + r) - Y(t[1]))];
    ctx.strokeStyle = RADIUS_COLOR; ctx.lineWidth = 1.5; ctx.beginPath();
    ctx.ellipse(px[0], px[1], Math.max(radiusPx[0], 1), Math.max(radiusPx[1], 1), 0, 0, 2 * Math.PI); ctx.stroke();
    ctx.fillStyle = RADIUS_COLOR; ctx.font = "11px sans-serif";
    ctx.fillText(`95 %: ${r.toFixed(2)} mm`, px[0] + radiusPx[0] + 4, px[1] - radiusPx[1] - 2);
  }
  dot(ctx, px[0], px[1], 5, TIP_COLOR);
  return { x: px[0], y: px[1], radiusPx };
}

function curvaturePlot(m) {
  const c = el("curv"), ctx = c.getContext("2d"), w = c.width, h = c.height, pad = 24;
  const L = Math.max(m.depth_mm || 1, 1);
  const [X, Y] = axes(ctx, w, h, pad, 0, L, -state.cMax, state.cMax, "s (mm)", "ω (1/mm)");
  const colors = ["rgb(31,119,180)", "rgb(255,127,14)"];
  for (let k = 0; k < 2; k++) {
    polyline(ctx, m.s_mm.map((s, i) => [s, m.curvature_per_mm[i][k]]), X, Y, colors[k], 2);
    (m.aa_s_mm || []).forEach((s, a) => {
      const v = m.aa_curvature_per_mm[a];
      if (v && s > 0) dot(ctx, X(s), Y(v[k]), 4, colors[k]);
    });
  }
}

// -- 3D: orthographic projection with a mouse-controlled view direction ------------------------------
function project(p) {
  // rotate the insertion frame (z forward) about the vertical (yaw) then tilt (pitch)
  const cy = Math.cos(state.yaw), sy = Math.sin(state.yaw), cp = Math.cos(state.pitch), sp = Math.sin(state.pitch);
  const x1 = cy * p[2] + sy * p[0], z1 = -sy * p[2] + cy * p[0];
  const y1 = cp * p[1] - sp * z1;
  return [x1, y1];
}

function view3d(m) {
  const c = el("view3d"), ctx = c.getContext("2d"), w = c.width, h = c.height;
  ctx.clearRect(0, 0, w, h);
  // fit the projected box [-zMax/4, zMax/4]^2 x [0, zMax] into the canvas
  const q = state.zMax / 4, corners = [];
  for (const x of [-q, q]) for (const y of [-q, q]) for (const z of [0, state.zMax]) corners.push(project([x, y, z]));
  const xs = corners.map((p) => p[0]), ys = corners.map((p) => p[1]);
  const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  const s = 0.9 * Math.min(w / (x1 - x0), h / (y1 - y0));
  const X = (v) => w / 2 + s * (v - (x0 + x1) / 2);
  const Y = (v) => h / 2 - s * (v - (y0 + y1) / 2);
  const axis = [[[0, 0, 0], [0, 0, state.zMax], "z"], [[0, 0, 0], [state.zMax / 4, 0, 0], "x"], [[0, 0, 0], [0, state.zMax / 4, 0], "y"]];
  ctx.font = "11px sans-serif";
  for (const [a, b, name] of axis) {
    const pa = project(a), pb = project(b);
    ctx.strokeStyle = "#bbb"; ctx.lineWidth = 1; ctx.beginPath();
    ctx.moveTo(X(pa[0]), Y(pa[1])); ctx.lineTo(X(pb[0]), Y(pb[1])); ctx.stroke();
    ctx.fillStyle = "#777"; ctx.fillText(name, X(pb[0]) + 3, Y(pb[1]));
  }
  if (!m.points_mm.length) return;
  polyline(ctx, m.points_mm.map(project), X, Y, "#333", 2);
  const t = project(m.points_mm[m.points_mm.length - 1]);
  const r = m.tip_radius95_mm;
  if (typeof r === "number" && isFinite(r) && r > 0) {  // a sphere seen from anywhere: a circle
    ctx.strokeStyle = RADIUS_COLOR; ctx.lineWidth = 1.5; ctx.beginPath();
    ctx.arc(X(t[0]), Y(t[1]), Math.max(s * r, 1), 0, 2 * Math.PI); ctx.stroke();
    ctx.fillStyle = RADIUS_COLOR; ctx.fillText(`95 %: ${r.toFixed(2)} mm`, X(t[0]) + s * r + 4, Y(t[1]) - s * r - 2);
  }
  dot(ctx, X(t[0]), Y(t[1]), 5, TIP_COLOR);
}

function updateLimits(m) {
  for (const p of m.points_mm) {
    state.zMax = state.zFixed ? Math.max(state.zFixed, p[2]) : Math.max(state.zMax, 1.1 * p[2]);
    state.yMax = Math.max(state.yMax, 1.3 * Math.abs(p[1]));
    state.xMax = Math.max(state.xMax, 1.3 * Math.abs(p[0]));
  }
  for (const v of m.curvature_per_mm) state.cMax = Math.max(state.cMax, 1.3 * Math.abs(v[0]), 1.3 * Math.abs(v[1]));
  for (const v of m.aa_curvature_per_mm) if (v) state.cMax = Math.max(state.cMax, 1.3 * Math.abs(v[0]), 1.3 * Math.abs(v[1]));
}

let drawnIndex = -1;
function frame() {
  const m = state.latest;
  if (m && m.index !== drawnIndex) {
    drawnIndex = m.index;
    renderText(m);
    if (m.points_mm.length) {
      updateLimits(m);
      state.drawnTip = { index: m.index, yz: planePlot("yz", m, 1, "yMax"), xz: planePlot("xz", m, 0, "xMax") };
      view3d(m);
      curvaturePlot(m);
    }
  }
  requestAnimationFrame(frame);
}

function setupControls() {
  const c = el("view3d");
  let drag = null;
  c.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY, state.yaw, state.pitch]; });
  window.addEventListener("mouseup", () => { drag = null; });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    state.yaw = drag[2] + (e.clientX - drag[0]) * 0.01;
    state.pitch = Math.max(-1.5, Math.min(1.5, drag[3] + (e.clientY - drag[1]) * 0.01));
    drawnIndex = -1;
  });
  el("capture").addEventListener("click", () => {
    if (state.ws && state.ws.readyState === WebSocket.OPEN) state.ws.send(JSON.stringify({ command: "capture_reference", token: TOKEN }));
  });
}

setupControls();
connect();
requestAnimationFrame(frame);
