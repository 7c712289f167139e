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
for (const f of data.figures) {
  const img = document.createElement("img");
  img.src = f;
  img.alt = f;
  $("figures").appendChild(img);
}
if (!data.figures.length) $("figures-section").hidden = true;
