//! Live dVRK state over UDP from sawSocketStreamer (jhu-saw/sawSocketStreamer,
//! `components/code/mtsSocketStreamer.cpp`).
//!
//! Two layers: [`StreamerState`] is a pure datagram parser and accumulator (bytes in, time passed
//! in, no I/O), and [`UdpStateSource`] is a thin non-blocking socket around it that the kinematics
//! service polls once per 1 kHz tick.
//!
//! What the streamer sends (jsoncpp `FastWriter`: no spaces, keys sorted, `%.17g` numbers, `null`
//! for an empty vector, a trailing newline):
//! - 1.2.0: each period, one datagram per configured read command, `{"<command>":{...}}`, plus
//!   one per event (`{"operating_state":{...}}`, or `{"<void event>":""}`);
//! - 1.0.0 and 1.1.0: each period ONE datagram holding every read command that succeeded as a key,
//!   `{"GetStateJaw":{...},"GetStateJoint":{...}}` (`null` when none did).
//!
//! Both are read: every key of a datagram is one message, parsed, counted and applied on its own,
//! so one bad key does not discard its neighbours. Command names are CRTK (dVRK ≥ 2.0) or cisst
//! (dVRK 1.x); see [`Topic`]. A rejected message never changes the state: the last good value of
//! every stream is kept. F_PSM is computed locally from `measured_js` efforts
//! ([`Psm::fill_state`]): the streamer cannot serialise Cartesian wrenches.
//!
//! Timestamps are the robot's. Each stream keeps its own timeline; a message that goes back in
//! time, or jumps ahead of the time that passed here, is rejected — unless it is the
//! [`RESYNC_AFTER`]th consecutive such message agreeing with the ones before it: then the stream
//! is resynchronised to their timeline (a restarted streamer, or one absurd stamp accepted first).

use super::upsample::{self, PeriodEstimator, StaleRule, TimedJoints};
use super::{MAX_PLAUSIBLE_EFFORT, MAX_PLAUSIBLE_POS_M, first_implausible, plausible_joint_range, short};
use crate::contract::{KinematicState, PSM_JOINTS, kinematic_flags};
use crate::kinematics::psm::Psm;
use serde_json::{Map, Value};
use std::io;
use std::net::{SocketAddr, UdpSocket};

/// A state stream the streamer can send.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Topic {
    /// The 6 chain joints, measured.
    MeasuredJs,
    /// The 6 chain joints, controller setpoint.
    SetpointJs,
    /// The jaw, measured.
    JawMeasuredJs,
    /// The jaw, setpoint.
    JawSetpointJs,
    /// Measured tip pose.
    MeasuredCp,
    /// Setpoint tip pose.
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

    /// The CRTK name: the dVRK 2.x read command (sawIntuitiveResearchKit 2.1.0
    /// `mtsIntuitiveResearchKitArm.cpp` / `…PSM.cpp`, `AddCommandReadState(…, "measured_js")`).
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

    /// The dVRK 1.x cisst read command, as a 1.x streamer config names it
    /// (sawIntuitiveResearchKit 1.7.1 `components/code/mtsIntuitiveResearchKitArm.cpp`:
    /// `AddCommandReadState(StateTable, JointsKinematics, "GetStateJoint")`,
    /// `…JointsDesiredKinematics, "GetStateJointDesired"`, `…CartesianGetParam,
    /// "GetPositionCartesian"`, `…CartesianGetDesiredParam, "GetPositionCartesianDesired"`;
    /// `mtsIntuitiveResearchKitPSM.cpp`: `"GetStateJaw"`, `"GetStateJawDesired"`).
    pub fn cisst_name(self) -> Option<&'static str> {
        match self {
            Topic::MeasuredJs => Some("GetStateJoint"),
            Topic::SetpointJs => Some("GetStateJointDesired"),
            Topic::JawMeasuredJs => Some("GetStateJaw"),
            Topic::JawSetpointJs => Some("GetStateJawDesired"),
            Topic::MeasuredCp => Some("GetPositionCartesian"),
            Topic::SetpointCp => Some("GetPositionCartesianDesired"),
            Topic::MeasuredCs => None,
        }
    }

    /// The dVRK 1.7 ROS topic name (`/dvrk/PSM1/state_joint_current`), which bridges re-emitting
    /// recorded 1.7 data use as keys.
    pub fn ros_1_7_name(self) -> Option<&'static str> {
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

    /// The topic a message key names, in any of the three spellings.
    pub fn from_key(key: &str) -> Option<Topic> {
        Topic::ALL.into_iter().find(|t| t.name() == key || t.cisst_name() == Some(key) || t.ros_1_7_name() == Some(key))
    }
}

/// Streamer messages that are legitimate but carry nothing we use: other read commands of the
/// same arm (twists, the always-empty wrenches, Jacobians, frames, statistics) and its events,
/// in dVRK 2.x (CRTK) and 1.x (cisst) spelling, from the same upstream files as [`Topic`].
/// Accepted and counted as ignored, not as errors.
pub const IGNORED_KEYS: &[&str] = &[
    // dVRK 2.x reads.
    "configuration_js",
    "local/measured_cp",
    "local/setpoint_cp",
    "base_frame",
    "measured_cv",
    "setpoint_cv",
    "body/measured_cf",
    "spatial/measured_cf",
    "body/jacobian",
    "spatial/jacobian",
    "period_statistics",
    // dVRK 2.x events.
    "operating_state",
    "current_state",
    "desired_state",
    "goal_reached",
    "trajectory_j/ratio",
    "trajectory_j/ratio_v",
    "trajectory_j/ratio_a",
    "error",
    "warning",
    "status",
    // dVRK 1.x reads.
    "GetPositionCartesianLocal",
    "GetPositionCartesianLocalDesired",
    "GetBaseFrame",
    "GetVelocityCartesian",
    "GetWrenchBody",
    "GetJacobianBody",
    "GetJacobianSpatial",
    "GetCurrentState",
    "GetDesiredState",
    "GetPeriodStatistics",
    // dVRK 1.x events.
    "CurrentState",
    "DesiredState",
    "GoalReached",
    "JointVelocityRatio",
    "JointAccelerationRatio",
    "Error",
    "Warning",
    "Status",
    // dVRK 1.7 ROS names of the same.
    "twist_body_current",
    "wrench_body_current",
    "jacobian_body",
    "jacobian_spatial",
];

/// Consecutive messages at odds with a stream's timeline but consistent with one another: the
/// first `RESYNC_AFTER - 1` are rejected, the last is accepted and the stream adopts their
/// timeline (counted, logged).
pub const RESYNC_AFTER: u32 = 3;

/// A timestamp may run ahead of the time that passed here by at most this much: datagrams
/// delayed in the kernel or behind a stalled process arrive bunched, never early by seconds.
pub const MAX_TIMESTAMP_LEAD_S: f64 = 1.0;

/// Why a datagram, or one message of it, was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DatagramError {
    /// Not JSON, or not shaped like a streamer datagram.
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
    /// A fixed-size vector has the wrong length.
    #[error("{field}: expected {expected} values, got {got}")]
    WrongJointCount {
        /// `topic.Field`.
        field: String,
        /// Values required.
        expected: usize,
        /// Values received.
        got: usize,
    },
    /// A value is NaN, infinite, or `null` (how jsoncpp writes NaN).
    #[error("{field}: value is not a finite number")]
    NonFinite {
        /// `topic.Field`.
        field: String,
    },
    /// The timestamp does not increase: duplicated or reordered datagram, or a restarted streamer
    /// (until [`RESYNC_AFTER`] agreeing messages resynchronise the stream).
    #[error("{topic}: timestamp {timestamp_s} s is not after the previous {previous_s} s")]
    OutOfOrder {
        /// The topic.
        topic: &'static str,
        /// The rejected timestamp.
        timestamp_s: f64,
        /// The last accepted timestamp.
        previous_s: f64,
    },
    /// The timestamp runs further ahead of the last accepted one than the time that passed here
    /// allows ([`MAX_TIMESTAMP_LEAD_S`]).
    #[error(
        "{topic}: timestamp {timestamp_s} s jumps {ahead_s} s past the previous {previous_s} s, but only {elapsed_s} s passed"
    )]
    TimestampJump {
        /// The topic.
        topic: &'static str,
        /// The rejected timestamp.
        timestamp_s: f64,
        /// The last accepted timestamp.
        previous_s: f64,
        /// `timestamp_s - previous_s`.
        ahead_s: f64,
        /// Receive-time difference.
        elapsed_s: f64,
    },
    /// The robot marked the value invalid (`"Valid":false`).
    #[error("{topic}: the robot marked the value invalid")]
    Invalid {
        /// The topic.
        topic: &'static str,
    },
    /// A value no arm produces: a joint far outside the configured arm's limits
    /// ([`super::JOINT_LIMIT_MARGIN`]), an effort or force above [`MAX_PLAUSIBLE_EFFORT`], a position
    /// above [`MAX_PLAUSIBLE_POS_M`].
    #[error("{field}: {} is outside the plausible {} … {}", short(*value), short(*lo), short(*hi))]
    OutOfRange {
        /// `topic.Field[index]`.
        field: String,
        /// The value received.
        value: f64,
        /// Lowest plausible value.
        lo: f64,
        /// Highest plausible value.
        hi: f64,
    },
    /// A datagram from another sender while the stream from the first is live: two streamers
    /// (e.g. PSM1 and PSM2) sending to one port would otherwise be blended into one arm.
    #[error("datagram from {from} while the stream from {locked} is live (one streamer per port)")]
    OtherSender {
        /// Where it came from.
        from: SocketAddr,
        /// The sender whose stream is being read.
        locked: SocketAddr,
    },
    /// A key we do not know.
    #[error("unknown topic `{name}`")]
    UnknownTopic {
        /// The key.
        name: String,
    },
}

/// Reasons a message is rejected, in report order: `(counter suffix, count)`.
pub type ReasonCounts = [(&'static str, u64); REASON_COUNT];

/// Number of rejection reasons ([`DatagramCounters::reasons`]).
pub const REASON_COUNT: usize = 11;

/// Counts: datagrams, and messages (keys) per outcome; a datagram rejected as a whole (not JSON,
/// truncated, not an object) counts as one rejected message.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DatagramCounters {
    /// Datagrams seen.
    pub datagrams: u64,
    /// Messages accepted and applied.
    pub applied: u64,
    /// Known but unused messages (and empty 1.0/1.1 datagrams).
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
    /// [`DatagramError::TimestampJump`].
    pub timestamp_jump: u64,
    /// [`DatagramError::Invalid`].
    pub invalid: u64,
    /// [`DatagramError::UnknownTopic`].
    pub unknown_topic: u64,
    /// [`DatagramError::OutOfRange`].
    pub out_of_range: u64,
    /// [`DatagramError::OtherSender`].
    pub other_sender: u64,
    /// Streams resynchronised to a new timeline.
    pub resyncs: u64,
}

impl DatagramCounters {
    /// Rejections per reason.
    pub fn reasons(&self) -> ReasonCounts {
        [
            ("malformed", self.malformed),
            ("truncated", self.truncated),
            ("missing_field", self.missing_field),
            ("wrong_joint_count", self.wrong_joint_count),
            ("non_finite", self.non_finite),
            ("out_of_order", self.out_of_order),
            ("timestamp_jump", self.timestamp_jump),
            ("invalid", self.invalid),
            ("unknown_topic", self.unknown_topic),
            ("out_of_range", self.out_of_range),
            ("other_sender", self.other_sender),
        ]
    }

    /// All rejected messages.
    pub fn rejected(&self) -> u64 {
        self.reasons().iter().map(|(_, n)| n).sum()
    }

    /// Every message seen.
    pub fn messages(&self) -> u64 {
        self.applied + self.ignored + self.rejected()
    }

    /// One line for logs: totals, then each non-zero rejection reason.
    pub fn summary(&self) -> String {
        let reasons: Vec<String> =
            self.reasons().iter().filter(|(_, n)| *n > 0).map(|(r, n)| format!("{r}={n}")).collect();
        format!(
            "datagrams={} messages_applied={} messages_ignored={} rejected={} ({}) resyncs={}",
            self.datagrams,
            self.applied,
            self.ignored,
            self.rejected(),
            if reasons.is_empty() { "none".to_owned() } else { reasons.join(" ") },
            self.resyncs
        )
    }

    fn count(&mut self, err: &DatagramError) {
        let slot = match err {
            DatagramError::Malformed { .. } => &mut self.malformed,
            DatagramError::Truncated => &mut self.truncated,
            DatagramError::MissingField { .. } => &mut self.missing_field,
            DatagramError::WrongJointCount { .. } => &mut self.wrong_joint_count,
            DatagramError::NonFinite { .. } => &mut self.non_finite,
            DatagramError::OutOfOrder { .. } => &mut self.out_of_order,
            DatagramError::TimestampJump { .. } => &mut self.timestamp_jump,
            DatagramError::Invalid { .. } => &mut self.invalid,
            DatagramError::UnknownTopic { .. } => &mut self.unknown_topic,
            DatagramError::OutOfRange { .. } => &mut self.out_of_range,
            DatagramError::OtherSender { .. } => &mut self.other_sender,
        };
        *slot += 1;
    }
}

/// What one datagram did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Applied {
    /// Streams updated, as a bit set over [`Topic::index`].
    pub updated: u8,
    /// Messages ignored.
    pub ignored: u32,
    /// Messages rejected.
    pub rejected: u32,
    /// Streams resynchronised to a new timeline by this datagram (bits over [`Topic::index`]).
    pub resynced: u8,
    /// The first rejection, for logging.
    pub first_error: Option<DatagramError>,
}

impl Applied {
    /// Whether `topic` was updated.
    pub fn updated(&self, topic: Topic) -> bool {
        self.updated & (1 << topic.index()) != 0
    }

    /// `Err(first rejection)` if any message was rejected, else the outcome (for tests and
    /// callers that treat a datagram as one unit).
    pub fn into_result(self) -> Result<Applied, DatagramError> {
        match self.first_error.clone() {
            Some(e) => Err(e),
            None => Ok(self),
        }
    }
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

impl<const N: usize> JointSample<N> {
    fn timed(&self) -> TimedJoints<N> {
        TimedJoints { position: self.position, timestamp_s: self.timestamp_s, recv_ns: self.recv_ns }
    }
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

/// The newest and the one before of a joint stream: the pair the upsampler extrapolates along.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointTrack<const N: usize> {
    /// The newest good sample.
    pub newest: Option<JointSample<N>>,
    /// The good sample before it on the same timeline.
    pub previous: Option<JointSample<N>>,
}

impl<const N: usize> Default for JointTrack<N> {
    fn default() -> Self {
        JointTrack { newest: None, previous: None }
    }
}

impl<const N: usize> JointTrack<N> {
    fn push(&mut self, s: JointSample<N>, resynced: bool) {
        // Across a resync the two samples are on different clocks: no pair.
        self.previous = if resynced { None } else { self.newest };
        self.newest = Some(s);
    }

    /// Positions at `now_ns` ([`upsample::extrapolate`]) and whether they were extrapolated.
    fn at(&self, period_s: Option<f64>, now_ns: u64) -> Option<([f64; N], bool)> {
        let newest = self.newest?;
        let previous = self.previous.map(|p| p.timed());
        Some(upsample::extrapolate(previous.as_ref(), &newest.timed(), period_s, now_ns))
    }
}

/// A stream's clock: the last accepted stamp and a candidate new timeline.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Timeline {
    last: Option<Stamp>,
    /// The latest rejected stamp and how many agreeing rejections led to it.
    candidate: Option<(Stamp, u32)>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Stamp {
    t_s: f64,
    recv_ns: u64,
}

/// What the timeline says of a new stamp.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Verdict {
    /// In order.
    Accept,
    /// Rejected, but the `RESYNC_AFTER`th agreeing one: adopt its timeline.
    Resync,
    /// Rejected; becomes (or extends) the candidate.
    Reject { candidate: (Stamp, u32), jump: bool },
}

impl Timeline {
    /// `b` follows `a`: later, and not further ahead than the time that passed here allows.
    fn follows(a: Stamp, b: Stamp) -> bool {
        let elapsed_s = b.recv_ns.saturating_sub(a.recv_ns) as f64 / 1e9;
        b.t_s > a.t_s && b.t_s - a.t_s <= elapsed_s + MAX_TIMESTAMP_LEAD_S
    }

    fn judge(&self, s: Stamp) -> Verdict {
        let Some(last) = self.last else { return Verdict::Accept };
        if Timeline::follows(last, s) {
            return Verdict::Accept;
        }
        let n = match self.candidate {
            Some((c, n)) if Timeline::follows(c, s) => n + 1,
            _ => 1,
        };
        if n >= RESYNC_AFTER { Verdict::Resync } else { Verdict::Reject { candidate: (s, n), jump: s.t_s > last.t_s } }
    }
}

/// Accumulates streamer datagrams into the latest state of every stream.
#[derive(Debug, Clone)]
pub struct StreamerState {
    stale_rule: StaleRule,
    /// `measured_js`: newest and previous.
    pub measured_js: JointTrack<6>,
    /// `setpoint_js`.
    pub setpoint_js: JointTrack<6>,
    /// `jaw/measured_js`.
    pub jaw_measured_js: JointTrack<1>,
    /// `jaw/setpoint_js`.
    pub jaw_setpoint_js: JointTrack<1>,
    /// Last good `measured_cp`.
    pub measured_cp: Option<PoseSample>,
    /// Last good `setpoint_cp`.
    pub setpoint_cp: Option<PoseSample>,
    /// Last good `measured_cs`.
    pub measured_cs: Option<CartesianStateSample>,
    timelines: [Timeline; TOPIC_COUNT],
    /// `measured_js` period on the robot's clock.
    period: PeriodEstimator,
    /// …and between arrivals here: a streamer clock running fast must not stretch staleness.
    arrival_period: PeriodEstimator,
    measured_js_count: u64,
    counters: DatagramCounters,
    /// The sender being read ([`StreamerState::apply_from`]).
    sender: Option<SocketAddr>,
    /// Plausible range of each chain joint (the configured arm's limits with
    /// [`super::JOINT_LIMIT_MARGIN`]); `None`: any finite value.
    joint_range: Option<[(f64, f64); 6]>,
}

/// What [`StreamerState::fill_kinematic_state`] produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Filled {
    /// No `measured_js` yet: `out` untouched.
    Nothing,
    /// The newest sample, received at this time.
    Fresh,
    /// Joints extrapolated to this time, efforts held (`INTERPOLATED` set).
    Interpolated,
    /// The stream is stale: the last good values, `STALE` set.
    Stale,
}

impl StreamerState {
    /// An empty state; a stream is stale when its last good datagram is older than the bound
    /// `stale_rule` gives (or it never arrived).
    pub fn new(stale_rule: StaleRule) -> Self {
        StreamerState {
            stale_rule,
            measured_js: JointTrack::default(),
            setpoint_js: JointTrack::default(),
            jaw_measured_js: JointTrack::default(),
            jaw_setpoint_js: JointTrack::default(),
            measured_cp: None,
            setpoint_cp: None,
            measured_cs: None,
            timelines: [Timeline::default(); TOPIC_COUNT],
            period: PeriodEstimator::default(),
            arrival_period: PeriodEstimator::default(),
            measured_js_count: 0,
            counters: DatagramCounters::default(),
            sender: None,
            joint_range: None,
        }
    }

    /// Rejects joint positions far outside `limits` (the configured arm's, [`Psm::joint_limits`];
    /// [`super::JOINT_LIMIT_MARGIN`] beyond them) as [`DatagramError::OutOfRange`].
    pub fn with_joint_limits(mut self, limits: [(f64, f64); 6]) -> Self {
        self.joint_range = Some(plausible_joint_range(&limits));
        self
    }

    /// The sender whose datagrams are read, once one has sent.
    pub fn sender(&self) -> Option<SocketAddr> {
        self.sender
    }

    /// [`StreamerState::apply`] for a datagram from `from`. The first sender is read; another
    /// one is rejected ([`DatagramError::OtherSender`]) while the first one's `measured_js` is
    /// fresh, and read instead once it is stale (a restarted streamer binds a new port).
    /// Returns whether `from` became the sender with this datagram, and what it did.
    pub fn apply_from(&mut self, datagram: &[u8], from: SocketAddr, recv_ns: u64) -> (bool, Applied) {
        let adopted = match self.sender {
            Some(locked) if locked == from => false,
            Some(locked) if !self.is_stale(Topic::MeasuredJs, recv_ns) => {
                self.counters.datagrams += 1;
                let mut out = Applied::default();
                self.reject(&mut out, DatagramError::OtherSender { from, locked });
                return (false, out);
            }
            _ => {
                self.sender = Some(from);
                true
            }
        };
        (adopted, self.apply(datagram, recv_ns))
    }

    /// Counts per outcome so far.
    pub fn counters(&self) -> &DatagramCounters {
        &self.counters
    }

    /// The measured `measured_js` period on the robot's clock (s), once known.
    pub fn measured_period_s(&self) -> Option<f64> {
        self.period.period_s()
    }

    /// The staleness bound in force now (ns): from the shorter of the robot-clock and arrival
    /// periods, so neither a stamp clock that runs fast nor bunched arrivals lengthen it.
    pub fn stale_bound_ns(&self) -> u64 {
        let period_s = match (self.period.period_s(), self.arrival_period.period_s()) {
            (Some(robot), Some(arrival)) => Some(robot.min(arrival)),
            (robot, arrival) => robot.or(arrival),
        };
        self.stale_rule.bound_ns(period_s)
    }

    /// Parses one datagram received at `recv_ns` and applies each good message to its stream.
    /// Every message is counted, once.
    pub fn apply(&mut self, datagram: &[u8], recv_ns: u64) -> Applied {
        self.counters.datagrams += 1;
        let mut out = Applied::default();
        let value: Value = match serde_json::from_slice(datagram) {
            Ok(v) => v,
            Err(e) => {
                let err = if e.is_eof() {
                    DatagramError::Truncated
                } else {
                    DatagramError::Malformed { reason: e.to_string() }
                };
                self.reject(&mut out, err);
                return out;
            }
        };
        let outer = match value {
            Value::Object(outer) => outer,
            // 1.0/1.1 write `null` for a period in which every read command failed.
            Value::Null => {
                self.counters.ignored += 1;
                out.ignored += 1;
                return out;
            }
            _ => {
                self.reject(&mut out, malformed("not a JSON object"));
                return out;
            }
        };
        if outer.is_empty() {
            self.counters.ignored += 1;
            out.ignored += 1;
        }
        for (key, body) in &outer {
            match self.apply_message(key, body, recv_ns) {
                Ok(MessageOutcome::Ignored) => {
                    self.counters.ignored += 1;
                    out.ignored += 1;
                }
                Ok(MessageOutcome::Updated { topic, resynced }) => {
                    self.counters.applied += 1;
                    out.updated |= 1 << topic.index();
                    if resynced {
                        self.counters.resyncs += 1;
                        out.resynced |= 1 << topic.index();
                    }
                }
                Err(e) => self.reject(&mut out, e),
            }
        }
        out
    }

    fn reject(&mut self, out: &mut Applied, err: DatagramError) {
        self.counters.count(&err);
        out.rejected += 1;
        if out.first_error.is_none() {
            out.first_error = Some(err);
        }
    }

    /// When `topic` last delivered a good message (monotonic ns).
    pub fn last_recv_ns(&self, topic: Topic) -> Option<u64> {
        match topic {
            Topic::MeasuredJs => self.measured_js.newest.map(|s| s.recv_ns),
            Topic::SetpointJs => self.setpoint_js.newest.map(|s| s.recv_ns),
            Topic::JawMeasuredJs => self.jaw_measured_js.newest.map(|s| s.recv_ns),
            Topic::JawSetpointJs => self.jaw_setpoint_js.newest.map(|s| s.recv_ns),
            Topic::MeasuredCp => self.measured_cp.map(|s| s.recv_ns),
            Topic::SetpointCp => self.setpoint_cp.map(|s| s.recv_ns),
            Topic::MeasuredCs => self.measured_cs.map(|s| s.pose.recv_ns),
        }
    }

    /// True when `topic` never arrived or its last good message is older than the bound.
    pub fn is_stale(&self, topic: Topic, now_ns: u64) -> bool {
        let bound = self.stale_bound_ns();
        self.last_recv_ns(topic).is_none_or(|t| now_ns.saturating_sub(t) > bound)
    }

    fn apply_message(&mut self, key: &str, body: &Value, recv_ns: u64) -> Result<MessageOutcome, DatagramError> {
        let Some(topic) = Topic::from_key(key) else {
            if IGNORED_KEYS.contains(&key) {
                return Ok(MessageOutcome::Ignored);
            }
            return Err(DatagramError::UnknownTopic { name: key.to_owned() });
        };
        let name = topic.name();
        let Value::Object(body) = body else {
            return Err(malformed(&format!("{name}: body is not an object")));
        };
        match body.get("Valid") {
            None | Some(Value::Bool(true)) => {}
            Some(Value::Bool(false)) => return Err(DatagramError::Invalid { topic: name }),
            // jsoncpp writes a bool; "false", 0 or null is not a robot saying "valid".
            Some(_) => return Err(DatagramError::MissingField { topic: name, field: "Valid" }),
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

        // Parse first (a bad body neither updates nor votes for a new timeline), then order.
        let parsed = parse_body(topic, body, timestamp_s, recv_ns)?;
        check_plausible(name, &parsed, self.joint_range.as_ref())?;
        let stamp = Stamp { t_s: timestamp_s, recv_ns };
        let timeline = &mut self.timelines[topic.index()];
        let resynced = match timeline.judge(stamp) {
            Verdict::Accept => false,
            Verdict::Resync => true,
            Verdict::Reject { candidate, jump } => {
                timeline.candidate = Some(candidate);
                let previous_s = timeline.last.map_or(f64::NAN, |l| l.t_s);
                return Err(if jump {
                    DatagramError::TimestampJump {
                        topic: name,
                        timestamp_s,
                        previous_s,
                        ahead_s: timestamp_s - previous_s,
                        elapsed_s: timeline.last.map_or(0.0, |l| recv_ns.saturating_sub(l.recv_ns) as f64 / 1e9),
                    }
                } else {
                    DatagramError::OutOfOrder { topic: name, timestamp_s, previous_s }
                });
            }
        };
        let previous = timeline.last.filter(|_| !resynced);
        timeline.last = Some(stamp);
        timeline.candidate = None;

        match parsed {
            Parsed::Joints6(s) => {
                let track = if topic == Topic::MeasuredJs { &mut self.measured_js } else { &mut self.setpoint_js };
                track.push(s, resynced);
                if topic == Topic::MeasuredJs {
                    self.measured_js_count += 1;
                    if resynced {
                        self.period.reset();
                        self.arrival_period.reset();
                    } else if let Some(p) = previous {
                        self.period.push(timestamp_s - p.t_s);
                        self.arrival_period.push(recv_ns.saturating_sub(p.recv_ns) as f64 / 1e9);
                    }
                }
            }
            Parsed::Joints1(s) => {
                let track =
                    if topic == Topic::JawMeasuredJs { &mut self.jaw_measured_js } else { &mut self.jaw_setpoint_js };
                track.push(s, resynced);
            }
            Parsed::Pose(p) => {
                if topic == Topic::MeasuredCp {
                    self.measured_cp = Some(p);
                } else {
                    self.setpoint_cp = Some(p);
                }
            }
            Parsed::CartesianState(cs) => self.measured_cs = Some(cs),
        }
        Ok(MessageOutcome::Updated { topic, resynced })
    }

    /// Fills `out` for the tick at `now_ns`, computing tip pose, p_des and F_PSM with `psm`
    /// ([`Psm::fill_state`]), so live data is processed exactly like the twin's.
    ///
    /// - measured: `measured_js` (+ jaw) while fresh: the newest sample on the tick it arrived,
    ///   on later ticks its joints moved along the last two samples to `now_ns` (at most one
    ///   measured period ahead) with efforts held, flagged `INTERPOLATED`; setpoint joints
    ///   likewise. Once stale (older than [`StreamerState::stale_bound_ns`]): the last good
    ///   values as received, flagged `STALE`.
    /// - `sample_ns` is `now_ns`: the time the published values stand for.
    /// - desired: FK of a fresh `setpoint_js`, else a fresh `setpoint_cp`'s position.
    /// - F_PSM: from `measured_js` efforts, else a fresh `measured_cs` wrench.
    /// - a missing or stale jaw reads as 0 (the contract has no jaw validity bit).
    pub fn fill_kinematic_state(&self, psm: &Psm, now_ns: u64, out: &mut KinematicState) -> Filled {
        let Some(measured) = self.measured_js.newest else { return Filled::Nothing };
        let period_s = self.period.period_s();
        let stale = self.is_stale(Topic::MeasuredJs, now_ns);
        // Stale: the last good values themselves, not a guess extrapolated from them.
        let at = |t_ns: u64| if stale { measured.recv_ns } else { t_ns };
        let fresh_jaw = |topic: Topic, track: &JointTrack<1>| {
            track.at(period_s, at(now_ns)).filter(|_| !self.is_stale(topic, now_ns)).map(|(q, _)| q[0])
        };
        let jaw_measured = fresh_jaw(Topic::JawMeasuredJs, &self.jaw_measured_js);
        let jaw_setpoint = fresh_jaw(Topic::JawSetpointJs, &self.jaw_setpoint_js);

        let nan = [f64::NAN; PSM_JOINTS];
        let (chain, interpolated) = self.measured_js.at(period_s, at(now_ns)).unwrap_or((measured.position, false));
        let q = with_jaw(&chain, jaw_measured.unwrap_or(0.0));
        let effort = match &measured.effort {
            Some(e) => {
                let jaw_effort = self
                    .jaw_measured_js
                    .newest
                    .filter(|_| jaw_measured.is_some())
                    .and_then(|j| j.effort)
                    .map_or(0.0, |e| e[0]);
                with_jaw(e, jaw_effort)
            }
            None => nan,
        };
        let q_des = match self.setpoint_js.at(period_s, at(now_ns)) {
            Some((s, _)) if !self.is_stale(Topic::SetpointJs, now_ns) => with_jaw(&s, jaw_setpoint.unwrap_or(0.0)),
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
        out.flags &= !(kinematic_flags::STALE | kinematic_flags::INTERPOLATED);
        out.seq = self.measured_js_count;
        out.sample_ns = now_ns;
        if stale {
            out.flags |= kinematic_flags::STALE;
            Filled::Stale
        } else if interpolated {
            out.flags |= kinematic_flags::INTERPOLATED;
            Filled::Interpolated
        } else {
            Filled::Fresh
        }
    }
}

enum MessageOutcome {
    Updated { topic: Topic, resynced: bool },
    Ignored,
}

/// A fully valid message body, not yet stored.
enum Parsed {
    Joints6(JointSample<6>),
    Joints1(JointSample<1>),
    Pose(PoseSample),
    CartesianState(CartesianStateSample),
}

fn parse_body(
    topic: Topic,
    body: &Map<String, Value>,
    timestamp_s: f64,
    recv_ns: u64,
) -> Result<Parsed, DatagramError> {
    let name = topic.name();
    Ok(match topic {
        Topic::MeasuredJs | Topic::SetpointJs => Parsed::Joints6(joint_sample(body, name, timestamp_s, recv_ns)?),
        Topic::JawMeasuredJs | Topic::JawSetpointJs => Parsed::Joints1(joint_sample(body, name, timestamp_s, recv_ns)?),
        Topic::MeasuredCp | Topic::SetpointCp => Parsed::Pose(pose_sample(body, name, timestamp_s, recv_ns)?),
        Topic::MeasuredCs => {
            let pose = pose_sample(body, name, timestamp_s, recv_ns)?;
            let force_valid = body.get("ForceIsValid").and_then(Value::as_bool) != Some(false);
            let wrench = match body.get("Force") {
                Some(v) if force_valid => Some(finite_array::<6>(v, name, "Force")?),
                _ => None,
            };
            Parsed::CartesianState(CartesianStateSample {
                pose,
                force_n: wrench.map(|w| [w[0], w[1], w[2]]),
                torque_nm: wrench.map(|w| [w[3], w[4], w[5]]),
            })
        }
    })
}

/// A parsed message's values within what an arm produces (`joint_range`: the chain joints'
/// plausible positions, when known).
fn check_plausible(topic: &str, parsed: &Parsed, joint_range: Option<&[(f64, f64); 6]>) -> Result<(), DatagramError> {
    let within =
        |field: &str, values: &[f64], range: &dyn Fn(usize) -> (f64, f64)| match first_implausible(values, range) {
            None => Ok(()),
            Some((i, value, (lo, hi))) => {
                Err(DatagramError::OutOfRange { field: format!("{topic}.{field}[{i}]"), value, lo, hi })
            }
        };
    let effort = |_| (-MAX_PLAUSIBLE_EFFORT, MAX_PLAUSIBLE_EFFORT);
    let position = |_| (-MAX_PLAUSIBLE_POS_M, MAX_PLAUSIBLE_POS_M);
    match parsed {
        Parsed::Joints6(j) => {
            if let Some(range) = joint_range {
                within("Position", &j.position, &|i| range[i])?;
            }
            j.effort.map_or(Ok(()), |e| within("Effort", &e, &effort))
        }
        Parsed::Joints1(j) => j.effort.map_or(Ok(()), |e| within("Effort", &e, &effort)),
        Parsed::Pose(p) => within("Position.Translation", &p.pos_m, &position),
        Parsed::CartesianState(cs) => {
            within("Position.Translation", &cs.pose.pos_m, &position)?;
            cs.force_n.map_or(Ok(()), |f| within("Force", &f, &effort))
        }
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
    // Setpoints in position mode stream an empty Effort, which jsoncpp writes as `null`.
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
    /// Messages rejected.
    pub rejected: usize,
    /// Streams resynchronised (bits over [`Topic::index`]).
    pub resynced: u8,
    /// The first rejection, for logging.
    pub first_error: Option<DatagramError>,
    /// Socket errors other than "would block" (counted, not fatal).
    pub io_errors: usize,
    /// The sender read from now on, when it changed in this poll (the first, or a new one after
    /// the previous one's stream went stale).
    pub sender_adopted: Option<SocketAddr>,
}

/// Largest datagram we read (the UDP maximum): a longer one would be cut and count as truncated.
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
    pub fn bind(bind_addr: &str, stale_rule: StaleRule) -> Result<Self, UdpSourceError> {
        Self::bind_with(bind_addr, StreamerState::new(stale_rule))
    }

    /// [`UdpStateSource::bind`] feeding `state` (e.g. one [`StreamerState::with_joint_limits`]).
    pub fn bind_with(bind_addr: &str, state: StreamerState) -> Result<Self, UdpSourceError> {
        let addr: SocketAddr =
            bind_addr.parse().map_err(|source| UdpSourceError::BadAddress { addr: bind_addr.to_owned(), source })?;
        let socket = UdpSocket::bind(addr)
            .and_then(|s| s.set_nonblocking(true).map(|()| s))
            .map_err(|source| UdpSourceError::Bind { addr, source })?;
        Ok(UdpStateSource { socket, state, buffer: vec![0; RECV_BUFFER_BYTES].into_boxed_slice() })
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
            match self.socket.recv_from(&mut self.buffer) {
                Ok((len, from)) => {
                    report.received += 1;
                    let (adopted, applied) = self.state.apply_from(&self.buffer[..len], from, now_ns);
                    if adopted {
                        report.sender_adopted = Some(from);
                    }
                    report.rejected += applied.rejected as usize;
                    report.resynced |= applied.resynced;
                    if report.first_error.is_none() {
                        report.first_error = applied.first_error;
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
    pub fn fill_kinematic_state(&self, psm: &Psm, now_ns: u64, out: &mut KinematicState) -> Filled {
        self.state.fill_kinematic_state(psm, now_ns, out)
    }
}

#[cfg(test)]
pub(crate) mod tests;
