//! Fuzz targets that stay, for the scenario parser: proptest feeds `Scenario::from_toml_str`
//! structured mutations of the shipped suites (config/suites/*.toml) and draws the tissue
//! stiffness over its whole documented range. Properties: nothing panics; a refused scenario is
//! named in the error; a scenario that validates never makes the simulation produce a
//! non-finite value in its first 1000 steps. Case counts are bounded so this runs in seconds
//! (`PROPTEST_CASES` raises them for a longer local hunt).

use super::{NormalRange, STIFFNESS_MAX_N_PER_M, STIFFNESS_MIN_N_PER_M, SUITES, Scenario, ScenarioError};
use crate::twin::mechanics::Simulation;
use proptest::prelude::*;
use proptest::sample::Index;

fn config(cases: u32) -> ProptestConfig {
    let cases = std::env::var("PROPTEST_CASES").ok().and_then(|c| c.parse().ok()).unwrap_or(cases);
    ProptestConfig { cases, failure_persistence: None, ..ProptestConfig::default() }
}

/// Values that have broken scenario parsers or the simulation: non-numbers, overflow, extremes of
/// the physical ranges, wrong types and lengths.
const TOKENS: &[&str] = &[
    "nan",
    "-inf",
    "1e999",
    "1e9",
    "1e5",
    "1e-9",
    "-1",
    "0",
    "1",
    "18446744073709551616",
    "\"x\"",
    "[]",
    "{}",
    "[0.0, 0.0, 0.0, 0.0]",
    "[1.0]",
    "{ mean = 1e5, std = 1e5, min = 1.0, max = 1e5 }",
    "true",
    "[[x]]",
];

/// Applies mutation `kind` to `text` at `at`, with `token` where one is inserted.
fn mutate(text: &str, kind: usize, at: Index, token: &str) -> String {
    let i = at.index(text.len().max(1)).min(text.len());
    let i = (0..=i).rev().find(|&k| text.is_char_boundary(k)).unwrap_or(0);
    let line_start = text[..i].rfind('\n').map_or(0, |k| k + 1);
    let line_end = text[i..].find('\n').map_or(text.len(), |k| i + k);
    match kind {
        0 => text[..i].to_owned(),
        // Replace the value of the key on this line.
        1 | 2 => match text[line_start..line_end].find('=') {
            Some(k) => format!("{} {token}{}", &text[..line_start + k + 1], &text[line_end..]),
            None => format!("{}{token}{}", &text[..i], &text[i..]),
        },
        // Replace the number at or after i.
        3 => {
            let start = text[i..].find(|c: char| c.is_ascii_digit()).map_or(text.len(), |k| i + k);
            let end = text[start..]
                .find(|c: char| !(c.is_ascii_alphanumeric() || c == '.' || c == '-' || c == '+'))
                .map_or(text.len(), |k| start + k);
            format!("{}{token}{}", &text[..start], &text[end..])
        }
        // Delete the line.
        4 => format!("{}{}", &text[..line_start], &text[(line_end + 1).min(text.len())..]),
        // Duplicate the line.
        5 => format!("{}\n{}", &text[..line_end], &text[line_start..]),
        // Flip one byte to another printable one.
        _ => {
            let mut b = text.as_bytes().to_vec();
            if let Some(x) = b.get_mut(i) {
                *x = b' ' + (x.wrapping_mul(31).wrapping_add(7) % 94);
            }
            String::from_utf8_lossy(&b).into_owned()
        }
    }
}

/// Runs demonstration `demo` of a validated scenario for `steps` ms; every value must be finite.
fn simulate_finite(s: &Scenario, demo: Index, steps: usize) -> Result<(), TestCaseError> {
    let count = s.spec().demonstrations.count as usize;
    let id = demo.index(count) as u32;
    // A start the twin cannot reach is an error of its own, not a non-finite value.
    let Ok(mut sim) = Simulation::new(s, &[id]) else { return Ok(()) };
    for step in 0..steps {
        let x = sim.step();
        let values =
            x.q.iter()
                .chain(&x.q_des)
                .chain(&x.effort)
                .chain(&x.tip_pos_m)
                .chain(&x.tip_rotation)
                .chain(&x.desired_pos_m)
                .chain(&x.sensor_force_n)
                .chain(&x.true_force_n);
        for v in values {
            prop_assert!(v.is_finite(), "demo {} step {}: non-finite value in {:?}", id, step, x);
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(config(48))]

    #[test]
    fn mutated_suites_never_panic_and_valid_ones_simulate_finitely(
        suite in 0..SUITES.len(),
        edits in proptest::collection::vec((0..7usize, any::<Index>(), any::<Index>()), 1..4),
        demo in any::<Index>(),
    ) {
        let (name, text) = SUITES[suite];
        let mut text = text.to_owned();
        for (kind, at, token) in edits {
            text = mutate(&text, kind, at, TOKENS[token.index(TOKENS.len())]);
        }
        let origin = format!("config/suites/{name}.toml");
        match Scenario::from_toml_str(&text, &origin) {
            Ok(s) => simulate_finite(&s, demo, 1000)?,
            Err(e) => {
                let expected = matches!(e, ScenarioError::Parse { .. } | ScenarioError::Invalid { .. });
                prop_assert!(expected, "an unexpected kind of error: {}", e);
                prop_assert!(e.to_string().contains(&origin), "the error does not name the scenario: {}", e);
            }
        }
    }

    #[test]
    fn any_stiffness_in_the_documented_range_simulates_finitely(
        k_n_per_m in proptest::collection::vec(STIFFNESS_MIN_N_PER_M..=STIFFNESS_MAX_N_PER_M, 4),
        demo in any::<Index>(),
    ) {
        let mut spec = Scenario::suite("silicone").unwrap().spec().clone();
        let fixed = |k: f64| NormalRange { mean: k, std: 0.0, min: STIFFNESS_MIN_N_PER_M, max: STIFFNESS_MAX_N_PER_M };
        spec.tissue.k_x_n_per_m = fixed(k_n_per_m[0]);
        spec.tissue.k_y_n_per_m = fixed(k_n_per_m[1]);
        spec.tissue.k_z_tension_n_per_m = fixed(k_n_per_m[2]);
        spec.tissue.k_z_compression_n_per_m = fixed(k_n_per_m[3]);
        let s = Scenario::from_spec(spec, "stiff").unwrap();
        // Long enough to reach and hold contact (hover → press at ≤ 15 mm/s).
        simulate_finite(&s, demo, 5000)?;
    }
}
