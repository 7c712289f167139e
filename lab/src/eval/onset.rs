//! Contact onset error of the live estimator against the twin's truth (issue: onset dating):
//! every vision onset the causal replay produced is matched to the nearest true onset (the twin's
//! geometric contact beginning) within [`MATCH_NS`]; the error is reported in time (ms, signed:
//! positive = late) and in tip position (mm, the displacement reference's error), for the onset
//! re-dated from the robot state and for the frame-dated one it replaced.

use crate::metrics::percentile;
use haptics_runtime::contract::ContactCode;
use haptics_runtime::estimation::TickOutput;
use serde_json::{Value, json};

/// An estimated onset further than this from every true onset is spurious.
const MATCH_NS: u64 = 500_000_000;
/// Histogram bin edges of the signed onset error (ms); the outer bins are open.
pub const BIN_EDGES_MS: [f64; 9] = [-100.0, -50.0, -20.0, -5.0, 0.0, 5.0, 20.0, 50.0, 100.0];

/// Onset errors of one demonstration.
#[derive(Debug, Clone, Default)]
pub struct OnsetErrors {
    /// Per matched onset: (re-dated ms, re-dated mm, frame-dated ms, frame-dated mm).
    pub matched: Vec<[f64; 4]>,
    /// True onsets no estimated onset matched.
    pub missed: usize,
    /// Estimated onsets with no true onset near.
    pub spurious: usize,
    /// True onsets.
    pub true_onsets: usize,
}

fn index_at(sample_ns: &[u64], t_ns: u64) -> usize {
    sample_ns.partition_point(|&t| t < t_ns).min(sample_ns.len().saturating_sub(1))
}

fn dist_mm(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt() * 1e3
}

/// Matches the replay's vision onsets (`ticks`, one per sample) to the rising edges of
/// `true_contact`.
pub fn onset_errors(
    sample_ns: &[u64],
    tip_pos_m: &[[f64; 3]],
    true_contact: &[bool],
    ticks: &[TickOutput],
) -> OnsetErrors {
    let truth: Vec<u64> = (0..true_contact.len())
        .filter(|&i| true_contact[i] && (i == 0 || !true_contact[i - 1]))
        .map(|i| sample_ns[i])
        .collect();
    let mut used = vec![false; truth.len()];
    let mut out = OnsetErrors { true_onsets: truth.len(), ..Default::default() };
    let mut was_in = false;
    for t in ticks {
        let is_in = t.vision_contact == ContactCode::InContact;
        if is_in && !was_in {
            let nearest = truth
                .iter()
                .copied()
                .enumerate()
                .filter(|&(_, tt)| tt.abs_diff(t.vision_onset_ns) <= MATCH_NS)
                .min_by_key(|&(_, tt)| tt.abs_diff(t.vision_onset_ns));
            match nearest {
                Some((k, tt)) if !used[k] => {
                    used[k] = true;
                    let p_true = tip_pos_m[index_at(sample_ns, tt)];
                    let ms = |est: u64| (est as f64 - tt as f64) * 1e-6;
                    let mm = |est: u64| dist_mm(&tip_pos_m[index_at(sample_ns, est)], &p_true);
                    out.matched.push([
                        ms(t.vision_onset_ns),
                        mm(t.vision_onset_ns),
                        ms(t.vision_frame_onset_ns),
                        mm(t.vision_frame_onset_ns),
                    ]);
                }
                _ => out.spurious += 1,
            }
        }
        was_in = is_in;
    }
    out.missed = used.iter().filter(|u| !**u).count();
    out
}

/// Percentiles and histogram of one onset dating over all demonstrations.
#[derive(Debug, Clone, Default)]
pub struct OnsetStats {
    /// |error| ms: p50, p90, p99, max.
    pub abs_ms: [f64; 4],
    /// Position error mm: p50, p90, p99, max.
    pub mm: [f64; 4],
    /// Mean signed error (ms; positive = late).
    pub mean_ms: f64,
    /// Counts per bin of the signed error (`BIN_EDGES_MS`, open outer bins).
    pub histogram: [usize; BIN_EDGES_MS.len() + 1],
}

/// Over all demonstrations: (re-dated, frame-dated) statistics, matched, missed, spurious, true.
pub struct OnsetSummary {
    pub redated: OnsetStats,
    pub frame_dated: OnsetStats,
    pub matched: usize,
    pub missed: usize,
    pub spurious: usize,
    pub true_onsets: usize,
}

fn stats(ms: &[f64], mm: &[f64]) -> OnsetStats {
    let abs: Vec<f64> = ms.iter().map(|x| x.abs()).collect();
    let q = |v: &[f64]| [50.0, 90.0, 99.0, 100.0].map(|p| percentile(v, p).unwrap_or(f64::NAN));
    let mut histogram = [0; BIN_EDGES_MS.len() + 1];
    for &e in ms {
        histogram[BIN_EDGES_MS.partition_point(|&edge| edge <= e)] += 1;
    }
    let mean_ms = if ms.is_empty() { f64::NAN } else { ms.iter().sum::<f64>() / ms.len() as f64 };
    OnsetStats { abs_ms: q(&abs), mm: q(mm), mean_ms, histogram }
}

pub fn summarise<'a>(per_demo: impl IntoIterator<Item = &'a OnsetErrors>) -> OnsetSummary {
    let (mut all, mut missed, mut spurious, mut true_onsets) = (Vec::new(), 0, 0, 0);
    for d in per_demo {
        all.extend_from_slice(&d.matched);
        missed += d.missed;
        spurious += d.spurious;
        true_onsets += d.true_onsets;
    }
    let col = |i: usize| all.iter().map(|m| m[i]).collect::<Vec<_>>();
    OnsetSummary {
        redated: stats(&col(0), &col(1)),
        frame_dated: stats(&col(2), &col(3)),
        matched: all.len(),
        missed,
        spurious,
        true_onsets,
    }
}

fn bin_labels() -> Vec<String> {
    let mut labels = vec![format!("<{}", BIN_EDGES_MS[0])];
    labels.extend(BIN_EDGES_MS.windows(2).map(|w| format!("{}..{}", w[0], w[1])));
    labels.push(format!("≥{}", BIN_EDGES_MS[BIN_EDGES_MS.len() - 1]));
    labels
}

pub fn print(s: &OnsetSummary) {
    println!(
        "\nContact onset error (causal, vs the twin's true contact onset): {} of {} true onsets matched, {} missed, {} spurious",
        s.matched, s.true_onsets, s.missed, s.spurious
    );
    println!(
        "{:<36} {:>8} {:>8} {:>8} {:>8} {:>9} {:>8} {:>8} {:>8}",
        "onset dating", "|ms| p50", "p90", "p99", "max", "mean ms", "mm p50", "p90", "p99"
    );
    // No matched onset (e.g. demonstrations without contact): "—", not NaN.
    let cell = |v: f64, width: usize, digits: usize| {
        if v.is_finite() { format!("{v:>width$.digits$}") } else { format!("{:>width$}", "—") }
    };
    for (name, st) in [("re-dated from F_PSM (1 kHz)", &s.redated), ("frame-dated (30 Hz vision)", &s.frame_dated)] {
        let ms = st.abs_ms.iter().map(|&v| cell(v, 8, 1)).collect::<Vec<_>>().join(" ");
        let mm = st.mm.iter().take(3).map(|&v| cell(v, 8, 2)).collect::<Vec<_>>().join(" ");
        println!("{name:<36} {ms} {} {mm}", cell(st.mean_ms, 9, 1));
    }
    let labels = bin_labels();
    println!("  histogram of the signed error (ms; + = late):");
    println!("  {:<28} {}", "bin", labels.iter().map(|l| format!("{l:>9}")).collect::<String>());
    for (name, st) in [("re-dated", &s.redated), ("frame-dated", &s.frame_dated)] {
        println!("  {:<28} {}", name, st.histogram.iter().map(|c| format!("{c:>9}")).collect::<String>());
    }
}

fn stats_json(st: &OnsetStats) -> Value {
    json!({
        "abs_error_ms": {"p50": st.abs_ms[0], "p90": st.abs_ms[1], "p99": st.abs_ms[2], "max": st.abs_ms[3]},
        "position_error_mm": {"p50": st.mm[0], "p90": st.mm[1], "p99": st.mm[2], "max": st.mm[3]},
        "mean_signed_error_ms": st.mean_ms,
        "histogram_ms": {"bins": bin_labels(), "counts": st.histogram.to_vec()},
    })
}

pub fn report_json(s: &OnsetSummary) -> Value {
    json!({
        "reference": "the twin's true contact onset (geometric contact begins)",
        "matched": s.matched,
        "missed": s.missed,
        "spurious": s.spurious,
        "true_onsets": s.true_onsets,
        "redated_from_kinematics": stats_json(&s.redated),
        "frame_dated": stats_json(&s.frame_dated),
    })
}
