//! Vision latency per stereo frame (the vision service's pipeline, ONNX Runtime on the CPU):
//! every sub-stage and the total, p50/p99, with the configured models at 1 and 2 intra-op
//! threads, and again with EfficientNet-B3 as the contact model. Baseline in the same run:
//! preprocessing of both views alone (no model).
//!
//! Frames are rendered up front by the twin (silicone suite, test split), so their content is what
//! the service sees; the pipeline then loops over them.
//!
//! `cargo run --release -p haptics-bench --bin bench-vision [-- --config config/default.toml --frames 200]`

use clap::Parser;
use haptics_bench::{Series, print_table, time_each};
use haptics_lab::twin::mechanics::Simulation;
use haptics_lab::twin::render::StereoRenderer;
use haptics_lab::twin::scenario::Scenario;
use haptics_runtime::config::{Config, ContactModelConfig, VisionConfig};
use haptics_runtime::contract::{STEREO_FRAME_BYTES, VIEW_BYTES, VisionEstimate, vision_stage};
use haptics_runtime::inference::{self, OnnxModel};
use haptics_runtime::vision::{self, Pipeline, View};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

#[derive(Parser)]
struct Args {
    /// Config whose `[vision]` names the models (default: config/default.toml when its models
    /// exist, else the test fixtures).
    #[arg(long)]
    config: Option<PathBuf>,
    /// EfficientNet-B3 contact export (default: models/onnx/contact_efficientnet_b3.onnx; it is
    /// produced by models/train_all.sh and not committed, 43 MB).
    #[arg(long)]
    efficientnet: Option<PathBuf>,
    /// Timed frames per configuration.
    #[arg(long, default_value_t = 200)]
    frames: usize,
    /// Upper bound on the time spent per configuration.
    #[arg(long, default_value_t = 60.0)]
    max_seconds_per_config: f64,
}

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("workspace root").to_owned()
}

/// `count` stereo frames of the silicone test split, 100 ms of twin time apart.
fn render_frames(count: usize) -> anyhow::Result<Vec<Vec<u8>>> {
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

fn build(v: &VisionConfig) -> anyhow::Result<Pipeline<OnnxModel>> {
    let setup = vision::setup(v).ok_or_else(|| anyhow::anyhow!("the config names no keypoint model"))?;
    let load = |m: &vision::ModelSetup| OnnxModel::load(&m.desc, m.threads);
    let kp = load(&setup.keypoints)?;
    let contact = setup.contact.as_ref().map(load).transpose()?;
    let position = setup.position.as_ref().map(load).transpose()?;
    Pipeline::new(setup.params, kp, contact, position).map_err(anyhow::Error::msg)
}

fn with_threads(v: &VisionConfig, threads: usize) -> VisionConfig {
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
    label: &str,
    pipeline: &mut Pipeline<OnnxModel>,
    frames: &[Vec<u8>],
    count: usize,
    budget: Duration,
) -> anyhow::Result<Vec<Series>> {
    let mut series: Vec<Series> = STAGES.iter().map(|(_, s)| Series::new(format!("{label}: {s}"))).collect();
    let now = haptics_runtime::clock::now_ns;
    for frame in frames.iter().cycle().take(10) {
        let (l, r) = frame.split_at(VIEW_BYTES);
        pipeline.process(&view(l), &view(r), &now, &mut VisionEstimate::default())?;
    }
    let started = Instant::now();
    let mut low = 0;
    for frame in frames.iter().cycle().take(count) {
        let (l, r) = frame.split_at(VIEW_BYTES);
        let mut est = VisionEstimate::default();
        let outcome = pipeline.process(&view(l), &view(r), &now, &mut est)?;
        low += outcome.contact_low_confidence as usize;
        for (s, (index, _)) in series.iter_mut().zip(STAGES) {
            if est.stage_ns[index] > 0 {
                s.record_ns(est.stage_ns[index]);
            }
        }
        if started.elapsed() > budget {
            break;
        }
    }
    if low > 0 {
        println!("{label}: {low} frames had the crop keypoint below min_keypoint_score (no crop/contact timed)");
    }
    Ok(series)
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let root = workspace();
    let config_path = args.config.clone().unwrap_or_else(|| root.join("config/default.toml"));
    let mut config = match Config::load(&config_path) {
        Ok(c) => Some(c),
        Err(e) => {
            println!("note: {e}");
            None
        }
    };
    if let Some(c) = &config
        && vision::setup(&c.vision).is_none()
    {
        config = None;
    }
    let (vision_config, source) = match config {
        Some(c) => (c.vision, config_path.display().to_string()),
        None => {
            let text = "[vision]\ncontact_source = \"model\"\n[vision.models.keypoints]\nfile = \"keypoints.onnx\"\n\
                        [vision.models.contact]\nfile = \"contact.onnx\"\n[vision.models.position]\nfile = \"position.onnx\"\n";
            let c = Config::from_toml_str(text, &root.join("tests/fixtures/bench.toml"))?;
            println!(
                "note: {} has no usable models; timing the test fixtures (tiny graphs, not the trained models)",
                config_path.display()
            );
            (c.vision, "tests/fixtures".to_owned())
        }
    };
    let rt = inference::init_runtime(vision_config.onnxruntime_library.as_deref())?;
    println!("ONNX Runtime: {} ({}); models from {source}", rt.library().display(), rt.origin());
    println!("rendering {} twin frames (silicone, test split)…", 30);
    let frames = render_frames(30)?;
    let budget = Duration::from_secs_f64(args.max_seconds_per_config);

    let mut rows: Vec<Series> = Vec::new();
    let mut base = build(&with_threads(&vision_config, 1))?;
    let mut i = 0;
    rows.push(time_each("preprocess both views (baseline)", 20, args.frames.max(100), || {
        let (l, r) = frames[i % frames.len()].split_at(VIEW_BYTES);
        base.preprocess(&view(l), &view(r)).expect("preprocess");
        i += 1;
    }));
    drop(base);
    for threads in [1, 2] {
        let mut p = build(&with_threads(&vision_config, threads))?;
        rows.extend(measure(&format!("default, {threads} thr"), &mut p, &frames, args.frames, budget)?);
    }
    let effnet = args
        .efficientnet
        .clone()
        .or_else(|| [root.join("models/onnx/contact_efficientnet_b3.onnx")].into_iter().find(|p| p.is_file()));
    match effnet {
        Some(path) if path.is_file() => {
            for threads in [1, 2] {
                let mut v = with_threads(&vision_config, threads);
                let base_contact = v.models.contact.clone().unwrap_or_default();
                v.models.contact = Some(ContactModelConfig { file: path.clone(), threads, ..base_contact });
                let mut p = build(&v)?;
                rows.extend(measure(&format!("EfficientNet-B3, {threads} thr"), &mut p, &frames, args.frames, budget)?);
            }
        }
        _ => println!(
            "skipped EfficientNet-B3: no models/onnx/contact_efficientnet_b3.onnx (produce it with models/train_all.sh, or pass --efficientnet FILE)"
        ),
    }
    let refs: Vec<&Series> = rows.iter().filter(|s| !s.hist.is_empty()).collect();
    print_table(
        "vision per stereo frame (2×960×540 RGB), ONNX Runtime CPU",
        &refs,
        Some("preprocess both views (baseline)"),
    );
    println!(
        "frame period at 30 Hz: 33.3 ms; a total above it means the service skips frames (it always takes the newest)"
    );
    Ok(())
}
