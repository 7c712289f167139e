//! Per-tick cost of `Estimator::tick` with all six methods computed, against same-run
//! baselines: a kinematic ring-buffer push alone, and the push_* calls of one tick.

use haptics_bench::{print_table, time_each};
use haptics_runtime::contract::{GroundTruth, KinematicState, VisionEstimate, kinematic_flags, vision_flags};
use haptics_runtime::estimation::{Estimator, EstimatorParams, KinSample, KinematicHistory, Shaper, ShapingParams};
use std::hint::black_box;

const MS: u64 = 1_000_000;
const WARMUP: usize = 20_000;
const ITERATIONS: usize = 200_000;

/// The inputs of simulated millisecond `i`: a palpation every 3 s, frames every 33 ms, 50 ms late.
fn inputs(i: u64) -> (KinematicState, GroundTruth, Option<VisionEstimate>) {
    let t = (i + 1) * MS;
    let phase = (i % 3000) as f64 / 3000.0 * std::f64::consts::TAU;
    let z = 0.008 * phase.sin();
    let p = [0.003 * phase.cos(), 0.002 * (2.0 * phase).sin(), z];
    let contact = z < 0.0;
    let f = if contact { [0.2, -0.1, 300.0 * z] } else { [0.0; 3] };
    let kin = KinematicState {
        seq: i,
        sample_ns: t,
        tip_pos_m: p,
        desired_pos_m: [p[0], p[1], p[2] + f[2] / 500.0],
        f_psm_n: [f[0] + 0.05, f[1], f[2] * 0.9],
        flags: kinematic_flags::MEASURED_VALID | kinematic_flags::SETPOINT_VALID | kinematic_flags::EFFORT_VALID,
        ..Default::default()
    };
    let gt = GroundTruth { seq: i, sample_ns: t, sensor_force_n: f, ..Default::default() };
    let vision = (i.is_multiple_of(33) && t > 50 * MS).then(|| VisionEstimate {
        frame_seq: i / 33,
        frame_capture_ns: t - 50 * MS,
        contact_probability: if contact { 0.95 } else { 0.05 },
        flags: vision_flags::CONTACT_VALID | vision_flags::POSITION_VALID,
        normalised_position: [p[0] as f32 * 100.0, p[1] as f32 * 100.0, p[2] as f32 * 60.0],
        ..Default::default()
    });
    (kin, gt, vision)
}

fn main() {
    // Precompute inputs so only estimator work is timed.
    let n = (WARMUP + ITERATIONS) as u64;
    let all: Vec<_> = (0..n).map(inputs).collect();
    let params = EstimatorParams::default();

    let mut history = KinematicHistory::with_capacity(params.history_capacity);
    let mut i = 0;
    let push_only = time_each("history push (baseline)", WARMUP, ITERATIONS, || {
        let k = &all[i].0;
        let _ = history.push(KinSample {
            sample_ns: k.sample_ns,
            tip_pos_m: k.tip_pos_m,
            desired_pos_m: k.desired_pos_m,
            f_psm_n: k.f_psm_n,
            sensor_force_n: None,
            flags: k.flags,
        });
        black_box(history.latest());
        i += 1;
    });

    let mut est = Estimator::new(&params).expect("default params are valid");
    let mut i = 0;
    let inputs_only = time_each("push_* of one tick", WARMUP, ITERATIONS, || {
        let (k, g, v) = &all[i];
        est.push_kinematics(k);
        est.push_ground_truth(g);
        if let Some(v) = v {
            est.push_vision(v);
        }
        i += 1;
    });

    let mut est = Estimator::new(&params).expect("default params are valid");
    let mut i = 0;
    let tick = time_each("push_* + tick (all 6 methods)", WARMUP, ITERATIONS, || {
        let (k, g, v) = &all[i];
        est.push_kinematics(k);
        est.push_ground_truth(g);
        if let Some(v) = v {
            est.push_vision(v);
        }
        black_box(est.tick(k.sample_ns));
        i += 1;
    });

    let mut est = Estimator::new(&params).expect("default params are valid");
    let mut shaper = Shaper::new(&ShapingParams::default()).expect("default params are valid");
    let mut i = 0;
    let shaped = time_each("push_* + tick + shape", WARMUP, ITERATIONS, || {
        let (k, g, v) = &all[i];
        est.push_kinematics(k);
        est.push_ground_truth(g);
        if let Some(v) = v {
            est.push_vision(v);
        }
        let out = est.tick(k.sample_ns);
        black_box(shaper.shape(k.sample_ns, &out.force_n, out.faults));
        i += 1;
    });

    print_table(
        "Estimator per-tick cost (1 kHz hot path)",
        &[&push_only, &inputs_only, &tick, &shaped],
        Some("history push (baseline)"),
    );
}
