//! Bad input end to end: each case gets a clear error naming what and where, a non-zero exit (or,
//! for bad frames, a skipped and counted frame), and no panic.

use haptics_runtime::robot_io::replay::{KINEMATICS_CSV_COLUMNS, KinematicsCsvWriter, RecordedSample};
use haptics_tests::{run_bin, scratch_dir, unique_instance, write_config};
use std::path::Path;
use std::time::Duration;

/// Runs `haptics <args>` to completion (bounded) and returns its exit code and output.
fn haptics(args: &[&str]) -> (i32, String) {
    run_bin("haptics", args, Duration::from_secs(60))
}

fn assert_clean_failure(code: i32, output: &str, expected_code: i32) {
    assert_eq!(code, expected_code, "exit code; output:\n{output}");
    assert!(!output.contains("panicked"), "a panic instead of an error:\n{output}");
}

/// A config file in a fresh scratch dir; returns (dir, config path).
fn config_with(tag: &str, text: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let dir = scratch_dir(tag);
    let instance = unique_instance(tag);
    let config = write_config(&dir, "run.toml", &format!("[run]\ninstance = \"{instance}\"\n{text}"));
    (dir, config)
}

#[test]
fn unknown_and_mistyped_config_keys_are_named_with_the_file() {
    for (tag, text, needles) in [
        ("unknown", "[force]\nperiod_uss = 1000\n", &["period_uss", "unknown field"][..]),
        ("section", "[kinematic]\nsource = \"twin\"\n", &["kinematic", "unknown field"][..]),
        ("mistyped", "[camera]\nfps = \"thirty\"\n", &["fps", "line 4"][..]),
    ] {
        let (dir, config) = config_with(tag, text);
        let (code, output) = haptics(&["run", "--config", config.to_str().unwrap()]);
        assert_clean_failure(code, &output, 2);
        assert!(output.contains(config.to_str().unwrap()), "{tag}: the file is not named:\n{output}");
        for needle in needles {
            assert!(output.contains(needle), "{tag}: `{needle}` missing from:\n{output}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn out_of_range_and_nan_values_are_all_listed_with_their_key_paths() {
    let (dir, config) = config_with(
        "ranges",
        "stop_timeout_s = 1000.0\n[camera]\nfps = nan\n[force]\nspin_us = 5000\n[kinematics]\nreplay.speed = -1.0\nudp.stale_after_ms = inf\n",
    );
    let (code, output) = haptics(&["run", "--config", config.to_str().unwrap()]);
    assert_clean_failure(code, &output, 2);
    assert!(output.contains("5 problem(s)"), "{output}");
    for key in [
        "run.stop_timeout_s",
        "camera.fps",
        "force.spin_us",
        "kinematics.replay.speed",
        "kinematics.udp.stale_after_ms",
    ] {
        assert!(output.lines().any(|l| l.contains(&format!("- {key}: "))), "`{key}` not listed:\n{output}");
    }
    assert!(
        output.contains("got NaN") && output.contains("got 1000") && output.contains("got 5000"),
        "the bad values are shown:\n{output}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_missing_image_directory_is_named() {
    let (dir, config) = config_with(
        "nodir",
        "[camera]\nsource = \"image-sequence\"\nimage_sequence.dir = \"/nonexistent/frames-xyz\"\n",
    );
    let (code, output) = haptics(&["run", "--config", config.to_str().unwrap()]);
    assert_clean_failure(code, &output, 2);
    assert!(output.contains("camera.image_sequence.dir") && output.contains("/nonexistent/frames-xyz"), "{output}");
    let _ = std::fs::remove_dir_all(&dir);
}

fn png_bytes(width: u32, height: u32, fill: u8) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut out, width, height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().expect("png header");
        let pixels: Vec<u8> = (0..width as usize * height as usize * 3).map(|i| (i as u8).wrapping_add(fill)).collect();
        writer.write_image_data(&pixels).expect("png data");
    }
    out
}

/// A short 1 kHz recording with a force sensor, so vision's benchmark contact has ground truth.
fn write_small_recording(path: &Path) {
    let file = std::fs::File::create(path).unwrap();
    let mut w = KinematicsCsvWriter::new(std::io::BufWriter::new(file)).unwrap();
    for i in 0..2000 {
        let t = i as f64 / 1000.0;
        let q = [0.01 * t, 0.02, 0.12, 0.0, 0.0, 0.0, 0.3];
        w.write(&RecordedSample {
            time_s: t,
            joint_pos: q,
            joint_pos_desired: q,
            joint_effort: [0.0; 7],
            measured_pos_m: [0.0; 3],
            setpoint_pos_m: [0.0; 3],
            sensor_force_n: Some([0.0, 0.0, 0.0]),
            contact: Some(false),
            demo_id: Some(1),
        })
        .unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn a_corrupt_and_a_wrongly_sized_png_are_skipped_counted_and_named() {
    let dir = scratch_dir("png");
    let instance = unique_instance("png");
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let good = png_bytes(960, 540, 0);
    // Pair 0 is good; pair 1's left view is cut in half (header fine, image data ends early);
    // pair 2's right view has the wrong size.
    std::fs::write(frames.join("left_000.png"), &good).unwrap();
    std::fs::write(frames.join("right_000.png"), &good).unwrap();
    std::fs::write(frames.join("left_001.png"), &good[..good.len() / 2]).unwrap();
    std::fs::write(frames.join("right_001.png"), &good).unwrap();
    std::fs::write(frames.join("left_002.png"), &good).unwrap();
    std::fs::write(frames.join("right_002.png"), png_bytes(64, 48, 7)).unwrap();
    write_small_recording(&dir.join("demo.csv"));
    // 5 fps so each frame has 200 ms to decode: on a loaded machine no frame is skipped for
    // lateness, and each of the three is attempted exactly once (no repeat).
    let config = write_config(
        &dir,
        "run.toml",
        &format!(
            "[run]\ninstance = \"{instance}\"\n[camera]\nsource = \"image-sequence\"\nfps = 5.0\nimage_sequence.dir = \"frames\"\nimage_sequence.repeat = false\n[kinematics]\nsource = \"replay\"\nreplay.file = \"demo.csv\"\n"
        ),
    );
    let report = dir.join("report");
    let (code, output) = haptics(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
        "--duration",
        "2",
    ]);
    // Bad frames are not fatal: the run ends normally.
    assert_eq!(code, 0, "{output}");
    assert!(!output.contains("panicked"), "{output}");
    let corrupt = frames.join("left_001.png");
    let small = frames.join("right_002.png");
    let line_of = |needle: &str| output.lines().find(|l| l.contains(needle)).map(str::to_owned);
    let corrupt_line = line_of(corrupt.to_str().unwrap()).unwrap_or_else(|| panic!("corrupt PNG not named:\n{output}"));
    assert!(corrupt_line.contains("frame 1 skipped") && corrupt_line.contains("corrupt PNG"), "{corrupt_line}");
    let small_line =
        line_of(small.to_str().unwrap()).unwrap_or_else(|| panic!("wrongly sized PNG not named:\n{output}"));
    assert!(
        small_line.contains("frame 2 skipped") && small_line.contains("64×48") && small_line.contains("960×540"),
        "{small_line}"
    );
    let camera: serde_json::Value =
        serde_json::from_slice(&std::fs::read(report.join("camera-ingest.json")).expect("camera report")).unwrap();
    assert_eq!(camera["counters"]["frames_bad"], 2, "{camera}");
    assert_eq!(camera["counters"]["frames_published"], 1, "{camera}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_kinematics_replay_file_with_a_missing_column_names_the_file_and_the_column() {
    let dir = scratch_dir("nocol");
    let instance = unique_instance("nocol");
    let missing = "measured_js.effort.3";
    let columns: Vec<&str> = KINEMATICS_CSV_COLUMNS.iter().copied().filter(|c| *c != missing).collect();
    let row = vec!["0.0"; columns.len()].join(",");
    let file = dir.join("demo.csv");
    std::fs::write(&file, format!("{}\n{row}\n", columns.join(","))).unwrap();
    let config = write_config(
        &dir,
        "run.toml",
        &format!(
            "[run]\ninstance = \"{instance}\"\n[camera]\nsource = \"test-pattern\"\n[kinematics]\nsource = \"replay\"\nreplay.file = \"demo.csv\"\n"
        ),
    );
    let (code, output) = haptics(&["run", "--config", config.to_str().unwrap()]);
    assert_clean_failure(code, &output, 1);
    let line = output
        .lines()
        .find(|l| l.contains("[kinematics] error"))
        .unwrap_or_else(|| panic!("no kinematics error:\n{output}"));
    assert!(line.contains(file.to_str().unwrap()) && line.contains(&format!("missing column `{missing}`")), "{line}");
    assert!(output.contains("kinematics exited before it was ready"), "{output}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_service_binary_that_cannot_be_found_is_named() {
    let (dir, config) = config_with("nobin", "");
    let (code, output) = haptics(&["run", "--config", config.to_str().unwrap(), "--bin-dir", "/nonexistent"]);
    assert_clean_failure(code, &output, 1);
    assert!(output.contains("service binary /nonexistent/kinematics not found"), "{output}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_invalid_instance_is_refused_by_the_launcher_and_by_a_service() {
    let (dir, config) = config_with("badinst", "");
    let (code, output) = haptics(&["run", "--config", config.to_str().unwrap(), "--instance", "Bad Name!"]);
    assert_clean_failure(code, &output, 2);
    assert!(output.contains("--instance `Bad Name!` is invalid"), "{output}");

    let (code, output) = run_bin(
        "kinematics",
        &["--standalone", "--config", config.to_str().unwrap(), "--instance", "UPPER/case"],
        Duration::from_secs(30),
    );
    assert_clean_failure(code, &output, 1);
    assert!(output.contains("instance name `UPPER/case` is invalid"), "{output}");

    // In the config file too, with its key path.
    let bad = write_config(&dir, "bad.toml", "[run]\ninstance = \"a very long instance name that is too long\"\n");
    let (code, output) = haptics(&["run", "--config", bad.to_str().unwrap()]);
    assert_clean_failure(code, &output, 2);
    assert!(output.contains("run.instance") && output.contains("bad.toml"), "{output}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn fixed_length_arrays_with_extra_elements_are_refused_with_key_and_length() {
    for (tag, text, key, n) in [
        ("gain", "[force.estimator.full_vision]\ngain_n = [1.0, 2.0, 3.0, 4.0, 5.0]\n", "gain_n", 4),
        ("kpsize", "[vision.models.keypoints]\nfile = \"k.onnx\"\nsize = [270, 480, 5]\n", "size", 2),
    ] {
        let (dir, config) = config_with(tag, text);
        let (code, output) = haptics(&["run", "--config", config.to_str().unwrap()]);
        assert_clean_failure(code, &output, 2);
        assert!(output.contains(config.to_str().unwrap()), "{tag}: the file is not named:\n{output}");
        assert!(output.contains(key) && output.contains(&format!("exactly {n} values")), "{tag}:\n{output}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn a_config_that_is_not_utf8_names_the_file_and_the_position() {
    let dir = scratch_dir("utf8");
    let config = dir.join("run.toml");
    std::fs::write(&config, b"[run]\nduration_s = 1.0\n# caf\xe9\n").unwrap();
    let (code, output) = haptics(&["run", "--config", config.to_str().unwrap()]);
    assert_clean_failure(code, &output, 2);
    assert!(output.contains(config.to_str().unwrap()), "the file is not named:\n{output}");
    assert!(output.contains("offset 28") && output.contains("line 3, column 6"), "{output}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_endless_file_named_as_config_scenario_or_recording_is_refused_not_read_into_memory() {
    // /dev/zero never ends: read whole it would grow until the OOM killer came.
    let (code, output) = haptics(&["run", "--config", "/dev/zero"]);
    assert_clean_failure(code, &output, 2);
    assert!(output.contains("/dev/zero") && output.contains("more than 16 MiB"), "{output}");
    let (code, output) = haptics(&["eval", "--scenario", "/dev/zero", "--contact", "ground-truth"]);
    assert_clean_failure(code, &output, 1);
    assert!(output.contains("cannot read scenario /dev/zero: more than 16 MiB"), "{output}");
    assert_eq!(output.matches("more than 16 MiB").count(), 1, "the cause printed once:\n{output}");
    let dir = scratch_dir("endless-recording");
    let (code, output) = haptics(&["report", "view", dir.to_str().unwrap(), "--record", "/dev/zero"]);
    assert_clean_failure(code, &output, 1);
    assert!(output.contains("/dev/zero:1: line longer than"), "{output}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The shipped silicone suite with `edit` applied, as `twin.scenario` of a run config.
fn scenario_run(tag: &str, edit: impl Fn(&str) -> String) -> (i32, String) {
    let dir = scratch_dir(tag);
    let suite = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/suites/silicone.toml");
    let scenario = dir.join("scenario.toml");
    std::fs::write(&scenario, edit(&std::fs::read_to_string(suite).unwrap())).unwrap();
    let instance = unique_instance(tag);
    let config = write_config(
        &dir,
        "run.toml",
        &format!("[run]\ninstance = \"{instance}\"\nduration_s = 1.0\n[twin]\nscenario = \"{}\"\n", scenario.display()),
    );
    let out = haptics(&["run", "--config", config.to_str().unwrap()]);
    let _ = std::fs::remove_dir_all(&dir);
    out
}

#[test]
fn implausible_scenario_values_are_named_before_anything_starts() {
    let k = "k_x_n_per_m = { mean = 168.0, std = 47.0, min = 60.0, max = 320.0 }";
    let (code, output) =
        scenario_run("k1e9", |t| t.replace(k, "k_x_n_per_m = { mean = 1e9, std = 47.0, min = 60.0, max = 1e9 }"));
    assert_clean_failure(code, &output, 2);
    assert!(output.contains("tissue.k_x_n_per_m.mean") && output.contains("tissue.k_x_n_per_m.max"), "{output}");
    assert!(!output.contains("non-finite") && !output.contains("started"), "{output}");
    let (code, output) =
        scenario_run("count", |t| t.replace("count = 46", "count = 10000").replace("test = 22", "test = 9976"));
    assert_clean_failure(code, &output, 2);
    assert!(output.contains("demonstrations.count") && output.contains("1..=1000"), "{output}");
    let (code, output) = scenario_run("eye", |t| t.replacen("eye_m = [", "eye_m = [0.0, ", 1));
    assert_clean_failure(code, &output, 2);
    assert!(output.contains("eye_m") && output.contains("exactly 3 values, got 4"), "{output}");
    let (code, output) = scenario_run("nosec", |t| {
        t.lines()
            .filter(|l| !l.starts_with("[sensor]") && !l.starts_with("noise_n") && !l.starts_with("bias_n"))
            .map(|l| format!("{l}\n"))
            .collect()
    });
    assert_clean_failure(code, &output, 2);
    assert!(output.contains("missing section [sensor]") && !output.contains("line 1"), "{output}");
}

#[test]
fn eval_jobs_zero_is_refused() {
    let (code, output) = haptics(&["eval", "--jobs", "0"]);
    assert_clean_failure(code, &output, 2);
    assert!(output.contains("--jobs") && output.contains("0"), "{output}");
}

#[test]
fn a_restart_policy_for_force_synthesis_or_an_unknown_service_is_refused_by_key() {
    let (dir, config) = config_with(
        "restart",
        "[run.supervision.services]\nforce-synthesis = \"restart\"\nvison-inference = \"restart\"\n",
    );
    let (code, output) = haptics(&["run", "--config", config.to_str().unwrap()]);
    assert_clean_failure(code, &output, 2);
    assert!(
        output.contains("run.supervision.services.force-synthesis") && output.contains("cannot be restarted"),
        "{output}"
    );
    assert!(
        output.contains("run.supervision.services.vison-inference") && output.contains("unknown service"),
        "{output}"
    );
    assert!(!output.contains("started kinematics"), "a service started:\n{output}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_record_path_that_cannot_be_written_fails_before_any_service_starts() {
    let (dir, config) = config_with("badrec", "");
    let missing = dir.join("no-such-dir/ticks.csv");
    let (code, output) = haptics(&["run", "--config", config.to_str().unwrap(), "--record", missing.to_str().unwrap()]);
    assert_clean_failure(code, &output, 2);
    assert!(output.contains("--record") && output.contains("does not exist"), "{output}");
    assert!(!output.contains("started kinematics"), "a service started:\n{output}");
    let (code, output) = haptics(&["run", "--config", config.to_str().unwrap(), "--record", dir.to_str().unwrap()]);
    assert_clean_failure(code, &output, 2);
    assert!(output.contains("is a directory"), "{output}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn argument_errors_exit_2_everywhere_and_joint_limits_name_the_joint() {
    let (code, output) = haptics(&["psm", "fk", "--q", "0,0,0.26,0,0,0"]);
    assert_clean_failure(code, &output, 2);
    assert!(output.contains("joint 3 (outer_insertion) = 0.26 m") && output.contains("0 … 0.24 m"), "{output}");
    // Within the S/Si arm's longer insertion.
    let (code, output) = haptics(&["psm", "fk", "--arm", "psm-si", "--q", "0,0,0.26,0,0,0"]);
    assert_eq!(code, 0, "{output}");
    let (code, output) =
        haptics(&["psm", "wrench", "--q", "0,2,0.1,0,0,0", "--effort", "0,0,1,0,0,0", "--tool", "cadiere"]);
    assert_clean_failure(code, &output, 2);
    assert!(output.contains("outer_pitch"), "{output}");
    let (code, output) = haptics(&["psm", "fk", "--q", "0,0"]);
    assert_clean_failure(code, &output, 2);
    let (code, output) = haptics(&["eval", "--suite", "no-such-suite"]);
    assert_clean_failure(code, &output, 2);
    let (code, output) = haptics(&["eval", "--suite", "silicone", "--vision-latency-ms", "-1"]);
    assert_clean_failure(code, &output, 2);
    let (code, output) = haptics(&["dataset", "export", "--suite", "no-such-suite", "--out", "/tmp/haptics-nowhere"]);
    assert_clean_failure(code, &output, 2);
    // Help on every argument of psm wrench.
    let (_, help) = haptics(&["psm", "wrench", "--help"]);
    for arg in ["--tool <TOOL>  ", "--arm <ARM>  ", "--q <Q>  ", "--effort <EFFORT>  ", "--frame <FRAME>  "] {
        let line = help.lines().find(|l| l.contains(arg)).unwrap_or_else(|| panic!("no {arg} in\n{help}"));
        assert!(line.split(arg).nth(1).is_some_and(|doc| !doc.trim().is_empty()), "{arg} undocumented:\n{help}");
    }
}
