//! vision-inference: takes the newest stereo frame in place in shared memory and publishes one
//! VisionEstimate per processed frame. Older frames are dropped and counted (by sequence gaps).
//!
//! Lifecycle: create (ports, ONNX Runtime and models, contact source) → tick (sleep on the
//! frame-arrival event, take the newest frame, estimate, publish) → stop (report). Contact sources: `ground-truth-benchmark` (the
//! paper's C_FS condition: contact read from the twin's ground truth at the frame's capture time)
//! and `model` (keypoints → crop at keypoint 4 → contact classifier).
//!
//! With `[vision.models.keypoints]` configured, every processed frame runs the models of
//! [`haptics_runtime::vision::Pipeline`] on the frame's pixels read in place in shared memory:
//! preprocess both views → keypoints → crop → contact, and keypoints → position (each timed into
//! `vision.<stage>` and `VisionEstimate::stage_ns`). A model slower than the frame period does not
//! queue frames: the next receive takes the newest frame and the ones in between are counted as
//! skipped. In benchmark mode the contact model does not run (contact comes from ground truth);
//! keypoints and position still do.

use crate::common::{self, ServiceArgs};
use anyhow::Context;
use haptics_runtime::config::{ContactSource, VisionConfig};
use haptics_runtime::contract::{GroundTruth, VisionEstimate, vision_flags, vision_stage};
use haptics_runtime::inference::{self, OnnxModel};
use haptics_runtime::latency::StageSet;
use haptics_runtime::vision::stereo::StereoCalibration;
use haptics_runtime::vision::{self, Pipeline, View};
use haptics_runtime::{clock, lifecycle};
use std::collections::VecDeque;

/// Service name (node name, report file name).
pub const SERVICE: &str = "vision-inference";

/// Longest sleep waiting for a frame (the frame-arrival event wakes the loop at once): bounds how
/// late a stop request is seen when no frames come.
const WAIT_TIMEOUT: std::time::Duration = std::time::Duration::from_millis(20);
/// Ground-truth history kept for dating contact at capture time.
const GROUND_TRUTH_HISTORY: usize = 4096;

/// Ground truth by sample time, for the benchmark contact mode.
struct GroundTruthHistory {
    samples: VecDeque<(u64, bool)>,
}

impl GroundTruthHistory {
    fn push(&mut self, g: &GroundTruth) {
        if self.samples.len() == GROUND_TRUTH_HISTORY {
            self.samples.pop_front();
        }
        self.samples.push_back((g.sample_ns, g.in_contact != 0));
    }

    /// Contact at `t_ns`: the newest sample not after it, if it is within 2 ms (else unknown).
    fn contact_at(&self, t_ns: u64) -> Option<bool> {
        let idx = self.samples.partition_point(|(s, _)| *s <= t_ns);
        let (s, c) = *self.samples.get(idx.checked_sub(1)?)?;
        (t_ns - s <= 2_000_000).then_some(c)
    }
}

/// Whether `addr` lies in a mapping of a file under /dev/shm (the iceoryx2 data segment): proof,
/// at run time, that the frame is read in place and was not copied into process memory.
pub fn is_in_shared_memory(addr: usize) -> bool {
    let Ok(maps) = std::fs::read_to_string("/proc/self/maps") else { return false };
    maps.lines().any(|line| {
        let mut parts = line.split_whitespace();
        let range = parts.next().unwrap_or("");
        let path = parts.nth(4).unwrap_or("");
        let Some((lo, hi)) = range.split_once('-') else { return false };
        let (Ok(lo), Ok(hi)) = (usize::from_str_radix(lo, 16), usize::from_str_radix(hi, 16)) else { return false };
        path.starts_with("/dev/shm/") && lo <= addr && addr < hi
    })
}

/// Loads ONNX Runtime and the configured models into a pipeline; None when no keypoint model is
/// configured. In benchmark mode the contact model is left out (contact comes from ground truth).
pub fn load_pipeline(v: &VisionConfig) -> anyhow::Result<Option<Pipeline<OnnxModel>>> {
    let Some(mut setup) = vision::setup(v) else { return Ok(None) };
    if v.contact_source == ContactSource::GroundTruthBenchmark {
        setup.contact = None;
        setup.params.contact = None;
    }
    let rt = inference::init_runtime(v.onnxruntime_library.as_deref())?;
    eprintln!("[{SERVICE}] ONNX Runtime {} ({}): {}", rt.library().display(), rt.origin(), v.onnxruntime);
    let pipeline = inference::load_pipeline(setup, v.onnxruntime_library.as_deref(), &mut |m| {
        eprintln!("[{SERVICE}] {} model {} ({} intra-op thread(s))", m.desc.role, m.desc.file.display(), m.threads);
    })?;
    Ok(Some(pipeline))
}

/// The stereo calibration of each demonstration: `[vision.position.calibration]` (a rig: one
/// calibration for every frame), else with the twin as the camera the scenario's viewpoint of
/// each demonstration; empty when the position is not triangulated (nothing to look up).
fn stereo_calibrations(config: &haptics_runtime::config::Config) -> anyhow::Result<Calibrations> {
    use haptics_runtime::config::CameraSource;
    use haptics_runtime::vision_config::PositionSource;
    if let Some(c) = &config.vision.position.calibration {
        return Ok(Calibrations::Fixed(Box::new(c.calibration())));
    }
    if config.vision.position.source != PositionSource::Triangulation {
        return Ok(Calibrations::None);
    }
    anyhow::ensure!(
        config.camera.source == CameraSource::Twin,
        "vision.position.source = \"triangulation\" needs [vision.position.calibration] unless camera.source = \"twin\""
    );
    Ok(Calibrations::ByDemo(
        crate::twin_source::stereo_calibrations(config).context("stereo calibration of the twin's viewpoints")?,
    ))
}

/// Where a frame's stereo calibration comes from.
enum Calibrations {
    None,
    Fixed(Box<StereoCalibration>),
    ByDemo(std::collections::HashMap<u32, StereoCalibration>),
}

impl Calibrations {
    fn get(&self, demo_id: u32) -> Option<&StereoCalibration> {
        match self {
            Calibrations::None => None,
            Calibrations::Fixed(c) => Some(c),
            Calibrations::ByDemo(m) => m.get(&demo_id),
        }
    }
}

/// The vision-inference process.
pub fn run(args: &ServiceArgs) -> anyhow::Result<()> {
    let started = common::start(args, SERVICE)?;
    let config = &started.config;
    let frames = started.endpoint.frame_subscriber()?;
    let ground_truth = started.endpoint.subscriber::<GroundTruth>()?;
    let estimates = started.endpoint.publisher::<VisionEstimate>()?;
    let mut stages = StageSet::new(SERVICE, clock::now_ns());
    let transport_frame = stages.add("transport.frame");
    let sub_stages = [
        (vision_stage::PREPROCESS, stages.add("vision.preprocess")),
        (vision_stage::KEYPOINTS, stages.add("vision.keypoints")),
        (vision_stage::CROP, stages.add("vision.crop")),
        (vision_stage::CONTACT, stages.add("vision.contact")),
        (vision_stage::POSITION, stages.add("vision.position")),
    ];
    let total = stages.add("vision.total");
    // `[vision.roi]`: keypoints on the region are timed apart from full-frame ones.
    let keypoints_region = stages.add("vision.keypoints_roi");
    let (mut region_frames, mut full_frames) = (0u64, 0u64);
    // Scheduled before the models load: ONNX Runtime's pool threads inherit the pinning.
    let v = &config.vision;
    for r in lifecycle::schedule(v.cpu, v.realtime_priority, v.nice).refused {
        common::warn(SERVICE, r);
    }
    let threads_before = lifecycle::thread_count().unwrap_or(0);
    let mut pipeline = load_pipeline(&config.vision).context("vision models")?;
    let mut post = vision::postprocess(&config.vision);
    let calibrations = stereo_calibrations(config)?;
    let onnxruntime_threads = lifecycle::thread_count().unwrap_or(0).saturating_sub(threads_before);
    eprintln!("[{SERVICE}] ONNX Runtime added {onnxruntime_threads} thread(s)");
    let mut history = GroundTruthHistory { samples: VecDeque::with_capacity(GROUND_TRUTH_HISTORY) };
    let epoch_ns = common::wait_for_epoch(args)?;
    common::begin_stages(args, &mut stages, epoch_ns);
    let (mut processed, mut skipped, mut in_shm, mut not_in_shm, mut bad_frames, mut no_truth) =
        (0u64, 0u64, 0u64, 0u64, 0u64, 0u64);
    let (mut failed, mut contact_low, mut position_low, mut non_finite) = (0u64, 0u64, 0u64, 0u64);
    let mut last_seq: Option<u64> = None;
    while !lifecycle::stop_requested() {
        stages.rotate(clock::now_ns());
        ground_truth.drain(|g| history.push(g))?;
        if let Some(frame) = frames.wait_for_frame(WAIT_TIMEOUT)? {
            let received_ns = clock::now_ns();
            let header = *frame.header();
            stages.record_between(transport_frame, header.published_ns, received_ns);
            if let Some(last) = last_seq {
                skipped += header.seq.saturating_sub(last + 1);
            }
            last_seq = Some(header.seq);
            let pixels = frame.pixels();
            let (Some(left), Some(right)) =
                (header.view_range(false, pixels.len()), header.view_range(true, pixels.len()))
            else {
                bad_frames += 1;
                eprintln!(
                    "[{SERVICE}] frame {} rejected: header views do not fit its {} byte payload",
                    header.seq,
                    pixels.len()
                );
                continue;
            };
            if processed == 0 {
                if is_in_shared_memory(pixels.as_ptr() as usize) { in_shm += 1 } else { not_in_shm += 1 }
            }
            let mut estimate = VisionEstimate {
                frame_seq: header.seq,
                frame_capture_ns: header.capture_ns,
                received_ns,
                frames_skipped: skipped,
                demo_id: header.demo_id,
                ..VisionEstimate::default()
            };
            if let Some(p) = pipeline.as_mut() {
                let view = |range: std::ops::Range<usize>| View {
                    pixels: &pixels[range],
                    width: header.width_px as usize,
                    height: header.height_px as usize,
                    row_stride: header.row_stride_bytes as usize,
                };
                let views = vision::StereoViews { left: view(left), right: view(right) };
                let outcome = p.process(&views.left, &views.right, &clock::now_ns, &mut estimate);
                match outcome {
                    Ok(outcome) => {
                        contact_low += outcome.contact_low_confidence as u64;
                        position_low += outcome.position_low_confidence as u64;
                        non_finite += outcome.non_finite as u64;
                        if outcome.keypoints_from_region {
                            region_frames += 1
                        } else {
                            full_frames += 1
                        }
                        for (index, mut stage) in sub_stages {
                            if index == vision_stage::KEYPOINTS && outcome.keypoints_from_region {
                                stage = keypoints_region;
                            }
                            if estimate.stage_ns[index] > 0 {
                                stages.record(stage, estimate.stage_ns[index]);
                            }
                        }
                    }
                    Err(e) => {
                        // Published with no valid value: the force loop sees a live but empty estimate.
                        if failed == 0 {
                            eprintln!(
                                "[{SERVICE}] frame {} not estimated: {e} (further failures are counted)",
                                header.seq
                            );
                        }
                        failed += 1;
                        estimate.flags = 0;
                        estimate.keypoints = Default::default();
                    }
                }
                // The contact filter and the triangulated position (also on a failed frame: time
                // advances in the filter, nothing becomes valid).
                let calibration = calibrations.get(estimate.demo_id);
                post.apply(&mut estimate, calibration, Some(views));
            }
            match config.vision.contact_source {
                ContactSource::Model => {}
                ContactSource::GroundTruthBenchmark => {
                    // The frame is the vision input, but contact is the truth at its capture time.
                    ground_truth.drain(|g| history.push(g))?;
                    match history.contact_at(header.capture_ns) {
                        Some(c) => {
                            estimate.contact_probability = if c { 1.0 } else { 0.0 };
                            estimate.flags |= vision_flags::CONTACT_VALID | vision_flags::CONTACT_FROM_GROUND_TRUTH;
                        }
                        None => no_truth += 1,
                    }
                }
            }
            let done = clock::now_ns();
            estimate.stage_ns[vision_stage::TOTAL] = done - received_ns;
            stages.record(total, done - received_ns);
            estimate.published_ns = clock::now_ns();
            estimates.send(estimate)?;
            processed += 1;
        }
    }
    common::finish(
        args,
        &mut stages,
        SERVICE,
        &[
            ("frames_processed", processed),
            ("frames_skipped", skipped),
            ("frames_rejected", bad_frames),
            ("frames_without_ground_truth", no_truth),
            ("frames_failed", failed),
            ("frames_contact_low_confidence", contact_low),
            ("frames_position_low_confidence", position_low),
            ("frames_non_finite_output", non_finite),
            ("frame_read_in_shared_memory", in_shm),
            ("frame_not_in_shared_memory", not_in_shm),
            ("onnxruntime_threads", onnxruntime_threads),
            ("frames_keypoints_on_region", region_frames),
            ("frames_keypoints_on_full_frame", full_frames),
        ],
    )
}
