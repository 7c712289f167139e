//! Frame hand-off between two processes, 64 B … 12.4 MB: the runtime's frame transport
//! (`transport::FramePublisher`, loaned sample + arrival event), raw iceoryx2 (a `[u8]` slice
//! service, no header, no event) and a copy of the same bytes over a Unix socket (the baseline),
//! measured in the same run.
//!
//! - The producer loans (or allocates) the message and fills every byte, timed apart; then wakes
//!   the subscriber, stamps `CLOCK_MONOTONIC` and sends. The subscriber (a second process: `haptics bench` re-executed
//!   as a worker) busy-polls, stamps right after the sample (or the socket's last byte) is seen,
//!   spot-checks the bytes, and acks over iceoryx2. One way = receive − publish; both processes
//!   share the clock.
//! - Every message meets an idle, polling receiver: between messages the subscriber blocks on a
//!   control socket; the producer wakes it and waits for its "spinning" ack before producing.
//!   (A process that spins for a whole run on a shared 2-core machine loses the scheduler's
//!   favour and is preempted for whole time slices, which would show up as hand-off latency.)
//! - The three transports alternate message by message, so machine noise hits all alike.

use crate::Series;
use crate::report::{Row, Section};
use anyhow::{Context, bail};
use haptics_runtime::clock::now_ns;
use haptics_runtime::contract::STEREO_FRAME_BYTES;
use haptics_runtime::transport::{self, Endpoint, FrameShape, Message, Subscriber};
use iceoryx2::prelude::*;
use std::io::{BufRead, BufReader, ErrorKind, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// One 4K view in NV12 (3840×2160×1.5), the same bytes as a 1080p RGB stereo pair.
pub const UHD_BYTES: usize = 12_441_600;
/// The swept sizes: one cache line … the pipeline's stereo frame … a 4K view.
pub const SIZES: [usize; 6] = [64, 4096, 65_536, 1 << 20, STEREO_FRAME_BYTES, UHD_BYTES];

/// The subscriber's acknowledgement of one message (or of being ready / spinning).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("haptics_bench::HandoffAck")]
#[repr(C)]
pub struct Ack {
    pub seq: u64,
    pub kind: u64,
}

impl Message for Ack {
    const SERVICE: &'static str = "bench/handoff/ack";
    const SUBSCRIBER_BUFFER: usize = 4;
}

const ACK_READY: u64 = 100;
const ACK_SPINNING: u64 = 101;

/// The transports, in the order they alternate; the index is also the wake token and ack kind.
pub const TRANSPORTS: [&str; 3] = ["iceoryx2 (runtime)", "iceoryx2 (raw)", "unix socket copy"];
pub const BASELINE: &str = TRANSPORTS[2];
pub const PRODUCE: &str = "produce (fill every byte, runtime loan)";
const TOKEN_DONE: u8 = 255;
/// Stamp and sequence number at the start of raw and socket messages.
const PREFIX_BYTES: usize = 16;

/// How long one step may take before the run is declared stuck.
const STEP_TIMEOUT: Duration = Duration::from_secs(10);

/// Settings of one run of this part.
pub struct Plan {
    pub sizes: Vec<usize>,
    /// Timed messages per transport and size, at most.
    pub messages: usize,
    pub warmup: usize,
    /// Wall-clock budget per size; a phase stops early on a loaded machine.
    pub budget: Duration,
    pub realtime_priority: Option<i32>,
}

#[inline]
fn pattern(i: usize, seq: u64) -> u8 {
    (i as u8).wrapping_add(seq as u8)
}

fn fill(bytes: &mut [u8], seq: u64) {
    for (i, b) in bytes.iter_mut().enumerate() {
        *b = pattern(i, seq);
    }
}

/// Spot-checks `bytes[from..]`, which `fill` wrote (its pattern restarts at `from`).
fn check_bytes(bytes: &[u8], from: usize, seq: u64) -> anyhow::Result<()> {
    for i in [from, (from + bytes.len()) / 2, bytes.len() - 1] {
        let expected = pattern(i - from, seq);
        if bytes[i] != expected {
            bail!("message {seq}: byte {i} is {} instead of {expected}", bytes[i]);
        }
    }
    Ok(())
}

fn raw_service_name(instance: &str) -> anyhow::Result<ServiceName> {
    ServiceName::new(&format!("haptics-bench/raw/{instance}")).map_err(|e| anyhow::anyhow!("service name: {e:?}"))
}

type RawPublisher = iceoryx2::port::publisher::Publisher<ipc::Service, [u8], ()>;
type RawSubscriber = iceoryx2::port::subscriber::Subscriber<ipc::Service, [u8], ()>;

fn raw_node() -> anyhow::Result<Node<ipc::Service>> {
    NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("raw iceoryx2 node: {e}"))
}

fn raw_service(
    node: &Node<ipc::Service>,
    instance: &str,
) -> anyhow::Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], ()>> {
    node.service_builder(&raw_service_name(instance)?)
        .publish_subscribe::<[u8]>()
        .max_publishers(1)
        .max_subscribers(1)
        .history_size(0)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("raw iceoryx2 service: {e}"))
}

/// Waits for the ack `(seq, kind)`: a short spin, then 20 µs sleeps, so a producer under
/// SCHED_FIFO does not starve the machine while it waits (acks are not timed).
fn wait_ack(acks: &Subscriber<Ack>, seq: u64, kind: u64) -> anyhow::Result<()> {
    let deadline = Instant::now() + STEP_TIMEOUT;
    let mut polls = 0u32;
    loop {
        if let Some(a) = acks.latest()? {
            if a.seq == seq && a.kind == kind {
                return Ok(());
            }
            bail!("expected ack {seq} of kind {kind}, got {} of kind {}", a.seq, a.kind);
        }
        if Instant::now() >= deadline {
            bail!("no ack {seq} of kind {kind} within {STEP_TIMEOUT:?}: is the subscriber alive?");
        }
        polls += 1;
        if polls < 2_000 {
            std::hint::spin_loop();
        } else {
            std::thread::sleep(Duration::from_micros(20));
        }
    }
}

/// Measures every size of `plan`; `exe` is the `haptics` binary (re-executed as the subscriber).
/// `progress` is called once per finished size.
pub fn run(plan: &Plan, exe: &Path, mut progress: impl FnMut(&str)) -> anyhow::Result<Section> {
    let mut section = Section::new(
        "handoff",
        "Frame hand-off between two processes",
        "One way, receive − publish on CLOCK_MONOTONIC, busy-polling subscriber in a second process, \
         transports alternating message by message. The producer fills every byte first (timed apart: \
         `produce`). Ratio: p99 ÷ the Unix-socket copy's p99 at the same size.",
    );
    section.x_name = Some("bytes".into());
    section.baseline = Some(BASELINE.into());
    for &bytes in &plan.sizes {
        let (handoff, produce) = measure_size(plan, exe, bytes)?;
        for s in &handoff {
            section.rows.push(Row::of(s, Some(bytes as f64), ""));
        }
        section.rows.push(Row::of(&produce, Some(bytes as f64), ""));
        progress(&format!("hand-off {}", crate::report::fmt_bytes(bytes as f64)));
    }
    section.compute_ratios();
    // Producing is not a hand-off: no ratio to the socket's hand-off.
    for row in section.rows.iter_mut().filter(|r| r.series == PRODUCE) {
        row.p99_ratio_to_baseline = None;
    }
    Ok(section)
}

fn measure_size(plan: &Plan, exe: &Path, bytes: usize) -> anyhow::Result<([Series; 3], Series)> {
    if bytes < 64 {
        bail!("hand-off sizes start at 64 B (stamp and sequence number), got {bytes}");
    }
    let instance = format!("bh{}-{bytes}", std::process::id());
    transport::remove_stale_resources(&instance)?;
    let socket_path = std::env::temp_dir().join(format!("haptics-bench-{instance}.sock"));
    let _ = std::fs::remove_file(&socket_path);
    let listener = UnixListener::bind(&socket_path).with_context(|| format!("bind {}", socket_path.display()))?;
    let result = (|| {
        let endpoint = Endpoint::open(&instance, "producer")?;
        let shape = FrameShape { frame_bytes: bytes, max_subscribers: 1 };
        let frames = endpoint.frame_publisher_shaped(shape)?;
        let acks = endpoint.subscriber::<Ack>()?;
        let node = raw_node()?;
        let raw = raw_service(&node, &instance)?
            .publisher_builder()
            .initial_max_slice_len(bytes)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(1)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(|e| anyhow::anyhow!("raw iceoryx2 publisher: {e}"))?;
        let mut child = Command::new(exe)
            .arg("bench")
            .arg("--worker")
            .arg(format!("handoff:{instance}:{bytes}:{}", socket_path.display()))
            .args(plan.realtime_priority.map(|p| format!("--realtime-priority={p}")))
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("start the hand-off subscriber process")?;
        let produced = produce(plan, bytes, &listener, &frames, &raw, &acks);
        if produced.is_err() {
            let _ = child.kill();
        }
        let output = child.wait_with_output().context("wait for the hand-off subscriber")?;
        let produced = produced?;
        if !output.status.success() {
            bail!("hand-off subscriber failed ({})", output.status);
        }
        let label = crate::report::fmt_bytes(bytes as f64);
        let mut handoff = TRANSPORTS.map(Series::new);
        let mut seen = [0usize; 3];
        for line in BufReader::new(&output.stdout[..]).lines() {
            let line = line?;
            let (k, ns) = line.split_once(' ').with_context(|| format!("bad subscriber line `{line}`"))?;
            let k: usize = k.parse()?;
            let slot = handoff.get_mut(k).with_context(|| format!("bad series {k}"))?;
            if seen[k] >= plan.warmup {
                slot.record_ns(ns.parse()?);
            }
            seen[k] += 1;
        }
        if handoff.iter().any(|s| s.hist.len() != handoff[0].hist.len() || s.hist.is_empty()) {
            bail!("hand-off {label}: the transports hold different or zero message counts: {seen:?}");
        }
        Ok((handoff, produced))
    })();
    let _ = std::fs::remove_file(&socket_path);
    result
}

fn produce(
    plan: &Plan,
    bytes: usize,
    listener: &UnixListener,
    frames: &transport::FramePublisher,
    raw: &RawPublisher,
    acks: &Subscriber<Ack>,
) -> anyhow::Result<Series> {
    listener.set_nonblocking(true)?;
    let deadline = Instant::now() + STEP_TIMEOUT;
    // The subscriber connects twice, in order: the data stream, then the control stream.
    let accept = || loop {
        match listener.accept() {
            Ok((s, _)) => return s.set_nonblocking(false).map(|()| s).context("socket mode"),
            Err(e) if e.kind() == ErrorKind::WouldBlock && Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(1))
            }
            Err(e) => return Err(e).context("the hand-off subscriber did not connect to the Unix socket"),
        }
    };
    let mut stream = accept()?;
    let mut control = accept()?;
    wait_ack(acks, 0, ACK_READY)?;
    let mut wake = |kind: usize, seq: u64| -> anyhow::Result<()> {
        control.write_all(&[kind as u8])?;
        wait_ack(acks, seq, ACK_SPINNING)
    };
    let mut produce = Series::new(PRODUCE);
    let mut buf = vec![0u8; bytes];
    let started = Instant::now();
    for i in 0..(plan.warmup + plan.messages) {
        if i > plan.warmup && started.elapsed() > plan.budget {
            break;
        }
        let seq = i as u64;
        // Each message is produced first, then the subscriber is woken (so it spins only for the
        // hand-off itself), then stamped and sent.
        // Runtime transport: loan, fill in place, send (stamps the header, fires the event).
        let mut loan = frames.loan()?;
        let t0 = now_ns();
        fill(loan.pixels_mut(), seq);
        loan.header_mut().seq = seq;
        let t1 = now_ns();
        wake(0, seq)?;
        loan.send(now_ns())?;
        wait_ack(acks, seq, 0)?;
        if i >= plan.warmup {
            produce.record_ns(t1 - t0);
        }
        // Raw iceoryx2: loan, fill, stamp in the payload, send.
        let mut sample = raw.loan_slice_uninit(bytes).map_err(|e| anyhow::anyhow!("raw loan: {e}"))?;
        let payload = sample.payload_mut();
        // SAFETY: u8 has no invalid bit patterns and the shared-memory segment is mapped, zero-filled
        // memory (or an earlier message), never truly uninitialised; every byte is written below.
        let out = unsafe { std::slice::from_raw_parts_mut(payload.as_mut_ptr().cast::<u8>(), payload.len()) };
        fill(&mut out[PREFIX_BYTES..], seq);
        out[8..16].copy_from_slice(&seq.to_le_bytes());
        wake(1, seq)?;
        out[..8].copy_from_slice(&now_ns().to_le_bytes());
        // SAFETY: every byte was written above.
        let sample = unsafe { sample.assume_init() };
        sample.send().map_err(|e| anyhow::anyhow!("raw send: {e}"))?;
        wait_ack(acks, seq, 1)?;
        // Socket: fill a buffer, stamp, write (the kernel copies it twice).
        fill(&mut buf[PREFIX_BYTES..], seq);
        buf[8..16].copy_from_slice(&seq.to_le_bytes());
        wake(2, seq)?;
        buf[..8].copy_from_slice(&now_ns().to_le_bytes());
        stream.write_all(&buf)?;
        wait_ack(acks, seq, 2)?;
    }
    control.write_all(&[TOKEN_DONE])?;
    Ok(produce)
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

/// Spins on `poll` until it yields, or fails after `STEP_TIMEOUT`.
fn spin_until<T>(what: &str, mut poll: impl FnMut() -> anyhow::Result<Option<T>>) -> anyhow::Result<T> {
    let deadline = Instant::now() + STEP_TIMEOUT;
    loop {
        if let Some(v) = poll()? {
            return Ok(v);
        }
        if Instant::now() >= deadline {
            bail!("no {what} within {STEP_TIMEOUT:?}");
        }
        std::hint::spin_loop();
    }
}

/// The subscriber process: `spec` is `<instance>:<bytes>:<socket path>`. Prints one
/// `<transport> <ns>` line per message on stdout at the end.
pub fn worker(spec: &str) -> anyhow::Result<()> {
    let mut parts = spec.splitn(3, ':');
    let (Some(instance), Some(bytes), Some(socket)) = (parts.next(), parts.next(), parts.next()) else {
        bail!("hand-off worker spec `{spec}` is not <instance>:<bytes>:<socket>");
    };
    let bytes: usize = bytes.parse().with_context(|| format!("hand-off worker bytes `{bytes}`"))?;
    let endpoint = Endpoint::open(instance, "subscriber")?;
    let frames = endpoint.frame_subscriber_shaped(FrameShape { frame_bytes: bytes, max_subscribers: 1 })?;
    let acks = endpoint.publisher::<Ack>()?;
    let node = raw_node()?;
    let raw: RawSubscriber = raw_service(&node, instance)?
        .subscriber_builder()
        .buffer_size(1)
        .create()
        .map_err(|e| anyhow::anyhow!("raw iceoryx2 subscriber: {e}"))?;
    let mut stream = UnixStream::connect(socket).with_context(|| format!("connect {socket}"))?;
    stream.set_nonblocking(true)?;
    let mut control = UnixStream::connect(socket).with_context(|| format!("connect {socket}"))?;
    control.set_read_timeout(Some(STEP_TIMEOUT))?;
    acks.send(Ack { seq: 0, kind: ACK_READY })?;
    let mut latencies: Vec<(u8, u64)> = Vec::new();
    let mut buf = vec![0u8; bytes];
    let mut seq = 0u64;
    loop {
        let mut token = [0u8; 1];
        control.read_exact(&mut token).context("no wake-up from the producer")?;
        let kind = token[0];
        if kind == TOKEN_DONE {
            break;
        }
        acks.send(Ack { seq, kind: ACK_SPINNING })?;
        let latency = match kind {
            0 => spin_until("runtime frame", || {
                let Some(frame) = frames.receive()? else { return Ok(None) };
                let recv = now_ns();
                if frame.header().seq != seq {
                    bail!("runtime frame {seq}: got frame {}", frame.header().seq);
                }
                check_bytes(frame.pixels(), 0, seq)?;
                Ok(Some(recv.saturating_sub(frame.header().published_ns)))
            })?,
            1 => spin_until("raw iceoryx2 message", || {
                let Some(sample) = raw.receive().map_err(|e| anyhow::anyhow!("raw receive: {e}"))? else {
                    return Ok(None);
                };
                let recv = now_ns();
                let p = sample.payload();
                if u64::from_le_bytes(p[8..16].try_into()?) != seq {
                    bail!("raw iceoryx2 message {seq}: wrong sequence number");
                }
                check_bytes(p, PREFIX_BYTES, seq)?;
                Ok(Some(recv.saturating_sub(u64::from_le_bytes(p[..8].try_into()?))))
            })?,
            2 => {
                read_exact_spinning(&mut stream, &mut buf)?;
                let recv = now_ns();
                if u64::from_le_bytes(buf[8..16].try_into()?) != seq {
                    bail!("socket message {seq}: wrong sequence number");
                }
                check_bytes(&buf, PREFIX_BYTES, seq)?;
                recv.saturating_sub(u64::from_le_bytes(buf[..8].try_into()?))
            }
            other => bail!("unknown wake token {other}"),
        };
        latencies.push((kind, latency));
        acks.send(Ack { seq, kind: kind as u64 })?;
        if kind == 2 {
            seq += 1;
        }
    }
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    for (k, ns) in latencies {
        writeln!(out, "{k} {ns}")?;
    }
    out.flush()?;
    Ok(())
}
