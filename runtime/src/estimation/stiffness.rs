//! Local stiffness models `F ≈ k·s + c` per direction X, Y, Z+ (tension, `s_z > 0`) and Z−
//! (compression) (docs/method.md): the paper's per-demonstration least-squares fit, and a causal
//! recursive-least-squares estimator for the live loop. Both output `k·s` (no offset).

use crate::validate::{Problems, key};
use nalgebra::{DMatrix, DVector};
use serde::Deserialize;

/// Number of stiffness directions: X, Y, Z+, Z−.
pub const DIRECTIONS: usize = 4;

/// A stiffness direction; `as usize` indexes `[x, y, z+, z-]` arrays.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// Along base X.
    X = 0,
    /// Along base Y.
    Y = 1,
    /// Z, tension (`s_z > 0`).
    ZPlus = 2,
    /// Z, compression (`s_z < 0`).
    ZMinus = 3,
}

impl Direction {
    /// All directions in array order.
    pub const ALL: [Direction; DIRECTIONS] = [Direction::X, Direction::Y, Direction::ZPlus, Direction::ZMinus];

    /// Short label: `x`, `y`, `z+`, `z-`.
    pub fn label(self) -> &'static str {
        ["x", "y", "z+", "z-"][self as usize]
    }

    /// The axis (0..3) this direction acts along.
    pub fn axis(self) -> usize {
        (self as usize).min(2)
    }

    /// The direction a displacement component on `axis` falls in; `None` for `s_z == 0`
    /// (no Z direction, and it contributes no Z force).
    pub fn of(axis: usize, s: f64) -> Option<Direction> {
        match axis {
            0 => Some(Direction::X),
            1 => Some(Direction::Y),
            _ if s > 0.0 => Some(Direction::ZPlus),
            _ if s < 0.0 => Some(Direction::ZMinus),
            _ => None,
        }
    }
}

/// `k·s` per axis, Z using k[z+] or k[z-] by the sign of `s_z`.
pub fn apply_stiffness(k: &[f64; DIRECTIONS], s: &[f64; 3]) -> [f64; 3] {
    std::array::from_fn(|axis| Direction::of(axis, s[axis]).map_or(0.0, |d| k[d as usize] * s[axis]))
}

/// The prior `[x, y, z+, z-]` when neither `stiffness.prior_k_n_per_m` nor a twin scenario
/// gives one: a soft-tissue middle ground, weak enough (`prior_k_std_n_per_m`) for data to take
/// over within a press.
pub const GENERIC_PRIOR_K_N_PER_M: [f64; DIRECTIONS] = [150.0, 150.0, 100.0, 300.0];

/// One fitted line `y ≈ k·x + c`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineFit {
    /// Slope (N/m for stiffness).
    pub k: f64,
    /// Offset (N).
    pub c: f64,
    /// Samples used.
    pub samples: usize,
}

/// Linear least squares `y ≈ k·x + c` (nalgebra SVD). `None` with fewer than 2 samples or no
/// spread in `x` (the slope is then undetermined). Offline only: allocates.
pub fn fit_line(xs: &[f64], ys: &[f64]) -> Option<LineFit> {
    let n = xs.len().min(ys.len());
    if n < 2 {
        return None;
    }
    let (lo, hi) = xs[..n].iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| (lo.min(x), hi.max(x)));
    // No spread in x (relative to its magnitude): the slope is undetermined.
    let spread = hi - lo;
    if spread.is_nan() || spread <= 1e-12 * hi.abs().max(lo.abs()).max(1e-300) {
        return None;
    }
    let a = DMatrix::from_fn(n, 2, |r, c| if c == 0 { xs[r] } else { 1.0 });
    let b = DVector::from_column_slice(&ys[..n]);
    let sol = a.svd(true, true).solve(&b, 1e-14).ok()?;
    (sol[0].is_finite() && sol[1].is_finite()).then(|| LineFit { k: sol[0], c: sol[1], samples: n })
}

/// Per-direction fits of one demonstration.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DirectionalFit {
    /// `[x, y, z+, z-]`; `None` where the direction had too few in-contact samples.
    pub fits: [Option<LineFit>; DIRECTIONS],
}

impl DirectionalFit {
    /// Slopes, 0 where unfitted (a direction never visited then yields no force).
    pub fn k_or_zero(&self) -> [f64; DIRECTIONS] {
        self.fits.map(|f| f.map_or(0.0, |f| f.k))
    }

    /// Slopes, `None` where unfitted (for stiffness statistics).
    pub fn k(&self) -> [Option<f64>; DIRECTIONS] {
        self.fits.map(|f| f.map(|f| f.k))
    }
}

/// A direction's offline fit needs in-contact samples spanning at least this much displacement:
/// over less, sensor noise (0.02 N) alone moves the slope by ±100 N/m. Kept small: the brief
/// Z− press of a retraction (under 1 mm) carries real force, and an unfitted direction yields
/// none.
pub const MIN_FIT_SPREAD_M: f64 = 0.2e-3;
/// …and at least this many samples (20 ms at 1 kHz).
pub const MIN_FIT_SAMPLES: usize = 20;

/// The paper's protocol: per direction, least squares `F ≈ k·s + c` over in-contact samples
/// (Z split by the sign of `s_z`); a direction with less than [`MIN_FIT_SPREAD_M`] of spread,
/// fewer than [`MIN_FIT_SAMPLES`] or a negative slope (not a stiffness) is unfitted. Offline
/// only: allocates.
pub fn fit_directional(s: &[[f64; 3]], force_n: &[[f64; 3]], in_contact: &[bool]) -> DirectionalFit {
    fit_directional_with_spread(s, force_n, in_contact, MIN_FIT_SPREAD_M)
}

/// [`fit_directional`] with the minimum spread of `s` given in `s`'s own unit (e.g. FullVision's
/// normalised position).
pub fn fit_directional_with_spread(
    s: &[[f64; 3]],
    force_n: &[[f64; 3]],
    in_contact: &[bool],
    min_spread: f64,
) -> DirectionalFit {
    let n = s.len().min(force_n.len()).min(in_contact.len());
    let mut out = DirectionalFit::default();
    for d in Direction::ALL {
        let axis = d.axis();
        let (xs, ys): (Vec<f64>, Vec<f64>) = (0..n)
            .filter(|&i| in_contact[i] && Direction::of(axis, s[i][axis]) == Some(d))
            .map(|i| (s[i][axis], force_n[i][axis]))
            .unzip();
        let (lo, hi) = xs.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| (lo.min(x), hi.max(x)));
        let spread = hi - lo;
        if xs.len() < MIN_FIT_SAMPLES || spread.is_nan() || spread < min_spread {
            continue;
        }
        out.fits[d as usize] = fit_line(&xs, &ys).filter(|f| f.k >= 0.0);
    }
    out
}

/// Two-parameter recursive least squares `y ≈ θ0·x + θ1` with exponential forgetting.
/// Allocation-free; the covariance never grows past its prior (no wind-up when the input is
/// not exciting).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rls2 {
    theta: [f64; 2],
    p: [[f64; 2]; 2],
    p_max: [f64; 2],
    lambda: f64,
    slope_range: (f64, f64),
}

impl Rls2 {
    /// Starts at `theta` with prior standard deviations `std` (slope, offset), forgetting factor
    /// `lambda` in (0, 1], and the slope projected onto `slope_range` after every update.
    pub fn new(theta: [f64; 2], std: [f64; 2], lambda: f64, slope_range: (f64, f64)) -> Self {
        let p_max = [std[0] * std[0], std[1] * std[1]];
        let mut r = Self { theta, p: [[p_max[0], 0.0], [0.0, p_max[1]]], p_max, lambda, slope_range };
        r.theta[0] = r.theta[0].clamp(slope_range.0, slope_range.1);
        r
    }

    /// One update with regressor `[x, 1]` and observation `y`; non-finite input is ignored.
    /// Hot path.
    pub fn update(&mut self, x: f64, y: f64) {
        if !(x.is_finite() && y.is_finite()) {
            return;
        }
        let phi = [x, 1.0];
        let pphi = [self.p[0][0] * phi[0] + self.p[0][1], self.p[1][0] * phi[0] + self.p[1][1]];
        let denom = self.lambda + phi[0] * pphi[0] + pphi[1];
        let gain = [pphi[0] / denom, pphi[1] / denom];
        let err = y - (self.theta[0] * phi[0] + self.theta[1]);
        self.theta[0] += gain[0] * err;
        self.theta[1] += gain[1] * err;
        self.theta[0] = self.theta[0].clamp(self.slope_range.0, self.slope_range.1);
        let mut p = [[0.0; 2]; 2];
        for (r, row) in p.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = self.p[r][c] - gain[r] * pphi[c];
            }
        }
        // Forget only while below the prior: stops covariance wind-up during long holds.
        let forget = p[0][0] / self.lambda <= self.p_max[0] && p[1][1] / self.lambda <= self.p_max[1];
        let scale = if forget { 1.0 / self.lambda } else { 1.0 };
        let off = 0.5 * (p[0][1] + p[1][0]) * scale;
        self.p = [[p[0][0] * scale, off], [off, p[1][1] * scale]];
    }

    /// The slope estimate (clamped).
    pub fn slope(&self) -> f64 {
        self.theta[0]
    }

    /// The offset estimate.
    pub fn offset(&self) -> f64 {
        self.theta[1]
    }
}

/// Settings of the live (causal) stiffness estimator.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnlineStiffnessParams {
    /// Prior `[x, y, z+, z-]`. None: the twin scenario's tissue when the twin is the world (the
    /// launcher, force-synthesis and eval fill it in), else [`GENERIC_PRIOR_K_N_PER_M`].
    pub prior_k_n_per_m: Option<[f64; DIRECTIONS]>,
    /// Update k from data (false: use the prior as a fixed stiffness).
    pub adapt: bool,
    /// RLS forgetting factor per update (1 kHz, in contact only): 0.9999 remembers about 10 s of
    /// contact. Shorter memories (0.9995, 2 s ≈ one press) turn offset drift within a press (F_PSM
    /// bias drift, plastic creep) into slope: on the twin's realistic suite 0.9995 drove k_y to the
    /// then 5000 N/m clamp on a plastic retraction and put the causal C_V-K_PSM 30 % above the paper
    /// protocol; 0.9999 brings it within 14 % (`haptics eval --suite realistic`).
    pub forgetting_factor: f64,
    /// Updates only when |s| on that axis exceeds this (encoder / F_PSM noise dominates below).
    pub displacement_floor_m: f64,
    /// Lower clamp of k.
    pub k_min_n_per_m: f64,
    /// Upper clamp of k, and of the prior. The working bound is the plausible range around the
    /// prior; this only has to admit every real tissue's prior: the twin's scenario format allows
    /// tissue up to 1e5 N/m, and at 5000 a stiff phantom's own prior (e.g. 8000 N/m) was refused.
    pub k_max_n_per_m: f64,
    /// Prior standard deviation of k (how fast data overrides the preset).
    pub prior_k_std_n_per_m: f64,
    /// Prior standard deviation of the offset c.
    pub prior_offset_std_n: f64,
    /// Physically plausible range per direction: `[prior / plausible_ratio_soft, prior ·
    /// plausible_ratio]` (within `[k_min, k_max]`). A fit that reaches either end has diverged (a
    /// misdated onset, an offset drift turned into slope): that direction falls back to its
    /// prior and the command carries `STIFFNESS_FALLBACK`. The stiff side is the unsafe one (too
    /// much force on the display): a tissue 4× stiffer than its prior is not the tissue the prior
    /// describes.
    pub plausible_ratio: f64,
    /// The soft side of the plausible range (see `plausible_ratio`). Wider: tissue that yields
    /// (plastic creep, a thin layer over a cavity) reads far softer than its elastic prior, and
    /// falling back from there to the prior commands several times the real force. On the
    /// twin's realistic suite (35 % plastic demonstrations; apparent Z− stiffness down to 1/8 of
    /// the prior) 4 put online C_V-K_PSM at 0.140, 12 at 0.126 with ground-truth contact, no
    /// change on the silicone suites (`haptics eval --contact ground-truth`).
    pub plausible_ratio_soft: f64,
}

impl Default for OnlineStiffnessParams {
    fn default() -> Self {
        Self {
            prior_k_n_per_m: None,
            adapt: true,
            forgetting_factor: 0.9999,
            displacement_floor_m: 0.5e-3,
            k_min_n_per_m: 10.0,
            k_max_n_per_m: 1e5,
            prior_k_std_n_per_m: 100.0,
            prior_offset_std_n: 1.0,
            plausible_ratio: 4.0,
            plausible_ratio_soft: 12.0,
        }
    }
}

impl OnlineStiffnessParams {
    /// The prior `[x, y, z+, z-]` in use.
    pub fn prior_k(&self) -> [f64; DIRECTIONS] {
        self.prior_k_n_per_m.unwrap_or(GENERIC_PRIOR_K_N_PER_M)
    }

    /// Range checks, NaN-proof.
    pub fn validate(&self, key_prefix: &str, problems: &mut Problems) {
        problems.range(&key(key_prefix, "forgetting_factor"), self.forgetting_factor, 0.9, 1.0);
        problems.range(&key(key_prefix, "displacement_floor_m"), self.displacement_floor_m, 0.0, 0.1);
        problems.range(&key(key_prefix, "k_min_n_per_m"), self.k_min_n_per_m, 0.0, 1e6);
        problems.range(&key(key_prefix, "k_max_n_per_m"), self.k_max_n_per_m, 0.0, 1e6);
        problems.ordered(&key(key_prefix, "[k_min_n_per_m, k_max_n_per_m]"), self.k_min_n_per_m, self.k_max_n_per_m);
        problems.positive(&key(key_prefix, "prior_k_std_n_per_m"), self.prior_k_std_n_per_m);
        problems.positive(&key(key_prefix, "prior_offset_std_n"), self.prior_offset_std_n);
        problems.range(&key(key_prefix, "plausible_ratio"), self.plausible_ratio, 1.0, 1e6);
        problems.range(&key(key_prefix, "plausible_ratio_soft"), self.plausible_ratio_soft, 1.0, 1e6);
        for (d, k) in Direction::ALL.iter().zip(self.prior_k()) {
            let name = format!("prior_k_n_per_m[{}]", d.label());
            problems.range(&key(key_prefix, &name), k, self.k_min_n_per_m, self.k_max_n_per_m);
        }
    }
}

/// Causal per-direction stiffness: one [`Rls2`] per direction, updated only in contact and
/// above the displacement floor, held within a plausible range around the prior and reset to the
/// prior when it reaches an end of it. Allocation-free.
#[derive(Debug, Clone)]
pub struct OnlineStiffness {
    rls: [Rls2; DIRECTIONS],
    prior: [Rls2; DIRECTIONS],
    /// `[lo, hi]` per direction: reaching either end is divergence.
    plausible: [(f64, f64); DIRECTIONS],
    floor_m: f64,
    adapt: bool,
    updates: [u64; DIRECTIONS],
    fallbacks: [u64; DIRECTIONS],
}

impl OnlineStiffness {
    /// Starts at the prior.
    pub fn new(p: &OnlineStiffnessParams) -> Self {
        let prior_k = p.prior_k();
        let hi = p.k_max_n_per_m.max(p.k_min_n_per_m);
        let (stiff, soft) = (p.plausible_ratio.max(1.0), p.plausible_ratio_soft.max(1.0));
        let plausible = prior_k.map(|k| ((k / soft).max(p.k_min_n_per_m), (k * stiff).min(hi)));
        let std = [p.prior_k_std_n_per_m, p.prior_offset_std_n];
        let prior: [Rls2; DIRECTIONS] =
            std::array::from_fn(|d| Rls2::new([prior_k[d], 0.0], std, p.forgetting_factor, plausible[d]));
        Self {
            rls: prior,
            prior,
            plausible,
            floor_m: p.displacement_floor_m,
            adapt: p.adapt,
            updates: [0; DIRECTIONS],
            fallbacks: [0; DIRECTIONS],
        }
    }

    /// Back to the prior (e.g. a new demonstration / tissue).
    pub fn reset(&mut self) {
        self.rls = self.prior;
        self.updates = [0; DIRECTIONS];
        self.fallbacks = [0; DIRECTIONS];
    }

    /// One in-contact sample: displacement since onset `s`, measured force `f`. Returns true when
    /// a direction diverged and fell back to its prior. Hot path.
    pub fn update(&mut self, s: &[f64; 3], force_n: &[f64; 3]) -> bool {
        if !self.adapt {
            return false;
        }
        let mut fell_back = false;
        for axis in 0..3 {
            if s[axis].is_nan() || s[axis].abs() <= self.floor_m {
                continue;
            }
            if let Some(d) = Direction::of(axis, s[axis]) {
                let i = d as usize;
                self.rls[i].update(s[axis], force_n[axis]);
                self.updates[i] += 1;
                let k = self.rls[i].slope();
                let (lo, hi) = self.plausible[i];
                if k <= lo || k >= hi {
                    self.rls[i] = self.prior[i];
                    self.fallbacks[i] += 1;
                    fell_back = true;
                }
            }
        }
        fell_back
    }

    /// Current `[x, y, z+, z-]`.
    pub fn k_n_per_m(&self) -> [f64; DIRECTIONS] {
        self.rls.map(|r| r.slope())
    }

    /// Updates taken per direction since the last reset.
    pub fn updates(&self) -> [u64; DIRECTIONS] {
        self.updates
    }

    /// Fallbacks to the prior per direction since the last reset.
    pub fn fallbacks(&self) -> [u64; DIRECTIONS] {
        self.fallbacks
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// A palpation: indent along -z with lateral drift, then retract into tension.
    fn palpation(n: usize) -> Vec<[f64; 3]> {
        (0..n)
            .map(|i| {
                let t = i as f64 / n as f64 * std::f64::consts::TAU;
                [0.008 * t.sin(), 0.006 * (2.0 * t).sin(), 0.01 * (t + 0.3).sin()]
            })
            .collect()
    }

    const K_TRUE: [f64; 4] = [168.0, 182.0, 108.0, 332.0];
    const C_TRUE: [f64; 3] = [0.3, -0.2, 0.1];

    fn force(s: &[f64; 3], c: &[f64; 3]) -> [f64; 3] {
        let f = apply_stiffness(&K_TRUE, s);
        [f[0] + c[0], f[1] + c[1], f[2] + c[2]]
    }

    #[test]
    fn z_direction_splits_by_sign() {
        let k = [1.0, 2.0, 10.0, 100.0];
        assert_eq!(apply_stiffness(&k, &[1.0, 1.0, 0.5]), [1.0, 2.0, 5.0]);
        assert_eq!(apply_stiffness(&k, &[0.0, 0.0, -0.5]), [0.0, 0.0, -50.0]);
        assert_eq!(apply_stiffness(&k, &[0.0, 0.0, 0.0]), [0.0, 0.0, 0.0]);
    }

    #[test]
    fn recovers_known_stiffness_exactly_from_clean_data() {
        let s = palpation(2000);
        let f: Vec<_> = s.iter().map(|s| force(s, &C_TRUE)).collect();
        let fit = fit_directional(&s, &f, &vec![true; s.len()]);
        for d in Direction::ALL {
            let lf = fit.fits[d as usize].unwrap();
            assert!((lf.k - K_TRUE[d as usize]).abs() < 1e-6, "{} k {}", d.label(), lf.k);
            assert!((lf.c - C_TRUE[d.axis()]).abs() < 1e-9);
        }
        // Z+ and Z- saw different samples and got their own k.
        assert!(fit.fits[2].unwrap().samples > 100 && fit.fits[3].unwrap().samples > 100);
    }

    #[test]
    fn recovers_stiffness_within_tolerance_from_noisy_data() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let noise = Normal::new(0.0, 0.1).unwrap();
        let s = palpation(4000);
        let f: Vec<_> = s
            .iter()
            .map(|s| {
                let f = force(s, &C_TRUE);
                [f[0] + noise.sample(&mut rng), f[1] + noise.sample(&mut rng), f[2] + noise.sample(&mut rng)]
            })
            .collect();
        let contact: Vec<bool> = (0..s.len()).map(|_| rng.random_bool(0.9)).collect();
        let k = fit_directional(&s, &f, &contact).k_or_zero();
        for d in 0..4 {
            // 0.1 N noise over ~1–3 N swings: within 3 %.
            assert!((k[d] - K_TRUE[d]).abs() < 0.03 * K_TRUE[d], "dir {d}: {}", k[d]);
        }
    }

    #[test]
    fn degenerate_fit_is_none() {
        assert!(fit_line(&[1.0], &[2.0]).is_none());
        assert!(fit_line(&[1.0, 1.0, 1.0], &[2.0, 3.0, 4.0]).is_none());
        let fit = fit_directional(&[[0.0, 0.0, 0.01]; 3], &[[0.0; 3]; 3], &[true; 3]);
        assert!(fit.fits[3].is_none());
    }

    #[test]
    fn a_stiff_phantoms_prior_is_admitted_and_a_nan_one_is_not() {
        let stiff =
            OnlineStiffnessParams { prior_k_n_per_m: Some([3000.0, 320.0, 80.0, 8000.0]), ..Default::default() };
        let mut problems = Problems::new();
        stiff.validate("stiffness", &mut problems);
        assert!(problems.is_empty(), "{:?}", problems.into_result());
        let nan =
            OnlineStiffnessParams { prior_k_n_per_m: Some([3000.0, f64::NAN, 80.0, 8000.0]), ..Default::default() };
        let mut problems = Problems::new();
        nan.validate("stiffness", &mut problems);
        let text = format!("{:?}", problems.into_result().unwrap_err());
        assert!(text.contains("stiffness.prior_k_n_per_m[y]"), "{text}");
    }

    #[test]
    fn rls_converges_to_true_k() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let noise = Normal::new(0.0, 0.05).unwrap();
        let mut est = OnlineStiffness::new(&OnlineStiffnessParams::default());
        for _ in 0..3 {
            for s in palpation(2000) {
                let f = force(&s, &C_TRUE).map(|f| f + noise.sample(&mut rng));
                est.update(&s, &f);
            }
        }
        let k = est.k_n_per_m();
        for d in 0..4 {
            assert!((k[d] - K_TRUE[d]).abs() < 0.03 * K_TRUE[d], "dir {d}: {} vs {}", k[d], K_TRUE[d]);
        }
    }

    #[test]
    fn rls_respects_clamp_and_noise_floor() {
        let p = OnlineStiffnessParams { k_max_n_per_m: 400.0, ..Default::default() };
        let mut est = OnlineStiffness::new(&p);
        // Below the floor: nothing moves, no matter how wild the force.
        for _ in 0..1000 {
            est.update(&[0.4e-3, -0.4e-3, 0.0], &[50.0, -50.0, 50.0]);
        }
        assert_eq!(est.k_n_per_m(), p.prior_k());
        assert_eq!(est.updates(), [0; 4]);
        // True k_x 1000 N/m is beyond the clamp (400): the fit reaches it, is taken as diverged
        // and falls back to the prior, every time it gets there again.
        let mut any_fallback = false;
        for i in 0..2000 {
            let x = 0.001 + 0.01 * (i as f64 / 2000.0);
            any_fallback |= est.update(&[x, 0.0, 0.0], &[1000.0 * x, 0.0, 0.0]);
            assert!(est.k_n_per_m()[0] < 400.0);
        }
        assert!(any_fallback && est.fallbacks()[0] > 0 && est.fallbacks()[1..] == [0; 3]);
        // Within the plausible range (prior 150 → 12.5 … 600): learned, no fallback.
        let mut est = OnlineStiffness::new(&OnlineStiffnessParams::default());
        for _ in 0..3 {
            for i in 0..2000 {
                let x = 0.001 + 0.01 * (i as f64 / 2000.0);
                assert!(!est.update(&[x, 0.0, 0.0], &[450.0 * x + 0.2, 0.0, 0.0]));
            }
        }
        assert!((est.k_n_per_m()[0] - 450.0).abs() < 10.0, "{:?}", est.k_n_per_m());
        // Yielding tissue 8× softer than the prior (150 → 19 N/m) is followed down, not reset to
        // the prior: that would command 8× the real force.
        let mut est = OnlineStiffness::new(&OnlineStiffnessParams::default());
        for _ in 0..3 {
            for i in 0..2000 {
                let x = 0.001 + 0.01 * (i as f64 / 2000.0);
                assert!(!est.update(&[x, 0.0, 0.0], &[19.0 * x + 0.1, 0.0, 0.0]));
            }
        }
        assert!((est.k_n_per_m()[0] - 19.0).abs() < 3.0 && est.fallbacks() == [0; 4], "{:?}", est.k_n_per_m());
        // Non-adapting: fixed prior.
        let mut fixed = OnlineStiffness::new(&OnlineStiffnessParams { adapt: false, ..Default::default() });
        fixed.update(&[0.01, 0.01, 0.01], &[9.0, 9.0, 9.0]);
        assert_eq!(fixed.k_n_per_m(), GENERIC_PRIOR_K_N_PER_M);
    }
}
