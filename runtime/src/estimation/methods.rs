//! The paper's estimation methods, computed side by side every tick by one [`Estimator`]
//! (docs/timing.md, docs/method.md).
//!
//! Hot path: [`Estimator::push_kinematics`], [`Estimator::push_vision`],
//! [`Estimator::push_ground_truth`] and [`Estimator::tick`] run in the 1 kHz loop: they do not
//! allocate, block, read a clock or panic; everything is preallocated in [`Estimator::new`].

use super::EstimationError;
use super::contact::{ContactEvent, ContactParams, ContactTracker, ms_to_ns, norm3};
use super::history::{KinSample, KinematicHistory};
use super::onset::{OnsetParams, effort_rise_n, refine_onset};
use super::stiffness::{DIRECTIONS, OnlineStiffness, OnlineStiffnessParams, Rls2, apply_stiffness};
use crate::contract::{
    ContactCode, ForceCommand, GroundTruth, KinematicState, VisionEstimate, fault_flags, kinematic_flags, vision_flags,
};
use crate::validate::{Problems, key};
use serde::Deserialize;
use std::fmt;
use std::str::FromStr;

/// A force estimation method; the discriminant is its stable id (`ForceCommand::method`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Deserialize)]
pub enum Method {
    /// The robot's joint-torque estimate (baseline).
    #[serde(rename = "F_PSM")]
    FPsm = 1,
    /// Contact and stiffness from the force sensor (best case).
    #[serde(rename = "C_FS-K_FS")]
    CfsKfs = 2,
    /// Contact from vision, stiffness from the force sensor.
    #[serde(rename = "C_V-K_FS")]
    CvKfs = 3,
    /// Contact from vision, stiffness from F_PSM: the paper's approach.
    #[default]
    #[serde(rename = "C_V-K_PSM")]
    CvKpsm = 4,
    /// `F = d·(p_des − p) + e`, fitted against F_PSM.
    #[serde(rename = "PosDiff")]
    PosDiff = 5,
    /// `F = k·(p̂_t − p̂_τ)` from vision's normalised position, no robot state.
    #[serde(rename = "FullVision")]
    FullVision = 6,
}

impl Method {
    /// How many methods there are.
    pub const COUNT: usize = 6;
    /// Every method, in id order (index `i` has id `i + 1`).
    pub const ALL: [Method; Method::COUNT] =
        [Method::FPsm, Method::CfsKfs, Method::CvKfs, Method::CvKpsm, Method::PosDiff, Method::FullVision];

    /// Stable numeric id.
    pub fn id(self) -> u32 {
        self as u32
    }

    /// Index into per-method arrays.
    pub fn index(self) -> usize {
        self as usize - 1
    }

    /// The paper's name, also the config string.
    pub fn name(self) -> &'static str {
        ["F_PSM", "C_FS-K_FS", "C_V-K_FS", "C_V-K_PSM", "PosDiff", "FullVision"][self.index()]
    }

    /// The method with this id.
    pub fn from_id(id: u32) -> Option<Method> {
        Method::ALL.into_iter().find(|m| m.id() == id)
    }

    /// The method with this name (exact, as [`Method::name`]).
    pub fn from_name(name: &str) -> Option<Method> {
        Method::ALL.into_iter().find(|m| m.name() == name)
    }

    /// Fault bits that make this method's output untrustworthy (the shaper fades on these).
    pub fn fault_mask(self) -> u32 {
        use fault_flags::*;
        let kin = KINEMATICS_STALE | NO_KINEMATICS_YET | NON_FINITE_INPUT | KINEMATICS_DEAD | KINEMATICS_BRIDGED;
        let vision = VISION_STALE | NO_VISION_YET | NON_FINITE_INPUT | CAMERA_DEAD | VISION_DEAD | CONTACT_HELD;
        match self {
            Method::FPsm | Method::PosDiff => kin | EFFORT_MISSING,
            Method::CfsKfs => kin,
            Method::CvKfs => kin | vision,
            Method::CvKpsm => kin | vision | EFFORT_MISSING,
            Method::FullVision => vision | EFFORT_MISSING,
        }
    }

    /// Uses the vision contact signal.
    pub fn uses_vision_contact(self) -> bool {
        matches!(self, Method::CvKfs | Method::CvKpsm | Method::FullVision)
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = EstimationError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Method::from_name(s).ok_or_else(|| EstimationError::UnknownMethod(s.to_owned()))
    }
}

/// Settings of the PosDiff baseline's live fit.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PosDiffParams {
    /// Prior scale d per axis.
    pub prior_d_n_per_m: f64,
    /// Prior standard deviation of d (large: learn fast).
    pub prior_d_std_n_per_m: f64,
    /// Prior standard deviation of the offset e.
    pub prior_offset_std_n: f64,
    /// RLS forgetting factor per update.
    pub forgetting_factor: f64,
    /// Clamp of d.
    pub d_min_n_per_m: f64,
    /// Clamp of d.
    pub d_max_n_per_m: f64,
}

impl Default for PosDiffParams {
    fn default() -> Self {
        Self {
            prior_d_n_per_m: 100.0,
            prior_d_std_n_per_m: 1000.0,
            prior_offset_std_n: 1.0,
            forgetting_factor: 0.9995,
            d_min_n_per_m: 0.0,
            d_max_n_per_m: 1e5,
        }
    }
}

impl PosDiffParams {
    /// Range checks, NaN-proof.
    pub fn validate(&self, key_prefix: &str, problems: &mut Problems) {
        problems.range(&key(key_prefix, "forgetting_factor"), self.forgetting_factor, 0.9, 1.0);
        problems.positive(&key(key_prefix, "prior_d_std_n_per_m"), self.prior_d_std_n_per_m);
        problems.positive(&key(key_prefix, "prior_offset_std_n"), self.prior_offset_std_n);
        problems.ordered(&key(key_prefix, "[d_min_n_per_m, d_max_n_per_m]"), self.d_min_n_per_m, self.d_max_n_per_m);
        problems.range(
            &key(key_prefix, "prior_d_n_per_m"),
            self.prior_d_n_per_m,
            self.d_min_n_per_m,
            self.d_max_n_per_m,
        );
    }
}

/// Settings of FullVision in live use: its scale (force per unit of normalised position) is
/// fitted online from F_PSM while in contact, like the stiffness of C_V-K_PSM, starting at
/// `gain_n`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FullVisionParams {
    /// Prior gain `[x, y, z+, z-]` from normalised displacement (unitless) to force.
    #[serde(deserialize_with = "crate::validate::exact")]
    pub gain_n: [f64; DIRECTIONS],
    /// Fit the gain online from F_PSM (false: `gain_n` fixed).
    pub adapt: bool,
    /// Prior standard deviation of the gain (how fast data overrides `gain_n`).
    pub prior_gain_std_n: f64,
    /// Updates only when the normalised displacement on that axis exceeds this (position noise).
    pub displacement_floor: f64,
    /// Plausible range `[gain / r_soft, gain · r]` per direction, `r_soft` the wider of this and
    /// `stiffness.plausible_ratio_soft`; reaching an end falls back to `gain_n`.
    pub plausible_ratio: f64,
}

impl Default for FullVisionParams {
    fn default() -> Self {
        // ~10 N per unit: a 0.2 normalised indentation (1 cm of a 5 cm demonstration range)
        // gives 2 N, the order of the paper's forces. The normalisation range of a demonstration
        // is not known live, hence the wide plausible range.
        Self {
            gain_n: [10.0; DIRECTIONS],
            adapt: true,
            prior_gain_std_n: 10.0,
            displacement_floor: 0.02,
            plausible_ratio: 10.0,
        }
    }
}

impl FullVisionParams {
    /// Range checks, NaN-proof.
    pub fn validate(&self, key_prefix: &str, problems: &mut Problems) {
        for (i, g) in self.gain_n.iter().enumerate() {
            problems.range(&key(key_prefix, &format!("gain_n[{i}]")), *g, 1e-3, 1e6);
        }
        problems.positive(&key(key_prefix, "prior_gain_std_n"), self.prior_gain_std_n);
        problems.range(&key(key_prefix, "displacement_floor"), self.displacement_floor, 0.0, 1.0);
        problems.range(&key(key_prefix, "plausible_ratio"), self.plausible_ratio, 1.0, 1e6);
    }

    /// The online fit's settings, in the stiffness estimator's terms (force per normalised unit).
    fn as_stiffness(&self, stiffness: &OnlineStiffnessParams) -> OnlineStiffnessParams {
        OnlineStiffnessParams {
            prior_k_n_per_m: Some(self.gain_n),
            adapt: self.adapt,
            displacement_floor_m: self.displacement_floor,
            k_min_n_per_m: 0.0,
            k_max_n_per_m: 1e6,
            prior_k_std_n_per_m: self.prior_gain_std_n,
            plausible_ratio: self.plausible_ratio,
            plausible_ratio_soft: self.plausible_ratio.max(stiffness.plausible_ratio_soft),
            ..stiffness.clone()
        }
    }
}

/// The vision-contact methods fitted from F_PSM are checked against the robot's own estimate:
/// beyond `ratio · (peak ‖F_PSM − F_PSM(τ)‖ of this contact) + margin_n` (F_PSM's rise since
/// the onset, free of its bias) the stiffness model is wrong (a misdated onset, a diverged fit,
/// plastic tissue that does not push back), and the force is limited to that bound, flagged
/// `STIFFNESS_FALLBACK`.
///
/// The same check per axis and now, not against the contact's peak: on each axis the force
/// stays within `[min(r, 0)·(1 + axis_ratio) − axis_margin_n, max(r, 0)·(1 + axis_ratio) +
/// axis_margin_n]`, r = the axis's F_PSM rise since the onset. The interval always holds zero,
/// so the check only ever shrinks a force, never creates one. It catches what the peak bound
/// cannot: a contact the classifier still reports after the tool has lifted off (the model
/// then pulls, the robot feels nothing), or a press-in onset dated inside an unloading.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ForceGuardParams {
    /// Allowed multiple of the contact's F_PSM peak.
    pub ratio: f64,
    /// Allowance above it (F_PSM noise and bias).
    pub margin_n: f64,
    /// Per axis: allowed excess over the axis's current F_PSM rise, as a fraction of it.
    pub axis_ratio: f64,
    /// Per axis: allowance beyond that (F_PSM noise, friction, gain error at small loads).
    pub axis_margin_n: f64,
}

impl Default for ForceGuardParams {
    fn default() -> Self {
        Self { ratio: 2.0, margin_n: 0.2, axis_ratio: 0.5, axis_margin_n: 0.2 }
    }
}

impl ForceGuardParams {
    /// Range checks, NaN-proof.
    pub fn validate(&self, key_prefix: &str, problems: &mut Problems) {
        problems.range(&key(key_prefix, "ratio"), self.ratio, 1.0, 1e3);
        problems.range(&key(key_prefix, "margin_n"), self.margin_n, 0.0, 100.0);
        problems.range(&key(key_prefix, "axis_ratio"), self.axis_ratio, 0.0, 1e3);
        problems.range(&key(key_prefix, "axis_margin_n"), self.axis_margin_n, 0.0, 100.0);
    }

    /// `f` limited per axis by the F_PSM rise `rise_n` (see the type's doc); whether it was.
    pub fn limit_per_axis(&self, f: &mut [f64; 3], rise_n: &[f64; 3]) -> bool {
        let mut limited = false;
        for (x, r) in f.iter_mut().zip(rise_n) {
            let upper = r.max(0.0) * (1.0 + self.axis_ratio) + self.axis_margin_n;
            let lower = r.min(0.0) * (1.0 + self.axis_ratio) - self.axis_margin_n;
            let clamped = x.clamp(lower, upper);
            limited |= clamped != *x;
            *x = clamped;
        }
        limited
    }
}

/// Everything the [`Estimator`] needs; a `[force.estimation]`-style config table.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorParams {
    /// The method whose force is commanded (its paper name, e.g. `"C_V-K_PSM"`).
    pub method: Method,
    /// Kinematic samples kept for onset lookup (≥ 2 s at 1 kHz).
    pub history_capacity: usize,
    /// Vision contact hysteresis, dwell and release ramp.
    pub vision_contact: ContactParams,
    /// Force-sensor contact (C_FS methods).
    pub sensor_contact: ContactParams,
    /// No frame captured within this long → `VISION_STALE` (covers inference latency).
    pub vision_stale_ms: f64,
    /// No kinematic sample within this long → `KINEMATICS_STALE`.
    pub kinematics_stale_ms: f64,
    /// A live kinematics producer whose newest sample is older than `kinematics_stale_ms` is
    /// bridged (the last sample held, `KINEMATICS_BRIDGED`, no fade) for up to this long more;
    /// then it is stale. A dead or stopped producer is never bridged (`KINEMATICS_DEAD`).
    pub kinematics_bridge_ms: f64,
    /// Live stiffness estimation (all three K estimators).
    pub stiffness: OnlineStiffnessParams,
    /// PosDiff live fit.
    pub pos_diff: PosDiffParams,
    /// FullVision live gain.
    pub full_vision: FullVisionParams,
    /// Onset dating from the robot state.
    pub onset: OnsetParams,
    /// Bound of the vision-contact methods' force by F_PSM.
    pub force_guard: ForceGuardParams,
    /// Reset contact, history and fits when the kinematics' demonstration id changes.
    pub reset_on_demo_change: bool,
}

impl Default for EstimatorParams {
    fn default() -> Self {
        Self {
            method: Method::CvKpsm,
            history_capacity: 4096,
            vision_contact: ContactParams::vision_default(),
            sensor_contact: ContactParams::sensor_default(),
            vision_stale_ms: 250.0,
            kinematics_stale_ms: 5.0,
            kinematics_bridge_ms: 50.0,
            stiffness: OnlineStiffnessParams::default(),
            pos_diff: PosDiffParams::default(),
            full_vision: FullVisionParams::default(),
            onset: OnsetParams::default(),
            force_guard: ForceGuardParams::default(),
            reset_on_demo_change: true,
        }
    }
}

impl EstimatorParams {
    /// Range checks of every field, NaN-proof; problems are keyed under `key_prefix`.
    pub fn validate(&self, key_prefix: &str, problems: &mut Problems) {
        problems.count(&key(key_prefix, "history_capacity"), self.history_capacity as u64, 2000, 1 << 20);
        self.vision_contact.validate(&key(key_prefix, "vision_contact"), problems);
        if self.vision_contact.on_threshold > 1.0 {
            problems.push(key(key_prefix, "vision_contact.on_threshold"), "a probability must be <= 1");
        }
        self.sensor_contact.validate(&key(key_prefix, "sensor_contact"), problems);
        problems.range(&key(key_prefix, "vision_stale_ms"), self.vision_stale_ms, 1.0, 10_000.0);
        problems.range(&key(key_prefix, "kinematics_stale_ms"), self.kinematics_stale_ms, 0.5, 1000.0);
        problems.range(&key(key_prefix, "kinematics_bridge_ms"), self.kinematics_bridge_ms, 0.0, 1000.0);
        self.stiffness.validate(&key(key_prefix, "stiffness"), problems);
        self.pos_diff.validate(&key(key_prefix, "pos_diff"), problems);
        self.full_vision.validate(&key(key_prefix, "full_vision"), problems);
        self.onset.validate(&key(key_prefix, "onset"), problems);
        self.force_guard.validate(&key(key_prefix, "force_guard"), problems);
    }
}

/// Everything one tick computed. All forces are raw (unshaped).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TickOutput {
    /// The tick's time.
    pub now_ns: u64,
    /// The selected method.
    pub method: Method,
    /// The selected method's raw force.
    pub force_n: [f64; 3],
    /// Every method's raw force, indexed by [`Method::index`].
    pub method_force_n: [[f64; 3]; Method::COUNT],
    /// Every method's stiffness `[x, y, z+, z-]` (PosDiff: `[d_x, d_y, d_z, d_z]`, FullVision:
    /// its gain, F_PSM: zeros).
    pub method_stiffness: [[f64; DIRECTIONS]; Method::COUNT],
    /// The selected method's stiffness.
    pub stiffness_n_per_m: [f64; DIRECTIONS],
    /// The selected method's contact source (vision for F_PSM / PosDiff, informative only).
    pub contact: ContactCode,
    /// Vision contact state.
    pub vision_contact: ContactCode,
    /// Force-sensor contact state.
    pub sensor_contact: ContactCode,
    /// Onset of the current (or last) vision contact (re-dated from the robot state when
    /// `onset.refine_from_kinematics` found a change point).
    pub vision_onset_ns: u64,
    /// The same onset as dated from the frames alone.
    pub vision_frame_onset_ns: u64,
    /// Per method ([`Method::index`]): the force it commands this tick comes from a fallback:
    /// its live fit left the plausible range in the current contact (back to the prior), or the
    /// force guard limits this tick's force to F_PSM's rise. Never set on a zero force: between
    /// contacts nothing is commanded, so nothing falls back.
    pub method_fallback: [bool; Method::COUNT],
    /// Vision-contact displacement `p_t − p_τ` (zero when free).
    pub displacement_m: [f64; 3],
    /// Fault bits relevant to the selected method ([`Method::fault_mask`]).
    pub faults: u32,
    /// Every fault bit, whichever method it concerns.
    pub all_faults: u32,
    /// Capture time of the newest frame used (0: none).
    pub frame_capture_ns: u64,
    /// Sequence number of that frame.
    pub frame_seq: u64,
    /// Sample time of the kinematics used (0: none).
    pub kinematics_sample_ns: u64,
    /// Sequence number of that state.
    pub kinematics_seq: u64,
    /// Demonstration id of the kinematics.
    pub demo_id: u32,
}

impl TickOutput {
    /// One method's raw force.
    pub fn force_of(&self, m: Method) -> [f64; 3] {
        self.method_force_n[m.index()]
    }

    /// One method's stiffness in use.
    pub fn stiffness_of(&self, m: Method) -> [f64; DIRECTIONS] {
        self.method_stiffness[m.index()]
    }

    /// Fills a command's estimation fields (raw force, stiffness, contact, method, provenance,
    /// faults); `force_n`, sequence and timestamps are the caller's (after shaping).
    pub fn fill_command(&self, cmd: &mut ForceCommand) {
        cmd.raw_force_n = self.force_n;
        cmd.stiffness_n_per_m = self.stiffness_n_per_m;
        cmd.contact = self.contact as u32;
        cmd.method = self.method.id();
        cmd.frame_capture_ns = self.frame_capture_ns;
        cmd.frame_seq = self.frame_seq;
        cmd.kinematics_sample_ns = self.kinematics_sample_ns;
        cmd.kinematics_seq = self.kinematics_seq;
        cmd.faults |= self.faults;
        cmd.demo_id = self.demo_id;
        cmd.vision_contact = self.vision_contact as u32;
        cmd.method_force_n = self.method_force_n;
    }
}

// A ForceCommand carries every method's force.
const _: () = assert!(Method::COUNT == crate::contract::FORCE_METHODS);

/// Counts of rejected or dropped inputs (never silent).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct InputCounters {
    /// Kinematic states rejected (non-finite, not after the previous, not MEASURED_VALID).
    pub kinematics_rejected: u64,
    /// Vision estimates with a non-finite probability or position.
    pub vision_non_finite: u64,
    /// Vision estimates dropped because more than the pending capacity arrived between ticks.
    pub vision_dropped: u64,
    /// Ground-truth samples with non-finite force.
    pub ground_truth_rejected: u64,
}

/// A vision estimate reduced to what estimation uses.
#[derive(Debug, Clone, Copy, Default)]
struct FrameObs {
    capture_ns: u64,
    seq: u64,
    /// NaN when the estimate carries no valid contact.
    probability: f64,
    position: Option<[f64; 3]>,
}

/// Vision estimates that may arrive between two ticks before the older are dropped.
const PENDING_FRAMES: usize = 8;
/// A ground-truth sample is attached to a kinematic sample this close in time.
const SENSOR_MATCH_NS: u64 = 500_000;

/// Contact tracker plus the onset position it resolved.
#[derive(Debug, Clone)]
struct ContactSource {
    tracker: ContactTracker,
    /// `p_τ`, resolved from the history once it covers the onset.
    p_tau_m: Option<[f64; 3]>,
}

impl ContactSource {
    fn new(p: &ContactParams) -> Self {
        Self { tracker: ContactTracker::new(p), p_tau_m: None }
    }

    fn reset(&mut self) {
        self.tracker.reset();
        self.p_tau_m = None;
    }

    /// Looks `p_τ` up once the history reaches the onset (kinematics may lag the frame).
    fn resolve_onset(&mut self, history: &KinematicHistory) {
        if self.p_tau_m.is_none()
            && let Some(latest) = history.latest()
            && latest.sample_ns >= self.tracker.onset_ns()
        {
            self.p_tau_m = history.interpolated(self.tracker.onset_ns()).map(|s| s.tip_pos_m);
        }
    }

    /// `p − p_τ`, `None` before `p_τ` is known.
    fn displacement(&self, p: &[f64; 3]) -> Option<[f64; 3]> {
        self.p_tau_m.map(|t| [p[0] - t[0], p[1] - t[1], p[2] - t[2]])
    }
}

/// Computes every method side by side from the latest inputs; see the module docs.
#[derive(Debug, Clone)]
pub struct Estimator {
    method: Method,
    vision_stale_ns: u64,
    kinematics_stale_ns: u64,
    kinematics_bridge_ns: u64,
    reset_on_demo_change: bool,
    onset: OnsetParams,
    guard: ForceGuardParams,
    vision_on_threshold: f64,
    history: KinematicHistory,
    latest_seq: u64,
    new_kinematics: bool,
    demo_id: Option<u32>,
    pending: [FrameObs; PENDING_FRAMES],
    pending_len: usize,
    latest_frame: Option<FrameObs>,
    /// Capture time of the newest frame with a valid contact probability.
    last_contact_frame_ns: Option<u64>,
    /// Newest frame with a valid position: (capture_ns, p̂).
    last_position: Option<(u64, [f64; 3])>,
    vision: ContactSource,
    /// The vision onset as the frames dated it (before re-dating).
    vision_frame_onset_ns: u64,
    /// p̂ at the vision onset.
    phat_tau: Option<[f64; 3]>,
    /// F_PSM at the vision onset, once the history reaches it.
    psm_tau_n: Option<[f64; 3]>,
    /// Peak ‖F_PSM − F_PSM(τ)‖ since the vision onset (the force guard's reference).
    psm_peak_n: f64,
    /// Per method: its live fit fell back to the prior in the current vision contact.
    fallback: [bool; Method::COUNT],
    /// The current vision contact is confirmed by an F_PSM change point (or needs none):
    /// until then it commands no force and teaches no fit (`OnsetParams::confirm_from_effort`).
    vision_confirmed: bool,
    /// Since when a confirmed contact's F_PSM has been back near its onset level.
    effort_unloaded_since_ns: Option<u64>,
    sensor: ContactSource,
    latest_ground_truth: Option<(u64, [f64; 3])>,
    new_ground_truth: bool,
    k_psm: OnlineStiffness,
    k_fs_vision: OnlineStiffness,
    k_fs_sensor: OnlineStiffness,
    k_full_vision: OnlineStiffness,
    pos_diff: [Rls2; 3],
    pos_diff_prior: [Rls2; 3],
    non_finite_kinematics: bool,
    non_finite_vision: bool,
    non_finite_ground_truth: bool,
    counters: InputCounters,
    out: TickOutput,
}

impl Estimator {
    /// Validates `params` and preallocates everything the hot path uses.
    pub fn new(params: &EstimatorParams) -> Result<Self, EstimationError> {
        let mut problems = Problems::new();
        params.validate("", &mut problems);
        problems.into_result().map_err(EstimationError::InvalidParams)?;
        let pd = &params.pos_diff;
        let pos_diff_rls = Rls2::new(
            [pd.prior_d_n_per_m, 0.0],
            [pd.prior_d_std_n_per_m, pd.prior_offset_std_n],
            pd.forgetting_factor,
            (pd.d_min_n_per_m, pd.d_max_n_per_m),
        );
        let out = TickOutput { method: params.method, ..TickOutput::default() };
        Ok(Self {
            method: params.method,
            vision_stale_ns: ms_to_ns(params.vision_stale_ms),
            kinematics_stale_ns: ms_to_ns(params.kinematics_stale_ms),
            kinematics_bridge_ns: ms_to_ns(params.kinematics_bridge_ms),
            reset_on_demo_change: params.reset_on_demo_change,
            onset: params.onset.clone(),
            guard: params.force_guard.clone(),
            vision_on_threshold: params.vision_contact.on_threshold,
            history: KinematicHistory::with_capacity(params.history_capacity),
            latest_seq: 0,
            new_kinematics: false,
            demo_id: None,
            pending: [FrameObs::default(); PENDING_FRAMES],
            pending_len: 0,
            latest_frame: None,
            last_contact_frame_ns: None,
            last_position: None,
            vision: ContactSource::new(&params.vision_contact),
            vision_frame_onset_ns: 0,
            phat_tau: None,
            psm_tau_n: None,
            psm_peak_n: 0.0,
            fallback: [false; Method::COUNT],
            vision_confirmed: true,
            effort_unloaded_since_ns: None,
            sensor: ContactSource::new(&params.sensor_contact),
            latest_ground_truth: None,
            new_ground_truth: false,
            k_psm: OnlineStiffness::new(&params.stiffness),
            k_fs_vision: OnlineStiffness::new(&params.stiffness),
            k_fs_sensor: OnlineStiffness::new(&params.stiffness),
            k_full_vision: OnlineStiffness::new(&params.full_vision.as_stiffness(&params.stiffness)),
            pos_diff: [pos_diff_rls; 3],
            pos_diff_prior: [pos_diff_rls; 3],
            non_finite_kinematics: false,
            non_finite_vision: false,
            non_finite_ground_truth: false,
            counters: InputCounters::default(),
            out,
        })
    }

    /// The selected method.
    pub fn method(&self) -> Method {
        self.method
    }

    /// Selects another method (takes effect at the next tick).
    pub fn set_method(&mut self, m: Method) {
        self.method = m;
    }

    /// Rejected / dropped input counts.
    pub fn counters(&self) -> InputCounters {
        self.counters
    }

    /// The kinematic history (for inspection and tests).
    pub fn history(&self) -> &KinematicHistory {
        &self.history
    }

    /// The last tick's output.
    pub fn output(&self) -> &TickOutput {
        &self.out
    }

    /// Forgets contact, history and fitted parameters (back to priors).
    pub fn reset(&mut self) {
        self.history.clear();
        self.new_kinematics = false;
        self.pending_len = 0;
        self.latest_frame = None;
        self.last_contact_frame_ns = None;
        self.last_position = None;
        self.vision.reset();
        self.phat_tau = None;
        self.psm_tau_n = None;
        self.psm_peak_n = 0.0;
        self.fallback = [false; Method::COUNT];
        self.vision_confirmed = true;
        self.sensor.reset();
        self.latest_ground_truth = None;
        self.new_ground_truth = false;
        self.k_psm.reset();
        self.k_fs_vision.reset();
        self.k_fs_sensor.reset();
        self.k_full_vision.reset();
        self.pos_diff = self.pos_diff_prior;
    }

    /// Takes a robot state. Hot path: no allocation.
    pub fn push_kinematics(&mut self, s: &KinematicState) {
        if !s.has(kinematic_flags::MEASURED_VALID) {
            self.counters.kinematics_rejected += 1;
            return;
        }
        if self.reset_on_demo_change && self.demo_id.is_some_and(|d| d != s.demo_id) {
            self.reset();
        }
        let sensor_force_n =
            self.latest_ground_truth.and_then(|(t, f)| (t.abs_diff(s.sample_ns) <= SENSOR_MATCH_NS).then_some(f));
        let sample = KinSample {
            sample_ns: s.sample_ns,
            tip_pos_m: s.tip_pos_m,
            desired_pos_m: if s.has(kinematic_flags::SETPOINT_VALID) { s.desired_pos_m } else { s.tip_pos_m },
            f_psm_n: if s.has(kinematic_flags::EFFORT_VALID) { s.f_psm_n } else { [0.0; 3] },
            sensor_force_n,
            flags: s.flags,
        };
        match self.history.push(sample) {
            Ok(()) => {
                self.non_finite_kinematics = false;
                self.new_kinematics = true;
                self.latest_seq = s.seq;
                self.demo_id = Some(s.demo_id);
            }
            Err(e) => {
                self.non_finite_kinematics = matches!(e, super::history::HistoryError::NonFinite { .. });
                self.counters.kinematics_rejected += 1;
            }
        }
    }

    /// Takes a vision estimate (processed at the next tick, in arrival order). An estimate
    /// flagged `CONTACT_FROM_GROUND_TRUTH` is used like any other (benchmark mode). Hot path.
    pub fn push_vision(&mut self, v: &VisionEstimate) {
        let mut probability = if v.has(vision_flags::CONTACT_VALID) { v.contact_probability as f64 } else { f64::NAN };
        let mut position = v.has(vision_flags::POSITION_VALID).then(|| v.normalised_position.map(f64::from));
        let bad_p = v.has(vision_flags::CONTACT_VALID) && !probability.is_finite();
        let bad_pos = position.is_some_and(|p| !p.iter().all(|x| x.is_finite()));
        if bad_p || bad_pos {
            self.counters.vision_non_finite += 1;
            probability = if bad_p { f64::NAN } else { probability };
            position = if bad_pos { None } else { position };
        }
        self.non_finite_vision = bad_p || bad_pos;
        if self.pending_len == PENDING_FRAMES {
            self.pending.copy_within(1.., 0);
            self.pending_len -= 1;
            self.counters.vision_dropped += 1;
        }
        self.pending[self.pending_len] =
            FrameObs { capture_ns: v.frame_capture_ns, seq: v.frame_seq, probability, position };
        self.pending_len += 1;
    }

    /// Takes a ground-truth sample: the sensor force for the C_FS / K_FS methods. Hot path.
    pub fn push_ground_truth(&mut self, g: &GroundTruth) {
        if !g.sensor_force_n.iter().all(|f| f.is_finite()) {
            self.non_finite_ground_truth = true;
            self.counters.ground_truth_rejected += 1;
            return;
        }
        self.non_finite_ground_truth = false;
        self.latest_ground_truth = Some((g.sample_ns, g.sensor_force_n));
        self.new_ground_truth = true;
        if let Some(k) = self.history.latest_mut()
            && k.sample_ns.abs_diff(g.sample_ns) <= SENSOR_MATCH_NS
        {
            k.sensor_force_n = Some(g.sensor_force_n);
        }
    }

    fn process_frame(&mut self, f: FrameObs, now_ns: u64) {
        let prev_position = self.last_position;
        if let Some(p) = f.position {
            self.last_position = Some((f.capture_ns, p));
        }
        if f.probability.is_finite() {
            self.last_contact_frame_ns = Some(f.capture_ns);
            if let ContactEvent::Onset { onset_ns } = self.vision.tracker.observe(f.capture_ns, f.probability, now_ns) {
                self.vision_frame_onset_ns = onset_ns;
                let from_ns = f.capture_ns.saturating_sub(ms_to_ns(self.onset.lookback_ms));
                let refined = self.redate_vision_onset(from_ns);
                self.vision_confirmed =
                    !self.can_confirm_from_effort() || refined.is_some_and(|t| self.effort_rose_since(t));
                self.begin_vision_contact(prev_position, refined.unwrap_or(onset_ns));
            } else if self.vision.tracker.in_contact() && !self.vision_confirmed {
                self.try_confirm_vision_onset(prev_position);
            } else if self.vision.tracker.in_contact() && f.probability > self.vision_on_threshold {
                self.update_full_vision(&f);
            }
        }
        self.latest_frame = Some(f);
    }

    /// The vision onset re-dated to the F_PSM change point in the history from `from_ns` to the
    /// newest sample (`estimation::onset`); `None` leaves the frame dating.
    fn redate_vision_onset(&mut self, from_ns: u64) -> Option<u64> {
        if !self.onset.refine_from_kinematics {
            return None;
        }
        let refined = refine_onset(&self.history, from_ns, &self.onset)?;
        self.vision.tracker.redate_onset(refined.onset_ns);
        Some(refined.onset_ns)
    }

    /// Whether a vision onset can wait for the effort's confirmation: enabled, re-dating on, and
    /// the robot reports its effort (a robot without one could never confirm).
    fn can_confirm_from_effort(&self) -> bool {
        self.onset.confirm_from_effort && self.onset.refine_from_kinematics && self.latest_has_effort()
    }

    /// The newest kinematic sample carries the robot's effort estimate.
    fn latest_has_effort(&self) -> bool {
        self.history.latest().is_some_and(|k| k.flags & kinematic_flags::EFFORT_VALID != 0)
    }

    /// References of a vision contact that began (or was confirmed) at `onset_ns`.
    fn begin_vision_contact(&mut self, prev_position: Option<(u64, [f64; 3])>, onset_ns: u64) {
        self.vision.p_tau_m = None;
        self.phat_tau = position_at(prev_position, self.last_position, onset_ns);
        self.psm_tau_n = None;
        self.psm_peak_n = 0.0;
        self.effort_unloaded_since_ns = None;
        self.fallback = [false; Method::COUNT];
    }

    /// An unconfirmed vision contact (one frame later): searches the newest `confirm_window_ms`
    /// of history, no earlier than the onset frame's lookback, for the F_PSM change point; found,
    /// the contact starts there. Once per frame, O(window).
    fn try_confirm_vision_onset(&mut self, prev_position: Option<(u64, [f64; 3])>) {
        if !self.can_confirm_from_effort() {
            self.vision_confirmed = true;
            return;
        }
        let Some(newest_ns) = self.history.latest().map(|k| k.sample_ns) else { return };
        let from_ns = self
            .vision_frame_onset_ns
            .saturating_sub(ms_to_ns(self.onset.lookback_ms))
            .max(newest_ns.saturating_sub(ms_to_ns(self.onset.confirm_window_ms)));
        if let Some(onset_ns) = self.redate_vision_onset(from_ns)
            && self.effort_rose_since(onset_ns)
        {
            self.vision_confirmed = true;
            self.begin_vision_contact(prev_position, onset_ns);
        }
    }

    /// No valid contact estimate since `last_valid_ns`, but the stream is alive (frames keep
    /// arriving, invalid), the contact is confirmed, F_PSM still shows the load, and the hold
    /// is within `hold_invalid_ms`: hold the contact (`OnsetParams::hold_invalid_ms`).
    fn contact_held_by_effort(&self, now_ns: u64, last_valid_ns: u64) -> bool {
        let stream_alive =
            self.latest_frame.is_some_and(|f| now_ns.saturating_sub(f.capture_ns) <= self.vision_stale_ns);
        stream_alive
            && self.latest_has_effort()
            && self.vision_confirmed
            && self.vision.tracker.in_contact()
            && now_ns.saturating_sub(last_valid_ns) <= ms_to_ns(self.onset.hold_invalid_ms)
            && self.effort_rose_since(self.vision.tracker.onset_ns())
    }

    /// A confirmed contact whose F_PSM rise has stayed below `confirm_min_rise_n` for
    /// `release_unloaded_ms` goes back to unconfirmed (`OnsetParams::release_unloaded_ms`).
    fn release_if_unloaded(&mut self, sample_ns: u64, rise_n: f64) {
        if self.onset.release_unloaded_ms <= 0.0 || !self.vision_confirmed || !self.can_confirm_from_effort() {
            self.effort_unloaded_since_ns = None;
            return;
        }
        if rise_n >= self.onset.confirm_min_rise_n {
            self.effort_unloaded_since_ns = None;
            return;
        }
        let since = *self.effort_unloaded_since_ns.get_or_insert(sample_ns);
        if sample_ns.saturating_sub(since) >= ms_to_ns(self.onset.release_unloaded_ms) {
            self.vision_confirmed = false;
            self.effort_unloaded_since_ns = None;
        }
    }

    /// F_PSM rose at least `confirm_min_rise_n` since `onset_ns`.
    fn effort_rose_since(&self, onset_ns: u64) -> bool {
        effort_rise_n(&self.history, onset_ns, &self.onset).is_some_and(|r| r >= self.onset.confirm_min_rise_n)
    }

    /// FullVision's online scale: one update per confidently-in-contact frame with a position,
    /// against F_PSM at the frame's capture time.
    fn update_full_vision(&mut self, f: &FrameObs) {
        let (Some(tau), Some(p)) = (self.phat_tau, f.position) else { return };
        let Some(k) = self.history.interpolated(f.capture_ns) else { return };
        if k.flags & kinematic_flags::EFFORT_VALID == 0
            || self.history.latest().is_none_or(|l| l.sample_ns < f.capture_ns)
        {
            return;
        }
        let s = [p[0] - tau[0], p[1] - tau[1], p[2] - tau[2]];
        self.fallback[Method::FullVision.index()] |= self.k_full_vision.update(&s, &k.f_psm_n);
    }

    /// One 1 kHz step at `now_ns`: processes the inputs pushed since the last tick, updates the
    /// live fits, and computes every method's raw force. Hot path: no allocation, no clock.
    pub fn tick(&mut self, now_ns: u64) -> &TickOutput {
        for i in 0..self.pending_len {
            let f = self.pending[i];
            self.process_frame(f, now_ns);
        }
        self.pending_len = 0;

        let mut faults = 0;
        match self.last_contact_frame_ns {
            None => faults |= fault_flags::NO_VISION_YET,
            Some(t) if now_ns.saturating_sub(t) > self.vision_stale_ns => {
                if self.contact_held_by_effort(now_ns, t) {
                    faults |= fault_flags::CONTACT_HELD;
                } else {
                    faults |= fault_flags::VISION_STALE;
                    self.vision.tracker.force_release(now_ns);
                }
            }
            Some(_) => {}
        }
        let latest = self.history.latest().copied();
        let kinematics_fresh = match latest {
            None => {
                faults |= fault_flags::NO_KINEMATICS_YET;
                false
            }
            Some(k)
                if now_ns.saturating_sub(k.sample_ns) > self.kinematics_stale_ns + self.kinematics_bridge_ns
                    || k.flags & kinematic_flags::STALE != 0 =>
            {
                faults |= fault_flags::KINEMATICS_STALE;
                false
            }
            Some(k) if now_ns.saturating_sub(k.sample_ns) > self.kinematics_stale_ns => {
                // A gap of a live producer (descheduled, not dead: liveness is the force loop's
                // separate check): hold the last sample, learn nothing from it, do not fade.
                faults |= fault_flags::KINEMATICS_BRIDGED;
                false
            }
            Some(_) => true,
        };
        if self.non_finite_kinematics || self.non_finite_vision || self.non_finite_ground_truth {
            faults |= fault_flags::NON_FINITE_INPUT;
        }
        if latest.is_some_and(|k| k.flags & kinematic_flags::EFFORT_VALID == 0) {
            faults |= fault_flags::EFFORT_MISSING;
        }

        if self.new_ground_truth {
            self.new_ground_truth = false;
            if let Some((t, f)) = self.latest_ground_truth
                && let ContactEvent::Onset { .. } = self.sensor.tracker.observe(t, norm3(&f), now_ns)
            {
                self.sensor.p_tau_m = None;
            }
        }
        self.vision.resolve_onset(&self.history);
        self.sensor.resolve_onset(&self.history);
        if self.psm_tau_n.is_none() && self.vision.p_tau_m.is_some() {
            self.psm_tau_n = self.history.interpolated(self.vision.tracker.onset_ns()).map(|s| s.f_psm_n);
        }
        let gain_vision = self.vision.tracker.gain(now_ns);
        let gain_vision = if self.vision_confirmed { gain_vision } else { 0.0 };
        let gain_sensor = self.sensor.tracker.gain(now_ns);

        let k = latest.unwrap_or_default();
        // F_PSM's rise since the vision onset, free of its bias (the force guard and its peak).
        let psm_rise_n: Option<[f64; 3]> =
            self.psm_tau_n.filter(|_| latest.is_some()).map(|tau| std::array::from_fn(|a| k.f_psm_n[a] - tau[a]));
        let s_vision = self.vision.displacement(&k.tip_pos_m).filter(|_| gain_vision > 0.0);
        let s_sensor = self.sensor.displacement(&k.tip_pos_m).filter(|_| gain_sensor > 0.0);

        // Live fits learn only from a fresh, new sample, once per sample; the vision-contact fits
        // only while the newest frame is confidently in contact (not inside the hysteresis band).
        if kinematics_fresh && std::mem::take(&mut self.new_kinematics) {
            let effort = k.flags & kinematic_flags::EFFORT_VALID != 0;
            let confident = self.latest_frame.is_some_and(|f| f.probability > self.vision_on_threshold);
            if let Some(rise) = psm_rise_n.filter(|_| self.vision.tracker.in_contact() && effort) {
                self.psm_peak_n = self.psm_peak_n.max(norm3(&rise));
                self.release_if_unloaded(k.sample_ns, norm3(&rise));
            }
            if let Some(s) = s_vision.filter(|_| self.vision.tracker.in_contact() && confident) {
                if effort {
                    self.fallback[Method::CvKpsm.index()] |= self.k_psm.update(&s, &k.f_psm_n);
                }
                if let Some(f) = k.sensor_force_n {
                    self.fallback[Method::CvKfs.index()] |= self.k_fs_vision.update(&s, &f);
                }
            }
            if let (Some(s), Some(f)) = (s_sensor.filter(|_| self.sensor.tracker.in_contact()), k.sensor_force_n) {
                self.fallback[Method::CfsKfs.index()] |= self.k_fs_sensor.update(&s, &f);
            }
            if effort && k.flags & kinematic_flags::SETPOINT_VALID != 0 {
                for axis in 0..3 {
                    self.pos_diff[axis].update(k.desired_pos_m[axis] - k.tip_pos_m[axis], k.f_psm_n[axis]);
                }
            }
        }

        let contact_force = |gain: f64, stiffness: &[f64; DIRECTIONS], s: Option<[f64; 3]>| {
            s.map_or([0.0; 3], |s| apply_stiffness(stiffness, &s).map(|f| gain * f))
        };
        let out = &mut self.out;
        let k_psm = self.k_psm.k_n_per_m();
        let k_fs_v = self.k_fs_vision.k_n_per_m();
        let k_fs_s = self.k_fs_sensor.k_n_per_m();
        let d = self.pos_diff.map(|r| r.slope());
        let k_fv = self.k_full_vision.k_n_per_m();
        let phat_s = match (self.phat_tau, self.last_position) {
            (Some(tau), Some((_, p))) if gain_vision > 0.0 => Some([p[0] - tau[0], p[1] - tau[1], p[2] - tau[2]]),
            _ => None,
        };
        let f_psm = if latest.is_some() { k.f_psm_n } else { [0.0; 3] };
        // Fitted from F_PSM: a force far beyond F_PSM's own rise means the model is wrong.
        let bound_n = self.guard.ratio * self.psm_peak_n + self.guard.margin_n;
        let guard = &self.guard;
        // This tick's guard limits: a per-tick flag, unlike a fit's fallback (held for the contact).
        let mut limited = [false; Method::COUNT];
        let mut guarded = |m: Method, mut f: [f64; 3]| {
            let magnitude = norm3(&f);
            if magnitude > bound_n {
                limited[m.index()] = true;
                f = f.map(|x| x * bound_n / magnitude);
            }
            if let Some(rise_n) = &psm_rise_n {
                limited[m.index()] |= guard.limit_per_axis(&mut f, rise_n);
            }
            f
        };
        let forces = [
            f_psm,
            contact_force(gain_sensor, &k_fs_s, s_sensor),
            contact_force(gain_vision, &k_fs_v, s_vision),
            guarded(Method::CvKpsm, contact_force(gain_vision, &k_psm, s_vision)),
            if latest.is_some() {
                std::array::from_fn(|a| d[a] * (k.desired_pos_m[a] - k.tip_pos_m[a]) + self.pos_diff[a].offset())
            } else {
                [0.0; 3]
            },
            guarded(Method::FullVision, contact_force(gain_vision, &k_fv, phat_s)),
        ];
        out.now_ns = now_ns;
        out.method = self.method;
        out.method_force_n = forces;
        out.method_stiffness = [[0.0; DIRECTIONS], k_fs_s, k_fs_v, k_psm, [d[0], d[1], d[2], d[2]], k_fv];
        out.force_n = forces[self.method.index()];
        out.stiffness_n_per_m = out.method_stiffness[self.method.index()];
        out.vision_contact = if self.vision_confirmed { self.vision.tracker.code() } else { ContactCode::Free };
        out.sensor_contact = self.sensor.tracker.code();
        out.contact = if self.method == Method::CfsKfs { out.sensor_contact } else { out.vision_contact };
        out.vision_onset_ns = self.vision.tracker.onset_ns();
        out.vision_frame_onset_ns = self.vision_frame_onset_ns;
        out.method_fallback =
            std::array::from_fn(|m| (self.fallback[m] || limited[m]) && forces[m].iter().any(|&f| f != 0.0));
        out.displacement_m = s_vision.unwrap_or_default();
        out.all_faults = faults;
        out.faults = faults & self.method.fault_mask();
        if out.method_fallback[self.method.index()] {
            out.faults |= fault_flags::STIFFNESS_FALLBACK;
        }
        out.frame_capture_ns = self.latest_frame.map_or(0, |f| f.capture_ns);
        out.frame_seq = self.latest_frame.map_or(0, |f| f.seq);
        out.kinematics_sample_ns = latest.map_or(0, |k| k.sample_ns);
        out.kinematics_seq = self.latest_seq;
        out.demo_id = self.demo_id.unwrap_or(u32::MAX);
        &self.out
    }
}

/// p̂ at `t_ns`, interpolated between the previous and the newest position frame when `t_ns`
/// falls between them, else the newest.
fn position_at(prev: Option<(u64, [f64; 3])>, cur: Option<(u64, [f64; 3])>, t_ns: u64) -> Option<[f64; 3]> {
    let (t1, p1) = cur?;
    match prev {
        Some((t0, p0)) if t0 < t1 && t0 <= t_ns && t_ns <= t1 => {
            let w = (t_ns - t0) as f64 / (t1 - t0) as f64;
            Some(std::array::from_fn(|a| p0[a] + w * (p1[a] - p0[a])))
        }
        _ => Some(p1),
    }
}
