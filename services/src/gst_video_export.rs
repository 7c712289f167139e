//! `haptics dataset export --video` (feature `gstreamer`): each exported demonstration's rendered
//! stereo frames as one video file, `demo_NNN/video.mkv` — side by side (left half = left view,
//! 1920×540), MJPEG at high quality in Matroska, each frame's timestamp its recorded capture time
//! (`frames.csv` `time_s`), so `camera.gstreamer.stereo = "filesrc location=… ! matroskademux !
//! jpegdec"` replays it through the same GStreamer path as a camera, on the same clock as the
//! demonstration's `kinematics.csv`.

use crate::camera::{FrameProducer, ImageSequence};
use anyhow::Context;
use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app as gst_app;
use haptics_runtime::contract::{FRAME_HEIGHT_PX, FRAME_WIDTH_PX, RGB_BYTES_PER_PX, STEREO_FRAME_BYTES, VIEW_BYTES};
use std::path::{Path, PathBuf};

/// The file name written into each demonstration directory.
pub const VIDEO_FILE: &str = "video.mkv";
/// How long the muxer may take to finish a file after the last frame.
const FINISH_TIMEOUT_S: u64 = 60;

/// Writes `video.mkv` beside every `frames.csv` under `dataset_dir` that lists images; returns the
/// files written.
pub fn write_videos(dataset_dir: &Path, jpeg_quality: u8) -> anyhow::Result<Vec<PathBuf>> {
    gst::init().context("dataset export --video: GStreamer failed to initialise")?;
    let mut demos: Vec<PathBuf> = std::fs::read_dir(dataset_dir)
        .with_context(|| format!("cannot read {}", dataset_dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("frames.csv").is_file())
        .collect();
    demos.sort();
    let mut written = Vec::new();
    for demo in demos {
        let table = demo.join("frames.csv");
        // A demonstration whose table lists no images has nothing to encode.
        let Ok(sequence) = ImageSequence::open_timed(&table, 0.0, 1.0) else { continue };
        let out = demo.join(VIDEO_FILE);
        encode(sequence, &out, jpeg_quality).with_context(|| format!("cannot write {}", out.display()))?;
        written.push(out);
    }
    Ok(written)
}

fn encode(mut sequence: ImageSequence, out: &Path, jpeg_quality: u8) -> anyhow::Result<()> {
    let (w, h) = (FRAME_WIDTH_PX as usize, FRAME_HEIGHT_PX as usize);
    let description = format!(
        "appsrc name=frames format=time block=true caps=video/x-raw,format=RGB,width={},height={h},framerate=0/1 ! \
         videoconvert ! jpegenc quality={jpeg_quality} ! matroskamux ! filesink name=file",
        2 * w
    );
    let pipeline = gst::parse::launch(&description)
        .context("the encoder pipeline (needs appsrc, videoconvert, jpegenc, matroskamux: gstreamer1.0-plugins-base and -good)")?
        .downcast::<gst::Pipeline>()
        .map_err(|_| anyhow::anyhow!("the encoder description is not a pipeline"))?;
    let by_name = |name: &str| pipeline.by_name(name).with_context(|| format!("encoder element `{name}` missing"));
    by_name("file")?.set_property("location", out.to_string_lossy().as_ref());
    let src = by_name("frames")?
        .downcast::<gst_app::AppSrc>()
        .map_err(|_| anyhow::anyhow!("encoder element `frames` is not an appsrc"))?;
    pipeline.set_state(gst::State::Playing).map_err(|_| anyhow::anyhow!("the encoder pipeline failed to start"))?;
    let result = push_frames(&mut sequence, &src, w, h).and_then(|()| finish(&pipeline));
    let _ = pipeline.set_state(gst::State::Null);
    result
}

fn push_frames(sequence: &mut ImageSequence, src: &gst_app::AppSrc, w: usize, h: usize) -> anyhow::Result<()> {
    let row_bytes = w * RGB_BYTES_PER_PX as usize;
    let mut views = vec![0u8; STEREO_FRAME_BYTES];
    for index in 0..sequence.len() as u64 {
        let pts_ns = sequence.capture_offset_ns(index).unwrap_or(0);
        sequence.produce(index, pts_ns, &mut views)?;
        let mut buffer = gst::Buffer::with_size(2 * VIEW_BYTES).context("cannot allocate a frame buffer")?;
        {
            let buffer = buffer.get_mut().context("a new buffer is not writable")?;
            buffer.set_pts(gst::ClockTime::from_nseconds(pts_ns));
            let mut map = buffer.map_writable().context("cannot map a frame buffer")?;
            let (left, right) = views.split_at(VIEW_BYTES);
            for (y, row) in map.chunks_exact_mut(2 * row_bytes).take(h).enumerate() {
                row[..row_bytes].copy_from_slice(&left[y * row_bytes..(y + 1) * row_bytes]);
                row[row_bytes..].copy_from_slice(&right[y * row_bytes..(y + 1) * row_bytes]);
            }
        }
        src.push_buffer(buffer).map_err(|e| anyhow::anyhow!("the encoder refused frame {index}: {e:?}"))?;
    }
    src.end_of_stream().map_err(|e| anyhow::anyhow!("cannot end the stream: {e:?}"))?;
    Ok(())
}

/// Waits for the muxer to write the file's end (EOS), or the first error.
fn finish(pipeline: &gst::Pipeline) -> anyhow::Result<()> {
    let bus = pipeline.bus().context("the encoder pipeline has no bus")?;
    let message = bus
        .timed_pop_filtered(
            gst::ClockTime::from_seconds(FINISH_TIMEOUT_S),
            &[gst::MessageType::Eos, gst::MessageType::Error],
        )
        .with_context(|| format!("the encoder did not finish within {FINISH_TIMEOUT_S} s"))?;
    if let gst::MessageView::Error(err) = message.view() {
        let element = message.src().map(|s| s.path_string().to_string()).unwrap_or_default();
        anyhow::bail!("encoder element {element}: {}", err.error());
    }
    Ok(())
}
