#![allow(clippy::unwrap_used, clippy::expect_used, reason = "a failed unwrap in a test is a failed test")]
//! Fault injection through the real `haptics run --record FILE` on the ground-truth benchmark
//! config: kill -9 and SIGSTOP of each producer, kill -9 of force-synthesis, and a fault-free run.
//!
//! The fault instant is when the test sent the signal, read with CLOCK_MONOTONIC (the clock the
//! services stamp their messages with). From the recording: detection is the first tick that
//! carries the producer's liveness bit, zero is the first tick from which every command is
//! exactly zero; both are measured by the tick's `published_ns`.
//!
//! The runs are serialised (one at a time), so the 2-core CI machine measures one pipeline.

use haptics_runtime::contract::{ForceCommand, fault_flags};
use haptics_runtime::transport::Endpoint;
use haptics_tests::{Launched, pid_in, rig_schedule_for_the_1_khz_path, scratch_dir, unique_instance, write_config};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

static SERIAL: Mutex<()> = Mutex::new(());

const SERVICES: [&str; 4] = ["kinematics", "camera-ingest", "vision-inference", "force-synthesis"];
/// Detection bound (ms after the signal).
const DETECT_MS: f64 = 2.0;
/// Zero-force bound (ms after the signal).
const ZERO_MS: f64 = 5.0;

fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes only into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// config/ground-truth-benchmark.toml in its own instance.
fn benchmark_config(dir: &Path, instance: &str) -> PathBuf {
    shipped_config("ground-truth-benchmark.toml", dir, instance)
}

/// A shipped config (config/NAME) in its own instance, written into `dir` with its model paths
/// made absolute (they are relative to config/).
fn shipped_config(name: &str, dir: &Path, instance: &str) -> PathBuf {
    shipped_config_with(name, dir, instance, |_| {})
}

/// [`shipped_config`], edited by `edit` before it is written.
fn shipped_config_with(name: &str, dir: &Path, instance: &str, edit: impl FnOnce(&mut toml::Table)) -> PathBuf {
    let config_dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config");
    let mut table: toml::Table = std::fs::read_to_string(config_dir.join(name)).unwrap().parse().unwrap();
    edit(&mut table);
    table["run"].as_table_mut().unwrap().insert("instance".into(), instance.into());
    // The safety path is measured as a rig runs it: the force loop at SCHED_FIFO (the launcher
    // warns once and goes on where that is not permitted). Unprivileged, its wake-up on a busy
    // 2-core machine is late by up to a few ms (force.tick_lateness p99), which is what the
    // detection then measures, not liveness.
    let force = table.entry("force").or_insert_with(|| toml::Table::new().into());
    force.as_table_mut().unwrap().insert("realtime_priority".into(), 80.into());
    if let Some(models) = table.get_mut("vision").and_then(|v| v.get_mut("models")).and_then(|m| m.as_table_mut()) {
        for (_, model) in models.iter_mut() {
            if let Some(file) = model.get("file").and_then(|f| f.as_str()) {
                let absolute = config_dir.join(file).to_str().unwrap().to_owned();
                model.as_table_mut().unwrap().insert("file".into(), absolute.into());
            }
        }
    }
    write_config(dir, "faults.toml", &toml::to_string(&table).unwrap())
}

/// One recorded tick, the columns this suite reads.
use haptics_tests::{Tick, read_recording};

struct Started {
    run: Launched,
    pids: Vec<i32>,
    record: PathBuf,
    report: PathBuf,
    instance: String,
    commands: haptics_runtime::transport::Subscriber<ForceCommand>,
    _endpoint: Endpoint,
}

fn start(tag: &str, duration_s: f64) -> Started {
    start_with("ground-truth-benchmark.toml", tag, duration_s)
}

/// `haptics run` of the shipped config/NAME, recording; waits until every service is ready.
fn start_with(name: &str, tag: &str, duration_s: f64) -> Started {
    start_edited(name, tag, duration_s, |_| {})
}

/// [`start_with`] of the shipped config/NAME edited by `edit`.
fn start_edited(name: &str, tag: &str, duration_s: f64, edit: impl FnOnce(&mut toml::Table)) -> Started {
    let dir = scratch_dir(tag);
    let instance = unique_instance(tag);
    let config = shipped_config_with(name, &dir, &instance, edit);
    let record = dir.join("ticks.csv");
    let endpoint = Endpoint::open(&instance, "observer").unwrap();
    let commands = endpoint.subscriber::<ForceCommand>().unwrap();
    let duration = duration_s.to_string();
    let mut run = Launched::start(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--record",
        record.to_str().unwrap(),
        "--report",
        dir.join("report").to_str().unwrap(),
        "--duration",
        &duration,
    ]);
    let pids =
        SERVICES.iter().map(|s| pid_in(&run.wait_for(&format!("started {s}"), Duration::from_secs(60)))).collect();
    run.wait_for("all services ready", Duration::from_secs(120));
    Started { run, pids, record, instance, commands, report: dir.join("report"), _endpoint: endpoint }
}

/// Waits until the commanded force is clearly non-zero (so a fade is visible), up to `timeout`.
fn wait_for_force(s: &Started, timeout: Duration) {
    wait_for_force_after(s, 0, timeout);
}

/// [`wait_for_force`] counting only commands published at or after `after_ns` (the
/// subscriber's buffer may still hold commands from before a fault).
fn wait_for_force_after(s: &Started, after_ns: u64, timeout: Duration) {
    let deadline = Instant::now() + timeout;
    let mut seen = 0.0f64;
    while Instant::now() < deadline {
        let mut strong = false;
        s.commands
            .drain(|c| {
                if c.published_ns < after_ns {
                    return;
                }
                let n = c.force_n.iter().map(|f| f * f).sum::<f64>().sqrt();
                seen = seen.max(n);
                strong = n > 0.3;
            })
            .unwrap();
        if strong {
            return;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    panic!("the commanded force never exceeded 0.3 N within {timeout:?} (max {seen} N)");
}

/// (detection ms, zero ms) after `t_signal_ns` for the liveness `bit`.
fn measure(ticks: &[Tick], t_signal_ns: u64, bit: u32) -> (f64, f64) {
    let after: Vec<&Tick> = ticks.iter().filter(|t| t.published_ns >= t_signal_ns).collect();
    assert!(!after.is_empty(), "no ticks after the signal");
    let before = ticks.iter().rev().find(|t| t.published_ns < t_signal_ns).expect("ticks before the signal");
    assert_ne!(before.force_n, [0.0; 3], "force was already zero when the fault was injected");
    let detected = after.iter().find(|t| t.faults & bit != 0).expect("the liveness fault was never flagged");
    let last_nonzero = after.iter().rposition(|t| t.force_n != [0.0; 3]);
    let zero = match last_nonzero {
        None => after[0],
        Some(i) => after.get(i + 1).copied().expect("force never reached zero"),
    };
    let ms = |t: &Tick| (t.published_ns - t_signal_ns) as f64 / 1e6;
    (ms(detected), ms(zero))
}

fn fault_case(service: &str, signal: i32) {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tag = format!("f{}{}", &service[..3], signal);
    let mut s = start(&tag, 60.0);
    let index = SERVICES.iter().position(|n| *n == service).unwrap();
    wait_for_force(&s, Duration::from_secs(30));
    let t_signal_ns = now_ns();
    // SAFETY: a signal to a service process the launcher under test started.
    unsafe { libc::kill(s.pids[index], signal) };
    s.run.wait_for(&format!("service {service} (pid {})", s.pids[index]), Duration::from_secs(10));
    let (code, output) = s.run.finish(Duration::from_secs(60));
    assert_eq!(code, 1, "a failed service ends the run with exit code 1:\n{output}");
    let ticks = read_recording(&s.record);
    let bit = match service {
        "kinematics" => fault_flags::KINEMATICS_DEAD,
        "camera-ingest" => fault_flags::CAMERA_DEAD,
        _ => fault_flags::VISION_DEAD,
    };
    let (detect_ms, zero_ms) = measure(&ticks, t_signal_ns, bit);
    let name = if signal == libc::SIGKILL { "kill -9" } else { "SIGSTOP" };
    println!("FAULT {name:<8} {service:<17} detection {detect_ms:6.2} ms  zero {zero_ms:6.2} ms");
    assert!(detect_ms <= DETECT_MS, "{name} {service}: detected after {detect_ms} ms");
    assert!(zero_ms <= ZERO_MS, "{name} {service}: force zero after {zero_ms} ms");
    assert_eq!(ticks.last().unwrap().force_n, [0.0; 3]);
}

#[test]
fn kill_kinematics() {
    fault_case("kinematics", libc::SIGKILL);
}

#[test]
fn stop_kinematics() {
    fault_case("kinematics", libc::SIGSTOP);
}

#[test]
fn kill_camera() {
    fault_case("camera-ingest", libc::SIGKILL);
}

#[test]
fn stop_camera() {
    fault_case("camera-ingest", libc::SIGSTOP);
}

#[test]
fn kill_vision() {
    fault_case("vision-inference", libc::SIGKILL);
}

#[test]
fn stop_vision() {
    fault_case("vision-inference", libc::SIGSTOP);
}

#[test]
fn kill_force_synthesis_is_named_and_stops_the_run() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let mut s = start("fforce", 60.0);
    std::thread::sleep(Duration::from_millis(500));
    // SAFETY: a signal to a service process the launcher under test started.
    unsafe { libc::kill(s.pids[3], libc::SIGKILL) };
    let line = s.run.wait_for("service force-synthesis", Duration::from_secs(10));
    assert!(line.contains("died") && line.contains("signal 9"), "{line}");
    let (code, output) = s.run.finish(Duration::from_secs(60));
    assert_eq!(code, 1, "{output}");
}

/// Whether `pid` has exited (gone, or a zombie nobody reaped: a dead launcher's orphans are
/// reaped by init, which in a container may never happen).
fn exited(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map_or(true, |stat| stat.rsplit_once(") ").is_some_and(|(_, rest)| rest.starts_with('Z')))
}

/// kill -9 of the launcher alone: every service notices (the launcher's end of its stdin
/// closes), fades to zero and exits by itself; `haptics clean` then removes what the dead
/// launcher's node left, and nothing of the instance stays in /dev/shm.
#[test]
fn a_killed_launcher_leaves_services_that_fade_to_zero_and_exit_and_clean_removes_the_rest() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let s = start("flauncher", 60.0);
    wait_for_force(&s, Duration::from_secs(30));
    let launcher = s.run.child.id() as i32;
    // SAFETY: a signal to the launcher this test started.
    unsafe { libc::kill(launcher, libc::SIGKILL) };
    let deadline = Instant::now() + Duration::from_secs(20);
    while !s.pids.iter().all(|p| exited(*p)) {
        assert!(Instant::now() < deadline, "services still running 20 s after the launcher died");
        std::thread::sleep(Duration::from_millis(10));
    }
    let mut last = None;
    s.commands.drain(|c| last = Some(*c)).unwrap();
    let last = last.expect("force-synthesis published nothing after the launcher died");
    assert_eq!(last.force_n, [0.0; 3], "the last command after the launcher died is not zero: {:?}", last.force_n);
    assert!(last.faults & fault_flags::SHUTTING_DOWN != 0, "faults {:#x}", last.faults);
    let Started { instance, commands, _endpoint, .. } = s;
    drop(commands);
    drop(_endpoint);
    let (code, output) = Launched::start(&["clean", "--instance", &instance]).finish(Duration::from_secs(30));
    assert_eq!(code, 0, "{output}");
    let prefix = format!("hx_{instance}_");
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter_map(|e| e.file_name().into_string().ok())
        .filter(|n| n.starts_with(&prefix))
        .collect();
    assert!(left.is_empty(), "left in /dev/shm after `haptics clean`: {left:?}\n{output}");
}

#[test]
fn a_killed_force_synthesis_loses_at_most_50_ms_of_the_recording() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let mut s = start("fcrash", 60.0);
    wait_for_force(&s, Duration::from_secs(30));
    std::thread::sleep(Duration::from_millis(500));
    let t_kill_ns = now_ns();
    // SAFETY: a signal to a service process the launcher under test started.
    unsafe { libc::kill(s.pids[3], libc::SIGKILL) };
    s.run.wait_for("service force-synthesis", Duration::from_secs(10));
    let (code, output) = s.run.finish(Duration::from_secs(60));
    assert_eq!(code, 1, "{output}");
    // The recorder flushes by time (every 25 ms, at most 50 ms apart) through a 1 MiB buffer, so
    // the file ends at a flush, which may fall inside a row: a torn line is allowed only as the
    // very last one. Every complete row must parse.
    let text = std::fs::read_to_string(&s.record).unwrap();
    let mut lines: Vec<&str> = text.split('\n').collect();
    let header: Vec<&str> = lines.remove(0).split(',').collect();
    let torn = lines.pop().filter(|l| !l.is_empty());
    let deadline = header.iter().position(|h| *h == "deadline_ns").unwrap();
    let mut last_deadline_ns = 0u64;
    for (i, line) in lines.iter().enumerate() {
        let fields: Vec<&str> = line.split(',').collect();
        assert_eq!(fields.len(), header.len(), "row {} is incomplete but not the last line: {line}", i + 1);
        for (name, f) in header.iter().zip(&fields) {
            // An empty cell is a missing value (the recording's schema marks those columns nullable).
            let parses =
                f.is_empty() || f.parse::<f64>().is_ok() || matches!(*f, "true" | "false") || *name == "method";
            assert!(parses, "row {}: {name} = {f:?} does not parse", i + 1);
        }
        last_deadline_ns = fields[deadline].parse().unwrap();
    }
    if let Some(torn) = torn {
        assert!(torn.split(',').count() <= header.len(), "the torn last line is longer than a row: {torn}");
    }
    let lost_ms = (t_kill_ns as f64 - last_deadline_ns as f64) / 1e6;
    println!(
        "crash loss: {} complete rows, last deadline {lost_ms:.1} ms before the kill, torn last line: {}",
        lines.len(),
        torn.is_some()
    );
    assert!(lost_ms.abs() <= 50.0, "the recording ends {lost_ms} ms before the kill");
}

/// Counts fade episodes of a fault-free run: ticks (after the first healthy one, before
/// shutdown) with a fault bit that fades force.
fn spurious_fades(ticks: &[Tick]) -> (usize, usize) {
    let fading = !fault_flags::INFORMATIONAL & !fault_flags::SHUTTING_DOWN;
    let first_healthy = ticks.iter().position(|t| t.faults & fading == 0).expect("never healthy");
    let (mut episodes, mut bridged, mut in_episode) = (0, 0, false);
    let mut previous_demo = None;
    for t in ticks[first_healthy..].iter().take_while(|t| t.faults & fault_flags::SHUTTING_DOWN == 0) {
        let faulted = t.faults & fading != 0;
        // When the twin starts its next demonstration (a new tissue, the tool back at its start),
        // the estimator begins afresh and waits for that demonstration's first frame
        // (NO_VISION_YET): a reset between demonstrations, with no force to fade, not a fade.
        let new_demo = previous_demo.is_some() && t.demo_id != previous_demo;
        previous_demo = t.demo_id;
        let reset = new_demo && t.faults & fading == fault_flags::NO_VISION_YET;
        episodes += usize::from(faulted && !in_episode && !reset);
        in_episode = faulted;
        bridged += usize::from(t.faults & fault_flags::KINEMATICS_BRIDGED != 0);
    }
    (episodes, bridged)
}

#[test]
fn fault_free_run_has_no_spurious_fades() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let s = start_edited("ground-truth-benchmark.toml", "fclean", 20.0, rig_schedule_for_the_1_khz_path);
    let (code, output) = s.run.finish(Duration::from_secs(90));
    assert_eq!(code, 0, "{output}");
    let ticks = read_recording(&s.record);
    assert!(ticks.len() > 19_000, "{} ticks", ticks.len());
    let (episodes, bridged) = spurious_fades(&ticks);
    println!("fault-free 20 s: {episodes} fade episodes, {bridged} bridged ticks");
    assert_eq!(episodes, 0, "spurious fades in a fault-free run ({bridged} bridged ticks)");
    assert!(output.contains("records_lost=0"), "{output}");
}

#[test]
fn a_bad_scenario_fails_before_any_service_starts() {
    let dir = scratch_dir("fscen");
    let instance = unique_instance("fscen");
    let config = benchmark_config(&dir, &instance);
    let mut table: toml::Table = std::fs::read_to_string(&config).unwrap().parse().unwrap();
    table["twin"].as_table_mut().unwrap().insert("scenario".into(), "no-such-scenario".into());
    std::fs::write(&config, toml::to_string(&table).unwrap()).unwrap();
    let (code, output) = Launched::start(&["run", "--config", config.to_str().unwrap(), "--duration", "1"])
        .finish(Duration::from_secs(60));
    assert_eq!(code, 2, "{output}");
    assert!(output.contains("twin.scenario"), "{output}");
    assert!(!output.contains("started"), "no service may start:\n{output}");
}

/// The whole pipeline with vision (the twin, real ONNX keypoint, contact and position models) for
/// 60 s on the machine's 2 cores, scheduled as the rig guide says: not one fade. On a machine
/// loaded beyond its cores by other real-time work the frames could still age past
/// `force.estimator.vision_stale_ms` (250 ms) and fade on VISION_STALE (a true stale, not a
/// spurious one): the failure message gives the faulted ticks by bit and the load average.
///
/// Scheduled by config/two-core-rig.toml (the force loop, kinematics and display at SCHED_FIFO on
/// one core, camera and vision below them on the other), so other work on the machine cannot
/// starve the 1 kHz path. This test found the twin camera drawing a viewpoint's tissue
/// background on its first frame after a demonstration change (~8 frame periods, one
/// VISION_STALE fade); the backgrounds are now drawn before the run. It also found the twin's
/// rasteriser (tiny-skia) 3x slower in the test build than in release, starving vision on the
/// camera's core (frames aged to 1.2 s); Cargo.toml now builds it as in release.
#[test]
fn fault_free_60_s_run_with_vision_has_no_spurious_fades() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let s = start_with("two-core-rig.toml", "fvision", 60.0);
    let (code, output) = s.run.finish(Duration::from_secs(150));
    assert_eq!(code, 0, "{output}");
    let ticks = read_recording(&s.record);
    assert!(ticks.len() > 59_000, "{} ticks", ticks.len());
    let (episodes, bridged) = spurious_fades(&ticks);
    let fading = !fault_flags::INFORMATIONAL & !fault_flags::SHUTTING_DOWN;
    // Which bits faded, for the diagnosis (on a loaded machine: VISION_STALE, frames older
    // than force.estimator.vision_stale_ms).
    let mut by_bit = [0usize; 16];
    let first_healthy = ticks.iter().position(|t| t.faults & fading == 0).unwrap();
    for t in ticks[first_healthy..].iter().take_while(|t| t.faults & fault_flags::SHUTTING_DOWN == 0) {
        for (b, n) in by_bit.iter_mut().enumerate() {
            *n += usize::from(t.faults & fading & (1 << b) != 0);
        }
    }
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "fault-free 60 s with vision: {} ticks, {episodes} fade episodes, faulted ticks by bit {by_bit:?}, {bridged} bridged ticks, load average {}",
        ticks.len(),
        load.trim()
    );
    assert_eq!(episodes, 0, "spurious fades in a fault-free run with vision (ticks by bit {by_bit:?}, load {load})");
    assert!(output.contains("records_lost=0"), "{output}");
}

/// `[run.supervision]` asking for restarts of `service`, at most `max_restarts`.
fn restart_policy(service: &str, max_restarts: i64) -> impl FnOnce(&mut toml::Table) {
    move |table| {
        let run = table.get_mut("run").unwrap().as_table_mut().unwrap();
        let mut supervision = toml::Table::new();
        let mut services = toml::Table::new();
        services.insert(service.into(), "restart".into());
        supervision.insert("services".into(), services.into());
        supervision.insert("max_restarts".into(), max_restarts.into());
        run.insert("supervision".into(), supervision.into());
    }
}

/// The pid in the launcher's "… rejoined the run (pid N) …" line.
fn pid_of_rejoined(line: &str) -> i32 {
    let rest = &line[line.find("(pid ").unwrap_or_else(|| panic!("no pid in `{line}`")) + 5..];
    rest[..rest.find(')').unwrap()].parse().unwrap()
}

/// The ticks up to the one that clears `bit` again after `t_signal_ns` (a restarted producer
/// rejoined): the window in which the fault's fade is measured.
fn until_cleared(ticks: &[Tick], t_signal_ns: u64, bit: u32) -> &[Tick] {
    let flagged =
        ticks.iter().position(|t| t.published_ns >= t_signal_ns && t.faults & bit != 0).expect("never flagged");
    let cleared = ticks[flagged..].iter().position(|t| t.faults & bit == 0).map_or(ticks.len(), |i| flagged + i);
    &ticks[..cleared]
}

/// The ticks published after `from_ns` that show `service` live again: no liveness bit, force on.
fn resumed_after(ticks: &[Tick], from_ns: u64, bit: u32) -> usize {
    ticks.iter().filter(|t| t.published_ns > from_ns && t.faults & bit == 0 && t.force_n != [0.0; 3]).count()
}

/// kill -9 vision-inference under `restart`: the fault is faded as without a restart, the
/// launcher restarts it, the new process rejoins the running force loop (same pid, one
/// continuous recording) and vision-contact force comes back; the run ends normally.
#[test]
fn a_killed_vision_service_is_restarted_and_rejoins_the_running_force_loop() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let mut s = start_edited("default.toml", "rsvis", 25.0, restart_policy("vision-inference", 3));
    wait_for_force(&s, Duration::from_secs(30));
    let t_signal_ns = now_ns();
    // SAFETY: a signal to a service process the launcher under test started.
    unsafe { libc::kill(s.pids[2], libc::SIGKILL) };
    s.run.wait_for("restarting it in 100 ms (restart 1 of 3)", Duration::from_secs(10));
    let rejoined = s.run.wait_for("vision-inference rejoined the run", Duration::from_secs(60));
    let new_pid = pid_of_rejoined(&rejoined);
    assert_ne!(new_pid, s.pids[2]);
    wait_for_force_after(&s, now_ns(), Duration::from_secs(30));
    let (code, output) = s.run.finish(Duration::from_secs(90));
    assert_eq!(code, 0, "a restarted service that rejoined is not a failed run:\n{output}");
    assert!(output.contains("rejoined 1 time(s) under a new pid"), "force-synthesis took the new pid:\n{output}");
    let ticks = read_recording(&s.record);
    let (detect_ms, zero_ms) =
        measure(until_cleared(&ticks, t_signal_ns, fault_flags::VISION_DEAD), t_signal_ns, fault_flags::VISION_DEAD);
    println!("RESTART kill -9 vision-inference: detection {detect_ms:.2} ms, zero {zero_ms:.2} ms");
    assert!(detect_ms <= DETECT_MS && zero_ms <= ZERO_MS, "detected {detect_ms} ms, zero {zero_ms} ms");
    let resumed = resumed_after(&ticks, t_signal_ns, fault_flags::VISION_DEAD);
    assert!(resumed > 100, "force came back on the new vision process for only {resumed} ticks");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(s.report.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["restarts"]["vision-inference"], 1, "{summary}");
    assert_eq!(summary["pids"]["force-synthesis"], s.pids[3], "force-synthesis never restarted");
    assert_eq!(summary["pids"]["vision-inference"], new_pid);
    assert_eq!(summary["counters"]["liveness_rejoins"], 1);
    assert_eq!(summary["counters"]["hot_path_allocations"], 0, "taking the new watch allocated on the loop");
    println!("transport_receive_allocations {}", summary["counters"]["transport_receive_allocations"]);
}

/// SIGSTOP of camera-ingest under `restart` with a limit of one: the stopped process is
/// killed and replaced, frames flow again; the next failure is over the limit and stops the
/// run, naming the service, the reason and the limit.
#[test]
fn a_stopped_camera_is_replaced_and_the_restart_limit_stops_the_run() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let mut s = start_edited("default.toml", "rscam", 60.0, restart_policy("camera-ingest", 1));
    wait_for_force(&s, Duration::from_secs(30));
    // SAFETY: a signal to a service process the launcher under test started.
    unsafe { libc::kill(s.pids[1], libc::SIGSTOP) };
    s.run.wait_for(&format!("service camera-ingest (pid {}) is stopped", s.pids[1]), Duration::from_secs(10));
    let rejoined = s.run.wait_for("camera-ingest rejoined the run", Duration::from_secs(60));
    let t_rejoin_ns = now_ns();
    let new_pid = pid_of_rejoined(&rejoined);
    wait_for_force_after(&s, t_rejoin_ns, Duration::from_secs(30));
    // SAFETY: as above, the restarted camera.
    unsafe { libc::kill(new_pid, libc::SIGKILL) };
    let line = s.run.wait_for(&format!("service camera-ingest (pid {new_pid}) died"), Duration::from_secs(10));
    assert!(line.contains("restarted 1 time(s), the limit (run.supervision.max_restarts)"), "{line}");
    let (code, output) = s.run.finish(Duration::from_secs(90));
    assert_eq!(code, 1, "a failure over the restart limit fails the run:\n{output}");
    let ticks = read_recording(&s.record);
    // The second kill follows the first commanded force of the new camera at once, so only a
    // few ticks of it may be recorded: at least one, live (no CAMERA_DEAD) and non-zero.
    assert!(resumed_after(&ticks, t_rejoin_ns, fault_flags::CAMERA_DEAD) > 0, "no force after the camera rejoined");
    assert_eq!(ticks.last().unwrap().force_n, [0.0; 3]);
}
