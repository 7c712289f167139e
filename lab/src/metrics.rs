//! Evaluation metrics as the paper defines them (docs/method.md): force NRMSE per axis and of the
//! norm, contact accuracy / precision / recall / F1, normalised position RMSE, stiffness
//! statistics, and per-demonstration min–max normalisation of positions (paper Eq. 4).
//! Offline only (allocates freely).

use haptics_runtime::estimation::contact::{norm3, sensor_in_contact};
use haptics_runtime::estimation::stiffness::DIRECTIONS;
use thiserror::Error;

/// Why a metric could not be computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum MetricsError {
    /// No samples.
    #[error("no samples")]
    Empty,
    /// Estimate and truth differ in length.
    #[error("estimate has {got} samples, truth has {expected}")]
    LengthMismatch { expected: usize, got: usize },
    /// The ground truth is constant, so the NRMSE denominator `F_max − F_min` is zero.
    #[error("ground truth has zero range; NRMSE is undefined")]
    ZeroRange,
    /// NaN or infinity in the input.
    #[error("non-finite value at sample {index}")]
    NonFinite { index: usize },
}

fn check_lengths(est: usize, truth: usize) -> Result<(), MetricsError> {
    if truth == 0 {
        return Err(MetricsError::Empty);
    }
    if est != truth {
        return Err(MetricsError::LengthMismatch { expected: truth, got: est });
    }
    Ok(())
}

/// RMSE(est, truth) / (max(truth) − min(truth)) (paper Eq. 7).
pub fn nrmse(est: &[f64], truth: &[f64]) -> Result<f64, MetricsError> {
    check_lengths(est.len(), truth.len())?;
    if let Some(index) = est.iter().chain(truth).position(|v| !v.is_finite()) {
        return Err(MetricsError::NonFinite { index: index % truth.len() });
    }
    let (lo, hi) = truth.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    let range = hi - lo;
    if range <= 0.0 {
        return Err(MetricsError::ZeroRange);
    }
    let mse = est.iter().zip(truth).map(|(e, t)| (e - t).powi(2)).sum::<f64>() / truth.len() as f64;
    Ok(mse.sqrt() / range)
}

/// NRMSE of one demonstration's force: of the norm ‖F‖ and per axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForceNrmse {
    /// On ‖F‖ ("Norm" column).
    pub norm: f64,
    /// Per axis X, Y, Z.
    pub axis: [f64; 3],
}

/// [`nrmse`] of the norm and of each axis.
pub fn force_nrmse(est: &[[f64; 3]], truth: &[[f64; 3]]) -> Result<ForceNrmse, MetricsError> {
    check_lengths(est.len(), truth.len())?;
    let col = |v: &[[f64; 3]], a: usize| v.iter().map(|x| x[a]).collect::<Vec<_>>();
    let norms = |v: &[[f64; 3]]| v.iter().map(norm3).collect::<Vec<_>>();
    Ok(ForceNrmse {
        norm: nrmse(&norms(est), &norms(truth))?,
        axis: [
            nrmse(&col(est, 0), &col(truth, 0))?,
            nrmse(&col(est, 1), &col(truth, 1))?,
            nrmse(&col(est, 2), &col(truth, 2))?,
        ],
    })
}

/// Mean and sample standard deviation (n − 1; 0 for a single value).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeanStd {
    /// Mean.
    pub mean: f64,
    /// Sample standard deviation.
    pub std: f64,
    /// How many values.
    pub n: usize,
}

/// Mean ± std of the finite values; `None` when there are none.
pub fn mean_std(values: impl IntoIterator<Item = f64>) -> Option<MeanStd> {
    let v: Vec<f64> = values.into_iter().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    let n = v.len();
    let mean = v.iter().sum::<f64>() / n as f64;
    let var = if n > 1 { v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64 } else { 0.0 };
    Some(MeanStd { mean, std: var.sqrt(), n })
}

/// Mean ± std over demonstrations of `[norm, x, y, z]` NRMSE (a Table 4 row).
pub fn summarise_nrmse(per_demo: &[ForceNrmse]) -> Option<[MeanStd; 4]> {
    let get = |f: fn(&ForceNrmse) -> f64| mean_std(per_demo.iter().map(f));
    Some([get(|d| d.norm)?, get(|d| d.axis[0])?, get(|d| d.axis[1])?, get(|d| d.axis[2])?])
}

/// Mean ± std over demonstrations per stiffness direction `[x, y, z+, z-]` (a Table 3 row);
/// unfitted directions (`None`) are left out.
pub fn summarise_stiffness(per_demo: &[[Option<f64>; DIRECTIONS]]) -> [Option<MeanStd>; DIRECTIONS] {
    std::array::from_fn(|d| mean_std(per_demo.iter().filter_map(|k| k[d])))
}

/// Binary contact scores against a reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactScores {
    /// Predicted and true.
    pub true_positive: u64,
    /// Predicted, not true.
    pub false_positive: u64,
    /// Neither.
    pub true_negative: u64,
    /// True, not predicted.
    pub false_negative: u64,
    /// (TP + TN) / N.
    pub accuracy: f64,
    /// TP / (TP + FP), 0 when nothing was predicted.
    pub precision: f64,
    /// TP / (TP + FN), 0 when nothing was true.
    pub recall: f64,
    /// Harmonic mean of precision and recall, 0 when both are 0.
    pub f1: f64,
}

/// Scores `predicted` against `truth` sample by sample.
pub fn contact_scores(predicted: &[bool], truth: &[bool]) -> Result<ContactScores, MetricsError> {
    check_lengths(predicted.len(), truth.len())?;
    let (mut tp, mut fp, mut tn, mut fn_) = (0u64, 0u64, 0u64, 0u64);
    for (&p, &t) in predicted.iter().zip(truth) {
        match (p, t) {
            (true, true) => tp += 1,
            (true, false) => fp += 1,
            (false, false) => tn += 1,
            (false, true) => fn_ += 1,
        }
    }
    let ratio = |a: u64, b: u64| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    let precision = ratio(tp, tp + fp);
    let recall = ratio(tp, tp + fn_);
    let f1 = if precision + recall > 0.0 { 2.0 * precision * recall / (precision + recall) } else { 0.0 };
    Ok(ContactScores {
        true_positive: tp,
        false_positive: fp,
        true_negative: tn,
        false_negative: fn_,
        accuracy: ratio(tp + tn, truth.len() as u64),
        precision,
        recall,
        f1,
    })
}

/// Ground-truth contact labels: ‖F_sensor‖ > 0.2 N per sample.
pub fn sensor_contact_labels(sensor_force_n: &[[f64; 3]]) -> Vec<bool> {
    sensor_force_n.iter().map(sensor_in_contact).collect()
}

/// Per-demonstration min–max normalisation per axis, `(p − p_min) / (p_max − p_min)` (paper
/// Eq. 4 as its code does it; Eq. 4 as printed omits `− p_min`, which only shifts p̂ by a
/// constant and cancels in displacements). An axis with no range maps to 0.
pub fn normalise_min_max(pos_m: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in pos_m {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    pos_m
        .iter()
        .map(|p| std::array::from_fn(|a| if hi[a] > lo[a] { (p[a] - lo[a]) / (hi[a] - lo[a]) } else { 0.0 }))
        .collect()
}

/// RMSE of normalised position per axis and overall.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionRmse {
    /// Per axis X, Y, Z.
    pub axis: [f64; 3],
    /// Over all axis components: sqrt(Σ e² / 3N).
    pub overall: f64,
}

/// Position RMSE of `est` against `truth` (both already normalised).
pub fn position_rmse(est: &[[f64; 3]], truth: &[[f64; 3]]) -> Result<PositionRmse, MetricsError> {
    check_lengths(est.len(), truth.len())?;
    let mut sum = [0.0; 3];
    for (i, (e, t)) in est.iter().zip(truth).enumerate() {
        for a in 0..3 {
            let d = e[a] - t[a];
            if !d.is_finite() {
                return Err(MetricsError::NonFinite { index: i });
            }
            sum[a] += d * d;
        }
    }
    let n = truth.len() as f64;
    Ok(PositionRmse { axis: sum.map(|s| (s / n).sqrt()), overall: ((sum[0] + sum[1] + sum[2]) / (3.0 * n)).sqrt() })
}

/// The `p`-th percentile (0 … 100) of the finite values, by linear interpolation between
/// order statistics; `None` when there are none.
pub fn percentile(values: &[f64], p: f64) -> Option<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() || !(0.0..=100.0).contains(&p) {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let rank = p / 100.0 * (v.len() - 1) as f64;
    let (lo, hi) = (rank.floor() as usize, rank.ceil() as usize);
    Some(v[lo] + (rank - lo as f64) * (v[hi] - v[lo]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nrmse_hand_computed() {
        // Errors 1, -1, 1, -1 → RMSE 1; truth range 4 - 0 = 4.
        let truth = [0.0, 4.0, 2.0, 1.0];
        let est = [1.0, 3.0, 3.0, 0.0];
        assert!((nrmse(&est, &truth).unwrap() - 0.25).abs() < 1e-12);
        assert_eq!(nrmse(&truth, &truth).unwrap(), 0.0);
        assert_eq!(nrmse(&[1.0, 1.0], &[2.0, 2.0]), Err(MetricsError::ZeroRange));
        assert_eq!(nrmse(&[1.0], &[2.0, 3.0]), Err(MetricsError::LengthMismatch { expected: 2, got: 1 }));
        assert_eq!(nrmse(&[f64::NAN, 1.0], &[2.0, 3.0]), Err(MetricsError::NonFinite { index: 0 }));
    }

    #[test]
    fn force_nrmse_of_norm_and_axes() {
        let truth = [[0.0, 0.0, 0.0], [3.0, 0.0, 4.0]];
        let est = [[0.0, 0.0, 0.0], [0.0, 0.0, 5.0]];
        // Norms 0,5 vs 0,5: exact. x: errors 0,3 → RMSE sqrt(4.5), range 3.
        let r = force_nrmse(&est, &[truth[0], truth[1]]);
        assert_eq!(r, Err(MetricsError::ZeroRange)); // y is constant
        let truth = [[0.0, 1.0, 0.0], [3.0, 0.0, 4.0]];
        let r = force_nrmse(&est, &truth).unwrap();
        assert!((r.axis[0] - 4.5f64.sqrt() / 3.0).abs() < 1e-12);
        assert!((r.axis[1] - 0.5f64.sqrt()).abs() < 1e-12);
        assert!((r.axis[2] - 0.5f64.sqrt() / 4.0).abs() < 1e-12);
        assert!((r.norm - 0.5f64.sqrt() / 4.0).abs() < 1e-12);
    }

    #[test]
    fn contact_scores_hand_computed() {
        let pred = [true, true, true, false, false, true, false, false];
        let truth = [true, true, false, true, false, true, false, false];
        let s = contact_scores(&pred, &truth).unwrap();
        assert_eq!((s.true_positive, s.false_positive, s.true_negative, s.false_negative), (3, 1, 3, 1));
        assert_eq!(s.accuracy, 0.75);
        assert_eq!(s.precision, 0.75);
        assert_eq!(s.recall, 0.75);
        assert!((s.f1 - 0.75).abs() < 1e-12);
        let s = contact_scores(&[true, false], &[true, true]).unwrap();
        assert!((s.f1 - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(contact_scores(&[false], &[false]).unwrap().f1, 0.0);
        assert_eq!(sensor_contact_labels(&[[0.2, 0.0, 0.0], [0.0, 0.0, 0.3]]), [false, true]);
    }

    #[test]
    fn mean_std_and_summaries() {
        let m = mean_std([2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]).unwrap();
        assert_eq!(m.mean, 5.0);
        assert!((m.std - (32.0f64 / 7.0).sqrt()).abs() < 1e-12);
        assert_eq!(mean_std([3.0]).unwrap().std, 0.0);
        assert!(mean_std([f64::NAN]).is_none());
        let k = summarise_stiffness(&[[Some(100.0), None, Some(1.0), None], [Some(200.0), None, Some(3.0), None]]);
        assert_eq!(k[0].unwrap().mean, 150.0);
        assert!(k[1].is_none());
        assert_eq!(k[2].unwrap().mean, 2.0);
        let rows = [ForceNrmse { norm: 0.1, axis: [0.2, 0.3, 0.4] }, ForceNrmse { norm: 0.3, axis: [0.2, 0.3, 0.4] }];
        let s = summarise_nrmse(&rows).unwrap();
        assert!((s[0].mean - 0.2).abs() < 1e-12 && s[1].std == 0.0);
    }

    #[test]
    fn positions_normalise_and_score() {
        let p = [[0.0, 5.0, 1.0], [2.0, 5.0, 3.0], [1.0, 5.0, 2.0]];
        let n = normalise_min_max(&p);
        assert_eq!(n, vec![[0.0, 0.0, 0.0], [1.0, 0.0, 1.0], [0.5, 0.0, 0.5]]);
        let est = [[0.1, 0.0, 0.0], [1.0, 0.0, 1.0], [0.5, 0.0, 0.8]];
        let r = position_rmse(&est, &n).unwrap();
        assert!((r.axis[0] - (0.01f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(r.axis[1], 0.0);
        assert!((r.axis[2] - (0.09f64 / 3.0).sqrt()).abs() < 1e-12);
        assert!((r.overall - (0.10f64 / 9.0).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn percentile_interpolates_and_skips_non_finite() {
        let v = [4.0, 1.0, f64::NAN, 3.0, 2.0];
        assert_eq!(percentile(&v, 0.0), Some(1.0));
        assert_eq!(percentile(&v, 100.0), Some(4.0));
        assert_eq!(percentile(&v, 50.0), Some(2.5));
        assert_eq!(percentile(&[], 50.0), None);
        assert_eq!(percentile(&v, f64::NAN), None);
    }
}
