//! The `bridge` process (`haptics bridge`, or started by `haptics run` when `[bridge]` is set):
//! exports chosen local iceoryx2 services to Zenoh keys `haptics/<instance>/<service>` and
//! imports remote ones into the local instance.
//!
//! - Exports: one loop drains the exported subscribers every `poll_us` and publishes each message
//!   with its bridge header (`bridge_wire`; frames raw or JPEG, `frame_codec`).
//! - Imports: Zenoh callbacks hand the payloads to the loop through bounded queues (a full queue
//!   drops the sample unless the service is `congestion = "block"`); the loop checks type,
//!   layout version and size (a mismatch is counted and named in a warning, never published),
//!   moves the sender's CLOCK_MONOTONIC stamps onto this host's clock and publishes locally.
//! - Clocks: every bridge answers time queries on `haptics/<instance>/_bridge/clock`; an
//!   importing bridge asks each remote every `clock_sync_ms` and keeps NTP's best-round-trip
//!   offset (`bridge_wire::OffsetEstimator`). Nothing is imported before the first estimate.
//! - Safety: every bridge publishes a heartbeat each `heartbeat_ms`. An importing bridge that
//!   hears nothing from a remote for `link_timeout_ms` after the first contact exits with an
//!   error: on this host it is the producer of everything it imports, and force-synthesis
//!   watches its process in place of the remote producers, so link loss is a producer death
//!   (fast fade) and the launcher's `[run.supervision]` policy (`bridge = "restart"`) applies.

use crate::common::{self, ServiceArgs};
use anyhow::{Context, bail};
use crossbeam_channel::{Receiver, Sender, TrySendError};
use haptics_runtime::bridge_config::{BridgeConfig, BridgeMode, BridgedService, Congestion, FrameEncoding};
use haptics_runtime::bridge_wire::{self, BodyEncoding, Bridged, Exchange, OffsetEstimator};
use haptics_runtime::contract::{ForceCommand, GroundTruth, KinematicState, VisionEstimate};
use haptics_runtime::latency::{StageId, StageSet};
use haptics_runtime::transport::{Endpoint, FramePublisher, FrameSubscriber, Message, Publisher, Subscriber};
use haptics_runtime::zenoh_link::{Link, LinkConfig, LinkMode, LinkPublisher, LinkSubscriber, PublishQos};
use haptics_runtime::{clock, frame_codec, lifecycle};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::time::Duration;

pub const SERVICE: &str = "bridge";

/// Samples an import queue holds before it drops (or, `block`, makes Zenoh wait).
const IMPORT_QUEUE: usize = 256;
/// Frames are 3.1 MB: a short queue, newest wins.
const FRAME_QUEUE: usize = 2;

/// The Zenoh key of a service of an instance.
pub fn key(instance: &str, service: BridgedService) -> String {
    format!("haptics/{instance}/{}", service.name())
}

fn heartbeat_key(instance: &str) -> String {
    format!("haptics/{instance}/_bridge/heartbeat")
}

fn clock_key(instance: &str) -> String {
    format!("haptics/{instance}/_bridge/clock")
}

/// The link config of `[bridge]`.
pub fn link_config(b: &BridgeConfig) -> LinkConfig {
    LinkConfig {
        mode: match b.mode {
            BridgeMode::Peer => LinkMode::Peer,
            BridgeMode::Client => LinkMode::Client,
        },
        connect: b.connect.clone(),
        listen: b.listen.clone(),
    }
}

/// The publisher options of a service.
pub fn qos(b: &BridgeConfig, service: BridgedService) -> PublishQos {
    PublishQos {
        block: b.congestion(service) == Congestion::Block,
        realtime: service.is_realtime(),
        express: service.is_realtime(),
    }
}

/// What one remote instance's link looks like, shared with the Zenoh callbacks and the clock
/// thread.
struct Remote {
    instance: String,
    /// CLOCK_MONOTONIC of the last heartbeat or sample heard (0: never).
    last_heard_ns: AtomicU64,
    /// remote − local clock, valid once `synced`.
    offset_ns: AtomicI64,
    error_bound_ns: AtomicU64,
    synced: AtomicBool,
    exchanges: AtomicU64,
}

impl Remote {
    fn hear(&self) {
        self.last_heard_ns.store(clock::now_ns(), Ordering::Relaxed);
    }
}

/// One import's inbound payloads.
struct Inbound {
    service: BridgedService,
    remote: usize,
    rx: Receiver<Vec<u8>>,
}

/// A local publisher of an imported service.
enum LocalOut {
    Message(Box<dyn ImportPublish>),
    Frames(Box<FramePublisher>),
}

trait ImportPublish {
    /// Decodes, moves the stamps by `delta_ns`, publishes; returns the sender's `sent_ns` moved.
    fn publish(&self, payload: &[u8], delta_ns: i64) -> anyhow::Result<u64>;
}

impl<T: Message + Bridged> ImportPublish for Publisher<T> {
    fn publish(&self, payload: &[u8], delta_ns: i64) -> anyhow::Result<u64> {
        let (header, mut message) = bridge_wire::decode_message::<T>(payload)?;
        message.shift_stamps(delta_ns);
        self.send(message)?;
        Ok(bridge_wire::shift(header.sent_ns, delta_ns))
    }
}

/// A local subscriber of an exported service, with its Zenoh publisher.
struct Export {
    service: BridgedService,
    source: LocalIn,
    out: LinkPublisher,
    seq: u64,
    encoding: BodyEncoding,
    jpeg_quality: u8,
}

enum LocalIn {
    Message(Box<dyn ExportDrain>),
    Frames(Box<FrameSubscriber>),
}

trait ExportDrain {
    /// Encodes every buffered message into `buf` and hands each to `put`.
    fn drain(&self, seq: &mut u64, buf: &mut Vec<u8>, put: &mut dyn FnMut(&[u8])) -> anyhow::Result<usize>;
}

impl<T: Message + Bridged> ExportDrain for Subscriber<T> {
    fn drain(&self, seq: &mut u64, buf: &mut Vec<u8>, put: &mut dyn FnMut(&[u8])) -> anyhow::Result<usize> {
        Ok(Subscriber::drain(self, |m| {
            bridge_wire::encode_message(m, *seq, clock::now_ns(), buf);
            *seq += 1;
            put(buf);
        })?)
    }
}

fn import_publisher(endpoint: &Endpoint, service: BridgedService) -> anyhow::Result<LocalOut> {
    Ok(match service {
        BridgedService::KinematicState => LocalOut::Message(Box::new(endpoint.publisher::<KinematicState>()?)),
        BridgedService::VisionEstimate => LocalOut::Message(Box::new(endpoint.publisher::<VisionEstimate>()?)),
        BridgedService::ForceCommand => LocalOut::Message(Box::new(endpoint.publisher::<ForceCommand>()?)),
        BridgedService::GroundTruth => LocalOut::Message(Box::new(endpoint.publisher::<GroundTruth>()?)),
        BridgedService::StereoFrame => LocalOut::Frames(Box::new(endpoint.frame_publisher()?)),
    })
}

fn export_subscriber(endpoint: &Endpoint, service: BridgedService) -> anyhow::Result<LocalIn> {
    Ok(match service {
        BridgedService::KinematicState => LocalIn::Message(Box::new(endpoint.subscriber::<KinematicState>()?)),
        BridgedService::VisionEstimate => LocalIn::Message(Box::new(endpoint.subscriber::<VisionEstimate>()?)),
        BridgedService::ForceCommand => LocalIn::Message(Box::new(endpoint.subscriber::<ForceCommand>()?)),
        BridgedService::GroundTruth => LocalIn::Message(Box::new(endpoint.subscriber::<GroundTruth>()?)),
        BridgedService::StereoFrame => LocalIn::Frames(Box::new(endpoint.frame_subscriber()?)),
    })
}

/// Counters of the bridge's report.
#[derive(Debug, Default)]
struct Counts {
    exported: u64,
    imported: u64,
    rejected: u64,
    queue_dropped: Arc<AtomicU64>,
    unsynced_dropped: u64,
    export_errors: u64,
}

/// The bridge process.
pub fn run(args: &ServiceArgs) -> anyhow::Result<()> {
    let started = common::start(args, SERVICE)?;
    let Some(config) = started.config.bridge.clone() else {
        bail!("{}: no [bridge] table (or none in the chosen --part)", args.config.display());
    };
    let instance = started.instance.clone();
    let link = Arc::new(Link::open(&link_config(&config))?);
    let mut counts = Counts::default();

    // Remotes: every instance something is imported from.
    let mut remotes: Vec<Arc<Remote>> = Vec::new();
    let imports = config.imports();
    for import in &imports {
        if !remotes.iter().any(|r| r.instance == import.instance) {
            remotes.push(Arc::new(Remote {
                instance: import.instance.clone(),
                last_heard_ns: AtomicU64::new(0),
                offset_ns: AtomicI64::new(0),
                error_bound_ns: AtomicU64::new(0),
                synced: AtomicBool::new(false),
                exchanges: AtomicU64::new(0),
            }));
        }
    }
    let mut subscriptions: Vec<LinkSubscriber> = Vec::new();
    for remote in &remotes {
        let r = Arc::clone(remote);
        subscriptions.push(link.subscriber(&heartbeat_key(&remote.instance), move |_| r.hear())?);
    }
    let mut inbound: Vec<(Inbound, LocalOut)> = Vec::new();
    for import in &imports {
        let remote = remotes.iter().position(|r| r.instance == import.instance).unwrap_or(0);
        let frames = import.service == BridgedService::StereoFrame;
        let (tx, rx): (Sender<Vec<u8>>, _) =
            crossbeam_channel::bounded(if frames { FRAME_QUEUE } else { IMPORT_QUEUE });
        let block = config.congestion(import.service) == Congestion::Block;
        let dropped = Arc::clone(&counts.queue_dropped);
        let r = Arc::clone(&remotes[remote]);
        let (newest_tx, newest_rx) = (tx.clone(), rx.clone());
        subscriptions.push(link.subscriber(&key(&import.instance, import.service), move |payload| {
            r.hear();
            if block {
                let _ = tx.send(payload.to_vec());
            } else if let Err(TrySendError::Full(p)) = tx.try_send(payload.to_vec()) {
                // Latest wins: the oldest queued sample makes room.
                let _ = newest_rx.try_recv();
                dropped.fetch_add(1, Ordering::Relaxed);
                let _ = newest_tx.try_send(p);
            }
        })?);
        let out = import_publisher(&started.endpoint, import.service)?;
        inbound.push((Inbound { service: import.service, remote, rx }, out));
    }
    let mut exports: Vec<Export> = Vec::new();
    for service in config.exports() {
        let options = config.options(service);
        exports.push(Export {
            service,
            source: export_subscriber(&started.endpoint, service)?,
            out: link.publisher(&key(&instance, service), qos(&config, service))?,
            seq: 0,
            encoding: match options.frames {
                FrameEncoding::Raw => BodyEncoding::Raw,
                FrameEncoding::Jpeg => BodyEncoding::Jpeg,
            },
            jpeg_quality: options.jpeg_quality,
        });
    }
    let heartbeat =
        link.publisher(&heartbeat_key(&instance), PublishQos { block: false, realtime: true, express: true })?;
    let clock_server = link.queryable(&clock_key(&instance), |request| {
        let t2 = clock::now_ns();
        match bridge_wire::decode_stamps::<1>(request) {
            Some([t1]) => bridge_wire::encode_stamps(&[t1, t2, clock::now_ns()]),
            None => Vec::new(),
        }
    })?;

    let mut stages = StageSet::new(SERVICE, clock::now_ns());
    let import_stages: Vec<StageId> = inbound.iter().map(|(i, _)| stages.add(import_stage(i.service))).collect();
    let export_stage = stages.add("bridge.export_encode");
    let epoch_ns = common::wait_for_epoch(args)?;
    common::begin_stages(args, &mut stages, epoch_ns);
    let clock_thread = start_clock_sync(&link, &remotes, config.clock_sync_ms);
    println!(
        "[{SERVICE}] {instance}: exporting [{}], importing [{}] ({:?}, connect {:?}, listen {:?})",
        config.export.join(", "),
        config.import.join(", "),
        config.mode,
        config.connect,
        config.listen
    );

    let done = pump(
        &config,
        &remotes,
        &mut inbound,
        &mut exports,
        &heartbeat,
        &mut stages,
        &import_stages,
        export_stage,
        &mut counts,
    );
    if done.is_err() {
        clock_thread.abandon();
    } else {
        drop(clock_thread);
    }
    let loop_counts = &counts;
    let mut counters: Vec<(String, u64)> = vec![
        ("bridge_exported".into(), loop_counts.exported),
        ("bridge_imported".into(), loop_counts.imported),
        ("bridge_rejected".into(), loop_counts.rejected),
        ("bridge_queue_dropped".into(), loop_counts.queue_dropped.load(Ordering::Relaxed)),
        ("bridge_unsynced_dropped".into(), loop_counts.unsynced_dropped),
        ("bridge_export_errors".into(), loop_counts.export_errors),
    ];
    for r in &remotes {
        let offset = r.offset_ns.load(Ordering::Relaxed);
        counters.push((format!("bridge_clock_offset_abs_ns.{}", r.instance), offset.unsigned_abs()));
        counters.push((format!("bridge_clock_offset_negative.{}", r.instance), u64::from(offset < 0)));
        counters
            .push((format!("bridge_clock_error_bound_ns.{}", r.instance), r.error_bound_ns.load(Ordering::Relaxed)));
        counters.push((format!("bridge_clock_exchanges.{}", r.instance), r.exchanges.load(Ordering::Relaxed)));
    }
    let refs: Vec<(&str, u64)> = counters.iter().map(|(k, v)| (k.as_str(), *v)).collect();
    common::finish(args, &mut stages, SERVICE, &refs)?;
    if done.is_err() {
        // The link is lost and this process's exit is what tells force-synthesis: undeclaring
        // every key and closing the session over a silent link only delays it (~1 ms for the
        // subscribers alone here), so the Zenoh side is left to the exit
        // (`service_main_exiting_at_once`). The local iceoryx2 ports are dropped.
        let links: Vec<LinkPublisher> = exports.into_iter().map(|e| e.out).collect();
        std::mem::forget((subscriptions, links, heartbeat, clock_server, link));
    } else {
        drop(subscriptions);
    }
    done
}

fn import_stage(service: BridgedService) -> &'static str {
    match service {
        BridgedService::KinematicState => "bridge.import.kinematics_state",
        BridgedService::VisionEstimate => "bridge.import.vision_estimate",
        BridgedService::ForceCommand => "bridge.import.force_command",
        BridgedService::GroundTruth => "bridge.import.ground_truth",
        BridgedService::StereoFrame => "bridge.import.camera_stereo",
    }
}

/// Stops the clock thread when dropped.
struct ClockSync {
    stop: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl ClockSync {
    /// Stops the thread without waiting for it: its query to a silent remote may block for a
    /// whole `clock_sync_ms`, and on a lost link the bridge's exit is the fault signal.
    fn abandon(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        drop(self.handle.take());
    }
}

impl Drop for ClockSync {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// Asks every remote for its time every `period_ms` (a blocking query per remote) and keeps
/// each one's best-round-trip offset.
fn start_clock_sync(link: &Arc<Link>, remotes: &[Arc<Remote>], period_ms: f64) -> ClockSync {
    let stop = Arc::new(AtomicBool::new(false));
    let (link, remotes, stop2) = (Arc::clone(link), remotes.to_vec(), Arc::clone(&stop));
    let period = Duration::from_secs_f64(period_ms / 1e3);
    let handle = std::thread::Builder::new()
        .name("clock-sync".into())
        .spawn(move || {
            let mut estimators: Vec<OffsetEstimator> = remotes.iter().map(|_| OffsetEstimator::default()).collect();
            while !stop2.load(Ordering::Relaxed) {
                for (r, est) in remotes.iter().zip(estimators.iter_mut()) {
                    let t1 = clock::now_ns();
                    let reply = link.query(&clock_key(&r.instance), bridge_wire::encode_stamps(&[t1]), period);
                    let t4 = clock::now_ns();
                    if let Some([r1, t2, t3]) = reply.as_deref().and_then(bridge_wire::decode_stamps::<3>)
                        && r1 == t1
                        && est.push(Exchange { t1_ns: t1, t2_ns: t2, t3_ns: t3, t4_ns: t4 })
                        && let Some(e) = est.estimate()
                    {
                        r.offset_ns.store(e.offset_ns, Ordering::Relaxed);
                        r.error_bound_ns.store(e.error_bound_ns, Ordering::Relaxed);
                        r.exchanges.store(est.exchanges, Ordering::Relaxed);
                        r.synced.store(true, Ordering::Release);
                    }
                }
                std::thread::sleep(period);
            }
        })
        .ok();
    ClockSync { stop, handle }
}

/// A warning for the first rejected payload of a service and every 1000th after.
fn warn_rejected(service: BridgedService, n: u64, e: &anyhow::Error) {
    if n == 1 || n.is_multiple_of(1000) {
        common::warn(SERVICE, format!("rejected {} payload(s) of {}: {}", n, service.name(), common::error_chain(e)));
    }
}

/// The bridge's loop, until stop or link loss; returns its counts (with the error, on link loss).
#[allow(clippy::too_many_arguments)]
fn pump(
    config: &BridgeConfig,
    remotes: &[Arc<Remote>],
    inbound: &mut [(Inbound, LocalOut)],
    exports: &mut [Export],
    heartbeat: &LinkPublisher,
    stages: &mut StageSet,
    import_stages: &[StageId],
    export_stage: StageId,
    counts: &mut Counts,
) -> anyhow::Result<()> {
    let poll = Duration::from_micros(config.poll_us);
    let heartbeat_ns = (config.heartbeat_ms * 1e6) as u64;
    let timeout_ns = (config.link_timeout_ms * 1e6) as u64;
    let mut next_heartbeat_ns = 0u64;
    let mut rejected_per: Vec<u64> = vec![0; inbound.len()];
    let mut buf: Vec<u8> = Vec::new();
    loop {
        if lifecycle::stop_requested() {
            return Ok(());
        }
        std::thread::sleep(poll);
        let now = clock::now_ns();
        if now >= next_heartbeat_ns {
            // A lost heartbeat is what the other side's timeout is for.
            let _ = heartbeat.put(&now.to_le_bytes());
            next_heartbeat_ns = now + heartbeat_ns;
        }
        for r in remotes {
            let last = r.last_heard_ns.load(Ordering::Relaxed);
            let now = clock::now_ns();
            if last != 0 && now > last + timeout_ns {
                let e = anyhow::anyhow!(
                    "the link to instance `{}` is silent for {:.1} ms (bridge.link_timeout_ms = {}): \
                     stopping, so that what it imported counts as lost",
                    r.instance,
                    (now - last) as f64 / 1e6,
                    config.link_timeout_ms
                );
                return Err(e);
            }
        }
        for (i, (input, out)) in inbound.iter_mut().enumerate() {
            let remote = &remotes[input.remote];
            while let Ok(payload) = input.rx.try_recv() {
                if !remote.synced.load(Ordering::Acquire) {
                    counts.unsynced_dropped += 1;
                    continue;
                }
                let delta = -remote.offset_ns.load(Ordering::Relaxed);
                let published = match out {
                    LocalOut::Message(p) => p.publish(&payload, delta),
                    LocalOut::Frames(p) => publish_frame(p, &payload, delta),
                };
                match published {
                    Ok(sent_ns) => {
                        counts.imported += 1;
                        stages.record_between(import_stages[i], sent_ns, clock::now_ns());
                    }
                    Err(e) => {
                        counts.rejected += 1;
                        rejected_per[i] += 1;
                        warn_rejected(input.service, rejected_per[i], &e);
                    }
                }
            }
        }
        for export in exports.iter_mut() {
            let t0 = clock::now_ns();
            let sent = match &export.source {
                LocalIn::Message(sub) => {
                    let out = &export.out;
                    let mut errors = 0u64;
                    let n =
                        sub.drain(&mut export.seq, &mut buf, &mut |bytes| errors += u64::from(out.put(bytes).is_err()));
                    counts.export_errors += errors;
                    n?
                }
                LocalIn::Frames(sub) => match sub.receive().context("frame export") {
                    Ok(Some(frame)) => {
                        let encoded = frame_codec::encode_frame(
                            frame.header(),
                            frame.pixels(),
                            export.encoding,
                            export.jpeg_quality,
                            export.seq,
                            clock::now_ns(),
                            &mut buf,
                        );
                        export.seq += 1;
                        match encoded {
                            Ok(()) => counts.export_errors += u64::from(export.out.put(&buf).is_err()),
                            Err(e) => {
                                counts.export_errors += 1;
                                common::warn(SERVICE, format!("{} not exported: {e}", export.service.name()));
                            }
                        }
                        stages.record(export_stage, clock::now_ns() - t0);
                        1
                    }
                    Ok(None) => 0,
                    Err(e) => return Err(e),
                },
            };
            counts.exported += sent as u64;
        }
        stages.rotate(clock::now_ns());
    }
}

/// Decodes a frame straight into a loaned sample and sends it.
fn publish_frame(publisher: &FramePublisher, payload: &[u8], delta_ns: i64) -> anyhow::Result<u64> {
    let mut loan = publisher.loan()?;
    let (wire, mut header) = frame_codec::decode_frame(payload, loan.pixels_mut())?;
    header.shift_stamps(delta_ns);
    let published_ns = header.published_ns;
    *loan.header_mut() = header;
    loan.send(published_ns)?;
    Ok(bridge_wire::shift(wire.sent_ns, delta_ns))
}
