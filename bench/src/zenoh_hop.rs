//! The added latency of a Zenoh hop (the bridge between hosts), against local iceoryx2 in the
//! same run: a 64-byte state message at 1 kHz and a 3.1 MB stereo frame at 30 Hz, raw and JPEG.
//!
//! - iceoryx2: the runtime's transport between two threads of this process (a polling
//!   subscriber thread for the message, the frame-arrival event for frames); one way = receive −
//!   publish on CLOCK_MONOTONIC.
//! - Zenoh: two sessions of this process, one listening on a free loopback TCP port, one
//!   connected to it (no scouting), as two bridges on two hosts would be; the payload is what the
//!   bridge sends (`bridge_wire` header + body; frames through `frame_codec`); one way = the
//!   stamp taken before encoding → decoded in the subscriber's callback.
//! - The transports alternate message by message, so the machine's noise hits both alike.

use crate::Series;
use crate::report::{Row, Section};
use anyhow::Context;
use haptics_runtime::bridge_wire::{self, BodyEncoding, WireHeader};
use haptics_runtime::clock::now_ns;
use haptics_runtime::contract::{STEREO_FRAME_BYTES, StereoFrameHeader};
use haptics_runtime::frame_codec;
use haptics_runtime::transport::{Endpoint, Message};
use haptics_runtime::zenoh_link::{Link, LinkConfig, LinkMode, PublishQos};
use iceoryx2::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

pub const ICEORYX2: &str = "iceoryx2 (runtime transport)";
pub const ZENOH: &str = "zenoh hop, raw (TCP loopback)";
pub const ZENOH_JPEG: &str = "zenoh hop, JPEG q85 (encode + hop + decode)";
pub const JPEG_ENCODE: &str = "JPEG encode, both views";
pub const STATE_BYTES: usize = 64;

/// A 64-byte state message.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("haptics_bench::State64")]
#[repr(C)]
pub struct State64 {
    pub seq: u64,
    pub sent_ns: u64,
    pub body: [u64; 6],
}

impl Message for State64 {
    const SERVICE: &'static str = "bench/zenoh/state64";
    const SUBSCRIBER_BUFFER: usize = 64;
}

/// Settings of one run of this part.
pub struct Plan {
    pub states: usize,
    pub frames: usize,
}

fn free_port() -> anyhow::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// Two connected sessions on loopback: (listener, connector).
fn link_pair() -> anyhow::Result<(Link, Link)> {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port()?);
    let a = Link::open(&LinkConfig { mode: LinkMode::Peer, connect: vec![], listen: vec![endpoint.clone()] })?;
    let b = Link::open(&LinkConfig { mode: LinkMode::Peer, connect: vec![endpoint], listen: vec![] })?;
    Ok((a, b))
}

/// A frame of the digital twin (silicone, a test demonstration): what the camera host of a split
/// deployment sends, so JPEG's ratio and cost are those of the pipeline's own frames.
pub fn test_frame() -> anyhow::Result<(StereoFrameHeader, Vec<u8>)> {
    let header = StereoFrameHeader::packed();
    let pixels = crate::vision::render_frames(1)?.pop().context("the twin rendered no frame")?;
    Ok((header, pixels))
}

/// Waits until `ready` says the subscriber saw a sample, publishing `probe` meanwhile
/// (declarations cross the link asynchronously).
fn until_connected(ready: &AtomicBool, mut probe: impl FnMut()) -> anyhow::Result<()> {
    let deadline = Instant::now() + Duration::from_secs(10);
    while !ready.load(Ordering::Acquire) {
        anyhow::ensure!(Instant::now() < deadline, "the two zenoh sessions did not connect within 10 s");
        probe();
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(())
}

/// Runs the part.
/// Progress steps this part reports.
pub const STEPS: usize = 2;

pub fn run(plan: &Plan, mut tick: impl FnMut(&str)) -> anyhow::Result<Section> {
    let mut section = Section::new(
        "zenoh",
        "Zenoh hop (bridge between hosts) vs local iceoryx2",
        "One way, publish → received, in one process on CLOCK_MONOTONIC: the runtime's iceoryx2 \
         transport between two threads, and the bridge's payload (header + body, frames raw or \
         JPEG) between two Zenoh sessions over loopback TCP; alternating message by message.",
    );
    section.x_name = Some("bytes".into());
    section.baseline = Some(ICEORYX2.into());
    let instance = format!("bzen-{}", std::process::id());

    // 64 B state at 1 kHz.
    let (ice, zen) = states(plan.states, &instance).context("zenoh bench, 64 B state")?;
    tick("zenoh: state");
    section.rows.push(Row::of(&ice, Some(STATE_BYTES as f64), ""));
    section.rows.push(Row::of(&zen, Some(STATE_BYTES as f64), ""));

    // Frames at 30 Hz.
    let f = frames(plan.frames, &instance).context("zenoh bench, frames")?;
    tick("zenoh: frames");
    let x = Some(STEREO_FRAME_BYTES as f64);
    for s in [&f.iceoryx2, &f.raw, &f.jpeg, &f.encode] {
        section.rows.push(Row::of(s, x, ""));
    }
    section.compute_ratios();
    let mb_s = |bytes: f64| bytes * 30.0 / 1e6;
    section.notes.push(format!(
        "bytes per frame on the wire: raw {} ({:.1} MB/s at 30 Hz), JPEG q85 {} ({:.1} MB/s at 30 Hz, {:.1}× smaller); \
         the frame is one of the twin's (textured tissue, tool, shadow); a real camera's noise compresses less",
        f.raw_bytes,
        mb_s(f.raw_bytes as f64),
        f.jpeg_bytes,
        mb_s(f.jpeg_bytes as f64),
        f.raw_bytes as f64 / f.jpeg_bytes.max(1) as f64
    ));
    Ok(section)
}

/// One subscriber thread of `State64` on iceoryx2 (polling), recording publish → receive.
fn iceoryx2_state_subscriber(
    instance: String,
    stop: Arc<AtomicBool>,
    ready: mpsc::Sender<()>,
) -> std::thread::JoinHandle<anyhow::Result<Series>> {
    std::thread::spawn(move || {
        let endpoint = Endpoint::open(&instance, "bench-zenoh-sub")?;
        let sub = endpoint.subscriber::<State64>()?;
        let _ = ready.send(());
        let mut series = Series::new(ICEORYX2);
        while !stop.load(Ordering::Relaxed) {
            sub.drain(|m| {
                if m.seq != u64::MAX {
                    series.record_ns(now_ns().saturating_sub(m.sent_ns));
                }
            })?;
            std::hint::spin_loop();
            std::thread::yield_now();
        }
        Ok(series)
    })
}

fn states(n: usize, instance: &str) -> anyhow::Result<(Series, Series)> {
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = mpsc::channel();
    let sub_thread = iceoryx2_state_subscriber(instance.to_owned(), Arc::clone(&stop), ready_tx);
    ready_rx.recv_timeout(Duration::from_secs(10)).context("iceoryx2 subscriber thread did not start")?;
    let endpoint = Endpoint::open(instance, "bench-zenoh-pub")?;
    let publisher = endpoint.publisher::<State64>()?;

    let (a, b) = link_pair()?;
    let (tx, rx) = mpsc::channel::<u64>();
    let connected = Arc::new(AtomicBool::new(false));
    let c2 = Arc::clone(&connected);
    let _sub = a.subscriber("haptics/bench/zenoh/state64", move |payload| {
        let now = now_ns();
        if let Ok((h, body)) = WireHeader::decode(payload)
            && body.len() == STATE_BYTES
        {
            c2.store(true, Ordering::Release);
            if h.seq != u64::MAX {
                let _ = tx.send(now.saturating_sub(h.sent_ns));
            }
        }
    })?;
    let zpub =
        b.publisher("haptics/bench/zenoh/state64", PublishQos { block: false, realtime: true, express: true })?;
    let encode = |seq: u64, buf: &mut Vec<u8>| {
        let mut head = [0u8; bridge_wire::HEADER_BYTES];
        WireHeader::new("haptics_bench::State64", 1, STATE_BYTES, seq, now_ns()).encode(&mut head);
        buf.clear();
        buf.extend_from_slice(&head);
        buf.extend_from_slice(&[7u8; STATE_BYTES]);
    };
    let mut buf = Vec::new();
    until_connected(&connected, || {
        encode(u64::MAX, &mut buf);
        let _ = zpub.put(&buf);
    })?;
    let period = Duration::from_millis(1);
    for seq in 0..n as u64 {
        let t = Instant::now();
        publisher.send(State64 { seq, sent_ns: now_ns(), body: [seq; 6] })?;
        encode(seq, &mut buf);
        zpub.put(&buf)?;
        if let Some(rest) = period.checked_sub(t.elapsed()) {
            std::thread::sleep(rest);
        }
    }
    std::thread::sleep(Duration::from_millis(50));
    stop.store(true, Ordering::Relaxed);
    let ice = sub_thread.join().map_err(|_| anyhow::anyhow!("iceoryx2 subscriber thread panicked"))??;
    let mut zen = Series::new(ZENOH);
    for ns in rx.try_iter() {
        zen.record_ns(ns);
    }
    Ok((ice, zen))
}

struct FrameSeries {
    iceoryx2: Series,
    raw: Series,
    jpeg: Series,
    encode: Series,
    raw_bytes: usize,
    jpeg_bytes: usize,
}

fn frames(n: usize, instance: &str) -> anyhow::Result<FrameSeries> {
    let (frame, pixels) = test_frame()?;
    // iceoryx2: a subscriber thread woken by the frame-arrival event.
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = mpsc::channel();
    let (inst, stop2) = (instance.to_owned(), Arc::clone(&stop));
    let sub_thread = std::thread::spawn(move || -> anyhow::Result<Series> {
        let endpoint = Endpoint::open(&inst, "bench-zenoh-fsub")?;
        let sub = endpoint.frame_subscriber()?;
        let _ = ready_tx.send(());
        let mut series = Series::new(ICEORYX2);
        while !stop2.load(Ordering::Relaxed) {
            if let Some(f) = sub.wait_for_frame(Duration::from_millis(20))? {
                series.record_ns(now_ns().saturating_sub(f.header().published_ns));
            }
        }
        Ok(series)
    });
    ready_rx.recv_timeout(Duration::from_secs(10)).context("iceoryx2 frame subscriber did not start")?;
    let endpoint = Endpoint::open(instance, "bench-zenoh-fpub")?;
    let publisher = endpoint.frame_publisher()?;

    let (a, b) = link_pair()?;
    let (tx, rx) = mpsc::channel::<(BodyEncoding, u64)>();
    let connected = Arc::new(AtomicBool::new(false));
    let c2 = Arc::clone(&connected);
    let into = Mutex::new(vec![0u8; STEREO_FRAME_BYTES]);
    let _sub = a.subscriber("haptics/bench/zenoh/frames", move |payload| {
        let Ok(mut buf) = into.lock() else { return };
        if let Ok((wire, f)) = frame_codec::decode_frame(payload, &mut buf) {
            let now = now_ns();
            c2.store(true, Ordering::Release);
            if f.seq != u64::MAX {
                let _ = tx.send((wire.encoding, now.saturating_sub(wire.sent_ns)));
            }
        }
    })?;
    let zpub =
        b.publisher("haptics/bench/zenoh/frames", PublishQos { block: true, realtime: false, express: false })?;
    let mut out = Vec::new();
    until_connected(&connected, || {
        let probe = StereoFrameHeader { seq: u64::MAX, ..frame };
        if frame_codec::encode_frame(&probe, &pixels, BodyEncoding::Raw, 85, 0, now_ns(), &mut out).is_ok() {
            let _ = zpub.put(&out);
        }
    })?;
    let mut encode = Series::new(JPEG_ENCODE);
    let (mut raw_bytes, mut jpeg_bytes) = (0, 0);
    let period = Duration::from_secs_f64(1.0 / 30.0);
    for seq in 0..n as u64 {
        let t = Instant::now();
        let mut loan = publisher.loan()?;
        *loan.header_mut() = StereoFrameHeader { seq, ..frame };
        loan.pixels_mut().copy_from_slice(&pixels);
        loan.send(now_ns())?;
        let f = StereoFrameHeader { seq, ..frame };
        frame_codec::encode_frame(&f, &pixels, BodyEncoding::Raw, 85, seq, now_ns(), &mut out)?;
        raw_bytes = out.len();
        zpub.put(&out)?;
        std::thread::sleep(period / 3);
        let t0 = now_ns();
        frame_codec::encode_frame(&f, &pixels, BodyEncoding::Jpeg, 85, seq, t0, &mut out)?;
        encode.record_ns(now_ns() - t0);
        jpeg_bytes = out.len();
        zpub.put(&out)?;
        if let Some(rest) = period.checked_sub(t.elapsed()) {
            std::thread::sleep(rest);
        }
    }
    std::thread::sleep(Duration::from_millis(200));
    stop.store(true, Ordering::Relaxed);
    let iceoryx2 = sub_thread.join().map_err(|_| anyhow::anyhow!("iceoryx2 frame subscriber panicked"))??;
    let (mut raw, mut jpeg) = (Series::new(ZENOH), Series::new(ZENOH_JPEG));
    for (enc, ns) in rx.try_iter() {
        match enc {
            BodyEncoding::Raw => raw.record_ns(ns),
            BodyEncoding::Jpeg => jpeg.record_ns(ns),
        }
    }
    Ok(FrameSeries { iceoryx2, raw, jpeg, encode, raw_bytes, jpeg_bytes })
}
