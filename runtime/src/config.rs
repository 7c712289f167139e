//! The runtime's TOML config: one file describes a whole run (every key is documented in
//! `config/README.md`). Unknown keys are errors; every value is range-checked NaN-proof, and all
//! problems are reported at once with their key paths before anything starts.

use crate::estimation::{EstimatorParams, ShapingParams};
use crate::validate::{Problem, Problems};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Failure to load a config file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigLoadError {
    #[error("cannot read config {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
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
}

impl Default for RunConfig {
    fn default() -> Self {
        Self { instance: "haptics".into(), duration_s: None, ready_timeout_s: 30.0, stop_timeout_s: 5.0 }
    }
}

/// `[twin]`: the digital twin, when a source is `twin`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TwinConfig {
    /// A suite name (`silicone`, `realistic`) or the path of a scenario TOML file.
    pub scenario: String,
    /// Which demonstrations play, looping: `train`, `validation`, `test` or `all`.
    pub split: String,
}

impl Default for TwinConfig {
    fn default() -> Self {
        Self { scenario: "silicone".into(), split: "test".into() }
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
    /// `[camera.image_sequence]`, for `source = "image-sequence"`.
    pub image_sequence: ImageSequenceConfig,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self { source: CameraSource::Twin, fps: 30.0, cpu: None, image_sequence: ImageSequenceConfig::default() }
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
}

/// `[vision]`: the vision-inference service.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VisionConfig {
    pub contact_source: ContactSource,
    pub cpu: Option<usize>,
}

impl Default for VisionConfig {
    fn default() -> Self {
        Self { contact_source: ContactSource::GroundTruthBenchmark, cpu: None }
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
    pub arm: String,
    /// Tool name, e.g. `large-needle-driver`.
    pub tool: String,
    /// Publishing period.
    pub period_us: u64,
    pub cpu: Option<usize>,
    pub replay: ReplayConfig,
    pub udp: UdpConfig,
}

impl Default for KinematicsConfig {
    fn default() -> Self {
        Self {
            source: KinematicsSource::Twin,
            arm: "psm".into(),
            tool: "large-needle-driver".into(),
            period_us: 1000,
            cpu: None,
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
    /// A stream with no datagram for this long is flagged stale.
    pub stale_after_ms: f64,
}

impl Default for UdpConfig {
    fn default() -> Self {
        Self { bind: "127.0.0.1:48051".into(), stale_after_ms: 50.0 }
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
    /// `[force.estimator]`: contact, stiffness and the commanded method.
    pub estimator: EstimatorParams,
    /// `[force.output]`: clamp, rate limit and smoothing of the command for displays.
    pub output: ShapingParams,
}

impl Default for ForceConfig {
    fn default() -> Self {
        Self { period_us: 1000, spin_us: 150, late_tolerance_us: 250,
            phase_offset_us: 300,
            cpu: None,
            realtime_priority: None,
            lock_memory: false,
            estimator: EstimatorParams::default(),
            output: ShapingParams::default(),
        }
    }
}

impl Config {
    /// Reads, parses and validates a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigLoadError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigLoadError::Read { path: path.to_owned(), source })?;
        Self::from_toml_str(&text, path)
    }

    /// Parses and validates config text; `path` names it in errors and anchors relative paths.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, ConfigLoadError> {
        let mut config: Config = toml::from_str(text).map_err(|e| ConfigLoadError::Parse { path: path.to_owned(), message: e.to_string() })?;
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
    }

    /// Every problem in the config, with key paths.
    pub fn validate(&self) -> Result<(), Vec<Problem>> {
        let mut p = Problems::new();
        if !crate::transport::is_valid_instance(&self.run.instance) {
            p.push("run.instance", format!("`{}` is invalid: use 1-32 characters of a-z, 0-9, '-' or '_'", self.run.instance));
        }
        if let Some(d) = self.run.duration_s {
            p.range("run.duration_s", d, 0.1, 1e7);
        }
        p.range("run.ready_timeout_s", self.run.ready_timeout_s, 0.1, 600.0);
        p.range("run.stop_timeout_s", self.run.stop_timeout_s, 0.1, 60.0);
        if !["train", "validation", "test", "all"].contains(&self.twin.split.as_str()) {
            p.push("twin.split", format!("`{}` is not one of train, validation, test, all", self.twin.split));
        }
        p.range("camera.fps", self.camera.fps, 1.0, 240.0);
        if self.camera.source == CameraSource::ImageSequence {
            let seq = &self.camera.image_sequence;
            match (&seq.dir, &seq.frames) {
                (None, None) => p.push("camera.image_sequence.dir", "required when camera.source = \"image-sequence\" (or give image_sequence.frames)"),
                (Some(_), Some(_)) => p.push("camera.image_sequence.frames", "give either image_sequence.dir or image_sequence.frames, not both"),
                (Some(dir), None) if !dir.is_dir() => p.push("camera.image_sequence.dir", format!("{} is not a directory", dir.display())),
                (None, Some(f)) if !f.is_file() => p.push("camera.image_sequence.frames", format!("{} is not a file", f.display())),
                _ => {}
            }
        }
        // A live robot has no ground truth: without a vision model only the methods that need no
        // vision contact (F_PSM, PosDiff) can be commanded.
        if self.vision.contact_source == ContactSource::GroundTruthBenchmark
            && self.kinematics.source == KinematicsSource::Udp
            && !matches!(self.force.estimator.method, crate::estimation::Method::FPsm | crate::estimation::Method::PosDiff)
        {
            p.push(
                "force.estimator.method",
                format!(
                    "{} needs vision or sensor contact, but vision.contact_source = \"ground-truth-benchmark\" has no ground truth with kinematics.source = \"udp\": command F_PSM or PosDiff",
                    self.force.estimator.method.name()
                ),
            );
        }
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
        p.range("kinematics.udp.stale_after_ms", self.kinematics.udp.stale_after_ms, 1.0, 10_000.0);
        p.count("force.period_us", self.force.period_us, 100, 100_000);
        p.count("force.spin_us", self.force.spin_us, 0, self.force.period_us);
        p.count("force.phase_offset_us", self.force.phase_offset_us, 0, self.force.period_us.saturating_sub(1));
        p.count("force.late_tolerance_us", self.force.late_tolerance_us, 1, 1_000_000);
        if let Some(prio) = self.force.realtime_priority {
            p.count("force.realtime_priority", prio.max(0) as u64, 1, 99);
        }
        self.force.output.validate("force.output", &mut p);
        let cpus = [("camera.cpu", self.camera.cpu), ("vision.cpu", self.vision.cpu), ("kinematics.cpu", self.kinematics.cpu), ("force.cpu", self.force.cpu)];
        for (name, cpu) in cpus {
            if let Some(cpu) = cpu {
                p.count(name, cpu as u64, 0, 1023);
            }
        }
        self.force.estimator.validate("force.estimator", &mut p);
        if let Err(e) = self.kinematics.arm.parse::<crate::kinematics::psm::Arm>() {
            p.push("kinematics.arm", e.to_string());
        }
        if let Err(e) = self.kinematics.tool.parse::<crate::kinematics::psm::Tool>() {
            p.push("kinematics.tool", e.to_string());
        }
        p.into_result()
    }
}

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
        let errs = problems("[run]\ninstance = \"Bad Name\"\n[camera]\nfps = nan\n[force]\nspin_us = 5000\n[twin]\nsplit = \"tests\"\n");
        assert_eq!(errs, ["run.instance", "twin.split", "camera.fps", "force.spin_us"]);
    }

    #[test]
    fn a_missing_image_directory_is_named() {
        let errs = problems("[camera]\nsource = \"image-sequence\"\nimage_sequence.dir = \"/nonexistent/frames\"\n");
        assert_eq!(errs, ["camera.image_sequence.dir"]);
    }
}
