//! The message contract shared by every process (ARCHITECTURE.md, "Messages").
//!
//! Every message is `#[repr(C)]`, holds no pointers and carries the monotonic timestamps of its
//! origins (`*_ns`, CLOCK_MONOTONIC, shared by all processes on one host), so any process can
//! compute end-to-end latency. Types are named for iceoryx2 with `#[type_name]` so that binaries
//! built separately still agree. Units are in field names.

use iceoryx2::prelude::ZeroCopySend;

/// Width of one camera view in pixels.
pub const FRAME_WIDTH_PX: u32 = 960;
/// Height of one camera view in pixels.
pub const FRAME_HEIGHT_PX: u32 = 540;
/// Bytes per RGB pixel.
pub const RGB_BYTES_PER_PX: u32 = 3;
/// Bytes of one RGB view with a tight row stride.
pub const VIEW_BYTES: usize = (FRAME_WIDTH_PX * FRAME_HEIGHT_PX * RGB_BYTES_PER_PX) as usize;
/// Bytes of one stereo frame (left view, then right view): the frame service's slice length.
pub const STEREO_FRAME_BYTES: usize = 2 * VIEW_BYTES;
/// Keypoints per view (shaft, wrist, jaw tips, jaw middles); a stereo pair has twice as many.
pub const KEYPOINTS_PER_VIEW: usize = 8;
/// Keypoints per stereo pair: left view 0..8, right view 8..16 (twin of i is i + 8).
pub const STEREO_KEYPOINTS: usize = 2 * KEYPOINTS_PER_VIEW;

/// Index (within a view) of the jaw-middle keypoint (jaw 1) that the contact crop centres on:
/// the models are trained on crops around it, so it is part of the contract, not of a model.
pub const CROP_KEYPOINT: usize = 4;
/// Index (within a view) of the wrist pivot the jaws hinge on.
pub const PIVOT_KEYPOINT: usize = 3;
/// Indexes (within a view) of the jaw middles, halfway from the pivot to the jaw tips.
pub const JAW_MIDDLE_KEYPOINTS: [usize; 2] = [4, 5];
/// Indexes (within a view) of the jaw tips.
pub const JAW_TIP_KEYPOINTS: [usize; 2] = [6, 7];
/// Keypoint names by index within a view: the order every keypoint model emits (edges 0-1, 0-2, 1-3, 2-3, 3-4, 3-5, 4-6, 5-7).
pub const KEYPOINT_NAMES: [&str; KEYPOINTS_PER_VIEW] = [
    "shaft",
    "shaft-wrist joint, jaw-1 side",
    "shaft-wrist joint, jaw-2 side",
    "wrist (jaw pivot)",
    "jaw-1 middle",
    "jaw-2 middle",
    "jaw-1 tip",
    "jaw-2 tip",
];

/// Pixel layout of a frame's payload.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    /// 8-bit R, G, B interleaved.
    Rgb8 = 1,
}

/// Where a camera frame came from.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameSource {
    TestPattern = 1,
    ImageSequence = 2,
    Twin = 3,
    /// GStreamer pipelines (cameras, capture cards, streams, video files).
    Gstreamer = 4,
}

/// Header of a stereo frame; the pixels are the sample's `[u8]` payload.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("haptics::StereoFrameHeader")]
#[repr(C)]
pub struct StereoFrameHeader {
    pub seq: u64,
    /// When the frame was (or, for the twin, is simulated to have been) captured.
    pub capture_ns: u64,
    /// When the producer sent the sample.
    pub published_ns: u64,
    pub width_px: u32,
    pub height_px: u32,
    /// A [`PixelFormat`] as u32.
    pub pixel_format: u32,
    /// A [`FrameSource`] as u32.
    pub source: u32,
    pub row_stride_bytes: u32,
    /// Demonstration being shown (twin and replay), else `u32::MAX`.
    pub demo_id: u32,
    pub left_offset_bytes: u64,
    pub right_offset_bytes: u64,
    /// Bytes of the payload that hold pixels.
    pub payload_bytes: u64,
}

impl StereoFrameHeader {
    /// The contract's frame geometry: FRAME_WIDTH_PX × FRAME_HEIGHT_PX RGB8 views, tight rows,
    /// the left view then the right one.
    pub fn fill_packed_layout(&mut self) {
        self.width_px = FRAME_WIDTH_PX;
        self.height_px = FRAME_HEIGHT_PX;
        self.pixel_format = PixelFormat::Rgb8 as u32;
        self.row_stride_bytes = FRAME_WIDTH_PX * RGB_BYTES_PER_PX;
        self.left_offset_bytes = 0;
        self.right_offset_bytes = VIEW_BYTES as u64;
        self.payload_bytes = STEREO_FRAME_BYTES as u64;
    }

    /// A header with [`Self::fill_packed_layout`]'s geometry and every other field default.
    pub fn packed() -> Self {
        let mut header = Self::default();
        header.fill_packed_layout();
        header
    }

    /// The byte range of one view inside the payload, checked against the payload length.
    pub fn view_range(&self, right: bool, payload_len: usize) -> Option<std::ops::Range<usize>> {
        let start = if right { self.right_offset_bytes } else { self.left_offset_bytes } as usize;
        let len = self.row_stride_bytes as usize * self.height_px as usize;
        let end = start.checked_add(len)?;
        (end <= payload_len && self.row_stride_bytes >= self.width_px * RGB_BYTES_PER_PX).then_some(start..end)
    }
}

/// One image keypoint in pixels with its detector score in [0, 1].
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("haptics::Keypoint")]
#[repr(C)]
pub struct Keypoint {
    pub u_px: f32,
    pub v_px: f32,
    pub score: f32,
}

/// Validity bits of a [`VisionEstimate`].
pub mod vision_flags {
    /// `contact_probability` holds a value.
    pub const CONTACT_VALID: u32 = 1 << 0;
    /// `keypoints` hold detector output above the confidence floor.
    pub const KEYPOINTS_VALID: u32 = 1 << 1;
    /// `normalised_position` holds a value.
    pub const POSITION_VALID: u32 = 1 << 2;
    /// Benchmark mode: contact came from ground truth (the paper's C_FS condition), not a model.
    pub const CONTACT_FROM_GROUND_TRUTH: u32 = 1 << 3;
}

/// Sub-stages of vision inference, indexes into [`VisionEstimate::stage_ns`].
pub mod vision_stage {
    pub const PREPROCESS: usize = 0;
    pub const KEYPOINTS: usize = 1;
    pub const CROP: usize = 2;
    pub const CONTACT: usize = 3;
    pub const POSITION: usize = 4;
    pub const TOTAL: usize = 5;
    pub const COUNT: usize = 6;
}

/// The vision service's output for one processed frame (vision → force synthesis).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("haptics::VisionEstimate")]
#[repr(C)]
pub struct VisionEstimate {
    pub frame_seq: u64,
    pub frame_capture_ns: u64,
    /// When the vision service took the frame.
    pub received_ns: u64,
    pub published_ns: u64,
    /// Frames the service skipped (newer ones had arrived) since it started.
    pub frames_skipped: u64,
    pub contact_probability: f32,
    /// Bits of [`vision_flags`].
    pub flags: u32,
    pub keypoints: [Keypoint; STEREO_KEYPOINTS],
    /// Learned normalised tool position p̂ (docs/method.md, FullVision).
    pub normalised_position: [f32; 3],
    pub demo_id: u32,
    /// Per sub-stage durations, indexed by [`vision_stage`].
    pub stage_ns: [u64; vision_stage::COUNT],
}

impl VisionEstimate {
    pub fn has(&self, flag: u32) -> bool {
        self.flags & flag == flag
    }
}

/// Validity bits of a [`KinematicState`].
pub mod kinematic_flags {
    /// Measured joints and tip position are valid.
    pub const MEASURED_VALID: u32 = 1 << 0;
    /// Desired (setpoint) joints and position are valid.
    pub const SETPOINT_VALID: u32 = 1 << 1;
    /// Efforts and F_PSM are valid.
    pub const EFFORT_VALID: u32 = 1 << 2;
    /// The wrench pseudo-inverse was damped near a singular configuration.
    pub const WRENCH_DAMPED: u32 = 1 << 3;
    /// The source has not delivered a fresh sample in time; values are the last good state.
    pub const STALE: u32 = 1 << 4;
    /// The source streams slower than the publishing rate and no new sample arrived for this
    /// tick: joint positions were moved along the source's last two samples to `sample_ns`
    /// (bounded to one source period ahead) and efforts held from the newest sample.
    pub const INTERPOLATED: u32 = 1 << 5;
}

/// Joints in a PSM state: the 6 chain joints plus the jaw.
pub const PSM_JOINTS: usize = 7;

/// Robot state at 1 kHz (kinematics → force synthesis).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("haptics::KinematicState")]
#[repr(C)]
pub struct KinematicState {
    pub seq: u64,
    /// When the robot state was sampled.
    pub sample_ns: u64,
    pub published_ns: u64,
    /// Measured tip position along base axes.
    pub tip_pos_m: [f64; 3],
    /// Measured tip rotation, row-major.
    pub tip_rotation: [f64; 9],
    /// Tip position of the setpoint joints.
    pub desired_pos_m: [f64; 3],
    /// The robot's own force estimate from joint efforts, along base axes.
    pub f_psm_n: [f64; 3],
    pub torque_psm_nm: [f64; 3],
    pub joint_pos: [f64; PSM_JOINTS],
    pub joint_pos_desired: [f64; PSM_JOINTS],
    pub joint_effort: [f64; PSM_JOINTS],
    /// Bits of [`kinematic_flags`].
    pub flags: u32,
    pub demo_id: u32,
}

impl KinematicState {
    pub fn has(&self, flag: u32) -> bool {
        self.flags & flag == flag
    }
}

/// Contact state reported in a [`ForceCommand`].
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ContactCode {
    #[default]
    Free = 0,
    InContact = 1,
    /// Released; force is ramping to zero.
    Releasing = 2,
}

impl ContactCode {
    /// Every code with its name, for recordings' schema.
    pub const NAMES: [(u32, &str); 3] = [(0, "free"), (1, "in-contact"), (2, "releasing")];
}

/// Fault bits of a [`ForceCommand`]; any of them fades force to zero.
pub mod fault_flags {
    pub const VISION_STALE: u32 = 1 << 0;
    pub const KINEMATICS_STALE: u32 = 1 << 1;
    pub const NON_FINITE_INPUT: u32 = 1 << 2;
    pub const NO_VISION_YET: u32 = 1 << 3;
    pub const NO_KINEMATICS_YET: u32 = 1 << 4;
    /// Output was limited by the magnitude clamp.
    pub const CLAMPED: u32 = 1 << 5;
    /// Output was limited by the rate limit.
    pub const RATE_LIMITED: u32 = 1 << 6;
    /// The run is stopping; force is fading out.
    pub const SHUTTING_DOWN: u32 = 1 << 7;
    /// The kinematics process is dead or stopped (its OS process state says so, not a late
    /// sample): force fades on the fast fault fade.
    pub const KINEMATICS_DEAD: u32 = 1 << 8;
    /// The camera-ingest process is dead or stopped.
    pub const CAMERA_DEAD: u32 = 1 << 9;
    /// The vision-inference process is dead or stopped.
    pub const VISION_DEAD: u32 = 1 << 10;
    /// Information, not a fault: the kinematics producer is alive but its newest sample is older
    /// than `kinematics_stale_ms`; the estimator holds the last sample (bounded by
    /// `kinematics_bridge_ms`) instead of fading.
    pub const KINEMATICS_BRIDGED: u32 = 1 << 11;
    /// Information, not a fault: the force commanded this tick comes from a fallback: the
    /// selected method's live stiffness fit diverged in this contact (it left its plausible
    /// range: back to the prior stiffness), or its force exceeds the bound set by F_PSM's rise
    /// since the onset this tick (limited to it). Never on a zero force.
    pub const STIFFNESS_FALLBACK: u32 = 1 << 12;
    /// Information, not a fault: vision frames arrive but their contact estimates are invalid
    /// (the classifier cannot judge them), and the robot's effort still shows the load, so the
    /// current contact is held (bounded by `onset.hold_invalid_ms`) instead of released.
    pub const CONTACT_HELD: u32 = 1 << 13;
    /// The commanded method needs the robot's joint effort (F_PSM, C_V-K_PSM, PosDiff,
    /// FullVision) and the newest robot state has none (a streamer whose `measured_js` carries no
    /// `Effort`, a recording without effort columns): force fading to zero, instead of a silent
    /// zero that reads as "no contact".
    pub const EFFORT_MISSING: u32 = 1 << 14;
    /// Liveness faults: a producer is gone, never merely late; these take the fast fault fade.
    pub const PRODUCER_DEAD: u32 = KINEMATICS_DEAD | CAMERA_DEAD | VISION_DEAD;
    /// Bits that describe the output or the inputs but are no reason to fade.
    pub const INFORMATIONAL: u32 = CLAMPED | RATE_LIMITED | KINEMATICS_BRIDGED | STIFFNESS_FALLBACK | CONTACT_HELD;
    /// Every bit with its name (the constant's), for recordings' schema and status lines.
    pub const NAMES: [(u32, &str); 15] = [
        (VISION_STALE, "VISION_STALE"),
        (KINEMATICS_STALE, "KINEMATICS_STALE"),
        (NON_FINITE_INPUT, "NON_FINITE_INPUT"),
        (NO_VISION_YET, "NO_VISION_YET"),
        (NO_KINEMATICS_YET, "NO_KINEMATICS_YET"),
        (CLAMPED, "CLAMPED"),
        (RATE_LIMITED, "RATE_LIMITED"),
        (SHUTTING_DOWN, "SHUTTING_DOWN"),
        (KINEMATICS_DEAD, "KINEMATICS_DEAD"),
        (CAMERA_DEAD, "CAMERA_DEAD"),
        (VISION_DEAD, "VISION_DEAD"),
        (KINEMATICS_BRIDGED, "KINEMATICS_BRIDGED"),
        (STIFFNESS_FALLBACK, "STIFFNESS_FALLBACK"),
        (CONTACT_HELD, "CONTACT_HELD"),
        (EFFORT_MISSING, "EFFORT_MISSING"),
    ];

    /// The names of the set bits, `|`-separated (`-` when none).
    pub fn describe(bits: u32) -> String {
        let names: Vec<&str> = NAMES.iter().filter(|(b, _)| bits & b != 0).map(|(_, n)| *n).collect();
        if names.is_empty() { "-".to_owned() } else { names.join("|") }
    }
}

/// Estimation methods whose raw force every [`ForceCommand`] carries (`estimation::Method::COUNT`).
pub const FORCE_METHODS: usize = 6;

/// The 1 kHz output of force synthesis (force synthesis → displays, recorder, viewers).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("haptics::ForceCommand")]
#[repr(C)]
pub struct ForceCommand {
    pub tick_seq: u64,
    pub deadline_ns: u64,
    pub published_ns: u64,
    /// Shaped (clamped, rate-limited, smoothed) command for displays.
    pub force_n: [f64; 3],
    /// The method's raw estimate before output shaping.
    pub raw_force_n: [f64; 3],
    /// Stiffness in use: x, y, z+ (tension), z- (compression).
    pub stiffness_n_per_m: [f64; 4],
    /// A [`ContactCode`] as u32.
    pub contact: u32,
    /// The method id (see `estimation::Method`).
    pub method: u32,
    /// Capture time of the newest frame whose estimate this tick used (0: none).
    pub frame_capture_ns: u64,
    pub frame_seq: u64,
    /// Sample time of the kinematic state this tick used (0: none).
    pub kinematics_sample_ns: u64,
    pub kinematics_seq: u64,
    /// Bits of [`fault_flags`].
    pub faults: u32,
    pub demo_id: u32,
    /// Contact state from vision alone (a [`ContactCode`] as u32), whichever method is selected.
    pub vision_contact: u32,
    /// Padding, always 0 (keeps the layout explicit).
    pub reserved: u32,
    /// Every method's raw force, indexed by `estimation::Method::index` (NaN: not computable
    /// this tick), so a viewer compares methods without running them.
    pub method_force_n: [[f64; 3]; FORCE_METHODS],
}

/// Digital-twin ground truth at 1 kHz (twin → evaluation, benchmark contact mode).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("haptics::GroundTruth")]
#[repr(C)]
pub struct GroundTruth {
    pub seq: u64,
    pub sample_ns: u64,
    pub published_ns: u64,
    /// Force-sensor reading under the tissue, along base axes.
    pub sensor_force_n: [f64; 3],
    pub true_tip_pos_m: [f64; 3],
    /// ‖F_sensor‖ > 0.2 N.
    pub in_contact: u32,
    pub demo_id: u32,
}
