//! A gain that slews linearly between 0 and 1: the one ramp used by contact release and by the
//! output shaper's fault and shutdown fades, so every "fade to zero" behaves the same way.

/// A gain in `[0, 1]` that moves toward a target at a fixed rate (full swing in `duration_ns`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fade {
    gain: f64,
    last_ns: Option<u64>,
}

impl Fade {
    /// A fade resting at `gain` (clamped to `[0, 1]`).
    pub fn at(gain: f64) -> Self {
        Self { gain: clamp_unit(gain), last_ns: None }
    }

    /// The current gain.
    pub fn gain(&self) -> f64 {
        self.gain
    }

    /// Jumps to `gain` at `now_ns`; later [`Fade::advance`] calls slew from there.
    pub fn set(&mut self, gain: f64, now_ns: u64) {
        self.gain = clamp_unit(gain);
        self.last_ns = Some(now_ns);
    }

    /// Moves toward 1 (`rising`) or 0 by the time elapsed since the last call; a zero duration
    /// jumps. Time going backwards moves nothing. Hot path: no allocation.
    pub fn advance(&mut self, now_ns: u64, rising: bool, duration_ns: u64) -> f64 {
        let target = if rising { 1.0 } else { 0.0 };
        let elapsed_ns = self.last_ns.map_or(0, |last| now_ns.saturating_sub(last));
        self.last_ns = Some(now_ns);
        if duration_ns == 0 {
            self.gain = target;
        } else {
            let step = elapsed_ns as f64 / duration_ns as f64;
            self.gain = if rising { (self.gain + step).min(1.0) } else { (self.gain - step).max(0.0) };
        }
        self.gain
    }
}

fn clamp_unit(v: f64) -> f64 {
    if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fades_linearly_and_saturates() {
        let mut f = Fade::at(1.0);
        f.set(1.0, 0);
        assert!((f.advance(25, false, 100) - 0.75).abs() < 1e-12);
        assert!((f.advance(75, false, 100) - 0.25).abs() < 1e-12);
        assert_eq!(f.advance(500, false, 100), 0.0);
        assert!((f.advance(550, true, 100) - 0.5).abs() < 1e-12);
        assert_eq!(f.advance(551, true, 0), 1.0);
    }
}
