//! Whether a viewpoint keeps the tool in frame: projects workspace points through the viewpoint's
//! stereo pinhole cameras and checks both views.

use crate::contract::{FRAME_HEIGHT_PX, FRAME_WIDTH_PX};
use crate::twin::scene::Viewpoint;

/// Pixels a projected workspace point must keep from the image border.
pub const FRAME_MARGIN_PX: f64 = 16.0;

/// Height above the tip of the highest tool point that must stay visible (the wrist and shaft).
pub const TOOL_VISIBLE_HEIGHT_M: f64 = 0.012;

/// `Ok` when every point (and the tool above it) projects inside both views; else which one fails.
pub fn check_in_frame(view: &Viewpoint, tip_points_m: &[[f64; 3]]) -> Result<(), String> {
    for p in tip_points_m {
        for point in [*p, [p[0], p[1], p[2] + TOOL_VISIBLE_HEIGHT_M]] {
            for right in [false, true] {
                let name = if right { "right" } else { "left" };
                let at = format!("({:.3}, {:.3}, {:.3}) m", point[0], point[1], point[2]);
                let (u, v) = project_pinhole(view, right, point)
                    .ok_or_else(|| format!("point {at} is behind the {name} camera"))?;
                let inside = (FRAME_MARGIN_PX..=f64::from(FRAME_WIDTH_PX) - FRAME_MARGIN_PX)
                    .contains(&u)
                    && (FRAME_MARGIN_PX..=f64::from(FRAME_HEIGHT_PX) - FRAME_MARGIN_PX)
                        .contains(&v);
                if !inside {
                    return Err(format!(
                        "point {at} projects to ({u:.0}, {v:.0}) px, outside the {name} view"
                    ));
                }
            }
        }
    }
    Ok(())
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn unit(a: [f64; 3]) -> Option<[f64; 3]> {
    let n = dot(a, a).sqrt();
    (n > 1e-12 && n.is_finite()).then(|| [a[0] / n, a[1] / n, a[2] / n])
}

/// Pixel (u right, v down) of a point in one view; `None` behind the camera or for a degenerate pose.
/// Camera axes: forward towards `look_at_m`, right = forward × up, down = forward × right; the
/// left and right centres sit at ∓ baseline/2 along `right`.
pub fn project_pinhole(
    view: &Viewpoint,
    right_view: bool,
    point_m: [f64; 3],
) -> Option<(f64, f64)> {
    let forward = unit(sub(view.look_at_m, view.eye_m))?;
    let right = unit(cross(forward, view.up))?;
    let down = cross(forward, right);
    let half = if right_view { 0.5 } else { -0.5 } * view.baseline_m;
    let centre = [
        view.eye_m[0] + right[0] * half,
        view.eye_m[1] + right[1] * half,
        view.eye_m[2] + right[2] * half,
    ];
    let d = sub(point_m, centre);
    let z = dot(d, forward);
    if z <= 1e-4 {
        return None;
    }
    let u = f64::from(FRAME_WIDTH_PX) / 2.0 + view.focal_px * dot(d, right) / z;
    let v = f64::from(FRAME_HEIGHT_PX) / 2.0 + view.focal_px * dot(d, down) / z;
    Some((u, v))
}
