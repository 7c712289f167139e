//! A causal two-state (free / in contact) forward filter over the contact classifier's per-frame
//! probability: an HMM whose state switches as a continuous-time Markov chain (onset and release
//! rates per second, so the filter is the same at any frame rate or stride) and whose per-frame
//! evidence (log-likelihood ratio) is linear in the classifier's logit, `scale·logit + offset`
//! (logistic calibration: monotone, unlike per-state Gaussians of unequal width). Each frame
//! costs a few flops.
//!
//! Why: a frame-by-frame threshold flips on single-frame errors; contact lasts seconds, so one
//! confident frame against the current state is weak evidence. The per-frame evidence is bounded
//! (`max_evidence`) so that one outlier never outweighs the prior, and a run of consistent frames
//! switches the state within a frame or two. All parameters come from training/validation frames
//! (`models/calibrate_vision.py`, at several frame rates), never from test data.
//!
//! Pure: time is the frame's capture stamp, passed in.

/// Parameters (config `[vision.contact_filter]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactFilterParams {
    /// Free → contact switching rate (1/s).
    pub onset_rate_per_s: f64,
    /// Contact → free switching rate (1/s).
    pub release_rate_per_s: f64,
    /// Evidence per unit of the classifier's logit.
    pub logit_scale: f64,
    /// Evidence at logit 0 (nats).
    pub logit_offset: f64,
    /// Bound on one frame's log-likelihood ratio (nats).
    pub max_evidence: f64,
}

/// Probabilities are clamped into [P_FLOOR, 1 − P_FLOOR] before the logit, so a saturated f32
/// softmax (exactly 0 or 1) gives a finite logit (±13.8).
const P_FLOOR: f64 = 1e-6;

/// The filter's state across frames of one demonstration / session.
#[derive(Debug, Clone)]
pub struct ContactFilter {
    params: ContactFilterParams,
    /// Log-odds of contact after the last frame.
    log_odds: f64,
    last_capture_ns: Option<u64>,
}

/// The log-odds of `p`, clamped so that a saturated probability stays finite (also the height
/// evidence's, [`super::height_evidence`]).
pub(crate) fn logit(p: f64) -> f64 {
    let p = p.clamp(P_FLOOR, 1.0 - P_FLOOR);
    (p / (1.0 - p)).ln()
}

impl ContactFilter {
    pub fn new(params: ContactFilterParams) -> Self {
        let mut f = Self { params, log_odds: 0.0, last_capture_ns: None };
        f.reset();
        f
    }

    /// Forgets the history (a new demonstration, a new session): back to the stationary prior.
    pub fn reset(&mut self) {
        let p = self.params.onset_rate_per_s / (self.params.onset_rate_per_s + self.params.release_rate_per_s);
        self.log_odds = logit(p);
        self.last_capture_ns = None;
    }

    /// The prior probability of contact at `capture_ns` from the last posterior (the Markov step).
    fn predict(&mut self, capture_ns: u64) -> f64 {
        let p = 1.0 / (1.0 + (-self.log_odds).exp());
        let dt_s = match self.last_capture_ns {
            // A frame stamped before the last one (a restarted source) gets no time step.
            Some(last) => capture_ns.saturating_sub(last) as f64 * 1e-9,
            None => 0.0,
        };
        self.last_capture_ns = Some(capture_ns.max(self.last_capture_ns.unwrap_or(0)));
        // The two-state chain's exact transition over dt: the belief relaxes towards the
        // stationary probability at the summed rate. (Per-direction switching probabilities
        // `1 − e^{−λ·dt}` instead let fast rates over a long step flip the belief's side, and the
        // filter alternated frame to frame at 10 Hz.)
        let (on, off) = (self.params.onset_rate_per_s, self.params.release_rate_per_s);
        let stationary = on / (on + off);
        stationary + (p - stationary) * (-(on + off) * dt_s).exp()
    }

    /// One frame: `probability` is the classifier's output, or None when the frame had no valid
    /// contact estimate (then only time advances). Returns the filtered probability of contact
    /// when the frame had one.
    pub fn update(&mut self, capture_ns: u64, probability: Option<f64>) -> Option<f64> {
        let prior = self.predict(capture_ns);
        self.log_odds = logit(prior);
        let p = probability.filter(|p| p.is_finite())?;
        let x = logit(p);
        let evidence = self.params.logit_scale * x + self.params.logit_offset;
        let bound = self.params.max_evidence;
        self.log_odds += evidence.clamp(-bound, bound);
        // Keeps the state recoverable: a posterior pinned at 0 or 1 would need unbounded evidence.
        self.log_odds = self.log_odds.clamp(logit(0.0), logit(1.0));
        Some(1.0 / (1.0 + (-self.log_odds).exp()))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    const FRAME_NS: u64 = 33_333_333;

    /// Neutral filter parameters the vision tests share.
    pub(crate) fn params() -> ContactFilterParams {
        ContactFilterParams {
            onset_rate_per_s: 0.2,
            release_rate_per_s: 0.2,
            logit_scale: 1.0,
            logit_offset: 0.0,
            max_evidence: 4.0,
        }
    }

    fn run(f: &mut ContactFilter, ps: &[Option<f64>]) -> Vec<Option<f64>> {
        ps.iter().enumerate().map(|(i, p)| f.update(i as u64 * FRAME_NS, *p)).collect()
    }

    #[test]
    fn a_single_wrong_frame_does_not_flip_a_settled_state() {
        let mut f = ContactFilter::new(params());
        let mut ps = vec![Some(0.02); 30];
        ps.push(Some(0.99));
        ps.extend([Some(0.02); 5]);
        let out = run(&mut f, &ps);
        assert!(out.iter().all(|p| p.is_some_and(|p| p < 0.5)), "{out:?}");
    }

    #[test]
    fn consistent_frames_switch_within_two_frames_both_ways() {
        let mut f = ContactFilter::new(params());
        let mut ps = vec![Some(0.02); 30];
        ps.extend([Some(0.98); 30]);
        ps.extend([Some(0.02); 30]);
        let out: Vec<bool> = run(&mut f, &ps).into_iter().map(|p| p.is_some_and(|p| p > 0.5)).collect();
        let onset = out.iter().position(|&c| c).unwrap();
        let release = 45 + out[45..].iter().position(|&c| !c).unwrap();
        assert!((30..=31).contains(&onset), "onset at frame {onset}");
        assert!((60..=61).contains(&release), "release at frame {release}");
    }

    #[test]
    fn invalid_frames_advance_time_towards_the_prior_and_give_no_value() {
        let mut f = ContactFilter::new(params());
        let mut ps = vec![Some(0.99); 20];
        ps.extend([None; 300]);
        ps.push(Some(0.5));
        let out = run(&mut f, &ps);
        assert!(out[20..320].iter().all(Option::is_none));
        // 10 s without evidence at 0.2/s both ways: the belief is back near the stationary 0.5,
        // and an uninformative frame (logit 0, between the emission means) keeps it there.
        let last = out[320].unwrap();
        assert!((last - 0.5).abs() < 0.05, "{last}");
    }

    #[test]
    fn a_steady_classifier_gives_a_steady_output_at_any_frame_rate() {
        // Fast rates (as a calibration may choose) and frames 100 ms apart (10 Hz, a dropped-frame
        // camera): the belief relaxes towards the stationary probability but never crosses it, so
        // a steady input settles, with no frame-to-frame alternation.
        let p = ContactFilterParams { onset_rate_per_s: 10.0, release_rate_per_s: 15.0, max_evidence: 1.0, ..params() };
        for step_ns in [FRAME_NS, 3 * FRAME_NS, 10 * FRAME_NS] {
            let mut f = ContactFilter::new(p);
            let out: Vec<f64> = (0..40).map(|i| f.update(i * step_ns, Some(0.99)).unwrap()).collect();
            let tail = &out[20..];
            let (lo, hi) = tail.iter().fold((1.0f64, 0.0f64), |(lo, hi), &v| (lo.min(v), hi.max(v)));
            assert!(hi - lo < 1e-9, "step {step_ns} ns: {tail:?}");
            assert!(tail[0] > 0.5, "step {step_ns} ns: steady contact evidence reads as contact ({})", tail[0]);
        }
    }

    #[test]
    fn saturated_and_non_finite_probabilities_stay_finite() {
        let mut f = ContactFilter::new(params());
        let out = run(&mut f, &[Some(1.0), Some(0.0), Some(f64::NAN), Some(1.0)]);
        assert!(out[0].unwrap().is_finite() && out[1].unwrap().is_finite());
        assert_eq!(out[2], None);
        assert!(out[3].unwrap().is_finite());
    }

    #[test]
    fn reset_returns_to_the_stationary_prior() {
        let p = ContactFilterParams { onset_rate_per_s: 0.1, release_rate_per_s: 0.3, ..params() };
        let mut f = ContactFilter::new(p);
        run(&mut f, &[Some(0.99); 10]);
        f.reset();
        // Logit 0 is evidence 0 at offset 0: the output is the prior 0.1 / 0.4.
        let out = f.update(0, Some(0.5)).unwrap();
        assert!((out - 0.25).abs() < 1e-9, "{out}");
    }
}
