//! The contact classifier's probability corrected by the tip's measured height above the tissue
//! ([`super::clearance`]): with `L = logit(p)` and `h` the height in mm (at most
//! [`HEIGHT_CAP_MM`]),
//!
//! `log-odds = L + min(0, Σ_k (weight_k + logit_weight_k · L) · max(h − above_mm_k, 0))`.
//!
//! Why: the classifier judges one crop's appearance. After a release the tool hovers a few
//! millimetres above tissue that still looks touched, and the classifier keeps saying contact at
//! p ≈ 0.6–0.8 for a second or more; the onset veto (`[vision.contact_geometry] free_height_m`)
//! cannot end a contact the classifier still holds. Height is geometry: the further above the
//! tissue, the stronger a frame's evidence against contact must be outweighed, so a doubtful frame
//! at height is published as free while a confident one (a retraction pulling the tissue up, where
//! the tip is far above the undeformed surface) keeps its probability. The correction is never
//! positive: height only ever lowers the probability, and a frame at or below the first hinge,
//! or without a measured height, keeps the classifier's own. The weights are a logistic
//! regression on training/validation frames (`models/calibrate_vision.py`).
//!
//! Pure: no I/O, no clock, no allocation.

use super::contact_filter::logit;

/// The height the hinges stop growing at (mm): a measured height beyond it (a plane fitted on
/// the wrong surface) adds no more evidence than a tool this far above the tissue.
pub const HEIGHT_CAP_MM: f64 = 20.0;

/// The most hinges a model holds.
pub const MAX_HINGES: usize = 8;

/// One hinge of the correction.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct HeightHinge {
    /// Where the hinge starts (mm above the tissue).
    pub above_mm: f64,
    /// Log-odds per mm above `above_mm`.
    pub weight_per_mm: f64,
    /// Log-odds per mm above `above_mm` per unit of the classifier's logit.
    pub logit_weight_per_mm: f64,
}

/// The calibrated correction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeightEvidence {
    hinges: [HeightHinge; MAX_HINGES],
    len: usize,
}

impl HeightEvidence {
    /// None for no hinges or more than [`MAX_HINGES`] (the config's validation says which).
    pub fn new(hinges: &[HeightHinge]) -> Option<Self> {
        if hinges.is_empty() || hinges.len() > MAX_HINGES {
            return None;
        }
        let mut all = [HeightHinge::default(); MAX_HINGES];
        all[..hinges.len()].copy_from_slice(hinges);
        Some(Self { hinges: all, len: hinges.len() })
    }

    /// The corrected probability of a frame whose classifier said `p` with the tip `height_m`
    /// above the tissue. Hot path: a few flops per hinge.
    pub fn probability(&self, p: f64, height_m: f64) -> f64 {
        if !height_m.is_finite() || !p.is_finite() {
            return p;
        }
        let l = logit(p);
        let h_mm = (height_m * 1000.0).min(HEIGHT_CAP_MM);
        let correction: f64 = self.hinges[..self.len]
            .iter()
            .map(|k| (k.weight_per_mm + k.logit_weight_per_mm * l) * (h_mm - k.above_mm).max(0.0))
            .sum();
        if correction >= 0.0 {
            return p;
        }
        1.0 / (1.0 + (-(l + correction)).exp())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The silicone calibration's shape: a penalty per mm above 2 mm that a confident logit
    /// offsets.
    fn model() -> HeightEvidence {
        HeightEvidence::new(&[
            HeightHinge { above_mm: 2.0, weight_per_mm: -1.26, logit_weight_per_mm: 0.55 },
            HeightHinge { above_mm: 4.0, weight_per_mm: 0.02, logit_weight_per_mm: 0.11 },
        ])
        .unwrap()
    }

    #[test]
    fn a_doubtful_frame_at_height_becomes_free_a_confident_one_and_a_low_one_keep_their_probability() {
        let m = model();
        // Hovering 8 mm above the tissue at p = 0.7 (the classifier after a release): free.
        assert!(m.probability(0.7, 0.008) < 0.1, "{}", m.probability(0.7, 0.008));
        // A retraction 12 mm up with a confident classifier: unchanged (the correction would be
        // positive and is not applied).
        assert_eq!(m.probability(0.995, 0.012), 0.995);
        // At or below the first hinge, or pressing in: the classifier's own.
        assert_eq!(m.probability(0.7, 0.0019), 0.7);
        assert_eq!(m.probability(0.3, -0.003), 0.3);
        // Never raised, whatever the height.
        for h_mm in 0..40 {
            for p in [0.01, 0.3, 0.5, 0.7, 0.9, 0.999] {
                assert!(m.probability(p, h_mm as f64 * 1e-3) <= p);
            }
        }
    }

    #[test]
    fn the_height_is_capped_and_a_missing_or_broken_value_changes_nothing() {
        let m = model();
        assert_eq!(m.probability(0.6, 0.020), m.probability(0.6, 0.5));
        assert_eq!(m.probability(0.6, f64::NAN), 0.6);
        assert_eq!(m.probability(0.6, f64::INFINITY), 0.6);
        assert!(m.probability(f64::NAN, 0.01).is_nan());
        // Saturated probabilities give finite results.
        assert!(m.probability(0.0, 0.01).is_finite() && m.probability(1.0, 0.01).is_finite());
    }

    #[test]
    fn a_model_needs_one_to_max_hinges() {
        assert!(HeightEvidence::new(&[]).is_none());
        assert!(HeightEvidence::new(&[HeightHinge::default(); MAX_HINGES + 1]).is_none());
        assert!(HeightEvidence::new(&[HeightHinge::default(); MAX_HINGES]).is_some());
    }
}
