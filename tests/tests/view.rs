//! The live view in a real browser: `haptics run --view 127.0.0.1:0` with the shipped config
//! (twin, real ONNX models), the page opened in Debian's headless Chromium driven by
//! playwright-core (`tests/browser/view_check.mjs`): the force plot's data advance, the latency
//! table fills in, a thumbnail is drawn, no console errors. And the static report page of a
//! run and of a small eval (`haptics report view`): every eval figure drawn by uPlot with data,
//! the eval tables filled (`tests/browser/report_check.mjs`).
//!
//! Needs the browser and the driver (`.ci/run` installs both when missing):
//!   apt-get install -y chromium
//!   npm ci --prefix tests/browser        (playwright-core, pinned in tests/browser/package-lock.json)
//! Without them the test says so loudly and skips. `HAPTICS_UPDATE_SCREENSHOT=1` also writes the
//! screenshot to docs/img/view.png (the README's).

use haptics_tests::{Launched, scratch_dir, small_scenario, unique_instance};
use std::path::Path;
use std::process::Command;
use std::time::Duration;

fn browser_missing(browser_dir: &Path) -> Option<String> {
    let chromium = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    if !Path::new(&chromium).is_file() {
        return Some(format!("no Chromium at {chromium}: apt-get install -y chromium"));
    }
    if Command::new("node").arg("--version").output().is_err() {
        return Some("no node on PATH: install Node.js (apt-get install -y nodejs npm)".into());
    }
    if !browser_dir.join("node_modules/playwright-core").is_dir() {
        return Some(format!("no playwright-core in {0}/node_modules: npm ci --prefix {0}", browser_dir.display()));
    }
    None
}

#[test]
fn the_live_view_plots_force_and_latency_in_a_headless_browser() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let browser_dir = root.join("tests/browser");
    if let Some(why) = browser_missing(&browser_dir) {
        eprintln!("\n!!!!!!!! SKIPPED the browser test of the live view: {why} !!!!!!!!\n");
        return;
    }
    let dir = scratch_dir("view");
    let instance = unique_instance("view");
    let config = root.join("config/default.toml");
    let report = dir.join("report");
    let args = [
        "run",
        "--config",
        config.to_str().unwrap(),
        "--instance",
        &instance,
        "--report",
        report.to_str().unwrap(),
        "--duration",
        "60",
        "--view",
        "127.0.0.1:0",
    ];
    let mut run = Launched::start(&args);
    // The view starts once the services run, so its line comes after "all services ready".
    let line = run.wait_for("[view] serving http://", Duration::from_secs(90));
    let url = line.split_once("serving ").unwrap().1.trim().to_owned();
    assert!(url.starts_with("http://127.0.0.1:"), "loopback by default: {url}");
    let screenshot = dir.join("view.png");
    let out = Command::new("node")
        .arg(browser_dir.join("view_check.mjs"))
        .arg(&url)
        .arg(&screenshot)
        .output()
        .expect("run node");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let (code, output) = run.stop(Duration::from_secs(30));
    assert!(
        out.status.success(),
        "browser check failed:\n{stdout}\n{}\nrun output:\n{output}",
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("browser saw: {stdout}");
    let seen: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(seen["console_errors"], serde_json::json!([]), "{stdout}");
    let (first, later) = (&seen["checks"]["first"], &seen["checks"]["later"]);
    assert!(later["last_t"].as_f64().unwrap() > first["last_t"].as_f64().unwrap() + 1.0, "{stdout}");
    assert!(later["cmd_values"].as_u64().unwrap() > 0 && later["sensor_values"].as_u64().unwrap() > 0, "{stdout}");
    // Every service's stages, all cells filled.
    let rows = later["latency_rows"].as_u64().unwrap();
    assert!(rows >= 10, "latency rows: {stdout}");
    assert_eq!(later["filled_cells"].as_u64().unwrap(), rows * 9, "{stdout}");
    assert!(std::fs::metadata(&screenshot).unwrap().len() > 10_000, "screenshot {}", screenshot.display());
    if std::env::var_os("HAPTICS_UPDATE_SCREENSHOT").is_some() {
        std::fs::copy(&screenshot, root.join("docs/img/view.png")).unwrap();
    }
    assert_eq!(code, 0, "{output}");
    assert!(output.contains("[view] stopped:"), "the view stopped with the run:\n{output}");

    // The finished run's static page, opened from file:// in the same browser.
    let (code, output) =
        haptics_tests::run_bin("haptics", &["report", "view", report.to_str().unwrap()], Duration::from_secs(60));
    assert_eq!(code, 0, "{output}");
    let page = report.join("index.html");
    let html = std::fs::read_to_string(&page).unwrap();
    assert!(html.contains("force.tick_lateness") && html.contains("uPlot"), "{}", page.display());
    let seen = check_report_page(&browser_dir, &page, &dir.join("report.png"));
    assert!(seen["latency_rows"].as_u64().unwrap() >= 10, "{seen}");
    assert!(seen["plots"].as_u64().unwrap() >= 10, "an HdrHistogram plot per stage: {seen}");
    if std::env::var_os("HAPTICS_UPDATE_SCREENSHOT").is_some() {
        std::fs::copy(dir.join("report.png"), root.join("docs/img/report.png")).unwrap();
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Runs `node report_check.mjs PAGE SCREENSHOT` and returns what the page showed.
fn check_report_page(browser_dir: &Path, page: &Path, screenshot: &Path) -> serde_json::Value {
    let out = Command::new("node")
        .arg(browser_dir.join("report_check.mjs"))
        .arg(page)
        .arg(screenshot)
        .output()
        .expect("run node");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "report page check failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let seen: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(seen["console_errors"], serde_json::json!([]), "{stdout}");
    assert_eq!(seen["requests"], serde_json::json!([]), "self-contained: {stdout}");
    seen["seen"].clone()
}

#[test]
fn an_eval_report_page_draws_every_figure_and_table_in_a_headless_browser() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let browser_dir = root.join("tests/browser");
    if let Some(why) = browser_missing(&browser_dir) {
        eprintln!("\n!!!!!!!! SKIPPED the browser test of the eval report page: {why} !!!!!!!!\n");
        return;
    }
    let dir = scratch_dir("view-eval");
    let scenario = small_scenario(&dir);
    let report = dir.join("report");
    // Ground-truth contact (no rendering): the small scenario's test demonstrations, a palpation
    // and a retraction among them, so both figure kinds are written.
    let (code, output) = haptics_tests::run_bin(
        "haptics",
        // Ground-truth contact: the fast eval (no rendering or inference); Tables 1 and 2 are
        // the vision mode's.
        &[
            "eval",
            "--scenario",
            scenario.to_str().unwrap(),
            "--contact",
            "ground-truth",
            "--report",
            report.to_str().unwrap(),
        ],
        Duration::from_secs(120),
    );
    assert_eq!(code, 0, "{output}");
    let figures: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("figures.json")).unwrap()).unwrap();
    let figure_ids: Vec<&str> =
        figures["figures"].as_array().unwrap().iter().map(|f| f["id"].as_str().unwrap()).collect();
    assert!(figure_ids.iter().any(|id| id.starts_with("force_demo")), "{figure_ids:?}");
    assert!(figure_ids.iter().any(|id| id.starts_with("stiffness_demo")), "{figure_ids:?}");
    let (code, output) =
        haptics_tests::run_bin("haptics", &["report", "view", report.to_str().unwrap()], Duration::from_secs(60));
    assert_eq!(code, 0, "{output}");
    let page = report.join("index.html");
    let html = std::fs::read_to_string(&page).unwrap();
    assert!(html.contains("uPlot") && !html.contains("<img"), "{}", page.display());
    let seen = check_report_page(&browser_dir, &page, &dir.join("eval-report.png"));
    // Every table has rows: Tables 4 (offline, online) a row per method, Table 3, the checks.
    let tables = seen["tables"].as_array().unwrap();
    let ids: Vec<&str> = tables.iter().map(|t| t["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["table4_offline", "table4_online", "table3", "checks"], "{seen}");
    for t in tables {
        assert!(t["rows"].as_u64().unwrap() >= 4, "{t}");
    }
    // Every figure is on the page and every panel with data has its series drawn.
    assert_eq!(seen["figures"].as_u64().unwrap() as usize, figure_ids.len(), "{seen}");
    let panels = seen["panels"].as_array().unwrap();
    for id in &figure_ids {
        let of_figure: Vec<_> = panels.iter().filter(|p| p["figure"] == *id).collect();
        assert!(!of_figure.is_empty() && of_figure.iter().any(|p| p["values"].as_u64().unwrap() > 0), "{id}: {seen}");
        for p in of_figure.iter().filter(|p| p["values"].as_u64().unwrap() > 0) {
            assert!(p["coloured_pixels"].as_u64().unwrap() > 200, "{id}: series drawn: {p}");
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_view_address_that_cannot_be_served_is_refused_before_anything_starts() {
    let busy = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = busy.local_addr().unwrap().to_string();
    let instance = unique_instance("view-busy");
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/default.toml");
    let (code, output) = haptics_tests::run_bin(
        "haptics",
        &["run", "--config", config.to_str().unwrap(), "--instance", &instance, "--duration", "1", "--view", &addr],
        Duration::from_secs(60),
    );
    assert_eq!(code, 2, "{output}");
    assert!(output.contains(&format!("--view {addr}: cannot listen there")), "{output}");
    assert!(!output.contains("started kinematics"), "nothing started:\n{output}");
}
