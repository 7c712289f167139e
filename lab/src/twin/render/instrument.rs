//! Instrument geometry (a Large-Needle-Driver-like dVRK tool) and the tissue dent profile.
//!
//! Tool frame: the columns of `SceneState::tip_rotation`. Its z axis runs along the shaft from the
//! wrist towards the tip, its x axis is the jaw opening direction (jaw 1 opens towards +x, jaw 2
//! towards −x), y is the jaw pivot axis. The wrist is drawn straight (shaft along tool z).
//!
//! Along the tool axis, from the tip up:
//! - `tip_pos_m`: the distal end of the closed jaws, between the two jaw tips;
//! - jaws: [`JAW_LENGTH_M`] from the pivot to the tip, each [`JAW_THICKNESS_M`] thick;
//! - wrist: the jaw pivot (the wrist joint) is [`JAW_LENGTH_M`] above the tip; a metal wrist body
//!   of diameter [`WRIST_DIAMETER_M`] runs [`WRIST_LENGTH_M`] up to the shaft/wrist joint;
//! - shaft: diameter [`SHAFT_DIAMETER_M`], drawn [`SHAFT_DRAWN_LENGTH_M`] long.

use nalgebra::{Point3, Vector3};

use crate::twin::scene::SceneState;
use haptics_runtime::contract::KEYPOINTS_PER_VIEW;

/// Shaft diameter (dVRK 8 mm instruments).
pub const SHAFT_DIAMETER_M: f64 = 0.008;
/// Length of shaft that is drawn above the wrist (the rest is out of view).
pub const SHAFT_DRAWN_LENGTH_M: f64 = 0.30;
/// Diameter of the metal wrist body between the shaft and the jaws.
pub const WRIST_DIAMETER_M: f64 = 0.0065;
/// From the jaw pivot (wrist joint) up to the end of the shaft.
pub const WRIST_LENGTH_M: f64 = 0.0055;
/// From the jaw pivot to the jaw tip; the pivot is this far above `tip_pos_m` (jaws closed).
pub const JAW_LENGTH_M: f64 = 0.0095;
/// Thickness of one jaw along the opening direction (closed jaws: twice this).
pub const JAW_THICKNESS_M: f64 = 0.0016;
/// Jaw width across the opening direction at the pivot and at the tip.
pub const JAW_WIDTH_M: [f64; 2] = [0.0032, 0.0014];
/// The shaft keypoint (0) lies on the shaft axis this far above the wrist (jaw pivot).
pub const SHAFT_KEYPOINT_ABOVE_WRIST_M: f64 = 0.025;

/// Dent width (Gaussian σ) at zero depth, and its growth per metre of depth.
pub(crate) const DENT_SIGMA_M: f64 = 0.0045;
pub(crate) const DENT_SIGMA_PER_DEPTH: f64 = 0.9;
/// A keypoint this far below the (dented) tissue surface counts as hidden.
pub(crate) const BURIED_TOLERANCE_M: f64 = 0.001;

/// The tool frame of a scene: tip, and orthonormal x (opening) and z (shaft→tip) axes.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ToolFrame {
    pub(crate) tip: Point3<f64>,
    pub(crate) x: Vector3<f64>,
    pub(crate) y: Vector3<f64>,
    pub(crate) z: Vector3<f64>,
    /// Half the jaw opening, clamped to ≥ 0 (jaws cannot pass through each other).
    pub(crate) half_open_rad: f64,
}

impl ToolFrame {
    /// Reads the tool frame, re-orthonormalising the rotation (z kept, x made perpendicular).
    pub(crate) fn of(scene: &SceneState) -> Self {
        let r = &scene.tip_rotation;
        let z = Vector3::new(r[2], r[5], r[8]).normalize();
        let x0 = Vector3::new(r[0], r[3], r[6]);
        let x = (x0 - z * x0.dot(&z)).normalize();
        Self {
            tip: Point3::from(scene.tip_pos_m),
            x,
            y: z.cross(&x),
            z,
            half_open_rad: (scene.jaw_rad * 0.5).clamp(0.0, 0.8),
        }
    }

    /// The jaw pivot (wrist joint).
    pub(crate) fn pivot(&self) -> Point3<f64> {
        self.tip - self.z * JAW_LENGTH_M
    }

    /// The shaft/wrist joint on the axis.
    pub(crate) fn shaft_end(&self) -> Point3<f64> {
        self.pivot() - self.z * WRIST_LENGTH_M
    }

    /// Jaw `side` (+1 jaw 1, −1 jaw 2): its direction from the pivot and its outward normal.
    pub(crate) fn jaw_axes(&self, side: f64) -> (Vector3<f64>, Vector3<f64>) {
        let (s, c) = self.half_open_rad.sin_cos();
        let dir = self.z * c + self.x * (side * s);
        let out = self.x * (side * c) - self.z * s;
        (dir, out)
    }

    /// A point on jaw `side`'s centre line at fraction `f` of its length.
    pub(crate) fn jaw_point(&self, side: f64, f: f64) -> Point3<f64> {
        let (dir, out) = self.jaw_axes(side);
        self.pivot() + dir * (JAW_LENGTH_M * f) + out * (JAW_THICKNESS_M / 2.0)
    }
}

/// The 3-D keypoints and the occluding shaft cylinder of a scene.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Keypoints3 {
    pub(crate) points: [Point3<f64>; KEYPOINTS_PER_VIEW],
    pub(crate) cylinder_bottom_m: Point3<f64>,
    pub(crate) cylinder_top_m: Point3<f64>,
    pub(crate) cylinder_radius_m: f64,
}

/// The keypoints of a scene in the base frame (order: [`KEYPOINT_NAMES`]).
pub(crate) fn keypoints(scene: &SceneState) -> Keypoints3 {
    let t = ToolFrame::of(scene);
    let end = t.shaft_end();
    let r = SHAFT_DIAMETER_M / 2.0;
    Keypoints3 {
        points: [
            t.pivot() - t.z * SHAFT_KEYPOINT_ABOVE_WRIST_M,
            end + t.x * r,
            end - t.x * r,
            t.pivot(),
            t.jaw_point(1.0, 0.5),
            t.jaw_point(-1.0, 0.5),
            t.jaw_point(1.0, 1.0),
            t.jaw_point(-1.0, 1.0),
        ],
        cylinder_bottom_m: end,
        cylinder_top_m: end - t.z * SHAFT_DRAWN_LENGTH_M,
        cylinder_radius_m: r,
    }
}

/// The dent's Gaussian width for a depth.
pub(crate) fn dent_sigma_m(depth_m: f64) -> f64 {
    DENT_SIGMA_M + DENT_SIGMA_PER_DEPTH * depth_m.abs()
}

/// Downward tissue displacement at `(x, y)` (positive: compressed, negative: pulled up).
pub(crate) fn dent_profile_depth_m(scene: &SceneState, x: f64, y: f64) -> f64 {
    let sigma = dent_sigma_m(scene.dent_depth_m);
    let dx = x - scene.dent_center_m[0];
    let dy = y - scene.dent_center_m[1];
    scene.dent_depth_m * (-(dx * dx + dy * dy) / (2.0 * sigma * sigma)).exp()
}
