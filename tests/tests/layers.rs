//! The layer rules of ARCHITECTURE.md, checked by machine:
//! - `haptics-runtime` (what a robot deployment runs) depends on no lab crate and on none of the
//!   simulator's crates (renderer, image files, random numbers);
//! - the pure modules (contract, kinematics, estimation, vision) do no I/O, read no clock, start
//!   no thread and name neither iceoryx2 nor ort;
//! - only `transport.rs` names iceoryx2 (and `contract.rs`, for the `ZeroCopySend` derive), only
//!   `inference.rs` names ort, and in the whole workspace only `runtime/src/zenoh_link.rs` names zenoh.

use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ lives in the workspace").to_owned()
}

/// The normal (non-dev) dependency names of a workspace package, from `cargo metadata`.
fn normal_dependencies(package: &str) -> Vec<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(["metadata", "--format-version", "1", "--no-deps", "--offline"])
        .current_dir(workspace_root())
        .output()
        .expect("run cargo metadata");
    assert!(out.status.success(), "cargo metadata failed: {}", String::from_utf8_lossy(&out.stderr));
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).expect("cargo metadata JSON");
    let pkg = meta["packages"]
        .as_array()
        .and_then(|p| p.iter().find(|p| p["name"] == package))
        .unwrap_or_else(|| panic!("package {package} not in the workspace"));
    pkg["dependencies"]
        .as_array()
        .expect("dependencies")
        .iter()
        .filter(|d| d["kind"].is_null())
        .map(|d| d["name"].as_str().unwrap_or_default().to_owned())
        .collect()
}

#[test]
fn runtime_depends_on_no_lab_and_no_simulator_crate() {
    let deps = normal_dependencies("haptics-runtime");
    for forbidden in ["haptics-lab", "haptics-services", "tiny-skia", "png", "rand", "rand_chacha", "rand_distr"] {
        assert!(!deps.iter().any(|d| d == forbidden), "haptics-runtime must not depend on {forbidden}: {deps:?}");
    }
    let lab = normal_dependencies("haptics-lab");
    assert!(lab.iter().any(|d| d == "haptics-runtime"), "the lab builds on the runtime: {lab:?}");
}

/// Every `.rs` file below `dir` (or `dir` itself), with comment lines dropped.
fn sources(path: &Path) -> Vec<(PathBuf, String)> {
    let mut out = Vec::new();
    if path.is_file() {
        let text = std::fs::read_to_string(path).expect("read source");
        let code: Vec<&str> = text.lines().filter(|l| !l.trim_start().starts_with("//")).collect();
        out.push((path.to_owned(), code.join("\n")));
    } else {
        for entry in std::fs::read_dir(path).expect("read source dir") {
            let p = entry.expect("dir entry").path();
            if p.is_dir() || p.extension().is_some_and(|e| e == "rs") {
                out.extend(sources(&p));
            }
        }
    }
    out
}

/// Whether `code` names the crate `krate` (`krate::…` not preceded by an identifier character).
fn names_crate(code: &str, krate: &str) -> bool {
    let needle = format!("{krate}::");
    code.match_indices(&needle)
        .any(|(i, _)| !code[..i].chars().next_back().is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':'))
}

fn violations(files: &[(PathBuf, String)], forbidden: &[&str]) -> Vec<String> {
    let mut found = Vec::new();
    for (path, code) in files {
        for word in forbidden {
            if code.contains(word) {
                found.push(format!("{} uses `{word}`", path.display()));
            }
        }
    }
    found
}

#[test]
fn pure_modules_do_no_io_read_no_clock_and_name_no_transport() {
    let src = workspace_root().join("runtime/src");
    let mut files = Vec::new();
    for pure in ["contract.rs", "kinematics", "estimation", "vision", "bridge_wire.rs", "frame_codec.rs"] {
        files.extend(sources(&src.join(pure)));
    }
    assert!(files.len() >= 15, "found only {} pure source files under {}", files.len(), src.display());
    let forbidden = [
        "std::fs",
        "std::net",
        "std::io::Read",
        "std::io::Write",
        "std::thread",
        "std::process",
        "Instant",
        "SystemTime",
        "crate::clock",
        "crate::transport",
        "crate::inference",
        "crate::lifecycle",
        "crate::robot_io",
        "libc::",
        "haptics_lab",
        "println!",
        "eprintln!",
    ];
    let mut found = violations(&files, &forbidden);
    found
        .extend(files.iter().filter(|(_, c)| names_crate(c, "ort")).map(|(p, _)| format!("{} names ort", p.display())));
    // The contract names iceoryx2 only for the derive that makes its messages shareable.
    for (path, code) in &files {
        let iox: Vec<&str> = code.lines().filter(|l| l.contains("iceoryx2")).collect();
        let only_the_derive = path.ends_with("contract.rs") && iox == ["use iceoryx2::prelude::ZeroCopySend;"];
        if !iox.is_empty() && !only_the_derive {
            found.push(format!("{} names iceoryx2: {iox:?}", path.display()));
        }
    }
    assert!(found.is_empty(), "layer rule broken:\n{}", found.join("\n"));
}

#[test]
fn only_transport_names_iceoryx2_and_only_inference_names_ort() {
    let src = workspace_root().join("runtime/src");
    let files = sources(&src);
    let mut found = Vec::new();
    for (path, code) in &files {
        let name = path.strip_prefix(&src).unwrap_or(path).display().to_string();
        let iox = names_crate(code, "iceoryx2");
        if iox && name != "transport.rs" && name != "contract.rs" {
            found.push(format!("{name} names iceoryx2"));
        }
        let ort = names_crate(code, "ort");
        if ort && name != "inference.rs" {
            found.push(format!("{name} names ort"));
        }
    }
    assert!(found.is_empty(), "layer rule broken:\n{}", found.join("\n"));
}

#[test]
fn only_zenoh_link_names_zenoh() {
    let root = workspace_root();
    let mut found = Vec::new();
    for krate in ["runtime/src", "services/src", "bench/src", "lab/src"] {
        let dir = root.join(krate);
        for (path, code) in sources(&dir) {
            let name = path.strip_prefix(&root).unwrap_or(&path).display().to_string();
            if names_crate(&code, "zenoh") && name != "runtime/src/zenoh_link.rs" {
                found.push(format!("{name} names zenoh"));
            }
        }
    }
    assert!(found.is_empty(), "layer rule broken:\n{}", found.join("\n"));
}
