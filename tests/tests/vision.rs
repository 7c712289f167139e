//! Vision models through ONNX Runtime: model load errors, the pipeline on the hand-made fixtures
//! of `tests/fixtures/make_fixtures.py` (exact answers), and the vision service with
//! `contact_source = "model"` in a real run.

use haptics_runtime::config::{Config, ConfigLoadError};
use haptics_runtime::contract::{STEREO_KEYPOINTS, VIEW_BYTES, VisionEstimate, vision_flags, vision_stage};
use haptics_runtime::inference::{
    self, Dim, Mismatch, ModelDesc, ModelLoadError, OnnxModel, RuntimeInitError, TensorDesc,
};
use haptics_runtime::transport::Endpoint;
use haptics_runtime::vision::{self, Pipeline, View};
use haptics_tests::{Launched, run_observed, scratch_dir, unique_instance, write_config};
use std::path::{Path, PathBuf};
use std::time::Duration;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

fn contact_desc(file: &str) -> ModelDesc {
    ModelDesc {
        role: "contact".into(),
        file: fixtures().join(file),
        inputs: vec![TensorDesc::fixed("crop", &[1, 3, 234, 234])],
        outputs: vec![TensorDesc::fixed("logits", &[1, 2])],
    }
}

fn load_err(desc: &ModelDesc) -> ModelLoadError {
    OnnxModel::load(desc, 1, &Default::default()).expect_err("the model must not load")
}

#[test]
fn a_missing_model_file_is_named() {
    let desc = contact_desc("no_such_model.onnx");
    let err = load_err(&desc);
    assert!(matches!(err, ModelLoadError::Missing { .. }), "{err:?}");
    let text = err.to_string();
    assert!(
        text.contains("contact model") && text.contains("no_such_model.onnx") && text.contains("does not exist"),
        "{text}"
    );
}

#[test]
fn a_model_with_broken_weights_fails_its_probe_at_load() {
    for file in ["contact_nan.onnx", "contact_huge.onnx"] {
        let err = load_err(&contact_desc(file));
        assert!(matches!(err, ModelLoadError::Probe { .. }), "{file}: {err:?}");
        let text = err.to_string();
        assert!(text.contains("contact model") && text.contains(file) && text.contains("probe"), "{text}");
    }
}

#[test]
fn a_corrupt_model_file_is_not_onnx() {
    let err = load_err(&contact_desc("corrupt.onnx"));
    assert!(matches!(err, ModelLoadError::NotOnnx { .. }), "{err:?}");
    let text = err.to_string();
    assert!(text.contains("corrupt.onnx") && text.contains("is not a valid ONNX model"), "{text}");
}

#[test]
fn a_wrong_input_shape_names_the_dim() {
    let err = load_err(&contact_desc("contact_wrong_shape.onnx"));
    let ModelLoadError::Mismatch { mismatch, .. } = &err else { panic!("{err:?}") };
    assert!(matches!(**mismatch, Mismatch::Dim { axis: 2, .. }), "{mismatch:?}");
    let text = err.to_string();
    assert!(text.contains("contact_wrong_shape.onnx"), "{text}");
    assert!(
        text.contains("input `crop` has shape [1, 3, 224, 224], expected [1, 3, 234, 234]: dim 2 is 224, expected 234"),
        "{text}"
    );
}

#[test]
fn a_wrong_output_name_lists_the_model_outputs() {
    let mut desc = contact_desc("contact.onnx");
    desc.outputs[0].name = "probability".into();
    let text = load_err(&desc).to_string();
    assert!(
        text.contains("contact.onnx") && text.contains("has no output named `probability` (its outputs: logits)"),
        "{text}"
    );
}

#[test]
fn wrong_input_name_rank_and_class_count_are_each_named() {
    let mut desc = contact_desc("contact.onnx");
    desc.inputs[0].name = "image".into();
    let text = load_err(&desc).to_string();
    assert!(text.contains("has no input named `image` (its inputs: crop)"), "{text}");

    let mut desc = contact_desc("contact.onnx");
    desc.inputs[0] = TensorDesc::fixed("crop", &[3, 234, 234]);
    let text = load_err(&desc).to_string();
    assert!(text.contains("input `crop` has rank 4 [1, 3, 234, 234], expected rank 3 [3, 234, 234]"), "{text}");

    // A sigmoid1 export configured as softmax2.
    let text = load_err(&contact_desc("contact_sigmoid1.onnx")).to_string();
    assert!(text.contains("output `logits` has shape [1, 1], expected [1, 2]: dim 1 is 1, expected 2"), "{text}");

    // A model with an input the description does not feed.
    let desc = ModelDesc { inputs: vec![], ..contact_desc("contact.onnx") };
    let text = load_err(&desc).to_string();
    assert!(text.contains("takes an input `crop` that the description does not provide"), "{text}");
}

#[test]
fn a_dynamic_batch_accepts_the_described_batch_and_dims_of_any_size_are_read_back() {
    let desc = ModelDesc {
        role: "keypoints".into(),
        file: fixtures().join("keypoints.onnx"),
        inputs: vec![TensorDesc::fixed("image", &[2, 3, 270, 480])],
        outputs: vec![TensorDesc::new("heatmaps", &[Dim::Fixed(2), Dim::Fixed(8), Dim::Any, Dim::Any])],
    };
    let mut model = OnnxModel::load(&desc, 1, &Default::default()).unwrap();
    let input = vec![0.0; 2 * 3 * 270 * 480];
    model.run(&[&input]).unwrap();
    let (shape, values) = model.output(0);
    assert_eq!(shape, &[2, 8, 34, 60]);
    assert_eq!(values.len(), 2 * 8 * 34 * 60);
    // Wrong input length: an error, not a panic.
    let err = model.run(&[&input[1..]]).unwrap_err();
    assert!(err.to_string().contains("input `image` holds 777599 values"), "{err}");
}

#[test]
fn every_onnxruntime_session_option_loads_and_computes_the_same_contact_logits() {
    use haptics_runtime::vision_config::{ExecutionMode, OnnxRuntimeConfig, OptimizationLevel};
    let desc = ModelDesc {
        file: Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/onnx/contact_small_cnn.onnx"),
        ..contact_desc("")
    };
    let input: Vec<f32> = (0..3 * 234 * 234).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
    let logits = |options: &OnnxRuntimeConfig| {
        let mut model = OnnxModel::load(&desc, 1, options).unwrap_or_else(|e| panic!("{options}: {e}"));
        model.run(&[&input]).unwrap();
        model.output(0).1.to_vec()
    };
    let reference = logits(&OnnxRuntimeConfig::default());
    let mut variants: Vec<OnnxRuntimeConfig> = OptimizationLevel::ALL
        .into_iter()
        .map(|optimization_level| OnnxRuntimeConfig { optimization_level, ..Default::default() })
        .collect();
    variants.push(OnnxRuntimeConfig {
        execution_mode: ExecutionMode::Parallel,
        inter_op_threads: 2,
        intra_op_spinning: true,
        inter_op_spinning: true,
        memory_arena: false,
        memory_pattern: false,
        ..Default::default()
    });
    for options in &variants {
        let got = logits(options);
        let worst = got.iter().zip(&reference).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-3, "{options}: logits {got:?} vs {reference:?}");
    }
}

#[test]
fn a_named_library_that_does_not_exist_is_an_error_not_a_fallback() {
    let err = inference::resolve_library(Some(Path::new("/nonexistent/libonnxruntime.so.1.31.1"))).unwrap_err();
    assert!(matches!(err, RuntimeInitError::Missing { origin: inference::LibraryOrigin::Config, .. }), "{err:?}");
    let text = err.to_string();
    assert!(
        text.contains("/nonexistent/libonnxruntime.so.1.31.1") && text.contains("vision.onnxruntime_library"),
        "{text}"
    );
    // Without config and environment the build-time copy is used.
    if std::env::var_os("ORT_DYLIB_PATH").is_none() {
        let (path, origin) = inference::resolve_library(None).expect("runtime/build.rs fetched ONNX Runtime");
        assert_eq!(origin, inference::LibraryOrigin::BuildFetched);
        assert!(path.ends_with("libonnxruntime.so.1.31.1"), "{}", path.display());
    }
}

/// A vision config over the fixtures; relative model paths resolve against the fixtures dir.
fn fixture_config(extra: &str) -> Config {
    let text = format!(
        "[vision]\ncontact_source = \"model\"\n{extra}\n\
         [vision.models.keypoints]\nfile = \"keypoints.onnx\"\n\
         [vision.models.contact]\nfile = \"contact.onnx\"\n\
         [vision.models.position]\nfile = \"position.onnx\"\n"
    );
    Config::from_toml_str(&text, &fixtures().join("fixture-config.toml")).unwrap()
}

fn fixture_pipeline(config: &Config) -> Pipeline<OnnxModel> {
    let setup = vision::setup(&config.vision).unwrap();
    let load = |m: &vision::ModelSetup| OnnxModel::load(&m.desc, m.threads, &m.session).unwrap();
    Pipeline::new(
        setup.params,
        load(&setup.keypoints),
        setup.contact.as_ref().map(load),
        setup.position.as_ref().map(load),
    )
    .unwrap()
}

const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Mean over channels of the ImageNet-normalised value of a uniform grey level.
fn normalised_mean(level: u8) -> f32 {
    (0..3).map(|c| (level as f32 / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c]).sum::<f32>() / 3.0
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// A tight 960×540 RGB view.
fn full_view(pixels: &[u8]) -> View<'_> {
    View { pixels, width: 960, height: 540, row_stride: 960 * 3 }
}

/// Left view uniform grey 128, right view white.
fn process_fixture_frame(pipeline: &mut Pipeline<OnnxModel>) -> VisionEstimate {
    let left = vec![128u8; VIEW_BYTES];
    let right = vec![255u8; VIEW_BYTES];
    let mut est = VisionEstimate::default();
    pipeline.process(&full_view(&left), &full_view(&right), &haptics_runtime::clock::now_ns, &mut est).unwrap();
    est
}

#[test]
fn the_fixture_models_decode_to_the_hand_computed_keypoints_contact_and_position() {
    let config = fixture_config("");
    let mut pipeline = fixture_pipeline(&config);
    let est = process_fixture_frame(&mut pipeline);
    let stdev = 7.2801f32;
    for k in 0..8 {
        // Left (m ≈ 0.235 < 1): the primary cell (6 + 6k, 4 + 3k) with locref ±0.1(k + 1).
        let off = 0.1 * (k + 1) as f32 * stdev;
        let (u, v) = (2.0 * ((6 + 6 * k) as f32 * 8.0 + 4.0 + off), 2.0 * ((4 + 3 * k) as f32 * 8.0 + 4.0 - off));
        let got = est.keypoints[k];
        assert!((got.u_px - u).abs() < 1e-3 && (got.v_px - v).abs() < 1e-3, "left {k}: {got:?} vs ({u}, {v})");
        assert!((got.score - sigmoid(3.0)).abs() < 1e-5, "left {k}: {got:?}");
        // Right (white, m ≈ 2.44 > 1): the second cell (50 − 5k, 30 − 2k), logit 3m, locref 0.
        let got = est.keypoints[8 + k];
        let (u, v) = (2.0 * ((50 - 5 * k) as f32 * 8.0 + 4.0), 2.0 * ((30 - 2 * k) as f32 * 8.0 + 4.0));
        assert!((got.u_px - u).abs() < 1e-3 && (got.v_px - v).abs() < 1e-3, "right {k}: {got:?} vs ({u}, {v})");
        assert!((got.score - sigmoid(3.0 * normalised_mean(255))).abs() < 1e-4, "right {k}: {got:?}");
    }
    // Contact: softmax([0, mean of the normalised crop])[1] on a uniform grey crop.
    assert!(
        est.has(vision_flags::KEYPOINTS_VALID | vision_flags::CONTACT_VALID | vision_flags::POSITION_VALID),
        "flags {:#b}",
        est.flags
    );
    assert!((est.contact_probability - sigmoid(normalised_mean(128))).abs() < 1e-5, "{}", est.contact_probability);
    // Position: (x[0], x[17], 0.5·x[8] + 0.25) = (u_L0 / 960, v_R0 / 540, 0.5·u_L4 / 960 + 0.25).
    let kp = &est.keypoints;
    let want = [kp[0].u_px / 960.0, kp[8].v_px / 540.0, 0.5 * kp[4].u_px / 960.0 + 0.25];
    for (got, want) in est.normalised_position.iter().zip(want) {
        assert!((got - want).abs() < 1e-5, "{:?} vs {want:?}", est.normalised_position);
    }
    for stage in [
        vision_stage::PREPROCESS,
        vision_stage::KEYPOINTS,
        vision_stage::CROP,
        vision_stage::CONTACT,
        vision_stage::POSITION,
    ] {
        assert!(
            est.stage_ns[stage] > 0 && est.stage_ns[stage] <= est.stage_ns[vision_stage::TOTAL],
            "{:?}",
            est.stage_ns
        );
    }
    assert_eq!(est.keypoints.len(), STEREO_KEYPOINTS);
}

#[test]
fn low_keypoint_confidence_invalidates_contact_then_position() {
    // Crop keypoint (left 4) scores sigmoid(3) ≈ 0.953; the mean over 16 is ≈ 0.976.
    let mut pipeline = fixture_pipeline(&fixture_config("min_keypoint_score = 0.96"));
    let est = process_fixture_frame(&mut pipeline);
    assert!(!est.has(vision_flags::CONTACT_VALID) && est.contact_probability == 0.0, "{est:?}");
    assert!(est.has(vision_flags::POSITION_VALID), "{est:?}");
    assert_eq!(est.stage_ns[vision_stage::CONTACT], 0, "the contact model did not run");

    let mut pipeline = fixture_pipeline(&fixture_config("min_keypoint_score = 0.99"));
    let est = process_fixture_frame(&mut pipeline);
    assert!(
        !est.has(vision_flags::CONTACT_VALID)
            && !est.has(vision_flags::POSITION_VALID)
            && !est.has(vision_flags::KEYPOINTS_VALID),
        "{est:?}"
    );
    assert_eq!(est.normalised_position, [0.0; 3]);
}

#[test]
fn a_sigmoid1_contact_model_drops_in_by_config() {
    let text = "[vision]\ncontact_source = \"model\"\n\
                [vision.models.keypoints]\nfile = \"keypoints.onnx\"\n\
                [vision.models.contact]\nfile = \"contact_sigmoid1.onnx\"\noutputs = { logits = \"logits\", activation = \"sigmoid1\" }\n";
    let config = Config::from_toml_str(text, &fixtures().join("x.toml")).unwrap();
    let mut pipeline = fixture_pipeline(&config);
    let est = process_fixture_frame(&mut pipeline);
    assert!((est.contact_probability - sigmoid(normalised_mean(128))).abs() < 1e-5);
    assert!(!est.has(vision_flags::POSITION_VALID), "no position model configured");
}

fn config_problems(text: &str) -> Vec<String> {
    match Config::from_toml_str(text, &fixtures().join("x.toml")) {
        Err(ConfigLoadError::Invalid { problems, .. }) => problems.into_iter().map(|p| p.to_string()).collect(),
        other => panic!("expected problems, got {other:?}"),
    }
}

#[test]
fn vision_config_problems_name_their_keys() {
    let problems = config_problems("[vision]\ncontact_source = \"model\"\nmin_keypoint_score = 1.5\n");
    assert!(problems.iter().any(|p| p.starts_with("vision.min_keypoint_score:")), "{problems:?}");
    assert!(
        problems
            .iter()
            .any(|p| p.starts_with("vision.contact_source:") && p.contains("needs [vision.models.keypoints]")),
        "{problems:?}"
    );
    let problems = config_problems(
        "[vision.models.keypoints]\nfile = \"missing.onnx\"\nsize = [256, 480]\nnormalisation = \"imagenett\"\nthreads = 0\n\
         [vision.models.contact]\nfile = \"contact.onnx\"\nsize = [600, 234]\nnormalisation = { mean = [0.5, 0.5, 0.5], std = [0.0, 1.0, 1.0] }\n",
    );
    for key in [
        "vision.models.keypoints.file:",
        "vision.models.keypoints.size:",
        "vision.models.keypoints.normalisation:",
        "vision.models.keypoints.threads:",
        "vision.models.contact.size:",
        "vision.models.contact.normalisation.std[0]:",
    ] {
        assert!(problems.iter().any(|p| p.starts_with(key)), "{key} not in {problems:?}");
    }
    assert!(problems.iter().any(|p| p.contains("missing.onnx is not a file")), "{problems:?}");
}

/// A run with the twin's kinematics, a test-pattern camera and the fixture models.
fn model_run_config(dir: &Path, instance: &str, vision_extra: &str) -> PathBuf {
    let f = fixtures();
    write_config(
        dir,
        "run.toml",
        &format!(
            "[run]\ninstance = \"{instance}\"\n[camera]\nsource = \"test-pattern\"\n\
             [vision]\ncontact_source = \"model\"\nmin_keypoint_score = 0.1\n{vision_extra}\n\
             [vision.models.keypoints]\nfile = \"{}\"\n[vision.models.contact]\nfile = \"{}\"\n[vision.models.position]\nfile = \"{}\"\n",
            f.join("keypoints.onnx").display(),
            f.join("contact.onnx").display(),
            f.join("position.onnx").display()
        ),
    )
}

#[test]
fn the_vision_service_runs_the_models_and_publishes_estimates_with_stage_timings() {
    let dir = scratch_dir("vision-model");
    let instance = unique_instance("vmodel");
    let config = model_run_config(&dir, &instance, "");
    let report = dir.join("report");
    let endpoint = Endpoint::open(&instance, "observer").unwrap();
    let estimates = endpoint.subscriber::<VisionEstimate>().unwrap();
    let mut seen = Vec::new();
    let (code, output) = run_observed(
        &["run", "--config", config.to_str().unwrap(), "--report", report.to_str().unwrap(), "--duration", "4"],
        Duration::from_secs(90),
        Duration::from_millis(2),
        || {
            estimates.drain(|e| seen.push(*e)).unwrap();
        },
    );
    assert_eq!(code, 0, "launcher output:\n{output}");
    assert!(output.contains("keypoints model") && output.contains("ONNX Runtime"), "{output}");
    assert!(seen.len() > 10, "{} estimates\n{output}", seen.len());
    for e in &seen {
        assert!(e.has(vision_flags::CONTACT_VALID | vision_flags::POSITION_VALID), "{e:?}");
        assert!(!e.has(vision_flags::CONTACT_FROM_GROUND_TRUTH));
        assert!((0.0..=1.0).contains(&e.contact_probability));
        for stage in [
            vision_stage::PREPROCESS,
            vision_stage::KEYPOINTS,
            vision_stage::CROP,
            vision_stage::CONTACT,
            vision_stage::POSITION,
        ] {
            assert!(e.stage_ns[stage] > 0, "stage {stage} untimed: {:?}", e.stage_ns);
        }
        assert!(e.stage_ns[vision_stage::TOTAL] >= e.stage_ns[..vision_stage::TOTAL].iter().sum::<u64>());
        assert!(e.received_ns + e.stage_ns[vision_stage::TOTAL] <= e.published_ns);
    }
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(report.join("summary.json")).unwrap()).unwrap();
    for stage in
        ["vision.preprocess", "vision.keypoints", "vision.crop", "vision.contact", "vision.position", "vision.total"]
    {
        assert!(summary["stages"][stage]["count"].as_u64().unwrap_or(0) > 10, "{stage} in {summary}");
    }
    assert_eq!(summary["counters"]["frames_failed"], 0, "{summary}");
    assert_eq!(summary["counters"]["frame_read_in_shared_memory"], 1);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_run_with_a_wrong_model_or_library_fails_at_start_naming_the_file_and_the_mismatch() {
    let dir = scratch_dir("vision-bad");
    let f = fixtures();
    for (tag, extra, needles) in [
        (
            "badlib",
            format!("onnxruntime_library = \"{}\"", f.join("corrupt.onnx").display()),
            vec!["vision-inference", "corrupt.onnx (from vision.onnxruntime_library) cannot be loaded"],
        ),
        (
            "badshape",
            String::new(),
            vec![
                "vision-inference",
                "contact_wrong_shape.onnx does not match its description",
                "dim 2 is 224, expected 234",
            ],
        ),
    ] {
        let instance = unique_instance(tag);
        let config = model_run_config(&dir, &instance, &extra);
        if tag == "badshape" {
            let text = std::fs::read_to_string(&config).unwrap().replace("contact.onnx", "contact_wrong_shape.onnx");
            std::fs::write(&config, text).unwrap();
        }
        let run = Launched::start(&["run", "--config", config.to_str().unwrap(), "--duration", "3"]);
        let (code, output) = run.finish(Duration::from_secs(60));
        assert_ne!(code, 0, "{tag}: the run must fail:\n{output}");
        for needle in needles {
            assert!(output.contains(needle), "{tag}: `{needle}` not in:\n{output}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The trained models of `models/onnx/` (branch `train`), or None with a note when absent.
fn trained_vision_config() -> Option<haptics_runtime::config::VisionConfig> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_owned();
    let onnx = root.join("models/onnx");
    let files = ["keypoints.onnx", "position_fcn.onnx"];
    if let Some(missing) = files.iter().find(|f| !onnx.join(f).is_file()) {
        eprintln!("note: trained model {missing} not in models/onnx; accuracy check skipped");
        return None;
    }
    let mut text = format!(
        "[vision]\n[vision.models.keypoints]\nfile = \"{}\"\n[vision.models.position]\nfile = \"{}\"\n",
        onnx.join("keypoints.onnx").display(),
        onnx.join("position_fcn.onnx").display()
    );
    let contact = onnx.join("contact_small_cnn.onnx");
    if contact.is_file() {
        text = text.replace("[vision]\n", "[vision]\ncontact_source = \"model\"\n");
        text.push_str(&format!("[vision.models.contact]\nfile = \"{}\"\n", contact.display()));
    } else {
        eprintln!("note: models/onnx/contact_small_cnn.onnx absent; contact F1 not checked");
    }
    Some(Config::from_toml_str(&text, &root.join("config/trained.toml")).unwrap().vision)
}

/// Accuracy of the Rust pipeline with the trained models on frames rendered now by the twin
/// (silicone suite, test split: demonstrations and viewpoints unseen in training).
#[derive(Debug, Default)]
struct Accuracy {
    frames: usize,
    keypoint_errors_px: Vec<f32>,
    /// (predicted, true) per frame with a valid contact estimate.
    contact: Vec<(bool, bool)>,
    /// Sum of the probability and count, for frames truly out of / in contact.
    contact_p_by_truth: [(f64, usize); 2],
    /// (predicted, true) with the crop centred on the true keypoint 4 (isolates the classifier).
    contact_true_crop: Vec<(bool, bool)>,
    contact_invalid: usize,
    /// Per demonstration: RMSE of the normalised position per axis, averaged over the axes.
    position_rmse: Vec<f64>,
    /// The same with the true keypoints as the position model's input (isolates the model).
    position_rmse_true_keypoints: Vec<f64>,
}

fn measure_trained(every_nth_frame: usize) -> Option<Accuracy> {
    use haptics_lab::twin::mechanics::Simulation;
    use haptics_lab::twin::render::StereoRenderer;
    use haptics_lab::twin::scenario::Scenario;
    let v = trained_vision_config()?;
    let position_setup = vision::setup(&v).unwrap().position.unwrap();
    let mut contact_model =
        vision::setup(&v).unwrap().contact.map(|c| OnnxModel::load(&c.desc, 1, &c.session).unwrap());
    let mut crop = vec![0.0f32; 3 * 234 * 234];
    let mut position_model = OnnxModel::load(&position_setup.desc, 1, &position_setup.session).unwrap();
    let mut pipeline = fixture_pipeline(&Config { vision: v, ..Config::default() });
    let scenario = Scenario::suite("silicone").unwrap();
    let mut acc = Accuracy::default();
    let mut frame = vec![0u8; haptics_runtime::contract::STEREO_FRAME_BYTES];
    for demo in scenario.demonstrations().iter().filter(|d| d.split.as_str() == "test") {
        let mut sim = Simulation::new(&scenario, &[demo.id]).unwrap();
        let mut renderer =
            StereoRenderer::new(sim.viewpoint(), scenario.spec().look, scenario.spec().seed ^ demo.viewpoint as u64)
                .unwrap();
        let period_ns = 1_000_000_000 / 30;
        let frames = (demo.duration_ns / period_ns) as usize;
        // Pass 1: the tip at every 30 Hz frame, for the per-demonstration min–max (paper Eq. 4).
        let mut tips = Vec::with_capacity(frames);
        for i in 0..frames {
            tips.push(sim.advance_to(i as u64 * period_ns).tip_pos_m);
        }
        let lo: [f64; 3] = std::array::from_fn(|a| tips.iter().map(|t| t[a]).fold(f64::INFINITY, f64::min));
        let hi: [f64; 3] = std::array::from_fn(|a| tips.iter().map(|t| t[a]).fold(f64::NEG_INFINITY, f64::max));
        // Pass 2: render every nth frame and run the pipeline.
        let mut sim = Simulation::new(&scenario, &[demo.id]).unwrap();
        let (mut sq, mut n, mut sq_true) = ([0.0f64; 3], 0usize, [0.0f64; 3]);
        for i in (0..frames).step_by(every_nth_frame) {
            let sample = *sim.advance_to(i as u64 * period_ns);
            let truth = renderer.render_into(&sim.scene(), &mut frame).unwrap();
            let (l, r) = frame.split_at(VIEW_BYTES);
            let mut est = VisionEstimate::default();
            pipeline.process(&full_view(l), &full_view(r), &haptics_runtime::clock::now_ns, &mut est).unwrap();
            acc.frames += 1;
            for (got, want) in est.keypoints.iter().zip(&truth) {
                if want.score > 0.0 {
                    acc.keypoint_errors_px
                        .push(((got.u_px - want.u_px).powi(2) + (got.v_px - want.v_px).powi(2)).sqrt());
                }
            }
            let in_contact = sample.sensor_force_n.iter().map(|f| f * f).sum::<f64>().sqrt() > 0.2;
            if est.has(vision_flags::CONTACT_VALID) {
                acc.contact.push((est.contact_probability >= 0.5, in_contact));
                let slot = &mut acc.contact_p_by_truth[in_contact as usize];
                slot.0 += est.contact_probability as f64;
                slot.1 += 1;
            }
            if let Some(model) = contact_model.as_mut() {
                let k = truth[haptics_runtime::contract::CROP_KEYPOINT];
                let rect = vision::preprocess::crop_rect(k.u_px, k.v_px, 234, 234, 960, 540);
                vision::preprocess::crop_into(
                    &full_view(l),
                    rect,
                    &vision::preprocess::Normalisation::IMAGENET,
                    &mut crop,
                )
                .unwrap();
                model.run(&[&crop]).unwrap();
                let p = vision::decode::contact_probability(model.output(0).1, true).unwrap();
                acc.contact_true_crop.push((p >= 0.5, in_contact));
            } else {
                acc.contact_invalid += 1;
            }
            if est.has(vision_flags::POSITION_VALID) {
                let mut features = [0.0f32; 32];
                vision::decode::position_features(&truth, 960.0, 540.0, &mut features);
                position_model.run(&[&features]).unwrap();
                let from_truth = position_model.output(0).1;
                for a in 0..3 {
                    let want = (sample.tip_pos_m[a] - lo[a]) / (hi[a] - lo[a]).max(1e-12);
                    sq[a] += (est.normalised_position[a] as f64 - want).powi(2);
                    sq_true[a] += (from_truth[a] as f64 - want).powi(2);
                }
                n += 1;
            }
        }
        if n > 0 {
            // Per axis, then the mean of the three axes (as the paper's table and models/results).
            let rmse = |sq: [f64; 3]| sq.iter().map(|s| (s / n as f64).sqrt()).sum::<f64>() / 3.0;
            acc.position_rmse.push(rmse(sq));
            acc.position_rmse_true_keypoints.push(rmse(sq_true));
        }
    }
    Some(acc)
}

fn f1(pairs: &[(bool, bool)]) -> f64 {
    let tp = pairs.iter().filter(|(p, t)| *p && *t).count() as f64;
    let fp = pairs.iter().filter(|(p, t)| *p && !*t).count() as f64;
    let fneg = pairs.iter().filter(|(p, t)| !*p && *t).count() as f64;
    if tp == 0.0 { 0.0 } else { 2.0 * tp / (2.0 * tp + fp + fneg) }
}

#[test]
fn trained_models_on_freshly_rendered_test_demonstrations() {
    let Some(acc) = measure_trained(25) else { return };
    let mut errs = acc.keypoint_errors_px.clone();
    errs.sort_by(f32::total_cmp);
    let median = errs[errs.len() / 2];
    let p90 = errs[errs.len() * 9 / 10];
    let pos = acc.position_rmse.iter().sum::<f64>() / acc.position_rmse.len().max(1) as f64;
    let pos_true = acc.position_rmse_true_keypoints.iter().sum::<f64>() / acc.position_rmse.len().max(1) as f64;
    eprintln!(
        "trained models on {} fresh test frames: keypoint error median {median:.1} px, p90 {p90:.1} px; position RMSE (mean over {} demos) {pos:.3} ({pos_true:.3} from the true keypoints); contact F1 {:.3} on {} frames ({} without a contact estimate)",
        acc.frames,
        acc.position_rmse.len(),
        f1(&acc.contact),
        acc.contact.len(),
        acc.contact_invalid
    );
    let [out, inside] = acc.contact_p_by_truth;
    eprintln!("contact F1 with the crop at the true keypoint 4: {:.3}", f1(&acc.contact_true_crop));
    eprintln!(
        "contact: {} frames truly in contact (mean p {:.3}), {} not (mean p {:.3})",
        inside.1,
        inside.0 / inside.1.max(1) as f64,
        out.1,
        out.0 / out.1.max(1) as f64
    );
    assert!(acc.frames > 100, "{acc:?}");
    // Thresholds: the measured values of the committed models with margin (see the comments).
    assert!(median < KEYPOINT_MEDIAN_PX_MAX, "keypoint median error {median} px");
    assert!(pos < POSITION_RMSE_MAX, "normalised position RMSE {pos}");
    if !acc.contact.is_empty() {
        let [out, inside] = acc.contact_p_by_truth;
        let separation = inside.0 / inside.1.max(1) as f64 - out.0 / out.1.max(1) as f64;
        assert!(
            separation > CONTACT_SEPARATION_MIN,
            "mean contact probability in contact − out of contact = {separation}"
        );
        assert!(f1(&acc.contact) >= CONTACT_F1_MIN, "contact F1 {}", f1(&acc.contact));
    }
}

// Measured with the committed models (keypoints.onnx, contact_small_cnn.onnx with its calibrated
// threshold, position_fcn.onnx) through this Rust pipeline on 1199 frames of the 22 silicone test
// demonstrations (every 25th frame of the 40-50 s demonstrations): keypoint median error 3.5 px
// (p90 9.0 px); normalised position RMSE 0.233 from predicted keypoints (0.232 from the true
// keypoints; the training pipeline's own figure: 0.232); contact F1 0.936 (0.939 with the crop at
// the true keypoint 4), mean p 0.870 in contact vs 0.211 out. The contact model fine-tuned on dense
// labels (models/README.md) scores F1 0.917 here (0.921 at the true keypoint 4), mean p 0.932 in
// contact vs 0.164 out: fewer late onsets, more early positives, better forces (eval). The shipped
// model (session 13: fine-tuned with scale augmentation, its threshold chosen on every validation
// frame) scores F1 0.930 here (0.928 at the true keypoint 4), mean p 0.914 in contact vs 0.111 out.
// Thresholds leave a margin for float and scheduling differences, not for a worse model.
const KEYPOINT_MEDIAN_PX_MAX: f32 = 5.0;
const POSITION_RMSE_MAX: f64 = 0.27;
const CONTACT_SEPARATION_MIN: f64 = 0.5;
const CONTACT_F1_MIN: f64 = 0.90;
