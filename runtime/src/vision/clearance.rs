//! The tool tip's height above the tissue, from the stereo pair: windows on the tissue around
//! the tip are matched into the right view ([`super::stereo_match`]) and triangulated, a plane
//! is fitted through them, and the tip's signed distance from it (positive towards the camera)
//! is the height.
//!
//! Why: the contact classifier judges one crop's appearance, and on some camera poses the tool
//! above the tissue looks like contact. The tip's height is geometry, measured with the stereo
//! calibration, so it does not depend on the poses a network was trained on. A tool a few
//! millimetres above the surface cannot be touching it.
//!
//! The windows sit ahead of the tip along the tool's image axis (pivot → tip) and to its sides,
//! at distances in units of the pivot–tip image length, so they clear the instrument at any
//! zoom. Pure: no I/O, no clock.

use super::preprocess::View;
use super::stereo::StereoCalibration;
use super::stereo_match::StereoMatcher;
use crate::contract::{JAW_MIDDLE_KEYPOINTS, JAW_TIP_KEYPOINTS, Keypoint, PIVOT_KEYPOINT, STEREO_KEYPOINTS};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// The wrist pivot's left-view pixel: the detected keypoint when it scores `min_score`, else
/// extrapolated from the jaws, whose middles lie halfway from the pivot to the tips (the
/// relation [`StereoCalibration::tip_m`] uses the other way round): pivot = m1 + m2 − (t1 + t2) / 2.
/// Why: on some camera poses the wrist is half hidden behind the jaws and scores 0.1–0.4 on
/// every frame while the jaws score 0.6–0.9; without a pivot there is no axis and no height.
/// None when neither is confident.
pub fn pivot_left_px(keypoints: &[Keypoint; STEREO_KEYPOINTS], min_score: f32) -> Option<[f64; 2]> {
    let px = |k: usize| {
        let kp = keypoints[k];
        (kp.score >= min_score).then_some([f64::from(kp.u_px), f64::from(kp.v_px)])
    };
    if let Some(p) = px(PIVOT_KEYPOINT) {
        return Some(p);
    }
    let ([m1, m2], [t1, t2]) = (JAW_MIDDLE_KEYPOINTS.map(px), JAW_TIP_KEYPOINTS.map(px));
    let (m1, m2, t1, t2) = (m1?, m2?, t1?, t2?);
    Some(std::array::from_fn(|i| m1[i] + m2[i] - 0.5 * (t1[i] + t2[i])))
}

/// Where the tissue windows are, as (along the axis, across it) in pivot–tip image lengths
/// from the tip.
const TISSUE_OFFSETS: [[f64; 2]; 6] = [[1.0, 0.0], [1.7, 0.0], [0.0, 1.0], [0.0, -1.0], [0.9, 0.9], [0.9, -0.9]];

/// A tissue point further than this from the first fit (m) is dropped and the plane refitted
/// (a window on the tool or its shadow).
const OUTLIER_M: f64 = 0.002;

/// The fewest tissue points a plane is fitted through.
const MIN_POINTS: usize = 3;

/// A plane through `centroid` with unit `normal`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub centroid: Vector3<f64>,
    pub normal: Vector3<f64>,
}

/// The least-squares plane through `points` (the covariance's least eigenvector); None for
/// fewer than three or (near-)collinear points.
pub fn fit_plane(points: &[Vector3<f64>]) -> Option<Plane> {
    if points.len() < MIN_POINTS {
        return None;
    }
    let centroid = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
    let cov = points.iter().fold(Matrix3::zeros(), |m, p| {
        let d = p - centroid;
        m + d * d.transpose()
    });
    let eig = SymmetricEigen::new(cov);
    let mut order = [0, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    // Collinear: the two smallest spreads both vanish, the plane is not defined.
    let spread_ok = eig.eigenvalues[order[1]] > 1e-12 * eig.eigenvalues[order[2]].max(1e-30);
    if !spread_ok {
        return None;
    }
    let normal = eig.eigenvectors.column(order[0]).into_owned();
    normal.iter().all(|v| v.is_finite()).then_some(Plane { centroid, normal })
}

impl Plane {
    /// Signed distance of `p`, positive on the side of `towards`.
    pub fn height(&self, p: Vector3<f64>, towards: Vector3<f64>) -> f64 {
        let side = self.normal.dot(&(towards - self.centroid)).signum();
        side * self.normal.dot(&(p - self.centroid))
    }
}

/// The tip's height above the tissue (m), or None when fewer than three tissue windows match.
/// `tip_m` is the triangulated tip, `pivot_left_px` the pivot's left-view pixel (the tool's image
/// axis).
pub fn tip_height_m(
    matcher: &mut StereoMatcher,
    calibration: &StereoCalibration,
    left: &View,
    right: &View,
    tip_m: [f64; 3],
    pivot_left_px: [f64; 2],
) -> Option<f64> {
    let tip_left = calibration.left.project(tip_m)?;
    let tip_right = calibration.right.project(tip_m)?;
    let axis = [tip_left[0] - pivot_left_px[0], tip_left[1] - pivot_left_px[1]];
    let across = [-axis[1], axis[0]];
    let axis_px = axis[0].hypot(axis[1]);
    if axis_px.is_nan() || axis_px < 1.0 {
        return None;
    }
    let disparity = [tip_right[0] - tip_left[0], tip_right[1] - tip_left[1]];
    let mut points = [Vector3::zeros(); TISSUE_OFFSETS.len()];
    let mut n = 0;
    for [a, c] in TISSUE_OFFSETS {
        let l = [tip_left[0] + a * axis[0] + c * across[0], tip_left[1] + a * axis[1] + c * across[1]];
        let guess = [l[0] + disparity[0], l[1] + disparity[1]];
        let Some(m) = matcher.refine(calibration, left, right, l, guess) else { continue };
        if let Some(p) = calibration.triangulate(m.left_px, m.right_px) {
            points[n] = Vector3::from(p);
            n += 1;
        }
    }
    let mut points = &mut points[..n];
    let mut plane = fit_plane(points)?;
    // Drop the worst point while it lies off the plane and enough remain.
    while points.len() > MIN_POINTS {
        let (worst, d) = points
            .iter()
            .enumerate()
            .map(|(i, p)| (i, plane.normal.dot(&(p - plane.centroid)).abs()))
            .max_by(|a, b| a.1.total_cmp(&b.1))?;
        if d <= OUTLIER_M {
            break;
        }
        let last = points.len() - 1;
        points.swap(worst, last);
        points = &mut points[..last];
        plane = fit_plane(points)?;
    }
    let camera = Vector3::from(calibration.left.centre_m);
    let h = plane.height(Vector3::from(tip_m), camera);
    h.is_finite().then_some(h)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pivot_is_the_detected_one_when_confident_else_extrapolated_from_the_jaws() {
        let mut kp = [Keypoint::default(); STEREO_KEYPOINTS];
        let at = |u: f32, v: f32, score: f32| Keypoint { u_px: u, v_px: v, score };
        kp[PIVOT_KEYPOINT] = at(100.0, 200.0, 0.9);
        // Jaws from a pivot at (110, 190): middles 10 px either side of the axis halfway to
        // tips at (150, 150) ± 20 px.
        kp[4] = at(130.0 - 10.0, 170.0, 0.8);
        kp[5] = at(130.0 + 10.0, 170.0, 0.8);
        kp[6] = at(150.0 - 20.0, 150.0, 0.8);
        kp[7] = at(150.0 + 20.0, 150.0, 0.8);
        assert_eq!(pivot_left_px(&kp, 0.5), Some([100.0, 200.0]));
        kp[PIVOT_KEYPOINT].score = 0.2;
        assert_eq!(pivot_left_px(&kp, 0.5), Some([110.0, 190.0]));
        // A weak jaw keypoint: no pivot at all (a guess from three points would be a guess).
        kp[7].score = 0.4;
        assert_eq!(pivot_left_px(&kp, 0.5), None);
        // The right view's keypoints are not the left one's.
        let mut right_only = [Keypoint::default(); STEREO_KEYPOINTS];
        right_only[8 + PIVOT_KEYPOINT] = at(100.0, 200.0, 0.9);
        assert_eq!(pivot_left_px(&right_only, 0.5), None);
    }

    #[test]
    fn a_plane_fit_recovers_the_plane_and_signs_the_height_towards_the_camera() {
        let pts: Vec<Vector3<f64>> = [[0.0, 0.0], [0.01, 0.0], [0.0, 0.01], [0.01, 0.01]]
            .iter()
            .map(|&[x, y]| Vector3::new(x, y, -0.1))
            .collect();
        let plane = fit_plane(&pts).unwrap();
        let camera = Vector3::new(0.0, -0.1, 0.05);
        assert!((plane.height(Vector3::new(0.005, 0.005, -0.097), camera) - 0.003).abs() < 1e-12);
        assert!((plane.height(Vector3::new(0.005, 0.005, -0.102), camera) + 0.002).abs() < 1e-12);
        // Collinear or too few points: no plane.
        let line: Vec<Vector3<f64>> = (0..4).map(|i| Vector3::new(i as f64 * 0.01, 0.0, -0.1)).collect();
        assert_eq!(fit_plane(&line), None);
        assert_eq!(fit_plane(&pts[..2]), None);
    }
}
