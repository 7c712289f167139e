//! End to end: `haptics eval` on a small user scenario (the silicone suite cut down to a few
//! short demonstrations) writes a complete eval.json, figures, and keeps the paper's ordering.

use haptics_tests::{bin_dir, scratch_dir, small_scenario};
use serde_json::Value;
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
    let out = haptics(&["eval", "--scenario", scenario.to_str().unwrap(), "--report", report.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "haptics eval failed:\n{stdout}\n{stderr}");
    for needle in ["paper protocol (offline per-demo fits)", "causal online", "Table 3", "ground truth (benchmark mode)", "ORACLE"] {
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
    assert!(norm("C_FS-K_FS") <= norm("C_V-K_PSM"), "C_FS-K_FS {} > C_V-K_PSM {}", norm("C_FS-K_FS"), norm("C_V-K_PSM"));
    assert!(json.get("contact").is_none() && json.get("position").is_none(), "no vision, no vision metrics");

    let figures: Vec<_> = std::fs::read_dir(&report).unwrap().filter_map(|e| e.ok()).map(|e| e.file_name().into_string().unwrap()).filter(|n| n.ends_with(".svg")).collect();
    assert!(figures.iter().any(|n| n.starts_with("force_demo")) && figures.iter().any(|n| n.starts_with("stiffness_demo")), "{figures:?}");
    for f in &figures {
        let svg = std::fs::read_to_string(report.join(f)).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>") && !svg.contains("NaN"), "{f}");
    }
}

#[test]
fn vision_contact_is_refused_until_the_models_exist() {
    let out = haptics(&["eval", "--suite", "silicone", "--contact", "vision", "--demos", "1"]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("not configured yet"), "{stderr}");
}
