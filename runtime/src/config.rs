//! The runtime's TOML config: one file describes a whole run (every key is documented in
//! `config/README.md`). Unknown keys are errors; every value is range-checked NaN-proof, and all
//! problems are reported at once with their key paths before anything starts.

use crate::estimation::{EstimatorParams, ShapingParams};
use crate::kinematics::psm::{Arm, Tool};
use crate::validate::{Problem, Problems};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub mod gstreamer;

/// Failure to load a config file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigLoadError {
    #[error("cannot read config {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("config {path} {source}")]
    NotUtf8 { path: PathBuf, source: crate::validate::NotUtf8 },
    #[error("config {path} does not parse: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("config {path} has {} problem(s):\n{}", problems.len(), problems.iter().map(|p| format!("  - {p}")).collect::<Vec<_>>().join("\n"))]
    Invalid { path: PathBuf, problems: Vec<Problem> },
}

/// A whole run.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    #[serde(default)]
    pub run: RunConfig,
    #[serde(default)]
    pub twin: TwinConfig,
    #[serde(default)]
    pub camera: CameraConfig,
    #[serde(default)]
    pub vision: VisionConfig,
    #[serde(default)]
    pub kinematics: KinematicsConfig,
    #[serde(default)]
    pub force: ForceConfig,
    /// `[display]`: the display-output process.
    #[serde(default)]
    pub display: crate::output_config::DisplayConfig,
    /// `[[output]]`: the devices display-output drives (none: it idles).
    #[serde(default, rename = "output")]
    pub output: Vec<crate::output_config::OutputConfig>,
    /// `[bridge]`: the bridge to other hosts over Zenoh (absent: none is started).
    #[serde(default)]
    pub bridge: Option<crate::bridge_config::BridgeConfig>,
    /// `[part.<name>]`: one host's share of a split deployment, chosen with `--part <name>`.
    #[serde(default)]
    pub part: BTreeMap<String, crate::bridge_config::PartConfig>,
}

/// `[run]`: the launcher.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Shared-memory namespace of this run (iceoryx2 prefix); parallel runs need distinct names.
    pub instance: String,
    /// Stop after this many seconds (absent: run until SIGINT/SIGTERM).
    pub duration_s: Option<f64>,
    /// How long each service may take to report ready.
    pub ready_timeout_s: f64,
    /// How long each service may take to stop after SIGTERM before it is killed.
    pub stop_timeout_s: f64,
    /// `[run.supervision]`: what the launcher watches and does when a service fails.
    pub supervision: SupervisionConfig,
    /// The services this host starts ([`PIPELINE_SERVICES`] by default); the others run on
    /// another host and reach this one through `[bridge]`.
    pub services: Vec<String>,
}

/// Every service of the pipeline, in start order.
pub const PIPELINE_SERVICES: [&str; 5] =
    ["kinematics", "camera-ingest", "vision-inference", "display-output", "force-synthesis"];

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            instance: "haptics".into(),
            duration_s: None,
            ready_timeout_s: 30.0,
            stop_timeout_s: 5.0,
            supervision: SupervisionConfig::default(),
            services: PIPELINE_SERVICES.map(String::from).to_vec(),
        }
    }
}

/// What the launcher does when a service dies, stops (SIGSTOP) or becomes a zombie.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OnFailure {
    /// Name the service and the reason in one line, stop the run (force fades to zero), exit 1.
    #[default]
    Stop,
    /// Kill what is left of the service (a stopped one gets SIGKILL), wait the back-off, start
    /// it again on the run's epoch and let it rejoin; force-synthesis keeps running and fades
    /// on the fault until the new process publishes. After `max_restarts`, as `Stop`.
    Restart,
}

/// The services whose failure may be answered by a restart. force-synthesis is not among them:
/// it is the force path itself, and its death is what the displays' watchdogs zero on.
pub const RESTARTABLE_SERVICES: [&str; 5] =
    ["kinematics", "camera-ingest", "vision-inference", "display-output", "bridge"];

/// `[run.supervision]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisionConfig {
    /// Policy on a failed service, for every service not named in `services`.
    pub on_failure: OnFailure,
    /// Per-service policy, e.g. `vision-inference = "restart"` (keys: [`RESTARTABLE_SERVICES`]
    /// and `force-synthesis`, which only takes `"stop"`).
    pub services: BTreeMap<String, OnFailure>,
    /// Restarts allowed per service over the run; one more failure stops the run.
    pub max_restarts: u32,
    /// Wait before the first restart of a service; doubles with each further restart of it.
    pub restart_backoff_ms: f64,
    /// Upper bound of the doubling back-off.
    pub max_backoff_ms: f64,
    /// The launcher checks every service's process state this often.
    pub poll_ms: f64,
}

impl Default for SupervisionConfig {
    fn default() -> Self {
        Self {
            on_failure: OnFailure::Stop,
            services: BTreeMap::new(),
            max_restarts: 3,
            restart_backoff_ms: 100.0,
            max_backoff_ms: 5000.0,
            poll_ms: 1.0,
        }
    }
}

impl SupervisionConfig {
    /// The policy for `service`: its own entry, else `on_failure`; force-synthesis always stops.
    pub fn policy(&self, service: &str) -> OnFailure {
        if !RESTARTABLE_SERVICES.contains(&service) {
            return OnFailure::Stop;
        }
        self.services.get(service).copied().unwrap_or(self.on_failure)
    }

    /// The back-off before restart number `restart` (1-based) of a service.
    pub fn backoff_ms(&self, restart: u32) -> f64 {
        let doublings = restart.saturating_sub(1).min(30);
        (self.restart_backoff_ms * f64::from(1u32 << doublings)).min(self.max_backoff_ms)
    }

    fn validate(&self, p: &mut Problems) {
        p.range("run.supervision.poll_ms", self.poll_ms, 0.1, 1000.0);
        p.range("run.supervision.restart_backoff_ms", self.restart_backoff_ms, 0.0, 60_000.0);
        p.range("run.supervision.max_backoff_ms", self.max_backoff_ms, 0.0, 600_000.0);
        if self.max_restarts > 1000 {
            p.push("run.supervision.max_restarts", format!("{} is out of range 0..=1000", self.max_restarts));
        }
        for (service, policy) in &self.services {
            let key = format!("run.supervision.services.{service}");
            if service == "force-synthesis" {
                if *policy == OnFailure::Restart {
                    p.push(
                        &key,
                        "force-synthesis cannot be restarted: it is the force path, and the displays \
                         zero on its loss; use \"stop\"",
                    );
                }
            } else if !RESTARTABLE_SERVICES.contains(&service.as_str()) {
                p.push(
                    &key,
                    format!(
                        "unknown service `{service}`; expected one of {}, force-synthesis",
                        RESTARTABLE_SERVICES.join(", ")
                    ),
                );
            }
        }
    }
}

/// `[twin]`: the digital twin, when a source is `twin`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TwinConfig {
    /// A suite name (`silicone`, `realistic`) or the path of a scenario TOML file.
    pub scenario: String,
    /// Which demonstrations play, looping.
    pub split: DemoSplit,
}

impl Default for TwinConfig {
    fn default() -> Self {
        Self { scenario: "silicone".into(), split: DemoSplit::Test }
    }
}

/// A scenario's demonstrations by split (`twin.split`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DemoSplit {
    Train,
    Validation,
    Test,
    All,
}

impl DemoSplit {
    /// The name as written in config.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Train => "train",
            Self::Validation => "validation",
            Self::Test => "test",
            Self::All => "all",
        }
    }
}

/// Where frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CameraSource {
    /// The digital twin's stereo renderer.
    Twin,
    /// A directory of left/right image pairs.
    ImageSequence,
    /// A moving synthetic pattern (for transport and latency checks; no contact information).
    TestPattern,
    /// GStreamer pipelines (`[camera.gstreamer]`): cameras, capture cards, streams, video files.
    /// Needs camera-ingest built with the `gstreamer` feature.
    Gstreamer,
}

/// `[camera]`: the camera-ingest service.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    pub source: CameraSource,
    /// Frame rate (frames are paced by capture time).
    pub fps: f64,
    /// CPU to pin the service to.
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority (absent: normal scheduling); below the 1 kHz loops' on a 2-core rig.
    pub realtime_priority: Option<i32>,
    /// Niceness under normal scheduling (-20 … 19; absent: inherited).
    pub nice: Option<i32>,
    /// `[camera.image_sequence]`, for `source = "image-sequence"`.
    pub image_sequence: ImageSequenceConfig,
    /// `[camera.gstreamer]`, for `source = "gstreamer"`.
    pub gstreamer: gstreamer::GstreamerConfig,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            source: CameraSource::Twin,
            fps: 30.0,
            cpu: None,
            realtime_priority: None,
            nice: None,
            image_sequence: ImageSequenceConfig::default(),
            gstreamer: gstreamer::GstreamerConfig::default(),
        }
    }
}

/// `[camera.image_sequence]`: either a directory of `left_*.png|jpg` / `right_*.png|jpg` pairs
/// (sorted by name, paired by their common suffix) played at `camera.fps`, or a frame table with
/// capture times (`frames`: a CSV with `time_s`, `left_image`, `right_image` columns, as
/// `haptics dataset export` writes) played at its recorded times.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImageSequenceConfig {
    pub dir: Option<PathBuf>,
    /// A frame table with capture times; image paths in it are relative to the table's directory.
    pub frames: Option<PathBuf>,
    /// Start again at the first pair after the last.
    pub repeat: bool,
}

/// Where the contact probability comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ContactSource {
    /// Benchmark mode (the paper's C_FS condition): contact read from the twin's ground truth at
    /// each frame's capture time. Needs a source that publishes ground truth.
    GroundTruthBenchmark,
    /// The vision models: keypoints → crop at the jaw-middle keypoint → contact classifier.
    /// Needs `[vision.models.keypoints]` and `[vision.models.contact]`.
    Model,
}

/// `[vision]`: the vision-inference service.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VisionConfig {
    pub contact_source: ContactSource,
    /// CPU to pin the service to, ONNX Runtime's threads included (pinned before the models load).
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority (absent: normal scheduling); below the 1 kHz loops' on a 2-core rig.
    pub realtime_priority: Option<i32>,
    /// Niceness under normal scheduling (-20 … 19; absent: inherited).
    pub nice: Option<i32>,
    /// The ONNX Runtime 1.31 library (`libonnxruntime.so.1.31.x`). Absent: `ORT_DYLIB_PATH`, then
    /// the copy the build fetched from PyPI.
    pub onnxruntime_library: Option<PathBuf>,
    /// Keypoint scores below this make the contact (crop keypoint) or position (mean score)
    /// estimate invalid for that frame.
    pub min_keypoint_score: f64,
    /// The crop keypoint's own floor for the contact estimate (absent: `min_keypoint_score`).
    pub min_crop_keypoint_score: Option<f64>,
    /// `[vision.onnxruntime]`: the session options of every model.
    pub onnxruntime: crate::vision_config::OnnxRuntimeConfig,
    /// `[vision.models.*]`: the ONNX models; each is optional.
    pub models: VisionModels,
    /// `[vision.roi]`: keypoints on a region around the last tool position (absent: every frame whole).
    pub roi: Option<crate::vision::roi::RoiConfig>,
    /// `[vision.contact_filter]`: the temporal filter over the contact probability.
    pub contact_filter: crate::vision_config::ContactFilterConfig,
    /// `[vision.position]`: learned or triangulated normalised position.
    pub position: crate::vision_config::PositionConfig,
    /// `[vision.contact_geometry]`: no contact onset while the tip is above the tissue.
    pub contact_geometry: crate::vision_config::ContactGeometryConfig,
}

impl Default for VisionConfig {
    fn default() -> Self {
        Self {
            contact_source: ContactSource::GroundTruthBenchmark,
            cpu: None,
            realtime_priority: None,
            nice: None,
            onnxruntime_library: None,
            min_keypoint_score: 0.5,
            min_crop_keypoint_score: None,
            onnxruntime: Default::default(),
            models: VisionModels::default(),
            roi: None,
            contact_filter: Default::default(),
            position: Default::default(),
            contact_geometry: Default::default(),
        }
    }
}

/// `[vision.models]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VisionModels {
    /// Stereo keypoint heatmap model (DeepLabCut-style); needed by the other two.
    pub keypoints: Option<KeypointModelConfig>,
    /// Contact classifier on a crop of the left view.
    pub contact: Option<ContactModelConfig>,
    /// Normalised tool position from the 16 keypoints (FullVision).
    pub position: Option<PositionModelConfig>,
}

/// Memory layout of an image input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TensorLayout {
    /// Batch, channel (R, G, B), row, column.
    #[default]
    Nchw,
}

/// How u8 RGB becomes a network input: `"imagenet"`, `"unit"` (x/255) or `{ mean = [r, g, b],
/// std = [r, g, b] }` applied after /255.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum NormalisationConfig {
    Named(String),
    MeanStd {
        #[serde(deserialize_with = "crate::validate::exact")]
        mean: [f64; 3],
        #[serde(deserialize_with = "crate::validate::exact")]
        std: [f64; 3],
    },
}

impl Default for NormalisationConfig {
    fn default() -> Self {
        Self::Named("imagenet".into())
    }
}

impl NormalisationConfig {
    /// `(mean, std)` per channel after /255, or None for an unknown name.
    pub fn mean_std(&self) -> Option<([f64; 3], [f64; 3])> {
        match self {
            Self::Named(n) if n == "imagenet" => Some(([0.485, 0.456, 0.406], [0.229, 0.224, 0.225])),
            Self::Named(n) if n == "unit" => Some(([0.0; 3], [1.0; 3])),
            Self::Named(_) => None,
            Self::MeanStd { mean, std } => Some((*mean, *std)),
        }
    }

    fn validate(&self, key: &str, p: &mut Problems) {
        match self.mean_std() {
            None => p.push(
                key,
                format!("{self:?} is not \"imagenet\", \"unit\" or {{ mean = [r, g, b], std = [r, g, b] }}"),
            ),
            Some((mean, std)) => {
                for c in 0..3 {
                    p.range(&format!("{key}.mean[{c}]"), mean[c], -1e3, 1e3);
                    p.range(&format!("{key}.std[{c}]"), std[c], 1e-6, 1e3);
                }
            }
        }
    }
}

/// `[vision.models.keypoints]`: input `[2, 3, size[0], size[1]]` (both views, left first, each
/// area-downscaled from 960×540 by an integer factor); outputs `heatmaps` `[2, 8, H, W]` logits
/// and `locref` `[2, 16, H, W]` (channel 2k = x, 2k+1 = y offsets).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KeypointModelConfig {
    pub file: PathBuf,
    /// Name of the image input.
    pub input: String,
    pub layout: TensorLayout,
    /// Network input `[height, width]`; must divide 540×960.
    #[serde(deserialize_with = "crate::validate::exact")]
    pub size: [usize; 2],
    pub normalisation: NormalisationConfig,
    pub outputs: KeypointOutputs,
    /// Intra-op threads.
    pub threads: usize,
}

impl Default for KeypointModelConfig {
    fn default() -> Self {
        Self {
            file: PathBuf::new(),
            input: "image".into(),
            layout: TensorLayout::Nchw,
            size: [270, 480],
            normalisation: NormalisationConfig::default(),
            outputs: KeypointOutputs::default(),
            threads: 1,
        }
    }
}

/// `[vision.models.keypoints.outputs]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KeypointOutputs {
    /// Output holding per-keypoint heatmap logits.
    pub heatmaps: String,
    /// Output holding location refinement offsets.
    pub locref: String,
    /// Network input pixels per heatmap cell.
    pub stride: f64,
    /// Scale of the locref offsets (DeepLabCut's `locref_stdev`).
    pub locref_stdev: f64,
}

impl Default for KeypointOutputs {
    fn default() -> Self {
        Self { heatmaps: "heatmaps".into(), locref: "locref".into(), stride: 8.0, locref_stdev: 7.2801 }
    }
}

/// How contact logits become a probability.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
pub enum ContactActivation {
    /// Two logits `[no contact, contact]`: p = softmax[1].
    #[default]
    #[serde(rename = "softmax2")]
    Softmax2,
    /// One logit: p = sigmoid.
    #[serde(rename = "sigmoid1")]
    Sigmoid1,
}

/// `[vision.models.contact]`: input `[1, 3, size[0], size[1]]`, a crop of the left view at full
/// resolution centred on keypoint 4 (jaw-1 middle), clamped inside the image.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContactModelConfig {
    pub file: PathBuf,
    pub input: String,
    pub layout: TensorLayout,
    /// Crop `[height, width]` in full-frame pixels.
    #[serde(deserialize_with = "crate::validate::exact")]
    pub size: [usize; 2],
    pub normalisation: NormalisationConfig,
    pub outputs: ContactOutputs,
    pub threads: usize,
}

impl Default for ContactModelConfig {
    fn default() -> Self {
        Self {
            file: PathBuf::new(),
            input: "crop".into(),
            layout: TensorLayout::Nchw,
            size: [234, 234],
            normalisation: NormalisationConfig::default(),
            outputs: ContactOutputs::default(),
            threads: 1,
        }
    }
}

/// `[vision.models.contact.outputs]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContactOutputs {
    pub logits: String,
    pub activation: ContactActivation,
}

impl Default for ContactOutputs {
    fn default() -> Self {
        Self { logits: "logits".into(), activation: ContactActivation::Softmax2 }
    }
}

/// `[vision.models.position]`: input `[1, 32]` = for keypoints 0..16 (left 0..8, right 0..8)
/// `u / 960, v / 540` interleaved; output `[1, 3]` normalised position.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PositionModelConfig {
    pub file: PathBuf,
    pub input: String,
    pub outputs: PositionOutputs,
    pub threads: usize,
}

impl Default for PositionModelConfig {
    fn default() -> Self {
        Self { file: PathBuf::new(), input: "keypoints".into(), outputs: PositionOutputs::default(), threads: 1 }
    }
}

/// `[vision.models.position.outputs]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PositionOutputs {
    pub position: String,
}

impl Default for PositionOutputs {
    fn default() -> Self {
        Self { position: "position".into() }
    }
}

impl VisionConfig {
    fn resolve_paths(&mut self, base: &Path) {
        let fix = |path: &mut PathBuf| {
            if path.is_relative() && !path.as_os_str().is_empty() {
                *path = base.join(&*path);
            }
        };
        if let Some(lib) = &mut self.onnxruntime_library {
            fix(lib);
        }
        if let Some(m) = &mut self.models.keypoints {
            fix(&mut m.file);
        }
        if let Some(m) = &mut self.models.contact {
            fix(&mut m.file);
        }
        if let Some(m) = &mut self.models.position {
            fix(&mut m.file);
        }
    }

    /// Every problem of `[vision]`, with key paths.
    pub fn validate(&self, p: &mut Problems) {
        use crate::contract::{FRAME_HEIGHT_PX, FRAME_WIDTH_PX};
        p.range("vision.min_keypoint_score", self.min_keypoint_score, 0.0, 1.0);
        if let Some(s) = self.min_crop_keypoint_score {
            p.range("vision.min_crop_keypoint_score", s, 0.0, 1.0);
        }
        if let Some(lib) = &self.onnxruntime_library
            && !lib.is_file()
        {
            p.push("vision.onnxruntime_library", format!("{} is not a file", lib.display()));
        }
        fn file(p: &mut Problems, key: &str, f: &Path) {
            if f.as_os_str().is_empty() {
                p.push(key, "required: the .onnx model file");
            } else if !f.is_file() {
                p.push(key, format!("{} is not a file", f.display()));
            }
        }
        fn name(p: &mut Problems, key: &str, n: &str) {
            if n.is_empty() {
                p.push(key, "must name a model input or output");
            }
        }
        let (fw, fh) = (FRAME_WIDTH_PX as usize, FRAME_HEIGHT_PX as usize);
        if let Some(k) = &self.models.keypoints {
            let key = "vision.models.keypoints";
            file(p, &format!("{key}.file"), &k.file);
            name(p, &format!("{key}.input"), &k.input);
            name(p, &format!("{key}.outputs.heatmaps"), &k.outputs.heatmaps);
            name(p, &format!("{key}.outputs.locref"), &k.outputs.locref);
            let [h, w] = k.size;
            if h == 0 || w == 0 || !fh.is_multiple_of(h) || !fw.is_multiple_of(w) {
                p.push(format!("{key}.size"), format!("[{h}, {w}] must divide the {fh}×{fw} frame (area downscale by an integer factor), e.g. [270, 480]"));
            }
            k.normalisation.validate(&format!("{key}.normalisation"), p);
            p.range(&format!("{key}.outputs.stride"), k.outputs.stride, 1.0, 256.0);
            p.range(&format!("{key}.outputs.locref_stdev"), k.outputs.locref_stdev, 0.0, 1e3);
            p.count(&format!("{key}.threads"), k.threads as u64, 1, 64);
            if let Some(roi) = &self.roi {
                roi.validate("vision.roi", k.size, k.outputs.stride, crate::contract::KEYPOINTS_PER_VIEW, p);
            }
        } else if self.roi.is_some() {
            p.push("vision.roi", "needs [vision.models.keypoints]: the region is for the keypoint model");
        }
        if let Some(c) = &self.models.contact {
            let key = "vision.models.contact";
            file(p, &format!("{key}.file"), &c.file);
            name(p, &format!("{key}.input"), &c.input);
            name(p, &format!("{key}.outputs.logits"), &c.outputs.logits);
            let [h, w] = c.size;
            if h == 0 || w == 0 || h > fh || w > fw {
                p.push(
                    format!("{key}.size"),
                    format!("[{h}, {w}] must fit inside the {fh}×{fw} frame, e.g. [234, 234]"),
                );
            }
            c.normalisation.validate(&format!("{key}.normalisation"), p);
            p.count(&format!("{key}.threads"), c.threads as u64, 1, 64);
            if self.models.keypoints.is_none() {
                p.push(key, "needs [vision.models.keypoints]: the crop centres on a keypoint");
            }
        }
        if let Some(m) = &self.models.position {
            let key = "vision.models.position";
            file(p, &format!("{key}.file"), &m.file);
            name(p, &format!("{key}.input"), &m.input);
            name(p, &format!("{key}.outputs.position"), &m.outputs.position);
            p.count(&format!("{key}.threads"), m.threads as u64, 1, 64);
            if self.models.keypoints.is_none() {
                p.push(key, "needs [vision.models.keypoints]: its input is the 16 keypoints");
            }
        }
        if self.contact_source == ContactSource::Model
            && (self.models.keypoints.is_none() || self.models.contact.is_none())
        {
            p.push("vision.contact_source", "\"model\" needs [vision.models.keypoints] and [vision.models.contact]");
        }
        self.onnxruntime.validate(p);
        self.contact_filter.validate(p);
        self.position.validate(p);
        self.contact_geometry.validate(p);
        if self.position.source == crate::vision_config::PositionSource::Triangulation
            && self.models.keypoints.is_none()
        {
            p.push(
                "vision.position.source",
                "\"triangulation\" needs [vision.models.keypoints]: it triangulates the keypoints",
            );
        }
    }
}

/// Where robot state comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum KinematicsSource {
    /// The digital twin's joint states.
    Twin,
    /// A recorded demonstration.
    Replay,
    /// A live dVRK through sawSocketStreamer (UDP JSON).
    Udp,
}

/// Recording layouts a replay reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ReplayFormat {
    /// Our own 1 kHz kinematics CSV (also what `haptics dataset export` writes).
    KinematicsCsv,
    /// The public datasets' `labels_30hz.txt` (30 Hz rows, resampled to 1 kHz).
    // kebab-case alone would spell it `labels30hz`, which nobody types for a `labels_30hz` file.
    #[serde(rename = "labels-30hz")]
    Labels30hz,
}

/// `[kinematics]`: the kinematics service.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KinematicsConfig {
    pub source: KinematicsSource,
    /// `psm` or `psm-si`.
    pub arm: Arm,
    /// Tool name, e.g. `large-needle-driver`.
    pub tool: Tool,
    /// Publishing period.
    pub period_us: u64,
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority for the 1 kHz loop (absent: normal scheduling).
    pub realtime_priority: Option<i32>,
    pub replay: ReplayConfig,
    pub udp: UdpConfig,
}

impl Default for KinematicsConfig {
    fn default() -> Self {
        Self {
            source: KinematicsSource::Twin,
            arm: Arm::Psm,
            tool: Tool::LargeNeedleDriver,
            period_us: 1000,
            cpu: None,
            realtime_priority: None,
            replay: ReplayConfig::default(),
            udp: UdpConfig::default(),
        }
    }
}

/// `[kinematics.replay]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    pub file: Option<PathBuf>,
    pub format: ReplayFormat,
    /// Playback speed (1 = real time).
    pub speed: f64,
    /// Start again at the beginning after the end.
    pub repeat: bool,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self { file: None, format: ReplayFormat::KinematicsCsv, speed: 1.0, repeat: true }
    }
}

/// `[kinematics.udp]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UdpConfig {
    /// Address the sawSocketStreamer datagrams arrive at.
    pub bind: String,
    /// A stream with no datagram for this long is flagged stale; unset: 3 measured streamer
    /// periods, at least 5 ms (`robot_io::upsample::StaleRule`).
    pub stale_after_ms: Option<f64>,
}

impl Default for UdpConfig {
    fn default() -> Self {
        Self { bind: "127.0.0.1:48051".into(), stale_after_ms: None }
    }
}

/// `[force]`: the force-synthesis service and its 1 kHz loop.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ForceConfig {
    pub period_us: u64,
    /// The loop sleeps until this long before each deadline, then spins.
    pub spin_us: u64,
    /// A tick that wakes later than this after its deadline counts as late.
    pub late_tolerance_us: u64,
    /// The loop's deadlines sit this far after the kinematics publisher's, so a fresh state is
    /// waiting when a tick starts instead of arriving just after it.
    pub phase_offset_us: u64,
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority for the loop thread (absent: normal scheduling).
    pub realtime_priority: Option<i32>,
    /// mlockall the process so page faults never stall the loop.
    pub lock_memory: bool,
    /// Hold this limit on every CPU's wake-up latency (µs) through `/dev/cpu_dma_latency` while
    /// the service runs (0: idle CPUs poll instead of halting), as cyclictest does; absent: leave
    /// the CPUs' idle states alone. Machine-wide and costs power: a rig setting.
    pub cpu_dma_latency_us: Option<u32>,
    /// `[force.estimator]`: contact, stiffness and the commanded method.
    pub estimator: EstimatorParams,
    /// `[force.output]`: clamp, rate limit and smoothing of the command for displays.
    pub output: ShapingParams,
}

impl Default for ForceConfig {
    fn default() -> Self {
        Self {
            period_us: 1000,
            spin_us: 150,
            late_tolerance_us: 250,
            phase_offset_us: 300,
            cpu: None,
            realtime_priority: None,
            lock_memory: false,
            cpu_dma_latency_us: None,
            estimator: EstimatorParams::default(),
            output: ShapingParams::default(),
        }
    }
}

impl Config {
    /// Reads, parses and validates a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigLoadError> {
        let bytes = crate::file_input::read_bounded(path, crate::file_input::MAX_TEXT_FILE_BYTES)
            .map_err(|source| ConfigLoadError::Read { path: path.to_owned(), source })?;
        let text = crate::validate::utf8_text(bytes)
            .map_err(|source| ConfigLoadError::NotUtf8 { path: path.to_owned(), source })?;
        Self::from_toml_str(&text, path)
    }

    /// [`Config::load`], then this host's `[part.<name>]` applied (when a part is given).
    pub fn load_part(path: &Path, part: Option<&str>) -> Result<Self, ConfigLoadError> {
        let mut config = Self::load(path)?;
        if let Some(name) = part {
            config
                .select_part(name)
                .map_err(|problems| ConfigLoadError::Invalid { path: path.to_owned(), problems })?;
        }
        Ok(config)
    }

    /// Applies `[part.<name>]`: its `instance`, `services` and `bridge` replace the run's.
    pub fn select_part(&mut self, name: &str) -> Result<(), Vec<Problem>> {
        let Some(part) = self.part.get(name).cloned() else {
            let known: Vec<&str> = self.part.keys().map(String::as_str).collect();
            return Err(vec![Problem {
                key: format!("part.{name}"),
                message: format!(
                    "no such part; this config has {}",
                    if known.is_empty() { "none".to_owned() } else { known.join(", ") }
                ),
            }]);
        };
        if let Some(i) = part.instance {
            self.run.instance = i;
        }
        if let Some(s) = part.services {
            self.run.services = s;
        }
        if let Some(b) = part.bridge {
            self.bridge = Some(b);
        }
        self.validate()
    }

    /// Parses and validates config text; `path` names it in errors and anchors relative paths.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, ConfigLoadError> {
        let mut config: Config = toml::from_str(text)
            .map_err(|e| ConfigLoadError::Parse { path: path.to_owned(), message: e.to_string() })?;
        config.resolve_paths(path.parent().unwrap_or(Path::new(".")));
        config.validate().map_err(|problems| ConfigLoadError::Invalid { path: path.to_owned(), problems })?;
        Ok(config)
    }

    /// Makes relative file paths relative to the config file's directory, so a config works from any cwd.
    fn resolve_paths(&mut self, base: &Path) {
        let fix = |p: &mut Option<PathBuf>| {
            if let Some(path) = p
                && path.is_relative()
            {
                *path = base.join(&*path);
            }
        };
        fix(&mut self.camera.image_sequence.dir);
        fix(&mut self.camera.image_sequence.frames);
        fix(&mut self.kinematics.replay.file);
        self.vision.resolve_paths(base);
    }

    /// Every problem in the config, with key paths.
    pub fn validate(&self) -> Result<(), Vec<Problem>> {
        let mut p = Problems::new();
        if !crate::transport::is_valid_instance(&self.run.instance) {
            p.push(
                "run.instance",
                format!("`{}` is invalid: use 1-32 characters of a-z, 0-9, '-' or '_'", self.run.instance),
            );
        }
        if let Some(d) = self.run.duration_s {
            p.range("run.duration_s", d, 0.1, 1e7);
        }
        p.range("run.ready_timeout_s", self.run.ready_timeout_s, 0.1, 600.0);
        p.range("run.stop_timeout_s", self.run.stop_timeout_s, 0.1, 60.0);
        self.run.supervision.validate(&mut p);
        for (i, s) in self.run.services.iter().enumerate() {
            if !PIPELINE_SERVICES.contains(&s.as_str()) {
                p.push(
                    format!("run.services[{i}]"),
                    format!("unknown service `{s}`; one of {}", PIPELINE_SERVICES.join(", ")),
                );
            } else if self.run.services[..i].contains(s) {
                p.push(format!("run.services[{i}]"), format!("`{s}` is listed twice"));
            }
        }
        if self.run.services.is_empty() {
            p.push("run.services", "lists no service");
        }
        if let Some(b) = &self.bridge {
            b.validate("bridge", &mut p);
        }
        for (name, part) in &self.part {
            if let Some(b) = &part.bridge {
                b.validate(&format!("part.{name}.bridge"), &mut p);
            }
            if let Some(i) = &part.instance
                && !crate::transport::is_valid_instance(i)
            {
                p.push(
                    format!("part.{name}.instance"),
                    format!("`{i}` is invalid: use 1-32 characters of a-z, 0-9, '-' or '_'"),
                );
            }
            for (i, s) in part.services.iter().flatten().enumerate() {
                if !PIPELINE_SERVICES.contains(&s.as_str()) {
                    p.push(
                        format!("part.{name}.services[{i}]"),
                        format!("unknown service `{s}`; one of {}", PIPELINE_SERVICES.join(", ")),
                    );
                }
            }
        }
        p.range("camera.fps", self.camera.fps, 1.0, 240.0);
        if self.camera.source == CameraSource::ImageSequence {
            let seq = &self.camera.image_sequence;
            match (&seq.dir, &seq.frames) {
                (None, None) => p.push(
                    "camera.image_sequence.dir",
                    "required when camera.source = \"image-sequence\" (or give image_sequence.frames)",
                ),
                (Some(_), Some(_)) => p.push(
                    "camera.image_sequence.frames",
                    "give either image_sequence.dir or image_sequence.frames, not both",
                ),
                (Some(dir), None) if !dir.is_dir() => {
                    p.push("camera.image_sequence.dir", format!("{} is not a directory", dir.display()))
                }
                (None, Some(f)) if !f.is_file() => {
                    p.push("camera.image_sequence.frames", format!("{} is not a file", f.display()))
                }
                _ => {}
            }
        }
        if self.camera.source == CameraSource::Gstreamer {
            self.camera.gstreamer.validate(&mut p);
            // The pipelines play in real time: a replayed recording must too, to stay aligned.
            if self.kinematics.source == KinematicsSource::Replay && self.kinematics.replay.speed != 1.0 {
                p.push(
                    "kinematics.replay.speed",
                    "must be 1 with camera.source = \"gstreamer\" (video plays in real time)",
                );
            }
        }
        // A live robot has no ground truth: without a vision model only the methods that need no
        // vision contact (F_PSM, PosDiff) can be commanded.
        if self.vision.contact_source == ContactSource::GroundTruthBenchmark
            && self.kinematics.source == KinematicsSource::Udp
            && !matches!(
                self.force.estimator.method,
                crate::estimation::Method::FPsm | crate::estimation::Method::PosDiff
            )
        {
            p.push(
                "force.estimator.method",
                format!(
                    "{} needs vision or sensor contact, but vision.contact_source = \"ground-truth-benchmark\" has no ground truth with kinematics.source = \"udp\": command F_PSM or PosDiff",
                    self.force.estimator.method.name()
                ),
            );
        }
        self.vision.validate(&mut p);
        p.count("kinematics.period_us", self.kinematics.period_us, 100, 100_000);
        if self.kinematics.source == KinematicsSource::Replay {
            match &self.kinematics.replay.file {
                None => p.push("kinematics.replay.file", "required when kinematics.source = \"replay\""),
                Some(f) if !f.is_file() => p.push("kinematics.replay.file", format!("{} is not a file", f.display())),
                Some(_) => {}
            }
        }
        p.range("kinematics.replay.speed", self.kinematics.replay.speed, 0.01, 1000.0);
        if self.kinematics.udp.bind.parse::<std::net::SocketAddr>().is_err() {
            p.push("kinematics.udp.bind", format!("`{}` is not an address:port", self.kinematics.udp.bind));
        }
        if let Some(ms) = self.kinematics.udp.stale_after_ms {
            p.range("kinematics.udp.stale_after_ms", ms, 1.0, 10_000.0);
        }
        p.count("force.period_us", self.force.period_us, 100, 100_000);
        p.count("force.spin_us", self.force.spin_us, 0, self.force.period_us);
        p.count("force.phase_offset_us", self.force.phase_offset_us, 0, self.force.period_us.saturating_sub(1));
        if let Some(us) = self.force.cpu_dma_latency_us {
            p.count("force.cpu_dma_latency_us", u64::from(us), 0, 1_000_000);
        }
        p.count("force.late_tolerance_us", self.force.late_tolerance_us, 1, 1_000_000);
        let priorities = [
            ("camera.realtime_priority", self.camera.realtime_priority),
            ("vision.realtime_priority", self.vision.realtime_priority),
            ("kinematics.realtime_priority", self.kinematics.realtime_priority),
            ("force.realtime_priority", self.force.realtime_priority),
        ];
        for (name, prio) in priorities {
            if let Some(prio) = prio {
                p.count(name, prio.max(0) as u64, 1, 99);
            }
        }
        for (name, nice) in [("camera.nice", self.camera.nice), ("vision.nice", self.vision.nice)] {
            if let Some(nice) = nice {
                p.range(name, f64::from(nice), -20.0, 19.0);
            }
        }
        self.force.output.validate("force.output", &mut p);
        let cpus = [
            ("camera.cpu", self.camera.cpu),
            ("vision.cpu", self.vision.cpu),
            ("kinematics.cpu", self.kinematics.cpu),
            ("force.cpu", self.force.cpu),
        ];
        for (name, cpu) in cpus {
            if let Some(cpu) = cpu {
                p.count(name, cpu as u64, 0, 1023);
            }
        }
        self.force.estimator.validate("force.estimator", &mut p);
        crate::output_config::validate_outputs(&self.display, &self.output, self.force.period_us, &mut p);
        p.into_result()
    }
}

#[cfg(test)]
mod fuzz;

#[cfg(test)]
mod tests {
    use super::*;

    fn problems(text: &str) -> Vec<String> {
        match Config::from_toml_str(text, Path::new("test.toml")) {
            Ok(_) => vec![],
            Err(ConfigLoadError::Invalid { problems, .. }) => problems.into_iter().map(|p| p.key).collect(),
            Err(e) => vec![e.to_string()],
        }
    }

    #[test]
    fn defaults_are_valid() {
        assert_eq!(problems(""), Vec::<String>::new());
    }

    #[test]
    fn unknown_keys_are_rejected_with_their_name() {
        let errs = problems("[force]\nperiod_uss = 1000\n");
        assert_eq!(errs.len(), 1);
        assert!(errs[0].contains("period_uss"), "{errs:?}");
    }

    #[test]
    fn every_bad_value_is_reported_with_its_key() {
        let errs = problems("[run]\ninstance = \"Bad Name\"\n[camera]\nfps = nan\n[force]\nspin_us = 5000\n");
        assert_eq!(errs, ["run.instance", "camera.fps", "force.spin_us"]);
    }

    #[test]
    fn names_that_stand_for_enums_are_parsed_once_and_named_when_wrong() {
        for (text, key, valid) in [
            ("[twin]\nsplit = \"tests\"\n", "split", "train"),
            ("[kinematics]\narm = \"ecm\"\n", "arm", "psm-si"),
            ("[kinematics]\ntool = \"scalpel\"\n", "tool", "large-needle-driver"),
        ] {
            let errs = problems(text);
            assert_eq!(errs.len(), 1, "{errs:?}");
            assert!(errs[0].contains(key) && errs[0].contains(valid), "{errs:?}");
        }
        let c = Config::from_toml_str("[kinematics]\narm = \"psm-si\"\n", Path::new("t.toml")).unwrap();
        assert_eq!(c.kinematics.arm, Arm::PsmSi);
    }

    #[test]
    fn a_missing_image_directory_is_named() {
        let errs = problems("[camera]\nsource = \"image-sequence\"\nimage_sequence.dir = \"/nonexistent/frames\"\n");
        assert_eq!(errs, ["camera.image_sequence.dir"]);
    }

    #[test]
    fn fixed_length_arrays_must_have_exactly_their_length() {
        for (text, key, n) in [
            ("[force.estimator.full_vision]\ngain_n = [1.0, 2.0, 3.0, 4.0, 5.0]\n", "gain_n", "4"),
            ("[vision.models.keypoints]\nfile = \"k.onnx\"\nsize = [270, 480, 5]\n", "size", "2"),
            ("[vision.models.contact]\nfile = \"c.onnx\"\nsize = [234]\n", "size", "2"),
        ] {
            let err = Config::from_toml_str(text, Path::new("t.toml")).unwrap_err();
            assert!(matches!(err, ConfigLoadError::Parse { .. }), "{err}");
            let msg = err.to_string();
            assert!(
                msg.contains(key) && msg.contains(&format!("exactly {n} values")) && msg.contains("t.toml"),
                "{msg}"
            );
        }
        // An untagged enum swallows the inner message, but the value is still refused at its key.
        let err = Config::from_toml_str(
            "[vision.models.keypoints]\nfile = \"k.onnx\"\nnormalisation = { mean = [0.5, 0.5, 0.5, 0.5], std = [1.0, 1.0, 1.0] }\n",
            Path::new("t.toml"),
        )
        .unwrap_err();
        assert!(err.to_string().contains("normalisation"), "{err}");
    }

    #[test]
    fn invalid_utf8_names_the_file_and_the_position() {
        let dir = std::env::temp_dir().join(format!("haptics-cfg-utf8-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("bad.toml");
        std::fs::write(&path, b"[run]\ninstance = \"ab\xc3\x28\"\n").unwrap();
        let msg = Config::load(&path).unwrap_err().to_string();
        let _ = std::fs::remove_dir_all(&dir);
        assert!(msg.contains("bad.toml") && msg.contains("offset 20") && msg.contains("line 2, column 15"), "{msg}");
    }

    #[test]
    fn supervision_policies_resolve_per_service_and_force_synthesis_never_restarts() {
        let c = Config::from_toml_str(
            "[run.supervision]\non_failure = \"restart\"\nservices.kinematics = \"stop\"\n",
            Path::new("t.toml"),
        )
        .unwrap();
        let s = &c.run.supervision;
        assert_eq!(s.policy("vision-inference"), OnFailure::Restart);
        assert_eq!(s.policy("kinematics"), OnFailure::Stop);
        assert_eq!(s.policy("force-synthesis"), OnFailure::Stop);
        assert_eq!((s.backoff_ms(1), s.backoff_ms(2), s.backoff_ms(3)), (100.0, 200.0, 400.0));
        assert_eq!(s.backoff_ms(40), 5000.0);
        let errs = problems("[run.supervision.services]\nforce-synthesis = \"restart\"\nvision = \"restart\"\n");
        assert_eq!(errs, ["run.supervision.services.force-synthesis", "run.supervision.services.vision"]);
        assert_eq!(problems("[run.supervision]\nrestart_backoff_ms = nan\n"), ["run.supervision.restart_backoff_ms"]);
    }
}
