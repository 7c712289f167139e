//! The tissue: a procedural texture (generated once per renderer from its seed), the lighting of
//! a viewpoint, and the per-view background (textured plane + light falloff + specular sheen)
//! that every frame starts from.

use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tiny_skia::{
    BlendMode, Color, FilterQuality, GradientStop, Paint, Pattern, Pixmap, Point, RadialGradient, Rect, Shader,
    SpreadMode, Transform,
};

use super::RenderError;
use super::camera::View;
use crate::twin::scene::{TissueLook, Viewpoint};
use haptics_runtime::contract::{FRAME_HEIGHT_PX, FRAME_WIDTH_PX};

/// Texels along each side of the (periodic, repeating) tissue texture.
pub(crate) const TEXTURE_PX: u32 = 1024;
/// Tissue extent covered by one texture period (≈ 0.16 mm per texel).
pub(crate) const TEXTURE_SPAN_M: f64 = 0.16;
/// Side of the screen tiles within which the plane-to-image homography is taken as affine.
const TILE_PX: u32 = 30;

/// An opaque colour from components in [0, 1] (clamped; never fails).
pub(crate) fn rgba(r: f32, g: f32, b: f32, a: f32) -> Color {
    let c = |v: f32| {
        if v.is_finite() { v.clamp(0.0, 1.0) } else { 0.0 }
    };
    Color::from_rgba(c(r), c(g), c(b), c(a)).unwrap_or(Color::BLACK)
}

/// Look-dependent colours and surface properties.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Material {
    /// Base albedo (sRGB, 0..1).
    pub(crate) base: [f32; 3],
    /// Second colour mixed in by low-frequency mottling.
    pub(crate) mottle: [f32; 3],
    /// Specular sheen radius on the tissue and its strength.
    pub(crate) sheen_radius_m: f64,
    pub(crate) sheen_alpha: f32,
}

impl Material {
    /// The material of a look.
    pub(crate) fn of(look: TissueLook) -> Self {
        match look {
            TissueLook::Silicone => {
                Self { base: [0.89, 0.58, 0.58], mottle: [0.86, 0.52, 0.56], sheen_radius_m: 0.012, sheen_alpha: 0.45 }
            }
            TissueLook::ChickenSkin => {
                Self { base: [0.93, 0.79, 0.60], mottle: [0.90, 0.66, 0.62], sheen_radius_m: 0.02, sheen_alpha: 0.16 }
            }
        }
    }
}

/// The lamp of a viewpoint: a directional light from above plus an image-space falloff.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Lighting {
    /// Unit vector from the scene towards the lamp (z > 0).
    pub(crate) to_light: Vector3<f64>,
    /// Overall brightness factor.
    pub(crate) gain: f32,
    /// Centre offset of the falloff from the image centre (pixels).
    pub(crate) spot_offset_px: [f64; 2],
}

impl Lighting {
    /// Lighting for a viewpoint: the lamp's azimuth, elevation, brightness and falloff centre vary
    /// with the viewpoint (and seed) so that each viewpoint is lit a little differently.
    pub(crate) fn of(vp: &Viewpoint, seed: u64) -> Self {
        let mut h = seed ^ 0x9e37_79b9_7f4a_7c15;
        for v in vp.eye_m.iter().chain(&vp.look_at_m) {
            h = (h ^ v.to_bits()).wrapping_mul(0x0100_0000_01b3).rotate_left(17);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(h);
        let azimuth: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        let elevation: f64 = rng.random_range(0.95..1.2);
        let (se, ce) = elevation.sin_cos();
        Self {
            to_light: Vector3::new(ce * azimuth.cos(), ce * azimuth.sin(), se),
            gain: rng.random_range(0.92..1.06),
            spot_offset_px: [rng.random_range(-90.0..90.0), rng.random_range(-60.0..60.0)],
        }
    }

    /// Where a point's shadow falls on the plane `z = surface_z` (points below it cast in place).
    pub(crate) fn shadow_on_plane(&self, p: &Point3<f64>, surface_z: f64) -> Point3<f64> {
        let h = (p.z - surface_z).max(0.0);
        let s = p - self.to_light * (h / self.to_light.z);
        Point3::new(s.x, s.y, surface_z)
    }
}

/// Periodic 2-D value noise on a `size × size` lattice.
struct ValueNoise {
    size: usize,
    values: Vec<f32>,
}

impl ValueNoise {
    fn new(size: usize, rng: &mut ChaCha8Rng) -> Self {
        Self { size, values: (0..size * size).map(|_| rng.random::<f32>()).collect() }
    }

    /// Noise in [0, 1] at texture coordinates `(u, v)` in [0, 1) (wraps).
    fn at(&self, u: f32, v: f32) -> f32 {
        let n = self.size;
        let (x, y) = (u * n as f32, v * n as f32);
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
        let (i0, j0) = ((x0 as usize) % n, (y0 as usize) % n);
        let (i1, j1) = ((i0 + 1) % n, (j0 + 1) % n);
        let g = |i: usize, j: usize| self.values[j * n + i];
        let top = g(i0, j0) + (g(i1, j0) - g(i0, j0)) * sx;
        let bottom = g(i0, j1) + (g(i1, j1) - g(i0, j1)) * sx;
        top + (bottom - top) * sy
    }
}

/// Sum of octaves of value noise, normalised to [0, 1].
struct Fbm(Vec<(ValueNoise, f32)>);

impl Fbm {
    fn new(base: usize, octaves: usize, rng: &mut ChaCha8Rng) -> Self {
        Self((0..octaves).map(|o| (ValueNoise::new(base << o, rng), 0.5f32.powi(o as i32))).collect())
    }

    fn at(&self, u: f32, v: f32) -> f32 {
        let (sum, norm) = self.0.iter().fold((0.0, 0.0), |(s, n), (noise, w)| (s + noise.at(u, v) * w, n + w));
        sum / norm
    }
}

/// Jittered-grid bumps (chicken-skin feather follicles): a raised dome around each follicle with a
/// small pore at its centre.
struct Follicles {
    cells: usize,
    jitter: Vec<[f32; 2]>,
}

impl Follicles {
    fn new(cells: usize, rng: &mut ChaCha8Rng) -> Self {
        let jitter = (0..cells * cells).map(|_| [rng.random_range(0.05..0.95), rng.random_range(0.05..0.95)]).collect();
        Self { cells, jitter }
    }

    /// Height (about −0.2 … 0.5) and pore darkness (0 … 1) at `(u, v)`.
    fn at(&self, u: f32, v: f32) -> (f32, f32) {
        let n = self.cells as i64;
        let (x, y) = (u * n as f32, v * n as f32);
        let (cx, cy) = (x.floor() as i64, y.floor() as i64);
        let mut d2_min = f32::MAX;
        for dj in -1..=1 {
            for di in -1..=1 {
                let (i, j) = (cx + di, cy + dj);
                let k = (j.rem_euclid(n) * n + i.rem_euclid(n)) as usize;
                let [jx, jy] = self.jitter[k];
                let (dx, dy) = (i as f32 + jx - x, j as f32 + jy - y);
                d2_min = d2_min.min(dx * dx + dy * dy);
            }
        }
        let pore = (-d2_min / 0.02).exp();
        (0.5 * (-d2_min / 0.12).exp(), pore)
    }
}

/// Generates the tissue texture of a look (deterministic in `seed`). One texture period spans
/// [`TEXTURE_SPAN_M`]; all noise is periodic so the texture tiles without seams.
pub(crate) fn make_texture(look: TissueLook, seed: u64) -> Result<Pixmap, RenderError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = TEXTURE_PX as usize;
    let mat = Material::of(look);
    let mottle = Fbm::new(6, 4, &mut rng);
    let grain = Fbm::new(96, 2, &mut rng);
    let bumps = Fbm::new(20, 3, &mut rng);
    let follicles = Follicles::new(52, &mut rng);
    // Height field first, then emboss shading from its slope (lit from the texture's top left).
    let mut height = vec![0.0f32; n * n];
    let mut pores = vec![0.0f32; n * n];
    for j in 0..n {
        for i in 0..n {
            let (u, v) = (i as f32 / n as f32, j as f32 / n as f32);
            let (h, pore) = match look {
                TissueLook::Silicone => (0.15 * bumps.at(u, v), 0.0),
                TissueLook::ChickenSkin => {
                    let (h, pore) = follicles.at(u, v);
                    (h + 0.9 * bumps.at(u, v), pore)
                }
            };
            height[j * n + i] = h;
            pores[j * n + i] = pore;
        }
    }
    let emboss = match look {
        TissueLook::Silicone => 0.6,
        TissueLook::ChickenSkin => 0.9,
    };
    let mut pixmap = Pixmap::new(TEXTURE_PX, TEXTURE_PX).ok_or(RenderError::Allocation)?;
    for (k, px) in pixmap.data_mut().chunks_exact_mut(4).enumerate() {
        let (i, j) = (k % n, k / n);
        let (u, v) = (i as f32 / n as f32, j as f32 / n as f32);
        let h = |di: usize, dj: usize| height[((j + dj) % n) * n + (i + di) % n];
        let slope = (h(n - 1, 0) - h(1, 0)) + (h(0, n - 1) - h(0, 1));
        let m = ((mottle.at(u, v) - 0.5) * 2.2 + 0.5).clamp(0.0, 1.0);
        let g = grain.at(u, v) - 0.5;
        let shade = (1.0 + emboss * slope + 0.10 * (m - 0.5) + 0.06 * g) * (1.0 - 0.3 * pores[k]);
        for ((out, base), mottle) in px.iter_mut().zip(mat.base).zip(mat.mottle) {
            let albedo = base + (mottle - base) * m;
            *out = ((albedo * shade).clamp(0.0, 1.0) * 255.0).round() as u8;
        }
        px[3] = 255;
    }
    Ok(pixmap)
}

/// Texel size in metres.
pub(crate) fn texel_m() -> f64 {
    TEXTURE_SPAN_M / TEXTURE_PX as f64
}

/// Draws one view's background: the textured tissue plane `z = surface_z` (tile by tile, each tile
/// with the local affine approximation of the plane-to-image homography), the lamp's falloff and
/// the specular sheen.
pub(crate) fn draw_background(
    dst: &mut Pixmap,
    view: &View,
    texture: &Pixmap,
    texture_origin_m: [f64; 2],
    surface_z: f64,
    light: &Lighting,
    mat: &Material,
) {
    dst.fill(rgba(0.12, 0.07, 0.07, 1.0));
    let ex = Vector3::new(texel_m(), 0.0, 0.0);
    let ey = Vector3::new(0.0, texel_m(), 0.0);
    for ty in (0..FRAME_HEIGHT_PX).step_by(TILE_PX as usize) {
        for tx in (0..FRAME_WIDTH_PX).step_by(TILE_PX as usize) {
            let (uc, vc) = (tx as f64 + TILE_PX as f64 / 2.0, ty as f64 + TILE_PX as f64 / 2.0);
            let Some(q) = view.hit_plane(uc, vc, surface_z) else {
                continue;
            };
            // Local affine of texel coordinates (relative to the texel at q) → screen, then shift
            // so that it maps absolute texel coordinates.
            let Some(local) = view.local_affine(&q, &ex, &ey) else {
                continue;
            };
            let t0x = ((q.x - texture_origin_m[0]) / texel_m()) as f32;
            let t0y = ((q.y - texture_origin_m[1]) / texel_m()) as f32;
            let transform = local.pre_translate(-t0x, -t0y);
            let shader = Pattern::new(texture.as_ref(), SpreadMode::Repeat, FilterQuality::Bilinear, 1.0, transform);
            let paint = Paint { shader, anti_alias: false, ..Paint::default() };
            if let Some(rect) = Rect::from_xywh(tx as f32, ty as f32, TILE_PX as f32, TILE_PX as f32) {
                dst.fill_rect(rect, &paint, Transform::identity(), None);
            }
        }
    }
    let full = Rect::from_xywh(0.0, 0.0, FRAME_WIDTH_PX as f32, FRAME_HEIGHT_PX as f32);
    let (w, h) = (FRAME_WIDTH_PX as f32, FRAME_HEIGHT_PX as f32);
    let centre = Point::from_xy(w / 2.0 + light.spot_offset_px[0] as f32, h / 2.0 + light.spot_offset_px[1] as f32);
    let g = light.gain;
    let falloff = RadialGradient::new(
        centre,
        0.0,
        centre,
        0.85 * w,
        vec![
            GradientStop::new(0.0, rgba(g, g, g, 1.0)),
            GradientStop::new(0.45, rgba(0.9 * g, 0.88 * g, 0.88 * g, 1.0)),
            GradientStop::new(1.0, rgba(0.45 * g, 0.40 * g, 0.40 * g, 1.0)),
        ],
        SpreadMode::Pad,
        Transform::identity(),
    );
    if let (Some(shader), Some(rect)) = (falloff, full) {
        let paint = Paint { shader, blend_mode: BlendMode::Multiply, ..Paint::default() };
        dst.fill_rect(rect, &paint, Transform::identity(), None);
    }
    // Specular sheen where the lamp's mirror image lies on the plane (differs between the views).
    let c = view.centre_m;
    let refl = Vector3::new(-light.to_light.x, -light.to_light.y, light.to_light.z);
    let p = c - refl * ((c.z - surface_z) / refl.z);
    let r = mat.sheen_radius_m;
    let unit = |v: [f64; 3]| Vector3::from(v) * r;
    if let Some(t) = view.local_affine(&p, &unit([1.0, 0.0, 0.0]), &unit([0.0, 1.0, 0.0])) {
        let a = mat.sheen_alpha * g;
        let stops = vec![
            GradientStop::new(0.0, rgba(1.0, 0.97, 0.95, a)),
            GradientStop::new(0.35, rgba(1.0, 0.97, 0.95, a * 0.45)),
            GradientStop::new(1.0, rgba(1.0, 0.97, 0.95, 0.0)),
        ];
        // The background is drawn whole: its region is not needed.
        fill_radial(dst, &mut super::draw::Dirty::default(), t, Point::zero(), 1.0, stops, BlendMode::Screen);
    }
}

/// Fills the disc of `radius` around `centre` (local coordinates mapped by `t`) with a radial
/// gradient from `centre` outwards.
pub(crate) fn fill_radial(
    dst: &mut Pixmap,
    dirty: &mut super::draw::Dirty,
    t: Transform,
    centre: Point,
    radius: f32,
    stops: Vec<GradientStop>,
    blend_mode: BlendMode,
) {
    let Some(shader) = RadialGradient::new(centre, 0.0, centre, radius, stops, SpreadMode::Pad, Transform::identity())
    else {
        return;
    };
    fill_circle(dst, dirty, t, centre, radius, shader, blend_mode);
}

/// Fills a circle (local coordinates mapped by `t`) with a shader.
pub(crate) fn fill_circle(
    dst: &mut Pixmap,
    dirty: &mut super::draw::Dirty,
    t: Transform,
    centre: Point,
    radius: f32,
    shader: Shader,
    blend_mode: BlendMode,
) {
    let Some(path) = tiny_skia::PathBuilder::from_circle(centre.x, centre.y, radius) else {
        return;
    };
    let paint = Paint { shader, blend_mode, anti_alias: true, ..Paint::default() };
    dst.fill_path(&path, &paint, tiny_skia::FillRule::Winding, t, None);
    dirty.add(&path, t, 0.0);
}
