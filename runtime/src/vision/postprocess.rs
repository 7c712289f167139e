//! The per-frame steps after the models, in the vision service and in `haptics eval` alike:
//! the contact filter over the classifier's probability and, with `[vision.position] source =
//! "triangulation"`, the triangulated tip (its keypoints' right-view points refined by window
//! matching, [`super::stereo_match`]), normalised by the session's range ([`SessionRange`]), in
//! place of the learned position; and, with `[vision.contact_geometry]`, the tip's height above
//! the tissue correcting the contact probability ([`super::height_evidence`]) and vetoing
//! contact onsets. Pure; no allocation per frame.

use super::contact_filter::{ContactFilter, ContactFilterParams};
use super::height_evidence::HeightEvidence;
use super::preprocess::View;
use super::stereo::{PositionBox, SessionRange, StereoCalibration};
use super::stereo_match::{MatchParams, StereoMatcher, match_tip_keypoints};
use crate::contract::{VisionEstimate, vision_flags};

/// The probability at which a frame says contact (the eval's cut; the estimator's hysteresis
/// band 0.4–0.6 is around it).
const CONTACT_CUT: f32 = 0.5;

/// What the configured sources replaced (for the eval's side-by-side scores).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RawValues {
    /// The classifier's probability before the filter.
    pub contact_probability: Option<f64>,
    /// The position model's output.
    pub model_position: Option<[f64; 3]>,
    /// The triangulated tip in the base frame (m), when a calibration was given.
    pub tip_m: Option<[f64; 3]>,
    /// The triangulated tip normalised live (what `triangulate` publishes), whatever the source.
    pub tip_normalised: Option<[f64; 3]>,
    /// The triangulated tip's height above the tissue (m, [`super::clearance`]), with
    /// `[vision.contact_geometry]` on, window matching and a confident pivot.
    pub tip_height_m: Option<f64>,
    /// `[vision.contact_geometry]` published this frame as no contact.
    pub contact_vetoed: bool,
}

/// The stereo pair the estimate came from, for window matching.
#[derive(Debug, Clone, Copy)]
pub struct StereoViews<'a> {
    pub left: View<'a>,
    pub right: View<'a>,
}

/// How the published triangulated position is made.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionSettings {
    /// Publish the triangulated position (else the model's).
    pub triangulate: bool,
    pub position_box: PositionBox,
    /// Slide and widen the box to the session's positions, medians over this many frames.
    pub session_median_frames: Option<usize>,
    /// The box is offsets from the session's first position.
    pub box_relative_to_start: bool,
    pub matching: Option<MatchParams>,
}

/// The filter's state and the position settings.
#[derive(Debug, Clone)]
pub struct PostProcess {
    filter: Option<ContactFilter>,
    demo_id: Option<u32>,
    triangulate: bool,
    position_box: PositionBox,
    session_range: Option<SessionRange>,
    matcher: Option<StereoMatcher>,
    min_keypoint_score: f32,
    /// `[vision.contact_geometry] free_height_m`.
    free_height_m: Option<f64>,
    /// `[vision.contact_geometry] height_evidence`.
    height_evidence: Option<HeightEvidence>,
    /// The last published valid contact said contact (the veto acts only on onsets).
    in_contact: bool,
}

impl PostProcess {
    /// `free_height_m`, `height_evidence`: `[vision.contact_geometry]` (None: off).
    pub fn new(
        filter: Option<ContactFilterParams>,
        position: PositionSettings,
        min_keypoint_score: f32,
        free_height_m: Option<f64>,
        height_evidence: Option<HeightEvidence>,
    ) -> Self {
        Self {
            filter: filter.map(ContactFilter::new),
            demo_id: None,
            triangulate: position.triangulate,
            position_box: position.position_box,
            session_range: position
                .session_median_frames
                .map(|n| SessionRange::new(position.position_box, position.box_relative_to_start, n)),
            matcher: position.matching.map(StereoMatcher::new),
            min_keypoint_score,
            free_height_m,
            height_evidence,
            in_contact: false,
        }
    }

    /// Applies the steps to an estimate the pipeline filled. A new `demo_id` (the twin's next
    /// demonstration, a new replay) restarts the filter. `calibration` is the current stereo
    /// calibration (None: no triangulation; with `triangulate` the position is then invalid);
    /// `views` the frame, for window matching (None: the detected keypoints are triangulated).
    pub fn apply(
        &mut self,
        est: &mut VisionEstimate,
        calibration: Option<&StereoCalibration>,
        views: Option<StereoViews>,
    ) -> RawValues {
        let mut raw = RawValues {
            contact_probability: est.has(vision_flags::CONTACT_VALID).then_some(est.contact_probability as f64),
            model_position: est.has(vision_flags::POSITION_VALID).then(|| est.normalised_position.map(f64::from)),
            ..RawValues::default()
        };
        if self.demo_id != Some(est.demo_id) {
            self.demo_id = Some(est.demo_id);
            if let Some(f) = self.filter.as_mut() {
                f.reset();
            }
            if let Some(r) = self.session_range.as_mut() {
                r.reset();
            }
            self.in_contact = false;
        }
        if let Some(f) = self.filter.as_mut() {
            match f.update(est.frame_capture_ns, raw.contact_probability) {
                Some(p) => est.contact_probability = p as f32,
                None => est.flags &= !vision_flags::CONTACT_VALID,
            }
        }
        if let Some(c) = calibration {
            let keypoints = match (self.matcher.as_mut(), views) {
                (Some(matcher), Some(v)) => {
                    match_tip_keypoints(matcher, c, &v.left, &v.right, &est.keypoints, self.min_keypoint_score)
                        .keypoints
                }
                _ => est.keypoints,
            };
            raw.tip_m = c.tip_m(&keypoints, self.min_keypoint_score);
            if let (Some(tip), Some(matcher), Some(v)) = (raw.tip_m, self.matcher.as_mut(), views)
                && (self.free_height_m.is_some() || self.height_evidence.is_some())
                && let Some(pivot_px) = super::clearance::pivot_left_px(&keypoints, self.min_keypoint_score)
            {
                raw.tip_height_m = super::clearance::tip_height_m(matcher, c, &v.left, &v.right, tip, pivot_px);
            }
        }
        if let (Some(model), Some(h)) = (self.height_evidence.as_ref(), raw.tip_height_m)
            && est.has(vision_flags::CONTACT_VALID)
        {
            est.contact_probability = model.probability(f64::from(est.contact_probability), h) as f32;
        }
        // The veto: a tool clearly above the tissue cannot start touching it, whatever the crop
        // looks like (the classifier's errors on some camera poses). Only onsets: in a pull the
        // tip is above the undeformed surface while in contact.
        if est.has(vision_flags::CONTACT_VALID) {
            let above = matches!((self.free_height_m, raw.tip_height_m), (Some(limit), Some(h)) if h > limit);
            if !self.in_contact && above && est.contact_probability >= CONTACT_CUT {
                est.contact_probability = 0.0;
                raw.contact_vetoed = true;
            }
            self.in_contact = est.contact_probability >= CONTACT_CUT;
        }
        raw.tip_normalised = raw.tip_m.map(|tip| match self.session_range.as_mut() {
            Some(r) => r.normalise(tip),
            None => self.position_box.normalise(tip),
        });
        if self.triangulate {
            est.flags &= !vision_flags::POSITION_VALID;
            est.normalised_position = [0.0; 3];
            if let Some(n) = raw.tip_normalised.filter(|n| n.iter().all(|v| v.is_finite())) {
                est.normalised_position = n.map(|v| v as f32);
                est.flags |= vision_flags::POSITION_VALID;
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

    fn settings(triangulate: bool) -> PositionSettings {
        PositionSettings {
            triangulate,
            position_box: BOX,
            session_median_frames: Some(5),
            box_relative_to_start: false,
            matching: None,
        }
    }

    #[test]
    fn the_filter_restarts_at_a_new_demonstration() {
        let mut post = PostProcess::new(Some(params()), settings(false), 0.5, None, None);
        for i in 0..30 {
            let mut e = estimate(1, i * 33_333_333, 0.99);
            post.apply(&mut e, None, None);
        }
        // Mid-contact in demo 1, one low frame stays "in contact" …
        let mut e = estimate(1, 30 * 33_333_333, 0.2);
        assert_eq!(post.apply(&mut e, None, None).contact_probability, Some(0.2f32 as f64));
        assert!(e.contact_probability > 0.5);
        // … but the same frame opening demo 2 starts from the prior.
        let mut e = estimate(2, 0, 0.2);
        post.apply(&mut e, None, None);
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
        let mut post = PostProcess::new(None, settings(true), 0.5, None, None);
        let mut with_cal = e;
        let raw = post.apply(&mut with_cal, Some(&cal), None);
        assert_eq!(raw.model_position, Some([0.3f32 as f64; 3]));
        assert!(with_cal.has(vision_flags::POSITION_VALID));
        assert!(
            with_cal.normalised_position.iter().all(|v| (v - 0.5).abs() < 1e-4),
            "{:?}",
            with_cal.normalised_position
        );
        let mut without = e;
        post.apply(&mut without, None, None);
        assert!(!without.has(vision_flags::POSITION_VALID));
    }
}
