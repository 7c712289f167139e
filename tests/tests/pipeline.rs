//! End to end: the real launcher and the four service processes over iceoryx2.

use haptics_runtime::contract::{ForceCommand, KinematicState, VisionEstimate};
use haptics_runtime::transport::Endpoint;
use haptics_tests::{Launched, pid_in, scratch_dir, unique_instance, write_config, write_palpation_recording};
use std::path::Path;
use std::time::Duration;

fn replay_config(dir: &Path, instance: &str) -> std::path::PathBuf {
    write_palpation_recording(&dir.join("demo.csv"), 10_000, Some(7));
    write_config(
        dir,
        "run.toml",
        &format!(
            "[run]\ninstance = \"{instance}\"\n[camera]\nsource = \"test-pattern\"\n[kinematics]\nsource = \"replay\"\nreplay.file = \"demo.csv\"\n"
        ),
    )
}

#[derive(Default)]
struct Observed {
    commands: Vec<ForceCommand>,
    estimates: Vec<VisionEstimate>,
    states: Vec<KinematicState>,
}

#[test]
fn frames_estimates_kinematics_and_commands_flow_across_processes_and_sigterm_ends_at_zero() {
    let dir = scratch_dir("flow");
    let instance = unique_instance("flow");
    let config = replay_config(&dir, &instance);
    let report = dir.join("report");

    // The launcher is driven from a thread; this thread observes the run in the same instance
    // (iceoryx2 ports are not Send), draining as it goes.
    let endpoint = Endpoint::open(&instance, "observer").unwrap();
    let commands = endpoint.subscriber::<ForceCommand>().unwrap();
    let estimates = endpoint.subscriber::<VisionEstimate>().unwrap();
    let states = endpoint.subscriber::<KinematicState>().unwrap();
    let record = dir.join("ticks.csv");
    let args = [
        "run".to_owned(),
        "--config".into(),
        config.to_str().unwrap().into(),
        "--report".into(),
        report.to_str().unwrap().into(),
        "--record".into(),
        record.to_str().unwrap().into(),
    ];
    let driver = std::thread::spawn(move || {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let mut run = Launched::start(&args);
        let mut pids = Vec::new();
        for service in ["kinematics", "camera-ingest", "vision-inference", "force-synthesis"] {
            pids.push(pid_in(&run.wait_for(&format!("started {service}"), Duration::from_secs(30))));
        }
        run.wait_for("all services ready", Duration::from_secs(60));
        std::thread::sleep(Duration::from_secs(3));
        run.signal(libc::SIGTERM);
        let (code, output) = run.finish(Duration::from_secs(30));
        (pids, code, output)
    });
    let mut seen = Observed::default();
    let drain = |seen: &mut Observed| {
        commands.drain(|c| seen.commands.push(*c)).unwrap();
        estimates.drain(|e| seen.estimates.push(*e)).unwrap();
        states.drain(|s| seen.states.push(*s)).unwrap();
    };
    while !driver.is_finished() {
        drain(&mut seen);
        std::thread::sleep(Duration::from_micros(500));
    }
    drain(&mut seen);
    let (pids, code, output) = driver.join().unwrap();
    assert_eq!(code, 0, "launcher output:\n{output}");

    // Four distinct processes, none of them the test.
    let mut unique = pids.clone();
    unique.sort();
    unique.dedup();
    assert_eq!(unique.len(), 4, "pids {pids:?}");
    assert!(!pids.contains(&(std::process::id() as i32)));

    // Commands: consecutive tick numbers, monotonic deadlines, ~1 ms apart; the last is zero.
    assert!(seen.commands.len() > 1000, "only {} commands observed", seen.commands.len());
    for pair in seen.commands.windows(2) {
        assert!(pair[1].tick_seq > pair[0].tick_seq, "tick seq went back: {} → {}", pair[0].tick_seq, pair[1].tick_seq);
        assert_eq!(pair[1].deadline_ns - pair[0].deadline_ns, (pair[1].tick_seq - pair[0].tick_seq) * 1_000_000);
        assert!(pair[0].published_ns >= pair[0].deadline_ns);
    }
    let last = seen.commands.last().unwrap();
    assert_eq!(last.force_n, [0.0; 3], "last command after SIGTERM must be zero");
    // The commands used real inputs: kinematics from the replay, frames that vision processed.
    let with_frame = seen.commands.iter().filter(|c| c.frame_capture_ns != 0).count();
    let with_kin = seen.commands.iter().filter(|c| c.kinematics_sample_ns != 0).count();
    assert!(with_frame > seen.commands.len() / 2, "{with_frame} commands used a frame");
    assert!(with_kin > seen.commands.len() / 2, "{with_kin} commands used kinematics");
    for c in seen.commands.iter().filter(|c| c.kinematics_sample_ns != 0) {
        assert!(c.kinematics_sample_ns <= c.published_ns);
        assert!(c.frame_capture_ns <= c.published_ns);
    }
    // Some command used a frame whose estimate we saw, with consistent timestamps.
    assert!(seen.estimates.len() > 30, "{} estimates", seen.estimates.len());
    for e in &seen.estimates {
        assert!(e.frame_capture_ns <= e.received_ns && e.received_ns <= e.published_ns, "{e:?}");
    }
    for pair in seen.estimates.windows(2) {
        assert!(pair[1].frame_seq > pair[0].frame_seq);
    }
    let estimate_frames: std::collections::HashSet<u64> = seen.estimates.iter().map(|e| e.frame_capture_ns).collect();
    assert!(seen.commands.iter().any(|c| estimate_frames.contains(&c.frame_capture_ns)));
    // Kinematics: increasing seq and sample times, demo id from the recording.
    assert!(seen.states.len() > 1000);
    for pair in seen.states.windows(2) {
        assert!(pair[1].seq > pair[0].seq && pair[1].sample_ns > pair[0].sample_ns);
    }
    assert!(seen.states.iter().all(|s| s.demo_id == 7));

    // Reports: summary.json with stable stage names; the HdrHistogram logs decode.
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(report.join("summary.json")).unwrap()).unwrap();
    for stage in [
        "camera.produce",
        "transport.frame",
        "vision.total",
        "transport.estimate",
        "kinematics.compute",
        "transport.kinematics",
        "force.tick_compute",
        "force.tick_lateness",
        "e2e.capture_to_force",
        "e2e.sample_to_command",
    ] {
        let count = summary["stages"][stage]["count"].as_u64().unwrap_or(0);
        assert!(count > 0, "stage {stage} empty in {summary}");
        for key in ["p50_ns", "p90_ns", "p99_ns", "p999_ns", "max_ns"] {
            assert!(summary["stages"][stage][key].is_u64(), "{stage}.{key}");
        }
    }
    let counters = &summary["counters"];
    let ticks = counters["force_ticks"].as_u64().unwrap();
    assert_eq!(ticks, counters["force_ticks_on_time"].as_u64().unwrap() + counters["late_ticks"].as_u64().unwrap());
    assert_eq!(last.tick_seq + 1, ticks, "the last command is the last tick");
    assert_eq!(counters["last_command_zero"], 1);
    // The real loop, under a counting allocator: nothing of ours allocates on the hot path.
    assert_eq!(counters["hot_path_allocations"], 0, "the force loop's hot path allocated");
    assert_eq!(counters["transport_receive_allocations"], 0, "receiving allocated with no producer restarted");
    assert_eq!(counters["frame_read_in_shared_memory"], 1, "vision must read the frame in place in /dev/shm");
    for service in ["kinematics", "camera-ingest", "vision-inference", "force-synthesis"] {
        let bytes = std::fs::read(report.join(format!("{service}.hlog"))).unwrap();
        let hists = haptics_runtime::latency::read_hlog(&bytes).unwrap();
        assert!(!hists.is_empty(), "{service}.hlog has no histograms");
    }
    // The recording: one row per tick, none dropped, the header names every method's columns,
    // and the last row is the zero command.
    let text = std::fs::read_to_string(&record).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    for col in ["tick_seq", "force_z_n", "C_V-K_PSM_z_n", "F_PSM_z_n", "sensor_z_n", "contact_probability"] {
        assert!(header.contains(&col), "recording lacks {col}");
    }
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len() as u64, ticks, "one row per tick");
    assert_eq!(counters["records_dropped"], 0);
    assert!(rows.iter().all(|r| r.len() == header.len()));
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let last_row = rows.last().unwrap();
    for axis in ["force_x_n", "force_y_n", "force_z_n"] {
        assert_eq!(last_row[col(axis)].parse::<f64>().unwrap(), 0.0);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn kill_9_of_a_service_stops_the_run_naming_it_and_the_next_run_starts_cleanly() {
    let dir = scratch_dir("kill");
    let instance = unique_instance("kill");
    let config = replay_config(&dir, &instance);
    let mut run = Launched::start(&["run", "--config", config.to_str().unwrap()]);
    let kin_pid = pid_in(&run.wait_for("started kinematics", Duration::from_secs(30)));
    run.wait_for("all services ready", Duration::from_secs(60));
    // SAFETY: SIGKILL to the kinematics process the launcher printed.
    unsafe { libc::kill(kin_pid, libc::SIGKILL) };
    let (code, output) = run.finish(Duration::from_secs(30));
    assert_ne!(code, 0, "{output}");
    assert!(output.contains("service kinematics") && output.contains("died"), "{output}");

    // A crashed run: every process killed at once leaves dead nodes in shared memory.
    let mut run = Launched::start(&["run", "--config", config.to_str().unwrap()]);
    let mut pids = vec![run.child.id() as i32];
    for service in ["kinematics", "camera-ingest", "vision-inference", "display-output", "force-synthesis"] {
        pids.push(pid_in(&run.wait_for(&format!("started {service}"), Duration::from_secs(30))));
    }
    run.wait_for("all services ready", Duration::from_secs(60));
    for pid in &pids {
        // SAFETY: SIGKILL to processes this test started.
        unsafe { libc::kill(*pid, libc::SIGKILL) };
    }
    let _ = run.finish(Duration::from_secs(30));
    wait_until_gone(&pids[1..]);

    // Same instance again, no manual clean-up: the stale resources are removed, the run succeeds.
    let run = Launched::start(&["run", "--config", config.to_str().unwrap(), "--duration", "1.5"]);
    let (code, output) = run.finish(Duration::from_secs(60));
    assert_eq!(code, 0, "{output}");
    assert!(output.contains("removed stale shared memory"), "{output}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Waits (bounded) until the processes are gone; orphans are reaped by init, not by us.
fn wait_until_gone(pids: &[i32]) {
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    // SAFETY: signal 0 only checks whether the process exists.
    while pids.iter().any(|p| unsafe { libc::kill(*p, 0) } == 0) {
        assert!(std::time::Instant::now() < deadline, "killed services still alive");
        std::thread::sleep(Duration::from_millis(10));
    }
}
