//! From a streamer's own rate to the 1 kHz output: period measurement, staleness, and the
//! extrapolation of a joint stream to a tick's time. Pure: no I/O, no clock; times are passed in.
//!
//! sawSocketStreamer ships with a 10 ms period (sawIntuitiveResearchKit
//! `share/socket-streamer/manager-socket-streamer-PSM1.json`, `"Period": 0.01`), so a 1 kHz
//! consumer sees a new sample only every 10th tick. Between samples each joint moves along the
//! line through the stream's last two samples, evaluated at the tick's time — at most one measured
//! period past the newest sample (beyond that the line is a guess, not data), then held. Efforts
//! are held: they are noisy current measurements whose slope says nothing useful.

/// Robot-clock intervals remembered for the period estimate (median of these).
pub const PERIOD_WINDOW: usize = 16;

/// Intervals outside (0, this] are gaps or clock faults, not a period.
pub const MAX_PERIOD_S: f64 = 1.0;

/// Period assumed before one has been measured: upstream's shipped streamer period.
pub const ASSUMED_PERIOD_S: f64 = 0.01;

/// Measured periods a stream may be silent before it is stale, unless a bound is configured.
pub const STALE_PERIODS: f64 = 3.0;

/// The period-derived staleness bound never goes below this: at 1 ms streaming, 3 periods would
/// flag ordinary scheduling jitter of a loaded 2-core machine. Equal to force-synthesis's default
/// `kinematics_stale_ms`.
pub const MIN_STALE_S: f64 = 0.005;

/// …and never above this: a stream slower than about 30 Hz cannot carry a force, and a streamer
/// whose clock runs fast (stamps far apart, arriving every millisecond) must not stretch the time
/// a stopped stream's last force is held for.
pub const MAX_STALE_S: f64 = 0.1;

/// Extrapolation reaches at most this many measured periods past the newest sample.
pub const MAX_EXTRAPOLATION_PERIODS: f64 = 1.0;

/// Running median of a stream's sample interval on the robot's clock.
#[derive(Debug, Clone, Copy)]
pub struct PeriodEstimator {
    intervals_s: [f64; PERIOD_WINDOW],
    len: usize,
    next: usize,
    median_s: Option<f64>,
}

impl Default for PeriodEstimator {
    fn default() -> Self {
        PeriodEstimator { intervals_s: [0.0; PERIOD_WINDOW], len: 0, next: 0, median_s: None }
    }
}

impl PeriodEstimator {
    /// Adds the interval between two consecutive accepted samples; implausible ones are skipped
    /// (returns whether it was used).
    pub fn push(&mut self, interval_s: f64) -> bool {
        if !(interval_s > 0.0 && interval_s <= MAX_PERIOD_S) {
            return false;
        }
        self.intervals_s[self.next] = interval_s;
        self.next = (self.next + 1) % PERIOD_WINDOW;
        self.len = (self.len + 1).min(PERIOD_WINDOW);
        let mut sorted = [0.0; PERIOD_WINDOW];
        sorted[..self.len].copy_from_slice(&self.intervals_s[..self.len]);
        let sorted = &mut sorted[..self.len];
        sorted.sort_by(f64::total_cmp);
        // A median: one late or bunched datagram does not move it.
        self.median_s = Some(sorted[self.len / 2]);
        true
    }

    /// The median interval (s), once at least one plausible interval was seen.
    pub fn period_s(&self) -> Option<f64> {
        self.median_s
    }

    /// Forgets everything (a new timeline: intervals across a restart mean nothing).
    pub fn reset(&mut self) {
        *self = PeriodEstimator::default();
    }
}

/// When a stream counts as stale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StaleRule {
    /// A configured bound (`kinematics.udp.stale_after_ms`).
    After {
        /// Silence allowed (ns).
        ns: u64,
    },
    /// [`STALE_PERIODS`] measured periods, within [`MIN_STALE_S`] … [`MAX_STALE_S`];
    /// [`ASSUMED_PERIOD_S`] until a period is measured.
    MeasuredPeriods,
}

impl StaleRule {
    /// The rule for an optional configured bound in ms.
    pub fn from_config_ms(stale_after_ms: Option<f64>) -> Self {
        match stale_after_ms {
            Some(ms) => StaleRule::After { ns: (ms * 1e6) as u64 },
            None => StaleRule::MeasuredPeriods,
        }
    }

    /// The bound (ns) given the measured period, if any.
    pub fn bound_ns(&self, period_s: Option<f64>) -> u64 {
        match *self {
            StaleRule::After { ns } => ns,
            StaleRule::MeasuredPeriods => {
                let period_s = period_s.unwrap_or(ASSUMED_PERIOD_S);
                ((STALE_PERIODS * period_s).clamp(MIN_STALE_S, MAX_STALE_S) * 1e9) as u64
            }
        }
    }
}

/// One sample of a joint stream, as the upsampler needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedJoints<const N: usize> {
    /// Positions.
    pub position: [f64; N],
    /// The robot's timestamp (s).
    pub timestamp_s: f64,
    /// Receive time on our monotonic clock (ns).
    pub recv_ns: u64,
}

/// Where a joint stream is at `now_ns`, from its previous and newest samples.
///
/// Returns the positions and whether they were extrapolated (false: the newest sample itself,
/// because it arrived at `now_ns`, there is no previous sample, or the two are not a usable
/// pair). The lead past the newest sample is capped at [`MAX_EXTRAPOLATION_PERIODS`] ×
/// `period_s` (the measured period, else the pair's own interval).
pub fn extrapolate<const N: usize>(
    previous: Option<&TimedJoints<N>>,
    newest: &TimedJoints<N>,
    period_s: Option<f64>,
    now_ns: u64,
) -> ([f64; N], bool) {
    let lead_s = now_ns.saturating_sub(newest.recv_ns) as f64 / 1e9;
    let Some(previous) = previous else { return (newest.position, false) };
    let dt_s = newest.timestamp_s - previous.timestamp_s;
    if lead_s <= 0.0 || !(dt_s > 0.0 && dt_s <= MAX_PERIOD_S) {
        return (newest.position, false);
    }
    let max_lead_s = MAX_EXTRAPOLATION_PERIODS * period_s.unwrap_or(dt_s);
    let w = lead_s.min(max_lead_s) / dt_s;
    let mut out = newest.position;
    for (o, p) in out.iter_mut().zip(&previous.position) {
        *o += (*o - p) * w;
    }
    (out, true)
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn the_period_is_the_median_of_recent_plausible_intervals() {
        let mut p = PeriodEstimator::default();
        assert_eq!(p.period_s(), None);
        assert!(!p.push(0.0) && !p.push(-0.01) && !p.push(2.0) && !p.push(f64::NAN));
        for dt in [0.0101, 0.0099, 0.0100, 0.0300, 0.0100, 0.0002, 0.0100] {
            assert!(p.push(dt));
        }
        assert_eq!(p.period_s(), Some(0.0100));
        // The window forgets: a new rate takes over within PERIOD_WINDOW intervals.
        for _ in 0..PERIOD_WINDOW {
            p.push(0.001);
        }
        assert_eq!(p.period_s(), Some(0.001));
        p.reset();
        assert_eq!(p.period_s(), None);
    }

    #[test]
    fn staleness_follows_the_measured_period_unless_configured() {
        assert_eq!(StaleRule::from_config_ms(Some(50.0)).bound_ns(Some(0.01)), 50 * MS);
        let rule = StaleRule::from_config_ms(None);
        assert_eq!(rule.bound_ns(None), 30 * MS, "3 × the shipped 10 ms before a period is measured");
        assert_eq!(rule.bound_ns(Some(0.02)), 60 * MS);
        assert_eq!(rule.bound_ns(Some(0.001)), 5 * MS, "floored at 5 ms");
        assert_eq!(rule.bound_ns(Some(0.3)), 100 * MS, "capped at 100 ms: a 300 ms period holds no force for 900 ms");
    }

    #[test]
    fn joints_follow_the_last_two_samples_up_to_one_period_then_hold() {
        let a = TimedJoints { position: [1.0, -1.0], timestamp_s: 10.00, recv_ns: 100 * MS };
        let b = TimedJoints { position: [2.0, -1.0], timestamp_s: 10.01, recv_ns: 110 * MS };
        // The arrival tick carries the sample itself.
        assert_eq!(extrapolate(Some(&a), &b, Some(0.01), 110 * MS), ([2.0, -1.0], false));
        let (q, interpolated) = extrapolate(Some(&a), &b, Some(0.01), 114 * MS);
        assert!(interpolated);
        assert!((q[0] - 2.4).abs() < 1e-12 && q[1] == -1.0, "{q:?}");
        // Capped at one period past the newest sample.
        let (q, _) = extrapolate(Some(&a), &b, Some(0.01), 150 * MS);
        assert!((q[0] - 3.0).abs() < 1e-12, "{q:?}");
        // No previous sample, or a pair that is not one (same or far-apart timestamps): hold.
        assert_eq!(extrapolate(None, &b, Some(0.01), 114 * MS), ([2.0, -1.0], false));
        let same = TimedJoints { timestamp_s: 10.01, ..a };
        assert_eq!(extrapolate(Some(&same), &b, Some(0.01), 114 * MS), ([2.0, -1.0], false));
        let far = TimedJoints { timestamp_s: 5.0, ..a };
        assert_eq!(extrapolate(Some(&far), &b, Some(0.01), 114 * MS), ([2.0, -1.0], false));
    }
}
