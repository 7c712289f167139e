//! Calibration of the twin's unmodelled dynamics against the paper's baselines (test only).
//!
//! On each suite's test set the baselines must land within ±25 % of the paper's NRMSE of the
//! force norm (Table 4): F_PSM 0.079 (silicone) / 0.198 (realistic), PosDiff 0.088 / 0.132.
//! NRMSE = RMSE / (F_max − F_min) of the sensor's force norm, per demonstration, mean over the
//! test demonstrations. F_PSM comes from the simulated efforts exactly as the kinematics service
//! computes it (`Psm::wrench_from_efforts`, base axes); PosDiff is `F = d·(p_des − p) + e` per
//! axis, `d, e` fitted per demonstration by least squares against F_PSM (all samples).
//!
//! Knobs: `[dynamics]` sets the F_PSM error: additive terms (friction, gravity and inertia
//! residuals, drifting bias, white noise) and load-scaled ones (`torque_gain_bias`,
//! `torque_gain_spread`: current→torque gain errors per joint, systematic and per demonstration;
//! `load_friction`: transmission friction proportional to the contact torque). The per-demonstration
//! offset of the stiffness fit absorbs the additive part; the gains are what makes K_PSM differ from
//! K_FS (the paper's Table 3), so C_V-K_PSM lands between C_V-K_FS and F_PSM. `[controller]` (servo
//! bandwidth: tracking lag; joint stiffness: contact deflection) sets PosDiff's error. Figures
//! reached (release, all test demonstrations):
//!
//! | suite | F_PSM (paper) | PosDiff (paper) |
//! |---|---|---|
//! | silicone, 22 test demos | 0.089 (0.079) | 0.103 (0.088) |
//! | realistic, 28 test demos | 0.180 (0.198) | 0.139 (0.132) |
//!
//! With these, `haptics eval` (ground-truth contact, paper protocol) gives C_V-K_FS < C_V-K_PSM <
//! F_PSM, PosDiff on both suites: silicone 0.074 < 0.082 < 0.089, 0.103; realistic 0.113 < 0.131 <
//! 0.180, 0.139; mean K_PSM − K_FS (C_V-K_PSM vs C_FS-K_FS, X Y) −46 +37 N/m silicone (paper −44
//! +37), −38 −15 N/m realistic (paper −32 −12).

use crate::metrics::force_nrmse;
use crate::twin::mechanics::{STEP_NS, Simulation};
use crate::twin::scenario::{DemoSpec, Scenario, Split};
use haptics_runtime::estimation::stiffness::fit_line;
use haptics_runtime::kinematics::WrenchFrame;

/// NRMSE of the force norm of one demonstration for F_PSM and PosDiff.
pub(crate) fn baseline_nrmse(scenario: &Scenario, demo: &DemoSpec) -> (f64, f64) {
    let mut sim = Simulation::new(scenario, &[demo.id]).expect("suite demonstrations simulate");
    let n = (demo.duration_ns / STEP_NS) as usize;
    let mut truth = Vec::with_capacity(n);
    let mut f_psm = Vec::with_capacity(n);
    let mut dp = Vec::with_capacity(n);
    for _ in 0..n {
        let s = *sim.step();
        let q: [f64; 6] = std::array::from_fn(|j| s.q[j]);
        let e: [f64; 6] = std::array::from_fn(|j| s.effort[j]);
        let w = sim.psm().wrench_from_efforts(&q, &e, WrenchFrame::Base);
        truth.push(s.sensor_force_n);
        f_psm.push([w.force_n.x, w.force_n.y, w.force_n.z]);
        dp.push(std::array::from_fn::<f64, 3, _>(|i| s.desired_pos_m[i] - s.tip_pos_m[i]));
    }
    let mut posdiff = vec![[0.0; 3]; n];
    for axis in 0..3 {
        let x: Vec<f64> = dp.iter().map(|d| d[axis]).collect();
        let y: Vec<f64> = f_psm.iter().map(|f| f[axis]).collect();
        let fit = fit_line(&x, &y).expect("the tip moves, so p_des − p has spread");
        for (out, xi) in posdiff.iter_mut().zip(&x) {
            out[axis] = fit.k * xi + fit.c;
        }
    }
    let psm = force_nrmse(&f_psm, &truth).expect("finite forces with range").norm;
    let pd = force_nrmse(&posdiff, &truth).expect("finite forces with range").norm;
    (psm, pd)
}

/// Mean baseline NRMSE over a suite's test set (every `stride`-th test demonstration).
pub(crate) fn suite_baselines(name: &str, stride: usize) -> (f64, f64, usize) {
    let scenario = Scenario::suite(name).expect("shipped suite");
    let tests: Vec<DemoSpec> =
        scenario.demonstrations().into_iter().filter(|d| d.split == Split::Test).step_by(stride).collect();
    let (mut a, mut b) = (0.0, 0.0);
    for d in &tests {
        let (x, y) = baseline_nrmse(&scenario, d);
        if std::env::var_os("TWIN_CALIBRATION_VERBOSE").is_some() {
            println!(
                "{name} demo {:2} {:?} plastic {:5}: F_PSM {x:.3} PosDiff {y:.3}",
                d.id,
                d.kind,
                d.plastic_time_constant_s.is_some()
            );
        }
        a += x;
        b += y;
    }
    let n = tests.len() as f64;
    (a / n, b / n, tests.len())
}

#[test]
fn baselines_land_within_25_percent_of_the_paper() {
    // Debug builds simulate every third test demonstration to stay quick; release runs all.
    let stride = if cfg!(debug_assertions) { 3 } else { 1 };
    let figures: Vec<_> = [("silicone", 0.079, 0.088), ("realistic", 0.198, 0.132)]
        .into_iter()
        .map(|(suite, paper_psm, paper_posdiff)| {
            let (psm, posdiff, n) = suite_baselines(suite, stride);
            println!("{suite} ({n} test demos): F_PSM {psm:.3} (paper {paper_psm}), PosDiff {posdiff:.3} (paper {paper_posdiff})");
            (suite, psm, paper_psm, posdiff, paper_posdiff)
        })
        .collect();
    for (suite, psm, paper_psm, posdiff, paper_posdiff) in figures {
        assert!((psm / paper_psm - 1.0).abs() <= 0.25, "{suite}: F_PSM NRMSE {psm:.3} vs paper {paper_psm}");
        assert!(
            (posdiff / paper_posdiff - 1.0).abs() <= 0.25,
            "{suite}: PosDiff NRMSE {posdiff:.3} vs paper {paper_posdiff}"
        );
    }
}
