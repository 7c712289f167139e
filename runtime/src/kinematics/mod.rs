//! PSM kinematics (pure nalgebra, no I/O).
pub mod psm;
