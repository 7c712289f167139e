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
use haptics_runtime::contract::{ForceCommand, GroundTruth, KinematicState, VisionEstimate, fault_flags};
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

/// The recording's CSV header (pandas reads it with `pd.read_csv`).
pub fn record_header() -> String {
    let mut cols: Vec<String> = [
        "tick_seq",
        "deadline_ns",
        "published_ns",
        "demo_id",
        "method",
        "contact",
        "faults",
        "force_x_n",
        "force_y_n",
        "force_z_n",
        "raw_force_x_n",
        "raw_force_y_n",
        "raw_force_z_n",
        "k_x_n_per_m",
        "k_y_n_per_m",
        "k_zpos_n_per_m",
        "k_zneg_n_per_m",
        "frame_seq",
        "frame_capture_ns",
        "contact_probability",
        "kinematics_seq",
        "kinematics_sample_ns",
        "tip_x_m",
        "tip_y_m",
        "tip_z_m",
        "desired_x_m",
        "desired_y_m",
        "desired_z_m",
        "f_psm_x_n",
        "f_psm_y_n",
        "f_psm_z_n",
        "displacement_x_m",
        "displacement_y_m",
        "displacement_z_m",
        "vision_contact",
        "sensor_contact",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for m in Method::ALL {
        for axis in ["x", "y", "z"] {
            cols.push(format!("{}_{axis}_n", m.name()));
        }
    }
    cols.extend(["truth_sample_ns", "sensor_x_n", "sensor_y_n", "sensor_z_n", "true_contact"].map(String::from));
    cols.join(",")
}

fn write_row(out: &mut impl Write, r: &RecordRow) -> std::io::Result<()> {
    let c = &r.command;
    let o = &r.output;
    let k = &r.kinematics;
    write!(
        out,
        "{},{},{},{},{},{},{}",
        c.tick_seq,
        c.deadline_ns,
        c.published_ns,
        c.demo_id,
        Method::from_id(c.method).map(|m| m.name()).unwrap_or("?"),
        c.contact,
        c.faults
    )?;
    for v in c.force_n.iter().chain(&c.raw_force_n).chain(&c.stiffness_n_per_m) {
        write!(out, ",{v}")?;
    }
    write!(
        out,
        ",{},{},{},{},{}",
        c.frame_seq, c.frame_capture_ns, r.vision.contact_probability, c.kinematics_seq, c.kinematics_sample_ns
    )?;
    for v in k.tip_pos_m.iter().chain(&k.desired_pos_m).chain(&k.f_psm_n).chain(&o.displacement_m) {
        write!(out, ",{v}")?;
    }
    write!(out, ",{},{}", o.vision_contact as u32, o.sensor_contact as u32)?;
    for f in &o.method_force_n {
        write!(out, ",{},{},{}", f[0], f[1], f[2])?;
    }
    let t = &r.truth;
    writeln!(
        out,
        ",{},{},{},{},{}",
        t.sample_ns, t.sensor_force_n[0], t.sensor_force_n[1], t.sensor_force_n[2], t.in_contact
    )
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
        watched.push(Watched { name: name.clone(), watch: ProcessWatch::open(*pid), bit, down_at_ns: None });
    }

    let mut stages = StageSet::new(SERVICE, clock::now_ns());
    let tick_compute = stages.add("force.tick_compute");
    let tick_lateness = stages.add("force.tick_lateness");
    let transport_estimate = stages.add("transport.estimate");
    let transport_kinematics = stages.add("transport.kinematics");
    let e2e_capture = stages.add("e2e.capture_to_force");
    let e2e_sample = stages.add("e2e.sample_to_command");

    let epoch_ns = common::wait_for_epoch(args)?;
    // Real-time treatment for this thread only, after the handshake (which blocks on stdin).
    let rt = lifecycle::make_realtime(config.force.cpu, config.force.realtime_priority, config.force.lock_memory);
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
        kinematics.drain(|k| {
            stages.record_between(transport_kinematics, k.published_ns, t0);
            estimator.push_kinematics(k);
            last_kin = *k;
        })?;
        vision.drain(|v| {
            stages.record_between(transport_estimate, v.published_ns, t0);
            estimator.push_vision(v);
            last_vision = *v;
        })?;
        truth.drain(|g| {
            estimator.push_ground_truth(g);
            last_truth = *g;
        })?;
        // Liveness, apart from freshness: a producer the OS reports dead or stopped is a fault
        // now (fast fade); a live one that is late is bridged or stale by the estimator.
        let mut liveness = 0u32;
        for w in watched.iter_mut() {
            if w.watch.state().is_down() {
                liveness |= w.bit;
                w.down_at_ns.get_or_insert(t0);
            }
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
            stages.record_between(e2e_capture, output.frame_capture_ns, command.published_ns);
        }
        if let Some((tx, _)) = &recorder {
            let row = RecordRow { command, output, kinematics: last_kin, vision: last_vision, truth: last_truth };
            if tx.try_send(row).is_err() {
                records_dropped += 1;
            }
        }
        alloc_count::enter(Scope::Outside);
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
            common::warn(
                SERVICE,
                format!("{} (pid {}) went down at {t} ns; force faded on the fast fault fade", w.name, w.watch.pid()),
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
        &stages,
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
            ("kinematics_bridged_ticks", bridged_ticks),
            ("hot_path_allocations", alloc_count::hot_path_allocations()),
            ("transport_send_allocations", alloc_count::transport_send_allocations()),
            ("last_command_zero", u64::from(command.force_n == [0.0; 3])),
            ("inputs_rejected", inputs.kinematics_rejected + inputs.vision_non_finite + inputs.ground_truth_rejected),
            ("vision_dropped", inputs.vision_dropped),
        ],
    )
}
