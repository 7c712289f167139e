//! End to end through `camera.source = "gstreamer"` (feature `gstreamer`; `.ci/run` installs the
//! system libraries when it can): `videotestsrc` pipelines, and a twin demonstration exported as
//! a video file and replayed with its kinematics, against the PNG path on the same frames.
#![cfg(feature = "gstreamer")]

use haptics_runtime::contract::{VisionEstimate, vision_flags};
use haptics_runtime::transport::Endpoint;
use haptics_tests::{bin_dir, run_observed, scratch_dir, small_scenario, unique_instance, write_config};
use std::path::Path;
use std::process::Command;
use std::time::Duration;

const FRAME_PERIOD_NS: f64 = 1e9 / 30.0;

/// `haptics run` with `config`, observing every vision estimate; returns them and the run's epoch
/// (`summary.json` `wall_clock_anchor.monotonic_ns`) and the report directory's camera counters.
fn run_and_observe(
    dir: &Path,
    config: &Path,
    instance: &str,
    duration_s: &str,
) -> (Vec<VisionEstimate>, u64, serde_json::Value) {
    let report = dir.join(format!("report-{instance}"));
    let endpoint = Endpoint::open(instance, "observer").unwrap();
    let estimates = endpoint.subscriber::<VisionEstimate>().unwrap();
    let mut seen = Vec::new();
    let (code, output) = run_observed(
        &["run", "--config", config.to_str().unwrap(), "--duration", duration_s, "--report", report.to_str().unwrap()],
        Duration::from_secs(120),
        Duration::from_micros(500),
        || {
            estimates.drain(|e| seen.push(*e)).unwrap();
        },
    );
    assert_eq!(code, 0, "{output}");
    let read = |name: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(report.join(name)).unwrap()).unwrap()
    };
    let epoch_ns = read("summary.json")["wall_clock_anchor"]["monotonic_ns"].as_u64().unwrap();
    let vision = read("vision-inference.json");
    assert_eq!(vision["counters"]["frame_read_in_shared_memory"], 1, "vision did not read frames in place: {vision}");
    (seen, epoch_ns, read("camera-ingest.json")["counters"].clone())
}

#[test]
fn videotestsrc_pipelines_flow_at_their_rate_with_capture_times_from_their_timestamps() {
    let dir = scratch_dir("gst-testsrc");
    let instance = unique_instance("gst-testsrc");
    // Not live: videotestsrc stamps frame n at n/30 s exactly and the appsink plays it then, so
    // each capture time must be epoch + n/30 s.
    let view =
        |pattern: &str| format!("videotestsrc pattern={pattern} ! video/x-raw,framerate=30/1,width=640,height=480");
    let config = write_config(
        &dir,
        "gst.toml",
        &format!(
            "[run]\ninstance = \"{instance}\"\n[camera]\nsource = \"gstreamer\"\n[camera.gstreamer]\nleft = \"{}\"\nright = \"{}\"\n\
             [vision]\ncontact_source = \"ground-truth-benchmark\"\n",
            view("ball"),
            view("smpte")
        ),
    );
    let duration_s = 4.0;
    let (estimates, epoch_ns, camera) = run_and_observe(&dir, &config, &instance, "4");
    let published = camera["frames_published"].as_u64().unwrap() as f64;
    // Unmatched frames are counted; an appsink that overflows on a loaded machine drops a few.
    let unmatched = camera["gst_unmatched_left"].as_u64().unwrap() + camera["gst_unmatched_right"].as_u64().unwrap();
    assert!(unmatched as f64 <= 0.1 * published, "{unmatched} unmatched of {published}: {camera}");
    assert!(estimates.len() as f64 > 0.5 * published, "{} estimates of {published} frames", estimates.len());
    let mut last_n = -1i64;
    for e in &estimates {
        let since_epoch_ns = e.frame_capture_ns as f64 - epoch_ns as f64;
        let n = (since_epoch_ns / FRAME_PERIOD_NS).round();
        let error_ns = (since_epoch_ns - n * FRAME_PERIOD_NS).abs();
        assert!(
            error_ns < 5e6,
            "frame {} captured {since_epoch_ns} ns after the epoch: {error_ns} ns from its timestamp",
            e.frame_seq
        );
        assert!(n as i64 > last_n, "capture times not increasing at frame {}", e.frame_seq);
        last_n = n as i64;
        assert!(e.received_ns >= e.frame_capture_ns, "frame {} received before its capture", e.frame_seq);
    }
    // The pipeline's rate: one frame per 1/30 s slot from the epoch to the last one seen (the
    // run goes on a little past --duration while it stops), none missing, none extra.
    let slots = (last_n + 1) as f64;
    assert!(slots >= 0.95 * 30.0 * duration_s, "the last frame seen was captured in slot {last_n}");
    assert!((published - slots).abs() <= 3.0, "{published} frames published over {slots} slots of 1/30 s: {camera}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Per exported frame time (ns from the recording's start): the ground-truth contact.
fn contact_truth(frames_csv: &Path) -> Vec<(u64, bool)> {
    let text = std::fs::read_to_string(frames_csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|c| *c == name).unwrap();
    let (t, gt, l) = (col("time_s"), col("contact_visible"), col("left_image"));
    lines
        .map(|r| r.split(',').collect::<Vec<_>>())
        .filter(|c| !c[l].is_empty())
        .map(|c| ((c[t].parse::<f64>().unwrap() * 1e9).round() as u64, c[gt] == "1" || c[gt] == "true"))
        .collect()
}

/// Model contact per exported frame (by capture time within 5 ms of the frame's recorded time).
fn predictions(estimates: &[VisionEstimate], epoch_ns: u64, truth: &[(u64, bool)]) -> Vec<Option<bool>> {
    let mut out = vec![None; truth.len()];
    for e in estimates {
        let since = e.frame_capture_ns as i64 - epoch_ns as i64;
        let i = truth.partition_point(|(t, _)| (*t as i64) < since - 5_000_000);
        if let Some((t, _)) = truth.get(i)
            && (*t as i64 - since).abs() < 5_000_000
        {
            out[i] = Some(e.has(vision_flags::CONTACT_VALID) && e.contact_probability >= 0.5);
        }
    }
    out
}

fn f1(pairs: impl Iterator<Item = (bool, bool)>) -> f64 {
    let (mut tp, mut fp, mut fn_) = (0.0, 0.0, 0.0);
    for (pred, truth) in pairs {
        match (pred, truth) {
            (true, true) => tp += 1.0,
            (true, false) => fp += 1.0,
            (false, true) => fn_ += 1.0,
            _ => {}
        }
    }
    2.0 * tp / (2.0 * tp + fp + fn_)
}

#[test]
fn a_twin_video_replays_with_its_kinematics_and_matches_the_png_path() {
    let dir = scratch_dir("gst-video");
    let scenario = small_scenario(&dir);
    let data = dir.join("data");
    let out = Command::new(bin_dir().join("haptics"))
        .args(["dataset", "export", "--scenario", scenario.to_str().unwrap(), "--demos", "3", "--every-nth-frame", "2"])
        .arg("--video")
        .arg("--out")
        .arg(&data)
        .output()
        .unwrap();
    assert!(out.status.success(), "export failed: {}", String::from_utf8_lossy(&out.stderr));
    let demo = data.join("demo_003");
    let video = demo.join("video.mkv");
    assert!(video.is_file(), "no {}", video.display());
    let truth = contact_truth(&demo.join("frames.csv"));
    assert!(truth.iter().any(|t| t.1) && truth.iter().any(|t| !t.1), "the demonstration needs contact and free frames");

    // The shipped models, from the shipped config (its paths are relative to config/).
    let shipped =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/default.toml")).unwrap();
    let vision = &shipped[shipped.find("[vision]").unwrap()..shipped.find("[kinematics]").unwrap()];
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/").canonicalize().unwrap();
    let vision = vision.replace("\"../models/", &format!("\"{}/", models.display()));
    let kinematics =
        "[kinematics]\nsource = \"replay\"\nreplay.file = \"data/demo_003/kinematics.csv\"\nreplay.repeat = false\n";
    let run = |tag: &str, camera: String| {
        let instance = unique_instance(tag);
        let config = write_config(
            &dir,
            &format!("{tag}.toml"),
            &format!("[run]\ninstance = \"{instance}\"\n{camera}{vision}{kinematics}"),
        );
        let (estimates, epoch_ns, camera) = run_and_observe(&dir, &config, &instance, "9");
        (predictions(&estimates, epoch_ns, &truth), camera)
    };
    let (png, _) = run(
        "png",
        "[camera]\nsource = \"image-sequence\"\nimage_sequence.frames = \"data/demo_003/frames.csv\"\n".into(),
    );
    let (gst, camera) = run(
        "gst",
        format!(
            "[camera]\nsource = \"gstreamer\"\n[camera.gstreamer]\nstereo = \"filesrc location={} ! matroskademux ! jpegdec\"\n",
            video.display()
        ),
    );
    assert_eq!(camera["gst_frames_before_start"], 0, "{camera}");
    // The same frames: those both runs estimated (vision may skip a frame on a loaded machine).
    let both: Vec<(bool, bool, bool)> = (0..truth.len()).filter_map(|i| Some((png[i]?, gst[i]?, truth[i].1))).collect();
    let matched_gst = gst.iter().flatten().count();
    assert!(
        both.len() >= 60,
        "{} frames estimated by both runs ({matched_gst} gst, video frames matched by capture time)",
        both.len()
    );
    let f1_png = f1(both.iter().map(|&(p, _, t)| (p, t)));
    let f1_gst = f1(both.iter().map(|&(_, g, t)| (g, t)));
    eprintln!("contact F1 on {} frames: png {f1_png:.4}, gstreamer video {f1_gst:.4}", both.len());
    assert!(f1_png > 0.5, "the PNG path's F1 {f1_png} says the models are not working");
    assert!((f1_png - f1_gst).abs() <= 0.02, "F1 png {f1_png} vs gstreamer {f1_gst} on {} frames", both.len());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A pipeline naming an element no installed plugin provides, and one that fails when it starts
/// (a file that does not exist): `haptics run` ends before the run with one error naming the
/// config key and the element.
#[test]
fn a_missing_element_and_a_failing_pipeline_are_named_by_key_and_element() {
    let dir = scratch_dir("gst-errors");
    let good = "videotestsrc ! video/x-raw,framerate=30/1,width=640,height=480";
    for (name, left, key, element) in [
        ("missing", "nosuchelementxyz ! video/x-raw", "camera.gstreamer.left", "nosuchelementxyz"),
        (
            "failing",
            "filesrc location=/nonexistent/haptics.mkv ! matroskademux ! jpegdec",
            "camera.gstreamer.left",
            "filesrc",
        ),
    ] {
        let instance = unique_instance(&format!("gst-{name}"));
        let config = write_config(
            &dir,
            &format!("{name}.toml"),
            &format!(
                "[run]\ninstance = \"{instance}\"\n[camera]\nsource = \"gstreamer\"\n[camera.gstreamer]\nleft = \"{left}\"\nright = \"{good}\"\n\
                 [vision]\ncontact_source = \"ground-truth-benchmark\"\n"
            ),
        );
        let (code, output) = haptics_tests::run_bin(
            "haptics",
            &["run", "--config", config.to_str().unwrap(), "--duration", "5"],
            Duration::from_secs(120),
        );
        assert_ne!(code, 0, "{name}: the run must fail:\n{output}");
        let line = output
            .lines()
            .find(|l| l.contains(key) && l.contains(element))
            .unwrap_or_else(|| panic!("{name}: no line naming {key} and {element}:\n{output}"));
        println!("{name}: {line}");
        assert!(!output.contains("all services ready"), "{name}: the run must not start:\n{output}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
