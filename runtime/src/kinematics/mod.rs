//! PSM kinematics (pure nalgebra, no I/O) and the pure functions behind `haptics psm`.
pub mod psm;
pub mod psm_cli;

pub use psm::{Arm, IkError, Psm, Tool, UnknownNameError, Wrench, WrenchFrame};
