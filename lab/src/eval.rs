//! `haptics eval`: the paper's evaluation (Tables 3 and 4) on the digital twin's test
//! demonstrations.
//!
//! Per test demonstration: the twin's [`Simulation`] runs faster than real time; every 1 kHz
//! sample is turned into what the kinematics service publishes (`Psm::fill_state`: p, p_des,
//! F_PSM) plus the sensor's ground truth; frames at 30 Hz ([`frame_time_ns`]) carry a contact
//! probability and a normalised position. The recording then goes through
//! - the paper's protocol ([`evaluate_offline`], per-demonstration least-squares fits), and
//! - the live causal path ([`replay_online`], the same `Estimator` the 1 kHz loop runs, frames
//!   delivered `--vision-latency-ms` after capture).
//!
//! Contact modes:
//! - `vision` (default, the live condition): see below; every frame by default
//!   (`--frame-stride 1`), each delivered after its own measured render + inference time unless
//!   `--vision-latency-ms` fixes one or `--vision-latency-from DIR` takes the live pipeline's
//!   median capture → force latency from a `haptics run --report DIR` (`eval/latency.rs`). The same demonstrations are also scored with ground-truth
//!   contact (cheap: no rendering), printed next to the vision tables.
//! - `ground-truth` (the benchmark mode): a frame's contact probability is 1/0 from the
//!   sensor (‖F‖ > 0.2 N) at capture time, and its normalised position is the true tip position
//!   min–max normalised per demonstration (paper Eq. 4): an oracle, not a learned estimate. So
//!   C_V contact equals C_FS contact sampled at 30 Hz.
//! - `vision`: at every `--frame-stride`-th 30 Hz frame the twin's renderer draws the stereo frame
//!   and the live service's vision pipeline ([`haptics_runtime::vision::Pipeline`], ONNX models
//!   and parameters from `[vision]` of `--config`, default `config/default.toml`) gives the contact
//!   probability and the normalised position (FullVision's p̂). Frames in between are not
//!   recorded, so both protocols hold the last estimate (as the live force loop holds the newest
//!   estimate). Invalid (low-confidence) contact is delivered as probability 0 ("no contact");
//!   an invalid position is not delivered. Also prints the paper's Table 1 (contact) and Table 2
//!   (position) on the evaluated frames.
//!
//! Also reported: the causal contact onset error against the twin's true onset (`eval/onset.rs`),
//! and per demonstration the worst online/offline ratio and commanded-force/sensor-peak ratio.
//!
//! Output: the tables on stdout, a progress bar on stderr, and with `--report DIR`: `eval.json`,
//! the tables as `tables.json` and the figures' data as `figures.json` (force over time per
//! method, stiffness fits), drawn by `haptics report view DIR`.

mod figures;
mod latency;
mod onset;
mod tables;
mod vision;

use crate::metrics::{
    ForceNrmse, MeanStd, force_nrmse, normalise_min_max, percentile, summarise_nrmse, summarise_stiffness,
};
use crate::offline::{
    DemoRecording, DemoSeries, FrameRecord, displacement_since_onset, evaluate_offline, replay_online,
};
use crate::twin::labels::frame_time_ns;
use crate::twin::mechanics::{STEP_NS, Simulation};
use crate::twin::scenario::{DemoKind, DemoSpec, Scenario};
use crate::twin::scene::TissueLook;
use anyhow::Context;
use haptics_runtime::config::DemoSplit;
use haptics_runtime::contract::KinematicState;
use haptics_runtime::estimation::contact::{norm3, sensor_in_contact};
use haptics_runtime::estimation::stiffness::{DIRECTIONS, DirectionalFit};
use haptics_runtime::estimation::{EstimatorParams, Method};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

/// Vision latency of the ground-truth contact mode, where no frame is rendered or inferred so
/// there is nothing to measure: an assumed budget of one 30 Hz frame period (33 ms) plus
/// transport. With `--contact vision` each frame's own measured latency is used instead.
pub const DEFAULT_VISION_LATENCY_MS: f64 = 35.0;
/// The classifier threshold of the paper's protocol.
pub const CONTACT_THRESHOLD: f64 = 0.5;
/// Default `--frame-stride`: every frame, as live.
pub const DEFAULT_FRAME_STRIDE: u32 = 1;
/// Samples kept per plotted point (1 kHz → 100 Hz in the figures).
const PLOT_STRIDE: usize = 10;

/// Where the frame contact probability and position come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ContactMode {
    /// Sensor ground truth (‖F‖ > 0.2 N) at capture time and the oracle position (benchmark mode).
    GroundTruth,
    /// Rendered twin frames through the ONNX vision pipeline (`[vision]` of `--config`).
    Vision,
}

impl ContactMode {
    fn name(self) -> &'static str {
        match self {
            ContactMode::GroundTruth => "ground-truth",
            ContactMode::Vision => "vision",
        }
    }
}

/// Which demonstrations `haptics eval` evaluates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EvalSplit {
    Test,
    Train,
    Validation,
    /// Training and validation: what calibration may use (`vision_frames.csv` in `--report`).
    TrainValidation,
}

/// `haptics eval` options.
#[derive(Debug, Clone, clap::Args)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["suite", "scenario"])))]
pub struct EvalArgs {
    /// A shipped suite: silicone or realistic.
    #[arg(long)]
    pub suite: Option<String>,
    /// A scenario TOML file (config/suites/README.md).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Contact source of the frames (vision: the live condition).
    #[arg(long, value_enum, default_value = "vision")]
    pub contact: ContactMode,
    /// Write eval.json, tables.json and figures.json (the figures' data; `haptics report view`
    /// draws them) into this directory.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Fixed capture → estimate latency of the vision stream in the causal replay (default:
    /// each frame's measured render + inference time with `--contact vision`, 35 ms with
    /// ground-truth contact).
    #[arg(long, conflicts_with = "vision_latency_from")]
    pub vision_latency_ms: Option<f64>,
    /// Deliver every frame after the live pipeline's measured latency: the median of
    /// `e2e.capture_to_force` in `DIR/summary.json` of a `haptics run --report DIR`.
    #[arg(long, value_name = "DIR")]
    pub vision_latency_from: Option<PathBuf>,
    /// The demonstrations to evaluate (the paper's tables are on test).
    #[arg(long, value_enum, default_value = "test")]
    pub split: EvalSplit,
    /// Evaluate only the first N demonstrations of the split.
    #[arg(long, conflicts_with = "demo_ids")]
    pub demos: Option<usize>,
    /// Evaluate only these demonstrations of the split (comma-separated ids, as `eval.json`'s
    /// `demos[].id`), and keep every one's series for the figures.
    #[arg(long, value_delimiter = ',')]
    pub demo_ids: Option<Vec<u32>>,
    /// Take the live estimator's parameters from this runtime config's `[force.estimator]`
    /// (default: the built-in defaults with the stiffness prior of the scenario's tissue), and
    /// with `--contact vision` the models and parameters of its `[vision]` (default: the
    /// repository's config/default.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// With `--contact vision`: render and run the vision models on every Nth 30 Hz frame only
    /// (3 → 10 Hz, a fast option); the force tables hold the last estimate in between. Rendering
    /// + inference cost about 20 ms a frame, so 3 cuts the wall time about threefold.
    #[arg(long, default_value_t = DEFAULT_FRAME_STRIDE, value_parser = clap::value_parser!(u32).range(1..=30))]
    pub frame_stride: u32,
    /// Worker threads, 1 … 1024 (default: available cores, at most the number of demonstrations).
    #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=1024))]
    pub jobs: Option<usize>,
}

/// Runs one demonstration through the twin. Samples are the simulation's steps 1..=duration (as
/// the kinematics service sees them); F_PSM, p and p_des come from `Psm::fill_state` exactly as
/// the kinematics service computes them. A frame captured at `t` shows the first sample at or
/// after `t` (the twin camera's convention, `Simulation::advance_to`).
///
/// With a vision worker, every `stride`-th frame is rendered from the simulation's state at that
/// sample and run through the vision pipeline (one progress tick each); only those frames are
/// recorded. Without one, every frame carries the ground truth and the oracle position.
fn record(
    scenario: &Scenario,
    demo: &DemoSpec,
    mut vision: Option<&mut vision::VisionWorker>,
    stride: usize,
    fixed_latency: bool,
    progress: &indicatif::ProgressBar,
) -> anyhow::Result<Recorded> {
    let mut sim = Simulation::new(scenario, &[demo.id])?;
    let n = (demo.duration_ns / STEP_NS) as usize;
    let mut r = DemoSeries::with_capacity(n);
    let mut true_contact = Vec::with_capacity(n);
    let mut all_frames: Vec<(u64, usize)> = Vec::new();
    let mut state = KinematicState::default();
    // (capture time, sample index, vision output) of every recorded frame.
    let mut frames: Vec<(u64, usize, Option<vision::FrameVision>)> = Vec::new();
    let mut timing = vision::Timing::default();
    let mut next_frame = 0usize;
    for i in 0..n {
        let s = *sim.step();
        sim.psm().fill_state(&s.q, &s.q_des, &s.effort, &mut state);
        r.sample_ns.push(s.demo_t_ns);
        r.tip_pos_m.push(state.tip_pos_m);
        r.desired_pos_m.push(state.desired_pos_m);
        r.f_psm_n.push(state.f_psm_n);
        r.sensor_force_n.push(s.sensor_force_n);
        true_contact.push(s.in_contact);
        // This sample is the first at or after every capture time not yet passed.
        while frame_time_ns(next_frame) <= s.demo_t_ns {
            let capture_ns = frame_time_ns(next_frame);
            all_frames.push((capture_ns, i));
            match vision.as_deref_mut() {
                None => frames.push((capture_ns, i, None)),
                Some(worker) if next_frame.is_multiple_of(stride) => {
                    let out = worker
                        .process(scenario, &sim, capture_ns, &mut timing)
                        .with_context(|| format!("demonstration {}: frame {next_frame}", demo.id))?;
                    frames.push((capture_ns, i, Some(out)));
                    progress.inc(1);
                }
                Some(_) => {}
            }
            next_frame += 1;
        }
    }
    anyhow::ensure!(n > 0, "demonstration {} has no samples", demo.id);
    // True normalised position (paper Eq. 4, per demonstration): the oracle, and the reference
    // of Table 2.
    let p_hat = normalise_min_max(&r.tip_pos_m);
    let seen_viewpoint = scenario.spec().split.seen_viewpoints.contains(&demo.viewpoint);
    let mut dv = vision.is_some().then(|| vision::DemoVision { timing, seen_viewpoint, ..Default::default() });
    let truth_frame = |capture_ns: u64, i: usize| FrameRecord {
        capture_ns,
        contact_probability: Some(if sensor_in_contact(&r.sensor_force_n[i]) { 1.0 } else { 0.0 }),
        normalised_position: Some(p_hat[i]),
        latency_ns: None,
    };
    let ground_truth_frames: Vec<FrameRecord> = all_frames.iter().map(|&(t, i)| truth_frame(t, i)).collect();
    let mut latencies_ms = Vec::new();
    for (capture_ns, i, out) in frames {
        let truth = sensor_in_contact(&r.sensor_force_n[i]);
        let frame = match (out, dv.as_mut()) {
            (Some(out), Some(dv)) => {
                dv.push_frame(capture_ns, &out, truth, p_hat[i], r.tip_pos_m[i]);
                latencies_ms.push(out.latency_ns as f64 * 1e-6);
                FrameRecord {
                    capture_ns,
                    contact_probability: out.contact,
                    normalised_position: out.position,
                    latency_ns: (!fixed_latency).then_some(out.latency_ns),
                }
            }
            _ => truth_frame(capture_ns, i),
        };
        r.frames.push(frame);
    }
    Ok(Recorded { series: r, vision: dv, true_contact, ground_truth_frames, latencies_ms })
}

/// One demonstration as recorded for the evaluation.
struct Recorded {
    /// Samples and the frames of the contact mode.
    series: DemoSeries,
    vision: Option<vision::DemoVision>,
    /// The twin's geometric contact per sample (the onset reference).
    true_contact: Vec<bool>,
    /// Every 30 Hz frame with ground-truth contact and the oracle position.
    ground_truth_frames: Vec<FrameRecord>,
    /// Measured latency of every rendered frame (vision mode).
    latencies_ms: Vec<f64>,
}

/// Frames `record` runs the vision pipeline on for a demonstration.
fn vision_frames(demo: &DemoSpec, stride: usize) -> u64 {
    let last = demo.duration_ns / STEP_NS * STEP_NS;
    (0..).take_while(|&f| frame_time_ns(f) <= last).filter(|f| f.is_multiple_of(stride)).count() as u64
}

/// Downsampled series of one demonstration for the figures.
struct PlotData {
    t_s: Vec<f64>,
    truth: Vec<[f64; 3]>,
    offline: [Vec<[f64; 3]>; Method::COUNT],
    online: [Vec<[f64; 3]>; Method::COUNT],
    /// Per direction `[x, y, z+, z-]`: (s, F_sensor) over sensor contact, (s, F_PSM) over vision
    /// contact.
    scatter_fs: [Vec<(f64, f64)>; DIRECTIONS],
    scatter_psm: [Vec<(f64, f64)>; DIRECTIONS],
    fit_fs: DirectionalFit,
    fit_psm: DirectionalFit,
}

/// Everything kept of one evaluated demonstration.
struct DemoEval {
    spec: DemoSpec,
    samples: usize,
    frames: usize,
    nrmse_offline: [Option<ForceNrmse>; Method::COUNT],
    nrmse_online: [Option<ForceNrmse>; Method::COUNT],
    /// Offline fits: C_FS-K_FS, C_V-K_FS, C_V-K_PSM.
    k_offline: [[Option<f64>; DIRECTIONS]; 3],
    /// Live RLS stiffness at the end of the demonstration: C_FS-K_FS, C_V-K_FS, C_V-K_PSM.
    k_online: [[f64; DIRECTIONS]; 3],
    plot: Option<PlotData>,
    /// With `--contact vision`: the pipeline's results at the evaluated frames.
    vision: Option<vision::DemoVision>,
    /// With `--contact vision`: the same demonstration with ground-truth contact (offline,
    /// online).
    ground_truth: Option<[[Option<ForceNrmse>; Method::COUNT]; 2]>,
    /// Causal onset errors of the replay.
    onsets: onset::OnsetErrors,
    /// Peak ‖commanded raw force‖ of the selected-method candidates over the sensor's peak ‖F‖:
    /// per method, online.
    peak_ratio: [f64; Method::COUNT],
    /// Ticks on which the selected method's fit had fallen back (C_V-K_PSM).
    fallback_ticks: usize,
    /// Measured frame latencies (vision mode).
    latencies_ms: Vec<f64>,
}

const K_METHODS: [Method; 3] = [Method::CfsKfs, Method::CvKfs, Method::CvKpsm];

fn direction_of(axis: usize, s: f64) -> Option<usize> {
    match axis {
        0 | 1 => Some(axis),
        _ if s > 0.0 => Some(2),
        _ if s < 0.0 => Some(3),
        _ => None,
    }
}

fn scatter(s: &[[f64; 3]], f: &[[f64; 3]], contact: &[bool]) -> [Vec<(f64, f64)>; DIRECTIONS] {
    let mut out: [Vec<(f64, f64)>; DIRECTIONS] = Default::default();
    for i in (0..s.len()).step_by(PLOT_STRIDE / 2) {
        if !contact[i] {
            continue;
        }
        for axis in 0..3 {
            if let Some(d) = direction_of(axis, s[i][axis]) {
                out[d].push((s[i][axis] * 1e3, f[i][axis]));
            }
        }
    }
    out
}

fn evaluate_demo(
    plan: &EvalPlan,
    demo: &DemoSpec,
    args: &EvalArgs,
    keep_plot: bool,
    vision: Option<&mut vision::VisionWorker>,
    progress: &indicatif::ProgressBar,
) -> anyhow::Result<DemoEval> {
    let (scenario, params) = (&plan.scenario, &plan.params);
    let fixed_ms = plan.latency.fixed_ms();
    let recorded = record(scenario, demo, vision, args.frame_stride as usize, fixed_ms.is_some(), progress)?;
    let rec = &recorded.series;
    let vision = recorded.vision;
    let r = rec.recording();
    // Frames without their own latency (fixed, or ground-truth contact) get this one.
    let latency_ns = (fixed_ms.unwrap_or(DEFAULT_VISION_LATENCY_MS) * 1e6).round() as u64;
    let off = evaluate_offline(&r, CONTACT_THRESHOLD)
        .with_context(|| format!("demonstration {}: paper protocol", demo.id))?;
    let on =
        replay_online(&r, params, latency_ns).with_context(|| format!("demonstration {}: causal replay", demo.id))?;
    let score = |series: &[[f64; 3]]| force_nrmse(series, &rec.sensor_force_n).ok();
    let nrmse_offline = Method::ALL.map(|m| score(off.forces.get(m)));
    let nrmse_online = Method::ALL.map(|m| score(on.forces.get(m)));
    let ground_truth = match vision {
        Some(_) => {
            let gt = DemoRecording { frames: &recorded.ground_truth_frames, ..r };
            let off = evaluate_offline(&gt, CONTACT_THRESHOLD)
                .with_context(|| format!("demonstration {}: paper protocol, ground-truth contact", demo.id))?;
            let on = replay_online(&gt, params, latency_ns)
                .with_context(|| format!("demonstration {}: causal replay, ground-truth contact", demo.id))?;
            Some([Method::ALL.map(|m| score(off.forces.get(m))), Method::ALL.map(|m| score(on.forces.get(m)))])
        }
        None => None,
    };
    let onsets = onset::onset_errors(&rec.sample_ns, &rec.tip_pos_m, &recorded.true_contact, &on.ticks);
    let sensor_peak = rec.sensor_force_n.iter().map(norm3).fold(0.0, f64::max);
    let peak_ratio =
        Method::ALL.map(|m| on.forces.get(m).iter().map(norm3).fold(0.0, f64::max) / sensor_peak.max(1e-9));
    let fallback_ticks = on.ticks.iter().filter(|t| t.method_fallback[Method::CvKpsm.index()]).count();
    let fits = &off.fits;
    let k_offline = [fits.k_fs_sensor_contact.k(), fits.k_fs_vision_contact.k(), fits.k_psm.k()];
    let k_online = K_METHODS.map(|m| on.final_stiffness(m).unwrap_or([f64::NAN; DIRECTIONS]));
    let plot = keep_plot.then(|| {
        let pick = |v: &[[f64; 3]]| v.iter().step_by(PLOT_STRIDE).copied().collect::<Vec<_>>();
        let s_fs = displacement_since_onset(&rec.tip_pos_m, &off.sensor_contact);
        let s_v = displacement_since_onset(&rec.tip_pos_m, &off.vision_contact);
        PlotData {
            t_s: rec.sample_ns.iter().step_by(PLOT_STRIDE).map(|&t| t as f64 * 1e-9).collect(),
            truth: pick(&rec.sensor_force_n),
            offline: Method::ALL.map(|m| pick(off.forces.get(m))),
            online: Method::ALL.map(|m| pick(on.forces.get(m))),
            scatter_fs: scatter(&s_fs, &rec.sensor_force_n, &off.sensor_contact),
            scatter_psm: scatter(&s_v, &rec.f_psm_n, &off.vision_contact),
            fit_fs: fits.k_fs_sensor_contact,
            fit_psm: fits.k_psm,
        }
    });
    Ok(DemoEval {
        spec: demo.clone(),
        samples: rec.sample_ns.len(),
        frames: rec.frames.len(),
        nrmse_offline,
        nrmse_online,
        k_offline,
        k_online,
        plot,
        vision,
        ground_truth,
        onsets,
        peak_ratio,
        fallback_ticks,
        latencies_ms: recorded.latencies_ms,
    })
}

/// Mean ± std of four columns, for silicone and realistic.
type PaperRow = ([(f64, f64); 4], [(f64, f64); 4]);

/// The paper's Table 4 (mean, std of Norm, X, Y, Z) per method: (silicone, realistic).
/// FullVision: the GNN row.
fn paper_table4(method: Method) -> PaperRow {
    match method {
        Method::FPsm => (
            [(0.079, 0.017), (0.192, 0.032), (0.141, 0.043), (0.129, 0.034)],
            [(0.198, 0.088), (0.330, 0.119), (0.247, 0.082), (0.265, 0.137)],
        ),
        Method::CfsKfs => (
            [(0.052, 0.007), (0.107, 0.017), (0.092, 0.016), (0.052, 0.009)],
            [(0.060, 0.011), (0.072, 0.014), (0.097, 0.018), (0.080, 0.025)],
        ),
        Method::CvKfs => (
            [(0.053, 0.008), (0.107, 0.017), (0.092, 0.016), (0.055, 0.010)],
            [(0.060, 0.011), (0.072, 0.014), (0.097, 0.018), (0.081, 0.025)],
        ),
        Method::CvKpsm => (
            [(0.068, 0.015), (0.106, 0.012), (0.090, 0.021), (0.090, 0.022)],
            [(0.097, 0.042), (0.107, 0.030), (0.136, 0.039), (0.149, 0.107)],
        ),
        Method::PosDiff => (
            [(0.088, 0.007), (0.127, 0.016), (0.118, 0.023), (0.129, 0.016)],
            [(0.132, 0.052), (0.153, 0.059), (0.170, 0.060), (0.189, 0.084)],
        ),
        Method::FullVision => (
            [(0.077, 0.013), (0.115, 0.014), (0.126, 0.015), (0.093, 0.022)],
            [(0.081, 0.012), (0.085, 0.014), (0.130, 0.025), (0.108, 0.030)],
        ),
    }
}

/// The paper's Table 3 (mean, std of X, Y, Z+, Z−, N/m) per method: (silicone, realistic).
fn paper_table3(method: Method) -> Option<PaperRow> {
    Some(match method {
        Method::CfsKfs => (
            [(168.0, 47.0), (182.0, 44.0), (108.0, 25.0), (332.0, 52.0)],
            [(126.0, 36.0), (131.0, 55.0), (96.0, 29.0), (245.0, 148.0)],
        ),
        Method::CvKfs => (
            [(170.0, 46.0), (185.0, 44.0), (107.0, 25.0), (335.0, 51.0)],
            [(126.0, 36.0), (131.0, 55.0), (98.0, 33.0), (246.0, 148.0)],
        ),
        Method::CvKpsm => (
            [(124.0, 41.0), (219.0, 60.0), (109.0, 58.0), (322.0, 104.0)],
            [(94.0, 78.0), (119.0, 105.0), (135.0, 88.0), (239.0, 124.0)],
        ),
        _ => return None,
    })
}

/// Which of the paper's datasets the scenario resembles (for the anchors and the live prior).
fn paper_dataset(scenario: &Scenario) -> &'static str {
    match scenario.spec().look {
        TissueLook::Silicone => "silicone",
        TissueLook::ChickenSkin => "realistic",
    }
}

fn pick_paper<T>(pair: (T, T), dataset: &str) -> T {
    if dataset == "realistic" { pair.1 } else { pair.0 }
}

const COLUMNS: [&str; 4] = ["norm", "x", "y", "z"];
const DIR_KEYS: [&str; DIRECTIONS] = ["x", "y", "z+", "z-"];

fn pm(m: Option<MeanStd>, digits: usize) -> String {
    match m {
        Some(m) => format!("{:.*} ± {:.*}", digits, m.mean, digits, m.std),
        None => "—".to_owned(),
    }
}

fn json_ms(m: Option<MeanStd>) -> Value {
    match m {
        Some(m) => json!({"mean": m.mean, "std": m.std}),
        None => json!({"mean": null, "std": null}),
    }
}

/// Mean ± std over demonstrations of `[norm, x, y, z]` for one method and protocol.
fn table4_row(demos: &[DemoEval], m: Method, online: bool) -> [Option<MeanStd>; 4] {
    let per: Vec<ForceNrmse> =
        demos.iter().filter_map(|d| if online { d.nrmse_online } else { d.nrmse_offline }[m.index()]).collect();
    match summarise_nrmse(&per) {
        Some(r) => r.map(Some),
        None => [None; 4],
    }
}

/// The demonstration whose online C_V-K_PSM is furthest above its offline value.
struct WorstOnlineRatio {
    id: u32,
    /// Online / offline norm NRMSE of C_V-K_PSM (the contact source of the run).
    ratio: f64,
    /// With `--contact vision`: the same demonstration's online value with ground-truth contact
    /// over the same (vision-contact) offline value. Above the bound too, the online value is
    /// not held back by contact but by what F_PSM teaches the fit on that demonstration.
    ground_truth_contact_online_ratio: Option<f64>,
}

/// Online over offline norm NRMSE of C_V-K_PSM on one demonstration; `online` is the run's
/// online row or its ground-truth-contact one.
fn online_over_offline(d: &DemoEval, online: &[Option<ForceNrmse>; Method::COUNT]) -> Option<f64> {
    let i = Method::CvKpsm.index();
    match (online[i], d.nrmse_offline[i]) {
        (Some(on), Some(off)) if off.norm > 0.0 => Some(on.norm / off.norm),
        _ => None,
    }
}

struct Summary {
    offline: [[Option<MeanStd>; 4]; Method::COUNT],
    online: [[Option<MeanStd>; 4]; Method::COUNT],
    /// With `--contact vision`: the same with ground-truth contact (offline, online).
    ground_truth: Option<[[[Option<MeanStd>; 4]; Method::COUNT]; 2]>,
    onsets: onset::OnsetSummary,
    /// Worst demonstration by online / offline norm NRMSE of C_V-K_PSM.
    worst_online_ratio: Option<WorstOnlineRatio>,
    /// Worst demonstration: (id, peak commanded / sensor peak) of C_V-K_PSM, online.
    worst_peak_ratio: Option<(u32, f64)>,
    /// Measured frame latency (ms): p50, p95, p99 (vision mode).
    latency_ms: Option<[f64; 3]>,
    k_true: [Option<MeanStd>; DIRECTIONS],
    k_offline: [[Option<MeanStd>; DIRECTIONS]; 3],
    k_online: [[Option<MeanStd>; DIRECTIONS]; 3],
}

fn summarise(demos: &[DemoEval]) -> Summary {
    let k_true: Vec<[Option<f64>; DIRECTIONS]> = demos
        .iter()
        .map(|d| {
            let k = d.spec.stiffness;
            [k.x_n_per_m, k.y_n_per_m, k.z_tension_n_per_m, k.z_compression_n_per_m].map(Some)
        })
        .collect();
    let gt_row = |m: Method, proto: usize| {
        let per: Vec<ForceNrmse> =
            demos.iter().filter_map(|d| d.ground_truth.and_then(|g| g[proto][m.index()])).collect();
        summarise_nrmse(&per).map_or([None; 4], |r| r.map(Some))
    };
    let worst = |f: &dyn Fn(&DemoEval) -> Option<f64>| {
        demos.iter().filter_map(|d| f(d).map(|r| (d.spec.id, r))).max_by(|a, b| a.1.total_cmp(&b.1))
    };
    let latencies: Vec<f64> = demos.iter().flat_map(|d| d.latencies_ms.iter().copied()).collect();
    Summary {
        offline: Method::ALL.map(|m| table4_row(demos, m, false)),
        online: Method::ALL.map(|m| table4_row(demos, m, true)),
        ground_truth: demos
            .iter()
            .any(|d| d.ground_truth.is_some())
            .then(|| [0, 1].map(|proto| Method::ALL.map(|m| gt_row(m, proto)))),
        onsets: onset::summarise(demos.iter().map(|d| &d.onsets)),
        worst_online_ratio: worst(&|d| online_over_offline(d, &d.nrmse_online)).map(|(id, ratio)| {
            let d = demos.iter().find(|d| d.spec.id == id);
            let gt_online = d.and_then(|d| d.ground_truth.as_ref().and_then(|g| online_over_offline(d, &g[1])));
            WorstOnlineRatio { id, ratio, ground_truth_contact_online_ratio: gt_online }
        }),
        worst_peak_ratio: worst(&|d| Some(d.peak_ratio[Method::CvKpsm.index()])),
        latency_ms: (!latencies.is_empty())
            .then(|| [50.0, 95.0, 99.0].map(|p| percentile(&latencies, p).unwrap_or(f64::NAN))),
        k_true: summarise_stiffness(&k_true),
        k_offline: std::array::from_fn(|i| {
            summarise_stiffness(&demos.iter().map(|d| d.k_offline[i]).collect::<Vec<_>>())
        }),
        k_online: std::array::from_fn(|i| {
            summarise_stiffness(
                &demos.iter().map(|d| d.k_online[i].map(|k| k.is_finite().then_some(k))).collect::<Vec<_>>(),
            )
        }),
    }
}

fn print_table4(title: &str, rows: &[[Option<MeanStd>; 4]; Method::COUNT], dataset: &str, footnotes: &[String]) {
    println!("\n{title}");
    println!("{:<12} {:>15} {:>15} {:>15} {:>15}   {:<}", "method", "Norm", "X", "Y", "Z", "paper (Norm X Y Z)");
    for m in Method::ALL {
        let r = &rows[m.index()];
        let paper = pick_paper(paper_table4(m), dataset);
        println!(
            "{:<12} {:>15} {:>15} {:>15} {:>15}   {:.3} {:.3} {:.3} {:.3}",
            m.name(),
            pm(r[0], 3),
            pm(r[1], 3),
            pm(r[2], 3),
            pm(r[3], 3),
            paper[0].0,
            paper[1].0,
            paper[2].0,
            paper[3].0
        );
    }
    for f in footnotes {
        println!("  {f}");
    }
}

fn print_table3(s: &Summary, dataset: &str) {
    println!("\nTable 3 — stiffness (N/m), mean ± std over test demonstrations");
    println!("{:<34} {:>11} {:>11} {:>11} {:>11}   paper (X Y Z+ Z-)", "source", "X", "Y", "Z+", "Z-");
    let row = |label: &str, k: &[Option<MeanStd>; DIRECTIONS], paper: Option<[(f64, f64); 4]>| {
        let p = paper.map_or_else(String::new, |p| format!("{:.0} {:.0} {:.0} {:.0}", p[0].0, p[1].0, p[2].0, p[3].0));
        println!("{:<34} {:>11} {:>11} {:>11} {:>11}   {p}", label, pm(k[0], 0), pm(k[1], 0), pm(k[2], 0), pm(k[3], 0));
    };
    row("twin truth (drawn per demo)", &s.k_true, None);
    for (i, m) in K_METHODS.iter().enumerate() {
        row(&format!("{} offline fit", m.name()), &s.k_offline[i], paper_table3(*m).map(|p| pick_paper(p, dataset)));
    }
    for (i, m) in K_METHODS.iter().enumerate() {
        row(&format!("{} online (RLS, end of demo)", m.name()), &s.k_online[i], None);
    }
    println!("  Offline: the paper's per-demonstration least squares F = k·s + c over in-contact samples.");
    println!(
        "  Online: the live estimator's causal RLS (prior from the scenario's tissue unless configured, clamped) at the end of each demo;"
    );
    println!("  directions never loaded past the displacement floor stay at the prior.");
}

/// The paper's orderings and the online/offline criterion on the Norm column.
struct Checks {
    ordering: Vec<(String, bool)>,
    online_ratio: Option<f64>,
}

fn checks(s: &Summary) -> Checks {
    let norm = |m: Method| s.offline[m.index()][0].map(|v| v.mean);
    let mut ordering = Vec::new();
    let mut le = |a: Method, b: Method, strict: bool| {
        if let (Some(x), Some(y)) = (norm(a), norm(b)) {
            let ok = if strict { x < y } else { x <= y + 1e-12 };
            let op = if strict { "<" } else { "≤" };
            ordering.push((format!("{} {op} {} ({x:.4} {op} {y:.4})", a.name(), b.name()), ok));
        }
    };
    le(Method::CfsKfs, Method::CvKfs, false);
    le(Method::CvKfs, Method::CvKpsm, true);
    le(Method::CvKpsm, Method::FPsm, true);
    le(Method::CvKpsm, Method::PosDiff, true);
    // The live condition: the causal online rows.
    let online = |m: Method| s.online[m.index()][0].map(|v| v.mean);
    let mut online_le = |a: Method, b: Method, factor: f64, what_b: &str| {
        if let (Some(x), Some(y)) = (online(a), online(b)) {
            let scaled = if factor == 1.0 { String::new() } else { format!("{factor} × ") };
            ordering.push((
                format!("online {} < {scaled}online {}{what_b} ({x:.4} < {:.4})", a.name(), b.name(), factor * y),
                x < factor * y,
            ));
        }
    };
    online_le(Method::CvKpsm, Method::FPsm, 1.0, "");
    online_le(Method::CvKpsm, Method::PosDiff, 1.0, "");
    online_le(Method::CvKfs, Method::CfsKfs, 1.10, "");
    if let Some(gt) = &s.ground_truth
        && let (Some(x), Some(y)) = (online(Method::CvKpsm), gt[1][Method::CvKpsm.index()][0].map(|v| v.mean))
    {
        ordering.push((
            format!("online C_V-K_PSM ≤ 1.15 × the same with ground-truth contact ({x:.4} ≤ {:.4})", 1.15 * y),
            x <= 1.15 * y,
        ));
    }
    if let Some(w) = &s.worst_online_ratio {
        let gt = w.ground_truth_contact_online_ratio.map_or(String::new(), |g| {
            format!("; with ground-truth contact its online value is {g:.2}× the same offline value")
        });
        ordering.push((
            format!("every demo: online C_V-K_PSM ≤ 2 × offline (worst: demo {}, {:.2}×{gt})", w.id, w.ratio),
            w.ratio <= 2.0,
        ));
    }
    if let Some((id, r)) = s.worst_peak_ratio {
        ordering.push((
            format!("every demo: peak online C_V-K_PSM force ≤ 3 × the sensor's peak (worst: demo {id}, {r:.2}×)"),
            r <= 3.0,
        ));
    }
    let online_ratio = match (s.online[Method::CvKpsm.index()][0], s.offline[Method::CvKpsm.index()][0]) {
        (Some(on), Some(off)) if off.mean > 0.0 => Some(on.mean / off.mean),
        _ => None,
    };
    Checks { ordering, online_ratio }
}

fn demo_json(d: &DemoEval) -> Value {
    let nrmse = |v: &[Option<ForceNrmse>; Method::COUNT]| {
        let mut map = serde_json::Map::new();
        for m in Method::ALL {
            map.insert(
                m.name().to_owned(),
                v[m.index()]
                    .map_or(Value::Null, |n| json!({"norm": n.norm, "x": n.axis[0], "y": n.axis[1], "z": n.axis[2]})),
            );
        }
        Value::Object(map)
    };
    let dirs = |k: [Option<f64>; DIRECTIONS]| {
        let mut map = serde_json::Map::new();
        for (key, v) in DIR_KEYS.iter().zip(k) {
            map.insert((*key).to_owned(), v.filter(|v| v.is_finite()).map_or(Value::Null, Value::from));
        }
        Value::Object(map)
    };
    let k = d.spec.stiffness;
    let mut stiff = serde_json::Map::new();
    stiff.insert(
        "truth".into(),
        dirs([k.x_n_per_m, k.y_n_per_m, k.z_tension_n_per_m, k.z_compression_n_per_m].map(Some)),
    );
    for (i, m) in K_METHODS.iter().enumerate() {
        stiff.insert(format!("{}.offline", m.name()), dirs(d.k_offline[i]));
        stiff.insert(format!("{}.online", m.name()), dirs(d.k_online[i].map(Some)));
    }
    let vision = d.vision.as_ref().map_or(Value::Null, vision::demo_json);
    json!({
        "vision": vision,
        "id": d.spec.id,
        "kind": match d.spec.kind { DemoKind::Palpation => "palpation", DemoKind::Retraction => "retraction" },
        "viewpoint": d.spec.viewpoint,
        "side": d.spec.side,
        "plastic": d.spec.plastic_time_constant_s.is_some(),
        "duration_s": d.spec.duration_ns as f64 * 1e-9,
        "samples": d.samples,
        "frames": d.frames,
        "nrmse": {"offline": nrmse(&d.nrmse_offline), "online": nrmse(&d.nrmse_online)},
        "nrmse_ground_truth_contact": d.ground_truth.as_ref().map(|g| json!({"offline": nrmse(&g[0]), "online": nrmse(&g[1])})),
        "onset_errors": d.onsets.matched.iter().map(|m| json!({"redated_ms": m[0], "redated_mm": m[1], "frame_dated_ms": m[2], "frame_dated_mm": m[3]})).collect::<Vec<_>>(),
        "onsets_missed": d.onsets.missed,
        "onsets_spurious": d.onsets.spurious,
        "peak_force_over_sensor_peak": {"C_V-K_PSM": d.peak_ratio[Method::CvKpsm.index()], "FullVision": d.peak_ratio[Method::FullVision.index()]},
        "stiffness_fallback_ticks_C_V-K_PSM": d.fallback_ticks,
        "stiffness": Value::Object(stiff),
    })
}

#[allow(clippy::too_many_arguments)]
fn report_json(
    args: &EvalArgs,
    latency: &latency::VisionLatency,
    scenario: &Scenario,
    dataset: &str,
    params: &EstimatorParams,
    demos: &[DemoEval],
    s: &Summary,
    c: &Checks,
    wall_s: f64,
) -> Value {
    let mut methods = serde_json::Map::new();
    for m in Method::ALL {
        let proto = |rows: &[[Option<MeanStd>; 4]; Method::COUNT]| {
            let mut nrmse = serde_json::Map::new();
            for (col, v) in COLUMNS.iter().zip(rows[m.index()]) {
                nrmse.insert((*col).to_owned(), json_ms(v));
            }
            json!({"nrmse": Value::Object(nrmse)})
        };
        methods.insert(m.name().to_owned(), json!({"offline": proto(&s.offline), "online": proto(&s.online)}));
    }
    let dirs = |k: &[Option<MeanStd>; DIRECTIONS]| {
        let mut map = serde_json::Map::new();
        for (key, v) in DIR_KEYS.iter().zip(k) {
            map.insert((*key).to_owned(), json_ms(*v));
        }
        Value::Object(map)
    };
    let mut fits = serde_json::Map::new();
    fits.insert("truth".into(), dirs(&s.k_true));
    for (i, m) in K_METHODS.iter().enumerate() {
        fits.insert(m.name().to_owned(), json!({"offline": dirs(&s.k_offline[i]), "online": dirs(&s.k_online[i])}));
    }
    let mut paper = serde_json::Map::new();
    for m in Method::ALL {
        let p = pick_paper(paper_table4(m), dataset);
        paper.insert(m.name().to_owned(), json!({"norm": p[0].0, "x": p[1].0, "y": p[2].0, "z": p[3].0}));
    }
    json!({
        "methods": Value::Object(methods),
        // The paper's Table 3 reference: C_FS-K_FS, offline per-demonstration fits.
        "stiffness": dirs(&s.k_offline[0]),
        "stiffness_fits": Value::Object(fits),
        "suite": scenario.spec().name,
        "scenario": scenario.origin(),
        "paper_dataset": dataset,
        "contact_mode": args.contact.name(),
        "full_vision_position": "oracle: true tip position, min-max normalised per demonstration (benchmark mode)",
        // The delay of every frame without its own (all of them unless measured per frame).
        "vision_latency_ms": latency.fixed_ms().unwrap_or(DEFAULT_VISION_LATENCY_MS),
        "vision_latency_source": latency.source(),
        "vision_latency_live": match latency {
            latency::VisionLatency::Live(l) => json!({
                "stage": latency::LIVE_STAGE, "summary": l.path.display().to_string(), "frames": l.frames,
                "p50_ms": l.p50_ms, "p90_ms": l.p90_ms, "p99_ms": l.p99_ms,
            }),
            _ => Value::Null,
        },
        "vision_latency_measured_ms": s.latency_ms.map(|l| json!({"p50": l[0], "p95": l[1], "p99": l[2]})),
        "onset": onset::report_json(&s.onsets),
        "ground_truth_contact": s.ground_truth.as_ref().map(|gt| {
            let mut m = serde_json::Map::new();
            for method in Method::ALL {
                m.insert(method.name().to_owned(), json!({
                    "offline": {"nrmse": {"norm": json_ms(gt[0][method.index()][0])}},
                    "online": {"nrmse": {"norm": json_ms(gt[1][method.index()][0])}},
                }));
            }
            Value::Object(m)
        }),
        "worst_online_over_offline_C_V-K_PSM": s.worst_online_ratio.as_ref().map(|w| json!({
            "demo": w.id,
            "ratio": w.ratio,
            "ground_truth_contact_online_ratio": w.ground_truth_contact_online_ratio,
        })),
        "worst_peak_force_over_sensor_peak_C_V-K_PSM": s.worst_peak_ratio.map(|(id, r)| json!({"demo": id, "ratio": r})),
        "contact_threshold": CONTACT_THRESHOLD,
        "online_stiffness_prior_n_per_m": params.stiffness.prior_k(),
        "estimator_config": args.config.as_ref().map(|p| p.display().to_string()),
        "n_demos": demos.len(),
        "demo_ids": demos.iter().map(|d| d.spec.id).collect::<Vec<_>>(),
        "simulated_s": demos.iter().map(|d| d.spec.duration_ns as f64 * 1e-9).sum::<f64>(),
        "wall_time_s": wall_s,
        "checks": {
            "ordering": c.ordering.iter().map(|(what, ok)| json!({"check": what, "holds": ok})).collect::<Vec<_>>(),
            "online_over_offline_C_V-K_PSM_norm": c.online_ratio,
            "online_at_most_20_percent_above_offline": c.online_ratio.map(|r| r <= 1.2),
        },
        "paper_table4_norm_xyz": Value::Object(paper),
        "demos": demos.iter().map(demo_json).collect::<Vec<_>>(),
    })
}

/// What one `haptics eval` evaluates, resolved from its arguments.
struct EvalPlan {
    scenario: Scenario,
    dataset: &'static str,
    params: EstimatorParams,
    specs: Vec<DemoSpec>,
    /// Demonstrations whose series are kept for the figures.
    plot_ids: Vec<u32>,
    vision_path: PathBuf,
    vision_config: Option<haptics_runtime::config::VisionConfig>,
    stride: usize,
    latency: latency::VisionLatency,
}

/// Runs `haptics eval` in its steps: plan → evaluate every demonstration → print the tables
/// and checks → write the report; returns the exit code.
pub fn run(args: &EvalArgs) -> anyhow::Result<i32> {
    let started = Instant::now();
    let plan = plan(args)?;
    let (demos, jobs) = evaluate_all(&plan, args)?;
    let wall_s = started.elapsed().as_secs_f64();
    let s = summarise(&demos);
    let c = checks(&s);
    let vs = plan
        .vision_config
        .as_ref()
        .map(|_| vision::summarise(&demos.iter().filter_map(|d| d.vision.as_ref()).collect::<Vec<_>>()));
    print_report(&plan, args, &demos, &s, &c, vs.as_ref(), wall_s, jobs);
    if let Some(dir) = &args.report {
        write_report(dir, &plan, args, &demos, &s, &c, vs.as_ref(), wall_s)?;
    }
    Ok(0)
}

/// Checks the arguments, loads the scenario, the estimator's parameters (the scenario's tissue
/// as the prior unless the config sets one) and, with `--contact vision`, the models' config.
fn plan(args: &EvalArgs) -> anyhow::Result<EvalPlan> {
    if let Some(ms) = args.vision_latency_ms
        && !(ms.is_finite() && (0.0..=10_000.0).contains(&ms))
    {
        return Err(crate::UsageError(format!("--vision-latency-ms must be within 0..=10000, got {ms}")).into());
    }
    let scenario = match (&args.suite, &args.scenario) {
        (_, Some(path)) => Scenario::from_file(path)?,
        (Some(name), None) => Scenario::load(name).map_err(|e| crate::UsageError(format!("--suite {name}: {e}")))?,
        (None, None) => return Err(crate::UsageError("give --suite NAME or --scenario FILE".into()).into()),
    };
    let dataset = paper_dataset(&scenario);
    let mut params = match &args.config {
        Some(path) => haptics_runtime::config::Config::load(path)?.force.estimator,
        None => EstimatorParams::default(),
    };
    if let Some(note) = crate::twin::apply_tissue_prior(&mut params, &scenario) {
        eprintln!("eval: warning: {note}");
    }
    let all = scenario.demonstrations();
    let mut ids = match args.split {
        EvalSplit::Test => scenario.demo_ids(DemoSplit::Test),
        EvalSplit::Train => scenario.demo_ids(DemoSplit::Train),
        EvalSplit::Validation => scenario.demo_ids(DemoSplit::Validation),
        EvalSplit::TrainValidation => {
            [DemoSplit::Train, DemoSplit::Validation].into_iter().flat_map(|s| scenario.demo_ids(s)).collect()
        }
    };
    if let Some(n) = args.demos {
        ids.truncate(n);
    }
    if let Some(wanted) = &args.demo_ids {
        if let Some(missing) = wanted.iter().find(|id| !ids.contains(id)) {
            return Err(crate::UsageError(format!(
                "--demo-ids: demonstration {missing} is not in the {:?} split of {} (it holds {ids:?})",
                args.split,
                scenario.origin()
            ))
            .into());
        }
        ids.retain(|id| wanted.contains(id));
    }
    anyhow::ensure!(
        !ids.is_empty(),
        "scenario {} has no {:?} demonstrations to evaluate",
        scenario.origin(),
        args.split
    );
    let specs: Vec<DemoSpec> = ids.iter().map(|&id| all[id as usize].clone()).collect();
    // Figures: the demonstrations asked for by id, else the first palpation and the first retraction.
    let plot_ids = match &args.demo_ids {
        Some(_) => ids.clone(),
        None => [DemoKind::Palpation, DemoKind::Retraction]
            .iter()
            .filter_map(|kind| specs.iter().find(|d| d.kind == *kind).map(|d| d.id))
            .collect(),
    };
    let vision_path = args.config.clone().unwrap_or_else(vision::default_config_path);
    let vision_config = match args.contact {
        ContactMode::Vision => Some(vision::load_config(&vision_path)?),
        ContactMode::GroundTruth => None,
    };
    let latency = match (args.vision_latency_ms, &args.vision_latency_from, args.contact) {
        (Some(ms), _, _) => latency::VisionLatency::Fixed { ms },
        (None, Some(dir), _) => latency::VisionLatency::Live(latency::read_run_report(dir)?),
        (None, None, ContactMode::Vision) => latency::VisionLatency::PerFrame,
        (None, None, ContactMode::GroundTruth) => latency::VisionLatency::Assumed { ms: DEFAULT_VISION_LATENCY_MS },
    };
    Ok(EvalPlan {
        scenario,
        dataset,
        params,
        specs,
        plot_ids,
        vision_path,
        vision_config,
        stride: args.frame_stride as usize,
        latency,
    })
}

/// Evaluates every demonstration on `--jobs` worker threads (each with its own models) behind a
/// progress bar; returns the results in demonstration order and the number of workers.
fn evaluate_all(plan: &EvalPlan, args: &EvalArgs) -> anyhow::Result<(Vec<DemoEval>, usize)> {
    let specs = &plan.specs;
    let jobs =
        args.jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())).clamp(1, specs.len());
    // Vision: one tick per rendered frame; otherwise one per demonstration.
    let (total, unit) = match plan.vision_config {
        Some(_) => (specs.iter().map(|d| vision_frames(d, plan.stride)).sum(), "frames"),
        None => (specs.len() as u64, "demos"),
    };
    let progress = indicatif::ProgressBar::new(total);
    progress.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{spinner}} eval [{{bar:30}}] {{pos}}/{{len}} {unit} {{elapsed_precise}} (eta {{eta}}) {{msg}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let keep_plots = args.report.is_some();
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<anyhow::Result<DemoEval>>>> = Mutex::new((0..specs.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| {
                // Each worker loads its own models (they hold their run buffers).
                let mut worker = plan.vision_config.as_ref().map(vision::VisionWorker::new);
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(spec) = specs.get(i) else { break };
                    let keep_plot = keep_plots && plan.plot_ids.contains(&spec.id);
                    let r = match worker.as_mut() {
                        None => evaluate_demo(plan, spec, args, keep_plot, None, &progress),
                        Some(Ok(w)) => evaluate_demo(plan, spec, args, keep_plot, Some(w), &progress),
                        Some(Err(e)) => Err(anyhow::anyhow!("vision models: {e:#}")),
                    };
                    if plan.vision_config.is_none() {
                        progress.inc(1);
                    }
                    if let Ok(mut slots) = results.lock() {
                        slots[i] = Some(r);
                    }
                }
            });
        }
    });
    progress.finish_and_clear();
    let demos = results
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a worker panicked"))?
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err(anyhow::anyhow!("a demonstration was not evaluated"))))
        .collect::<anyhow::Result<_>>()?;
    Ok((demos, jobs))
}

/// The notes under both Table 4s: what the contact and FullVision columns mean in this mode.
fn mode_notes(plan: &EvalPlan, args: &EvalArgs, s: &Summary) -> (Vec<String>, Vec<String>) {
    let stride = plan.stride;
    let mut notes = vec![
        "Values: NRMSE = RMSE / (F_max − F_min) of the sensor force, per demonstration; mean ± std over test demonstrations.".to_owned(),
    ];
    if args.contact == ContactMode::GroundTruth {
        notes.push(
            "Ground-truth contact: the 30 Hz frame contact is the sensor's (‖F‖ > 0.2 N at capture), so C_V-K_FS differs from C_FS-K_FS only by 30 Hz sampling (a near tie is expected)."
                .to_owned(),
        );
        notes.push(
            "FullVision uses the ORACLE normalised position (true tip, min–max per demonstration, paper Eq. 4), not a learned one (benchmark mode)."
                .to_owned(),
        );
    } else {
        notes.push(format!(
            "Vision contact: C_V-* use the contact model's probability > {CONTACT_THRESHOLD} on twin frames rendered at {:.0} Hz (frame stride {stride}, the last estimate held in between); invalid (low-confidence) frames count as no contact.",
            30.0 / stride as f64
        ));
        notes.push("FullVision uses the vision pipeline's published normalised position ([vision.position] source; invalid frames: the last valid estimate held).".to_owned());
    }
    let mut offline_notes = notes.clone();
    offline_notes.push("Paper protocol: k (and PosDiff d, e; FullVision scale) fitted per demonstration over the whole demonstration (not causal).".to_owned());
    let mut online_notes = notes;
    let delivered = match (&plan.latency, s.latency_ms) {
        (latency::VisionLatency::Fixed { ms }, _) => format!("{ms} ms after capture (fixed)"),
        (latency::VisionLatency::Live(l), _) => format!(
            "{:.1} ms after capture (the live pipeline's median {} in {}: p90 {:.1} ms, p99 {:.1} ms over {} frames)",
            l.p50_ms,
            latency::LIVE_STAGE,
            l.path.display(),
            l.p90_ms,
            l.p99_ms,
            l.frames
        ),
        (_, Some(l)) => format!(
            "after each frame's measured render + inference time (p50 {:.1} ms, p95 {:.1} ms, p99 {:.1} ms on this machine)",
            l[0], l[1], l[2]
        ),
        (_, None) => format!("{DEFAULT_VISION_LATENCY_MS} ms after capture (assumed)"),
    };
    online_notes.push(format!(
        "Causal online: the live Estimator at 1 kHz, frames delivered {delivered}; onsets re-dated from F_PSM; RLS stiffness from the prior {:?} N/m, bounded; FullVision's scale fitted online from F_PSM (from {:?} N per unit).",
        plan.params.stiffness.prior_k(),
        plan.params.full_vision.gain_n
    ));
    (offline_notes, online_notes)
}

/// Prints the headline, Tables 4 (offline and online), 3, with vision 1 and 2, and the checks.
#[allow(clippy::too_many_arguments)]
fn print_report(
    plan: &EvalPlan,
    args: &EvalArgs,
    demos: &[DemoEval],
    s: &Summary,
    c: &Checks,
    vs: Option<&vision::VisionSummary>,
    wall_s: f64,
    jobs: usize,
) {
    let (scenario, dataset, stride) = (&plan.scenario, plan.dataset, plan.stride);
    let simulated_s: f64 = demos.iter().map(|d| d.spec.duration_ns as f64 * 1e-9).sum();
    let mode = match args.contact {
        ContactMode::GroundTruth => "contact: ground truth (benchmark mode)".to_owned(),
        ContactMode::Vision => format!(
            "contact: vision (frame stride {stride}: {:.0} Hz of rendered frames through the models)",
            30.0 / stride as f64
        ),
    };
    println!(
        "haptics eval: {} ({}), {} test demonstrations, {simulated_s:.0} s simulated in {wall_s:.1} s wall ({jobs} threads); {mode}; paper anchors: {dataset}",
        scenario.spec().name,
        scenario.origin(),
        demos.len()
    );
    let (offline_notes, online_notes) = mode_notes(plan, args, s);
    print_table4(
        &format!("Table 4 — force NRMSE, paper protocol (offline per-demo fits), {} test set", scenario.spec().name),
        &s.offline,
        dataset,
        &offline_notes,
    );
    print_table4(
        &format!("Table 4 — force NRMSE, causal online, {} test set", scenario.spec().name),
        &s.online,
        dataset,
        &online_notes,
    );
    if let Some(gt) = &s.ground_truth {
        println!(
            "\nThe same demonstrations with ground-truth contact (benchmark: sensor contact at 30 Hz, oracle position), Norm:"
        );
        println!(
            "{:<12} {:>15} {:>15}   {:>15} {:>15}",
            "method", "vision offline", "gt offline", "vision online", "gt online"
        );
        for m in Method::ALL {
            let i = m.index();
            println!(
                "{:<12} {:>15} {:>15}   {:>15} {:>15}",
                m.name(),
                pm(s.offline[i][0], 3),
                pm(gt[0][i][0], 3),
                pm(s.online[i][0], 3),
                pm(gt[1][i][0], 3)
            );
        }
    }
    print_table3(s, dataset);
    if let Some(vs) = vs {
        vision::print(vs, &scenario.spec().name, dataset, stride, &plan.vision_path);
    }
    onset::print(&s.onsets);
    let fallback_ticks: usize = demos.iter().map(|d| d.fallback_ticks).sum();
    let fallback_demos = demos.iter().filter(|d| d.fallback_ticks > 0).count();
    println!(
        "  C_V-K_PSM online: {fallback_ticks} ticks with STIFFNESS_FALLBACK on {fallback_demos} of {} demonstrations",
        demos.len()
    );
    println!("\nChecks (Norm; paper protocol unless online):");
    for (what, ok) in &c.ordering {
        println!("  [{}] {what}", if *ok { "ok" } else { "FAIL" });
    }
    if let Some(r) = c.online_ratio {
        println!(
            "  [{}] causal online C_V-K_PSM at most 20 % above offline: ratio {r:.3}",
            if r <= 1.2 { "ok" } else { "FAIL" }
        );
    }
}

/// Writes `eval.json` (atomically) and the figures into `dir`.
#[allow(clippy::too_many_arguments)]
fn write_report(
    dir: &Path,
    plan: &EvalPlan,
    args: &EvalArgs,
    demos: &[DemoEval],
    s: &Summary,
    c: &Checks,
    vs: Option<&vision::VisionSummary>,
    wall_s: f64,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("create {}", dir.display()))?;
    let mut value = report_json(args, &plan.latency, &plan.scenario, plan.dataset, &plan.params, demos, s, c, wall_s);
    if let (Some(vs), Some(obj)) = (vs, value.as_object_mut()) {
        let (contact, position) = vision::report_json(vs, plan.stride, &plan.vision_path);
        obj.insert("contact".into(), contact);
        obj.insert("position".into(), position);
        obj.insert("full_vision_position".into(), "learned: the position model's normalised position".into());
        obj.insert("frame_stride".into(), plan.stride.into());
        let frames: Vec<(u32, &vision::DemoVision)> =
            demos.iter().filter_map(|d| d.vision.as_ref().map(|v| (d.spec.id, v))).collect();
        vision::write_frames_csv(&dir.join("vision_frames.csv"), &frames)?;
    }
    write_json_atomically(&dir.join("eval.json"), &value)?;
    write_json_atomically(&dir.join("tables.json"), &json!({"tables": tables::tables(plan, args, s, c, vs)}))?;
    let figures = figures::figures(demos);
    write_json_atomically(&dir.join("figures.json"), &json!({"figures": figures}))?;
    println!(
        "\nwrote eval.json, tables.json and figures.json ({} figures) in {}; see them: haptics report view {0}",
        figures.len(),
        dir.display()
    );
    Ok(())
}

fn write_json_atomically(path: &Path, value: &Value) -> anyhow::Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, serde_json::to_string_pretty(value)?).with_context(|| format!("write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("rename to {}", path.display()))
}
