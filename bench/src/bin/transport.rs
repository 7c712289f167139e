//! Frame hand-off between two processes: iceoryx2 shared memory (through the runtime's transport
//! module) against a copy of the same bytes over a Unix socket, measured in the same run.
//!
//! - Sizes: 64 B and one full stereo frame (`STEREO_FRAME_BYTES`, 3.1 MB).
//!   - 3.1 MB: the real frame service (`FramePublisher`): the producer loans the sample and fills
//!     every byte in place, exactly as camera-ingest renders or decodes into it.
//!   - 64 B: a small fixed-size `Message` (`Ping64`) on its own service, because the frame
//!     publisher always loans a whole stereo frame. `Publisher::send` copies the 64 B value into
//!     the loaned sample; at that size the copy *is* the in-place write (one cache line), so the
//!     comparison stays honest.
//! - One way: `receive time − publish time`, both from `CLOCK_MONOTONIC` (`clock::now_ns`), which
//!   all processes on a host share. The publish stamp is taken right before `send` / `write`; the
//!   receive stamp right after the sample (or the last byte) is seen, before it is checked.
//! - The subscriber is a second process (this binary re-executed with `--role subscriber`) that
//!   busy-polls, for iceoryx2 and for the non-blocking socket alike. After each message it sends
//!   an ack over iceoryx2 and the producer waits for it, so every message meets an idle receiver
//!   (no queueing in the numbers). iceoryx2 and socket messages alternate, so machine noise hits
//!   both alike.
//! - Between messages the subscriber blocks on a control socket; the producer wakes it and waits
//!   for its "spinning" ack before it starts producing, so the subscriber is busy-polling when the
//!   message is published. Why: on a shared 2-core machine a process that spins for the whole run
//!   loses the scheduler's favour to the other runnable tasks and is preempted for whole time
//!   slices (milliseconds), which then shows up as "hand-off latency"; a process that sleeps
//!   between messages is run at once when it wakes.
//! - Producing (filling the bytes) is timed separately from the hand-off.
//!
//! Run: `cargo run --release -p haptics-bench --bin bench-transport` (about 10 s).

use anyhow::{Context, bail};
use clap::Parser;
use haptics_bench::{Series, print_table};
use haptics_runtime::clock::now_ns;
use haptics_runtime::contract::STEREO_FRAME_BYTES;
use haptics_runtime::transport::{self, Endpoint, Message, Subscriber};
use iceoryx2::prelude::ZeroCopySend;
use std::io::{BufRead, BufReader, ErrorKind, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// A 64-byte message: stamp, sequence number, 48 bytes of payload.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("haptics_bench::Ping64")]
#[repr(C)]
struct Ping64 {
    published_ns: u64,
    seq: u64,
    payload: [u64; 6],
}

impl Message for Ping64 {
    const SERVICE: &'static str = "bench/transport/ping64";
    const SUBSCRIBER_BUFFER: usize = 4;
}

/// The subscriber's acknowledgement of one message (or of being ready).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("haptics_bench::Ack")]
#[repr(C)]
struct Ack {
    seq: u64,
    kind: u64,
}

impl Message for Ack {
    const SERVICE: &'static str = "bench/transport/ack";
    const SUBSCRIBER_BUFFER: usize = 4;
}

const SMALL_BYTES: usize = std::mem::size_of::<Ping64>();
const _: () = assert!(SMALL_BYTES == 64);
/// Socket messages: an 8-byte publish stamp, then the payload (for 64 B: stamp, seq, 48 B).
const SOCKET_STAMP_BYTES: usize = 8;

/// What an ack acknowledges.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
enum Kind {
    Ready = 0,
    /// Woken, about to busy-poll for the next message.
    Spinning = 5,
    IoxSmall = 1,
    SocketSmall = 2,
    IoxFrame = 3,
    SocketFrame = 4,
}

/// Control-socket tokens from the producer to the subscriber.
const TOKEN_WAKE: u8 = 1;
const TOKEN_PHASE_DONE: u8 = 2;

/// How long one step may take before the run is declared stuck.
const STEP_TIMEOUT: Duration = Duration::from_secs(10);

#[derive(Debug, Parser)]
struct Args {
    /// `producer` (default: measures and prints) or `subscriber` (started by the producer).
    #[arg(long, default_value = "producer")]
    role: String,
    /// 64 B messages per transport (after warm-up).
    #[arg(long, default_value_t = 20_000)]
    small: usize,
    /// Stereo frames per transport (after warm-up).
    #[arg(long, default_value_t = 3_000)]
    frames: usize,
    /// Untimed messages before each measurement.
    #[arg(long, default_value_t = 200)]
    warmup: usize,
    /// Wall-clock budget per message size (s): on a loaded machine a phase stops early, with
    /// fewer messages, so the whole run stays bounded.
    #[arg(long, default_value_t = 10.0)]
    budget_s: f64,
    /// Run both processes under SCHED_FIFO at this priority (off by default: two real-time
    /// spinners starve everything else on a 2-core machine while they run).
    #[arg(long)]
    realtime_priority: Option<i32>,
    /// iceoryx2 instance (subscriber role).
    #[arg(long)]
    instance: Option<String>,
    /// Unix socket path (subscriber role).
    #[arg(long)]
    socket: Option<PathBuf>,
}

/// The counter pattern every byte gets: depends on position and message, so a stale or torn
/// buffer is caught by the spot checks on the receiving side.
#[inline]
fn pattern(i: usize, seq: u64) -> u8 {
    (i as u8).wrapping_add(seq as u8)
}

fn fill(bytes: &mut [u8], seq: u64) {
    for (i, b) in bytes.iter_mut().enumerate() {
        *b = pattern(i, seq);
    }
}

fn check_bytes(bytes: &[u8], seq: u64) -> anyhow::Result<()> {
    for i in [0, bytes.len() / 2, bytes.len() - 1] {
        if bytes[i] != pattern(i, seq) {
            bail!("message {seq}: byte {i} is {} instead of {}", bytes[i], pattern(i, seq));
        }
    }
    Ok(())
}

fn small_payload(seq: u64) -> [u64; 6] {
    let mut payload = [0u64; 6];
    for (i, w) in payload.iter_mut().enumerate() {
        *w = seq.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ i as u64;
    }
    payload
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if !(args.budget_s.is_finite() && args.budget_s > 0.0) {
        bail!("--budget-s must be a positive number of seconds, got {}", args.budget_s);
    }
    // No pinning: on a shared machine a pinned process cannot escape to a core that another
    // task just left, which measured worse than letting the scheduler place both.
    if args.realtime_priority.is_some() {
        let outcome = haptics_runtime::lifecycle::make_realtime(None, args.realtime_priority, false);
        for refused in &outcome.refused {
            eprintln!("[transport {}] warning: {refused}", args.role);
        }
    }
    match args.role.as_str() {
        "producer" => producer(&args),
        "subscriber" => subscriber(&args),
        other => bail!("--role: `{other}` is not producer or subscriber"),
    }
}

fn wait_ack(acks: &Subscriber<Ack>, seq: u64, kind: Kind) -> anyhow::Result<()> {
    let deadline = Instant::now() + STEP_TIMEOUT;
    let mut polls = 0u32;
    loop {
        if let Some(a) = acks.latest()? {
            if a.seq == seq && a.kind == kind as u64 {
                return Ok(());
            }
            bail!("expected ack {seq} of {kind:?}, got {} of kind {}", a.seq, a.kind);
        }
        if Instant::now() >= deadline {
            bail!("no ack {seq} of {kind:?} within {STEP_TIMEOUT:?}: is the subscriber alive?");
        }
        // Acks are not timed: after a short spin, sleep between polls so the producer does not
        // hold a core (and, under SCHED_FIFO, starve the machine) while it waits.
        polls += 1;
        if polls < 2_000 {
            std::hint::spin_loop();
        } else {
            std::thread::sleep(Duration::from_micros(20));
        }
    }
}

fn producer(args: &Args) -> anyhow::Result<()> {
    let instance = format!("bench-xport-{}", std::process::id());
    transport::remove_stale_resources(&instance)?;
    let endpoint = Endpoint::open(&instance, "producer")?;
    let frames = endpoint.frame_publisher()?;
    let pings = endpoint.publisher::<Ping64>()?;
    let acks = endpoint.subscriber::<Ack>()?;
    let socket_path = std::env::temp_dir().join(format!("haptics-bench-transport-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&socket_path);
    let listener = UnixListener::bind(&socket_path).with_context(|| format!("bind {}", socket_path.display()))?;
    let result = (|| {
        let exe = std::env::current_exe()?;
        let mut child = Command::new(exe)
            .args(["--role", "subscriber", "--instance", &instance])
            .arg("--socket")
            .arg(&socket_path)
            .args(args.realtime_priority.map(|p| format!("--realtime-priority={p}")))
            .args([
                "--small",
                &args.small.to_string(),
                "--frames",
                &args.frames.to_string(),
                "--warmup",
                &args.warmup.to_string(),
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("start the subscriber process")?;
        let measured = measure(args, &listener, &frames, &pings, &acks);
        if measured.is_err() {
            let _ = child.kill();
        }
        let output = child.wait_with_output().context("wait for the subscriber")?;
        let produced = measured?;
        if !output.status.success() {
            bail!("subscriber failed ({})", output.status);
        }
        report(args, &produced, &output.stdout)
    })();
    let _ = std::fs::remove_file(&socket_path);
    result
}

/// Producer-side series: the cost of filling each message.
struct Produced {
    iox_small: Series,
    socket_small: Series,
    iox_frame: Series,
    socket_frame: Series,
}

fn measure(
    args: &Args,
    listener: &UnixListener,
    frames: &transport::FramePublisher,
    pings: &transport::Publisher<Ping64>,
    acks: &Subscriber<Ack>,
) -> anyhow::Result<Produced> {
    listener.set_nonblocking(true)?;
    let deadline = Instant::now() + STEP_TIMEOUT;
    // The subscriber connects twice, in order: the data stream, then the control stream.
    let accept = || loop {
        match listener.accept() {
            Ok((s, _)) => return s.set_nonblocking(false).map(|()| s).context("socket mode"),
            Err(e) if e.kind() == ErrorKind::WouldBlock && Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(1))
            }
            Err(e) => return Err(e).context("the subscriber did not connect to the Unix socket"),
        }
    };
    let mut stream = accept()?;
    let mut control = accept()?;
    wait_ack(acks, 0, Kind::Ready)?;
    // Wakes the subscriber and waits until it is polling, before anything is produced.
    let mut token = |token: u8, seq: u64| -> anyhow::Result<()> {
        control.write_all(&[token])?;
        if token == TOKEN_WAKE {
            wait_ack(acks, seq, Kind::Spinning)?;
        }
        Ok(())
    };
    let budget = Duration::from_secs_f64(args.budget_s);

    let mut produced = Produced {
        iox_small: Series::new("iceoryx2 64 B: produce"),
        socket_small: Series::new("unix socket 64 B: produce"),
        iox_frame: Series::new("iceoryx2 3.1 MB: produce in place"),
        socket_frame: Series::new("unix socket 3.1 MB: produce"),
    };
    let mut small_buf = [0u8; SMALL_BYTES];
    let started = Instant::now();
    for i in 0..(args.warmup + args.small) {
        if i > args.warmup && started.elapsed() > budget {
            break;
        }
        let seq = i as u64;
        let timed = i >= args.warmup;
        // iceoryx2: build the message, stamp, send.
        token(TOKEN_WAKE, seq)?;
        let t0 = now_ns();
        let mut ping = Ping64 { published_ns: 0, seq, payload: small_payload(seq) };
        let t1 = now_ns();
        ping.published_ns = now_ns();
        pings.send(ping)?;
        wait_ack(acks, seq, Kind::IoxSmall)?;
        if timed {
            produced.iox_small.record_ns(t1 - t0);
        }
        // Socket: the same 64 bytes (stamp, seq, 48 B payload).
        token(TOKEN_WAKE, seq)?;
        let t0 = now_ns();
        small_buf[8..16].copy_from_slice(&seq.to_le_bytes());
        for (k, w) in small_payload(seq).iter().enumerate() {
            small_buf[16 + 8 * k..24 + 8 * k].copy_from_slice(&w.to_le_bytes());
        }
        let t1 = now_ns();
        small_buf[..SOCKET_STAMP_BYTES].copy_from_slice(&now_ns().to_le_bytes());
        stream.write_all(&small_buf)?;
        wait_ack(acks, seq, Kind::SocketSmall)?;
        if timed {
            produced.socket_small.record_ns(t1 - t0);
        }
    }
    let mut frame_buf = vec![0u8; SOCKET_STAMP_BYTES + STEREO_FRAME_BYTES];
    token(TOKEN_PHASE_DONE, 0)?;
    let started = Instant::now();
    for i in 0..(args.warmup / 4 + args.frames) {
        if i > args.warmup / 4 && started.elapsed() > budget {
            break;
        }
        let seq = i as u64;
        let timed = i >= args.warmup / 4;
        // iceoryx2: loan, fill every byte in shared memory, send (stamps published_ns).
        token(TOKEN_WAKE, seq)?;
        let mut loan = frames.loan()?;
        let t0 = now_ns();
        fill(loan.pixels_mut(), seq);
        loan.header_mut().seq = seq;
        let t1 = now_ns();
        loan.send(now_ns())?;
        wait_ack(acks, seq, Kind::IoxFrame)?;
        if timed {
            produced.iox_frame.record_ns(t1 - t0);
        }
        // Socket: fill the same bytes into a buffer, stamp, write (the kernel copies it twice).
        token(TOKEN_WAKE, seq)?;
        let t0 = now_ns();
        fill(&mut frame_buf[SOCKET_STAMP_BYTES..], seq);
        let t1 = now_ns();
        frame_buf[..SOCKET_STAMP_BYTES].copy_from_slice(&now_ns().to_le_bytes());
        stream.write_all(&frame_buf)?;
        wait_ack(acks, seq, Kind::SocketFrame)?;
        if timed {
            produced.socket_frame.record_ns(t1 - t0);
        }
    }
    token(TOKEN_PHASE_DONE, 0)?;
    Ok(produced)
}

/// Reads exactly `buf.len()` bytes from a non-blocking stream, busy-polling.
fn read_exact_spinning(stream: &mut UnixStream, buf: &mut [u8]) -> anyhow::Result<()> {
    let deadline = Instant::now() + STEP_TIMEOUT;
    let mut filled = 0;
    while filled < buf.len() {
        match stream.read(&mut buf[filled..]) {
            Ok(0) => bail!("the producer closed the socket"),
            Ok(n) => filled += n,
            Err(e) if e.kind() == ErrorKind::WouldBlock || e.kind() == ErrorKind::Interrupted => {
                if Instant::now() >= deadline {
                    bail!("no socket data within {STEP_TIMEOUT:?}");
                }
                std::hint::spin_loop();
            }
            Err(e) => return Err(e.into()),
        }
    }
    Ok(())
}

fn subscriber(args: &Args) -> anyhow::Result<()> {
    let (Some(instance), Some(socket)) = (&args.instance, &args.socket) else {
        bail!("the subscriber role needs --instance and --socket (the producer passes them)");
    };
    let endpoint = Endpoint::open(instance, "subscriber")?;
    let frames = endpoint.frame_subscriber()?;
    let pings = endpoint.subscriber::<Ping64>()?;
    let acks = endpoint.publisher::<Ack>()?;
    let mut stream = UnixStream::connect(socket).with_context(|| format!("connect {}", socket.display()))?;
    stream.set_nonblocking(true)?;
    let mut control = UnixStream::connect(socket).with_context(|| format!("connect {}", socket.display()))?;
    control.set_read_timeout(Some(STEP_TIMEOUT))?;
    acks.send(Ack { seq: 0, kind: Kind::Ready as u64 })?;
    // Blocks until the producer is about to produce the next message (see the module docs).
    let mut await_token = || -> anyhow::Result<u8> {
        let mut token = [0u8; 1];
        control.read_exact(&mut token).context("no wake-up from the producer")?;
        Ok(token[0])
    };

    let ack = |seq: u64, kind: Kind| acks.send(Ack { seq, kind: kind as u64 });
    let small_total = args.warmup + args.small;
    let frame_total = args.warmup / 4 + args.frames;
    let mut lat: [Vec<u64>; 4] = [
        Vec::with_capacity(small_total),
        Vec::with_capacity(small_total),
        Vec::with_capacity(frame_total),
        Vec::with_capacity(frame_total),
    ];
    let mut small_buf = [0u8; SMALL_BYTES];
    for i in 0.. {
        let seq = i as u64;
        if await_token()? == TOKEN_PHASE_DONE {
            break;
        }
        ack(seq, Kind::Spinning)?;
        let deadline = Instant::now() + STEP_TIMEOUT;
        let ping = loop {
            if let Some(p) = pings.latest()? {
                let recv = now_ns();
                lat[0].push(recv.saturating_sub(p.published_ns));
                break p;
            }
            if Instant::now() >= deadline {
                bail!("no 64 B message {seq} within {STEP_TIMEOUT:?}");
            }
            std::hint::spin_loop();
        };
        if ping.seq != seq || ping.payload != small_payload(seq) {
            bail!("64 B message {seq}: got seq {} or a wrong payload", ping.seq);
        }
        ack(seq, Kind::IoxSmall)?;

        if await_token()? != TOKEN_WAKE {
            bail!("message {seq}: the producer ended the phase between the two transports");
        }
        ack(seq, Kind::Spinning)?;
        read_exact_spinning(&mut stream, &mut small_buf)?;
        let recv = now_ns();
        let published = u64::from_le_bytes(small_buf[..8].try_into()?);
        lat[1].push(recv.saturating_sub(published));
        if u64::from_le_bytes(small_buf[8..16].try_into()?) != seq {
            bail!("socket 64 B message {seq}: wrong sequence number");
        }
        ack(seq, Kind::SocketSmall)?;
    }
    let mut frame_buf = vec![0u8; SOCKET_STAMP_BYTES + STEREO_FRAME_BYTES];
    for i in 0.. {
        let seq = i as u64;
        if await_token()? == TOKEN_PHASE_DONE {
            break;
        }
        ack(seq, Kind::Spinning)?;
        let deadline = Instant::now() + STEP_TIMEOUT;
        loop {
            if let Some(frame) = frames.receive()? {
                let recv = now_ns();
                lat[2].push(recv.saturating_sub(frame.header().published_ns));
                if frame.header().seq != seq {
                    bail!("frame {seq}: got frame {}", frame.header().seq);
                }
                check_bytes(frame.pixels(), seq)?;
                // The sample is dropped here, before the ack, so the producer can loan it again.
                break;
            }
            if Instant::now() >= deadline {
                bail!("no frame {seq} within {STEP_TIMEOUT:?}");
            }
            std::hint::spin_loop();
        }
        ack(seq, Kind::IoxFrame)?;

        if await_token()? != TOKEN_WAKE {
            bail!("message {seq}: the producer ended the phase between the two transports");
        }
        ack(seq, Kind::Spinning)?;
        read_exact_spinning(&mut stream, &mut frame_buf)?;
        let recv = now_ns();
        let published = u64::from_le_bytes(frame_buf[..8].try_into()?);
        lat[3].push(recv.saturating_sub(published));
        check_bytes(&frame_buf[SOCKET_STAMP_BYTES..], seq)?;
        ack(seq, Kind::SocketFrame)?;
    }
    // Results go back on stdout, one `<series> <ns>` line per message, warm-up included (the
    // producer drops it).
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    for (k, series) in lat.iter().enumerate() {
        for ns in series {
            writeln!(out, "{k} {ns}")?;
        }
    }
    out.flush()?;
    Ok(())
}

fn report(args: &Args, produced: &Produced, subscriber_stdout: &[u8]) -> anyhow::Result<()> {
    let mut handoff = [
        Series::new("iceoryx2 64 B: hand-off"),
        Series::new("unix socket 64 B: hand-off (baseline)"),
        Series::new("iceoryx2 3.1 MB: hand-off"),
        Series::new("unix socket 3.1 MB: hand-off (baseline)"),
    ];
    let warmups = [args.warmup, args.warmup, args.warmup / 4, args.warmup / 4];
    let mut seen = [0usize; 4];
    for line in BufReader::new(subscriber_stdout).lines() {
        let line = line?;
        let (k, ns) = line.split_once(' ').with_context(|| format!("bad subscriber line `{line}`"))?;
        let k: usize = k.parse()?;
        let ns: u64 = ns.parse()?;
        let slot = handoff.get_mut(k).with_context(|| format!("bad series {k}"))?;
        if seen[k] >= warmups[k] {
            slot.record_ns(ns);
        }
        seen[k] += 1;
    }
    // Alternating transports: both series of one size hold the same number of messages.
    for pair in handoff.chunks(2) {
        if pair[0].hist.len() != pair[1].hist.len() || pair[0].hist.is_empty() {
            bail!(
                "series `{}` has {} samples but `{}` has {}",
                pair[0].name,
                pair[0].hist.len(),
                pair[1].name,
                pair[1].hist.len()
            );
        }
    }
    let [iox_small, socket_small, iox_frame, socket_frame] = &handoff;
    print_table(
        "One-way hand-off between two processes, 64 B (busy-polling subscriber; receive − publish on CLOCK_MONOTONIC)",
        &[iox_small, socket_small, &produced.iox_small, &produced.socket_small],
        Some(&socket_small.name),
    );
    print_table(
        &format!(
            "One-way hand-off between two processes, stereo frame {STEREO_FRAME_BYTES} B (produce = fill every byte, timed apart)"
        ),
        &[iox_frame, socket_frame, &produced.iox_frame, &produced.socket_frame],
        Some(&socket_frame.name),
    );
    Ok(())
}
