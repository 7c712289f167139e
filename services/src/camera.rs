//! camera-ingest: produces stereo frames straight into loaned shared-memory samples, paced by
//! capture time.
//!
//! Lifecycle: create (config, ports, source) → tick (one frame per period: produce in place,
//! publish) → stop (report). Sources: the digital twin's renderer, an image sequence (PNG
//! decoded straight into the sample; JPEG through one decoder buffer), a moving test pattern.

use crate::common::{self, ServiceArgs};
use anyhow::{Context, bail};
use haptics_runtime::config::{CameraSource, Config};
use haptics_runtime::contract::{FRAME_HEIGHT_PX, FRAME_WIDTH_PX, FrameSource, VIEW_BYTES};
use haptics_runtime::latency::StageSet;
use haptics_runtime::{clock, lifecycle};
use std::path::{Path, PathBuf};

/// How long a self-paced source is waited for before the stop flag is checked again.
const SELF_PACED_POLL_NS: u64 = 50_000_000;

/// Service name (node name, report file name).
pub const SERVICE: &str = "camera-ingest";

/// A frame that could not be produced; the frame is skipped, counted and logged.
#[derive(Debug, thiserror::Error)]
pub enum ProduceError {
    #[error("image {path}: {message}")]
    Image { path: PathBuf, message: String },
    #[error("frame source: {0}")]
    Source(String),
    /// One bad frame of a source that goes on (a malformed buffer).
    #[error("{0}")]
    Frame(String),
}

/// Something that writes one stereo frame into a buffer.
pub trait FrameProducer {
    /// What the header's `source` says.
    fn kind(&self) -> FrameSource;
    /// When frame `index` is captured, after the run's epoch; `None` for a periodic source
    /// (captured at `index / camera.fps`).
    fn capture_offset_ns(&self, _index: u64) -> Option<u64> {
        None
    }
    /// Writes frame `index` (captured `since_epoch_ns` after the run's epoch) into `pixels` (left
    /// view, then right view, tight RGB rows). Returns the demonstration id shown, or `u32::MAX`.
    fn produce(&mut self, index: u64, since_epoch_ns: u64, pixels: &mut [u8]) -> Result<u32, ProduceError>;
    /// Whether frames arrive on the source's own clock (a camera, a pipeline): the loop waits in
    /// `await_frame` instead of sleeping until `capture_offset_ns`.
    fn self_paced(&self) -> bool {
        false
    }
    /// Called once at the run's epoch, before the first frame.
    fn start(&mut self, _epoch_ns: u64) -> anyhow::Result<()> {
        Ok(())
    }
    /// A self-paced source: waits up to `timeout_ns` for the next frame and returns its capture
    /// time (CLOCK_MONOTONIC); `None`: none yet. `produce` then writes that frame.
    fn await_frame(&mut self, _timeout_ns: u64) -> Result<Option<u64>, ProduceError> {
        Ok(None)
    }
    /// Source-specific counters for the service report.
    fn counters(&self) -> Vec<(&'static str, u64)> {
        Vec::new()
    }
}

/// A moving synthetic pattern: a diagonal gradient with a bar that sweeps across, shifted between
/// the views like a disparity. For transport and latency checks; it carries no contact.
pub struct TestPattern;

impl FrameProducer for TestPattern {
    fn kind(&self) -> FrameSource {
        FrameSource::TestPattern
    }

    fn produce(&mut self, index: u64, _since_epoch_ns: u64, pixels: &mut [u8]) -> Result<u32, ProduceError> {
        let w = FRAME_WIDTH_PX as usize;
        let bar = (index as usize * 8) % w;
        for (view, disparity) in [(0usize, 0usize), (1, 24)] {
            let out = &mut pixels[view * VIEW_BYTES..(view + 1) * VIEW_BYTES];
            for (y, row) in out.chunks_exact_mut(w * 3).enumerate() {
                for (x, px) in row.chunks_exact_mut(3).enumerate() {
                    let on_bar = (x + disparity).abs_diff(bar) < 12;
                    px[0] = if on_bar { 255 } else { (x * 255 / w) as u8 };
                    px[1] = if on_bar { 255 } else { (y * 255 / FRAME_HEIGHT_PX as usize) as u8 };
                    px[2] = (index & 0xff) as u8;
                }
            }
        }
        Ok(u32::MAX)
    }
}

/// A directory of stereo pairs: `left<suffix>` and `right<suffix>` with a `.png`, `.jpg` or
/// `.jpeg` extension, sorted by suffix. Every image must be 960×540 RGB (or RGBA, packed).
pub struct ImageSequence {
    pairs: Vec<(PathBuf, PathBuf)>,
    /// Capture offsets from the run's epoch, per pair (a timed frame table); empty: periodic.
    offsets_ns: Vec<u64>,
    repeat: bool,
    scratch: Vec<u8>,
}

impl ImageSequence {
    /// Scans `dir` for pairs; an empty or unreadable directory, or a view without its partner, is an error.
    pub fn open(dir: &Path, repeat: bool) -> anyhow::Result<Self> {
        let entries =
            std::fs::read_dir(dir).with_context(|| format!("cannot read image directory {}", dir.display()))?;
        let mut lefts = std::collections::BTreeMap::new();
        let mut rights = std::collections::BTreeMap::new();
        for entry in entries {
            let path = entry.with_context(|| format!("cannot list {}", dir.display()))?.path();
            let Some(name) = path.file_name().and_then(|n| n.to_str()).map(str::to_owned) else { continue };
            let lower = name.to_ascii_lowercase();
            if !(lower.ends_with(".png") || lower.ends_with(".jpg") || lower.ends_with(".jpeg")) {
                continue;
            }
            if let Some(suffix) = lower.strip_prefix("left") {
                lefts.insert(suffix.to_owned(), path);
            } else if let Some(suffix) = lower.strip_prefix("right") {
                rights.insert(suffix.to_owned(), path);
            }
        }
        let mut pairs = Vec::new();
        for (suffix, left) in &lefts {
            match rights.remove(suffix) {
                Some(right) => pairs.push((left.clone(), right)),
                None => {
                    bail!("image {} has no right view (expected right{suffix} in {})", left.display(), dir.display())
                }
            }
        }
        if let Some(orphan) = rights.values().next() {
            bail!("image {} has no left view in {}", orphan.display(), dir.display());
        }
        if pairs.is_empty() {
            bail!("image directory {} holds no left*/right* PNG or JPEG pairs", dir.display());
        }
        Ok(Self { pairs, offsets_ns: Vec::new(), repeat, scratch: Vec::new() })
    }

    /// Reads a frame table (`time_s`, `left_image`, `right_image` columns; other columns and rows
    /// without images are skipped). Frame times are mapped to the run's clock as
    /// `(time_s − origin_s) / speed`, so a replayed recording and its video stay aligned.
    pub fn open_timed(table: &Path, origin_s: f64, speed: f64) -> anyhow::Result<Self> {
        let bytes = haptics_runtime::file_input::read_bounded(table, haptics_runtime::file_input::MAX_DATA_FILE_BYTES)
            .with_context(|| format!("cannot read frame table {}", table.display()))?;
        let text =
            haptics_runtime::validate::utf8_text(bytes).with_context(|| format!("frame table {}", table.display()))?;
        let base = table.parent().unwrap_or(Path::new("."));
        let mut lines = text.lines().enumerate();
        let (_, header) = lines.next().with_context(|| format!("frame table {} is empty", table.display()))?;
        let cols: Vec<&str> = header.split(',').map(str::trim).collect();
        let find = |name: &str| {
            cols.iter()
                .position(|c| *c == name)
                .with_context(|| format!("frame table {}: missing column `{name}`", table.display()))
        };
        let (t_col, l_col, r_col) = (find("time_s")?, find("left_image")?, find("right_image")?);
        let mut pairs = Vec::new();
        let mut offsets_ns = Vec::new();
        let mut last_t = f64::NEG_INFINITY;
        for (i, line) in lines {
            let cells: Vec<&str> = line.split(',').collect();
            let cell = |c: usize| cells.get(c).map(|s| s.trim()).unwrap_or("");
            let (left, right) = (cell(l_col), cell(r_col));
            if left.is_empty() && right.is_empty() {
                continue;
            }
            let at = |col: &str| format!("frame table {}, line {}, column `{col}`", table.display(), i + 1);
            anyhow::ensure!(!left.is_empty() && !right.is_empty(), "{}: a frame needs both views", at("left_image"));
            let t: f64 = cell(t_col)
                .parse()
                .ok()
                .filter(|t: &f64| t.is_finite())
                .with_context(|| format!("{}: `{}` is not a finite time", at("time_s"), cell(t_col)))?;
            anyhow::ensure!(t > last_t, "{}: time {t} does not increase", at("time_s"));
            anyhow::ensure!(t >= origin_s, "{}: time {t} is before the recording's start {origin_s}", at("time_s"));
            last_t = t;
            pairs.push((base.join(left), base.join(right)));
            offsets_ns.push(((t - origin_s) / speed * 1e9).round() as u64);
        }
        anyhow::ensure!(!pairs.is_empty(), "frame table {} lists no images", table.display());
        Ok(Self { pairs, offsets_ns, repeat: false, scratch: Vec::new() })
    }

    /// Number of stereo pairs.
    pub fn len(&self) -> usize {
        self.pairs.len()
    }

    /// Whether the sequence has no pairs (never true after `open`).
    pub fn is_empty(&self) -> bool {
        self.pairs.is_empty()
    }

    fn decode_into(&mut self, path: &Path, out: &mut [u8]) -> Result<(), ProduceError> {
        let err = |message: String| ProduceError::Image { path: path.to_owned(), message };
        let bytes = haptics_runtime::file_input::read_bounded(path, haptics_runtime::file_input::MAX_DATA_FILE_BYTES)
            .map_err(|e| err(format!("cannot read: {e}")))?;
        let lower = path.to_string_lossy().to_ascii_lowercase();
        let (w, h) = (FRAME_WIDTH_PX as usize, FRAME_HEIGHT_PX as usize);
        if lower.ends_with(".png") {
            let decoder = png::Decoder::new(std::io::Cursor::new(&bytes));
            let mut reader = decoder.read_info().map_err(|e| err(format!("corrupt PNG: {e}")))?;
            let info = reader.info();
            if (info.width as usize, info.height as usize) != (w, h) {
                return Err(err(format!("is {}×{}, expected {w}×{h}", info.width, info.height)));
            }
            match reader.output_color_type() {
                (png::ColorType::Rgb, png::BitDepth::Eight) => {
                    // Decoded straight into the shared-memory view: no intermediate copy.
                    reader.next_frame(out).map_err(|e| err(format!("corrupt PNG data: {e}")))?;
                }
                (png::ColorType::Rgba, png::BitDepth::Eight) => {
                    self.scratch.resize(w * h * 4, 0);
                    reader.next_frame(&mut self.scratch).map_err(|e| err(format!("corrupt PNG data: {e}")))?;
                    pack_rgba(&self.scratch, out);
                }
                other => return Err(err(format!("has colour type {other:?}; expected 8-bit RGB or RGBA"))),
            }
        } else {
            let mut decoder = jpeg_decoder::Decoder::new(std::io::Cursor::new(&bytes));
            let pixels = decoder.decode().map_err(|e| err(format!("corrupt JPEG: {e}")))?;
            let info = decoder.info().ok_or_else(|| err("JPEG without a header".into()))?;
            if (info.width as usize, info.height as usize) != (w, h) {
                return Err(err(format!("is {}×{}, expected {w}×{h}", info.width, info.height)));
            }
            if info.pixel_format != jpeg_decoder::PixelFormat::RGB24 {
                return Err(err(format!("has pixel format {:?}; expected RGB", info.pixel_format)));
            }
            // jpeg-decoder decodes into its own buffer: one copy into the sample.
            out.copy_from_slice(&pixels);
        }
        Ok(())
    }
}

fn pack_rgba(rgba: &[u8], rgb: &mut [u8]) {
    for (src, dst) in rgba.chunks_exact(4).zip(rgb.chunks_exact_mut(3)) {
        dst.copy_from_slice(&src[..3]);
    }
}

impl FrameProducer for ImageSequence {
    fn kind(&self) -> FrameSource {
        FrameSource::ImageSequence
    }

    fn capture_offset_ns(&self, index: u64) -> Option<u64> {
        // Past the table's end: right after the last frame, so `produce` promptly reports the end.
        let last = *self.offsets_ns.last()?;
        Some(self.offsets_ns.get(index as usize).copied().unwrap_or(last + 1))
    }

    fn produce(&mut self, index: u64, _since_epoch_ns: u64, pixels: &mut [u8]) -> Result<u32, ProduceError> {
        let n = self.pairs.len() as u64;
        if !self.repeat && index >= n {
            return Err(ProduceError::Source("image sequence finished".into()));
        }
        let (left, right) = self.pairs[(index % n) as usize].clone();
        let (l, r) = pixels.split_at_mut(VIEW_BYTES);
        self.decode_into(&left, l)?;
        self.decode_into(&right, &mut r[..VIEW_BYTES])?;
        Ok(u32::MAX)
    }
}

/// Builds the configured frame source.
pub fn open_source(config: &Config) -> anyhow::Result<Box<dyn FrameProducer>> {
    Ok(match config.camera.source {
        CameraSource::TestPattern => Box::new(TestPattern),
        CameraSource::ImageSequence => {
            match (&config.camera.image_sequence.frames, &config.camera.image_sequence.dir) {
                (Some(table), _) => {
                    let (origin_s, speed) = replay_clock(config)?;
                    Box::new(ImageSequence::open_timed(table, origin_s, speed)?)
                }
                (None, Some(dir)) => Box::new(ImageSequence::open(dir, config.camera.image_sequence.repeat)?),
                (None, None) => anyhow::bail!("camera.image_sequence.dir or .frames is required"),
            }
        }
        CameraSource::Twin => Box::new(crate::twin_source::TwinFrames::open(config)?),
        #[cfg(feature = "gstreamer")]
        CameraSource::Gstreamer => {
            let (origin_s, _) = replay_clock(config)?;
            Box::new(crate::gst_camera::GstFrames::open(&config.camera.gstreamer, origin_s)?)
        }
        #[cfg(not(feature = "gstreamer"))]
        CameraSource::Gstreamer => anyhow::bail!(
            "camera.source = \"gstreamer\": this build has no GStreamer support; rebuild with \
             `cargo build --release --features haptics-services/gstreamer` (see README)"
        ),
    })
}

/// The clock a timed frame table plays on: the replayed recording's first sample time and its
/// speed, so frame `t` is captured when the kinematics replay publishes the sample at `t`
/// (without a replay: time 0, real time).
fn replay_clock(config: &Config) -> anyhow::Result<(f64, f64)> {
    use haptics_runtime::config::KinematicsSource;
    if config.kinematics.source != KinematicsSource::Replay {
        return Ok((0.0, 1.0));
    }
    // The same reader as the kinematics replay, so both agree on the recording's first time.
    let (_, recording) = haptics_runtime::robot_io::replay::open_replay(&config.kinematics.replay)?;
    Ok((recording.sample(0).time_s, config.kinematics.replay.speed))
}

/// The camera-ingest process.
pub fn run(args: &ServiceArgs) -> anyhow::Result<()> {
    let started = common::start(args, SERVICE)?;
    let config = &started.config;
    let publisher = started.endpoint.frame_publisher()?;
    let mut stages = StageSet::new(SERVICE, clock::now_ns());
    let produce = stages.add("camera.produce");
    let publish = stages.add("camera.publish");
    // After the latency writer thread exists (it stays best-effort), before the source's set-up
    // (the twin renders its backgrounds), which on a loaded machine would otherwise wait its turn.
    let c = &config.camera;
    for r in lifecycle::schedule(c.cpu, c.realtime_priority, c.nice).refused {
        common::warn(SERVICE, r);
    }
    let mut source = open_source(config)?;
    let period_ns = (1e9 / config.camera.fps) as u64;
    let epoch_ns = common::wait_for_epoch(args)?;
    source.start(epoch_ns)?;
    common::begin_stages(args, &mut stages, epoch_ns);
    let (mut published, mut bad_frames, mut late_frames) = (0u64, 0u64, 0u64);
    // 0 on a normal start (the epoch lies ahead); after a restart on the run's epoch, the
    // current period: a rejoining camera captures now, not from the start of the run.
    let mut index = if source.self_paced() {
        0
    } else {
        next_due_index(source.as_ref(), 0, clock::now_ns().saturating_sub(epoch_ns), period_ns)
    };
    let mut finished = false;
    // The first frame that could not be produced, for the error when none could.
    let mut first_bad: Option<String> = None;
    while !lifecycle::stop_requested() {
        let capture_ns = if source.self_paced() {
            match source.await_frame(SELF_PACED_POLL_NS) {
                Ok(Some(capture_ns)) => capture_ns,
                Ok(None) => continue,
                Err(ProduceError::Source(message)) => {
                    eprintln!("[{SERVICE}] {message}; no more frames");
                    finished = true;
                    break;
                }
                Err(e) => {
                    bad_frames += 1;
                    eprintln!("[{SERVICE}] frame skipped: {e}");
                    first_bad.get_or_insert_with(|| e.to_string());
                    continue;
                }
            }
        } else {
            let capture_ns = epoch_ns + source.capture_offset_ns(index).unwrap_or(index * period_ns);
            clock::sleep_until_ns(capture_ns);
            capture_ns
        };
        if lifecycle::stop_requested() {
            break;
        }
        let t0 = clock::now_ns();
        let mut loan = publisher.loan()?;
        match source.produce(index, capture_ns.saturating_sub(epoch_ns), loan.pixels_mut()) {
            Ok(demo_id) => {
                let header = loan.header_mut();
                header.fill_packed_layout();
                header.seq = index;
                header.capture_ns = capture_ns;
                header.source = source.kind() as u32;
                header.demo_id = demo_id;
                let t1 = clock::now_ns();
                stages.record(produce, t1 - t0);
                loan.send(clock::now_ns())?;
                stages.record(publish, clock::now_ns() - t1);
                published += 1;
            }
            Err(ProduceError::Source(message)) => {
                eprintln!("[{SERVICE}] {message}; no more frames");
                finished = true;
                break;
            }
            Err(e) => {
                bad_frames += 1;
                eprintln!("[{SERVICE}] frame {index} skipped: {e}");
                first_bad.get_or_insert_with(|| e.to_string());
            }
        }
        index += 1;
        stages.rotate(clock::now_ns());
        // A frame that took longer than a period pushes the next capture into the past: skip
        // ahead to the current period instead of bursting, and count what was skipped.
        if !source.self_paced() {
            let due = next_due_index(source.as_ref(), index, clock::now_ns().saturating_sub(epoch_ns), period_ns);
            late_frames += due - index;
            index = due;
        }
    }
    if finished {
        // An exhausted sequence keeps the process alive until the run ends, so the launcher
        // does not mistake the end of the input for a crash.
        while !lifecycle::stop_requested() {
            clock::sleep_until_ns(clock::now_ns() + 10_000_000);
        }
    }
    let mut counters =
        vec![("frames_published", published), ("frames_bad", bad_frames), ("frames_not_produced_in_time", late_frames)];
    counters.extend(source.counters());
    common::finish(args, &mut stages, SERVICE, &counters)?;
    // Like a kinematics source that produced nothing: a camera none of whose frames could be
    // produced is a failed run, not a quiet one.
    if let (0, Some(first)) = (published, first_bad) {
        bail!("no frame could be produced ({bad_frames} bad); the first: {first}");
    }
    Ok(())
}

/// The first frame at or after `index` whose period has not ended `since_epoch_ns` into the run.
fn next_due_index(source: &dyn FrameProducer, mut index: u64, since_epoch_ns: u64, period_ns: u64) -> u64 {
    while source.capture_offset_ns(index).unwrap_or(index * period_ns) + period_ns <= since_epoch_ns {
        index += 1;
    }
    index
}
