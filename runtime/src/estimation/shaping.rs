//! Output shaping for haptic displays: magnitude clamp, rate limit, optional first-order
//! low-pass, fade to zero on faults and on shutdown. Applied to the commanded force only, never
//! to the raw estimates (which are recorded and evaluated as they are).
//!
//! Order per tick: non-finite guard → fade gain → magnitude clamp → low-pass → rate limit. The
//! rate limit comes last so that no stage (fade recovery, a clamp release, a new contact) can
//! step the output faster than the configured rate.

use super::EstimationError;
use super::contact::{ms_to_ns, norm3};
use super::fade::Fade;
use crate::contract::fault_flags;
use crate::validate::{Problems, key};
use serde::Deserialize;

/// Display-side limits and fades.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ShapingParams {
    /// Largest commanded force magnitude ‖F‖.
    pub max_force_n: f64,
    /// Largest change of the command per second (vector norm).
    pub max_rate_n_per_s: f64,
    /// First-order low-pass cutoff; 0 turns it off.
    pub lowpass_cutoff_hz: f64,
    /// Fade to zero on a fault (and back up after it clears) over this time.
    pub fault_fade_ms: f64,
    /// Fade to zero when a producer is dead or stopped (`fault_flags::PRODUCER_DEAD`) over this
    /// time. This fade is a safety stop: neither the rate limit nor the low-pass slows it.
    pub fast_fault_fade_ms: f64,
    /// Fade to zero after [`Shaper::begin_shutdown`] over this time.
    pub shutdown_fade_ms: f64,
}

impl Default for ShapingParams {
    fn default() -> Self {
        // 10 N: above the paper's peak forces (~5 N) yet within small display ranges; 200 N/s lets
        // a 2 N contact force build in 10 ms; 100 ms fades are perceptibly smooth but prompt.
        Self {
            max_force_n: 10.0,
            max_rate_n_per_s: 200.0,
            lowpass_cutoff_hz: 0.0,
            fault_fade_ms: 100.0,
            fast_fault_fade_ms: 2.0,
            shutdown_fade_ms: 200.0,
        }
    }
}

impl ShapingParams {
    /// Range checks, NaN-proof.
    pub fn validate(&self, key_prefix: &str, problems: &mut Problems) {
        problems.range(&key(key_prefix, "max_force_n"), self.max_force_n, 0.0, 1000.0);
        problems.range(&key(key_prefix, "max_rate_n_per_s"), self.max_rate_n_per_s, 0.0, 1e6);
        problems.range(&key(key_prefix, "lowpass_cutoff_hz"), self.lowpass_cutoff_hz, 0.0, 500.0);
        problems.range(&key(key_prefix, "fault_fade_ms"), self.fault_fade_ms, 0.0, 10_000.0);
        problems.range(&key(key_prefix, "shutdown_fade_ms"), self.shutdown_fade_ms, 0.0, 10_000.0);
        problems.range(&key(key_prefix, "fast_fault_fade_ms"), self.fast_fault_fade_ms, 0.0, 1000.0);
    }
}

/// Fault bits that are no reason to fade (output limits, bridged kinematics).
const OUTPUT_FLAGS: u32 = fault_flags::INFORMATIONAL;
/// Longest time step honoured (a stalled loop must not unlock a huge step).
const MAX_DT_NS: u64 = 10_000_000;

/// One shaped command.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Shaped {
    /// The force to command.
    pub force_n: [f64; 3],
    /// Bits this stage added: `CLAMPED`, `RATE_LIMITED`, `NON_FINITE_INPUT`, `SHUTTING_DOWN`.
    pub flags: u32,
}

/// Stateful shaper; one per commanded output. Hot path: no allocation.
#[derive(Debug, Clone)]
pub struct Shaper {
    max_force_n: f64,
    max_rate_n_per_s: f64,
    cutoff_hz: f64,
    fault_fade_ns: u64,
    fast_fault_fade_ns: u64,
    shutdown_fade_ns: u64,
    fade: Fade,
    shutting_down: bool,
    lowpass: [f64; 3],
    out: [f64; 3],
    last_ns: Option<u64>,
}

impl Shaper {
    /// Validates `p`; the output starts at zero with the fade fully open.
    pub fn new(p: &ShapingParams) -> Result<Self, EstimationError> {
        let mut problems = Problems::new();
        p.validate("", &mut problems);
        problems.into_result().map_err(EstimationError::InvalidParams)?;
        Ok(Self {
            max_force_n: p.max_force_n,
            max_rate_n_per_s: p.max_rate_n_per_s,
            cutoff_hz: p.lowpass_cutoff_hz,
            fault_fade_ns: ms_to_ns(p.fault_fade_ms),
            fast_fault_fade_ns: ms_to_ns(p.fast_fault_fade_ms),
            shutdown_fade_ns: ms_to_ns(p.shutdown_fade_ms),
            fade: Fade::at(1.0),
            shutting_down: false,
            lowpass: [0.0; 3],
            out: [0.0; 3],
            last_ns: None,
        })
    }

    /// Starts the shutdown fade; the output then goes to zero and stays there.
    pub fn begin_shutdown(&mut self) {
        self.shutting_down = true;
    }

    /// Shutdown requested and the output has reached exactly zero.
    pub fn is_shut_down(&self) -> bool {
        self.shutting_down && self.out == [0.0; 3]
    }

    /// The last shaped force.
    pub fn last(&self) -> [f64; 3] {
        self.out
    }

    /// Shapes `raw_force_n` at `now_ns`; any `faults` bit (except the informational ones) fades
    /// the output to zero, a `PRODUCER_DEAD` bit on the fast fade, unslowed by the rate limit.
    /// The shutdown fade never replaces a faster fault fade, and obeys the rate limit (the caller
    /// ends the run when [`Shaper::is_shut_down`]). Pass the selected method's faults. Hot path.
    pub fn shape(&mut self, now_ns: u64, raw_force_n: &[f64; 3], faults: u32) -> Shaped {
        let mut flags = 0;
        let dt_ns = self.last_ns.map_or(0, |t| now_ns.saturating_sub(t).min(MAX_DT_NS));
        self.last_ns = Some(now_ns);
        let dt_s = dt_ns as f64 * 1e-9;

        let finite = raw_force_n.iter().all(|f| f.is_finite());
        if !finite {
            flags |= fault_flags::NON_FINITE_INPUT;
        }
        let input = if finite { *raw_force_n } else { [0.0; 3] };
        let dead = faults & fault_flags::PRODUCER_DEAD != 0;
        let healthy = finite && faults & !OUTPUT_FLAGS == 0;
        let fault_fade_ns = if dead { self.fast_fault_fade_ns } else { self.fault_fade_ns };
        let gain = if self.shutting_down {
            flags |= fault_flags::SHUTTING_DOWN;
            let fade_ns = if healthy { self.shutdown_fade_ns } else { self.shutdown_fade_ns.min(fault_fade_ns) };
            self.fade.advance(now_ns, false, fade_ns)
        } else {
            self.fade.advance(now_ns, healthy, fault_fade_ns)
        };
        let mut x = input.map(|f| f * gain);

        let magnitude = norm3(&x);
        if magnitude > self.max_force_n {
            let s = self.max_force_n / magnitude;
            x = x.map(|f| f * s);
            flags |= fault_flags::CLAMPED;
        }

        if dead {
            // Safety stop: the fade alone shapes the way down; the filter follows the output.
            self.lowpass = x;
            self.out = x;
            return Shaped { force_n: x, flags };
        }
        if self.cutoff_hz > 0.0 {
            let alpha = 1.0 - (-std::f64::consts::TAU * self.cutoff_hz * dt_s).exp();
            for (y, u) in self.lowpass.iter_mut().zip(x) {
                *y += alpha * (u - *y);
            }
            x = self.lowpass;
        }

        let delta = [x[0] - self.out[0], x[1] - self.out[1], x[2] - self.out[2]];
        let step = norm3(&delta);
        let max_step = self.max_rate_n_per_s * dt_s;
        if step > max_step {
            let s = max_step / step;
            x = std::array::from_fn(|a| self.out[a] + delta[a] * s);
            flags |= fault_flags::RATE_LIMITED;
        }
        self.out = x;
        Shaped { force_n: x, flags }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn shaper(p: ShapingParams) -> Shaper {
        Shaper::new(&p).unwrap()
    }

    #[test]
    fn clamps_magnitude_and_keeps_direction() {
        let mut s = shaper(ShapingParams { max_rate_n_per_s: 1e6, ..Default::default() });
        s.shape(0, &[0.0; 3], 0);
        let o = s.shape(MS, &[30.0, 0.0, 40.0], 0);
        assert!((norm3(&o.force_n) - 10.0).abs() < 1e-9);
        assert!((o.force_n[0] - 6.0).abs() < 1e-9 && (o.force_n[2] - 8.0).abs() < 1e-9);
        assert_eq!(o.flags & fault_flags::CLAMPED, fault_flags::CLAMPED);
    }

    #[test]
    fn rate_limits_steps() {
        let mut s = shaper(ShapingParams { max_rate_n_per_s: 100.0, ..Default::default() });
        s.shape(0, &[0.0; 3], 0);
        // A 5 N step rises at 0.1 N per 1 ms tick: 50 ticks.
        for i in 1..=50u64 {
            let o = s.shape(i * MS, &[0.0, 0.0, 5.0], 0);
            assert!((o.force_n[2] - 0.1 * i as f64).abs() < 1e-9, "tick {i}: {}", o.force_n[2]);
            if i < 50 {
                assert_eq!(o.flags & fault_flags::RATE_LIMITED, fault_flags::RATE_LIMITED);
            }
        }
        s.shape(51 * MS, &[0.0, 0.0, 5.0], 0);
        assert_eq!(s.shape(52 * MS, &[0.0, 0.0, 5.0], 0).flags, 0);
    }

    #[test]
    fn fades_to_zero_on_fault_and_recovers() {
        let mut s = shaper(ShapingParams { max_rate_n_per_s: 1e6, ..Default::default() });
        s.shape(0, &[2.0, 0.0, 0.0], 0);
        assert_eq!(s.shape(MS, &[2.0, 0.0, 0.0], 0).force_n[0], 2.0);
        let mut t = MS;
        let mut last = 2.0;
        for _ in 0..100 {
            t += MS;
            let f = s.shape(t, &[2.0, 0.0, 0.0], fault_flags::VISION_STALE).force_n[0];
            assert!(f < last);
            last = f;
        }
        assert!(last.abs() < 1e-12, "{last}");
        // Output flags alone are no fault: recovers over the fade time.
        t += 50 * MS;
        let f = s.shape(t, &[2.0, 0.0, 0.0], fault_flags::CLAMPED).force_n[0];
        assert!((f - 1.0).abs() < 1e-9, "{f}");
        // Non-finite input: zero input, flagged, fading.
        let o = s.shape(t + MS, &[f64::NAN, 0.0, 0.0], 0);
        assert_eq!(o.flags & fault_flags::NON_FINITE_INPUT, fault_flags::NON_FINITE_INPUT);
        assert_eq!(o.force_n[0], 0.0);
    }

    #[test]
    fn shutdown_fades_to_exact_zero() {
        let mut s = shaper(ShapingParams::default());
        for i in 0..200u64 {
            s.shape(i * MS, &[0.0, 3.0, 0.0], 0);
        }
        s.begin_shutdown();
        assert!(!s.is_shut_down());
        let mut t = 200 * MS;
        while !s.is_shut_down() {
            t += MS;
            let o = s.shape(t, &[0.0, 3.0, 0.0], 0);
            assert_eq!(o.flags & fault_flags::SHUTTING_DOWN, fault_flags::SHUTTING_DOWN);
            assert!(t < 500 * MS, "shutdown took too long");
        }
        // 200 ms fade (the rate limit is faster here).
        assert!((t - 200 * MS).abs_diff(200 * MS) <= MS, "{t}");
        assert_eq!(s.last(), [0.0; 3]);
    }

    #[test]
    fn dead_producer_fades_fast_despite_rate_limit_and_shutdown() {
        let mut s = shaper(ShapingParams { max_rate_n_per_s: 200.0, lowpass_cutoff_hz: 20.0, ..Default::default() });
        for i in 0..2000u64 {
            s.shape(i * MS, &[0.0, 0.0, 2.0], 0);
        }
        assert!((s.last()[2] - 2.0).abs() < 1e-3);
        s.begin_shutdown();
        let mut t = 2000 * MS;
        let mut ticks = 0;
        while s.last() != [0.0; 3] {
            t += MS;
            ticks += 1;
            s.shape(t, &[0.0, 0.0, 2.0], fault_flags::KINEMATICS_DEAD);
            assert!(ticks <= 3, "dead producer took more than 3 ms: {:?}", s.last());
        }
        assert!(s.is_shut_down());
    }

    #[test]
    fn bridged_kinematics_do_not_fade() {
        let mut s = shaper(ShapingParams { max_rate_n_per_s: 1e6, ..Default::default() });
        s.shape(0, &[1.0, 0.0, 0.0], 0);
        let o = s.shape(MS, &[1.0, 0.0, 0.0], fault_flags::KINEMATICS_BRIDGED);
        assert_eq!(o.force_n[0], 1.0);
    }

    #[test]
    fn shutdown_obeys_the_rate_limit_and_ends_at_zero() {
        let mut s = shaper(ShapingParams { max_rate_n_per_s: 0.2, ..Default::default() });
        s.shape(0, &[0.0; 3], 0);
        for i in 1..=2000u64 {
            s.shape(i * MS, &[0.0, 0.0, 0.5], 0);
        }
        let start = s.last()[2];
        assert!((start - 0.4).abs() < 1e-6, "{start}");
        s.begin_shutdown();
        let mut t = 2000 * MS;
        let mut prev = s.last();
        while !s.is_shut_down() {
            t += MS;
            let o = s.shape(t, &[0.0, 0.0, 0.5], 0);
            let step = norm3(&[o.force_n[0] - prev[0], o.force_n[1] - prev[1], o.force_n[2] - prev[2]]);
            assert!(step <= 0.2e-3 + 1e-12, "step {step} at {t}");
            prev = o.force_n;
            assert!(t < 5000 * MS);
        }
        // 0.4 N at 0.2 N/s: 2 s, far beyond the 200 ms fade.
        assert!(t - 2000 * MS >= 1999 * MS, "{t}");
    }

    #[test]
    fn lowpass_smooths_a_step() {
        let mut s = shaper(ShapingParams { max_rate_n_per_s: 1e6, lowpass_cutoff_hz: 10.0, ..Default::default() });
        s.shape(0, &[0.0; 3], 0);
        let mut f = 0.0;
        for i in 1..=16u64 {
            f = s.shape(i * MS, &[1.0, 0.0, 0.0], 0).force_n[0];
        }
        // One time constant (1 / (2π·10 Hz) ≈ 15.9 ms): about 63 %.
        assert!((f - (1.0 - (-16.0f64 / 15.915).exp())).abs() < 0.01, "{f}");
        let mut off = shaper(ShapingParams { max_rate_n_per_s: 1e6, ..Default::default() });
        off.shape(0, &[0.0; 3], 0);
        assert_eq!(off.shape(MS, &[1.0, 0.0, 0.0], 0).force_n[0], 1.0);
    }

    #[test]
    fn rejects_bad_params() {
        assert!(Shaper::new(&ShapingParams { max_force_n: f64::NAN, ..Default::default() }).is_err());
        assert!(Shaper::new(&ShapingParams { lowpass_cutoff_hz: -1.0, ..Default::default() }).is_err());
    }
}
