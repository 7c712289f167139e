//! The `haptics bench` report: one JSON file, one Markdown table per section and one SVG plot per
//! section, all written from the same rows.

use crate::Series;
use crate::svg::{Chart, Line};
use serde::Serialize;
use std::fmt::Write as _;
use std::path::Path;

/// One measured distribution (nanoseconds) in a section.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// What was measured, e.g. `iceoryx2 (runtime)`.
    pub series: String,
    /// The swept variable's value (bytes, Hz, subscribers), when the section sweeps one.
    pub x: Option<f64>,
    /// Free-form condition, e.g. `vision load`.
    pub condition: String,
    pub count: u64,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub max_ns: u64,
    /// p99 of this row ÷ p99 of the section's baseline row with the same `x` and condition.
    pub p99_ratio_to_baseline: Option<f64>,
}

impl Row {
    pub fn of(series: &Series, x: Option<f64>, condition: &str) -> Self {
        let h = &series.hist;
        let q = |q| if h.is_empty() { 0 } else { h.value_at_quantile(q) };
        Self {
            series: series.name.clone(),
            x,
            condition: condition.to_owned(),
            count: h.len(),
            p50_ns: q(0.5),
            p99_ns: q(0.99),
            p999_ns: q(0.999),
            max_ns: if h.is_empty() { 0 } else { h.max() },
            p99_ratio_to_baseline: None,
        }
    }

    /// A row from a percentile summary someone else measured (the pipeline's summary.json).
    pub fn from_summary(series: &str, condition: &str, s: &haptics_runtime::latency::StageSummary) -> Self {
        Self {
            series: series.to_owned(),
            x: None,
            condition: condition.to_owned(),
            count: s.count,
            p50_ns: s.p50_ns,
            p99_ns: s.p99_ns,
            p999_ns: s.p999_ns,
            max_ns: s.max_ns,
            p99_ratio_to_baseline: None,
        }
    }
}

/// One part of the report.
#[derive(Debug, Clone, Serialize)]
pub struct Section {
    pub id: String,
    pub title: String,
    /// How it was measured, in a sentence or two.
    pub method: String,
    /// Name of the x variable (`bytes`, `rate_hz`, `subscribers`), if the section sweeps one.
    pub x_name: Option<String>,
    /// The series every ratio is taken against.
    pub baseline: Option<String>,
    pub rows: Vec<Row>,
    /// Lines worth reading next to the table (skipped parts, refused privileges).
    pub notes: Vec<String>,
    /// Counts summed over a part's runs (the live pipeline's first condition: ticks, late
    /// ticks, frames skipped), for the checks.
    pub totals: std::collections::BTreeMap<String, u64>,
}

impl Section {
    pub fn new(id: &str, title: &str, method: &str) -> Self {
        Self {
            id: id.into(),
            title: title.into(),
            method: method.into(),
            x_name: None,
            baseline: None,
            rows: Vec::new(),
            notes: Vec::new(),
            totals: Default::default(),
        }
    }

    /// Fills `p99_ratio_to_baseline` of every row whose baseline row (same x and condition) exists.
    pub fn compute_ratios(&mut self) {
        let Some(base) = self.baseline.clone() else { return };
        let bases: Vec<Row> = self.rows.iter().filter(|r| r.series == base).cloned().collect();
        for row in &mut self.rows {
            let b = bases.iter().find(|b| b.x == row.x && b.condition == row.condition);
            row.p99_ratio_to_baseline = b.filter(|b| b.p99_ns > 0).map(|b| row.p99_ns as f64 / b.p99_ns as f64);
        }
    }

    pub fn row(&self, series: &str, x: Option<f64>, condition: &str) -> Option<&Row> {
        self.rows.iter().find(|r| r.series == series && r.x == x && r.condition == condition)
    }
}

/// A done-when figure of the issue, computed from the rows.
#[derive(Debug, Clone, Serialize)]
pub struct Check {
    pub name: String,
    pub value: f64,
    /// `<= 1.5` or `>= 300`.
    pub target: String,
    pub pass: bool,
}

/// What the machine was doing, so every figure can be read against it.
#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    pub cpus: usize,
    pub kernel: String,
    /// /proc/loadavg at the start and the end of the run.
    pub loadavg_start: String,
    pub loadavg_end: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub mode: String,
    /// SCHED_FIFO priority of the measuring threads, or null (SCHED_OTHER).
    pub realtime_priority: Option<i32>,
    /// What the OS refused of the real-time request (empty when granted or not asked).
    pub realtime_refused: Vec<String>,
    pub started_utc: String,
    pub wall_s: f64,
    pub machine: Machine,
    pub checks: Vec<Check>,
    pub sections: Vec<Section>,
}

pub fn fmt_ns(ns: u64) -> String {
    if ns >= 1_000_000 {
        format!("{:.2} ms", ns as f64 / 1e6)
    } else if ns >= 1_000 {
        format!("{:.2} µs", ns as f64 / 1e3)
    } else {
        format!("{ns} ns")
    }
}

fn fmt_x(x_name: Option<&str>, x: Option<f64>) -> String {
    match (x_name, x) {
        (Some("bytes"), Some(b)) => fmt_bytes(b),
        (_, Some(x)) => format!("{x}"),
        _ => String::new(),
    }
}

pub fn fmt_bytes(b: f64) -> String {
    if b >= 1e6 {
        format!("{:.1} MB", b / 1e6)
    } else if b >= 1e3 {
        format!("{:.1} kB", b / 1e3)
    } else {
        format!("{b} B")
    }
}

impl Report {
    pub fn markdown(&self) -> String {
        let mut md = String::new();
        let rt = match self.realtime_priority {
            Some(p) => format!(
                "SCHED_FIFO priority {p} for the measuring threads of hand-off, lateness and fan-out (vision, \
                 micro-benchmarks and the live pipeline run as configured)"
            ),
            None => "SCHED_OTHER (no --realtime-priority)".into(),
        };
        let _ = writeln!(
            md,
            "# haptics bench ({} mode)\n\nStarted {}, {:.0} s wall. {} CPUs, kernel {}; load average {} at the start, {} at the end. Scheduling: {rt}.",
            self.mode,
            self.started_utc,
            self.wall_s,
            self.machine.cpus,
            self.machine.kernel,
            self.machine.loadavg_start,
            self.machine.loadavg_end
        );
        for r in &self.realtime_refused {
            let _ = writeln!(md, "\n**Refused:** {r}");
        }
        if !self.checks.is_empty() {
            let _ = writeln!(md, "\n## Checks\n\n| check | value | target | |\n|---|---|---|---|");
            for c in &self.checks {
                let _ = writeln!(
                    md,
                    "| {} | {:.2} | {} | {} |",
                    c.name,
                    c.value,
                    c.target,
                    if c.pass { "pass" } else { "**fail**" }
                );
            }
        }
        for s in &self.sections {
            let _ = writeln!(md, "\n## {}\n\n{}\n", s.title, s.method);
            if s.rows.iter().any(|r| r.x.is_some()) || !s.rows.is_empty() {
                let _ = writeln!(md, "![{}]({}.svg)\n", s.title, s.id);
            }
            let x = s.x_name.as_deref().unwrap_or("");
            let _ = writeln!(md, "| series | {x} | condition | count | p50 | p99 | p99.9 | max | p99 ÷ baseline |");
            let _ = writeln!(md, "|---|---|---|---:|---:|---:|---:|---:|---:|");
            for r in &s.rows {
                let ratio = r.p99_ratio_to_baseline.map(|v| format!("{v:.3}")).unwrap_or_default();
                let _ = writeln!(
                    md,
                    "| {} | {} | {} | {} | {} | {} | {} | {} | {ratio} |",
                    r.series,
                    fmt_x(s.x_name.as_deref(), r.x),
                    r.condition,
                    r.count,
                    fmt_ns(r.p50_ns),
                    fmt_ns(r.p99_ns),
                    fmt_ns(r.p999_ns),
                    fmt_ns(r.max_ns)
                );
            }
            if let Some(b) = &s.baseline {
                let _ = writeln!(md, "\nBaseline: `{b}`, measured in this run.");
            }
            for n in &s.notes {
                let _ = writeln!(md, "\n{n}");
            }
        }
        md
    }

    /// One chart per section: p99 against x (log–log) for swept sections, else p50/p99 bars per row.
    pub fn charts(&self) -> Vec<(String, String)> {
        self.sections
            .iter()
            .filter(|s| !s.rows.is_empty())
            .map(|s| {
                let svg = match &s.x_name {
                    Some(x_name) => {
                        let mut lines: Vec<Line> = Vec::new();
                        for r in s.rows.iter().filter(|r| r.x.is_some()) {
                            let label = if r.condition.is_empty() {
                                format!("{} p99", r.series)
                            } else {
                                format!("{} ({}) p99", r.series, r.condition)
                            };
                            let point = (r.x.unwrap_or(1.0), r.p99_ns as f64 / 1e3);
                            match lines.iter_mut().find(|l| l.label == label) {
                                Some(l) => l.points.push(point),
                                None => lines.push(Line { label, points: vec![point] }),
                            }
                        }
                        Chart { title: s.title.clone(), x_label: x_name.clone(), y_label: "p99 (µs)".into() }
                            .lines_svg(&lines)
                    }
                    None => {
                        let bars: Vec<(String, f64, f64)> = s
                            .rows
                            .iter()
                            .map(|r| {
                                let mut label = if r.condition.is_empty() {
                                    r.series.clone()
                                } else {
                                    format!("{} ({})", r.series, r.condition)
                                };
                                if let Some(x) = r.x {
                                    label.push_str(&format!(" #{}", x + 1.0));
                                }
                                (label, r.p50_ns as f64 / 1e3, r.p99_ns as f64 / 1e3)
                            })
                            .collect();
                        Chart { title: s.title.clone(), x_label: String::new(), y_label: "µs (log)".into() }
                            .bars_svg(&bars)
                    }
                };
                (format!("{}.svg", s.id), svg)
            })
            .collect()
    }

    /// Writes report.json, report.md and one SVG per section into `dir`.
    pub fn write(&self, dir: &Path) -> anyhow::Result<()> {
        use anyhow::Context;
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let write = |name: &str, bytes: &[u8]| {
            let path = dir.join(name);
            std::fs::write(&path, bytes).with_context(|| format!("cannot write {}", path.display()))
        };
        write("report.json", &serde_json::to_vec_pretty(self)?)?;
        write("report.md", self.markdown().as_bytes())?;
        for (name, svg) in self.charts() {
            write(&name, svg.as_bytes())?;
        }
        Ok(())
    }
}
