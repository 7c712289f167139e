#![allow(clippy::expect_used, reason = "a failed frame aborts the measurement, which is the point")]
//! `camera.produce` of the GStreamer source (feature `gstreamer`) at 960×540 stereo, 30 Hz, against
//! the default camera path (the twin's renderer) and a memcpy of one stereo frame, in the same run.
//!
//! `cargo run --release -p haptics-services --features gstreamer --example bench_camera_gstreamer`
//! (an example of haptics-services, which `haptics bench` lives in, so the bench crate needs no
//! GStreamer and no dependency back on the services)
//!
//! Two live `videotestsrc` pipelines at the contract's size (so `videoscale` passes through and
//! `videoconvert` only converts to RGB). `camera.produce` is what camera-ingest times: from a
//! paired frame to its pixels in the (here: plain) buffer. The conversion runs on GStreamer's
//! streaming threads, outside that stage, so the process CPU time per frame is reported too.

use haptics_bench::{Series, print_table, time_each};
use haptics_runtime::config::Config;
use haptics_runtime::config::gstreamer::GstreamerConfig;
use haptics_runtime::contract::STEREO_FRAME_BYTES;
use haptics_services::camera::FrameProducer;
use haptics_services::gst_camera::GstFrames;
use haptics_services::twin_source::TwinFrames;
use std::hint::black_box;
use std::time::Instant;

const FRAMES: usize = 150;
const PERIOD_NS: u64 = 33_333_333;

fn cpu_ns() -> u64 {
    // SAFETY: getrusage writes into the zeroed struct we own.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: RUSAGE_SELF with a valid pointer.
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) };
    let t = |tv: libc::timeval| tv.tv_sec as u64 * 1_000_000_000 + tv.tv_usec as u64 * 1_000;
    t(usage.ru_utime) + t(usage.ru_stime)
}

fn main() -> anyhow::Result<()> {
    let mut out = vec![0u8; STEREO_FRAME_BYTES];
    let src = vec![7u8; STEREO_FRAME_BYTES];
    let memcpy = time_each("memcpy stereo frame (baseline)", 20, FRAMES, || {
        out.copy_from_slice(black_box(&src));
        black_box(&out);
    });

    let config = Config::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/default.toml"))?;
    let mut twin = TwinFrames::open(&config)?;
    let mut index = 0u64;
    let twin_produce = time_each("camera.produce twin (default path)", 5, FRAMES, || {
        black_box(twin.produce(index, index * PERIOD_NS, &mut out).expect("twin frame"));
        index += 1;
    });

    let view = |pattern: &str| {
        Some(format!("videotestsrc is-live=true pattern={pattern} ! video/x-raw,framerate=30/1,width=960,height=540"))
    };
    let gst_config = GstreamerConfig { left: view("ball"), right: view("smpte"), ..GstreamerConfig::default() };
    let mut gst = GstFrames::open(&gst_config, 0.0)?;
    gst.start(haptics_runtime::clock::now_ns())?;
    let mut gst_produce = Series::new("camera.produce gstreamer 2×960×540");
    let mut gst_wait = Series::new("gstreamer frame interval");
    let (cpu_start, wall_start) = (cpu_ns(), Instant::now());
    let mut last_capture = None;
    let mut produced = 0u64;
    while produced < FRAMES as u64 + 5 {
        let Some(capture_ns) = gst.await_frame(1_000_000_000)? else { anyhow::bail!("no frame within 1 s") };
        let start = Instant::now();
        gst.produce(produced, 0, &mut out)?;
        if produced >= 5 {
            gst_produce.record_ns(start.elapsed().as_nanos() as u64);
            if let Some(last) = last_capture {
                gst_wait.record_ns(capture_ns - last);
            }
        }
        last_capture = Some(capture_ns);
        produced += 1;
    }
    let (cpu, wall) = (cpu_ns() - cpu_start, wall_start.elapsed());
    print_table(
        "camera.produce, 960×540 stereo RGB at 30 Hz (machine shared with other builds: compare ratios)",
        &[&memcpy, &twin_produce, &gst_produce, &gst_wait],
        Some("memcpy stereo frame (baseline)"),
    );
    println!(
        "gstreamer: {produced} frames in {:.2} s = {:.1} frames/s; process CPU {:.2} ms per frame (conversion threads included); {:?}",
        wall.as_secs_f64(),
        produced as f64 / wall.as_secs_f64(),
        cpu as f64 / 1e6 / produced as f64,
        gst.counters()
    );
    println!(
        "ratio camera.produce gstreamer / twin: p50 {:.3}, p99 {:.3}",
        gst_produce.p(0.5) as f64 / twin_produce.p(0.5).max(1) as f64,
        gst_produce.p(0.99) as f64 / twin_produce.p(0.99).max(1) as f64
    );
    Ok(())
}
