//! Process lifecycle: termination signals as a flag the loops poll, and the start-up handshake
//! between the launcher and a service.
//!
//! Handshake (line-based, over the child's stdio): the service prints [`READY_LINE`] on stdout
//! once its ports exist; the launcher answers `START <epoch_ns>` on the service's stdin when every
//! service is ready, so all of them share one epoch (the twin's simulated clock starts there).
//! After START the launcher may send further lines ([`WATCH_PREFIX`] `<service>=<pid>`: a
//! producer was restarted under a new pid); a service that cares passes a handler to
//! [`handshake_with_launcher_then`]. End of stdin means the launcher is gone: the service stops.

use std::io::BufRead;
use std::sync::atomic::{AtomicBool, Ordering};

/// Printed by a service on stdout when its ports exist.
pub const READY_LINE: &str = "HAPTICS-READY";
/// Prefix of the launcher's start line.
pub const START_PREFIX: &str = "START ";
/// Prefix of the launcher's line naming a restarted producer's new pid: `WATCH <service>=<pid>`.
pub const WATCH_PREFIX: &str = "WATCH ";

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_termination(_signal: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// Installs SIGINT and SIGTERM handlers that set the stop flag (async-signal-safe: one store).
pub fn install_termination_handlers() {
    for signal in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: a zeroed sigaction with a plain handler is valid; the handler only stores an
        // atomic, which is async-signal-safe.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_termination as *const () as libc::sighandler_t;
            libc::sigemptyset(&mut action.sa_mask);
            libc::sigaction(signal, &action, std::ptr::null_mut());
        }
    }
}

/// Whether a stop was requested (a signal, end of the launcher's stdin, or [`request_stop`]).
#[inline]
pub fn stop_requested() -> bool {
    STOP.load(Ordering::Relaxed)
}

/// Requests a stop from inside the process.
pub fn request_stop() {
    STOP.store(true, Ordering::SeqCst);
}

/// Failure of the start-up handshake.
#[derive(Debug, thiserror::Error)]
pub enum HandshakeError {
    #[error("the launcher closed stdin before sending START")]
    Closed,
    #[error("cannot read the launcher's start line: {0}")]
    Io(#[from] std::io::Error),
    #[error("malformed start line `{0}` (expected `START <epoch_ns>`)")]
    Malformed(String),
}

/// Prints the ready line, waits for `START <epoch_ns>` on stdin, then watches stdin in a
/// background thread: its end (the launcher died) requests a stop. Returns the epoch.
pub fn handshake_with_launcher() -> Result<u64, HandshakeError> {
    handshake_with_launcher_then(|_| {})
}

/// [`handshake_with_launcher`], and every later line from the launcher (trimmed) goes to
/// `on_line`, on the stdin thread (never a real-time one).
pub fn handshake_with_launcher_then(mut on_line: impl FnMut(&str) + Send + 'static) -> Result<u64, HandshakeError> {
    println!("{READY_LINE}");
    use std::io::Write;
    std::io::stdout().flush()?;
    let mut line = String::new();
    let mut stdin = std::io::stdin().lock();
    if stdin.read_line(&mut line)? == 0 {
        return Err(HandshakeError::Closed);
    }
    let epoch_ns = line
        .trim()
        .strip_prefix(START_PREFIX)
        .and_then(|n| n.trim().parse::<u64>().ok())
        .ok_or_else(|| HandshakeError::Malformed(line.trim().to_owned()))?;
    drop(stdin);
    std::thread::Builder::new()
        .name("launcher-watch".into())
        .spawn(move || {
            let mut sink = String::new();
            let stdin = std::io::stdin();
            loop {
                sink.clear();
                match stdin.lock().read_line(&mut sink) {
                    Ok(0) | Err(_) => break,
                    Ok(_) => on_line(sink.trim()),
                }
            }
            request_stop();
        })
        .map_err(HandshakeError::Io)?;
    Ok(epoch_ns)
}

/// Outcome of trying to give this process real-time treatment.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct RealtimeOutcome {
    pub pinned_cpu: Option<usize>,
    pub fifo_priority: Option<i32>,
    pub memory_locked: bool,
    /// Niceness set by [`schedule`].
    pub nice: Option<i32>,
    /// One line per request that was not granted, for one clear warning.
    pub refused: Vec<String>,
}

/// Pins the calling thread to `cpu`, asks for SCHED_FIFO at `priority` and locks memory, as
/// configured. What the OS refuses is reported, not fatal: a benchtop without privileges still runs.
pub fn make_realtime(cpu: Option<usize>, priority: Option<i32>, lock_memory: bool) -> RealtimeOutcome {
    let mut out = RealtimeOutcome::default();
    if let Some(cpu) = cpu {
        if !online_cpus().contains(&cpu) {
            out.refused.push(format!("cpu {cpu} does not exist on this machine"));
        } else if core_affinity::set_for_current(core_affinity::CoreId { id: cpu }) {
            out.pinned_cpu = Some(cpu);
        } else {
            out.refused.push(format!("pinning to cpu {cpu} refused"));
        }
    }
    if let Some(priority) = priority {
        let param = libc::sched_param { sched_priority: priority };
        // SAFETY: plain syscall on the calling thread with a valid parameter struct.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        if rc == 0 {
            out.fifo_priority = Some(priority);
        } else {
            out.refused.push(format!("SCHED_FIFO priority {priority} refused ({})", std::io::Error::last_os_error()));
        }
    }
    if lock_memory {
        // SAFETY: mlockall has no memory-safety preconditions.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            out.memory_locked = true;
        } else {
            out.refused.push(format!("mlockall refused ({})", std::io::Error::last_os_error()));
        }
    }
    out
}

/// A held limit on the CPUs' wake-up latency (PM QoS `/dev/cpu_dma_latency`): the kernel keeps
/// it while the file stays open, so it ends with this value or the process, however that ends.
#[derive(Debug)]
pub struct CpuLatencyHold {
    _file: std::fs::File,
    pub latency_us: u32,
}

/// Asks the kernel to keep every CPU's idle-state exit latency at or below `latency_us` while
/// the returned hold lives. On a VM with `haltpoll` (or any C-states), 0 makes idle CPUs poll
/// instead of halting, so a sleeping real-time loop wakes without a trip through the
/// hypervisor or a deep C-state; it needs root (or write access to the device).
pub fn hold_cpu_dma_latency(latency_us: u32) -> Result<CpuLatencyHold, String> {
    use std::io::Write;
    const DEVICE: &str = "/dev/cpu_dma_latency";
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .open(DEVICE)
        .map_err(|e| format!("cpu_dma_latency {latency_us} µs refused: cannot open {DEVICE} ({e})"))?;
    // The device takes a binary 32-bit value.
    file.write_all(&(latency_us as i32).to_ne_bytes())
        .map_err(|e| format!("cpu_dma_latency {latency_us} µs refused: cannot write {DEVICE} ({e})"))?;
    Ok(CpuLatencyHold { _file: file, latency_us })
}

/// The machine's online CPUs (`/sys/devices/system/cpu/online`, e.g. `0-1`), not the calling
/// thread's affinity mask (which `core_affinity::get_core_ids` reports): a thread moved off a
/// core by [`keep_off_cpu`] must still be able to pin itself there.
pub fn online_cpus() -> Vec<usize> {
    let parsed = std::fs::read_to_string("/sys/devices/system/cpu/online").ok().and_then(|text| parse_cpu_list(&text));
    parsed.unwrap_or_else(|| {
        // SAFETY: sysconf has no memory-safety preconditions.
        let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
        (0..n.max(1) as usize).collect()
    })
}

/// A kernel CPU list (`0-3,5,7-8`); `None` when malformed.
fn parse_cpu_list(text: &str) -> Option<Vec<usize>> {
    let mut out = Vec::new();
    for part in text.trim().split(',').filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => out.extend(a.parse::<usize>().ok()?..=b.parse::<usize>().ok()?),
            None => out.push(part.parse().ok()?),
        }
    }
    (!out.is_empty()).then_some(out)
}

/// Moves the calling thread off `force_cpu` (the force loop's core), onto every other core;
/// threads it creates later inherit that. Every service calls it first, so its helper threads
/// (latency writers, the recorder, status and stdin readers), whose file I/O in the kernel
/// would delay the real-time loop's wake-up, never run on the force core; a service's own loop
/// may still be pinned there afterwards ([`make_realtime`], [`schedule`]). Nothing to do
/// without a force core or on a single-core machine. Returns what the OS refused.
pub fn keep_off_cpu(force_cpu: Option<usize>) -> Option<String> {
    let cpu = force_cpu?;
    let others: Vec<usize> = online_cpus().into_iter().filter(|id| *id != cpu).collect();
    if others.is_empty() {
        return None;
    }
    // SAFETY: an all-zero cpu_set_t is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for id in &others {
        // SAFETY: CPU_SET writes one bit of the set we own; ids come from the OS's own list.
        unsafe { libc::CPU_SET(*id, &mut set) };
    }
    // SAFETY: sched_setaffinity of the calling thread with a set we own, of the size we pass.
    let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
    (rc != 0).then(|| {
        format!("could not keep helper threads off cpu {cpu} (force.cpu): {}", std::io::Error::last_os_error())
    })
}

/// A best-effort service's scheduling: pin to `cpu`, then SCHED_FIFO at `priority` or, under
/// normal scheduling, niceness `nice`. The calling thread's settings are inherited by threads it
/// creates later (ONNX Runtime's pools among them), so call this before creating them. What the
/// OS refuses is reported, not fatal.
pub fn schedule(cpu: Option<usize>, priority: Option<i32>, nice: Option<i32>) -> RealtimeOutcome {
    let mut out = make_realtime(cpu, priority, false);
    if let Some(nice) = nice {
        // On Linux, PRIO_PROCESS with who = 0 sets the calling thread's niceness.
        // SAFETY: plain syscall with no pointer arguments.
        let rc = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice) };
        if rc == 0 {
            out.nice = Some(nice);
        } else {
            out.refused.push(format!("nice {nice} refused ({})", std::io::Error::last_os_error()));
        }
    }
    out
}

/// Threads of this process now (from `/proc/self/task`), for reports: how many threads ONNX
/// Runtime added is this count after the models load minus the count before. None if unreadable.
pub fn thread_count() -> Option<u64> {
    Some(std::fs::read_dir("/proc/self/task").ok()?.count() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_cpu_lists_parse_and_junk_is_refused() {
        assert_eq!(parse_cpu_list("0-1\n"), Some(vec![0, 1]));
        assert_eq!(parse_cpu_list("0,2-3,7"), Some(vec![0, 2, 3, 7]));
        assert_eq!(parse_cpu_list("x"), None);
        assert_eq!(parse_cpu_list(""), None);
    }

    /// The bug this guards: a thread moved off the force core could no longer pin itself to it,
    /// because the core list came from its own affinity mask.
    #[test]
    fn a_thread_kept_off_a_core_can_still_pin_itself_to_it() {
        let cpus = online_cpus();
        if cpus.len() < 2 {
            eprintln!("single-CPU machine: nothing to move between");
            return;
        }
        let force = *cpus.last().unwrap();
        let pinned = std::thread::spawn(move || {
            assert_eq!(keep_off_cpu(Some(force)), None);
            // SAFETY: sched_getcpu has no preconditions.
            assert_ne!(unsafe { libc::sched_getcpu() }, force as i32);
            let out = make_realtime(Some(force), None, false);
            // SAFETY: as above.
            (out.pinned_cpu, out.refused, unsafe { libc::sched_getcpu() })
        })
        .join()
        .unwrap();
        assert_eq!(pinned.0, Some(force), "{:?}", pinned.1);
        assert_eq!(pinned.2, force as i32);
    }

    #[test]
    fn schedule_sets_the_calling_threads_niceness() {
        // A new thread, so the test runner's own threads keep their niceness.
        let seen = std::thread::spawn(|| {
            let out = schedule(None, None, Some(7));
            // SAFETY: plain syscall with no pointer arguments.
            let now = unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) };
            (out, now)
        })
        .join()
        .unwrap();
        assert_eq!(seen.0.nice, Some(7), "{:?}", seen.0.refused);
        assert_eq!(seen.1, 7);
    }
}
