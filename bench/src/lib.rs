//! `haptics bench` and its parts (`cmd::run` runs them all into one report), plus the shared
//! measurement helpers.
//!
//! The machine is shared and noisy: every benchmark measures its baseline in the same run and
//! reports percentiles and the ratio to that baseline, never a single absolute time.

pub mod cmd;
pub mod display;
pub mod fanout;
pub mod handoff;
pub mod lateness;
pub mod micro;
pub mod pipeline;
pub mod report;
pub mod svg;
pub mod vision;
pub mod zenoh_hop;

use hdrhistogram::Histogram;
use std::time::Instant;

/// A named latency distribution in nanoseconds.
pub struct Series {
    pub name: String,
    pub hist: Histogram<u64>,
}

impl Series {
    pub fn new(name: impl Into<String>) -> Self {
        Self { name: name.into(), hist: Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("valid bounds") }
    }

    pub fn record_ns(&mut self, ns: u64) {
        self.hist.saturating_record(ns.max(1));
    }

    pub fn p(&self, quantile: f64) -> u64 {
        self.hist.value_at_quantile(quantile)
    }
}

/// Times `f` `iterations` times after `warmup` untimed calls; one sample per call.
pub fn time_each(name: &str, warmup: usize, iterations: usize, mut f: impl FnMut()) -> Series {
    for _ in 0..warmup {
        f();
    }
    let mut series = Series::new(name);
    for _ in 0..iterations {
        let start = Instant::now();
        f();
        series.record_ns(start.elapsed().as_nanos() as u64);
    }
    series
}

fn fmt_ns(ns: u64) -> String {
    if ns >= 1_000_000 {
        format!("{:.2} ms", ns as f64 / 1e6)
    } else if ns >= 1_000 {
        format!("{:.2} µs", ns as f64 / 1e3)
    } else {
        format!("{ns} ns")
    }
}

/// Prints count, p50, p90, p99, p99.9, max per series, and each p50 and p99 as a ratio to
/// `baseline` (the name of one of the series) when given.
pub fn print_table(title: &str, rows: &[&Series], baseline: Option<&str>) {
    println!("\n{title}");
    println!(
        "{:<40} {:>9} {:>11} {:>11} {:>11} {:>11} {:>11} {:>10} {:>10}",
        "series", "count", "p50", "p90", "p99", "p99.9", "max", "p50 ratio", "p99 ratio"
    );
    let base = baseline.and_then(|b| rows.iter().find(|r| r.name == b));
    for row in rows {
        let ratio = |q: f64| match base {
            Some(b) => format!("{:.4}", row.p(q) as f64 / b.p(q).max(1) as f64),
            None => "-".into(),
        };
        println!(
            "{:<40} {:>9} {:>11} {:>11} {:>11} {:>11} {:>11} {:>10} {:>10}",
            row.name,
            row.hist.len(),
            fmt_ns(row.p(0.5)),
            fmt_ns(row.p(0.9)),
            fmt_ns(row.p(0.99)),
            fmt_ns(row.p(0.999)),
            fmt_ns(row.hist.max()),
            ratio(0.5),
            ratio(0.99)
        );
    }
    if let Some(b) = baseline {
        println!("(ratios against `{b}`, measured in this run)");
    }
}

/// Holds `/dev/cpu_dma_latency` at the config's `force.cpu_dma_latency_us` (the rig's setting)
/// while a measuring part runs, so the bench measures the machine as the live force loop sees it;
/// returns the hold (released on drop) and a note for the section saying what was held.
pub fn hold_wakeup_latency(
    cpu_dma_latency_us: Option<u32>,
) -> (Option<haptics_runtime::lifecycle::CpuLatencyHold>, String) {
    match cpu_dma_latency_us {
        Some(us) => match haptics_runtime::lifecycle::hold_cpu_dma_latency(us) {
            Ok(hold) => {
                (Some(hold), format!("/dev/cpu_dma_latency held at {us} µs for this part (force.cpu_dma_latency_us)."))
            }
            Err(refused) => (None, format!("{refused}: this part ran with the CPUs' idle states as they are.")),
        },
        None => (
            None,
            "/dev/cpu_dma_latency not held (no force.cpu_dma_latency_us in the config): idle CPUs may halt; \
             cyclictest runs with --laptop so it does not set it either."
                .into(),
        ),
    }
}
