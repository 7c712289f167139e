//! `haptics bench` in its test mode (`--smoke`: a few messages per part): the report directory's
//! structure and sanity — every part present, percentiles ordered, baselines at ratio 1, the
//! extra-run hook giving a second set of pipeline rows, plots written, shared memory removed.
//! No timing thresholds: the figures of a smoke run mean nothing.

use haptics_tests::{Launched, scratch_dir};
use serde_json::Value;
use std::path::Path;
use std::time::Duration;

fn rows(section: &Value) -> &Vec<Value> {
    section["rows"].as_array().expect("rows")
}

fn has_row(section: &Value, series: &str, x: Option<f64>, condition: &str) -> bool {
    rows(section).iter().any(|r| {
        r["series"] == series && r["condition"] == condition && r["x"].as_f64() == x && r["count"].as_u64() > Some(0)
    })
}

#[test]
fn bench_smoke_writes_a_complete_sane_report() {
    let dir = scratch_dir("bench");
    let out = dir.join("report");
    let record = dir.join("second-run.csv");
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/default.toml");
    let run = Launched::start(&[
        "bench",
        "--smoke",
        "--out",
        out.to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
        &format!("--run-arg=--record={}", record.display()),
    ]);
    let pid = run.child.id();
    let (code, output) = run.finish(Duration::from_secs(240));
    assert_eq!(code, 0, "haptics bench --smoke failed:\n{output}");

    let report: Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert!(report["mode"].as_str().unwrap().contains("smoke"), "{}", report["mode"]);
    assert!(report["realtime_priority"].is_null(), "no --realtime-priority was asked for");
    assert!(report["machine"]["cpus"].as_u64() >= Some(1));
    assert!(!report["machine"]["loadavg_end"].as_str().unwrap().is_empty());
    let sections = report["sections"].as_array().unwrap();
    let section =
        |id: &str| sections.iter().find(|s| s["id"] == id).unwrap_or_else(|| panic!("no section {id} in the report"));
    for s in sections {
        for r in rows(s) {
            let p = |k: &str| r[k].as_u64().unwrap_or_else(|| panic!("{k} in {r}"));
            assert!(p("p50_ns") <= p("p99_ns") && p("p99_ns") <= p("p999_ns") && p("p999_ns") <= p("max_ns"), "{r}");
            if s["baseline"] == r["series"] {
                assert_eq!(r["p99_ratio_to_baseline"].as_f64(), Some(1.0), "a baseline row's ratio is 1: {r}");
            }
        }
    }

    let handoff = section("handoff");
    for bytes in [64.0, 3_110_400.0] {
        for transport in ["iceoryx2 (runtime)", "iceoryx2 (raw)", "unix socket copy"] {
            assert!(has_row(handoff, transport, Some(bytes), ""), "hand-off {transport} at {bytes} B missing");
        }
    }
    let lateness = section("lateness");
    for load in ["no load", "vision load"] {
        for series in ["force loop (Cycle + estimator + publish)", "bare sleep+spin loop"] {
            assert!(has_row(lateness, series, Some(1000.0), load), "lateness {series} ({load}) missing");
        }
    }
    let cyclictest = std::process::Command::new("cyclictest").arg("--help").output().is_ok();
    assert_eq!(has_row(lateness, "cyclictest (clock_nanosleep)", Some(1000.0), "no load"), cyclictest);
    let fanout = section("fanout");
    for n in [1.0, 2.0] {
        for series in ["ForceCommand delivery", "ForceCommand send", "frame delivery", "frame send"] {
            assert!(has_row(fanout, series, Some(n), ""), "fan-out {series} × {n} missing");
        }
    }
    let display = section("display");
    for condition in ["UDP loopback, 204 B", "serial over a pty, 207 B"] {
        for series in ["display-output (publish → received)", "bare transfer (send → received)"] {
            assert!(has_row(display, series, None, condition), "display {series} ({condition}) missing");
        }
    }
    for series in ["produce (fill every byte of a runtime loan)", "consume (read every byte of a received frame)"] {
        assert!(has_row(handoff, series, Some(3_110_400.0), ""), "hand-off {series} missing");
    }
    // The extra `haptics run` argument made a second run with its own rows.
    let pipeline = section("pipeline");
    let second = format!("--record={}", record.display());
    for condition in ["plain", second.as_str()] {
        for stage in ["force.tick_lateness", "e2e.sample_to_command", "vision.total"] {
            assert!(has_row(pipeline, stage, None, condition), "pipeline {stage} ({condition}) missing");
        }
    }
    assert!(record.is_file(), "the second run got its extra argument");
    let vision = section("vision");
    for threads in [1, 2] {
        assert!(has_row(vision, "vision.total", None, &format!("configured models, {threads} thr")));
    }
    for id in ["kinematics", "estimator", "twin"] {
        assert!(!rows(section(id)).is_empty(), "{id} has rows");
    }
    let checks: Vec<&str> = report["checks"].as_array().unwrap().iter().map(|c| c["name"].as_str().unwrap()).collect();
    // hand-off 2, the live pipeline's rig figures 5 (its noise check needs two runs a condition:
    // smoke makes one), lateness 2.
    assert_eq!(checks.len(), 9, "{checks:?}");
    for prefix in ["live e2e.sample_to_command", "live kinematics late ticks", "live frames skipped"] {
        assert!(checks.iter().any(|c| c.starts_with(prefix)), "no `{prefix}` check: {checks:?}");
    }

    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    for s in sections {
        assert!(md.contains(s["title"].as_str().unwrap()), "report.md lacks {}", s["title"]);
        let svg = std::fs::read_to_string(out.join(format!("{}.svg", s["id"].as_str().unwrap()))).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"), "{} is an SVG", s["id"]);
        let marks = if s["x_name"].is_null() { "<rect x=" } else { "<polyline" };
        assert!(svg.contains(marks), "{} plots its rows", s["id"]);
    }
    // Every instance of the run (named after its pid) is gone from shared memory, but for the one
    // management file iceoryx2 keeps per instance prefix (as after any `haptics run`).
    let leftovers: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|n| ["bh", "bl", "bf", "bp"].iter().any(|p| n.contains(&format!("{p}{pid}-"))))
        .filter(|n| !n.ends_with(".global_mgmt"))
        .collect();
    assert!(leftovers.is_empty(), "shared memory left behind: {leftovers:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bench_part_runs_only_the_named_parts_and_an_unknown_part_is_refused() {
    let dir = scratch_dir("bench-part");
    let out = dir.join("report");
    let run = Launched::start(&["bench", "--smoke", "--part", "handoff", "--out", out.to_str().unwrap()]);
    let (code, output) = run.finish(Duration::from_secs(120));
    assert_eq!(code, 0, "haptics bench --part handoff failed:\n{output}");
    let report: Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let ids: Vec<&str> = report["sections"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["handoff"]);
    let run = Launched::start(&["bench", "--smoke", "--part", "handof", "--out", out.to_str().unwrap()]);
    let (code, output) = run.finish(Duration::from_secs(30));
    assert_eq!(code, 2, "{output}");
    assert!(output.contains("handof") && output.contains("handoff"), "{output}");
}
