//! Fixed-capacity ring buffer of kinematic samples with lookup by time (docs/timing.md), so that a
//! contact onset can be dated at a frame's capture time and `p_τ` read from that moment rather
//! than from when the (late) vision estimate arrived.

use thiserror::Error;

/// One kinematic sample as the estimator keeps it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct KinSample {
    /// When the robot state was sampled (CLOCK_MONOTONIC).
    pub sample_ns: u64,
    /// Measured tip position.
    pub tip_pos_m: [f64; 3],
    /// Setpoint tip position.
    pub desired_pos_m: [f64; 3],
    /// The robot's joint-torque force estimate.
    pub f_psm_n: [f64; 3],
    /// Force-sensor reading at (about) this sample, when ground truth is available.
    pub sensor_force_n: Option<[f64; 3]>,
    /// `contract::kinematic_flags` of the source state.
    pub flags: u32,
}

/// Why a sample was not stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum HistoryError {
    /// Samples must arrive in strictly increasing time.
    #[error("sample at {got_ns} ns is not after the newest stored sample at {newest_ns} ns")]
    NotMonotonic { newest_ns: u64, got_ns: u64 },
    /// A position or force held NaN or infinity.
    #[error("sample at {sample_ns} ns holds a non-finite value")]
    NonFinite { sample_ns: u64 },
}

/// A ring buffer of [`KinSample`]s in increasing time; the oldest is overwritten when full.
#[derive(Debug, Clone)]
pub struct KinematicHistory {
    buf: Vec<KinSample>,
    /// Index of the oldest sample.
    head: usize,
    len: usize,
}

impl KinematicHistory {
    /// Preallocates room for `capacity` samples (at least 2).
    pub fn with_capacity(capacity: usize) -> Self {
        Self { buf: vec![KinSample::default(); capacity.max(2)], head: 0, len: 0 }
    }

    /// How many samples fit.
    pub fn capacity(&self) -> usize {
        self.buf.len()
    }

    /// How many samples are stored.
    pub fn len(&self) -> usize {
        self.len
    }

    /// No sample stored yet.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Forgets every sample (keeps the allocation).
    pub fn clear(&mut self) {
        self.head = 0;
        self.len = 0;
    }

    /// The `i`-th stored sample, 0 = oldest.
    pub fn get(&self, i: usize) -> Option<&KinSample> {
        (i < self.len).then(|| &self.buf[(self.head + i) % self.buf.len()])
    }

    /// The newest sample.
    pub fn latest(&self) -> Option<&KinSample> {
        self.len.checked_sub(1).and_then(|i| self.get(i))
    }

    /// The newest sample, mutably (to attach a sensor reading that arrived after it).
    pub fn latest_mut(&mut self) -> Option<&mut KinSample> {
        let i = self.len.checked_sub(1)?;
        let cap = self.buf.len();
        Some(&mut self.buf[(self.head + i) % cap])
    }

    /// The oldest sample.
    pub fn oldest(&self) -> Option<&KinSample> {
        self.get(0)
    }

    /// Appends a sample, overwriting the oldest when full. Hot path: no allocation.
    pub fn push(&mut self, s: KinSample) -> Result<(), HistoryError> {
        let finite = s.tip_pos_m.iter().chain(&s.desired_pos_m).chain(&s.f_psm_n).all(|v| v.is_finite())
            && s.sensor_force_n.is_none_or(|f| f.iter().all(|v| v.is_finite()));
        if !finite {
            return Err(HistoryError::NonFinite { sample_ns: s.sample_ns });
        }
        if let Some(newest) = self.latest()
            && s.sample_ns <= newest.sample_ns
        {
            return Err(HistoryError::NotMonotonic { newest_ns: newest.sample_ns, got_ns: s.sample_ns });
        }
        let cap = self.buf.len();
        if self.len == cap {
            self.buf[self.head] = s;
            self.head = (self.head + 1) % cap;
        } else {
            self.buf[(self.head + self.len) % cap] = s;
            self.len += 1;
        }
        Ok(())
    }

    /// Index (0 = oldest) of the first sample with `sample_ns >= t_ns` (`len` when none):
    /// binary search.
    pub fn lower_bound(&self, t_ns: u64) -> usize {
        let (mut lo, mut hi) = (0, self.len);
        while lo < hi {
            let mid = (lo + hi) / 2;
            if self.buf[(self.head + mid) % self.buf.len()].sample_ns < t_ns {
                lo = mid + 1;
            } else {
                hi = mid;
            }
        }
        lo
    }

    /// The stored sample closest in time to `t_ns` (ties go to the earlier one).
    pub fn nearest(&self, t_ns: u64) -> Option<&KinSample> {
        let i = self.lower_bound(t_ns);
        match (i.checked_sub(1).and_then(|j| self.get(j)), self.get(i)) {
            (Some(a), Some(b)) => Some(if t_ns - a.sample_ns <= b.sample_ns - t_ns { a } else { b }),
            (a, b) => a.or(b),
        }
    }

    /// The state at `t_ns`, linearly interpolated between the two samples around it; clamped to
    /// the oldest / newest sample outside the stored span. The sensor force is interpolated
    /// when both neighbours carry one, else taken from the nearer one.
    pub fn interpolated(&self, t_ns: u64) -> Option<KinSample> {
        let i = self.lower_bound(t_ns);
        let (a, b) = match (i.checked_sub(1).and_then(|j| self.get(j)), self.get(i)) {
            (Some(a), Some(b)) => (a, b),
            (a, b) => return a.or(b).copied(),
        };
        let w = (t_ns - a.sample_ns) as f64 / (b.sample_ns - a.sample_ns) as f64;
        let lerp = |x: &[f64; 3], y: &[f64; 3]| std::array::from_fn(|k| x[k] + w * (y[k] - x[k]));
        let sensor_force_n = match (a.sensor_force_n, b.sensor_force_n) {
            (Some(fa), Some(fb)) => Some(lerp(&fa, &fb)),
            (fa, fb) => {
                if w < 0.5 {
                    fa.or(fb)
                } else {
                    fb.or(fa)
                }
            }
        };
        Some(KinSample {
            sample_ns: t_ns,
            tip_pos_m: lerp(&a.tip_pos_m, &b.tip_pos_m),
            desired_pos_m: lerp(&a.desired_pos_m, &b.desired_pos_m),
            f_psm_n: lerp(&a.f_psm_n, &b.f_psm_n),
            sensor_force_n,
            flags: if w < 0.5 { a.flags } else { b.flags },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(t_ns: u64, x: f64) -> KinSample {
        KinSample { sample_ns: t_ns, tip_pos_m: [x, 2.0 * x, -x], ..Default::default() }
    }

    #[test]
    fn wraps_and_keeps_the_newest() {
        let mut h = KinematicHistory::with_capacity(4);
        for i in 0..10u64 {
            h.push(sample(i * 1000, i as f64)).unwrap();
        }
        assert_eq!(h.len(), 4);
        assert_eq!(h.oldest().unwrap().sample_ns, 6000);
        assert_eq!(h.latest().unwrap().sample_ns, 9000);
        assert_eq!(h.get(1).unwrap().sample_ns, 7000);
    }

    #[test]
    fn rejects_non_monotonic_and_non_finite() {
        let mut h = KinematicHistory::with_capacity(4);
        h.push(sample(10, 0.0)).unwrap();
        assert_eq!(h.push(sample(10, 0.0)), Err(HistoryError::NotMonotonic { newest_ns: 10, got_ns: 10 }));
        assert_eq!(h.push(sample(20, f64::NAN)), Err(HistoryError::NonFinite { sample_ns: 20 }));
        assert_eq!(h.len(), 1);
    }

    #[test]
    fn nearest_and_interpolated_lookup() {
        let mut h = KinematicHistory::with_capacity(8);
        for i in 0..5u64 {
            h.push(sample(1000 + i * 1000, i as f64)).unwrap();
        }
        assert_eq!(h.nearest(2400).unwrap().sample_ns, 2000);
        assert_eq!(h.nearest(2600).unwrap().sample_ns, 3000);
        assert_eq!(h.nearest(0).unwrap().sample_ns, 1000);
        assert_eq!(h.nearest(99_999).unwrap().sample_ns, 5000);
        let s = h.interpolated(2250).unwrap();
        assert!((s.tip_pos_m[0] - 1.25).abs() < 1e-12 && (s.tip_pos_m[1] - 2.5).abs() < 1e-12);
        assert_eq!(h.interpolated(500).unwrap().tip_pos_m[0], 0.0);
        assert_eq!(h.interpolated(9000).unwrap().tip_pos_m[0], 4.0);
        assert!(KinematicHistory::with_capacity(2).interpolated(5).is_none());
    }
}
