//! Fuzz targets that stay: proptest drives the three input parsers (sawSocketStreamer datagrams,
//! our kinematics CSV, `labels_30hz.txt`) with arbitrary bytes and with structured mutations of
//! good inputs (the upstream-shaped fixtures, files our writer wrote). Properties: nothing
//! panics; an error names the file and line (recordings) or the topic/field (datagrams); a
//! rejected datagram leaves the state as it was. Case counts are bounded so this runs in seconds.

use super::crtk_udp::tests::{FIXTURES, datagrams};
use super::crtk_udp::{DatagramError, StreamerState};
use super::replay::{self, KinematicsCsvWriter, LABELS_30HZ_COLUMNS, RecordedSample, ReplayError};
use super::upsample::StaleRule;
use proptest::prelude::*;
use proptest::sample::Index;

/// Cases per property: a few hundred runs in well under a second each.
const CASES: u32 = 256;

fn config() -> ProptestConfig {
    // `PROPTEST_CASES` raises the count for a longer local hunt; CI keeps the bound.
    let cases = std::env::var("PROPTEST_CASES").ok().and_then(|c| c.parse().ok()).unwrap_or(CASES);
    // No regression files written into the source tree; a failure prints its minimal input.
    ProptestConfig { cases, failure_persistence: None, ..ProptestConfig::default() }
}

/// Tokens that have broken parsers: non-numbers, overflow, nesting, jsoncpp's specials.
const TOKENS: &[&str] = &[
    "null",
    "1e999",
    "-1e+9999",
    "1e300",
    "-0",
    "NaN",
    "\"x\"",
    "[]",
    "{}",
    "[[[[]]]]",
    "true",
    "0",
    "-1",
    "1e-320",
    "\"\"",
    "18446744073709551616",
    "",
];

/// Applies mutation `kind` to `text` at `at`, with `token` where one is inserted.
fn mutate(text: &str, kind: usize, at: Index, token: &str) -> String {
    let bytes = text.as_bytes();
    let i = at.index(bytes.len().max(1)).min(bytes.len());
    // Cut points on char boundaries only, so the result stays a string.
    let i = (0..=i).rev().find(|&k| text.is_char_boundary(k)).unwrap_or(0);
    match kind {
        // Truncate.
        0 => text[..i].to_owned(),
        // Replace the number (or word) starting at or after i with a token.
        1 => {
            let start = text[i..].find(|c: char| c.is_ascii_digit() || c == '-').map_or(text.len(), |k| i + k);
            let end = text[start..]
                .find(|c: char| !(c.is_ascii_alphanumeric() || c == '.' || c == '-' || c == '+'))
                .map_or(text.len(), |k| start + k);
            format!("{}{token}{}", &text[..start], &text[end..])
        }
        // Drop an array element: the comma after i and the token before it.
        2 => match text[i..].find(',') {
            Some(k) => {
                let comma = i + k;
                let start = text[..comma].rfind(['[', ',', ':']).map_or(0, |s| s + 1);
                format!("{}{}", &text[..start], &text[comma + 1..])
            }
            None => text.to_owned(),
        },
        // Insert an element (or any token) after a comma.
        3 => match text[i..].find(',') {
            Some(k) => format!("{}{token},{}", &text[..i + k + 1], &text[i + k + 1..]),
            None => format!("{text}{token}"),
        },
        // Flip one byte to another printable one.
        4 => {
            let mut b = bytes.to_vec();
            if let Some(x) = b.get_mut(i) {
                *x = b' ' + (x.wrapping_mul(31).wrapping_add(7) % 94);
            }
            String::from_utf8_lossy(&b).into_owned()
        }
        // Rename the key at or after i.
        5 => match text[i..].find('"') {
            Some(k) => format!("{}{token}{}", &text[..i + k + 1], &text[i + k + 1..]),
            None => text.to_owned(),
        },
        // Duplicate a slice.
        _ => {
            let j = (0..=i / 2).rev().find(|&k| text.is_char_boundary(k)).unwrap_or(0);
            format!("{}{}", &text[..i], &text[j..])
        }
    }
}

/// Every datagram error names what it rejected: the datagram as a whole, or a topic/field.
fn names_its_subject(e: &DatagramError) -> bool {
    let text = e.to_string();
    match e {
        DatagramError::Malformed { .. } | DatagramError::Truncated => text.contains("datagram"),
        DatagramError::MissingField { topic, field } => text.contains(topic) && text.contains(field),
        DatagramError::WrongJointCount { field, .. }
        | DatagramError::NonFinite { field }
        | DatagramError::OutOfRange { field, .. } => field.contains('.') && text.contains(field.as_str()),
        DatagramError::OtherSender { from, .. } => text.contains(&from.to_string()),
        DatagramError::OutOfOrder { topic, .. }
        | DatagramError::TimestampJump { topic, .. }
        | DatagramError::Invalid { topic } => text.contains(topic),
        DatagramError::UnknownTopic { name } => text.contains(name.as_str()),
    }
}

/// A state fed the first `upto` datagrams of fixture `file`, 10 ms apart, so the next one of
/// that fixture, unmutated, would be applied in order.
fn primed(file: usize, upto: usize) -> StreamerState {
    let mut s = StreamerState::new(StaleRule::MeasuredPeriods);
    for (k, d) in datagrams(FIXTURES[file].1).into_iter().take(upto).enumerate() {
        s.apply(d.as_bytes(), (k as u64 + 1) * 10_000_000);
    }
    s
}

fn state_snapshot(s: &StreamerState) -> String {
    format!(
        "{:?}{:?}{:?}{:?}{:?}{:?}{:?}",
        s.measured_js, s.setpoint_js, s.jaw_measured_js, s.jaw_setpoint_js, s.measured_cp, s.setpoint_cp, s.measured_cs
    )
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn datagram_parser_survives_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..1500)) {
        let mut s = primed(FIXTURES.len() - 1, usize::MAX);
        let before = *s.counters();
        let a = s.apply(&bytes, 2_000_000);
        let after = *s.counters();
        prop_assert_eq!(after.datagrams, before.datagrams + 1);
        prop_assert!(after.messages() > before.messages(), "every datagram is counted as at least one message");
        if let Some(e) = &a.first_error {
            prop_assert!(names_its_subject(e), "{}", e);
        }
    }

    #[test]
    fn datagram_parser_survives_mutated_fixtures(
        file in 0..FIXTURES.len(),
        which in any::<Index>(),
        kind in 0..7usize,
        at in any::<Index>(),
        token in proptest::sample::select(TOKENS),
    ) {
        let list = datagrams(FIXTURES[file].1);
        let which = which.index(list.len());
        let mutated = mutate(list[which], kind, at, token);
        let mut s = primed(file, which);
        let snapshot = state_snapshot(&s);
        let a = s.apply(mutated.as_bytes(), (which as u64 + 1) * 10_000_000);
        if let Some(e) = &a.first_error {
            prop_assert!(names_its_subject(e), "{} for {}", e, mutated);
        }
        if a.updated == 0 && a.rejected > 0 {
            prop_assert_eq!(state_snapshot(&s), snapshot, "a rejected datagram changed the state: {}", mutated);
        }
    }
}

/// A small kinematics CSV from our writer.
fn kinematics_csv() -> String {
    let mut w = KinematicsCsvWriter::new(Vec::new()).expect("header");
    for i in 0..5 {
        let x = i as f64;
        w.write(&RecordedSample {
            time_s: 3.0 + 0.001 * x,
            joint_pos: [0.1 * x, -0.2, 0.12, 0.3, 0.0, 0.1, 0.5],
            joint_pos_desired: [0.1 * x, -0.2, 0.121, 0.3, 0.0, 0.1, 0.4],
            joint_effort: [0.01, -0.02, 1.5, 0.0, 1e-9, -3.25e-3, 0.07],
            measured_pos_m: [0.01, 0.02, -0.1],
            setpoint_pos_m: [0.01, 0.02, -0.101],
            sensor_force_n: (i % 2 == 0).then_some([0.1, -0.3, 0.25 * x]),
            contact: Some(i % 2 == 1),
            demo_id: Some(7),
        })
        .expect("row");
    }
    String::from_utf8(w.finish().expect("flush")).expect("utf8")
}

/// A small `labels_30hz.txt`: 4 rows of 104 cells.
fn labels_30hz() -> String {
    (0..4)
        .map(|k| {
            let cells: Vec<String> = (0..LABELS_30HZ_COLUMNS)
                .map(|c| if c == 0 { format!("{}", 100.0 + k as f64 / 30.0) } else { format!("{}", c as f64 / 1000.0) })
                .collect();
            cells.join(",") + "\n"
        })
        .collect()
}

/// Replaces cell `cell` of line `line` (0-based) with `token`.
fn replace_cell(text: &str, line: usize, cell: usize, token: &str) -> String {
    let mut lines: Vec<String> = text.lines().map(str::to_owned).collect();
    if let Some(l) = lines.get_mut(line) {
        let mut cells: Vec<&str> = l.split(',').collect();
        let n = cells.len();
        cells[cell % n] = token;
        *l = cells.join(",");
    }
    lines.join("\n") + "\n"
}

/// The 1-based line an error names, if it names one.
fn error_line(e: &ReplayError) -> Option<usize> {
    match e {
        ReplayError::WrongCellCount { line, .. }
        | ReplayError::BadCell { line, .. }
        | ReplayError::NonFinite { line, .. }
        | ReplayError::Encoding { line, .. }
        | ReplayError::LineTooLong { line, .. }
        | ReplayError::TimeJump { line, .. }
        | ReplayError::TooLong { line, .. }
        | ReplayError::TimeNotIncreasing { line, .. } => Some(*line),
        _ => None,
    }
}

/// Cell tokens for recordings: numbers that break, words, separators.
const CELLS: &[&str] =
    &["", "nan", "inf", "-inf", "1e999", "1e300", "-1e300", "x", "0x10", "1,2", "\u{00e9}", "2", "-0", " 7 ", "1e-400"];

proptest! {
    #![proptest_config(config())]

    #[test]
    fn recording_parsers_survive_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..4000)) {
        for (file, result) in [
            ("fuzz.csv", replay::parse_kinematics_csv(&bytes[..], "fuzz.csv")),
            ("labels_30hz.txt", replay::parse_labels_30hz(&bytes[..], "labels_30hz.txt")),
        ] {
            match result {
                Ok(rec) => prop_assert!(!rec.is_empty() && rec.len() <= replay::MAX_RECORDING_SAMPLES),
                Err(e) => {
                    let text = e.to_string();
                    prop_assert!(text.starts_with(file), "{}", text);
                    if let Some(line) = error_line(&e) {
                        prop_assert!(text.starts_with(&format!("{file}:{line}:")), "{}", text);
                    }
                }
            }
        }
    }

    #[test]
    fn kinematics_csv_errors_name_the_mutated_line_and_column(
        line in 1..6usize,
        cell in 0..33usize,
        token in proptest::sample::select(CELLS),
        swap in any::<bool>(),
    ) {
        let good = kinematics_csv();
        let mut text = replace_cell(&good, line, cell, token);
        if swap {
            // And one more structural fault: the mutated row also loses its last cell.
            text = text.lines().enumerate().map(|(i, l)| if i == line { l.rsplit_once(',').map_or(l, |p| p.0).to_owned() } else { l.to_owned() }).collect::<Vec<_>>().join("\n");
        }
        match replay::parse_kinematics_csv(text.as_bytes(), "k.csv") {
            Ok(rec) => prop_assert_eq!(rec.len(), 5),
            Err(e) => {
                // The mutated row (1-based: line + 1), or the row after it when its time moved.
                let at = error_line(&e);
                prop_assert!(at == Some(line + 1) || at == Some(line + 2), "{} for line {}", e, line + 1);
                // (With a cell dropped as well, the row's cells shift: only the line is known.)
                if let (false, ReplayError::BadCell { column, .. } | ReplayError::NonFinite { column, .. }) = (swap, &e) {
                    // The sensor force is all three cells or none: a lone value makes its empty
                    // neighbour the bad cell.
                    let sensor = 28..31;
                    let named = replay::KINEMATICS_CSV_COLUMNS.iter().position(|c| c == column);
                    prop_assert!(
                        named == Some(cell) || (sensor.contains(&cell) && named.is_some_and(|n| sensor.contains(&n))),
                        "{} for cell {}", e, replay::KINEMATICS_CSV_COLUMNS[cell]
                    );
                }
            }
        }
    }

    #[test]
    fn labels_errors_name_the_mutated_line_and_column(
        line in 0..4usize,
        cell in 0..LABELS_30HZ_COLUMNS,
        token in proptest::sample::select(CELLS),
    ) {
        let text = replace_cell(&labels_30hz(), line, cell, token);
        match replay::parse_labels_30hz(text.as_bytes(), "labels_30hz.txt") {
            Ok(rec) => prop_assert!(rec.len() <= 101),
            Err(e) => {
                let at = error_line(&e);
                prop_assert!(at == Some(line + 1) || at == Some(line + 2), "{} for line {}", e, line + 1);
                if let ReplayError::BadCell { column, .. } | ReplayError::NonFinite { column, .. } = &e {
                    prop_assert!(column.starts_with(&format!("{cell} (")), "{} for cell {}", column, cell);
                }
            }
        }
    }
}
