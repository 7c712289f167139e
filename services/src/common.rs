//! What every service process shares: its command line, start-up and the end-of-run report.

use anyhow::Context;
use haptics_runtime::config::Config;
use haptics_runtime::latency::StageSet;
use haptics_runtime::{clock, lifecycle, transport::Endpoint};
use std::path::PathBuf;

/// Command line of every service binary.
#[derive(Debug, Clone, clap::Args)]
pub struct ServiceArgs {
    /// The run's config file.
    #[arg(long)]
    pub config: PathBuf,
    /// Shared-memory instance (overrides `run.instance`).
    #[arg(long)]
    pub instance: Option<String>,
    /// This host's `[part.<name>]` of a split deployment.
    #[arg(long)]
    pub part: Option<String>,
    /// Directory for this service's latency report (`<service>.hlog`, `<service>.json`).
    #[arg(long)]
    pub report_dir: Option<PathBuf>,
    /// Record every force tick to this CSV file (force-synthesis only).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Run without a launcher: no ready/start handshake; the epoch is now.
    #[arg(long)]
    pub standalone: bool,
    /// A producer whose liveness force-synthesis watches, `service=pid` (given by the launcher).
    #[arg(long = "watch", value_parser = parse_watch)]
    pub watch: Vec<(String, u32)>,
    /// Append each second's latency intervals to `<report-dir>/<service>.live.hlog` while
    /// running (given by the launcher for `haptics run --view`).
    #[arg(long)]
    pub live_latency: bool,
}

pub(crate) fn parse_watch(text: &str) -> Result<(String, u32), String> {
    let (name, pid) = text.split_once('=').ok_or_else(|| format!("`{text}`: expected service=pid"))?;
    let pid = pid.parse::<u32>().map_err(|e| format!("`{text}`: bad pid: {e}"))?;
    Ok((name.to_owned(), pid))
}

/// A started service: its config, its iceoryx2 endpoint.
pub struct Started {
    pub config: Config,
    pub instance: String,
    pub endpoint: Endpoint,
}

/// Loads the config, installs signal handlers and opens the service's node.
pub fn start(args: &ServiceArgs, service: &str) -> anyhow::Result<Started> {
    lifecycle::install_termination_handlers();
    let config = Config::load_part(&args.config, args.part.as_deref())?;
    if let Some(refused) = lifecycle::keep_off_cpu(config.force.cpu) {
        warn(service, refused);
    }
    let instance = args.instance.clone().unwrap_or_else(|| config.run.instance.clone());
    let endpoint = Endpoint::open(&instance, service)?;
    Ok(Started { config, instance, endpoint })
}

/// The ready/start handshake with the launcher (or now, standalone): returns the run's epoch.
pub fn wait_for_epoch(args: &ServiceArgs) -> anyhow::Result<u64> {
    wait_for_epoch_then(args, |_| {})
}

/// [`wait_for_epoch`], with a handler for the launcher's later lines (see `lifecycle`).
pub fn wait_for_epoch_then(args: &ServiceArgs, on_line: impl FnMut(&str) + Send + 'static) -> anyhow::Result<u64> {
    if args.standalone {
        return Ok(clock::now_ns());
    }
    lifecycle::handshake_with_launcher_then(on_line).context("start-up handshake with the launcher failed")
}

/// Starts the service's latency time series at the run's epoch, streamed live to the report
/// directory when `--live-latency` asks for it.
pub fn begin_stages(args: &ServiceArgs, stages: &mut StageSet, epoch_ns: u64) {
    stages.begin(epoch_ns);
    if args.live_latency
        && let Some(dir) = &args.report_dir
    {
        stages.stream_live(dir);
    }
}

/// Writes the service's latency report when a directory was given, and prints a one-line summary
/// on stderr.
pub fn finish(
    args: &ServiceArgs,
    stages: &mut StageSet,
    service: &str,
    counters: &[(&str, u64)],
) -> anyhow::Result<()> {
    if let Some(dir) = &args.report_dir {
        stages.write_reports(dir, clock::now_ns(), counters)?;
    }
    let summary: Vec<String> = counters.iter().map(|(k, v)| format!("{k}={v}")).collect();
    eprintln!("[{service}] stopped: {}", summary.join(" "));
    Ok(())
}

/// An error and its causes joined by `: ` as `{:#}` prints them, leaving out a cause whose text
/// is already in the message before it (an error message that embeds its source would
/// otherwise be printed twice).
pub fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

/// Prints a warning once on stderr, prefixed with the service name.
pub fn warn(service: &str, message: impl std::fmt::Display) {
    eprintln!("[{service}] warning: {message}");
}
