//! The stereo pinhole camera of a [`Viewpoint`]: projection and keypoint visibility.
//!
//! Camera frame per view: x right, y down, z forward (optical axis), so image `u` grows to the
//! right and `v` downward. The left camera centre is `eye − x·baseline/2`, the right one
//! `eye + x·baseline/2`; a point at depth `z` has disparity `u_left − u_right = f·baseline/z`.

use nalgebra::{Matrix3, Point3, Vector3};
use tiny_skia::Transform;

use super::RenderError;
use super::instrument::{self, Keypoints3};
use crate::twin::scene::{SceneState, Viewpoint};
use haptics_runtime::contract::KEYPOINT_NAMES;
use haptics_runtime::contract::{FRAME_HEIGHT_PX, FRAME_WIDTH_PX, KEYPOINTS_PER_VIEW, Keypoint, STEREO_KEYPOINTS};
use haptics_runtime::vision::stereo::{PinholeView, StereoCalibration};

/// Points closer to a camera centre than this (along its optical axis) are not projected.
pub(crate) const NEAR_M: f64 = 0.005;

/// Names of the two views, in frame order.
pub(crate) const VIEW_NAMES: [&str; 2] = ["left", "right"];

/// One pinhole view: a camera centre and the rotation from the base frame to the camera frame.
#[derive(Debug, Clone)]
pub(crate) struct View {
    pub(crate) centre_m: Point3<f64>,
    /// Rows are the camera x (right), y (down) and z (forward) axes in the base frame.
    pub(crate) rot: Matrix3<f64>,
    pub(crate) focal_px: f64,
    pub(crate) cx_px: f64,
    pub(crate) cy_px: f64,
}

impl View {
    /// A base-frame point in this camera's frame.
    pub(crate) fn to_camera(&self, p: &Point3<f64>) -> Vector3<f64> {
        self.rot * (p - self.centre_m)
    }

    /// Pixel coordinates and depth of a base-frame point, or `None` behind the near plane.
    pub(crate) fn project(&self, p: &Point3<f64>) -> Option<(f64, f64, f64)> {
        let c = self.to_camera(p);
        (c.z > NEAR_M && c.iter().all(|v| v.is_finite()))
            .then(|| (self.cx_px + self.focal_px * c.x / c.z, self.cy_px + self.focal_px * c.y / c.z, c.z))
    }

    /// Unit ray direction (base frame) through pixel `(u, v)`.
    pub(crate) fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        let d = Vector3::new((u - self.cx_px) / self.focal_px, (v - self.cy_px) / self.focal_px, 1.0);
        (self.rot.transpose() * d).normalize()
    }

    /// Where the ray through pixel `(u, v)` meets the plane `z = z_m`, if in front of the camera.
    pub(crate) fn hit_plane(&self, u: f64, v: f64, z_m: f64) -> Option<Point3<f64>> {
        let d = self.ray(u, v);
        let t = (z_m - self.centre_m.z) / d.z;
        (t.is_finite() && t > NEAR_M).then(|| self.centre_m + d * t)
    }

    /// The affine map from local plane coordinates `(a, b)` (the point `origin + a·ex + b·ey`) to
    /// pixels, linearised at `origin`: how a small patch of tissue around `origin` appears.
    pub(crate) fn local_affine(&self, origin: &Point3<f64>, ex: &Vector3<f64>, ey: &Vector3<f64>) -> Option<Transform> {
        let (u0, v0, _) = self.project(origin)?;
        let c = self.to_camera(origin);
        let f = self.focal_px;
        // Derivative of (f·x/z, f·y/z) along a camera-frame direction d.
        let du = |d: Vector3<f64>| f * (d.x * c.z - c.x * d.z) / (c.z * c.z);
        let dv = |d: Vector3<f64>| f * (d.y * c.z - c.y * d.z) / (c.z * c.z);
        let (dx, dy) = (self.rot * ex, self.rot * ey);
        let m = [du(dx), dv(dx), du(dy), dv(dy), u0, v0].map(|v| v as f32);
        m.iter().all(|v| v.is_finite()).then(|| Transform::from_row(m[0], m[1], m[2], m[3], m[4], m[5]))
    }

    /// The camera's forward axis in the base frame.
    pub(crate) fn forward(&self) -> Vector3<f64> {
        self.rot.row(2).transpose()
    }

    /// True when the pixel lies inside the image.
    pub(crate) fn in_image(u: f64, v: f64) -> bool {
        (0.0..FRAME_WIDTH_PX as f64).contains(&u) && (0.0..FRAME_HEIGHT_PX as f64).contains(&v)
    }
}

/// Both views of a stereo camera (left, right), validated.
#[derive(Debug, Clone)]
pub struct StereoCamera {
    pub(crate) views: [View; 2],
}

impl StereoCamera {
    /// Builds the two views; rejects non-finite values, a non-positive baseline or focal length,
    /// `eye == look_at`, and an `up` parallel to the optical axis.
    pub fn new(vp: &Viewpoint) -> Result<Self, RenderError> {
        let bad = |why: &'static str| Err(RenderError::InvalidViewpoint(why));
        let all = vp.eye_m.iter().chain(&vp.look_at_m).chain(&vp.up);
        if !all.chain([&vp.baseline_m, &vp.focal_px]).all(|v| v.is_finite()) {
            return bad("non-finite value");
        }
        if !(vp.baseline_m > 0.0 && vp.focal_px > 0.0) {
            return bad("baseline_m and focal_px must be positive");
        }
        let eye = Vector3::from(vp.eye_m);
        let fwd = Vector3::from(vp.look_at_m) - eye;
        if fwd.norm() < 1e-6 {
            return bad("eye_m and look_at_m coincide");
        }
        let fwd = fwd.normalize();
        let right = fwd.cross(&Vector3::from(vp.up));
        if right.norm() < 1e-6 {
            return bad("up is parallel to the optical axis (or zero)");
        }
        let right = right.normalize();
        let down = fwd.cross(&right);
        let rot = Matrix3::from_rows(&[right.transpose(), down.transpose(), fwd.transpose()]);
        let view = |sign: f64| View {
            centre_m: Point3::from(eye + right * (sign * vp.baseline_m / 2.0)),
            rot,
            focal_px: vp.focal_px,
            cx_px: FRAME_WIDTH_PX as f64 / 2.0,
            cy_px: FRAME_HEIGHT_PX as f64 / 2.0,
        };
        Ok(Self { views: [view(-1.0), view(1.0)] })
    }

    /// This camera as the runtime's stereo calibration (what a rig's calibration file gives):
    /// for triangulating keypoints into the base frame.
    pub fn calibration(&self) -> StereoCalibration {
        let view = |v: &View| PinholeView {
            centre_m: [v.centre_m.x, v.centre_m.y, v.centre_m.z],
            rotation: std::array::from_fn(|i| std::array::from_fn(|j| v.rot[(i, j)])),
            focal_px: [v.focal_px; 2],
            principal_px: [v.cx_px, v.cy_px],
        };
        StereoCalibration { left: view(&self.views[0]), right: view(&self.views[1]) }
    }

    /// The 16 keypoints (left 0..8, right 8..16) of the instrument; score 1.0 when visible inside
    /// the image, 0.0 when outside it, behind the camera, behind the shaft or under the tissue.
    pub fn keypoints(&self, scene: &SceneState) -> [Keypoint; STEREO_KEYPOINTS] {
        let k3 = instrument::keypoints(scene);
        let mut out = [Keypoint::default(); STEREO_KEYPOINTS];
        for (vi, view) in self.views.iter().enumerate() {
            for (ki, p) in k3.points.iter().enumerate() {
                let slot = &mut out[vi * KEYPOINTS_PER_VIEW + ki];
                if let Some((u, v, _)) = view.project(p) {
                    let visible = View::in_image(u, v) && !hidden(view, &k3, ki, scene);
                    *slot = Keypoint { u_px: u as f32, v_px: v as f32, score: f32::from(u8::from(visible)) };
                }
            }
        }
        out
    }

    /// Why the instrument is not fully in both images (a keypoint outside an image or behind a
    /// camera), or `None` when it is. Occlusion does not count: the tool is still in frame.
    pub fn out_of_frame(&self, scene: &SceneState) -> Option<String> {
        let k3 = instrument::keypoints(scene);
        for (vi, view) in self.views.iter().enumerate() {
            for (ki, p) in k3.points.iter().enumerate() {
                let name = KEYPOINT_NAMES[ki];
                match view.project(p) {
                    Some((u, v, _)) if View::in_image(u, v) => {}
                    Some((u, v, _)) => {
                        return Some(format!(
                            "keypoint {ki} ({name}) projects to ({u:.1}, {v:.1}) px in the {} view, outside the {FRAME_WIDTH_PX}×{FRAME_HEIGHT_PX} image",
                            VIEW_NAMES[vi]
                        ));
                    }
                    None => {
                        return Some(format!(
                            "keypoint {ki} ({name}) is behind the {} camera (or not finite)",
                            VIEW_NAMES[vi]
                        ));
                    }
                }
            }
        }
        None
    }
}

/// Whether keypoint `ki` is hidden in `view`: behind the shaft (except the shaft keypoint, which
/// lies on its axis), or under the tissue surface (allowing for the dent, where the tip sits in a
/// visible dimple).
fn hidden(view: &View, k3: &Keypoints3, ki: usize, scene: &SceneState) -> bool {
    let p = k3.points[ki];
    let dent = instrument::dent_profile_depth_m(scene, p.x, p.y);
    if p.z < scene.surface_z_m - dent.max(0.0) - instrument::BURIED_TOLERANCE_M {
        return true;
    }
    if ki == 0 {
        return false;
    }
    let ray = p - view.centre_m;
    let len = ray.norm();
    // Ignore hits within a sliver of the point itself: keypoints 1 and 2 lie on the cylinder.
    let t_max = 1.0 - 3e-4 / len.max(1e-9);
    ray_hits_cylinder(&view.centre_m, &ray, &k3.cylinder_bottom_m, &k3.cylinder_top_m, k3.cylinder_radius_m)
        .is_some_and(|t| t < t_max)
}

/// Smallest `t ≥ 0` where `o + t·d` enters the finite cylinder (axis a→b, radius r), if any.
fn ray_hits_cylinder(o: &Point3<f64>, d: &Vector3<f64>, a: &Point3<f64>, b: &Point3<f64>, r: f64) -> Option<f64> {
    let axis = b - a;
    let h = axis.norm();
    let w = axis / h;
    let oa = o - a;
    // Components perpendicular to the axis.
    let dp = d - w * d.dot(&w);
    let op = oa - w * oa.dot(&w);
    let qa = dp.dot(&dp);
    let qb = 2.0 * dp.dot(&op);
    let qc = op.dot(&op) - r * r;
    let disc = qb * qb - 4.0 * qa * qc;
    if qa < 1e-18 || disc < 0.0 {
        return None;
    }
    let sq = disc.sqrt();
    [(-qb - sq) / (2.0 * qa), (-qb + sq) / (2.0 * qa)].into_iter().find(|&t| {
        let s = (oa + d * t).dot(&w);
        t >= 0.0 && (0.0..=h).contains(&s)
    })
}
