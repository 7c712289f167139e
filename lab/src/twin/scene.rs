//! What the renderer needs to know about the world at one instant, and the camera that sees it.
//! Shared by the mechanics (which produces a [`SceneState`]) and the renderer (which draws it).
//!
//! Frame: the PSM base frame, metres. The tissue's top surface is the plane `z = surface_z_m`
//! (z up); the tool approaches from above. The runtime never sees [`Viewpoint`]: only the twin's
//! renderer and label export do.

use serde::{Deserialize, Serialize};

/// Appearance of the tissue.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TissueLook {
    Silicone,
    ChickenSkin,
}

/// A stereo camera pose, in the PSM base frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Viewpoint {
    /// Midpoint between the two camera centres.
    #[serde(deserialize_with = "haptics_runtime::validate::exact")]
    pub eye_m: [f64; 3],
    /// Point the optical axis passes through.
    #[serde(deserialize_with = "haptics_runtime::validate::exact")]
    pub look_at_m: [f64; 3],
    /// Which way is up in the image (projected onto the image plane).
    #[serde(deserialize_with = "haptics_runtime::validate::exact")]
    pub up: [f64; 3],
    /// Distance between the left and right camera centres.
    pub baseline_m: f64,
    /// Focal length in pixels (both views, square pixels, principal point at the image centre).
    pub focal_px: f64,
}

/// The world at one instant, as the renderer draws it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneState {
    /// Tool tip (jaw centre) position.
    pub tip_pos_m: [f64; 3],
    /// Tool tip rotation, row-major; its z axis points along the shaft from the wrist to the tip.
    pub tip_rotation: [f64; 9],
    /// Jaw opening angle (0 closed).
    pub jaw_rad: f64,
    /// Height of the undeformed tissue surface.
    pub surface_z_m: f64,
    /// Where the tissue is displaced (the contact point on the undeformed surface).
    pub dent_center_m: [f64; 3],
    /// Tissue displacement at the dent (positive downward for compression, negative for a pull).
    pub dent_depth_m: f64,
    /// Whether the tool touches tissue (drawn as contact: shadow merges, tissue deforms).
    pub in_contact: bool,
}
