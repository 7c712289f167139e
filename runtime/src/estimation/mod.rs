//! Contact-conditional force estimation (docs/timing.md, docs/method.md). Pure: no I/O, no clock reads (time
//! is passed in as `now_ns`), and no allocation on the per-tick path.
//!
//! Code map:
//! - [`history`]: ring buffer of kinematic samples with lookup by time;
//! - [`contact`]: 30 Hz / sensor contact into the 1 kHz loop (hysteresis, dwell, onset dating,
//!   release ramp);
//! - [`onset`]: the vision onset re-dated from the 1 kHz robot state (F_PSM change point);
//! - [`stiffness`]: per-direction `F ≈ k·s + c`, offline least squares and live RLS;
//! - [`methods`]: the paper's methods and the [`Estimator`] that runs them all every tick;
//! - [`shaping`]: clamp, rate limit, smoothing and fades for displays (never on raw estimates);
//! - [`fade`]: the linear gain ramp shared by contact release and shaping.

pub mod contact;
pub mod fade;
pub mod history;
pub mod methods;
pub mod onset;
pub mod shaping;
pub mod stiffness;

pub use contact::{ContactParams, ContactTracker};
pub use history::{KinSample, KinematicHistory};
pub use methods::{Estimator, EstimatorParams, Method, TickOutput};
pub use onset::OnsetParams;
pub use shaping::{Shaper, ShapingParams};

use crate::validate::Problem;
use thiserror::Error;

/// Errors of the estimation module.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum EstimationError {
    /// The parameters failed validation; every problem is listed.
    #[error("invalid estimation parameters: {}", join_problems(.0))]
    InvalidParams(Vec<Problem>),
    /// A method name that is not one of the paper's.
    #[error(
        "unknown estimation method `{0}` (expected one of F_PSM, C_FS-K_FS, C_V-K_FS, C_V-K_PSM, PosDiff, FullVision)"
    )]
    UnknownMethod(String),
}

use crate::validate::join_problems;
