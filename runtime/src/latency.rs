//! Per-stage latency histograms (docs/timing.md, "Latency accounting").
//!
//! Histograms are allocated up front, when a service is created; recording is a bounded array
//! increment that never allocates, so it is safe on the 1 kHz hot path. Each stage keeps two
//! histograms: the whole run (summary.json's percentiles) and the current 1 s interval. Once per
//! second [`StageSet::rotate`] swaps each interval histogram for a spare one (no allocation, a
//! `try_send` of the full one) and a writer thread encodes it and hands it back reset, so the
//! encoding (deflate, base64) never runs on the service's loop. At exit each service writes
//! `<service>.hlog`, an HdrHistogram interval log with the reference writer's header (format
//! version 1.3, StartTime = the run's start, the column legend) and one tagged interval per stage
//! per second — a time series HdrHistogram's own tools (HistogramLogAnalyzer, HistogramLogProcessor,
//! hdr-plot) draw — and `<service>.json`, the whole-run summary. With
//! [`StageSet::stream_live`] the writer thread also appends each interval as it finishes to
//! `<service>.live.hlog` (same format), which the live view reads while the run goes on.
//!
//! Stage names are stable; see ARCHITECTURE.md for the list.

use crate::clock::{self, WallClockAnchor};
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
/// Length of one interval of the `.hlog` time series.
pub const INTERVAL_NS: u64 = 1_000_000_000;
/// Spare interval histograms per stage (in flight to the writer thread or waiting for a rotation).
const SPARES_PER_STAGE: usize = 2;
/// The most stages a set may have (sizes the writer channels, which are allocated up front).
pub const MAX_STAGES: usize = 32;
/// The reference writer's column legend (HdrHistogram's `HistogramLogWriter.outputLegend`).
pub const HLOG_LEGEND: &str =
    "\"StartTimestamp\",\"Interval_Length\",\"Interval_Max\",\"Interval_Compressed_Histogram\"";
/// The format version line of the reference writer.
pub const HLOG_VERSION_LINE: &str = "#[Histogram log format version 1.3]";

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

/// A finished interval of one stage, on its way to the writer thread.
struct Finished {
    tag: &'static str,
    /// Seconds since the log's StartTime.
    start: Duration,
    length: Duration,
    hist: Histogram<u64>,
}

/// Where the writer thread also appends each encoded interval as it finishes (a live viewer
/// tails it): the file and the header written first. Set once, after the run's epoch is known.
type LiveLog = std::sync::Arc<std::sync::OnceLock<(PathBuf, String)>>;

/// The live interval log of `service` in `dir`: the same lines as `<service>.hlog`, appended once
/// a second while the service runs (`<service>.json` and `.hlog` are written only at exit).
pub fn live_hlog_path(dir: &Path, service: &str) -> PathBuf {
    dir.join(format!("{service}.live.hlog"))
}

/// Appends `bytes` to the live log (creating it with its header); an error ends live logging
/// (the final `.hlog` does not depend on it).
fn append_live(file: &mut Option<std::fs::File>, live: &LiveLog, bytes: &[u8]) -> bool {
    use std::io::Write;
    let Some((path, header)) = live.get() else { return true };
    if file.is_none() {
        match std::fs::File::create(path) {
            Ok(mut f) => {
                if f.write_all(header.as_bytes()).is_err() {
                    return false;
                }
                *file = Some(f);
            }
            Err(_) => return false,
        }
    }
    file.as_mut().is_some_and(|f| f.write_all(bytes).is_ok())
}

/// What the writer thread returns at the end: the encoded interval lines, or the first error.
type WriterResult = Result<Vec<u8>, String>;

/// The writer thread: encodes finished intervals into interval-log lines, returns their
/// histograms reset.
struct IntervalWriter {
    finished: crossbeam_channel::Sender<Finished>,
    spares: crossbeam_channel::Receiver<Histogram<u64>>,
    /// The spare side, kept to seed spares when a stage is added.
    spare_tx: crossbeam_channel::Sender<Histogram<u64>>,
    live: LiveLog,
    handle: std::thread::JoinHandle<WriterResult>,
}

#[allow(clippy::expect_used, reason = "the bounds are constants that hdrhistogram accepts (tested)")]
fn new_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, HIGHEST_TRACKABLE_NS, SIGNIFICANT_DIGITS)
        .expect("constant histogram bounds are valid")
}

/// Appends one tagged interval line to `out`.
fn encode_interval(
    out: &mut Vec<u8>,
    serializer: &mut V2DeflateSerializer,
    tag: &str,
    start: Duration,
    length: Duration,
    hist: &Histogram<u64>,
) -> Result<(), String> {
    let mut writer = IntervalLogWriterBuilder::new().begin_log_with(out, serializer).map_err(|e| e.to_string())?;
    writer.write_histogram(hist, start, length, Tag::new(tag)).map_err(|e| format!("stage `{tag}`: {e:?}"))
}

impl IntervalWriter {
    fn start() -> Option<Self> {
        let (finished, finished_rx) = crossbeam_channel::bounded::<Finished>(MAX_STAGES * SPARES_PER_STAGE);
        let (spare_tx, spares) = crossbeam_channel::bounded::<Histogram<u64>>(MAX_STAGES * SPARES_PER_STAGE);
        let back = spare_tx.clone();
        let live = LiveLog::default();
        let live_in_thread = live.clone();
        let handle = std::thread::Builder::new()
            .name("hlog-writer".into())
            .spawn(move || {
                let mut text = Vec::with_capacity(64 * 1024);
                let mut serializer = V2DeflateSerializer::new();
                let mut error = None;
                let (mut live_file, mut live_ok) = (None, true);
                for mut f in finished_rx {
                    let before = text.len();
                    if error.is_none()
                        && let Err(e) = encode_interval(&mut text, &mut serializer, f.tag, f.start, f.length, &f.hist)
                    {
                        error = Some(e);
                    }
                    if live_ok && text.len() > before {
                        live_ok = append_live(&mut live_file, &live_in_thread, &text[before..]);
                    }
                    f.hist.reset();
                    let _ = back.try_send(f.hist);
                }
                error.map_or(Ok(text), Err)
            })
            .ok()?;
        Some(Self { finished, spares, spare_tx, live, handle })
    }
}

/// A service's latency histograms, one per stage, allocated up front.
pub struct StageSet {
    service: &'static str,
    names: Vec<&'static str>,
    /// Whole-run histograms.
    hists: Vec<Histogram<u64>>,
    /// Current-interval histograms.
    interval: Vec<Histogram<u64>>,
    /// Monotonic start of each stage's current interval.
    interval_start_ns: Vec<u64>,
    started_ns: u64,
    anchor: WallClockAnchor,
    /// Monotonic time of the next rotation.
    next_rotation_ns: u64,
    /// None when the thread could not be started: intervals then merge into one at exit.
    writer: Option<IntervalWriter>,
}

impl StageSet {
    /// Creates an empty set for `service`; `started_ns` is the monotonic start of recording
    /// (moved to the run's epoch by [`Self::begin`]).
    pub fn new(service: &'static str, started_ns: u64) -> Self {
        Self {
            service,
            names: Vec::new(),
            hists: Vec::new(),
            interval: Vec::new(),
            interval_start_ns: Vec::new(),
            started_ns,
            anchor: WallClockAnchor::of(started_ns),
            next_rotation_ns: started_ns + INTERVAL_NS,
            writer: IntervalWriter::start(),
        }
    }

    /// Starts the time series at the run's epoch (monotonic): the log's StartTime, and the start
    /// of its first interval.
    pub fn begin(&mut self, epoch_ns: u64) {
        self.started_ns = epoch_ns;
        self.anchor = WallClockAnchor::of(epoch_ns);
        self.interval_start_ns.iter_mut().for_each(|s| *s = epoch_ns);
        self.next_rotation_ns = epoch_ns + INTERVAL_NS;
    }

    /// Also appends every finished interval to [`live_hlog_path`] in `dir` while the service
    /// runs (for a live viewer). Call after [`Self::begin`]; the writer thread does the I/O.
    pub fn stream_live(&mut self, dir: &Path) {
        if let Some(w) = &self.writer {
            let _ = w.live.set((live_hlog_path(dir, self.service), self.hlog_header()));
        }
    }

    /// The wall-clock anchor of the log's StartTime.
    pub fn anchor(&self) -> WallClockAnchor {
        self.anchor
    }

    /// Allocates the histograms of a stage (at set-up, never on the hot path). A set holds at
    /// most [`MAX_STAGES`]; more still record but share the writer's spares.
    pub fn add(&mut self, name: &'static str) -> StageId {
        self.names.push(name);
        self.hists.push(new_histogram());
        self.interval.push(new_histogram());
        self.interval_start_ns.push(self.started_ns);
        if let Some(w) = &self.writer {
            for _ in 0..SPARES_PER_STAGE {
                let _ = w.spare_tx.try_send(new_histogram());
            }
        }
        StageId(self.hists.len() - 1)
    }

    /// Records one duration. Hot path: no allocation; out-of-range values saturate.
    #[inline]
    pub fn record(&mut self, stage: StageId, ns: u64) {
        let ns = ns.max(1);
        self.hists[stage.0].saturating_record(ns);
        self.interval[stage.0].saturating_record(ns);
    }

    /// Records `later_ns − earlier_ns`, or nothing when the clock order is wrong (an unset stamp).
    #[inline]
    pub fn record_between(&mut self, stage: StageId, earlier_ns: u64, later_ns: u64) {
        if earlier_ns != 0 && later_ns >= earlier_ns {
            self.record(stage, later_ns - earlier_ns);
        }
    }

    /// Ends the current interval of every stage when a second (or more) has passed since it
    /// began: call it from every loop, once per iteration. Cheap when no interval is due (one
    /// comparison); when one is, each stage's histogram is swapped for a spare and sent to the
    /// writer thread — no allocation, no encoding here. An interval whose spare is not back yet
    /// simply goes on into the next second (it is then longer than 1 s in the log).
    #[inline]
    pub fn rotate(&mut self, now_ns: u64) {
        if now_ns < self.next_rotation_ns {
            return;
        }
        self.rotate_due(now_ns);
    }

    fn rotate_due(&mut self, now_ns: u64) {
        // The boundary: the last whole second after the start that `now_ns` passed.
        let boundary = self.started_ns + (now_ns.saturating_sub(self.started_ns) / INTERVAL_NS) * INTERVAL_NS;
        self.next_rotation_ns = boundary + INTERVAL_NS;
        let Some(w) = &self.writer else { return };
        for i in 0..self.interval.len() {
            let begin = self.interval_start_ns[i];
            if boundary <= begin {
                continue;
            }
            let Ok(spare) = w.spares.try_recv() else { continue };
            let hist = std::mem::replace(&mut self.interval[i], spare);
            let finished = Finished {
                tag: self.names[i],
                start: Duration::from_nanos(begin.saturating_sub(self.started_ns)),
                length: Duration::from_nanos(boundary - begin),
                hist,
            };
            match w.finished.try_send(finished) {
                Ok(()) => self.interval_start_ns[i] = boundary,
                Err(e) => {
                    // Not expected (the channels hold every histogram); keep the data.
                    let back = std::mem::replace(&mut self.interval[i], e.into_inner().hist);
                    let _ = w.spare_tx.try_send(back);
                }
            }
        }
    }

    /// The histogram of a stage (the whole run).
    pub fn histogram(&self, stage: StageId) -> &Histogram<u64> {
        &self.hists[stage.0]
    }

    /// Summaries of every stage, by name (the whole run).
    pub fn summaries(&self) -> BTreeMap<String, StageSummary> {
        self.names.iter().zip(&self.hists).map(|(n, h)| ((*n).to_owned(), StageSummary::of(h))).collect()
    }

    /// The `.hlog` header: a comment, the format version, StartTime (the run's start, with its
    /// date), BaseTime (= StartTime: interval timestamps are seconds since it) and the legend.
    pub fn hlog_header(&self) -> String {
        let start_s = self.anchor.realtime_unix_ns as f64 / 1e9;
        format!(
            "#[haptics runtime: latency of service {} in ns (Interval_Max too), one interval per stage per second, Tag = stage]\n\
             {HLOG_VERSION_LINE}\n\
             #[StartTime: {start_s:.3} (seconds since epoch), {}]\n\
             #[BaseTime: {start_s:.3} (seconds since epoch)]\n\
             {HLOG_LEGEND}\n",
            self.service,
            clock::utc_date_string(self.anchor.realtime_unix_ns)
        )
    }

    /// Writes `<dir>/<service>.hlog` (HdrHistogram interval log, the intervals so far plus the
    /// last, partial one) and `<dir>/<service>.json`. Call once, at exit.
    pub fn write_reports(
        &mut self,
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
        let encode_err =
            |message: String| ReportWriteError::Encode { path: hlog_path.clone(), stage: "interval".into(), message };
        let mut text = self.hlog_header().into_bytes();
        if let Some(w) = self.writer.take() {
            drop(w.finished);
            let lines = w.handle.join().map_err(|_| encode_err("the hlog writer thread panicked".into()))?;
            text.extend_from_slice(&lines.map_err(encode_err)?);
        }
        // The last, partial interval of every stage (the whole run's, had the writer failed to start).
        let mut serializer = V2DeflateSerializer::new();
        for i in 0..self.names.len() {
            let begin = self.interval_start_ns[i];
            let start = Duration::from_nanos(begin.saturating_sub(self.started_ns));
            let length = Duration::from_nanos(now_ns.saturating_sub(begin));
            encode_interval(&mut text, &mut serializer, self.names[i], start, length, &self.interval[i])
                .map_err(encode_err)?;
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

/// One interval of an interval log.
#[derive(Debug, Clone)]
pub struct HlogInterval {
    pub tag: String,
    /// Seconds since the log's BaseTime (here: its StartTime).
    pub start: Duration,
    pub length: Duration,
    pub hist: Histogram<u64>,
}

/// An interval log's StartTime (seconds since the UNIX epoch) and intervals, in file order.
#[derive(Debug, Clone, Default)]
pub struct HlogContents {
    pub start_time_s: Option<f64>,
    pub base_time_s: Option<f64>,
    pub intervals: Vec<HlogInterval>,
}

/// Parses an interval log written by [`StageSet::write_reports`] (or any V2 interval log).
pub fn read_hlog_intervals(bytes: &[u8]) -> Result<HlogContents, String> {
    use hdrhistogram::serialization::Deserializer;
    use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};
    let mut out = HlogContents::default();
    let mut deserializer = Deserializer::new();
    for entry in IntervalLogIterator::new(bytes) {
        match entry.map_err(|e| format!("interval log does not parse: {e:?}"))? {
            LogEntry::Interval(ilh) => {
                let decoded = base64_decode(ilh.encoded_histogram())?;
                let hist: Histogram<u64> = deserializer
                    .deserialize(&mut std::io::Cursor::new(decoded))
                    .map_err(|e| format!("histogram does not decode: {e:?}"))?;
                let tag = ilh.tag().map(|t| t.as_str().to_owned()).unwrap_or_default();
                out.intervals.push(HlogInterval { tag, start: ilh.start_timestamp(), length: ilh.duration(), hist });
            }
            LogEntry::StartTime(t) => out.start_time_s = Some(t.as_secs_f64()),
            LogEntry::BaseTime(t) => out.base_time_s = Some(t.as_secs_f64()),
        }
    }
    Ok(out)
}

/// Reads the histograms of an interval log, every tag's intervals merged (the whole run).
pub fn read_hlog(bytes: &[u8]) -> Result<BTreeMap<String, Histogram<u64>>, String> {
    let mut out: BTreeMap<String, Histogram<u64>> = BTreeMap::new();
    for interval in read_hlog_intervals(bytes)?.intervals {
        match out.get_mut(&interval.tag) {
            Some(merged) => merged.add(&interval.hist).map_err(|e| format!("tag `{}`: {e:?}", interval.tag))?,
            None => {
                out.insert(interval.tag, interval.hist);
            }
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
        set.begin(0);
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
        assert_eq!(logs["stage.b"].len(), 1);
        assert_eq!(logs["stage.a"].len(), 1000);
        assert_eq!(logs["stage.a"].max(), set.histogram(a).max());
        let json: ServiceReport = serde_json::from_slice(&std::fs::read(dir.join("unit.json")).unwrap()).unwrap();
        assert_eq!(json, report);
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn the_live_log_holds_each_finished_interval_while_the_service_runs() {
        let t0 = clock::now_ns();
        let dir = std::env::temp_dir().join(format!("haptics-latency-live-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut set = StageSet::new("unit-live", t0);
        set.begin(t0);
        let a = set.add("stage.a");
        set.stream_live(&dir);
        for ms in 0..2500u64 {
            set.record(a, 7000);
            set.rotate(t0 + ms * 1_000_000);
            if ms % 100 == 0 {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        // Two whole seconds finished: both reach the live log before the run ends.
        let path = live_hlog_path(&dir, "unit-live");
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        let log = loop {
            let log = std::fs::read(&path).ok().and_then(|b| read_hlog_intervals(&b).ok()).unwrap_or_default();
            if log.intervals.len() == 2 || std::time::Instant::now() > deadline {
                break log;
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        assert_eq!(log.intervals.len(), 2, "live log of {}", path.display());
        assert!(log.start_time_s.is_some(), "the live log starts with the header");
        // Samples of ms 0..=2000: each is recorded before the rotation of its own ms.
        assert_eq!(log.intervals.iter().map(|i| i.hist.len()).sum::<u64>(), 2001);
        assert_eq!(log.intervals[1].start, Duration::from_secs(1));
        set.write_reports(&dir, t0 + 2_500_000_000, &[]).unwrap();
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn intervals_rotate_once_per_second_and_merge_to_the_whole_run() {
        let t0 = clock::now_ns();
        let mut set = StageSet::new("unit-rotate", t0);
        set.begin(t0);
        let a = set.add("stage.a");
        let b = set.add("stage.b");
        // 3.5 s of simulated time, one sample per simulated ms, rotation called every ms.
        for ms in 0..3500u64 {
            let now = t0 + ms * 1_000_000;
            set.record(a, 1000 + ms);
            if ms % 2 == 0 {
                set.record(b, 5000);
            }
            set.rotate(now);
            if ms % 100 == 0 {
                // Give the writer thread time to hand spares back (it does in µs in practice).
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        let dir = std::env::temp_dir().join(format!("haptics-latency-rotate-{}", std::process::id()));
        set.write_reports(&dir, t0 + 3_500_000_000, &[]).unwrap();
        let bytes = std::fs::read(dir.join("unit-rotate.hlog")).unwrap();
        let text = String::from_utf8(bytes.clone()).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[1], HLOG_VERSION_LINE);
        assert!(lines[2].starts_with("#[StartTime: ") && lines[2].contains("(seconds since epoch), "), "{}", lines[2]);
        assert!(lines[3].starts_with("#[BaseTime: "), "{}", lines[3]);
        assert_eq!(lines[4], HLOG_LEGEND);
        let log = read_hlog_intervals(&bytes).unwrap();
        let start = log.start_time_s.unwrap();
        assert!((start - set.anchor().realtime_unix_ns as f64 / 1e9).abs() < 0.01);
        for tag in ["stage.a", "stage.b"] {
            let mine: Vec<&HlogInterval> = log.intervals.iter().filter(|i| i.tag == tag).collect();
            assert_eq!(mine.len(), 4, "{tag}: 3 whole seconds and the last half");
            for (k, i) in mine.iter().enumerate() {
                assert_eq!(i.start, Duration::from_secs(k as u64), "{tag} interval {k}");
            }
            assert_eq!(mine[3].length, Duration::from_millis(500));
        }
        let a_counts: Vec<u64> = log.intervals.iter().filter(|i| i.tag == "stage.a").map(|i| i.hist.len()).collect();
        // Rotation at `now` = k s closes the interval before the sample of ms k·1000 is recorded
        // in the next loop iteration, so each second holds its own samples (the first one more).
        assert_eq!(a_counts.iter().sum::<u64>(), 3500, "{a_counts:?}");
        let merged = read_hlog(&bytes).unwrap();
        assert_eq!(merged["stage.a"].len(), 3500);
        assert_eq!(merged["stage.b"].len(), 1750);
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn intervals_keep_every_sample_when_spares_come_back_late() {
        // Spares are preallocated; a due rotation is a swap and a try_send (force-synthesis's
        // counting allocator proves it allocation-free in the running loop). Rotating faster than
        // the writer hands spares back only lengthens intervals; no sample is lost.
        let mut set = StageSet::new("unit-spares", 0);
        set.begin(0);
        let a = set.add("stage.a");
        for s in 1..=10u64 {
            set.record(a, 10);
            set.rotate(s * INTERVAL_NS);
        }
        let dir = std::env::temp_dir().join(format!("haptics-latency-spares-{}", std::process::id()));
        set.write_reports(&dir, 10 * INTERVAL_NS + 1, &[]).unwrap();
        let merged = read_hlog(&std::fs::read(dir.join("unit-spares.hlog")).unwrap()).unwrap();
        assert_eq!(merged["stage.a"].len(), 10, "no sample lost whether or not spares were back");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn base64_decodes_padding() {
        assert_eq!(base64_decode("aGk=").unwrap(), b"hi");
        assert_eq!(base64_decode("aGV5").unwrap(), b"hey");
        assert!(base64_decode("a").is_err());
    }
}
