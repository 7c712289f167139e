//! `[vision.onnxruntime]` (how ONNX Runtime runs the models), `[vision.contact_filter]` and
//! `[vision.position]` (what the vision service does after the models); config/README.md
//! documents every key. Parsed here, validated with key paths, and turned into the pure
//! [`crate::vision::contact_filter`] / [`crate::vision::stereo`] types.

use crate::validate::Problems;
use crate::vision::contact_filter::ContactFilterParams;
use crate::vision::height_evidence::{HEIGHT_CAP_MM, HeightEvidence, HeightHinge, MAX_HINGES};
use crate::vision::stereo::{PinholeView, PositionBox, StereoCalibration};
use serde::{Deserialize, Serialize};
use std::fmt;

/// ONNX Runtime's graph optimisation level (`GraphOptimizationLevel`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum OptimizationLevel {
    /// No graph rewrite.
    Disable,
    /// Constant folding and redundant-node elimination.
    Basic,
    /// Node fusions (conv + activation, …).
    Extended,
    /// Also memory layout (NCHWc blocked convolutions on the CPU).
    #[default]
    Layout,
    /// Everything ONNX Runtime has, including levels added after 1.31's layout level.
    All,
}

impl OptimizationLevel {
    pub const ALL: [OptimizationLevel; 5] = [Self::Disable, Self::Basic, Self::Extended, Self::Layout, Self::All];

    pub fn as_str(self) -> &'static str {
        match self {
            Self::Disable => "disable",
            Self::Basic => "basic",
            Self::Extended => "extended",
            Self::Layout => "layout",
            Self::All => "all",
        }
    }
}

/// How ONNX Runtime walks the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ExecutionMode {
    /// One node after another (on the calling thread, plus the intra-op pool).
    #[default]
    Sequential,
    /// Independent branches on an inter-op pool of `inter_op_threads`.
    Parallel,
}

/// `[vision.onnxruntime]`: the session options of every vision model. Intra-op threads are per
/// model (`vision.models.<model>.threads`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnnxRuntimeConfig {
    pub optimization_level: OptimizationLevel,
    pub execution_mode: ExecutionMode,
    /// Threads of the inter-op pool (`execution_mode = "parallel"` only).
    pub inter_op_threads: usize,
    /// Idle intra-op workers spin instead of sleeping (lower wake-up latency, a busy core).
    pub intra_op_spinning: bool,
    pub inter_op_spinning: bool,
    /// ONNX Runtime's CPU memory arena (steady-state runs reuse its blocks).
    pub memory_arena: bool,
    /// Memory pattern planning: buffers laid out once for a fixed input shape.
    pub memory_pattern: bool,
}

impl Default for OnnxRuntimeConfig {
    fn default() -> Self {
        Self {
            optimization_level: OptimizationLevel::Layout,
            execution_mode: ExecutionMode::Sequential,
            inter_op_threads: 1,
            // Off: on a 2-core rig a spinning pool would take the other core between frames.
            intra_op_spinning: false,
            inter_op_spinning: false,
            memory_arena: true,
            memory_pattern: true,
        }
    }
}

impl OnnxRuntimeConfig {
    pub fn validate(&self, p: &mut Problems) {
        let key = "vision.onnxruntime";
        p.count(&format!("{key}.inter_op_threads"), self.inter_op_threads as u64, 1, 64);
        if self.execution_mode == ExecutionMode::Sequential && self.inter_op_threads > 1 {
            p.push(
                format!("{key}.inter_op_threads"),
                format!(
                    "{} has no effect with execution_mode = \"sequential\": set execution_mode = \"parallel\" or 1",
                    self.inter_op_threads
                ),
            );
        }
    }
}

/// One line for logs and reports, e.g. `optimization_level=layout execution_mode=sequential …`.
impl fmt::Display for OnnxRuntimeConfig {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let on = |b: bool| if b { "on" } else { "off" };
        write!(
            f,
            "optimization_level={} execution_mode={} inter_op_threads={} intra_op_spinning={} inter_op_spinning={} memory_arena={} memory_pattern={}",
            self.optimization_level.as_str(),
            match self.execution_mode {
                ExecutionMode::Sequential => "sequential",
                ExecutionMode::Parallel => "parallel",
            },
            self.inter_op_threads,
            on(self.intra_op_spinning),
            on(self.inter_op_spinning),
            on(self.memory_arena),
            on(self.memory_pattern)
        )
    }
}

/// `[vision.contact_filter]`: the two-state forward filter over the contact probability.
/// Absent or `enabled = false`: the classifier's probability is published as it is.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContactFilterConfig {
    pub enabled: bool,
    pub onset_rate_per_s: f64,
    pub release_rate_per_s: f64,
    /// Evidence (nats) per unit of the classifier's logit.
    pub logit_scale: f64,
    /// Evidence (nats) at logit 0.
    pub logit_offset: f64,
    pub max_evidence: f64,
}

impl Default for ContactFilterConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            onset_rate_per_s: 0.2,
            release_rate_per_s: 0.2,
            logit_scale: 1.0,
            logit_offset: 0.0,
            max_evidence: 4.0,
        }
    }
}

impl ContactFilterConfig {
    /// The filter's parameters when enabled.
    pub fn params(&self) -> Option<ContactFilterParams> {
        self.enabled.then_some(ContactFilterParams {
            onset_rate_per_s: self.onset_rate_per_s,
            release_rate_per_s: self.release_rate_per_s,
            logit_scale: self.logit_scale,
            logit_offset: self.logit_offset,
            max_evidence: self.max_evidence,
        })
    }

    pub fn validate(&self, p: &mut Problems) {
        let key = "vision.contact_filter";
        p.range(&format!("{key}.onset_rate_per_s"), self.onset_rate_per_s, 1e-6, 1e3);
        p.range(&format!("{key}.release_rate_per_s"), self.release_rate_per_s, 1e-6, 1e3);
        p.range(&format!("{key}.logit_scale"), self.logit_scale, 0.0, 100.0);
        p.range(&format!("{key}.logit_offset"), self.logit_offset, -100.0, 100.0);
        p.range(&format!("{key}.max_evidence"), self.max_evidence, 0.0, 50.0);
    }
}

/// Where the normalised position comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PositionSource {
    /// `[vision.models.position]`: the learned net on the 16 keypoints.
    #[default]
    Model,
    /// The keypoints triangulated with the stereo calibration, normalised by the box.
    Triangulation,
}

impl PositionSource {
    pub fn as_str(self) -> &'static str {
        match self {
            PositionSource::Model => "model",
            PositionSource::Triangulation => "triangulation",
        }
    }
}

/// One calibrated view: `centre_m` and `rotation` (row-major 3×3; rows are the camera's x, y, z
/// axes) in the robot base frame, intrinsics in frame pixels.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewCalibrationConfig {
    #[serde(deserialize_with = "crate::validate::exact")]
    pub centre_m: [f64; 3],
    #[serde(deserialize_with = "crate::validate::exact")]
    pub rotation: [f64; 9],
    #[serde(deserialize_with = "crate::validate::exact")]
    pub focal_px: [f64; 2],
    #[serde(deserialize_with = "crate::validate::exact")]
    pub principal_px: [f64; 2],
}

impl ViewCalibrationConfig {
    fn view(&self) -> PinholeView {
        let r = self.rotation;
        PinholeView {
            centre_m: self.centre_m,
            rotation: [[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]],
            focal_px: self.focal_px,
            principal_px: self.principal_px,
        }
    }

    fn validate(&self, key: &str, p: &mut Problems) {
        for (i, v) in self.centre_m.iter().enumerate() {
            p.range(&format!("{key}.centre_m[{i}]"), *v, -10.0, 10.0);
        }
        for (i, v) in self.focal_px.iter().enumerate() {
            p.range(&format!("{key}.focal_px[{i}]"), *v, 1.0, 1e5);
        }
        for (i, v) in self.principal_px.iter().enumerate() {
            p.range(&format!("{key}.principal_px[{i}]"), *v, -1e4, 1e4);
        }
        let r = self.rotation;
        if !r.iter().all(|v| v.is_finite()) {
            p.push(format!("{key}.rotation"), "must be 9 finite numbers (row-major 3×3)");
            return;
        }
        // Orthonormal rows: R·Rᵀ = I.
        let worst = (0..3)
            .flat_map(|i| (0..3).map(move |j| (i, j)))
            .map(|(i, j)| {
                let dot: f64 = (0..3).map(|k| r[3 * i + k] * r[3 * j + k]).sum();
                (dot - f64::from(u8::from(i == j))).abs()
            })
            .fold(0.0, f64::max);
        if worst > 1e-3 {
            p.push(
                format!("{key}.rotation"),
                format!("must be a rotation (rows orthonormal), R·Rᵀ is off I by {worst:.3}"),
            );
        }
    }
}

/// `[vision.position.calibration]`: the stereo camera in the robot base frame.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StereoCalibrationConfig {
    pub left: ViewCalibrationConfig,
    pub right: ViewCalibrationConfig,
}

impl StereoCalibrationConfig {
    pub fn calibration(&self) -> StereoCalibration {
        StereoCalibration { left: self.left.view(), right: self.right.view() }
    }
}

/// `[vision.position]`: the published normalised position.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PositionConfig {
    pub source: PositionSource,
    /// The normalisation box (robot base frame): `(p − box_min_m) / (box_max_m − box_min_m)`.
    #[serde(deserialize_with = "crate::validate::exact")]
    pub box_min_m: [f64; 3],
    #[serde(deserialize_with = "crate::validate::exact")]
    pub box_max_m: [f64; 3],
    /// Triangulation with `widen_to_session`: the box is offsets from the session's first
    /// position (where a demonstration starts), not base-frame coordinates.
    pub box_relative_to_start: bool,
    /// The stereo calibration; absent with the twin as the world: the scenario's viewpoint of
    /// each demonstration.
    pub calibration: Option<StereoCalibrationConfig>,
    /// Triangulation: widen the box to the extremes of the tip seen in the session
    /// ([`crate::vision::stereo::SessionRange`]); false: the box alone.
    pub widen_to_session: bool,
    /// The session's extremes are of the per-axis median over this many frames.
    pub session_median_frames: usize,
    /// Triangulation: each keypoint's right-view point refined by window matching.
    pub matching: MatchingConfig,
}

/// `[vision.contact_geometry]`: the tip's height above the tissue from stereo
/// ([`crate::vision::clearance`]) vetoes contact onsets and, with `height_evidence`, corrects the
/// classifier's probability ([`crate::vision::height_evidence`]).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContactGeometryConfig {
    pub enabled: bool,
    /// While no contact is held, a frame whose tip is higher than this above the tissue (m) is
    /// published as no contact.
    pub free_height_m: f64,
    /// `[above_mm, weight_per_mm, logit_weight_per_mm]` per hinge; absent: no correction.
    #[serde(deserialize_with = "crate::validate::exact_list")]
    pub height_evidence: Option<Vec<[f64; 3]>>,
}

impl Default for ContactGeometryConfig {
    fn default() -> Self {
        Self { enabled: false, free_height_m: 0.004, height_evidence: None }
    }
}

impl ContactGeometryConfig {
    /// The veto's height; None when disabled.
    pub fn free_height_m(&self) -> Option<f64> {
        self.enabled.then_some(self.free_height_m)
    }

    /// The height correction; None when disabled or not configured.
    pub fn height_evidence(&self) -> Option<HeightEvidence> {
        let hinges: Vec<HeightHinge> = self
            .height_evidence
            .iter()
            .flatten()
            .map(|&[above_mm, weight_per_mm, logit_weight_per_mm]| HeightHinge {
                above_mm,
                weight_per_mm,
                logit_weight_per_mm,
            })
            .collect();
        self.enabled.then(|| HeightEvidence::new(&hinges)).flatten()
    }

    pub fn validate(&self, p: &mut Problems) {
        let key = "vision.contact_geometry";
        p.range(&format!("{key}.free_height_m"), self.free_height_m, 0.0, 0.1);
        let hinges = self.height_evidence.as_deref().unwrap_or_default();
        if self.height_evidence.is_some() && (hinges.is_empty() || hinges.len() > MAX_HINGES) {
            p.push(
                format!("{key}.height_evidence"),
                format!(
                    "needs 1 to {MAX_HINGES} hinges [above_mm, weight_per_mm, logit_weight_per_mm], got {}",
                    hinges.len()
                ),
            );
        }
        for (i, [above_mm, weight, logit_weight]) in hinges.iter().enumerate() {
            p.range(&format!("{key}.height_evidence[{i}][0] (above_mm)"), *above_mm, 0.0, HEIGHT_CAP_MM);
            p.range(&format!("{key}.height_evidence[{i}][1] (weight_per_mm)"), *weight, -100.0, 100.0);
            p.range(&format!("{key}.height_evidence[{i}][2] (logit_weight_per_mm)"), *logit_weight, -100.0, 100.0);
        }
    }
}

/// `[vision.position.matching]`: sub-pixel stereo correspondence for the triangulated keypoints
/// ([`crate::vision::stereo_match`]).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MatchingConfig {
    pub enabled: bool,
    pub half_window_px: usize,
    pub search_px: usize,
    pub min_correlation: f64,
}

impl Default for MatchingConfig {
    fn default() -> Self {
        Self { enabled: true, half_window_px: 12, search_px: 8, min_correlation: 0.8 }
    }
}

impl MatchingConfig {
    /// The matcher's parameters; None when disabled.
    pub fn params(&self) -> Option<crate::vision::stereo_match::MatchParams> {
        self.enabled.then_some(crate::vision::stereo_match::MatchParams {
            half_window_px: self.half_window_px,
            search_px: self.search_px,
            min_correlation: self.min_correlation,
        })
    }

    fn validate(&self, p: &mut Problems) {
        let key = "vision.position.matching";
        p.count(&format!("{key}.half_window_px"), self.half_window_px as u64, 1, 64);
        p.count(&format!("{key}.search_px"), self.search_px as u64, 1, 64);
        p.range(&format!("{key}.min_correlation"), self.min_correlation, -1.0, 1.0);
    }
}

impl Default for PositionConfig {
    fn default() -> Self {
        Self {
            source: PositionSource::Model,
            box_min_m: [-0.02, -0.02, -0.14],
            box_max_m: [0.02, 0.02, -0.1],
            calibration: None,
            box_relative_to_start: false,
            widen_to_session: true,
            session_median_frames: 5,
            matching: MatchingConfig::default(),
        }
    }
}

impl PositionConfig {
    pub fn position_box(&self) -> PositionBox {
        PositionBox { min_m: self.box_min_m, max_m: self.box_max_m }
    }

    pub fn validate(&self, p: &mut Problems) {
        let key = "vision.position";
        for i in 0..3 {
            p.ordered(&format!("{key}.box_min_m[{i}]..box_max_m[{i}]"), self.box_min_m[i], self.box_max_m[i]);
        }
        p.count(
            &format!("{key}.session_median_frames"),
            self.session_median_frames as u64,
            1,
            crate::vision::stereo::MAX_SESSION_MEDIAN_FRAMES as u64,
        );
        self.matching.validate(p);
        if let Some(c) = &self.calibration {
            c.left.validate(&format!("{key}.calibration.left"), p);
            c.right.validate(&format!("{key}.calibration.right"), p);
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::config::{Config, ConfigLoadError};
    use std::path::Path;

    fn problems(text: &str) -> Vec<String> {
        match Config::from_toml_str(text, Path::new("t.toml")) {
            Ok(_) => vec![],
            Err(ConfigLoadError::Invalid { problems, .. }) => problems.iter().map(|p| p.to_string()).collect(),
            Err(e) => vec![e.to_string()],
        }
    }

    #[test]
    fn absent_sections_keep_the_classifier_and_the_model() {
        let c = Config::from_toml_str("", Path::new("t.toml")).unwrap();
        assert_eq!(c.vision.contact_filter.params(), None);
        assert_eq!(c.vision.position.source, super::PositionSource::Model);
    }

    #[test]
    fn bad_values_name_their_keys() {
        let p = problems("[vision.contact_filter]\nenabled = true\nonset_rate_per_s = nan\nmax_evidence = -1.0\n");
        assert!(p.iter().any(|m| m.contains("vision.contact_filter.onset_rate_per_s")), "{p:?}");
        assert!(p.iter().any(|m| m.contains("vision.contact_filter.max_evidence")), "{p:?}");
        let p = problems("[vision.position]\nbox_min_m = [0.0, 0.0, 0.0]\nbox_max_m = [1.0, 0.0, 1.0]\n");
        assert!(p.iter().any(|m| m.contains("box_min_m[1]")), "{p:?}");
        let p = problems("[vision.contact_geometry]\nfree_height_m = nan\n");
        assert!(p.iter().any(|m| m.contains("vision.contact_geometry.free_height_m")), "{p:?}");
        let p = problems("[vision.contact_geometry]\nheight_evidence = [[2.0, nan, 0.5], [-1.0, 0.0, 0.0]]\n");
        assert!(p.iter().any(|m| m.contains("height_evidence[0][1] (weight_per_mm)")), "{p:?}");
        assert!(p.iter().any(|m| m.contains("height_evidence[1][0] (above_mm)")), "{p:?}");
        let p = problems("[vision]\nmin_crop_keypoint_score = nan\n");
        assert!(p.iter().any(|m| m.contains("vision.min_crop_keypoint_score")), "{p:?}");
        let p = problems("[vision.contact_geometry]\nheight_evidence = []\n");
        assert!(p.iter().any(|m| m.contains("vision.contact_geometry.height_evidence")), "{p:?}");
        let p = problems("[vision.contact_geometry]\nheight_evidence = [[2.0, 1.0]]\n");
        assert!(p.iter().any(|m| m.contains("exactly 3")), "{p:?}");
        let p = problems("[vision.position]\nsession_median_frames = 0\n");
        assert!(p.iter().any(|m| m.contains("vision.position.session_median_frames")), "{p:?}");
        let p = problems("[vision.position.matching]\nhalf_window_px = 0\nmin_correlation = 2.0\n");
        assert!(p.iter().any(|m| m.contains("vision.position.matching.half_window_px")), "{p:?}");
        assert!(p.iter().any(|m| m.contains("vision.position.matching.min_correlation")), "{p:?}");
        let p = problems("[vision.position]\nsource = \"triangulation\"\n");
        assert!(p.iter().any(|m| m.contains("vision.position.source")), "{p:?}");
        let view = "{ centre_m = [0.0, 0.0, 0.0], rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 2.0], focal_px = [700.0, 700.0], principal_px = [480.0, 270.0] }";
        let p = problems(&format!("[vision.position.calibration]\nleft = {view}\nright = {view}\n"));
        assert!(p.iter().any(|m| m.contains("vision.position.calibration.left.rotation")), "{p:?}");
    }

    #[test]
    fn onnxruntime_options_parse_and_name_their_keys() {
        let c = Config::from_toml_str(
            "[vision.onnxruntime]\noptimization_level = \"extended\"\nexecution_mode = \"parallel\"\ninter_op_threads = 2\nmemory_arena = false\n",
            Path::new("t.toml"),
        )
        .unwrap();
        let o = c.vision.onnxruntime;
        assert_eq!(o.optimization_level, super::OptimizationLevel::Extended);
        assert_eq!(o.execution_mode, super::ExecutionMode::Parallel);
        assert!(!o.memory_arena && o.memory_pattern && !o.intra_op_spinning);
        assert!(o.to_string().contains("optimization_level=extended"), "{o}");
        let p = problems("[vision.onnxruntime]\ninter_op_threads = 4\n");
        assert!(
            p.iter().any(|m| m.contains("vision.onnxruntime.inter_op_threads") && m.contains("sequential")),
            "{p:?}"
        );
        let p = problems("[vision.onnxruntime]\nexecution_mode = \"parallel\"\ninter_op_threads = 0\n");
        assert!(p.iter().any(|m| m.contains("vision.onnxruntime.inter_op_threads")), "{p:?}");
        let p = problems("[vision.onnxruntime]\noptimization_level = \"max\"\n");
        assert!(p.iter().any(|m| m.contains("optimization_level") && m.contains("layout")), "{p:?}");
        let p = problems("[vision.onnxruntime]\nspinning = true\n");
        assert!(p.iter().any(|m| m.contains("spinning")), "{p:?}");
    }

    #[test]
    fn unknown_keys_and_short_arrays_are_refused() {
        let p = problems("[vision.contact_filter]\nenable = true\n");
        assert!(p.iter().any(|m| m.contains("enable")), "{p:?}");
        let p = problems("[vision.position]\nbox_min_m = [0.0, 0.0]\n");
        assert!(!p.is_empty(), "a 2-element box must be refused");
    }
}
