//! Config validation that collects every problem with its key path (copper-rs style), so a
//! user sees all mistakes at once. Range checks reject NaN: `!(lo <= v && v <= hi)` is true for NaN.

use std::fmt;

/// One problem in a config or scenario file.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    /// Dotted key path, e.g. `force.contact.on_threshold`.
    pub key: String,
    pub message: String,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.key, self.message)
    }
}

/// Collects [`Problem`]s while walking a config.
#[derive(Debug, Default)]
pub struct Problems(pub Vec<Problem>);

impl Problems {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn push(&mut self, key: impl Into<String>, message: impl Into<String>) {
        self.0.push(Problem { key: key.into(), message: message.into() });
    }

    /// `lo <= value <= hi`, finite.
    pub fn range(&mut self, key: &str, value: f64, lo: f64, hi: f64) {
        if !(value.is_finite() && lo <= value && value <= hi) {
            self.push(key, format!("must be a finite number in [{lo}, {hi}], got {value}"));
        }
    }

    /// `value > 0`, finite.
    pub fn positive(&mut self, key: &str, value: f64) {
        if !(value.is_finite() && value > 0.0) {
            self.push(key, format!("must be a finite number > 0, got {value}"));
        }
    }

    /// `value >= 0`, finite.
    pub fn non_negative(&mut self, key: &str, value: f64) {
        if !(value.is_finite() && value >= 0.0) {
            self.push(key, format!("must be a finite number >= 0, got {value}"));
        }
    }

    /// `lo < hi`, both finite: for `[min, max]` pairs.
    pub fn ordered(&mut self, key: &str, lo: f64, hi: f64) {
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            self.push(key, format!("must be an increasing pair of finite numbers, got [{lo}, {hi}]"));
        }
    }

    /// An integer count in `lo..=hi`.
    pub fn count(&mut self, key: &str, value: u64, lo: u64, hi: u64) {
        if !(lo <= value && value <= hi) {
            self.push(key, format!("must be in {lo}..={hi}, got {value}"));
        }
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// `Ok(())` when nothing was found, else every problem.
    pub fn into_result(self) -> Result<(), Vec<Problem>> {
        if self.0.is_empty() { Ok(()) } else { Err(self.0) }
    }
}

/// Every problem on one line, `; `-separated (for error messages).
pub fn join_problems(problems: &[Problem]) -> String {
    problems.iter().map(Problem::to_string).collect::<Vec<_>>().join("; ")
}

/// Joins a parent key path and a child key.
pub fn key(parent: &str, child: &str) -> String {
    if parent.is_empty() { child.to_owned() } else { format!("{parent}.{child}") }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_rejects_nan_and_infinity() {
        let mut p = Problems::new();
        p.range("a", f64::NAN, 0.0, 1.0);
        p.range("b", f64::INFINITY, 0.0, f64::INFINITY);
        p.positive("c", f64::NAN);
        p.range("ok", 0.5, 0.0, 1.0);
        let keys: Vec<_> = p.0.iter().map(|p| p.key.as_str()).collect();
        assert_eq!(keys, ["a", "b", "c"]);
    }
}
