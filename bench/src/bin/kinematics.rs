//! Per-sample cost of the PSM kinematics on the 1 kHz path: FK, Jacobian, wrench from efforts
//! and the full `fill_state`, with FK alone as the same-run baseline.
//!
//! Run: `cargo run --release -p haptics-bench --bin kinematics`

use haptics_bench::{print_table, time_each};
use haptics_runtime::contract::KinematicState;
use haptics_runtime::kinematics::psm::{Arm, Psm, Tool, WrenchFrame};
use std::hint::black_box;

const WARMUP: usize = 10_000;
const ITERATIONS: usize = 200_000;
/// Configurations cycled through so no call sees the same input twice in a row.
const CONFIGURATIONS: usize = 1024;

fn main() {
    let psm = Psm::new(Arm::Psm, Tool::LargeNeedleDriver);
    // A deterministic sweep over the workspace (no RNG needed for a benchmark input).
    let configs: Vec<[f64; 6]> = (0..CONFIGURATIONS)
        .map(|i| {
            let s = i as f64 / CONFIGURATIONS as f64;
            [
                (7.0 * s).sin() * 1.2,
                (5.0 * s).cos() * 0.7,
                0.05 + 0.15 * s,
                (3.0 * s).sin() * 3.0,
                (11.0 * s).sin() * 1.0,
                (13.0 * s).cos() * 1.0,
            ]
        })
        .collect();
    let effort = [0.02, -0.01, 0.8, 0.001, 0.002, -0.001];

    let mut i = 0;
    let mut next = || {
        i = (i + 1) % CONFIGURATIONS;
        configs[i]
    };
    let fk = time_each("forward (FK)", WARMUP, ITERATIONS, || {
        black_box(psm.forward(black_box(&next())));
    });
    let fk_jac = time_each("forward + jacobian_body", WARMUP, ITERATIONS, || {
        let q = next();
        black_box(psm.forward(black_box(&q)));
        black_box(psm.jacobian_body(black_box(&q)));
    });
    let wrench = time_each("wrench_from_efforts (FK+J+SVD)", WARMUP, ITERATIONS, || {
        black_box(psm.wrench_from_efforts(black_box(&next()), black_box(&effort), WrenchFrame::Base));
    });
    let mut state = KinematicState::default();
    let fill = time_each("fill_state (tip, p_des, F_PSM)", WARMUP, ITERATIONS, || {
        let q = next();
        let q7 = [q[0], q[1], q[2], q[3], q[4], q[5], 0.3];
        let e7 = [effort[0], effort[1], effort[2], effort[3], effort[4], effort[5], 0.0];
        psm.fill_state(black_box(&q7), black_box(&q7), black_box(&e7), &mut state);
        black_box(&state);
    });
    // IK from the previous configuration as the seed, as the twin uses it (fewer iterations).
    let targets: Vec<_> = configs.iter().map(|q| psm.forward(q)).collect();
    let mut k = 0;
    let ik = time_each("inverse (seed = neighbour)", 1_000, 20_000, || {
        k = (k + 1) % CONFIGURATIONS;
        let seed = configs[(k + CONFIGURATIONS - 1) % CONFIGURATIONS];
        black_box(psm.inverse(black_box(&targets[k]), black_box(&seed)).ok());
    });
    print_table("PSM kinematics per sample (LND)", &[&fk, &fk_jac, &wrench, &fill, &ik], Some("forward (FK)"));
}
