//! Where the causal replay's vision latency (frame capture → estimate usable by the 1 kHz loop)
//! comes from: a fixed value, a live run's measurement, each rendered frame's own time, or the
//! assumed budget of ground-truth contact.
//!
//! `--vision-latency-from DIR` reads what `haptics run --report DIR` measured on the live
//! pipeline: `e2e.capture_to_force` of `DIR/summary.json` (force-synthesis: capture → the first
//! command that used the frame, so camera, transport, inference and the force loop's pick-up).
//! Its median delays every replayed frame. Why the median of a live run and not the eval's own
//! per-frame times: the eval renders and infers on worker threads of a shared machine, so its
//! times carry that machine's load (on the 2-core development box 100 ms and more a frame, against
//! ≈ 22 ms live), and one slow frame would move one onset.

use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The live stage whose percentiles `--vision-latency-from` reads.
pub const LIVE_STAGE: &str = "e2e.capture_to_force";

/// Percentiles of [`LIVE_STAGE`] in one run report.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveLatency {
    /// The summary file read.
    pub path: PathBuf,
    /// Frames the stage counted.
    pub frames: u64,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
}

/// Why a run report gave no latency.
#[derive(Debug, thiserror::Error)]
pub enum RunReportError {
    #[error("--vision-latency-from: cannot read {path} (a `haptics run --report DIR` directory holds summary.json)")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("--vision-latency-from: {path} does not parse as a run summary")]
    Parse { path: PathBuf, source: serde_json::Error },
    #[error("--vision-latency-from: {path} has no stages.\"{LIVE_STAGE}\" (a run without vision contact?)")]
    MissingStage { path: PathBuf },
    #[error("--vision-latency-from: stages.\"{LIVE_STAGE}\" of {path} counted no frames")]
    Empty { path: PathBuf },
    #[error("--vision-latency-from: stages.\"{LIVE_STAGE}\".p50_ns of {path} is {p50_ms} ms, outside 0 … 10000 ms")]
    OutOfRange { path: PathBuf, p50_ms: f64 },
}

#[derive(Deserialize)]
struct Summary {
    stages: BTreeMap<String, Stage>,
}

#[derive(Deserialize)]
struct Stage {
    count: u64,
    p50_ns: u64,
    p90_ns: u64,
    p99_ns: u64,
}

/// Reads [`LIVE_STAGE`] from `dir/summary.json` (or from `dir` itself when it is a file).
pub fn read_run_report(dir: &Path) -> Result<LiveLatency, RunReportError> {
    let path = if dir.is_dir() { dir.join("summary.json") } else { dir.to_path_buf() };
    let bytes = haptics_runtime::file_input::read_bounded(&path, haptics_runtime::file_input::MAX_TEXT_FILE_BYTES)
        .map_err(|source| RunReportError::Read { path: path.clone(), source })?;
    let summary: Summary =
        serde_json::from_slice(&bytes).map_err(|source| RunReportError::Parse { path: path.clone(), source })?;
    let Some(stage) = summary.stages.get(LIVE_STAGE) else {
        return Err(RunReportError::MissingStage { path });
    };
    if stage.count == 0 {
        return Err(RunReportError::Empty { path });
    }
    let ms = |ns: u64| ns as f64 * 1e-6;
    let p50_ms = ms(stage.p50_ns);
    if p50_ms > 10_000.0 {
        return Err(RunReportError::OutOfRange { path, p50_ms });
    }
    Ok(LiveLatency { path, frames: stage.count, p50_ms, p90_ms: ms(stage.p90_ns), p99_ms: ms(stage.p99_ns) })
}

/// The latency the causal replay applies to the frames.
#[derive(Debug, Clone, PartialEq)]
pub enum VisionLatency {
    /// `--vision-latency-ms`.
    Fixed { ms: f64 },
    /// `--vision-latency-from`: the live run's median for every frame.
    Live(LiveLatency),
    /// `--contact vision` without either: each rendered frame's measured render + inference time.
    PerFrame,
    /// Ground-truth contact without either: nothing is rendered, the assumed budget.
    Assumed { ms: f64 },
}

impl VisionLatency {
    /// The delay applied to every frame, or None when each frame carries its own.
    pub fn fixed_ms(&self) -> Option<f64> {
        match self {
            VisionLatency::Fixed { ms } | VisionLatency::Assumed { ms } => Some(*ms),
            VisionLatency::Live(l) => Some(l.p50_ms),
            VisionLatency::PerFrame => None,
        }
    }

    /// What eval.json's `vision_latency_source` says.
    pub fn source(&self) -> String {
        match self {
            VisionLatency::Fixed { .. } => "fixed (--vision-latency-ms)".to_owned(),
            VisionLatency::Live(l) => format!("live run: {LIVE_STAGE} p50 of {}", l.path.display()),
            VisionLatency::PerFrame => "measured per frame (render + inference)".to_owned(),
            VisionLatency::Assumed { .. } => "assumed (ground-truth contact: nothing rendered)".to_owned(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, text: &str) -> PathBuf {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join("summary.json"), text).unwrap();
        dir.to_path_buf()
    }

    fn scratch(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("haptics-eval-latency-{}-{name}", std::process::id()))
    }

    #[test]
    fn reads_the_live_capture_to_force_percentiles() {
        let dir = write(
            &scratch("ok"),
            r#"{"instance":"x","duration_s":10.0,"pids":{},"counters":{},
               "stages":{"e2e.capture_to_force":{"count":299,"p50_ns":22020100,"p90_ns":27361300,
               "p99_ns":41680900,"p999_ns":68419600,"max_ns":68419600}}}"#,
        );
        let l = read_run_report(&dir).unwrap();
        assert_eq!(l.frames, 299);
        assert!((l.p50_ms - 22.0201).abs() < 1e-9 && (l.p99_ms - 41.6809).abs() < 1e-9, "{l:?}");
        assert_eq!(VisionLatency::Live(l.clone()).fixed_ms(), Some(l.p50_ms));
        // The summary file itself is accepted too.
        assert_eq!(read_run_report(&dir.join("summary.json")).unwrap(), l);
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn a_report_without_the_stage_or_frames_is_an_error_naming_the_file() {
        let dir =
            write(&scratch("missing"), r#"{"stages":{"vision.total":{"count":3,"p50_ns":1,"p90_ns":1,"p99_ns":1}}}"#);
        let e = read_run_report(&dir).unwrap_err().to_string();
        assert!(e.contains("summary.json") && e.contains(LIVE_STAGE), "{e}");
        write(&dir, r#"{"stages":{"e2e.capture_to_force":{"count":0,"p50_ns":0,"p90_ns":0,"p99_ns":0}}}"#);
        assert!(matches!(read_run_report(&dir), Err(RunReportError::Empty { .. })));
        write(&dir, "not json");
        assert!(matches!(read_run_report(&dir), Err(RunReportError::Parse { .. })));
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(matches!(read_run_report(&dir), Err(RunReportError::Read { .. })));
    }
}
