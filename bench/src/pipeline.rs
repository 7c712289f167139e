//! The live pipeline under load: `haptics run` (five processes, the twin, real models), its
//! `summary.json` read back as the e2e stage breakdown. Extra `haptics run` arguments make a
//! second run and a second set of rows (e.g. "with and without --view").

use crate::report::{Row, Section};
use anyhow::{Context, bail};
use haptics_runtime::latency::StageSummary;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The stages shown, in pipeline order (every other stage stays in the run's own summary.json).
pub const STAGES: [&str; 12] = [
    "camera.produce",
    "transport.frame",
    "vision.total",
    "transport.estimate",
    "kinematics.compute",
    "transport.kinematics",
    "force.tick_lateness",
    "force.tick_compute",
    "e2e.sample_to_command",
    "e2e.capture_to_force",
    "display.command_to_send.udp",
    "display.wake_lateness",
];

#[derive(Deserialize)]
struct Summary {
    stages: BTreeMap<String, StageSummary>,
    counters: BTreeMap<String, u64>,
}

pub struct Plan {
    pub config: PathBuf,
    pub duration_s: f64,
    /// One pipeline run per entry: a condition label and the extra `haptics run` arguments.
    pub runs: Vec<(String, Vec<String>)>,
    /// Where each run's report directory goes.
    pub out_dir: PathBuf,
}

pub fn run(plan: &Plan, exe: &Path, mut progress: impl FnMut(&str)) -> anyhow::Result<Section> {
    let mut section = Section::new(
        "pipeline",
        "Live pipeline: e2e stage breakdown",
        &format!(
            "`haptics run --config {} --duration {}` (camera, vision with the real models, kinematics, \
             force, display as five processes; vision loads the cores as in use), its summary.json. \
             Condition = extra `haptics run` arguments. Ratio: p99 ÷ the first run's p99 of the same stage.",
            plan.config.display(),
            plan.duration_s
        ),
    );
    for (i, (condition, extra)) in plan.runs.iter().enumerate() {
        let dir = plan.out_dir.join(format!("pipeline-run-{i}"));
        let summary = run_once(exe, plan, &dir, i, extra).with_context(|| format!("live pipeline ({condition})"))?;
        for stage in STAGES {
            if let Some(s) = summary.stages.get(stage).filter(|s| s.count > 0) {
                section.rows.push(Row::from_summary(stage, condition, s));
            }
        }
        let counter = |k: &str| summary.counters.get(k).copied().unwrap_or(0);
        section.notes.push(format!(
            "{condition}: force ticks {}, late {}; reports in {}.",
            counter("force_ticks"),
            counter("late_ticks"),
            dir.display()
        ));
        progress(&format!("pipeline {condition}"));
    }
    let first = plan.runs.first().map(|r| r.0.clone()).unwrap_or_default();
    let firsts: Vec<Row> = section.rows.iter().filter(|r| r.condition == first).cloned().collect();
    for row in &mut section.rows {
        let base = firsts.iter().find(|b| b.series == row.series).filter(|b| b.p99_ns > 0);
        row.p99_ratio_to_baseline = base.map(|b| row.p99_ns as f64 / b.p99_ns as f64);
    }
    Ok(section)
}

fn run_once(exe: &Path, plan: &Plan, dir: &Path, index: usize, extra: &[String]) -> anyhow::Result<Summary> {
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir).with_context(|| format!("create {}", dir.display()))?;
    let log_path = dir.join("haptics-run.log");
    let log = std::fs::File::create(&log_path).with_context(|| format!("create {}", log_path.display()))?;
    let mut child = Command::new(exe)
        .arg("run")
        .arg("--config")
        .arg(&plan.config)
        .arg("--duration")
        .arg(plan.duration_s.to_string())
        .arg("--report")
        .arg(dir)
        .arg("--instance")
        .arg(format!("bp{}-{index}", std::process::id()))
        .args(extra)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .context("start `haptics run`")?;
    // Start-up (model loading) and the stop fade on top of the run itself.
    let deadline = Instant::now() + Duration::from_secs_f64(plan.duration_s + 60.0);
    let status = loop {
        if let Some(status) = child.try_wait()? {
            break status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            bail!("`haptics run` did not finish within {:.0} s; log: {}", plan.duration_s + 60.0, log_path.display());
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    if !status.success() {
        bail!("`haptics run` failed ({status}); log: {}", log_path.display());
    }
    let path = dir.join("summary.json");
    let bytes = std::fs::read(&path).with_context(|| format!("read {}", path.display()))?;
    serde_json::from_slice(&bytes).with_context(|| format!("{} does not parse", path.display()))
}
