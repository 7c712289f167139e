//! The estimator's hot path (`push_*` + `tick`) and the shaper must not allocate (ARCHITECTURE.md, invariants).
//! A counting global allocator is only possible in its own test binary, hence this file.

use haptics_runtime::contract::{GroundTruth, KinematicState, VisionEstimate, kinematic_flags, vision_flags};
use haptics_runtime::estimation::{Estimator, EstimatorParams, Shaper, ShapingParams};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

// SAFETY: delegates every call to `System`; the counter neither allocates nor unwinds.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

const MS: u64 = 1_000_000;

/// One simulated millisecond: palpation kinematics, sensor force, a frame every 33 ms (50 ms late)
/// whose contact flickers now and then, so onsets, dropouts and releases all happen.
fn step(est: &mut Estimator, shaper: &mut Shaper, i: u64) -> f64 {
    let t = (i + 1) * MS;
    let phase = (i % 3000) as f64 / 3000.0 * std::f64::consts::TAU;
    let z = 0.008 * phase.sin();
    let p = [0.003 * phase.cos(), 0.002 * (2.0 * phase).sin(), z];
    let contact = z < 0.0;
    let f = if contact { [0.2, -0.1, 300.0 * z] } else { [0.0; 3] };
    est.push_kinematics(&KinematicState {
        seq: i,
        sample_ns: t,
        tip_pos_m: p,
        desired_pos_m: [p[0], p[1], p[2] + f[2] / 500.0],
        f_psm_n: [f[0] + 0.05, f[1], f[2] * 0.9],
        flags: kinematic_flags::MEASURED_VALID | kinematic_flags::SETPOINT_VALID | kinematic_flags::EFFORT_VALID,
        ..Default::default()
    });
    est.push_ground_truth(&GroundTruth { seq: i, sample_ns: t, sensor_force_n: f, ..Default::default() });
    if i.is_multiple_of(33) && t > 50 * MS {
        let flicker = i.is_multiple_of(1000);
        est.push_vision(&VisionEstimate {
            frame_seq: i / 33,
            frame_capture_ns: t - 50 * MS,
            contact_probability: if contact ^ flicker { 0.95 } else { 0.05 },
            flags: vision_flags::CONTACT_VALID | vision_flags::POSITION_VALID,
            normalised_position: [p[0] as f32 * 100.0, p[1] as f32 * 100.0, p[2] as f32 * 60.0],
            ..Default::default()
        });
    }
    let out = est.tick(t);
    let faults = out.faults;
    let raw = out.force_n;
    shaper.shape(t, &raw, faults).force_n[2]
}

#[test]
fn tick_and_shape_do_not_allocate() {
    let mut est = Estimator::new(&EstimatorParams::default()).unwrap();
    let mut shaper = Shaper::new(&ShapingParams::default()).unwrap();
    // Warm-up: fill the history ring past its capacity and exercise every state once.
    let mut sink = 0.0;
    for i in 0..6000 {
        sink += step(&mut est, &mut shaper, i);
    }
    // The counter itself works.
    let probe = ALLOCATIONS.load(Ordering::SeqCst);
    drop(std::hint::black_box(Box::new(1u64)));
    assert!(ALLOCATIONS.load(Ordering::SeqCst) > probe);
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for i in 6000..16_000 {
        sink += step(&mut est, &mut shaper, i);
    }
    let after = ALLOCATIONS.load(Ordering::SeqCst);
    assert!(sink.is_finite());
    assert_eq!(after - before, 0, "{} allocations in 10 000 ticks", after - before);
    // The run was not trivial: the vision contact was used and the force was nonzero.
    assert!(est.output().vision_onset_ns > 0);
}
