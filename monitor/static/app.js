/* ELPS live console: the page (docs/monitor.md). Plain JS, uPlot for the traces.
 *
 * Live mode: one websocket (/ws) brings a snapshot, then updates; the page keeps the last
 * 60 s itself. Actions are POST /api/action/{op} with a JSON body. Review mode: the snapshot
 * holds the whole run; the slider asks /api/frame?t= for the camera frame at that time.
 * Every text that comes from the run (marks, events) is set with textContent, never as HTML.
 *
 * Drawing is what a page costs the machine it runs on (on the rig PC, CPU that the kernel's
 * serial-line work competes for: docs/monitor.md, "Measured"), and every frame the browser
 * renders with a changed text or table costs a layout and a paint of the page. So messages
 * only store what they bring, and one requestAnimationFrame callback draws (none while the
 * page is hidden): the camera when a new frame has been decoded (off the main thread,
 * createImageBitmap, the newest frame only; only the canvas changes), and everything else
 * (texts that differ from what is shown, events, warnings, the 60 s traces) together at most
 * every REDRAW_MS, the whole run every RUN_REDRAW_MS.
 */
"use strict";

const WINDOW_S = 60;
const REDRAW_MS = 200;
const RUN_REDRAW_MS = 2000;
const MARK_COLOR = "#6a3d9a";
const DIAMETER_WINDOW_S = 120;
const COLORS = {
  blue: "#0072B2", orange: "#E69F00", green: "#009E73", red: "#D55E00",
  purple: "#CC79A7", grey: "#777777", outer: "#D55E00", inner: "#0072B2",
};
const token = new URLSearchParams(location.search).get("token");

// What tests and benchmarks read (playwright): ticks and updates received, latest tick time,
// frames drawn, latencies.
// marksShown: per plot, the labels of the marks it drew last.
window.elps = {
  ticks: 0, lastTickT: null, frames: 0, updates: 0, latencyS: [], mode: null, status: null,
  marksShown: {},
};

const $ = (id) => document.getElementById(id);
const fmt = (v, digits = 2) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(digits));
const clock = (s) => {
  if (s === null || s === undefined) return "–";
  const m = Math.floor(s / 60);
  return `${m}:${String(Math.floor(s % 60)).padStart(2, "0")}`;
};

/* --- drawing, once per animation frame ---------------------------------------------------- */

const texts = new Map(); // element id -> text to show at the next frame
const classes = new Map(); // "id class" -> [element id, class, on]
let renderPending = false;
let redrawTimer = null;

function setText(id, text) {
  texts.set(id, text);
  requestRender();
}

function setClass(id, name, on) {
  classes.set(`${id} ${name}`, [id, name, Boolean(on)]);
  requestRender();
}

function requestRender() {
  if (renderPending) return;
  renderPending = true;
  requestAnimationFrame(render);
}

let lastRedraw = -Infinity; // when the page's texts and traces were last drawn (ms)

function later(wait) {
  if (redrawTimer === null) redrawTimer = setTimeout(() => { redrawTimer = null; requestRender(); }, wait);
}

function render() {
  renderPending = false;
  drawCamera();
  const now = performance.now();
  const live = window.elps.mode === "live";
  if (!(texts.size || classes.size || newEvents.length || newWarnings.length || dirty || runDirty)) return;
  if (live && now - lastRedraw < REDRAW_MS) {
    later(REDRAW_MS - (now - lastRedraw));
    return;
  }
  lastRedraw = now;
  for (const [id, text] of texts) {
    const el = $(id);
    if (el.textContent !== text) el.textContent = text;
  }
  texts.clear();
  for (const [id, name, on] of classes.values()) $(id).classList.toggle(name, on);
  classes.clear();
  drawEvents();
  drawWarnings();
  redraw(now, live);
}

/* --- plots ----------------------------------------------------------------------------- */

const plots = {};
let cursorT = null; // review: the slider's time, drawn on every plot
let contractions = { t_min: [], d_min: [] };
let marks = []; // the operator's marks: {n, t, label}, in time order

function drawMarks(u, id) {
  const ctx = u.ctx;
  const { left, top, width, height } = u.bbox;
  const shown = [];
  const visible = marks
    .map((m) => ({ ...m, x: u.valToPos(m.t, "x", true) }))
    .filter((m) => m.x >= left && m.x <= left + width);
  ctx.strokeStyle = MARK_COLOR;
  ctx.fillStyle = MARK_COLOR;
  ctx.lineWidth = devicePixelRatio;
  ctx.setLineDash([3 * devicePixelRatio, 3 * devicePixelRatio]);
  ctx.font = `${11 * devicePixelRatio}px sans-serif`;
  ctx.textBaseline = "top";
  for (let i = 0; i < visible.length; i++) {
    const m = visible[i];
    ctx.beginPath();
    ctx.moveTo(m.x, top);
    ctx.lineTo(m.x, top + height);
    ctx.stroke();
    // the number, then as much of the note as fits: right of the line up to the next mark,
    // or left of it back to the previous one when there is more room there (the newest
    // mark of a live trace is at its right edge)
    const pad = 3 * devicePixelRatio;
    const right = (i + 1 < visible.length ? visible[i + 1].x : left + width) - m.x - 2 * pad;
    const before = (i > 0 ? visible[i - 1].x : left) - m.x;
    let label = `${m.n} ${m.label}`.trim();
    const toRight = ctx.measureText(label).width <= right || right >= -before;
    const room = toRight ? right : -before - 2 * pad;
    while (label.length > String(m.n).length + 1 && ctx.measureText(label).width > room) label = label.slice(0, -2) + "…";
    ctx.textAlign = toRight ? "left" : "right";
    ctx.fillText(label, toRight ? m.x + pad : m.x - pad, top + 2 * devicePixelRatio);
    shown.push(label);
  }
  window.elps.marksShown[id] = shown;
}

function drawOverlay(u) {
  const ctx = u.ctx;
  ctx.save();
  drawMarks(u, u.root.parentElement.id);
  ctx.setLineDash([]);
  if (u.elpsContractions && contractions.t_min.length) {
    ctx.fillStyle = COLORS.red;
    for (let i = 0; i < contractions.t_min.length; i++) {
      const t = contractions.t_min[i], d = contractions.d_min[i];
      if (t === null || d === null) continue;
      const x = u.valToPos(t, "x", true), y = u.valToPos(d, "y", true);
      if (x < u.bbox.left || x > u.bbox.left + u.bbox.width) continue;
      ctx.beginPath();
      ctx.moveTo(x, y + 9 * devicePixelRatio);
      ctx.lineTo(x - 5 * devicePixelRatio, y + 17 * devicePixelRatio);
      ctx.lineTo(x + 5 * devicePixelRatio, y + 17 * devicePixelRatio);
      ctx.fill();
    }
  }
  if (cursorT !== null) {
    const x = u.valToPos(cursorT, "x", true);
    ctx.strokeStyle = "#222";
    ctx.lineWidth = devicePixelRatio;
    ctx.beginPath();
    ctx.moveTo(x, u.bbox.top);
    ctx.lineTo(x, u.bbox.top + u.bbox.height);
    ctx.stroke();
  }
  ctx.restore();
}

function makePlot(id, title, yLabel, series, options = {}) {
  const el = $(id);
  const opts = {
    title,
    width: Math.max(300, el.clientWidth),
    height: 170,
    scales: { x: { time: false } },
    axes: [
      { label: "t (s)", size: 36, labelSize: 16, stroke: "#333", grid: { stroke: "#eee" } },
      { label: yLabel, size: 52, labelSize: 16, stroke: "#333", grid: { stroke: "#eee" } },
    ],
    legend: { live: false },
    cursor: { drag: { x: false, y: false } },
    series: [{}, ...series.map((s) => ({ spanGaps: false, width: 1.5, ...s }))],
    hooks: { draw: [drawOverlay] },
  };
  const empty = [[], ...series.map(() => [])];
  const u = new uPlot(opts, empty, el);
  u.elpsContractions = Boolean(options.contractions);
  plots[id] = u;
  return u;
}

function setupPlots() {
  const ref = (label, color) => ({ label, stroke: color, dash: [5, 4], width: 1.2 });
  makePlot("plot-dp", "Pressure gradient dP", "cmH₂O", [
    { label: "dP", stroke: COLORS.blue }, ref("dP_ref", COLORS.grey)]);
  makePlot("plot-pavg", "Transmural pressure Pavg", "cmH₂O", [
    { label: "Pavg", stroke: COLORS.green }, ref("Pavg_ref", COLORS.grey)]);
  makePlot("plot-p12", "Sensors P1, P2", "cmH₂O", [
    { label: "P1", stroke: COLORS.orange }, { label: "P2", stroke: COLORS.purple }]);
  makePlot("plot-x", "Syringe positions x1, x2", "mm", [
    { label: "x1", stroke: COLORS.blue }, { label: "x2", stroke: COLORS.red }]);
  makePlot("plot-diameter", "Diameter (▲ contractions)", "µm", [
    { label: "outer", stroke: COLORS.outer }, { label: "inner", stroke: COLORS.inner }],
    { contractions: true });
  makePlot("plot-run", "Whole run: dP and Pavg", "cmH₂O", [
    { label: "dP", stroke: COLORS.blue }, ref("dP_ref", COLORS.grey),
    { label: "Pavg", stroke: COLORS.green }, ref("Pavg_ref", COLORS.grey)]);
  window.addEventListener("resize", () => {
    for (const u of Object.values(plots)) u.setSize({ width: Math.max(300, u.root.parentElement.clientWidth), height: 170 });
  });
}

/* --- data the page keeps ----------------------------------------------------------------- */

const COLUMNS = ["t", "dP", "dP_ref", "Pavg", "Pavg_ref", "p1", "p2", "x1", "x2", "valve", "stage"];
const recent = Object.fromEntries(COLUMNS.map((c) => [c, []]));
const history = Object.fromEntries(COLUMNS.map((c) => [c, []]));
const diameter = { t: [], outer_um: [], inner_um: [], confidence: [] };
let dirty = false; // the 60 s traces and the diameter have new data
let runDirty = false; // the whole run has
let lastRunRedraw = -Infinity;

function markDirty(run = false) {
  dirty = true;
  runDirty = runDirty || run;
  requestRender();
}

function append(store, columns) {
  if (!columns || !columns.t) return;
  for (const c of Object.keys(store)) {
    const values = columns[c] || columns.t.map(() => null);
    for (const v of values) store[c].push(v);
  }
}

function trimBefore(store, t0) {
  let k = 0;
  while (k < store.t.length && store.t[k] < t0) k++;
  if (k > 0) for (const c of Object.keys(store)) store[c].splice(0, k);
}

function clear(store) {
  for (const c of Object.keys(store)) store[c].length = 0;
}

function redraw(now, live) {
  // the whole run gains a point every few ticks of a long run: redrawn every RUN_REDRAW_MS
  if (runDirty && (!live || now - lastRunRedraw >= RUN_REDRAW_MS)) {
    runDirty = false;
    lastRunRedraw = now;
    plots["plot-run"].setData([history.t, history.dP, history.dP_ref, history.Pavg, history.Pavg_ref]);
  } else if (runDirty) {
    later(RUN_REDRAW_MS - (now - lastRunRedraw));
  }
  if (!dirty) return;
  dirty = false;
  const src = live ? recent : history;
  plots["plot-dp"].setData([src.t, src.dP, src.dP_ref]);
  plots["plot-pavg"].setData([src.t, src.Pavg, src.Pavg_ref]);
  plots["plot-p12"].setData([src.t, src.p1, src.p2]);
  plots["plot-x"].setData([src.t, src.x1, src.x2]);
  plots["plot-diameter"].setData([diameter.t, diameter.outer_um, diameter.inner_um]);
}

/* --- camera -------------------------------------------------------------------------------- */

const WALLS = [["outer_low", COLORS.outer], ["outer_high", COLORS.outer], ["inner_low", COLORS.inner], ["inner_high", COLORS.inner]];

let toDecode = null; // the newest frame not decoded yet (older ones are skipped)
let decoding = false;
let decoded = null; // {bitmap, frame}: decoded, to draw at the next animation frame

function showFrame(frame) {
  if (!frame || !frame.jpeg) return;
  toDecode = frame;
  decodeNewest();
  setText("outer-um", frame.outer_um === null ? "–" : `${fmt(frame.outer_um, 0)} µm`);
  setText("inner-um", frame.inner_um === null ? "–" : `${fmt(frame.inner_um, 0)} µm`);
  setText("confidence", fmt(frame.confidence, 2));
  setClass("confidence", "bad", frame.confidence !== null && frame.confidence < 0.5);
  setText("frame-t", `${fmt(frame.t, 1)} s`);
}

async function decodeNewest() {
  if (decoding || toDecode === null || document.hidden) return;
  const frame = toDecode;
  toDecode = null;
  decoding = true;
  try {
    const text = atob(frame.jpeg);
    const bytes = new Uint8Array(text.length);
    for (let i = 0; i < text.length; i++) bytes[i] = text.charCodeAt(i);
    const bitmap = await createImageBitmap(new Blob([bytes], { type: "image/jpeg" }));
    if (decoded) decoded.bitmap.close();
    decoded = { bitmap, frame };
    requestRender();
  } catch (err) {
    console.warn("camera frame not shown:", err);
  } finally {
    decoding = false;
  }
  decodeNewest();
}

document.addEventListener("visibilitychange", decodeNewest);

function drawCamera() {
  if (!decoded) return;
  const { bitmap, frame } = decoded;
  decoded = null;
  const canvas = $("camera");
  if (canvas.width !== frame.width || canvas.height !== frame.height) {
    canvas.width = frame.width;
    canvas.height = frame.height;
  }
  const ctx = canvas.getContext("2d");
  ctx.drawImage(bitmap, 0, 0);
  bitmap.close();
  ctx.lineWidth = Math.max(1, frame.width / 250);
  for (const [name, color] of WALLS) {
    const points = (frame.walls || {})[name] || [];
    if (points.length < 2) continue;
    ctx.strokeStyle = color;
    ctx.beginPath();
    ctx.moveTo(points[0][0], points[0][1]);
    for (let i = 1; i < points.length; i++) ctx.lineTo(points[i][0], points[i][1]);
    ctx.stroke();
  }
  window.elps.frames += 1;
}

/* --- readouts, stage, status, events, warnings --------------------------------------------- */

function showReadouts(columns) {
  if (!columns || !columns.t || !columns.t.length) return;
  const last = (c) => columns[c][columns[c].length - 1];
  setText("p12", `${fmt(last("p1"))} / ${fmt(last("p2"))} cmH₂O`);
  setText("dp-now", `${fmt(last("dP"))} / ${fmt(last("dP_ref"))} cmH₂O`);
  setText("pavg-now", `${fmt(last("Pavg"))} / ${fmt(last("Pavg_ref"))} cmH₂O`);
}

function showStage(stage, stages) {
  if (!stage || stage.index === undefined) return;
  setText("stage-name", stage.name);
  setText("stage-count", `(${stage.index + 1} of ${stage.count})`);
  setText("stage-left", clock(stage.stage_left_s));
  setText("run-left", clock(stage.run_left_s));
  setText("valve", stage.valve ? "on (syringes swapped)" : "off");
  for (const i of [0, 1]) {
    const left = (stage.stroke_left_mm || [])[i];
    const x = recent[`x${i + 1}`];
    setText(`x${i + 1}`, `${fmt(x[x.length - 1])} mm (${fmt(left, 1)} mm left)`);
    setClass(`x${i + 1}`, "bad", left !== null && left !== undefined && left < 5);
  }
}

function showStatus(status) {
  if (!status) return;
  window.elps.status = status.status;
  const el = $("status");
  el.textContent = status.status + (status.reason ? `: ${status.reason}` : "");
  el.className = "pill " + (status.status === "running" ? "ok" : status.status === "completed" ? "done" : "bad");
  if (status.status !== "running") for (const b of document.querySelectorAll("#actions button")) b.disabled = true;
}

function eventText(e) {
  let text = e.message || "";
  if (e.kind === "operator") {
    const parts = [e.action, e.note ? `“${e.note}”` : "", e.client ? `from ${e.client}` : "", e.refused ? `refused: ${e.refused}` : ""];
    text = parts.filter(Boolean).join(" ");
  }
  return text;
}

const MAX_ROWS = 300;
const pending = new Map(); // action id -> what it was, until the loop acknowledges it
const acked = new Map(); // action id -> the loop's acknowledgement that came before the POST's reply

function showAck(op, e) {
  showResult(`${op} ${e.refused ? "refused: " + e.refused : "recorded"} at t = ${fmt(e.t_host_s, 2)} s`, Boolean(e.refused));
}

let newEvents = []; // to add to the table at the next animation frame
let newWarnings = [];

function addEvents(events) {
  for (const e of events || []) {
    newEvents.push(e);
    if (e.kind === "operator" && pending.has(e.id)) {
      showAck(pending.get(e.id), e);
      pending.delete(e.id);
    } else if (e.kind === "operator" && e.id) {
      // the loop can answer (over the websocket) before the POST's reply reaches the page
      acked.set(e.id, e);
      while (acked.size > 32) acked.delete(acked.keys().next().value);
    }
  }
  if (newEvents.length > MAX_ROWS) newEvents = newEvents.slice(-MAX_ROWS);
  if (newEvents.length) requestRender();
}

function drawEvents() {
  if (!newEvents.length) return;
  const body = $("events").tBodies[0];
  const rows = document.createDocumentFragment(); // newest first, inserted at once
  for (const e of newEvents) {
    const row = document.createElement("tr");
    row.className = `kind-${String(e.kind).replace(/[^a-z_]/gi, "")}`;
    for (const v of [fmt(e.t_host_s, 2), e.kind, eventText(e)]) {
      const cell = document.createElement("td");
      cell.textContent = v;
      row.appendChild(cell);
    }
    if (window.elps.mode === "review") row.addEventListener("click", () => seek(e.t_host_s));
    rows.insertBefore(row, rows.firstChild);
  }
  newEvents = [];
  body.insertBefore(rows, body.firstChild);
  while (body.rows.length > MAX_ROWS) body.deleteRow(body.rows.length - 1);
}

function addWarnings(warnings) {
  if (!warnings || !warnings.length) return;
  newWarnings.push(...warnings);
  if (newWarnings.length > 50) newWarnings = newWarnings.slice(-50);
  requestRender();
}

function drawWarnings() {
  if (!newWarnings.length) return;
  const list = $("warnings");
  if (list.firstElementChild && list.firstElementChild.classList.contains("muted")) list.innerHTML = "";
  const items = document.createDocumentFragment();
  for (const w of newWarnings) {
    const item = document.createElement("li");
    item.className = `kind-${String(w.kind).replace(/[^a-z_]/gi, "")}`;
    item.textContent = `${w.t_host_s === null ? "" : fmt(w.t_host_s, 1) + " s · "}${w.kind}: ${w.message}`;
    items.insertBefore(item, items.firstChild);
  }
  newWarnings = [];
  list.insertBefore(items, list.firstChild);
  while (list.children.length > 50) list.removeChild(list.lastChild);
}

function addMarks(more) {
  if (!more || !more.length) return;
  marks = marks.concat(more);
  // marks are drawn over every trace: all of them at the next redraw
  markDirty(true);
}

function showContractions(c) {
  if (!c) return;
  contractions = { t_min: c.t_min || [], d_min: c.d_min || [] };
  const s = c.summary || {};
  setText("freq", fmt(s.frequency_per_min, 1));
  setText("edd", fmt(s.EDD_um, 0));
  setText("esd", fmt(s.ESD_um, 0));
  setText("ef", s.EF === null || s.EF === undefined ? "–" : fmt(100 * s.EF, 0));
  markDirty();
}

/* --- live mode ------------------------------------------------------------------------------ */

function onSnapshot(m) {
  window.elps.mode = m.mode;
  $("mode").textContent = m.mode;
  $("run-name").textContent = m.name || "";
  document.body.classList.toggle("review-mode", m.mode === "review");
  if (m.waiting) {
    $("status").textContent = "waiting for the run to start";
    return;
  }
  for (const store of [recent, history, diameter]) clear(store);
  $("events").tBodies[0].innerHTML = "";
  $("warnings").innerHTML = '<li class="muted">none</li>';
  newEvents = [];
  newWarnings = [];
  marks = [];
  addMarks(m.marks);
  append(recent, m.ticks);
  append(history, m.history);
  append(diameter, m.diameter);
  showFrame(m.frame);
  addEvents(m.events);
  addWarnings(m.warnings);
  showContractions(m.contractions);
  showStatus(m.status);
  showStage(m.stage, m.stages);
  showReadouts(m.ticks);
  if (m.mode === "review") startReview(m);
  markDirty(true);
}

function onUpdate(m) {
  const ticks = m.ticks;
  if (ticks && ticks.t && ticks.t.length) {
    append(recent, ticks);
    const tNow = ticks.t[ticks.t.length - 1];
    trimBefore(recent, tNow - WINDOW_S);
    window.elps.ticks += ticks.t.length;
    window.elps.lastTickT = tNow;
    showReadouts(ticks);
    markDirty();
  }
  if (m.latest_wall_unix_s) {
    const latency = Date.now() / 1000 - m.latest_wall_unix_s;
    window.elps.latencyS.push(latency);
    if (window.elps.latencyS.length > 100000) window.elps.latencyS.splice(0, 50000);
    setText("latency", `latency ${fmt(1000 * latency, 0)} ms`);
  }
  if (m.history && m.history.t && m.history.t.length) { append(history, m.history); markDirty(true); }
  if (m.diameter && m.diameter.t && m.diameter.t.length) {
    append(diameter, m.diameter);
    trimBefore(diameter, diameter.t[diameter.t.length - 1] - DIAMETER_WINDOW_S);
    markDirty();
  }
  showFrame(m.frame);
  addEvents(m.events);
  addWarnings(m.warnings);
  addMarks(m.marks);
  showContractions(m.contractions);
  showStage(m.stage);
  showStatus(m.status);
}

let socket = null;
let ended = false;

function connect() {
  const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws${token ? "?token=" + encodeURIComponent(token) : ""}`;
  socket = new WebSocket(url);
  socket.onmessage = (event) => {
    const m = JSON.parse(event.data);
    if (m.type === "snapshot") onSnapshot(m);
    else if (m.type === "update") {
      window.elps.updates += 1;
      onUpdate(m);
    }
    if (window.elps.status && window.elps.status !== "running") ended = true;
  };
  socket.onclose = () => {
    if (window.elps.mode === "review") return;
    if (ended) { // the monitor stops with the run: nothing to reconnect to
      setText("latency", "monitor stopped with the run");
      return;
    }
    $("status").textContent = "disconnected: reconnecting";
    $("status").className = "pill bad";
    setTimeout(connect, 1000);
  };
}

function showResult(text, bad) {
  setText("action-result", text);
  setClass("action-result", "muted", false);
  setClass("action-result", "bad", bad);
}

async function act(op, note = "") {
  try {
    const response = await fetch(`/api/action/${op}`, {
      method: "POST",
      headers: { "Content-Type": "application/json", ...(token ? { "X-ELPS-Token": token } : {}) },
      body: JSON.stringify({ note }),
    });
    const body = await response.json();
    if (response.ok) {
      if (acked.has(body.id)) {
        showAck(op, acked.get(body.id));
        acked.delete(body.id);
      } else {
        pending.set(body.id, op);
        showResult(`${op} sent`, false);
      }
      return true;
    }
    showResult(`${op} refused: ${body.error}`, true);
  } catch (err) {
    showResult(`${op} not sent: ${err}`, true);
  }
  return false;
}

function setupActions() {
  const note = $("mark-note");
  const mark = async () => {
    if (await act("mark", note.value)) note.value = "";
  };
  $("mark-button").addEventListener("click", mark);
  note.addEventListener("keydown", (e) => { if (e.key === "Enter") mark(); });
  $("hold-button").addEventListener("click", () => act("hold"));
  $("resume-button").addEventListener("click", () => act("resume"));
  $("next-button").addEventListener("click", () => act("next"));
  $("abort-button").addEventListener("click", () => {
    if (confirm("Abort the run? The rig goes to its safe state (0 V on both drives, valve released) and the run ends \"operator abort\".")) act("abort");
  });
}

/* --- review mode ------------------------------------------------------------------------------ */

let frameRequest = 0;

async function seek(t) {
  if (t === null || t === undefined) return;
  const slider = $("slider");
  slider.value = t;
  cursorT = Number(t);
  $("slider-t").textContent = fmt(cursorT, 2);
  showReadoutsAt(cursorT);
  for (const u of Object.values(plots)) u.redraw(false);
  const asked = ++frameRequest;
  const response = await fetch(`/api/frame?t=${cursorT}${token ? "&token=" + encodeURIComponent(token) : ""}`);
  if (asked !== frameRequest) return; // a later position was asked meanwhile
  if (response.ok) showFrame(await response.json());
}

function showReadoutsAt(t) {
  let k = history.t.findIndex((v) => v >= t);
  if (k < 0) k = history.t.length - 1;
  if (k < 0) return;
  const row = Object.fromEntries(COLUMNS.map((c) => [c, [history[c][k]]]));
  showReadouts(row);
  setText("valve", row.valve[0] ? "on (syringes swapped)" : "off");
  for (const i of [1, 2]) setText(`x${i}`, `${fmt(row[`x${i}`][0])} mm`);
  const stage = reviewStages[row.stage[0]];
  setText("stage-name", stage ? stage.name : "–");
  setText("stage-count", stage ? `(${row.stage[0] + 1} of ${reviewStages.length})` : "");
}

let reviewStages = [];

function startReview(m) {
  reviewStages = m.stages || [];
  $("review-controls").classList.remove("hidden");
  const slider = $("slider");
  slider.max = m.duration_s || 0;
  if (!m.frames) setText("frame-t", "no video");
  slider.addEventListener("input", () => seek(slider.value));
  if (!m.diameter) plots["plot-diameter"].root.querySelector(".u-title").textContent = "Diameter: process the run (elps-process) to see it here";
  seek((m.duration_s || 0) / 2);
}

/* --- start ------------------------------------------------------------------------------------ */

setupPlots();
setupActions();
connect();
