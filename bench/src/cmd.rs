//! `haptics bench`: every part in one run, side by side, written as a report directory
//! (report.json, report.md, one SVG per section).

use crate::report::{Check, Machine, Report, Section};
use crate::{display, fanout, handoff, lateness, micro, pipeline, vision, zenoh_hop};
use anyhow::Context;
use haptics_runtime::clock::{realtime_unix_ns, utc_date_string};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// `haptics bench` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// Report directory (created; report.json, report.md and the SVG plots are overwritten).
    #[arg(long, default_value = "bench-report")]
    pub out: PathBuf,
    /// Fewer messages and shorter loops: under a minute instead of under five.
    #[arg(long, conflicts_with = "smoke")]
    pub quick: bool,
    /// Test mode: a few messages per part, two sizes, one rate, so a test can check the report's
    /// structure in seconds. Its figures mean nothing.
    #[arg(long)]
    pub smoke: bool,
    /// Run the measuring threads (and hand-off subscriber) at SCHED_FIFO (default priority 80).
    #[arg(long, num_args = 0..=1, default_missing_value = "80", value_parser = clap::value_parser!(i32).range(1..=99))]
    pub realtime_priority: Option<i32>,
    /// Config for the live pipeline and the vision models (default: config/default.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// An extra `haptics run` argument for a second live-pipeline run (repeat for several), e.g.
    /// `--run-arg=--view`: its stages become rows next to the plain run's.
    #[arg(long = "run-arg", allow_hyphen_values = true)]
    pub run_args: Vec<String>,
    /// Run only these parts (repeat for several): handoff, lateness, fanout, display, pipeline,
    /// vision, micro. Default: all. The checks of parts not run are left out.
    #[arg(long = "part", value_parser = clap::builder::PossibleValuesParser::new(PARTS))]
    pub parts: Vec<String>,
    /// Internal: the subscriber / load process of a part (started by `haptics bench` itself).
    #[arg(long, hide = true)]
    pub worker: Option<String>,
}

/// The parts, in the order they run.
pub const PARTS: [&str; 8] = ["handoff", "lateness", "fanout", "display", "pipeline", "vision", "zenoh", "micro"];

struct Mode {
    name: &'static str,
    sizes: Vec<usize>,
    handoff_messages: usize,
    handoff_budget_s: f64,
    rates_hz: Vec<u64>,
    lateness_s: f64,
    /// Per loop at the checked rate (1 kHz).
    lateness_checked_s: f64,
    fanout_counts: Vec<usize>,
    fanout_s: f64,
    display_commands: u64,
    pipeline_s: f64,
    pipeline_repeats: usize,
    vision_frames: usize,
    micro: micro::Counts,
    zenoh: zenoh_hop::Plan,
}

impl Mode {
    fn of(args: &BenchArgs) -> Self {
        if args.smoke {
            Self {
                name: "smoke (test mode)",
                sizes: vec![64, haptics_runtime::contract::STEREO_FRAME_BYTES],
                handoff_messages: 20,
                handoff_budget_s: 0.5,
                rates_hz: vec![1000],
                lateness_s: 0.2,
                lateness_checked_s: 0.2,
                fanout_counts: vec![1, 2],
                fanout_s: 0.2,
                display_commands: 50,
                pipeline_s: 2.0,
                pipeline_repeats: 1,
                vision_frames: 4,
                micro: micro::Counts { per_sample: 2_000, per_frame: 3 },
                zenoh: zenoh_hop::Plan { states: 50, frames: 3 },
            }
        } else if args.quick {
            Self {
                name: "quick",
                sizes: handoff::SIZES.to_vec(),
                handoff_messages: 300,
                handoff_budget_s: 1.5,
                rates_hz: vec![1000, 2000, 4000],
                lateness_s: 0.7,
                lateness_checked_s: 2.0,
                fanout_counts: fanout::COUNTS.to_vec(),
                fanout_s: 0.6,
                display_commands: 1000,
                pipeline_s: 5.0,
                pipeline_repeats: 2,
                vision_frames: 25,
                micro: micro::Counts { per_sample: 20_000, per_frame: 20 },
                zenoh: zenoh_hop::Plan { states: 1_000, frames: 30 },
            }
        } else {
            Self {
                name: "default",
                sizes: handoff::SIZES.to_vec(),
                handoff_messages: 2_000,
                handoff_budget_s: 6.0,
                rates_hz: vec![1000, 2000, 4000],
                lateness_s: 4.0,
                lateness_checked_s: 12.0,
                fanout_counts: fanout::COUNTS.to_vec(),
                fanout_s: 3.0,
                display_commands: 5000,
                pipeline_s: 20.0,
                pipeline_repeats: 3,
                vision_frames: 150,
                micro: micro::Counts { per_sample: 100_000, per_frame: 100 },
                zenoh: zenoh_hop::Plan { states: 5_000, frames: 150 },
            }
        }
    }
}

fn read_trimmed(path: &str) -> String {
    std::fs::read_to_string(path).map(|s| s.trim().to_owned()).unwrap_or_else(|_| "unknown".into())
}

fn default_config() -> PathBuf {
    let local = PathBuf::from("config/default.toml");
    if local.is_file() {
        return local;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/default.toml")
}

/// Runs `haptics bench`; `exe` is the `haptics` binary (the parts re-execute it as workers).
pub fn run(args: &BenchArgs, exe: &Path) -> anyhow::Result<i32> {
    if let Some(spec) = &args.worker {
        return worker(spec, args.realtime_priority).map(|()| 0);
    }
    let mode = Mode::of(args);
    let started = Instant::now();
    let config = args.config.clone().unwrap_or_else(default_config);
    let vision_config = vision::vision_config(&config);
    let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let runs: Vec<(String, Vec<String>)> = std::iter::once(("plain".to_owned(), Vec::new()))
        .chain((!args.run_args.is_empty()).then(|| (args.run_args.join(" "), args.run_args.clone())))
        .collect();
    let want = |part: &str| args.parts.is_empty() || args.parts.iter().any(|p| p == part);
    let loads = if vision_config.is_ok() { 2 } else { 1 };
    let steps = [
        ("handoff", mode.sizes.len()),
        ("lateness", mode.rates_hz.len() * loads),
        ("fanout", 2 * mode.fanout_counts.len()),
        ("display", 1),
        ("pipeline", runs.len() * mode.pipeline_repeats),
        ("vision", if vision_config.is_ok() { vision::STEPS } else { 0 }),
        ("zenoh", zenoh_hop::STEPS),
        ("micro", 3),
    ]
    .iter()
    .filter(|(part, _)| want(part))
    .map(|(_, n)| n)
    .sum::<usize>();
    let bar = indicatif::ProgressBar::new(steps as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let tick = |what: &str| {
        bar.inc(1);
        bar.set_message(what.to_owned());
    };
    let mut report = Report {
        mode: mode.name.into(),
        realtime_priority: args.realtime_priority,
        realtime_refused: Vec::new(),
        started_utc: utc_date_string(realtime_unix_ns()),
        wall_s: 0.0,
        machine: Machine {
            cpus,
            kernel: read_trimmed("/proc/sys/kernel/osrelease"),
            loadavg_start: read_trimmed("/proc/loadavg"),
            loadavg_end: String::new(),
        },
        checks: Vec::new(),
        sections: Vec::new(),
    };
    let prio = args.realtime_priority;
    // The rig's idle-state limit, held by each measuring part (hand-off, lateness, fan-out) as
    // force-synthesis holds it in a live run.
    let cpu_dma_latency_us =
        haptics_runtime::config::Config::load(&config).ok().and_then(|c| c.force.cpu_dma_latency_us);

    if want("handoff") {
        bar.set_message("hand-off");
        let handoff_plan = handoff::Plan {
            sizes: mode.sizes.clone(),
            messages: mode.handoff_messages,
            warmup: (mode.handoff_messages / 20).clamp(3, 20),
            budget: Duration::from_secs_f64(mode.handoff_budget_s * mode.sizes.len() as f64),
            realtime_priority: prio,
            // Producer on the first core, subscriber on the last: neither waits for the other's core.
            subscriber_cpu: prio.map(|_| cpus - 1),
        };
        let exe_owned = exe.to_owned();
        let (_wakeup_latency, note) = crate::hold_wakeup_latency(cpu_dma_latency_us);
        let (mut handoff, refused) = lateness::on_measuring_thread(prio.map(|_| 0), prio, move || {
            handoff::run(&handoff_plan, &exe_owned, |_| {})
        })?;
        handoff.notes.push(note);
        for _ in &mode.sizes {
            tick("hand-off");
        }
        report.realtime_refused.extend(refused);
        report.sections.push(handoff);
    }

    if want("lateness") {
        bar.set_message("lateness");
        let lateness_plan = lateness::Plan {
            rates_hz: mode.rates_hz.clone(),
            duration: Duration::from_secs_f64(mode.lateness_s),
            checked_duration: Duration::from_secs_f64(mode.lateness_checked_s),
            cpu: cpus - 1,
            realtime_priority: prio,
            vision_config: vision_config.as_ref().ok().map(|_| config.clone()),
            cpu_dma_latency_us,
        };
        let (late, refused) = lateness::run(&lateness_plan, exe, tick)?;
        report.realtime_refused.extend(refused);
        report.sections.push(late);
    }

    if want("fanout") {
        let fanout_plan = fanout::Plan {
            counts: mode.fanout_counts.clone(),
            duration: Duration::from_secs_f64(mode.fanout_s),
            realtime_priority: prio,
        };
        let (_wakeup_latency, note) = crate::hold_wakeup_latency(cpu_dma_latency_us);
        let mut fanout = fanout::run(&fanout_plan, exe, tick)?;
        fanout.notes.push(note);
        report.sections.push(fanout);
    }

    if want("display") {
        bar.set_message("display-output");
        let plan = display::Plan { commands: mode.display_commands, warmup: (mode.display_commands / 25).max(10) };
        let bin_dir = exe.parent().context("the haptics executable's directory")?;
        report.sections.push(display::run(&plan, bin_dir)?);
        tick("display-output");
    }

    if want("pipeline") {
        let pipeline_plan = pipeline::Plan {
            config: config.clone(),
            duration_s: mode.pipeline_s,
            runs,
            repeats: mode.pipeline_repeats,
            out_dir: args.out.clone(),
        };
        report.sections.push(pipeline::run(&pipeline_plan, exe, tick)?);
    }

    if want("vision") {
        match &vision_config {
            Ok(v) => {
                bar.set_message("vision: rendering twin frames");
                let frames = vision::render_frames(if args.smoke { 4 } else { 30 })?;
                let effnet = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/onnx/contact_efficientnet_b3.onnx");
                let budget = Duration::from_secs_f64(mode.lateness_s * 3.0);
                report.sections.push(vision::run(v, Some(&effnet), &frames, mode.vision_frames, budget, tick)?);
            }
            Err(e) => {
                let mut s = Section::new("vision", "Vision per stereo frame", "Not measured.");
                s.notes.push(format!("skipped: {e:#}"));
                report.sections.push(s);
            }
        }
    }
    if want("zenoh") {
        bar.set_message("zenoh hop");
        report.sections.push(zenoh_hop::run(&mode.zenoh, tick)?);
    }
    if want("micro") {
        report.sections.push(micro::kinematics(mode.micro));
        tick("kinematics");
        report.sections.push(micro::estimator(mode.micro)?);
        tick("estimator");
        report.sections.push(micro::twin(mode.micro)?);
        tick("twin");
    }
    bar.finish_and_clear();

    report.checks = checks(&report.sections);
    report.realtime_refused.sort();
    report.realtime_refused.dedup();
    report.machine.loadavg_end = read_trimmed("/proc/loadavg");
    report.wall_s = started.elapsed().as_secs_f64();
    report.write(&args.out)?;
    println!("haptics bench ({}): {:.0} s; report in {}", report.mode, report.wall_s, args.out.display());
    for c in &report.checks {
        println!("  {:<62} {:>10.2}  target {:<7} {}", c.name, c.value, c.target, if c.pass { "pass" } else { "FAIL" });
    }
    for r in &report.realtime_refused {
        println!("  refused: {r}");
    }
    Ok(0)
}

/// The done-when figures that this report can compute.
pub fn checks(sections: &[Section]) -> Vec<Check> {
    let mut out = Vec::new();
    let find = |id: &str| sections.iter().find(|s| s.id == id);
    if let Some(h) = find("handoff") {
        let runtime: Vec<u64> =
            h.rows.iter().filter(|r| r.series == handoff::TRANSPORTS[0]).map(|r| r.p99_ns).collect();
        if runtime.len() >= 2 {
            let (lo, hi) = (runtime.iter().min().copied().unwrap_or(1), runtime.iter().max().copied().unwrap_or(0));
            let value = hi as f64 / lo.max(1) as f64;
            out.push(Check {
                name: "hand-off p99, largest ÷ smallest over all sizes (runtime)".into(),
                value,
                target: "<= 1.5".into(),
                pass: value <= 1.5,
            });
        }
        let x = Some(haptics_runtime::contract::STEREO_FRAME_BYTES as f64);
        if let (Some(rt), Some(sock)) = (h.row(handoff::TRANSPORTS[0], x, ""), h.row(handoff::BASELINE, x, "")) {
            let value = sock.p99_ns as f64 / rt.p99_ns.max(1) as f64;
            out.push(Check {
                name: "hand-off p99 at 3.1 MB, socket copy ÷ runtime".into(),
                value,
                target: ">= 300".into(),
                pass: value >= 300.0,
            });
        }
    }
    if let Some(p) = find("pipeline") {
        out.extend(pipeline::rig_checks(p));
        for c in pipeline::lateness_against_noise(p) {
            let within = c.ratio <= c.noise_band && c.ratio >= 1.0 / c.noise_band;
            out.push(Check {
                name: format!("live force.tick_lateness p99, `{}` ÷ plain (median of alternating runs)", c.condition),
                value: c.ratio,
                target: format!("within ×{:.2}", c.noise_band),
                pass: within,
            });
        }
    }
    if let Some(l) = find("lateness") {
        for load in [lateness::IDLE, lateness::VISION_LOAD] {
            let x = Some(1000.0);
            // Both loops spin to the deadline, so on-time ticks read tens of ns late, and a p99 of
            // a few µs is an interrupt during the spin: below 1 % of the period (10 µs) a p99
            // counts as on time, and a ratio of two such values is noise, not cost.
            let floored = |series: &str| l.row(series, x, load).map(|r| r.p99_ns.max(10_000) as f64);
            if let (Some(force), Some(bare)) = (floored(lateness::FORCE_LOOP), floored(lateness::BARE_LOOP)) {
                let r = force / bare;
                out.push(Check {
                    name: format!("force-loop lateness p99 ÷ bare loop p99 (each at least 10 µs), 1 kHz, {load}"),
                    value: r,
                    target: "<= 2".into(),
                    pass: r <= 2.0,
                });
            }
        }
    }
    out
}

fn worker(spec: &str, realtime_priority: Option<i32>) -> anyhow::Result<()> {
    let (kind, rest) = spec.split_once(':').with_context(|| format!("--worker `{spec}`"))?;
    match kind {
        "handoff" => handoff::worker(rest, realtime_priority),
        "fanout" => fanout::worker(rest),
        "vision-load" => {
            let (seconds, config) = rest.split_once(':').with_context(|| format!("--worker `{spec}`"))?;
            vision::load_worker(Path::new(config), seconds.parse().context("vision-load seconds")?)
        }
        other => anyhow::bail!("--worker: unknown part `{other}`"),
    }
}
