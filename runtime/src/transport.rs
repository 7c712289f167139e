//! Inter-process transport over iceoryx2 shared memory: the one module that names iceoryx2.
//!
//! - Frames: a `[u8]` slice service with a [`StereoFrameHeader`] user header, statically sized for
//!   one 960×540×2 RGB frame; the producer writes pixels straight into a loaned sample and the
//!   consumer reads them in place (zero-copy). The newest frame wins (buffer 1, safe overflow).
//!   Each send also fires an iceoryx2 event (`FRAME_ARRIVAL_SERVICE`), so a consumer sleeps until
//!   a frame is there instead of polling ([`FrameSubscriber::wait_for_frame`]).
//! - Fixed-size messages ([`Message`]): small `Copy` structs; subscribers keep a bounded buffer
//!   with safe overflow, so a slow reader loses the oldest, never blocks the writer.
//! - Every run lives under an *instance*: the iceoryx2 file prefix `hx_<instance>_`, so parallel
//!   runs and tests never see each other's services.

use crate::contract::{self, STEREO_FRAME_BYTES, StereoFrameHeader};
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use std::fmt::Debug;
use std::mem::MaybeUninit;
use std::time::Duration;

/// Subscribers a frame service admits (vision plus one observer, e.g. a recorder or a test).
pub const FRAME_MAX_SUBSCRIBERS: usize = 2;

/// Failure to create a node for an instance.
#[derive(Debug, thiserror::Error)]
pub enum NodeCreateError {
    #[error("instance name `{0}` is invalid: use 1-32 characters of a-z, 0-9, '-' or '_'")]
    InvalidInstance(String),
    #[error("cannot create iceoryx2 node `{node}`: {message}")]
    Node { node: String, message: String },
}

/// Failure to open (or create) a service or one of its ports.
#[derive(Debug, thiserror::Error)]
pub enum PortCreateError {
    #[error("cannot open iceoryx2 service `{service}`: {message}{}", stale_hint(message))]
    Service { service: String, message: String },
    #[error("cannot create a {port} on `{service}`: {message}")]
    Port { service: String, port: &'static str, message: String },
}

fn stale_hint(message: &str) -> &'static str {
    if message.contains("Corrupt") {
        " (stale shared memory of a crashed run: `haptics run` removes it at start)"
    } else {
        ""
    }
}

/// Failure to send a sample.
#[derive(Debug, thiserror::Error)]
#[error("cannot send on `{service}`: {message}")]
pub struct SendError {
    pub service: &'static str,
    pub message: String,
}

/// Failure to receive a sample.
#[derive(Debug, thiserror::Error)]
#[error("cannot receive on `{service}`: {message}")]
pub struct ReceiveError {
    pub service: &'static str,
    pub message: String,
}

/// A fixed-size message type and the service it travels on.
pub trait Message: ZeroCopySend + Copy + Debug + Default + 'static {
    /// Service name (without the instance, which is in the file prefix).
    const SERVICE: &'static str;
    /// How many samples a subscriber buffers before the oldest is overwritten.
    const SUBSCRIBER_BUFFER: usize;
}

impl Message for contract::KinematicState {
    const SERVICE: &'static str = "haptics/kinematics/state";
    const SUBSCRIBER_BUFFER: usize = 64;
}
impl Message for contract::VisionEstimate {
    const SERVICE: &'static str = "haptics/vision/estimate";
    const SUBSCRIBER_BUFFER: usize = 8;
}
impl Message for contract::ForceCommand {
    const SERVICE: &'static str = "haptics/force/command";
    const SUBSCRIBER_BUFFER: usize = 256;
}
impl Message for contract::GroundTruth {
    const SERVICE: &'static str = "haptics/twin/ground_truth";
    const SUBSCRIBER_BUFFER: usize = 256;
}

/// The frame service's name.
pub const FRAME_SERVICE: &str = "haptics/camera/stereo";
/// The event service fired after each frame is sent.
pub const FRAME_ARRIVAL_SERVICE: &str = "haptics/camera/stereo/arrival";

/// Shared memory the pipeline's services take at most, for the launcher's `/dev/shm` check:
/// the frame publisher's segment (each subscriber's buffer + borrowed sample, one loan) dominates;
/// the fixed-size services and management segments are rounded up generously.
pub fn shm_budget_bytes() -> u64 {
    let frame_samples = FRAME_MAX_SUBSCRIBERS * 2 + 1;
    let frames = frame_samples as u64 * (STEREO_FRAME_BYTES as u64 + 4096);
    frames + 8 * 1024 * 1024
}

fn instance_prefix(instance: &str) -> Result<FileName, NodeCreateError> {
    let valid = !instance.is_empty()
        && instance.len() <= 32
        && instance.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_');
    if !valid {
        return Err(NodeCreateError::InvalidInstance(instance.to_owned()));
    }
    FileName::new(instance_file_prefix(instance).as_bytes())
        .map_err(|_| NodeCreateError::InvalidInstance(instance.to_owned()))
}

/// The iceoryx2 global prefix of an instance's files (`hx_<instance>_`), as iceoryx2's
/// `[global] prefix` config key takes it.
pub fn instance_file_prefix(instance: &str) -> String {
    format!("hx_{instance}_")
}

/// An iceoryx2 config file (TOML) that puts iceoryx2's own tools (`iox2`) into the instance:
/// only `[global] prefix`, every other key keeps iceoryx2's default, as this runtime's nodes do.
pub fn iceoryx2_config_toml(instance: &str) -> String {
    format!(
        "# iceoryx2 config of the haptics run instance `{instance}`, written by `haptics run`.\n\
         # iceoryx2's tools read ./config/iceoryx2.toml: `cd <report directory> && iox2 service list`.\n\
         [global]\nprefix = \"{}\"\n",
        instance_file_prefix(instance)
    )
}

/// Whether `instance` is a valid instance name.
pub fn is_valid_instance(instance: &str) -> bool {
    instance_prefix(instance).is_ok()
}

fn instance_config(instance: &str) -> Result<Config, NodeCreateError> {
    let mut config = Config::default();
    config.global.prefix = instance_prefix(instance)?;
    Ok(config)
}

/// One process's membership of a run instance: an iceoryx2 node. The last endpoint of an
/// instance to be dropped (in any process: a service, a test's observer, a bench) also removes
/// the instance's management file, so a finished run, test or bench leaves nothing in /dev/shm.
pub struct Endpoint {
    node: std::mem::ManuallyDrop<Node<ipc::Service>>,
    instance: String,
}

impl Drop for Endpoint {
    fn drop(&mut self) {
        // SAFETY: `node` is not used after this; dropped first so the instance's node count
        // below no longer includes it.
        unsafe { std::mem::ManuallyDrop::drop(&mut self.node) };
        let _ = remove_instance_leftovers(&self.instance);
    }
}

impl Endpoint {
    /// Creates the node `node_name` in `instance`. Signal handling stays with the caller (see
    /// `lifecycle`), so iceoryx2 installs no handlers of its own.
    pub fn open(instance: &str, node_name: &str) -> Result<Self, NodeCreateError> {
        set_log_level(LogLevel::Error);
        let config = instance_config(instance)?;
        let node_err = |message: String| NodeCreateError::Node { node: node_name.to_owned(), message };
        let name = NodeName::new(node_name).map_err(|e| node_err(format!("{e:?}")))?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| node_err(e.to_string()))?;
        Ok(Self { node: std::mem::ManuallyDrop::new(node), instance: instance.to_owned() })
    }

    fn service_name(service: &str) -> Result<ServiceName, PortCreateError> {
        ServiceName::new(service)
            .map_err(|e| PortCreateError::Service { service: service.to_owned(), message: format!("{e:?}") })
    }

    /// Publisher of fixed-size messages of type `T`.
    pub fn publisher<T: Message>(&self) -> Result<Publisher<T>, PortCreateError> {
        let service = self.message_service::<T>()?;
        let inner = service.publisher_builder().create().map_err(|e| PortCreateError::Port {
            service: T::SERVICE.to_owned(),
            port: "publisher",
            message: e.to_string(),
        })?;
        Ok(Publisher { inner })
    }

    /// Subscriber of fixed-size messages of type `T`.
    pub fn subscriber<T: Message>(&self) -> Result<Subscriber<T>, PortCreateError> {
        let service = self.message_service::<T>()?;
        let inner = service.subscriber_builder().buffer_size(T::SUBSCRIBER_BUFFER).create().map_err(|e| {
            PortCreateError::Port { service: T::SERVICE.to_owned(), port: "subscriber", message: e.to_string() }
        })?;
        Ok(Subscriber { inner })
    }

    fn message_service<T: Message>(
        &self,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>, PortCreateError>
    {
        self.node
            .service_builder(&Self::service_name(T::SERVICE)?)
            .publish_subscribe::<T>()
            .history_size(1)
            .subscriber_max_buffer_size(T::SUBSCRIBER_BUFFER)
            .subscriber_max_borrowed_samples(2)
            .max_publishers(2)
            .max_subscribers(8)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| PortCreateError::Service { service: T::SERVICE.to_owned(), message: e.to_string() })
    }

    fn frame_service(
        &self,
        shape: FrameShape,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], StereoFrameHeader>,
        PortCreateError,
    > {
        self.node
            .service_builder(&Self::service_name(FRAME_SERVICE)?)
            .publish_subscribe::<[u8]>()
            .user_header::<StereoFrameHeader>()
            .max_publishers(1)
            .max_subscribers(shape.max_subscribers)
            .history_size(0)
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| PortCreateError::Service { service: FRAME_SERVICE.to_owned(), message: e.to_string() })
    }

    fn frame_arrival_service(
        &self,
        shape: FrameShape,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, PortCreateError> {
        self.node
            .service_builder(&Self::service_name(FRAME_ARRIVAL_SERVICE)?)
            .event()
            .max_notifiers(1)
            .max_listeners(shape.max_subscribers)
            .open_or_create()
            .map_err(|e| PortCreateError::Service { service: FRAME_ARRIVAL_SERVICE.to_owned(), message: e.to_string() })
    }

    /// The frame publisher: statically allocated for one stereo frame of `STEREO_FRAME_BYTES`.
    pub fn frame_publisher(&self) -> Result<FramePublisher, PortCreateError> {
        self.frame_publisher_shaped(FrameShape::STEREO)
    }

    /// The frame subscriber: holds at most the newest frame.
    pub fn frame_subscriber(&self) -> Result<FrameSubscriber, PortCreateError> {
        self.frame_subscriber_shaped(FrameShape::STEREO)
    }

    /// A frame publisher of another frame size or subscriber count (benchmarks sweep both); every
    /// port of one instance must use the same shape.
    pub fn frame_publisher_shaped(&self, shape: FrameShape) -> Result<FramePublisher, PortCreateError> {
        let port_err =
            |message: String| PortCreateError::Port { service: FRAME_SERVICE.to_owned(), port: "publisher", message };
        let inner = self
            .frame_service(shape)?
            .publisher_builder()
            .initial_max_slice_len(shape.frame_bytes)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(1)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(|e| port_err(e.to_string()))?;
        let arrival =
            self.frame_arrival_service(shape)?.notifier_builder().create().map_err(arrival_port_err("notifier"))?;
        Ok(FramePublisher { inner, arrival, frame_bytes: shape.frame_bytes })
    }

    /// The frame subscriber of a [`FrameShape`] (see [`Endpoint::frame_publisher_shaped`]).
    pub fn frame_subscriber_shaped(&self, shape: FrameShape) -> Result<FrameSubscriber, PortCreateError> {
        let inner = self.frame_service(shape)?.subscriber_builder().buffer_size(1).create().map_err(|e| {
            PortCreateError::Port { service: FRAME_SERVICE.to_owned(), port: "subscriber", message: e.to_string() }
        })?;
        let arrival =
            self.frame_arrival_service(shape)?.listener_builder().create().map_err(arrival_port_err("listener"))?;
        Ok(FrameSubscriber { inner, arrival })
    }
}

/// Size and fan-out of the frame service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameShape {
    pub frame_bytes: usize,
    pub max_subscribers: usize,
}

impl FrameShape {
    /// What the pipeline uses: one stereo frame, `FRAME_MAX_SUBSCRIBERS`.
    pub const STEREO: Self = Self { frame_bytes: STEREO_FRAME_BYTES, max_subscribers: FRAME_MAX_SUBSCRIBERS };
}

/// The error of creating a port of the frame-arrival event service.
fn arrival_port_err<E: std::fmt::Display>(port: &'static str) -> impl FnOnce(E) -> PortCreateError {
    move |e| PortCreateError::Port { service: FRAME_ARRIVAL_SERVICE.to_owned(), port, message: e.to_string() }
}

/// Publisher of fixed-size messages.
pub struct Publisher<T: Message> {
    inner: IoxPublisher<ipc::Service, T, ()>,
}

impl<T: Message> Publisher<T> {
    /// Sends one message (a small copy into a loaned sample).
    pub fn send(&self, message: T) -> Result<(), SendError> {
        self.inner.send_copy(message).map(|_| ()).map_err(|e| SendError { service: T::SERVICE, message: e.to_string() })
    }
}

/// Subscriber of fixed-size messages.
pub struct Subscriber<T: Message> {
    inner: IoxSubscriber<ipc::Service, T, ()>,
}

impl<T: Message> Subscriber<T> {
    /// Takes every buffered message, oldest first. Never blocks.
    pub fn drain(&self, mut each: impl FnMut(&T)) -> Result<usize, ReceiveError> {
        let mut n = 0;
        while let Some(sample) =
            self.inner.receive().map_err(|e| ReceiveError { service: T::SERVICE, message: e.to_string() })?
        {
            each(sample.payload());
            n += 1;
        }
        Ok(n)
    }

    /// The newest buffered message, if any arrived since the last call. Never blocks.
    pub fn latest(&self) -> Result<Option<T>, ReceiveError> {
        let mut last = None;
        self.drain(|m| last = Some(*m))?;
        Ok(last)
    }
}

/// Publisher of stereo frames.
pub struct FramePublisher {
    inner: IoxPublisher<ipc::Service, [u8], StereoFrameHeader>,
    arrival: Notifier<ipc::Service>,
    frame_bytes: usize,
}

/// A loaned frame sample: the producer writes pixels into it in place, then sends it.
pub struct FrameLoan<'a> {
    inner: SampleMutUninit<ipc::Service, [MaybeUninit<u8>], StereoFrameHeader>,
    arrival: &'a Notifier<ipc::Service>,
}

impl FramePublisher {
    /// Loans the shared-memory sample the next frame is produced into.
    pub fn loan(&self) -> Result<FrameLoan<'_>, SendError> {
        let inner = self
            .inner
            .loan_slice_uninit(self.frame_bytes)
            .map_err(|e| SendError { service: FRAME_SERVICE, message: e.to_string() })?;
        Ok(FrameLoan { inner, arrival: &self.arrival })
    }
}

impl FrameLoan<'_> {
    /// The frame header, to fill before sending.
    pub fn header_mut(&mut self) -> &mut StereoFrameHeader {
        self.inner.user_header_mut()
    }

    /// The pixel buffer in shared memory (`STEREO_FRAME_BYTES`, or the shape's size), to be written in place.
    pub fn pixels_mut(&mut self) -> &mut [u8] {
        let payload = self.inner.payload_mut();
        // SAFETY: u8 has no invalid bit patterns, and the segment is mmap'd shared memory that
        // the OS zero-filled (or that holds an earlier frame), so it is never truly
        // uninitialised; every producer overwrites the views it declares in the header.
        unsafe { std::slice::from_raw_parts_mut(payload.as_mut_ptr().cast::<u8>(), payload.len()) }
    }

    /// Sends the frame to every subscriber, then wakes them; `published_ns` is stamped into the
    /// header first.
    pub fn send(mut self, published_ns: u64) -> Result<(), SendError> {
        self.inner.user_header_mut().published_ns = published_ns;
        // SAFETY: see `pixels_mut`: the payload bytes are initialised memory.
        let sample = unsafe { self.inner.assume_init() };
        sample.send().map_err(|e| SendError { service: FRAME_SERVICE, message: e.to_string() })?;
        self.arrival
            .notify()
            .map(|_| ())
            .map_err(|e| SendError { service: FRAME_ARRIVAL_SERVICE, message: e.to_string() })
    }
}

/// Subscriber of stereo frames.
pub struct FrameSubscriber {
    inner: IoxSubscriber<ipc::Service, [u8], StereoFrameHeader>,
    arrival: Listener<ipc::Service>,
}

/// A received frame, read in place in shared memory until dropped.
pub struct FrameSample {
    inner: Sample<ipc::Service, [u8], StereoFrameHeader>,
}

impl FrameSubscriber {
    /// The newest frame, if one arrived since the last call. Never blocks.
    ///
    /// One `receive` is enough: the service has one publisher and a subscriber buffer of one with
    /// safe overflow, so the buffer only ever holds the newest frame (a second, empty `receive`
    /// would add its cost to every hand-off).
    pub fn receive(&self) -> Result<Option<FrameSample>, ReceiveError> {
        let sample =
            self.inner.receive().map_err(|e| ReceiveError { service: FRAME_SERVICE, message: e.to_string() })?;
        Ok(sample.map(|inner| FrameSample { inner }))
    }

    /// The newest frame, waiting up to `timeout` for one to arrive. Sleeps on the arrival event,
    /// so the wake-up is microseconds after the send, with no polling. A frame sent between the
    /// check and the wait is not missed: its notification stays pending in the listener. A signal
    /// ends the wait early (no frame), so the caller can look at its stop flag.
    pub fn wait_for_frame(&self, timeout: Duration) -> Result<Option<FrameSample>, ReceiveError> {
        if let Some(frame) = self.receive()? {
            self.drain_arrivals()?;
            return Ok(Some(frame));
        }
        match self.arrival.timed_wait(|_| {}, timeout) {
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
            Err(e) => return Err(ReceiveError { service: FRAME_ARRIVAL_SERVICE, message: e.to_string() }),
        }
        self.receive()
    }

    /// Forgets notifications of frames already taken, so the next wait sleeps.
    fn drain_arrivals(&self) -> Result<(), ReceiveError> {
        match self.arrival.try_wait(|_| {}) {
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(ReceiveError { service: FRAME_ARRIVAL_SERVICE, message: e.to_string() }),
        }
    }
}

impl FrameSample {
    pub fn header(&self) -> &StereoFrameHeader {
        self.inner.user_header()
    }

    /// The pixels, in shared memory.
    pub fn pixels(&self) -> &[u8] {
        self.inner.payload()
    }
}

/// What a stale-resource sweep found.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CleanupReport {
    pub dead_nodes: usize,
    pub removed: usize,
    pub failed: usize,
}

/// Removes the shared-memory resources of nodes of `instance` whose process died (a crash or
/// `kill -9` of an earlier run), so the next run starts without manual clean-up.
pub fn remove_stale_resources(instance: &str) -> Result<CleanupReport, NodeCreateError> {
    let config = instance_config(instance)?;
    let mut report = CleanupReport::default();
    let listed = Node::<ipc::Service>::list(&config, |state| {
        if let NodeState::Dead(view) = state {
            report.dead_nodes += 1;
            match view.try_remove_stale_resources() {
                Ok(_) => report.removed += 1,
                Err(_) => report.failed += 1,
            }
        }
        CallbackProgression::Continue
    });
    listed.map_err(|e| NodeCreateError::Node { node: "(listing)".into(), message: e.to_string() })?;
    Ok(report)
}

/// Where iceoryx2 keeps its shared memory on Linux.
const SHM_DIR: &str = "/dev/shm";

/// Removes the one small management file iceoryx2 leaves per instance after its last node is
/// gone (`<prefix><40 hex>_node.….global_mgmt`), but only when no node of the instance, live or
/// dead, remains: a finished run then leaves nothing in /dev/shm. Returns the files removed.
pub fn remove_instance_leftovers(instance: &str) -> Result<usize, NodeCreateError> {
    let config = instance_config(instance)?;
    let mut nodes = 0usize;
    Node::<ipc::Service>::list(&config, |_| {
        nodes += 1;
        CallbackProgression::Continue
    })
    .map_err(|e| NodeCreateError::Node { node: "(listing)".into(), message: e.to_string() })?;
    if nodes > 0 {
        return Ok(0);
    }
    let prefix = config.global.prefix.to_string();
    let Ok(entries) = std::fs::read_dir(SHM_DIR) else { return Ok(0) };
    let mut removed = 0;
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if is_instance_mgmt_file(name, &prefix) && std::fs::remove_file(entry.path()).is_ok() {
            removed += 1;
        }
    }
    Ok(removed)
}

/// `<prefix><40 hex digits>_node.<…>.global_mgmt`: exact, so instance `a` never matches `a_b`.
fn is_instance_mgmt_file(name: &str, prefix: &str) -> bool {
    let Some(rest) = name.strip_prefix(prefix) else { return false };
    rest.len() > 40
        && rest.as_bytes()[..40].iter().all(u8::is_ascii_hexdigit)
        && rest[40..].starts_with("_node.")
        && rest.ends_with(".global_mgmt")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_instance_own_management_file_matches() {
        let file = "hx_run-1_9204dd183d1c4d8e1ff592a30766ffa6765aa8b5_node.0_10_0.global_mgmt";
        assert!(is_instance_mgmt_file(file, "hx_run-1_"));
        assert!(!is_instance_mgmt_file(file, "hx_run_"));
        assert!(!is_instance_mgmt_file(
            "hx_a_b_9204dd183d1c4d8e1ff592a30766ffa6765aa8b5_node.0_10_0.global_mgmt",
            "hx_a_"
        ));
        assert!(!is_instance_mgmt_file(
            "hx_run-1_9204dd183d1c4d8e1ff592a30766ffa6765aa8b5_node.0_10_0.data",
            "hx_run-1_"
        ));
    }

    #[test]
    fn the_written_iceoryx2_config_parses_to_the_instance_prefix() {
        let dir = std::env::temp_dir().join(format!("haptics-iox2-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("iceoryx2.toml");
        std::fs::write(&path, iceoryx2_config_toml("run-1")).unwrap();
        let file = FilePath::new(path.to_str().unwrap().as_bytes()).unwrap();
        let parsed = Config::from_file(&file).unwrap();
        assert_eq!(parsed.global.prefix, instance_config("run-1").unwrap().global.prefix);
        assert_eq!(parsed.global.prefix.to_string(), "hx_run-1_");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
