//! Liveness of a process, separate from the freshness of its messages.
//!
//! A late message does not tell a dead producer from a descheduled one; the kernel does. The rule
//! (ARCHITECTURE.md, invariants): a producer is **dead** when its process is exiting (the
//! kernel's `PF_EXITING` flag, set as soon as a fatal signal is acted on, before the possibly
//! long teardown of its memory), a zombie, gone, or unreadable, **stopped** when its state is `T`/`t` (SIGSTOP, a debugger), and otherwise
//! **alive** — running, runnable or sleeping, however late its messages are. Dead and stopped
//! producers fade force on the fast fault fade; gaps of a live one are ridden out (bridged, then
//! stale).
//!
//! A SIGKILL or SIGSTOP already sent but not yet acted on (the target waits for a CPU) counts
//! too: it is pending in `/proc/<pid>/status` (`SigPnd`, `ShdPnd`) from the moment `kill`
//! returns, and neither can be caught or ignored.
//!
//! [`ProcessWatch`] keeps `/proc/<pid>/stat` and `/proc/<pid>/status` open and re-reads them with
//! `pread` into buffers it owns: no allocation, a few microseconds, cheap enough for every 1 kHz
//! tick. The open file
//! stays bound to the process it was opened for, so a reused pid cannot pass for a live producer.

use std::fs::File;
use std::os::unix::fs::FileExt;

/// What the OS says about a process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProcessState {
    /// Running, runnable or sleeping: alive, whatever its messages say.
    Alive,
    /// Stopped (`T`) or trace-stopped (`t`): it will not run until continued.
    Stopped,
    /// Zombie, dead, or its `/proc` entry is gone.
    Dead,
}

impl ProcessState {
    /// Dead or stopped.
    pub fn is_down(self) -> bool {
        self != ProcessState::Alive
    }

    /// A word for logs.
    pub fn describe(self) -> &'static str {
        match self {
            ProcessState::Alive => "alive",
            ProcessState::Stopped => "stopped (SIGSTOP or a debugger)",
            ProcessState::Dead => "dead",
        }
    }
}

/// The kernel's per-task flag "getting shut down" (`include/linux/sched.h`).
const PF_EXITING: u64 = 0x0000_0004;

/// The state letter and the kernel flags of a `/proc/<pid>/stat` line. The command name before
/// them is in parentheses and may itself hold spaces and parentheses, so fields are counted
/// after the *last* `)`: state is the first, flags the seventh.
pub fn parse_stat(stat: &[u8]) -> Option<(u8, u64)> {
    let close = stat.iter().rposition(|b| *b == b')')?;
    let mut fields = stat.get(close + 1..)?.split(|b| b.is_ascii_whitespace()).filter(|f| !f.is_empty());
    let state = *fields.next()?.first()?;
    let flags = fields.nth(5).and_then(|f| std::str::from_utf8(f).ok()).and_then(|f| f.parse().ok()).unwrap_or(0);
    Some((state, flags))
}

/// SIGKILL (9) as a bit of a `/proc` signal mask.
const SIGKILL_BIT: u64 = 1 << (9 - 1);
/// SIGSTOP (19) as a bit of a `/proc` signal mask.
const SIGSTOP_BIT: u64 = 1 << (19 - 1);

/// What the signals pending in a `/proc/<pid>/status` text (thread `SigPnd` and shared `ShdPnd`)
/// make of a process: `Dead` with SIGKILL pending, `Stopped` with SIGSTOP, else `Alive`.
pub fn pending_state(status: &[u8]) -> ProcessState {
    let mut mask = 0u64;
    for line in status.split(|b| *b == b'\n') {
        if let Some(v) = line.strip_prefix(b"SigPnd:").or_else(|| line.strip_prefix(b"ShdPnd:"))
            && let Some(m) = std::str::from_utf8(v).ok().and_then(|v| u64::from_str_radix(v.trim(), 16).ok())
        {
            mask |= m;
        }
    }
    if mask & SIGKILL_BIT != 0 {
        ProcessState::Dead
    } else if mask & SIGSTOP_BIT != 0 {
        ProcessState::Stopped
    } else {
        ProcessState::Alive
    }
}

/// Classifies a parsed stat line.
pub fn classify(parsed: Option<(u8, u64)>) -> ProcessState {
    match parsed {
        None => ProcessState::Dead,
        Some((_, flags)) if flags & PF_EXITING != 0 => ProcessState::Dead,
        Some((b'T' | b't', _)) => ProcessState::Stopped,
        Some((b'Z' | b'X' | b'x', _)) => ProcessState::Dead,
        Some(_) => ProcessState::Alive,
    }
}

/// A process watched through its open `/proc/<pid>/stat`.
#[derive(Debug)]
pub struct ProcessWatch {
    pid: u32,
    file: Option<File>,
    status: Option<File>,
    buf: [u8; 1024],
    status_buf: [u8; 4096],
}

impl ProcessWatch {
    /// Opens `/proc/<pid>/stat` (allocates; not for the hot path). A process that is already
    /// gone is watched as dead.
    pub fn open(pid: u32) -> Self {
        let file = File::open(format!("/proc/{pid}/stat")).ok();
        let status = File::open(format!("/proc/{pid}/status")).ok();
        Self { pid, file, status, buf: [0; 1024], status_buf: [0; 4096] }
    }

    /// The watched pid.
    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// The process's state now. Hot path: one `pread`, no allocation.
    pub fn state(&mut self) -> ProcessState {
        let Some(file) = &self.file else { return ProcessState::Dead };
        let state = match file.read_at(&mut self.buf, 0) {
            Ok(n) if n > 0 => classify(parse_stat(&self.buf[..n])),
            _ => ProcessState::Dead,
        };
        if state != ProcessState::Alive {
            return state;
        }
        match self.status.as_ref().map(|f| f.read_at(&mut self.status_buf, 0)) {
            Some(Ok(n)) => pending_state(&self.status_buf[..n]),
            _ => ProcessState::Alive,
        }
    }
}

/// The state of `pid` now, by reading `/proc/<pid>/stat` once (allocates; for supervisors).
pub fn process_state(pid: u32) -> ProcessState {
    let state = match std::fs::read(format!("/proc/{pid}/stat")) {
        Ok(stat) => classify(parse_stat(&stat)),
        Err(_) => ProcessState::Dead,
    };
    match (state, std::fs::read(format!("/proc/{pid}/status"))) {
        (ProcessState::Alive, Ok(status)) => pending_state(&status),
        _ => state,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_state_after_the_last_parenthesis() {
        assert_eq!(parse_stat(b"42 (kinematics) S 1 2 3 0 -1 4194560 12"), Some((b'S', 4_194_560)));
        assert_eq!(parse_stat(b"42 (a) b) (c) T 1"), Some((b'T', 0)));
        assert_eq!(classify(parse_stat(b"42 (x) R 1 2 3 0 -1 4194560 0")), ProcessState::Alive);
        assert_eq!(classify(parse_stat(b"42 (x) D 1")), ProcessState::Alive);
        assert_eq!(classify(parse_stat(b"42 (x) t 1")), ProcessState::Stopped);
        assert_eq!(classify(parse_stat(b"42 (x) Z 1")), ProcessState::Dead);
        // Exiting (PF_EXITING) while still running its teardown: dead.
        assert_eq!(classify(parse_stat(b"42 (x) R 1 2 3 0 -1 4194564 0")), ProcessState::Dead);
        assert_eq!(classify(parse_stat(b"garbage")), ProcessState::Dead);
        let pending = |text: &[u8]| pending_state(text);
        assert_eq!(pending(b"Name:\tx\nSigPnd:\t0000000000000100\nShdPnd:\t0000000000000000\n"), ProcessState::Dead);
        assert_eq!(pending(b"SigPnd:\t0000000000000000\nShdPnd:\t0000000000040000\n"), ProcessState::Stopped);
        assert_eq!(pending(b"SigPnd:\t0000000000004000\nShdPnd:\t0000000000000002\n"), ProcessState::Alive);
    }

    #[test]
    fn watches_a_child_through_stop_and_death() {
        let mut child = std::process::Command::new("sleep").arg("30").spawn().unwrap();
        let pid = child.id();
        let mut watch = ProcessWatch::open(pid);
        assert_eq!(watch.state(), ProcessState::Alive);
        let wait_for = |watch: &mut ProcessWatch, want: ProcessState| {
            for _ in 0..500 {
                if watch.state() == want {
                    return;
                }
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
            panic!("never {want:?}");
        };
        // SAFETY: signals to our own child.
        unsafe { libc::kill(pid as libc::pid_t, libc::SIGSTOP) };
        wait_for(&mut watch, ProcessState::Stopped);
        assert_eq!(process_state(pid), ProcessState::Stopped);
        // SAFETY: as above.
        unsafe { libc::kill(pid as libc::pid_t, libc::SIGKILL) };
        wait_for(&mut watch, ProcessState::Dead);
        child.wait().unwrap();
        assert_eq!(watch.state(), ProcessState::Dead);
        assert_eq!(process_state(pid), ProcessState::Dead);
    }
}
