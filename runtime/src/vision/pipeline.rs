//! One stereo frame through the vision models: preprocess both views → keypoint model → decode →
//! (a) crop at the jaw-middle keypoint → contact model, (b) keypoint features → position model.
//!
//! Generic over [`Model`] so that it runs ONNX models in the service and the bench
//! ([`crate::inference::OnnxModel`]) and scripted models in unit tests. Every buffer is
//! allocated in [`Pipeline::new`]; the clock is passed in (`now`), so this module reads none.

use super::decode::{self, DecodeError, HeatmapDecoding};
use super::preprocess::{self, Normalisation, PreprocessError, View};
use super::roi::{self, Rect, RoiTracker};
use crate::contract::CROP_KEYPOINT;
use crate::contract::{KEYPOINTS_PER_VIEW, STEREO_KEYPOINTS, VisionEstimate, vision_flags, vision_stage};

/// An inference engine as the pipeline uses it.
pub trait Model {
    type Error: std::fmt::Display;
    /// Runs on one row-major slice per input.
    fn run(&mut self, inputs: &[&[f32]]) -> Result<(), Self::Error>;
    /// Output `i` of the last run: (shape, values).
    fn output(&self, i: usize) -> (&[usize], &[f32]);
}

/// The keypoint model: input `[2, 3, h, w]`, outputs heatmaps `[2, 8, H, W]`, locref `[2, 16, H, W]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeypointStage {
    /// Network input `[height, width]`.
    pub size: [usize; 2],
    pub normalisation: Normalisation,
    pub stride: f32,
    pub locref_stdev: f32,
}

/// The contact model: input `[1, 3, h, w]` crop; output `[1, 2]` (softmax2) or `[1, 1]` (sigmoid1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactStage {
    /// Crop `[height, width]` in frame pixels.
    pub size: [usize; 2],
    pub normalisation: Normalisation,
    pub two_class: bool,
}

/// What the pipeline runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PipelineParams {
    pub keypoints: KeypointStage,
    pub contact: Option<ContactStage>,
    /// Whether a position model runs (input `[1, 32]`, output `[1, 3]`).
    pub position: bool,
    pub min_keypoint_score: f32,
    /// The crop keypoint's floor for the contact estimate.
    pub min_crop_keypoint_score: f32,
}

/// A frame could not be processed (the estimate carries no valid value then).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PipelineError {
    #[error("preprocessing: {0}")]
    Preprocess(#[from] PreprocessError),
    #[error("{stage} model: {message}")]
    Inference { stage: &'static str, message: String },
    #[error("keypoint decoding: {0}")]
    Decode(#[from] DecodeError),
    #[error("{stage} model output `{what}` has shape {shape:?}, expected {expected}")]
    OutputShape { stage: &'static str, what: &'static str, shape: Vec<usize>, expected: &'static str },
}

/// Why a processed frame lacks a value (for the service's counters).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrameOutcome {
    /// The crop keypoint scored below the floor: contact not estimated.
    pub contact_low_confidence: bool,
    /// The mean keypoint score is below the floor: position not estimated.
    pub position_low_confidence: bool,
    /// A model gave a non-finite value.
    pub non_finite: bool,
    /// The keypoints came from the region of interest (`[vision.roi]`), not the full frame.
    pub keypoints_from_region: bool,
}

/// The models and their preallocated buffers.
pub struct Pipeline<M: Model> {
    params: PipelineParams,
    keypoint_model: M,
    contact_model: Option<M>,
    position_model: Option<M>,
    image_input: Vec<f32>,
    crop_input: Vec<f32>,
    features: [f32; 2 * STEREO_KEYPOINTS],
    /// `[vision.roi]`: the keypoint model at the region's input size, its tracker and input.
    region: Option<(M, RoiTracker)>,
    region_input: Vec<f32>,
}

impl<M: Model> Pipeline<M> {
    /// Builds the pipeline; `contact_model` must be given exactly when `params.contact` is, and
    /// `position_model` exactly when `params.position` is.
    pub fn new(
        params: PipelineParams,
        keypoint_model: M,
        contact_model: Option<M>,
        position_model: Option<M>,
    ) -> Result<Self, String> {
        if params.contact.is_some() != contact_model.is_some() {
            return Err("contact parameters and contact model must come together".into());
        }
        if params.position != position_model.is_some() {
            return Err("position flag and position model must come together".into());
        }
        let [h, w] = params.keypoints.size;
        let crop = params.contact.map_or(0, |c| 3 * c.size[0] * c.size[1]);
        Ok(Self {
            params,
            keypoint_model,
            contact_model,
            position_model,
            image_input: vec![0.0; 2 * 3 * h * w],
            crop_input: vec![0.0; crop],
            features: [0.0; 2 * STEREO_KEYPOINTS],
            region: None,
            region_input: Vec::new(),
        })
    }

    /// Adds keypoints on a region of interest: `model` is the keypoint model at input
    /// `[2, 3, tracker.params().size]`; frames run on it while `tracker` follows the tool.
    pub fn with_region_of_interest(mut self, model: M, tracker: RoiTracker) -> Self {
        let [h, w] = tracker.params().size;
        self.region_input = vec![0.0; 2 * 3 * h * w];
        self.region = Some((model, tracker));
        self
    }

    /// Forgets the tracked tool (a new scene): the next frame's keypoints run on the full frame.
    pub fn reset_region_of_interest(&mut self) {
        if let Some((_, tracker)) = self.region.as_mut() {
            tracker.reset();
        }
    }

    pub fn params(&self) -> &PipelineParams {
        &self.params
    }

    /// Only the preprocessing of both views (the bench's baseline).
    pub fn preprocess(&mut self, left: &View<'_>, right: &View<'_>) -> Result<(), PipelineError> {
        let [h, w] = self.params.keypoints.size;
        let norm = self.params.keypoints.normalisation;
        let (a, b) = self.image_input.split_at_mut(3 * h * w);
        preprocess::downscale_into(left, w, h, &norm, a)?;
        preprocess::downscale_into(right, w, h, &norm, b)?;
        Ok(())
    }

    /// Preprocessing of the two regions (left, right) into the region model's input.
    fn preprocess_regions(
        &mut self,
        left: &View<'_>,
        right: &View<'_>,
        rects: &[Rect; 2],
    ) -> Result<(), PipelineError> {
        let Some((_, tracker)) = self.region.as_ref() else { return Ok(()) };
        let [h, w] = tracker.params().size;
        let norm = self.params.keypoints.normalisation;
        let (a, b) = self.region_input.split_at_mut(3 * h * w);
        preprocess::downscale_into(&roi::sub_view(left, &rects[0]), w, h, &norm, a)?;
        preprocess::downscale_into(&roi::sub_view(right, &rects[1]), w, h, &norm, b)?;
        Ok(())
    }

    /// Processes one stereo frame into `est`: keypoints, contact probability, normalised position,
    /// their validity flags and `stage_ns` (every sub-stage and TOTAL). Values that are not
    /// estimated keep their flag cleared. `now` is the monotonic clock in ns.
    pub fn process(
        &mut self,
        left: &View<'_>,
        right: &View<'_>,
        now: &dyn Fn() -> u64,
        est: &mut VisionEstimate,
    ) -> Result<FrameOutcome, PipelineError> {
        let mut outcome = FrameOutcome::default();
        let t0 = now();
        let regions = self.region.as_ref().and_then(|(_, t)| t.plan(left.width, left.height));
        match regions {
            Some(rects) => self.preprocess_regions(left, right, &rects)?,
            None => self.preprocess(left, right)?,
        }
        let kp = self.params.keypoints;
        let (keypoint_model, input, input_size) = match (regions, self.region.as_mut()) {
            (Some(_), Some((model, tracker))) => (model, &self.region_input, tracker.params().size),
            _ => (&mut self.keypoint_model, &self.image_input, kp.size),
        };
        let t1 = now();
        est.stage_ns[vision_stage::PREPROCESS] = t1 - t0;

        keypoint_model
            .run(&[input])
            .map_err(|e| PipelineError::Inference { stage: "keypoints", message: e.to_string() })?;
        let (hshape, heat) = keypoint_model.output(0);
        let (lshape, locref) = keypoint_model.output(1);
        let (map_h, map_w) = match (hshape, lshape) {
            ([2, k, h, w], [2, k2, h2, w2])
                if *k == KEYPOINTS_PER_VIEW && *k2 == 2 * KEYPOINTS_PER_VIEW && (h, w) == (h2, w2) =>
            {
                (*h, *w)
            }
            ([2, k, _, _], _) if *k == KEYPOINTS_PER_VIEW => {
                return Err(PipelineError::OutputShape {
                    stage: "keypoints",
                    what: "locref",
                    shape: lshape.to_vec(),
                    expected: "[2, 16, H, W] like the heatmaps",
                });
            }
            _ => {
                return Err(PipelineError::OutputShape {
                    stage: "keypoints",
                    what: "heatmaps",
                    shape: hshape.to_vec(),
                    expected: "[2, 8, H, W]",
                });
            }
        };
        let per_view = KEYPOINTS_PER_VIEW * map_h * map_w;
        for (view, full) in [(0, left), (1, right)] {
            // Decoded in the region's frame pixels, then moved into the view's.
            let region: Option<Rect> = regions.map(|r| r[view]);
            let (w, h) = region.map_or((full.width, full.height), |r| (r.width, r.height));
            let decoding = HeatmapDecoding {
                stride: kp.stride,
                locref_stdev: kp.locref_stdev,
                scale: [w as f32 / input_size[1] as f32, h as f32 / input_size[0] as f32],
            };
            decode::decode_heatmaps(
                &heat[view * per_view..][..per_view],
                &locref[2 * view * per_view..][..2 * per_view],
                map_h,
                map_w,
                &decoding,
                &mut est.keypoints[view * KEYPOINTS_PER_VIEW..][..KEYPOINTS_PER_VIEW],
            )?;
            if let Some(r) = region {
                roi::shift(&mut est.keypoints[view * KEYPOINTS_PER_VIEW..][..KEYPOINTS_PER_VIEW], &r);
            }
        }
        let t2 = now();
        est.stage_ns[vision_stage::KEYPOINTS] = t2 - t1;

        let floor = self.params.min_keypoint_score;
        outcome.keypoints_from_region = regions.is_some();
        if let Some((_, tracker)) = self.region.as_mut() {
            tracker.update(&est.keypoints, KEYPOINTS_PER_VIEW, floor, regions.is_some());
        }
        let mean_score = est.keypoints.iter().map(|k| k.score).sum::<f32>() / STEREO_KEYPOINTS as f32;
        if mean_score >= floor {
            est.flags |= vision_flags::KEYPOINTS_VALID;
        }
        let mut t = t2;
        if let (Some(c), Some(model)) = (self.params.contact, self.contact_model.as_mut()) {
            let anchor = est.keypoints[CROP_KEYPOINT];
            if anchor.score >= self.params.min_crop_keypoint_score {
                let rect =
                    preprocess::crop_rect(anchor.u_px, anchor.v_px, c.size[1], c.size[0], left.width, left.height);
                preprocess::crop_into(left, rect, &c.normalisation, &mut self.crop_input)?;
                let t3 = now();
                est.stage_ns[vision_stage::CROP] = t3 - t;
                model
                    .run(&[&self.crop_input])
                    .map_err(|e| PipelineError::Inference { stage: "contact", message: e.to_string() })?;
                let (_, logits) = model.output(0);
                match decode::contact_probability(logits, c.two_class) {
                    Some(p) => {
                        est.contact_probability = p;
                        est.flags |= vision_flags::CONTACT_VALID;
                    }
                    None if logits.len() == if c.two_class { 2 } else { 1 } => outcome.non_finite = true,
                    None => {
                        return Err(PipelineError::OutputShape {
                            stage: "contact",
                            what: "logits",
                            shape: model.output(0).0.to_vec(),
                            expected: if c.two_class { "[1, 2]" } else { "[1, 1]" },
                        });
                    }
                }
                let t4 = now();
                est.stage_ns[vision_stage::CONTACT] = t4 - t3;
                t = t4;
            } else {
                outcome.contact_low_confidence = true;
            }
        }
        if let Some(model) = self.position_model.as_mut() {
            if mean_score >= floor {
                decode::position_features(&est.keypoints, left.width as f32, left.height as f32, &mut self.features);
                model
                    .run(&[&self.features])
                    .map_err(|e| PipelineError::Inference { stage: "position", message: e.to_string() })?;
                let (shape, p) = model.output(0);
                let [x, y, z] = p else {
                    return Err(PipelineError::OutputShape {
                        stage: "position",
                        what: "position",
                        shape: shape.to_vec(),
                        expected: "[1, 3]",
                    });
                };
                if x.is_finite() && y.is_finite() && z.is_finite() {
                    est.normalised_position = [*x, *y, *z];
                    est.flags |= vision_flags::POSITION_VALID;
                } else {
                    outcome.non_finite = true;
                }
                let t5 = now();
                est.stage_ns[vision_stage::POSITION] = t5 - t;
                t = t5;
            } else {
                outcome.position_low_confidence = true;
            }
        }
        est.stage_ns[vision_stage::TOTAL] = t - t0;
        Ok(outcome)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract::Keypoint;
    use std::cell::Cell;

    /// A model that returns fixed outputs and records its last input.
    struct Scripted {
        outputs: Vec<(Vec<usize>, Vec<f32>)>,
        last_input: Vec<f32>,
        runs: usize,
    }

    impl Model for Scripted {
        type Error = String;
        fn run(&mut self, inputs: &[&[f32]]) -> Result<(), String> {
            self.last_input = inputs[0].to_vec();
            self.runs += 1;
            Ok(())
        }
        fn output(&self, i: usize) -> (&[usize], &[f32]) {
            (&self.outputs[i].0, &self.outputs[i].1)
        }
    }

    const H: usize = 4;
    const W: usize = 6;

    /// Keypoint outputs: every keypoint of view v peaks at cell (ix = k % W, iy = v) with `logit`.
    fn keypoint_model(logit: f32, crop_logit: f32) -> Scripted {
        let cells = H * W;
        let mut heat = vec![-10.0; 2 * 8 * cells];
        for v in 0..2 {
            for k in 0..8 {
                heat[(v * 8 + k) * cells + v * W + k % W] = if k == CROP_KEYPOINT { crop_logit } else { logit };
            }
        }
        Scripted {
            outputs: vec![(vec![2, 8, H, W], heat), (vec![2, 16, H, W], vec![0.0; 2 * 16 * cells])],
            last_input: vec![],
            runs: 0,
        }
    }

    fn scripted(shape: &[usize], values: &[f32]) -> Scripted {
        Scripted { outputs: vec![(shape.to_vec(), values.to_vec())], last_input: vec![], runs: 0 }
    }

    fn params(min: f32) -> PipelineParams {
        PipelineParams {
            keypoints: KeypointStage {
                size: [2, 3],
                normalisation: Normalisation::UNIT,
                stride: 8.0,
                locref_stdev: 7.2801,
            },
            contact: Some(ContactStage { size: [2, 2], normalisation: Normalisation::UNIT, two_class: true }),
            position: true,
            min_keypoint_score: min,
            min_crop_keypoint_score: min,
        }
    }

    fn run(p: &mut Pipeline<Scripted>) -> (VisionEstimate, FrameOutcome) {
        let left: Vec<u8> = (0..4 * 6 * 3).map(|i| i as u8).collect();
        let right = vec![255u8; 4 * 6 * 3];
        let lv = View { pixels: &left, width: 6, height: 4, row_stride: 18 };
        let rv = View { pixels: &right, width: 6, height: 4, row_stride: 18 };
        let clock = Cell::new(0u64);
        let now = || {
            clock.set(clock.get() + 10);
            clock.get()
        };
        let mut est = VisionEstimate::default();
        let outcome = p.process(&lv, &rv, &now, &mut est).unwrap();
        (est, outcome)
    }

    #[test]
    fn after_a_confident_frame_keypoints_run_on_the_region_and_land_in_frame_pixels() {
        let tracker = RoiTracker::new(super::roi::RoiParams {
            size: [1, 1],
            downscale: [2, 2],
            align_px: [2, 2],
            full_frame_every: 0,
            min_confident: 3,
        });
        let mut p = Pipeline::new(
            params(0.5),
            keypoint_model(4.0, 4.0),
            Some(scripted(&[1, 2], &[0.0, 1.0])),
            Some(scripted(&[1, 3], &[0.1, 0.2, 0.3])),
        )
        .unwrap()
        .with_region_of_interest(keypoint_model(4.0, 4.0), tracker);
        let (full, first) = run(&mut p);
        assert!(!first.keypoints_from_region, "the first frame acquires on the full frame");
        let (region, second) = run(&mut p);
        assert!(second.keypoints_from_region);
        let (model, _) = p.region.as_ref().unwrap();
        assert_eq!((p.keypoint_model.runs, model.runs), (1, 1));
        // Both views' keypoints lie far right/below the 6×4 view: the 2×2 regions sit at the
        // highest aligned origins, (4, 2). Same scripted grid and scale, so each keypoint is the
        // full frame's moved by the origin.
        for (a, b) in full.keypoints.iter().zip(&region.keypoints) {
            assert_eq!((b.u_px, b.v_px, b.score), (a.u_px + 4.0, a.v_px + 2.0, a.score));
        }
        // The region's input is the left view's 2×2 block at (4, 2), red: bytes 48, 51, 66, 69.
        assert!((model.last_input[0] - 58.5 / 255.0).abs() < 1e-6, "{}", model.last_input[0]);
        assert_eq!(model.last_input.len(), 2 * 3);
        assert!(region.has(vision_flags::CONTACT_VALID) && region.has(vision_flags::POSITION_VALID));
    }

    #[test]
    fn a_confident_frame_gets_every_value_and_stage_time() {
        let mut p = Pipeline::new(
            params(0.5),
            keypoint_model(4.0, 4.0),
            Some(scripted(&[1, 2], &[0.0, 1.0])),
            Some(scripted(&[1, 3], &[0.1, 0.2, 0.3])),
        )
        .unwrap();
        let (est, outcome) = run(&mut p);
        assert_eq!(outcome, FrameOutcome::default());
        assert!(est.has(vision_flags::KEYPOINTS_VALID | vision_flags::CONTACT_VALID | vision_flags::POSITION_VALID));
        assert!((est.contact_probability - decode::sigmoid(1.0)).abs() < 1e-6);
        assert_eq!(est.normalised_position, [0.1, 0.2, 0.3]);
        // Frame 6×4, network input 3×2: scale 2. Right keypoint 1 peaks at (ix 1, iy 1): x = 12 → 24.
        assert_eq!(est.keypoints[9], Keypoint { u_px: 24.0, v_px: 24.0, score: decode::sigmoid(4.0) });
        // Every stage was timed by the passed clock: 10 ns per step.
        assert_eq!(est.stage_ns, [10, 10, 10, 10, 10, 50]);
        // Right view (all 255, unit normalisation) fills the second half of the batch with 1.0.
        let input = &p.keypoint_model.last_input;
        assert_eq!(input.len(), 2 * 3 * 2 * 3);
        assert!(input[18..].iter().all(|&v| (v - 1.0).abs() < 1e-6));
        // Position input: left keypoint 0 at (ix 0, iy 0) → (8, 8) in a 6×4 frame.
        let f = &p.position_model.as_ref().unwrap().last_input;
        assert_eq!((f[0], f[1]), (8.0 / 6.0, 8.0 / 4.0));
    }

    #[test]
    fn a_low_crop_keypoint_score_leaves_contact_invalid() {
        let mut p = Pipeline::new(
            params(0.5),
            keypoint_model(4.0, -3.0),
            Some(scripted(&[1, 2], &[0.0, 1.0])),
            Some(scripted(&[1, 3], &[0.1, 0.2, 0.3])),
        )
        .unwrap();
        let (est, outcome) = run(&mut p);
        assert!(outcome.contact_low_confidence && !outcome.position_low_confidence);
        assert!(!est.has(vision_flags::CONTACT_VALID) && est.has(vision_flags::POSITION_VALID));
        assert_eq!(est.contact_probability, 0.0);
        assert_eq!(p.contact_model.as_ref().unwrap().runs, 0, "the contact model does not run");
        // Its own floor below the crop keypoint's score (sigmoid(-3) = 0.047): contact runs, the
        // position keeps the common floor.
        let mut p = Pipeline::new(
            PipelineParams { min_crop_keypoint_score: 0.04, ..params(0.5) },
            keypoint_model(4.0, -3.0),
            Some(scripted(&[1, 2], &[0.0, 1.0])),
            Some(scripted(&[1, 3], &[0.1, 0.2, 0.3])),
        )
        .unwrap();
        let (est, outcome) = run(&mut p);
        assert!(!outcome.contact_low_confidence && est.has(vision_flags::CONTACT_VALID));
        assert_eq!(p.contact_model.as_ref().unwrap().runs, 1);
    }

    #[test]
    fn a_low_mean_score_leaves_position_and_keypoints_invalid() {
        let mut p = Pipeline::new(
            params(0.5),
            keypoint_model(-3.0, 4.0),
            Some(scripted(&[1, 2], &[0.0, 1.0])),
            Some(scripted(&[1, 3], &[0.1, 0.2, 0.3])),
        )
        .unwrap();
        let (est, outcome) = run(&mut p);
        assert!(outcome.position_low_confidence);
        assert!(est.has(vision_flags::CONTACT_VALID));
        assert!(!est.has(vision_flags::POSITION_VALID) && !est.has(vision_flags::KEYPOINTS_VALID));
        assert_eq!(est.normalised_position, [0.0; 3]);
    }

    #[test]
    fn non_finite_model_outputs_are_not_published() {
        let mut p = Pipeline::new(
            params(0.5),
            keypoint_model(4.0, 4.0),
            Some(scripted(&[1, 2], &[f32::NAN, 1.0])),
            Some(scripted(&[1, 3], &[0.1, f32::INFINITY, 0.3])),
        )
        .unwrap();
        let (est, outcome) = run(&mut p);
        assert!(outcome.non_finite);
        assert!(!est.has(vision_flags::CONTACT_VALID) && !est.has(vision_flags::POSITION_VALID));
    }

    #[test]
    fn wrong_output_shapes_are_errors() {
        let mut bad = keypoint_model(4.0, 4.0);
        bad.outputs[1].0 = vec![2, 8, H, W];
        let mut p = Pipeline::new(
            params(0.5),
            bad,
            Some(scripted(&[1, 2], &[0.0, 1.0])),
            Some(scripted(&[1, 3], &[0.1, 0.2, 0.3])),
        )
        .unwrap();
        let left = vec![0u8; 72];
        let v = View { pixels: &left, width: 6, height: 4, row_stride: 18 };
        let err = p.process(&v, &v, &|| 0, &mut VisionEstimate::default()).unwrap_err();
        assert!(matches!(err, PipelineError::OutputShape { what: "locref", .. }), "{err}");
        let mut p = Pipeline::new(
            params(0.5),
            keypoint_model(4.0, 4.0),
            Some(scripted(&[1, 3], &[0.0, 1.0, 2.0])),
            Some(scripted(&[1, 3], &[0.1, 0.2, 0.3])),
        )
        .unwrap();
        let err = p.process(&v, &v, &|| 0, &mut VisionEstimate::default()).unwrap_err();
        assert!(matches!(err, PipelineError::OutputShape { what: "logits", .. }), "{err}");
    }
}
