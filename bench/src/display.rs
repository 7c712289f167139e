//! Force reaches the hand: `ForceCommand` published → display frame received, through the real
//! display-output process, against bare transfers of the same bytes measured in the same run.
//!
//! - This part publishes `ForceCommand`s at 1 kHz over iceoryx2 (its own instance) into a
//!   display-output process started `--standalone` with two outputs: UDP to a socket here on
//!   127.0.0.1, and serial to a pseudo-terminal whose master this part reads.
//! - One way: receive time − the command's `published_ns` (both `CLOCK_MONOTONIC`). The receive
//!   stamp is taken right after the datagram (or the frame's last byte) is read, before decoding.
//! - Baselines, interleaved with the pipeline so machine noise hits both alike: a bare UDP
//!   send → recv of one 204-byte frame on loopback, and a bare write → read of one 207-byte serial
//!   frame through a second pty.
//! - display-output wakes every `display.poll_us` (250 µs by default) rather than on arrival, so
//!   the pipeline figure includes up to one poll period of waiting; that is the design (the loop
//!   must notice silence), and the figure says what it costs.

use crate::Series;
use crate::report::{Row, Section};
use anyhow::{Context, bail};
use haptics_runtime::clock::now_ns;
use haptics_runtime::contract::ForceCommand;
use haptics_runtime::display::wire::{self, DisplayFrame, FRAME_BYTES, SERIAL_FRAME_BYTES, SerialDeframer};
use haptics_runtime::transport::Endpoint;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::UdpSocket;
use std::os::fd::{AsRawFd, FromRawFd};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

pub const DISPLAY: &str = "display-output (publish → received)";
pub const BASELINE: &str = "bare transfer (send → received)";
pub const UDP: &str = "UDP loopback, 204 B";
pub const SERIAL: &str = "serial over a pty, 207 B";

/// Settings of one run of this part.
pub struct Plan {
    /// Timed commands (at 1 kHz), after `warmup` untimed ones.
    pub commands: u64,
    pub warmup: u64,
}

/// A pty pair in raw mode: (master, slave) files and the slave's path.
fn open_pty() -> anyhow::Result<(std::fs::File, std::fs::File, PathBuf)> {
    let (mut master, mut slave) = (0, 0);
    let mut name = [0 as libc::c_char; 128];
    // SAFETY: openpty writes two fds and a NUL-terminated name into buffers we own.
    let rc = unsafe { libc::openpty(&mut master, &mut slave, name.as_mut_ptr(), std::ptr::null(), std::ptr::null()) };
    if rc != 0 {
        bail!("openpty: {}", std::io::Error::last_os_error());
    }
    // SAFETY: termios calls on the slave fd we own, with a termios value we own.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        libc::tcgetattr(slave, &mut t);
        libc::cfmakeraw(&mut t);
        libc::tcsetattr(slave, libc::TCSANOW, &t);
    }
    // SAFETY: `name` was NUL-terminated by openpty.
    let path = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) }.to_string_lossy().into_owned();
    // SAFETY: both fds are open and owned by us; each File takes one.
    let (m, s) = unsafe { (std::fs::File::from_raw_fd(master), std::fs::File::from_raw_fd(slave)) };
    Ok((m, s, PathBuf::from(path)))
}

/// Reads from a non-blocking fd until a whole serial frame is deframed or `timeout` passes;
/// returns the frame and the time its last byte was read.
fn read_serial_frame(
    file: &mut std::fs::File,
    deframer: &mut SerialDeframer,
    timeout: Duration,
) -> Option<(DisplayFrame, u64)> {
    let until = Instant::now() + timeout;
    let mut byte = [0u8; 1];
    while Instant::now() < until {
        if let Ok(1) = file.read(&mut byte) {
            let t = now_ns();
            if let Some(Ok(frame)) = deframer.push(byte[0]) {
                return Some((frame, t));
            }
        }
    }
    None
}

fn set_nonblocking(file: &std::fs::File) {
    // SAFETY: fcntl on an fd we own.
    unsafe {
        let flags = libc::fcntl(file.as_raw_fd(), libc::F_GETFL);
        libc::fcntl(file.as_raw_fd(), libc::F_SETFL, flags | libc::O_NONBLOCK);
    }
}

/// Stops display-output (SIGTERM, then reaps it) and removes the part's directory, on every path out.
struct StopOnDrop {
    child: std::process::Child,
    dir: PathBuf,
}

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        // SAFETY: SIGTERM to the child we spawned and have not reaped.
        unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Runs the part; `bin_dir` holds the `display-output` binary (next to `haptics`).
pub fn run(plan: &Plan, bin_dir: &Path) -> anyhow::Result<Section> {
    let (commands, warmup) = (plan.commands, plan.warmup);
    let bin = bin_dir.join("display-output");
    if !bin.is_file() {
        bail!("{} not found: build the workspace (cargo build --release --workspace)", bin.display());
    }
    let dir = std::env::temp_dir().join(format!("bench-display-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let instance = format!("bench-display-{}", std::process::id());

    let receiver = UdpSocket::bind("127.0.0.1:0")?;
    receiver.set_nonblocking(true)?;
    let port = receiver.local_addr()?.port();
    let (mut master, _slave, slave_path) = open_pty()?;
    set_nonblocking(&master);
    // The pty ignores the line speed; 4 Mbaud lets every 1 kHz command through, as a fast USB CDC line would.
    let config = dir.join("display.toml");
    std::fs::write(
        &config,
        format!(
            "[run]\ninstance = \"{instance}\"\n\n[[output]]\nkind = \"udp\"\naddress = \"127.0.0.1:{port}\"\n\n\
             [[output]]\nkind = \"serial\"\ndevice = \"{}\"\nbaud = 4000000\nrate_hz = 1000\n",
            slave_path.display()
        ),
    )?;
    let endpoint = Endpoint::open(&instance, "bench-publisher")?;
    let publisher = endpoint.publisher::<ForceCommand>()?;
    let mut child = Command::new(&bin)
        .args(["--config", config.to_str().context("path")?, "--instance", &instance, "--standalone"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("start {}", bin.display()))?;
    let stderr = child.stderr.take().context("stderr")?;
    let child = StopOnDrop { child, dir: dir.clone() };
    let mut lines = BufReader::new(stderr).lines();
    let mut ready = 0;
    while ready < 2 {
        match lines.next() {
            Some(Ok(line)) if line.contains(" ready") => ready += 1,
            Some(Ok(line)) => eprintln!("{line}"),
            _ => bail!("display-output ended before it was ready"),
        }
    }
    std::thread::spawn(move || lines.for_each(drop));

    // Baselines' endpoints.
    let bare_tx = UdpSocket::bind("127.0.0.1:0")?;
    let bare_rx = UdpSocket::bind("127.0.0.1:0")?;
    bare_rx.set_nonblocking(true)?;
    bare_tx.connect(bare_rx.local_addr()?)?;
    let (mut bare_master, mut bare_slave, _) = open_pty()?;
    set_nonblocking(&bare_master);

    let mut udp = Series::new(DISPLAY);
    let mut udp_bare = Series::new(BASELINE);
    let mut serial = Series::new(DISPLAY);
    let mut serial_bare = Series::new(BASELINE);
    let mut deframer = SerialDeframer::new();
    let mut bare_deframer = SerialDeframer::new();
    let mut buf = [0u8; 4096];
    let mut missing = (0u64, 0u64);
    let start = now_ns() + 10_000_000;
    for seq in 0..commands + warmup {
        haptics_runtime::clock::sleep_until_ns(start + seq * 1_000_000);
        let published_ns = now_ns();
        let command = ForceCommand {
            tick_seq: seq,
            deadline_ns: published_ns,
            published_ns,
            force_n: [0.5, -0.25, 1.0 + (seq % 100) as f64 * 0.01],
            ..ForceCommand::default()
        };
        publisher.send(command)?;
        // The datagram, then the serial frame of the same command.
        let until = Instant::now() + Duration::from_millis(5);
        let mut got_udp = false;
        while Instant::now() < until {
            if let Ok(n) = receiver.recv(&mut buf) {
                let t = now_ns();
                if let Ok(f) = wire::decode(&buf[..n])
                    && f.seq == seq
                    && f.published_ns == published_ns
                {
                    if seq >= warmup {
                        udp.record_ns(t - published_ns);
                    }
                    got_udp = true;
                    break;
                }
            }
        }
        missing.0 += u64::from(!got_udp && seq >= warmup);
        // Skip older frames (the zero frames sent before the first command, a late one).
        let until = Instant::now() + Duration::from_millis(5);
        let mut got_serial = false;
        while let Some((f, t)) =
            read_serial_frame(&mut master, &mut deframer, until.saturating_duration_since(Instant::now()))
        {
            if f.seq == seq && f.published_ns == published_ns {
                if seq >= warmup {
                    serial.record_ns(t - published_ns);
                }
                got_serial = true;
                break;
            }
        }
        missing.1 += u64::from(!got_serial && seq >= warmup);
        // Bare baselines of the same sizes.
        let mut frame = [0u8; FRAME_BYTES];
        wire::encode(&DisplayFrame { seq, ..DisplayFrame::default() }, &mut frame);
        let sent = now_ns();
        bare_tx.send(&frame)?;
        while bare_rx.recv(&mut buf).is_err() {}
        if seq >= warmup {
            udp_bare.record_ns(now_ns() - sent);
        }
        let mut serial_frame = [0u8; SERIAL_FRAME_BYTES];
        let n = wire::encode_serial(&DisplayFrame { seq, ..DisplayFrame::default() }, &mut serial_frame);
        let sent = now_ns();
        bare_slave.write_all(&serial_frame[..n])?;
        if let Some((_, t)) = read_serial_frame(&mut bare_master, &mut bare_deframer, Duration::from_millis(5))
            && seq >= warmup
        {
            serial_bare.record_ns(t - sent);
        }
    }
    drop(child);

    let mut section = Section::new(
        "display",
        "Force command → device (display-output)",
        "ForceCommand published at 1 kHz into a display-output process (--standalone) with a UDP \
         output to a socket here and a serial output to a pty read here; one way = receive − the \
         command's published_ns. Baseline, interleaved command by command: a bare transfer of the same \
         frame (UDP send → recv; pty write → last byte read). display-output polls every display.poll_us \
         (250 µs) so that it notices silence: up to one period of waiting is in its figure.",
    );
    section.baseline = Some(BASELINE.into());
    for (condition, pipeline, bare) in [(UDP, &udp, &udp_bare), (SERIAL, &serial, &serial_bare)] {
        section.rows.push(Row::of(pipeline, None, condition));
        section.rows.push(Row::of(bare, None, condition));
    }
    section.compute_ratios();
    if missing != (0, 0) {
        section.notes.push(format!(
            "not received within 5 ms: {} UDP datagrams and {} serial frames of {commands}",
            missing.0, missing.1
        ));
    }
    Ok(section)
}
