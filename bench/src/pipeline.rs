//! The live pipeline under load: `haptics run` (five processes, the twin, real models), its
//! `summary.json` read back as the e2e stage breakdown. Extra `haptics run` arguments make a
//! second run and a second set of rows (e.g. "with and without --view").

use crate::report::{Check, Row, Section};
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

/// The counters summed over the first condition's runs (`Section::totals`).
pub const TOTALS: [&str; 6] = [
    "force_ticks",
    "late_ticks",
    "kinematics_published",
    "kinematics_late_ticks",
    "frames_skipped",
    "frames_not_produced_in_time",
];
/// `Section::totals` key: seconds of the first condition's runs together.
pub const RUN_SECONDS: &str = "run_seconds";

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
    /// Each condition is run this many times, the conditions alternating (A B A B …), so a
    /// difference between conditions can be read against the spread of one condition's runs
    /// on this shared machine.
    pub repeats: usize,
    /// Where each run's report directory goes.
    pub out_dir: PathBuf,
}

/// One row per run of `force.tick_lateness` (x = the run's index within its condition): what
/// [`lateness_against_noise`] compares.
pub const EACH_RUN_SERIES: &str = "force.tick_lateness, each run";

pub fn run(plan: &Plan, exe: &Path, mut progress: impl FnMut(&str)) -> anyhow::Result<Section> {
    let mut section = Section::new(
        "pipeline",
        "Live pipeline: e2e stage breakdown",
        &format!(
            "`haptics run --config {} --duration {}` (camera, vision with the real models, kinematics, \
             force, display as five processes; vision loads the cores as in use), its summary.json; \
             {} run(s) per condition, the conditions alternating. Condition = extra `haptics run` \
             arguments. Stage rows: each condition's run with the median force.tick_lateness p99. \
             Ratio: p99 ÷ the first condition's p99 of the same stage.",
            plan.config.display(),
            plan.duration_s,
            plan.repeats.max(1)
        ),
    );
    let mut by_condition: Vec<Vec<Summary>> = plan.runs.iter().map(|_| Vec::new()).collect();
    for repeat in 0..plan.repeats.max(1) {
        for (i, (condition, extra)) in plan.runs.iter().enumerate() {
            let dir = plan.out_dir.join(format!("pipeline-run-{i}-{repeat}"));
            let summary = run_once(exe, plan, &dir, i * 100 + repeat, extra)
                .with_context(|| format!("live pipeline ({condition}, run {})", repeat + 1))?;
            let counter = |k: &str| summary.counters.get(k).copied().unwrap_or(0);
            section.notes.push(format!(
                "{condition}, run {}: force ticks {}, late {}, force.tick_lateness p99 {:.3} ms; reports in {}.",
                repeat + 1,
                counter("force_ticks"),
                counter("late_ticks"),
                summary.stages.get("force.tick_lateness").map_or(0.0, |s| s.p99_ns as f64 / 1e6),
                dir.display()
            ));
            if let Some(s) = summary.stages.get("force.tick_lateness").filter(|s| s.count > 0) {
                let mut row = Row::from_summary(EACH_RUN_SERIES, condition, s);
                row.x = Some(repeat as f64);
                section.rows.push(row);
            }
            if i == 0 {
                for key in TOTALS {
                    *section.totals.entry(key.into()).or_default() += counter(key);
                }
                *section.totals.entry(RUN_SECONDS.into()).or_default() += plan.duration_s.round() as u64;
            }
            by_condition[i].push(summary);
            progress(&format!("pipeline {condition}"));
        }
    }
    for ((condition, _), mut summaries) in plan.runs.iter().zip(by_condition) {
        let p99 = |s: &Summary| s.stages.get("force.tick_lateness").map_or(0, |s| s.p99_ns);
        summaries.sort_by_key(p99);
        let Some(median) = summaries.get(summaries.len() / 2) else { continue };
        for stage in STAGES {
            if let Some(s) = median.stages.get(stage).filter(|s| s.count > 0) {
                section.rows.push(Row::from_summary(stage, condition, s));
            }
        }
    }
    let first = plan.runs.first().map(|r| r.0.clone()).unwrap_or_default();
    let firsts: Vec<Row> = section.rows.iter().filter(|r| r.condition == first && r.x.is_none()).cloned().collect();
    for row in section.rows.iter_mut().filter(|r| r.x.is_none()) {
        let base = firsts.iter().find(|b| b.series == row.series).filter(|b| b.p99_ns > 0);
        row.p99_ratio_to_baseline = base.map(|b| row.p99_ns as f64 / b.p99_ns as f64);
    }
    Ok(section)
}

/// The 2-core rig's figures of the first condition (plain `haptics run` with the bench's
/// config): the 1 kHz path's freshness, vision's cost and the frames lost, from the median run's
/// stage rows and the counters summed over all its runs.
pub fn rig_checks(section: &Section) -> Vec<Check> {
    let mut out = Vec::new();
    let Some(first) = section.rows.iter().find(|r| r.x.is_none()).map(|r| r.condition.clone()) else {
        return out;
    };
    let p99_ms = |stage: &str| section.row(stage, None, &first).map(|r| r.p99_ns as f64 / 1e6);
    let total = |key: &str| section.totals.get(key).copied().unwrap_or(0);
    let mut check = |name: String, value: f64, target: &str, pass: bool| {
        out.push(Check { name, value, target: target.into(), pass });
    };
    if let Some(v) = p99_ms("e2e.sample_to_command") {
        check("live e2e.sample_to_command p99, ms (median run)".into(), v, "<= 1.5", v <= 1.5);
    }
    if total("kinematics_published") > 0 {
        let v = 100.0 * total("kinematics_late_ticks") as f64 / total("kinematics_published") as f64;
        check(
            format!("live kinematics late ticks, % of all runs' {}", total("kinematics_published")),
            v,
            "< 0.5",
            v < 0.5,
        );
    }
    if let Some(v) = p99_ms("vision.total") {
        check("live vision.total p99, ms (median run)".into(), v, "<= 12", v <= 12.0);
    }
    if total("force_ticks") > 0 {
        let lost = total("frames_skipped") + total("frames_not_produced_in_time");
        check(
            format!("live frames skipped or not produced in time, {} s of runs", total(RUN_SECONDS)),
            lost as f64,
            "= 0",
            lost == 0,
        );
    }
    if let (Some(e2e), Some(vision), Some(camera)) =
        (p99_ms("e2e.capture_to_force"), p99_ms("vision.total"), p99_ms("camera.produce"))
    {
        let v = e2e - (vision + camera + 1.0);
        check(
            "live e2e.capture_to_force p99 − (vision.total p99 + camera.produce p99 + 1 ms), ms".into(),
            v,
            "<= 0",
            v <= 0.0,
        );
    }
    out
}

/// A second condition's cost on the force loop against the noise of the machine: the median
/// `force.tick_lateness` p99 of its runs ÷ the first condition's, and the band the runs of one
/// condition already spread over (max ÷ min within a condition, the larger of the two).
/// `None` without at least two runs of both.
pub struct LatenessAgainstNoise {
    pub condition: String,
    pub ratio: f64,
    pub noise_band: f64,
}

pub fn lateness_against_noise(section: &Section) -> Vec<LatenessAgainstNoise> {
    let runs_of = |condition: &str| -> Vec<f64> {
        let mut v: Vec<f64> = section
            .rows
            .iter()
            .filter(|r| r.series == EACH_RUN_SERIES && r.condition == condition)
            .map(|r| r.p99_ns.max(1) as f64)
            .collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let mut conditions: Vec<&str> = Vec::new();
    for r in section.rows.iter().filter(|r| r.series == EACH_RUN_SERIES) {
        if !conditions.contains(&r.condition.as_str()) {
            conditions.push(&r.condition);
        }
    }
    let Some((first, rest)) = conditions.split_first() else { return Vec::new() };
    let base = runs_of(first);
    let median =
        |v: &[f64]| if v.len() % 2 == 1 { v[v.len() / 2] } else { (v[v.len() / 2 - 1] + v[v.len() / 2]) / 2.0 };
    let band = |v: &[f64]| v[v.len() - 1] / v[0];
    rest.iter()
        .filter_map(|c| {
            let other = runs_of(c);
            (base.len() >= 2 && other.len() >= 2).then(|| LatenessAgainstNoise {
                condition: (*c).to_owned(),
                ratio: median(&other) / median(&base),
                noise_band: band(&base).max(band(&other)),
            })
        })
        .collect()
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

#[cfg(test)]
mod tests {
    use super::*;

    fn each_run(condition: &str, p99_ms: &[f64]) -> Vec<Row> {
        let summary =
            |p99_ns| StageSummary { count: 1000, p50_ns: 1, p90_ns: 1, p99_ns, p999_ns: p99_ns, max_ns: p99_ns };
        p99_ms
            .iter()
            .enumerate()
            .map(|(i, ms)| {
                let mut row = Row::from_summary(EACH_RUN_SERIES, condition, &summary((ms * 1e6) as u64));
                row.x = Some(i as f64);
                row
            })
            .collect()
    }

    #[test]
    fn a_condition_is_compared_by_medians_against_the_larger_spread_of_runs() {
        let mut s = Section::new("pipeline", "t", "m");
        s.rows.extend(each_run("plain", &[3.0, 2.0, 4.0]));
        s.rows.extend(each_run("--view", &[3.3, 3.0, 9.0]));
        let c = &lateness_against_noise(&s)[0];
        assert_eq!(c.condition, "--view");
        assert!((c.ratio - 3.3 / 3.0).abs() < 1e-9, "{}", c.ratio);
        assert!((c.noise_band - 3.0).abs() < 1e-9, "{}", c.noise_band);
        // One run of a condition gives no spread to compare with.
        let mut one = Section::new("pipeline", "t", "m");
        one.rows.extend(each_run("plain", &[3.0]));
        one.rows.extend(each_run("--view", &[3.0]));
        assert!(lateness_against_noise(&one).is_empty());
    }

    #[test]
    fn the_rig_checks_read_the_first_conditions_median_rows_and_totals() {
        let stage = |name: &str, condition: &str, p99_ms: f64| {
            let ns = (p99_ms * 1e6) as u64;
            Row::from_summary(
                name,
                condition,
                &StageSummary { count: 100, p50_ns: 1, p90_ns: 1, p99_ns: ns, p999_ns: ns, max_ns: ns },
            )
        };
        let mut s = Section::new("pipeline", "t", "m");
        s.rows.extend(each_run("plain", &[0.1, 0.2]));
        for (condition, scale) in [("plain", 1.0), ("--view", 10.0)] {
            s.rows.push(stage("e2e.sample_to_command", condition, 0.4 * scale));
            s.rows.push(stage("vision.total", condition, 6.0 * scale));
            s.rows.push(stage("camera.produce", condition, 4.0 * scale));
            s.rows.push(stage("e2e.capture_to_force", condition, 12.0 * scale));
        }
        for (k, v) in [
            ("force_ticks", 60_000),
            ("kinematics_published", 60_000),
            ("kinematics_late_ticks", 360),
            ("frames_skipped", 1),
        ] {
            s.totals.insert(k.into(), v);
        }
        s.totals.insert(RUN_SECONDS.into(), 60);
        let checks = rig_checks(&s);
        let get =
            |prefix: &str| checks.iter().find(|c| c.name.starts_with(prefix)).unwrap_or_else(|| panic!("{prefix}"));
        assert!(get("live e2e.sample_to_command").pass && (get("live e2e.sample_to_command").value - 0.4).abs() < 1e-9);
        let late = get("live kinematics late ticks");
        assert!((late.value - 0.6).abs() < 1e-9 && !late.pass, "{late:?}");
        assert!(get("live vision.total").pass);
        let lost = get("live frames skipped");
        assert!(lost.value == 1.0 && !lost.pass && lost.name.contains("60 s"), "{lost:?}");
        // 12 − (6 + 4 + 1) = 1 ms over the bound.
        let bound = get("live e2e.capture_to_force");
        assert!((bound.value - 1.0).abs() < 1e-9 && !bound.pass, "{bound:?}");
    }
}
