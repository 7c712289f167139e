//! End to end: robot state in through the real processes, KinematicState (and GroundTruth) out
//! over iceoryx2, observed from this test.
//!
//! - Live dVRK over UDP (sawSocketStreamer JSON) through `haptics run`: without a vision model
//!   and without ground truth only F_PSM or PosDiff can be commanded, so the run uses F_PSM.
//! - Replay of a `labels_30hz.txt`-layout file and of our own kinematics CSV through `haptics run`.
//!
//! Every wait is for a condition, with a deadline that fails the test; UDP traffic goes only to
//! 127.0.0.1.

use haptics_runtime::contract::{GroundTruth, KinematicState, kinematic_flags};
use haptics_runtime::kinematics::psm::{Arm, Psm, Tool, WrenchFrame};
use haptics_runtime::robot_io::replay::{self, KinematicsCsvWriter, RecordedSample, Recording};
use haptics_runtime::transport::{Endpoint, Subscriber};
use haptics_tests::{Launched, scratch_dir, unique_instance, write_config};
use nalgebra::Vector3;
use std::io::Write;
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Joint values are sent as shortest round-trip decimals and parsed back by serde_json, which
/// (without `float_roundtrip`) may land one ulp away: compare with a tolerance far below anything
/// physical but far above an ulp.
const TOL: f64 = 1e-12;

fn psm() -> Psm {
    Psm::new(Arm::Psm, Tool::LargeNeedleDriver)
}

fn chain(q: &[f64; 7]) -> [f64; 6] {
    [q[0], q[1], q[2], q[3], q[4], q[5]]
}

fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol * (1.0 + y.abs()))
}

fn fk_pos(q: &[f64; 6]) -> [f64; 3] {
    psm().forward(q).translation.vector.into()
}

// ---------------------------------------------------------------------------------------------
// A service binary run on its own (no launcher), its output streamed to the test.

// ---------------------------------------------------------------------------------------------
// sawSocketStreamer datagrams (jhu-saw/sawSocketStreamer; byte-exact ones in tests/fixtures/).

const JOINT_NAMES: &str =
    r#"["outer_yaw","outer_pitch","outer_insertion","outer_roll","outer_wrist_pitch","outer_wrist_yaw"]"#;

fn js(topic: &str, position: &[f64], effort: &[f64], timestamp_s: f64) -> String {
    let velocity = vec![0.0; position.len()];
    format!(
        r#"{{"{topic}":{{"AutomaticTimestamp":false,"Effort":{effort:?},"Name":{JOINT_NAMES},"Position":{position:?},"Timestamp":{timestamp_s:?},"Valid":true,"Velocity":{velocity:?}}}}}"#
    )
}

/// Observes KinematicState, keeping every sample seen.
struct StateLog {
    sub: Subscriber<KinematicState>,
    all: Vec<KinematicState>,
}

impl StateLog {
    /// Drains until a state satisfies `pred` (returns it) or `timeout` passes (None).
    fn wait_for(&mut self, timeout: Duration, pred: impl Fn(&KinematicState) -> bool) -> Option<KinematicState> {
        let deadline = Instant::now() + timeout;
        loop {
            let start = self.all.len();
            self.sub.drain(|s| self.all.push(*s)).expect("receive KinematicState");
            if let Some(s) = self.all[start..].iter().find(|s| pred(s)) {
                return Some(*s);
            }
            if Instant::now() >= deadline {
                return None;
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }
}

fn free_udp_port() -> u16 {
    // The port may be taken again before the service binds it; the caller retries on a bind error.
    UdpSocket::bind("127.0.0.1:0").and_then(|s| s.local_addr()).expect("ephemeral UDP port").port()
}

/// A live robot has no ground truth: a method that needs contact is refused, naming the key.
#[test]
fn udp_with_a_contact_method_is_rejected_naming_the_method() {
    let dir = scratch_dir("udpgap");
    let config = write_config(
        &dir,
        "udp.toml",
        "[kinematics]\nsource = \"udp\"\nudp.bind = \"127.0.0.1:9\"\n[force.estimator]\nmethod = \"C_V-K_PSM\"\n",
    );
    let run = Launched::start(&["run", "--config", config.to_str().unwrap(), "--instance", &unique_instance("udpgap")]);
    let (code, output) = run.finish(Duration::from_secs(30));
    assert_eq!(code, 2, "{output}");
    assert!(
        output.contains("force.estimator.method") && output.contains("F_PSM") && output.contains("udp.toml"),
        "{output}"
    );
    assert!(!output.contains("panicked"), "{output}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The marker joint configuration `k`: joint 0 identifies it, the rest is a plausible pose.
fn marker_q(k: usize) -> [f64; 6] {
    [0.01 * k as f64 - 0.2, -0.15, 0.11 + 0.001 * k as f64, 0.2, -0.1, 0.15]
}

#[test]
fn udp_datagrams_become_kinematic_state_bad_ones_are_counted_and_silence_goes_stale() {
    let dir = scratch_dir("udp");
    let instance = unique_instance("udp");
    let report = dir.join("report");
    let endpoint = Endpoint::open(&instance, "observer").unwrap();
    let mut log = StateLog { sub: endpoint.subscriber::<KinematicState>().unwrap(), all: Vec::new() };
    let sender = UdpSocket::bind("127.0.0.1:0").expect("bind sender");
    // Robot clock (s); every datagram gets the next stamp unless it tests ordering.
    let t = std::cell::Cell::new(100.0_f64);
    let next_t = || {
        t.set(t.get() + 0.001);
        t.get()
    };
    let psm = psm();
    let q_prime = marker_q(0);

    // Start the pipeline on a free port; if someone took the port meanwhile, try another.
    let mut started = None;
    for _attempt in 0..5 {
        let port = free_udp_port();
        let target: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
        let config = write_config(
            &dir,
            "udp.toml",
            &format!(
                "[run]\ninstance = \"{instance}\"\n[camera]\nsource = \"test-pattern\"\n[kinematics]\nsource = \"udp\"\nudp.bind = \"{target}\"\nudp.stale_after_ms = 100\n[force.estimator]\nmethod = \"F_PSM\"\n"
            ),
        );
        // The launcher holds no iceoryx2 port of ours, so it is driven from this thread.
        let mut service = Launched::start_bin(
            "haptics",
            &["run", "--config", config.to_str().unwrap(), "--report", report.to_str().unwrap()],
        );
        // Until the socket is bound datagrams are dropped; send one now and then until a state
        // built from it is published.
        let deadline = Instant::now() + Duration::from_secs(60);
        let up = loop {
            sender.send_to(js("measured_js", &q_prime, &[0.0; 6], next_t()).as_bytes(), target).expect("send");
            if log.wait_for(Duration::from_millis(50), |s| close(&s.joint_pos[..6], &q_prime, TOL)).is_some() {
                break true;
            }
            if service.exited() || Instant::now() >= deadline {
                break false;
            }
        };
        if up {
            started = Some((service, target));
            break;
        }
        let (_, output) = service.stop(Duration::from_secs(30));
        assert!(output.contains("cannot bind"), "kinematics did not start:\n{output}");
    }
    let (service, target) = started.expect("no free UDP port after 5 attempts");
    let send = |d: &str| {
        sender.send_to(d.as_bytes(), target).expect("send");
    };

    // 1. A full good state: measured (with efforts), setpoint, jaw.
    let q = [0.1, -0.2, 0.12, 0.3, 0.2, -0.1];
    let q_des = [0.1, -0.2, 0.125, 0.3, 0.2, -0.1];
    let body_force_n = Vector3::new(0.3, -0.4, 1.5);
    let effort = psm.efforts_from_wrench(&q, &body_force_n, &Vector3::new(0.0, 0.0, 0.0));
    let stamp = next_t();
    send(&js("measured_js", &q, &effort, stamp));
    send(&js("setpoint_js", &q_des, &[], stamp));
    send(&js("jaw/measured_js", &[0.4], &[0.02], stamp));
    let expected_tip = fk_pos(&q);
    let expected_des = fk_pos(&q_des);
    let s = log
        .wait_for(Duration::from_secs(10), |s| {
            close(&s.joint_pos[..6], &q, TOL)
                && s.joint_pos[6] == 0.4
                && s.has(kinematic_flags::SETPOINT_VALID | kinematic_flags::EFFORT_VALID)
        })
        .unwrap_or_else(|| panic!("no state with the sent joints, setpoint and jaw; last: {:?}", log.all.last()));
    assert!(s.has(kinematic_flags::MEASURED_VALID) && !s.has(kinematic_flags::STALE), "flags {:#b}", s.flags);
    assert!(close(&s.tip_pos_m, &expected_tip, 1e-9), "tip {:?} vs FK {:?}", s.tip_pos_m, expected_tip);
    assert!(close(&s.desired_pos_m, &expected_des, 1e-9), "p_des {:?} vs FK {:?}", s.desired_pos_m, expected_des);
    let wrench = psm.wrench_from_efforts(&q, &effort, WrenchFrame::Base);
    let expected_f: [f64; 3] = wrench.force_n.into();
    assert!(close(&s.f_psm_n, &expected_f, 1e-9), "F_PSM {:?} vs {:?}", s.f_psm_n, expected_f);
    assert!(close(&s.torque_psm_nm, &<[f64; 3]>::from(wrench.torque_nm), 1e-9));
    // And the wrench is the one the efforts were made from (rotated to base axes): the test's
    // expectation is not just the service's own formula repeated.
    let tip_rot = psm.forward(&q).rotation;
    let f_base: [f64; 3] = (tip_rot * body_force_n).into();
    assert!(close(&s.f_psm_n, &f_base, 1e-6), "F_PSM {:?} vs R·f_body {:?}", s.f_psm_n, f_base);
    assert_eq!(s.joint_effort[6], 0.02);

    // 2. Bad datagrams, each followed by a good one with a new marker pose: once the marker is
    // published, the bad datagram before it (same socket, in order on loopback) was processed.
    // Bad ones carry joint 0 = 0.777, which must never be published.
    const BAD_Q: [f64; 6] = [0.777, 0.0, 0.12, 0.0, 0.0, 0.0];
    fn good(t_s: f64) -> String {
        js("measured_js", &BAD_Q, &[0.0; 6], t_s)
    }
    // Each bad datagram is made from (next stamp, stamp of the last accepted measured_js).
    type Make = Box<dyn Fn(f64, f64) -> String>;
    let bad: Vec<(&str, Make)> = vec![
        ("truncated", Box::new(|_, _| r#"{"measured_js":{"Position":[0.777,0,0.12"#.to_owned())),
        ("wrong_joint_count", Box::new(|t, _| js("measured_js", &BAD_Q[..5], &[0.0; 5], t))),
        ("wrong_joint_count", Box::new(|t, _| js("measured_js", &BAD_Q, &[0.0; 7], t))),
        ("non_finite", Box::new(|t, _| good(t).replace("[0.777,", r#"["NaN","#))),
        ("non_finite", Box::new(|t, _| good(t).replace(r#""Effort":[0.0,"#, r#""Effort":[null,"#))),
        // serde_json refuses a number that overflows f64 ("number out of range"): malformed.
        ("malformed", Box::new(|t, _| good(t).replace("[0.777,", "[1e999,"))),
        ("malformed", Box::new(|_, _| "hello streamer".to_owned())),
        ("out_of_order", Box::new(|_, last| good(last - 0.5))),
        ("out_of_order", Box::new(|_, last| good(last))),
        ("invalid", Box::new(|t, _| good(t).replace(r#""Valid":true"#, r#""Valid":false"#))),
        ("missing_field", Box::new(|t, _| good(t).replace(r#""Position":"#, r#""Positions":"#))),
        ("unknown_topic", Box::new(|t, _| js("measured_jp", &BAD_Q, &[0.0; 6], t))),
        // One absurd stamp: rejected, and the next good datagram is accepted (not out of order
        // against it forever).
        ("timestamp_jump", Box::new(|_, _| good(1e300))),
        ("ignored", Box::new(|_, _| r#"{"operating_state":{"State":"ENABLED","IsHomed":true}}"#.to_owned())),
    ];
    let mut last_good_t = stamp;
    for (k, (reason, make)) in bad.iter().enumerate() {
        send(&make(next_t(), last_good_t));
        let marker = marker_q(k + 1);
        last_good_t = next_t();
        send(&js("measured_js", &marker, &effort, last_good_t));
        log.wait_for(Duration::from_secs(10), |s| close(&s.joint_pos[..6], &marker, TOL))
            .unwrap_or_else(|| panic!("marker {k} after the {reason} datagram never published"));
    }

    // 2b. The streamer restarts: its stamps start again near 0. The first two are rejected as out
    // of order, the third agreeing one resynchronises the stream, and it goes on from there.
    t.set(0.0);
    let restart: Vec<[f64; 6]> = (0..4).map(|k| marker_q(100 + k)).collect();
    for (k, marker) in restart.iter().enumerate() {
        send(&js("measured_js", marker, &effort, next_t()));
        if k >= 2 {
            log.wait_for(Duration::from_secs(10), |s| close(&s.joint_pos[..6], marker, TOL))
                .unwrap_or_else(|| panic!("restart marker {k} never published"));
        }
    }
    let last_marker = restart[3];
    for rejected in &restart[..2] {
        assert!(
            !log.all.iter().any(|s| close(&s.joint_pos[..6], rejected, TOL)),
            "a pre-resync datagram was published"
        );
    }
    assert!(log.all.iter().all(|s| s.joint_pos[0] != 0.777), "a rejected datagram's joints were published");
    assert!(
        log.all.iter().all(|s| s.tip_pos_m.iter().chain(&s.f_psm_n).all(|v| v.is_finite())),
        "a non-finite value was published"
    );

    // 3. The stream stops: STALE, with the last good values kept.
    let stale = log
        .wait_for(Duration::from_secs(10), |s| s.has(kinematic_flags::STALE))
        .unwrap_or_else(|| panic!("no STALE state after the stream stopped; last: {:?}", log.all.last()));
    assert!(
        close(&stale.joint_pos[..6], &last_marker, TOL),
        "stale state lost the last good joints: {:?}",
        stale.joint_pos
    );
    assert!(stale.has(kinematic_flags::MEASURED_VALID));
    assert!(close(&stale.tip_pos_m, &fk_pos(&last_marker), 1e-9));
    // Sample times are receive times of measured_js: they never go back.
    for pair in log.all.windows(2) {
        assert!(pair[1].sample_ns >= pair[0].sample_ns && pair[1].seq > pair[0].seq);
    }

    // 4. The report written at exit counts each rejection by reason.
    let (code, output) = service.stop(Duration::from_secs(30));
    assert_eq!(code, 0, "{output}");
    assert!(!output.contains("panicked"), "{output}");
    for reason in ["wrong_joint_count", "timestamp_jump", "out_of_order"] {
        assert!(output.contains(&format!("first message rejected as {reason}")), "{reason} not logged:\n{output}");
    }
    assert!(output.contains("measured_js timeline resynchronised"), "the resync is logged:\n{output}");
    // The last stop is the final silence (a loaded machine may have paused the test for longer
    // than the bound before).
    let stopped = output
        .lines()
        .rfind(|l| l.contains("stopped: nothing usable for"))
        .unwrap_or_else(|| panic!("no stop warning:\n{output}"));
    assert!(
        stopped.contains("warning") && stopped.contains("datagrams=") && stopped.contains("out_of_order=4"),
        "{stopped}"
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(report.join("kinematics.json")).expect("kinematics.json")).unwrap();
    let counters = &report["counters"];
    let counter =
        |name: &str| counters[format!("udp_{name}")].as_u64().unwrap_or_else(|| panic!("no udp_{name} in {counters}"));
    for reason in [
        "truncated",
        "wrong_joint_count",
        "non_finite",
        "malformed",
        "out_of_order",
        "timestamp_jump",
        "invalid",
        "missing_field",
        "unknown_topic",
    ] {
        // The restart adds its two rejected stamps to the out-of-order ones.
        let expected =
            bad.iter().filter(|(r, _)| *r == reason).count() as u64 + if reason == "out_of_order" { 2 } else { 0 };
        assert_eq!(counter(&format!("rejected_{reason}")), expected, "udp_rejected_{reason} in {counters}");
    }
    assert_eq!(counter("messages_ignored"), 1, "{counters}");
    let rejected = bad.iter().filter(|(r, _)| *r != "ignored").count() as u64 + 2;
    assert_eq!(counter("rejected"), rejected, "{counters}");
    assert_eq!(counter("resyncs"), 1, "{counters}");
    assert!(counter("stream_stops") >= 1 && counter("states_stale") == counter("stream_stops"), "{counters}");
    // Good ones: 3 for the full state + one marker per bad datagram + 2 after the restart +
    // however many priming datagrams the bound socket received (at least the published one).
    let applied = counter("messages_applied");
    assert!(applied > 3 + bad.len() as u64 + 2, "{counters}");
    // One message per datagram here (1.2.0 layout).
    assert_eq!(counter("datagrams"), applied + counter("messages_ignored") + rejected, "{counters}");
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------------
// Replay through `haptics run`.

/// Joint 0 rises linearly with time, so each 1 kHz sample has its own joint 0 and the sample a
/// published state came from can be found from it.
fn demo_joints(t_rel_s: f64) -> ([f64; 7], [f64; 7], [f64; 7], [f64; 3]) {
    let press = (t_rel_s * 2.0).sin().max(0.0);
    let q = [
        -0.1 + 0.02 * t_rel_s,
        0.1 * (2.0 * t_rel_s).sin(),
        0.12 + 0.005 * press,
        0.05,
        -0.05 * t_rel_s.cos(),
        0.1,
        0.3,
    ];
    let mut q_des = q;
    q_des[2] += 0.001;
    let effort = [0.01 * t_rel_s.sin(), -0.02, 0.8 * press, 0.001, 0.002, -0.001, 0.05];
    let force = [0.1 * t_rel_s.cos(), -0.05, 2.0 * press];
    (q, q_des, effort, force)
}

/// A `labels_30hz.txt` file (`haptics_runtime::robot_io::replay::parse_labels_30hz`): 104 columns, no header, 30 rows per second.
fn write_labels_30hz(path: &Path, t0_s: f64, rows: usize) {
    let mut out = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    for k in 0..rows {
        let t_rel = k as f64 / 30.0;
        let (q, q_des, effort, force) = demo_joints(t_rel);
        let tip = fk_pos(&chain(&q));
        let tip_des = fk_pos(&chain(&q_des));
        let mut cells = vec![t0_s + t_rel];
        cells.extend(force); // 1-3 sensor force
        cells.extend([0.0, 0.0, 0.0]); // 4-6 sensor torque
        cells.extend(tip.into_iter().chain([0.0, 0.0, 0.0, 1.0])); // 7-13 measured pose (xyz, quaternion xyzw)
        cells.extend(tip_des.into_iter().chain([0.0, 0.0, 0.0, 1.0])); // 14-20 desired pose
        cells.extend([0.0; 6]); // 21-26 body twist
        cells.extend(q); // 27-33 joint position
        cells.extend([0.0; 7]); // 34-40 joint velocity
        cells.extend(effort); // 41-47 joint effort
        cells.extend(q_des); // 48-54 desired joint position
        cells.extend([0.0; 7]); // 55-61 desired joint effort
        cells.extend([0.5, 0.6, 0.7, 0.0, 0.0, 0.0]); // 62-67 F_PSM (recorded; we recompute ours)
        cells.extend([0.0; 36]); // 68-103 spatial Jacobian
        assert_eq!(cells.len(), replay::LABELS_30HZ_COLUMNS);
        let line: Vec<String> = cells.iter().map(|v| format!("{v:?}")).collect();
        writeln!(out, "{}", line.join(",")).unwrap();
    }
    out.flush().unwrap();
}

/// Our own kinematics CSV at 1 kHz, written with the runtime's writer.
fn write_kinematics_csv(path: &Path, t0_s: f64, samples: usize) {
    let file = std::fs::File::create(path).unwrap();
    let mut w = KinematicsCsvWriter::new(std::io::BufWriter::new(file)).unwrap();
    for i in 0..samples {
        let t_rel = i as f64 / 1000.0;
        let (q, q_des, effort, force) = demo_joints(t_rel);
        let norm = force.iter().map(|f| f * f).sum::<f64>().sqrt();
        w.write(&RecordedSample {
            time_s: t0_s + t_rel,
            joint_pos: q,
            joint_pos_desired: q_des,
            joint_effort: effort,
            measured_pos_m: fk_pos(&chain(&q)),
            setpoint_pos_m: fk_pos(&chain(&q_des)),
            sensor_force_n: Some(force),
            contact: Some(norm > 0.2),
            demo_id: Some(11),
        })
        .unwrap();
    }
    w.finish().unwrap();
}

/// Runs `haptics run` for `duration_s` from a thread while this thread observes the instance.
fn run_and_observe(
    config: &Path,
    instance: &str,
    duration_s: f64,
) -> (Vec<KinematicState>, Vec<GroundTruth>, i32, String) {
    let endpoint = Endpoint::open(instance, "observer").unwrap();
    let states = endpoint.subscriber::<KinematicState>().unwrap();
    let truths = endpoint.subscriber::<GroundTruth>().unwrap();
    let args = [
        "run".to_owned(),
        "--config".into(),
        config.to_str().unwrap().into(),
        "--duration".into(),
        duration_s.to_string(),
    ];
    let driver = std::thread::spawn(move || {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let run = Launched::start(&args);
        run.finish(Duration::from_secs(90))
    });
    let (mut seen_states, mut seen_truths) = (Vec::new(), Vec::new());
    let drain = |s: &mut Vec<KinematicState>, g: &mut Vec<GroundTruth>| {
        states.drain(|x| s.push(*x)).unwrap();
        truths.drain(|x| g.push(*x)).unwrap();
    };
    while !driver.is_finished() {
        drain(&mut seen_states, &mut seen_truths);
        std::thread::sleep(Duration::from_micros(500));
    }
    drain(&mut seen_states, &mut seen_truths);
    let (code, output) = driver.join().unwrap();
    (seen_states, seen_truths, code, output)
}

/// Index of the recorded sample whose joint 0 the state carries (joint 0 rises strictly).
fn sample_index(recording: &Recording, s: &KinematicState) -> usize {
    let samples = recording.samples();
    let i = samples.partition_point(|r| r.joint_pos[0] < s.joint_pos[0] - 1e-9);
    assert!(
        i < samples.len() && (samples[i].joint_pos[0] - s.joint_pos[0]).abs() < 1e-9,
        "state joint 0 {} is not in the recording",
        s.joint_pos[0]
    );
    i
}

/// Checks that the published states and ground truth follow `recording`, sample by sample.
fn check_follows_recording(
    recording: &Recording,
    states: &[KinematicState],
    truths: &[GroundTruth],
    demo_id: u32,
) -> Vec<usize> {
    let psm = psm();
    assert!(states.len() > 1000, "only {} states observed", states.len());
    let indexes: Vec<usize> = states.iter().map(|s| sample_index(recording, s)).collect();
    for (s, &i) in states.iter().zip(&indexes) {
        let r = recording.sample(i);
        assert!(close(&s.joint_pos, &r.joint_pos, TOL), "sample {i}: q {:?} vs {:?}", s.joint_pos, r.joint_pos);
        assert!(close(&s.joint_pos_desired, &r.joint_pos_desired, TOL));
        assert!(close(&s.joint_effort, &r.joint_effort, TOL));
        assert!(
            close(&s.tip_pos_m, &fk_pos(&chain(&r.joint_pos)), 1e-12),
            "sample {i}: tip is not FK of the recorded joints"
        );
        assert!(close(&s.desired_pos_m, &fk_pos(&chain(&r.joint_pos_desired)), 1e-12));
        let f: [f64; 3] =
            psm.wrench_from_efforts(&chain(&r.joint_pos), &chain(&r.joint_effort), WrenchFrame::Base).force_n.into();
        assert!(close(&s.f_psm_n, &f, 1e-12), "sample {i}: F_PSM");
        assert!(
            s.has(kinematic_flags::MEASURED_VALID | kinematic_flags::SETPOINT_VALID | kinematic_flags::EFFORT_VALID)
        );
        assert_eq!(s.demo_id, demo_id);
    }
    // The right sample at the right time, at 1 kHz: sample i is published at epoch + i ms, and
    // every tick publishes one state (seq counts them), whatever the observer missed.
    let (s0, i0) = (&states[0], indexes[0]);
    for (s, &i) in states.iter().zip(&indexes) {
        let dt_ns = s.sample_ns - s0.sample_ns;
        assert_eq!(dt_ns, (i - i0) as u64 * 1_000_000, "sample {i} at {dt_ns} ns after sample {i0}");
        assert_eq!(dt_ns, (s.seq - s0.seq) * 1_000_000, "seq {} vs {}", s.seq, s0.seq);
        assert!(s.published_ns >= s.sample_ns);
    }
    // Ground truth: one per tick with the recorded sensor force at the same sample.
    assert!(truths.len() > 1000, "only {} ground-truth samples", truths.len());
    let by_time: std::collections::HashMap<u64, (usize, &KinematicState)> =
        states.iter().zip(&indexes).map(|(s, &i)| (s.sample_ns, (i, s))).collect();
    let mut matched = 0;
    for g in truths {
        let Some(&(i, s)) = by_time.get(&g.sample_ns) else {
            continue;
        };
        matched += 1;
        let r = recording.sample(i);
        let force = r.sensor_force_n.expect("recording has sensor force");
        assert!(
            close(&g.sensor_force_n, &force, TOL),
            "sample {i}: sensor force {:?} vs {:?}",
            g.sensor_force_n,
            force
        );
        assert_eq!(g.true_tip_pos_m, s.tip_pos_m);
        let norm = force.iter().map(|f| f * f).sum::<f64>().sqrt();
        assert_eq!(g.in_contact, u32::from(r.contact.unwrap_or(norm > 0.2)));
        assert_eq!(g.demo_id, demo_id);
    }
    assert!(matched > 1000, "only {matched} ground-truth samples matched a state");
    assert!(
        truths.iter().any(|g| g.in_contact == 1) && truths.iter().any(|g| g.in_contact == 0),
        "the run should cover contact and free motion"
    );
    indexes
}

fn replay_run(
    tag: &str,
    file_name: &str,
    format: &str,
    write: impl FnOnce(&Path),
) -> (PathBuf, Vec<KinematicState>, Vec<GroundTruth>) {
    let dir = scratch_dir(tag);
    let instance = unique_instance(tag);
    let file = dir.join(file_name);
    write(&file);
    // No repeat: sample i is exactly tick i, so "the right sample" is checkable without modulo.
    let config = write_config(
        &dir,
        "run.toml",
        &format!(
            "[run]\ninstance = \"{instance}\"\n[camera]\nsource = \"test-pattern\"\n[kinematics]\nsource = \"replay\"\nreplay.file = \"{file_name}\"\nreplay.format = \"{format}\"\nreplay.repeat = false\n"
        ),
    );
    let (states, truths, code, output) = run_and_observe(&config, &instance, 3.0);
    assert_eq!(code, 0, "{output}");
    assert!(!output.contains("panicked"), "{output}");
    assert!(output.contains("replaying"), "{output}");
    (dir, states, truths)
}

#[test]
fn labels_30hz_replay_publishes_the_recording_resampled_to_1khz_with_ground_truth() {
    let t0_s = 1234.5;
    let rows = 30 * 8; // 8 s, longer than the run: the replay never reaches its end
    let (dir, states, truths) =
        replay_run("labels", "labels_30hz.txt", "labels-30hz", |p| write_labels_30hz(p, t0_s, rows));
    let recording = replay::read_labels_30hz(&dir.join("labels_30hz.txt")).unwrap();
    assert_eq!(recording.len(), (rows - 1) * 100 / 3 + 1, "1 kHz grid over the rows' span");
    let indexes = check_follows_recording(&recording, &states, &truths, u32::MAX);
    // Independently of the parser: samples that fall on a row (every 100 ms = 3 rows) carry that
    // row's values exactly; those between rows lie between their neighbours.
    let mut on_rows = 0;
    for (s, &i) in states.iter().zip(&indexes) {
        if i % 100 == 0 {
            let (q, q_des, effort, _) = demo_joints((i / 100 * 3) as f64 / 30.0);
            assert!(
                close(&s.joint_pos, &q, 1e-9)
                    && close(&s.joint_pos_desired, &q_des, 1e-9)
                    && close(&s.joint_effort, &effort, 1e-9),
                "sample {i} is not row {}",
                i / 100 * 3
            );
            on_rows += 1;
        }
    }
    assert!(on_rows >= 5, "only {on_rows} observed samples fell on a row");
    for g in &truths {
        // Linear interpolation of the force never leaves the range of the recorded rows.
        assert!(g.sensor_force_n[2] >= -1e-12 && g.sensor_force_n[2] <= 2.0 + 1e-12);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn kinematics_csv_replay_publishes_each_recorded_sample_with_ground_truth() {
    let samples = 8000;
    let (dir, states, truths) =
        replay_run("kcsv", "demo.csv", "kinematics-csv", |p| write_kinematics_csv(p, 50.0, samples));
    let recording = replay::read_kinematics_csv(&dir.join("demo.csv")).unwrap();
    assert_eq!(recording.len(), samples);
    let indexes = check_follows_recording(&recording, &states, &truths, 11);
    // Independently of the reader: the state of sample i is the generator's sample i.
    for (s, &i) in states.iter().zip(&indexes).step_by(97) {
        let (q, _, _, _) = demo_joints(i as f64 / 1000.0);
        assert!(close(&s.joint_pos, &q, TOL), "sample {i}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------------
// Any streamer period: the same motion streamed at 1 ms and at 10 ms, the force commanded from
// each, compared.

/// The motion at motion time `tau_s`: joints, and the body force their efforts are made from.
/// Slow enough for the output shaping (200 N/s) never to bind.
fn period_motion(tau_s: f64) -> ([f64; 6], Vector3<f64>) {
    let w = std::f64::consts::PI; // 0.5 Hz
    let press = (w * tau_s).sin().max(0.0);
    let q = [
        0.1 + 0.2 * (w * tau_s).sin(),
        -0.15 + 0.1 * (0.5 * w * tau_s).sin(),
        0.12 + 0.01 * press,
        0.2,
        -0.1 + 0.2 * (1.5 * w * tau_s).sin(),
        0.15,
    ];
    (q, Vector3::new(0.5 * (0.5 * w * tau_s).sin(), -0.3, 2.0 * press))
}

/// How a run's streamer lays out its datagrams.
#[derive(Clone, Copy, Debug)]
enum Layout {
    /// sawSocketStreamer 1.2.0 with dVRK 2.x: one datagram per read command, CRTK names.
    PerCommandCrtk,
    /// sawSocketStreamer 1.0.0/1.1.0 with dVRK 1.x: one datagram per period, cisst names.
    CombinedCisst,
}

/// One period's datagrams, keys sorted and no spaces like jsoncpp's FastWriter.
fn streamer_datagrams(layout: Layout, q: &[f64; 6], effort: &[f64; 6], timestamp_s: f64) -> Vec<String> {
    let body = |names: &str, position: &[f64], effort: &[f64]| {
        format!(
            r#"{{"AutomaticTimestamp":false,"Effort":{effort:?},"Name":{names},"Position":{position:?},"Timestamp":{timestamp_s:?},"Valid":true,"Velocity":{:?}}}"#,
            vec![0.0; position.len()]
        )
    };
    let chain = body(JOINT_NAMES, q, effort);
    let jaw = body(r#"["jaw"]"#, &[0.3], &[0.02]);
    match layout {
        Layout::PerCommandCrtk => {
            vec![format!("{{\"jaw/measured_js\":{jaw}}}\n"), format!("{{\"measured_js\":{chain}}}\n")]
        }
        Layout::CombinedCisst => vec![format!("{{\"GetStateJaw\":{jaw},\"GetStateJoint\":{chain}}}\n")],
    }
}

struct PeriodRun {
    /// Force ticks in the measurement window, and those with kinematics stale (or none yet).
    window_ticks: usize,
    stale_ticks: usize,
    /// Stale ticks while the streamer was sending (not explained by a pause of the sender).
    unexplained_stale_ticks: usize,
    /// (motion time s, commanded force N) per tick in the window.
    force: Vec<(f64, [f64; 3])>,
    kinematics: serde_json::Value,
    force_synthesis: serde_json::Value,
    output: String,
}

/// Motion time window compared (s): after the period estimate settles, before the motion ends.
const WINDOW_S: (f64, f64) = (0.5, 3.5);

/// Runs the pipeline with F_PSM commanded while a thread streams `period_motion` every
/// `period_ms` in `layout`, stamped with the send time like an arm's state table; the motion
/// starts once the service has measured the period, so both runs are compared on motion time.
fn streamer_period_run(tag: &str, period_ms: u64, layout: Layout) -> PeriodRun {
    use haptics_runtime::clock;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    let dir = scratch_dir(tag);
    let instance = unique_instance(tag);
    let (report, record) = (dir.join("report"), dir.join("ticks.csv"));
    let port = free_udp_port();
    let target: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let config = write_config(
        &dir,
        "udp.toml",
        &format!(
            "[run]\ninstance = \"{instance}\"\n[camera]\nsource = \"test-pattern\"\n[kinematics]\nsource = \"udp\"\nudp.bind = \"{target}\"\n[force.estimator]\nmethod = \"F_PSM\"\n"
        ),
    );
    let mut service = Launched::start_bin(
        "haptics",
        &[
            "run",
            "--config",
            config.to_str().unwrap(),
            "--report",
            report.to_str().unwrap(),
            "--record",
            record.to_str().unwrap(),
        ],
    );
    let go_ns = Arc::new(AtomicU64::new(0));
    let stop = Arc::new(AtomicBool::new(false));
    let sender = {
        let (go_ns, stop) = (go_ns.clone(), stop.clone());
        std::thread::spawn(move || {
            let socket = UdpSocket::bind("127.0.0.1:0").expect("bind sender");
            let psm = psm();
            let start_ns = clock::now_ns();
            let period_ns = period_ms * 1_000_000;
            let mut sent_ns = Vec::with_capacity((60_000 / period_ms) as usize);
            // Bounded: the test stops it long before, this only ends a forgotten sender.
            for k in 0..(60_000 / period_ms) {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                clock::sleep_until_ns(start_ns + k * period_ns);
                let now = clock::now_ns();
                let go = go_ns.load(Ordering::Relaxed);
                let tau_s = if go == 0 { 0.0 } else { now.saturating_sub(go) as f64 / 1e9 };
                let (q, f_body) = period_motion(tau_s);
                let effort = psm.efforts_from_wrench(&q, &f_body, &Vector3::zeros());
                for d in streamer_datagrams(layout, &q, &effort, 1000.0 + (now - start_ns) as f64 / 1e9) {
                    let _ = socket.send_to(d.as_bytes(), target);
                }
                sent_ns.push(clock::now_ns());
            }
            sent_ns
        })
    };
    service.wait_for("streamer period", Duration::from_secs(60));
    let go = clock::now_ns();
    go_ns.store(go, Ordering::Relaxed);
    // The motion runs to the end of the window and a little beyond; the record says what happened.
    clock::sleep_until_ns(go + ((WINDOW_S.1 + 0.3) * 1e9) as u64);
    stop.store(true, Ordering::Relaxed);
    let sent_ns = sender.join().expect("sender");
    let (code, output) = service.stop(Duration::from_secs(30));
    assert_eq!(code, 0, "{output}");
    assert!(!output.contains("panicked"), "{output}");

    let text = std::fs::read_to_string(&record).expect("tick record");
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let col = |name: &str| header.iter().position(|c| *c == name).unwrap_or_else(|| panic!("no {name} column"));
    let (deadline, faults, fx) = (col("deadline_ns"), col("faults"), col("force_x_n"));
    use haptics_runtime::contract::fault_flags::{KINEMATICS_STALE, NO_KINEMATICS_YET};
    let mut run = PeriodRun {
        window_ticks: 0,
        stale_ticks: 0,
        unexplained_stale_ticks: 0,
        force: Vec::new(),
        kinematics: serde_json::from_slice(&std::fs::read(report.join("kinematics.json")).unwrap()).unwrap(),
        force_synthesis: serde_json::from_slice(&std::fs::read(report.join("force-synthesis.json")).unwrap()).unwrap(),
        output,
    };
    for line in lines {
        let cells: Vec<&str> = line.split(',').collect();
        let tau_s = (cells[deadline].parse::<u64>().unwrap() as f64 - go as f64) / 1e9;
        if !(WINDOW_S.0..=WINDOW_S.1).contains(&tau_s) {
            continue;
        }
        run.window_ticks += 1;
        if cells[faults].parse::<u32>().unwrap() & (KINEMATICS_STALE | NO_KINEMATICS_YET) != 0 {
            run.stale_ticks += 1;
            // Stale is right when the streamer itself (this test's sender, descheduled on a
            // loaded machine) sent nothing for longer than the staleness bound: 3 periods,
            // at least 5 ms. Only the other stale ticks count against the runtime.
            let tick_ns = cells[deadline].parse::<u64>().unwrap();
            let last_sent = sent_ns[..sent_ns.partition_point(|&t| t <= tick_ns)].last().copied().unwrap_or(0);
            let bound_ns = (3 * period_ms * 1_000_000).max(5_000_000);
            if tick_ns.saturating_sub(last_sent) <= bound_ns {
                run.unexplained_stale_ticks += 1;
            }
        }
        let f = [0, 1, 2].map(|a| cells[fx + a].parse::<f64>().unwrap());
        run.force.push((tau_s, f));
    }
    let _ = std::fs::remove_dir_all(&dir);
    run
}

/// `series` (sorted by time) linearly interpolated at `t`.
fn force_at(series: &[(f64, [f64; 3])], t: f64) -> Option<[f64; 3]> {
    let i = series.partition_point(|(s, _)| *s < t);
    let (a, b) = (series.get(i.checked_sub(1)?)?, series.get(i)?);
    let w = (t - a.0) / (b.0 - a.0);
    Some([0, 1, 2].map(|k| a.1[k] + (b.1[k] - a.1[k]) * w))
}

/// The acceptance figures of issue B: at a 10 ms streamer period a run has < 1 % stale ticks and
/// commands F_PSM within 5 % (RMS, relative) of the 1 ms case on the same motion. Run with
/// `--nocapture` to see the figures.
#[test]
fn a_10ms_streamer_is_upsampled_to_1khz_with_few_stale_ticks_and_the_force_of_a_1ms_one() {
    let fast = streamer_period_run("p1ms", 1, Layout::PerCommandCrtk);
    let slow = streamer_period_run("p10ms", 10, Layout::CombinedCisst);
    let psm = psm();
    for (name, run, period_us) in [("1 ms", &fast, 1000.0), ("10 ms", &slow, 10_000.0)] {
        assert!(run.window_ticks > 2500, "{name}: only {} ticks in the window", run.window_ticks);
        let k = &run.kinematics["counters"];
        let measured = k["udp_period_us"].as_f64().unwrap();
        assert!((measured - period_us).abs() < 0.15 * period_us, "{name}: measured period {measured} µs; {k}");
        assert_eq!(k["udp_rejected"], 0, "{name}: {k}");
        let logged = run.output.lines().find_map(|l| l.split("streamer period ").nth(1)).expect("period logged");
        let logged_ms: f64 = logged.split(' ').next().unwrap().parse().unwrap();
        // The logged figure is the first estimate: the median of the first intervals of this
        // test's sender, which a loaded machine deschedules and then lets send a burst (0.03 ms
        // logged for the 1 ms sender at load 9). So only its presence and sign are checked; the
        // measured period above is the settled one.
        assert!(logged_ms > 0.0 && logged_ms.is_finite(), "{name}: logged {logged}");
        // Every published state is new to force-synthesis: nothing is rejected as a repeat.
        let f = &run.force_synthesis["counters"];
        assert_eq!(f["inputs_rejected"], 0, "{name}: {f}");
        let stale = run.stale_ticks as f64 / run.window_ticks as f64;
        let truth_rms = rms(run.force.iter().map(|(t, c)| {
            let (q, f_body) = period_motion(*t);
            let truth = psm.forward(&q).rotation * f_body;
            [c[0] - truth.x, c[1] - truth.y, c[2] - truth.z]
        }));
        eprintln!(
            "{name} streamer: {} of {} ticks stale ({:.3} %), commanded F_PSM vs the motion's own force: RMS {truth_rms:.4} N; period measured {measured} µs, states fresh {} / interpolated {}",
            run.stale_ticks,
            run.window_ticks,
            100.0 * stale,
            k["udp_states_fresh"],
            k["udp_states_interpolated"]
        );
        // The target is the 10 ms case's; at 1 ms the 5 ms floor meets the scheduling jitter of
        // a loaded machine, so only a sanity bound.
        let bound = if period_us > 5000.0 { 0.01 } else { 0.05 };
        let unexplained = run.unexplained_stale_ticks as f64 / run.window_ticks as f64;
        assert!(
            unexplained < bound,
            "{name}: {:.2} % stale ticks while the streamer was sending ({:.2} % in all)",
            100.0 * unexplained,
            100.0 * stale
        );
    }
    let k = &slow.kinematics["counters"];
    assert!(k["udp_states_interpolated"].as_u64().unwrap() > 5 * k["udp_states_fresh"].as_u64().unwrap(), "{k}");

    let diffs: Vec<[f64; 3]> = slow
        .force
        .iter()
        .filter_map(|(t, f10)| force_at(&fast.force, *t).map(|f1| [f10[0] - f1[0], f10[1] - f1[1], f10[2] - f1[2]]))
        .collect();
    assert!(diffs.len() > 2500, "only {} ticks to compare", diffs.len());
    let reference = rms(fast.force.iter().map(|(_, f)| *f));
    let difference = rms(diffs.iter().copied());
    let relative = difference / reference;
    eprintln!(
        "commanded F_PSM, 10 ms vs 1 ms on the same motion: RMS difference {difference:.4} N = {:.2} % of the 1 ms RMS {reference:.4} N ({} ticks)",
        100.0 * relative,
        diffs.len()
    );
    assert!(relative < 0.05, "F_PSM at 10 ms differs from 1 ms by {:.2} %", 100.0 * relative);
}

fn rms(v: impl Iterator<Item = [f64; 3]>) -> f64 {
    let (sum, n) = v.fold((0.0, 0usize), |(s, n), f| (s + f[0] * f[0] + f[1] * f[1] + f[2] * f[2], n + 1));
    (sum / n.max(1) as f64).sqrt()
}

// ---------------------------------------------------------------------------------------------
// A run that gets no usable input says so, and fails.

#[test]
fn a_run_without_usable_datagrams_warns_with_the_reasons_and_fails() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    let dir = scratch_dir("noinput");
    let instance = unique_instance("noinput");
    let port = free_udp_port();
    let target: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let config = write_config(
        &dir,
        "udp.toml",
        &format!(
            "[run]\ninstance = \"{instance}\"\n[camera]\nsource = \"test-pattern\"\n[kinematics]\nsource = \"udp\"\nudp.bind = \"{target}\"\n[force.estimator]\nmethod = \"F_PSM\"\n"
        ),
    );
    // A misconfigured streamer: 7 chain joints (an MTM's measured_js), every 100 ms.
    let stop = Arc::new(AtomicBool::new(false));
    let sender = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let socket = UdpSocket::bind("127.0.0.1:0").expect("bind sender");
            for k in 0..600 {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let d = js("measured_js", &[0.1; 7], &[0.0; 7], 10.0 + k as f64 * 0.1);
                let _ = socket.send_to(d.as_bytes(), target);
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };
    let mut run = Launched::start(&["run", "--config", config.to_str().unwrap(), "--duration", "4"]);
    let warning = run.wait_for("no usable measured_js", Duration::from_secs(60));
    assert!(
        warning.contains("warning")
            && warning.contains(&format!("on {target} in the first 2.0 s"))
            && warning.contains("messages_applied=0")
            && warning.contains("wrong_joint_count="),
        "{warning}"
    );
    let (code, output) = run.finish(Duration::from_secs(60));
    stop.store(true, Ordering::Relaxed);
    sender.join().expect("sender");
    assert_ne!(code, 0, "{output}");
    assert!(
        output.contains(&format!(
            "no KinematicState was published in this run: no usable measured_js arrived on {target}"
        )),
        "{output}"
    );
    assert!(output.contains("kinematics (exit code 1)"), "the launcher names the failed service:\n{output}");
    assert!(!output.contains("panicked"), "{output}");
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------------
// A recording with a time jump is refused, naming file and line, instead of crashing a service.

#[test]
fn a_labels_file_with_a_time_jump_is_refused_naming_file_and_line() {
    let dir = scratch_dir("jump");
    let instance = unique_instance("jump");
    let file = dir.join("labels_30hz.txt");
    write_labels_30hz(&file, 50.0, 60);
    // From line 41 on, the clock jumps 10⁶ s (an hour of this would be 3.6 M samples; 10⁶ s,
    // a billion — before, an abort on allocation).
    let text = std::fs::read_to_string(&file).unwrap();
    let shifted: Vec<String> = text
        .lines()
        .enumerate()
        .map(|(i, l)| {
            if i < 40 {
                return l.to_owned();
            }
            let (t, rest) = l.split_once(',').unwrap();
            format!("{:?},{rest}", t.parse::<f64>().unwrap() + 1e6)
        })
        .collect();
    std::fs::write(&file, shifted.join("\n") + "\n").unwrap();
    let config = write_config(
        &dir,
        "run.toml",
        &format!(
            "[run]\ninstance = \"{instance}\"\n[camera]\nsource = \"test-pattern\"\n[kinematics]\nsource = \"replay\"\nreplay.file = \"labels_30hz.txt\"\nreplay.format = \"labels-30hz\"\n"
        ),
    );
    let (code, output) = Launched::start(&["run", "--config", config.to_str().unwrap(), "--duration", "3"])
        .finish(Duration::from_secs(60));
    assert_ne!(code, 0, "{output}");
    assert!(output.contains("labels_30hz.txt:41: column `0 (time)`: time jumps"), "{output}");
    assert!(!output.contains("panicked") && !output.contains("memory allocation"), "{output}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The last joint positions a fixture's datagrams set (`measured_js` / `GetStateJoint`).
fn fixture_last_position(datagrams: &[&str]) -> [f64; 6] {
    let mut last = None;
    for d in datagrams {
        let v: serde_json::Value = serde_json::from_str(d).expect("fixture line is JSON");
        for key in ["measured_js", "GetStateJoint"] {
            if let Some(p) = v[key]["Position"].as_array() {
                let q: Vec<f64> = p.iter().map(|x| x.as_f64().unwrap()).collect();
                last = Some(<[f64; 6]>::try_from(&q[..6]).unwrap());
            }
        }
    }
    last.expect("the fixture sets joint positions")
}

/// Every shipped streamer fixture (sawSocketStreamer 1.0.0 / 1.1.0 combined datagrams, 1.2.0
/// per-command datagrams; dVRK 1.x cisst names and 2.x CRTK names), sent byte for byte to a real
/// `haptics run` (one run per fixture, in parallel), becomes published kinematics; the only
/// rejections are the reads the fixture itself marks `"Valid":false`.
#[test]
fn every_shipped_streamer_fixture_flows_through_haptics_run() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/sawsocketstreamer");
    let mut names: Vec<PathBuf> = std::fs::read_dir(&fixtures)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "jsonl"))
        .collect();
    names.sort();
    assert!(names.len() >= 4, "fixtures: {names:?}");
    std::thread::scope(|scope| {
        for path in &names {
            scope.spawn(move || replay_fixture(path));
        }
    });
}

fn replay_fixture(path: &Path) {
    let name = path.file_name().unwrap().to_string_lossy().into_owned();
    let text = std::fs::read_to_string(path).unwrap();
    // One datagram per line, its trailing newline kept (FastWriter ends each with one).
    let datagrams: Vec<&str> = text.split_inclusive('\n').collect();
    let want = fixture_last_position(&datagrams);
    let marked_invalid = text.matches("\"Valid\":false").count() as u64;
    let tag = "fixture";
    let dir = scratch_dir(tag);
    let instance = unique_instance(tag);
    let report = dir.join("report");
    let endpoint = Endpoint::open(&instance, "fixture-test").unwrap();
    let mut log = StateLog { sub: endpoint.subscriber::<KinematicState>().unwrap(), all: Vec::new() };
    let target: SocketAddr = format!("127.0.0.1:{}", free_udp_port()).parse().unwrap();
    let config = write_config(
        &dir,
        "udp.toml",
        &format!(
            "[run]\ninstance = \"{instance}\"\n[camera]\nsource = \"test-pattern\"\n[kinematics]\nsource = \"udp\"\nudp.bind = \"{target}\"\n[force.estimator]\nmethod = \"F_PSM\"\n"
        ),
    );
    let mut run = Launched::start(&["run", "--config", config.to_str().unwrap(), "--report", report.to_str().unwrap()]);
    // The kinematics socket is bound before its service says READY.
    run.wait_for("all services ready", Duration::from_secs(120));
    let sender = UdpSocket::bind("127.0.0.1:0").unwrap();
    for d in &datagrams {
        sender.send_to(d.as_bytes(), target).unwrap();
        std::thread::sleep(Duration::from_millis(10)); // the streamer's shipped period
    }
    let seen = log.wait_for(Duration::from_secs(20), |s| close(&s.joint_pos[..6], &want, 1e-9));
    let (code, output) = run.stop(Duration::from_secs(30));
    assert!(seen.is_some(), "{name}: no published state with the fixture's joints {want:?}:\n{output}");
    assert_eq!(code, 0, "{name}:\n{output}");
    let k: serde_json::Value = serde_json::from_slice(&std::fs::read(report.join("kinematics.json")).unwrap()).unwrap();
    let k = &k["counters"];
    assert_eq!(k["udp_rejected"].as_u64(), Some(marked_invalid), "{name}: {k}");
    assert_eq!(k["udp_rejected_invalid"].as_u64(), Some(marked_invalid), "{name}: {k}");
    assert!(k["udp_messages_applied"].as_u64().unwrap() >= 1, "{name}: {k}");
    assert!(k["kinematics_published"].as_u64().unwrap() >= 1, "{name}: {k}");
    drop(log);
    drop(endpoint);
    let _ = std::fs::remove_dir_all(&dir);
}
