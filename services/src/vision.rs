//! vision-inference: takes the newest stereo frame in place in shared memory and publishes one
//! VisionEstimate per processed frame. Older frames are dropped and counted (by sequence gaps).
//!
//! Lifecycle: create (ports, contact source) → tick (poll for the newest frame, estimate,
//! publish) → stop (report). Contact sources: `ground-truth-benchmark` (the paper's C_FS
//! condition: contact read from the twin's ground truth at the frame's capture time).

use crate::common::{self, ServiceArgs};
use haptics_runtime::config::ContactSource;
use haptics_runtime::contract::{GroundTruth, VisionEstimate, vision_flags, vision_stage};
use haptics_runtime::latency::StageSet;
use haptics_runtime::{clock, lifecycle};
use std::collections::VecDeque;

/// Service name (node name, report file name).
pub const SERVICE: &str = "vision-inference";

/// How often the loop looks for a new frame: bounds the added hand-off latency.
const POLL_PERIOD_NS: u64 = 250_000;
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

/// The vision-inference process.
pub fn run(args: &ServiceArgs) -> anyhow::Result<()> {
    let started = common::start(args, SERVICE)?;
    let config = &started.config;
    let frames = started.endpoint.frame_subscriber()?;
    let ground_truth = started.endpoint.subscriber::<GroundTruth>()?;
    let estimates = started.endpoint.publisher::<VisionEstimate>()?;
    let mut stages = StageSet::new(SERVICE, clock::now_ns());
    let transport_frame = stages.add("transport.frame");
    let total = stages.add("vision.total");
    if let Some(cpu) = config.vision.cpu {
        for r in lifecycle::make_realtime(Some(cpu), None, false).refused {
            common::warn(SERVICE, r);
        }
    }
    let mut history = GroundTruthHistory { samples: VecDeque::with_capacity(GROUND_TRUTH_HISTORY) };
    let _epoch = common::wait_for_epoch(args)?;
    let (mut processed, mut skipped, mut in_shm, mut not_in_shm, mut bad_frames, mut no_truth) = (0u64, 0u64, 0u64, 0u64, 0u64, 0u64);
    let mut last_seq: Option<u64> = None;
    let mut next_poll = clock::now_ns();
    while !lifecycle::stop_requested() {
        ground_truth.drain(|g| history.push(g))?;
        if let Some(frame) = frames.receive()? {
            let received_ns = clock::now_ns();
            let header = *frame.header();
            stages.record_between(transport_frame, header.published_ns, received_ns);
            if let Some(last) = last_seq {
                skipped += header.seq.saturating_sub(last + 1);
            }
            last_seq = Some(header.seq);
            let pixels = frame.pixels();
            let (Some(_left), Some(_right)) = (header.view_range(false, pixels.len()), header.view_range(true, pixels.len())) else {
                bad_frames += 1;
                eprintln!("[{SERVICE}] frame {} rejected: header views do not fit its {} byte payload", header.seq, pixels.len());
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
            match config.vision.contact_source {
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
            continue;
        }
        next_poll = next_poll.max(clock::now_ns().saturating_sub(POLL_PERIOD_NS)) + POLL_PERIOD_NS;
        clock::sleep_until_ns(next_poll);
    }
    common::finish(
        args,
        &stages,
        SERVICE,
        &[
            ("frames_processed", processed),
            ("frames_skipped", skipped),
            ("frames_rejected", bad_frames),
            ("frames_without_ground_truth", no_truth),
            ("frame_read_in_shared_memory", in_shm),
            ("frame_not_in_shared_memory", not_in_shm),
        ],
    )
}
