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

/// `#[serde(deserialize_with = "exact")]` for a fixed-length array field: serde's own `[T; N]`
/// stops after N elements and the TOML deserializer does not complain about the rest, so
/// `gain_n = [1, 2, 3, 4, 5]` would silently drop the 5. This takes exactly N, else fails with
/// the expected and the given length (the TOML error then points at the key's line).
pub fn exact<'de, D, T, const N: usize>(deserializer: D) -> Result<[T; N], D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::Deserialize<'de>,
{
    struct Exact<T, const N: usize>(std::marker::PhantomData<T>);
    impl<'de, T: serde::Deserialize<'de>, const N: usize> serde::de::Visitor<'de> for Exact<T, N> {
        type Value = [T; N];
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            write!(f, "an array of exactly {N} values")
        }
        fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<[T; N], A::Error> {
            let mut items = Vec::with_capacity(N);
            while let Some(item) = seq.next_element()? {
                items.push(item);
            }
            let len = items.len();
            items.try_into().map_err(|_| {
                <A::Error as serde::de::Error>::custom(format!("expected an array of exactly {N} values, got {len}"))
            })
        }
    }
    deserializer.deserialize_seq(Exact::<T, N>(std::marker::PhantomData))
}

/// [`exact`] for an optional list of fixed-length arrays (`tactor_directions = [[1, 0, 0], ...]`).
pub fn exact_list<'de, D, T, const N: usize>(deserializer: D) -> Result<Option<Vec<[T; N]>>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::Deserialize<'de>,
{
    struct Item<T, const N: usize>([T; N]);
    impl<'de, T: serde::Deserialize<'de>, const N: usize> serde::Deserialize<'de> for Item<T, N> {
        fn deserialize<D2: serde::Deserializer<'de>>(d: D2) -> Result<Self, D2::Error> {
            exact(d).map(Item)
        }
    }
    let items: Option<Vec<Item<T, N>>> = serde::Deserialize::deserialize(deserializer)?;
    Ok(items.map(|v| v.into_iter().map(|Item(a)| a).collect()))
}

/// Where a text file stops being UTF-8.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("is not UTF-8 text: invalid byte at offset {byte} (line {line}, column {column})")]
pub struct NotUtf8 {
    /// 0-based byte offset of the first invalid byte.
    pub byte: usize,
    /// 1-based line of that byte.
    pub line: usize,
    /// 1-based byte column of that byte within its line.
    pub column: usize,
}

/// The text of a config or scenario file, or where its first invalid UTF-8 byte sits.
pub fn utf8_text(bytes: Vec<u8>) -> Result<String, NotUtf8> {
    String::from_utf8(bytes).map_err(|e| {
        let byte = e.utf8_error().valid_up_to();
        let before = &e.as_bytes()[..byte];
        let line = before.iter().filter(|b| **b == b'\n').count() + 1;
        let line_start = before.iter().rposition(|b| *b == b'\n').map_or(0, |i| i + 1);
        NotUtf8 { byte, line, column: byte - line_start + 1 }
    })
}

/// Joins a parent key path and a child key.
pub fn key(parent: &str, child: &str) -> String {
    if parent.is_empty() { child.to_owned() } else { format!("{parent}.{child}") }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    struct Three {
        #[serde(deserialize_with = "exact")]
        v: [f64; 3],
    }

    #[test]
    fn exact_arrays_reject_extra_and_missing_elements() {
        let ok: Three = toml::from_str("v = [1.0, 2.0, 3.0]").unwrap();
        assert_eq!(ok.v, [1.0, 2.0, 3.0]);
        for (text, got) in [("v = [1.0, 2.0, 3.0, 4.0]", "got 4"), ("v = [1.0, 2.0]", "got 2")] {
            let err = toml::from_str::<Three>(text).unwrap_err().to_string();
            assert!(err.contains("exactly 3 values") && err.contains(got) && err.contains("v = ["), "{err}");
        }
    }

    #[test]
    fn invalid_utf8_is_located() {
        assert_eq!(utf8_text(b"a = 1\n".to_vec()).unwrap(), "a = 1\n");
        let err = utf8_text(b"a = 1\nname = \"x\xff\"\n".to_vec()).unwrap_err();
        assert_eq!(err, NotUtf8 { byte: 15, line: 2, column: 10 });
        assert!(err.to_string().contains("offset 15 (line 2, column 10)"), "{err}");
    }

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
