//! Contact onset dated from the 1 kHz robot state instead of the 30 Hz frame grid.
//!
//! Vision says *that* contact began (within a frame interval, often a frame or two late); the
//! robot's own effort estimate says *when*: from the moment the tool touches tissue, F_PSM grows
//! with the displacement since that moment (`F ≈ c + k·(p − p_τ)`), while before it F_PSM only
//! carries the free-motion terms (about constant over a short window). [`refine_onset`] fits
//! that hinge per axis over the kinematic history around the vision onset and returns the
//! change point `τ` that explains F_PSM best, if the fit is clearly better than no change.
//!
//! Causal: it reads only samples already in the history when the onset frame's estimate
//! arrives. Never uses the force sensor. No allocation: two passes over the ring buffer with
//! running (suffix) sums, O(window) per onset.

use super::history::KinematicHistory;
use crate::contract::kinematic_flags;
use crate::validate::{Problems, key};
use serde::Deserialize;

/// Settings of the kinematic onset refinement (`[force.estimator.onset]`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnsetParams {
    /// Refine the vision onset from the robot state (false: the frame-dated onset).
    pub refine_from_kinematics: bool,
    /// How far before the onset frame's capture the change point is searched (covers a frame
    /// or two of late vision at 30 Hz).
    pub lookback_ms: f64,
    /// At least this long of history on each side of a candidate change point.
    pub min_segment_ms: f64,
    /// The hinge must explain F_PSM this much better than no change: the drop in squared error
    /// over the hinge's residual variance (an F-like statistic, ~3 degrees of freedom).
    pub min_significance: f64,
    /// A vision onset with no significant F_PSM change point is held unconfirmed (no force, no
    /// learning) until one appears: a tool that only looks in contact (hovering close above
    /// the tissue, the tissue still deformed after a release) has a flat effort. Needs the
    /// robot's effort; without it every vision onset is taken as dated by the frames.
    pub confirm_from_effort: bool,
    /// While unconfirmed, the change point is searched over at most this much of the newest
    /// history at each frame (the hinge model is local: F_PSM in free motion is not constant
    /// over seconds).
    pub confirm_window_ms: f64,
    /// …and confirmed only once F_PSM has risen this much since the change point (the mean of
    /// the newest `min_segment_ms` against the mean of the same span before it): the paper's
    /// contact threshold, on the robot's own estimate. A change point alone is not enough: over
    /// hundreds of samples, free-motion dynamics correlate with position well enough to be
    /// "significant".
    pub confirm_min_rise_n: f64,
    /// A confirmed contact whose frames keep arriving but cannot be judged (invalid contact
    /// estimates: low keypoint confidence) is held, instead of released as stale after
    /// `vision_stale_ms`, while F_PSM stays `confirm_min_rise_n` above its level at the onset,
    /// for at most this long since the last valid estimate (0: never held). The command
    /// carries `CONTACT_HELD`.
    pub hold_invalid_ms: f64,
    /// A confirmed contact whose F_PSM has been back within `confirm_min_rise_n` of its level
    /// at the onset for this long is taken as released, whatever the frames say (the mirror of
    /// the confirmation: after a release the tissue can keep looking touched, or the classifier
    /// lag behind); it goes back to unconfirmed: no force, no learning, until the effort rises
    /// again. 0: off. Needs the robot's effort.
    pub release_unloaded_ms: f64,
}

impl Default for OnsetParams {
    fn default() -> Self {
        Self {
            refine_from_kinematics: true,
            lookback_ms: 150.0,
            min_segment_ms: 8.0,
            min_significance: 30.0,
            confirm_from_effort: true,
            confirm_window_ms: 300.0,
            confirm_min_rise_n: 0.2,
            hold_invalid_ms: 1000.0,
            release_unloaded_ms: 300.0,
        }
    }
}

impl OnsetParams {
    /// Range checks, NaN-proof.
    pub fn validate(&self, key_prefix: &str, problems: &mut Problems) {
        problems.range(&key(key_prefix, "lookback_ms"), self.lookback_ms, 10.0, 1000.0);
        problems.range(&key(key_prefix, "min_segment_ms"), self.min_segment_ms, 1.0, 100.0);
        problems.range(&key(key_prefix, "min_significance"), self.min_significance, 0.0, 1e9);
        problems.range(&key(key_prefix, "confirm_window_ms"), self.confirm_window_ms, 50.0, 5000.0);
        problems.range(&key(key_prefix, "confirm_min_rise_n"), self.confirm_min_rise_n, 0.0, 100.0);
        problems.range(&key(key_prefix, "hold_invalid_ms"), self.hold_invalid_ms, 0.0, 10_000.0);
        problems.range(&key(key_prefix, "release_unloaded_ms"), self.release_unloaded_ms, 0.0, 10_000.0);
    }
}

/// A change point found by [`refine_onset`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefinedOnset {
    /// Sample time of the change point.
    pub onset_ns: u64,
    /// Its significance (see [`OnsetParams::min_significance`]).
    pub significance: f64,
}

/// Searches `[from_ns, newest sample]` of `history` for the change point of the F_PSM hinge.
/// `None` when the window is too short, holds samples without a valid effort, or no change point
/// is significant. Hot-path safe: no allocation.
pub fn refine_onset(history: &KinematicHistory, from_ns: u64, p: &OnsetParams) -> Option<RefinedOnset> {
    let start = history.lower_bound(from_ns);
    let end = history.len();
    let n = end.checked_sub(start)?;
    let latest = history.latest()?;
    let segment_ns = (p.min_segment_ms * 1e6) as u64;
    if n < 8 || latest.sample_ns.saturating_sub(history.get(start)?.sample_ns) < 2 * segment_ns {
        return None;
    }
    // Positions relative to the first sample (keeps the sums well conditioned).
    let origin = history.get(start)?.tip_pos_m;
    // Pass 1: totals of F_PSM per axis.
    let (mut sy, mut syy) = ([0.0f64; 3], [0.0f64; 3]);
    for i in start..end {
        let s = history.get(i)?;
        if s.flags & kinematic_flags::EFFORT_VALID == 0 {
            return None;
        }
        for a in 0..3 {
            sy[a] += s.f_psm_n[a];
            syy[a] += s.f_psm_n[a] * s.f_psm_n[a];
        }
    }
    let nf = n as f64;
    let sse_const: f64 = (0..3).map(|a| syy[a] - sy[a] * sy[a] / nf).sum();
    // Pass 2, newest to oldest: suffix sums of p, p², p·F, F over the samples at or after the
    // candidate j, which give the hinge regressor h_i = (p_i − p_j)·[i ≥ j] in closed form.
    let (mut p1, mut p2, mut py, mut y1) = ([0.0f64; 3], [0.0f64; 3], [0.0f64; 3], [0.0f64; 3]);
    let first_ns = history.get(start)?.sample_ns;
    let mut best: Option<(f64, u64)> = None;
    for (m, j) in (start..end).rev().enumerate() {
        let s = history.get(j)?;
        let pos: [f64; 3] = std::array::from_fn(|a| s.tip_pos_m[a] - origin[a]);
        for a in 0..3 {
            p1[a] += pos[a];
            p2[a] += pos[a] * pos[a];
            py[a] += pos[a] * s.f_psm_n[a];
            y1[a] += s.f_psm_n[a];
        }
        let count = (m + 1) as f64;
        if s.sample_ns < first_ns + segment_ns || latest.sample_ns < s.sample_ns + segment_ns {
            continue;
        }
        let mut reduction = 0.0;
        for a in 0..3 {
            let sh = p1[a] - count * pos[a];
            let shh = p2[a] - 2.0 * pos[a] * p1[a] + count * pos[a] * pos[a];
            let shy = py[a] - pos[a] * y1[a];
            let var_h = shh - sh * sh / nf;
            let cov = shy - sh * sy[a] / nf;
            // Stiffness is positive (`F = k·s`, k > 0): a falling slope is not contact.
            if var_h > 1e-18 && cov > 0.0 {
                reduction += cov * cov / var_h;
            }
        }
        if best.is_none_or(|(r, _)| reduction > r) {
            best = Some((reduction, s.sample_ns));
        }
    }
    let (reduction, onset_ns) = best?;
    let dof = (3.0 * nf - 9.0).max(1.0);
    let residual_var = ((sse_const - reduction) / dof).max(1e-12);
    let significance = reduction / residual_var;
    (significance >= p.min_significance).then_some(RefinedOnset { onset_ns, significance })
}

/// ‖mean F_PSM over the newest `min_segment_ms` − mean F_PSM over the `min_segment_ms` before
/// `onset_ns`‖: how much the robot's effort rose since a change point. `None` when either span
/// holds no sample. Hot-path safe: no allocation, O(span).
pub fn effort_rise_n(history: &KinematicHistory, onset_ns: u64, p: &OnsetParams) -> Option<f64> {
    let span_ns = (p.min_segment_ms * 1e6) as u64;
    let mean = |from_ns: u64, to_ns: u64| -> Option<[f64; 3]> {
        let (mut sum, mut n) = ([0.0f64; 3], 0usize);
        for i in history.lower_bound(from_ns)..history.len() {
            let s = history.get(i)?;
            if s.sample_ns > to_ns {
                break;
            }
            for (acc, f) in sum.iter_mut().zip(s.f_psm_n) {
                *acc += f;
            }
            n += 1;
        }
        (n > 0).then(|| sum.map(|x| x / n as f64))
    };
    let newest_ns = history.latest()?.sample_ns;
    let before = mean(onset_ns.saturating_sub(span_ns), onset_ns)?;
    let after = mean(newest_ns.saturating_sub(span_ns), newest_ns)?;
    let d: [f64; 3] = std::array::from_fn(|a| after[a] - before[a]);
    Some((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimation::history::KinSample;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    const MS: u64 = 1_000_000;

    /// Descends at 10 mm/s onto a 300 N/m surface touched at `touch_ms`; F_PSM = offset + k·depth
    /// + noise.
    fn press(touch_ms: u64, noise_n: f64, seed: u64) -> KinematicHistory {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, noise_n.max(1e-12)).unwrap();
        let mut h = KinematicHistory::with_capacity(4096);
        for i in 0..400u64 {
            let t = i * MS;
            let z = -0.01 * (i as f64 * 1e-3);
            let depth = (t.saturating_sub(touch_ms * MS)) as f64 * 1e-9 * 0.01;
            let f = [
                0.05 + noise.sample(&mut rng),
                -0.03 + noise.sample(&mut rng),
                0.1 - 300.0 * depth + noise.sample(&mut rng),
            ];
            h.push(KinSample {
                sample_ns: t,
                tip_pos_m: [0.0, 0.0, z],
                desired_pos_m: [0.0, 0.0, z],
                f_psm_n: f,
                sensor_force_n: None,
                flags: kinematic_flags::MEASURED_VALID | kinematic_flags::EFFORT_VALID,
            })
            .unwrap();
        }
        h
    }

    #[test]
    fn finds_the_touch_within_a_few_ms_despite_effort_noise() {
        let p = OnsetParams::default();
        for (seed, touch) in [(1, 200), (2, 240), (3, 310)] {
            let h = press(touch, 0.04, seed);
            let r = refine_onset(&h, 150 * MS, &p).expect("a significant change point");
            let err_ms = (r.onset_ns as f64 - (touch * MS) as f64) / 1e6;
            assert!(err_ms.abs() <= 6.0, "touch {touch} ms: found {} ms ({err_ms} ms off)", r.onset_ns / MS);
        }
    }

    #[test]
    fn no_change_in_the_effort_is_no_refinement() {
        // Touch after the end of the history: F_PSM is only noise.
        let h = press(10_000, 0.04, 4);
        assert_eq!(refine_onset(&h, 100 * MS, &OnsetParams::default()), None);
        // Too little history after the search start.
        let h = press(200, 0.04, 5);
        assert_eq!(refine_onset(&h, 395 * MS, &OnsetParams::default()), None);
        assert_eq!(refine_onset(&KinematicHistory::with_capacity(16), 0, &OnsetParams::default()), None);
    }
}
