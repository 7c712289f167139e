//! Recorded demonstrations for replay: our own "kinematics CSV" (reader and writer) and the public
//! datasets' `labels_30hz.txt` layout (one row per left image of the extracted ROS bags, 104
//! columns: see [`parse_labels_30hz`]), both turned into a [`Recording`]
//! on the 1 kHz grid.
//!
//! Every bad input is an error naming the file, the 1-based line and the column; nothing panics,
//! and nothing allocates more than the bounds below allow: a line is at most [`MAX_LINE_BYTES`],
//! consecutive rows are at most [`MAX_ROW_GAP_S`] apart, and a recording spans at most
//! [`MAX_RECORDING_S`] (so at most [`MAX_RECORDING_SAMPLES`] samples of the 1 kHz grid).

use crate::config::{ReplayConfig, ReplayFormat};
use crate::contract::{KinematicState, PSM_JOINTS};
use crate::kinematics::psm::Psm;
use std::fs::File;
use std::io::{self, BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};

/// Column names of the kinematics CSV, in the order the writer emits them. The reader finds
/// columns by name, in any order; the last five ([`OPTIONAL_COLUMNS`]) may be absent.
pub const KINEMATICS_CSV_COLUMNS: [&str; 33] = [
    "time_s",
    "measured_js.position.0",
    "measured_js.position.1",
    "measured_js.position.2",
    "measured_js.position.3",
    "measured_js.position.4",
    "measured_js.position.5",
    "jaw.measured_js.position",
    "setpoint_js.position.0",
    "setpoint_js.position.1",
    "setpoint_js.position.2",
    "setpoint_js.position.3",
    "setpoint_js.position.4",
    "setpoint_js.position.5",
    "jaw.setpoint_js.position",
    "measured_js.effort.0",
    "measured_js.effort.1",
    "measured_js.effort.2",
    "measured_js.effort.3",
    "measured_js.effort.4",
    "measured_js.effort.5",
    "jaw.measured_js.effort",
    "measured_cp.position.x",
    "measured_cp.position.y",
    "measured_cp.position.z",
    "setpoint_cp.position.x",
    "setpoint_cp.position.y",
    "setpoint_cp.position.z",
    "sensor.force.x",
    "sensor.force.y",
    "sensor.force.z",
    "contact",
    "demo_id",
];

/// How many of [`KINEMATICS_CSV_COLUMNS`] are optional (they are the last ones).
pub const OPTIONAL_COLUMNS: usize = 5;

/// Spacing of the replay grid (s).
pub const SAMPLE_PERIOD_S: f64 = 0.001;

/// Cells per `labels_30hz.txt` row.
pub const LABELS_30HZ_COLUMNS: usize = 104;

/// Longest line read (bytes). A `labels_30hz.txt` row is ~2.5 KB, a kinematics CSV row ~0.7 KB:
/// anything far longer is not one of them, and is not read into memory whole.
pub const MAX_LINE_BYTES: usize = 64 * 1024;

/// Longest gap between consecutive rows (s). The public 30 Hz tables have 33 ms, ours 1 ms; a
/// longer pause is a time jump (a concatenation or a clock reset), which would otherwise be
/// resampled into seconds of invented motion — split such a file at the jump instead.
pub const MAX_ROW_GAP_S: f64 = 1.0;

/// Longest recording (s): one hour of 1 kHz samples is ~1 GB in memory.
pub const MAX_RECORDING_S: f64 = 3600.0;

/// Most samples a [`Recording`] holds: [`MAX_RECORDING_S`] on the 1 kHz grid, plus its last.
pub const MAX_RECORDING_SAMPLES: usize = 3_600_001;

/// ‖F_sensor‖ above this is contact (the paper's ground truth), for `labels_30hz` files.
pub const CONTACT_FORCE_THRESHOLD_N: f64 = crate::estimation::contact::SENSOR_CONTACT_THRESHOLD_N;

/// One 1 kHz sample of a recorded demonstration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordedSample {
    /// Time (s) on the recording's clock.
    pub time_s: f64,
    /// Measured joints, 6 + jaw.
    pub joint_pos: [f64; PSM_JOINTS],
    /// Setpoint joints, 6 + jaw.
    pub joint_pos_desired: [f64; PSM_JOINTS],
    /// Measured efforts, 6 + jaw.
    pub joint_effort: [f64; PSM_JOINTS],
    /// Recorded `measured_cp` position (m), for reference; replay recomputes it from joints.
    pub measured_pos_m: [f64; 3],
    /// Recorded `setpoint_cp` position (m).
    pub setpoint_pos_m: [f64; 3],
    /// Ground-truth force sensor (N), when recorded.
    pub sensor_force_n: Option<[f64; 3]>,
    /// Ground-truth contact, when recorded.
    pub contact: Option<bool>,
    /// Demonstration id, when recorded.
    pub demo_id: Option<u32>,
}

impl RecordedSample {
    /// Fills the kinematic fields of `out` via [`Psm::fill_state`], like every live source.
    pub fn fill_kinematic_state(&self, psm: &Psm, out: &mut KinematicState) {
        psm.fill_state(&self.joint_pos, &self.joint_pos_desired, &self.joint_effort, out);
        out.demo_id = self.demo_id.unwrap_or(u32::MAX);
    }
}

/// A recorded demonstration on the 1 kHz grid; never empty.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    samples: Vec<RecordedSample>,
}

impl Recording {
    /// Number of 1 kHz samples (at least 1).
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Always false: readers reject files without samples. Present for API symmetry.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Time from the first to the last sample (s).
    pub fn duration_s(&self) -> f64 {
        match (self.samples.first(), self.samples.last()) {
            (Some(first), Some(last)) => last.time_s - first.time_s,
            _ => 0.0,
        }
    }

    /// Sample `i`; past the end the last sample is held, as a replay at its end does.
    pub fn sample(&self, i: usize) -> RecordedSample {
        self.samples[i.min(self.samples.len().saturating_sub(1))]
    }

    /// The sample a replay plays at grid index `i`: looping when `repeat`, else `None` past the end.
    pub fn playback(&self, i: usize, repeat: bool) -> Option<RecordedSample> {
        let n = self.samples.len();
        match (n, repeat) {
            (0, _) => None,
            (_, true) => Some(self.samples[i % n]),
            (_, false) => self.samples.get(i).copied(),
        }
    }

    /// All samples in time order.
    pub fn samples(&self) -> &[RecordedSample] {
        &self.samples
    }
}

/// Why a recording could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The file could not be opened or read.
    #[error("{file}: {source}")]
    Io {
        /// The file.
        file: String,
        /// The OS error.
        source: io::Error,
    },
    /// The file holds no data rows.
    #[error("{file}: no samples")]
    Empty {
        /// The file.
        file: String,
    },
    /// A required column is not in the header.
    #[error("{file}: missing column `{column}`")]
    MissingColumn {
        /// The file.
        file: String,
        /// The column name.
        column: &'static str,
    },
    /// A column name appears twice in the header.
    #[error("{file}: column `{column}` appears twice in the header")]
    DuplicateColumn {
        /// The file.
        file: String,
        /// The column name.
        column: String,
    },
    /// A row has the wrong number of cells.
    #[error("{file}:{line}: expected {expected} cells, got {got}")]
    WrongCellCount {
        /// The file.
        file: String,
        /// 1-based line number.
        line: usize,
        /// Cells required.
        expected: usize,
        /// Cells found.
        got: usize,
    },
    /// A cell is not a number (or, for `contact`/`demo_id`, not 0/1 or an unsigned integer).
    #[error("{file}:{line}: column `{column}`: cannot parse `{text}`")]
    BadCell {
        /// The file.
        file: String,
        /// 1-based line number.
        line: usize,
        /// Column name (or index and meaning, for headerless files).
        column: String,
        /// The cell.
        text: String,
    },
    /// A cell is NaN or infinite.
    #[error("{file}:{line}: column `{column}`: value is not finite")]
    NonFinite {
        /// The file.
        file: String,
        /// 1-based line number.
        line: usize,
        /// Column name.
        column: String,
    },
    /// A line is not UTF-8 text.
    #[error("{file}:{line}: not UTF-8 text")]
    Encoding {
        /// The file.
        file: String,
        /// 1-based line number.
        line: usize,
    },
    /// A line is longer than [`MAX_LINE_BYTES`].
    #[error("{file}:{line}: line longer than {max_bytes} bytes")]
    LineTooLong {
        /// The file.
        file: String,
        /// 1-based line number.
        line: usize,
        /// The bound.
        max_bytes: usize,
    },
    /// Consecutive rows are further apart than [`MAX_ROW_GAP_S`].
    #[error(
        "{file}:{line}: column `{column}`: time jumps {gap_s} s after the previous row (at most {max_gap_s} s; split the recording at the jump)"
    )]
    TimeJump {
        /// The file.
        file: String,
        /// 1-based line number.
        line: usize,
        /// The time column's name.
        column: String,
        /// The gap.
        gap_s: f64,
        /// The bound.
        max_gap_s: f64,
    },
    /// The recording is longer than [`MAX_RECORDING_S`] (or has more than
    /// [`MAX_RECORDING_SAMPLES`] rows).
    #[error("{file}:{line}: the recording exceeds {max_s} s ({max_samples} samples at 1 kHz); split it")]
    TooLong {
        /// The file.
        file: String,
        /// 1-based line number of the first row past the bound.
        line: usize,
        /// The bound (s).
        max_s: f64,
        /// The bound (samples).
        max_samples: usize,
    },
    /// A value no arm produces (see [`check_plausible`]).
    #[error(
        "{file}: the sample at {time_s} s: column `{column}` = {} is outside the plausible {} … {}",
        super::short(*value), super::short(*lo), super::short(*hi)
    )]
    Implausible {
        /// The recording.
        file: String,
        /// The sample's time on the recording's clock (s).
        time_s: f64,
        /// The column (a [`KINEMATICS_CSV_COLUMNS`] name).
        column: &'static str,
        /// The value.
        value: f64,
        /// Lowest plausible value.
        lo: f64,
        /// Highest plausible value.
        hi: f64,
    },
    /// No recording is configured.
    #[error("{key} is required for a replay")]
    NotConfigured {
        /// The missing config key.
        key: &'static str,
    },
    /// Time does not strictly increase.
    #[error("{file}:{line}: column `{column}`: time {time_s} s is not after {previous_s} s")]
    TimeNotIncreasing {
        /// The file.
        file: String,
        /// 1-based line number.
        line: usize,
        /// The time column's name.
        column: String,
        /// The rejected time.
        time_s: f64,
        /// The previous row's time.
        previous_s: f64,
    },
}

/// Writes the kinematics CSV: the header of [`KINEMATICS_CSV_COLUMNS`], then one row per sample.
/// Absent optional values are written as empty cells. Numbers use Rust's shortest round-trip
/// formatting, so reading gives back the same `f64`s.
pub struct KinematicsCsvWriter<W: Write> {
    inner: W,
}

impl<W: Write> KinematicsCsvWriter<W> {
    /// Wraps `inner` and writes the header.
    pub fn new(mut inner: W) -> io::Result<Self> {
        writeln!(inner, "{}", KINEMATICS_CSV_COLUMNS.join(","))?;
        Ok(KinematicsCsvWriter { inner })
    }

    /// Appends one row.
    pub fn write(&mut self, s: &RecordedSample) -> io::Result<()> {
        let w = &mut self.inner;
        write!(w, "{}", s.time_s)?;
        for v in s.joint_pos.iter().chain(&s.joint_pos_desired).chain(&s.joint_effort) {
            write!(w, ",{v}")?;
        }
        for v in s.measured_pos_m.iter().chain(&s.setpoint_pos_m) {
            write!(w, ",{v}")?;
        }
        match s.sensor_force_n {
            Some(f) => write!(w, ",{},{},{}", f[0], f[1], f[2])?,
            None => write!(w, ",,,")?,
        }
        match s.contact {
            Some(c) => write!(w, ",{}", u8::from(c))?,
            None => write!(w, ",")?,
        }
        match s.demo_id {
            Some(d) => writeln!(w, ",{d}"),
            None => writeln!(w, ","),
        }
    }

    /// Flushes and returns the inner writer.
    pub fn finish(mut self) -> io::Result<W> {
        self.inner.flush()?;
        Ok(self.inner)
    }
}

/// Reads a kinematics CSV file.
pub fn read_kinematics_csv(path: &Path) -> Result<Recording, ReplayError> {
    let file = path.display().to_string();
    let reader = open(path, &file)?;
    parse_kinematics_csv(reader, &file)
}

/// Reads a kinematics CSV from any reader; `file` names it in errors.
pub fn parse_kinematics_csv(reader: impl BufRead, file: &str) -> Result<Recording, ReplayError> {
    let mut lines = numbered_lines(reader, file);
    let Some(header) = lines.next().transpose()? else {
        return Err(ReplayError::Empty { file: file.to_owned() });
    };
    let names: Vec<&str> = header.1.split(',').map(str::trim).collect();
    for (i, name) in names.iter().enumerate() {
        if names[..i].contains(name) {
            return Err(ReplayError::DuplicateColumn { file: file.to_owned(), column: (*name).to_owned() });
        }
    }
    // index[k] = position of KINEMATICS_CSV_COLUMNS[k] in this file's rows.
    let mut index = [None; KINEMATICS_CSV_COLUMNS.len()];
    for (k, column) in KINEMATICS_CSV_COLUMNS.iter().enumerate() {
        index[k] = names.iter().position(|n| n == column);
        let required = k < KINEMATICS_CSV_COLUMNS.len() - OPTIONAL_COLUMNS;
        if required && index[k].is_none() {
            return Err(ReplayError::MissingColumn { file: file.to_owned(), column });
        }
    }

    let mut samples = Vec::new();
    for entry in lines {
        let (line, text) = entry?;
        let cells: Vec<&str> = text.split(',').map(str::trim).collect();
        if cells.len() != names.len() {
            return Err(ReplayError::WrongCellCount {
                file: file.to_owned(),
                line,
                expected: names.len(),
                got: cells.len(),
            });
        }
        let cell = |k: usize| index[k].map(|i| cells[i]);
        let number = |k: usize| -> Result<f64, ReplayError> {
            parse_finite(cell(k).unwrap_or(""), file, line, || KINEMATICS_CSV_COLUMNS[k].to_owned())
        };
        // Empty optional cells mean "not recorded in this row".
        let optional = |k: usize| cell(k).filter(|c| !c.is_empty());

        let mut s = RecordedSample {
            time_s: number(0)?,
            joint_pos: [0.0; PSM_JOINTS],
            joint_pos_desired: [0.0; PSM_JOINTS],
            joint_effort: [0.0; PSM_JOINTS],
            measured_pos_m: [0.0; 3],
            setpoint_pos_m: [0.0; 3],
            sensor_force_n: None,
            contact: None,
            demo_id: None,
        };
        for j in 0..PSM_JOINTS {
            s.joint_pos[j] = number(1 + j)?;
            s.joint_pos_desired[j] = number(8 + j)?;
            s.joint_effort[j] = number(15 + j)?;
        }
        for a in 0..3 {
            s.measured_pos_m[a] = number(22 + a)?;
            s.setpoint_pos_m[a] = number(25 + a)?;
        }
        if (28..31).any(|k| optional(k).is_some()) {
            s.sensor_force_n = Some([number(28)?, number(29)?, number(30)?]);
        }
        if let Some(text) = optional(31) {
            s.contact = Some(match text {
                "0" => false,
                "1" => true,
                _ => {
                    return Err(bad_cell(file, line, KINEMATICS_CSV_COLUMNS[31].to_owned(), text));
                }
            });
        }
        if let Some(text) = optional(32) {
            let id =
                text.parse::<u32>().map_err(|_| bad_cell(file, line, KINEMATICS_CSV_COLUMNS[32].to_owned(), text))?;
            s.demo_id = Some(id);
        }
        let first = samples.first().map(|f: &RecordedSample| f.time_s);
        check_time(first, samples.last().map(|p| p.time_s), s.time_s, samples.len(), file, line, || {
            KINEMATICS_CSV_COLUMNS[0].to_owned()
        })?;
        samples.push(s);
    }
    if samples.is_empty() {
        return Err(ReplayError::Empty { file: file.to_owned() });
    }
    Ok(Recording { samples })
}

/// What each `labels_30hz.txt` column block holds, for error messages.
fn labels_column_name(index: usize) -> String {
    let meaning = match index {
        0 => "time",
        1..=3 => "sensor force",
        4..=6 => "sensor torque",
        7..=13 => "measured pose",
        14..=20 => "desired pose",
        21..=26 => "body twist",
        27..=33 => "joint position",
        34..=40 => "joint velocity",
        41..=47 => "joint effort",
        48..=54 => "desired joint position",
        55..=61 => "desired joint effort",
        62..=67 => "F_PSM wrench",
        _ => "spatial Jacobian",
    };
    format!("{index} ({meaning})")
}

/// One parsed 30 Hz row: the fields we replay.
#[derive(Debug, Clone, Copy)]
struct LabelsRow {
    time_s: f64,
    sensor_force_n: [f64; 3],
    measured_pos_m: [f64; 3],
    setpoint_pos_m: [f64; 3],
    joint_pos: [f64; PSM_JOINTS],
    joint_effort: [f64; PSM_JOINTS],
    joint_pos_desired: [f64; PSM_JOINTS],
}

/// Reads a `labels_30hz.txt` file and resamples it to 1 kHz (see [`parse_labels_30hz`]).
pub fn read_labels_30hz(path: &Path) -> Result<Recording, ReplayError> {
    let file = path.display().to_string();
    let reader = open(path, &file)?;
    parse_labels_30hz(reader, &file)
}

/// Parses the `labels_30hz.txt` layout (comma separated, no header, 104 cells per row, one row
/// per left camera image) and resamples it onto a 1 kHz grid.
///
/// Resampling: grid times are `t₀ + k · 1 ms` for every k with `t₀ + k · 1 ms ≤ t_last` (t₀, t_last
/// the first and last row times, computed by multiplication, not accumulation, so no drift).
/// Between consecutive rows every continuous quantity (joint positions, setpoints and efforts,
/// measured and desired tip positions, sensor force) is interpolated linearly in time; joint
/// angles are not wrapped, as the robot reports them unwrapped. Contact is the paper's ground
/// truth, ‖F_sensor‖ > 0.2 N, of the interpolated force. Only the cells we replay are parsed;
/// all 104 must be present. `demo_id` is left unset.
pub fn parse_labels_30hz(reader: impl BufRead, file: &str) -> Result<Recording, ReplayError> {
    let mut rows: Vec<LabelsRow> = Vec::new();
    for entry in numbered_lines(reader, file) {
        let (line, text) = entry?;
        let cells: Vec<&str> = text.split(',').map(str::trim).collect();
        if cells.len() != LABELS_30HZ_COLUMNS {
            return Err(ReplayError::WrongCellCount {
                file: file.to_owned(),
                line,
                expected: LABELS_30HZ_COLUMNS,
                got: cells.len(),
            });
        }
        let number = |i: usize| parse_finite(cells[i], file, line, || labels_column_name(i));
        let block = |start: usize, out: &mut [f64]| -> Result<(), ReplayError> {
            for (k, v) in out.iter_mut().enumerate() {
                *v = number(start + k)?;
            }
            Ok(())
        };
        let mut row = LabelsRow {
            time_s: number(0)?,
            sensor_force_n: [0.0; 3],
            measured_pos_m: [0.0; 3],
            setpoint_pos_m: [0.0; 3],
            joint_pos: [0.0; PSM_JOINTS],
            joint_effort: [0.0; PSM_JOINTS],
            joint_pos_desired: [0.0; PSM_JOINTS],
        };
        block(1, &mut row.sensor_force_n)?;
        block(7, &mut row.measured_pos_m)?;
        block(14, &mut row.setpoint_pos_m)?;
        block(27, &mut row.joint_pos)?;
        block(41, &mut row.joint_effort)?;
        block(48, &mut row.joint_pos_desired)?;
        // Rows are few (30 Hz); the bounds that matter are on the 1 kHz grid they span.
        check_time(rows.first().map(|r| r.time_s), rows.last().map(|r| r.time_s), row.time_s, 0, file, line, || {
            labels_column_name(0)
        })?;
        rows.push(row);
    }
    let (Some(first), Some(last)) = (rows.first(), rows.last()) else {
        return Err(ReplayError::Empty { file: file.to_owned() });
    };
    let (t0, span_s) = (first.time_s, last.time_s - first.time_s);
    // A tiny tolerance keeps the last row's own time on the grid despite rounding; check_time
    // bounded the span, so the count is bounded too (min: belt and braces for the allocation).
    let count = ((span_s / SAMPLE_PERIOD_S + 1e-6).floor() as usize + 1).min(MAX_RECORDING_SAMPLES);
    let mut samples = Vec::with_capacity(count);
    let mut segment = 0;
    for k in 0..count {
        let t = t0 + k as f64 * SAMPLE_PERIOD_S;
        while segment + 2 < rows.len() && rows[segment + 1].time_s <= t {
            segment += 1;
        }
        let a = &rows[segment];
        let b = rows.get(segment + 1).unwrap_or(a);
        let w = if b.time_s > a.time_s { ((t - a.time_s) / (b.time_s - a.time_s)).clamp(0.0, 1.0) } else { 0.0 };
        let force = lerp(&a.sensor_force_n, &b.sensor_force_n, w);
        let force_norm = force.iter().map(|f| f * f).sum::<f64>().sqrt();
        samples.push(RecordedSample {
            time_s: t,
            joint_pos: lerp(&a.joint_pos, &b.joint_pos, w),
            joint_pos_desired: lerp(&a.joint_pos_desired, &b.joint_pos_desired, w),
            joint_effort: lerp(&a.joint_effort, &b.joint_effort, w),
            measured_pos_m: lerp(&a.measured_pos_m, &b.measured_pos_m, w),
            setpoint_pos_m: lerp(&a.setpoint_pos_m, &b.setpoint_pos_m, w),
            sensor_force_n: Some(force),
            contact: Some(force_norm > CONTACT_FORCE_THRESHOLD_N),
            demo_id: None,
        });
    }
    Ok(Recording { samples })
}

fn lerp<const N: usize>(a: &[f64; N], b: &[f64; N], w: f64) -> [f64; N] {
    let mut out = [0.0; N];
    for (o, (x, y)) in out.iter_mut().zip(a.iter().zip(b)) {
        *o = x + (y - x) * w;
    }
    out
}

/// Reads a recording in `format`.
pub fn read_recording(path: &Path, format: ReplayFormat) -> Result<Recording, ReplayError> {
    match format {
        ReplayFormat::KinematicsCsv => read_kinematics_csv(path),
        ReplayFormat::Labels30hz => read_labels_30hz(path),
    }
}

/// The plausible range of a group's value at an index.
type PlausibleRange<'a> = &'a dyn Fn(usize) -> (f64, f64);

/// Every sample's values within what an arm produces, as the live UDP input requires: chain joints
/// (measured and setpoint) within `joint_range` ([`super::plausible_joint_range`] of the
/// configured arm), efforts within [`super::MAX_PLAUSIBLE_EFFORT`], tip positions and sensor
/// forces within [`super::MAX_PLAUSIBLE_POS_M`] and [`super::MAX_PLAUSIBLE_EFFORT`]. The first
/// value outside is the error.
pub fn check_plausible(recording: &Recording, joint_range: &[(f64, f64); 6], file: &str) -> Result<(), ReplayError> {
    use super::{MAX_PLAUSIBLE_EFFORT, MAX_PLAUSIBLE_POS_M, first_implausible};
    let effort = |_| (-MAX_PLAUSIBLE_EFFORT, MAX_PLAUSIBLE_EFFORT);
    let position = |_| (-MAX_PLAUSIBLE_POS_M, MAX_PLAUSIBLE_POS_M);
    for s in recording.samples() {
        // (first column of the group in KINEMATICS_CSV_COLUMNS, values, range)
        let groups: [(usize, &[f64], PlausibleRange); 6] = [
            (1, &s.joint_pos[..6], &|j| joint_range[j]),
            (8, &s.joint_pos_desired[..6], &|j| joint_range[j]),
            (15, &s.joint_effort, &effort),
            (22, &s.measured_pos_m, &position),
            (25, &s.setpoint_pos_m, &position),
            (28, s.sensor_force_n.as_ref().map_or(&[][..], |f| &f[..]), &effort),
        ];
        for (first, values, range) in groups {
            if let Some((i, value, (lo, hi))) = first_implausible(values, range) {
                let column = KINEMATICS_CSV_COLUMNS[first + i];
                return Err(ReplayError::Implausible {
                    file: file.to_owned(),
                    time_s: s.time_s,
                    column,
                    value,
                    lo,
                    hi,
                });
            }
        }
    }
    Ok(())
}

/// Reads the recording `[kinematics.replay]` names: what the kinematics replay plays and what
/// camera-ingest aligns a frame table to. Returns the file with it.
pub fn open_replay(replay: &ReplayConfig) -> Result<(PathBuf, Recording), ReplayError> {
    let file = replay.file.clone().ok_or(ReplayError::NotConfigured { key: "kinematics.replay.file" })?;
    let recording = read_recording(&file, replay.format)?;
    Ok((file, recording))
}

fn open(path: &Path, file: &str) -> Result<BufReader<File>, ReplayError> {
    File::open(path).map(BufReader::new).map_err(|source| ReplayError::Io { file: file.to_owned(), source })
}

/// Non-blank lines with their 1-based line numbers, each read with a bound
/// ([`MAX_LINE_BYTES`]) and checked to be UTF-8, a UTF-8 byte-order mark at the start of the
/// file dropped (spreadsheet exports write one); errors name the file and line.
pub fn numbered_lines<'a, R: BufRead + 'a>(
    reader: R,
    file: &'a str,
) -> impl Iterator<Item = Result<(usize, String), ReplayError>> + 'a {
    let mut reader = reader;
    let mut line = 0usize;
    let mut buf = Vec::new();
    let mut done = false;
    std::iter::from_fn(move || {
        while !done {
            line += 1;
            buf.clear();
            // One byte over the bound tells a too-long line from one exactly at it.
            let limit = (MAX_LINE_BYTES + 1) as u64;
            let n = match reader.by_ref().take(limit).read_until(b'\n', &mut buf) {
                Ok(n) => n,
                Err(source) => {
                    done = true;
                    return Some(Err(ReplayError::Io { file: file.to_owned(), source }));
                }
            };
            if n == 0 {
                done = true;
                return None;
            }
            if buf.last() == Some(&b'\n') {
                buf.pop();
            } else if buf.len() > MAX_LINE_BYTES {
                done = true;
                return Some(Err(ReplayError::LineTooLong { file: file.to_owned(), line, max_bytes: MAX_LINE_BYTES }));
            }
            let Ok(text) = std::str::from_utf8(&buf) else {
                done = true;
                return Some(Err(ReplayError::Encoding { file: file.to_owned(), line }));
            };
            let text = if line == 1 { text.trim_start_matches('\u{feff}') } else { text };
            if !text.trim().is_empty() {
                return Some(Ok((line, text.to_owned())));
            }
        }
        None
    })
}

fn bad_cell(file: &str, line: usize, column: String, text: &str) -> ReplayError {
    ReplayError::BadCell { file: file.to_owned(), line, column, text: text.to_owned() }
}

fn parse_finite(text: &str, file: &str, line: usize, column: impl Fn() -> String) -> Result<f64, ReplayError> {
    let v = text.parse::<f64>().map_err(|_| bad_cell(file, line, column(), text))?;
    if v.is_finite() { Ok(v) } else { Err(ReplayError::NonFinite { file: file.to_owned(), line, column: column() }) }
}

/// A row's time against the previous row's and the first row's: strictly increasing, no jump
/// past [`MAX_ROW_GAP_S`], within [`MAX_RECORDING_S`] of the start; `rows` counts the rows read
/// so far (0 when the caller does not bound rows).
fn check_time(
    first_s: Option<f64>,
    previous_s: Option<f64>,
    time_s: f64,
    rows: usize,
    file: &str,
    line: usize,
    column: impl Fn() -> String,
) -> Result<(), ReplayError> {
    if let Some(previous_s) = previous_s {
        if time_s <= previous_s {
            return Err(ReplayError::TimeNotIncreasing {
                file: file.to_owned(),
                line,
                column: column(),
                time_s,
                previous_s,
            });
        }
        if time_s - previous_s > MAX_ROW_GAP_S {
            return Err(ReplayError::TimeJump {
                file: file.to_owned(),
                line,
                column: column(),
                gap_s: time_s - previous_s,
                max_gap_s: MAX_ROW_GAP_S,
            });
        }
    }
    if first_s.is_some_and(|t0| time_s - t0 > MAX_RECORDING_S) || rows >= MAX_RECORDING_SAMPLES {
        return Err(ReplayError::TooLong {
            file: file.to_owned(),
            line,
            max_s: MAX_RECORDING_S,
            max_samples: MAX_RECORDING_SAMPLES,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(i: usize) -> RecordedSample {
        let x = i as f64;
        RecordedSample {
            time_s: 0.001 * x + 0.1,
            joint_pos: [0.1 * x, -0.2, 0.12 + 1e-5 * x, 0.3, 0.0, 1.0 / 3.0, 0.5],
            joint_pos_desired: [0.1 * x, -0.2, 0.121, 0.3, 0.0, 0.1, 0.4],
            joint_effort: [0.01, -0.02, 1.5, 0.0, 1e-9, -3.25e-3, 0.07],
            measured_pos_m: [0.01, 0.02, -0.1 - 1e-5 * x],
            setpoint_pos_m: [0.01, 0.02, -0.101],
            sensor_force_n: i.is_multiple_of(2).then_some([0.1, -0.3, 0.25 * x]),
            contact: (!i.is_multiple_of(3)).then_some(!i.is_multiple_of(2)),
            demo_id: Some(7),
        }
    }

    fn written(samples: &[RecordedSample]) -> String {
        let mut w = KinematicsCsvWriter::new(Vec::new()).expect("header");
        for s in samples {
            w.write(s).expect("row");
        }
        String::from_utf8(w.finish().expect("flush")).expect("utf8")
    }

    #[test]
    fn kinematics_csv_round_trips_exactly() {
        let samples: Vec<_> = (0..20).map(sample).collect();
        let text = written(&samples);
        let rec = parse_kinematics_csv(text.as_bytes(), "mem.csv").expect("parse");
        assert_eq!(rec.samples(), &samples[..]);
        assert_eq!(rec.len(), 20);
        assert!((rec.duration_s() - 0.019).abs() < 1e-12);
        assert_eq!(rec.sample(100), samples[19], "holds the last sample past the end");
    }

    #[test]
    fn kinematics_csv_columns_are_found_by_name_and_optional_ones_may_be_absent() {
        // Reverse the required columns, drop the optional ones.
        let required = &KINEMATICS_CSV_COLUMNS[..KINEMATICS_CSV_COLUMNS.len() - OPTIONAL_COLUMNS];
        let header: Vec<&str> = required.iter().rev().copied().collect();
        let row: Vec<String> = (0..required.len()).rev().map(|k| format!("{}", k as f64 + 0.5)).collect();
        let text = format!("{}\n{}\n", header.join(","), row.join(","));
        let rec = parse_kinematics_csv(text.as_bytes(), "rev.csv").expect("parse");
        let s = rec.sample(0);
        assert_eq!(s.time_s, 0.5);
        assert_eq!(s.joint_pos[0], 1.5);
        assert_eq!(s.joint_effort[6], 21.5);
        assert_eq!(s.setpoint_pos_m[2], 27.5);
        assert_eq!((s.sensor_force_n, s.contact, s.demo_id), (None, None, None));
    }

    #[test]
    fn values_no_arm_produces_are_refused_by_time_and_column() {
        use crate::kinematics::psm::{Arm, Psm, Tool};
        let range = crate::robot_io::plausible_joint_range(&Psm::new(Arm::Psm, Tool::LargeNeedleDriver).joint_limits());
        let good = parse_kinematics_csv(written(&[sample(0), sample(1)]).as_bytes(), "g.csv").expect("parse");
        check_plausible(&good, &range, "g.csv").expect("a recorded robot state");
        let mut five_metres = sample(1);
        five_metres.joint_pos[2] = 5.0;
        let mut huge_effort = sample(1);
        huge_effort.joint_effort[0] = 1e300;
        for (bad, column) in [(five_metres, "measured_js.position.2"), (huge_effort, "measured_js.effort.0")] {
            let rec = parse_kinematics_csv(written(&[sample(0), bad]).as_bytes(), "b.csv").expect("parse");
            match check_plausible(&rec, &range, "b.csv") {
                Err(ReplayError::Implausible { file, column: c, time_s, .. }) => {
                    assert_eq!((file.as_str(), c, time_s), ("b.csv", column, bad.time_s));
                }
                other => panic!("{column}: {other:?}"),
            }
        }
    }

    #[test]
    fn a_spreadsheet_export_with_a_byte_order_mark_and_crlf_lines_is_read() {
        let samples = [sample(0), sample(1), sample(2)];
        let text = format!("\u{feff}{}", written(&samples).replace('\n', "\r\n"));
        let rec = parse_kinematics_csv(text.as_bytes(), "excel.csv").expect("BOM + CRLF");
        assert_eq!(rec.samples(), &samples[..]);
    }

    #[test]
    fn kinematics_csv_errors_name_file_line_and_column() {
        let good = written(&[sample(0), sample(1), sample(2)]);
        let lines: Vec<&str> = good.lines().collect();

        let missing = good.replacen("jaw.measured_js.effort", "jaw_effort", 1);
        match parse_kinematics_csv(missing.as_bytes(), "a.csv") {
            Err(ReplayError::MissingColumn { file, column }) => {
                assert_eq!((file.as_str(), column), ("a.csv", "jaw.measured_js.effort"));
            }
            other => panic!("{other:?}"),
        }

        // Line 3 = the second data row; its 4th cell is measured_js.position.2.
        let mut cells: Vec<String> = lines[2].split(',').map(str::to_owned).collect();
        cells[3] = "0.1x".into();
        let bad = [lines[0], lines[1], &cells.join(","), lines[3]].join("\n");
        match parse_kinematics_csv(bad.as_bytes(), "b.csv") {
            Err(ReplayError::BadCell { file, line, column, text }) => {
                assert_eq!(
                    (file.as_str(), line, column.as_str(), text.as_str()),
                    ("b.csv", 3, "measured_js.position.2", "0.1x")
                );
            }
            other => panic!("{other:?}"),
        }
        cells[3] = "NaN".into();
        let nan = [lines[0], lines[1], &cells.join(","), lines[3]].join("\n");
        let err = parse_kinematics_csv(nan.as_bytes(), "c.csv").unwrap_err();
        assert!(
            matches!(&err, ReplayError::NonFinite { line: 3, column, .. } if column == "measured_js.position.2"),
            "{err:?}"
        );
        assert!(err.to_string().starts_with("c.csv:3:"), "{err}");

        let backwards = [lines[0], lines[2], lines[1]].join("\n");
        let err = parse_kinematics_csv(backwards.as_bytes(), "d.csv").unwrap_err();
        assert!(
            matches!(&err, ReplayError::TimeNotIncreasing { line: 3, column, .. } if column == "time_s"),
            "{err:?}"
        );

        let mut contact: Vec<String> = lines[1].split(',').map(str::to_owned).collect();
        contact[31] = "yes".into();
        let bad_contact = [lines[0], &contact.join(",")].join("\n");
        let err = parse_kinematics_csv(bad_contact.as_bytes(), "e.csv").unwrap_err();
        assert!(matches!(&err, ReplayError::BadCell { line: 2, column, .. } if column == "contact"), "{err:?}");

        let short = [lines[0], "0.1,0.2"].join("\n");
        let err = parse_kinematics_csv(short.as_bytes(), "f.csv").unwrap_err();
        assert!(matches!(err, ReplayError::WrongCellCount { line: 2, expected: 33, got: 2, .. }), "{err:?}");

        assert!(matches!(parse_kinematics_csv(lines[0].as_bytes(), "g.csv"), Err(ReplayError::Empty { .. })));
    }

    /// A 104-cell row: every cell `base + column/1000`, then the blocks we check set explicitly.
    fn labels_row(time_s: f64, q0: f64, force_z_n: f64) -> Vec<String> {
        let mut cells: Vec<f64> = (0..LABELS_30HZ_COLUMNS).map(|c| c as f64 / 1000.0).collect();
        cells[0] = time_s;
        cells[3] = force_z_n;
        cells[27] = q0;
        cells[41 + 2] = 2.0 * q0; // insertion effort
        cells[48] = q0 + 0.01;
        cells[9] = -q0; // measured z
        cells.iter().map(|v| v.to_string()).collect()
    }

    fn labels_file(rows: &[Vec<String>]) -> String {
        rows.iter().map(|r| r.join(",")).collect::<Vec<_>>().join("\n") + "\n"
    }

    #[test]
    fn labels_30hz_is_resampled_linearly_onto_a_1ms_grid() {
        let dt = 1.0 / 30.0;
        let t0 = 100.0;
        let rows = [labels_row(t0, 0.0, 0.0), labels_row(t0 + dt, 0.3, 0.6), labels_row(t0 + 2.0 * dt, 0.6, 0.0)];
        let rec = parse_labels_30hz(labels_file(&rows).as_bytes(), "labels_30hz.txt").expect("parse");
        // 2/30 s = 66.67 ms → samples at 0..=66 ms.
        assert_eq!(rec.len(), 67);
        for i in [0, 10, 33, 34, 50, 66] {
            let s = rec.sample(i);
            let t = i as f64 * 0.001;
            assert!((s.time_s - (t0 + t)).abs() < 1e-9);
            // q0 = 9·t (0.3 rad per 1/30 s) on both segments.
            assert!((s.joint_pos[0] - 9.0 * t).abs() < 1e-9, "sample {i}: {}", s.joint_pos[0]);
            assert!((s.joint_effort[2] - 18.0 * t).abs() < 1e-9);
            assert!((s.joint_pos_desired[0] - (9.0 * t + 0.01)).abs() < 1e-9);
            assert!((s.measured_pos_m[2] + 9.0 * t).abs() < 1e-9);
            // The tent-shaped force: 0.6 N peak at 1/30 s.
            let fz = 0.6 * (1.0 - ((t - dt) / dt).abs());
            let f = s.sensor_force_n.expect("labels carry the sensor");
            assert!((f[2] - fz).abs() < 1e-9, "sample {i}: {f:?} vs {fz}");
            let norm = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
            assert_eq!(s.contact, Some(norm > CONTACT_FORCE_THRESHOLD_N));
            // Untouched cells keep their constant value, e.g. joint position 1 = column 28.
            assert!((s.joint_pos[1] - 0.028).abs() < 1e-12);
        }
        assert_eq!(rec.sample(0).contact, Some(false));
        assert_eq!(rec.sample(33).contact, Some(true));
    }

    #[test]
    fn labels_30hz_errors_name_file_line_and_column() {
        let mut short = labels_row(1.0, 0.0, 0.0);
        short.truncate(100);
        let text = labels_file(&[labels_row(0.9, 0.0, 0.0), short]);
        let err = parse_labels_30hz(text.as_bytes(), "l.txt").unwrap_err();
        assert!(matches!(err, ReplayError::WrongCellCount { line: 2, expected: 104, got: 100, .. }), "{err:?}");

        let mut bad = labels_row(1.0, 0.0, 0.0);
        bad[41] = "abc".into();
        let err = parse_labels_30hz(labels_file(&[bad]).as_bytes(), "l.txt").unwrap_err();
        assert!(
            matches!(&err, ReplayError::BadCell { line: 1, column, .. } if column == "41 (joint effort)"),
            "{err:?}"
        );

        let mut nan = labels_row(1.0, 0.0, 0.0);
        nan[2] = "nan".into();
        let err = parse_labels_30hz(labels_file(&[nan]).as_bytes(), "l.txt").unwrap_err();
        assert!(
            matches!(&err, ReplayError::NonFinite { line: 1, column, .. } if column == "2 (sensor force)"),
            "{err:?}"
        );

        let text = labels_file(&[labels_row(1.0, 0.0, 0.0), labels_row(1.0, 0.0, 0.0)]);
        let err = parse_labels_30hz(text.as_bytes(), "l.txt").unwrap_err();
        assert!(matches!(err, ReplayError::TimeNotIncreasing { line: 2, .. }), "{err:?}");
    }

    #[test]
    fn a_time_jump_is_an_error_naming_the_line_not_a_huge_resample() {
        let dt = 1.0 / 30.0;
        // One row an hour (or 1e300 s) later: before, this was resampled into 3.6 M (or usize::MAX
        // + 1 = 0) samples — an abort on allocation, or an empty recording and a remainder by zero.
        for jump_s in [3600.0, 1e6, 1e300] {
            let rows =
                [labels_row(10.0, 0.0, 0.0), labels_row(10.0 + dt, 0.1, 0.0), labels_row(10.0 + dt + jump_s, 0.2, 0.0)];
            let err = parse_labels_30hz(labels_file(&rows).as_bytes(), "labels_30hz.txt").unwrap_err();
            assert!(
                matches!(&err, ReplayError::TimeJump { line: 3, column, max_gap_s, .. } if column == "0 (time)" && *max_gap_s == MAX_ROW_GAP_S),
                "{err:?}"
            );
            assert!(err.to_string().starts_with("labels_30hz.txt:3: column `0 (time)`: time jumps"), "{err}");
        }
        // Longer than MAX_RECORDING_S without any jump: named at the first row past the bound.
        let rows: Vec<Vec<String>> = (0..=3602).map(|k| labels_row(k as f64, 0.0, 0.0)).collect();
        let err = parse_labels_30hz(labels_file(&rows).as_bytes(), "long.txt").unwrap_err();
        assert!(matches!(err, ReplayError::TooLong { line: 3602, .. }), "{err:?}");
        // The same bound in our own CSV.
        let mut text = written(&[sample(0), sample(1)]);
        let mut late = sample(2);
        late.time_s += 5.0;
        text += written(&[late]).lines().nth(1).unwrap();
        let err = parse_kinematics_csv(text.as_bytes(), "k.csv").unwrap_err();
        assert!(matches!(&err, ReplayError::TimeJump { line: 4, column, .. } if column == "time_s"), "{err:?}");
    }

    #[test]
    fn overlong_and_non_utf8_lines_are_errors_naming_the_line() {
        let good = labels_file(&[labels_row(1.0, 0.0, 0.0)]);
        let long = format!("{good}{}\n", "1".repeat(MAX_LINE_BYTES + 10));
        let err = parse_labels_30hz(long.as_bytes(), "l.txt").unwrap_err();
        assert!(matches!(err, ReplayError::LineTooLong { line: 2, .. }), "{err:?}");
        let mut bytes = written(&[sample(0)]).into_bytes();
        bytes.extend_from_slice(b"\xff\xfe,1\n");
        let err = parse_kinematics_csv(&bytes[..], "k.csv").unwrap_err();
        assert!(matches!(err, ReplayError::Encoding { line: 3, .. }), "{err:?}");
        assert_eq!(err.to_string(), "k.csv:3: not UTF-8 text");
        // Exactly at the bound is fine as far as length goes (and then a bad cell).
        let at = format!("{}\n", "1".repeat(MAX_LINE_BYTES));
        assert!(matches!(parse_labels_30hz(at.as_bytes(), "a.txt"), Err(ReplayError::WrongCellCount { line: 1, .. })));
    }

    #[test]
    fn playback_loops_or_ends() {
        let rec = parse_kinematics_csv(written(&[sample(0), sample(1), sample(2)]).as_bytes(), "p.csv").unwrap();
        assert_eq!(rec.playback(4, true), Some(sample(1)));
        assert_eq!(rec.playback(2, false), Some(sample(2)));
        assert_eq!(rec.playback(3, false), None);
        assert_eq!(rec.playback(usize::MAX, true), Some(rec.sample(usize::MAX % 3)));
    }

    #[test]
    fn files_are_read_from_disk_and_replayed_through_fill_state() {
        use crate::contract::kinematic_flags;
        use crate::kinematics::psm::{Arm, Tool};
        let dir = std::env::temp_dir().join(format!("haptics-replay-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("demo.csv");
        std::fs::write(&path, written(&[sample(0), sample(1)])).expect("write");
        let rec = read_kinematics_csv(&path).expect("read");
        let config = ReplayConfig { file: Some(path.clone()), ..ReplayConfig::default() };
        assert_eq!(open_replay(&config).expect("open_replay").1, rec);
        let none = open_replay(&ReplayConfig::default()).unwrap_err();
        assert_eq!(none.to_string(), "kinematics.replay.file is required for a replay");
        let missing = read_kinematics_csv(&dir.join("absent.csv")).unwrap_err();
        assert!(matches!(&missing, ReplayError::Io { file, .. } if file.ends_with("absent.csv")));
        std::fs::remove_dir_all(&dir).ok();

        let psm = Psm::new(Arm::Psm, Tool::LargeNeedleDriver);
        let mut out = KinematicState::default();
        rec.sample(1).fill_kinematic_state(&psm, &mut out);
        assert!(out.has(kinematic_flags::MEASURED_VALID | kinematic_flags::EFFORT_VALID));
        assert_eq!(out.demo_id, 7);
        let q = rec.sample(1).joint_pos;
        let tip = psm.forward(&[q[0], q[1], q[2], q[3], q[4], q[5]]);
        assert_eq!(out.tip_pos_m, <[f64; 3]>::from(tip.translation.vector));
    }
}
