//! Contact state from a sparse, late observation stream (30 Hz vision probability, or the 1 kHz
//! sensor force norm) for the 1 kHz loop (docs/timing.md).
//!
//! - Hysteresis: contact begins when the value rises above `on_threshold` and ends only when it
//!   stays at or below `off_threshold`.
//! - Minimum dwell: the "off" condition must hold over observations spanning at least
//!   `min_dwell_ms` before a release; so one bad frame never drops contact, and a contact lasts at
//!   least that long.
//! - Onset dating: at the observation's capture time, or, where the value crosses `on_threshold`
//!   between two observations at most `max_interp_gap_ms` apart, at the linear crossing time.
//! - Release: the contact gain ramps from 1 to 0 over `release_ramp_ms` instead of stepping
//!   (the paper's abrupt drops from flickering contact).

use super::fade::Fade;
use crate::contract::ContactCode;
use crate::validate::{Problems, key};
use serde::Deserialize;

/// Threshold, dwell and ramp settings of one [`ContactTracker`].
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContactParams {
    /// Contact begins when the value rises above this.
    pub on_threshold: f64,
    /// Contact may end when the value is at or below this (`<= on_threshold`).
    pub off_threshold: f64,
    /// The off condition must persist over observations spanning this long before release.
    pub min_dwell_ms: f64,
    /// Force ramps to zero over this time after a release (0: step).
    pub release_ramp_ms: f64,
    /// Date the onset at the linear threshold crossing between two observations.
    pub interpolate_onset: bool,
    /// Observations further apart than this are not interpolated between.
    pub max_interp_gap_ms: f64,
}

impl ContactParams {
    /// Vision defaults: onset above 0.45, release at or below 0.4, a 50 ms dwell (longer than
    /// one 33 ms frame, so a single-frame dropout is ignored) and a 100 ms release ramp. The
    /// onset threshold sits just below the classifier's calibrated 0.5, not above it: a vision
    /// onset commands no force until the robot's effort confirms it (`onset.confirm_from_effort`),
    /// so a weak onset costs nothing, while a camera pose on which the classifier is unsure
    /// (p 0.5–0.6 through a whole press) lost every press at 0.6. Measured (`haptics eval`, 35 ms):
    /// online C_V-K_PSM on check-stiff-silicone 0.085 → 0.072, on 8 realistic demonstrations
    /// 0.185 → 0.163, the first 8 silicone test demonstrations 0.071 → 0.069.
    pub fn vision_default() -> Self {
        Self {
            on_threshold: 0.45,
            off_threshold: 0.4,
            min_dwell_ms: 50.0,
            release_ramp_ms: 100.0,
            interpolate_onset: true,
            max_interp_gap_ms: 100.0,
        }
    }

    /// Force-sensor defaults: the paper's ‖F‖ > 0.2 N, no hysteresis, no dwell, a step release
    /// (the best-case C_FS benchmark must match the ground-truth contact definition).
    pub fn sensor_default() -> Self {
        Self {
            on_threshold: SENSOR_CONTACT_THRESHOLD_N,
            off_threshold: SENSOR_CONTACT_THRESHOLD_N,
            min_dwell_ms: 0.0,
            release_ramp_ms: 0.0,
            interpolate_onset: true,
            max_interp_gap_ms: 5.0,
        }
    }

    /// Range checks, NaN-proof.
    pub fn validate(&self, key_prefix: &str, problems: &mut Problems) {
        problems.range(&key(key_prefix, "on_threshold"), self.on_threshold, 0.0, 1e6);
        problems.range(&key(key_prefix, "off_threshold"), self.off_threshold, 0.0, 1e6);
        if self.off_threshold.is_finite() && self.on_threshold.is_finite() && self.off_threshold > self.on_threshold {
            problems.push(key(key_prefix, "off_threshold"), "must not exceed on_threshold (hysteresis)");
        }
        problems.range(&key(key_prefix, "min_dwell_ms"), self.min_dwell_ms, 0.0, 10_000.0);
        problems.range(&key(key_prefix, "release_ramp_ms"), self.release_ramp_ms, 0.0, 10_000.0);
        problems.range(&key(key_prefix, "max_interp_gap_ms"), self.max_interp_gap_ms, 0.0, 10_000.0);
    }
}

impl Default for ContactParams {
    fn default() -> Self {
        Self::vision_default()
    }
}

/// The paper's ground-truth contact definition: ‖F_sensor‖ > 0.2 N.
pub const SENSOR_CONTACT_THRESHOLD_N: f64 = 0.2;

/// ‖F_sensor‖ > 0.2 N.
pub fn sensor_in_contact(force_n: &[f64; 3]) -> bool {
    norm3(force_n) > SENSOR_CONTACT_THRESHOLD_N
}

/// Euclidean norm of a 3-vector.
pub fn norm3(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// Milliseconds (validated, non-negative) to nanoseconds.
pub(crate) fn ms_to_ns(ms: f64) -> u64 {
    if ms.is_finite() && ms > 0.0 { (ms * 1e6).round() as u64 } else { 0 }
}

/// What one observation changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ContactEvent {
    /// Nothing changed.
    None,
    /// Contact began at `onset_ns` (capture-time based, possibly before the observation).
    Onset { onset_ns: u64 },
    /// Contact ended; force ramps down from the `now_ns` passed to [`ContactTracker::observe`].
    Released,
}

/// Hysteresis + dwell + onset dating + release ramp for one contact source.
#[derive(Debug, Clone)]
pub struct ContactTracker {
    on: f64,
    off: f64,
    dwell_ns: u64,
    ramp_ns: u64,
    interpolate: bool,
    max_gap_ns: u64,
    in_contact: bool,
    onset_ns: u64,
    /// Capture time of the first observation of the current run at or below `off`.
    release_candidate_ns: Option<u64>,
    /// Contact gain: 1 in contact, ramping to 0 after a release.
    fade: Fade,
    prev: Option<(u64, f64)>,
}

impl ContactTracker {
    /// A tracker in the free state.
    pub fn new(p: &ContactParams) -> Self {
        Self {
            on: p.on_threshold,
            off: p.off_threshold.min(p.on_threshold),
            dwell_ns: ms_to_ns(p.min_dwell_ms),
            ramp_ns: ms_to_ns(p.release_ramp_ms),
            interpolate: p.interpolate_onset,
            max_gap_ns: ms_to_ns(p.max_interp_gap_ms),
            in_contact: false,
            onset_ns: 0,
            release_candidate_ns: None,
            fade: Fade::at(0.0),
            prev: None,
        }
    }

    /// Back to free, forgetting past observations.
    pub fn reset(&mut self) {
        self.in_contact = false;
        self.release_candidate_ns = None;
        self.fade = Fade::at(0.0);
        self.prev = None;
    }

    /// Feeds one observation captured at `capture_ns`; `now_ns` is when the loop sees it (the
    /// release ramp starts then). Non-finite values are ignored. Hot path: no allocation.
    pub fn observe(&mut self, capture_ns: u64, value: f64, now_ns: u64) -> ContactEvent {
        if !value.is_finite() {
            return ContactEvent::None;
        }
        let event = if !self.in_contact {
            if value > self.on {
                self.in_contact = true;
                self.onset_ns = self.crossing_ns(capture_ns, value);
                self.release_candidate_ns = None;
                self.fade.set(1.0, now_ns);
                ContactEvent::Onset { onset_ns: self.onset_ns }
            } else {
                ContactEvent::None
            }
        } else if value <= self.off {
            let start_ns = *self.release_candidate_ns.get_or_insert(capture_ns);
            if capture_ns.saturating_sub(start_ns) >= self.dwell_ns {
                self.release(now_ns);
                ContactEvent::Released
            } else {
                ContactEvent::None
            }
        } else {
            self.release_candidate_ns = None;
            ContactEvent::None
        };
        self.prev = Some((capture_ns, value));
        event
    }

    /// Ends contact now (stale input) and forgets the last observation, so the next onset is
    /// not interpolated across the gap.
    pub fn force_release(&mut self, now_ns: u64) {
        if self.in_contact {
            self.release(now_ns);
        }
        self.prev = None;
    }

    fn release(&mut self, now_ns: u64) {
        self.in_contact = false;
        self.release_candidate_ns = None;
        self.fade.set(1.0, now_ns);
    }

    /// Onset time: the linear crossing of `on` between the previous and this observation when
    /// allowed, else this observation's capture time.
    fn crossing_ns(&self, capture_ns: u64, value: f64) -> u64 {
        match self.prev {
            Some((t0, v0))
                if self.interpolate && t0 < capture_ns && capture_ns - t0 <= self.max_gap_ns && v0 < self.on =>
            {
                let frac = ((self.on - v0) / (value - v0)).clamp(0.0, 1.0);
                t0 + (frac * (capture_ns - t0) as f64).round() as u64
            }
            _ => capture_ns,
        }
    }

    /// Advances the release ramp to `now_ns` and returns the contact gain in `[0, 1]`. Call once
    /// per tick. Hot path.
    pub fn gain(&mut self, now_ns: u64) -> f64 {
        if self.in_contact { 1.0 } else { self.fade.advance(now_ns, false, self.ramp_ns) }
    }

    /// In contact (not releasing).
    pub fn in_contact(&self) -> bool {
        self.in_contact
    }

    /// Re-dates the current contact's onset (from a better source than the observations, e.g.
    /// the robot state: `estimation::onset`). Ignored when free.
    pub fn redate_onset(&mut self, onset_ns: u64) {
        if self.in_contact {
            self.onset_ns = onset_ns;
        }
    }

    /// Onset time of the current (or last) contact.
    pub fn onset_ns(&self) -> u64 {
        self.onset_ns
    }

    /// Contact code for the current state (after [`ContactTracker::gain`] this tick).
    pub fn code(&self) -> ContactCode {
        if self.in_contact {
            ContactCode::InContact
        } else if self.fade.gain() > 0.0 {
            ContactCode::Releasing
        } else {
            ContactCode::Free
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FRAME_NS: u64 = 33_333_333;

    /// The vision defaults with a 0.6 / 0.4 band, so the band tests do not depend on the shipped
    /// threshold.
    fn band() -> ContactParams {
        ContactParams { on_threshold: 0.6, off_threshold: 0.4, ..ContactParams::vision_default() }
    }

    #[test]
    fn hysteresis_band_keeps_contact() {
        let mut c = ContactTracker::new(&ContactParams { min_dwell_ms: 0.0, ..band() });
        assert_eq!(c.observe(0, 0.5, 0), ContactEvent::None);
        assert!(matches!(c.observe(FRAME_NS, 0.7, FRAME_NS), ContactEvent::Onset { .. }));
        // 0.45 is inside the band: stays in contact.
        assert_eq!(c.observe(2 * FRAME_NS, 0.45, 2 * FRAME_NS), ContactEvent::None);
        assert!(c.in_contact());
        assert_eq!(c.observe(3 * FRAME_NS, 0.3, 3 * FRAME_NS), ContactEvent::Released);
        assert!(!c.in_contact());
    }

    #[test]
    fn onset_at_linear_crossing_between_frames() {
        let mut c = ContactTracker::new(&band());
        c.observe(1_000_000_000, 0.2, 0);
        // 0.2 → 1.0 crosses 0.6 half way.
        let ContactEvent::Onset { onset_ns } = c.observe(1_000_000_000 + FRAME_NS, 1.0, 0) else {
            panic!("expected an onset")
        };
        assert!(onset_ns.abs_diff(1_000_000_000 + FRAME_NS / 2) <= 1, "onset at {onset_ns}");
        // Without interpolation (or across a long gap): the frame's capture time.
        let mut c = ContactTracker::new(&ContactParams { interpolate_onset: false, ..ContactParams::vision_default() });
        c.observe(0, 0.2, 0);
        assert_eq!(c.observe(FRAME_NS, 1.0, 0), ContactEvent::Onset { onset_ns: FRAME_NS });
        let mut c = ContactTracker::new(&ContactParams::vision_default());
        c.observe(0, 0.2, 0);
        assert_eq!(c.observe(10 * FRAME_NS, 1.0, 0), ContactEvent::Onset { onset_ns: 10 * FRAME_NS });
    }

    #[test]
    fn one_frame_dropout_keeps_contact_but_sustained_off_releases() {
        let mut c = ContactTracker::new(&ContactParams::vision_default());
        c.observe(0, 0.9, 0);
        assert_eq!(c.observe(FRAME_NS, 0.1, FRAME_NS), ContactEvent::None);
        assert_eq!(c.observe(2 * FRAME_NS, 0.9, 2 * FRAME_NS), ContactEvent::None);
        assert!(c.in_contact());
        assert_eq!(c.gain(2 * FRAME_NS), 1.0);
        // Off for 3 frames (span 66 ms ≥ 50 ms dwell) releases.
        assert_eq!(c.observe(3 * FRAME_NS, 0.1, 3 * FRAME_NS), ContactEvent::None);
        assert_eq!(c.observe(4 * FRAME_NS, 0.1, 4 * FRAME_NS), ContactEvent::None);
        assert_eq!(c.observe(5 * FRAME_NS, 0.1, 5 * FRAME_NS), ContactEvent::Released);
        // Ramp: 100 ms to zero.
        let t = 5 * FRAME_NS;
        assert!((c.gain(t + 50_000_000) - 0.5).abs() < 1e-9);
        assert_eq!(c.code(), ContactCode::Releasing);
        assert_eq!(c.gain(t + 100_000_000), 0.0);
        assert_eq!(c.code(), ContactCode::Free);
    }

    #[test]
    fn sensor_contact_definition() {
        assert!(!sensor_in_contact(&[0.1, 0.1, 0.1]));
        assert!(sensor_in_contact(&[0.0, 0.0, -0.21]));
        let mut c = ContactTracker::new(&ContactParams::sensor_default());
        assert_eq!(c.observe(1_000_000, 0.1, 1_000_000), ContactEvent::None);
        // 0.1 → 0.3 over 1 ms crosses 0.2 at 1.5 ms.
        assert_eq!(c.observe(2_000_000, 0.3, 2_000_000), ContactEvent::Onset { onset_ns: 1_500_000 });
        assert_eq!(c.observe(3_000_000, 0.2, 3_000_000), ContactEvent::Released);
        assert_eq!(c.gain(3_000_000), 0.0);
    }
}
