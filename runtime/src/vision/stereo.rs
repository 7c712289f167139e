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

use crate::contract::{KEYPOINTS_PER_VIEW, Keypoint, STEREO_KEYPOINTS};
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
}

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
        let tip = match (point(6), point(7)) {
            (Some(a), Some(b)) => (a + b) * 0.5,
            _ => {
                let (m1, m2, pivot) = (point(4)?, point(5)?, point(3)?);
                (m1 + m2) - pivot
            }
        };
        Some([tip.x, tip.y, tip.z])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A camera 0.1 m in front of the origin looking along +y (base), x right, z up; 5 mm baseline.
    fn rig() -> StereoCalibration {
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
        let r = Matrix3::from_row_slice(&v.rotation.concat());
        let c = r * (Vector3::from(p) - Vector3::from(v.centre_m));
        [v.principal_px[0] + v.focal_px[0] * c.x / c.z, v.principal_px[1] + v.focal_px[1] * c.y / c.z]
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
    fn the_box_normalises_per_axis() {
        let b = PositionBox { min_m: [-0.01, 0.0, -0.13], max_m: [0.01, 0.02, -0.11] };
        let n = b.normalise([0.0, 0.02, -0.14]);
        assert!((n[0] - 0.5).abs() < 1e-12 && (n[1] - 1.0).abs() < 1e-12 && (n[2] + 0.5).abs() < 1e-9);
    }
}
