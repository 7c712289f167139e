//! The twin's stereo renderer: 960×540 left and right RGB views of a dVRK instrument (shaft,
//! wrist, two jaws) over textured tissue, with the 16 keypoints projected exactly.
//!
//! - Camera: [`Viewpoint`], pinhole, square pixels, principal point at the image centre; the
//!   right camera sits `baseline_m` along the camera's x axis from the left one
//!   ([`camera`] has the conventions).
//! - Instrument: dimensions and the keypoint order in [`instrument`]; the contact crop centres on
//!   keypoint [`CROP_KEYPOINT`] (jaw-1 middle).
//! - Tissue: a texture generated once per renderer from its seed; per view, a background (the
//!   textured plane, lit) is built once per tissue height, with its packed RGB copy. Only the
//!   dent, the shadow and the tool are drawn per frame, and only the region they cover
//!   ([`draw::Dirty`]) is restored from the background, drawn and packed: the rest of the output
//!   is the packed background, copied. The output is bit-identical to drawing and packing whole
//!   frames (checked by a test against that reference).
//! - Contact: dent shading around `dent_center_m` (compression: a darker dimple with a lit rim;
//!   pull: a raised tent), a shadow whose offset from the tool is proportional to the height above
//!   the tissue (so it merges with the tool as the tip reaches the surface), contact darkening.
//!
//! Pure: no clock, no I/O. Rendering uses tiny-skia (RGBA pixmaps); the last step of each view
//! packs RGBA into the caller's RGB buffer.

mod camera;
mod draw;
pub mod instrument;
mod tissue;

#[cfg(test)]
mod tests;

pub use camera::StereoCamera;
pub use haptics_runtime::contract::{CROP_KEYPOINT, KEYPOINT_NAMES};

use tiny_skia::{IntRect, Pixmap};

use crate::twin::scene::{SceneState, TissueLook, Viewpoint};
use haptics_runtime::contract::{
    FRAME_HEIGHT_PX, FRAME_WIDTH_PX, KEYPOINTS_PER_VIEW, Keypoint, STEREO_FRAME_BYTES, STEREO_KEYPOINTS, VIEW_BYTES,
};

/// Why a frame could not be rendered.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RenderError {
    /// The output buffer is not one stereo frame.
    #[error("output buffer holds {actual_bytes} bytes, a stereo frame needs {expected_bytes}")]
    BufferSize { expected_bytes: usize, actual_bytes: usize },
    /// The viewpoint cannot define a camera.
    #[error("invalid viewpoint: {0}")]
    InvalidViewpoint(&'static str),
    /// The scene holds a value the renderer cannot draw.
    #[error("invalid scene: {0}")]
    InvalidScene(&'static str),
    /// A pixel buffer could not be allocated.
    #[error("could not allocate a pixel buffer")]
    Allocation,
}

/// Backgrounds of both views for one tissue height.
struct Backgrounds {
    surface_z_m: f64,
    views: [Pixmap; 2],
    /// The same, packed as the output's tight RGB rows.
    rgb: [Vec<u8>; 2],
}

/// Renders stereo frames of one viewpoint and tissue look.
pub struct StereoRenderer {
    camera: StereoCamera,
    material: tissue::Material,
    light: tissue::Lighting,
    texture: Pixmap,
    texture_origin_m: [f64; 2],
    /// Built on the first frame, rebuilt only when the tissue height changes.
    backgrounds: Option<Backgrounds>,
    /// One drawing pixmap per view; equal to its background outside `stale[view]`.
    work: [Pixmap; 2],
    /// The region of each work pixmap the last frame drew (None: equal to the background;
    /// the whole image after a background rebuild).
    stale: [Option<IntRect>; 2],
}

impl StereoRenderer {
    /// A renderer for a viewpoint and look; the tissue texture is generated here from `seed`.
    pub fn new(viewpoint: &Viewpoint, look: TissueLook, seed: u64) -> Result<Self, RenderError> {
        let camera = StereoCamera::new(viewpoint)?;
        let half = tissue::TEXTURE_SPAN_M / 2.0;
        Ok(Self {
            camera,
            material: tissue::Material::of(look),
            light: tissue::Lighting::of(viewpoint, seed),
            texture: tissue::make_texture(look, seed)?,
            texture_origin_m: [viewpoint.look_at_m[0] - half, viewpoint.look_at_m[1] - half],
            backgrounds: None,
            work: [
                Pixmap::new(FRAME_WIDTH_PX, FRAME_HEIGHT_PX).ok_or(RenderError::Allocation)?,
                Pixmap::new(FRAME_WIDTH_PX, FRAME_HEIGHT_PX).ok_or(RenderError::Allocation)?,
            ],
            stale: [None; 2],
        })
    }

    /// Renders both views into `out` (STEREO_FRAME_BYTES, left view then right view, tight RGB rows) and returns the 16 projected keypoints (score 1.0; a keypoint outside the image or hidden gets score 0.0).
    ///
    /// Per view: the packed background into `out`; in the work pixmap, the last frame's region
    /// restored from the background, then dent, shadow and tool drawn; their region packed into
    /// `out`. `out` (the camera service's loaned sample) is written once per byte.
    pub fn render_into(
        &mut self,
        scene: &SceneState,
        out: &mut [u8],
    ) -> Result<[Keypoint; STEREO_KEYPOINTS], RenderError> {
        if out.len() != STEREO_FRAME_BYTES {
            return Err(RenderError::BufferSize { expected_bytes: STEREO_FRAME_BYTES, actual_bytes: out.len() });
        }
        check_scene(scene)?;
        self.ensure_backgrounds(scene.surface_z_m)?;
        let Some(bg) = &self.backgrounds else {
            return Err(RenderError::Allocation);
        };
        for (vi, view_out) in out.chunks_exact_mut(VIEW_BYTES).enumerate() {
            let work = &mut self.work[vi];
            if let Some(r) = self.stale[vi].take() {
                copy_rect_rgba(bg.views[vi].data(), work.data_mut(), r);
            }
            let drawn = draw::draw_frame(work, &self.camera.views[vi], scene, &self.light)
                .rect(FRAME_WIDTH_PX, FRAME_HEIGHT_PX);
            // Rows of the drawn region come from the work pixmap, every other byte from the
            // packed background: each output byte is written once.
            let (y0, y1) = drawn.map_or((FRAME_HEIGHT_PX, FRAME_HEIGHT_PX), |r| (r.y() as u32, r.bottom() as u32));
            let row_rgb = FRAME_WIDTH_PX as usize * 3;
            let (above, rest) = view_out.split_at_mut(y0 as usize * row_rgb);
            above.copy_from_slice(&bg.rgb[vi][..above.len()]);
            let (middle, below) = rest.split_at_mut((y1 - y0) as usize * row_rgb);
            below.copy_from_slice(&bg.rgb[vi][y1 as usize * row_rgb..]);
            if let Some(r) = drawn {
                pack_rect(work.data(), &bg.rgb[vi], middle, r);
            }
            self.stale[vi] = drawn;
        }
        Ok(self.camera.keypoints(scene))
    }

    /// Draws and packs whole frames, as the renderer did before it tracked regions: the
    /// reference that [`Self::render_into`] must equal byte for byte.
    #[cfg(test)]
    pub(crate) fn render_whole_into(&mut self, scene: &SceneState, out: &mut [u8]) -> Result<(), RenderError> {
        check_scene(scene)?;
        self.ensure_backgrounds(scene.surface_z_m)?;
        let Some(bg) = &self.backgrounds else {
            return Err(RenderError::Allocation);
        };
        let mut work = bg.views[0].clone();
        for (vi, view_out) in out.chunks_exact_mut(VIEW_BYTES).enumerate() {
            work.data_mut().copy_from_slice(bg.views[vi].data());
            draw::draw_frame(&mut work, &self.camera.views[vi], scene, &self.light);
            pack_rgb(work.data(), view_out);
        }
        Ok(())
    }

    /// The 16 keypoints of a scene without drawing (for label export); same as [`Self::render_into`] returns.
    pub fn project(&self, scene: &SceneState) -> [Keypoint; STEREO_KEYPOINTS] {
        self.camera.keypoints(scene)
    }

    /// True when every keypoint of the instrument projects inside both images.
    pub fn in_frame(&self, scene: &SceneState) -> bool {
        self.camera.out_of_frame(scene).is_none()
    }

    /// The stereo camera this renderer draws with.
    pub fn camera(&self) -> &StereoCamera {
        &self.camera
    }

    /// Builds the backgrounds for a tissue at `surface_z_m` now, so the first frame of this
    /// viewpoint costs what every later one does (a live camera switching viewpoint at a
    /// demonstration change must not spend a few frame periods drawing the tissue).
    pub fn prepare(&mut self, surface_z_m: f64) -> Result<(), RenderError> {
        self.ensure_backgrounds(surface_z_m)
    }

    fn ensure_backgrounds(&mut self, surface_z_m: f64) -> Result<(), RenderError> {
        if self.backgrounds.as_ref().is_some_and(|b| b.surface_z_m.to_bits() == surface_z_m.to_bits()) {
            return Ok(());
        }
        let mut views = [
            Pixmap::new(FRAME_WIDTH_PX, FRAME_HEIGHT_PX).ok_or(RenderError::Allocation)?,
            Pixmap::new(FRAME_WIDTH_PX, FRAME_HEIGHT_PX).ok_or(RenderError::Allocation)?,
        ];
        for (dst, view) in views.iter_mut().zip(&self.camera.views) {
            tissue::draw_background(
                dst,
                view,
                &self.texture,
                self.texture_origin_m,
                surface_z_m,
                &self.light,
                &self.material,
            );
        }
        let rgb = [0, 1].map(|vi| {
            let mut packed = vec![0u8; VIEW_BYTES];
            pack_rgb(views[vi].data(), &mut packed);
            packed
        });
        // The work pixmaps hold another background's pixels: restore them whole next frame.
        let whole = IntRect::from_xywh(0, 0, FRAME_WIDTH_PX, FRAME_HEIGHT_PX);
        self.stale = [whole; 2];
        self.backgrounds = Some(Backgrounds { surface_z_m, views, rgb });
        Ok(())
    }
}

/// Copies the rows of `r` from one RGBA image to another (both the frame's size).
fn copy_rect_rgba(src: &[u8], dst: &mut [u8], r: IntRect) {
    let row = FRAME_WIDTH_PX as usize * 4;
    let (x0, x1) = (r.x() as usize * 4, r.right() as usize * 4);
    for y in r.y() as usize..r.bottom() as usize {
        dst[y * row + x0..y * row + x1].copy_from_slice(&src[y * row + x0..y * row + x1]);
    }
}

/// Fills `out` (the rows of `r`, tight RGB) from the packed background `bg_rgb` left and right
/// of `r` and from the RGBA `work` inside it.
fn pack_rect(work: &[u8], bg_rgb: &[u8], out: &mut [u8], r: IntRect) {
    let (row_rgba, row_rgb) = (FRAME_WIDTH_PX as usize * 4, FRAME_WIDTH_PX as usize * 3);
    let (x0, x1) = (r.x() as usize, r.right() as usize);
    for (i, out_row) in out.chunks_exact_mut(row_rgb).enumerate() {
        let y = r.y() as usize + i;
        let bg_row = &bg_rgb[y * row_rgb..(y + 1) * row_rgb];
        out_row[..x0 * 3].copy_from_slice(&bg_row[..x0 * 3]);
        pack_rgb(&work[y * row_rgba + x0 * 4..y * row_rgba + x1 * 4], &mut out_row[x0 * 3..x1 * 3]);
        out_row[x1 * 3..].copy_from_slice(&bg_row[x1 * 3..]);
    }
}

/// Packs premultiplied RGBA (opaque here, so equal to straight RGB) into tight RGB.
fn pack_rgb(rgba: &[u8], rgb: &mut [u8]) {
    // Four pixels at a time: 16 bytes in, 12 out, so the compiler can keep it in registers.
    let mut dst = rgb.chunks_exact_mut(12);
    let mut src = rgba.chunks_exact(16);
    for (d, s) in (&mut dst).zip(&mut src) {
        for px in 0..4 {
            d[px * 3..px * 3 + 3].copy_from_slice(&s[px * 4..px * 4 + 3]);
        }
    }
    for (d, s) in dst.into_remainder().chunks_exact_mut(3).zip(src.remainder().chunks_exact(4)) {
        d.copy_from_slice(&s[..3]);
    }
}

/// Rejects scenes with non-finite values or a degenerate tip rotation.
fn check_scene(scene: &SceneState) -> Result<(), RenderError> {
    let values = scene.tip_pos_m.iter().chain(&scene.tip_rotation).chain(&scene.dent_center_m);
    if !values.chain([&scene.jaw_rad, &scene.surface_z_m, &scene.dent_depth_m]).all(|v| v.is_finite()) {
        return Err(RenderError::InvalidScene("non-finite value"));
    }
    let r = &scene.tip_rotation;
    let z = nalgebra::Vector3::new(r[2], r[5], r[8]);
    let x = nalgebra::Vector3::new(r[0], r[3], r[6]);
    if z.norm() < 0.5 || x.cross(&z).norm() < 0.25 {
        return Err(RenderError::InvalidScene("tip_rotation is not a rotation"));
    }
    Ok(())
}

/// The 8 instrument keypoints of a scene in the base frame, in keypoint order ([`KEYPOINT_NAMES`]).
pub fn instrument_keypoints_m(scene: &SceneState) -> [[f64; 3]; KEYPOINTS_PER_VIEW] {
    instrument::keypoints(scene).points.map(|p| [p.x, p.y, p.z])
}

/// Checks that the instrument stays inside both images of a viewpoint for every scene (for the
/// scenario validator); the error names the first scene (by index) and keypoint that leaves.
pub fn frames_tool(viewpoint: &Viewpoint, scenes: impl IntoIterator<Item = SceneState>) -> Result<(), String> {
    let camera = StereoCamera::new(viewpoint).map_err(|e| e.to_string())?;
    for (i, scene) in scenes.into_iter().enumerate() {
        if let Some(why) = camera.out_of_frame(&scene) {
            return Err(format!("scene {i}: {why}"));
        }
    }
    Ok(())
}
