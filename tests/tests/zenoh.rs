#![allow(clippy::unwrap_used, clippy::expect_used, reason = "a failed unwrap in a test is a failed test")]
//! The pipeline split over two iceoryx2 instances on this machine, connected only through the
//! Zenoh bridge over loopback TCP (`haptics run --part`), against the same scenario in one
//! instance: the force commands agree within noise, and killing a bridge zeroes force within
//! the fault budget (from the recorded ticks). Ports are free loopback ports picked at run time.
//!
//! Config: config/ground-truth-benchmark.toml (contact from the twin's ground truth, so no ONNX
//! model decides what the two runs see; the twin is deterministic in time since each run's
//! epoch). The vision part (camera + vision) imports the force part's ground truth and exports
//! its estimates; the force part (kinematics + display + force) does the opposite.

use haptics_runtime::contract::{ForceCommand, fault_flags};
use haptics_runtime::transport::Endpoint;
use haptics_tests::{Launched, pid_in, scratch_dir, unique_instance, write_config};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Duration;

static SERIAL: Mutex<()> = Mutex::new(());

/// Detection and zero bounds after the kill (ms), as for a local producer (tests/tests/faults.rs).
const DETECT_MS: f64 = 2.0;
const ZERO_MS: f64 = 5.0;

fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes only into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// The benchmark config (force loop at SCHED_FIFO, as the faults suite measures it).
fn base_config(instance: &str) -> toml::Table {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/ground-truth-benchmark.toml");
    let mut table: toml::Table = std::fs::read_to_string(path).unwrap().parse().unwrap();
    table["run"].as_table_mut().unwrap().insert("instance".into(), instance.into());
    let force = table.entry("force").or_insert_with(|| toml::Table::new().into());
    force.as_table_mut().unwrap().insert("realtime_priority".into(), 80.into());
    // Contact from vision (across the bridge), stiffness from the twin's force sensor (local):
    // the command then depends on the link only through contact. With C_V-K_PSM the online fit
    // from F_PSM took its fallback in one split run and not in another (STIFFNESS_FALLBACK on
    // most ticks), which no bound on the link can tell apart.
    let estimator = force.as_table_mut().unwrap().entry("estimator").or_insert_with(|| toml::Table::new().into());
    estimator.as_table_mut().unwrap().insert("method".into(), "C_V-K_FS".into());
    table
}

struct Split {
    config: PathBuf,
    force_instance: String,
}

/// The base config with `[part.vision]` (listens) and `[part.force]` (connects).
fn split_config(dir: &Path, tag: &str) -> Split {
    let (vision_instance, force_instance) = (unique_instance(&format!("{tag}v")), unique_instance(&format!("{tag}f")));
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut table = base_config(&force_instance);
    let part = |instance: &str, services: &[&str], bridge: toml::Table| {
        let mut p = toml::Table::new();
        p.insert("instance".into(), instance.into());
        p.insert("services".into(), toml::Value::Array(services.iter().map(|s| (*s).into()).collect()));
        p.insert("bridge".into(), bridge.into());
        toml::Value::Table(p)
    };
    let bridge = |listen: bool, export: &str, import: String| {
        let mut b = toml::Table::new();
        let key = if listen { "listen" } else { "connect" };
        b.insert(key.into(), toml::Value::Array(vec![endpoint.clone().into()]));
        b.insert("export".into(), toml::Value::Array(vec![export.into()]));
        b.insert("import".into(), toml::Value::Array(vec![import.into()]));
        b
    };
    let mut parts = toml::Table::new();
    parts.insert(
        "vision".into(),
        part(
            &vision_instance,
            &["camera-ingest", "vision-inference"],
            bridge(true, "vision/estimate", format!("{force_instance}/twin/ground_truth")),
        ),
    );
    parts.insert(
        "force".into(),
        part(
            &force_instance,
            &["kinematics", "display-output", "force-synthesis"],
            bridge(false, "twin/ground_truth", format!("{vision_instance}/vision/estimate")),
        ),
    );
    table.insert("part".into(), parts.into());
    let config = write_config(dir, "split.toml", &toml::to_string(&table).unwrap());
    Split { config, force_instance }
}

use haptics_tests::{Tick, read_recording};

fn norm(f: &[f64; 3]) -> f64 {
    f.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// (NRMSE of |F| over the shared ticks in `range` (normalised by the reference's peak |F|),
/// mean |ΔF| (N), ticks compared).
fn compare(reference: &[Tick], other: &[Tick], range: std::ops::Range<u64>) -> (f64, f64, usize) {
    let by_seq: std::collections::HashMap<u64, &Tick> = other.iter().map(|t| (t.tick_seq, t)).collect();
    let pairs: Vec<(f64, f64)> = reference
        .iter()
        .filter(|t| range.contains(&t.tick_seq))
        .filter_map(|t| by_seq.get(&t.tick_seq).map(|o| (norm(&t.force_n), norm(&o.force_n))))
        .collect();
    let n = pairs.len();
    assert!(n > 1000, "only {n} ticks to compare");
    let peak = pairs.iter().map(|p| p.0).fold(0.0, f64::max);
    assert!(peak > 0.5, "the reference run never pressed (peak |F| {peak} N)");
    let sq = pairs.iter().map(|(a, b)| (a - b).powi(2)).sum::<f64>() / n as f64;
    let mean_abs = pairs.iter().map(|(a, b)| (a - b).abs()).sum::<f64>() / n as f64;
    (sq.sqrt() / peak, mean_abs, n)
}

fn run_args<'a>(config: &'a str, part: Option<&'a str>, duration: &'a str, report: &'a str) -> Vec<&'a str> {
    let mut args = vec!["run", "--config", config, "--duration", duration, "--report", report];
    if let Some(p) = part {
        args.extend(["--part", p]);
    }
    args
}

/// Seconds of the comparison window's start and end (tick numbers are ms since each run's epoch).
const COMPARE_FROM_MS: u64 = 3_000;
const COMPARE_TO_MS: u64 = 11_000;
/// When the force part's bridge is killed (ms after its run started).
const KILL_AFTER_S: f64 = 12.0;

/// The split run's force commands match the single-instance run's within noise (NRMSE of |F|
/// ≤ 0.10 of the peak), and kill -9 of the force host's bridge, the producer of its imported
/// vision, is detected ≤ 2 ms and zeroes force ≤ 5 ms; both launchers then end naming the bridge.
#[test]
fn a_split_pipeline_over_zenoh_matches_one_instance_and_a_killed_bridge_zeroes_force() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("zen");

    // One instance, the same scenario.
    let single_cfg =
        write_config(&dir, "single.toml", &toml::to_string(&base_config(&unique_instance("zens"))).unwrap());
    let single_rec = dir.join("single.csv");
    let mut args = run_args(single_cfg.to_str().unwrap(), None, "12", dir.to_str().unwrap());
    let single_report = dir.join("single-report");
    args[6] = single_report.to_str().unwrap();
    args.extend(["--record", single_rec.to_str().unwrap()]);
    let (code, out) = Launched::start(&args).finish(Duration::from_secs(120));
    assert_eq!(code, 0, "single-instance run:\n{out}");

    // Split: the vision host listens, the force host connects and records.
    let split = split_config(&dir, "zen");
    let split_rec = dir.join("split.csv");
    let (vision_report, force_report) = (dir.join("vision-report"), dir.join("force-report"));
    let config = split.config.to_str().unwrap();
    let mut vision = Launched::start(&run_args(config, Some("vision"), "60", vision_report.to_str().unwrap()));
    vision.wait_for("all services ready", Duration::from_secs(120));
    let mut force_args = run_args(config, Some("force"), "60", force_report.to_str().unwrap());
    force_args.extend(["--record", split_rec.to_str().unwrap()]);
    let mut force = Launched::start(&force_args);
    let bridge_pid = pid_in(&force.wait_for("started bridge", Duration::from_secs(60)));
    force.wait_for("all services ready", Duration::from_secs(120));
    let started = std::time::Instant::now();
    std::thread::sleep(Duration::from_secs_f64(KILL_AFTER_S));
    // Kill while the commanded force is clearly non-zero, so the fade is visible.
    let endpoint = Endpoint::open(&split.force_instance, "observer").unwrap();
    let commands = endpoint.subscriber::<ForceCommand>().unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    loop {
        assert!(std::time::Instant::now() < deadline, "the commanded force never exceeded 0.3 N");
        let mut strong = false;
        commands.drain(|c| strong = norm(&c.force_n) > 0.3).unwrap();
        if strong {
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let t_kill_ns = now_ns();
    // SAFETY: a signal to the bridge process the launcher under test started.
    unsafe { libc::kill(bridge_pid, libc::SIGKILL) };
    force.wait_for(&format!("service bridge (pid {bridge_pid})"), Duration::from_secs(10));
    let (force_code, force_out) = force.finish(Duration::from_secs(60));
    assert_eq!(force_code, 1, "the force host's run ends on the bridge's death:\n{force_out}");
    // The vision host's bridge hears the force host go silent and ends its run too.
    vision.wait_for("silent for", Duration::from_secs(10));
    let (vision_code, vision_out) = vision.finish(Duration::from_secs(60));
    assert_eq!(vision_code, 1, "the vision host's run ends on the link's loss:\n{vision_out}");
    assert!(started.elapsed().as_secs_f64() < 60.0);

    let single = read_recording(&single_rec);
    let split_ticks = read_recording(&split_rec);
    let (nrmse, mean_abs, n) = compare(&single, &split_ticks, COMPARE_FROM_MS..COMPARE_TO_MS);
    println!("ZENOH split vs single: NRMSE(|F|) {nrmse:.4} of peak, mean |ΔF| {mean_abs:.4} N over {n} ticks");
    assert!(nrmse <= 0.10, "split run differs from the single-instance run: NRMSE {nrmse}, mean |ΔF| {mean_abs} N");

    // Safety: the kill of the bridge, from the recorded ticks.
    let after: Vec<&Tick> = split_ticks.iter().filter(|t| t.published_ns >= t_kill_ns).collect();
    let before = split_ticks.iter().rev().find(|t| t.published_ns < t_kill_ns).expect("ticks before the kill");
    assert_ne!(before.force_n, [0.0; 3], "force was already zero when the bridge was killed");
    let detected = after.iter().find(|t| t.faults & fault_flags::VISION_DEAD != 0).expect("VISION_DEAD never set");
    let zero = match after.iter().rposition(|t| t.force_n != [0.0; 3]) {
        None => after[0],
        Some(i) => after.get(i + 1).copied().expect("force never reached zero"),
    };
    let ms = |t: &Tick| (t.published_ns - t_kill_ns) as f64 / 1e6;
    println!("ZENOH kill -9 bridge: detection {:.2} ms, zero {:.2} ms", ms(detected), ms(zero));
    assert!(ms(detected) <= DETECT_MS, "detected after {} ms", ms(detected));
    assert!(ms(zero) <= ZERO_MS, "force zero after {} ms", ms(zero));

    // The clock offset the bridge estimated on one host is its residual error (the true offset
    // is 0: both instances read this machine's CLOCK_MONOTONIC).
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(vision_report.join("summary.json")).unwrap()).unwrap();
    let counters = &summary["counters"];
    let force_instance = &split.force_instance;
    let residual = counters[format!("bridge_clock_offset_abs_ns.{force_instance}")].as_u64().unwrap();
    let bound = counters[format!("bridge_clock_error_bound_ns.{force_instance}")].as_u64().unwrap();
    println!("ZENOH clock offset on one host (= residual error): {residual} ns, bound {bound} ns");
    assert!(residual <= bound.max(1) * 2, "offset {residual} ns beyond twice its bound {bound} ns");
    assert!(counters["bridge_imported"].as_u64().unwrap() > 1000, "{counters}");
}
