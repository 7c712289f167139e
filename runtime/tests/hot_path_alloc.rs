//! The 1 kHz hot paths must not allocate (ARCHITECTURE.md, invariants): the estimator
//! (`push_*` + `tick`) with the shaper, and the display path (mapping, watchdog, frame building,
//! binary and serial encoding, deframing) that display-output runs every command. A counting
//! global allocator is only possible in its own test binary, hence this file; it counts only the
//! threads that ask, because the harness's own threads allocate when they like.

#![allow(clippy::unwrap_used, clippy::expect_used, reason = "an integration test: a failed unwrap is a failed test")]

use haptics_runtime::contract::{
    ForceCommand, GroundTruth, KinematicState, VisionEstimate, kinematic_flags, vision_flags,
};
use haptics_runtime::display::mapping::{Curve, Layout, Mapping, MappingParams, Modulation};
use haptics_runtime::display::watchdog::Watchdog;
use haptics_runtime::display::wire::{self, DisplayFrame, FRAME_BYTES, SERIAL_FRAME_BYTES, SerialDeframer};
use haptics_runtime::estimation::{Estimator, EstimatorParams, Shaper, ShapingParams};
use std::alloc::{GlobalAlloc, Layout as AllocLayout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

fn count() {
    // try_with: a thread being torn down has no locals left, and is not counted.
    let _ = COUNTING.try_with(|on| {
        if on.get() {
            let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
        }
    });
}

// SAFETY: delegates every call to `System`; the bookkeeping touches only const-initialised
// thread-locals, so it neither allocates nor unwinds.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: AllocLayout) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: AllocLayout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: AllocLayout, new_size: usize) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations on this thread while `f` runs; first checks that the counter sees one.
fn allocations_during(f: impl FnOnce()) -> u64 {
    COUNTING.with(|c| c.set(true));
    let probe = ALLOCATIONS.with(Cell::get);
    drop(std::hint::black_box(vec![0u8; 16]));
    assert!(ALLOCATIONS.with(Cell::get) > probe, "the counting allocator is not in use");
    let before = ALLOCATIONS.with(Cell::get);
    f();
    let n = ALLOCATIONS.with(Cell::get) - before;
    COUNTING.with(|c| c.set(false));
    n
}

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
    let n = allocations_during(|| {
        for i in 6000..16_000 {
            sink += step(&mut est, &mut shaper, i);
        }
    });
    assert!(sink.is_finite());
    assert_eq!(n, 0, "{n} allocations in 10 000 ticks");
    // The run was not trivial: the vision contact was used and the force was nonzero.
    assert!(est.output().vision_onset_ns > 0);
}

#[test]
fn display_hot_path_does_not_allocate() {
    let params = MappingParams {
        curve: Curve::Power,
        layout: Layout::Tactors,
        tactor_count: Some(16),
        modulation: Modulation::Both,
        min_level: 0.1,
        ..Default::default()
    };
    let mapping = Mapping::new(&params, "output[0].mapping").expect("valid");
    let mut watchdog = Watchdog::default();
    let mut deframer = SerialDeframer::new();
    let mut checksum = 0.0f64;

    let allocations = allocations_during(|| {
        for i in 0..5000u64 {
            let now_ns = i * 1_000_000;
            let phase = i as f64 * 0.01;
            let force_n = if i % 997 == 0 { [f64::NAN, 0.0, 0.0] } else { [3.0 * phase.cos(), 3.0 * phase.sin(), 1.0] };
            // Every 500 ticks upstream goes silent for 10 ms.
            if i % 500 >= 10 {
                watchdog.on_arrival(now_ns, i, now_ns);
            }
            let zero = watchdog.must_zero(now_ns);
            let command = ForceCommand { tick_seq: i, published_ns: now_ns, force_n, ..Default::default() };
            let mut frame = DisplayFrame::from_command(&command, &mapping.map(force_n), watchdog.fault_bits(), now_ns);
            if zero {
                frame.zero_outputs();
            }
            let mut datagram = [0u8; FRAME_BYTES];
            let n = wire::encode(&frame, &mut datagram);
            let decoded = wire::decode(&datagram[..n]).expect("own frame decodes");
            let mut serial = [0u8; SERIAL_FRAME_BYTES];
            let m = wire::encode_serial(&decoded, &mut serial);
            for &b in &serial[..m] {
                if let Some(Ok(f)) = deframer.push(b) {
                    checksum += f64::from(f.amplitude[0]);
                }
            }
        }
    });
    assert_eq!(allocations, 0, "the display hot path allocated {allocations} times");
    assert_eq!(deframer.frames_ok, 5000);
    assert!(checksum > 0.0);
    assert!(watchdog.counts().trips >= 9, "{:?}", watchdog.counts());
}
