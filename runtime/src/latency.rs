//! Per-stage latency histograms (docs/timing.md, "Latency accounting").
//!
//! Histograms are allocated up front, when a service is created; recording is a bounded array
//! increment that never allocates, so it is safe on the 1 kHz hot path. At exit each service
//! writes its histograms as one HdrHistogram interval log (V2, deflate-compressed, one tagged
//! histogram per stage — the format HdrHistogram's own tools read) and a JSON summary.
//!
//! Stage names are stable; see ARCHITECTURE.md for the list.

use hdrhistogram::Histogram;
use hdrhistogram::serialization::V2DeflateSerializer;
use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Highest value a stage histogram tracks: 60 s. Larger values saturate at it.
pub const HIGHEST_TRACKABLE_NS: u64 = 60_000_000_000;
/// Significant decimal digits of every stage histogram.
pub const SIGNIFICANT_DIGITS: u8 = 3;

/// Errors writing latency reports.
#[derive(Debug, thiserror::Error)]
pub enum ReportWriteError {
    #[error("cannot write latency report {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("cannot encode histogram `{stage}` for {path}: {message}")]
    Encode { path: PathBuf, stage: String, message: String },
}

/// Summary statistics of one stage, as written to JSON.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StageSummary {
    pub count: u64,
    pub p50_ns: u64,
    pub p90_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub max_ns: u64,
}

impl StageSummary {
    /// Percentiles of a histogram (all zero when empty).
    pub fn of(hist: &Histogram<u64>) -> Self {
        if hist.is_empty() {
            return Self { count: 0, p50_ns: 0, p90_ns: 0, p99_ns: 0, p999_ns: 0, max_ns: 0 };
        }
        Self {
            count: hist.len(),
            p50_ns: hist.value_at_quantile(0.5),
            p90_ns: hist.value_at_quantile(0.9),
            p99_ns: hist.value_at_quantile(0.99),
            p999_ns: hist.value_at_quantile(0.999),
            max_ns: hist.max(),
        }
    }
}

/// One service's report: stage summaries and counters.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ServiceReport {
    pub service: String,
    pub pid: u32,
    pub stages: BTreeMap<String, StageSummary>,
    pub counters: BTreeMap<String, u64>,
}

/// Handle of a stage inside a [`StageSet`] (an index, so recording does no lookup).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StageId(usize);

/// A service's latency histograms, one per stage, allocated up front.
pub struct StageSet {
    service: &'static str,
    names: Vec<&'static str>,
    hists: Vec<Histogram<u64>>,
    started_ns: u64,
}

impl StageSet {
    /// Creates an empty set for `service`; `started_ns` is the monotonic start of recording.
    pub fn new(service: &'static str, started_ns: u64) -> Self {
        Self { service, names: Vec::new(), hists: Vec::new(), started_ns }
    }

    /// Allocates the histogram of a stage (at set-up, never on the hot path).
    #[allow(clippy::expect_used, reason = "the bounds are constants that hdrhistogram accepts (tested)")]
    pub fn add(&mut self, name: &'static str) -> StageId {
        let hist = Histogram::new_with_bounds(1, HIGHEST_TRACKABLE_NS, SIGNIFICANT_DIGITS)
            .expect("constant histogram bounds are valid");
        self.names.push(name);
        self.hists.push(hist);
        StageId(self.hists.len() - 1)
    }

    /// Records one duration. Hot path: no allocation; out-of-range values saturate.
    #[inline]
    pub fn record(&mut self, stage: StageId, ns: u64) {
        self.hists[stage.0].saturating_record(ns.max(1));
    }

    /// Records `later_ns − earlier_ns`, or nothing when the clock order is wrong (an unset stamp).
    #[inline]
    pub fn record_between(&mut self, stage: StageId, earlier_ns: u64, later_ns: u64) {
        if earlier_ns != 0 && later_ns >= earlier_ns {
            self.record(stage, later_ns - earlier_ns);
        }
    }

    /// The histogram of a stage.
    pub fn histogram(&self, stage: StageId) -> &Histogram<u64> {
        &self.hists[stage.0]
    }

    /// Summaries of every stage, by name.
    pub fn summaries(&self) -> BTreeMap<String, StageSummary> {
        self.names.iter().zip(&self.hists).map(|(n, h)| ((*n).to_owned(), StageSummary::of(h))).collect()
    }

    /// Writes `<dir>/<service>.hlog` (HdrHistogram interval log) and `<dir>/<service>.json`.
    pub fn write_reports(
        &self,
        dir: &Path,
        now_ns: u64,
        counters: &[(&str, u64)],
    ) -> Result<ServiceReport, ReportWriteError> {
        let io_err = |path: &Path| {
            let path = path.to_owned();
            move |source| ReportWriteError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        let hlog_path = dir.join(format!("{}.hlog", self.service));
        let mut text = Vec::new();
        let mut serializer = V2DeflateSerializer::new();
        {
            let mut writer = IntervalLogWriterBuilder::new()
                .add_comment(&format!("haptics runtime: latency of service {} in ns", self.service))
                .with_start_time(std::time::SystemTime::now())
                .begin_log_with(&mut text, &mut serializer)
                .map_err(io_err(&hlog_path))?;
            let duration = Duration::from_nanos(now_ns.saturating_sub(self.started_ns));
            for (name, hist) in self.names.iter().zip(&self.hists) {
                let tag = Tag::new(name);
                writer.write_histogram(hist, Duration::ZERO, duration, tag).map_err(|e| ReportWriteError::Encode {
                    path: hlog_path.clone(),
                    stage: (*name).to_owned(),
                    message: format!("{e:?}"),
                })?;
            }
        }
        std::fs::write(&hlog_path, &text).map_err(io_err(&hlog_path))?;
        let report = ServiceReport {
            service: self.service.to_owned(),
            pid: std::process::id(),
            stages: self.summaries(),
            counters: counters.iter().map(|(k, v)| ((*k).to_owned(), *v)).collect(),
        };
        let json_path = dir.join(format!("{}.json", self.service));
        let json = serde_json::to_vec_pretty(&report)
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e))
            .map_err(io_err(&json_path))?;
        std::fs::write(&json_path, json).map_err(io_err(&json_path))?;
        Ok(report)
    }
}

/// Reads the histograms of an interval log written by [`StageSet::write_reports`], by tag.
pub fn read_hlog(bytes: &[u8]) -> Result<BTreeMap<String, Histogram<u64>>, String> {
    use hdrhistogram::serialization::Deserializer;
    use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};
    let mut out = BTreeMap::new();
    let mut deserializer = Deserializer::new();
    for entry in IntervalLogIterator::new(bytes) {
        match entry.map_err(|e| format!("interval log does not parse: {e:?}"))? {
            LogEntry::Interval(ilh) => {
                let decoded = base64_decode(ilh.encoded_histogram())?;
                let hist: Histogram<u64> = deserializer
                    .deserialize(&mut std::io::Cursor::new(decoded))
                    .map_err(|e| format!("histogram does not decode: {e:?}"))?;
                let tag = ilh.tag().map(|t| t.as_str().to_owned()).unwrap_or_default();
                out.insert(tag, hist);
            }
            LogEntry::StartTime(_) | LogEntry::BaseTime(_) => {}
        }
    }
    Ok(out)
}

/// Standard base64 (the interval log's histogram encoding), without a dependency for 20 lines.
fn base64_decode(text: &str) -> Result<Vec<u8>, String> {
    fn val(c: u8) -> Option<u32> {
        match c {
            b'A'..=b'Z' => Some((c - b'A') as u32),
            b'a'..=b'z' => Some((c - b'a' + 26) as u32),
            b'0'..=b'9' => Some((c - b'0' + 52) as u32),
            b'+' => Some(62),
            b'/' => Some(63),
            _ => None,
        }
    }
    let bytes: Vec<u8> = text.bytes().filter(|c| !c.is_ascii_whitespace()).collect();
    let mut out = Vec::with_capacity(bytes.len() * 3 / 4);
    for chunk in bytes.chunks(4) {
        let mut acc = 0u32;
        let mut n = 0;
        for &c in chunk {
            if c == b'=' {
                break;
            }
            acc = (acc << 6) | val(c).ok_or_else(|| format!("invalid base64 byte {c}"))?;
            n += 1;
        }
        acc <<= 6 * (4 - n);
        let produced = match n {
            4 => 3,
            3 => 2,
            2 => 1,
            _ => return Err("truncated base64".into()),
        };
        out.extend_from_slice(&acc.to_be_bytes()[1..1 + produced]);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reports_round_trip_through_the_interval_log() {
        let mut set = StageSet::new("unit", 0);
        let a = set.add("stage.a");
        let b = set.add("stage.b");
        for i in 1..=1000 {
            set.record(a, i * 1000);
        }
        set.record_between(b, 10, 5); // wrong order: ignored
        set.record_between(b, 0, 5); // unset stamp: ignored
        set.record_between(b, 5, 105);
        let dir = std::env::temp_dir().join(format!("haptics-latency-{}", std::process::id()));
        let report = set.write_reports(&dir, 1_000_000_000, &[("frames", 7)]).unwrap();
        assert_eq!(report.stages["stage.a"].count, 1000);
        assert_eq!(report.stages["stage.b"].count, 1);
        assert_eq!(report.counters["frames"], 7);
        let p50 = report.stages["stage.a"].p50_ns;
        assert!((499_000..=501_000).contains(&p50), "p50 {p50}");
        let logs = read_hlog(&std::fs::read(dir.join("unit.hlog")).unwrap()).unwrap();
        assert_eq!(logs["stage.a"].len(), 1000);
        assert_eq!(logs["stage.a"].max(), set.histogram(a).max());
        let json: ServiceReport = serde_json::from_slice(&std::fs::read(dir.join("unit.json")).unwrap()).unwrap();
        assert_eq!(json, report);
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn base64_decodes_padding() {
        assert_eq!(base64_decode("aGk=").unwrap(), b"hi");
        assert_eq!(base64_decode("aGV5").unwrap(), b"hey");
        assert!(base64_decode("a").is_err());
    }
}
