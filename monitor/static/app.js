/* ELPS live console: the page (docs/monitor.md). Plain JS, uPlot for the traces.
 *
 * Live mode: one websocket (/ws) brings a snapshot, then updates; the page keeps the last
 * 60 s itself. Actions are POST /api/action/{op} with a JSON body. Review mode: the snapshot
 * holds the whole run; the slider asks /api/frame?t= for the camera frame at that time.
 * Every text that comes from the run (marks, events) is set with textContent, never as HTML.
 */
"use strict";

const WINDOW_S = 60;
const REDRAW_MS = 200;
const DIAMETER_WINDOW_S = 120;
const COLORS = {
  blue: "#0072B2", orange: "#E69F00", green: "#009E73", red: "#D55E00",
  purple: "#CC79A7", grey: "#777777", outer: "#D55E00", inner: "#0072B2",
};
const token = new URLSearchParams(location.search).get("token");

// What tests and benchmarks read (playwright): ticks received, latest tick time, latencies.
window.elps = { ticks: 0, lastTickT: null, frames: 0, latencyS: [], mode: null, status: null };

const $ = (id) => document.getElementById(id);
const fmt = (v, digits = 2) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(digits));
const clock = (s) => {
  if (s === null || s === undefined) return "–";
  const m = Math.floor(s / 60);
  return `${m}:${String(Math.floor(s % 60)).padStart(2, "0")}`;
};

/* --- plots ----------------------------------------------------------------------------- */

const plots = {};
let cursorT = null; // review: the slider's time, drawn on every plot
let contractions = { t_min: [], d_min: [] };

function drawOverlay(u) {
  const ctx = u.ctx;
  ctx.save();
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
    ctx.setLineDash([]);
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
let dirty = false;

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

let lastRunRedraw = 0;

function redraw() {
  if (!dirty) return;
  dirty = false;
  const live = window.elps.mode === "live";
  const src = live ? recent : history;
  plots["plot-dp"].setData([src.t, src.dP, src.dP_ref]);
  plots["plot-pavg"].setData([src.t, src.Pavg, src.Pavg_ref]);
  plots["plot-p12"].setData([src.t, src.p1, src.p2]);
  plots["plot-x"].setData([src.t, src.x1, src.x2]);
  plots["plot-diameter"].setData([diameter.t, diameter.outer_um, diameter.inner_um]);
  // the whole run gains a point a second or slower: redrawn once a second
  if (!live || Date.now() - lastRunRedraw > 1000) {
    lastRunRedraw = Date.now();
    plots["plot-run"].setData([history.t, history.dP, history.dP_ref, history.Pavg, history.Pavg_ref]);
  }
}

/* --- camera -------------------------------------------------------------------------------- */

const WALLS = [["outer_low", COLORS.outer], ["outer_high", COLORS.outer], ["inner_low", COLORS.inner], ["inner_high", COLORS.inner]];

function showFrame(frame) {
  if (!frame || !frame.jpeg) return;
  const image = new Image();
  image.onload = () => {
    const canvas = $("camera");
    if (canvas.width !== frame.width || canvas.height !== frame.height) {
      canvas.width = frame.width;
      canvas.height = frame.height;
    }
    const ctx = canvas.getContext("2d");
    ctx.drawImage(image, 0, 0);
    ctx.lineWidth = Math.max(1, frame.width / 250);
    for (const [name, color] of WALLS) {
      const points = (frame.walls || {})[name] || [];
      if (points.length < 2) continue;
      ctx.strokeStyle = color;
      ctx.beginPath();
      ctx.moveTo(points[0][0], points[0][1]);
      for (const [x, y] of points.slice(1)) ctx.lineTo(x, y);
      ctx.stroke();
    }
    window.elps.frames += 1;
  };
  image.src = "data:image/jpeg;base64," + frame.jpeg;
  $("outer-um").textContent = frame.outer_um === null ? "–" : `${fmt(frame.outer_um, 0)} µm`;
  $("inner-um").textContent = frame.inner_um === null ? "–" : `${fmt(frame.inner_um, 0)} µm`;
  $("confidence").textContent = fmt(frame.confidence, 2);
  $("confidence").classList.toggle("bad", frame.confidence !== null && frame.confidence < 0.5);
  $("frame-t").textContent = `${fmt(frame.t, 1)} s`;
}

/* --- readouts, stage, status, events, warnings --------------------------------------------- */

function showReadouts(columns) {
  if (!columns || !columns.t || !columns.t.length) return;
  const last = (c) => columns[c][columns[c].length - 1];
  $("p12").textContent = `${fmt(last("p1"))} / ${fmt(last("p2"))} cmH₂O`;
  $("dp-now").textContent = `${fmt(last("dP"))} / ${fmt(last("dP_ref"))} cmH₂O`;
  $("pavg-now").textContent = `${fmt(last("Pavg"))} / ${fmt(last("Pavg_ref"))} cmH₂O`;
}

function showStage(stage, stages) {
  if (!stage || stage.index === undefined) return;
  $("stage-name").textContent = stage.name;
  $("stage-count").textContent = `(${stage.index + 1} of ${stage.count})`;
  $("stage-left").textContent = clock(stage.stage_left_s);
  $("run-left").textContent = clock(stage.run_left_s);
  $("valve").textContent = stage.valve ? "on (syringes swapped)" : "off";
  for (const i of [0, 1]) {
    const left = (stage.stroke_left_mm || [])[i];
    const x = recent[`x${i + 1}`];
    const el = $(`x${i + 1}`);
    el.textContent = `${fmt(x[x.length - 1])} mm (${fmt(left, 1)} mm left)`;
    el.classList.toggle("bad", left !== null && left !== undefined && left < 5);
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
  $("action-result").textContent = `${op} ${e.refused ? "refused: " + e.refused : "recorded"} at t = ${fmt(e.t_host_s, 2)} s`;
}

function addEvents(events) {
  const body = $("events").tBodies[0];
  for (const e of events || []) {
    const row = document.createElement("tr");
    row.className = `kind-${String(e.kind).replace(/[^a-z_]/gi, "")}`;
    for (const v of [fmt(e.t_host_s, 2), e.kind, eventText(e)]) {
      const cell = document.createElement("td");
      cell.textContent = v;
      row.appendChild(cell);
    }
    if (window.elps.mode === "review") row.addEventListener("click", () => seek(e.t_host_s));
    body.insertBefore(row, body.firstChild);
    if (e.kind === "operator" && pending.has(e.id)) {
      showAck(pending.get(e.id), e);
      pending.delete(e.id);
    } else if (e.kind === "operator" && e.id) {
      // the loop can answer (over the websocket) before the POST's reply reaches the page
      acked.set(e.id, e);
      while (acked.size > 32) acked.delete(acked.keys().next().value);
    }
  }
  while (body.rows.length > MAX_ROWS) body.deleteRow(body.rows.length - 1);
}

function addWarnings(warnings) {
  if (!warnings || !warnings.length) return;
  const list = $("warnings");
  if (list.firstElementChild && list.firstElementChild.classList.contains("muted")) list.innerHTML = "";
  for (const w of warnings) {
    const item = document.createElement("li");
    item.className = `kind-${String(w.kind).replace(/[^a-z_]/gi, "")}`;
    item.textContent = `${w.t_host_s === null ? "" : fmt(w.t_host_s, 1) + " s · "}${w.kind}: ${w.message}`;
    list.insertBefore(item, list.firstChild);
  }
  while (list.children.length > 50) list.removeChild(list.lastChild);
}

function showContractions(c) {
  if (!c) return;
  contractions = { t_min: c.t_min || [], d_min: c.d_min || [] };
  const s = c.summary || {};
  $("freq").textContent = fmt(s.frequency_per_min, 1);
  $("edd").textContent = fmt(s.EDD_um, 0);
  $("esd").textContent = fmt(s.ESD_um, 0);
  $("ef").textContent = s.EF === null || s.EF === undefined ? "–" : fmt(100 * s.EF, 0);
  dirty = true;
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
  dirty = true;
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
    dirty = true;
  }
  if (m.latest_wall_unix_s) {
    const latency = Date.now() / 1000 - m.latest_wall_unix_s;
    window.elps.latencyS.push(latency);
    if (window.elps.latencyS.length > 100000) window.elps.latencyS.splice(0, 50000);
    $("latency").textContent = `latency ${fmt(1000 * latency, 0)} ms`;
  }
  if (m.history && m.history.t && m.history.t.length) { append(history, m.history); dirty = true; }
  if (m.diameter && m.diameter.t && m.diameter.t.length) {
    append(diameter, m.diameter);
    trimBefore(diameter, diameter.t[diameter.t.length - 1] - DIAMETER_WINDOW_S);
    dirty = true;
  }
  showFrame(m.frame);
  addEvents(m.events);
  addWarnings(m.warnings);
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
    else if (m.type === "update") onUpdate(m);
    if (window.elps.status && window.elps.status !== "running") ended = true;
  };
  socket.onclose = () => {
    if (window.elps.mode === "review") return;
    if (ended) { // the monitor stops with the run: nothing to reconnect to
      $("latency").textContent = "monitor stopped with the run";
      return;
    }
    $("status").textContent = "disconnected: reconnecting";
    $("status").className = "pill bad";
    setTimeout(connect, 1000);
  };
}

async function act(op, note = "") {
  const result = $("action-result");
  try {
    const response = await fetch(`/api/action/${op}`, {
      method: "POST",
      headers: { "Content-Type": "application/json", ...(token ? { "X-ELPS-Token": token } : {}) },
      body: JSON.stringify({ note }),
    });
    const body = await response.json();
    if (response.ok) {
      result.className = "";
      if (acked.has(body.id)) {
        showAck(op, acked.get(body.id));
        acked.delete(body.id);
      } else {
        pending.set(body.id, op);
        result.textContent = `${op} sent`;
      }
      return true;
    }
    result.textContent = `${op} refused: ${body.error}`;
    result.className = "bad";
  } catch (err) {
    result.textContent = `${op} not sent: ${err}`;
    result.className = "bad";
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
  $("valve").textContent = row.valve[0] ? "on (syringes swapped)" : "off";
  for (const i of [1, 2]) $(`x${i}`).textContent = `${fmt(row[`x${i}`][0])} mm`;
  const stage = reviewStages[row.stage[0]];
  $("stage-name").textContent = stage ? stage.name : "–";
  $("stage-count").textContent = stage ? `(${row.stage[0] + 1} of ${reviewStages.length})` : "";
}

let reviewStages = [];

function startReview(m) {
  reviewStages = m.stages || [];
  $("review-controls").classList.remove("hidden");
  const slider = $("slider");
  slider.max = m.duration_s || 0;
  if (!m.frames) $("frame-t").textContent = "no video";
  slider.addEventListener("input", () => seek(slider.value));
  if (!m.diameter) plots["plot-diameter"].root.querySelector(".u-title").textContent = "Diameter: process the run (elps-process) to see it here";
  seek((m.duration_s || 0) / 2);
}

/* --- start ------------------------------------------------------------------------------------ */

setupPlots();
setupActions();
connect();
// 5 redraws a second keep the traces moving smoothly at a fraction of the browser's CPU
setInterval(redraw, REDRAW_MS);
