#![allow(clippy::unwrap_used, clippy::expect_used, reason = "tests: a failed unwrap is a failed test")]
//! Runs a user can read without this project: the recording through its schema sidecar alone
//! (and pandas, when the machine has it), the HdrHistogram logs as a 1 s time series from the
//! run's start, the wall-clock anchor, the iceoryx2 config and the 1 Hz status line.

use haptics_tests::{Launched, scratch_dir, unique_instance, write_config, write_palpation_recording};
use serde_json::Value;
use std::time::Duration;

const RUN_S: f64 = 4.0;

fn realtime_s() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64()
}

/// Checks every cell of `csv` against the schema alone; returns the rows.
fn check_against_schema(csv: &str, schema: &Value) -> Vec<Vec<String>> {
    let columns = schema["columns"].as_array().expect("schema.columns");
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header.len(), columns.len(), "every CSV column is described, in order");
    for (h, c) in header.iter().zip(columns) {
        assert_eq!(*h, c["name"].as_str().unwrap());
        for key in ["unit", "type", "meaning"] {
            assert!(c[key].is_string(), "column {h} lacks {key}");
        }
        assert!(c["nullable"].is_boolean(), "column {h} lacks nullable");
    }
    let rows: Vec<Vec<String>> = lines.map(|l| l.split(',').map(str::to_owned).collect()).collect();
    for (n, row) in rows.iter().enumerate() {
        assert_eq!(row.len(), columns.len(), "row {n}");
        for (cell, c) in row.iter().zip(columns) {
            let name = c["name"].as_str().unwrap();
            if cell.is_empty() {
                assert!(c["nullable"].as_bool().unwrap(), "row {n}: empty cell in non-nullable {name}");
                continue;
            }
            match c["type"].as_str().unwrap() {
                "integer" => assert!(cell.parse::<u64>().is_ok(), "row {n}: {name} = `{cell}` is no integer"),
                "float" => assert!(cell.parse::<f64>().is_ok(), "row {n}: {name} = `{cell}` is no float"),
                "string" => {}
                other => panic!("unknown type {other} of {name}"),
            }
        }
    }
    rows
}

#[test]
fn a_run_is_readable_through_its_schema_its_hlog_series_and_iceoryx2_tools() {
    let dir = scratch_dir("rec");
    let instance = unique_instance("rec");
    write_palpation_recording(&dir.join("demo.csv"), 8_000, None);
    let config = write_config(
        &dir,
        "run.toml",
        &format!(
            "[run]\ninstance = \"{instance}\"\n[camera]\nsource = \"test-pattern\"\n[kinematics]\nsource = \"replay\"\nreplay.file = \"demo.csv\"\n"
        ),
    );
    let report = dir.join("report");
    let record = dir.join("ticks.csv");
    let launched_s = realtime_s();
    let run = Launched::start(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
        "--record",
        record.to_str().unwrap(),
        "--duration",
        &RUN_S.to_string(),
    ]);
    let (code, output) = run.finish(Duration::from_secs(90));
    assert_eq!(code, 0, "{output}");

    // The 1 Hz status line, forwarded by the launcher.
    let status: Vec<&str> = output.lines().filter(|l| l.contains("[force-synthesis] status: ticks=")).collect();
    assert!(status.len() >= 2, "status lines: {status:?}\n{output}");
    assert!(status[0].contains("late=") && status[0].contains("frames=") && status[0].contains("faults="));

    // The schema sidecar, generated from the header's table; the CSV read through it alone.
    let schema: Value = serde_json::from_slice(&std::fs::read(dir.join("ticks.csv.schema.json")).unwrap()).unwrap();
    let csv = std::fs::read_to_string(&record).unwrap();
    let rows = check_against_schema(&csv, &schema);
    assert!(rows.len() as f64 > RUN_S * 900.0, "{} rows", rows.len());
    assert_eq!(schema["fault_bits"]["0"], "VISION_STALE");
    assert_eq!(schema["fault_bits"]["8"], "KINEMATICS_DEAD");
    assert_eq!(schema["contact_codes"]["1"], "in-contact");
    assert!(schema["clock"].as_str().unwrap().contains("CLOCK_MONOTONIC"));
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    // The replay names no demonstration: demo_id is empty, never 0.
    assert!(rows.iter().all(|r| r[col("demo_id")].is_empty()), "demo_id should be empty without a demo");
    // Before the first frame, the frame columns are missing values, not zeros.
    assert!(rows[0][col("frame_seq")].is_empty() && rows[0][col("frame_capture_ns")].is_empty());
    assert!(rows.iter().any(|r| !r[col("frame_seq")].is_empty()));

    // The wall-clock anchor: summary.json and the schema agree; the anchor is the launch.
    let summary: Value = serde_json::from_slice(&std::fs::read(report.join("summary.json")).unwrap()).unwrap();
    let anchor = &summary["wall_clock_anchor"];
    let real_s = anchor["realtime_unix_ns"].as_u64().unwrap() as f64 / 1e9;
    assert!(anchor["monotonic_ns"].as_u64().unwrap() > 0);
    assert!((real_s - launched_s).abs() < 5.0 && real_s >= launched_s - 0.1, "anchor {real_s} vs launch {launched_s}");
    // The same epoch, read on the realtime clock by another process: equal within clock jitter.
    assert_eq!(
        schema["wall_clock_anchor"]["monotonic_ns"], anchor["monotonic_ns"],
        "the recording's anchor is the run's epoch"
    );
    let schema_real_s = schema["wall_clock_anchor"]["realtime_unix_ns"].as_u64().unwrap() as f64 / 1e9;
    assert!((schema_real_s - real_s).abs() < 0.01, "{schema_real_s} vs {real_s}");
    let first_deadline: u64 = rows[0][col("deadline_ns")].parse().unwrap();
    assert!(first_deadline >= anchor["monotonic_ns"].as_u64().unwrap());

    // HdrHistogram logs: the reference header, StartTime = the run's start, 1 s intervals.
    for service in ["kinematics", "camera-ingest", "vision-inference", "force-synthesis"] {
        let bytes = std::fs::read(report.join(format!("{service}.hlog"))).unwrap();
        let text = String::from_utf8(bytes.clone()).unwrap();
        assert!(text.lines().any(|l| l == "#[Histogram log format version 1.3]"), "{service}:\n{text}");
        assert!(
            text.lines()
                .any(|l| l
                    == "\"StartTimestamp\",\"Interval_Length\",\"Interval_Max\",\"Interval_Compressed_Histogram\""),
            "{service}: legend"
        );
        let start_line = text.lines().find(|l| l.starts_with("#[StartTime: ")).unwrap();
        assert!(start_line.contains("(seconds since epoch), ") && start_line.contains("UTC"), "{start_line}");
        let log = haptics_runtime::latency::read_hlog_intervals(&bytes).unwrap();
        let start_s = log.start_time_s.unwrap();
        assert!((start_s - launched_s).abs() < 1.0 + 2.0, "{service}: StartTime {start_s} vs launch {launched_s}");
        assert!(start_s >= launched_s - 0.1, "{service}: StartTime before the launch");
        assert!((start_s - real_s).abs() < 0.05, "{service}: StartTime {start_s} is not the run's epoch {real_s}");
        let mut tags: Vec<&str> = log.intervals.iter().map(|i| i.tag.as_str()).collect();
        tags.sort();
        tags.dedup();
        let run_s = summary["duration_s"].as_f64().unwrap();
        for tag in tags {
            let mine: Vec<_> = log.intervals.iter().filter(|i| i.tag == tag).collect();
            let expected = run_s.ceil();
            assert!(
                (mine.len() as f64 - expected).abs() <= 1.0,
                "{service} {tag}: {} intervals for a {run_s:.2} s run",
                mine.len()
            );
            for pair in mine.windows(2) {
                assert_eq!(pair[0].start + pair[0].length, pair[1].start, "{service} {tag}: intervals are contiguous");
            }
            assert!(mine[..mine.len() - 1].iter().all(|i| i.length == Duration::from_secs(1)), "{service} {tag}");
            // Whole-run counts: merging the intervals gives summary.json's count.
            let merged: u64 = mine.iter().map(|i| i.hist.len()).sum();
            assert_eq!(merged, summary["stages"][tag]["count"].as_u64().unwrap(), "{service} {tag}");
        }
    }
    let force: Value = serde_json::from_slice(&std::fs::read(report.join("force-synthesis.json")).unwrap()).unwrap();
    assert_eq!(force["counters"]["hot_path_allocations"], 0, "rotation must not allocate on the hot path");

    // The iceoryx2 config iceoryx2's tools read from ./config/.
    for path in [report.join("iceoryx2.toml"), report.join("config/iceoryx2.toml")] {
        let text = std::fs::read_to_string(&path).unwrap();
        let table: toml::Table = text.parse().unwrap();
        assert_eq!(table["global"]["prefix"].as_str(), Some(format!("hx_{instance}_").as_str()), "{}", path.display());
    }

    // pandas, when present (never installed by this test).
    let has_pandas =
        std::process::Command::new("python3").args(["-c", "import pandas"]).output().is_ok_and(|o| o.status.success());
    if has_pandas {
        let script = r#"
import json, sys, pandas as pd
schema = json.load(open(sys.argv[2]))
df = pd.read_csv(sys.argv[1])
cols = {c["name"]: c for c in schema["columns"]}
assert list(df.columns) == list(cols), "columns differ from the schema"
for name, c in cols.items():
    if not c["nullable"]:
        assert not df[name].isna().any(), name
    if c["type"] in ("integer", "float") and df[name].notna().any():
        assert pd.api.types.is_numeric_dtype(df[name]), name
assert df["demo_id"].isna().all()
print("pandas read", len(df), "rows")
"#;
        let out = std::process::Command::new("python3")
            .args(["-c", script, record.to_str().unwrap(), dir.join("ticks.csv.schema.json").to_str().unwrap()])
            .output()
            .unwrap();
        assert!(out.status.success(), "pandas: {}", String::from_utf8_lossy(&out.stderr));
    } else {
        eprintln!("SKIPPED: pandas is not installed (python3 -c 'import pandas' failed); the schema check ran alone");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
