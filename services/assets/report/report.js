// The static report page: the data is inlined as JSON by `haptics report view` (services/src/report_page.rs).
"use strict";
const data = JSON.parse(document.getElementById("report-data").textContent);
const COLOURS = ["#1565c0", "#2e7d32", "#ef6c00", "#6a1b9a", "#00838f", "#ad1457", "#5d4037", "#9e9d24"];
const $ = (id) => document.getElementById(id);
const fmt = (v) => (v == null ? "" : v >= 100 ? v.toFixed(0) : v.toFixed(1));
function decadeLabel(t) {
  if (!(t >= 1)) return "";
  const d = Math.log10(t);
  if (Math.abs(d - Math.round(d)) > 1e-9) return "";
  return d === 0 ? "p0" : "p" + (100 - 100 / t).toFixed(Math.max(0, Math.round(d) - 2));
}
$("title").textContent = data.title;
const body = $("latency").tBodies[0];
for (const s of data.stages) {
  const row = body.insertRow();
  for (const v of [s.name, s.service, s.count, fmt(s.p50_us), fmt(s.p90_us), fmt(s.p99_us), fmt(s.p999_us), fmt(s.max_us)]) row.insertCell().textContent = v;
  const box = document.createElement("div");
  box.className = "hdr";
  const h = document.createElement("h3");
  h.textContent = s.name;
  box.appendChild(h);
  $("hdr-plots").appendChild(box);
  new uPlot({ width: 300, height: 160, legend: { show: false }, series: [{}, { stroke: "#1565c0", width: 1.5 }],
    scales: { x: { time: false, distr: 3 }, y: { distr: 3 } }, axes: [{ values: (u, v) => v.map(decadeLabel) }, { size: 65 }] },
    [s.curve.map((p) => p[0]), s.curve.map((p) => Math.max(p[1], 0.001))], box);
  const series = s.p99_per_interval;
  if (series.length > 1) {
    const t = document.createElement("div");
    box.appendChild(t);
    new uPlot({ width: 300, height: 110, legend: { show: false }, series: [{}, { stroke: "#ef6c00" }],
      scales: { x: { time: false }, y: { distr: 3 } }, axes: [{ label: "s" }, { size: 65, label: "p99 µs, per s" }] },
      [series.map((p) => p[0]), series.map((p) => p[1])], t);
  }
}
const counters = $("counters").tBodies[0];
for (const [k, v] of Object.entries(data.counters)) { const r = counters.insertRow(); r.insertCell().textContent = k; r.insertCell().textContent = v; }
if (data.ticks) {
  const r = data.ticks;
  const series = [{}, ...r.series.map((name, i) => ({ label: name, stroke: COLOURS[i % COLOURS.length], width: i < 2 ? 2 : 1 }))];
  new uPlot({ width: 1100, height: 320, series, scales: { x: { time: false } }, axes: [{ label: "s" }, { label: "|F| N" }] },
    [r.t_s, ...r.values], $("ticks-plot"));
  $("ticks-note").textContent = `${r.rows} recorded ticks from ${r.file}, every ${r.every}th plotted`;
} else {
  $("ticks-section").hidden = true;
}
if (!data.stages.length) $("latency-section").hidden = true;
if (!Object.keys(data.counters).length) $("counters-section").hidden = true;
// An eval's tables: header row, formatted cells, notes.
for (const t of data.tables) {
  const table = document.createElement("table");
  table.className = "eval-table";
  table.dataset.id = t.id;
  table.createCaption().textContent = t.title;
  const head = table.createTHead().insertRow();
  for (const c of t.columns) head.appendChild(document.createElement("th")).textContent = c;
  const tbody = table.createTBody();
  for (const r of t.rows) { const row = tbody.insertRow(); for (const c of r) row.insertCell().textContent = c; }
  $("tables").appendChild(table);
  if (t.notes.length) {
    const notes = document.createElement("ul");
    notes.className = "notes";
    for (const n of t.notes) notes.appendChild(document.createElement("li")).textContent = n;
    $("tables").appendChild(notes);
  }
}
if (!data.tables.length) $("tables-section").hidden = true;
// An eval's figures: one uPlot per panel; series with different x are joined on the union of
// their x values (gaps spanned by lines, dots drawn as points only).
const axisLabel = (label, unit) => (unit ? `${label} (${unit})` : label);
window.evalPlots = [];
for (const fig of data.figures) {
  const box = document.createElement("div");
  box.className = "figure";
  box.dataset.id = fig.id;
  box.appendChild(document.createElement("h3")).textContent = fig.title;
  const grid = box.appendChild(document.createElement("div"));
  grid.className = "panels";
  grid.style.gridTemplateColumns = `repeat(${fig.columns}, max-content)`;
  $("figures").appendChild(box);
  const width = fig.columns > 1 ? 600 : 1100;
  for (const p of fig.panels) {
    const cell = grid.appendChild(document.createElement("div"));
    const series = [{ label: axisLabel(p.x_label, p.x_unit) }, ...p.series.map((s) => s.style === "dots"
      ? { label: s.label, stroke: s.color, fill: s.color, width: 0, paths: () => null, points: { show: true, size: 3, stroke: s.color, fill: s.color } }
      : { label: s.label, stroke: s.color, width: 1.5, dash: s.style === "dashed" ? [6, 3] : undefined, spanGaps: true, points: { show: false } })];
    const aligned = uPlot.join(p.series.map((s) => [s.x, s.y]));
    const values = p.series.reduce((n, s) => n + s.y.filter((v) => v != null).length, 0);
    const u = new uPlot({ title: values ? p.title : `${p.title}: no data`, width, height: 300, series, scales: { x: { time: false } },
      axes: [{ label: axisLabel(p.x_label, p.x_unit) }, { label: axisLabel(p.y_label, p.y_unit), size: 60 }] }, aligned, cell);
    window.evalPlots.push({ figure: fig.id, panel: p.title, plot: u, values });
  }
}
if (!data.figures.length) $("figures-section").hidden = true;
