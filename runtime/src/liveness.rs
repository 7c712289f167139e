//! Liveness of a process, separate from the freshness of its messages.
//!
//! A late message does not tell a dead producer from a descheduled one; the kernel does. The rule
//! (ARCHITECTURE.md, invariants): a producer is **dead** when its process is a zombie, gone, or
//! unreadable, **stopped** when its state is `T`/`t` (SIGSTOP, a debugger), and otherwise
//! **alive** — running, runnable or sleeping, however late its messages are. Dead and stopped
//! producers fade force on the fast fault fade; gaps of a live one are ridden out (bridged, then
//! stale).
//!
//! [`ProcessWatch`] keeps `/proc/<pid>/stat` open and re-reads it with `pread` into a buffer it
//! owns: no allocation, a few microseconds, cheap enough for every 1 kHz tick. The open file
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

/// The state letter of a `/proc/<pid>/stat` line: the field after the command name, which is
/// in parentheses and may itself contain spaces and parentheses (so: after the *last* `)`).
pub fn state_letter(stat: &[u8]) -> Option<u8> {
    let close = stat.iter().rposition(|b| *b == b')')?;
    stat.get(close + 1..)?.iter().copied().find(|b| !b.is_ascii_whitespace())
}

/// Classifies a state letter.
pub fn classify(letter: Option<u8>) -> ProcessState {
    match letter {
        Some(b'T' | b't') => ProcessState::Stopped,
        Some(b'Z' | b'X' | b'x') | None => ProcessState::Dead,
        Some(_) => ProcessState::Alive,
    }
}

/// A process watched through its open `/proc/<pid>/stat`.
#[derive(Debug)]
pub struct ProcessWatch {
    pid: u32,
    file: Option<File>,
    buf: [u8; 1024],
}

impl ProcessWatch {
    /// Opens `/proc/<pid>/stat` (allocates; not for the hot path). A process that is already
    /// gone is watched as dead.
    pub fn open(pid: u32) -> Self {
        let file = File::open(format!("/proc/{pid}/stat")).ok();
        Self { pid, file, buf: [0; 1024] }
    }

    /// The watched pid.
    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// The process's state now. Hot path: one `pread`, no allocation.
    pub fn state(&mut self) -> ProcessState {
        let Some(file) = &self.file else { return ProcessState::Dead };
        match file.read_at(&mut self.buf, 0) {
            Ok(n) if n > 0 => classify(state_letter(&self.buf[..n])),
            _ => ProcessState::Dead,
        }
    }
}

/// The state of `pid` now, by reading `/proc/<pid>/stat` once (allocates; for supervisors).
pub fn process_state(pid: u32) -> ProcessState {
    match std::fs::read(format!("/proc/{pid}/stat")) {
        Ok(stat) => classify(state_letter(&stat)),
        Err(_) => ProcessState::Dead,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_state_after_the_last_parenthesis() {
        assert_eq!(state_letter(b"42 (kinematics) S 1 2 3"), Some(b'S'));
        assert_eq!(state_letter(b"42 (a) b) (c) T 1"), Some(b'T'));
        assert_eq!(classify(state_letter(b"42 (x) R 1")), ProcessState::Alive);
        assert_eq!(classify(state_letter(b"42 (x) D 1")), ProcessState::Alive);
        assert_eq!(classify(state_letter(b"42 (x) t 1")), ProcessState::Stopped);
        assert_eq!(classify(state_letter(b"42 (x) Z 1")), ProcessState::Dead);
        assert_eq!(classify(state_letter(b"garbage")), ProcessState::Dead);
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
