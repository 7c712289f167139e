//! force-synthesis: the 1 kHz loop (docs/timing.md).
//!
//! Lifecycle: create (ports, estimator, shaper, recorder thread, real-time setup) → tick → stop
//! (fade out, final zero command, report).
//!
//! **Hot path** (`tick`, once per 1 ms deadline): drain the latest KinematicState,
//! VisionEstimate and GroundTruth without blocking, run every estimation method, shape the
//! selected one for displays, publish a ForceCommand, hand a record row to the recorder thread
//! with `try_send` (a full queue drops and counts the row; the loop never waits on I/O). Nothing
//! on it allocates: the estimator, histograms and channel are preallocated.

use crate::alloc_count::{self, Scope};
use crate::common::{self, ServiceArgs};
use anyhow::Context;
use haptics_runtime::clock::WallClockAnchor;
use haptics_runtime::contract::{
    ContactCode, ForceCommand, GroundTruth, KinematicState, VisionEstimate, fault_flags, kinematic_flags, vision_flags,
};
use haptics_runtime::cycle::Cycle;
use haptics_runtime::estimation::{Estimator, Method, Shaper, TickOutput};
use haptics_runtime::latency::StageSet;
use haptics_runtime::liveness::ProcessWatch;
use haptics_runtime::{clock, lifecycle};
use std::io::Write;
use std::path::Path;

/// Service name (node name, report file name).
pub const SERVICE: &str = "force-synthesis";

/// Rows the recorder queue holds (4 s at 1 kHz) before the loop starts dropping them.
const RECORD_QUEUE: usize = 4096;
/// Ticks before allocations on the hot path are counted (connections and buffers settle).
const HOT_PATH_WARM_UP_TICKS: u64 = 500;
/// The recorder flushes at least this often, so a crash loses at most this much of the recording.
const RECORD_FLUSH_NS: u64 = 50_000_000;
/// Margin kept between the end of an extended shutdown fade and the launcher's stop timeout.
const STOP_MARGIN_MS: f64 = 250.0;

/// A producer watched for liveness, and the fault bit its death or stop raises.
struct Watched {
    name: String,
    watch: ProcessWatch,
    bit: u32,
    down_at_ns: Option<u64>,
    /// Whether the last tick saw it down, and how often it went down / came back under a new pid.
    down: bool,
    downs: u64,
    rejoins: u64,
}

/// How many restarted producers' new watches may wait for the loop (the launcher restarts one
/// service at a time, with a back-off).
const REWATCH_QUEUE: usize = 8;

/// A `WATCH <service>=<pid>` line from the launcher, opened off the real-time thread (opening
/// allocates) and queued for the loop: (fault bit, the new process's watch).
fn on_launcher_line(line: &str, queue: &std::sync::mpsc::SyncSender<(u32, ProcessWatch)>) {
    let Some(spec) = line.strip_prefix(lifecycle::WATCH_PREFIX) else { return };
    match common::parse_watch(spec) {
        Ok((name, pid)) => match liveness_bit(&name) {
            Some(bit) => {
                if queue.try_send((bit, ProcessWatch::open(pid))).is_err() {
                    common::warn(SERVICE, format!("dropped the launcher's `{line}`: the loop is not taking watches"));
                }
            }
            None => common::warn(SERVICE, format!("launcher line `{line}`: {name} is not a watched producer")),
        },
        Err(e) => common::warn(SERVICE, format!("launcher line `{line}`: {e}")),
    }
}

/// The liveness fault bit of a producer service.
pub fn liveness_bit(service: &str) -> Option<u32> {
    match service {
        "kinematics" => Some(fault_flags::KINEMATICS_DEAD),
        "camera-ingest" => Some(fault_flags::CAMERA_DEAD),
        "vision-inference" => Some(fault_flags::VISION_DEAD),
        _ => None,
    }
}

/// One recorded tick: the inputs used, every method's force, the shaped command, ground truth.
#[derive(Debug, Clone, Copy)]
pub struct RecordRow {
    pub command: ForceCommand,
    pub output: TickOutput,
    pub kinematics: KinematicState,
    pub vision: VisionEstimate,
    pub truth: GroundTruth,
}

/// How a recording column's cells parse.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ColumnType {
    /// An unsigned decimal integer.
    Integer,
    /// A decimal floating-point number (`NaN`/`inf` possible only where the meaning says).
    Float,
    /// Text without commas.
    String,
}

/// One column of the recording: the header and the schema sidecar are both made from this table.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RecordColumn {
    pub name: String,
    /// SI unit (`ns` for CLOCK_MONOTONIC stamps, `1` for counts and ids, `bits`/`code` for flags).
    pub unit: &'static str,
    #[serde(rename = "type")]
    pub kind: ColumnType,
    /// Whether a cell may be empty (a missing value: NaN in pandas).
    pub nullable: bool,
    pub meaning: String,
}

/// The recording's columns, in order.
pub fn record_columns() -> Vec<RecordColumn> {
    use ColumnType::{Float, Integer, String as Text};
    let mut cols = Vec::new();
    let mut col = |name: &str, unit: &'static str, kind: ColumnType, nullable: bool, meaning: &str| {
        cols.push(RecordColumn { name: name.to_owned(), unit, kind, nullable, meaning: meaning.to_owned() });
    };
    col("tick_seq", "1", Integer, false, "force tick number, 0 at the run's epoch");
    col("deadline_ns", "ns", Integer, false, "the tick's deadline (CLOCK_MONOTONIC)");
    col("published_ns", "ns", Integer, false, "when the command was published (CLOCK_MONOTONIC)");
    col("demo_id", "1", Integer, true, "demonstration shown (twin, replay); empty: none (a live robot)");
    let methods: Vec<&str> = Method::ALL.iter().map(|m| m.name()).collect();
    col("method", "", Text, false, &format!("the selected estimation method, one of {}", methods.join(", ")));
    col("contact", "code", Integer, false, "contact state of the selected method, see contact_codes");
    col(
        "faults",
        "bits",
        Integer,
        false,
        "fault bits of the command, see fault_bits (any non-informational bit fades force)",
    );
    for axis in ["x", "y", "z"] {
        col(
            &format!("force_{axis}_n"),
            "N",
            Float,
            false,
            &format!("shaped force command sent to displays, base {axis} axis"),
        );
    }
    for axis in ["x", "y", "z"] {
        col(
            &format!("raw_force_{axis}_n"),
            "N",
            Float,
            false,
            &format!("the selected method's raw estimate, base {axis} axis"),
        );
    }
    for (name, what) in [("k_x", "x"), ("k_y", "y"), ("k_zpos", "z+ (tension)"), ("k_zneg", "z- (compression)")] {
        col(&format!("{name}_n_per_m"), "N/m", Float, false, &format!("stiffness in use along {what}"));
    }
    col("frame_seq", "1", Integer, true, "sequence number of the newest camera frame used; empty: none yet");
    col("frame_capture_ns", "ns", Integer, true, "capture time of that frame (CLOCK_MONOTONIC); empty: none yet");
    col(
        "contact_probability",
        "1",
        Float,
        true,
        "vision contact probability of the newest estimate; empty: none valid",
    );
    col("kinematics_seq", "1", Integer, true, "sequence number of the kinematic state used; empty: none yet");
    col("kinematics_sample_ns", "ns", Integer, true, "sample time of that state (CLOCK_MONOTONIC); empty: none yet");
    for (prefix, what) in [("tip", "measured tip position"), ("desired", "setpoint tip position")] {
        for axis in ["x", "y", "z"] {
            col(
                &format!("{prefix}_{axis}_m"),
                "m",
                Float,
                true,
                &format!("{what}, base {axis} axis; empty: not measured"),
            );
        }
    }
    for axis in ["x", "y", "z"] {
        col(
            &format!("f_psm_{axis}_n"),
            "N",
            Float,
            true,
            &format!("the robot's force estimate from joint efforts (F_PSM), base {axis} axis; empty: no efforts"),
        );
    }
    for axis in ["x", "y", "z"] {
        col(
            &format!("displacement_{axis}_m"),
            "m",
            Float,
            false,
            &format!("vision-contact displacement p_t - p_onset, base {axis} axis (0 when free)"),
        );
    }
    col("vision_contact", "code", Integer, false, "contact state from vision, see contact_codes");
    col(
        "sensor_contact",
        "code",
        Integer,
        true,
        "contact state from the force sensor, see contact_codes; empty: no ground truth (a live robot)",
    );
    for m in Method::ALL {
        for axis in ["x", "y", "z"] {
            col(
                &format!("{}_{axis}_n", m.name()),
                "N",
                Float,
                true,
                &format!("method {}'s raw force, base {axis} axis; empty: not computable this tick", m.name()),
            );
        }
    }
    col(
        "truth_sample_ns",
        "ns",
        Integer,
        true,
        "sample time of the ground truth (CLOCK_MONOTONIC); empty: no ground truth (a live robot)",
    );
    for axis in ["x", "y", "z"] {
        col(
            &format!("sensor_{axis}_n"),
            "N",
            Float,
            true,
            &format!("force-sensor reading, base {axis} axis; empty: no ground truth"),
        );
    }
    col("true_contact", "1", Integer, true, "1 when |F_sensor| > 0.2 N, else 0; empty: no ground truth");
    cols
}

/// The recording's CSV header (pandas reads it with `pd.read_csv`).
pub fn record_header() -> String {
    record_columns().iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(",")
}

/// The schema sidecar of a recording: `<file>.schema.json` beside it.
pub fn schema_path(record: &Path) -> std::path::PathBuf {
    let mut name = record.file_name().unwrap_or_default().to_owned();
    name.push(".schema.json");
    record.with_file_name(name)
}

/// The schema sidecar's content: every column (from [`record_columns`], like the header), the
/// fault bits and contact codes by name, the clocks and the run's wall-clock anchor.
pub fn record_schema(record: &Path, anchor: &WallClockAnchor) -> serde_json::Value {
    let bits: serde_json::Map<String, serde_json::Value> = fault_flags::NAMES
        .iter()
        .map(|(bit, name)| (bit.trailing_zeros().to_string(), serde_json::Value::from(*name)))
        .collect();
    let informational: Vec<&str> =
        fault_flags::NAMES.iter().filter(|(b, _)| fault_flags::INFORMATIONAL & b != 0).map(|(_, n)| *n).collect();
    let codes: serde_json::Map<String, serde_json::Value> =
        ContactCode::NAMES.iter().map(|(code, name)| (code.to_string(), serde_json::Value::from(*name))).collect();
    serde_json::json!({
        "format": "haptics force-synthesis recording",
        "version": 1,
        "file": record.file_name().map(|n| n.to_string_lossy().into_owned()),
        "csv": {"delimiter": ",", "header_rows": 1, "missing": "empty cell", "one_row_per": "force tick (1 kHz)"},
        "clock": "every *_ns column is CLOCK_MONOTONIC in ns (one clock for all processes of a host); wall_clock_anchor places it on the calendar: unix_ns = realtime_unix_ns + (t - monotonic_ns)",
        "wall_clock_anchor": anchor,
        "fault_bits": bits,
        "fault_bits_informational": informational,
        "contact_codes": codes,
        "columns": record_columns(),
    })
}

/// Writes `v`, or nothing (an empty cell) when `present` is false.
fn cell(out: &mut impl Write, present: bool, v: impl std::fmt::Display) -> std::io::Result<()> {
    if present { write!(out, ",{v}") } else { write!(out, ",") }
}

fn write_row(out: &mut impl Write, r: &RecordRow) -> std::io::Result<()> {
    let c = &r.command;
    let o = &r.output;
    let k = &r.kinematics;
    write!(out, "{},{},{},", c.tick_seq, c.deadline_ns, c.published_ns)?;
    if c.demo_id != u32::MAX {
        write!(out, "{}", c.demo_id)?;
    }
    write!(out, ",{},{},{}", Method::from_id(c.method).map(|m| m.name()).unwrap_or("?"), c.contact, c.faults)?;
    for v in c.force_n.iter().chain(&c.raw_force_n).chain(&c.stiffness_n_per_m) {
        write!(out, ",{v}")?;
    }
    let frame = c.frame_capture_ns != 0;
    cell(out, frame, c.frame_seq)?;
    cell(out, frame, c.frame_capture_ns)?;
    let probability = r.vision.contact_probability;
    cell(out, r.vision.has(vision_flags::CONTACT_VALID) && probability.is_finite(), probability)?;
    let kin = c.kinematics_sample_ns != 0;
    cell(out, kin, c.kinematics_seq)?;
    cell(out, kin, c.kinematics_sample_ns)?;
    let seen = k.sample_ns != 0;
    for (values, valid) in [
        (&k.tip_pos_m, seen && k.has(kinematic_flags::MEASURED_VALID)),
        (&k.desired_pos_m, seen && k.has(kinematic_flags::SETPOINT_VALID)),
        (&k.f_psm_n, seen && k.has(kinematic_flags::EFFORT_VALID)),
    ] {
        for v in values {
            cell(out, valid && v.is_finite(), v)?;
        }
    }
    for v in &o.displacement_m {
        write!(out, ",{v}")?;
    }
    let t = &r.truth;
    let truth = t.sample_ns != 0;
    write!(out, ",{}", o.vision_contact as u32)?;
    cell(out, truth, o.sensor_contact as u32)?;
    for f in &o.method_force_n {
        for v in f {
            cell(out, v.is_finite(), v)?;
        }
    }
    cell(out, truth, t.sample_ns)?;
    for v in &t.sensor_force_n {
        cell(out, truth && v.is_finite(), v)?;
    }
    cell(out, truth, t.in_contact)?;
    writeln!(out)
}

/// Ticks between two status lines (1 s at 1 kHz).
const STATUS_EVERY_TICKS: u64 = 1000;

/// What the 1 Hz status line says.
#[derive(Debug, Clone, Copy)]
struct Status {
    ticks: u64,
    late: u64,
    frames: u64,
    faults: u32,
    records_dropped: u64,
}

/// Starts the thread printing the status line on stdout (the launcher forwards it); the loop
/// hands it a [`Status`] with `try_send`, so a slow stdout never blocks a tick.
fn start_status_thread() -> anyhow::Result<crossbeam_channel::Sender<Status>> {
    let (tx, rx) = crossbeam_channel::bounded::<Status>(4);
    std::thread::Builder::new().name("status".into()).spawn(move || {
        for s in rx {
            println!(
                "[{SERVICE}] status: ticks={} late={} frames={} records_dropped={} faults={}",
                s.ticks,
                s.late,
                s.frames,
                s.records_dropped,
                fault_flags::describe(s.faults)
            );
        }
    })?;
    Ok(tx)
}

/// Starts the recorder thread writing `path`; returns the sender the loop feeds.
fn start_recorder(
    path: &Path,
) -> anyhow::Result<(crossbeam_channel::Sender<RecordRow>, std::thread::JoinHandle<std::io::Result<u64>>)> {
    let file = std::fs::File::create(path).with_context(|| format!("cannot create recording {}", path.display()))?;
    let (tx, rx) = crossbeam_channel::bounded::<RecordRow>(RECORD_QUEUE);
    let handle = std::thread::Builder::new().name("recorder".into()).spawn(move || {
        let mut out = std::io::BufWriter::with_capacity(1 << 20, file);
        writeln!(out, "{}", record_header())?;
        let mut rows = 0u64;
        let mut flushed_ns = clock::now_ns();
        let mut dirty = false;
        loop {
            // Flushed by time, not by rows: a crash of this process loses ≤ RECORD_FLUSH_NS.
            match rx.recv_timeout(std::time::Duration::from_nanos(RECORD_FLUSH_NS / 2)) {
                Ok(row) => {
                    write_row(&mut out, &row)?;
                    rows += 1;
                    dirty = true;
                }
                Err(crossbeam_channel::RecvTimeoutError::Timeout) => {}
                Err(crossbeam_channel::RecvTimeoutError::Disconnected) => break,
            }
            let now = clock::now_ns();
            if dirty && (now.saturating_sub(flushed_ns) >= RECORD_FLUSH_NS / 2 || lifecycle::stop_requested()) {
                out.flush()?;
                flushed_ns = now;
                dirty = false;
            }
        }
        out.flush()?;
        Ok(rows)
    })?;
    Ok((tx, handle))
}

/// The force-synthesis process.
pub fn run(args: &ServiceArgs) -> anyhow::Result<()> {
    let started = common::start(args, SERVICE)?;
    let config = &started.config;
    let kinematics = started.endpoint.subscriber::<KinematicState>()?;
    let vision = started.endpoint.subscriber::<VisionEstimate>()?;
    let truth = started.endpoint.subscriber::<GroundTruth>()?;
    let commands = started.endpoint.publisher::<ForceCommand>()?;
    let (params, prior_note) = crate::twin_source::estimator_params(config)?;
    if let Some(note) = prior_note {
        common::warn(SERVICE, note);
    }
    let mut estimator = Estimator::new(&params).context("force.estimator")?;
    let mut shaper = Shaper::new(&config.force.output).context("force.output")?;
    let recorder = args.record.as_deref().map(start_recorder).transpose()?;
    let mut watched: Vec<Watched> = Vec::new();
    for (name, pid) in &args.watch {
        let Some(bit) = liveness_bit(name) else {
            anyhow::bail!("--watch {name}={pid}: {name} is not a producer force-synthesis watches");
        };
        watched.push(Watched {
            name: name.clone(),
            watch: ProcessWatch::open(*pid),
            bit,
            down_at_ns: None,
            down: false,
            downs: 0,
            rejoins: 0,
        });
    }
    let (rewatch_tx, rewatch) = std::sync::mpsc::sync_channel::<(u32, ProcessWatch)>(REWATCH_QUEUE);

    let mut stages = StageSet::new(SERVICE, clock::now_ns());
    let tick_compute = stages.add("force.tick_compute");
    let tick_lateness = stages.add("force.tick_lateness");
    let transport_estimate = stages.add("transport.estimate");
    let transport_kinematics = stages.add("transport.kinematics");
    let e2e_capture = stages.add("e2e.capture_to_force");
    let e2e_sample = stages.add("e2e.sample_to_command");

    let epoch_ns = common::wait_for_epoch_then(args, move |line| on_launcher_line(line, &rewatch_tx))?;
    common::begin_stages(args, &mut stages, epoch_ns);
    if let Some(path) = args.record.as_deref() {
        let schema = schema_path(path);
        let text = serde_json::to_vec_pretty(&record_schema(path, &stages.anchor()))?;
        std::fs::write(&schema, text).with_context(|| format!("cannot write {}", schema.display()))?;
    }
    let status = start_status_thread()?;
    let mut frames_used = 0u64;
    // Real-time treatment for this thread only, after the handshake (which blocks on stdin).
    let mut rt = lifecycle::make_realtime(config.force.cpu, config.force.realtime_priority, config.force.lock_memory);
    // Held until this function returns (the fd closes with the process in any case).
    let _wakeup_latency = config
        .force
        .cpu_dma_latency_us
        .and_then(|us| lifecycle::hold_cpu_dma_latency(us).map_err(|refused| rt.refused.push(refused)).ok());
    if !rt.refused.is_empty() {
        common::warn(SERVICE, format!("running without full real-time treatment: {}", rt.refused.join("; ")));
    }
    let period_ns = config.force.period_us * 1000;
    let mut cycle = Cycle::new(
        epoch_ns + config.force.phase_offset_us * 1000,
        period_ns,
        config.force.spin_us * 1000,
        config.force.late_tolerance_us * 1000,
    );
    // The shutdown fade ends when the shaper reaches zero (the rate limit may extend it); this
    // bounds it by the launcher's stop timeout, less a margin.
    let fade_bound_ms = (config.run.stop_timeout_s * 1000.0 - STOP_MARGIN_MS).max(config.force.output.shutdown_fade_ms);
    let max_fade_ticks = ((fade_bound_ms * 1e6) as u64).div_ceil(period_ns);
    let mut liveness_fault_ticks = 0u64;
    let mut bridged_ticks = 0u64;
    let mut fade_cut_short = false;
    let mut last_kin = KinematicState::default();
    let mut last_vision = VisionEstimate::default();
    let mut last_truth = GroundTruth::default();
    let mut last_frame_used = 0u64;
    let (mut records_dropped, mut stop_tick) = (0u64, None::<u64>);
    let mut command;
    let mut first_deadline_ns = None;
    loop {
        let tick = cycle.wait_next();
        first_deadline_ns.get_or_insert(tick.deadline_ns);
        stages.record(tick_lateness, tick.lateness_ns());
        if stop_tick.is_none() && lifecycle::stop_requested() {
            stop_tick = Some(tick.seq);
            shaper.begin_shutdown();
        }
        // After a warm-up (first connections, first samples), every allocation on this thread
        // during a tick is counted: the report's `hot_path_allocations` must stay 0.
        let counted = tick.seq >= HOT_PATH_WARM_UP_TICKS && stop_tick.is_none();
        if counted {
            alloc_count::enter(Scope::HotPath);
        }
        let t0 = clock::now_ns();
        // The receive itself is attributed apart; what the loop does with each message is hot.
        let (hot, receive) =
            if counted { (Scope::HotPath, Scope::TransportReceive) } else { (Scope::Outside, Scope::Outside) };
        alloc_count::enter(receive);
        kinematics.drain(|k| {
            alloc_count::enter(hot);
            stages.record_between(transport_kinematics, k.published_ns, t0);
            estimator.push_kinematics(k);
            last_kin = *k;
            alloc_count::enter(receive);
        })?;
        vision.drain(|v| {
            alloc_count::enter(hot);
            stages.record_between(transport_estimate, v.published_ns, t0);
            estimator.push_vision(v);
            last_vision = *v;
            alloc_count::enter(receive);
        })?;
        truth.drain(|g| {
            alloc_count::enter(hot);
            estimator.push_ground_truth(g);
            last_truth = *g;
            alloc_count::enter(receive);
        })?;
        alloc_count::enter(hot);
        // Liveness, apart from freshness: a producer the OS reports dead or stopped is a fault
        // now (fast fade); a live one that is late is bridged or stale by the estimator.
        // A restarted producer's new process replaces the dead one's watch (no allocation: the
        // watch was opened on the stdin thread; dropping the old one only closes its files).
        while let Ok((bit, watch)) = rewatch.try_recv() {
            if let Some(w) = watched.iter_mut().find(|w| w.bit == bit) {
                w.watch = watch;
                w.rejoins += 1;
            }
        }
        let mut liveness = 0u32;
        for w in watched.iter_mut() {
            let down = w.watch.state().is_down();
            if down {
                liveness |= w.bit;
                w.down_at_ns.get_or_insert(t0);
                w.downs += u64::from(!w.down);
            }
            w.down = down;
        }
        let output = *estimator.tick(tick.deadline_ns);
        let faults = output.faults | (liveness & output.method.fault_mask());
        let shaped = shaper.shape(tick.deadline_ns, &output.force_n, faults);
        command = ForceCommand {
            tick_seq: tick.seq,
            deadline_ns: tick.deadline_ns,
            force_n: shaped.force_n,
            faults: shaped.flags | liveness,
            ..ForceCommand::default()
        };
        output.fill_command(&mut command);
        liveness_fault_ticks += u64::from(liveness != 0);
        bridged_ticks += u64::from(output.faults & fault_flags::KINEMATICS_BRIDGED != 0);
        let fade_bound_hit = stop_tick.is_some_and(|s| tick.seq >= s + max_fade_ticks);
        let last_tick = shaper.is_shut_down() || fade_bound_hit;
        if last_tick {
            // The last command of a clean shutdown is exactly zero, whatever the fade reached.
            fade_cut_short = !shaper.is_shut_down();
            command.force_n = [0.0; 3];
        }
        command.published_ns = clock::now_ns();
        let scope = alloc_count::enter(if counted { Scope::TransportSend } else { Scope::Outside });
        commands.send(command)?;
        alloc_count::enter(scope);
        let done = clock::now_ns();
        stages.record(tick_compute, done - t0);
        stages.record_between(e2e_sample, output.kinematics_sample_ns, command.published_ns);
        if output.frame_capture_ns != 0 && output.frame_capture_ns != last_frame_used {
            last_frame_used = output.frame_capture_ns;
            frames_used += 1;
            stages.record_between(e2e_capture, output.frame_capture_ns, command.published_ns);
        }
        if let Some((tx, _)) = &recorder {
            let row = RecordRow { command, output, kinematics: last_kin, vision: last_vision, truth: last_truth };
            if tx.try_send(row).is_err() {
                records_dropped += 1;
            }
        }
        alloc_count::enter(Scope::Outside);
        // Outside the counted scope, and cheap: a swap and a try_send once a second.
        stages.rotate(done);
        if tick.seq % STATUS_EVERY_TICKS == STATUS_EVERY_TICKS - 1 {
            let counts = cycle.counts();
            let _ = status.try_send(Status {
                ticks: tick.seq + 1,
                late: counts.late,
                frames: frames_used,
                faults: command.faults,
                records_dropped,
            });
        }
        cycle.finish(&tick, done);
        if last_tick {
            break;
        }
    }
    let recorder_used = recorder.is_some();
    let recorded = match recorder {
        Some((tx, handle)) => {
            drop(tx);
            handle.join().map_err(|_| anyhow::anyhow!("recorder thread panicked"))?.context("writing the recording")?
        }
        None => 0,
    };
    let counts = cycle.counts();
    for w in &watched {
        if let Some(t) = w.down_at_ns {
            let rejoined = match w.rejoins {
                0 => String::new(),
                n => format!("; rejoined {n} time(s) under a new pid (now {})", w.watch.pid()),
            };
            common::warn(
                SERVICE,
                format!(
                    "{} went down {} time(s), first at {t} ns; force faded on the fast fault fade{rejoined}",
                    w.name, w.downs
                ),
            );
        }
    }
    if fade_cut_short {
        common::warn(
            SERVICE,
            format!(
                "the rate limit could not reach zero within {fade_bound_ms:.0} ms of shutdown; the last step jumped to zero"
            ),
        );
    }
    // Every recorded tick reached the file: rows written == ticks − rows dropped.
    let records_lost =
        if recorder_used { counts.ticks.saturating_sub(records_dropped).saturating_sub(recorded) } else { 0 };
    if records_lost > 0 {
        common::warn(SERVICE, format!("{records_lost} recorded ticks never reached the recording"));
    }
    let inputs = estimator.counters();
    let on_time = counts.ticks - counts.late;
    common::finish(
        args,
        &mut stages,
        SERVICE,
        &[
            ("force_ticks", counts.ticks),
            // Deadlines spanned, first to last tick (includes the shutdown fade), for ticks/s.
            (
                "force_span_us",
                (command.deadline_ns - first_deadline_ns.unwrap_or(command.deadline_ns)) / 1000 + period_ns / 1000,
            ),
            ("force_ticks_on_time", on_time),
            ("late_ticks", counts.late),
            ("overruns", counts.overruns),
            ("records_written", recorded),
            ("records_dropped", records_dropped),
            ("records_lost", records_lost),
            ("liveness_fault_ticks", liveness_fault_ticks),
            ("liveness_rejoins", watched.iter().map(|w| w.rejoins).sum()),
            ("kinematics_bridged_ticks", bridged_ticks),
            ("hot_path_allocations", alloc_count::hot_path_allocations()),
            ("transport_send_allocations", alloc_count::transport_send_allocations()),
            ("transport_receive_allocations", alloc_count::transport_receive_allocations()),
            ("last_command_zero", u64::from(command.force_n == [0.0; 3])),
            ("inputs_rejected", inputs.kinematics_rejected + inputs.vision_non_finite + inputs.ground_truth_rejected),
            ("vision_dropped", inputs.vision_dropped),
        ],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_match_the_column_table_and_leave_missing_values_empty() {
        let columns = record_columns();
        assert_eq!(record_header().split(',').count(), columns.len());
        let row = RecordRow {
            command: ForceCommand { demo_id: u32::MAX, ..ForceCommand::default() },
            output: TickOutput::default(),
            kinematics: KinematicState::default(),
            vision: VisionEstimate::default(),
            truth: GroundTruth::default(),
        };
        let mut out = Vec::new();
        write_row(&mut out, &row).unwrap();
        let text = String::from_utf8(out).unwrap();
        let cells: Vec<&str> = text.trim_end().split(',').collect();
        assert_eq!(cells.len(), columns.len(), "{text}");
        for (cell, c) in cells.iter().zip(&columns) {
            assert!(!cell.is_empty() || c.nullable, "{} is empty but not nullable", c.name);
        }
        let col = |name: &str| columns.iter().position(|c| c.name == name).unwrap();
        for name in ["demo_id", "frame_seq", "tip_x_m", "sensor_z_n", "truth_sample_ns", "sensor_contact"] {
            assert_eq!(cells[col(name)], "", "{name} without input");
        }
        let schema =
            record_schema(Path::new("/tmp/ticks.csv"), &WallClockAnchor { monotonic_ns: 1, realtime_unix_ns: 2 });
        assert_eq!(schema["columns"].as_array().unwrap().len(), columns.len());
        assert_eq!(schema["wall_clock_anchor"]["realtime_unix_ns"], 2);
        assert_eq!(schema_path(Path::new("a/ticks.csv")), Path::new("a/ticks.csv.schema.json"));
    }
}
