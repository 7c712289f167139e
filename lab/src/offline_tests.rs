//! Estimator-level tests on a simulated palpation (analytic ground truth).

use crate::offline::{DemoSeries, FrameRecord};
use haptics_runtime::contract::{
    ContactCode, GroundTruth, KinematicState, VisionEstimate, fault_flags, kinematic_flags, vision_flags,
};
use haptics_runtime::estimation::methods::{Estimator, EstimatorParams, Method};
use haptics_runtime::estimation::stiffness::{OnlineStiffnessParams, apply_stiffness};
use haptics_runtime::validate::Problems;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

pub(crate) const MS: u64 = 1_000_000;
pub(crate) const FRAME_NS: u64 = 33_333_333;
pub(crate) const K_TRUE: [f64; 4] = [168.0, 182.0, 108.0, 332.0];
pub(crate) const ONSET_NS: u64 = 500 * MS;
pub(crate) const RELEASE_NS: u64 = 2500 * MS;

pub(crate) fn pos_at(t_ns: u64) -> [f64; 3] {
    let t = t_ns as f64 * 1e-9;
    let z = if t < 1.5 { 0.005 - 0.01 * t } else { -0.01 + 0.015 * (t - 1.5) };
    [0.004 * (std::f64::consts::TAU * 0.5 * t).sin(), 0.003 * (std::f64::consts::TAU * 0.7 * t).sin(), z]
}

/// Vision probability: linear in time, crossing the default vision onset threshold exactly at
/// the true onset and 0.5 exactly at the true release.
pub(crate) fn probability_at(t_ns: u64) -> f64 {
    let t = t_ns as f64 * 1e-9;
    let on = haptics_runtime::estimation::ContactParams::vision_default().on_threshold;
    (on + 3.0 * (t - 0.5)).min(0.5 + 3.0 * (2.5 - t)).clamp(0.0, 1.0)
}

pub(crate) fn sim_demo(seed: u64, psm_noise_n: f64) -> DemoSeries {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, psm_noise_n.max(1e-12)).unwrap();
    let p_on = pos_at(ONSET_NS);
    let mut d = DemoSeries::default();
    for i in 0..3000u64 {
        let t = (i + 1) * MS;
        let p = pos_at(t);
        let f = if (ONSET_NS..RELEASE_NS).contains(&t) {
            apply_stiffness(&K_TRUE, &[p[0] - p_on[0], p[1] - p_on[1], p[2] - p_on[2]])
        } else {
            [0.0; 3]
        };
        let f_psm = f.map(|f| 0.9 * f + 0.1 + noise.sample(&mut rng));
        d.sample_ns.push(t);
        d.tip_pos_m.push(p);
        d.desired_pos_m.push(std::array::from_fn(|a| p[a] + f_psm[a] / 400.0));
        d.f_psm_n.push(f_psm);
        d.sensor_force_n.push(f);
    }
    let mut j = 0;
    while j * FRAME_NS <= 3000 * MS {
        let t = j * FRAME_NS;
        let p = pos_at(t);
        d.frames.push(FrameRecord {
            capture_ns: t,
            contact_probability: Some(probability_at(t)),
            normalised_position: Some([p[0] / 0.008, p[1] / 0.006, p[2] / 0.015]),
            latency_ns: None,
        });
        j += 1;
    }
    d
}

pub(crate) fn kin(t_ns: u64, p: [f64; 3], p_des: [f64; 3], f_psm: [f64; 3]) -> KinematicState {
    KinematicState {
        seq: t_ns / MS,
        sample_ns: t_ns,
        tip_pos_m: p,
        desired_pos_m: p_des,
        f_psm_n: f_psm,
        flags: kinematic_flags::MEASURED_VALID | kinematic_flags::SETPOINT_VALID | kinematic_flags::EFFORT_VALID,
        ..Default::default()
    }
}

/// A vision estimate; a NaN `probability` is an invalid contact estimate (no `CONTACT_VALID`), as
/// vision-inference publishes a frame it cannot judge.
pub(crate) fn vision(seq: u64, capture_ns: u64, probability: f64, position: Option<[f64; 3]>) -> VisionEstimate {
    let mut v = VisionEstimate {
        frame_seq: seq,
        frame_capture_ns: capture_ns,
        contact_probability: if probability.is_nan() { 0.0 } else { probability as f32 },
        flags: if probability.is_nan() { 0 } else { vision_flags::CONTACT_VALID },
        ..Default::default()
    };
    if let Some(p) = position {
        v.normalised_position = p.map(|x| x as f32);
        v.flags |= vision_flags::POSITION_VALID;
    }
    v
}

/// Runs the demo through the estimator with a vision latency; `frame_override` may alter a
/// frame's probability; stops delivering vision after `vision_until_ns`.
fn run(
    params: &EstimatorParams,
    demo: &DemoSeries,
    latency_ns: u64,
    frame_override: impl Fn(usize, f64) -> f64,
    vision_until_ns: u64,
    mut each_tick: impl FnMut(&haptics_runtime::estimation::TickOutput),
) -> Estimator {
    let mut est = Estimator::new(params).unwrap();
    let mut next_frame = 0;
    for i in 0..demo.sample_ns.len() {
        let t = demo.sample_ns[i];
        est.push_kinematics(&kin(t, demo.tip_pos_m[i], demo.desired_pos_m[i], demo.f_psm_n[i]));
        est.push_ground_truth(&GroundTruth {
            sample_ns: t,
            sensor_force_n: demo.sensor_force_n[i],
            ..Default::default()
        });
        while next_frame < demo.frames.len() && demo.frames[next_frame].capture_ns + latency_ns <= t {
            let f = &demo.frames[next_frame];
            if f.capture_ns + latency_ns <= vision_until_ns {
                let p = frame_override(next_frame, f.contact_probability.unwrap_or(0.0));
                est.push_vision(&vision(next_frame as u64, f.capture_ns, p, f.normalised_position));
            }
            next_frame += 1;
        }
        each_tick(est.tick(t));
    }
    est
}

fn fixed_k() -> EstimatorParams {
    EstimatorParams { stiffness: OnlineStiffnessParams { adapt: false, ..Default::default() }, ..Default::default() }
}

#[test]
fn onset_dated_at_crossing_under_vision_delay() {
    let demo = sim_demo(1, 0.0);
    let mut onsets = vec![];
    let mut worst = 0.0f64;
    let est = run(
        &fixed_k(),
        &demo,
        70 * MS,
        |_, p| p,
        u64::MAX,
        |o| {
            if o.vision_contact == ContactCode::InContact {
                if !onsets.contains(&o.vision_onset_ns) {
                    onsets.push(o.vision_onset_ns);
                }
                // p_τ read at the onset: the displacement matches the true one.
                let truth = pos_at(o.now_ns)[2] - pos_at(ONSET_NS)[2];
                worst = worst.max((o.displacement_m[2] - truth).abs());
            }
        },
    );
    // One contact, dated at the true onset to the kinematic sample despite 70 ms latency.
    assert_eq!(onsets.len(), 1, "{onsets:?}");
    assert!(onsets[0].abs_diff(ONSET_NS) <= MS, "onset {} ns", onsets[0]);
    assert!(worst < 2e-5, "displacement error {worst} m");
    assert!(est.counters().kinematics_rejected == 0);
}

#[test]
fn a_late_vision_onset_is_re_dated_from_the_robot_state() {
    // Vision misses the first three frames of the contact (probability 0) and is 60 ms late:
    // the frames date the onset ~100 ms late, the F_PSM change point within a few ms.
    let demo = sim_demo(2, 0.02);
    let first_in = demo.frames.iter().position(|f| f.capture_ns >= ONSET_NS).unwrap();
    let mut onset = None;
    run(
        &EstimatorParams::default(),
        &demo,
        60 * MS,
        |i, p| if (first_in..first_in + 3).contains(&i) { 0.0 } else { p },
        u64::MAX,
        |o| {
            if o.vision_contact == ContactCode::InContact && onset.is_none() {
                onset = Some((o.vision_onset_ns, o.vision_frame_onset_ns));
            }
        },
    );
    let (redated, frame_dated) = onset.unwrap();
    assert!(frame_dated >= ONSET_NS + 60 * MS, "frame-dated onset {} ms", frame_dated / MS);
    assert!(redated.abs_diff(ONSET_NS) <= 5 * MS, "re-dated onset {} ms (truth {})", redated / MS, ONSET_NS / MS);
}

#[test]
fn an_early_vision_onset_waits_for_the_effort_and_starts_at_its_change_point() {
    // Vision calls contact 300 ms before the tool touches (a tool hovering just above the
    // tissue looks in contact): no force until F_PSM rises, and the contact is dated from F_PSM.
    let demo = sim_demo(4, 0.02);
    let early = ONSET_NS - 300 * MS;
    let frame_in = |i: usize| demo.frames[i].capture_ns >= early && demo.frames[i].capture_ns < ONSET_NS;
    let (mut onset, mut force_before_touch) = (None, 0.0f64);
    run(
        &EstimatorParams::default(),
        &demo,
        40 * MS,
        |i, p| if frame_in(i) { 1.0 } else { p },
        u64::MAX,
        |o| {
            if o.now_ns < ONSET_NS {
                let f = o.force_of(Method::CvKpsm);
                force_before_touch = force_before_touch.max((f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt());
            }
            if o.vision_contact == ContactCode::InContact && onset.is_none() {
                onset = Some((o.vision_onset_ns, o.now_ns));
            }
        },
    );
    let (onset_ns, confirmed_at_ns) = onset.expect("the contact was never confirmed");
    assert_eq!(force_before_touch, 0.0, "force commanded while the tool only looked in contact");
    assert!(onset_ns.abs_diff(ONSET_NS) <= 5 * MS, "onset {} ms (truth {})", onset_ns / MS, ONSET_NS / MS);
    assert!(
        confirmed_at_ns < ONSET_NS + 150 * MS,
        "confirmed {} ms after the touch",
        (confirmed_at_ns - ONSET_NS) / MS
    );
}

#[test]
fn a_loaded_contact_is_held_over_invalid_frames_and_an_unloaded_one_is_released() {
    // 600 ms of frames the classifier cannot judge, in the middle of the press (longer than
    // vision_stale_ms, shorter than hold_invalid_ms).
    let (from, to) = (1200 * MS, 1800 * MS);
    let observe = |demo: &DemoSeries| {
        let invalid = |i: usize| (from..to).contains(&demo.frames[i].capture_ns);
        let (mut held, mut stale, mut onsets, mut was_in, mut force_in_gap) = (0, 0, 0, false, 0.0f64);
        run(
            &EstimatorParams::default(),
            demo,
            40 * MS,
            |i, p| if invalid(i) { f64::NAN } else { p },
            u64::MAX,
            |o| {
                held += usize::from(o.faults & fault_flags::CONTACT_HELD != 0);
                stale += usize::from(o.faults & fault_flags::VISION_STALE != 0);
                let now_in = o.vision_contact == ContactCode::InContact;
                onsets += usize::from(now_in && !was_in);
                was_in = now_in;
                if (from + 300 * MS..to).contains(&o.now_ns) {
                    let f = o.force_of(Method::CvKpsm);
                    force_in_gap = force_in_gap.max((f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt());
                }
            },
        );
        (held, stale, onsets, force_in_gap)
    };
    // The effort shows the load: held, no stale fault, one contact, force throughout.
    let (held, stale, onsets, force) = observe(&sim_demo(5, 0.02));
    assert!(held > 300 && stale == 0, "held {held} ticks, stale {stale}");
    assert_eq!(onsets, 1, "the contact was released and began again");
    assert!(force > 0.2, "force in the gap {force} N");
    // The effort shows no load (F_PSM flat after the onset): released as stale, as before.
    let mut flat = sim_demo(5, 0.02);
    for (i, f) in flat.f_psm_n.iter_mut().enumerate() {
        if flat.sample_ns[i] >= from - 100 * MS {
            *f = [0.0; 3];
        }
    }
    let (held, stale, _, _) = observe(&flat);
    assert!(held == 0 && stale > 0, "held {held} ticks, stale {stale}");
}

/// [`run`] at 40 ms vision latency, with every frame from the true release on saying contact
/// (p = 1: the tissue still looks touched).
fn run_seeing_contact_after_release(
    params: &EstimatorParams,
    demo: &DemoSeries,
    each_tick: impl FnMut(&haptics_runtime::estimation::TickOutput),
) -> Estimator {
    run(
        params,
        demo,
        40 * MS,
        |i, p| if demo.frames[i].capture_ns >= RELEASE_NS { 1.0 } else { p },
        u64::MAX,
        each_tick,
    )
}

#[test]
fn a_contact_whose_effort_has_unloaded_is_released_though_vision_still_says_contact() {
    // Vision keeps saying contact for the last 500 ms, after the true release (the tissue still
    // looks touched): once F_PSM has been back at its onset level for release_unloaded_ms, no
    // force; with the rule off, the stiffness model keeps commanding force.
    let demo = sim_demo(6, 0.02);
    let observe = |params: &EstimatorParams| {
        let (mut force_late, mut contacts, mut was_in) = (0.0f64, 0, false);
        run_seeing_contact_after_release(params, &demo, |o| {
            let now_in = o.vision_contact == ContactCode::InContact;
            contacts += usize::from(now_in && !was_in && o.now_ns < RELEASE_NS);
            was_in = now_in;
            if o.now_ns >= RELEASE_NS + 400 * MS {
                let f = o.force_of(Method::CvKpsm);
                force_late = force_late.max((f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt());
            }
        });
        (force_late, contacts)
    };
    let (force, contacts) = observe(&EstimatorParams::default());
    assert_eq!(contacts, 1, "the press itself was released and taken again");
    assert_eq!(force, 0.0, "force {force} N 400 ms after the effort unloaded");
    let mut off = EstimatorParams::default();
    off.onset.release_unloaded_ms = 0.0;
    // The per-axis force guard would cut most of it too; off here, to see this rule alone.
    off.force_guard.axis_margin_n = 100.0;
    let (force, _) = observe(&off);
    assert!(force > 0.5, "without the rule the model keeps {force} N");
}

#[test]
fn a_tool_that_lifted_off_while_vision_still_says_contact_commands_no_pull_the_robot_does_not_feel() {
    // After the true release the tool keeps rising (5 to 12 mm above the onset point) and the
    // classifier keeps saying contact: the Z tension stiffness would pull with several newtons
    // while F_PSM is back at its onset level. The per-axis guard holds every axis within
    // axis_margin_n of F_PSM's rise; with it widened away, the model pulls.
    let demo = sim_demo(7, 0.02);
    let observe = |params: &EstimatorParams| {
        let mut late = [0.0f64; 3];
        run_seeing_contact_after_release(params, &demo, |o| {
            if o.now_ns >= RELEASE_NS + 50 * MS {
                let f = o.force_of(Method::CvKpsm);
                for (m, x) in late.iter_mut().zip(f) {
                    *m = m.max(x.abs());
                }
            }
        });
        late
    };
    let mut params = EstimatorParams::default();
    params.onset.release_unloaded_ms = 0.0;
    let margin = params.force_guard.axis_margin_n;
    let late = observe(&params);
    // F_PSM's noise (0.02 N per sample, against the onset's) moves the bound by up to ~0.3 N.
    assert!(late.iter().all(|&x| x <= margin + 0.3), "after lift-off {late:?} N (margin {margin} N)");
    params.force_guard.axis_margin_n = 100.0;
    let late = observe(&params);
    assert!(late[2] > 1.0, "without the per-axis guard the model pulls only {late:?} N");
}

#[test]
fn a_stiffness_model_the_robot_effort_does_not_support_is_bounded_and_flagged() {
    // Plastic tissue: the tool moves in contact but F_PSM does not rise (nearly no force). The
    // prior stiffness would command k·s of several newtons.
    let mut demo = sim_demo(3, 0.0);
    for f in &mut demo.f_psm_n {
        *f = [0.1, -0.05, 0.1];
    }
    let peak_and_flag = |params: &EstimatorParams| {
        let (mut peak, mut flagged, mut confirmed) = (0.0f64, false, false);
        run(
            params,
            &demo,
            40 * MS,
            |_, p| p,
            u64::MAX,
            |o| {
                let f = o.force_of(Method::CvKpsm);
                let magnitude = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
                peak = peak.max(magnitude);
                let flag = o.faults & fault_flags::STIFFNESS_FALLBACK != 0;
                // The flag describes the force commanded now: none between contacts.
                assert!(!flag || magnitude > 0.0, "STIFFNESS_FALLBACK on a zero force at {} ns", o.now_ns);
                flagged |= flag;
                confirmed |= o.vision_contact == ContactCode::InContact;
            },
        );
        (peak, flagged, confirmed)
    };
    // Taking vision's word for the contact: the force guard bounds the model and flags it.
    let mut params = EstimatorParams::default();
    params.onset.confirm_from_effort = false;
    let bound_n = params.force_guard.margin_n;
    let (peak, flagged, _) = peak_and_flag(&params);
    assert!(flagged, "no STIFFNESS_FALLBACK");
    assert!(peak <= bound_n + 1e-9, "C_V-K_PSM peak {peak} N > {bound_n} N");
    // The default waits for the effort to confirm the contact: it never does, so no force.
    let (peak, _, confirmed) = peak_and_flag(&EstimatorParams::default());
    assert!(!confirmed && peak == 0.0, "unconfirmed contact commanded {peak} N");
}

#[test]
fn onset_without_interpolation_is_the_capture_time_not_arrival() {
    let mut params = fixed_k();
    params.vision_contact.interpolate_onset = false;
    params.onset.refine_from_kinematics = false;
    let demo = sim_demo(1, 0.0);
    let first_frame_in = demo
        .frames
        .iter()
        .find(|f| f.contact_probability.is_some_and(|p| p > params.vision_contact.on_threshold))
        .unwrap()
        .capture_ns;
    let mut onset = None;
    run(
        &params,
        &demo,
        70 * MS,
        |_, p| p,
        u64::MAX,
        |o| {
            if o.vision_contact == ContactCode::InContact && onset.is_none() {
                onset = Some((o.vision_onset_ns, o.now_ns));
            }
        },
    );
    let (onset_ns, seen_ns) = onset.unwrap();
    assert_eq!(onset_ns, first_frame_in);
    assert!(seen_ns >= first_frame_in + 70 * MS);
}

#[test]
fn one_frame_dropout_causes_no_force_jump() {
    let demo = sim_demo(2, 0.0);
    let drop = demo.frames.iter().position(|f| f.capture_ns > 1000 * MS).unwrap();
    let mut prev: Option<[f64; 3]> = None;
    let mut worst_step = 0.0f64;
    let mut dropped_contact = false;
    run(
        &fixed_k(),
        &demo,
        50 * MS,
        |i, p| if i == drop { 0.05 } else { p },
        u64::MAX,
        |o| {
            if (700 * MS..2300 * MS).contains(&o.now_ns) {
                dropped_contact |= o.vision_contact != ContactCode::InContact;
                let f = o.force_of(Method::CvKpsm);
                if let Some(p) = prev {
                    worst_step = worst_step.max((f[2] - p[2]).abs());
                }
                prev = Some(f);
            }
        },
    );
    assert!(!dropped_contact);
    // Smooth motion: per-tick change bounded by k_z- · |v_z| · 1 ms (332 · 0.015 · 1e-3 ≈ 5 mN).
    assert!(worst_step < 6e-3, "largest per-tick step {worst_step} N");
}

#[test]
fn stale_vision_flags_fault_and_fades_contact_force() {
    let demo = sim_demo(3, 0.0);
    let stop_ns = 1200 * MS;
    let mut at_stop = 0.0;
    let mut forces = vec![];
    run(
        &fixed_k(),
        &demo,
        40 * MS,
        |_, p| p,
        stop_ns,
        |o| {
            if o.now_ns == stop_ns {
                at_stop = o.force_of(Method::CvKpsm)[2];
            }
            if o.now_ns > stop_ns {
                forces.push((o.now_ns, o.force_of(Method::CvKpsm)[2], o.faults, o.vision_contact));
            }
        },
    );
    assert!(at_stop.abs() > 0.5);
    // Last frame captured at ≤ 1160 ms; stale after 250 ms; then a 100 ms ramp.
    let first_stale = forces.iter().find(|f| f.2 & fault_flags::VISION_STALE != 0).unwrap();
    assert!(first_stale.0 > stop_ns + 150 * MS && first_stale.0 < stop_ns + 260 * MS, "{}", first_stale.0);
    let ramp: Vec<_> = forces.iter().filter(|f| f.0 >= first_stale.0).collect();
    assert_eq!(ramp[0].3, ContactCode::Releasing);
    assert!(ramp.windows(2).take(100).all(|w| w[1].1.abs() <= w[0].1.abs() + 1e-9), "fades monotonically");
    assert!(ramp.iter().find(|f| f.0 == first_stale.0 + 100 * MS).unwrap().1 == 0.0);
    assert!(ramp.iter().skip(101).all(|f| f.1 == 0.0 && f.3 == ContactCode::Free));
    // F_PSM does not depend on vision: its relevant faults stay clear.
    assert_eq!(Method::FPsm.fault_mask() & fault_flags::VISION_STALE, 0);
}

#[test]
fn stale_kinematics_and_no_input_faults() {
    let mut est = Estimator::new(&EstimatorParams::default()).unwrap();
    let o = est.tick(0);
    assert_eq!(o.faults & fault_flags::NO_VISION_YET, fault_flags::NO_VISION_YET);
    assert_eq!(o.faults & fault_flags::NO_KINEMATICS_YET, fault_flags::NO_KINEMATICS_YET);
    est.push_kinematics(&kin(MS, [0.0; 3], [0.0; 3], [1.0, 0.0, 0.0]));
    assert_eq!(est.tick(5 * MS).faults & fault_flags::KINEMATICS_STALE, 0);
    // A gap beyond kinematics_stale_ms (5) is bridged for kinematics_bridge_ms (50), then stale.
    let o = est.tick(7 * MS);
    assert_eq!(
        o.faults & (fault_flags::KINEMATICS_STALE | fault_flags::KINEMATICS_BRIDGED),
        fault_flags::KINEMATICS_BRIDGED
    );
    assert_eq!(est.tick(55 * MS).faults & fault_flags::KINEMATICS_STALE, 0);
    assert_eq!(est.tick(57 * MS).faults & fault_flags::KINEMATICS_STALE, fault_flags::KINEMATICS_STALE);
    est.push_kinematics(&kin(58 * MS, [f64::NAN; 3], [0.0; 3], [0.0; 3]));
    let o = est.tick(58 * MS);
    assert_eq!(o.faults & fault_flags::NON_FINITE_INPUT, fault_flags::NON_FINITE_INPUT);
    assert_eq!(est.counters().kinematics_rejected, 1);
}

#[test]
fn a_robot_state_without_effort_faults_the_methods_that_need_it() {
    let mut est = Estimator::new(&EstimatorParams { method: Method::FPsm, ..Default::default() }).unwrap();
    est.push_kinematics(&kin(MS, [0.0; 3], [0.0; 3], [1.0, 0.0, 0.0]));
    assert_eq!(est.tick(MS).all_faults & fault_flags::EFFORT_MISSING, 0);
    let mut no_effort = kin(2 * MS, [0.0; 3], [0.0; 3], [0.0; 3]);
    no_effort.flags &= !kinematic_flags::EFFORT_VALID;
    est.push_kinematics(&no_effort);
    let o = est.tick(2 * MS);
    assert_ne!(o.faults & fault_flags::EFFORT_MISSING, 0, "F_PSM without effort is a fault, not a silent zero");
    for m in [Method::FPsm, Method::CvKpsm, Method::PosDiff, Method::FullVision] {
        assert_ne!(m.fault_mask() & fault_flags::EFFORT_MISSING, 0, "{m}");
    }
    for m in [Method::CfsKfs, Method::CvKfs] {
        assert_eq!(m.fault_mask() & fault_flags::EFFORT_MISSING, 0, "{m} needs no effort");
    }
}

#[test]
fn live_k_psm_converges_and_separates_z_directions() {
    let demo = sim_demo(4, 0.05);
    let est = run(&EstimatorParams::default(), &demo, 60 * MS, |_, p| p, u64::MAX, |_| {});
    let o = est.output();
    let k_fs = o.stiffness_of(Method::CfsKfs);
    // Z- learned from the indentation, Z+ from the pull-up; each near its own true value.
    assert!((k_fs[3] - K_TRUE[3]).abs() < 0.05 * K_TRUE[3], "z- {}", k_fs[3]);
    assert!((k_fs[2] - K_TRUE[2]).abs() < 0.10 * K_TRUE[2], "z+ {}", k_fs[2]);
    // K_PSM sees F_PSM = 0.9·F + bias + noise: slope ≈ 0.9 k.
    let k_psm = o.stiffness_of(Method::CvKpsm);
    assert!((k_psm[3] - 0.9 * K_TRUE[3]).abs() < 0.08 * K_TRUE[3], "z- {}", k_psm[3]);
}

#[test]
fn method_names_ids_and_params() {
    for m in Method::ALL {
        assert_eq!(Method::from_id(m.id()), Some(m));
        assert_eq!(m.name().parse::<Method>().unwrap(), m);
    }
    assert!("C_V-KPSM".parse::<Method>().is_err());
    let p: EstimatorParams = toml::from_str(
        "method = \"PosDiff\"\n[vision_contact]\non_threshold = 0.7\n[stiffness]\nprior_k_n_per_m = [126.0, 131.0, 96.0, 245.0]\n",
    )
    .unwrap();
    assert_eq!(p.method, Method::PosDiff);
    assert_eq!(p.vision_contact.on_threshold, 0.7);
    assert_eq!(p.stiffness.prior_k(), [126.0, 131.0, 96.0, 245.0]);
    assert!(toml::from_str::<EstimatorParams>("methd = \"PosDiff\"").is_err());

    let mut problems = Problems::new();
    EstimatorParams::default().validate("force", &mut problems);
    assert!(problems.is_empty(), "{:?}", problems.0);
    let mut bad = EstimatorParams::default();
    bad.vision_contact.off_threshold = 0.9;
    bad.vision_stale_ms = f64::NAN;
    bad.stiffness.forgetting_factor = 1.5;
    bad.history_capacity = 10;
    let mut problems = Problems::new();
    bad.validate("force", &mut problems);
    let keys: Vec<_> = problems.0.iter().map(|p| p.key.as_str()).collect();
    assert_eq!(
        keys,
        [
            "force.history_capacity",
            "force.vision_contact.off_threshold",
            "force.vision_stale_ms",
            "force.stiffness.forgetting_factor"
        ]
    );
    assert!(Estimator::new(&bad).is_err());
}

#[test]
fn the_scenario_tissue_is_the_prior_unless_the_config_sets_one() {
    use crate::twin::{apply_tissue_prior, scenario::Scenario};
    let realistic = Scenario::suite("realistic").unwrap();
    let mut p = EstimatorParams::default();
    assert_eq!(apply_tissue_prior(&mut p, &realistic), None);
    assert_eq!(p.stiffness.prior_k(), [126.0, 131.0, 96.0, 245.0]);
    // An explicit prior wins; one outside the scenario's tissue is reported.
    let mut p = EstimatorParams::default();
    p.stiffness.prior_k_n_per_m = Some([1000.0, 131.0, 96.0, 245.0]);
    let note = apply_tissue_prior(&mut p, &realistic).unwrap();
    assert!(note.contains("prior_k_n_per_m") && note.contains("x 1000"), "{note}");
    assert_eq!(p.stiffness.prior_k()[0], 1000.0);
}
