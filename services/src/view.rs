//! view: the browser view of a running pipeline (`haptics run --view ADDR`).
//!
//! A process of its own that only subscribes: it is started by the launcher after the five
//! services and is no part of the force path (nothing waits on it, its death does not stop the
//! run; it keeps off the force loop's core and runs at the lowest priority). About 30 times a
//! second it drains what the pipeline published since (ForceCommand, GroundTruth,
//! VisionEstimate), decimates it and pushes one event to every page over Server-Sent Events
//! (`view_http.rs`). Twice a second it takes the newest stereo frame and shrinks it to a
//! thumbnail; once a second it reads the latency intervals the services append to
//! `<report-dir>/<service>.live.hlog` (`--live-latency`).

use crate::common::{self, ServiceArgs};
use crate::view_http::{self, Hub};
use anyhow::Context;
use haptics_runtime::contract::{
    ContactCode, FORCE_METHODS, ForceCommand, GroundTruth, STEREO_KEYPOINTS, VisionEstimate, fault_flags, vision_flags,
};
use haptics_runtime::estimation::Method;
use haptics_runtime::latency::{self, read_hlog_intervals};
use haptics_runtime::{clock, lifecycle};
use hdrhistogram::Histogram;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// Service name (node name).
pub const SERVICE: &str = "view";
/// Events per second pushed to the pages.
const EVENTS_PER_S: u64 = 30;
/// One force point per this many ticks (1 kHz → 100 Hz on the plots).
const TICK_DECIMATION: u64 = 10;
/// Counter updates per second.
const COUNTER_EVENTS_PER_S: u64 = 5;
/// Thumbnails per second.
const THUMBNAILS_PER_S: u64 = 2;
/// Thumbnail scale: 1/4 of each view (960×540 → 240×135).
const THUMBNAIL_STEP: usize = 4;
/// A thumbnail waits this long for the estimate of its frame before it is shown without one.
const ESTIMATE_WAIT_NS: u64 = 300_000_000;
/// Ground-truth samples kept to pair with commands by kinematics sequence number.
const TRUTH_RING: usize = 512;
/// Vision estimates kept to pair with thumbnails by frame sequence number.
const ESTIMATE_RING: usize = 16;

/// `view` options: the service's common ones plus the address to serve.
#[derive(Debug, clap::Parser)]
pub struct ViewArgs {
    #[command(flatten)]
    pub service: ServiceArgs,
    /// Address to serve the page on (port 0: any free port, printed).
    #[arg(long)]
    pub listen: SocketAddr,
}

/// The line the view prints once it serves (the launcher and tests look for it).
pub const SERVING_PREFIX: &str = "[view] serving http://";

/// Keeps the view below every service in priority (`common::start` already keeps it off the
/// force loop's core).
fn stay_out_of_the_way() -> Vec<String> {
    let mut notes = Vec::new();
    // SAFETY: setpriority on this process only, with constant arguments.
    if unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, 19) } != 0 {
        notes.push("could not lower its priority".to_owned());
    }
    notes
}

/// The series of one event, columnar (what uPlot plots).
#[derive(Default)]
struct Batch {
    t_s: Vec<f64>,
    cmd_n: [Vec<f64>; 3],
    raw_n: [Vec<f64>; 3],
    sensor_n: [Vec<Option<f64>>; 3],
    method_n: Vec<[Vec<f64>; 3]>,
    stiffness: [Vec<f64>; 4],
    contact: Vec<u32>,
    vision_contact: Vec<u32>,
    sensor_contact: Vec<Option<u32>>,
    prob_t_s: Vec<f64>,
    prob: Vec<Option<f32>>,
    onsets_s: Vec<f64>,
}

/// Counters shown on the page (highlighted there when they change).
#[derive(Default)]
struct Counters {
    ticks_seen: u64,
    last_tick_seq: Option<u64>,
    /// Ticks the view never saw (its queue overflowed): the view's own loss, not the pipeline's.
    view_missed_ticks: u64,
    estimates_seen: u64,
    frames_skipped_by_vision: u64,
    contact_onsets: u64,
    fault_ticks: BTreeMap<&'static str, u64>,
    faults_now: u32,
    thumbnails: u64,
    latency_files: u64,
    latency_errors: u64,
}

/// A pending thumbnail: made from a frame, waiting for that frame's estimate.
struct Thumbnail {
    frame_seq: u64,
    taken_ns: u64,
    png: Vec<u8>,
    width: u32,
    height: u32,
}

/// Shrinks both views of a frame side by side to RGB bytes: the mean of 4 pixels near the centre
/// of each `THUMBNAIL_STEP`² block (a full box filter reads 4× more of the 6 MB frame for a
/// thumbnail nobody can tell apart).
pub fn shrink_stereo(
    pixels: &[u8],
    left: std::ops::Range<usize>,
    right: std::ops::Range<usize>,
    width: usize,
    height: usize,
    stride: usize,
) -> (Vec<u8>, usize, usize) {
    let (tw, th) = (width / THUMBNAIL_STEP, height / THUMBNAIL_STEP);
    let mut out = vec![0u8; 2 * tw * th * 3];
    for (view, range) in [left, right].into_iter().enumerate() {
        let src = &pixels[range];
        for ty in 0..th {
            for tx in 0..tw {
                let mut sum = [0u32; 3];
                let centre = THUMBNAIL_STEP / 2;
                for dy in centre - 1..=centre {
                    let row = (ty * THUMBNAIL_STEP + dy) * stride;
                    for dx in centre - 1..=centre {
                        let p = row + (tx * THUMBNAIL_STEP + dx) * 3;
                        for (c, s) in sum.iter_mut().enumerate() {
                            *s += u32::from(src[p + c]);
                        }
                    }
                }
                let o = (ty * 2 * tw + view * tw + tx) * 3;
                for c in 0..3 {
                    out[o + c] = (sum[c] / 4) as u8;
                }
            }
        }
    }
    (out, 2 * tw, th)
}

fn encode_png(rgb: &[u8], width: usize, height: usize) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, width as u32, height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let mut writer = enc.write_header().context("thumbnail PNG header")?;
    writer.write_image_data(rgb).context("thumbnail PNG data")?;
    writer.finish().context("thumbnail PNG end")?;
    Ok(out)
}

/// One stage's latency as the view has read it so far.
struct StageLatency {
    service: &'static str,
    whole: Histogram<u64>,
    last: Histogram<u64>,
    last_end_s: f64,
}

/// A service's live interval log, read incrementally.
struct LiveLog {
    service: &'static str,
    path: PathBuf,
    offset: usize,
    /// The header lines (up to the legend), prepended to each new chunk so it parses alone.
    header: Vec<u8>,
}

impl LiveLog {
    /// The intervals appended since the last call (complete lines only).
    fn read_new(&mut self) -> Result<Vec<latency::HlogInterval>, String> {
        let Ok(bytes) = std::fs::read(&self.path) else { return Ok(Vec::new()) };
        if bytes.len() < self.offset {
            // A new run truncated it: start over.
            self.offset = 0;
            self.header.clear();
        }
        let Some(end) = bytes.iter().rposition(|b| *b == b'\n').map(|i| i + 1) else { return Ok(Vec::new()) };
        if end <= self.offset {
            return Ok(Vec::new());
        }
        let chunk = &bytes[self.offset..end];
        if self.header.is_empty() {
            let legend = chunk
                .split(|b| *b == b'\n')
                .position(|line| line == latency::HLOG_LEGEND.as_bytes())
                .ok_or_else(|| format!("{}: no legend line", self.path.display()))?;
            let header_len: usize = chunk.split(|b| *b == b'\n').take(legend + 1).map(|l| l.len() + 1).sum();
            self.header = chunk[..header_len].to_vec();
            self.offset += header_len;
            return self.read_new();
        }
        let mut text = self.header.clone();
        text.extend_from_slice(chunk);
        self.offset = end;
        read_hlog_intervals(&text).map(|c| c.intervals).map_err(|e| format!("{}: {e}", self.path.display()))
    }
}

/// Values at ascending `quantiles` in one pass over the histogram's counts (a `value_at_quantile`
/// per quantile would walk them once each, which at ~40 points × 20 stages a second is the
/// view's biggest cost).
pub fn values_at_quantiles(hist: &Histogram<u64>, quantiles: &[f64]) -> Vec<u64> {
    let n = hist.len();
    let mut out = Vec::with_capacity(quantiles.len());
    let mut seen = 0u64;
    for v in hist.iter_recorded() {
        seen += v.count_since_last_iteration();
        let value = hist.highest_equivalent(v.value_iterated_to());
        while let Some(q) = quantiles.get(out.len()) {
            // As `value_at_quantile`: the first value with at least ⌈q·n⌉ (≥ 1) samples at or below it.
            let needed = ((q * n as f64).ceil() as u64).max(1);
            if seen < needed {
                break;
            }
            out.push(value);
        }
    }
    out.resize(quantiles.len(), hist.max());
    out
}

/// The HdrHistogram percentile curve of a histogram: x = 1 / (1 − quantile) (the classic log
/// axis: 10 = p90, 100 = p99 …), y = value in µs, from p0 to the largest quantile the count
/// supports, plus the maximum.
pub fn percentile_curve(hist: &Histogram<u64>) -> Vec<[f64; 2]> {
    if hist.is_empty() {
        return Vec::new();
    }
    let n = hist.len() as f64;
    // Eight points per decade of 1 / (1 − q).
    let xs: Vec<f64> = (0..).map(|k| 10f64.powf(f64::from(k) / 8.0)).take_while(|x| *x < n).collect();
    let qs: Vec<f64> = xs.iter().map(|x| 1.0 - 1.0 / x).collect();
    let values = values_at_quantiles(hist, &qs);
    let mut points: Vec<[f64; 2]> = xs.iter().zip(values).map(|(x, v)| [*x, v as f64 / 1e3]).collect();
    points.push([n, hist.max() as f64 / 1e3]);
    points
}

/// A stage's percentiles as the page's table shows them (µs), and its curve.
pub fn stage_row(name: &str, service: &str, whole: &Histogram<u64>) -> serde_json::Map<String, Value> {
    let keys = ["p50_us", "p90_us", "p99_us", "p999_us"];
    let values = values_at_quantiles(whole, &[0.5, 0.9, 0.99, 0.999]);
    let mut row = serde_json::Map::new();
    row.insert("name".into(), name.into());
    row.insert("service".into(), service.into());
    row.insert("count".into(), whole.len().into());
    for (key, v) in keys.iter().zip(values) {
        row.insert((*key).into(), (v as f64 / 1e3).into());
    }
    row.insert("max_us".into(), (whole.max() as f64 / 1e3).into());
    row.insert("curve".into(), json!(percentile_curve(whole)));
    row
}

/// The view process.
pub fn run(args: &ViewArgs) -> anyhow::Result<()> {
    let started = common::start(&args.service, SERVICE)?;
    let config = &started.config;
    for note in stay_out_of_the_way() {
        common::warn(SERVICE, note);
    }
    let commands = started.endpoint.subscriber::<ForceCommand>()?;
    let truth = started.endpoint.subscriber::<GroundTruth>()?;
    let vision = started.endpoint.subscriber::<VisionEstimate>()?;
    let frames = started.endpoint.frame_subscriber()?;
    let hub = Arc::new(Hub::default());
    let (listener, local) =
        view_http::bind(args.listen).with_context(|| format!("--view {}: cannot listen", args.listen))?;
    view_http::serve(listener, hub.clone()).context("cannot start the view's HTTP thread")?;
    println!("{SERVING_PREFIX}{local}/");

    let origin_ns = clock::now_ns();
    let t_s = |ns: u64| (ns as f64 - origin_ns as f64) / 1e9;
    let methods: Vec<&str> = Method::ALL.iter().map(|m| m.name()).collect();
    let crop_size = config.vision.models.contact.as_ref().map(|c| c.size);
    hub.broadcast_sticky(
        "meta",
        &json!({
            "instance": started.instance,
            "methods": methods,
            "contact_codes": ContactCode::NAMES.iter().map(|(_, n)| *n).collect::<Vec<_>>(),
            "fault_names": fault_flags::NAMES.iter().map(|(_, n)| *n).collect::<Vec<_>>(),
            "informational_faults": fault_flags::NAMES.iter().filter(|(b, _)| fault_flags::INFORMATIONAL & b != 0).map(|(_, n)| *n).collect::<Vec<_>>(),
            "window_s": 10,
        })
        .to_string(),
    );

    let mut logs: Vec<LiveLog> = match &args.service.report_dir {
        Some(dir) => crate::launcher::SERVICES
            .iter()
            .map(|s| LiveLog { service: s, path: latency::live_hlog_path(dir, s), offset: 0, header: Vec::new() })
            .collect(),
        None => Vec::new(),
    };
    let mut stages: BTreeMap<String, StageLatency> = BTreeMap::new();
    let mut counters = Counters::default();
    let mut truth_ring = [GroundTruth::default(); TRUTH_RING];
    let mut estimates = [VisionEstimate::default(); ESTIMATE_RING];
    let mut last_vision_contact = ContactCode::Free as u32;
    let mut selected_method = None;
    let mut pending: Option<Thumbnail> = None;
    let period_ns = 1_000_000_000 / EVENTS_PER_S;
    let mut next_ns = clock::now_ns();
    let mut iteration = 0u64;
    while !lifecycle::stop_requested() {
        next_ns += period_ns;
        let now = clock::now_ns();
        if next_ns > now {
            std::thread::sleep(Duration::from_nanos(next_ns - now));
        } else {
            next_ns = now;
        }
        iteration += 1;
        let mut batch = Batch { method_n: vec![Default::default(); FORCE_METHODS], ..Batch::default() };
        truth.drain(|g| truth_ring[g.seq as usize % TRUTH_RING] = *g)?;
        vision.drain(|v| {
            counters.estimates_seen += 1;
            counters.frames_skipped_by_vision = v.frames_skipped;
            estimates[v.frame_seq as usize % ESTIMATE_RING] = *v;
            batch.prob_t_s.push(t_s(v.frame_capture_ns));
            let valid = v.has(vision_flags::CONTACT_VALID) && v.contact_probability.is_finite();
            batch.prob.push(valid.then_some(v.contact_probability));
        })?;
        commands.drain(|c| {
            counters.ticks_seen += 1;
            if let Some(last) = counters.last_tick_seq
                && c.tick_seq > last + 1
            {
                counters.view_missed_ticks += c.tick_seq - last - 1;
            }
            counters.last_tick_seq = Some(c.tick_seq);
            counters.faults_now = c.faults;
            for (bit, name) in fault_flags::NAMES {
                if c.faults & bit != 0 {
                    *counters.fault_ticks.entry(name).or_default() += 1;
                }
            }
            selected_method = Method::from_id(c.method).map(|m| m.name());
            if c.vision_contact == ContactCode::InContact as u32 && last_vision_contact != ContactCode::InContact as u32
            {
                counters.contact_onsets += 1;
                batch.onsets_s.push(t_s(c.deadline_ns));
            }
            last_vision_contact = c.vision_contact;
            if c.tick_seq % TICK_DECIMATION != 0 {
                return;
            }
            batch.t_s.push(t_s(c.deadline_ns));
            let g = truth_ring[c.kinematics_seq as usize % TRUTH_RING];
            let paired = c.kinematics_sample_ns != 0 && g.sample_ns != 0 && g.seq == c.kinematics_seq;
            for axis in 0..3 {
                batch.cmd_n[axis].push(c.force_n[axis]);
                batch.raw_n[axis].push(c.raw_force_n[axis]);
                batch.sensor_n[axis].push(paired.then_some(g.sensor_force_n[axis]));
                for (m, series) in batch.method_n.iter_mut().enumerate() {
                    series[axis].push(c.method_force_n[m][axis]);
                }
            }
            for (d, series) in batch.stiffness.iter_mut().enumerate() {
                series.push(c.stiffness_n_per_m[d]);
            }
            batch.contact.push(c.contact);
            batch.vision_contact.push(c.vision_contact);
            batch.sensor_contact.push(paired.then_some(g.in_contact));
        })?;
        // With no page open the view only keeps its counters and histograms up to date.
        let watched = hub.clients() > 0;
        if watched && (!batch.t_s.is_empty() || !batch.prob.is_empty()) {
            hub.broadcast("tick", &tick_json(&batch).to_string());
        }

        // Thumbnails: take the newest frame now and then, show it once its estimate is in.
        if watched
            && iteration.is_multiple_of(EVENTS_PER_S / THUMBNAILS_PER_S)
            && pending.is_none()
            && let Some(frame) = frames.receive()?
        {
            pending = make_thumbnail(&frame, clock::now_ns());
        }
        let ready = pending.as_ref().map(|p| {
            let estimate = estimates[p.frame_seq as usize % ESTIMATE_RING];
            let has_estimate = estimate.frame_seq == p.frame_seq && estimate.published_ns != 0;
            (has_estimate.then_some(estimate), has_estimate || clock::now_ns() > p.taken_ns + ESTIMATE_WAIT_NS)
        });
        if let Some((estimate, true)) = ready
            && let Some(p) = pending.take()
        {
            counters.thumbnails += 1;
            let event = frame_json(&p, estimate.as_ref(), crop_size);
            hub.set_thumbnail(p.frame_seq, p.png);
            hub.broadcast_sticky("frame", &event.to_string());
        }

        // Latency: once a second, whatever the services appended.
        if iteration.is_multiple_of(EVENTS_PER_S) {
            for log in &mut logs {
                match log.read_new() {
                    Ok(intervals) => {
                        for i in intervals {
                            let end_s = (i.start + i.length).as_secs_f64();
                            match stages.get_mut(&i.tag) {
                                Some(s) => {
                                    let _ = s.whole.add(&i.hist);
                                    if end_s >= s.last_end_s {
                                        s.last = i.hist;
                                        s.last_end_s = end_s;
                                    }
                                }
                                None => {
                                    stages.insert(
                                        i.tag.clone(),
                                        StageLatency {
                                            service: log.service,
                                            whole: i.hist.clone(),
                                            last: i.hist,
                                            last_end_s: end_s,
                                        },
                                    );
                                }
                            }
                        }
                    }
                    Err(e) => {
                        counters.latency_errors += 1;
                        common::warn(SERVICE, e);
                    }
                }
            }
            counters.latency_files = logs.iter().filter(|l| !l.header.is_empty()).count() as u64;
        }
        if watched && iteration.is_multiple_of(EVENTS_PER_S) {
            let rows: Vec<Value> = stages
                .iter()
                .map(|(name, s)| {
                    let mut row = stage_row(name, s.service, &s.whole);
                    row.insert("last_p99_us".into(), (s.last.value_at_quantile(0.99) as f64 / 1e3).into());
                    row.insert("last_end_s".into(), s.last_end_s.into());
                    Value::Object(row)
                })
                .collect();
            hub.broadcast_sticky("latency", &json!({ "stages": rows }).to_string());
        }
        if iteration.is_multiple_of(EVENTS_PER_S / COUNTER_EVENTS_PER_S) {
            hub.broadcast_sticky("counters", &counters_json(&counters, selected_method, &hub).to_string());
        }
    }
    eprintln!(
        "[{SERVICE}] stopped: ticks_seen={} view_missed_ticks={} thumbnails={} events_dropped={}",
        counters.ticks_seen,
        counters.view_missed_ticks,
        counters.thumbnails,
        hub.dropped.load(std::sync::atomic::Ordering::Relaxed)
    );
    Ok(())
}

fn make_thumbnail(frame: &haptics_runtime::transport::FrameSample, now_ns: u64) -> Option<Thumbnail> {
    let h = *frame.header();
    let pixels = frame.pixels();
    let left = h.view_range(false, pixels.len())?;
    let right = h.view_range(true, pixels.len())?;
    let (rgb, w, th) =
        shrink_stereo(pixels, left, right, h.width_px as usize, h.height_px as usize, h.row_stride_bytes as usize);
    let png = encode_png(&rgb, w, th).ok()?;
    Some(Thumbnail { frame_seq: h.seq, taken_ns: now_ns, png, width: w as u32, height: th as u32 })
}

fn tick_json(b: &Batch) -> Value {
    json!({
        "t_s": b.t_s, "cmd_n": b.cmd_n, "raw_n": b.raw_n, "sensor_n": b.sensor_n, "method_n": b.method_n,
        "stiffness_n_per_m": b.stiffness, "contact": b.contact, "vision_contact": b.vision_contact,
        "sensor_contact": b.sensor_contact, "prob_t_s": b.prob_t_s, "prob": b.prob, "onsets_s": b.onsets_s,
    })
}

/// The thumbnail's event: its size and, from its estimate, the keypoints (thumbnail pixels;
/// the right view's sit `width / 2` further right) and the contact crop of the left view.
fn frame_json(p: &Thumbnail, estimate: Option<&VisionEstimate>, crop_size: Option<[usize; 2]>) -> Value {
    let scale = THUMBNAIL_STEP as f32;
    let half = p.width as f32 / 2.0;
    let keypoints: Vec<Value> = estimate
        .filter(|e| e.has(vision_flags::KEYPOINTS_VALID))
        .map(|e| {
            (0..STEREO_KEYPOINTS)
                .map(|i| {
                    let k = e.keypoints[i];
                    let dx = if i >= STEREO_KEYPOINTS / 2 { half } else { 0.0 };
                    json!([k.u_px / scale + dx, k.v_px / scale, k.score])
                })
                .collect()
        })
        .unwrap_or_default();
    let crop = estimate.filter(|e| e.has(vision_flags::KEYPOINTS_VALID)).zip(crop_size).map(|(e, [h, w])| {
        let anchor = e.keypoints[haptics_runtime::contract::CROP_KEYPOINT];
        let view_w = p.width as usize / 2 * THUMBNAIL_STEP;
        let view_h = p.height as usize * THUMBNAIL_STEP;
        let r = haptics_runtime::vision::preprocess::crop_rect(anchor.u_px, anchor.v_px, w, h, view_w, view_h);
        json!([r.x as f32 / scale, r.y as f32 / scale, r.width as f32 / scale, r.height as f32 / scale])
    });
    json!({
        "frame_seq": p.frame_seq, "width": p.width, "height": p.height, "keypoints": keypoints, "crop": crop,
        "contact_probability": estimate.filter(|e| e.has(vision_flags::CONTACT_VALID)).map(|e| e.contact_probability),
        "url": format!("/thumbnail.png?seq={}", p.frame_seq),
    })
}

fn counters_json(c: &Counters, method: Option<&str>, hub: &Hub) -> Value {
    json!({
        "method": method,
        "ticks_seen": c.ticks_seen,
        "last_tick_seq": c.last_tick_seq,
        "view_missed_ticks": c.view_missed_ticks,
        "estimates_seen": c.estimates_seen,
        "frames_skipped_by_vision": c.frames_skipped_by_vision,
        "contact_onsets": c.contact_onsets,
        "faults_now": fault_flags::describe(c.faults_now),
        "fault_ticks": c.fault_ticks,
        "thumbnails": c.thumbnails,
        "latency_logs": c.latency_files,
        "latency_read_errors": c.latency_errors,
        "view_events_dropped": hub.dropped.load(std::sync::atomic::Ordering::Relaxed),
        "view_pages": hub.clients(),
    })
}

/// Where the view binary is, beside the other service binaries.
pub fn binary(bin_dir: &Path) -> PathBuf {
    bin_dir.join(SERVICE)
}

/// The view as the launcher runs it: a child process outside the supervised five (its end is
/// no reason to stop the run), stopped after them.
pub struct ViewProcess {
    child: std::process::Child,
}

/// Checks `--view ADDR` before anything starts: the address can be bound; a non-loopback one
/// gets a warning (the page has no authentication).
pub fn check_address(addr: SocketAddr) -> Result<(), String> {
    std::net::TcpListener::bind(addr).map_err(|e| format!("--view {addr}: cannot listen there: {e}"))?;
    if !addr.ip().is_loopback() {
        eprintln!(
            "[haptics] warning: --view {addr} is reachable from other hosts; the page has no authentication \
             (use 127.0.0.1 unless you mean it)"
        );
    }
    Ok(())
}

impl ViewProcess {
    /// Starts the view on `addr`; its output goes through the launcher's.
    pub fn spawn(
        bin_dir: &Path,
        config: &Path,
        instance: &str,
        report_dir: &Path,
        addr: SocketAddr,
    ) -> anyhow::Result<Self> {
        use std::io::BufRead;
        let mut child = std::process::Command::new(binary(bin_dir))
            .arg("--config")
            .arg(config)
            .arg("--instance")
            .arg(instance)
            .arg("--report-dir")
            .arg(report_dir)
            .arg("--listen")
            .arg(addr.to_string())
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::inherit())
            .spawn()
            .with_context(|| format!("cannot start the view ({})", binary(bin_dir).display()))?;
        println!("[haptics] started {SERVICE:<17} pid {}", child.id());
        if let Some(stdout) = child.stdout.take() {
            std::thread::spawn(move || {
                for line in std::io::BufReader::new(stdout).lines().map_while(Result::ok) {
                    println!("{line}");
                }
            });
        }
        Ok(Self { child })
    }

    /// SIGTERM, then a kill after `timeout`.
    pub fn stop(mut self, timeout: Duration) {
        // SAFETY: kill with the pid of our own child, not yet reaped.
        unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        let deadline = std::time::Instant::now() + timeout;
        loop {
            match self.child.try_wait() {
                Ok(Some(status)) if !status.success() => {
                    eprintln!("[haptics] the view ended with {}", crate::launcher::describe(Some(status)));
                    return;
                }
                Ok(Some(_)) | Err(_) => return,
                Ok(None) if std::time::Instant::now() >= deadline => {
                    eprintln!("[haptics] the view did not stop within {timeout:?}; killing it");
                    let _ = self.child.kill();
                    let _ = self.child.wait();
                    return;
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(5)),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_thumbnail_is_both_views_shrunk_side_by_side() {
        let (w, h) = (8usize, 4usize);
        let stride = w * 3;
        let mut pixels = vec![0u8; 2 * stride * h];
        // Left view all 40, right view all 200.
        pixels[..stride * h].fill(40);
        pixels[stride * h..].fill(200);
        let (rgb, tw, th) = shrink_stereo(&pixels, 0..stride * h, stride * h..2 * stride * h, w, h, stride);
        assert_eq!((tw, th), (4, 1));
        assert_eq!(&rgb[..6], &[40; 6]);
        assert_eq!(&rgb[6..], &[200; 6]);
        let png = encode_png(&rgb, tw, th).unwrap();
        assert_eq!(&png[1..4], b"PNG");
    }

    #[test]
    fn the_percentile_curve_rises_to_the_maximum_on_a_log_axis() {
        let mut h = Histogram::<u64>::new_with_bounds(1, latency::HIGHEST_TRACKABLE_NS, 3).unwrap();
        for v in 1..=10_000u64 {
            h.record(v * 1000).unwrap();
        }
        let curve = percentile_curve(&h);
        assert!(curve.windows(2).all(|w| w[0][0] < w[1][0] && w[0][1] <= w[1][1]), "{curve:?}");
        assert_eq!(curve.first().unwrap()[0], 1.0);
        let last = curve.last().unwrap();
        assert_eq!(last[0], 10_000.0);
        assert!((last[1] - 10_000.0).abs() < 10.0, "max ≈ 10 ms: {last:?}");
        // x = 100 is p99.
        let p99 = curve.iter().find(|p| (p[0] - 100.0).abs() < 1e-6).unwrap();
        assert!((p99[1] - 9_900.0).abs() < 10.0, "{p99:?}");
        // One pass gives what value_at_quantile gives.
        let qs = [0.0, 0.1, 0.5, 0.9, 0.99, 0.999, 0.9999, 1.0];
        let expected: Vec<u64> = qs.iter().map(|q| h.value_at_quantile(*q)).collect();
        assert_eq!(values_at_quantiles(&h, &qs), expected);
    }
}
