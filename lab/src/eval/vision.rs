//! `--contact vision`: every evaluated 30 Hz frame is rendered by the twin's stereo renderer and
//! run through the same [`Pipeline`] the vision-inference service runs (models and parameters
//! from `[vision]` of the runtime config). Scores: the paper's Table 1 (contact accuracy,
//! precision, recall, F1 against ‖F_sensor‖ > 0.2 N at capture) and Table 2 (normalised position
//! RMSE per axis against the true tip min–max normalised per demonstration, paper Eq. 4).

use super::CONTACT_THRESHOLD;
use crate::metrics::{MeanStd, contact_scores, mean_std, normalise_min_max, position_rmse};
use crate::twin::mechanics::Simulation;
use crate::twin::render::StereoRenderer;
use crate::twin::scenario::Scenario;
use anyhow::Context;
use haptics_runtime::config::{Config, VisionConfig};
use haptics_runtime::contract::{
    FRAME_HEIGHT_PX, FRAME_WIDTH_PX, STEREO_FRAME_BYTES, VIEW_BYTES, VisionEstimate, vision_flags,
};
use haptics_runtime::inference::{self, OnnxModel};
use haptics_runtime::vision::stereo::StereoCalibration;
use haptics_runtime::vision::{self, Pipeline, PostProcess, View};
use serde_json::{Value, json};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The runtime config whose `[vision]` eval uses without `--config`: the repository's
/// `config/default.toml` (the trained models of `models/onnx/`).
pub fn default_config_path() -> PathBuf {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/default.toml");
    std::fs::canonicalize(&path).unwrap_or(path)
}

/// The `[vision]` section eval runs, checked for what `--contact vision` needs.
pub fn load_config(path: &Path) -> anyhow::Result<VisionConfig> {
    let v = Config::load(path).with_context(|| format!("--contact vision: runtime config {}", path.display()))?.vision;
    let Some(setup) = vision::setup(&v) else {
        anyhow::bail!("--contact vision: {} has no [vision.models.keypoints]", path.display());
    };
    anyhow::ensure!(
        setup.contact.is_some(),
        "--contact vision: {} has no [vision.models.contact] (the contact classifier)",
        path.display()
    );
    anyhow::ensure!(
        setup.position.is_some(),
        "--contact vision: {} has no [vision.models.position] (the normalised position model)",
        path.display()
    );
    let rt = inference::init_runtime(v.onnxruntime_library.as_deref())?;
    eprintln!("eval: ONNX Runtime {} ({})", rt.library().display(), rt.origin());
    for m in [Some(&setup.keypoints), setup.contact.as_ref(), setup.position.as_ref()].into_iter().flatten() {
        eprintln!(
            "eval: {} model {} ({} intra-op thread(s) per worker)",
            m.desc.role,
            m.desc.file.display(),
            m.threads
        );
    }
    Ok(v)
}

/// One worker's models, renderers and stereo calibrations (one per viewpoint), the steps after
/// the models (contact filter, triangulation) and the frame buffer.
pub struct VisionWorker {
    pipeline: Pipeline<OnnxModel>,
    post: PostProcess,
    renderers: HashMap<usize, (StereoRenderer, StereoCalibration)>,
    frame: Vec<u8>,
    /// The demonstration of the last frame: a new one starts the `[vision.roi]` tracking over.
    last_demo: Option<u32>,
}

/// What the pipeline gave for one rendered frame.
#[derive(Debug, Clone, Copy)]
pub struct FrameVision {
    /// Contact probability when the estimate is valid (after `[vision.contact_filter]`).
    pub contact: Option<f64>,
    /// The configured source's normalised position (`[vision.position] source`).
    pub position: Option<[f64; 3]>,
    /// The classifier's own probability, before the filter.
    pub contact_raw: Option<f64>,
    /// The position model's output.
    pub position_model: Option<[f64; 3]>,
    /// The triangulated tip (base frame, m) and its box-normalised value.
    pub tip_m: Option<[f64; 3]>,
    pub position_triangulated: Option<[f64; 3]>,
    /// The tip's height above the tissue from stereo (m).
    pub tip_height_m: Option<f64>,
    /// The pipeline returned an error (nothing valid).
    pub failed: bool,
    /// Measured render (the camera's part) + pipeline time of this frame: its capture →
    /// estimate latency as the live pipeline would see it on this machine.
    pub latency_ns: u64,
}

impl VisionWorker {
    /// Loads the models of `v` (ONNX Runtime was initialised by [`load_config`]). The contact
    /// model always runs: `contact_source` only selects what the live service publishes.
    pub fn new(v: &VisionConfig) -> anyhow::Result<Self> {
        let setup = vision::setup(v).context("no [vision.models.keypoints]")?;
        let pipeline = inference::load_pipeline(setup, v.onnxruntime_library.as_deref(), &mut |_| {})?;
        let post = vision::postprocess(v);
        Ok(Self { pipeline, post, renderers: HashMap::new(), frame: vec![0; STEREO_FRAME_BYTES], last_demo: None })
    }

    /// Renders the simulation's current scene (the camera service's renderer and seed for the
    /// viewpoint) captured at `capture_ns` and runs the pipeline and the steps after it on it,
    /// with the viewpoint's stereo calibration; adds the render and pipeline times.
    pub fn process(
        &mut self,
        scenario: &Scenario,
        sim: &Simulation,
        capture_ns: u64,
        times: &mut Timing,
    ) -> anyhow::Result<FrameVision> {
        let vp = sim.demo().viewpoint;
        if self.last_demo.replace(sim.demo().id) != Some(sim.demo().id) {
            self.pipeline.reset_region_of_interest();
        }
        let (renderer, calibration) = match self.renderers.entry(vp) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => {
                let mut r =
                    StereoRenderer::new(sim.viewpoint(), scenario.spec().look, scenario.spec().seed ^ vp as u64)?;
                r.prepare(scenario.spec().surface_z_m)?;
                let calibration = r.camera().calibration();
                e.insert((r, calibration))
            }
        };
        // Timed from here: a live camera builds its renderers before the run (camera-ingest).
        let t0 = haptics_runtime::clock::now_ns();
        renderer.render_into(&sim.scene(), &mut self.frame)?;
        let t1 = haptics_runtime::clock::now_ns();
        let (l, r) = self.frame.split_at(VIEW_BYTES);
        let (w, h) = (FRAME_WIDTH_PX as usize, FRAME_HEIGHT_PX as usize);
        let view = |pixels| View { pixels, width: w, height: h, row_stride: 3 * w };
        let mut est = VisionEstimate { frame_capture_ns: capture_ns, demo_id: sim.demo().id, ..Default::default() };
        let views = vision::StereoViews { left: view(l), right: view(r) };
        let failed = match self.pipeline.process(&views.left, &views.right, &haptics_runtime::clock::now_ns, &mut est) {
            Ok(_) => false,
            Err(_) => {
                // As the service: a failed frame is published with nothing valid.
                est.flags = 0;
                est.keypoints = Default::default();
                true
            }
        };
        let raw = self.post.apply(&mut est, Some(calibration), Some(views));
        let out = FrameVision {
            contact: est.has(vision_flags::CONTACT_VALID).then_some(est.contact_probability as f64),
            position: est.has(vision_flags::POSITION_VALID).then(|| est.normalised_position.map(f64::from)),
            contact_raw: raw.contact_probability,
            position_model: raw.model_position,
            tip_m: raw.tip_m,
            position_triangulated: raw.tip_normalised,
            tip_height_m: raw.tip_height_m,
            failed,
            latency_ns: 0,
        };
        let t2 = haptics_runtime::clock::now_ns();
        let out = FrameVision { latency_ns: t2 - t0, ..out };
        times.render_ns += t1 - t0;
        times.pipeline_ns += t2 - t1;
        times.frames += 1;
        Ok(out)
    }
}

/// Summed per-frame times of one demonstration.
#[derive(Debug, Clone, Copy, Default)]
pub struct Timing {
    pub frames: u64,
    pub render_ns: u64,
    pub pipeline_ns: u64,
}

/// One evaluated frame, for `vision_frames.csv` (calibration on training/validation demos).
#[derive(Debug, Clone, Copy)]
pub struct FrameRow {
    pub capture_ns: u64,
    pub truth: bool,
    pub contact_raw: Option<f64>,
    pub contact: Option<f64>,
    pub tip_true_m: [f64; 3],
    pub tip_m: Option<[f64; 3]>,
    pub tip_height_m: Option<f64>,
}

/// Estimates and the truth at the same frames.
#[derive(Debug, Clone, Default)]
pub struct Paired {
    pub est: Vec<[f64; 3]>,
    pub truth: Vec<[f64; 3]>,
}

impl Paired {
    fn push(&mut self, est: Option<[f64; 3]>, truth: [f64; 3]) {
        if let Some(e) = est {
            self.est.push(e);
            self.truth.push(truth);
        }
    }

    /// RMSE per axis `[x, y, z]` and overall (the mean of the three axes, as the paper's Table 2).
    fn rmse(&self) -> Option<[f64; 4]> {
        if self.est.is_empty() {
            return None;
        }
        let r = position_rmse(&self.est, &self.truth).ok()?;
        Some([(r.axis[0] + r.axis[1] + r.axis[2]) / 3.0, r.axis[0], r.axis[1], r.axis[2]])
    }
}

/// One demonstration's vision results at the evaluated frames.
#[derive(Debug, Clone, Default)]
pub struct DemoVision {
    /// Whether the demonstration's camera pose is one the models were trained on.
    pub seen_viewpoint: bool,
    /// Per evaluated frame: predicted contact (invalid → false), sensor contact at capture.
    pub predicted: Vec<bool>,
    /// The same from the classifier's own probability (before `[vision.contact_filter]`).
    pub predicted_raw: Vec<bool>,
    pub truth: Vec<bool>,
    pub contact_invalid: usize,
    pub position_invalid: usize,
    pub failed: usize,
    /// Valid position estimates (the configured source) and the true normalised tip at the same
    /// frames.
    pub position_est: Vec<[f64; 3]>,
    pub position_true: Vec<[f64; 3]>,
    /// The position model's and the triangulation's (live box) normalised positions.
    pub by_model: Paired,
    pub by_triangulation: Paired,
    /// The triangulated tip in metres against the true tip (m), for the per-demonstration
    /// min–max normalisation of the paper (offline).
    pub tip_m: Paired,
    pub rows: Vec<FrameRow>,
    pub timing: Timing,
}

/// Accuracy, precision, recall, F1.
pub type ContactRow = [f64; 4];

fn contact_row(predicted: &[bool], truth: &[bool]) -> Option<ContactRow> {
    let s = contact_scores(predicted, truth).ok()?;
    (!truth.is_empty()).then_some([s.accuracy, s.precision, s.recall, s.f1])
}

impl DemoVision {
    /// Adds one evaluated frame: `truth` is sensor contact, `p_hat` the true normalised tip
    /// (paper Eq. 4 over the whole demonstration), `tip_true_m` the true tip.
    pub fn push_frame(
        &mut self,
        capture_ns: u64,
        out: &FrameVision,
        truth: bool,
        p_hat: [f64; 3],
        tip_true_m: [f64; 3],
    ) {
        self.predicted.push(out.contact.is_some_and(|p| p > CONTACT_THRESHOLD));
        self.predicted_raw.push(out.contact_raw.is_some_and(|p| p > CONTACT_THRESHOLD));
        self.truth.push(truth);
        self.contact_invalid += out.contact.is_none() as usize;
        self.position_invalid += out.position.is_none() as usize;
        self.failed += out.failed as usize;
        if let Some(p) = out.position {
            self.position_est.push(p);
            self.position_true.push(p_hat);
        }
        self.by_model.push(out.position_model, p_hat);
        self.by_triangulation.push(out.position_triangulated, p_hat);
        self.tip_m.push(out.tip_m, tip_true_m);
        self.rows.push(FrameRow {
            capture_ns,
            truth,
            contact_raw: out.contact_raw,
            contact: out.contact,
            tip_true_m,
            tip_m: out.tip_m,
            tip_height_m: out.tip_height_m,
        });
    }

    pub fn contact(&self) -> Option<ContactRow> {
        contact_row(&self.predicted, &self.truth)
    }

    /// RMSE per axis `[x, y, z]` and overall (the mean of the three axes, as the paper's Table 2).
    pub fn position(&self) -> Option<[f64; 4]> {
        Paired { est: self.position_est.clone(), truth: self.position_true.clone() }.rmse()
    }

    /// The triangulated tip min–max normalised over this demonstration's own estimates, against
    /// the true tip min–max normalised over the same frames: the paper's offline protocol.
    fn triangulation_offline(&self) -> Option<[f64; 4]> {
        if self.tip_m.est.len() < 2 {
            return None;
        }
        Paired { est: normalise_min_max(&self.tip_m.est), truth: normalise_min_max(&self.tip_m.truth) }.rmse()
    }
}

/// Position RMSE `[overall, x, y, z]` of one source: mean ± std over demonstrations, all and by
/// seen / unseen viewpoint.
#[derive(Debug, Clone, Copy)]
pub struct PositionRow {
    pub all: [Option<MeanStd>; 4],
    pub seen: Option<MeanStd>,
    pub unseen: Option<MeanStd>,
}

fn position_row(demos: &[&DemoVision], rmse: impl Fn(&DemoVision) -> Option<[f64; 4]>) -> PositionRow {
    let rows: Vec<(bool, [f64; 4])> = demos.iter().filter_map(|d| rmse(d).map(|r| (d.seen_viewpoint, r))).collect();
    let overall = |seen: bool| mean_std(rows.iter().filter(|(s, _)| *s == seen).map(|(_, r)| r[0]));
    PositionRow {
        all: std::array::from_fn(|i| mean_std(rows.iter().map(|(_, r)| r[i]))),
        seen: overall(true),
        unseen: overall(false),
    }
}

/// Table 1 and 2 over the test demonstrations.
pub struct VisionSummary {
    pub demos: usize,
    pub frames: usize,
    pub contact_invalid: usize,
    pub position_invalid: usize,
    pub failed: usize,
    /// Over all evaluated frames of all demonstrations.
    pub contact_pooled: Option<ContactRow>,
    /// The same from the classifier's own probability.
    pub contact_raw_pooled: Option<ContactRow>,
    pub contact_per_demo: [Option<MeanStd>; 4],
    /// `[overall, x, y, z]`, mean ± std over demonstrations.
    pub position: [Option<MeanStd>; 4],
    /// The configured source, the position model, the triangulation (live box) and the
    /// triangulation min–max normalised per demonstration (offline).
    pub position_rows: [(&'static str, PositionRow); 4],
    pub render_ms: f64,
    pub pipeline_ms: f64,
}

pub fn summarise(demos: &[&DemoVision]) -> VisionSummary {
    let predicted: Vec<bool> = demos.iter().flat_map(|d| d.predicted.iter().copied()).collect();
    let predicted_raw: Vec<bool> = demos.iter().flat_map(|d| d.predicted_raw.iter().copied()).collect();
    let truth: Vec<bool> = demos.iter().flat_map(|d| d.truth.iter().copied()).collect();
    let per_contact: Vec<ContactRow> = demos.iter().filter_map(|d| d.contact()).collect();
    let configured = position_row(demos, DemoVision::position);
    let timing = demos.iter().fold(Timing::default(), |a, d| Timing {
        frames: a.frames + d.timing.frames,
        render_ns: a.render_ns + d.timing.render_ns,
        pipeline_ns: a.pipeline_ns + d.timing.pipeline_ns,
    });
    let per_frame_ms = |ns: u64| if timing.frames == 0 { 0.0 } else { ns as f64 * 1e-6 / timing.frames as f64 };
    VisionSummary {
        demos: demos.len(),
        frames: truth.len(),
        contact_invalid: demos.iter().map(|d| d.contact_invalid).sum(),
        position_invalid: demos.iter().map(|d| d.position_invalid).sum(),
        failed: demos.iter().map(|d| d.failed).sum(),
        contact_pooled: contact_row(&predicted, &truth),
        contact_raw_pooled: contact_row(&predicted_raw, &truth),
        contact_per_demo: std::array::from_fn(|i| mean_std(per_contact.iter().map(|r| r[i]))),
        position: configured.all,
        position_rows: [
            ("published (configured source)", configured),
            ("position model", position_row(demos, |d| d.by_model.rmse())),
            ("triangulation, live", position_row(demos, |d| d.by_triangulation.rmse())),
            ("triangulation, per-demo min-max", position_row(demos, DemoVision::triangulation_offline)),
        ],
        render_ms: per_frame_ms(timing.render_ns),
        pipeline_ms: per_frame_ms(timing.pipeline_ns),
    }
}

/// Writes every evaluated frame of every demonstration as CSV (for the contact filter's
/// calibration on training/validation demonstrations, `models/calibrate_vision.py`).
pub fn write_frames_csv(path: &Path, demos: &[(u32, &DemoVision)]) -> anyhow::Result<()> {
    use std::fmt::Write as _;
    let mut out = String::from(
        "demo,seen_viewpoint,capture_ns,truth_contact,p_raw,p_filtered,tip_true_x_m,tip_true_y_m,tip_true_z_m,tip_x_m,tip_y_m,tip_z_m,tip_height_m\n",
    );
    let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.6}"));
    for (id, d) in demos {
        for r in &d.rows {
            let t = r.tip_m.map(|t| t.map(Some)).unwrap_or([None; 3]);
            let _ = writeln!(
                out,
                "{id},{},{},{},{},{},{:.6},{:.6},{:.6},{},{},{},{}",
                u8::from(d.seen_viewpoint),
                r.capture_ns,
                u8::from(r.truth),
                opt(r.contact_raw),
                opt(r.contact),
                r.tip_true_m[0],
                r.tip_true_m[1],
                r.tip_true_m[2],
                opt(t[0]),
                opt(t[1]),
                opt(t[2]),
                opt(r.tip_height_m),
            );
        }
    }
    std::fs::write(path, out).with_context(|| format!("write {}", path.display()))
}

/// The paper's Table 1 rows (accuracy, precision, recall, F1; MTurk labels, as our crowd labels):
/// (model, silicone, realistic).
pub(super) const PAPER_TABLE1: [(&str, ContactRow, ContactRow); 2] = [
    ("small CNN", [0.916, 0.992, 0.908, 0.948], [0.848, 0.861, 0.909, 0.882]),
    ("EfficientNet", [0.959, 0.990, 0.960, 0.975], [0.899, 0.873, 0.986, 0.925]),
];
/// The paper's Table 2 FCN row (overall, X, Y, Z): silicone, realistic.
pub(super) const PAPER_TABLE2_FCN: ([f64; 4], [f64; 4]) = ([0.085, 0.047, 0.122, 0.085], [0.088, 0.043, 0.133, 0.087]);

fn pm(m: Option<MeanStd>) -> String {
    m.map_or_else(|| "—".to_owned(), |m| format!("{:.3} ± {:.3}", m.mean, m.std))
}

fn paper_pick<T: Copy>(silicone: T, realistic: T, dataset: &str) -> T {
    if dataset == "realistic" { realistic } else { silicone }
}

/// One table row: a label and four right-aligned cells.
fn print_row(label: &str, cells: [String; 4]) {
    println!("{label:<38} {:>15} {:>15} {:>15} {:>15}", cells[0], cells[1], cells[2], cells[3]);
}

pub fn print(s: &VisionSummary, suite: &str, dataset: &str, stride: usize, config: &Path) {
    println!(
        "\nTable 1 — vision contact detection, {suite} test set ({} frames evaluated, frame stride {stride})",
        s.frames
    );
    println!("{:<38} {:>15} {:>15} {:>15} {:>15}", "source", "accuracy", "precision", "recall", "F1");
    let f = |v: f64| format!("{v:.3}");
    if let Some(r) = s.contact_pooled {
        print_row("this run, all frames", r.map(f));
    }
    if let Some(r) = s.contact_raw_pooled {
        print_row("this run, classifier alone (no filter)", r.map(f));
    }
    print_row("this run, per-demo mean ± std", s.contact_per_demo.map(pm));
    for (model, sil, real) in PAPER_TABLE1 {
        let p = paper_pick(sil, real, dataset);
        println!(
            "{:<38} {:>15} {:>15} {:>15} {:>15}",
            format!("paper {model} (MTurk), {dataset}"),
            f(p[0]),
            f(p[1]),
            f(p[2]),
            f(p[3])
        );
    }
    println!("  Truth: ‖F_sensor‖ > 0.2 N at the frame's capture time; predicted: probability > 0.5.");
    println!(
        "  Invalid contact estimates (crop keypoint below min_keypoint_score, non-finite output, or a failed frame): {} of {} frames, scored as \"no contact\".",
        s.contact_invalid, s.frames
    );
    println!("  Precision is 0 when a set has no predicted contact (F1 then 0).");

    println!("\nTable 2 — normalised position RMSE, {suite} test set (mean ± std over demonstrations)");
    println!("{:<38} {:>15} {:>15} {:>15} {:>15}", "source", "overall", "X", "Y", "Z");
    let p = &s.position;
    print_row("this run (published position)", p.map(pm));
    let with_position = p[0].map_or(0, |m| m.n);
    if with_position < s.demos {
        println!(
            "  Only {with_position} of {} demonstrations have a valid position estimate; the mean is over those.",
            s.demos
        );
    }
    println!(
        "{:<38} {:>15} {:>15} {:>15} {:>15}",
        "  by source (overall RMSE)", "all demos", "seen viewpoints", "unseen", "unseen / seen"
    );
    for (name, row) in &s.position_rows {
        let ratio = match (row.seen, row.unseen) {
            (Some(a), Some(b)) if a.mean > 0.0 => format!("{:.2}", b.mean / a.mean),
            _ => "—".to_owned(),
        };
        println!(
            "{:<38} {:>15} {:>15} {:>15} {:>15}",
            format!("  {name}"),
            pm(row.all[0]),
            pm(row.seen),
            pm(row.unseen),
            ratio
        );
    }
    let fcn = paper_pick(PAPER_TABLE2_FCN.0, PAPER_TABLE2_FCN.1, dataset);
    println!(
        "{:<38} {:>15} {:>15} {:>15} {:>15}",
        format!("paper FCN, {dataset}"),
        f(fcn[0]),
        f(fcn[1]),
        f(fcn[2]),
        f(fcn[3])
    );
    println!(
        "  Truth: the true tip min–max normalised per demonstration (paper Eq. 4); overall = mean of the three axes (as the paper's table)."
    );
    println!(
        "  Frames without a valid position (mean keypoint score below the floor, non-finite, failed): {} of {}, left out.",
        s.position_invalid, s.frames
    );
    println!(
        "  Models and parameters: [vision] of {}; per frame {:.1} ms render + {:.1} ms pipeline; {} frames failed in the pipeline.",
        config.display(),
        s.render_ms,
        s.pipeline_ms,
        s.failed
    );
}

fn ms_json(m: Option<MeanStd>) -> Value {
    m.map_or(json!({"mean": null, "std": null}), |m| json!({"mean": m.mean, "std": m.std}))
}

/// `contact` and `position` of eval.json.
pub fn report_json(s: &VisionSummary, stride: usize, config: &Path) -> (Value, Value) {
    let pooled = s.contact_pooled.map_or([Value::Null, Value::Null, Value::Null, Value::Null], |r| r.map(Value::from));
    let c = &s.contact_per_demo;
    let raw = s.contact_raw_pooled.map(|r| json!({"accuracy": r[0], "precision": r[1], "recall": r[2], "f1": r[3]}));
    let contact = json!({
        "accuracy": pooled[0], "precision": pooled[1], "recall": pooled[2], "f1": pooled[3],
        "per_demo": {"accuracy": ms_json(c[0]), "precision": ms_json(c[1]), "recall": ms_json(c[2]), "f1": ms_json(c[3])},
        "frames": s.frames,
        "invalid_frames": s.contact_invalid,
        "failed_frames": s.failed,
        "invalid_scored_as": "no contact",
        "truth": "sensor |F| > 0.2 N at capture",
        "threshold": 0.5,
        "frame_stride": stride,
        "vision_config": config.display().to_string(),
        "classifier_alone": raw,
        "render_ms_per_frame": s.render_ms,
        "pipeline_ms_per_frame": s.pipeline_ms,
    });
    let p = &s.position;
    let mean = |m: Option<MeanStd>| m.map_or(Value::Null, |m| Value::from(m.mean));
    let by_source: serde_json::Map<String, Value> = s
        .position_rows
        .iter()
        .map(|(name, row)| {
            (
                (*name).to_owned(),
                json!({"overall": ms_json(row.all[0]), "seen_viewpoints": ms_json(row.seen), "unseen_viewpoints": ms_json(row.unseen)}),
            )
        })
        .collect();
    let position = json!({
        "rmse": {"overall": mean(p[0]), "x": mean(p[1]), "y": mean(p[2]), "z": mean(p[3])},
        "rmse_per_demo": {"overall": ms_json(p[0]), "x": ms_json(p[1]), "y": ms_json(p[2]), "z": ms_json(p[3])},
        "overall_is": "mean of the x, y, z RMSE; each RMSE per demonstration, then the mean over demonstrations",
        "invalid_frames": s.position_invalid,
        "demos_with_position": p[0].map_or(0, |m| m.n),
        "by_source": by_source,
    });
    (contact, position)
}

/// Per-demonstration vision values for eval.json's `demos`.
pub fn demo_json(d: &DemoVision) -> Value {
    let c = d.contact();
    let p = d.position();
    json!({
        "frames": d.truth.len(),
        "contact": c.map(|r| json!({"accuracy": r[0], "precision": r[1], "recall": r[2], "f1": r[3]})),
        "position_rmse": p.map(|r| json!({"overall": r[0], "x": r[1], "y": r[2], "z": r[3]})),
        "contact_invalid": d.contact_invalid,
        "position_invalid": d.position_invalid,
        "failed": d.failed,
    })
}
