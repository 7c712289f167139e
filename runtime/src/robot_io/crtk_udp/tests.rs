use super::*;
use crate::kinematics::psm::{Arm, Tool, WrenchFrame};
use crate::robot_io::JOINT_LIMIT_MARGIN;
use nalgebra::Vector3;
use std::time::{Duration, Instant};

const MS: u64 = 1_000_000;

/// The upstream-shaped fixtures (tests/fixtures/README.md): one datagram per line, newline kept.
pub(crate) const FIXTURES: [(&str, &str); 4] = [
    (
        "streamer-1.0.0_dvrk-1.7_cisst.jsonl",
        include_str!("../../../../tests/fixtures/sawsocketstreamer/streamer-1.0.0_dvrk-1.7_cisst.jsonl"),
    ),
    (
        "streamer-1.0.0_dvrk-1.7_cisst_more-reads.jsonl",
        include_str!("../../../../tests/fixtures/sawsocketstreamer/streamer-1.0.0_dvrk-1.7_cisst_more-reads.jsonl"),
    ),
    (
        "streamer-1.1.0_dvrk-2.0_crtk.jsonl",
        include_str!("../../../../tests/fixtures/sawsocketstreamer/streamer-1.1.0_dvrk-2.0_crtk.jsonl"),
    ),
    (
        "streamer-1.2.0_dvrk-2.1_crtk.jsonl",
        include_str!("../../../../tests/fixtures/sawsocketstreamer/streamer-1.2.0_dvrk-2.1_crtk.jsonl"),
    ),
];

/// The datagrams of a fixture, each with its trailing newline.
pub(crate) fn datagrams(text: &str) -> Vec<&str> {
    text.split_inclusive('\n').collect()
}

fn js(topic: &str, position: &[f64], effort: &[f64], t: f64) -> String {
    format!(
        r#"{{"{topic}":{{"AutomaticTimestamp":false,"Effort":{effort:?},"Name":["outer_yaw","outer_pitch","outer_insertion","outer_roll","outer_wrist_pitch","outer_wrist_yaw"],"Position":{position:?},"Timestamp":{t:?},"Valid":true,"Velocity":[0,0,0,0,0,0]}}}}"#
    )
}

fn cp(topic: &str, pos: [f64; 3], t: f64) -> String {
    format!(
        r#"{{"{topic}":{{"AutomaticTimestamp":false,"MovingFrame":"PSM1","Position":{{"Rotation":[[1,0,0],[0,1,0],[0,0,1]],"Translation":{pos:?}}},"ReferenceFrame":"PSM1_base","Timestamp":{t:?},"Valid":true}}}}"#
    )
}

fn fixed(ms: f64) -> StreamerState {
    StreamerState::new(StaleRule::After { ns: (ms * 1e6) as u64 })
}

#[test]
fn each_bad_datagram_gets_its_own_error_and_counter() {
    let mut s = fixed(50.0);
    let q = [0.1, 0.0, 0.12, 0.0, 0.0, 0.0];
    let ok = s.apply(js("measured_js", &q, &[0.0; 6], 1.0).as_bytes(), 1).into_result().expect("good");
    assert!(ok.updated(Topic::MeasuredJs));
    type Case = (String, fn(&DatagramError) -> bool);
    let cases: Vec<Case> = vec![
        ("{\"measured_js\":{\"Position\":[1,2".into(), |e| *e == DatagramError::Truncated),
        ("not json".into(), |e| matches!(e, DatagramError::Malformed { .. })),
        ("[1,2]".into(), |e| matches!(e, DatagramError::Malformed { .. })),
        (js("measured_js", &[0.0; 5], &[0.0; 6], 2.0), |e| {
            *e == DatagramError::WrongJointCount { field: "measured_js.Position".into(), expected: 6, got: 5 }
        }),
        (js("measured_js", &q, &[0.0; 6], 2.0).replace("\"Effort\":[0.0,", "\"Effort\":[null,"), |e| {
            *e == DatagramError::NonFinite { field: "measured_js.Effort".into() }
        }),
        (js("measured_js", &q, &[0.0; 6], 1.0), |e| {
            matches!(e, DatagramError::OutOfOrder { topic: "measured_js", .. })
        }),
        (js("measured_js", &q, &[0.0; 6], 0.5), |e| {
            matches!(e, DatagramError::OutOfOrder { topic: "measured_js", .. })
        }),
        (js("measured_js", &q, &[0.0; 6], 3.0).replace("\"Valid\":true", "\"Valid\":false"), |e| {
            *e == DatagramError::Invalid { topic: "measured_js" }
        }),
        (js("measured_jp", &q, &[0.0; 6], 3.0), |e| *e == DatagramError::UnknownTopic { name: "measured_jp".into() }),
        (js("measured_js", &q, &[0.0; 6], 3.0).replace("\"Timestamp\":3.0,", ""), |e| {
            *e == DatagramError::MissingField { topic: "measured_js", field: "Timestamp" }
        }),
        (js("measured_js", &q, &[0.0; 6], 1e300), |e| {
            matches!(e, DatagramError::TimestampJump { topic: "measured_js", .. })
        }),
    ];
    for (datagram, expected) in &cases {
        let err = s.apply(datagram.as_bytes(), 2).into_result().expect_err(datagram);
        assert!(expected(&err), "{datagram} gave {err:?}");
    }
    // None of them changed the last good state.
    assert_eq!(s.measured_js.newest.map(|m| (m.timestamp_s, m.recv_ns)), Some((1.0, 1)));
    let c = s.counters();
    assert_eq!((c.applied, c.truncated, c.malformed, c.wrong_joint_count), (1, 1, 2, 1));
    assert_eq!((c.non_finite, c.out_of_order, c.invalid, c.unknown_topic), (1, 2, 1, 1));
    assert_eq!((c.missing_field, c.timestamp_jump, c.resyncs), (1, 1, 0));
    assert_eq!(c.messages(), 1 + cases.len() as u64);
    assert_eq!(c.datagrams, 1 + cases.len() as u64);
    assert!(c.summary().contains("rejected=11 (malformed=2 truncated=1"), "{}", c.summary());
    let ignored = s.apply(br#"{"operating_state":{"State":"ENABLED"}}"#, 3);
    assert_eq!((ignored.ignored, ignored.rejected), (1, 0));
}

#[test]
fn cisst_and_ros_names_poses_and_staleness() {
    let mut s = fixed(10.0);
    assert!(s.is_stale(Topic::MeasuredJs, 0));
    s.apply(js("GetStateJoint", &[0.0; 6], &[], 5.0).as_bytes(), 100 * MS).into_result().unwrap();
    s.apply(cp("position_cartesian_desired", [0.01, 0.02, -0.1], 5.0).as_bytes(), 100 * MS).into_result().unwrap();
    assert_eq!(s.measured_js.newest.and_then(|m| m.effort), None);
    assert_eq!(s.setpoint_cp.map(|p| p.pos_m), Some([0.01, 0.02, -0.1]));
    assert!(!s.is_stale(Topic::MeasuredJs, 110 * MS));
    assert!(s.is_stale(Topic::MeasuredJs, 111 * MS));
    for (key, topic) in [
        ("GetStateJointDesired", Topic::SetpointJs),
        ("GetStateJaw", Topic::JawMeasuredJs),
        ("GetStateJawDesired", Topic::JawSetpointJs),
        ("GetPositionCartesian", Topic::MeasuredCp),
        ("GetPositionCartesianDesired", Topic::SetpointCp),
        ("state_joint_current", Topic::MeasuredJs),
        ("jaw/setpoint_js", Topic::JawSetpointJs),
    ] {
        assert_eq!(Topic::from_key(key), Some(topic), "{key}");
    }
    for key in ["GetVelocityCartesian", "GetWrenchBody", "GetJacobianBody", "body/measured_cf", "measured_cv"] {
        assert_eq!(Topic::from_key(key), None);
        let a = s.apply(format!("{{\"{key}\":null}}").as_bytes(), 100 * MS);
        assert_eq!((a.ignored, a.rejected), (1, 0), "{key}");
    }

    // No setpoint_js: p_des falls back to setpoint_cp; no efforts: no F_PSM.
    let psm = Psm::new(Arm::Psm, Tool::LargeNeedleDriver);
    let mut out = KinematicState::default();
    assert_eq!(s.fill_kinematic_state(&psm, 105 * MS, &mut out), Filled::Fresh);
    assert!(out.has(kinematic_flags::MEASURED_VALID | kinematic_flags::SETPOINT_VALID));
    assert!(!out.has(kinematic_flags::EFFORT_VALID) && !out.has(kinematic_flags::STALE));
    assert_eq!(out.desired_pos_m, [0.01, 0.02, -0.1]);
    assert_eq!(s.fill_kinematic_state(&psm, 200 * MS, &mut out), Filled::Stale);
    assert!(out.has(kinematic_flags::STALE) && !out.has(kinematic_flags::SETPOINT_VALID));
    assert_eq!(out.sample_ns, 200 * MS);
    assert_eq!(fixed(1.0).fill_kinematic_state(&psm, 0, &mut out), Filled::Nothing);
}

/// The fixture motion (tests/fixtures/sawsocketstreamer/make_fixtures.py `motion`).
fn fixture_motion(t_s: f64) -> ([f64; 6], [f64; 6]) {
    let s = t_s - 19.699094909;
    let press = (std::f64::consts::PI * s).sin().max(0.0);
    let q = [0.1 + 0.05 * (std::f64::consts::PI * s).sin(), -0.15, 0.12 + 0.004 * press, 0.2, -0.1, 0.15];
    (q, [0.01, -0.02, 0.8 * press, 0.001, 0.002, -0.001])
}

#[test]
fn every_upstream_streamer_layout_is_read() {
    // (file, messages applied, ignored, rejected as invalid, datagrams)
    let expected = [(12, 0, 0, 6), (24, 12, 0, 6), (11, 0, 1, 6), (24, 1, 0, 25)];
    // With the default arm's joint limits, as the kinematics service reads them.
    let limits = Psm::new(Arm::Psm, Tool::LargeNeedleDriver).joint_limits();
    for ((name, text), (applied, ignored, invalid, count)) in FIXTURES.iter().zip(expected) {
        let mut s = StreamerState::new(StaleRule::MeasuredPeriods).with_joint_limits(limits);
        let mut t = 0;
        for d in datagrams(text) {
            assert!(d.ends_with('\n') && !d.contains(": ") && !d.contains(", "), "{name}: not FastWriter bytes");
            t += 10 * MS;
            s.apply(d.as_bytes(), t);
        }
        let c = *s.counters();
        assert_eq!((c.applied, c.ignored, c.invalid, c.datagrams), (applied, ignored, invalid, count), "{name}: {c:?}");
        assert_eq!(c.rejected(), invalid, "{name}: {}", c.summary());
        let m = s.measured_js.newest.expect("measured_js");
        let (q, effort) = fixture_motion(m.timestamp_s);
        for (a, b) in m.position.iter().zip(&q).chain(m.effort.expect("effort").iter().zip(&effort)) {
            assert!((a - b).abs() < 1e-12, "{name}: {:?} vs {q:?}", m.position);
        }
        // Stamps sit on the arm's 1.5 kHz grid, one 10 ms period apart (± one arm tick).
        let period = s.measured_period_s().expect("period measured");
        assert!((period - 0.01).abs() < 0.0007, "{name}: period {period}");
        assert!((28 * MS..=32 * MS).contains(&s.stale_bound_ns()), "{name}: {}", s.stale_bound_ns());
        if name.contains("1.2.0") {
            assert_eq!(s.jaw_setpoint_js.newest.map(|j| (j.position, j.effort)), Some(([0.31], None)));
            assert_eq!(s.setpoint_cp.map(|p| p.pos_m), Some([0.0, 0.0, -0.1145]));
        }
        if name.contains("more-reads") {
            let sp = s.setpoint_js.newest.expect("GetStateJointDesired");
            assert_eq!((sp.effort, (sp.position[2] - q[2] - 0.001).abs() < 1e-12), (None, true));
            assert_eq!(s.measured_cp.map(|p| p.pos_m), Some([0.0, 0.0, -0.1135]));
        }
        if name.contains("1.1.0") {
            // The invalid jaw in period 4 did not cost that period's measured_js.
            assert_eq!(s.jaw_measured_js.newest.map(|j| j.position), Some([0.3]));
        }
    }
}

#[test]
fn a_combined_datagram_applies_its_good_keys_and_counts_its_bad_ones() {
    let mut s = fixed(50.0);
    let q = [0.1, 0.0, 0.12, 0.0, 0.0, 0.0];
    let good = js("measured_js", &q, &[0.0; 6], 1.0);
    let bad = js("jaw/measured_js", &[0.1, 0.2], &[], 1.0);
    let combined = format!("{{{},{}}}\n", &bad[1..bad.len() - 1], &good[1..good.len() - 1]);
    let a = s.apply(combined.as_bytes(), MS);
    assert!(a.updated(Topic::MeasuredJs) && !a.updated(Topic::JawMeasuredJs));
    assert_eq!(a.rejected, 1);
    assert!(
        matches!(a.first_error, Some(DatagramError::WrongJointCount { ref field, .. }) if field == "jaw/measured_js.Position")
    );
    // 1.0/1.1 send `null` (or nothing to key) when every read failed: nothing to do, no error.
    for empty in ["null\n", "{}\n"] {
        let a = s.apply(empty.as_bytes(), 2 * MS);
        assert_eq!((a.updated, a.ignored, a.rejected), (0, 1, 0), "{empty}");
    }
    assert_eq!(s.counters().datagrams, 3);
}

#[test]
fn an_absurd_timestamp_is_rejected_and_does_not_poison_the_stream() {
    let mut s = fixed(50.0);
    let q = [0.1, 0.0, 0.12, 0.0, 0.0, 0.0];
    for (i, t) in [1.00, 1.01].into_iter().enumerate() {
        s.apply(js("measured_js", &q, &[0.0; 6], t).as_bytes(), (i as u64 + 1) * 10 * MS).into_result().unwrap();
    }
    let err = s.apply(js("measured_js", &q, &[0.0; 6], 1e300).as_bytes(), 30 * MS).into_result().unwrap_err();
    assert!(err.to_string().contains("jumps"), "{err}");
    for (i, t) in [1.02, 1.03, 1.04].into_iter().enumerate() {
        let a = s.apply(js("measured_js", &q, &[0.0; 6], t).as_bytes(), (i as u64 + 4) * 10 * MS);
        assert!(a.updated(Topic::MeasuredJs) && a.resynced == 0, "{t}: {a:?}");
    }
    assert_eq!((s.counters().timestamp_jump, s.counters().resyncs, s.counters().applied), (1, 0, 5));
    assert_eq!(s.measured_period_s().map(|p| (p * 1e3).round()), Some(10.0));
}

#[test]
fn a_restarted_streamer_or_an_absurd_first_stamp_is_resynchronised_after_agreeing_messages() {
    let q = [0.1, 0.0, 0.12, 0.0, 0.0, 0.0];
    // (stamps before, stamps after): a restart back to 0, and 1e300 accepted as the first stamp.
    for (before, after) in
        [(vec![500.00, 500.01, 500.02], vec![0.0, 0.01, 0.02, 0.03]), (vec![1e300], vec![7.0, 7.01, 7.02])]
    {
        let mut s = fixed(50.0);
        let mut now = 0;
        for t in &before {
            now += 10 * MS;
            s.apply(js("measured_js", &q, &[0.0; 6], *t).as_bytes(), now).into_result().unwrap();
        }
        let mut outcomes = Vec::new();
        for t in &after {
            now += 10 * MS;
            let a = s.apply(js("measured_js", &q, &[0.0; 6], *t).as_bytes(), now);
            outcomes.push((a.updated(Topic::MeasuredJs), a.resynced != 0));
        }
        assert_eq!(&outcomes[..3], &[(false, false), (false, false), (true, true)], "{before:?} → {after:?}");
        assert!(outcomes[3..].iter().all(|o| *o == (true, false)));
        assert_eq!((s.counters().out_of_order, s.counters().resyncs), (2, 1));
        assert_eq!(s.measured_js.newest.map(|m| m.timestamp_s), after.last().copied());
        // No velocity across the two timelines: the pair starts again after the resync.
        if after.len() == 3 {
            assert_eq!(s.measured_js.previous, None);
        }
    }
    // A duplicated datagram in an in-order stream never resynchronises anything.
    let mut s = fixed(50.0);
    for i in 0..20u64 {
        let d = js("measured_js", &q, &[0.0; 6], 1.0 + i as f64 * 0.01);
        s.apply(d.as_bytes(), (i + 1) * 10 * MS);
        s.apply(d.as_bytes(), (i + 1) * 10 * MS);
    }
    assert_eq!((s.counters().applied, s.counters().out_of_order, s.counters().resyncs), (20, 20, 0));
}

#[test]
fn a_10ms_stream_is_upsampled_joints_extrapolated_efforts_held_stale_after_3_periods() {
    let psm = Psm::new(Arm::Psm, Tool::LargeNeedleDriver);
    let mut s = StreamerState::new(StaleRule::MeasuredPeriods);
    let q_at = |k: u64| [0.1 + 0.01 * k as f64, -0.2, 0.12, 0.3, 0.2, -0.1];
    let effort = [0.0, 0.0, 1.5, 0.0, 0.0, 0.0];
    for k in 0..5u64 {
        let d = js("measured_js", &q_at(k), &effort, 20.0 + 0.01 * k as f64);
        s.apply(d.as_bytes(), (100 + 10 * k) * MS).into_result().unwrap();
        s.apply(js("setpoint_js", &q_at(k + 1), &[], 20.0 + 0.01 * k as f64).as_bytes(), (100 + 10 * k) * MS);
    }
    assert_eq!(s.stale_bound_ns(), 30 * MS);
    let mut out = KinematicState::default();
    // The arrival tick: the sample itself.
    assert_eq!(s.fill_kinematic_state(&psm, 140 * MS, &mut out), Filled::Fresh);
    assert_eq!(out.joint_pos[..6], q_at(4));
    assert!(!out.has(kinematic_flags::INTERPOLATED));
    // 4 ms later: 40 % of the way to where the next sample should be, efforts held.
    assert_eq!(s.fill_kinematic_state(&psm, 144 * MS, &mut out), Filled::Interpolated);
    assert!(out.has(kinematic_flags::INTERPOLATED | kinematic_flags::MEASURED_VALID | kinematic_flags::EFFORT_VALID));
    assert!((out.joint_pos[0] - 0.144).abs() < 1e-9, "{:?}", out.joint_pos);
    assert!((out.joint_pos_desired[0] - 0.154).abs() < 1e-9, "setpoint follows its own pair");
    assert_eq!(out.joint_effort[..6], effort);
    assert_eq!(out.sample_ns, 144 * MS);
    let mut q = out.joint_pos;
    q[6] = 0.0;
    let expected = psm.wrench_from_efforts(&[q[0], q[1], q[2], q[3], q[4], q[5]], &effort, WrenchFrame::Base);
    assert!((Vector3::from(out.f_psm_n) - expected.force_n).norm() < 1e-12, "F_PSM at the interpolated pose");
    // Capped at one period ahead.
    s.fill_kinematic_state(&psm, 165 * MS, &mut out);
    assert!((out.joint_pos[0] - 0.15).abs() < 1e-9);
    // Stale after 3 periods: the last good values as received.
    assert_eq!(s.fill_kinematic_state(&psm, 170 * MS, &mut out), Filled::Interpolated);
    assert_eq!(s.fill_kinematic_state(&psm, 171 * MS, &mut out), Filled::Stale);
    assert!(out.has(kinematic_flags::STALE) && !out.has(kinematic_flags::INTERPOLATED));
    assert_eq!(out.joint_pos[..6], q_at(4));
}

#[test]
fn loopback_datagrams_become_a_kinematic_state() {
    let mut source = UdpStateSource::bind("127.0.0.1:0", StaleRule::After { ns: 100 * MS }).expect("bind loopback");
    let target = source.local_addr().expect("local addr");
    let sender = UdpSocket::bind("127.0.0.1:0").expect("bind sender");
    let psm = Psm::new(Arm::Psm, Tool::LargeNeedleDriver);

    let q = [0.1, -0.2, 0.12, 0.3, 0.2, -0.1];
    let q_des = [0.1, -0.2, 0.125, 0.3, 0.2, -0.1];
    let f_body = Vector3::new(0.3, -0.4, 1.5);
    let effort = psm.efforts_from_wrench(&q, &f_body, &Vector3::zeros());
    let datagrams = [
        js("measured_js", &q, &[0.0; 6], 10.00),
        js("measured_js", &q, &effort, 10.01),
        js("setpoint_js", &q_des, &[], 10.01),
        js("jaw/measured_js", &[0.4], &[0.02], 10.01),
        "{\"measured_js\":{\"Position\":[0.1,".to_owned(),
        js("measured_js", &q, &effort, 10.00),
        js("measured_js", &[0.0; 7], &effort, 10.02),
        cp("measured_cp", [0.0, 0.0, -0.1], 10.01),
    ];
    for d in &datagrams {
        sender.send_to(d.as_bytes(), target).expect("send");
    }

    // Poll until every datagram has been seen; the deadline only turns a hang into a failure.
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut now_ns = 1_000 * MS;
    while source.state().counters().datagrams < datagrams.len() as u64 {
        assert!(Instant::now() < deadline, "saw {:?}", source.state().counters());
        source.poll(now_ns);
        now_ns += MS;
        std::thread::yield_now();
    }
    let c = *source.state().counters();
    assert_eq!((c.applied, c.truncated, c.out_of_order, c.wrong_joint_count), (5, 1, 1, 1));

    let mut out = KinematicState::default();
    // At the receive time of the last datagram: no extrapolation (both measured_js samples
    // carry the same joints anyway).
    source.fill_kinematic_state(&psm, now_ns, &mut out);
    use kinematic_flags::*;
    assert!(out.has(MEASURED_VALID | SETPOINT_VALID | EFFORT_VALID), "flags {:#b}", out.flags);
    assert!(!out.has(STALE) && !out.has(WRENCH_DAMPED));
    assert_eq!(out.seq, 2);
    assert_eq!(out.joint_pos[..6], q);
    assert_eq!(out.joint_pos[6], 0.4);
    assert_eq!(out.joint_effort[6], 0.02);
    let tip = psm.forward(&q);
    assert_eq!(out.tip_pos_m, <[f64; 3]>::from(tip.translation.vector));
    assert_eq!(out.desired_pos_m, <[f64; 3]>::from(psm.forward(&q_des).translation.vector));
    let expected_f = psm.wrench_from_efforts(&q, &effort, WrenchFrame::Base).force_n;
    assert!((Vector3::from(out.f_psm_n) - expected_f).norm() < 1e-12);
    assert!((expected_f - tip.rotation * f_body).norm() < 1e-6);

    // Nothing new arrives: the measured stream goes stale, last good values are kept.
    source.poll(now_ns + 200 * MS);
    source.fill_kinematic_state(&psm, now_ns + 200 * MS, &mut out);
    assert!(out.has(STALE | MEASURED_VALID));
    assert_eq!(out.joint_pos[..6], q);
}

#[test]
fn a_second_sender_is_rejected_while_the_first_is_live_and_read_once_it_is_stale() {
    let mut s = fixed(20.0);
    let (psm1, psm2): (SocketAddr, SocketAddr) = ("127.0.0.1:5001".parse().unwrap(), "127.0.0.1:5002".parse().unwrap());
    let q = [0.1, 0.0, 0.12, 0.0, 0.0, 0.0];
    let (adopted, applied) = s.apply_from(js("measured_js", &q, &[0.0; 6], 1.0).as_bytes(), psm1, 10 * MS);
    assert!(adopted && applied.updated(Topic::MeasuredJs));
    // PSM2's streamer pointed at the same port, on the same clock: not blended into PSM1.
    let other = [0.777, 0.0, 0.12, 0.0, 0.0, 0.0];
    let (adopted, applied) = s.apply_from(js("measured_js", &other, &[0.0; 6], 1.001).as_bytes(), psm2, 11 * MS);
    assert!(!adopted);
    assert_eq!(applied.into_result().unwrap_err(), DatagramError::OtherSender { from: psm2, locked: psm1 });
    assert_eq!(s.measured_js.newest.map(|m| m.position), Some(q));
    assert_eq!((s.counters().other_sender, s.counters().datagrams), (1, 2));
    assert!(s.counters().summary().contains("other_sender=1"), "{}", s.counters().summary());
    // PSM1 falls silent past the bound (a restarted streamer comes back from a new port).
    let (adopted, _) = s.apply_from(js("measured_js", &other, &[0.0; 6], 1.05).as_bytes(), psm2, 31 * MS);
    assert!(adopted);
    assert_eq!((s.sender(), s.measured_js.newest.map(|m| m.position)), (Some(psm2), Some(other)));
}

#[test]
fn values_no_arm_produces_are_rejected_naming_the_field() {
    let limits = Psm::new(Arm::Psm, Tool::LargeNeedleDriver).joint_limits();
    let mut s = fixed(50.0).with_joint_limits(limits);
    let q = [0.1, 0.0, 0.12, 0.0, 0.0, 0.0];
    s.apply(js("measured_js", &q, &[0.0; 6], 1.0).as_bytes(), MS).into_result().expect("a real state");
    let insertion_5m = [0.1, 0.0, 5.0, 0.0, 0.0, 0.0];
    let err = s.apply(js("measured_js", &insertion_5m, &[0.0; 6], 1.001).as_bytes(), 2 * MS).into_result().unwrap_err();
    let DatagramError::OutOfRange { field, value, hi, .. } = &err else { panic!("{err:?}") };
    assert_eq!((field.as_str(), *value), ("measured_js.Position[2]", 5.0));
    assert!((hi - (limits[2].1 + JOINT_LIMIT_MARGIN[2])).abs() < 1e-12);
    let err = s.apply(js("measured_js", &q, &[0.0, 0.0, 1e30, 0.0, 0.0, 0.0], 1.002).as_bytes(), 3 * MS);
    let err = err.into_result().unwrap_err();
    assert!(matches!(&err, DatagramError::OutOfRange { field, .. } if field == "measured_js.Effort[2]"), "{err:?}");
    assert_eq!(err.to_string(), "measured_js.Effort[2]: 1e30 is outside the plausible -100 … 100");
    let far = cp("measured_cp", [0.0, 0.0, -1e300], 1.003);
    assert!(matches!(s.apply(far.as_bytes(), 4 * MS).into_result(), Err(DatagramError::OutOfRange { .. })));
    // None of them moved the state; a bad body does not vote for a new timeline either.
    assert_eq!(s.measured_js.newest.map(|m| m.position), Some(q));
    assert_eq!((s.counters().out_of_range, s.counters().resyncs), (3, 0));
    // A measured joint a little past a soft limit is still a robot state.
    let overshoot = [limits[0].1 + 0.05, 0.0, 0.12, 0.0, 0.0, 0.0];
    s.apply(js("measured_js", &overshoot, &[0.0; 6], 1.004).as_bytes(), 5 * MS).into_result().expect("overshoot");
}

#[test]
fn valid_must_be_a_boolean() {
    let mut s = fixed(50.0);
    let q = [0.1, 0.0, 0.12, 0.0, 0.0, 0.0];
    for (k, not_bool) in ["\"false\"", "0", "null", "\"yes\""].iter().enumerate() {
        let d = js("measured_js", &q, &[0.0; 6], 1.0 + k as f64 * 0.01)
            .replace("\"Valid\":true", &format!("\"Valid\":{not_bool}"));
        let err = s.apply(d.as_bytes(), MS).into_result().unwrap_err();
        assert_eq!(err, DatagramError::MissingField { topic: "measured_js", field: "Valid" }, "{not_bool}");
    }
    // Without the key (a streamer that does not write it) the message is read.
    let d = js("measured_js", &q, &[0.0; 6], 2.0).replace(",\"Valid\":true", "");
    s.apply(d.as_bytes(), MS).into_result().expect("no Valid key");
}

#[test]
fn a_streamer_clock_running_fast_does_not_stretch_staleness() {
    // Datagrams every 1 ms here, stamps 300 ms apart: the robot-clock period says 300 ms.
    let mut s = StreamerState::new(StaleRule::MeasuredPeriods);
    let q = [0.1, 0.0, 0.12, 0.0, 0.0, 0.0];
    for k in 0..20u64 {
        s.apply(js("measured_js", &q, &[0.0; 6], 1.0 + 0.3 * k as f64).as_bytes(), (100 + k) * MS)
            .into_result()
            .unwrap();
    }
    assert!((s.measured_period_s().unwrap() - 0.3).abs() < 1e-9);
    assert_eq!(s.stale_bound_ns(), 5 * MS, "3 arrival periods, floored at 5 ms — not 900 ms");
    assert!(s.is_stale(Topic::MeasuredJs, 125 * MS));
}
