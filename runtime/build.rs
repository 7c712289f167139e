//! Fetches the ONNX Runtime shared library the vision models run on, so that `cargo build` and a
//! run work on a fresh machine with no manual step.
//!
//! `ort` is built with `load-dynamic`: the binaries have no link dependency on ONNX Runtime and
//! load it at run time (`runtime/src/inference.rs` resolves which file). This script only makes
//! sure a default library exists: when the cache below holds none, it downloads the official
//! `onnxruntime` wheel from PyPI with pip and extracts `libonnxruntime.so.<version>` from it with
//! python's zipfile. The path is baked into the crate as `HAPTICS_ORT_FETCHED_LIBRARY`.
//!
//! - Cache: `<target dir>/onnxruntime/<version>/libonnxruntime.so.<version>`, shared by all
//!   profiles of one target dir.
//! - A failed fetch never fails the build: it prints a cargo warning, and the runtime then says
//!   what to do when a model is loaded.
//! - Skipped when `HAPTICS_ORT_FETCH=0` (e.g. a packager who ships the library) or when the target
//!   has no official wheel.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The ONNX Runtime release `ort` 2.0.0-rc.15 with `api-31` is made for.
const ORT_VERSION: &str = "1.31.1";

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=HAPTICS_ORT_FETCH");
    println!("cargo:rustc-env=HAPTICS_ORT_VERSION={ORT_VERSION}");
    let lib_name = format!("libonnxruntime.so.{ORT_VERSION}");
    let Some(cache) = cache_dir() else {
        println!("cargo:warning=cannot locate the target directory from OUT_DIR; ONNX Runtime not fetched");
        println!("cargo:rustc-env=HAPTICS_ORT_FETCHED_LIBRARY=");
        return;
    };
    let lib = cache.join(&lib_name);
    println!("cargo:rustc-env=HAPTICS_ORT_FETCHED_LIBRARY={}", lib.display());
    // A missing file counts as changed, so the script runs again (and retries the fetch) on every
    // build until the library is there, and never again afterwards.
    println!("cargo:rerun-if-changed={}", lib.display());
    if lib.is_file() {
        return;
    }
    if std::env::var("HAPTICS_ORT_FETCH").is_ok_and(|v| v == "0") {
        return;
    }
    let Some(platform) = wheel_platform() else {
        println!(
            "cargo:warning=no official onnxruntime {ORT_VERSION} wheel for this target: set ORT_DYLIB_PATH or vision.onnxruntime_library to an ONNX Runtime 1.31 library"
        );
        return;
    };
    if let Err(e) = fetch(&cache, &lib_name, platform) {
        println!("cargo:warning=ONNX Runtime {ORT_VERSION} was not fetched: {e}");
        println!(
            "cargo:warning=vision models will not load until ORT_DYLIB_PATH or vision.onnxruntime_library names libonnxruntime.so.1.31.x (or a later build fetches it into {})",
            cache.display()
        );
    }
}

/// `<target dir>/onnxruntime/<version>`: OUT_DIR is `<target dir>[/<triple>]/<profile>/build/<pkg>-<hash>/out`.
fn cache_dir() -> Option<PathBuf> {
    let out = PathBuf::from(std::env::var_os("OUT_DIR")?);
    let target = out.ancestors().nth(4)?;
    Some(target.join("onnxruntime").join(ORT_VERSION))
}

fn wheel_platform() -> Option<&'static str> {
    let os = std::env::var("CARGO_CFG_TARGET_OS").ok()?;
    let arch = std::env::var("CARGO_CFG_TARGET_ARCH").ok()?;
    match (os.as_str(), arch.as_str()) {
        ("linux", "x86_64") => Some("manylinux_2_28_x86_64"),
        ("linux", "aarch64") => Some("manylinux_2_28_aarch64"),
        _ => None,
    }
}

fn fetch(cache: &Path, lib_name: &str, platform: &str) -> Result<(), String> {
    let wheel_dir = cache.join(format!("wheel-{}", std::process::id()));
    std::fs::create_dir_all(&wheel_dir).map_err(|e| format!("cannot create {}: {e}", wheel_dir.display()))?;
    let result = download_and_extract(cache, &wheel_dir, lib_name, platform);
    let _ = std::fs::remove_dir_all(&wheel_dir);
    result
}

fn download_and_extract(cache: &Path, wheel_dir: &Path, lib_name: &str, platform: &str) -> Result<(), String> {
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let status = Command::new(&python)
        .args(["-m", "pip", "download", &format!("onnxruntime=={ORT_VERSION}"), "--no-deps", "--only-binary=:all:"])
        .args([
            "--python-version",
            "3.12",
            "--platform",
            platform,
            "--timeout",
            "30",
            "--retries",
            "2",
            "--quiet",
            "-d",
        ])
        .arg(wheel_dir)
        .stdout(std::process::Stdio::null())
        .status()
        .map_err(|e| format!("cannot run `{python} -m pip`: {e}"))?;
    if !status.success() {
        return Err(format!("`{python} -m pip download onnxruntime=={ORT_VERSION}` failed ({status})"));
    }
    // Extract into a temporary name, then rename: a concurrent build never sees half a library.
    let partial = cache.join(format!("{lib_name}.partial-{}", std::process::id()));
    let script = format!(
        "import glob, shutil, sys, zipfile\n\
         wheels = glob.glob(sys.argv[1] + '/onnxruntime-{ORT_VERSION}-*.whl')\n\
         assert wheels, 'no wheel downloaded'\n\
         with zipfile.ZipFile(wheels[0]) as z, z.open('onnxruntime/capi/{lib_name}') as src, open(sys.argv[2], 'wb') as dst:\n\
         \x20   shutil.copyfileobj(src, dst)\n"
    );
    let status = Command::new(&python)
        .arg("-c")
        .arg(script)
        .arg(wheel_dir)
        .arg(&partial)
        .status()
        .map_err(|e| format!("cannot run `{python}`: {e}"))?;
    if !status.success() {
        let _ = std::fs::remove_file(&partial);
        return Err(format!("extracting onnxruntime/capi/{lib_name} from the wheel failed ({status})"));
    }
    std::fs::rename(&partial, cache.join(lib_name))
        .map_err(|e| format!("cannot move the library into {}: {e}", cache.display()))
}
