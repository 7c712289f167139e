//! Frame hand-off between two processes, 64 B … 12.4 MB: the runtime's frame transport
//! (`transport::FramePublisher`, loaned sample + arrival event), raw iceoryx2 (a `[u8]` slice
//! service, no header, no event) and a copy of the same bytes over a Unix socket (the baseline),
//! measured in the same run.
//!
//! - **What is timed is the hand-off only**: loan → send → receive for iceoryx2, write → last
//!   byte read for the socket. The payload is prepared outside the window: every shared-memory
//!   chunk is filled (and read by the subscriber) in a touch phase first, which also pre-faults
//!   every page of the segments in both processes; a hand-off then writes only the header (the
//!   runtime) or a 16-byte stamp and sequence number (raw, socket). Touching the payload is
//!   reported apart: `produce` (the producer fills every byte of a loan) and `consume` (the
//!   subscriber reads every byte of a received frame), from the touch phase. Filling 12 MB just
//!   before a hand-off evicts the caches both processes run from, which is a cost of producing
//!   the frame, not of handing it off.
//! - The stamp is `CLOCK_MONOTONIC` (shared by both processes); one way = receive − stamp. The
//!   subscriber (a second process: `haptics bench` re-executed as a worker) busy-polls, stamps
//!   right after the sample (or the socket's last byte) is seen, spot-checks the bytes, and acks
//!   over iceoryx2.
//! - Every message meets an idle, polling receiver: between messages the subscriber blocks on a
//!   control socket; the producer wakes it and waits for its "spinning" ack before the hand-off.
//!   (A process that spins for a whole run on a shared 2-core machine loses the scheduler's
//!   favour and is preempted for whole time slices, which would show up as hand-off latency.)
//! - Noise hits every series alike: sizes are interleaved message by message (one round = every
//!   transport × every size, transport by transport, transports and sizes in a rotating order), all sizes'
//!   services open at once. Each transport's block starts with an untimed hand-off of every size
//!   through that transport, so each is timed in its own steady state, not in the caches the
//!   block before (up to 12 MB of socket copies) left. With `--realtime-priority` the producer runs on the first core and the
//!   subscriber on the last, both SCHED_FIFO.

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

/// The transports, in the order they alternate; the index is also the message kind.
pub const TRANSPORTS: [&str; 3] = ["iceoryx2 (runtime)", "iceoryx2 (raw)", "unix socket copy"];
pub const BASELINE: &str = TRANSPORTS[2];
pub const PRODUCE: &str = "produce (fill every byte of a runtime loan)";
pub const CONSUME: &str = "consume (read every byte of a received frame)";
/// Touch-phase message kinds: a runtime frame filled and read whole (timed: produce, consume), a
/// raw sample filled and read whole (untimed, pre-faults the raw segment).
const KIND_TOUCH_RUNTIME: u8 = 3;
const KIND_TOUCH_RAW: u8 = 4;
/// Added to a transport's kind (0, 1, 2): a hand-off that is not timed (the warm-up of every size
/// at the start of that transport's block).
const UNTIMED: u8 = 8;
const TOKEN_DONE: u8 = 255;
/// Stamp and sequence number at the start of raw and socket messages.
const PREFIX_BYTES: usize = 16;
/// Touch-phase messages per size and transport: more than any publisher's chunk pool (loan 1 +
/// subscriber buffer 1 + borrowed 1 + safe-overflow spare), so every chunk is filled and faulted.
const TOUCH_MESSAGES: usize = 16;

/// How long one step may take before the run is declared stuck.
const STEP_TIMEOUT: Duration = Duration::from_secs(10);

/// Settings of one run of this part.
pub struct Plan {
    pub sizes: Vec<usize>,
    /// Timed messages per transport and size, at most.
    pub messages: usize,
    /// Rounds (every size × transport once) discarded before timing.
    pub warmup: usize,
    /// Wall-clock budget of the timed rounds of all sizes; they stop early on a loaded machine.
    pub budget: Duration,
    pub realtime_priority: Option<i32>,
    /// Core of the subscriber process (with `realtime_priority`); the producer's is the caller's.
    pub subscriber_cpu: Option<usize>,
}

#[inline]
fn pattern(i: usize) -> u8 {
    (i as u8).wrapping_mul(31).wrapping_add((i >> 8) as u8)
}

fn fill(bytes: &mut [u8]) {
    for (i, b) in bytes.iter_mut().enumerate() {
        *b = pattern(i);
    }
}

/// Spot-checks `bytes[from..]`, which `fill` wrote (its pattern restarts at `from`).
fn check_bytes(bytes: &[u8], from: usize, seq: u64) -> anyhow::Result<()> {
    for i in [from, (from + bytes.len()) / 2, bytes.len() - 1] {
        let expected = pattern(i - from);
        if bytes[i] != expected {
            bail!("message {seq}: byte {i} is {} instead of {expected}", bytes[i]);
        }
    }
    Ok(())
}

/// Reads every byte (a sum the optimiser cannot drop), as a consumer of the frame would.
fn read_all(bytes: &[u8]) -> u64 {
    let mut sum = 0u64;
    for chunk in bytes.chunks(8) {
        sum = sum.wrapping_add(chunk.iter().fold(0u64, |a, &b| (a << 1) ^ u64::from(b)));
    }
    std::hint::black_box(sum)
}

fn size_instance(base: &str, bytes: usize) -> String {
    format!("{base}-{bytes}")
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

/// The producer's ports of one size.
struct SizePorts {
    bytes: usize,
    frames: transport::FramePublisher,
    raw: RawPublisher,
    /// The socket message, filled once.
    buf: Vec<u8>,
    _endpoint: Endpoint,
}

/// Measures every size of `plan`; `exe` is the `haptics` binary (re-executed as the subscriber).
/// `progress` is called once per finished phase.
pub fn run(plan: &Plan, exe: &Path, mut progress: impl FnMut(&str)) -> anyhow::Result<Section> {
    let mut section = Section::new(
        "handoff",
        "Frame hand-off between two processes",
        "One way, loan → send → receive (socket: write → last byte read), stamped on CLOCK_MONOTONIC; \
         busy-polling subscriber in a second process; sizes and transports interleaved message by \
         message. The payload is prepared outside the window (every chunk filled and pre-faulted in a \
         touch phase; a hand-off writes only the header or a 16-byte stamp); `produce` / `consume` are \
         the costs of filling / reading every byte, from that phase. Ratio: p99 ÷ the Unix-socket \
         copy's p99 at the same size.",
    );
    section.x_name = Some("bytes".into());
    section.baseline = Some(BASELINE.into());
    if let Some(&b) = plan.sizes.iter().find(|&&b| b < 64) {
        bail!("hand-off sizes start at 64 B (stamp and sequence number), got {b}");
    }
    let base = format!("bh{}", std::process::id());
    for &bytes in &plan.sizes {
        transport::remove_stale_resources(&size_instance(&base, bytes))?;
    }
    transport::remove_stale_resources(&base)?;
    let socket_path = std::env::temp_dir().join(format!("haptics-bench-{base}.sock"));
    let _ = std::fs::remove_file(&socket_path);
    let listener = UnixListener::bind(&socket_path).with_context(|| format!("bind {}", socket_path.display()))?;
    let result = (|| {
        let control_endpoint = Endpoint::open(&base, "producer")?;
        let acks = control_endpoint.subscriber::<Ack>()?;
        let node = raw_node()?;
        let mut ports = Vec::with_capacity(plan.sizes.len());
        for &bytes in &plan.sizes {
            let endpoint = Endpoint::open(&size_instance(&base, bytes), "producer")?;
            let frames = endpoint.frame_publisher_shaped(FrameShape { frame_bytes: bytes, max_subscribers: 1 })?;
            let raw = raw_service(&node, &size_instance(&base, bytes))?
                .publisher_builder()
                .initial_max_slice_len(bytes)
                .allocation_strategy(AllocationStrategy::Static)
                .max_loaned_samples(1)
                .backpressure_strategy(BackpressureStrategy::DiscardData)
                .create()
                .map_err(|e| anyhow::anyhow!("raw iceoryx2 publisher: {e}"))?;
            let mut buf = vec![0u8; bytes];
            fill(&mut buf[PREFIX_BYTES..]);
            ports.push(SizePorts { bytes, frames, raw, buf, _endpoint: endpoint });
        }
        let sizes: Vec<String> = plan.sizes.iter().map(usize::to_string).collect();
        let mut child = Command::new(exe)
            .arg("bench")
            .arg("--worker")
            .arg(format!(
                "handoff:{base}:{}:{}:{}",
                sizes.join(","),
                plan.subscriber_cpu.map(|c| c.to_string()).unwrap_or_default(),
                socket_path.display()
            ))
            .args(plan.realtime_priority.map(|p| format!("--realtime-priority={p}")))
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("start the hand-off subscriber process")?;
        let produced = produce(plan, &mut ports, &listener, &acks, &mut progress);
        if produced.is_err() {
            let _ = child.kill();
        }
        let output = child.wait_with_output().context("wait for the hand-off subscriber")?;
        let produced = produced?;
        if !output.status.success() {
            bail!("hand-off subscriber failed ({})", output.status);
        }
        let mut handoff: Vec<[Series; 3]> = plan.sizes.iter().map(|_| TRANSPORTS.map(Series::new)).collect();
        let mut consume: Vec<Series> = plan.sizes.iter().map(|_| Series::new(CONSUME)).collect();
        let mut seen = vec![[0usize; 3]; plan.sizes.len()];
        for line in BufReader::new(&output.stdout[..]).lines() {
            let line = line?;
            let mut f = line.split(' ');
            let (Some(si), Some(kind), Some(ns), None) = (f.next(), f.next(), f.next(), f.next()) else {
                bail!("bad subscriber line `{line}`");
            };
            let (si, kind, ns): (usize, u8, u64) = (si.parse()?, kind.parse()?, ns.parse()?);
            match kind {
                0..=2 => {
                    // The first `warmup` rounds are not timed.
                    let n = seen.get_mut(si).with_context(|| format!("bad size {si}"))?;
                    n[kind as usize] += 1;
                    if n[kind as usize] > plan.warmup {
                        handoff[si][kind as usize].record_ns(ns);
                    }
                }
                KIND_TOUCH_RUNTIME => consume.get_mut(si).with_context(|| format!("bad size {si}"))?.record_ns(ns),
                other => bail!("bad message kind {other} from the subscriber"),
            }
        }
        for (i, &bytes) in plan.sizes.iter().enumerate() {
            let h = &handoff[i];
            if h.iter().any(|s| s.hist.len() != h[0].hist.len() || s.hist.is_empty()) {
                bail!(
                    "hand-off {}: the transports hold different or zero message counts",
                    crate::report::fmt_bytes(bytes as f64)
                );
            }
            let x = Some(bytes as f64);
            section.rows.extend(h.iter().map(|s| Row::of(s, x, "")));
            section.rows.push(Row::of(&produced[i], x, ""));
            section.rows.push(Row::of(&consume[i], x, ""));
        }
        Ok(())
    })();
    let _ = std::fs::remove_file(&socket_path);
    result?;
    section.compute_ratios();
    // Touching the payload is not a hand-off: no ratio to the socket's hand-off.
    for row in section.rows.iter_mut().filter(|r| r.series == PRODUCE || r.series == CONSUME) {
        row.p99_ratio_to_baseline = None;
    }
    Ok(section)
}

fn produce(
    plan: &Plan,
    ports: &mut [SizePorts],
    listener: &UnixListener,
    acks: &Subscriber<Ack>,
    progress: &mut dyn FnMut(&str),
) -> anyhow::Result<Vec<Series>> {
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
    // The subscriber takes a while to open every size's services.
    wait_ack(acks, 0, ACK_READY)?;
    let mut seq = 0u64;
    let mut wake = |si: usize, kind: u8, seq: u64| -> anyhow::Result<()> {
        control.write_all(&[si as u8, kind])?;
        wait_ack(acks, seq, ACK_SPINNING)
    };

    // Touch phase: fill every chunk of every segment (and have the subscriber read it whole), so
    // every page is faulted in both processes and every chunk holds the checked pattern.
    let mut produced: Vec<Series> = ports.iter().map(|_| Series::new(PRODUCE)).collect();
    for (si, p) in ports.iter().enumerate() {
        for _ in 0..TOUCH_MESSAGES {
            let mut loan = p.frames.loan()?;
            let t0 = now_ns();
            fill(loan.pixels_mut());
            produced[si].record_ns(now_ns() - t0);
            loan.header_mut().seq = seq;
            wake(si, KIND_TOUCH_RUNTIME, seq)?;
            loan.send(now_ns())?;
            wait_ack(acks, seq, u64::from(KIND_TOUCH_RUNTIME))?;
            seq += 1;
            let mut sample = p.raw.loan_slice_uninit(p.bytes).map_err(|e| anyhow::anyhow!("raw loan: {e}"))?;
            let out = raw_bytes(&mut sample);
            fill(&mut out[PREFIX_BYTES..]);
            out[8..16].copy_from_slice(&seq.to_le_bytes());
            wake(si, KIND_TOUCH_RAW, seq)?;
            out[..8].copy_from_slice(&now_ns().to_le_bytes());
            // SAFETY: every byte was written above.
            unsafe { sample.assume_init() }.send().map_err(|e| anyhow::anyhow!("raw send: {e}"))?;
            wait_ack(acks, seq, u64::from(KIND_TOUCH_RAW))?;
            seq += 1;
        }
    }
    progress("hand-off: touch phase");

    // Timed rounds: every transport × size once per round, transport by transport, transports and
    // sizes in a rotating order. Each transport's block starts with an untimed hand-off of every
    // size through that transport: the block before (up to 12 MB of socket copies through the
    // kernel) evicts the caches, and a timed message would otherwise carry the previous
    // transport's cost. So each transport is timed in its own steady state.
    let started = Instant::now();
    for round in 0..(plan.warmup + plan.messages) {
        if round > plan.warmup && started.elapsed() > plan.budget {
            break;
        }
        // The transports' order rotates too, so each follows each other equally often.
        for j in 0..3 {
            let kind = ((round + j) % 3) as u8;
            for timed in [false, true] {
                for k in 0..ports.len() {
                    let si = (round + k) % ports.len();
                    let tag = if timed { kind } else { kind + UNTIMED };
                    wake(si, tag, seq)?;
                    hand_off(&mut ports[si], kind, seq, &mut stream)?;
                    wait_ack(acks, seq, u64::from(tag))?;
                    seq += 1;
                }
            }
        }
        if round + 1 == plan.warmup {
            progress("hand-off: warm-up");
        }
    }
    control.write_all(&[TOKEN_DONE, TOKEN_DONE])?;
    progress("hand-off: timed rounds");
    Ok(produced)
}

/// One hand-off of size `p` through transport `kind` (0 runtime, 1 raw iceoryx2, 2 socket): the
/// stamp is taken first, so the window is loan → send (write for the socket).
fn hand_off(p: &mut SizePorts, kind: u8, seq: u64, stream: &mut UnixStream) -> anyhow::Result<()> {
    match kind {
        // Runtime transport: stamp, loan, write the header, send (stamps the header, fires the
        // event).
        0 => {
            let t = now_ns();
            let mut loan = p.frames.loan()?;
            loan.header_mut().seq = seq;
            loan.send(t)?;
        }
        // Raw iceoryx2: stamp, loan, write stamp and sequence number, send.
        1 => {
            let t = now_ns();
            let mut sample = p.raw.loan_slice_uninit(p.bytes).map_err(|e| anyhow::anyhow!("raw loan: {e}"))?;
            let out = raw_bytes(&mut sample);
            out[8..16].copy_from_slice(&seq.to_le_bytes());
            out[..8].copy_from_slice(&t.to_le_bytes());
            // SAFETY: the payload was filled in the touch phase; the prefix just now.
            unsafe { sample.assume_init() }.send().map_err(|e| anyhow::anyhow!("raw send: {e}"))?;
        }
        // Socket: stamp, write the prepared buffer (the kernel copies it twice).
        _ => {
            p.buf[8..16].copy_from_slice(&seq.to_le_bytes());
            p.buf[..8].copy_from_slice(&now_ns().to_le_bytes());
            stream.write_all(&p.buf)?;
        }
    }
    Ok(())
}

/// The payload of a raw loan as bytes.
fn raw_bytes(
    sample: &mut iceoryx2::sample_mut_uninit::SampleMutUninit<ipc::Service, [std::mem::MaybeUninit<u8>], ()>,
) -> &mut [u8] {
    let payload = sample.payload_mut();
    // SAFETY: u8 has no invalid bit patterns and the shared-memory segment is mapped, zero-filled
    // memory (or an earlier message), never truly uninitialised.
    unsafe { std::slice::from_raw_parts_mut(payload.as_mut_ptr().cast::<u8>(), payload.len()) }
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

/// The subscriber process: `spec` is `<instance>:<sizes, comma-separated>:<cpu or empty>:<socket
/// path>`. Prints one `<size index> <kind> <ns>` line per message on stdout at the end.
pub fn worker(spec: &str, realtime_priority: Option<i32>) -> anyhow::Result<()> {
    let mut parts = spec.splitn(4, ':');
    let (Some(base), Some(sizes), Some(cpu), Some(socket)) = (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        bail!("hand-off worker spec `{spec}` is not <instance>:<sizes>:<cpu>:<socket>");
    };
    let cpu: Option<usize> =
        if cpu.is_empty() { None } else { Some(cpu.parse().with_context(|| format!("hand-off worker cpu `{cpu}`"))?) };
    if let Some(cpu) = cpu {
        // Set directly: this process inherited the producer's affinity (its first core only), and
        // a lookup among the allowed cores would not find the last one.
        // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET writes a bit inside it, and
        // sched_setaffinity reads the set we own.
        let rc = unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(cpu, &mut set);
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
        };
        if rc != 0 {
            bail!("hand-off subscriber: cannot pin to cpu {cpu}: {}", std::io::Error::last_os_error());
        }
    }
    if realtime_priority.is_some() {
        for refused in haptics_runtime::lifecycle::make_realtime(None, realtime_priority, false).refused {
            eprintln!("[bench hand-off subscriber] warning: {refused}");
        }
    }
    let sizes: Vec<usize> = sizes
        .split(',')
        .map(|b| b.parse().with_context(|| format!("hand-off worker size `{b}`")))
        .collect::<anyhow::Result<_>>()?;
    let control_endpoint = Endpoint::open(base, "subscriber")?;
    let acks = control_endpoint.publisher::<Ack>()?;
    let node = raw_node()?;
    let mut ports = Vec::with_capacity(sizes.len());
    for &bytes in &sizes {
        let endpoint = Endpoint::open(&size_instance(base, bytes), "subscriber")?;
        let frames = endpoint.frame_subscriber_shaped(FrameShape { frame_bytes: bytes, max_subscribers: 1 })?;
        let raw: RawSubscriber = raw_service(&node, &size_instance(base, bytes))?
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| anyhow::anyhow!("raw iceoryx2 subscriber: {e}"))?;
        ports.push((frames, raw, vec![0u8; bytes], endpoint));
    }
    let mut stream = UnixStream::connect(socket).with_context(|| format!("connect {socket}"))?;
    stream.set_nonblocking(true)?;
    let mut control = UnixStream::connect(socket).with_context(|| format!("connect {socket}"))?;
    control.set_read_timeout(Some(STEP_TIMEOUT))?;
    acks.send(Ack { seq: 0, kind: ACK_READY })?;
    let mut latencies: Vec<(u8, u8, u64)> = Vec::new();
    let mut seq = 0u64;
    loop {
        let mut token = [0u8; 2];
        control.read_exact(&mut token).context("no wake-up from the producer")?;
        let [si, kind] = token;
        if si == TOKEN_DONE {
            break;
        }
        let (frames, raw, buf, _) = ports.get_mut(si as usize).with_context(|| format!("bad size index {si}"))?;
        acks.send(Ack { seq, kind: ACK_SPINNING })?;
        let transport = if kind >= UNTIMED { kind - UNTIMED } else { kind };
        let ns = match transport {
            0 | KIND_TOUCH_RUNTIME => spin_until("runtime frame", || {
                let Some(frame) = frames.receive()? else { return Ok(None) };
                let recv = now_ns();
                if frame.header().seq != seq {
                    bail!("runtime frame {seq}: got frame {}", frame.header().seq);
                }
                if kind == KIND_TOUCH_RUNTIME {
                    let t0 = now_ns();
                    read_all(frame.pixels());
                    let read_ns = now_ns() - t0;
                    check_bytes(frame.pixels(), 0, seq)?;
                    return Ok(Some(read_ns));
                }
                check_bytes(frame.pixels(), 0, seq)?;
                Ok(Some(recv.saturating_sub(frame.header().published_ns)))
            })?,
            1 | KIND_TOUCH_RAW => spin_until("raw iceoryx2 message", || {
                let Some(sample) = raw.receive().map_err(|e| anyhow::anyhow!("raw receive: {e}"))? else {
                    return Ok(None);
                };
                let recv = now_ns();
                let p = sample.payload();
                if u64::from_le_bytes(p[8..16].try_into()?) != seq {
                    bail!("raw iceoryx2 message {seq}: wrong sequence number");
                }
                if kind == KIND_TOUCH_RAW {
                    read_all(p);
                }
                check_bytes(p, PREFIX_BYTES, seq)?;
                Ok(Some(recv.saturating_sub(u64::from_le_bytes(p[..8].try_into()?))))
            })?,
            2 => {
                read_exact_spinning(&mut stream, buf)?;
                let recv = now_ns();
                if u64::from_le_bytes(buf[8..16].try_into()?) != seq {
                    bail!("socket message {seq}: wrong sequence number");
                }
                check_bytes(buf, PREFIX_BYTES, seq)?;
                recv.saturating_sub(u64::from_le_bytes(buf[..8].try_into()?))
            }
            other => bail!("unknown message kind {other}"),
        };
        if kind != KIND_TOUCH_RAW && kind < UNTIMED {
            latencies.push((si, kind, ns));
        }
        acks.send(Ack { seq, kind: u64::from(kind) })?;
        seq += 1;
    }
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    for (si, kind, ns) in latencies {
        writeln!(out, "{si} {kind} {ns}")?;
    }
    out.flush()?;
    Ok(())
}
