//! End to end: force reaches the hand. The real `haptics run` with `[[output]]` tables: a UDP
//! receiver and a pseudo-terminal stand in for devices; force-synthesis is killed to check the
//! watchdog drives every channel to zero within 5 ms, measured from the frames' own stamps.
#![allow(clippy::unwrap_used, clippy::expect_used, reason = "end-to-end test: a failed unwrap is a failed test")]

use haptics_runtime::contract::{ForceCommand, fault_flags};
use haptics_runtime::display::display_faults::WATCHDOG_ZEROED;
use haptics_runtime::display::wire::{self, DisplayFrame, SerialDeframer};
use haptics_runtime::transport::Endpoint;
use haptics_tests::{Launched, pid_in, scratch_dir, unique_instance, write_config};
use std::collections::BTreeMap;
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};

/// `config/ground-truth-benchmark.toml` (no ONNX models: contact is the twin's ground truth) with
/// this test's instance and `outputs` appended.
fn config_with_outputs(dir: &Path, instance: &str, outputs: &str) -> PathBuf {
    let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/ground-truth-benchmark.toml");
    let mut table: toml::Table = std::fs::read_to_string(base).unwrap().parse().unwrap();
    table["run"].as_table_mut().unwrap().insert("instance".into(), instance.into());
    // The display's watchdog and decimation are what these tests time: scheduled as on the rig,
    // so a machine loaded beyond its cores does not deschedule them.
    haptics_tests::rig_schedule_for_the_1_khz_path(&mut table);
    let text = format!("{}\n{outputs}", toml::to_string(&table).unwrap());
    write_config(dir, "run.toml", &text)
}

fn udp_receiver() -> (UdpSocket, u16) {
    let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
    socket.set_read_timeout(Some(Duration::from_millis(2))).unwrap();
    let port = socket.local_addr().unwrap().port();
    (socket, port)
}

fn is_live(f: &DisplayFrame) -> bool {
    f.faults & WATCHDOG_ZEROED == 0
}

fn run_args(config: &Path, report: &Path, duration_s: &str) -> Vec<String> {
    ["run", "--config", config.to_str().unwrap(), "--report", report.to_str().unwrap(), "--duration", duration_s]
        .map(String::from)
        .to_vec()
}

#[test]
fn commands_reach_a_udp_receiver_in_order_decoded_exactly_with_at_most_1_percent_missing() {
    let dir = scratch_dir("disp-udp");
    let instance = unique_instance("disp-udp");
    let (binary, binary_port) = udp_receiver();
    let (json, json_port) = udp_receiver();
    json.set_nonblocking(true).unwrap();
    let config = config_with_outputs(
        &dir,
        &instance,
        &format!(
            "[[output]]\nkind = \"udp\"\naddress = \"127.0.0.1:{binary_port}\"\nmapping.layout = \"axes\"\n\n\
             [[output]]\nkind = \"udp\"\nname = \"console\"\naddress = \"127.0.0.1:{json_port}\"\nformat = \"json\"\nevery_nth = 10\n"
        ),
    );
    let report = dir.join("report");
    let args = run_args(&config, &report, "4");
    // Observe the commands too (iceoryx2 ports are not Send: this thread), to compare exactly.
    let endpoint = Endpoint::open(&instance, "observer").unwrap();
    let commands = endpoint.subscriber::<ForceCommand>().unwrap();
    let driver = std::thread::spawn(move || {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        Launched::start(&args).finish(Duration::from_secs(90))
    });
    let mut seen: BTreeMap<u64, ForceCommand> = BTreeMap::new();
    let mut frames = Vec::new();
    let mut json_frames = Vec::new();
    let mut buf = [0u8; 4096];
    let mut quiet_after_exit = 0;
    while quiet_after_exit < 50 {
        commands
            .drain(|c| {
                seen.insert(c.tick_seq, *c);
            })
            .unwrap();
        match binary.recv(&mut buf) {
            Ok(n) => frames.push(wire::decode(&buf[..n]).unwrap()),
            Err(_) if driver.is_finished() => quiet_after_exit += 1,
            Err(_) => {}
        }
        while let Ok(n) = json.recv(&mut buf) {
            json_frames.push(wire::decode_json(&buf[..n]).unwrap());
        }
    }
    let (code, output) = driver.join().unwrap();
    assert_eq!(code, 0, "launcher output:\n{output}");

    let live: Vec<&DisplayFrame> = frames.iter().filter(|f| is_live(f)).collect();
    assert!(live.len() > 2500, "only {} live frames of {} received", live.len(), frames.len());
    // In order, always; a gap only where display-output itself was held off the CPU (it sends
    // the newest command, not a backlog): at most 1 % of frames missing.
    let mut missing = 0;
    for pair in live.windows(2) {
        assert!(pair[1].seq > pair[0].seq, "reordered: {} → {}", pair[0].seq, pair[1].seq);
        missing += pair[1].seq - pair[0].seq - 1;
    }
    assert!(missing as usize * 100 <= live.len(), "{missing} frames missing in {} live frames", live.len());
    let mut compared = 0;
    for f in &live {
        assert_eq!(f.channel_count, 3);
        assert!(f.sent_ns >= f.published_ns && f.published_ns >= f.deadline_ns);
        if let Some(c) = seen.get(&f.seq) {
            assert_eq!(f.force_n, c.force_n.map(|v| v as f32), "seq {}", f.seq);
            assert_eq!(
                (f.deadline_ns, f.published_ns, f.method, f.contact),
                (c.deadline_ns, c.published_ns, c.method, c.contact)
            );
            assert_eq!(f.faults & 0xFFFF, c.faults);
            compared += 1;
        }
    }
    assert!(compared > 2000, "only {compared} frames matched observed commands");
    // The clean shutdown's last command (exactly zero, SHUTTING_DOWN) reached the device.
    let last = live.last().unwrap();
    assert_eq!(last.force_n, [0.0; 3]);
    assert!(last.faults & fault_flags::SHUTTING_DOWN != 0);

    // The JSON output: every 10th sequence, in order.
    let json_live: Vec<&DisplayFrame> = json_frames.iter().filter(|f| is_live(f)).collect();
    assert!(json_live.len() > 250, "only {} JSON frames", json_live.len());
    for pair in json_live.windows(2) {
        assert_eq!(pair[0].seq % 10, 0);
        assert_eq!(pair[1].seq, pair[0].seq + 10);
    }

    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(report.join("summary.json")).unwrap()).unwrap();
    assert!(summary["stages"]["display.command_to_send.udp"]["count"].as_u64().unwrap() > 2500, "{summary}");
    assert_eq!(summary["counters"]["display_commands_missed"], 0, "{summary}");
}

/// A pseudo-terminal: (master fd, slave path). The slave is put in raw mode.
fn open_pty() -> (std::fs::File, PathBuf) {
    use std::os::fd::FromRawFd;
    let (mut master, mut slave) = (0, 0);
    let mut name = [0 as libc::c_char; 128];
    // SAFETY: openpty writes two fds and a NUL-terminated name into buffers we own (128 bytes is
    // more than any pts path); termios and winsize pointers may be null.
    let rc = unsafe { libc::openpty(&mut master, &mut slave, name.as_mut_ptr(), std::ptr::null(), std::ptr::null()) };
    assert_eq!(rc, 0, "openpty failed: {}", std::io::Error::last_os_error());
    // SAFETY: tcgetattr/tcsetattr on the slave fd we just opened, with a termios we own.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        libc::tcgetattr(slave, &mut t);
        libc::cfmakeraw(&mut t);
        libc::tcsetattr(slave, libc::TCSANOW, &t);
    }
    // SAFETY: `name` was NUL-terminated by openpty.
    let path = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) }.to_str().unwrap().to_owned();
    // The test keeps no slave fd: display-output opens the slave by path.
    // SAFETY: closing the slave fd we own exactly once.
    unsafe { libc::close(slave) };
    // SAFETY: `master` is an open fd we own; the File takes ownership.
    (unsafe { std::fs::File::from_raw_fd(master) }, PathBuf::from(path))
}

#[test]
fn a_serial_device_gets_frames_in_order_at_the_configured_rate() {
    use std::io::Read;
    use std::os::fd::AsRawFd;
    let dir = scratch_dir("disp-serial");
    let instance = unique_instance("disp-serial");
    let (mut master, slave) = open_pty();
    let config = config_with_outputs(
        &dir,
        &instance,
        &format!("[[output]]\nkind = \"serial\"\ndevice = \"{}\"\nbaud = 115200\nrate_hz = 50\n", slave.display()),
    );
    let report = dir.join("report");
    let stop = Arc::new(AtomicBool::new(false));
    let reader_stop = stop.clone();
    let reader = std::thread::spawn(move || {
        let mut deframer = SerialDeframer::new();
        let mut frames = Vec::new();
        let mut buf = [0u8; 4096];
        while !reader_stop.load(Ordering::Relaxed) {
            let mut pfd = libc::pollfd { fd: master.as_raw_fd(), events: libc::POLLIN, revents: 0 };
            // SAFETY: poll on one pollfd we own, 50 ms timeout.
            if unsafe { libc::poll(&mut pfd, 1, 50) } <= 0 {
                continue;
            }
            let Ok(n) = master.read(&mut buf) else { continue };
            for &b in &buf[..n] {
                if let Some(r) = deframer.push(b) {
                    frames.push(r.unwrap());
                }
            }
        }
        (frames, deframer.frames_bad)
    });
    let args = run_args(&config, &report, "4");
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let (code, output) = Launched::start(&args).finish(Duration::from_secs(90));
    std::thread::sleep(Duration::from_millis(200));
    stop.store(true, Ordering::Relaxed);
    let (frames, bad) = reader.join().unwrap();
    assert_eq!(code, 0, "launcher output:\n{output}");
    assert_eq!(bad, 0);
    let live: Vec<&DisplayFrame> = frames.iter().filter(|f| is_live(f)).collect();
    // 50 Hz for ~4 s (plus the shutdown fade).
    assert!(live.len() >= 150, "only {} live frames of {}:\n{output}", live.len(), frames.len());
    // 1 kHz commands at 50 Hz: every 20th, in order. A display-output descheduled past a frame's
    // deadline on a loaded machine sends the next one instead (a gap of 40): rare, never a repeat.
    let mut gaps = 0;
    for pair in live.windows(2) {
        assert_eq!(pair[0].seq % 20, 0, "1 kHz commands at 50 Hz: every 20th");
        assert!(pair[1].seq > pair[0].seq, "frames out of order: {} then {}", pair[0].seq, pair[1].seq);
        gaps += usize::from(pair[1].seq != pair[0].seq + 20);
    }
    assert!(gaps * 20 <= live.len(), "{gaps} gaps in {} decimated frames", live.len());
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(report.join("summary.json")).unwrap()).unwrap();
    assert!(summary["stages"]["display.command_to_send.serial"]["count"].as_u64().unwrap() >= 150, "{summary}");
}

#[test]
fn killing_force_synthesis_drives_every_channel_to_zero_within_5_ms() {
    let dir = scratch_dir("disp-kill");
    let instance = unique_instance("disp-kill");
    let (socket, port) = udp_receiver();
    let config = config_with_outputs(
        &dir,
        &instance,
        &format!(
            "[[output]]\nkind = \"udp\"\naddress = \"127.0.0.1:{port}\"\nmapping.layout = \"tactors\"\nmapping.tactor_count = 4\nmapping.deadband_n = 0.0\n"
        ),
    );
    let report = dir.join("report");
    let args = run_args(&config, &report, "40");
    let (pid_tx, pid_rx) = mpsc::channel();
    let driver = std::thread::spawn(move || {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let mut run = Launched::start(&args);
        let pid = pid_in(&run.wait_for("started force-synthesis", Duration::from_secs(30)));
        run.wait_for("all services ready", Duration::from_secs(60));
        pid_tx.send(pid).unwrap();
        run.finish(Duration::from_secs(90))
    });
    let pid = pid_rx.recv_timeout(Duration::from_secs(90)).unwrap();
    let mut buf = [0u8; 4096];
    let mut frames: Vec<DisplayFrame> = Vec::new();
    // Wait for force on the channels (contact in the twin's demonstration), at most 25 s.
    let deadline = Instant::now() + Duration::from_secs(25);
    let mut live_count = 0;
    loop {
        if let Ok(n) = socket.recv(&mut buf) {
            let f = wire::decode(&buf[..n]).unwrap();
            live_count += usize::from(is_live(&f));
            let pushing = is_live(&f) && f.amplitudes().iter().any(|a| *a > 0.0);
            frames.push(f);
            if (pushing && live_count > 500) || Instant::now() > deadline {
                break;
            }
        }
    }
    // SAFETY: kill on the pid the launcher reported for force-synthesis, a process it spawned.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    let kill_index = frames.len();
    let until = Instant::now() + Duration::from_secs(5);
    while Instant::now() < until && !frames[kill_index..].iter().any(|f| !is_live(f)) {
        if let Ok(n) = socket.recv(&mut buf) {
            frames.push(wire::decode(&buf[..n]).unwrap());
        }
    }
    // A few more zero frames: the watchdog keeps emitting them while silent.
    let more = Instant::now() + Duration::from_millis(20);
    while Instant::now() < more {
        if let Ok(n) = socket.recv(&mut buf) {
            frames.push(wire::decode(&buf[..n]).unwrap());
        }
    }
    let (code, output) = driver.join().unwrap();
    assert_ne!(code, 0, "a killed service fails the run:\n{output}");
    let first_zeroed = kill_index
        + frames[kill_index..].iter().position(|f| !is_live(f)).unwrap_or_else(|| panic!("no zeroed frame:\n{output}"));
    let last_live = frames[..first_zeroed].iter().rev().find(|f| is_live(f)).unwrap();
    let gap_ns = frames[first_zeroed].sent_ns - last_live.sent_ns;
    println!(
        "last live frame seq {} (amplitudes {:?}) → first zeroed frame after {:.3} ms",
        last_live.seq,
        last_live.amplitudes(),
        gap_ns as f64 / 1e6
    );
    assert!(gap_ns <= 5_000_000, "zero after {:.3} ms (> 5 ms)", gap_ns as f64 / 1e6);
    for f in &frames[first_zeroed..] {
        assert!(!is_live(f), "a live frame after the watchdog tripped: seq {}", f.seq);
        assert!(f.amplitudes().iter().all(|a| *a == 0.0) && f.force_n == [0.0; 3], "nonzero zero frame {f:?}");
        assert_eq!(f.seq, last_live.seq, "zero frames repeat the last sequence");
    }
    assert!(frames.len() - first_zeroed >= 2, "zero frames keep coming while silent");
    assert!(output.contains("watchdog tripped"), "{output}");
}

#[test]
fn bad_outputs_are_config_errors_naming_their_keys() {
    let dir = scratch_dir("disp-bad");
    let instance = unique_instance("disp-bad");
    let config = config_with_outputs(
        &dir,
        &instance,
        "[[output]]\nkind = \"tcp\"\n\n\
         [[output]]\nkind = \"udp\"\naddress = \"nowhere\"\n\n\
         [[output]]\nkind = \"serial\"\ndevice = \"/nonexistent/ttyACM9\"\n\n\
         [[output]]\nkind = \"serial\"\ndevice = \"/dev/null\"\nbaud = 115200\nrate_hz = 1000\n\n\
         [[output]]\nkind = \"udp\"\naddress = \"127.0.0.1:9\"\nmapping.curve = \"power\"\nmapping.exponent = nan\nmapping.min_level = 0.5\nmapping.max_level = 0.2\n",
    );
    let (code, output) =
        Launched::start(&["run", "--config", config.to_str().unwrap()]).finish(Duration::from_secs(60));
    assert_eq!(code, 2, "{output}");
    for needle in [
        "output[0].kind: unknown output kind `tcp`",
        "output[1].address",
        "output[2].device",
        "output[3].rate_hz",
        "55.9 Hz",
        "output[4].mapping.exponent",
        "output[4].mapping.max_level",
    ] {
        assert!(output.contains(needle), "no `{needle}` in:\n{output}");
    }
    assert!(!output.contains("started"), "no service may start on a bad config:\n{output}");
}
