//! Live dVRK state over UDP from sawSocketStreamer (`reference/dvrk.md` §4).
//!
//! Two layers: [`StreamerState`] is a pure datagram parser and accumulator (bytes in, time passed
//! in, no I/O), and [`UdpStateSource`] is a thin non-blocking socket around it that the kinematics
//! service polls once per 1 kHz tick.
//!
//! Each datagram is one JSON object with one key, the CRTK command name (or its dVRK 1.7 name),
//! e.g. `{"measured_js":{"Position":[..6],"Effort":[..6],"Timestamp":19.69,"Valid":true,..}}`.
//! A rejected datagram never changes the state: the last good value of every stream is kept.
//! F_PSM is computed locally from `measured_js` efforts ([`Psm::fill_state`]): the streamer cannot
//! serialise Cartesian wrenches.

use crate::contract::{KinematicState, PSM_JOINTS, kinematic_flags};
use crate::kinematics::psm::Psm;
use serde_json::{Map, Value};
use std::io;
use std::net::{SocketAddr, UdpSocket};

/// A state stream the streamer can send.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Topic {
    /// The 6 chain joints, measured (`state_joint_current` in dVRK 1.7).
    MeasuredJs,
    /// The 6 chain joints, controller setpoint (`state_joint_desired`).
    SetpointJs,
    /// The jaw, measured (`state_jaw_current`).
    JawMeasuredJs,
    /// The jaw, setpoint (`state_jaw_desired`).
    JawSetpointJs,
    /// Measured tip pose (`position_cartesian_current`).
    MeasuredCp,
    /// Setpoint tip pose (`position_cartesian_desired`).
    SetpointCp,
    /// dVRK Cartesian state: pose, twist and base-aligned wrench.
    MeasuredCs,
}

/// Number of [`Topic`]s.
pub const TOPIC_COUNT: usize = 7;

impl Topic {
    /// Every topic, indexed by [`Topic::index`].
    pub const ALL: [Topic; TOPIC_COUNT] = [
        Topic::MeasuredJs,
        Topic::SetpointJs,
        Topic::JawMeasuredJs,
        Topic::JawSetpointJs,
        Topic::MeasuredCp,
        Topic::SetpointCp,
        Topic::MeasuredCs,
    ];

    /// The CRTK name.
    pub fn name(self) -> &'static str {
        match self {
            Topic::MeasuredJs => "measured_js",
            Topic::SetpointJs => "setpoint_js",
            Topic::JawMeasuredJs => "jaw/measured_js",
            Topic::JawSetpointJs => "jaw/setpoint_js",
            Topic::MeasuredCp => "measured_cp",
            Topic::SetpointCp => "setpoint_cp",
            Topic::MeasuredCs => "measured_cs",
        }
    }

    /// The dVRK 1.7 name, where there is one.
    pub fn legacy_name(self) -> Option<&'static str> {
        match self {
            Topic::MeasuredJs => Some("state_joint_current"),
            Topic::SetpointJs => Some("state_joint_desired"),
            Topic::JawMeasuredJs => Some("state_jaw_current"),
            Topic::JawSetpointJs => Some("state_jaw_desired"),
            Topic::MeasuredCp => Some("position_cartesian_current"),
            Topic::SetpointCp => Some("position_cartesian_desired"),
            Topic::MeasuredCs => None,
        }
    }

    /// Position in [`Topic::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// The topic a datagram key names, CRTK or 1.7 spelling.
    pub fn from_key(key: &str) -> Option<Topic> {
        Topic::ALL.into_iter().find(|t| t.name() == key || t.legacy_name() == Some(key))
    }
}

/// Streamer messages that are legitimate but carry nothing we use (events, twists, the always
/// empty wrenches): accepted and counted as ignored, not as errors.
const IGNORED_KEYS: &[&str] = &[
    "operating_state",
    "error",
    "warning",
    "status",
    "measured_cv",
    "setpoint_cv",
    "twist_body_current",
    "body/measured_cf",
    "spatial/measured_cf",
    "wrench_body_current",
    "body/jacobian",
    "spatial/jacobian",
    "jacobian_body",
    "jacobian_spatial",
    "local/measured_cp",
    "local/setpoint_cp",
];

/// Why a datagram was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DatagramError {
    /// Not JSON, or not shaped like a streamer message.
    #[error("malformed datagram: {reason}")]
    Malformed {
        /// What was wrong.
        reason: String,
    },
    /// The JSON ended early (cut datagram).
    #[error("truncated datagram: JSON ends early")]
    Truncated,
    /// A required field is absent or has the wrong type.
    #[error("{topic}: field `{field}` is missing or has the wrong type")]
    MissingField {
        /// The topic.
        topic: &'static str,
        /// The field.
        field: &'static str,
    },
    /// A joint vector has the wrong length.
    #[error("{field}: expected {expected} values, got {got}")]
    WrongJointCount {
        /// `topic.Field`.
        field: String,
        /// Values required.
        expected: usize,
        /// Values received.
        got: usize,
    },
    /// A value is NaN, infinite, or `null` (how JSON writers spell NaN).
    #[error("{field}: value is not a finite number")]
    NonFinite {
        /// `topic.Field`.
        field: String,
    },
    /// The timestamp does not increase: duplicated or reordered datagram.
    #[error("{topic}: timestamp {timestamp_s} s is not after the previous {previous_s} s")]
    OutOfOrder {
        /// The topic.
        topic: &'static str,
        /// The rejected timestamp.
        timestamp_s: f64,
        /// The last accepted timestamp.
        previous_s: f64,
    },
    /// The robot marked the value invalid (`"Valid":false`).
    #[error("{topic}: the robot marked the value invalid")]
    Invalid {
        /// The topic.
        topic: &'static str,
    },
    /// A key we do not know.
    #[error("unknown topic `{name}`")]
    UnknownTopic {
        /// The key.
        name: String,
    },
}

/// Datagram counts, one per outcome; rejected datagrams per reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DatagramCounters {
    /// Accepted and applied.
    pub applied: u64,
    /// Known but unused messages.
    pub ignored: u64,
    /// [`DatagramError::Malformed`].
    pub malformed: u64,
    /// [`DatagramError::Truncated`].
    pub truncated: u64,
    /// [`DatagramError::MissingField`].
    pub missing_field: u64,
    /// [`DatagramError::WrongJointCount`].
    pub wrong_joint_count: u64,
    /// [`DatagramError::NonFinite`].
    pub non_finite: u64,
    /// [`DatagramError::OutOfOrder`].
    pub out_of_order: u64,
    /// [`DatagramError::Invalid`].
    pub invalid: u64,
    /// [`DatagramError::UnknownTopic`].
    pub unknown_topic: u64,
}

impl DatagramCounters {
    /// All rejected datagrams.
    pub fn rejected(&self) -> u64 {
        self.malformed
            + self.truncated
            + self.missing_field
            + self.wrong_joint_count
            + self.non_finite
            + self.out_of_order
            + self.invalid
            + self.unknown_topic
    }

    /// Every datagram seen.
    pub fn total(&self) -> u64 {
        self.applied + self.ignored + self.rejected()
    }

    fn count(&mut self, err: &DatagramError) {
        let slot = match err {
            DatagramError::Malformed { .. } => &mut self.malformed,
            DatagramError::Truncated => &mut self.truncated,
            DatagramError::MissingField { .. } => &mut self.missing_field,
            DatagramError::WrongJointCount { .. } => &mut self.wrong_joint_count,
            DatagramError::NonFinite { .. } => &mut self.non_finite,
            DatagramError::OutOfOrder { .. } => &mut self.out_of_order,
            DatagramError::Invalid { .. } => &mut self.invalid,
            DatagramError::UnknownTopic { .. } => &mut self.unknown_topic,
        };
        *slot += 1;
    }
}

/// What an accepted datagram did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Applied {
    /// Updated this stream.
    Updated(Topic),
    /// A known message we do not use.
    Ignored,
}

/// The last good joint state of one stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointSample<const N: usize> {
    /// Positions (rad, insertion m).
    pub position: [f64; N],
    /// Efforts (N·m, insertion N), when the stream carried them.
    pub effort: Option<[f64; N]>,
    /// The robot's timestamp (s, robot clock).
    pub timestamp_s: f64,
    /// When we received it (monotonic ns, as passed to [`StreamerState::apply`]).
    pub recv_ns: u64,
}

/// The last good pose of one stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSample {
    /// Tip position (m, base frame).
    pub pos_m: [f64; 3],
    /// Tip rotation, row-major.
    pub rotation: [f64; 9],
    /// The robot's timestamp (s).
    pub timestamp_s: f64,
    /// When we received it (monotonic ns).
    pub recv_ns: u64,
}

/// The last good `measured_cs`: pose plus, when valid, the base-aligned wrench.
///
/// Field layout assumed from cisst `prmStateCartesian`: `Position` (as in `measured_cp`),
/// `Force` (6: force then torque), `ForceIsValid`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CartesianStateSample {
    /// The pose part.
    pub pose: PoseSample,
    /// Force along base axes (N), when the robot sent a valid one.
    pub force_n: Option<[f64; 3]>,
    /// Torque along base axes (N·m), with `force_n`.
    pub torque_nm: Option<[f64; 3]>,
}

/// Accumulates streamer datagrams into the latest state of every stream.
#[derive(Debug, Clone)]
pub struct StreamerState {
    stale_after_ns: u64,
    /// Last good `measured_js`.
    pub measured_js: Option<JointSample<6>>,
    /// Last good `setpoint_js`.
    pub setpoint_js: Option<JointSample<6>>,
    /// Last good `jaw/measured_js`.
    pub jaw_measured_js: Option<JointSample<1>>,
    /// Last good `jaw/setpoint_js`.
    pub jaw_setpoint_js: Option<JointSample<1>>,
    /// Last good `measured_cp`.
    pub measured_cp: Option<PoseSample>,
    /// Last good `setpoint_cp`.
    pub setpoint_cp: Option<PoseSample>,
    /// Last good `measured_cs`.
    pub measured_cs: Option<CartesianStateSample>,
    measured_js_count: u64,
    counters: DatagramCounters,
}

impl StreamerState {
    /// An empty state; a stream is stale when its last good datagram is older than
    /// `stale_after_ns` (or it never arrived).
    pub fn new(stale_after_ns: u64) -> Self {
        StreamerState {
            stale_after_ns,
            measured_js: None,
            setpoint_js: None,
            jaw_measured_js: None,
            jaw_setpoint_js: None,
            measured_cp: None,
            setpoint_cp: None,
            measured_cs: None,
            measured_js_count: 0,
            counters: DatagramCounters::default(),
        }
    }

    /// Counts per outcome so far.
    pub fn counters(&self) -> &DatagramCounters {
        &self.counters
    }

    /// Parses one datagram received at `recv_ns` and, if it is good, updates its stream.
    /// Every outcome is counted.
    pub fn apply(&mut self, datagram: &[u8], recv_ns: u64) -> Result<Applied, DatagramError> {
        let result = self.parse_and_store(datagram, recv_ns);
        match &result {
            Ok(Applied::Updated(_)) => self.counters.applied += 1,
            Ok(Applied::Ignored) => self.counters.ignored += 1,
            Err(e) => self.counters.count(e),
        }
        result
    }

    /// When `topic` last delivered a good datagram (monotonic ns).
    pub fn last_recv_ns(&self, topic: Topic) -> Option<u64> {
        match topic {
            Topic::MeasuredJs => self.measured_js.map(|s| s.recv_ns),
            Topic::SetpointJs => self.setpoint_js.map(|s| s.recv_ns),
            Topic::JawMeasuredJs => self.jaw_measured_js.map(|s| s.recv_ns),
            Topic::JawSetpointJs => self.jaw_setpoint_js.map(|s| s.recv_ns),
            Topic::MeasuredCp => self.measured_cp.map(|s| s.recv_ns),
            Topic::SetpointCp => self.setpoint_cp.map(|s| s.recv_ns),
            Topic::MeasuredCs => self.measured_cs.map(|s| s.pose.recv_ns),
        }
    }

    fn last_timestamp_s(&self, topic: Topic) -> Option<f64> {
        match topic {
            Topic::MeasuredJs => self.measured_js.map(|s| s.timestamp_s),
            Topic::SetpointJs => self.setpoint_js.map(|s| s.timestamp_s),
            Topic::JawMeasuredJs => self.jaw_measured_js.map(|s| s.timestamp_s),
            Topic::JawSetpointJs => self.jaw_setpoint_js.map(|s| s.timestamp_s),
            Topic::MeasuredCp => self.measured_cp.map(|s| s.timestamp_s),
            Topic::SetpointCp => self.setpoint_cp.map(|s| s.timestamp_s),
            Topic::MeasuredCs => self.measured_cs.map(|s| s.pose.timestamp_s),
        }
    }

    /// True when `topic` never arrived or its last good datagram is older than the bound.
    pub fn is_stale(&self, topic: Topic, now_ns: u64) -> bool {
        self.last_recv_ns(topic).is_none_or(|t| now_ns.saturating_sub(t) > self.stale_after_ns)
    }

    fn parse_and_store(&mut self, datagram: &[u8], recv_ns: u64) -> Result<Applied, DatagramError> {
        let value: Value = serde_json::from_slice(datagram).map_err(|e| {
            if e.is_eof() { DatagramError::Truncated } else { DatagramError::Malformed { reason: e.to_string() } }
        })?;
        let Value::Object(outer) = value else {
            return Err(malformed("not a JSON object"));
        };
        if outer.len() != 1 {
            return Err(malformed("expected exactly one topic key"));
        }
        let Some((key, body)) = outer.iter().next() else {
            return Err(malformed("expected exactly one topic key"));
        };
        let Some(topic) = Topic::from_key(key) else {
            if IGNORED_KEYS.contains(&key.as_str()) {
                return Ok(Applied::Ignored);
            }
            return Err(DatagramError::UnknownTopic { name: key.clone() });
        };
        let name = topic.name();
        let Value::Object(body) = body else {
            return Err(malformed(&format!("{name}: body is not an object")));
        };
        if body.get("Valid").and_then(Value::as_bool) == Some(false) {
            return Err(DatagramError::Invalid { topic: name });
        }
        let timestamp_s = match body.get("Timestamp") {
            Some(Value::Number(n)) => n
                .as_f64()
                .filter(|t| t.is_finite())
                .ok_or_else(|| DatagramError::NonFinite { field: format!("{name}.Timestamp") })?,
            Some(Value::Null) => {
                return Err(DatagramError::NonFinite { field: format!("{name}.Timestamp") });
            }
            _ => {
                return Err(DatagramError::MissingField { topic: name, field: "Timestamp" });
            }
        };

        // Order first (reads the state only), then parse; each arm stores only a fully valid sample.
        if let Some(previous_s) = self.last_timestamp_s(topic)
            && timestamp_s <= previous_s
        {
            return Err(DatagramError::OutOfOrder { topic: name, timestamp_s, previous_s });
        }
        match topic {
            Topic::MeasuredJs => {
                self.measured_js = Some(joint_sample(body, name, timestamp_s, recv_ns)?);
                self.measured_js_count += 1;
            }
            Topic::SetpointJs => {
                self.setpoint_js = Some(joint_sample(body, name, timestamp_s, recv_ns)?);
            }
            Topic::JawMeasuredJs => {
                self.jaw_measured_js = Some(joint_sample(body, name, timestamp_s, recv_ns)?);
            }
            Topic::JawSetpointJs => {
                self.jaw_setpoint_js = Some(joint_sample(body, name, timestamp_s, recv_ns)?);
            }
            Topic::MeasuredCp => {
                self.measured_cp = Some(pose_sample(body, name, timestamp_s, recv_ns)?);
            }
            Topic::SetpointCp => {
                self.setpoint_cp = Some(pose_sample(body, name, timestamp_s, recv_ns)?);
            }
            Topic::MeasuredCs => {
                let pose = pose_sample(body, name, timestamp_s, recv_ns)?;
                let force_valid = body.get("ForceIsValid").and_then(Value::as_bool) != Some(false);
                let wrench = match body.get("Force") {
                    Some(v) if force_valid => Some(finite_array::<6>(v, name, "Force")?),
                    _ => None,
                };
                self.measured_cs = Some(CartesianStateSample {
                    pose,
                    force_n: wrench.map(|w| [w[0], w[1], w[2]]),
                    torque_nm: wrench.map(|w| [w[3], w[4], w[5]]),
                });
            }
        }
        Ok(Applied::Updated(topic))
    }

    /// Fills `out` from the fresh streams at `now_ns`, computing tip pose, p_des and F_PSM with
    /// `psm` ([`Psm::fill_state`]), so live data is processed exactly like the twin's.
    ///
    /// - measured: `measured_js` (+ jaw); `STALE` is set when it is stale (values are the last
    ///   good ones, as the contract says); `seq` counts accepted `measured_js` datagrams and
    ///   `sample_ns` is its receive time.
    /// - desired: FK of a fresh `setpoint_js`, else a fresh `setpoint_cp`'s position.
    /// - F_PSM: from `measured_js` efforts, else a fresh `measured_cs` wrench.
    /// - a missing or stale jaw reads as 0 (the contract has no jaw validity bit).
    pub fn fill_kinematic_state(&self, psm: &Psm, now_ns: u64, out: &mut KinematicState) {
        let nan = [f64::NAN; PSM_JOINTS];
        let fresh_jaw = |topic: Topic, s: Option<JointSample<1>>| s.filter(|_| !self.is_stale(topic, now_ns));
        let jaw_measured = fresh_jaw(Topic::JawMeasuredJs, self.jaw_measured_js);
        let jaw_setpoint = fresh_jaw(Topic::JawSetpointJs, self.jaw_setpoint_js);

        let (mut q, mut effort) = (nan, nan);
        if let Some(m) = &self.measured_js {
            q = with_jaw(&m.position, jaw_measured.map_or(0.0, |j| j.position[0]));
            if let Some(e) = &m.effort {
                let jaw_effort = jaw_measured.and_then(|j| j.effort).map_or(0.0, |e| e[0]);
                effort = with_jaw(e, jaw_effort);
            }
        }
        let q_des = match &self.setpoint_js {
            Some(s) if !self.is_stale(Topic::SetpointJs, now_ns) => {
                with_jaw(&s.position, jaw_setpoint.map_or(0.0, |j| j.position[0]))
            }
            _ => nan,
        };
        psm.fill_state(&q, &q_des, &effort, out);

        if !out.has(kinematic_flags::SETPOINT_VALID)
            && let Some(cp) = self.setpoint_cp.filter(|_| !self.is_stale(Topic::SetpointCp, now_ns))
        {
            out.desired_pos_m = cp.pos_m;
            out.flags |= kinematic_flags::SETPOINT_VALID;
        }
        if !out.has(kinematic_flags::EFFORT_VALID)
            && let Some(cs) = self.measured_cs.filter(|_| !self.is_stale(Topic::MeasuredCs, now_ns))
            && let (Some(f), Some(m)) = (cs.force_n, cs.torque_nm)
        {
            out.f_psm_n = f;
            out.torque_psm_nm = m;
            out.flags |= kinematic_flags::EFFORT_VALID;
        }
        if self.is_stale(Topic::MeasuredJs, now_ns) {
            out.flags |= kinematic_flags::STALE;
        } else {
            out.flags &= !kinematic_flags::STALE;
        }
        out.seq = self.measured_js_count;
        out.sample_ns = self.measured_js.map_or(0, |m| m.recv_ns);
    }
}

fn with_jaw(chain: &[f64; 6], jaw: f64) -> [f64; PSM_JOINTS] {
    [chain[0], chain[1], chain[2], chain[3], chain[4], chain[5], jaw]
}

fn malformed(reason: &str) -> DatagramError {
    DatagramError::Malformed { reason: reason.to_owned() }
}

/// Exactly `N` finite numbers from a JSON array.
fn finite_array<const N: usize>(
    value: &Value,
    topic: &'static str,
    field: &'static str,
) -> Result<[f64; N], DatagramError> {
    let Value::Array(items) = value else {
        return Err(DatagramError::MissingField { topic, field });
    };
    if items.len() != N {
        return Err(DatagramError::WrongJointCount {
            field: format!("{topic}.{field}"),
            expected: N,
            got: items.len(),
        });
    }
    let mut out = [0.0; N];
    for (slot, item) in out.iter_mut().zip(items) {
        *slot = match item {
            Value::Number(n) => n.as_f64().filter(|v| v.is_finite()),
            _ => None,
        }
        .ok_or_else(|| DatagramError::NonFinite { field: format!("{topic}.{field}") })?;
    }
    Ok(out)
}

fn joint_sample<const N: usize>(
    body: &Map<String, Value>,
    topic: &'static str,
    timestamp_s: f64,
    recv_ns: u64,
) -> Result<JointSample<N>, DatagramError> {
    let position = body.get("Position").ok_or(DatagramError::MissingField { topic, field: "Position" })?;
    let position = finite_array::<N>(position, topic, "Position")?;
    // Setpoints in position mode often stream an empty Effort: treat it as absent.
    let effort = match body.get("Effort") {
        None | Some(Value::Null) => None,
        Some(Value::Array(a)) if a.is_empty() => None,
        Some(v) => Some(finite_array::<N>(v, topic, "Effort")?),
    };
    Ok(JointSample { position, effort, timestamp_s, recv_ns })
}

fn pose_sample(
    body: &Map<String, Value>,
    topic: &'static str,
    timestamp_s: f64,
    recv_ns: u64,
) -> Result<PoseSample, DatagramError> {
    let Some(Value::Object(pose)) = body.get("Position") else {
        return Err(DatagramError::MissingField { topic, field: "Position" });
    };
    let translation =
        pose.get("Translation").ok_or(DatagramError::MissingField { topic, field: "Position.Translation" })?;
    let pos_m = finite_array::<3>(translation, topic, "Position.Translation")?;
    let Some(Value::Array(rows)) = pose.get("Rotation") else {
        return Err(DatagramError::MissingField { topic, field: "Position.Rotation" });
    };
    if rows.len() != 3 {
        return Err(DatagramError::WrongJointCount {
            field: format!("{topic}.Position.Rotation"),
            expected: 3,
            got: rows.len(),
        });
    }
    let mut rotation = [0.0; 9];
    for (r, row) in rows.iter().enumerate() {
        let row = finite_array::<3>(row, topic, "Position.Rotation")?;
        rotation[r * 3..r * 3 + 3].copy_from_slice(&row);
    }
    Ok(PoseSample { pos_m, rotation, timestamp_s, recv_ns })
}

/// Why the UDP source could not start.
#[derive(Debug, thiserror::Error)]
pub enum UdpSourceError {
    /// The bind address does not parse.
    #[error("UDP bind address `{addr}` is not host:port: {source}")]
    BadAddress {
        /// The configured address.
        addr: String,
        /// The parse error.
        source: std::net::AddrParseError,
    },
    /// Binding or configuring the socket failed.
    #[error("cannot bind UDP socket on {addr}: {source}")]
    Bind {
        /// The configured address.
        addr: SocketAddr,
        /// The OS error.
        source: io::Error,
    },
}

/// What one [`UdpStateSource::poll`] drained.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PollReport {
    /// Datagrams read.
    pub received: usize,
    /// Datagrams rejected.
    pub rejected: usize,
    /// The last rejection, for logging.
    pub last_error: Option<DatagramError>,
    /// Socket errors other than "would block" (counted, not fatal).
    pub io_errors: usize,
}

/// Largest datagram we read; the streamer's are around 1 KiB.
const RECV_BUFFER_BYTES: usize = 64 * 1024;
/// Upper bound on datagrams drained per poll, so a flood cannot stall a tick.
const MAX_DATAGRAMS_PER_POLL: usize = 4096;

/// A non-blocking UDP socket feeding a [`StreamerState`].
#[derive(Debug)]
pub struct UdpStateSource {
    socket: UdpSocket,
    state: StreamerState,
    buffer: Box<[u8]>,
}

impl UdpStateSource {
    /// Binds `bind_addr` (e.g. `"127.0.0.1:48051"`, port 0 for an ephemeral port) non-blocking.
    pub fn bind(bind_addr: &str, stale_after_ns: u64) -> Result<Self, UdpSourceError> {
        let addr: SocketAddr =
            bind_addr.parse().map_err(|source| UdpSourceError::BadAddress { addr: bind_addr.to_owned(), source })?;
        let socket = UdpSocket::bind(addr)
            .and_then(|s| s.set_nonblocking(true).map(|()| s))
            .map_err(|source| UdpSourceError::Bind { addr, source })?;
        Ok(UdpStateSource {
            socket,
            state: StreamerState::new(stale_after_ns),
            buffer: vec![0; RECV_BUFFER_BYTES].into_boxed_slice(),
        })
    }

    /// The bound address (useful with port 0).
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    /// Drains every pending datagram (up to a bound) without blocking; all of them are stamped
    /// `now_ns` (the tick time: they arrived since the previous poll).
    pub fn poll(&mut self, now_ns: u64) -> PollReport {
        let mut report = PollReport::default();
        while report.received < MAX_DATAGRAMS_PER_POLL {
            match self.socket.recv(&mut self.buffer) {
                Ok(len) => {
                    report.received += 1;
                    if let Err(e) = self.state.apply(&self.buffer[..len], now_ns) {
                        report.rejected += 1;
                        report.last_error = Some(e);
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(_) => {
                    // e.g. ECONNREFUSED from an earlier send; nothing to read now.
                    report.io_errors += 1;
                    break;
                }
            }
        }
        report
    }

    /// The accumulated state.
    pub fn state(&self) -> &StreamerState {
        &self.state
    }

    /// [`StreamerState::fill_kinematic_state`] of the accumulated state.
    pub fn fill_kinematic_state(&self, psm: &Psm, now_ns: u64, out: &mut KinematicState) {
        self.state.fill_kinematic_state(psm, now_ns, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::psm::{Arm, Tool, WrenchFrame};
    use nalgebra::Vector3;
    use std::time::{Duration, Instant};

    const MS: u64 = 1_000_000;

    fn js(topic: &str, position: &[f64], effort: &[f64], t: f64) -> String {
        format!(
            r#"{{"{topic}":{{"AutomaticTimestamp":false,"Effort":{effort:?},"Name":["outer_yaw","outer_pitch","outer_insertion","outer_roll","outer_wrist_pitch","outer_wrist_yaw"],"Position":{position:?},"Timestamp":{t},"Valid":true,"Velocity":[0,0,0,0,0,0]}}}}"#
        )
    }

    fn cp(topic: &str, pos: [f64; 3], t: f64) -> String {
        format!(
            r#"{{"{topic}":{{"AutomaticTimestamp":false,"MovingFrame":"PSM1","Position":{{"Rotation":[[1,0,0],[0,1,0],[0,0,1]],"Translation":{pos:?}}},"ReferenceFrame":"PSM1_base","Timestamp":{t},"Valid":true}}}}"#
        )
    }

    #[test]
    fn each_bad_datagram_gets_its_own_error_and_counter() {
        let mut s = StreamerState::new(50 * MS);
        let q = [0.1, 0.0, 0.12, 0.0, 0.0, 0.0];
        assert_eq!(
            s.apply(js("measured_js", &q, &[0.0; 6], 1.0).as_bytes(), 1),
            Ok(Applied::Updated(Topic::MeasuredJs))
        );
        type Case = (String, fn(&DatagramError) -> bool);
        let cases: Vec<Case> = vec![
            ("{\"measured_js\":{\"Position\":[1,2".into(), |e| *e == DatagramError::Truncated),
            ("not json".into(), |e| matches!(e, DatagramError::Malformed { .. })),
            ("[1,2]".into(), |e| matches!(e, DatagramError::Malformed { .. })),
            (js("measured_js", &[0.0; 5], &[0.0; 6], 2.0), |e| {
                *e == DatagramError::WrongJointCount { field: "measured_js.Position".into(), expected: 6, got: 5 }
            }),
            (js("measured_js", &q, &[0.0; 6], 2.0).replace("\"Effort\":[0.0,", "\"Effort\":[null,"), |e| {
                *e == DatagramError::NonFinite { field: "measured_js.Effort".into() }
            }),
            (js("measured_js", &q, &[0.0; 6], 1.0), |e| {
                matches!(e, DatagramError::OutOfOrder { topic: "measured_js", .. })
            }),
            (js("measured_js", &q, &[0.0; 6], 0.5), |e| {
                matches!(e, DatagramError::OutOfOrder { topic: "measured_js", .. })
            }),
            (js("measured_js", &q, &[0.0; 6], 3.0).replace("\"Valid\":true", "\"Valid\":false"), |e| {
                *e == DatagramError::Invalid { topic: "measured_js" }
            }),
            (js("measured_jp", &q, &[0.0; 6], 3.0), |e| {
                *e == DatagramError::UnknownTopic { name: "measured_jp".into() }
            }),
            (js("measured_js", &q, &[0.0; 6], 3.0).replace("\"Timestamp\":3,", ""), |e| {
                *e == DatagramError::MissingField { topic: "measured_js", field: "Timestamp" }
            }),
        ];
        for (datagram, expected) in &cases {
            let err = s.apply(datagram.as_bytes(), 2).expect_err(datagram);
            assert!(expected(&err), "{datagram} gave {err:?}");
        }
        // None of them changed the last good state.
        assert_eq!(s.measured_js.map(|m| (m.timestamp_s, m.recv_ns)), Some((1.0, 1)));
        let c = s.counters();
        assert_eq!((c.applied, c.truncated, c.malformed, c.wrong_joint_count), (1, 1, 2, 1));
        assert_eq!((c.non_finite, c.out_of_order, c.invalid, c.unknown_topic), (1, 2, 1, 1));
        assert_eq!(c.missing_field, 1);
        assert_eq!(c.total(), 1 + cases.len() as u64);
        assert_eq!(s.apply(br#"{"operating_state":{"State":"ENABLED"}}"#, 3), Ok(Applied::Ignored));
    }

    #[test]
    fn legacy_names_poses_and_staleness() {
        let mut s = StreamerState::new(10 * MS);
        assert!(s.is_stale(Topic::MeasuredJs, 0));
        s.apply(js("state_joint_current", &[0.0; 6], &[], 5.0).as_bytes(), 100 * MS).unwrap();
        s.apply(cp("position_cartesian_desired", [0.01, 0.02, -0.1], 5.0).as_bytes(), 100 * MS).unwrap();
        assert_eq!(s.measured_js.and_then(|m| m.effort), None);
        assert_eq!(s.setpoint_cp.map(|p| p.pos_m), Some([0.01, 0.02, -0.1]));
        assert!(!s.is_stale(Topic::MeasuredJs, 110 * MS));
        assert!(s.is_stale(Topic::MeasuredJs, 111 * MS));

        // No setpoint_js: p_des falls back to setpoint_cp; no efforts: no F_PSM.
        let psm = Psm::new(Arm::Psm, Tool::LargeNeedleDriver);
        let mut out = KinematicState::default();
        s.fill_kinematic_state(&psm, 105 * MS, &mut out);
        assert!(out.has(kinematic_flags::MEASURED_VALID | kinematic_flags::SETPOINT_VALID));
        assert!(!out.has(kinematic_flags::EFFORT_VALID) && !out.has(kinematic_flags::STALE));
        assert_eq!(out.desired_pos_m, [0.01, 0.02, -0.1]);
        s.fill_kinematic_state(&psm, 200 * MS, &mut out);
        assert!(out.has(kinematic_flags::STALE) && !out.has(kinematic_flags::SETPOINT_VALID));
    }

    #[test]
    fn loopback_datagrams_become_a_kinematic_state() {
        let mut source = UdpStateSource::bind("127.0.0.1:0", 100 * MS).expect("bind loopback");
        let target = source.local_addr().expect("local addr");
        let sender = UdpSocket::bind("127.0.0.1:0").expect("bind sender");
        let psm = Psm::new(Arm::Psm, Tool::LargeNeedleDriver);

        let q = [0.1, -0.2, 0.12, 0.3, 0.2, -0.1];
        let q_des = [0.1, -0.2, 0.125, 0.3, 0.2, -0.1];
        let f_body = Vector3::new(0.3, -0.4, 1.5);
        let effort = psm.efforts_from_wrench(&q, &f_body, &Vector3::zeros());
        let datagrams = [
            js("measured_js", &q, &[0.0; 6], 10.00),
            js("measured_js", &q, &effort, 10.01),
            js("setpoint_js", &q_des, &[], 10.01),
            js("jaw/measured_js", &[0.4], &[0.02], 10.01),
            "{\"measured_js\":{\"Position\":[0.1,".to_owned(),
            js("measured_js", &q, &effort, 10.00),
            js("measured_js", &[0.0; 7], &effort, 10.02),
            cp("measured_cp", [0.0, 0.0, -0.1], 10.01),
        ];
        for d in &datagrams {
            sender.send_to(d.as_bytes(), target).expect("send");
        }

        // Poll until every datagram has been seen; the deadline only turns a hang into a failure.
        let deadline = Instant::now() + Duration::from_secs(10);
        let mut now_ns = 1_000 * MS;
        while source.state().counters().total() < datagrams.len() as u64 {
            assert!(Instant::now() < deadline, "saw {:?}", source.state().counters());
            source.poll(now_ns);
            now_ns += MS;
            std::thread::yield_now();
        }
        let c = *source.state().counters();
        assert_eq!((c.applied, c.truncated, c.out_of_order, c.wrong_joint_count), (5, 1, 1, 1));

        let mut out = KinematicState::default();
        source.fill_kinematic_state(&psm, now_ns, &mut out);
        use kinematic_flags::*;
        assert!(out.has(MEASURED_VALID | SETPOINT_VALID | EFFORT_VALID), "flags {:#b}", out.flags);
        assert!(!out.has(STALE) && !out.has(WRENCH_DAMPED));
        assert_eq!(out.seq, 2);
        assert_eq!(out.joint_pos[..6], q);
        assert_eq!(out.joint_pos[6], 0.4);
        assert_eq!(out.joint_effort[6], 0.02);
        let tip = psm.forward(&q);
        assert_eq!(out.tip_pos_m, <[f64; 3]>::from(tip.translation.vector));
        assert_eq!(out.desired_pos_m, <[f64; 3]>::from(psm.forward(&q_des).translation.vector));
        let expected_f = psm.wrench_from_efforts(&q, &effort, WrenchFrame::Base).force_n;
        assert!((Vector3::from(out.f_psm_n) - expected_f).norm() < 1e-12);
        assert!((expected_f - tip.rotation * f_body).norm() < 1e-6);

        // Nothing new arrives: the measured stream goes stale, last good values are kept.
        source.poll(now_ns + 200 * MS);
        source.fill_kinematic_state(&psm, now_ns + 200 * MS, &mut out);
        assert!(out.has(STALE | MEASURED_VALID));
        assert_eq!(out.joint_pos[..6], q);
    }
}
