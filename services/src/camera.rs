//! camera-ingest: produces stereo frames straight into loaned shared-memory samples, paced by
//! capture time.
//!
//! Lifecycle: create (config, ports, source) → tick (one frame per period: produce in place,
//! publish) → stop (report). Sources: the digital twin's renderer, an image sequence (PNG
//! decoded straight into the sample; JPEG through one decoder buffer), a moving test pattern.

use crate::common::{self, ServiceArgs};
use anyhow::{Context, bail};
use haptics_runtime::config::{CameraSource, Config};
use haptics_runtime::contract::{FRAME_HEIGHT_PX, FRAME_WIDTH_PX, FrameSource, PixelFormat, RGB_BYTES_PER_PX, STEREO_FRAME_BYTES, StereoFrameHeader, VIEW_BYTES};
use haptics_runtime::latency::StageSet;
use haptics_runtime::{clock, lifecycle};
use std::path::{Path, PathBuf};

/// Service name (node name, report file name).
pub const SERVICE: &str = "camera-ingest";

/// A frame that could not be produced; the frame is skipped, counted and logged.
#[derive(Debug, thiserror::Error)]
pub enum ProduceError {
    #[error("image {path}: {message}")]
    Image { path: PathBuf, message: String },
    #[error("frame source: {0}")]
    Source(String),
}

/// Something that writes one stereo frame into a buffer.
pub trait FrameProducer {
    /// What the header's `source` says.
    fn kind(&self) -> FrameSource;
    /// Writes frame `index` (captured `since_epoch_ns` after the run's epoch) into `pixels` (left
    /// view, then right view, tight RGB rows). Returns the demonstration id shown, or `u32::MAX`.
    fn produce(&mut self, index: u64, since_epoch_ns: u64, pixels: &mut [u8]) -> Result<u32, ProduceError>;
}

/// Fills the geometry part of a frame header (tight rows, left view then right view).
pub fn fill_layout(header: &mut StereoFrameHeader) {
    header.width_px = FRAME_WIDTH_PX;
    header.height_px = FRAME_HEIGHT_PX;
    header.pixel_format = PixelFormat::Rgb8 as u32;
    header.row_stride_bytes = FRAME_WIDTH_PX * RGB_BYTES_PER_PX;
    header.left_offset_bytes = 0;
    header.right_offset_bytes = VIEW_BYTES as u64;
    header.payload_bytes = STEREO_FRAME_BYTES as u64;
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
    repeat: bool,
    scratch: Vec<u8>,
}

impl ImageSequence {
    /// Scans `dir` for pairs; an empty or unreadable directory, or a view without its partner, is an error.
    pub fn open(dir: &Path, repeat: bool) -> anyhow::Result<Self> {
        let entries = std::fs::read_dir(dir).with_context(|| format!("cannot read image directory {}", dir.display()))?;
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
                None => bail!("image {} has no right view (expected right{suffix} in {})", left.display(), dir.display()),
            }
        }
        if let Some(orphan) = rights.values().next() {
            bail!("image {} has no left view in {}", orphan.display(), dir.display());
        }
        if pairs.is_empty() {
            bail!("image directory {} holds no left*/right* PNG or JPEG pairs", dir.display());
        }
        Ok(Self { pairs, repeat, scratch: Vec::new() })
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
        let bytes = std::fs::read(path).map_err(|e| err(format!("cannot read: {e}")))?;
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
            let dir = config.camera.image_sequence.dir.as_deref().context("camera.image_sequence.dir is required")?;
            Box::new(ImageSequence::open(dir, config.camera.image_sequence.repeat)?)
        }
        CameraSource::Twin => Box::new(crate::twin_source::TwinFrames::open(config)?),
    })
}

/// The camera-ingest process.
pub fn run(args: &ServiceArgs) -> anyhow::Result<()> {
    let started = common::start(args, SERVICE)?;
    let config = &started.config;
    let publisher = started.endpoint.frame_publisher()?;
    let mut source = open_source(config)?;
    let mut stages = StageSet::new(SERVICE, clock::now_ns());
    let produce = stages.add("camera.produce");
    let publish = stages.add("camera.publish");
    if let Some(cpu) = config.camera.cpu {
        let outcome = lifecycle::make_realtime(Some(cpu), None, false);
        for r in &outcome.refused {
            common::warn(SERVICE, r);
        }
    }
    let period_ns = (1e9 / config.camera.fps) as u64;
    let epoch_ns = common::wait_for_epoch(args)?;
    let (mut published, mut bad_frames, mut late_frames) = (0u64, 0u64, 0u64);
    let mut index = 0u64;
    let mut finished = false;
    while !lifecycle::stop_requested() {
        let capture_ns = epoch_ns + index * period_ns;
        clock::sleep_until_ns(capture_ns);
        if lifecycle::stop_requested() {
            break;
        }
        let t0 = clock::now_ns();
        let mut loan = publisher.loan()?;
        match source.produce(index, capture_ns - epoch_ns, loan.pixels_mut()) {
            Ok(demo_id) => {
                let header = loan.header_mut();
                fill_layout(header);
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
            }
        }
        index += 1;
        // A frame that took longer than a period pushes the next capture into the past: skip
        // ahead to the current period instead of bursting, and count what was skipped.
        let now = clock::now_ns();
        let due = (now.saturating_sub(epoch_ns)) / period_ns;
        if due > index {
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
    common::finish(
        args,
        &stages,
        SERVICE,
        &[("frames_published", published), ("frames_bad", bad_frames), ("frames_not_produced_in_time", late_frames)],
    )
}
