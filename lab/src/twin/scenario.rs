//! Scenario files: a documented TOML description of a simulated benchtop and its demonstrations.
//!
//! A scenario fixes everything the twin draws: tissue look and stiffness distributions, plastic
//! deformation, the controller and unmodelled joint dynamics, sensor noise, the camera viewpoints,
//! the demonstration mix and the train/validation/test split. Everything is drawn from `seed`, so a
//! scenario always yields the same demonstrations. The shipped suites live in `config/suites/` (see
//! `config/suites/README.md` for the format, key by key) and are embedded, so [`Scenario::suite`]
//! works from any working directory.
//!
//! Format summary (all lengths in metres, stiffness in N/m, times in seconds; ranges are
//! `[min, max]` pairs drawn uniformly; `{ mean, std }` pairs are normal, clamped to `[min, max]`):
//!
//! ```toml
//! name = "silicone"                # free text
//! seed = 46                        # drives every draw
//! look = "silicone"                # "silicone" | "chicken-skin"
//! surface_z_m = -0.125             # undeformed tissue top, PSM base frame (z up)
//!
//! [demonstrations]
//! count = 46
//! duration_s = [20.0, 30.0]
//! palpation_fraction = 0.5         # the rest are retractions
//!
//! [split]
//! train = 16
//! validation = 8
//! test = 22
//! seen_viewpoints = [0, 1, 2, 3]   # train/validation use only these; test uses every viewpoint
//!
//! [[arms]]                         # one or more PSMs; demonstrations alternate between arms
//! side = "right"                   # "left" | "right"
//! tissue_center_m = [0.0, 0.0]     # x, y of the manipulated area in that arm's base frame
//! viewpoints = [0, 1, 2, 3, 4, 5, 6, 7, 8]
//!
//! [tissue]
//! k_x_n_per_m = { mean = 168.0, std = 47.0, min = 40.0, max = 400.0 }
//! # k_y_n_per_m, k_z_tension_n_per_m, k_z_compression_n_per_m alike
//! plastic_fraction = 0.0           # share of demonstrations whose tissue flows plastically
//! plastic_time_constant_s = [1.0, 3.0]
//!
//! [motion]                         # demonstration paths
//! workspace_radius_m = 0.015       # tool stays within this x-y radius of the tissue centre
//! hover_height_m = [0.010, 0.020]  # above the surface between contacts
//! press_depth_m = [0.003, 0.008]   # palpation indentation
//! pull_height_m = [0.008, 0.016]   # retraction lift above the surface
//! lateral_m = [0.002, 0.006]       # lateral motion while in contact
//! speed_m_per_s = [0.006, 0.015]
//! site_pattern = "disk"            # "disk" (uniform) | "ring" (on the rim, lateral along it)
//!
//! [labels]                         # optional; the defaults are the paper's downsampling
//! contact_stride_frames = 45       # crowd contact labels on every Nth frame ...
//! contact_prefix_frames = 3000     # ... of the first this-many frames
//! position_stride_frames = 10
//!
//! [controller]                     # joint servo: second-order tracking, deflected by contact
//! bandwidth_hz = 30.0
//! damping_ratio = 0.9
//! joint_stiffness = [40.0, 40.0, 2500.0, 2.0, 2.0, 2.0]   # N·m/rad (revolute), N/m (insertion)
//!
//! [dynamics]                       # unmodelled effort terms, per chain joint (N·m or N)
//! coulomb_friction = [..6]
//! viscous_friction = [..6]        # per rad/s or m/s
//! gravity_residual = [..6]        # amplitude of the configuration-dependent residual
//! inertia_residual = [..6]        # kg·m² or kg, times joint acceleration
//! effort_noise = [..6]            # white noise std per 1 kHz sample
//! effort_drift = [..6]            # slowly varying bias std (first-order, 2 s correlation)
//! # multiplicative (load-scaled) errors: the fit's offset cannot absorb these (optional, default 0)
//! torque_gain_bias = [..6]        # systematic relative error of the current→torque constants
//! torque_gain_spread = [..6]      # std of its per-demonstration variation (relative)
//! load_friction = [..6]           # transmission friction as a fraction of the contact torque
//!
//! [sensor]
//! noise_n = 0.02                   # white noise std per axis
//! bias_n = 0.02                    # per-demonstration constant bias std per axis
//!
//! [[viewpoints]]                   # stereo cameras, PSM base frame; see `scene::Viewpoint`
//! eye_m = [0.0, -0.0996, -0.0204]
//! look_at_m = [0.0, 0.0, -0.104]
//! up = [0.0, 0.0, 1.0]
//! baseline_m = 0.005
//! focal_px = 720.0
//! ```

use crate::twin::scene::{TissueLook, Viewpoint};
use haptics_runtime::config::DemoSplit;
use haptics_runtime::estimation::stiffness::DIRECTIONS;
use haptics_runtime::validate::{Problem, Problems, exact, key};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Chain joints of a PSM (the jaw is separate).
pub const CHAIN_JOINTS: usize = 6;

/// The shipped suites, embedded so they load from any working directory.
const SUITES: [(&str, &str); 2] = [
    ("silicone", include_str!("../../../config/suites/silicone.toml")),
    ("realistic", include_str!("../../../config/suites/realistic.toml")),
];

/// Errors loading a scenario.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("cannot read scenario {path}: {source}")]
    Read { path: String, source: std::io::Error },
    /// The file is not UTF-8 text.
    #[error("scenario {path} {source}")]
    NotUtf8 { path: String, source: haptics_runtime::validate::NotUtf8 },
    /// The text is not valid TOML for the scenario format (unknown key, wrong type, ...).
    #[error("{origin}: {message}")]
    Parse { origin: String, message: String },
    /// The file parsed but its values are inconsistent; every problem names its key.
    #[error("{origin}: invalid scenario: {}", join_problems(.problems))]
    Invalid { origin: String, problems: Vec<Problem> },
    /// `Scenario::suite` got a name it does not ship.
    #[error("unknown suite {0:?} (shipped: silicone, realistic)")]
    UnknownSuite(String),
}

use haptics_runtime::validate::join_problems;

/// Lowest tissue stiffness a scenario may draw (`tissue.k_*`).
pub const STIFFNESS_MIN_N_PER_M: f64 = 1.0;
/// Highest tissue stiffness a scenario may draw (`tissue.k_*`).
pub const STIFFNESS_MAX_N_PER_M: f64 = 1e5;
/// Most demonstrations a scenario may hold (`demonstrations.count`): ~8 h of 1 kHz data at 30 s each.
pub const MAX_DEMONSTRATIONS: u32 = 1000;

/// A normal distribution clamped to `[min, max]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NormalRange {
    /// Mean of the draw.
    pub mean: f64,
    /// Standard deviation of the draw.
    pub std: f64,
    /// Draws below are clamped up.
    pub min: f64,
    /// Draws above are clamped down.
    pub max: f64,
}

impl NormalRange {
    fn draw(&self, rng: &mut ChaCha8Rng) -> f64 {
        // Validated: std >= 0 and finite, so Normal::new cannot fail; fall back to the mean anyway.
        let v = Normal::new(self.mean, self.std).map(|n| n.sample(rng)).unwrap_or(self.mean);
        v.clamp(self.min, self.max)
    }

    fn check(&self, p: &mut Problems, at: &str) {
        // Tissue stiffness: from very soft tissue (1 N/m) to far stiffer than any organ (1e5 N/m);
        // beyond that the 1 kHz twin's contact force overflows.
        p.range(&key(at, "mean"), self.mean, STIFFNESS_MIN_N_PER_M, STIFFNESS_MAX_N_PER_M);
        p.range(&key(at, "std"), self.std, 0.0, STIFFNESS_MAX_N_PER_M);
        p.range(&key(at, "min"), self.min, STIFFNESS_MIN_N_PER_M, STIFFNESS_MAX_N_PER_M);
        p.range(&key(at, "max"), self.max, STIFFNESS_MIN_N_PER_M, STIFFNESS_MAX_N_PER_M);
        p.ordered(&key(at, "min..max"), self.min, self.max);
        if !(self.min <= self.mean && self.mean <= self.max) {
            p.push(key(at, "mean"), format!("must lie in [min, max] = [{}, {}]", self.min, self.max));
        }
    }
}

/// `[min, max]`, drawn uniformly.
pub type Range = [f64; 2];

fn draw_range(r: Range, rng: &mut ChaCha8Rng) -> f64 {
    if r[1] > r[0] { rng.random_range(r[0]..=r[1]) } else { r[0] }
}

fn check_range(p: &mut Problems, at: &str, r: Range, positive: bool) {
    if !(r[0].is_finite() && r[1].is_finite() && r[0] <= r[1]) {
        p.push(at, format!("must be a non-decreasing pair of finite numbers, got [{}, {}]", r[0], r[1]));
    } else if positive && r[0] <= 0.0 {
        p.push(at, format!("must be > 0, got [{}, {}]", r[0], r[1]));
    }
}

/// Both ends of an already well-formed `[min, max]` within `[lo, hi]` (a plausible physical range).
fn check_upper(p: &mut Problems, at: &str, r: Range, lo: f64, hi: f64) {
    if r[0].is_finite() && r[1].is_finite() && r[0] <= r[1] && !(lo <= r[0] && r[1] <= hi) {
        p.push(at, format!("must lie within [{lo}, {hi}], got [{}, {}]", r[0], r[1]));
    }
}

/// Which side of the patient a PSM stands on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ArmSide {
    Left,
    Right,
}

/// What a demonstration does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DemoKind {
    /// Press into the tissue and release, with lateral motion while pressed.
    Palpation,
    /// Grasp the tissue and pull it up (tension in Z+), then release.
    Retraction,
}

/// Dataset split of a demonstration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Split {
    Train,
    Validation,
    Test,
}

impl Split {
    /// Lower-case name as written in exports.
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Validation => "validation",
            Split::Test => "test",
        }
    }
}

/// `[demonstrations]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemonstrationsSpec {
    /// Number of demonstrations.
    pub count: u32,
    /// Duration range of one demonstration.
    #[serde(deserialize_with = "exact")]
    pub duration_s: Range,
    /// Share of palpations; the rest are retractions.
    pub palpation_fraction: f64,
}

/// `[split]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplitSpec {
    /// Training demonstrations (ids first).
    pub train: u32,
    /// Validation demonstrations (ids after training).
    pub validation: u32,
    /// Test demonstrations (last ids).
    pub test: u32,
    /// Viewpoints train and validation may use; test cycles through all of an arm's viewpoints.
    pub seen_viewpoints: Vec<usize>,
}

/// `[[arms]]`: one PSM and the viewpoints that see it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmSpec {
    /// Left or right PSM.
    pub side: ArmSide,
    /// x, y of the manipulated area in this arm's base frame.
    #[serde(deserialize_with = "exact")]
    pub tissue_center_m: [f64; 2],
    /// Indexes into `[[viewpoints]]`.
    pub viewpoints: Vec<usize>,
}

/// `[tissue]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TissueSpec {
    /// Lateral X stiffness.
    pub k_x_n_per_m: NormalRange,
    /// Lateral Y stiffness.
    pub k_y_n_per_m: NormalRange,
    /// Z stiffness when pulled up (s_z > 0).
    pub k_z_tension_n_per_m: NormalRange,
    /// Z stiffness when pressed down (s_z < 0).
    pub k_z_compression_n_per_m: NormalRange,
    /// Share of demonstrations whose tissue deforms plastically.
    pub plastic_fraction: f64,
    /// Time constant of the plastic flow, drawn per plastic demonstration.
    #[serde(deserialize_with = "exact")]
    pub plastic_time_constant_s: Range,
}

impl TissueSpec {
    /// The four stiffness draws `[x, y, z+, z-]`, in the estimator's direction order.
    pub fn stiffness_draws(&self) -> [&NormalRange; DIRECTIONS] {
        [&self.k_x_n_per_m, &self.k_y_n_per_m, &self.k_z_tension_n_per_m, &self.k_z_compression_n_per_m]
    }

    /// The mean stiffness `[x, y, z+, z-]`: the live estimator's prior on this tissue.
    pub fn mean_k_n_per_m(&self) -> [f64; DIRECTIONS] {
        self.stiffness_draws().map(|d| d.mean)
    }
}

/// `[motion]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionSpec {
    /// The tool stays within this x-y radius of the tissue centre.
    pub workspace_radius_m: f64,
    /// Height above the surface between contacts.
    #[serde(deserialize_with = "exact")]
    pub hover_height_m: Range,
    /// Palpation indentation below the surface.
    #[serde(deserialize_with = "exact")]
    pub press_depth_m: Range,
    /// Retraction lift above the surface.
    #[serde(deserialize_with = "exact")]
    pub pull_height_m: Range,
    /// Lateral travel while in contact.
    #[serde(deserialize_with = "exact")]
    pub lateral_m: Range,
    /// Path speed.
    #[serde(deserialize_with = "exact")]
    pub speed_m_per_s: Range,
    /// Where the contact sites lie (default `disk`).
    #[serde(default)]
    pub site_pattern: SitePattern,
}

/// `motion.site_pattern`: where a demonstration's contact sites lie around the tissue centre.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SitePattern {
    /// Uniform over the disk that leaves room for the lateral travel; lateral travel in a random
    /// direction.
    #[default]
    Disk,
    /// On the rim of that disk, lateral travel along the rim. Every demonstration then spans
    /// nearly the same box, so a per-demonstration min–max normalised position (paper Eq. 4) is
    /// predictable from one frame, as with the paper's long demonstrations.
    Ring,
}

/// `[labels]`: which video frames carry labels. The defaults are the paper's downsampling (crowd
/// contact labels on every 45th of the first 3000 frames; position labels on every 10th).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LabelSpec {
    /// Crowd contact labels on every this-many-th frame.
    pub contact_stride_frames: usize,
    /// Crowd contact labels only within this many first frames of a demonstration.
    pub contact_prefix_frames: usize,
    /// Position labels on every this-many-th frame.
    pub position_stride_frames: usize,
}

impl Default for LabelSpec {
    fn default() -> Self {
        Self { contact_stride_frames: 45, contact_prefix_frames: 3000, position_stride_frames: 10 }
    }
}

/// `[controller]`: the joint servo.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerSpec {
    /// Tracking bandwidth of the second-order joint response.
    pub bandwidth_hz: f64,
    /// Damping ratio of that response.
    pub damping_ratio: f64,
    /// Servo stiffness per chain joint: contact torque deflects q by τ / stiffness.
    #[serde(deserialize_with = "exact")]
    pub joint_stiffness: [f64; CHAIN_JOINTS],
}

/// `[dynamics]`: unmodelled effort terms per chain joint (N·m, or N for the insertion).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DynamicsSpec {
    /// Coulomb friction magnitude.
    #[serde(deserialize_with = "exact")]
    pub coulomb_friction: [f64; CHAIN_JOINTS],
    /// Viscous friction per unit joint velocity.
    #[serde(deserialize_with = "exact")]
    pub viscous_friction: [f64; CHAIN_JOINTS],
    /// Amplitude of the configuration-dependent gravity residual.
    #[serde(deserialize_with = "exact")]
    pub gravity_residual: [f64; CHAIN_JOINTS],
    /// Inertia residual times joint acceleration.
    #[serde(deserialize_with = "exact")]
    pub inertia_residual: [f64; CHAIN_JOINTS],
    /// White noise std per 1 kHz sample.
    #[serde(deserialize_with = "exact")]
    pub effort_noise: [f64; CHAIN_JOINTS],
    /// Std of a slowly varying bias (first-order, 2 s correlation).
    #[serde(deserialize_with = "exact")]
    pub effort_drift: [f64; CHAIN_JOINTS],
    /// Systematic relative error of the current→torque constants (the robot's calibration, the
    /// same in every demonstration): the measured effort is `(1 + bias + spread·N(0,1))` times the
    /// true one. In −0.5 … 0.5; default 0.
    #[serde(default, deserialize_with = "exact")]
    pub torque_gain_bias: [f64; CHAIN_JOINTS],
    /// Std of the per-demonstration variation of that gain (cable re-tensioning, motor heating,
    /// a re-mounted tool), relative; the draw is clamped to ±2.5 std. In 0 … 0.3; default 0.
    #[serde(default, deserialize_with = "exact")]
    pub torque_gain_spread: [f64; CHAIN_JOINTS],
    /// Load-dependent transmission friction: a fraction of the contact torque's magnitude, opposing
    /// the joint's motion (cable and capstan friction grow with tension). In 0 … 0.5; default 0.
    #[serde(default, deserialize_with = "exact")]
    pub load_friction: [f64; CHAIN_JOINTS],
}

/// `[sensor]`: the force sensor under the tissue.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorSpec {
    /// White noise std per axis.
    pub noise_n: f64,
    /// Per-demonstration constant bias std per axis.
    pub bias_n: f64,
}

/// The whole file, as parsed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioSpec {
    /// Free-text name.
    pub name: String,
    /// Drives every draw.
    pub seed: u64,
    /// Tissue appearance.
    pub look: TissueLook,
    /// Height of the undeformed tissue top in the PSM base frame.
    pub surface_z_m: f64,
    /// `[demonstrations]`.
    pub demonstrations: DemonstrationsSpec,
    /// `[split]`.
    pub split: SplitSpec,
    /// `[[arms]]`.
    pub arms: Vec<ArmSpec>,
    /// `[tissue]`.
    pub tissue: TissueSpec,
    /// `[motion]`.
    pub motion: MotionSpec,
    /// `[controller]`.
    pub controller: ControllerSpec,
    /// `[dynamics]`.
    pub dynamics: DynamicsSpec,
    /// `[sensor]`.
    pub sensor: SensorSpec,
    /// `[labels]` (optional: the paper's downsampling).
    #[serde(default)]
    pub labels: LabelSpec,
    /// `[[viewpoints]]`.
    pub viewpoints: Vec<Viewpoint>,
}

/// Tissue stiffness of one demonstration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stiffness {
    /// Lateral X.
    pub x_n_per_m: f64,
    /// Lateral Y.
    pub y_n_per_m: f64,
    /// Z when pulled up.
    pub z_tension_n_per_m: f64,
    /// Z when pressed down.
    pub z_compression_n_per_m: f64,
}

/// One demonstration, fully determined by the scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoSpec {
    /// 0-based id; ids are ordered train, validation, test.
    pub id: u32,
    /// Dataset split.
    pub split: Split,
    /// Index into the scenario's viewpoints.
    pub viewpoint: usize,
    /// Index into the scenario's arms.
    pub arm: usize,
    /// Side of that arm.
    pub side: ArmSide,
    /// Palpation or retraction.
    pub kind: DemoKind,
    /// Length in nanoseconds (a whole number of milliseconds).
    pub duration_ns: u64,
    /// Seed of this demonstration's path and noise.
    pub seed: u64,
    /// Drawn tissue stiffness.
    pub stiffness: Stiffness,
    /// Plastic flow time constant when the tissue deforms plastically.
    pub plastic_time_constant_s: Option<f64>,
}

/// A parsed and validated scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    spec: ScenarioSpec,
    origin: String,
}

/// SplitMix64: decorrelates per-demonstration seeds from the scenario seed.
pub(crate) fn mix_seed(seed: u64, salt: u64) -> u64 {
    let mut z = seed ^ salt.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Scenario {
    /// `twin.scenario`: a shipped suite name (`silicone`, `realistic`) or the path of a scenario
    /// TOML file (anything ending in `.toml` or holding a path separator).
    pub fn load(name_or_path: &str) -> Result<Self, ScenarioError> {
        let as_path = Path::new(name_or_path);
        if name_or_path.ends_with(".toml") || as_path.components().count() > 1 {
            Self::from_file(as_path)
        } else {
            Self::suite(name_or_path)
        }
    }

    /// The demonstrations in `split`.
    pub fn demos_in(&self, split: DemoSplit) -> Vec<DemoSpec> {
        self.demonstrations()
            .into_iter()
            .filter(|d| split == DemoSplit::All || d.split.as_str() == split.as_str())
            .collect()
    }

    /// Ids of the demonstrations in `split`.
    pub fn demo_ids(&self, split: DemoSplit) -> Vec<u32> {
        self.demos_in(split).into_iter().map(|d| d.id).collect()
    }

    /// Reads, parses and validates a scenario file.
    pub fn from_file(path: &Path) -> Result<Self, ScenarioError> {
        let bytes = haptics_runtime::file_input::read_bounded(path, haptics_runtime::file_input::MAX_TEXT_FILE_BYTES)
            .map_err(|source| ScenarioError::Read { path: path.display().to_string(), source })?;
        let text = haptics_runtime::validate::utf8_text(bytes)
            .map_err(|source| ScenarioError::NotUtf8 { path: path.display().to_string(), source })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses and validates scenario text; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        let spec: ScenarioSpec = toml::from_str(text)
            .map_err(|e| ScenarioError::Parse { origin: origin.to_owned(), message: parse_message(text, &e) })?;
        Self::from_spec(spec, origin)
    }

    /// Validates an already-built spec.
    pub fn from_spec(spec: ScenarioSpec, origin: &str) -> Result<Self, ScenarioError> {
        let mut problems = Problems::new();
        validate(&spec, &mut problems);
        problems.into_result().map_err(|problems| ScenarioError::Invalid { origin: origin.to_owned(), problems })?;
        Ok(Self { spec, origin: origin.to_owned() })
    }

    /// A shipped suite: `"silicone"` or `"realistic"` (`config/suites/NAME.toml`, embedded).
    pub fn suite(name: &str) -> Result<Self, ScenarioError> {
        let (_, text) =
            SUITES.iter().find(|(n, _)| *n == name).ok_or_else(|| ScenarioError::UnknownSuite(name.to_owned()))?;
        Self::from_toml_str(text, &format!("config/suites/{name}.toml"))
    }

    /// The parsed values.
    pub fn spec(&self) -> &ScenarioSpec {
        &self.spec
    }

    /// Where the scenario came from (file path or suite name).
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// Every demonstration, ids `0..count`, in split order (train, validation, test).
    pub fn demonstrations(&self) -> Vec<DemoSpec> {
        let s = &self.spec;
        let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(s.seed, 0xD3E0));
        let n_train = s.split.train;
        let n_val = s.split.validation;
        // Per-split round-robin counters, so each split covers its viewpoints evenly.
        let mut seen_cursor = [0usize; 2];
        let mut test_cursor = 0usize;
        (0..s.demonstrations.count)
            .map(|id| {
                let split = if id < n_train {
                    Split::Train
                } else if id < n_train + n_val {
                    Split::Validation
                } else {
                    Split::Test
                };
                let arm = id as usize % s.arms.len();
                let arm_spec = &s.arms[arm];
                let viewpoint = match split {
                    Split::Train | Split::Validation => {
                        let seen: Vec<usize> = arm_spec
                            .viewpoints
                            .iter()
                            .copied()
                            .filter(|v| s.split.seen_viewpoints.contains(v))
                            .collect();
                        let c = &mut seen_cursor[usize::from(split == Split::Validation)];
                        let v = seen[*c % seen.len()];
                        *c += 1;
                        v
                    }
                    Split::Test => {
                        // Walk unseen viewpoints first so small test sets still include them.
                        let mut order: Vec<usize> = arm_spec
                            .viewpoints
                            .iter()
                            .copied()
                            .filter(|v| !s.split.seen_viewpoints.contains(v))
                            .collect();
                        order.extend(
                            arm_spec.viewpoints.iter().copied().filter(|v| s.split.seen_viewpoints.contains(v)),
                        );
                        let v = order[(test_cursor / s.arms.len()) % order.len()];
                        test_cursor += 1;
                        v
                    }
                };
                let kind = if rng.random_bool(s.demonstrations.palpation_fraction.clamp(0.0, 1.0)) {
                    DemoKind::Palpation
                } else {
                    DemoKind::Retraction
                };
                let duration_ms = (draw_range(s.demonstrations.duration_s, &mut rng) * 1000.0).round() as u64;
                let t = &s.tissue;
                let stiffness = Stiffness {
                    x_n_per_m: t.k_x_n_per_m.draw(&mut rng),
                    y_n_per_m: t.k_y_n_per_m.draw(&mut rng),
                    z_tension_n_per_m: t.k_z_tension_n_per_m.draw(&mut rng),
                    z_compression_n_per_m: t.k_z_compression_n_per_m.draw(&mut rng),
                };
                let plastic = rng.random_bool(t.plastic_fraction.clamp(0.0, 1.0));
                let tau = draw_range(t.plastic_time_constant_s, &mut rng);
                DemoSpec {
                    id,
                    split,
                    viewpoint,
                    arm,
                    side: arm_spec.side,
                    kind,
                    duration_ns: duration_ms * 1_000_000,
                    seed: mix_seed(s.seed, u64::from(id) + 1),
                    stiffness,
                    plastic_time_constant_s: plastic.then_some(tau),
                }
            })
            .collect()
    }
}

/// A TOML error as the user needs it. A missing section or key is reported by toml at the span of
/// the table that lacks it, which for a top-level section is the whole file ("line 1"); name the
/// dotted path instead.
fn parse_message(text: &str, e: &toml::de::Error) -> String {
    let msg = e.message();
    let Some(field) = msg.strip_prefix("missing field `").and_then(|m| m.split('`').next()) else {
        return e.to_string();
    };
    const SECTIONS: [&str; 9] =
        ["demonstrations", "split", "arms", "tissue", "motion", "controller", "dynamics", "sensor", "viewpoints"];
    let start = e.span().map_or(0, |s| s.start);
    // The table the field is missing from: the last `[header]` at or before the span.
    let header = text
        .get(..start.min(text.len()))
        .and_then(|before| {
            let line_start = text[start.min(text.len())..].lines().next().filter(|l| l.trim_start().starts_with('['));
            line_start.or_else(|| before.lines().rev().find(|l| l.trim_start().starts_with('[')))
        })
        .map(|l| l.trim().trim_start_matches('[').split(']').next().unwrap_or("").trim().to_owned())
        .filter(|h| !h.is_empty() && start > 0);
    match header {
        Some(h) => format!("missing key `{h}.{field}` (required in [{h}]; see config/suites/README.md)"),
        None if SECTIONS.contains(&field) => {
            let brackets =
                if matches!(field, "arms" | "viewpoints") { format!("[[{field}]]") } else { format!("[{field}]") };
            format!("missing section {brackets} (required; see config/suites/README.md)")
        }
        None => format!("missing top-level key `{field}` (required; see config/suites/README.md)"),
    }
}

/// Collects every problem of a spec, each under its key.
fn validate(s: &ScenarioSpec, p: &mut Problems) {
    p.range("surface_z_m", s.surface_z_m, -0.30, 0.0);

    let d = &s.demonstrations;
    p.count("demonstrations.count", u64::from(d.count), 1, u64::from(MAX_DEMONSTRATIONS));
    check_range(p, "demonstrations.duration_s", d.duration_s, true);
    if d.duration_s[1].is_finite() && d.duration_s[1] > 600.0 {
        p.push("demonstrations.duration_s", "must be at most 600 s per demonstration");
    }
    p.range("demonstrations.palpation_fraction", d.palpation_fraction, 0.0, 1.0);

    let sp = &s.split;
    let total = u64::from(sp.train) + u64::from(sp.validation) + u64::from(sp.test);
    if total != u64::from(d.count) {
        p.push(
            "split",
            format!(
                "train + validation + test = {} + {} + {} = {total}, must equal demonstrations.count = {}",
                sp.train, sp.validation, sp.test, d.count
            ),
        );
    }
    for (i, v) in sp.seen_viewpoints.iter().enumerate() {
        if *v >= s.viewpoints.len() {
            p.push(
                format!("split.seen_viewpoints[{i}]"),
                format!("viewpoint {v} does not exist ({} defined)", s.viewpoints.len()),
            );
        }
    }

    if s.arms.is_empty() {
        p.push("arms", "at least one [[arms]] entry is required");
    }
    for (a, arm) in s.arms.iter().enumerate() {
        let at = format!("arms[{a}]");
        for (j, c) in arm.tissue_center_m.iter().enumerate() {
            p.range(&format!("{at}.tissue_center_m[{j}]"), *c, -0.1, 0.1);
        }
        if arm.viewpoints.is_empty() {
            p.push(key(&at, "viewpoints"), "must list at least one viewpoint");
        }
        for (i, v) in arm.viewpoints.iter().enumerate() {
            if *v >= s.viewpoints.len() {
                p.push(
                    format!("{at}.viewpoints[{i}]"),
                    format!("viewpoint {v} does not exist ({} defined)", s.viewpoints.len()),
                );
            }
        }
        let has_seen = arm.viewpoints.iter().any(|v| sp.seen_viewpoints.contains(v));
        if !has_seen && sp.train + sp.validation > 0 {
            p.push(
                key(&at, "viewpoints"),
                "none is in split.seen_viewpoints, so train/validation demonstrations have no camera",
            );
        }
    }

    let t = &s.tissue;
    t.k_x_n_per_m.check(p, "tissue.k_x_n_per_m");
    t.k_y_n_per_m.check(p, "tissue.k_y_n_per_m");
    t.k_z_tension_n_per_m.check(p, "tissue.k_z_tension_n_per_m");
    t.k_z_compression_n_per_m.check(p, "tissue.k_z_compression_n_per_m");
    p.range("tissue.plastic_fraction", t.plastic_fraction, 0.0, 1.0);
    check_range(p, "tissue.plastic_time_constant_s", t.plastic_time_constant_s, true);
    check_upper(p, "tissue.plastic_time_constant_s", t.plastic_time_constant_s, 0.01, 1000.0);

    let m = &s.motion;
    p.range("motion.workspace_radius_m", m.workspace_radius_m, 0.0, 0.05);
    check_range(p, "motion.hover_height_m", m.hover_height_m, true);
    check_range(p, "motion.press_depth_m", m.press_depth_m, true);
    check_range(p, "motion.pull_height_m", m.pull_height_m, true);
    check_range(p, "motion.lateral_m", m.lateral_m, false);
    check_range(p, "motion.speed_m_per_s", m.speed_m_per_s, true);
    check_upper(p, "motion.speed_m_per_s", m.speed_m_per_s, 1e-4, 0.5);
    if m.hover_height_m[1] > 0.05 || m.press_depth_m[1] > 0.02 || m.pull_height_m[1] > 0.03 {
        p.push("motion", "heights must stay within the benchtop: hover <= 0.05 m, press <= 0.02 m, pull <= 0.03 m");
    }
    if m.lateral_m[1] > m.workspace_radius_m && m.workspace_radius_m.is_finite() {
        p.push("motion.lateral_m", "lateral travel must not exceed motion.workspace_radius_m");
    }

    let l = &s.labels;
    for (name, v) in [
        ("labels.contact_stride_frames", l.contact_stride_frames),
        ("labels.contact_prefix_frames", l.contact_prefix_frames),
        ("labels.position_stride_frames", l.position_stride_frames),
    ] {
        if v == 0 {
            p.push(name, "must be at least 1");
        }
    }

    let c = &s.controller;
    p.range("controller.bandwidth_hz", c.bandwidth_hz, 0.5, 100.0);
    p.range("controller.damping_ratio", c.damping_ratio, 0.3, 3.0);
    for (j, k) in c.joint_stiffness.iter().enumerate() {
        // N·m/rad (revolute) or N/m (insertion): a compliant wrist to a near-rigid insertion.
        p.range(&format!("controller.joint_stiffness[{j}]"), *k, 0.1, 1e6);
    }

    let dy = &s.dynamics;
    for (name, values) in [
        ("coulomb_friction", &dy.coulomb_friction),
        ("viscous_friction", &dy.viscous_friction),
        ("gravity_residual", &dy.gravity_residual),
        ("inertia_residual", &dy.inertia_residual),
        ("effort_noise", &dy.effort_noise),
        ("effort_drift", &dy.effort_drift),
    ] {
        for (j, v) in values.iter().enumerate() {
            // N·m or N: a dVRK's unmodelled terms are below 1; 10 leaves room for a bad arm.
            p.range(&format!("dynamics.{name}[{j}]"), *v, 0.0, 10.0);
        }
    }
    for (name, values, lo, hi) in [
        ("torque_gain_bias", &dy.torque_gain_bias, -0.5, 0.5),
        ("torque_gain_spread", &dy.torque_gain_spread, 0.0, 0.3),
        ("load_friction", &dy.load_friction, 0.0, 0.5),
    ] {
        for (j, v) in values.iter().enumerate() {
            p.range(&format!("dynamics.{name}[{j}]"), *v, lo, hi);
        }
    }
    for j in 0..CHAIN_JOINTS {
        // The gain must stay positive over the whole clamped draw.
        let lowest = 1.0 + dy.torque_gain_bias[j] - 2.5 * dy.torque_gain_spread[j];
        if lowest < 0.1 {
            p.push(
                format!("dynamics.torque_gain_spread[{j}]"),
                format!("with torque_gain_bias[{j}] the gain can fall to {lowest:.2}: 1 + bias − 2.5·spread must be at least 0.1"),
            );
        }
    }

    p.range("sensor.noise_n", s.sensor.noise_n, 0.0, 1.0);
    p.range("sensor.bias_n", s.sensor.bias_n, 0.0, 1.0);

    if s.viewpoints.is_empty() {
        p.push("viewpoints", "at least one [[viewpoints]] entry is required");
    }
    for (i, v) in s.viewpoints.iter().enumerate() {
        let at = format!("viewpoints[{i}]");
        let before = p.0.len();
        for (name, xs) in [("eye_m", v.eye_m), ("look_at_m", v.look_at_m), ("up", v.up)] {
            for (j, x) in xs.iter().enumerate() {
                p.range(&format!("{at}.{name}[{j}]"), *x, -1.0, 1.0);
            }
        }
        p.range(&key(&at, "baseline_m"), v.baseline_m, 0.001, 0.05);
        p.range(&key(&at, "focal_px"), v.focal_px, 100.0, 10_000.0);
        if p.0.len() == before {
            // Only a well-formed camera can be checked against the workspace.
            for (a, arm) in s.arms.iter().enumerate().filter(|(_, arm)| arm.viewpoints.contains(&i)) {
                let scenes = crate::twin::mechanics::workspace_scenes(s, arm);
                if let Err(msg) = crate::twin::render::frames_tool(v, scenes) {
                    p.push(at.clone(), format!("puts the tool out of frame for arms[{a}]: {msg}"));
                }
            }
        }
    }
}

/// Corners of the box the tool tip can reach in one arm's demonstrations.
pub(crate) fn workspace_corners(s: &ScenarioSpec, arm: &ArmSpec) -> Vec<[f64; 3]> {
    let r = if s.motion.workspace_radius_m.is_finite() { s.motion.workspace_radius_m } else { 0.0 };
    let low = s.surface_z_m - s.motion.press_depth_m[1].max(0.0);
    let high = s.surface_z_m + s.motion.hover_height_m[1].max(s.motion.pull_height_m[1]).max(0.0);
    let [cx, cy] = arm.tissue_center_m;
    let mut corners = Vec::with_capacity(8);
    for x in [cx - r, cx + r] {
        for y in [cy - r, cy + r] {
            for z in [low, high] {
                corners.push([x, y, z]);
            }
        }
    }
    corners
}

#[cfg(test)]
mod fuzz;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_suites_parse_and_split_like_the_paper() {
        for (name, count, train, val, test) in [("silicone", 46, 16, 8, 22), ("realistic", 40, 12, 0, 28)] {
            let s = Scenario::suite(name).unwrap_or_else(|e| panic!("{e}"));
            let demos = s.demonstrations();
            assert_eq!(demos.len(), count);
            let n = |sp: Split| demos.iter().filter(|d| d.split == sp).count();
            assert_eq!((n(Split::Train), n(Split::Validation), n(Split::Test)), (train, val, test), "{name}");
        }
    }

    fn silicone_text() -> &'static str {
        SUITES[0].1
    }

    /// The keys of an invalid scenario's problems (panics if it is valid or fails to parse).
    fn problem_keys(text: &str) -> Vec<String> {
        match Scenario::from_toml_str(text, "test.toml") {
            Err(ScenarioError::Invalid { problems, .. }) => problems.into_iter().map(|p| p.key).collect(),
            other => panic!("expected Invalid, got {other:?}"),
        }
    }

    #[test]
    fn an_unknown_key_is_named() {
        let text = silicone_text().replace("[sensor]\n", "[sensor]\nnoise_level = 3\n");
        let err = Scenario::from_toml_str(&text, "test.toml").unwrap_err();
        assert!(matches!(err, ScenarioError::Parse { .. }), "{err}");
        assert!(err.to_string().contains("noise_level") && err.to_string().contains("test.toml"), "{err}");
    }

    #[test]
    fn nan_and_inverted_ranges_name_their_keys() {
        let text = silicone_text()
            .replace("noise_n = 0.02", "noise_n = nan")
            .replace("duration_s = [40.0, 50.0]", "duration_s = [50.0, 40.0]")
            .replace("contact_stride_frames = 20", "contact_stride_frames = 0")
            .replace(
                "k_x_n_per_m = { mean = 168.0, std = 47.0, min = 60.0, max = 320.0 }",
                "k_x_n_per_m = { mean = 168.0, std = 47.0, min = 320.0, max = 60.0 }",
            );
        let keys = problem_keys(&text);
        for k in [
            "sensor.noise_n",
            "demonstrations.duration_s",
            "tissue.k_x_n_per_m.min..max",
            "labels.contact_stride_frames",
        ] {
            assert!(keys.iter().any(|x| x == k), "{k} missing from {keys:?}");
        }
    }

    #[test]
    fn multiplicative_effort_errors_are_optional_and_checked() {
        // Absent keys default to no multiplicative error.
        let plain: String = silicone_text()
            .lines()
            .filter(|l| {
                !l.starts_with("torque_gain_bias")
                    && !l.starts_with("torque_gain_spread")
                    && !l.starts_with("load_friction")
            })
            .map(|l| format!("{l}\n"))
            .collect();
        let s = Scenario::from_toml_str(&plain, "t").unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(s.spec().dynamics.torque_gain_bias, [0.0; CHAIN_JOINTS]);
        assert_eq!(s.spec().dynamics.load_friction, [0.0; CHAIN_JOINTS]);
        let bad = plain.replace(
            "effort_drift = ",
            "torque_gain_bias = [nan, 0.0, 0.0, 0.0, 0.0, 0.0]\n\
             torque_gain_spread = [0.0, 0.35, 0.0, 0.0, 0.0, 0.0]\n\
             load_friction = [0.0, 0.0, -0.1, 0.0, 0.0, 0.0]\neffort_drift = ",
        );
        let keys = problem_keys(&bad);
        for k in ["dynamics.torque_gain_bias[0]", "dynamics.torque_gain_spread[1]", "dynamics.load_friction[2]"] {
            assert!(keys.iter().any(|x| x == k), "{k} missing from {keys:?}");
        }
        let negative = plain.replace(
            "effort_drift = ",
            "torque_gain_bias = [-0.5, 0.0, 0.0, 0.0, 0.0, 0.0]\n\
             torque_gain_spread = [0.2, 0.0, 0.0, 0.0, 0.0, 0.0]\neffort_drift = ",
        );
        assert_eq!(problem_keys(&negative), ["dynamics.torque_gain_spread[0]"]);
    }

    #[test]
    fn split_counts_must_sum_to_the_total() {
        let keys = problem_keys(&silicone_text().replace("test = 22", "test = 21"));
        assert_eq!(keys, ["split"]);
        let err = Scenario::from_toml_str(&silicone_text().replace("test = 22", "test = 21"), "t").unwrap_err();
        assert!(err.to_string().contains("must equal demonstrations.count = 46"), "{err}");
    }

    #[test]
    fn a_viewpoint_that_loses_the_tool_is_rejected() {
        // Viewpoint 0 turned to look 10 cm to the side of the workspace.
        let text = silicone_text().replacen(
            "look_at_m = [0.0000, 0.0000, -0.1040]",
            "look_at_m = [0.1000, 0.0000, -0.1250]",
            1,
        );
        let keys = problem_keys(&text);
        assert_eq!(keys, ["viewpoints[0]"]);
        // And one that points away from it entirely.
        let text = silicone_text().replacen(
            "look_at_m = [0.0000, 0.0000, -0.1040]",
            "look_at_m = [0.0000, -0.3000, -0.0200]",
            1,
        );
        assert_eq!(problem_keys(&text), ["viewpoints[0]"]);
    }

    #[test]
    fn demonstrations_are_deterministic_and_test_covers_unseen_viewpoints() {
        let s = Scenario::suite("silicone").unwrap();
        assert_eq!(s.demonstrations(), Scenario::suite("silicone").unwrap().demonstrations());
        let demos = s.demonstrations();
        let seen = &s.spec().split.seen_viewpoints;
        assert!(demos.iter().filter(|d| d.split != Split::Test).all(|d| seen.contains(&d.viewpoint)));
        let mut test_views: Vec<usize> = demos.iter().filter(|d| d.split == Split::Test).map(|d| d.viewpoint).collect();
        test_views.sort_unstable();
        test_views.dedup();
        assert_eq!(test_views, (0..9).collect::<Vec<_>>(), "test uses all nine viewpoints");
        let r = Scenario::suite("realistic").unwrap().demonstrations();
        assert!(r.iter().any(|d| d.side == ArmSide::Left) && r.iter().any(|d| d.side == ArmSide::Right));
        let kinds = |k: DemoKind| demos.iter().filter(|d| d.kind == k).count();
        assert!(kinds(DemoKind::Palpation) > 10 && kinds(DemoKind::Retraction) > 10);
        assert!(matches!(Scenario::suite("nope"), Err(ScenarioError::UnknownSuite(_))));
    }

    fn parse_error(text: &str) -> String {
        match Scenario::from_toml_str(text, "test.toml") {
            Err(e @ ScenarioError::Parse { .. }) => e.to_string(),
            other => panic!("expected a parse error, got {other:?}"),
        }
    }

    #[test]
    fn fixed_length_arrays_must_have_exactly_their_length() {
        let eye = silicone_text().replacen("eye_m = [", "eye_m = [0.0, ", 1);
        let err = parse_error(&eye);
        assert!(err.contains("eye_m") && err.contains("exactly 3 values, got 4"), "{err}");
        let joints = silicone_text().replace("joint_stiffness = [40.0,", "joint_stiffness = [40.0, 40.0,");
        let err = parse_error(&joints);
        assert!(err.contains("joint_stiffness") && err.contains("exactly 6 values, got 7"), "{err}");
        let range = silicone_text().replace("speed_m_per_s = [0.006,", "speed_m_per_s = [0.006, 0.007,");
        let err = parse_error(&range);
        assert!(err.contains("speed_m_per_s") && err.contains("exactly 2 values, got 3"), "{err}");
    }

    #[test]
    fn a_missing_section_or_key_is_named() {
        let no_sensor: String = silicone_text()
            .lines()
            .filter(|l| !l.starts_with("[sensor]") && !l.starts_with("noise_n") && !l.starts_with("bias_n"))
            .map(|l| format!("{l}\n"))
            .collect();
        let err = parse_error(&no_sensor);
        assert!(err.contains("missing section [sensor]") && !err.contains("line 1"), "{err}");
        let no_count: String =
            silicone_text().lines().filter(|l| !l.starts_with("count =")).map(|l| format!("{l}\n")).collect();
        let err = parse_error(&no_count);
        assert!(err.contains("missing key `demonstrations.count`"), "{err}");
        let no_seed: String =
            silicone_text().lines().filter(|l| !l.starts_with("seed =")).map(|l| format!("{l}\n")).collect();
        let err = parse_error(&no_seed);
        assert!(err.contains("missing top-level key `seed`"), "{err}");
    }

    #[test]
    fn stiffness_outside_the_plausible_range_is_named() {
        let k = "k_x_n_per_m = { mean = 168.0, std = 47.0, min = 60.0, max = 320.0 }";
        assert!(silicone_text().contains(k));
        for (mean, max) in [("1e6", "1e7"), ("1e9", "1e9"), ("nan", "320.0")] {
            let text = silicone_text()
                .replace(k, &format!("k_x_n_per_m = {{ mean = {mean}, std = 47.0, min = 60.0, max = {max} }}"));
            let keys = problem_keys(&text);
            assert!(keys.iter().any(|k| k == "tissue.k_x_n_per_m.mean"), "{mean}: {keys:?}");
        }
        // 1e5 N/m (the documented maximum) is accepted.
        let text = silicone_text().replace(k, "k_x_n_per_m = { mean = 1e5, std = 0.0, min = 5e4, max = 1e5 }");
        Scenario::from_toml_str(&text, "t").unwrap_or_else(|e| panic!("{e}"));
    }

    #[test]
    fn demonstration_counts_are_bounded() {
        let text = silicone_text().replace("count = 46", "count = 10000").replace("test = 22", "test = 9976");
        let keys = problem_keys(&text);
        assert_eq!(keys, ["demonstrations.count"]);
        let err = Scenario::from_toml_str(&text, "t").unwrap_err().to_string();
        assert!(err.contains("1..=1000") && err.contains("10000"), "{err}");
    }

    #[test]
    fn invalid_utf8_names_the_file_and_the_position() {
        let dir = std::env::temp_dir().join(format!("haptics-scen-utf8-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("bad.toml");
        let mut bytes = b"name = \"x\"\nseed = 4\xff\n".to_vec();
        bytes.extend_from_slice(silicone_text().as_bytes());
        std::fs::write(&path, bytes).unwrap();
        let err = Scenario::from_file(&path).unwrap_err().to_string();
        let _ = std::fs::remove_dir_all(&dir);
        assert!(err.contains("bad.toml") && err.contains("line 2, column 9"), "{err}");
    }
}
