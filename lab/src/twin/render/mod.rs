//! The twin's stereo renderer: 960×540 left and right RGB views of a dVRK instrument (shaft,
//! wrist, two jaws) over textured tissue, with the 16 keypoints projected exactly.
//!
//! - Camera: [`Viewpoint`], pinhole, square pixels, principal point at the image centre; the
//!   right camera sits `baseline_m` along the camera's x axis from the left one
//!   ([`camera`] has the conventions).
//! - Instrument: dimensions and the keypoint order in [`instrument`]; the contact crop centres on
//!   keypoint [`CROP_KEYPOINT`] (jaw-1 middle).
//! - Tissue: a texture generated once per renderer from its seed; per view, a background (the
//!   textured plane, lit) is built once per tissue height and every frame starts from a copy of it.
//!   Only the dent, the shadow and the tool are drawn per frame.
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

use tiny_skia::Pixmap;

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
    work: Pixmap,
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
            work: Pixmap::new(FRAME_WIDTH_PX, FRAME_HEIGHT_PX).ok_or(RenderError::Allocation)?,
        })
    }

    /// Renders both views into `out` (STEREO_FRAME_BYTES, left view then right view, tight RGB rows) and returns the 16 projected keypoints (score 1.0; a keypoint outside the image or hidden gets score 0.0).
    ///
    /// Per view: copy the background, draw dent, shadow and tool, then pack RGBA into `out` — that
    /// pack is the production step, the only write into `out` (the camera service's loaned sample).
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
            self.work.data_mut().copy_from_slice(bg.views[vi].data());
            draw::draw_frame(&mut self.work, &self.camera.views[vi], scene, &self.light);
            pack_rgb(self.work.data(), view_out);
        }
        Ok(self.camera.keypoints(scene))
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
        self.backgrounds = Some(Backgrounds { surface_z_m, views });
        Ok(())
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
