//! What changes per frame, drawn over the background: the tissue dent, the tool's shadow and
//! contact shading, and the instrument itself (painter's order, far parts first). Every draw
//! adds its bounds to a [`Dirty`] region: pixels outside it are the background's, so the
//! renderer restores and packs only that region.

use nalgebra::{Point3, Vector2, Vector3};
use tiny_skia::{
    BlendMode, FillRule, GradientStop, IntRect, LinearGradient, Paint, Path, PathBuilder, Pixmap, Point, Shader,
    SpreadMode, Stroke, Transform,
};

use super::camera::View;
use super::instrument::{self as geo, ToolFrame};
use super::tissue::{Lighting, fill_radial, rgba};
use crate::twin::scene::SceneState;

/// Device pixels added around every drawn shape's bounds: anti-aliasing touches the pixel a
/// boundary crosses, and rounding to whole pixels loses less than one.
const DIRTY_MARGIN_PX: f32 = 2.0;

/// The pixels a frame's drawing may have changed: the union of every drawn path's bounds (local
/// bounds, grown by a stroke's half width, mapped to the device, grown by [`DIRTY_MARGIN_PX`]).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Dirty {
    /// min x, min y, max x, max y in device pixels.
    bounds: Option<[f32; 4]>,
}

impl Dirty {
    /// Adds `path` drawn with transform `t`, its local bounds grown by `local_pad` first.
    pub(crate) fn add(&mut self, path: &Path, t: Transform, local_pad: f32) {
        let b = path.bounds();
        let (x0, y0, x1, y1) =
            (b.left() - local_pad, b.top() - local_pad, b.right() + local_pad, b.bottom() + local_pad);
        let mut corners =
            [Point::from_xy(x0, y0), Point::from_xy(x1, y0), Point::from_xy(x0, y1), Point::from_xy(x1, y1)];
        t.map_points(&mut corners);
        for c in corners {
            if !(c.x.is_finite() && c.y.is_finite()) {
                // Cannot bound it: the whole image.
                self.bounds = Some([f32::NEG_INFINITY, f32::NEG_INFINITY, f32::INFINITY, f32::INFINITY]);
                return;
            }
            let m = DIRTY_MARGIN_PX;
            let [a, b, c2, d] =
                self.bounds.get_or_insert([f32::INFINITY, f32::INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY]);
            *a = a.min(c.x - m);
            *b = b.min(c.y - m);
            *c2 = c2.max(c.x + m);
            *d = d.max(c.y + m);
        }
    }

    /// The region in whole pixels, clipped to a `width`×`height` image; None when nothing was drawn
    /// inside it.
    pub(crate) fn rect(&self, width: u32, height: u32) -> Option<IntRect> {
        let [x0, y0, x1, y1] = self.bounds?;
        let x0 = x0.floor().max(0.0) as u32;
        let y0 = y0.floor().max(0.0) as u32;
        let x1 = (x1.ceil().min(width as f32)) as u32;
        let y1 = (y1.ceil().min(height as f32)) as u32;
        (x1 > x0 && y1 > y0).then(|| IntRect::from_xywh(x0 as i32, y0 as i32, x1 - x0, y1 - y0)).flatten()
    }
}

/// Points per ring of a drawn cylinder.
const RING: usize = 12;
/// Most points a part has (two rings).
const MAX_PTS: usize = 2 * RING;
/// Parts whose nearest point is closer to the camera than this are not drawn.
const MIN_DRAW_DEPTH_M: f64 = 0.02;
/// Angular size of the lamp: the penumbra grows by this much per metre of height.
const PENUMBRA_PER_M: f64 = 0.07;

/// Surface appearance of an instrument part (sRGB albedo and Phong terms).
#[derive(Debug, Clone, Copy)]
struct Finish {
    albedo: [f32; 3],
    ambient: f32,
    diffuse: f32,
    specular: f32,
    shininess: i32,
}

/// Black plastic shaft with a sheen.
const SHAFT: Finish = Finish { albedo: [0.10, 0.10, 0.11], ambient: 0.45, diffuse: 0.7, specular: 0.45, shininess: 24 };
/// Stainless wrist body.
const WRIST: Finish = Finish { albedo: [0.68, 0.68, 0.70], ambient: 0.4, diffuse: 0.6, specular: 0.8, shininess: 30 };
/// Stainless jaws, a little darker (serrated).
const JAW: Finish = Finish { albedo: [0.58, 0.58, 0.61], ambient: 0.4, diffuse: 0.6, specular: 0.7, shininess: 20 };

/// A convex piece of the instrument: surface sample points, its axis and radius for shading.
#[derive(Debug, Clone, Copy)]
struct Part {
    pts: [Point3<f64>; MAX_PTS],
    n: usize,
    /// Axis start and end, and the point whose depth orders the parts.
    a: Point3<f64>,
    b: Point3<f64>,
    depth_ref: Point3<f64>,
    radius_m: f64,
    finish: Finish,
}

impl Part {
    fn points(&self) -> &[Point3<f64>] {
        &self.pts[..self.n]
    }

    /// A cylinder between `a` and `b` (two rings of [`RING`] points).
    fn cylinder(a: Point3<f64>, b: Point3<f64>, r: f64, t: &ToolFrame, finish: Finish) -> Self {
        let mut pts = [a; MAX_PTS];
        for i in 0..RING {
            let (s, c) = (i as f64 * std::f64::consts::TAU / RING as f64).sin_cos();
            let off = t.x * (r * c) + t.y * (r * s);
            pts[i] = a + off;
            pts[RING + i] = b + off;
        }
        Self { pts, n: MAX_PTS, a, b, depth_ref: a, radius_m: r, finish }
    }

    /// Jaw `side` (+1 or −1): a tapered box from the pivot to the tip.
    fn jaw(t: &ToolFrame, side: f64) -> Self {
        let (dir, out) = t.jaw_axes(side);
        let base = t.pivot();
        let tip = base + dir * geo::JAW_LENGTH_M;
        let mut pts = [base; MAX_PTS];
        let mut k = 0;
        for (end, half_w) in [(base, geo::JAW_WIDTH_M[0] / 2.0), (tip, geo::JAW_WIDTH_M[1] / 2.0)] {
            for thick in [0.0, geo::JAW_THICKNESS_M] {
                for w in [-half_w, half_w] {
                    pts[k] = end + out * thick + t.y * w;
                    k += 1;
                }
            }
        }
        let shift = out * (geo::JAW_THICKNESS_M / 2.0);
        Self {
            pts,
            n: k,
            a: base + shift,
            b: tip + shift,
            depth_ref: base + shift + dir * (geo::JAW_LENGTH_M / 2.0),
            radius_m: geo::JAW_WIDTH_M[0] / 2.0,
            finish: JAW,
        }
    }
}

/// The four parts of the instrument as seen from `view` (shaft clipped to stay in front of the
/// camera; a part too close to the camera is left out).
fn parts(t: &ToolFrame, view: &View) -> ([Part; 4], usize) {
    let end = t.shaft_end();
    let up = -t.z;
    let depth_end = view.to_camera(&end).z;
    let depth_rate = view.forward().dot(&up);
    let mut len = geo::SHAFT_DRAWN_LENGTH_M;
    if depth_end + depth_rate * len < MIN_DRAW_DEPTH_M {
        len = (MIN_DRAW_DEPTH_M - depth_end) / depth_rate;
    }
    let wrist = Part::cylinder(t.pivot() + t.z * 0.0008, end, geo::WRIST_DIAMETER_M / 2.0, t, WRIST);
    let jaws = [Part::jaw(t, 1.0), Part::jaw(t, -1.0)];
    let mut all = [wrist, jaws[0], jaws[1], wrist];
    let mut n = 3;
    if len > 0.001 {
        let mut shaft = Part::cylinder(end, end + up * len, geo::SHAFT_DIAMETER_M / 2.0, t, SHAFT);
        shaft.depth_ref = end + up * 0.006;
        all[3] = shaft;
        n = 4;
    }
    (all, n)
}

/// Offsets around each projected point when a hull is grown (an octagon approximates the disc).
const GROW_DIRS: [[f32; 2]; 8] = [
    [1.0, 0.0],
    [0.707, 0.707],
    [0.0, 1.0],
    [-0.707, 0.707],
    [-1.0, 0.0],
    [-0.707, -0.707],
    [0.0, -1.0],
    [0.707, -0.707],
];
/// Most points a (grown) hull is built from.
const HULL_CAP: usize = MAX_PTS * GROW_DIRS.len();

/// Appends the convex hull of `pts` (reordered) to `pb` as one closed, counter-clockwise subpath,
/// so several hulls in one path fill as their union under [`FillRule::Winding`].
fn push_hull(pb: &mut PathBuilder, pts: &mut [[f32; 2]]) -> bool {
    pts.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    let cross = |o: [f32; 2], a: [f32; 2], b: [f32; 2]| (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
    let mut h = [[0.0f32; 2]; 2 * HULL_CAP + 1];
    let mut k = 0;
    for &p in pts.iter() {
        while k >= 2 && cross(h[k - 2], h[k - 1], p) <= 0.0 {
            k -= 1;
        }
        h[k] = p;
        k += 1;
    }
    let lower = k + 1;
    for &p in pts.iter().rev().skip(1) {
        while k >= lower && cross(h[k - 2], h[k - 1], p) <= 0.0 {
            k -= 1;
        }
        h[k] = p;
        k += 1;
    }
    if k < 4 {
        return false;
    }
    pb.move_to(h[0][0], h[0][1]);
    for p in &h[1..k - 1] {
        pb.line_to(p[0], p[1]);
    }
    pb.close();
    true
}

/// Projects points into `view` (all must be in front of it), grows them by `grow_px` and
/// appends their hull to `pb`.
fn push_projected_hull(
    pb: &mut PathBuilder,
    view: &View,
    points: impl Iterator<Item = Point3<f64>>,
    grow_px: f32,
) -> bool {
    let mut buf = [[0.0f32; 2]; HULL_CAP];
    let mut n = 0;
    for p in points.take(MAX_PTS) {
        let Some((u, v, _)) = view.project(&p) else {
            return false;
        };
        let (u, v) = (u as f32, v as f32);
        if grow_px > 0.0 {
            for d in GROW_DIRS {
                buf[n] = [u + d[0] * grow_px, v + d[1] * grow_px];
                n += 1;
            }
        } else {
            buf[n] = [u, v];
            n += 1;
        }
    }
    push_hull(pb, &mut buf[..n])
}

/// The hull of a part's projected points as a path.
fn projected_hull(view: &View, points: impl Iterator<Item = Point3<f64>>) -> Option<Path> {
    let mut pb = PathBuilder::new();
    push_projected_hull(&mut pb, view, points, 0.0).then(|| pb.finish()).flatten()
}

/// A cylinder-shading gradient across a part: Phong-lit normals sweeping from one silhouette
/// edge to the other, as seen from `view`.
fn part_shader(part: &Part, view: &View, light: &Lighting) -> Option<Shader<'static>> {
    let axis = (part.b - part.a).normalize();
    let m = part.depth_ref;
    let to_eye = (view.centre_m - m).normalize();
    let side = axis.cross(&to_eye).try_normalize(1e-9)?;
    let facing = side.cross(&axis);
    let half = (light.to_light + to_eye).normalize();
    let f = part.finish;
    let stops = (0..=8)
        .map(|i| {
            let s = -1.0 + i as f64 / 4.0;
            let n = side * s + facing * (1.0 - s * s).max(0.0).sqrt();
            let diffuse = n.dot(&light.to_light).max(0.0) as f32;
            let spec = f.specular * (n.dot(&half).max(0.0) as f32).powi(f.shininess);
            let lit = (f.ambient + f.diffuse * diffuse) * light.gain;
            let c = f.albedo.map(|a| a * lit + spec * light.gain);
            GradientStop::new(i as f32 / 8.0, rgba(c[0], c[1], c[2], 1.0))
        })
        .collect();
    let (u0, v0, _) = view.project(&(m - side * part.radius_m))?;
    let (u1, v1, _) = view.project(&(m + side * part.radius_m))?;
    LinearGradient::new(
        Point::from_xy(u0 as f32, v0 as f32),
        Point::from_xy(u1 as f32, v1 as f32),
        stops,
        SpreadMode::Pad,
        Transform::identity(),
    )
}

/// Draws everything that changes per frame into `dst` (which holds the view's background) and
/// returns the region it may have changed.
pub(crate) fn draw_frame(dst: &mut Pixmap, view: &View, scene: &SceneState, light: &Lighting) -> Dirty {
    let mut dirty = Dirty::default();
    let tool = ToolFrame::of(scene);
    let (mut parts, n) = parts(&tool, view);
    let parts = &mut parts[..n];
    draw_dent(dst, view, scene, light, &mut dirty);
    draw_shadow(dst, view, scene, &tool, parts, light, &mut dirty);
    // Painter's order: farthest part first.
    parts.sort_by(|a, b| view.to_camera(&b.depth_ref).z.total_cmp(&view.to_camera(&a.depth_ref).z));
    for part in parts.iter() {
        let Some(path) = projected_hull(view, part.points().iter().copied()) else {
            continue;
        };
        let shader = part_shader(part, view, light).unwrap_or(Shader::SolidColor(rgba(
            part.finish.albedo[0],
            part.finish.albedo[1],
            part.finish.albedo[2],
            1.0,
        )));
        let paint = Paint { shader, anti_alias: true, ..Paint::default() };
        dst.fill_path(&path, &paint, FillRule::Winding, Transform::identity(), None);
        dirty.add(&path, Transform::identity(), 0.0);
        if part.radius_m < geo::WRIST_DIAMETER_M / 2.0 {
            draw_jaw_groove(dst, view, part, &mut dirty);
        }
    }
    dirty
}

/// A dark line along a jaw's grasping face (its serration), visible when the jaws open.
fn draw_jaw_groove(dst: &mut Pixmap, view: &View, jaw: &Part, dirty: &mut Dirty) {
    let (Some((u0, v0, _)), Some((u1, v1, _))) = (view.project(&jaw.pts[0]), view.project(&jaw.pts[4])) else {
        return;
    };
    let mut pb = PathBuilder::new();
    pb.move_to(u0 as f32, v0 as f32);
    pb.line_to(u1 as f32, v1 as f32);
    let Some(path) = pb.finish() else { return };
    let mut paint = Paint { anti_alias: true, ..Paint::default() };
    paint.set_color(rgba(0.15, 0.15, 0.16, 0.6));
    let stroke = Stroke { width: 1.0, ..Stroke::default() };
    dst.stroke_path(&path, &paint, &stroke, Transform::identity(), None);
    dirty.add(&path, Transform::identity(), stroke.width);
}

/// The tissue deformation: a dimple with a lit far rim under compression, a lit tent with
/// stretch lines under a pull. Drawn in tissue-plane coordinates (units of the dent's σ).
fn draw_dent(dst: &mut Pixmap, view: &View, scene: &SceneState, light: &Lighting, dirty: &mut Dirty) {
    let d = scene.dent_depth_m;
    if d.abs() < 2e-5 {
        return;
    }
    let sigma = geo::dent_sigma_m(d);
    let c = Point3::new(scene.dent_center_m[0], scene.dent_center_m[1], scene.surface_z_m);
    let Some(t) = view.local_affine(&c, &Vector3::new(sigma, 0.0, 0.0), &Vector3::new(0.0, sigma, 0.0)) else {
        return;
    };
    // Horizontal direction towards the lamp, in the plane.
    let l2 = Vector2::new(light.to_light.x, light.to_light.y).try_normalize(1e-6).unwrap_or(Vector2::new(1.0, 0.0));
    let at = |k: f64| Point::from_xy((l2.x * k) as f32, (l2.y * k) as f32);
    let k = ((d.abs() / 0.003).min(1.5) as f32).powf(0.7);
    let black = |a: f32| rgba(0.05, 0.0, 0.0, a);
    let white = |a: f32| rgba(1.0, 0.96, 0.94, a);
    if d > 0.0 {
        // The wall facing the lamp is the far one (away from it): a highlight rim there.
        let rim = vec![
            GradientStop::new(0.0, white(0.0)),
            GradientStop::new(0.5, white(0.0)),
            GradientStop::new(0.68, white(0.22 * k)),
            GradientStop::new(0.9, white(0.0)),
        ];
        fill_radial(dst, dirty, t, at(-0.45), 2.0, rim, BlendMode::Screen);
        let dimple = vec![
            GradientStop::new(0.0, black(0.55 * k)),
            GradientStop::new(0.45, black(0.3 * k)),
            GradientStop::new(1.0, black(0.0)),
        ];
        fill_radial(dst, dirty, t, at(0.35), 1.8, dimple, BlendMode::SourceOver);
    } else {
        let lit = vec![GradientStop::new(0.0, white(0.45 * k)), GradientStop::new(1.0, white(0.0))];
        fill_radial(dst, dirty, t, at(0.45), 1.6, lit, BlendMode::Screen);
        let dark = vec![
            GradientStop::new(0.0, black(0.0)),
            GradientStop::new(0.45, black(0.38 * k)),
            GradientStop::new(1.0, black(0.0)),
        ];
        fill_radial(dst, dirty, t, at(-0.5), 2.0, dark, BlendMode::SourceOver);
        // Stretch lines radiating from the grasp.
        let mut pb = PathBuilder::new();
        for i in 0..14 {
            let (s, c) = (i as f32 * std::f32::consts::TAU / 14.0 + 0.2).sin_cos();
            pb.move_to(0.4 * c, 0.4 * s);
            pb.line_to(1.6 * c, 1.6 * s);
        }
        if let Some(path) = pb.finish() {
            let mut paint = Paint { anti_alias: true, ..Paint::default() };
            paint.set_color(black(0.05 * k));
            let stroke = Stroke { width: 0.12, ..Stroke::default() };
            dst.stroke_path(&path, &paint, &stroke, t, None);
            dirty.add(&path, t, stroke.width);
        }
    }
}

/// The tool's shadow cast by the lamp on the tissue plane (offset grows with height above it;
/// the penumbra too), plus contact darkening under the tip that deepens as it nears the surface.
fn draw_shadow(
    dst: &mut Pixmap,
    view: &View,
    scene: &SceneState,
    tool: &ToolFrame,
    parts: &[Part],
    light: &Lighting,
    dirty: &mut Dirty,
) {
    let s = scene.surface_z_m;
    let penumbra_px = |part: &Part| {
        let height = (part.depth_ref.z - s).max(0.0);
        let depth = view.to_camera(&light.shadow_on_plane(&part.depth_ref, s)).z.max(MIN_DRAW_DEPTH_M);
        (1.5 + height * PENUMBRA_PER_M * view.focal_px / depth).min(60.0) as f32
    };
    // A soft edge from nested passes: each pass fills the union of the parts' shadow hulls, grown
    // by a fraction of their penumbra, a little darker (one path per pass: no double darkening).
    for (grow, alpha) in [(0.5, 0.07), (0.25, 0.09), (0.0, 0.28)] {
        let mut pb = PathBuilder::new();
        for part in parts {
            let pen = penumbra_px(part);
            let shadow = part.points().iter().map(|p| light.shadow_on_plane(p, s));
            push_projected_hull(&mut pb, view, shadow, grow * pen);
        }
        if let Some(path) = pb.finish() {
            let mut paint = Paint { anti_alias: true, ..Paint::default() };
            paint.set_color(rgba(0.08, 0.02, 0.02, alpha));
            dst.fill_path(&path, &paint, FillRule::Winding, Transform::identity(), None);
            dirty.add(&path, Transform::identity(), 0.0);
        }
    }
    // Contact shading right under the tip.
    let h = (tool.tip.z - s).max(0.0);
    let foot = Point3::new(tool.tip.x, tool.tip.y, s);
    let r = 0.004;
    if let Some(t) = view.local_affine(&foot, &Vector3::new(r, 0.0, 0.0), &Vector3::new(0.0, r, 0.0)) {
        let a = 0.45 * (-h / 0.003).exp() as f32;
        if a > 0.01 {
            let stops =
                vec![GradientStop::new(0.0, rgba(0.1, 0.0, 0.0, a)), GradientStop::new(1.0, rgba(0.1, 0.0, 0.0, 0.0))];
            fill_radial(dst, dirty, t, Point::zero(), 1.0, stops, BlendMode::SourceOver);
        }
    }
}
