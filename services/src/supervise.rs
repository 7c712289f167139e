//! The launcher's supervision: what it watches while the run goes, the checks it makes before
//! any service starts, and `haptics clean`.
//!
//! Each service is watched through its process: exited (waitpid), or stopped (`T` in
//! `/proc/<pid>/stat`: SIGSTOP, a debugger) — the same rule as force-synthesis's liveness watch
//! (`haptics_runtime::liveness`). A running or sleeping service is alive however late its
//! messages are; lateness is force-synthesis's freshness check. On a failure the policy of
//! `[run.supervision]` applies; `on_failure = "stop"` names the service and the reason in one
//! line and ends the run.

use crate::launcher::{Running, describe};
use anyhow::Context;
use haptics_runtime::config::{CameraSource, Config, KinematicsSource};
use haptics_runtime::liveness::{self, ProcessState};
use haptics_runtime::{lifecycle, transport};
use std::time::{Duration, Instant};

/// Runs until the duration ends, Ctrl-C, or a service dies or stops (returned as the reason,
/// one line naming the service).
pub(crate) fn watch(
    running: &mut [Running],
    started: Instant,
    duration_s: Option<f64>,
    poll: Duration,
) -> Option<String> {
    loop {
        if lifecycle::stop_requested() {
            return None;
        }
        if let Some(d) = duration_s
            && started.elapsed().as_secs_f64() >= d
        {
            return None;
        }
        for r in running.iter_mut() {
            let pid = r.child.id();
            if let Ok(Some(status)) = r.child.try_wait() {
                return Some(format!("service {} (pid {pid}) died: {}", r.name, describe(Some(status))));
            }
            if liveness::process_state(pid) == ProcessState::Stopped {
                return Some(format!("service {} (pid {pid}) is {}", r.name, ProcessState::Stopped.describe()));
            }
        }
        std::thread::sleep(poll);
    }
}

/// The twin's scenario loads (when a source is the twin), checked before any service starts so
/// a bad scenario is one error, not four.
pub(crate) fn check_scenario(config: &Config) -> anyhow::Result<()> {
    if config.camera.source == CameraSource::Twin || config.kinematics.source == KinematicsSource::Twin {
        haptics_lab::twin::scenario::Scenario::load(&config.twin.scenario).context("twin.scenario")?;
    }
    Ok(())
}

/// `haptics clean` options.
#[derive(Debug, Clone, clap::Args)]
pub struct CleanArgs {
    /// Shared-memory instance to clean (default: `run.instance` of --config, else "haptics").
    #[arg(long)]
    pub instance: Option<String>,
    /// Config whose `run.instance` to clean.
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
}

/// Removes the shared memory that dead processes of an instance left behind (a `kill -9` of the
/// launcher and its services). Resources of live processes are left alone.
pub fn clean(args: &CleanArgs) -> anyhow::Result<i32> {
    let instance = match (&args.instance, &args.config) {
        (Some(i), _) => i.clone(),
        (None, Some(path)) => Config::load(path)?.run.instance,
        (None, None) => Config::default().run.instance,
    };
    if !transport::is_valid_instance(&instance) {
        eprintln!("[haptics] --instance `{instance}` is invalid: use 1-32 characters of a-z, 0-9, '-' or '_'");
        return Ok(2);
    }
    let report = transport::remove_stale_resources(&instance)?;
    println!(
        "[haptics] instance {instance}: {} dead node(s), {} removed, {} failed",
        report.dead_nodes, report.removed, report.failed
    );
    Ok(if report.failed > 0 { 1 } else { 0 })
}
