//! `haptics-lab`: everything around the runtime that a real robot deployment does not run.
//!
//! - [`twin`]: the digital twin, a simulated dVRK benchtop (scenarios, 1 kHz mechanics, stereo
//!   renderer, crowd labels, dataset export, calibration against the paper's baselines);
//! - [`metrics`]: the paper's metrics (NRMSE, contact scores, position RMSE, stiffness statistics);
//! - [`offline`]: one demonstration through the paper's protocol and through the live path;
//! - [`eval`]: `haptics eval`, the paper's tables on the twin's test demonstrations;
//! - [`dataset`]: `haptics dataset export`.
//!
//! The lab may do I/O (scenario files, exports, reports). It depends on `haptics-runtime`, never
//! the other way round (checked by `tests/tests/layers.rs`).

pub mod dataset;
pub mod eval;
pub mod metrics;
pub mod offline;
pub mod twin;

#[cfg(test)]
mod offline_tests;

/// A bad command-line argument (the `haptics` CLI exits 2 on it, like clap's own errors).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);
