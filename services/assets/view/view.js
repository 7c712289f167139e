// The live view: Server-Sent Events from /events into uPlot charts (services/src/view.rs says
// what each event holds). Everything the page shows arrives over that one stream.
"use strict";

const WINDOW_S = 10;
const COLOURS = ["#1565c0", "#2e7d32", "#ef6c00", "#6a1b9a", "#00838f", "#ad1457", "#5d4037", "#9e9d24"];
const state = {
  meta: null,
  force: { t: [], cmd: [[], [], []], sensor: [[], [], []], methods: [] },
  stiffness: { t: [], k: [[], [], [], []] },
  contact: { t: [], code: [], vision: [], sensor: [] },
  prob: { t: [], p: [] },
  onsets: [],
  events: 0,
  ticks: 0,
  latencyRows: 0,
  frames: 0,
  dirty: false,
};
// For tests and for people poking at the page from the console.
window.__view = state;

const $ = (id) => document.getElementById(id);
const width = (el) => Math.max(300, el.clientWidth - 10);

function trim(t, arrays) {
  if (t.length === 0) return;
  const keepFrom = t[t.length - 1] - WINDOW_S;
  let n = 0;
  while (n < t.length && t[n] < keepFrom) n++;
  if (n > 0) arrays.forEach((a) => a.splice(0, n));
}

function norm(xyz, i) {
  const [x, y, z] = [xyz[0][i], xyz[1][i], xyz[2][i]];
  return x == null || y == null || z == null ? null : Math.hypot(x, y, z);
}

function component(xyz) {
  const axis = $("axis").value;
  if (axis === "norm") return xyz[0].map((_, i) => norm(xyz, i));
  return xyz[Number(axis)].slice();
}

// Vertical lines at the vision contact onsets.
const onsetMarks = (u) => {
  const ctx = u.ctx;
  ctx.save();
  ctx.strokeStyle = "#d32f2f";
  ctx.setLineDash([4, 3]);
  for (const t of state.onsets) {
    const x = u.valToPos(t, "x", true);
    if (x < u.bbox.left || x > u.bbox.left + u.bbox.width) continue;
    ctx.beginPath();
    ctx.moveTo(x, u.bbox.top);
    ctx.lineTo(x, u.bbox.top + u.bbox.height);
    ctx.stroke();
  }
  ctx.restore();
};

let forcePlot, contactPlot, stiffnessPlot;
const hdrPlots = new Map();

function makePlots(meta) {
  const methods = meta.methods;
  state.force.methods = methods.map(() => [[], [], []]);
  const forceSeries = [
    {},
    { label: "command", stroke: "#000", width: 2 },
    { label: "sensor (twin)", stroke: "#d32f2f", width: 2, dash: [6, 3] },
    ...methods.map((m, i) => ({ label: m, stroke: COLOURS[i % COLOURS.length], width: 1 })),
  ];
  const fEl = $("force-plot");
  forcePlot = new uPlot(
    {
      width: width(fEl), height: 260, series: forceSeries,
      scales: { x: { time: false } },
      axes: [{ label: "s" }, { label: "N" }],
      hooks: { draw: [onsetMarks] },
    },
    [[], [], [], ...methods.map(() => [])],
    fEl,
  );
  const stepped = uPlot.paths.stepped({ align: 1 });
  const cEl = $("contact-plot");
  contactPlot = new uPlot(
    {
      width: width(cEl), height: 200,
      series: [
        {},
        { label: "P(contact), vision", stroke: "#1565c0", width: 2, scale: "p" },
        { label: "selected method", stroke: "#000", paths: stepped, scale: "code" },
        { label: "vision", stroke: "#ef6c00", paths: stepped, scale: "code", dash: [4, 2] },
        { label: "sensor", stroke: "#d32f2f", paths: stepped, scale: "code", dash: [2, 2] },
      ],
      scales: { x: { time: false }, p: { range: [0, 1] }, code: { range: [-0.1, 2.1] } },
      axes: [
        { label: "s" },
        { scale: "p", label: "probability" },
        { scale: "code", side: 1, grid: { show: false }, values: (u, v) => v.map((c) => (meta.contact_codes[c] ?? "")) },
      ],
      hooks: { draw: [onsetMarks] },
    },
    [[], [], [], [], []],
    cEl,
  );
  const sEl = $("stiffness-plot");
  stiffnessPlot = new uPlot(
    {
      width: width(sEl), height: 200,
      series: [{}, ...["k x", "k y", "k z+ (tension)", "k z− (compression)"].map((l, i) => ({ label: l, stroke: COLOURS[i], width: 1.5 }))],
      scales: { x: { time: false } },
      axes: [{ label: "s" }, { label: "N/m", size: 70 }],
    },
    [[], [], [], [], []],
    sEl,
  );
}

function onTick(d) {
  state.events++;
  const f = state.force;
  for (let i = 0; i < d.t_s.length; i++) {
    f.t.push(d.t_s[i]);
    for (let a = 0; a < 3; a++) {
      f.cmd[a].push(d.cmd_n[a][i]);
      f.sensor[a].push(d.sensor_n[a][i]);
      d.method_n.forEach((m, k) => f.methods[k] && f.methods[k][a].push(m[a][i]));
    }
    state.stiffness.t.push(d.t_s[i]);
    for (let k = 0; k < 4; k++) state.stiffness.k[k].push(d.stiffness_n_per_m[k][i]);
    state.contact.t.push(d.t_s[i]);
    state.contact.code.push(d.contact[i]);
    state.contact.vision.push(d.vision_contact[i]);
    state.contact.sensor.push(d.sensor_contact[i]);
  }
  state.ticks += d.t_s.length;
  for (let i = 0; i < d.prob_t_s.length; i++) {
    state.prob.t.push(d.prob_t_s[i]);
    state.prob.p.push(d.prob[i]);
  }
  state.onsets.push(...d.onsets_s);
  trim(f.t, [f.t, ...f.cmd, ...f.sensor, ...f.methods.flat()]);
  trim(state.stiffness.t, [state.stiffness.t, ...state.stiffness.k]);
  trim(state.contact.t, [state.contact.t, state.contact.code, state.contact.vision, state.contact.sensor]);
  trim(state.prob.t, [state.prob.t, state.prob.p]);
  const oldest = f.t.length ? f.t[0] : 0;
  state.onsets = state.onsets.filter((t) => t >= oldest);
  state.dirty = true;
}

// Contact probability (30 Hz) and states (100 Hz) share the x axis: probability is held
// between estimates on the states' time grid.
function contactData() {
  const c = state.contact;
  const p = new Array(c.t.length).fill(null);
  let j = -1;
  for (let i = 0; i < c.t.length; i++) {
    while (j + 1 < state.prob.t.length && state.prob.t[j + 1] <= c.t[i]) j++;
    p[i] = j >= 0 ? state.prob.p[j] : null;
  }
  return [c.t, p, c.code, c.vision, c.sensor];
}

function redraw() {
  requestAnimationFrame(redraw);
  if (!state.dirty || !forcePlot) return;
  state.dirty = false;
  const f = state.force;
  forcePlot.setData([f.t, component(f.cmd), component(f.sensor), ...f.methods.map(component)]);
  contactPlot.setData(contactData());
  stiffnessPlot.setData([state.stiffness.t, ...state.stiffness.k]);
}

// Counters: a row per key, highlighted for a moment when its value changes.
function onCounters(c) {
  $("method").textContent = c.method ?? "?";
  const faults = $("faults-now");
  faults.textContent = c.faults_now;
  faults.className = c.faults_now === "-" ? "" : "fault";
  const body = $("counters").tBodies[0];
  const flat = { ...c };
  delete flat.fault_ticks;
  for (const [k, v] of Object.entries(c.fault_ticks)) flat["ticks with " + k] = v;
  for (const [k, v] of Object.entries(flat)) {
    let row = body.querySelector(`tr[data-key="${CSS.escape(k)}"]`);
    if (!row) {
      row = body.insertRow();
      row.dataset.key = k;
      row.insertCell().textContent = k;
      row.insertCell();
    }
    const cell = row.cells[1];
    const text = String(v);
    if (cell.textContent !== text) {
      cell.textContent = text;
      const informational = state.meta && state.meta.informational_faults.some((n) => k.endsWith(n));
      if (k.startsWith("ticks with ") && !informational) row.classList.add("fault");
      row.classList.add("changed");
      clearTimeout(row.timer);
      row.timer = setTimeout(() => row.classList.remove("changed"), 1500);
    }
  }
}

const fmt = (v) => (v == null ? "" : v >= 100 ? v.toFixed(0) : v.toFixed(1));

function onLatency(d) {
  const body = $("latency").tBodies[0];
  body.replaceChildren();
  for (const s of d.stages) {
    const row = body.insertRow();
    for (const v of [s.name, s.service, s.count, fmt(s.p50_us), fmt(s.p90_us), fmt(s.p99_us), fmt(s.p999_us), fmt(s.max_us), fmt(s.last_p99_us)]) {
      row.insertCell().textContent = v;
    }
    hdrPlot(s);
  }
  state.latencyRows = d.stages.length;
}

// Percentile labels at the decades of 1/(1 − q) only: 1 → p0, 10 → p90, 100 → p99, …
function decadeLabel(t) {
  if (!(t >= 1)) return "";
  const d = Math.log10(t);
  if (Math.abs(d - Math.round(d)) > 1e-9) return "";
  return d === 0 ? "p0" : "p" + (100 - 100 / t).toFixed(Math.max(0, Math.round(d) - 2));
}

// One HdrHistogram percentile plot per stage: x = 1/(1 − q) on a log axis, y = µs (log).
function hdrPlot(s) {
  const x = s.curve.map((p) => p[0]);
  const y = s.curve.map((p) => Math.max(p[1], 0.001));
  let plot = hdrPlots.get(s.name);
  if (!plot) {
    const box = document.createElement("div");
    box.className = "hdr";
    box.innerHTML = `<h3></h3>`;
    box.firstChild.textContent = s.name;
    $("hdr-plots").appendChild(box);
    plot = new uPlot(
      {
        width: 300, height: 160, legend: { show: false },
        series: [{}, { stroke: "#1565c0", width: 1.5 }],
        scales: { x: { time: false, distr: 3 }, y: { distr: 3 } },
        axes: [
          { values: (u, v) => v.map(decadeLabel) },
          { size: 65 },
        ],
      },
      [x, y],
      box,
    );
    hdrPlots.set(s.name, plot);
  } else {
    plot.setData([x, y]);
  }
}

// The thumbnail with the estimate's keypoints and the contact crop drawn over it.
function onFrame(d) {
  const img = new Image();
  img.onload = () => {
    const canvas = $("frame");
    canvas.width = d.width;
    canvas.height = d.height;
    const ctx = canvas.getContext("2d");
    ctx.drawImage(img, 0, 0);
    if (d.crop) {
      ctx.strokeStyle = "#ffeb3b";
      ctx.lineWidth = 1;
      ctx.strokeRect(d.crop[0], d.crop[1], d.crop[2], d.crop[3]);
    }
    d.keypoints.forEach(([u, v, score], i) => {
      ctx.fillStyle = COLOURS[i % 8];
      ctx.globalAlpha = Math.max(0.3, score);
      ctx.beginPath();
      ctx.arc(u, v, 3, 0, 2 * Math.PI);
      ctx.fill();
      ctx.strokeStyle = "#fff";
      ctx.stroke();
    });
    ctx.globalAlpha = 1;
    state.frames++;
    const p = d.contact_probability;
    $("frame-seq").textContent = `#${d.frame_seq}` + (p == null ? "" : ` P(contact) ${p.toFixed(2)}`);
  };
  img.src = d.url;
}

function connect() {
  const events = new EventSource("/events");
  const status = $("status");
  events.onopen = () => { status.textContent = "live"; status.className = "status ok"; };
  events.onerror = () => { status.textContent = "connection lost (retrying)"; status.className = "status lost"; };
  events.addEventListener("meta", (e) => {
    const meta = JSON.parse(e.data);
    $("instance").textContent = meta.instance;
    if (!state.meta) { state.meta = meta; makePlots(meta); }
  });
  events.addEventListener("tick", (e) => state.meta && onTick(JSON.parse(e.data)));
  events.addEventListener("counters", (e) => onCounters(JSON.parse(e.data)));
  events.addEventListener("latency", (e) => onLatency(JSON.parse(e.data)));
  events.addEventListener("frame", (e) => onFrame(JSON.parse(e.data)));
}

$("axis").addEventListener("change", () => { state.dirty = true; });
window.addEventListener("resize", () => {
  for (const [p, id] of [[forcePlot, "force-plot"], [contactPlot, "contact-plot"], [stiffnessPlot, "stiffness-plot"]]) {
    if (p) p.setSize({ width: width($(id)), height: p.height });
  }
});
connect();
requestAnimationFrame(redraw);
