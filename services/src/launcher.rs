//! `haptics run`: validates the config, removes stale shared memory, spawns the five services as
//! separate processes (pinning comes from config), waits until each is ready, starts them on one
//! epoch, supervises them, stops them in order and collects their latency reports.

use anyhow::{Context, bail};
use haptics_runtime::clock::WallClockAnchor;
use haptics_runtime::config::Config;
use haptics_runtime::latency::{ServiceReport, StageSummary};
use haptics_runtime::{clock, lifecycle, transport};
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::time::{Duration, Instant};

/// Every service binary the launcher may start, in start order; they are stopped in reverse
/// (force synthesis first, so it fades out to a zero command while its inputs and display-output
/// are still alive; display-output then sees that last zero command before it stops; the bridge,
/// first to start, stops last, so imported inputs stay until the consumers are gone).
/// display-output always starts on a host that runs the pipeline's end (`run.services`): with no
/// `[[output]]` it only idles. The bridge starts when `[bridge]` is set.
pub const SERVICES: [&str; 6] =
    ["bridge", "kinematics", "camera-ingest", "vision-inference", "display-output", "force-synthesis"];

/// The services force-synthesis watches in place of `service` (`service` itself when it is a
/// producer); the bridge stands in for every producer not started on this host (`local`): a
/// remote producer's output only arrives here through it, so its loss is the bridge's.
pub(crate) fn watched_as<'a>(service: &'a str, local: &[&str]) -> Vec<&'a str> {
    if service == crate::bridge::SERVICE {
        return ["kinematics", "camera-ingest", "vision-inference"]
            .into_iter()
            .filter(|p| !local.contains(p))
            .collect();
    }
    if crate::force::liveness_bit(service).is_some() { vec![service] } else { Vec::new() }
}

/// `haptics run` options.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Config file [default: config/default.toml, looked up in the current directory, then in
    /// the project this executable was built from].
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Stop after this many seconds (overrides `run.duration_s`).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Directory for the latency reports (HdrHistogram logs, per-service JSON, summary.json).
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Shared-memory instance (overrides `run.instance`).
    #[arg(long)]
    pub instance: Option<String>,
    /// Run only this host's share of a split deployment: `[part.<name>]` of the config (its
    /// `instance`, `services` and `[bridge]`).
    #[arg(long)]
    pub part: Option<String>,
    /// Record every force tick to this CSV file (and its schema to `<file>.schema.json`); its
    /// directory must exist and be writable.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Directory holding the service binaries (default: next to this executable).
    #[arg(long)]
    pub bin_dir: Option<PathBuf>,
    /// Serve a live browser view of the run at this address [`--view` alone: 127.0.0.1:8080;
    /// port 0: any free port]. Another address than loopback only when given, with a warning.
    #[arg(long, num_args = 0..=1, default_missing_value = "127.0.0.1:8080")]
    pub view: Option<std::net::SocketAddr>,
}

/// summary.json.
#[derive(Debug, Serialize)]
pub struct RunSummary {
    pub instance: String,
    pub duration_s: f64,
    /// The run's epoch on CLOCK_MONOTONIC and CLOCK_REALTIME (every `*_ns` of the run's
    /// reports and recording is CLOCK_MONOTONIC).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wall_clock_anchor: Option<WallClockAnchor>,
    pub pids: BTreeMap<String, u32>,
    pub stages: BTreeMap<String, StageSummary>,
    pub counters: BTreeMap<String, u64>,
    /// Restarts per service under `[run.supervision]` (absent when none).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub restarts: BTreeMap<String, u32>,
    /// `[vision.onnxruntime]` when vision models ran (absent without them).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub onnxruntime: Option<haptics_runtime::vision_config::OnnxRuntimeConfig>,
}

pub(crate) struct Running {
    pub(crate) name: &'static str,
    pub(crate) child: Child,
    stdin: Option<ChildStdin>,
}

impl Running {
    /// Writes one line of the launcher protocol (`lifecycle`) to the service's stdin.
    pub(crate) fn send_line(&mut self, line: &str) -> anyhow::Result<()> {
        let stdin = self.stdin.as_mut().with_context(|| format!("{}: stdin already closed", self.name))?;
        writeln!(stdin, "{line}").and_then(|_| stdin.flush()).with_context(|| format!("cannot write to {}", self.name))
    }
}

fn free_shm_bytes() -> Option<u64> {
    let path = std::ffi::CString::new("/dev/shm").ok()?;
    // SAFETY: an all-zero statvfs is a valid value of this plain C struct.
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: statvfs writes only into the struct we own; the path is a valid C string.
    (unsafe { libc::statvfs(path.as_ptr(), &mut s) } == 0).then(|| s.f_bavail as u64 * s.f_frsize as u64)
}

/// Where the service binaries are: `--bin-dir`, else the directory of this executable.
fn bin_dir(args: &RunArgs) -> anyhow::Result<PathBuf> {
    if let Some(d) = &args.bin_dir {
        return Ok(d.clone());
    }
    let exe = std::env::current_exe().context("cannot locate the haptics executable")?;
    Ok(exe.parent().map(Path::to_owned).unwrap_or_default())
}

fn stop_child(run: &mut Running, timeout: Duration) -> Option<std::process::ExitStatus> {
    // Closing stdin also ends a service still waiting for START (a blocking read that signals
    // do not interrupt) and is the service's cue that the launcher is going away.
    drop(run.stdin.take());
    let pid = run.child.id() as libc::pid_t;
    // SAFETY: kill with a pid we spawned and have not reaped. SIGCONT after SIGTERM lets a
    // stopped (SIGSTOP) service handle the SIGTERM instead of waiting out the timeout.
    unsafe {
        libc::kill(pid, libc::SIGTERM);
        libc::kill(pid, libc::SIGCONT);
    }
    let deadline = Instant::now() + timeout;
    loop {
        if let Ok(Some(status)) = run.child.try_wait() {
            return Some(status);
        }
        if Instant::now() >= deadline {
            eprintln!("[haptics] {} did not stop within {:?}; killing it", run.name, timeout);
            let _ = run.child.kill();
            return run.child.wait().ok();
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// A step that ends the run early, with the line to print and the exit code (2: bad arguments
/// or config, 3: not enough shared memory, 1: a service failed, 130: interrupted).
#[derive(Debug, thiserror::Error)]
#[error("{message}")]
struct EarlyExit {
    code: i32,
    message: String,
}

fn early(code: i32, message: impl Into<String>) -> anyhow::Error {
    EarlyExit { code, message: message.into() }.into()
}

/// Runs the pipeline; returns the process exit code. Whatever happened, once every service is
/// gone the shared memory of any that did not exit cleanly is removed, so a failed start or a
/// killed service leaves nothing in /dev/shm.
pub fn run(args: &RunArgs) -> anyhow::Result<i32> {
    let result = run_pipeline(args);
    let instance = args.instance.clone().or_else(|| {
        resolve_config(args.config.as_deref())
            .ok()
            .and_then(|p| Config::load_part(&p, args.part.as_deref()).ok())
            .map(|c| c.run.instance)
    });
    if let Some(instance) = instance.filter(|i| transport::is_valid_instance(i)) {
        let _ = transport::remove_stale_resources(&instance);
        let _ = transport::remove_instance_leftovers(&instance);
    }
    match result {
        Err(e) => match e.downcast_ref::<EarlyExit>() {
            Some(exit) => {
                if !exit.message.is_empty() {
                    eprintln!("[haptics] {}", exit.message);
                }
                Ok(exit.code)
            }
            None => Err(e),
        },
        ok => ok,
    }
}

/// Everything checked before any service starts.
struct Plan {
    config: Config,
    config_path: PathBuf,
    instance: String,
    duration_s: Option<f64>,
    report_dir: PathBuf,
    bins: PathBuf,
    /// What this host starts, in start order.
    services: Vec<&'static str>,
}

/// The pipeline in its steps: plan → spawn → await ready → start on one epoch → supervise →
/// stop in reverse order → collect the reports.
fn run_pipeline(args: &RunArgs) -> anyhow::Result<i32> {
    let plan = plan(args)?;
    lifecycle::install_termination_handlers();
    let (ready_tx, ready_rx) = crossbeam_channel::unbounded::<ReadyEvent>();
    let spawner = Spawner { args, plan: &plan, ready_tx };
    let mut running = spawn_services(&spawner)?;
    if let Err(e) = await_ready(&mut running, &ready_rx, plan.config.run.ready_timeout_s) {
        stop_all(&mut running, Duration::from_secs(2));
        return Err(e);
    }
    let epoch_ns = start_on_one_epoch(&mut running)?;
    let view = match args.view {
        Some(addr) => {
            crate::view::ViewProcess::spawn(&plan.bins, &plan.config_path, &plan.instance, &plan.report_dir, addr)
                .map_err(|e| {
                    eprintln!("[haptics] warning: running without the view: {}", crate::common::error_chain(&e))
                })
                .ok()
        }
        None => None,
    };
    let anchor = WallClockAnchor::of(epoch_ns);
    println!(
        "[haptics] all services ready; running{}",
        plan.duration_s.map(|d| format!(" for {d} s")).unwrap_or_else(|| " until Ctrl-C".into())
    );
    let started = Instant::now();
    let supervision = crate::supervise::Supervision {
        config: &plan.config.run.supervision,
        epoch_ns,
        instance: &plan.instance,
        ready_timeout: Duration::from_secs_f64(plan.config.run.ready_timeout_s),
        ready: &ready_rx,
        respawn: &mut |index: usize, running: &[Running]| spawner.spawn(index, running),
        local: &plan.services,
    };
    let (failure, restarts) = crate::supervise::watch(&mut running, supervision, started, plan.duration_s);
    let elapsed_s = started.elapsed().as_secs_f64();
    if let Some(f) = &failure {
        eprintln!("[haptics] {f}; stopping the run");
    }
    let pids: BTreeMap<String, u32> = running.iter().map(|r| (r.name.to_owned(), r.child.id())).collect();
    let mut unclean = stop_in_order(&mut running, Duration::from_secs_f64(plan.config.run.stop_timeout_s));
    if let Some(view) = view {
        view.stop(Duration::from_secs(2));
    }
    if failure.is_some() {
        // The dead service is already named; the others' exit is a consequence.
        unclean.clear();
    }
    let mut summary = collect_reports(&plan.report_dir, &plan.instance, elapsed_s, pids, Some(anchor), &plan.services)?;
    let onnxruntime =
        haptics_runtime::vision::setup(&plan.config.vision).is_some().then_some(plan.config.vision.onnxruntime);
    if !restarts.is_empty() || onnxruntime.is_some() {
        summary.restarts = restarts;
        summary.onnxruntime = onnxruntime;
        write_summary(&plan.report_dir, &summary)?;
    }
    print_table(&summary);
    println!("[haptics] reports in {}", plan.report_dir.display());
    if failure.is_some() {
        return Ok(1);
    }
    if !unclean.is_empty() {
        eprintln!("[haptics] services that did not stop cleanly: {}", unclean.join(", "));
        return Ok(1);
    }
    Ok(0)
}

/// Loads and checks the config and arguments, checks /dev/shm, removes stale shared memory of
/// the instance, prepares the report directory and finds the binaries.
fn plan(args: &RunArgs) -> anyhow::Result<Plan> {
    let config_path = resolve_config(args.config.as_deref()).map_err(|e| early(2, e))?;
    let config = Config::load_part(&config_path, args.part.as_deref()).map_err(|e| early(2, e.to_string()))?;
    let services: Vec<&'static str> = SERVICES
        .into_iter()
        .filter(|s| {
            if *s == crate::bridge::SERVICE {
                config.bridge.is_some()
            } else {
                config.run.services.iter().any(|c| c == s)
            }
        })
        .collect();
    if let Some(record) = &args.record {
        check_record_path(record).map_err(|e| early(2, e))?;
    }
    if let Some(addr) = args.view {
        crate::view::check_address(addr).map_err(|e| early(2, e))?;
    }
    crate::supervise::check_scenario(&config).map_err(|e| early(2, crate::common::error_chain(&e)))?;
    let instance = args.instance.clone().unwrap_or_else(|| config.run.instance.clone());
    if !transport::is_valid_instance(&instance) {
        return Err(early(
            2,
            format!("--instance `{instance}` is invalid: use 1-32 characters of a-z, 0-9, '-' or '_'"),
        ));
    }
    let duration_s = args.duration.or(config.run.duration_s);
    if let Some(d) = duration_s
        && !(d.is_finite() && d > 0.0)
    {
        return Err(early(2, format!("--duration must be a positive number of seconds, got {d}")));
    }
    let needed = transport::shm_budget_bytes();
    match free_shm_bytes() {
        Some(free) if free < needed => {
            return Err(early(
                3,
                format!(
                    "/dev/shm has {:.1} MB free but the pipeline needs {:.1} MB of shared memory. \
                     Free space there, or give the container more (docker run --shm-size=128m).",
                    free as f64 / 1e6,
                    needed as f64 / 1e6
                ),
            ));
        }
        None => eprintln!("[haptics] warning: cannot read the free space of /dev/shm; continuing"),
        Some(_) => {}
    }
    let cleanup = transport::remove_stale_resources(&instance)?;
    if cleanup.dead_nodes > 0 {
        eprintln!(
            "[haptics] removed stale shared memory of {} dead node(s) of an earlier run ({} failed)",
            cleanup.removed, cleanup.failed
        );
    }
    let report_dir = match &args.report {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("haptics-report-{}", std::process::id())),
    };
    std::fs::create_dir_all(&report_dir)
        .with_context(|| format!("cannot create report directory {}", report_dir.display()))?;
    write_iceoryx2_config(&report_dir, &instance)?;
    for service in SERVICES {
        let _ = std::fs::remove_file(report_dir.join(format!("{service}.json")));
        let _ = std::fs::remove_file(haptics_runtime::latency::live_hlog_path(&report_dir, service));
    }
    let bins = bin_dir(args)?;
    let view_bin = args.view.map(|_| crate::view::SERVICE);
    for service in services.iter().copied().chain(view_bin) {
        let path = bins.join(service);
        if !path.is_file() {
            bail!(
                "service binary {} not found; build the workspace first (`cargo build --release --workspace`) or pass --bin-dir",
                path.display()
            );
        }
    }
    Ok(Plan { config, config_path, instance, duration_s, report_dir, bins, services })
}

/// The default config, relative to the current directory or to the project.
const DEFAULT_CONFIG: &str = "config/default.toml";

/// The config file to load: `--config` as given, else [`DEFAULT_CONFIG`] in the current
/// directory, else in the project of this executable (`<exe>/../../config/` when it runs from
/// `target/<profile>/`), else in the project it was built from. The error lists where it looked.
pub fn resolve_config(given: Option<&Path>) -> Result<PathBuf, String> {
    if let Some(path) = given {
        return Ok(path.to_owned());
    }
    let mut candidates = vec![PathBuf::from(DEFAULT_CONFIG)];
    if let Some(project) = std::env::current_exe().ok().and_then(|e| e.parent()?.parent()?.parent().map(Path::to_owned))
    {
        candidates.push(project.join(DEFAULT_CONFIG));
    }
    candidates.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(DEFAULT_CONFIG));
    if let Some(found) = candidates.iter().find(|p| p.is_file()) {
        return Ok(found.clone());
    }
    let looked: Vec<String> = candidates.iter().map(|p| p.display().to_string()).collect();
    Err(format!("no --config given and no {DEFAULT_CONFIG} found; looked in: {}", looked.join(", ")))
}

/// A recording must be creatable: its directory exists and is writable, and it is no directory.
fn check_record_path(record: &Path) -> Result<(), String> {
    let parent = match record.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if record.is_dir() {
        return Err(format!("--record {}: is a directory, not a file", record.display()));
    }
    if !parent.is_dir() {
        return Err(format!("--record {}: directory {} does not exist", record.display(), parent.display()));
    }
    let c_parent = std::ffi::CString::new(parent.as_os_str().as_encoded_bytes())
        .map_err(|_| format!("--record {}: the path contains a NUL byte", record.display()))?;
    // SAFETY: access only reads the NUL-terminated path we own.
    if unsafe { libc::access(c_parent.as_ptr(), libc::W_OK | libc::X_OK) } != 0 {
        return Err(format!("--record {}: directory {} is not writable", record.display(), parent.display()));
    }
    if record.exists() && std::fs::OpenOptions::new().append(true).open(record).is_err() {
        return Err(format!("--record {}: the file exists and is not writable", record.display()));
    }
    Ok(())
}

/// Writes `<report>/iceoryx2.toml` and `<report>/config/iceoryx2.toml` (where iceoryx2 looks).
fn write_iceoryx2_config(report_dir: &Path, instance: &str) -> anyhow::Result<()> {
    let text = transport::iceoryx2_config_toml(instance);
    let config_dir = report_dir.join("config");
    std::fs::create_dir_all(&config_dir).with_context(|| format!("cannot create {}", config_dir.display()))?;
    for path in [report_dir.join("iceoryx2.toml"), config_dir.join("iceoryx2.toml")] {
        std::fs::write(&path, &text).with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// A service's start-up news: (service index, pid, true: said READY / false: exited before READY).
pub(crate) type ReadyEvent = (usize, u32, bool);
pub(crate) type ReadyEvents = crossbeam_channel::Receiver<ReadyEvent>;

/// Starts services of the plan, at the run's start and when supervision restarts one.
struct Spawner<'a> {
    args: &'a RunArgs,
    plan: &'a Plan,
    ready_tx: crossbeam_channel::Sender<ReadyEvent>,
}

impl Spawner<'_> {
    /// Starts service `index`; a thread forwards its stdout and reports READY (true) or an exit
    /// before READY (false). `running` are the services started before it (force-synthesis
    /// watches their pids).
    fn spawn(&self, index: usize, running: &[Running]) -> anyhow::Result<Running> {
        let (args, plan) = (self.args, self.plan);
        let service = plan.services[index];
        let mut cmd = Command::new(plan.bins.join(service));
        cmd.arg("--config")
            .arg(&plan.config_path)
            .arg("--instance")
            .arg(&plan.instance)
            .arg("--report-dir")
            .arg(&plan.report_dir);
        if let Some(part) = &args.part {
            cmd.arg("--part").arg(part);
        }
        if args.view.is_some() {
            cmd.arg("--live-latency");
        }
        if service == "force-synthesis" {
            if let Some(record) = &args.record {
                cmd.arg("--record").arg(record);
            }
            // Liveness: force-synthesis watches every producer of its inputs (display-output,
            // downstream of it, has its own watchdog).
            for r in running {
                for producer in watched_as(r.name, &plan.services) {
                    cmd.arg("--watch").arg(format!("{producer}={}", r.child.id()));
                }
            }
        }
        cmd.stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::inherit());
        let mut child =
            cmd.spawn().with_context(|| format!("cannot start {service} ({})", plan.bins.join(service).display()))?;
        println!("[haptics] started {service:<17} pid {}", child.id());
        if let Some(stdout) = child.stdout.take() {
            let tx = self.ready_tx.clone();
            let pid = child.id();
            std::thread::spawn(move || forward_output(stdout, index, pid, &tx));
        }
        let stdin = child.stdin.take();
        Ok(Running { name: service, child, stdin })
    }
}

/// Starts every service in order.
fn spawn_services(spawner: &Spawner) -> anyhow::Result<Vec<Running>> {
    let mut running: Vec<Running> = Vec::new();
    for i in 0..spawner.plan.services.len() {
        match spawner.spawn(i, &running) {
            Ok(r) => running.push(r),
            Err(e) => {
                stop_all(&mut running, Duration::from_secs(2));
                return Err(e);
            }
        }
    }
    Ok(running)
}

/// Prints a service's stdout, except its READY line, which goes to the channel instead.
fn forward_output(
    stdout: std::process::ChildStdout,
    index: usize,
    pid: u32,
    ready: &crossbeam_channel::Sender<ReadyEvent>,
) {
    let mut saw_ready = false;
    for line in BufReader::new(stdout).lines() {
        let Ok(line) = line else { break };
        if !saw_ready && line.trim() == lifecycle::READY_LINE {
            saw_ready = true;
            let _ = ready.send((index, pid, true));
        } else {
            println!("{line}");
        }
    }
    if !saw_ready {
        let _ = ready.send((index, pid, false));
    }
}

/// Waits until every service said READY; a service that exits first, the timeout or Ctrl-C end
/// the run.
fn await_ready(running: &mut [Running], ready_rx: &ReadyEvents, timeout_s: f64) -> anyhow::Result<()> {
    let ready_deadline = Instant::now() + Duration::from_secs_f64(timeout_s);
    let mut ready = vec![false; running.len()];
    while !ready.iter().all(|r| *r) {
        let remaining = ready_deadline.saturating_duration_since(Instant::now());
        match ready_rx.recv_timeout(remaining.min(Duration::from_millis(100))) {
            Ok((i, _, true)) => ready[i] = true,
            Ok((i, _, false)) => {
                let status = running[i].child.wait().ok();
                return Err(early(1, format!("{} exited before it was ready ({})", running[i].name, describe(status))));
            }
            Err(_) if Instant::now() >= ready_deadline => {
                let late: Vec<_> = running.iter().zip(&ready).filter(|(_, r)| !**r).map(|(s, _)| s.name).collect();
                return Err(early(1, format!("not ready within {timeout_s} s: {}", late.join(", "))));
            }
            Err(_) => {}
        }
        if lifecycle::stop_requested() {
            return Err(early(130, ""));
        }
    }
    Ok(())
}

/// Sends START with one epoch a short lead ahead, so every service is waiting on it before it
/// passes.
fn start_on_one_epoch(running: &mut [Running]) -> anyhow::Result<u64> {
    let epoch_ns = clock::now_ns() + 20_000_000;
    for r in running {
        r.send_line(&format!("{}{epoch_ns}", lifecycle::START_PREFIX))?;
    }
    Ok(epoch_ns)
}

/// Stops the services in reverse start order; returns those that did not exit cleanly.
fn stop_in_order(running: &mut [Running], timeout: Duration) -> Vec<String> {
    let mut unclean = Vec::new();
    for r in running.iter_mut().rev() {
        match stop_child(r, timeout) {
            Some(s) if s.success() => {}
            other => unclean.push(format!("{} ({})", r.name, describe(other))),
        }
    }
    unclean
}

pub(crate) fn describe(status: Option<std::process::ExitStatus>) -> String {
    use std::os::unix::process::ExitStatusExt;
    match status {
        Some(s) => match (s.code(), s.signal()) {
            (Some(c), _) => format!("exit code {c}"),
            (None, Some(sig)) => format!("killed by signal {sig}"),
            _ => "unknown status".into(),
        },
        None => "status unknown".into(),
    }
}

fn stop_all(running: &mut [Running], timeout: Duration) {
    for r in running.iter_mut().rev() {
        if let Ok(None) = r.child.try_wait() {
            stop_child(r, timeout);
        }
    }
}

/// Merges the services' JSON reports into `summary.json`.
pub fn collect_reports(
    dir: &Path,
    instance: &str,
    duration_s: f64,
    pids: BTreeMap<String, u32>,
    wall_clock_anchor: Option<WallClockAnchor>,
    services: &[&str],
) -> anyhow::Result<RunSummary> {
    let mut summary = RunSummary {
        instance: instance.to_owned(),
        duration_s,
        wall_clock_anchor,
        pids,
        stages: BTreeMap::new(),
        counters: BTreeMap::new(),
        restarts: BTreeMap::new(),
        onnxruntime: None,
    };
    for service in services {
        let path = dir.join(format!("{service}.json"));
        let Ok(bytes) = std::fs::read(&path) else {
            eprintln!("[haptics] no latency report from {service} ({} missing)", path.display());
            continue;
        };
        let report: ServiceReport =
            serde_json::from_slice(&bytes).with_context(|| format!("report {} does not parse", path.display()))?;
        summary.stages.extend(report.stages);
        summary.counters.extend(report.counters);
    }
    write_summary(dir, &summary)?;
    Ok(summary)
}

fn write_summary(dir: &Path, summary: &RunSummary) -> anyhow::Result<()> {
    let path = dir.join("summary.json");
    std::fs::write(&path, serde_json::to_vec_pretty(summary)?)
        .with_context(|| format!("cannot write {}", path.display()))
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1e3)
}

/// Prints the per-stage table (µs) and the counters.
pub fn print_table(summary: &RunSummary) {
    println!(
        "\n{:<28} {:>9} {:>10} {:>10} {:>10} {:>10} {:>10}",
        "stage (µs)", "count", "p50", "p90", "p99", "p99.9", "max"
    );
    for (name, s) in &summary.stages {
        println!(
            "{:<28} {:>9} {:>10} {:>10} {:>10} {:>10} {:>10}",
            name,
            s.count,
            us(s.p50_ns),
            us(s.p90_ns),
            us(s.p99_ns),
            us(s.p999_ns),
            us(s.max_ns)
        );
    }
    let counters: Vec<String> = summary.counters.iter().map(|(k, v)| format!("{k}={v}")).collect();
    println!("\ncounters: {}", counters.join(" "));
    if let Some(o) = &summary.onnxruntime {
        println!("onnxruntime: {o}");
    }
    if let (Some(ticks), Some(span_us)) = (summary.counters.get("force_ticks"), summary.counters.get("force_span_us"))
        && *span_us > 0
    {
        let late = summary.counters.get("late_ticks").copied().unwrap_or(0);
        println!(
            "force loop: {ticks} ticks over {:.3} s of deadlines (incl. shutdown fade) = {:.1} ticks/s; {} on time, {late} late",
            *span_us as f64 / 1e6,
            *ticks as f64 / (*span_us as f64 / 1e6),
            ticks - late
        );
    }
}
