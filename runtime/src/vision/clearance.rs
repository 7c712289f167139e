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
use nalgebra::{Matrix3, SymmetricEigen, Vector3};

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
