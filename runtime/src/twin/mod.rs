//! The digital twin: a simulated dVRK benchtop (pure: time is passed in).
//!
//! - [`scenario`]: the TOML scenario format and the demonstrations it draws;
//! - [`mechanics`]: the 1 kHz simulation of PSM, tissue and force sensor;
//! - [`labels`]: ground-truth and simulated crowd contact labels;
//! - [`export`]: writing a labelled dataset to disk;
//! - [`scene`], [`render`]: what the cameras see.
#[cfg(test)]
mod calibration;
pub mod export;
pub mod labels;
pub mod mechanics;
pub mod render;
pub mod scenario;
pub mod scene;
