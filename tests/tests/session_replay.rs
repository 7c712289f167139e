//! End to end: a recorded benchtop session (the twin's exported video frames with their capture
//! times, and its 1 kHz kinematics) replays as a whole through `haptics run`, with frames and
//! kinematics on one clock.

use haptics_runtime::contract::{KinematicState, VisionEstimate};
use haptics_runtime::transport::Endpoint;
use haptics_tests::{bin_dir, run_observed, scratch_dir, small_scenario, unique_instance, write_config};
use std::process::Command;
use std::time::Duration;

#[test]
fn exported_video_and_kinematics_replay_together_on_one_clock() {
    let dir = scratch_dir("session");
    let scenario = small_scenario(&dir);
    let data = dir.join("data");
    let out = Command::new(bin_dir().join("haptics"))
        .args(["dataset", "export", "--scenario", scenario.to_str().unwrap(), "--demos", "2", "--every-nth-frame", "3"])
        .arg("--out")
        .arg(&data)
        .output()
        .unwrap();
    assert!(out.status.success(), "export failed: {}", String::from_utf8_lossy(&out.stderr));
    let demo = data.join("demo_002");
    let frame_times: Vec<f64> = {
        let text = std::fs::read_to_string(demo.join("frames.csv")).unwrap();
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        let (t, l) = (
            header.iter().position(|c| *c == "time_s").unwrap(),
            header.iter().position(|c| *c == "left_image").unwrap(),
        );
        lines
            .map(|r| r.split(',').collect::<Vec<_>>())
            .filter(|c| !c[l].is_empty())
            .map(|c| c[t].parse().unwrap())
            .collect()
    };
    assert!(frame_times.len() > 50, "{} frames exported", frame_times.len());

    let instance = unique_instance("session");
    let config = write_config(
        &dir,
        "session.toml",
        &format!(
            "[run]\ninstance = \"{instance}\"\n[camera]\nsource = \"image-sequence\"\nimage_sequence.frames = \"data/demo_002/frames.csv\"\n\
             [kinematics]\nsource = \"replay\"\nreplay.file = \"data/demo_002/kinematics.csv\"\nreplay.repeat = false\n"
        ),
    );
    let endpoint = Endpoint::open(&instance, "observer").unwrap();
    let estimates = endpoint.subscriber::<VisionEstimate>().unwrap();
    let states = endpoint.subscriber::<KinematicState>().unwrap();
    let (mut seen_estimates, mut seen_states) = (Vec::new(), Vec::new());
    let (code, output) = run_observed(
        &["run", "--config", config.to_str().unwrap(), "--duration", "4"],
        Duration::from_secs(90),
        Duration::from_micros(500),
        || {
            estimates.drain(|e| seen_estimates.push(*e)).unwrap();
            states.drain(|s| seen_states.push(*s)).unwrap();
        },
    );
    assert_eq!(code, 0, "{output}");
    assert!(
        seen_estimates.len() > 20 && seen_states.len() > 1000,
        "{} estimates, {} states",
        seen_estimates.len(),
        seen_states.len()
    );

    // One clock: the first kinematic sample of the recording (time 0) and the frame recorded at
    // time t are t apart on the monotonic clock; contact comes from the recording's sensor.
    let t0_ns = seen_states.iter().map(|s| s.sample_ns).min().unwrap();
    let first_state_seq = seen_states.iter().map(|s| s.seq).min().unwrap();
    let epoch_ns = t0_ns - first_state_seq * 1_000_000;
    for e in &seen_estimates {
        let recorded_s = frame_times[e.frame_seq as usize];
        let offset_s = (e.frame_capture_ns - epoch_ns) as f64 * 1e-9;
        assert!(
            (offset_s - recorded_s).abs() < 1e-6,
            "frame {} captured at {offset_s} s, recorded at {recorded_s} s",
            e.frame_seq
        );
        assert!(
            e.flags & haptics_runtime::contract::vision_flags::CONTACT_VALID != 0,
            "no contact from the recording's sensor"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
