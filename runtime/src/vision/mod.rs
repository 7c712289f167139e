//! Vision pre- and post-processing around the ONNX models (docs/method.md, "Vision"). Pure: no I/O, no
//! clock reads (time is passed in), no allocation per frame.
//!
//! - [`preprocess`]: a 960×540 RGB view → area-downscaled, normalised NCHW floats; the contact
//!   crop centred on keypoint 4 (jaw-1 middle), clamped inside the image.
//! - [`decode`]: DeepLabCut heatmap decoding, contact activations, position-model features.
//! - [`model`]: what each model must look like (the descriptions model files are checked against);
//! - [`pipeline`]: one stereo frame through keypoints → contact and position, with per-stage times.
//! - [`contact_filter`]: a causal two-state forward filter over the per-frame contact probability.
//! - [`stereo`]: the tool tip triangulated from the keypoints with the stereo calibration, and
//!   its live normalisation.
//!
//! [`setup`] turns `[vision]` config into the model descriptions [`crate::inference`] checks
//! files against and the [`pipeline::PipelineParams`].

pub mod clearance;
pub mod contact_filter;
pub mod decode;
pub mod height_evidence;
pub mod model;
pub mod pipeline;
pub mod postprocess;
pub mod preprocess;
pub mod roi;
pub mod stereo;
pub mod stereo_match;

use crate::config::{ContactActivation, NormalisationConfig, VisionConfig};
use crate::contract::{FRAME_HEIGHT_PX, FRAME_WIDTH_PX, KEYPOINTS_PER_VIEW, STEREO_KEYPOINTS};
use model::{Dim, ModelDesc, TensorDesc};
use pipeline::{ContactStage, KeypointStage, PipelineParams};
use preprocess::Normalisation;

pub use pipeline::{FrameOutcome, Model, Pipeline, PipelineError};
pub use postprocess::{PostProcess, RawValues, StereoViews};
pub use preprocess::View;

/// A model to load: its description, intra-op threads and ONNX Runtime session options.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelSetup {
    pub desc: ModelDesc,
    pub threads: usize,
    pub session: crate::vision_config::OnnxRuntimeConfig,
}

/// Everything the vision models need, from config.
#[derive(Debug, Clone, PartialEq)]
pub struct VisionSetup {
    pub params: PipelineParams,
    pub keypoints: ModelSetup,
    pub contact: Option<ModelSetup>,
    pub position: Option<ModelSetup>,
    /// `[vision.roi]`: the keypoint model again at the region's input size, and the tracker's
    /// parameters.
    pub roi: Option<(ModelSetup, roi::RoiParams)>,
}

fn normalisation(n: &NormalisationConfig) -> Normalisation {
    let (mean, std) = n.mean_std().unwrap_or(([0.0; 3], [1.0; 3]));
    Normalisation { mean: mean.map(|v| v as f32), std: std.map(|v| v as f32) }
}

/// The models of a (validated) `[vision]` config; None when it names no keypoint model.
pub fn setup(v: &VisionConfig) -> Option<VisionSetup> {
    let k = v.models.keypoints.as_ref()?;
    let [h, w] = k.size;
    let keypoints = ModelSetup {
        desc: ModelDesc {
            role: "keypoints".into(),
            file: k.file.clone(),
            inputs: vec![TensorDesc::fixed(k.input.clone(), &[2, 3, h, w])],
            outputs: vec![
                TensorDesc::new(
                    k.outputs.heatmaps.clone(),
                    &[Dim::Fixed(2), Dim::Fixed(KEYPOINTS_PER_VIEW), Dim::Any, Dim::Any],
                ),
                TensorDesc::new(
                    k.outputs.locref.clone(),
                    &[Dim::Fixed(2), Dim::Fixed(2 * KEYPOINTS_PER_VIEW), Dim::Any, Dim::Any],
                ),
            ],
        },
        threads: k.threads,
        session: v.onnxruntime,
    };
    let contact = v.models.contact.as_ref().map(|c| {
        let classes = match c.outputs.activation {
            ContactActivation::Softmax2 => 2,
            ContactActivation::Sigmoid1 => 1,
        };
        ModelSetup {
            desc: ModelDesc {
                role: "contact".into(),
                file: c.file.clone(),
                inputs: vec![TensorDesc::fixed(c.input.clone(), &[1, 3, c.size[0], c.size[1]])],
                outputs: vec![TensorDesc::fixed(c.outputs.logits.clone(), &[1, classes])],
            },
            threads: c.threads,
            session: v.onnxruntime,
        }
    });
    let position = v.models.position.as_ref().map(|m| ModelSetup {
        desc: ModelDesc {
            role: "position".into(),
            file: m.file.clone(),
            inputs: vec![TensorDesc::fixed(m.input.clone(), &[1, 2 * STEREO_KEYPOINTS])],
            outputs: vec![TensorDesc::fixed(m.outputs.position.clone(), &[1, 3])],
        },
        threads: m.threads,
        session: v.onnxruntime,
    });
    let params = PipelineParams {
        keypoints: KeypointStage {
            size: k.size,
            normalisation: normalisation(&k.normalisation),
            stride: k.outputs.stride as f32,
            locref_stdev: k.outputs.locref_stdev as f32,
        },
        contact: v.models.contact.as_ref().map(|c| ContactStage {
            size: c.size,
            normalisation: normalisation(&c.normalisation),
            two_class: c.outputs.activation == ContactActivation::Softmax2,
        }),
        position: position.is_some(),
        min_keypoint_score: v.min_keypoint_score as f32,
        min_crop_keypoint_score: v.min_crop_keypoint_score.unwrap_or(v.min_keypoint_score) as f32,
    };
    let roi = v.roi.as_ref().map(|r| {
        let [rh, rw] = r.size;
        let mut desc = keypoints.desc.clone();
        desc.role = "keypoints (region of interest)".into();
        desc.inputs = vec![TensorDesc::fixed(k.input.clone(), &[2, 3, rh, rw])];
        let downscale = [FRAME_HEIGHT_PX as usize / h.max(1), FRAME_WIDTH_PX as usize / w.max(1)];
        let stride = k.outputs.stride.max(1.0) as usize;
        let params = roi::RoiParams {
            size: r.size,
            downscale,
            align_px: downscale.map(|d| d * stride),
            full_frame_every: r.full_frame_every,
            min_confident: r.min_confident_keypoints,
        };
        (ModelSetup { desc, threads: k.threads, session: v.onnxruntime }, params)
    });
    Some(VisionSetup { params, keypoints, contact, position, roi })
}

/// The steps after the models for a (validated) `[vision]` config.
pub fn postprocess(v: &VisionConfig) -> PostProcess {
    let p = &v.position;
    let position = postprocess::PositionSettings {
        triangulate: p.source == crate::vision_config::PositionSource::Triangulation,
        position_box: p.position_box(),
        session_median_frames: p.widen_to_session.then_some(p.session_median_frames),
        box_relative_to_start: p.box_relative_to_start,
        matching: p.matching.params(),
    };
    PostProcess::new(
        v.contact_filter.params(),
        position,
        v.min_keypoint_score as f32,
        v.contact_geometry.free_height_m(),
        v.contact_geometry.height_evidence(),
    )
}
