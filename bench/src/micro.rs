//! Per-call costs on the hot paths, each against a same-run baseline: PSM kinematics per sample,
//! the estimator per tick, the twin's mechanics step and stereo render.

use crate::report::{Row, Section};
use crate::{Series, time_each};
use haptics_lab::twin::mechanics::Simulation;
use haptics_lab::twin::render::StereoRenderer;
use haptics_lab::twin::scenario::Scenario;
use haptics_runtime::contract::{
    GroundTruth, KinematicState, STEREO_FRAME_BYTES, VisionEstimate, kinematic_flags, vision_flags,
};
use haptics_runtime::estimation::{Estimator, EstimatorParams, KinSample, KinematicHistory, Shaper, ShapingParams};
use haptics_runtime::kinematics::psm::{Arm, Psm, Tool, WrenchFrame};
use std::hint::black_box;

const MS: u64 = 1_000_000;

/// How many calls each micro-benchmark times (the warm-up is a tenth of it).
#[derive(Debug, Clone, Copy)]
pub struct Counts {
    pub per_sample: usize,
    pub per_frame: usize,
}

fn section(id: &str, title: &str, method: &str, baseline: &str, rows: &[Series]) -> Section {
    let mut s = Section::new(id, title, method);
    s.baseline = Some(baseline.into());
    s.rows = rows.iter().map(|r| Row::of(r, None, "")).collect();
    s.compute_ratios();
    s
}

/// PSM kinematics per sample (LND), FK alone as the baseline.
pub fn kinematics(counts: Counts) -> Section {
    const CONFIGURATIONS: usize = 1024;
    let (warmup, n) = (counts.per_sample / 10, counts.per_sample);
    let psm = Psm::new(Arm::Psm, Tool::LargeNeedleDriver);
    // A deterministic sweep over the workspace, so no call sees the same input twice in a row.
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
    let fk = time_each("forward (FK)", warmup, n, || {
        black_box(psm.forward(black_box(&next())));
    });
    let fk_jac = time_each("forward + jacobian_body", warmup, n, || {
        let q = next();
        black_box(psm.forward(black_box(&q)));
        black_box(psm.jacobian_body(black_box(&q)));
    });
    let wrench = time_each("wrench_from_efforts (FK+J+SVD)", warmup, n, || {
        black_box(psm.wrench_from_efforts(black_box(&next()), black_box(&effort), WrenchFrame::Base));
    });
    let mut state = KinematicState::default();
    let fill = time_each("fill_state (tip, p_des, F_PSM)", warmup, n, || {
        let q = next();
        let q7 = [q[0], q[1], q[2], q[3], q[4], q[5], 0.3];
        let e7 = [effort[0], effort[1], effort[2], effort[3], effort[4], effort[5], 0.0];
        psm.fill_state(black_box(&q7), black_box(&q7), black_box(&e7), &mut state);
        black_box(&state);
    });
    // IK seeded with the previous configuration, as the twin uses it.
    let targets: Vec<_> = configs.iter().map(|q| psm.forward(q)).collect();
    let mut k = 0;
    let ik = time_each("inverse (seed = neighbour)", warmup / 10, n / 10, || {
        k = (k + 1) % CONFIGURATIONS;
        let seed = configs[(k + CONFIGURATIONS - 1) % CONFIGURATIONS];
        black_box(psm.inverse(black_box(&targets[k]), black_box(&seed)).ok());
    });
    section(
        "kinematics",
        "PSM kinematics per sample (LND)",
        "Each call timed on its own over a deterministic sweep of joint configurations.",
        "forward (FK)",
        &[fk, fk_jac, wrench, fill, ik],
    )
}

/// The inputs of simulated millisecond `i`: a palpation every 3 s, frames every 33 ms, 50 ms late.
pub fn estimator_inputs(i: u64) -> (KinematicState, GroundTruth, Option<VisionEstimate>) {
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

/// `Estimator::tick` with all six methods, against a history push and the push_* calls alone.
pub fn estimator(counts: Counts) -> anyhow::Result<Section> {
    let (warmup, n) = (counts.per_sample / 10, counts.per_sample);
    // Inputs precomputed so only estimator work is timed.
    let all: Vec<_> = (0..(warmup + n) as u64).map(estimator_inputs).collect();
    let params = EstimatorParams::default();
    let mut history = KinematicHistory::with_capacity(params.history_capacity);
    let mut i = 0;
    let push_only = time_each("history push (baseline)", warmup, n, || {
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
    let push = |est: &mut Estimator, i: usize| {
        let (k, g, v) = &all[i];
        est.push_kinematics(k);
        est.push_ground_truth(g);
        if let Some(v) = v {
            est.push_vision(v);
        }
        k.sample_ns
    };
    let mut est = Estimator::new(&params)?;
    let mut i = 0;
    let inputs_only = time_each("push_* of one tick", warmup, n, || {
        push(&mut est, i);
        i += 1;
    });
    let mut est = Estimator::new(&params)?;
    let mut i = 0;
    let tick = time_each("push_* + tick (all 6 methods)", warmup, n, || {
        let t = push(&mut est, i);
        black_box(est.tick(t));
        i += 1;
    });
    let mut est = Estimator::new(&params)?;
    let mut shaper = Shaper::new(&ShapingParams::default())?;
    let mut i = 0;
    let shaped = time_each("push_* + tick + shape", warmup, n, || {
        let t = push(&mut est, i);
        let out = est.tick(t);
        black_box(shaper.shape(t, &out.force_n, out.faults));
        i += 1;
    });
    Ok(section(
        "estimator",
        "Estimator per tick (1 kHz hot path)",
        "Synthetic palpation inputs (a press every 3 s, a vision estimate every 33 ms, 50 ms late), precomputed.",
        "history push (baseline)",
        &[push_only, inputs_only, tick, shaped],
    ))
}

/// The twin: one 1 kHz mechanics step and one stereo render (silicone suite), against reading the
/// latest sample and copying one stereo frame.
pub fn twin(counts: Counts) -> anyhow::Result<Section> {
    let scenario = Scenario::suite("silicone")?;
    let mut sim = Simulation::new(&scenario, &[0, 1, 2, 3])?;
    let (warmup, n) = (counts.per_sample / 40, counts.per_sample / 4);
    let read = time_each("read latest sample", warmup, n, || {
        black_box(sim.sample());
    });
    let step = time_each("mechanics step (1 ms)", warmup, n, || {
        black_box(sim.step());
    });
    let mut renderer = StereoRenderer::new(sim.viewpoint(), sim.look(), 1)?;
    let mut out = vec![0u8; STEREO_FRAME_BYTES];
    let src = vec![7u8; STEREO_FRAME_BYTES];
    let copy = time_each("copy one stereo frame (baseline)", 5, counts.per_frame, || {
        out.copy_from_slice(black_box(&src));
    });
    // Scenes 33 ms apart, simulated up front so only drawing is timed.
    let scenes: Vec<_> = (0..counts.per_frame + 5)
        .map(|_| {
            let t = sim.time_ns() + 33_333_333;
            sim.advance_to(t);
            sim.scene()
        })
        .collect();
    let mut k = 0;
    let render = time_each("render one stereo frame (960×540×2)", 5, counts.per_frame, || {
        black_box(renderer.render_into(&scenes[k % scenes.len()], &mut out).ok());
        k += 1;
    });
    Ok(section(
        "twin",
        "Digital twin: mechanics step and stereo render (silicone)",
        "The twin runs in camera-ingest and kinematics; its render competes with vision for the 2 cores.",
        "copy one stereo frame (baseline)",
        &[read, step, copy, render],
    ))
}
