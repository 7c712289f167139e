//! `camera.source = "gstreamer"` (feature `gstreamer`): frames from GStreamer pipelines — a
//! camera, a capture card, a stream, a video file.
//!
//! Each configured pipeline (`[camera.gstreamer]`: `left` + `right`, or one side-by-side
//! `stereo`) gets the runtime's own tail, `videoconvert ! videoscale ! capsfilter ! appsink`, so
//! buffers arrive as tight-enough RGB at the contract's size. Copies: the decoder/converter write
//! GStreamer's buffers (that conversion is the one a camera format needs), and `produce` copies
//! each view's rows once, into the loaned iceoryx2 sample. Removing that last copy would need a
//! GStreamer buffer pool backed by loaned samples, which iceoryx2's loan-per-send does not fit.
//!
//! Capture times: the pipeline runs on a CLOCK_MONOTONIC system clock; a buffer's running time
//! (its PTS through its segment) plus the pipeline's base time is its capture time on that
//! clock, and an offset to `clock::now_ns` measured at start (the narrowest of a few bracketed
//! readings) and re-measured every second maps it onto the runtime's CLOCK_MONOTONIC. The base
//! time is set to the run's epoch (minus a replayed recording's start), so PTS `t` of a file is
//! captured `t` after the epoch, like the kinematics replay's sample at `t`.

use crate::camera::{FrameProducer, ProduceError};
use anyhow::Context;
use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app as gst_app;
use gstreamer_video as gst_video;
use haptics_runtime::clock;
use haptics_runtime::config::gstreamer::{GstreamerConfig, GstreamerViews};
use haptics_runtime::contract::{FRAME_HEIGHT_PX, FRAME_WIDTH_PX, FrameSource, RGB_BYTES_PER_PX, VIEW_BYTES};

/// How long opening may wait for a non-live pipeline (a file) to preroll.
const PREROLL_TIMEOUT_S: u64 = 10;
/// How often the pipeline-clock → CLOCK_MONOTONIC offset is measured again.
const OFFSET_REFRESH_NS: u64 = 1_000_000_000;

/// One appsink and the config key of the pipeline that feeds it.
struct View {
    key: &'static str,
    sink: gst_app::AppSink,
    /// A pulled buffer not yet paired, with its capture time.
    pending: Option<(gst::Sample, u64)>,
    unmatched: u64,
}

/// The offset from the pipeline clock to CLOCK_MONOTONIC, measured and tracked.
struct ClockOffset {
    offset_ns: i64,
    measured_at_ns: u64,
    /// The largest change between two measurements (a drifting or stepping pipeline clock).
    max_step_ns: u64,
}

impl ClockOffset {
    /// The narrowest of a few `now → clock.time() → now` brackets: the midpoint minus the clock.
    fn measure(clock: &gst::Clock) -> (i64, u64) {
        let mut best = (0i64, u64::MAX);
        for _ in 0..5 {
            let before = clock::now_ns();
            let pipeline_ns = clock.time().nseconds();
            let after = clock::now_ns();
            let width = after - before;
            if width < best.1 {
                best = ((before + width / 2) as i64 - pipeline_ns as i64, width);
            }
        }
        best
    }

    fn new(clock: &gst::Clock) -> Self {
        let (offset_ns, _) = Self::measure(clock);
        Self { offset_ns, measured_at_ns: clock::now_ns(), max_step_ns: 0 }
    }

    fn refresh(&mut self, clock: &gst::Clock, now_ns: u64) {
        if now_ns < self.measured_at_ns + OFFSET_REFRESH_NS {
            return;
        }
        let (offset_ns, width_ns) = Self::measure(clock);
        // A bracket wider than 100 µs (preempted between the reads) says little: keep the last.
        if width_ns < 100_000 {
            self.max_step_ns = self.max_step_ns.max(offset_ns.abs_diff(self.offset_ns));
            self.offset_ns = offset_ns;
        }
        self.measured_at_ns = now_ns;
    }

    fn to_monotonic(&self, pipeline_ns: u64) -> u64 {
        (pipeline_ns as i64 + self.offset_ns).max(0) as u64
    }

    fn to_pipeline(&self, monotonic_ns: u64) -> u64 {
        (monotonic_ns as i64 - self.offset_ns).max(0) as u64
    }
}

/// Frames from `[camera.gstreamer]`, paired by capture time.
pub struct GstFrames {
    pipeline: gst::Pipeline,
    clock: gst::Clock,
    offset: ClockOffset,
    /// Left and right (separate pipelines) or the one side-by-side view.
    views: Vec<View>,
    side_by_side: bool,
    tolerance_ns: u64,
    /// Where a replayed recording starts on the video's timeline (PTS), subtracted at capture.
    origin_ns: u64,
    epoch_ns: u64,
    /// The pair `await_frame` returned, copied by `produce`.
    ready: Vec<gst::Sample>,
    frames_before_start: u64,
    max_arrival_lag_ns: u64,
}

/// The element name of a view's appsink.
fn sink_name(view: &str) -> String {
    format!("haptics-{view}-sink")
}

impl GstFrames {
    /// Builds the pipelines and prerolls them, so a missing plugin or a pipeline that cannot
    /// start fails here, before the service reports ready, naming the element and config key.
    /// `origin_s` is the replayed recording's first time (0 without a replay).
    pub fn open(config: &GstreamerConfig, origin_s: f64) -> anyhow::Result<Self> {
        gst::init().context("camera.source = \"gstreamer\": GStreamer failed to initialise")?;
        let (layout, side_by_side): (Vec<(&'static str, &str)>, bool) = match config.views() {
            Some(GstreamerViews::Separate { left, right }) => (vec![("left", left), ("right", right)], false),
            Some(GstreamerViews::SideBySide(stereo)) => (vec![("stereo", stereo)], true),
            None => anyhow::bail!("camera.gstreamer: give .left and .right, or .stereo (see config/README.md)"),
        };
        let pipeline = gst::Pipeline::with_name("haptics-camera");
        let width_px = if side_by_side { 2 * FRAME_WIDTH_PX } else { FRAME_WIDTH_PX };
        let mut views = Vec::new();
        for (view, description) in layout {
            let key = match view {
                "left" => "camera.gstreamer.left",
                "right" => "camera.gstreamer.right",
                _ => "camera.gstreamer.stereo",
            };
            let bin = parse_view(key, view, description, width_px)?;
            pipeline.add(&bin).with_context(|| format!("{key}: cannot add the pipeline"))?;
            let sink = bin
                .downcast_ref::<gst::Bin>()
                .and_then(|b| b.by_name(&sink_name(view)))
                .and_then(|e| e.downcast::<gst_app::AppSink>().ok())
                .with_context(|| format!("{key}: the runtime's appsink is missing from the parsed pipeline"))?;
            views.push(View { key, sink, pending: None, unmatched: 0 });
        }
        let clock: gst::Clock = glib_monotonic_clock();
        pipeline.use_clock(Some(&clock));
        // The base time is set at START (the run's epoch), not when the state changes.
        pipeline.set_start_time(gst::ClockTime::NONE);
        let mut frames = Self {
            pipeline,
            offset: ClockOffset::new(&clock),
            clock,
            views,
            side_by_side,
            tolerance_ns: (config.pair_tolerance_ms * 1e6) as u64,
            origin_ns: (origin_s.max(0.0) * 1e9).round() as u64,
            epoch_ns: 0,
            ready: Vec::new(),
            frames_before_start: 0,
            max_arrival_lag_ns: 0,
        };
        frames.preroll()?;
        Ok(frames)
    }

    fn preroll(&mut self) -> anyhow::Result<()> {
        let changed = self.pipeline.set_state(gst::State::Paused);
        let settled = match changed {
            Ok(gst::StateChangeSuccess::Async) => {
                self.pipeline.state(gst::ClockTime::from_seconds(PREROLL_TIMEOUT_S)).0.map(|_| ())
            }
            Ok(_) => Ok(()),
            Err(e) => Err(e),
        };
        if settled.is_err() {
            let why = self.bus_error().unwrap_or_else(|| "the pipeline refused to start".into());
            let _ = self.pipeline.set_state(gst::State::Null);
            anyhow::bail!("camera.source = \"gstreamer\" failed to start: {why}");
        }
        if self.pipeline.current_state() != gst::State::Paused {
            let keys: Vec<&str> = self.views.iter().map(|v| v.key).collect();
            let _ = self.pipeline.set_state(gst::State::Null);
            anyhow::bail!("{}: the pipeline did not preroll within {PREROLL_TIMEOUT_S} s", keys.join(" / "));
        }
        Ok(())
    }

    /// The first error on the bus, naming the element and the config key of its pipeline.
    fn bus_error(&self) -> Option<String> {
        let bus = self.pipeline.bus()?;
        while let Some(message) = bus.pop_filtered(&[gst::MessageType::Error]) {
            if let gst::MessageView::Error(err) = message.view() {
                let element = message.src().map(|s| s.path_string().to_string()).unwrap_or_else(|| "?".into());
                let key = self
                    .views
                    .iter()
                    // The element's path runs through its view's bin: `…/GstBin:left/GstFileSrc:…`.
                    .find(|v| {
                        let bin = format!("GstBin:{}", view_of(v.key));
                        element.contains(&format!("{bin}/")) || element.ends_with(&bin)
                    })
                    .map(|v| v.key)
                    .unwrap_or("camera.gstreamer");
                let debug = err.debug().map(|d| format!(" ({d})")).unwrap_or_default();
                return Some(format!("{key}: element {element}: {}{debug}", err.error()));
            }
        }
        None
    }

    /// The capture time on CLOCK_MONOTONIC of a sample: base time + running time (PTS through
    /// the segment) on the pipeline clock, plus the measured offset.
    fn capture_ns(&mut self, sample: &gst::Sample) -> Option<u64> {
        let pts = sample.buffer()?.pts()?;
        let running = sample.segment()?.downcast_ref::<gst::ClockTime>()?.to_running_time(pts)?;
        let base = self.pipeline.base_time()?;
        // A live source's buffer from before the base time carries a wrapped (negative) PTS:
        // captured before the run's epoch, like one that maps below it.
        let pipeline_ns = base.nseconds().checked_add(running.nseconds()).unwrap_or(0);
        Some(self.offset.to_monotonic(pipeline_ns))
    }

    /// Pulls the next buffer of view `i` within `timeout_ns`; `Ok(false)`: none yet.
    fn pull(&mut self, i: usize, timeout_ns: u64) -> Result<bool, ProduceError> {
        let Some(sample) = self.views[i].sink.try_pull_sample(gst::ClockTime::from_nseconds(timeout_ns)) else {
            if let Some(why) = self.bus_error() {
                return Err(ProduceError::Source(format!("GStreamer pipeline failed: {why}")));
            }
            if self.views[i].sink.is_eos() {
                return Err(ProduceError::Source(format!("{}: end of stream", self.views[i].key)));
            }
            return Ok(false);
        };
        let Some(capture_ns) = self.capture_ns(&sample) else {
            return Err(ProduceError::Frame(format!("{}: a buffer without a timestamp", self.views[i].key)));
        };
        if capture_ns < self.epoch_ns {
            self.frames_before_start += 1;
            return Ok(true);
        }
        // How far the mapped capture time is from the moment the buffer reached us: the
        // pipeline's latency for a live source, the appsink's sync error for a file.
        let now = clock::now_ns();
        self.max_arrival_lag_ns = self.max_arrival_lag_ns.max(now.abs_diff(capture_ns));
        self.views[i].pending = Some((sample, capture_ns));
        Ok(true)
    }

    /// Counters for the service report.
    pub fn counters(&self) -> Vec<(&'static str, u64)> {
        let unmatched = |key: &str| self.views.iter().find(|v| v.key == key).map_or(0, |v| v.unmatched);
        vec![
            ("gst_unmatched_left", unmatched("camera.gstreamer.left")),
            ("gst_unmatched_right", unmatched("camera.gstreamer.right")),
            ("gst_frames_before_start", self.frames_before_start),
            ("gst_clock_offset_max_step_ns", self.offset.max_step_ns),
            ("gst_arrival_minus_capture_max_ns", self.max_arrival_lag_ns),
        ]
    }
}

impl Drop for GstFrames {
    fn drop(&mut self) {
        let _ = self.pipeline.set_state(gst::State::Null);
    }
}

fn view_of(key: &str) -> &str {
    key.rsplit('.').next().unwrap_or(key)
}

/// A system clock on CLOCK_MONOTONIC (GStreamer's default system clock may be changed by other
/// code in the process; this one is ours).
fn glib_monotonic_clock() -> gst::Clock {
    gst::glib::Object::builder::<gst::SystemClock>().property("clock-type", gst::ClockType::Monotonic).build().upcast()
}

/// Parses one view's pipeline with the runtime's tail into a bin named after the view.
fn parse_view(key: &str, view: &str, description: &str, width_px: u32) -> anyhow::Result<gst::Element> {
    let full = format!(
        "{description} ! videoconvert name=haptics-{view}-convert ! videoscale name=haptics-{view}-scale ! \
         capsfilter name=haptics-{view}-caps caps=video/x-raw,format=RGB,width={width_px},height={FRAME_HEIGHT_PX} ! \
         appsink name={} sync=true max-buffers=8 drop=true",
        sink_name(view)
    );
    let mut context = gst::ParseContext::new();
    let parsed = gst::parse::bin_from_description_full(&full, false, Some(&mut context), gst::ParseFlags::FATAL_ERRORS);
    let bin = match parsed {
        Ok(bin) => bin,
        Err(e) => {
            let missing = context.missing_elements();
            if missing.is_empty() {
                anyhow::bail!("{key}: cannot parse the pipeline `{description}`: {e}");
            }
            let ours = ["videoconvert", "videoscale", "capsfilter", "appsink"];
            let hint: Vec<String> = missing
                .iter()
                .map(|m| {
                    if ours.contains(&m.as_str()) {
                        format!("`{m}` (the runtime's own tail: install gstreamer1.0-plugins-base)")
                    } else {
                        format!("`{m}` (its plugin is not installed; `gst-inspect-1.0 {m}` tells)")
                    }
                })
                .collect();
            anyhow::bail!("{key}: no GStreamer element {}", hint.join(", "));
        }
    };
    bin.set_property("name", view);
    Ok(bin)
}

impl FrameProducer for GstFrames {
    fn kind(&self) -> FrameSource {
        FrameSource::Gstreamer
    }

    fn self_paced(&self) -> bool {
        true
    }

    fn start(&mut self, epoch_ns: u64) -> anyhow::Result<()> {
        self.epoch_ns = epoch_ns;
        // A live source captures from PLAYING on: start it at the epoch, not before.
        clock::sleep_until_ns(epoch_ns);
        self.offset = ClockOffset::new(&self.clock);
        let base = self.offset.to_pipeline(epoch_ns.saturating_sub(self.origin_ns));
        self.pipeline.set_base_time(gst::ClockTime::from_nseconds(base));
        if self.pipeline.set_state(gst::State::Playing).is_err() {
            let why = self.bus_error().unwrap_or_else(|| "the pipeline refused to play".into());
            anyhow::bail!("camera.source = \"gstreamer\" failed to play: {why}");
        }
        Ok(())
    }

    fn await_frame(&mut self, timeout_ns: u64) -> Result<Option<u64>, ProduceError> {
        let deadline = clock::now_ns() + timeout_ns;
        self.offset.refresh(&self.clock, clock::now_ns());
        loop {
            for i in 0..self.views.len() {
                while self.views[i].pending.is_none() {
                    let left_ns = deadline.saturating_sub(clock::now_ns());
                    if !self.pull(i, left_ns)? && clock::now_ns() >= deadline {
                        return Ok(None);
                    }
                }
            }
            let captures: Vec<u64> = self.views.iter().filter_map(|v| v.pending.as_ref().map(|p| p.1)).collect();
            let (earliest, latest) = (captures.iter().min().copied(), captures.iter().max().copied());
            let (Some(earliest), Some(latest)) = (earliest, latest) else { return Ok(None) };
            if latest - earliest <= self.tolerance_ns {
                self.ready.clear();
                for v in &mut self.views {
                    if let Some((sample, _)) = v.pending.take() {
                        self.ready.push(sample);
                    }
                }
                // The earlier view's time: latency measured from it is never flattering.
                return Ok(Some(earliest));
            }
            // No partner within the tolerance: the older buffer's partner was lost; drop it.
            if let Some(v) = self.views.iter_mut().find(|v| v.pending.as_ref().is_some_and(|p| p.1 == earliest)) {
                v.pending = None;
                v.unmatched += 1;
            }
        }
    }

    fn produce(&mut self, _index: u64, _since_epoch_ns: u64, pixels: &mut [u8]) -> Result<u32, ProduceError> {
        let row_bytes = (FRAME_WIDTH_PX * RGB_BYTES_PER_PX) as usize;
        let (left, right) = pixels.split_at_mut(VIEW_BYTES);
        let right = &mut right[..VIEW_BYTES];
        let frame_error = |m: &str| ProduceError::Frame(format!("GStreamer buffer: {m}"));
        let mapped: Vec<(gst::buffer::MappedBuffer<gst::buffer::Readable>, usize)> = self
            .ready
            .drain(..)
            .map(|sample| {
                let caps = sample.caps().ok_or_else(|| frame_error("no caps"))?;
                let info = gst_video::VideoInfo::from_caps(caps).map_err(|_| frame_error("caps are not raw video"))?;
                let stride = info.stride()[0] as usize;
                let buffer = sample.buffer_owned().ok_or_else(|| frame_error("no buffer"))?;
                let map = buffer.into_mapped_buffer_readable().map_err(|_| frame_error("cannot map"))?;
                Ok((map, stride))
            })
            .collect::<Result<_, ProduceError>>()?;
        let need =
            |stride: usize| (FRAME_HEIGHT_PX as usize - 1) * stride + row_bytes * if self.side_by_side { 2 } else { 1 };
        for (map, stride) in &mapped {
            if map.len() < need(*stride) {
                return Err(frame_error(&format!("{} bytes, expected at least {}", map.len(), need(*stride))));
            }
        }
        // The one copy: each view's rows straight into the loaned sample.
        match mapped.as_slice() {
            [(both, stride)] if self.side_by_side => {
                for (y, (l, r)) in left.chunks_exact_mut(row_bytes).zip(right.chunks_exact_mut(row_bytes)).enumerate() {
                    let row = &both[y * stride..y * stride + 2 * row_bytes];
                    l.copy_from_slice(&row[..row_bytes]);
                    r.copy_from_slice(&row[row_bytes..]);
                }
            }
            [(l_map, l_stride), (r_map, r_stride)] => {
                for (out, (map, stride)) in [(left, (l_map, *l_stride)), (right, (r_map, *r_stride))] {
                    for (y, dst) in out.chunks_exact_mut(row_bytes).enumerate() {
                        dst.copy_from_slice(&map[y * stride..y * stride + row_bytes]);
                    }
                }
            }
            _ => return Err(frame_error("no frame was awaited")),
        }
        Ok(u32::MAX)
    }

    fn counters(&self) -> Vec<(&'static str, u64)> {
        GstFrames::counters(self)
    }
}
