//! Contact labels of the twin's video frames: the ground truth (‖F_sensor‖ > 0.2 N, via
//! `estimation::contact::sensor_in_contact`) and simulated crowd labels like the paper's
//! Mechanical Turk labels: five labelers per labelled image whose mistakes concentrate near
//! contact transitions, averaged. Labelers judge what they see (the tool touching or holding the
//! tissue), not the sensor, so on plastic tissue (grasped, nearly no force) they say "contact"
//! where the sensor does not, as the paper observed.
//!
//! Which frames carry labels is the scenario's `[labels]` (`LabelSpec`); its defaults are the
//! paper's downsampling: contact labels on every 45th frame of the first 3000 frames of a
//! demonstration, position labels on every 10th frame. Deterministic from a seed.

use crate::twin::scenario::{LabelSpec, mix_seed};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Camera frame rate of the twin.
pub const FRAME_RATE_HZ: u64 = 30;
/// Labelers per labelled image.
pub const LABELERS: usize = 5;
/// A labeler's error probability far from any contact transition.
pub const BASE_ERROR_PROBABILITY: f64 = 0.03;
/// Extra error probability right at a transition (fades with a Gaussian in time).
pub const TRANSITION_ERROR_PROBABILITY: f64 = 0.40;
/// Time scale of that fade.
pub const TRANSITION_WIDTH_S: f64 = 0.2;

/// Capture time of frame `index` since the demonstration start (30 Hz).
pub fn frame_time_ns(index: usize) -> u64 {
    index as u64 * 1_000_000_000 / FRAME_RATE_HZ
}

/// Frames of a demonstration (`n_frames` long) that get contact labels.
pub fn contact_label_frames(spec: &LabelSpec, n_frames: usize) -> impl Iterator<Item = usize> {
    (0..n_frames.min(spec.contact_prefix_frames)).step_by(spec.contact_stride_frames.max(1))
}

/// Frames that get position labels.
pub fn position_label_frames(spec: &LabelSpec, n_frames: usize) -> impl Iterator<Item = usize> {
    (0..n_frames).step_by(spec.position_stride_frames.max(1))
}

/// The five votes on one image and their mean (the training label).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CrowdLabel {
    /// Each labeler's "in contact" answer.
    pub votes: [bool; LABELERS],
    /// Share of "in contact" votes, in [0, 1].
    pub mean: f64,
}

/// A labeler's error probability at `distance_s` from the nearest visible contact transition.
pub fn error_probability(distance_s: f64) -> f64 {
    let x = distance_s / TRANSITION_WIDTH_S;
    BASE_ERROR_PROBABILITY + TRANSITION_ERROR_PROBABILITY * (-x * x).exp()
}

/// Crowd labels for `frames` of one demonstration, given the visible contact of every frame.
/// Each image's votes depend only on `(seed, frame)`, so the labels do not change with which
/// other frames are labelled.
pub fn crowd_labels(visible_contact: &[bool], frames: &[usize], seed: u64) -> Vec<CrowdLabel> {
    let transitions: Vec<usize> =
        (1..visible_contact.len()).filter(|&i| visible_contact[i] != visible_contact[i - 1]).collect();
    let period_s = 1.0 / FRAME_RATE_HZ as f64;
    frames
        .iter()
        .filter_map(|&f| {
            let truth = *visible_contact.get(f)?;
            // Distance to the nearest transition (a transition at i sits between frames i−1 and i).
            let nearest =
                transitions.iter().map(|&t| (f as f64 - (t as f64 - 0.5)).abs()).fold(f64::INFINITY, f64::min);
            let p = error_probability(nearest * period_s);
            let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(seed, f as u64 + 0xC0));
            let votes: [bool; LABELERS] = std::array::from_fn(|_| truth ^ rng.random_bool(p.clamp(0.0, 1.0)));
            let mean = votes.iter().filter(|v| **v).count() as f64 / LABELERS as f64;
            Some(CrowdLabel { votes, mean })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Alternating 3 s contact / 3 s free, 60 s.
    fn square_wave() -> Vec<bool> {
        (0..1800).map(|f| (f / 90) % 2 == 1).collect()
    }

    #[test]
    fn labels_are_the_mean_of_five_votes_and_deterministic() {
        let contact = square_wave();
        let frames: Vec<usize> = (0..1800).collect();
        let a = crowd_labels(&contact, &frames, 7);
        assert_eq!(a, crowd_labels(&contact, &frames, 7));
        assert_ne!(a, crowd_labels(&contact, &frames, 8));
        for l in &a {
            assert_eq!(l.mean, l.votes.iter().filter(|v| **v).count() as f64 / 5.0);
        }
        // Labels of a frame do not depend on which other frames are labelled.
        assert_eq!(crowd_labels(&contact, &[500], 7)[0], a[500]);
    }

    #[test]
    fn errors_concentrate_near_contact_transitions() {
        let contact = square_wave();
        let frames: Vec<usize> = (0..1800).collect();
        let labels = crowd_labels(&contact, &frames, 11);
        let (mut near, mut near_n, mut far, mut far_n) = (0usize, 0usize, 0usize, 0usize);
        for (f, l) in labels.iter().enumerate() {
            let wrong = l.votes.iter().filter(|v| **v != contact[f]).count();
            let phase = f % 90;
            if phase <= 3 || phase >= 87 {
                near += wrong;
                near_n += LABELERS;
            } else if (30..60).contains(&phase) {
                far += wrong;
                far_n += LABELERS;
            }
        }
        let (near, far) = (near as f64 / near_n as f64, far as f64 / far_n as f64);
        assert!(near > 0.25 && far < 0.06 && near > 5.0 * far, "error rate near {near:.3}, far {far:.3}");
    }

    #[test]
    fn downsampling_follows_the_paper() {
        let c: Vec<usize> = contact_label_frames(&LabelSpec::default(), 5000).collect();
        assert_eq!(c.len(), 3000 / 45 + 1);
        assert!(c.iter().all(|f| f % 45 == 0 && *f < 3000));
        assert_eq!(position_label_frames(&LabelSpec::default(), 95).count(), 10);
        assert_eq!(frame_time_ns(30), 1_000_000_000);
    }
}
