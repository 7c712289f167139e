//! Fuzz targets that stay, for the runtime config parser: proptest feeds `Config::load` arbitrary
//! bytes and structured mutations of the shipped configs (config/default.toml,
//! config/two-core-rig.toml, config/ground-truth-benchmark.toml). Properties: nothing panics; a
//! refused file is named in the error; an accepted one validates again. Case counts are bounded
//! so this runs in seconds (`PROPTEST_CASES` raises them for a longer local hunt).

use super::{Config, ConfigLoadError};
use proptest::prelude::*;
use proptest::sample::Index;
use std::path::{Path, PathBuf};

const CASES: u32 = 256;

fn config() -> ProptestConfig {
    let cases = std::env::var("PROPTEST_CASES").ok().and_then(|c| c.parse().ok()).unwrap_or(CASES);
    ProptestConfig { cases, failure_persistence: None, ..ProptestConfig::default() }
}

const SHIPPED: [&str; 3] = ["default.toml", "two-core-rig.toml", "ground-truth-benchmark.toml"];

fn shipped(i: usize) -> (PathBuf, String) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config").join(SHIPPED[i % SHIPPED.len()]);
    let text = std::fs::read_to_string(&path).unwrap();
    (path, text)
}

/// Values that have broken config parsers: non-numbers, overflow, wrong types, wrong lengths.
const TOKENS: &[&str] = &[
    "nan",
    "-inf",
    "1e999",
    "-1",
    "0",
    "18446744073709551616",
    "\"x\"",
    "\"\"",
    "[]",
    "{}",
    "[1, 2, 3, 4, 5]",
    "[270]",
    "true",
    "\"restart\"",
    "\"model\"",
    "1.5",
    "[[x]]",
    "=",
    "\"\\u0000\"",
];

/// Applies mutation `kind` to `text` at `at`, with `token` where one is inserted.
pub(crate) fn mutate(text: &str, kind: usize, at: Index, token: &str) -> String {
    let i = at.index(text.len().max(1)).min(text.len());
    let i = (0..=i).rev().find(|&k| text.is_char_boundary(k)).unwrap_or(0);
    let line_start = text[..i].rfind('\n').map_or(0, |k| k + 1);
    let line_end = text[i..].find('\n').map_or(text.len(), |k| i + k);
    match kind {
        // Truncate.
        0 => text[..i].to_owned(),
        // Replace the value of the key on this line.
        1 => match text[line_start..line_end].find('=') {
            Some(k) => format!("{} {token}{}", &text[..line_start + k + 1], &text[line_end..]),
            None => format!("{}{token}{}", &text[..i], &text[i..]),
        },
        // Delete the line.
        2 => format!("{}{}", &text[..line_start], &text[(line_end + 1).min(text.len())..]),
        // Duplicate the line (a duplicate key or table).
        3 => format!("{}\n{}", &text[..line_end], &text[line_start..]),
        // Insert an array element after the next comma.
        4 => match text[i..].find(',') {
            Some(k) => format!("{}{token},{}", &text[..i + k + 1], &text[i + k + 1..]),
            None => format!("{text}{token}"),
        },
        // Flip one byte to another printable one.
        5 => {
            let mut b = text.as_bytes().to_vec();
            if let Some(x) = b.get_mut(i) {
                *x = b' ' + (x.wrapping_mul(31).wrapping_add(7) % 94);
            }
            String::from_utf8_lossy(&b).into_owned()
        }
        // Insert a token as a new line (a stray key, value or header).
        _ => format!("{}{token}\n{}", &text[..line_start], &text[line_start..]),
    }
}

/// Loads `bytes` as the file `path` names; the error, if any, must name the file.
fn check(path: &Path, result: Result<Config, ConfigLoadError>) -> Result<(), TestCaseError> {
    match result {
        Ok(c) => prop_assert!(c.validate().is_ok(), "an accepted config validates again"),
        Err(e) => {
            let msg = e.to_string();
            prop_assert!(msg.contains(&path.display().to_string()), "the error does not name the file: {}", msg);
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn config_loader_survives_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..2000)) {
        let dir = std::env::temp_dir().join(format!("haptics-config-fuzz-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("fuzz.toml");
        std::fs::write(&path, &bytes).unwrap();
        check(&path, Config::load(&path))?;
    }

    #[test]
    fn mutated_shipped_configs_never_panic_and_errors_name_the_file(
        file in 0..SHIPPED.len(),
        edits in proptest::collection::vec((0..7usize, any::<Index>(), any::<Index>()), 1..4),
    ) {
        let (path, mut text) = shipped(file);
        for (kind, at, token) in edits {
            text = mutate(&text, kind, at, TOKENS[token.index(TOKENS.len())]);
        }
        // Parsed as the shipped file, so its relative model paths still resolve.
        check(&path, Config::from_toml_str(&text, &path))?;
    }
}

#[test]
fn the_shipped_configs_load() {
    for i in 0..SHIPPED.len() {
        let (path, _) = shipped(i);
        Config::load(&path).unwrap_or_else(|e| panic!("{e}"));
    }
}
