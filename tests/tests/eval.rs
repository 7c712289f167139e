//! End to end: `haptics eval` on a small user scenario (the silicone suite cut down to a few
//! short demonstrations) writes a complete eval.json, figures, and keeps the paper's ordering;
//! with `--contact vision` it renders the frames, runs the trained models and adds Tables 1 and 2.

use haptics_tests::{bin_dir, scratch_dir, small_scenario, write_config};
use serde_json::Value;
use std::path::Path;
use std::process::Command;

const METHODS: [&str; 6] = ["F_PSM", "C_FS-K_FS", "C_V-K_FS", "C_V-K_PSM", "PosDiff", "FullVision"];

fn haptics(args: &[&str]) -> std::process::Output {
    Command::new(bin_dir().join("haptics")).args(args).output().expect("run haptics")
}

fn finite(v: &Value, what: &str) -> f64 {
    v.as_f64().filter(|x| x.is_finite()).unwrap_or_else(|| panic!("{what} is not a finite number: {v}"))
}

#[test]
fn eval_on_a_small_scenario_writes_tables_json_and_figures() {
    let dir = scratch_dir("eval");
    let scenario = small_scenario(&dir);
    let report = dir.join("report");
    let out = haptics(&[
        "eval",
        "--scenario",
        scenario.to_str().unwrap(),
        "--contact",
        "ground-truth",
        "--report",
        report.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "haptics eval failed:\n{stdout}\n{stderr}");
    for needle in [
        "paper protocol (offline per-demo fits)",
        "causal online",
        "Table 3",
        "ground truth (benchmark mode)",
        "ORACLE",
    ] {
        assert!(stdout.contains(needle), "no `{needle}` in:\n{stdout}");
    }

    let json: Value = serde_json::from_str(&std::fs::read_to_string(report.join("eval.json")).unwrap()).unwrap();
    for m in METHODS {
        for protocol in ["offline", "online"] {
            for col in ["norm", "x", "y", "z"] {
                for stat in ["mean", "std"] {
                    let v = &json["methods"][m][protocol]["nrmse"][col][stat];
                    let x = finite(v, &format!("methods.{m}.{protocol}.nrmse.{col}.{stat}"));
                    assert!(x >= 0.0);
                }
            }
        }
    }
    let demos = json["demos"].as_array().expect("per-demo values");
    assert_eq!(demos.len(), 3);
    assert_eq!(json["n_demos"], 3);
    assert_eq!(json["contact_mode"], "ground-truth");
    finite(&json["vision_latency_ms"], "vision_latency_ms");
    // Every direction that some test demonstration loaded has a stiffness; X, Y and Z− always.
    for dir_key in ["x", "y", "z+", "z-"] {
        let mean = &json["stiffness"][dir_key]["mean"];
        assert!(json["stiffness"][dir_key].get("std").is_some(), "stiffness.{dir_key}.std missing");
        if dir_key != "z+" || !mean.is_null() {
            let k = finite(mean, &format!("stiffness.{dir_key}.mean"));
            assert!(k > 0.0, "stiffness.{dir_key} = {k}");
        }
    }
    // The paper's ordering: the sensor best case is at least as good as the paper's approach.
    let norm = |m: &str| finite(&json["methods"][m]["offline"]["nrmse"]["norm"]["mean"], m);
    assert!(
        norm("C_FS-K_FS") <= norm("C_V-K_PSM"),
        "C_FS-K_FS {} > C_V-K_PSM {}",
        norm("C_FS-K_FS"),
        norm("C_V-K_PSM")
    );
    assert!(json.get("contact").is_none() && json.get("position").is_none(), "no vision, no vision metrics");

    // The figures' data (drawn by `haptics report view`) and the tables as printed.
    let figures: Value = serde_json::from_str(&std::fs::read_to_string(report.join("figures.json")).unwrap()).unwrap();
    let figures = figures["figures"].as_array().expect("figures");
    let ids: Vec<&str> = figures.iter().map(|f| f["id"].as_str().unwrap()).collect();
    assert!(
        ids.iter().any(|n| n.starts_with("force_demo")) && ids.iter().any(|n| n.starts_with("stiffness_demo")),
        "{ids:?}"
    );
    for f in figures {
        for p in f["panels"].as_array().unwrap() {
            for s in p["series"].as_array().unwrap() {
                assert_eq!(
                    s["x"].as_array().unwrap().len(),
                    s["y"].as_array().unwrap().len(),
                    "{}: {}",
                    f["id"],
                    s["label"]
                );
            }
            assert!(p["x_unit"].is_string() && p["y_unit"].is_string(), "{}: units", f["id"]);
        }
    }
    let tables: Value = serde_json::from_str(&std::fs::read_to_string(report.join("tables.json")).unwrap()).unwrap();
    let table4 = &tables["tables"][0];
    assert_eq!(table4["id"], "table4_offline");
    let rows = table4["rows"].as_array().unwrap();
    assert_eq!(rows.len(), METHODS.len());
    for (row, m) in rows.iter().zip(METHODS) {
        assert_eq!(row[0], m);
        assert_eq!(row.as_array().unwrap().len(), table4["columns"].as_array().unwrap().len());
    }
    assert!(!std::fs::read_dir(&report).unwrap().any(|e| e.unwrap().path().extension().is_some_and(|x| x == "svg")));
}

/// The repository's trained models (config/default.toml), or None with a note when absent.
fn trained_models_present() -> bool {
    let onnx = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/onnx");
    let missing: Vec<_> = ["keypoints.onnx", "contact_small_cnn.onnx", "position_fcn.onnx"]
        .into_iter()
        .filter(|f| !onnx.join(f).is_file())
        .collect();
    if !missing.is_empty() {
        eprintln!("note: {missing:?} not in models/onnx; eval --contact vision not checked");
    }
    missing.is_empty()
}

// Measured on this small scenario (3 test demonstrations of 8–10 s at stride 3) with the shipped
// config (the triangulated position, [vision.position]): position RMSE overall 0.38 (x 0.32,
// y 0.37, z 0.46; with the learned position model it was 0.66), contact F1 1.00. Short
// demonstrations explore little of their range, so the live normalisation box dominates here; the
// full test sets score 0.085 / 0.134 (README "Accuracy"). The bound only catches a pipeline that
// breaks further (e.g. garbage keypoints or a wrong calibration).
const SMALL_POSITION_RMSE_MAX: f64 = 0.5;

#[test]
fn vision_contact_renders_frames_runs_the_models_and_writes_tables_1_and_2() {
    if !trained_models_present() {
        return;
    }
    let dir = scratch_dir("eval-vision");
    let scenario = small_scenario(&dir);
    let report = dir.join("report");
    let out = haptics(&[
        "eval",
        "--scenario",
        scenario.to_str().unwrap(),
        "--contact",
        "vision",
        "--frame-stride",
        "3",
        "--report",
        report.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "haptics eval --contact vision failed:\n{stdout}\n{stderr}");
    for needle in [
        "Table 1",
        "Table 2",
        "contact: vision",
        "published normalised position",
        "scored as \"no contact\"",
        "paper small CNN",
        "paper FCN",
    ] {
        assert!(stdout.contains(needle), "no `{needle}` in:\n{stdout}");
    }
    assert!(!stdout.contains("ORACLE"), "{stdout}");
    assert!(stderr.contains("ONNX Runtime") && stderr.contains("contact model"), "{stderr}");

    let json: Value = serde_json::from_str(&std::fs::read_to_string(report.join("eval.json")).unwrap()).unwrap();
    assert_eq!(json["contact_mode"], "vision");
    let tables: Value = serde_json::from_str(&std::fs::read_to_string(report.join("tables.json")).unwrap()).unwrap();
    let ids: Vec<&str> = tables["tables"].as_array().unwrap().iter().map(|t| t["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["table4_offline", "table4_online", "table3", "table1", "table2", "checks"]);
    assert_eq!(json["frame_stride"], 3);
    // Each frame delivered after its own measured render + inference time.
    assert_eq!(json["vision_latency_source"], "measured per frame (render + inference)");
    let p50 = finite(&json["vision_latency_measured_ms"]["p50"], "vision_latency_measured_ms.p50");
    assert!(p50 > 0.0 && p50 <= finite(&json["vision_latency_measured_ms"]["p99"], "p99"), "{p50}");
    // The same demonstrations with ground-truth contact, alongside.
    for m in METHODS {
        finite(
            &json["ground_truth_contact"][m]["online"]["nrmse"]["norm"]["mean"],
            &format!("ground_truth_contact.{m}"),
        );
    }
    for key in ["accuracy", "precision", "recall", "f1"] {
        let v = finite(&json["contact"][key], &format!("contact.{key}"));
        assert!((0.0..=1.0).contains(&v), "contact.{key} = {v}");
    }
    for key in ["overall", "x", "y", "z"] {
        let v = finite(&json["position"]["rmse"][key], &format!("position.rmse.{key}"));
        assert!(v >= 0.0, "position.rmse.{key} = {v}");
    }
    let rmse = finite(&json["position"]["rmse"]["overall"], "position.rmse.overall");
    assert!(rmse < SMALL_POSITION_RMSE_MAX, "normalised position RMSE {rmse} ≥ {SMALL_POSITION_RMSE_MAX}");
    // Frame accounting: 3 demonstrations of 8–10 s at 30 Hz / 3 → 80–100 frames each.
    let frames = json["contact"]["frames"].as_u64().expect("contact.frames");
    assert!((240..=303).contains(&frames), "{frames} frames evaluated");
    assert!(json["contact"]["invalid_frames"].as_u64().is_some_and(|n| n <= frames));
    // The force tables use the vision contact and position.
    for m in METHODS {
        for protocol in ["offline", "online"] {
            finite(
                &json["methods"][m][protocol]["nrmse"]["norm"]["mean"],
                &format!("methods.{m}.{protocol}.nrmse.norm.mean"),
            );
        }
    }
    for d in json["demos"].as_array().unwrap() {
        assert!(d["vision"]["frames"].as_u64().is_some_and(|n| n > 0), "{d}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn vision_contact_needs_a_contact_model_in_the_config() {
    let dir = scratch_dir("eval-vision-cfg");
    let onnx = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/onnx");
    let config = write_config(
        &dir,
        "no-contact.toml",
        &format!("[vision.models.keypoints]\nfile = \"{}\"\n", onnx.join("keypoints.onnx").display()),
    );
    let out = haptics(&[
        "eval",
        "--suite",
        "silicone",
        "--contact",
        "vision",
        "--demos",
        "1",
        "--config",
        config.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("has no [vision.models.contact]") && stderr.contains("no-contact.toml"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `haptics eval` on the first demonstrations of config/suites/check-stiff-silicone.toml with
/// `args`; its eval.json.
fn eval_check_scenario(name: &str, args: &[&str]) -> Value {
    eval_scenario_file("check-stiff-silicone.toml", name, args)
}

/// The same for any scenario of config/suites/.
fn eval_scenario_file(file: &str, name: &str, args: &[&str]) -> Value {
    let dir = scratch_dir(name);
    let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/suites").join(file);
    let report = dir.join("report");
    let base = ["eval", "--scenario", scenario.to_str().unwrap(), "--report", report.to_str().unwrap()];
    let out = haptics(&[&base[..], args].concat());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "haptics eval failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("Contact onset error") && stdout.contains("histogram"), "{stdout}");
    let json = serde_json::from_str(&std::fs::read_to_string(report.join("eval.json")).unwrap()).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    json
}

/// Online C_V-K_PSM below F_PSM and PosDiff, and within 2× of the paper protocol on every
/// demonstration.
fn assert_online_ordering(json: &Value) {
    assert_online_below_the_baselines(json);
    let worst = finite(&json["worst_online_over_offline_C_V-K_PSM"]["ratio"], "worst online/offline");
    assert!(worst <= 2.0, "online/offline {worst}");
}

/// Online C_V-K_PSM below F_PSM and PosDiff.
fn assert_online_below_the_baselines(json: &Value) {
    let online = |m: &str| finite(&json["methods"][m]["online"]["nrmse"]["norm"]["mean"], m);
    assert!(online("C_V-K_PSM") < online("F_PSM"), "{} ≥ F_PSM {}", online("C_V-K_PSM"), online("F_PSM"));
    assert!(online("C_V-K_PSM") < online("PosDiff"), "{} ≥ PosDiff {}", online("C_V-K_PSM"), online("PosDiff"));
}

/// The method ordering at a small scale on two scenarios of its own (config/suites/
/// check-stiff-silicone.toml: stiffer tissue and other cameras than the shipped suites;
/// check-fast-deep.toml: faster, deeper presses and a robot whose effort is further off), with
/// ground-truth contact so it does not depend on today's vision models: the causal C_V-K_PSM beats
/// the robot's own F_PSM and PosDiff, stays within 2× of the paper protocol on every
/// demonstration and under 3× the sensor's peak; the onsets re-dated from F_PSM are several times
/// closer to the truth than the frame-dated ones.
#[test]
fn online_ordering_and_onset_dating_on_check_scenarios() {
    for (file, name) in [("check-stiff-silicone.toml", "eval-ordering"), ("check-fast-deep.toml", "eval-ordering-fast")]
    {
        let json = eval_scenario_file(file, name, &["--contact", "ground-truth", "--demos", "3"]);
        assert_online_ordering(&json);
        assert!(json["worst_online_over_offline_C_V-K_PSM"]["ground_truth_contact_online_ratio"].is_null());
        let peak = finite(&json["worst_peak_force_over_sensor_peak_C_V-K_PSM"]["ratio"], "peak ratio");
        assert!(peak <= 3.0, "{file}: peak force / sensor peak {peak}");
        let onset = &json["onset"];
        assert!(onset["matched"].as_u64().is_some_and(|n| n >= 5), "{file}: {onset}");
        let redated = finite(&onset["redated_from_kinematics"]["abs_error_ms"]["p90"], "re-dated p90");
        let frame = finite(&onset["frame_dated"]["abs_error_ms"]["p90"], "frame-dated p90");
        assert!(redated * 3.0 < frame, "{file}: re-dated p90 {redated} ms vs frame-dated {frame} ms");
    }
}

/// The same ordering with vision contact through the shipped models, on a scenario with tissue and
/// cameras no model was trained on (the first two test demonstrations at 10 Hz, a fixed 35 ms so the
/// run is deterministic). Measured: C_V-K_PSM 0.052, F_PSM 0.091, PosDiff 0.094; C_V-K_FS 0.025 vs
/// C_FS-K_FS 0.066; contact F1 0.963; triangulated position RMSE 0.075 (C_V-K_PSM 0.084 with the
/// vision onset threshold at 0.6, 0.142 before the contact model's dense-label fine-tune).
#[test]
fn online_ordering_with_vision_contact_on_a_check_scenario() {
    if !trained_models_present() {
        return;
    }
    let args = ["--demos", "2", "--frame-stride", "3", "--vision-latency-ms", "35"];
    let json = eval_check_scenario("eval-ordering-vision", &args);
    assert_eq!(json["contact_mode"], "vision");
    assert_online_ordering(&json);
    // The worst demonstration also says how its ground-truth-contact online value compares.
    let worst = &json["worst_online_over_offline_C_V-K_PSM"];
    assert!(finite(&worst["ground_truth_contact_online_ratio"], "ground-truth ratio") > 0.0, "{worst}");
    let online = |m: &str| finite(&json["methods"][m]["online"]["nrmse"]["norm"]["mean"], m);
    assert!(
        online("C_V-K_FS") <= 1.1 * online("C_FS-K_FS"),
        "{} vs C_FS-K_FS {}",
        online("C_V-K_FS"),
        online("C_FS-K_FS")
    );
    let position = finite(&json["position"]["rmse"]["overall"], "position.rmse.overall");
    assert!(position <= 0.15, "normalised position RMSE {position}");
}

/// The ordering with vision contact on the second scenario of its own: softer, realistic-looking
/// tissue and other cameras (config/suites/check-soft-tissue.toml with config/realistic.toml's
/// models; 2 test demonstrations at 10 Hz, a fixed 35 ms). Measured: C_V-K_PSM 0.142, F_PSM 0.311,
/// PosDiff 0.255; worst online / offline 1.73× (demo 5, with the per-axis force guard; 1.70× on
/// demo 4 before it, 2.15× with the vision onset threshold at 0.6); contact F1 0.938; position
/// RMSE 0.087.
#[test]
fn online_ordering_with_vision_contact_on_the_soft_tissue_check_scenario() {
    if !trained_models_present() {
        return;
    }
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/realistic.toml");
    let args =
        ["--config", config.to_str().unwrap(), "--demos", "2", "--frame-stride", "3", "--vision-latency-ms", "35"];
    let json = eval_scenario_file("check-soft-tissue.toml", "eval-ordering-soft", &args);
    assert_eq!(json["contact_mode"], "vision");
    assert_online_ordering(&json);
    let position = finite(&json["position"]["rmse"]["overall"], "position.rmse.overall");
    assert!(position <= 0.15, "normalised position RMSE {position}");
}

#[test]
fn the_replay_takes_its_vision_latency_from_a_live_run_report() {
    let dir = scratch_dir("eval-latency-from");
    let scenario = small_scenario(&dir);
    let run = dir.join("run");
    std::fs::create_dir_all(&run).unwrap();
    // What `haptics run --report` writes (README), cut to the stage eval reads.
    std::fs::write(
        run.join("summary.json"),
        r#"{"instance":"i","duration_s":10.0,"pids":{},"counters":{},"stages":{"e2e.capture_to_force":
           {"count":299,"p50_ns":22020100,"p90_ns":27361300,"p99_ns":41680900,"p999_ns":68419600,"max_ns":68419600}}}"#,
    )
    .unwrap();
    let report = dir.join("report");
    let args = ["eval", "--scenario", scenario.to_str().unwrap(), "--contact", "ground-truth", "--demos", "1"];
    let out = haptics(
        &[&args[..], &["--vision-latency-from", run.to_str().unwrap(), "--report", report.to_str().unwrap()]].concat(),
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("22.0 ms after capture (the live pipeline's median e2e.capture_to_force"), "{stdout}");
    let json: Value = serde_json::from_str(&std::fs::read_to_string(report.join("eval.json")).unwrap()).unwrap();
    assert!((finite(&json["vision_latency_ms"], "vision_latency_ms") - 22.0201).abs() < 1e-6);
    assert!(
        json["vision_latency_source"].as_str().is_some_and(|s| s.starts_with("live run")),
        "{}",
        json["vision_latency_source"]
    );
    assert_eq!(json["vision_latency_live"]["frames"], 299);
    // A report without the stage is refused, naming the file and the stage.
    std::fs::write(run.join("summary.json"), r#"{"stages":{}}"#).unwrap();
    let out = haptics(&[&args[..], &["--vision-latency-from", run.to_str().unwrap()]].concat());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("summary.json") && stderr.contains("e2e.capture_to_force"),
        "{stderr}"
    );
}

/// `--demo-ids` evaluates and plots exactly the demonstrations asked for, and names a
/// demonstration that is not in the split.
#[test]
fn demo_ids_evaluate_and_plot_the_named_demonstrations() {
    let dir = scratch_dir("eval-demo-ids");
    let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/suites/check-stiff-silicone.toml");
    let report = dir.join("report");
    let base = ["eval", "--scenario", scenario.to_str().unwrap(), "--contact", "ground-truth"];
    let all = haptics(&[&base[..], &["--report", report.to_str().unwrap()]].concat());
    assert!(all.status.success(), "{}", String::from_utf8_lossy(&all.stderr));
    let json: Value = serde_json::from_str(&std::fs::read_to_string(report.join("eval.json")).unwrap()).unwrap();
    let ids: Vec<u64> = json["demo_ids"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
    assert!(ids.len() >= 3, "{ids:?}");
    let wanted = [ids[2], ids[0]];
    let picked = haptics(
        &[&base[..], &["--demo-ids", &format!("{},{}", wanted[0], wanted[1]), "--report", report.to_str().unwrap()]]
            .concat(),
    );
    assert!(picked.status.success(), "{}", String::from_utf8_lossy(&picked.stderr));
    let json: Value = serde_json::from_str(&std::fs::read_to_string(report.join("eval.json")).unwrap()).unwrap();
    let got: Vec<u64> = json["demos"].as_array().unwrap().iter().map(|d| d["id"].as_u64().unwrap()).collect();
    assert_eq!(got, vec![ids[0], ids[2]], "in split order");
    let figures = std::fs::read_to_string(report.join("figures.json")).unwrap();
    for id in wanted {
        assert!(figures.contains(&format!("force_demo{id}_online")), "no figure of demo {id}");
    }
    let missing = haptics(&[&base[..], &["--demo-ids", "100000"]].concat());
    assert!(!missing.status.success());
    let stderr = String::from_utf8_lossy(&missing.stderr);
    assert!(stderr.contains("--demo-ids") && stderr.contains("100000"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}
