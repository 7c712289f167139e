//! Vision per stereo frame (the vision service's pipeline, ONNX Runtime on the CPU): every
//! sub-stage and the total with the configured models at 1 and 2 intra-op threads, and with
//! EfficientNet-B3 as the contact model when its export exists. Baseline in the same run:
//! preprocessing of both views alone (no model). Also the vision load of the lateness part.

use crate::report::{Row, Section};
use crate::{Series, time_each};
use anyhow::Context;
use haptics_lab::twin::mechanics::Simulation;
use haptics_lab::twin::render::StereoRenderer;
use haptics_lab::twin::scenario::Scenario;
use haptics_runtime::config::{Config, ContactModelConfig, VisionConfig};
use haptics_runtime::contract::{STEREO_FRAME_BYTES, VIEW_BYTES, VisionEstimate, vision_stage};
use haptics_runtime::inference::{self, OnnxModel};
use haptics_runtime::vision::{self, Pipeline, View};
use haptics_runtime::vision_config::OptimizationLevel;
use std::collections::HashMap;
use std::path::Path;
use std::time::{Duration, Instant};

pub const BASELINE: &str = "preprocess both views (baseline)";
/// Progress steps of [`run`]: one per condition (configured models at 1 and 2 threads, the other
/// optimisation levels at 1 thread, the quantised models at 1 thread, EfficientNet-B3 at 1 and 2
/// threads).
pub const STEPS: usize = 2 + (OptimizationLevel::ALL.len() - 1) + QUANTISED.len() + 2;
/// Quantised variants timed when their files exist in models/onnx.
const QUANTISED: [&str; 2] = ["int8", "fp16"];

/// `count` stereo frames of the silicone test split, 100 ms of twin time apart: what the service sees.
pub fn render_frames(count: usize) -> anyhow::Result<Vec<Vec<u8>>> {
    let scenario = Scenario::suite("silicone")?;
    let schedule: Vec<u32> =
        scenario.demonstrations().iter().filter(|d| d.split.as_str() == "test").map(|d| d.id).collect();
    let mut sim = Simulation::new(&scenario, &schedule)?;
    let mut renderers: HashMap<usize, StereoRenderer> = HashMap::new();
    let mut frames = Vec::with_capacity(count);
    for i in 0..count {
        sim.advance_to((i as u64 + 1) * 100_000_000);
        let vp = sim.demo().viewpoint;
        let renderer = match renderers.entry(vp) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => {
                e.insert(StereoRenderer::new(sim.viewpoint(), scenario.spec().look, scenario.spec().seed ^ vp as u64)?)
            }
        };
        let mut frame = vec![0u8; STEREO_FRAME_BYTES];
        renderer.render_into(&sim.scene(), &mut frame)?;
        frames.push(frame);
    }
    Ok(frames)
}

fn view(pixels: &[u8]) -> View<'_> {
    View { pixels, width: 960, height: 540, row_stride: 960 * 3 }
}

/// The `[vision]` section of `config` when it names a keypoint model whose files load.
pub fn vision_config(config: &Path) -> anyhow::Result<VisionConfig> {
    let c = Config::load(config).with_context(|| format!("vision models from {}", config.display()))?;
    if vision::setup(&c.vision).is_none() {
        anyhow::bail!(
            "{}: [vision.models.keypoints] is not set, so there is no vision model to time",
            config.display()
        );
    }
    Ok(c.vision)
}

/// The service's pipeline on full frames (no region of interest: every frame costs the same).
fn build(v: &VisionConfig) -> anyhow::Result<Pipeline<OnnxModel>> {
    let mut setup = vision::setup(v).ok_or_else(|| anyhow::anyhow!("the config names no keypoint model"))?;
    setup.roi = None;
    Ok(inference::load_pipeline(setup, v.onnxruntime_library.as_deref(), &mut |_| {})?)
}

pub fn with_threads(v: &VisionConfig, threads: usize) -> VisionConfig {
    let mut v = v.clone();
    if let Some(m) = &mut v.models.keypoints {
        m.threads = threads;
    }
    if let Some(m) = &mut v.models.contact {
        m.threads = threads;
    }
    if let Some(m) = &mut v.models.position {
        m.threads = threads;
    }
    v
}

const STAGES: [(usize, &str); 6] = [
    (vision_stage::PREPROCESS, "preprocess"),
    (vision_stage::KEYPOINTS, "keypoints"),
    (vision_stage::CROP, "crop"),
    (vision_stage::CONTACT, "contact"),
    (vision_stage::POSITION, "position"),
    (vision_stage::TOTAL, "total"),
];

/// Runs the pipeline over the frames; one series per sub-stage (only frames where it ran).
fn measure(
    pipeline: &mut Pipeline<OnnxModel>,
    frames: &[Vec<u8>],
    count: usize,
    budget: Duration,
) -> anyhow::Result<(Vec<Series>, usize)> {
    let mut series: Vec<Series> = STAGES.iter().map(|(_, s)| Series::new(format!("vision.{s}"))).collect();
    let now = haptics_runtime::clock::now_ns;
    for frame in frames.iter().cycle().take(5) {
        let (l, r) = frame.split_at(VIEW_BYTES);
        pipeline.process(&view(l), &view(r), &now, &mut VisionEstimate::default())?;
    }
    let started = Instant::now();
    let mut low_confidence = 0;
    for frame in frames.iter().cycle().take(count) {
        let (l, r) = frame.split_at(VIEW_BYTES);
        let mut est = VisionEstimate::default();
        let outcome = pipeline.process(&view(l), &view(r), &now, &mut est)?;
        low_confidence += outcome.contact_low_confidence as usize;
        for (s, (index, _)) in series.iter_mut().zip(STAGES) {
            if est.stage_ns[index] > 0 {
                s.record_ns(est.stage_ns[index]);
            }
        }
        if started.elapsed() > budget {
            break;
        }
    }
    Ok((series, low_confidence))
}

/// Vision per model and thread count. `efficientnet`: the B3 contact export, when it exists.
pub fn run(
    vision_config: &VisionConfig,
    efficientnet: Option<&Path>,
    frames: &[Vec<u8>],
    count: usize,
    budget: Duration,
    mut progress: impl FnMut(&str),
) -> anyhow::Result<Section> {
    let rt = inference::init_runtime(vision_config.onnxruntime_library.as_deref())?;
    let mut section = Section::new(
        "vision",
        "Vision per stereo frame (2×960×540 RGB), ONNX Runtime CPU",
        &format!(
            "The vision service's pipeline over twin frames (silicone, test split); ONNX Runtime {} ({}). \
             Condition = models, intra-op threads and, where it differs from the config's, the graph \
             optimisation level; full frames (no region of interest). At 30 Hz the frame period is 33.3 ms.",
            rt.library().display(),
            rt.origin()
        ),
    );
    section.notes.push(format!("ONNX Runtime session options ([vision.onnxruntime]): {}", vision_config.onnxruntime));
    section.baseline = Some(BASELINE.into());
    let mut base = build(&with_threads(vision_config, 1))?;
    let mut i = 0;
    let mut failed = None;
    let pre = time_each(BASELINE, 10, count.max(50), || {
        let (l, r) = frames[i % frames.len()].split_at(VIEW_BYTES);
        if let Err(e) = base.preprocess(&view(l), &view(r)) {
            failed = Some(e);
        }
        i += 1;
    });
    if let Some(e) = failed {
        return Err(anyhow::Error::msg(e.to_string()).context("preprocess"));
    }
    drop(base);
    let mut configs: Vec<(String, VisionConfig)> = Vec::new();
    for threads in [1, 2] {
        configs.push((format!("configured models, {threads} thr"), with_threads(vision_config, threads)));
    }
    for level in OptimizationLevel::ALL.into_iter().filter(|l| *l != vision_config.onnxruntime.optimization_level) {
        let mut v = with_threads(vision_config, 1);
        v.onnxruntime.optimization_level = level;
        configs.push((format!("configured models, 1 thr, optimization {}", level.as_str()), v));
    }
    // The quantised models (models/quantize.py) in place of the configured fp32 ones.
    let onnx_dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/onnx");
    for kind in QUANTISED {
        let (kp, contact) =
            (onnx_dir.join(format!("keypoints_{kind}.onnx")), onnx_dir.join(format!("contact_small_cnn_{kind}.onnx")));
        if !(kp.is_file() && contact.is_file()) {
            section.notes.push(format!("{kind} models skipped: no {} / {}", kp.display(), contact.display()));
            continue;
        }
        let mut v = with_threads(vision_config, 1);
        if let Some(m) = &mut v.models.keypoints {
            m.file = kp;
        }
        if let Some(m) = &mut v.models.contact {
            m.file = contact;
        }
        configs.push((format!("{kind} keypoints + contact, 1 thr"), v));
    }
    match efficientnet.filter(|p| p.is_file()) {
        Some(path) => {
            for threads in [1, 2] {
                let mut v = with_threads(vision_config, threads);
                let base_contact = v.models.contact.clone().unwrap_or_default();
                v.models.contact = Some(ContactModelConfig { file: path.to_owned(), threads, ..base_contact });
                configs.push((format!("EfficientNet-B3 contact, {threads} thr"), v));
            }
        }
        None => section.notes.push(
            "EfficientNet-B3 skipped: no models/onnx/contact_efficientnet_b3.onnx (models/train_all.sh produces it; 43 MB, not committed).".into(),
        ),
    }
    for (condition, v) in &configs {
        section.rows.push(Row::of(&pre, None, condition));
        let mut p = build(v)?;
        let (series, low) = measure(&mut p, frames, count, budget)?;
        section.rows.extend(series.iter().filter(|s| !s.hist.is_empty()).map(|s| Row::of(s, None, condition)));
        if low > 0 {
            section.notes.push(format!(
                "{condition}: {low} frames had the crop keypoint below min_keypoint_score (no crop/contact timed)."
            ));
        }
        progress(&format!("vision {condition}"));
    }
    section.compute_ratios();
    Ok(section)
}

/// The vision load of the lateness part: the pipeline on full frames, back to back, until stdin
/// closes or `seconds` pass, placed as the config's `[vision]` places the vision service (`cpu`,
/// `nice`, each model's `threads`). Prints `ready` once the first frame is through.
///
/// Not its `realtime_priority`: a back-to-back loop (the live service runs at the frame rate)
/// at SCHED_FIFO would starve every other task on its core.
pub fn load_worker(config: &Path, seconds: f64) -> anyhow::Result<()> {
    use std::io::Write;
    let v = vision_config(config)?;
    // Before ONNX Runtime starts its threads: they inherit the affinity.
    for refused in haptics_runtime::lifecycle::schedule(v.cpu, None, v.nice).refused {
        eprintln!("[bench vision load] warning: {refused}");
    }
    inference::init_runtime(v.onnxruntime_library.as_deref())?;
    let frames = render_frames(8)?;
    let mut p = build(&v)?;
    let now = haptics_runtime::clock::now_ns;
    let stdin_closed = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stdin_closed.clone();
    std::thread::spawn(move || {
        let _ = std::io::Read::read_to_end(&mut std::io::stdin(), &mut Vec::new());
        flag.store(true, std::sync::atomic::Ordering::Relaxed);
    });
    let started = Instant::now();
    for (i, frame) in frames.iter().cycle().enumerate() {
        let (l, r) = frame.split_at(VIEW_BYTES);
        p.process(&view(l), &view(r), &now, &mut VisionEstimate::default())?;
        if i == 0 {
            println!("ready");
            std::io::stdout().flush()?;
        }
        if stdin_closed.load(std::sync::atomic::Ordering::Relaxed) || started.elapsed().as_secs_f64() > seconds {
            break;
        }
    }
    Ok(())
}
