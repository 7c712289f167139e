//! The digital twin: a simulated dVRK benchtop. The simulation itself is pure (time is passed
//! in); [`scenario`] and [`export`] read and write files.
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

use haptics_runtime::estimation::EstimatorParams;
use haptics_runtime::estimation::stiffness::Direction;
use scenario::Scenario;

/// Gives the estimator the scenario's tissue as its stiffness prior unless the config set
/// `stiffness.prior_k_n_per_m` (an explicit prior wins). Returns a note when an explicit prior
/// lies outside the range the scenario draws its tissue from, so a user sees the mismatch.
pub fn apply_tissue_prior(params: &mut EstimatorParams, scenario: &Scenario) -> Option<String> {
    let tissue = &scenario.spec().tissue;
    let Some(explicit) = params.stiffness.prior_k_n_per_m else {
        params.stiffness.prior_k_n_per_m = Some(tissue.mean_k_n_per_m());
        return None;
    };
    let outside: Vec<String> = Direction::ALL
        .iter()
        .zip(explicit.iter().zip(tissue.stiffness_draws()))
        .filter(|(_, (k, draw))| !(draw.min..=draw.max).contains(*k))
        .map(|(d, (k, draw))| format!("{} {k} N/m (scenario {}..{})", d.label(), draw.min, draw.max))
        .collect();
    (!outside.is_empty()).then(|| {
        format!(
            "force.estimator.stiffness.prior_k_n_per_m is outside the tissue of scenario {}: {}",
            scenario.origin(),
            outside.join(", ")
        )
    })
}
