//! The per-frame steps after the models, in the vision service and in `haptics eval` alike:
//! the contact filter over the classifier's probability and, with `[vision.position] source =
//! "triangulation"`, the triangulated, box-normalised tip in place of the learned position.
//! Pure; no allocation.

use super::contact_filter::{ContactFilter, ContactFilterParams};
use super::stereo::{PositionBox, StereoCalibration};
use crate::contract::{VisionEstimate, vision_flags};

/// What the configured sources replaced (for the eval's side-by-side scores).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RawValues {
    /// The classifier's probability before the filter.
    pub contact_probability: Option<f64>,
    /// The position model's output.
    pub model_position: Option<[f64; 3]>,
    /// The triangulated tip in the base frame (m), when a calibration was given.
    pub tip_m: Option<[f64; 3]>,
}

/// The filter's state and the position settings.
#[derive(Debug, Clone)]
pub struct PostProcess {
    filter: Option<ContactFilter>,
    demo_id: Option<u32>,
    triangulate: bool,
    position_box: PositionBox,
    min_keypoint_score: f32,
}

impl PostProcess {
    /// `triangulate`: publish the triangulated position (else the model's).
    pub fn new(
        filter: Option<ContactFilterParams>,
        triangulate: bool,
        position_box: PositionBox,
        min_keypoint_score: f32,
    ) -> Self {
        Self { filter: filter.map(ContactFilter::new), demo_id: None, triangulate, position_box, min_keypoint_score }
    }

    /// Applies the steps to an estimate the pipeline filled. A new `demo_id` (the twin's next
    /// demonstration, a new replay) restarts the filter. `calibration` is the current stereo
    /// calibration (None: no triangulation; with `triangulate` the position is then invalid).
    pub fn apply(&mut self, est: &mut VisionEstimate, calibration: Option<&StereoCalibration>) -> RawValues {
        let mut raw = RawValues {
            contact_probability: est.has(vision_flags::CONTACT_VALID).then_some(est.contact_probability as f64),
            model_position: est.has(vision_flags::POSITION_VALID).then(|| est.normalised_position.map(f64::from)),
            tip_m: None,
        };
        if self.demo_id != Some(est.demo_id) {
            self.demo_id = Some(est.demo_id);
            if let Some(f) = self.filter.as_mut() {
                f.reset();
            }
        }
        if let Some(f) = self.filter.as_mut() {
            match f.update(est.frame_capture_ns, raw.contact_probability) {
                Some(p) => est.contact_probability = p as f32,
                None => est.flags &= !vision_flags::CONTACT_VALID,
            }
        }
        raw.tip_m = calibration.and_then(|c| c.tip_m(&est.keypoints, self.min_keypoint_score));
        if self.triangulate {
            est.flags &= !vision_flags::POSITION_VALID;
            est.normalised_position = [0.0; 3];
            if let Some(tip) = raw.tip_m {
                let n = self.position_box.normalise(tip);
                if n.iter().all(|v| v.is_finite()) {
                    est.normalised_position = n.map(|v| v as f32);
                    est.flags |= vision_flags::POSITION_VALID;
                }
            }
        }
        raw
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract::Keypoint;
    use crate::vision::stereo::PinholeView;

    use crate::vision::contact_filter::tests::params;

    fn estimate(demo_id: u32, t_ns: u64, p: f32) -> VisionEstimate {
        VisionEstimate {
            demo_id,
            frame_capture_ns: t_ns,
            contact_probability: p,
            flags: vision_flags::CONTACT_VALID,
            ..Default::default()
        }
    }

    const BOX: PositionBox = PositionBox { min_m: [-0.01, -0.01, -0.01], max_m: [0.01, 0.01, 0.01] };

    #[test]
    fn the_filter_restarts_at_a_new_demonstration() {
        let mut post = PostProcess::new(Some(params()), false, BOX, 0.5);
        for i in 0..30 {
            let mut e = estimate(1, i * 33_333_333, 0.99);
            post.apply(&mut e, None);
        }
        // Mid-contact in demo 1, one low frame stays "in contact" …
        let mut e = estimate(1, 30 * 33_333_333, 0.2);
        assert_eq!(post.apply(&mut e, None).contact_probability, Some(0.2f32 as f64));
        assert!(e.contact_probability > 0.5);
        // … but the same frame opening demo 2 starts from the prior.
        let mut e = estimate(2, 0, 0.2);
        post.apply(&mut e, None);
        assert!(e.contact_probability < 0.5);
    }

    #[test]
    fn triangulation_replaces_the_model_position_or_leaves_it_invalid() {
        let rotation = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]];
        let view = |x: f64| PinholeView {
            centre_m: [x, -0.1, 0.0],
            rotation,
            focal_px: [720.0; 2],
            principal_px: [480.0, 270.0],
        };
        let cal = StereoCalibration { left: view(-0.0025), right: view(0.0025) };
        let mut e =
            VisionEstimate { normalised_position: [0.3; 3], flags: vision_flags::POSITION_VALID, ..Default::default() };
        // Every keypoint at the origin: left u = 480 + 720·0.0025/0.1 = 498, right 462.
        for k in 0..8 {
            e.keypoints[k] = Keypoint { u_px: 498.0, v_px: 270.0, score: 0.9 };
            e.keypoints[8 + k] = Keypoint { u_px: 462.0, v_px: 270.0, score: 0.9 };
        }
        let mut post = PostProcess::new(None, true, BOX, 0.5);
        let mut with_cal = e;
        let raw = post.apply(&mut with_cal, Some(&cal));
        assert_eq!(raw.model_position, Some([0.3f32 as f64; 3]));
        assert!(with_cal.has(vision_flags::POSITION_VALID));
        assert!(
            with_cal.normalised_position.iter().all(|v| (v - 0.5).abs() < 1e-4),
            "{:?}",
            with_cal.normalised_position
        );
        let mut without = e;
        post.apply(&mut without, None);
        assert!(!without.has(vision_flags::POSITION_VALID));
    }
}
