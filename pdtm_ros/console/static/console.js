// pdtm console: live frames (or one record) over the WebSocket, drawn with uPlot (vendored, no CDN).
"use strict";
const COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"];
const COMMAND_COLOR = "#222";  // the PsD command, against the measured floor's colour
const LIVE_WINDOW = 10.0;  // s of lab time shown live
const MAX_KEEP = 12000;    // points kept per series live
const state = {
  mode: null, control: false, floors: 0, frames: 0, renders: 0, render_ms: 0,  // (renders: drawn; render_ms: their JS time)
  t: [], d: [], x: [], f: [], u: [],   // all series: t[i], d[floor][i], ...
  events: [], charts: null, record: null, latest: null,
};
window.pdtmConsole = state;  // (for tests and curious operators)
const $ = (id) => document.getElementById(id);

function setHtml(el, html) {  // a table is rebuilt (style and layout) only when its content changed
  if (el._html !== html) { el.innerHTML = html; el._html = html; }
}
function fmt(v, digits = 3) { return v === null || v === undefined ? "–" : Number(v).toFixed(digits); }
function esc(s) { return String(s).replace(/[&<>"]/g, (c) => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;"}[c])); }

// -- charts ---------------------------------------------------------------------------------------
function loopPath(u, si) {  // a polyline in data order (the hysteresis loop: x is not monotonic)
  const [xs, ys] = u.data[si];
  const p = new Path2D();
  let on = false;
  for (let i = 0; i < xs.length; i++) {
    if (xs[i] === null || ys[i] === null) { on = false; continue; }
    const px = u.valToPos(xs[i], "x", true), py = u.valToPos(ys[i], "y", true);
    if (on) p.lineTo(px, py); else p.moveTo(px, py);
    on = true;
  }
  return {stroke: p, fill: null, clip: null, band: null, gaps: null, flags: 0};
}

function panel(id, title) {
  const div = document.createElement("div");
  div.className = "chart";
  div.id = id;
  div.innerHTML = `<h3>${esc(title)}</h3>`;
  $("charts").appendChild(div);
  return div;
}

function timeChart(id, title, labels, yLabel) {
  const div = panel(id, title);
  const series = [{label: "lab time s"}].concat(labels.map((l, i) => ({
    // 1 px lines, not dashed: a browser without a GPU strokes them ~5x faster than 1.5 px dashed ones
    label: l, stroke: l.startsWith("command") ? COMMAND_COLOR : COLORS[i % COLORS.length], width: 1,
  })));
  return new uPlot({
    width: 520, height: 220, series,
    scales: {x: {time: false}},
    axes: [{label: "lab time (s)"}, {label: yLabel, size: 60}],
    legend: {live: false},
  }, [[]].concat(labels.map(() => [])), div);
}

const hyst = {x: [-1, 1], y: [-1, 1]};
function hystChart(floors) {
  const div = panel("chart-hyst", "Load cell against displacement (hysteresis loops)");
  const series = [{}].concat([...Array(floors).keys()].map((i) => ({
    label: `floor ${i + 1}`, stroke: COLORS[i % COLORS.length], width: 1, paths: loopPath, points: {show: false},
    facets: [{scale: "x", auto: false}, {scale: "y", auto: false}],
  })));
  return new uPlot({
    mode: 2, width: 520, height: 300, series,
    scales: {x: {time: false, range: () => hyst.x}, y: {range: () => hyst.y}},
    axes: [{label: "displacement (mm)"}, {label: "load cell (kN)", size: 60}],
    legend: {live: false},
  }, [null].concat([...Array(floors).keys()].map(() => [[], []])), div);
}

function makeCharts(floors) {
  $("charts").innerHTML = "";
  const c = {floor: [], error: null, hyst: null, current: null};
  for (let i = 0; i < floors; i++) {
    c.floor.push(timeChart(`chart-floor-${i + 1}`, `Floor ${i + 1}: command and measured displacement`,
      [`command floor ${i + 1}`, `measured floor ${i + 1}`], "mm"));
  }
  c.error = timeChart("chart-error", "Tracking error (command − measured)",
    [...Array(floors).keys()].map((i) => `floor ${i + 1}`), "mm");
  c.hyst = hystChart(floors);
  c.current = timeChart("chart-current", "Servo-valve currents",
    [...Array(floors).keys()].map((i) => `floor ${i + 1}`), "mA");
  return c;
}

function span(values) {
  let lo = Infinity, hi = -Infinity;
  for (const col of values) for (const v of col) if (v !== null) { if (v < lo) lo = v; if (v > hi) hi = v; }
  if (!isFinite(lo)) return [-1, 1];
  const pad = Math.max((hi - lo) * 0.05, 1e-9);
  return [lo - pad, hi + pad];
}

const MAX_DRAWN = 600;  // points drawn per series (a chart is 520 px wide): every k-th of the window
function draw(i0, i1) {  // the series' points i0 .. i1-1
  const c = state.charts;
  if (!c) return;
  const k = Math.max(1, Math.ceil((i1 - i0) / MAX_DRAWN));
  const idx = [];
  for (let i = i0; i < i1; i += k) idx.push(i);
  const pick = (col, scale) => idx.map((i) => (col[i] === null ? null : col[i] * scale));
  const t = idx.map((i) => state.t[i]);
  const n = state.floors, floors = [...Array(n).keys()];
  for (let i = 0; i < n; i++) c.floor[i].setData([t, pick(state.d[i], 1e3), pick(state.x[i], 1e3)]);
  c.error.setData([t].concat(floors.map((i) => idx.map((j) => {
    const d = state.d[i][j], x = state.x[i][j];
    return d === null || x === null ? null : (d - x) * 1e3;
  }))));
  c.current.setData([t].concat(floors.map((i) => pick(state.u[i], 1e3))));
  const xs = floors.map((i) => pick(state.x[i], 1e3));
  const fs = floors.map((i) => pick(state.f[i], 1e-3));
  hyst.x = span(xs);
  hyst.y = span(fs);
  c.hyst.setData([null].concat(xs.map((x, i) => [x, fs[i]])));
  $("points").textContent = String(i1 - i0);
}

// -- series -------------------------------------------------------------------------------------
function append(s) {
  if (!s || !s.t || !s.t.length) return;
  state.t.push(...s.t);
  for (const key of ["d", "x", "f", "u"]) {
    for (let i = 0; i < state.floors; i++) state[key][i].push(...s[key][i]);
  }
  const extra = state.mode === "live" ? state.t.length - MAX_KEEP : 0;  // (a record is kept whole)
  if (extra > 0) {
    state.t.splice(0, extra);
    for (const key of ["d", "x", "f", "u"]) for (let i = 0; i < state.floors; i++) state[key][i].splice(0, extra);
  }
}

function windowFrom(tEnd, width) {  // first index with t >= tEnd - width, and the one after tEnd
  const t = state.t;
  let lo = 0, hi = t.length;
  while (lo < hi) { const m = (lo + hi) >> 1; if (t[m] < tEnd - width) lo = m + 1; else hi = m; }
  let a = lo; lo = 0; hi = t.length;
  while (lo < hi) { const m = (lo + hi) >> 1; if (t[m] <= tEnd) lo = m + 1; else hi = m; }
  return [a, lo];
}

// -- panels -------------------------------------------------------------------------------------
function showStatus(st) {
  $("pdtc-status").textContent = st.status ?? "–";
  $("step").textContent = st.step ?? "–";
  $("steps").textContent = st.steps ?? "–";
  $("labtime").textContent = st.lab_time === null || st.lab_time === undefined ? "–" : `${fmt(st.lab_time, 2)} s`;
  $("eta").textContent = st.eta_s === null || st.eta_s === undefined ? "–" : `${fmt(st.eta_s, 0)} s`;
  $("pdtc-detail").textContent = st.detail ?? "";
}

function showInterlock(lock) {
  const el = $("interlock-state");
  if (!lock || !lock.state) { el.textContent = "no interlock (ideal AC) or not heard yet"; el.className = "state"; return; }
  el.textContent = lock.state === "armed" ? `ARMED (${lock.trips} trip(s) so far)` : `TRIPPED (${lock.trips})`;
  el.className = `state ${lock.state}`;
  const trip = lock.trip || {};
  const rows = [["detail", lock.detail]].concat(["cause", "floor", "value", "limit", "tick"].filter((k) => k in trip)
    .map((k) => [`trip ${k}`, trip[k]]));
  setHtml($("trip"), rows.map(([k, v]) => `<tr><th>${esc(k)}</th><td>${esc(v ?? "")}</td></tr>`).join(""));
}

function showNodes(nodes) {
  const rows = Object.entries(nodes || {}).map(([name, n]) => {
    const wd = Object.entries(n.watchdog || {}).map(([k, v]) => `${esc(k)} ${esc(v)}`).join("; ");
    const age = n.heartbeat_age_s === null ? "–" : `${fmt(n.heartbeat_age_s, 2)} s`;
    return `<tr class="lvl${n.level ?? 0}"><th>${esc(name)}</th><td>heartbeat ${age}</td><td>${esc(n.message || "")}</td><td>${wd}</td></tr>`;
  });
  setHtml($("nodes"), rows.join(""));
}

function showCounts(counts) {
  setHtml($("counts"), Object.entries(counts || {}).map(([k, v]) => `<tr><th>${esc(k)}</th><td>${esc(v)}</td></tr>`).join(""));
}

// -- the record's time slider ----------------------------------------------------------------------
function atTime(t) {
  let status = {status: "–", step: 0, steps: state.record.steps, detail: ""}, lock = null;
  for (const e of state.events) {
    if (e.t > t) break;
    if (e.kind === "status") status = e; else lock = e;
  }
  return {status, lock};
}

function showRecordAt(t) {
  const w = Number($("window").value);
  const [i0, i1] = windowFrom(t, w);
  draw(i0, i1);
  const {status, lock} = atTime(t);
  showStatus({...status, lab_time: state.record.time === "lab" ? t : null, eta_s: null});
  showInterlock(lock);
  $("slider-t").textContent = `${fmt(t, 3)} s (${state.record.time} time)`;
}

// -- buttons -----------------------------------------------------------------------------------
async function act(command) {
  const msg = $("msg");
  msg.className = "";
  msg.textContent = `${command}…`;
  const body = command === "estop" ? JSON.stringify({reason: "console e-stop"}) : "{}";
  try {
    const r = await fetch(`/api/${command}`, {method: "POST", headers: {"Content-Type": "application/json"}, body});
    const a = await r.json();
    msg.className = a.ok ? "ok" : "refused";
    msg.textContent = `${command}: ${a.ok ? "" : "REFUSED: "}${a.message}`;
  } catch (e) {
    msg.className = "refused";
    msg.textContent = `${command}: no answer from the console (${e})`;
  }
}
for (const c of ["pause", "resume", "estop", "reset"]) $(`btn-${c}`).addEventListener("click", () => act(c));

// -- the WebSocket ---------------------------------------------------------------------------------
function setup(floors) {
  state.floors = floors;
  for (const key of ["d", "x", "f", "u"]) state[key] = [...Array(floors).keys()].map(() => []);
  state.t = [];
  state.charts = makeCharts(floors);
}

function onMessage(ev) {
  const m = JSON.parse(ev.data);
  if (m.type === "hello") {
    state.mode = m.mode;
    state.control = m.control;
    $("mode").textContent = m.mode === "live" ? "live rig" : "record";
    for (const c of ["pause", "resume", "estop", "reset"]) $(`btn-${c}`).disabled = !m.control;
    $("access").textContent = m.control ? "control (operator token)" :
      m.mode === "live" ? "read-only view: open the URL `pdtm console` printed to act (an e-stop needs no token: pdtm estop RUN)"
        : "a record: read-only";
    setup(m.floors);
  } else if (m.type === "backlog") {
    append(m.servo);
  } else if (m.type === "frame") {
    state.frames += 1;
    append(m.servo);
    state.latest = m;  // drawn by render(), at most RENDER_HZ times a second
  } else if (m.type === "record") {
    state.record = m;
    state.events = m.events;
    setup(m.floors);
    append(m.servo);
    $("record-bar").hidden = false;
    $("mode").textContent = `record: ${m.name}`;
    const s = $("slider");
    s.max = String(m.duration);
    s.step = String(Math.max(m.duration / 2000, 1e-4));
    s.value = String(m.duration);
    s.addEventListener("input", () => showRecordAt(Number(s.value)));
    $("window").addEventListener("change", () => showRecordAt(Number(s.value)));
    showCounts({"servo points": m.servo.t.length, "events": m.events.length});
    $("nodes").innerHTML = "<tr><td>(live only: a record has no heartbeats)</td></tr>";
    showRecordAt(m.duration);
  }
}

// Frames come ~30 times a second; the page is drawn at most RENDER_HZ times a second, whatever arrived
// meanwhile at once (a slow or busy browser never queues up drawing work), and not while it is hidden;
// the node health and message counts once a second.  What a browser on the rig's machine takes from the
// servo loop is the browser's own drawing, not this script (~1 ms a redraw: state.render_ms): in a
// headless Chromium without a GPU, ~3.5 % of a core per redraw a second with 1.5 px dashed lines, ~1.8 %
// with 1 px lines, half of it compositing a 1400x1900 window (bench/bench_console.py).
const RENDER_HZ = 5;
let rendered = 0;
function render() {
  const m = state.latest;
  if (state.mode !== "live" || !m || state.frames === rendered || document.hidden) return;
  const t0 = performance.now();
  rendered = state.frames;
  $("frames").textContent = String(state.frames);
  if (state.t.length) {
    const [i0, i1] = windowFrom(state.t[state.t.length - 1], LIVE_WINDOW);
    draw(i0, i1);
  }
  showStatus(m);
  showInterlock(m.interlock);
  if (state.renders % RENDER_HZ === 0) {  // health and counts: once a second
    showNodes(m.nodes);
    showCounts(m.counts);
  }
  if (m.feed) {  // from the recorder's decimated copies, or (no recorder) read directly: then it costs the servo loop
    $("feed").textContent = m.feed.note;
    $("feed").className = m.feed.direct ? "costly" : "";
  }
  state.renders += 1;
  state.render_ms += performance.now() - t0;
}
setInterval(render, 1000 / RENDER_HZ);

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.onmessage = onMessage;
  ws.onclose = () => {
    $("mode").textContent = "disconnected: reconnecting…";
    setTimeout(connect, 1000);
  };
}
connect();
