//! The digital twin: a simulated dVRK benchtop (pure: time is passed in).
pub mod render;
pub mod scene;
