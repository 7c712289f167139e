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

/// `bridge.link_timeout_ms` of both parts. The default (50 ms) is tight for a bridge at normal
/// priority on a loaded 2-core CI machine: a bridge descheduled that long ends a test's run.
const LINK_TIMEOUT_MS: f64 = 150.0;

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

/// How the force part reaches the vision part.
struct ForceLink {
    /// `[bridge] mode` of the force part ("peer" or "client").
    mode: &'static str,
    /// The vision part listens on this port.
    listen_port: u16,
    /// The force part connects to this port (the listen port, or a proxy in front of it).
    connect_port: u16,
}

impl ForceLink {
    fn direct_peer() -> Self {
        let port = free_port();
        Self { mode: "peer", listen_port: port, connect_port: port }
    }
}

/// The base config with `[part.vision]` (listens) and `[part.force]` (connects).
fn split_config(dir: &Path, tag: &str, link: &ForceLink) -> Split {
    let (vision_instance, force_instance) = (unique_instance(&format!("{tag}v")), unique_instance(&format!("{tag}f")));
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
        let (key, port) = if listen { ("listen", link.listen_port) } else { ("connect", link.connect_port) };
        b.insert(key.into(), toml::Value::Array(vec![format!("tcp/127.0.0.1:{port}").into()]));
        if !listen {
            b.insert("mode".into(), link.mode.into());
        }
        b.insert("export".into(), toml::Value::Array(vec![export.into()]));
        b.insert("import".into(), toml::Value::Array(vec![import.into()]));
        b.insert("link_timeout_ms".into(), LINK_TIMEOUT_MS.into());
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

/// Waits (≤ 30 s) until the instance commands a force clearly above zero (0.3 N); on a timeout
/// stops both runs and fails with what they printed.
fn wait_for_a_clear_force(instance: &str, vision: &mut Launched, force: &mut Launched) {
    let endpoint = Endpoint::open(instance, "observer").unwrap();
    let commands = endpoint.subscriber::<ForceCommand>().unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    loop {
        if std::time::Instant::now() >= deadline {
            let tail = |l: &mut Launched| {
                l.signal(libc::SIGTERM);
                std::thread::sleep(Duration::from_secs(2));
                l.drain_lines();
                let n = l.seen.len();
                l.seen[n.saturating_sub(40)..].join("\n")
            };
            let (v, f) = (tail(vision), tail(force));
            panic!("the commanded force never exceeded 0.3 N\n--- vision host:\n{v}\n--- force host:\n{f}");
        }
        let mut strong = false;
        commands.drain(|c| strong = norm(&c.force_n) > 0.3).unwrap();
        if strong {
            return;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// How the recorded force faded after an event at `event_ns`.
struct Fade {
    /// First tick with any of the watched fault flags (ms after the event) and its flags.
    detected_ms: f64,
    detected_faults: u32,
    /// First tick from which every command is exactly zero.
    zero_ms: f64,
}

fn fade_after(ticks: &[Tick], event_ns: u64, flags: u32) -> Fade {
    let after: Vec<&Tick> = ticks.iter().filter(|t| t.published_ns >= event_ns).collect();
    let before = ticks.iter().rev().find(|t| t.published_ns < event_ns).expect("ticks before the event");
    assert_ne!(before.force_n, [0.0; 3], "force was already zero at the event");
    let detected = after.iter().find(|t| t.faults & flags != 0).expect("no watched fault after the event");
    let zero = match after.iter().rposition(|t| t.force_n != [0.0; 3]) {
        None => after[0],
        Some(i) => after.get(i + 1).copied().expect("force never reached zero"),
    };
    let ms = |t: &Tick| (t.published_ns - event_ns) as f64 / 1e6;
    Fade { detected_ms: ms(detected), detected_faults: detected.faults, zero_ms: ms(zero) }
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
    let split = split_config(&dir, "zen", &ForceLink::direct_peer());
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
    wait_for_a_clear_force(&split.force_instance, &mut vision, &mut force);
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
    let fade = fade_after(&split_ticks, t_kill_ns, fault_flags::VISION_DEAD);
    println!("ZENOH kill -9 bridge: detection {:.2} ms, zero {:.2} ms", fade.detected_ms, fade.zero_ms);
    assert!(fade.detected_ms <= DETECT_MS, "detected after {} ms", fade.detected_ms);
    assert!(fade.zero_ms <= ZERO_MS, "force zero after {} ms", fade.zero_ms);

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

/// A TCP proxy on loopback between the two bridges: it holds every chunk for `delay` before
/// passing it on, and while `stalled` passes nothing (a link that stops carrying bytes: a cable
/// pulled, a switch down, heavy loss with TCP stuck in retransmission). Stands in for tc netem,
/// which this machine's kernel lacks ("Specified qdisc kind is unknown").
struct LinkProxy {
    port: u16,
    stalled: std::sync::Arc<std::sync::atomic::AtomicBool>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    acceptor: Option<std::thread::JoinHandle<()>>,
}

impl LinkProxy {
    fn start(upstream_port: u16, delay: Duration) -> Self {
        use std::sync::Arc;
        use std::sync::atomic::{AtomicBool, Ordering};
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        listener.set_nonblocking(true).unwrap();
        let port = listener.local_addr().unwrap().port();
        let (stalled, stop) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicBool::new(false)));
        let (s2, t2) = (Arc::clone(&stalled), Arc::clone(&stop));
        let acceptor = std::thread::spawn(move || {
            let mut pumps = Vec::new();
            while !t2.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((down, _)) => {
                        down.set_nonblocking(false).unwrap();
                        let Ok(up) = std::net::TcpStream::connect(("127.0.0.1", upstream_port)) else { continue };
                        for (from, to) in [(down.try_clone().unwrap(), up.try_clone().unwrap()), (up, down)] {
                            pumps.push(Self::pump(from, to, delay, Arc::clone(&s2), Arc::clone(&t2)));
                        }
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(2)),
                }
            }
            pumps.into_iter().for_each(|p| p.join().unwrap());
        });
        Self { port, stalled, stop, acceptor: Some(acceptor) }
    }

    /// One direction: a reader thread stamps each chunk; this thread passes it on `delay` later
    /// unless stalled. Ends when the source closes (or on stop).
    fn pump(
        mut from: std::net::TcpStream,
        mut to: std::net::TcpStream,
        delay: Duration,
        stalled: std::sync::Arc<std::sync::atomic::AtomicBool>,
        stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    ) -> std::thread::JoinHandle<()> {
        use std::io::{Read, Write};
        use std::sync::atomic::Ordering;
        std::thread::spawn(move || {
            let (tx, rx) = std::sync::mpsc::channel::<(std::time::Instant, Vec<u8>)>();
            let reader = std::thread::spawn(move || {
                let mut buf = vec![0u8; 64 * 1024];
                while let Ok(n) = from.read(&mut buf) {
                    if n == 0 || tx.send((std::time::Instant::now(), buf[..n].to_vec())).is_err() {
                        break;
                    }
                }
            });
            'chunks: while let Ok((at, chunk)) = rx.recv() {
                while stalled.load(Ordering::Relaxed) || at.elapsed() < delay {
                    if stop.load(Ordering::Relaxed) {
                        break 'chunks;
                    }
                    std::thread::sleep(Duration::from_micros(200));
                }
                if to.write_all(&chunk).is_err() {
                    break;
                }
            }
            let _ = to.shutdown(std::net::Shutdown::Both);
            drop(rx);
            let _ = reader.join();
        })
    }

    fn stall(&self) {
        self.stalled.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}

impl Drop for LinkProxy {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(a) = self.acceptor.take() {
            let _ = a.join();
        }
    }
}

/// The link's added delay (each way) while force must keep flowing.
const LINK_DELAY_MS: u64 = 10;
/// How much earlier than `timeout − delay` the silence may be declared: the last bytes through
/// the proxy left the vision host up to this long before the stall when the machine is loaded
/// (its 1 ms heartbeats and the proxy's thread descheduled; 135.7 ms against the 140 ms bound
/// with two evaluations running beside the tests). Far below the timeout itself, so a link
/// declared lost for any other reason still fails the bound.
const SCHEDULING_SLACK_MS: f64 = 15.0;
/// From the bridge declaring its link lost to its death being seen: its latency report is
/// written first, then the process is torn down (7–16 ms measured on a quiet 2-core machine).
const BRIDGE_EXIT_MS: f64 = 30.0;

/// With the force host as a Zenoh *client* of the vision host, through a link that adds
/// 10 ms each way: vision contact still reaches the force loop (force is commanded, no vision
/// fault while the link carries bytes). Then the link stalls (the remote goes silent, nothing is
/// closed): the force host's bridge notices after `link_timeout_ms`, exits, and its death is a
/// producer loss: force is zero within the fault budget after that timeout.
#[test]
fn a_delayed_link_keeps_force_and_a_stalled_one_fades_it_with_the_force_host_as_client() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("znl");
    let listen_port = free_port();
    let proxy = LinkProxy::start(listen_port, Duration::from_millis(LINK_DELAY_MS));
    let split = split_config(&dir, "znl", &ForceLink { mode: "client", listen_port, connect_port: proxy.port });
    let config = split.config.to_str().unwrap();
    let (vision_report, force_report, rec) = (dir.join("vision-report"), dir.join("force-report"), dir.join("rec.csv"));
    let mut vision = Launched::start(&run_args(config, Some("vision"), "60", vision_report.to_str().unwrap()));
    vision.wait_for("all services ready", Duration::from_secs(120));
    let mut force_args = run_args(config, Some("force"), "60", force_report.to_str().unwrap());
    force_args.extend(["--record", rec.to_str().unwrap()]);
    let mut force = Launched::start(&force_args);
    force.wait_for("all services ready", Duration::from_secs(120));
    let ready_ns = now_ns();

    // Force flows over the delayed link: wait for a clearly non-zero command (vision contact
    // from across the link is what lets C_V-K_FS command anything).
    wait_for_a_clear_force(&split.force_instance, &mut vision, &mut force);
    std::thread::sleep(Duration::from_secs(1));
    let t_stall_ns = now_ns();
    proxy.stall();
    let silent = force.wait_for("silent for", Duration::from_secs(10));
    println!("ZENOH force host: {silent}");
    let (force_code, force_out) = force.finish(Duration::from_secs(60));
    assert_eq!(force_code, 1, "the force host's run ends when its bridge exits on the silent link:\n{force_out}");
    vision.wait_for("silent for", Duration::from_secs(10));
    let (vision_code, vision_out) = vision.finish(Duration::from_secs(60));
    assert_eq!(vision_code, 1, "the vision host's run ends on the link's loss:\n{vision_out}");
    drop(proxy);

    let ticks = read_recording(&rec);
    // No vision fault while the delayed link carried bytes (after the first estimate arrived).
    let first_contact = ticks.iter().position(|t| norm(&t.force_n) > 0.0).expect("force was never commanded");
    let vision_faults = fault_flags::VISION_STALE | fault_flags::VISION_DEAD;
    let faulted: Vec<&Tick> = ticks[first_contact..]
        .iter()
        .filter(|t| t.published_ns >= ready_ns && t.published_ns < t_stall_ns && t.faults & vision_faults != 0)
        .collect();
    assert!(
        faulted.is_empty(),
        "{} ticks with a vision fault over the delayed link, first {:?}",
        faulted.len(),
        faulted[0]
    );
    // The stall: the bridge declares the link lost after its timeout, writes its report and
    // exits (7–16 ms here); its death is then a producer loss with the usual budget.
    let timeout_ms = LINK_TIMEOUT_MS;
    let fade = fade_after(&ticks, t_stall_ns, vision_faults);
    println!(
        "ZENOH stalled link (client mode, {LINK_DELAY_MS} ms delay each way): detection {:.2} ms (faults {:#x}), zero {:.2} ms after the stall",
        fade.detected_ms, fade.detected_faults, fade.zero_ms
    );
    let (detected, zero) = (fade.detected_ms, fade.zero_ms);
    assert!(
        detected >= timeout_ms - LINK_DELAY_MS as f64 - SCHEDULING_SLACK_MS,
        "detected {detected} ms after the stall: before the timeout"
    );
    assert!(detected <= timeout_ms + BRIDGE_EXIT_MS + DETECT_MS, "detected {detected} ms after the stall");
    assert!(zero <= timeout_ms + BRIDGE_EXIT_MS + ZERO_MS, "force zero {zero} ms after the stall");
}
