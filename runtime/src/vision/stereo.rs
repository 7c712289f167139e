//! Tool position from the detected keypoints by stereo triangulation: the two views' pixels of a
//! keypoint → two rays from the calibrated cameras → the midpoint of their closest approach, in
//! the robot base frame (the camera poses are given in it: on a dVRK from the SUJ kinematics and
//! the hand–eye calibration, in the twin from the scenario's viewpoint). Nothing is learned, so
//! it does not depend on the viewpoints a network was trained on.
//!
//! The tip is the midpoint of the two jaw tips (keypoints 6, 7); when either is not confident in
//! both views, the same point from the jaw middles and the pivot (2·mid(4, 5) − 3: the middles
//! sit at half the jaw length from the pivot).
//!
//! Normalisation (the paper's Eq. 4 is a per-demonstration min–max, which needs the whole
//! demonstration): live, a fixed box in the base frame, `(p − box_min) / (box_max − box_min)`
//! per axis, from the training/validation demonstrations' tip ranges (config
//! `[vision.position]`). Not clamped, so a tool outside the box reads below 0 or above 1.
//!
//! Pure: no I/O, no clock.

use crate::contract::{
    JAW_MIDDLE_KEYPOINTS, JAW_TIP_KEYPOINTS, KEYPOINTS_PER_VIEW, Keypoint, PIVOT_KEYPOINT, STEREO_KEYPOINTS,
};
use nalgebra::{Matrix3, Point3, Vector3};

/// One calibrated pinhole view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeView {
    /// Camera centre in the robot base frame (m).
    pub centre_m: [f64; 3],
    /// Rows: the camera's x (image right), y (image down) and z (optical axis) in the base frame.
    pub rotation: [[f64; 3]; 3],
    /// Focal lengths `[fx, fy]` in pixels of the frame the keypoints are in.
    pub focal_px: [f64; 2],
    /// Principal point `[cx, cy]` in pixels.
    pub principal_px: [f64; 2],
}

/// Left and right views.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoCalibration {
    pub left: PinholeView,
    pub right: PinholeView,
}

/// The live normalisation box (robot base frame, m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionBox {
    pub min_m: [f64; 3],
    pub max_m: [f64; 3],
}

impl PositionBox {
    /// `(p − min) / (max − min)` per axis.
    pub fn normalise(&self, p: [f64; 3]) -> [f64; 3] {
        std::array::from_fn(|i| (p[i] - self.min_m[i]) / (self.max_m[i] - self.min_m[i]))
    }
}

/// The most frames [`SessionRange`] takes its median over.
pub const MAX_SESSION_MEDIAN_FRAMES: usize = 31;

/// The live normalisation range: the box, slid as little as needed to hold the tip positions
/// seen since the session (or demonstration) began, and widened to them where they span more
/// than the box. As the tool explores its workspace the range approaches the paper's
/// per-demonstration min–max (Eq. 4); before, the box's size stands in for the range, and its
/// place for where the workspace is. The positions are the per-axis median of the last
/// `median_frames` tips, so that a few wrong frames do not widen the range for the rest of the
/// session.
#[derive(Debug, Clone)]
pub struct SessionRange {
    prior: PositionBox,
    /// The box is offsets from the session's first position (the median of its first
    /// `median_frames` tips; until then, of those so far).
    relative_to_start: bool,
    median_frames: usize,
    recent: [[f64; 3]; MAX_SESSION_MEDIAN_FRAMES],
    seen: usize,
    start_m: Option<[f64; 3]>,
    /// The extremes of the median positions (empty while none).
    seen_min_m: [f64; 3],
    seen_max_m: [f64; 3],
}

impl SessionRange {
    /// `median_frames` is clamped into 1..=[`MAX_SESSION_MEDIAN_FRAMES`].
    pub fn new(prior: PositionBox, relative_to_start: bool, median_frames: usize) -> Self {
        Self {
            prior,
            relative_to_start,
            median_frames: median_frames.clamp(1, MAX_SESSION_MEDIAN_FRAMES),
            recent: [[0.0; 3]; MAX_SESSION_MEDIAN_FRAMES],
            seen: 0,
            start_m: None,
            seen_min_m: [f64::INFINITY; 3],
            seen_max_m: [f64::NEG_INFINITY; 3],
        }
    }

    /// Forgets the session: back to the box.
    pub fn reset(&mut self) {
        *self = Self::new(self.prior, self.relative_to_start, self.median_frames);
    }

    /// `tip_m` normalised by the range so far (which it then widens once `median_frames` tips
    /// have been seen).
    pub fn normalise(&mut self, tip_m: [f64; 3]) -> [f64; 3] {
        if tip_m.iter().all(|v| v.is_finite()) {
            let n = self.median_frames;
            self.recent[self.seen % n] = tip_m;
            self.seen += 1;
            let k = self.seen.min(n);
            let median: [f64; 3] = std::array::from_fn(|i| {
                let mut axis = [0.0; MAX_SESSION_MEDIAN_FRAMES];
                for (a, r) in axis.iter_mut().zip(&self.recent[..k]) {
                    *a = r[i];
                }
                let axis = &mut axis[..k];
                axis.sort_by(f64::total_cmp);
                axis[k / 2]
            });
            if self.seen >= n {
                for (i, m) in median.iter().enumerate() {
                    self.seen_min_m[i] = self.seen_min_m[i].min(*m);
                    self.seen_max_m[i] = self.seen_max_m[i].max(*m);
                }
            }
            if self.relative_to_start && self.seen <= n {
                self.start_m = Some(median);
            }
        }
        self.range().normalise(tip_m)
    }

    /// Per axis: the box (placed at the session's start when relative) shifted by the smallest
    /// amount that makes it hold the seen extremes (none while nothing is seen), then widened to
    /// them where they span more than the box.
    pub fn range(&self) -> PositionBox {
        let anchor = if self.relative_to_start { self.start_m.unwrap_or([0.0; 3]) } else { [0.0; 3] };
        let prior = PositionBox {
            min_m: std::array::from_fn(|i| self.prior.min_m[i] + anchor[i]),
            max_m: std::array::from_fn(|i| self.prior.max_m[i] + anchor[i]),
        };
        let mut out = prior;
        for i in 0..3 {
            let (lo, hi) = (self.seen_min_m[i], self.seen_max_m[i]);
            if lo > hi {
                continue;
            }
            // Shifts in [hi − max, lo − min] make the box hold both; when the span exceeds the
            // box, those in [lo − min, hi − max] keep it inside them (the range is then theirs).
            let (a, b) = (hi - prior.max_m[i], lo - prior.min_m[i]);
            let shift = 0.0f64.clamp(a.min(b), a.max(b));
            out.min_m[i] = (prior.min_m[i] + shift).min(lo);
            out.max_m[i] = (prior.max_m[i] + shift).max(hi);
        }
        out
    }
}

/// Rays closer to parallel than this (sine of their angle) give no point.
const MIN_RAY_ANGLE_SIN: f64 = 1e-4;

impl PinholeView {
    fn ray(&self, u_px: f64, v_px: f64) -> (Point3<f64>, Vector3<f64>) {
        let r = Matrix3::from_row_slice(&self.rotation.concat());
        let d = Vector3::new(
            (u_px - self.principal_px[0]) / self.focal_px[0],
            (v_px - self.principal_px[1]) / self.focal_px[1],
            1.0,
        );
        (Point3::from(self.centre_m), (r.transpose() * d).normalize())
    }

    /// The pixel where base-frame point `p` is seen; None behind the camera.
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        let r = Matrix3::from_row_slice(&self.rotation.concat());
        let c = r * (Vector3::from(p) - Vector3::from(self.centre_m));
        (c.z > 0.0).then(|| {
            [self.principal_px[0] + self.focal_px[0] * c.x / c.z, self.principal_px[1] + self.focal_px[1] * c.y / c.z]
        })
    }
}

/// The epipolar line is drawn through the right-view images of the left ray's points at these
/// distances (m): nearer than any tool, and far enough for a well-conditioned direction.
const EPIPOLAR_NEAR_M: f64 = 0.01;
const EPIPOLAR_FAR_M: f64 = 1.0;

impl StereoCalibration {
    /// The base-frame point seen at `left` in the left view and `right` in the right view: the
    /// midpoint of the rays' closest approach; None for (near-)parallel rays or a point behind
    /// a camera.
    pub fn triangulate(&self, left: [f64; 2], right: [f64; 2]) -> Option<[f64; 3]> {
        let (o1, d1) = self.left.ray(left[0], left[1]);
        let (o2, d2) = self.right.ray(right[0], right[1]);
        let w = o1 - o2;
        let b = d1.dot(&d2);
        let denom = 1.0 - b * b;
        if denom < MIN_RAY_ANGLE_SIN * MIN_RAY_ANGLE_SIN {
            return None;
        }
        let (d, e) = (d1.dot(&w), d2.dot(&w));
        let t1 = (b * e - d) / denom;
        let t2 = (e - b * d) / denom;
        if !(t1 > 0.0 && t2 > 0.0) {
            return None;
        }
        let p = ((o1 + d1 * t1).coords + (o2 + d2 * t2).coords) * 0.5;
        p.iter().all(|v| v.is_finite()).then(|| [p.x, p.y, p.z])
    }

    /// The right view's epipolar line of left pixel `left_px`: a point on it and its unit
    /// direction (pixels). None when the line cannot be drawn (the ray leaves the right view's
    /// front).
    pub fn epipolar_line(&self, left_px: [f64; 2]) -> Option<([f64; 2], [f64; 2])> {
        let (o, d) = self.left.ray(left_px[0], left_px[1]);
        let at = |t: f64| {
            let p = o + d * t;
            self.right.project([p.x, p.y, p.z])
        };
        let (a, b) = (at(EPIPOLAR_NEAR_M)?, at(EPIPOLAR_FAR_M)?);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len = dx.hypot(dy);
        (len.is_finite() && len > 1e-9).then(|| (a, [dx / len, dy / len]))
    }

    /// Keypoint `k` (0..8) triangulated when confident (`score ≥ min_score`) in both views.
    fn keypoint(&self, kp: &[Keypoint; STEREO_KEYPOINTS], k: usize, min_score: f32) -> Option<Vector3<f64>> {
        let (l, r) = (kp[k], kp[KEYPOINTS_PER_VIEW + k]);
        if l.score < min_score || r.score < min_score {
            return None;
        }
        let p = self.triangulate([l.u_px as f64, l.v_px as f64], [r.u_px as f64, r.v_px as f64])?;
        Some(Vector3::from(p))
    }

    /// The tool tip in the base frame (module doc: jaw tips, else jaw middles and pivot).
    pub fn tip_m(&self, kp: &[Keypoint; STEREO_KEYPOINTS], min_score: f32) -> Option<[f64; 3]> {
        let point = |k| self.keypoint(kp, k, min_score);
        let ([t1, t2], [m1, m2]) = (JAW_TIP_KEYPOINTS, JAW_MIDDLE_KEYPOINTS);
        let tip = match (point(t1), point(t2)) {
            (Some(a), Some(b)) => (a + b) * 0.5,
            _ => {
                let (m1, m2, pivot) = (point(m1)?, point(m2)?, point(PIVOT_KEYPOINT)?);
                (m1 + m2) - pivot
            }
        };
        Some([tip.x, tip.y, tip.z])
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A camera 0.1 m in front of the origin looking along +y (base), x right, z up; 5 mm baseline.
    pub(crate) fn rig() -> StereoCalibration {
        let rotation = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]];
        let view = |x: f64| PinholeView {
            centre_m: [x, -0.1, 0.0],
            rotation,
            focal_px: [720.0, 720.0],
            principal_px: [480.0, 270.0],
        };
        StereoCalibration { left: view(-0.0025), right: view(0.0025) }
    }

    fn project(v: &PinholeView, p: [f64; 3]) -> [f64; 2] {
        v.project(p).unwrap()
    }

    #[test]
    fn projections_triangulate_back_to_the_point() {
        let cal = rig();
        for p in [[0.0, 0.0, 0.0], [0.01, 0.02, -0.005], [-0.02, -0.03, 0.01]] {
            let q = cal.triangulate(project(&cal.left, p), project(&cal.right, p)).unwrap();
            for i in 0..3 {
                assert!((q[i] - p[i]).abs() < 1e-9, "{q:?} vs {p:?}");
            }
        }
    }

    #[test]
    fn parallel_or_diverging_rays_give_no_point() {
        let cal = rig();
        // Same pixel in both views: parallel rays (a point at infinity).
        assert_eq!(cal.triangulate([480.0, 270.0], [480.0, 270.0]), None);
        // Negative disparity: the rays meet behind the cameras.
        assert_eq!(cal.triangulate([470.0, 270.0], [490.0, 270.0]), None);
    }

    fn keypoints(cal: &StereoCalibration, points: &[[f64; 3]; 8], score: f32) -> [Keypoint; 16] {
        let mut kp = [Keypoint::default(); 16];
        for (k, p) in points.iter().enumerate() {
            for (view, v) in [&cal.left, &cal.right].into_iter().enumerate() {
                let [u, vv] = project(v, *p);
                kp[view * 8 + k] = Keypoint { u_px: u as f32, v_px: vv as f32, score };
            }
        }
        kp
    }

    #[test]
    fn the_tip_is_the_jaw_tips_midpoint_or_else_from_the_middles_and_pivot() {
        let cal = rig();
        let tip = [0.004, 0.003, -0.01];
        let z = |dz: f64, dx: f64| [tip[0] + dx, tip[1], tip[2] + dz];
        // Pivot 9.5 mm above the tip, jaws ±1 mm to the sides.
        let pts = [
            z(0.03, 0.0),
            z(0.015, 0.004),
            z(0.015, -0.004),
            z(0.0095, 0.0),
            z(0.00475, 0.001),
            z(0.00475, -0.001),
            z(0.0, 0.001),
            z(0.0, -0.001),
        ];
        let mut kp = keypoints(&cal, &pts, 0.9);
        let near = |a: [f64; 3]| (0..3).all(|i| (a[i] - tip[i]).abs() < 1e-6);
        assert!(near(cal.tip_m(&kp, 0.5).unwrap()));
        kp[8 + 6].score = 0.1; // jaw-1 tip not confident in the right view
        assert!(near(cal.tip_m(&kp, 0.5).unwrap()));
        kp[3].score = 0.1; // nor the pivot in the left one
        assert_eq!(cal.tip_m(&kp, 0.5), None);
    }

    #[test]
    fn the_session_range_slides_and_widens_the_box_to_the_median_positions_and_resets() {
        let prior = PositionBox { min_m: [0.0; 3], max_m: [0.01; 3] };
        let near = |a: f64, b: f64| (a - b).abs() < 1e-9;
        let mut r = SessionRange::new(prior, false, 1);
        // Inside the box: the box's normalisation.
        assert!(near(r.normalise([0.005; 3])[0], 0.5));
        // Beyond it: the box slides to hold the tip, which then reads 1 …
        assert!(near(r.normalise([0.012, 0.005, 0.005])[0], 1.0));
        assert!(near(r.range().min_m[0], 0.002));
        // … and widens once the seen positions span more than the box.
        r.normalise([-0.002, 0.005, 0.005]);
        let x = |r: &SessionRange| (r.range().min_m[0], r.range().max_m[0]);
        assert_eq!(x(&r), (-0.002, 0.012));
        // A non-finite tip normalises to non-finite and moves nothing.
        assert!(r.normalise([f64::NAN, 0.0, 0.0])[0].is_nan());
        assert_eq!(x(&r), (-0.002, 0.012));
        r.reset();
        assert_eq!(r.range(), prior);
        // Over 3 frames: one outlying frame moves nothing, two within 3 frames do.
        let mut r = SessionRange::new(prior, false, 3);
        for _ in 0..3 {
            r.normalise([0.005; 3]);
        }
        assert!(near(r.normalise([0.04, 0.005, 0.005])[0], 4.0));
        assert!(near(r.normalise([0.005; 3])[0], 0.5));
        r.normalise([0.03, 0.005, 0.005]);
        assert_eq!(x(&r), (0.005, 0.03));
        // Relative to the start: the box's offsets placed at the median of the first 3 tips.
        let offsets = PositionBox { min_m: [-0.005; 3], max_m: [0.005; 3] };
        let mut r = SessionRange::new(offsets, true, 3);
        r.normalise([0.1, 0.0, 0.0]);
        assert!(near(r.range().min_m[0], 0.095), "provisional start: the first tip");
        r.normalise([0.2, 0.0, 0.0]);
        r.normalise([0.101, 0.0, 0.0]);
        assert!(near(r.range().min_m[0], 0.096) && near(r.range().max_m[0], 0.106), "{:?}", r.range());
        r.normalise([0.102, 0.0, 0.0]);
        assert!(near(r.range().min_m[0], 0.096), "the start stays: {:?}", r.range());
    }

    #[test]
    fn the_epipolar_line_passes_through_every_depth_of_the_left_ray() {
        let cal = rig();
        let p = [0.004, 0.01, -0.003];
        let (o, d) = cal.epipolar_line(project(&cal.left, p)).unwrap();
        let q = project(&cal.right, p);
        let cross = (q[0] - o[0]) * d[1] - (q[1] - o[1]) * d[0];
        assert!(cross.abs() < 1e-6, "{cross}");
    }

    #[test]
    fn the_box_normalises_per_axis() {
        let b = PositionBox { min_m: [-0.01, 0.0, -0.13], max_m: [0.01, 0.02, -0.11] };
        let n = b.normalise([0.0, 0.02, -0.14]);
        assert!((n[0] - 0.5).abs() < 1e-12 && (n[1] - 1.0).abs() < 1e-12 && (n[2] + 0.5).abs() < 1e-9);
    }
}
