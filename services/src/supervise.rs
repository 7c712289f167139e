//! The launcher's supervision: what it watches while the run goes, the checks it makes before
//! any service starts, and `haptics clean`.
//!
//! Each service is watched through its process: exited (waitpid), or stopped (`T` in
//! `/proc/<pid>/stat`: SIGSTOP, a debugger) — the same rule as force-synthesis's liveness watch
//! (`haptics_runtime::liveness`). A running or sleeping service is alive however late its
//! messages are; lateness is force-synthesis's freshness check. On a failure the policy of
//! `[run.supervision]` applies: `"stop"` names the service and the reason in one line and ends
//! the run; `"restart"` kills what is left, waits a doubling back-off, starts the service again,
//! hands it the run's epoch when it is READY (it joins the running schedule) and tells
//! force-synthesis its new pid (`WATCH` on its stdin): the force loop never restarts, it fades on
//! the fault and resumes when the producer publishes again.

use crate::launcher::{ReadyEvents, Running, describe, watched_as};
use anyhow::Context;
use haptics_runtime::config::{CameraSource, Config, KinematicsSource, OnFailure, SupervisionConfig};
use haptics_runtime::liveness::{self, ProcessState};
use haptics_runtime::{lifecycle, transport};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// What supervision needs to restart a service.
pub(crate) struct Supervision<'a> {
    pub config: &'a SupervisionConfig,
    /// The run's epoch: a restarted service joins the running schedule on it.
    pub epoch_ns: u64,
    pub instance: &'a str,
    pub ready_timeout: Duration,
    pub ready: &'a ReadyEvents,
    /// Starts service `index` again (the others given for the command line).
    pub respawn: &'a mut dyn FnMut(usize, &[Running]) -> anyhow::Result<Running>,
    /// The services started on this host.
    pub local: &'a [&'static str],
}

/// Where a service is in its supervision.
#[derive(Debug, Clone, Copy)]
enum Phase {
    Up,
    /// Failed; restarts at `at`.
    BackingOff {
        at: Instant,
    },
    /// Restarted; not READY yet.
    Starting {
        since: Instant,
    },
}

/// Runs until the duration ends, Ctrl-C, or a failure the policy answers with a stop (returned
/// as the reason, one line naming the service). Also returns the restarts made per service.
pub(crate) fn watch(
    running: &mut [Running],
    sup: Supervision,
    started: Instant,
    duration_s: Option<f64>,
) -> (Option<String>, BTreeMap<String, u32>) {
    let poll = Duration::from_secs_f64(sup.config.poll_ms / 1000.0);
    let mut phase = vec![Phase::Up; running.len()];
    let mut restarts = vec![0u32; running.len()];
    let made = |restarts: &[u32]| -> BTreeMap<String, u32> {
        sup.local.iter().zip(restarts).filter(|(_, n)| **n > 0).map(|(s, n)| ((*s).to_owned(), *n)).collect()
    };
    loop {
        if lifecycle::stop_requested() {
            return (None, made(&restarts));
        }
        if let Some(d) = duration_s
            && started.elapsed().as_secs_f64() >= d
        {
            return (None, made(&restarts));
        }
        let mut failures: Vec<(usize, String)> = Vec::new();
        while let Ok((i, pid, ready)) = sup.ready.try_recv() {
            let Phase::Starting { since } = phase[i] else { continue };
            if running[i].child.id() != pid {
                continue;
            }
            if !ready {
                let status = running[i].child.wait().ok();
                failures.push((
                    i,
                    format!("restarted service {} exited before it was ready ({})", sup.local[i], describe(status)),
                ));
                continue;
            }
            match rejoin(running, i, sup.epoch_ns, sup.local) {
                Ok(()) => {
                    println!(
                        "[haptics] {} rejoined the run (pid {pid}) {:.0} ms after its restart",
                        sup.local[i],
                        since.elapsed().as_secs_f64() * 1e3
                    );
                    phase[i] = Phase::Up;
                }
                Err(e) => return (Some(crate::common::error_chain(&e)), made(&restarts)),
            }
        }
        for i in 0..running.len() {
            match phase[i] {
                Phase::Up => {
                    let r = &mut running[i];
                    let pid = r.child.id();
                    if let Ok(Some(status)) = r.child.try_wait() {
                        failures.push((i, format!("service {} (pid {pid}) died: {}", r.name, describe(Some(status)))));
                    } else if liveness::process_state(pid) == ProcessState::Stopped {
                        failures.push((
                            i,
                            format!("service {} (pid {pid}) is {}", r.name, ProcessState::Stopped.describe()),
                        ));
                    }
                }
                Phase::BackingOff { at } if Instant::now() >= at => {
                    // The dead process's ports and samples, before the new one opens its own.
                    let _ = transport::remove_stale_resources(sup.instance);
                    match (sup.respawn)(i, running) {
                        Ok(r) => {
                            running[i] = r;
                            phase[i] = Phase::Starting { since: Instant::now() };
                        }
                        Err(e) => {
                            return (
                                Some(format!("restarting {}: {}", sup.local[i], crate::common::error_chain(&e))),
                                made(&restarts),
                            );
                        }
                    }
                }
                Phase::Starting { since } if since.elapsed() > sup.ready_timeout => {
                    failures.push((
                        i,
                        format!("restarted service {} was not ready within {:?}", sup.local[i], sup.ready_timeout),
                    ));
                }
                _ => {}
            }
        }
        for (i, reason) in failures {
            let name = sup.local[i];
            if sup.config.policy(name) == OnFailure::Stop {
                return (Some(reason), made(&restarts));
            }
            if restarts[i] >= sup.config.max_restarts {
                return (
                    Some(format!(
                        "{reason}; it was restarted {} time(s), the limit (run.supervision.max_restarts)",
                        restarts[i]
                    )),
                    made(&restarts),
                );
            }
            kill_and_reap(&mut running[i]);
            restarts[i] += 1;
            let backoff_ms = sup.config.backoff_ms(restarts[i]);
            eprintln!(
                "[haptics] {reason}; restarting it in {backoff_ms:.0} ms (restart {} of {})",
                restarts[i], sup.config.max_restarts
            );
            phase[i] = Phase::BackingOff { at: Instant::now() + Duration::from_secs_f64(backoff_ms / 1e3) };
        }
        std::thread::sleep(poll);
    }
}

/// Starts a READY restarted service on the run's epoch and tells force-synthesis, which watches
/// the producers' liveness, the new pid.
fn rejoin(running: &mut [Running], index: usize, epoch_ns: u64, local: &[&str]) -> anyhow::Result<()> {
    running[index].send_line(&format!("{}{epoch_ns}", lifecycle::START_PREFIX))?;
    let (name, pid) = (running[index].name, running[index].child.id());
    if let Some(force) = running.iter_mut().find(|r| r.name == "force-synthesis") {
        for producer in watched_as(name, local) {
            force.send_line(&format!("{}{producer}={pid}", lifecycle::WATCH_PREFIX))?;
        }
    }
    Ok(())
}

/// Ends what is left of a failed service (SIGKILL also ends a stopped one) and reaps it.
fn kill_and_reap(r: &mut Running) {
    if let Ok(None) = r.child.try_wait() {
        let _ = r.child.kill();
    }
    let _ = r.child.wait();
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
    let leftovers = transport::remove_instance_leftovers(&instance)?;
    println!(
        "[haptics] instance {instance}: {} dead node(s), {} removed, {} failed; {leftovers} management file(s) removed",
        report.dead_nodes, report.removed, report.failed
    );
    Ok(if report.failed > 0 { 1 } else { 0 })
}
