//! Sub-pixel stereo correspondence for one keypoint: the left view's window around the detected
//! keypoint is matched along the epipolar line in the right view (normalised cross-correlation,
//! a parabola through the best score and its neighbours).
//!
//! Why: depth comes from disparity, and with a dVRK-like 5 mm baseline at ~15 cm one pixel of
//! disparity is ~6 mm of depth. The keypoint model places each view's keypoint independently to a
//! few pixels, so the disparity of two detections is off by ~1.6 px (≈ 1 cm of depth), which
//! swamps a tool motion range of 1–2 cm. The window holds the tool's edges against the tissue,
//! which fix the disparity to a tenth of a pixel whatever the detector's error.
//!
//! Pure: no I/O, no clock; allocation only in [`StereoMatcher::new`].

use super::preprocess::View;
use super::stereo::StereoCalibration;
use crate::contract::{JAW_TIP_KEYPOINTS, KEYPOINTS_PER_VIEW, Keypoint, PIVOT_KEYPOINT, STEREO_KEYPOINTS};

/// The keypoints the tip is triangulated from (pivot, jaw middles, jaw tips).
pub const TIP_KEYPOINTS: std::ops::Range<usize> = PIVOT_KEYPOINT..KEYPOINTS_PER_VIEW;

/// The jaw tips (6, 7) lie within a few millimetres of each other in depth: when their matched
/// disparities differ by more than this (px), the worse-correlated one is a mismatch.
const MAX_JAW_DISPARITY_GAP_PX: f64 = 1.0;

/// [`match_tip_keypoints`]'s result.
#[derive(Debug, Clone, Copy)]
pub struct MatchedKeypoints {
    pub keypoints: [Keypoint; STEREO_KEYPOINTS],
    /// Of the tip keypoints confident in both views: matched, and left out (no match).
    pub matched: u8,
    pub unmatched: u8,
}

/// The keypoints with each tip keypoint confident in both views (`score ≥ min_score`) moved to
/// its matched pair: the left point on the window's pixel, the right one at the match. One that
/// cannot be matched is left out (score 0): its detected disparity is a centimetre off in depth.
/// A jaw tip whose disparity disagrees with the other's takes the better one's.
pub fn match_tip_keypoints(
    matcher: &mut StereoMatcher,
    calibration: &StereoCalibration,
    left: &View,
    right: &View,
    keypoints: &[Keypoint; STEREO_KEYPOINTS],
    min_score: f32,
) -> MatchedKeypoints {
    let mut out = MatchedKeypoints { keypoints: *keypoints, matched: 0, unmatched: 0 };
    let mut jaw_tips = [None; 2];
    for k in TIP_KEYPOINTS {
        let (l, r) = (keypoints[k], keypoints[KEYPOINTS_PER_VIEW + k]);
        if l.score < min_score || r.score < min_score {
            continue;
        }
        let left_px = [f64::from(l.u_px), f64::from(l.v_px)];
        let right_px = [f64::from(r.u_px), f64::from(r.v_px)];
        match matcher.refine(calibration, left, right, left_px, right_px) {
            Some(m) => {
                set_pair(&mut out.keypoints, k, m.left_px, m.right_px);
                if let Some(j) = JAW_TIP_KEYPOINTS.iter().position(|&t| t == k) {
                    jaw_tips[j] = Some(m);
                }
                out.matched += 1;
            }
            None => {
                out.keypoints[k].score = 0.0;
                out.unmatched += 1;
            }
        }
    }
    if let [Some(a), Some(b)] = jaw_tips {
        let offset = |m: &StereoMatch| [m.right_px[0] - m.left_px[0], m.right_px[1] - m.left_px[1]];
        let (oa, ob) = (offset(&a), offset(&b));
        if (oa[0] - ob[0]).hypot(oa[1] - ob[1]) > MAX_JAW_DISPARITY_GAP_PX {
            let [t1, t2] = JAW_TIP_KEYPOINTS;
            let (k, worse, better) = if a.correlation < b.correlation { (t1, a, ob) } else { (t2, b, oa) };
            let right = [worse.left_px[0] + better[0], worse.left_px[1] + better[1]];
            set_pair(&mut out.keypoints, k, worse.left_px, right);
        }
    }
    out
}

fn set_pair(kp: &mut [Keypoint; STEREO_KEYPOINTS], k: usize, left_px: [f64; 2], right_px: [f64; 2]) {
    [kp[k].u_px, kp[k].v_px] = left_px.map(|v| v as f32);
    let r = &mut kp[KEYPOINTS_PER_VIEW + k];
    [r.u_px, r.v_px] = right_px.map(|v| v as f32);
}

/// Parameters (config `[vision.position.matching]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatchParams {
    /// The window is `(2·half_window_px + 1)²` pixels.
    pub half_window_px: usize,
    /// Searched ± this many pixels along the epipolar line around the right view's detection.
    pub search_px: usize,
    /// Below this correlation the match is refused.
    pub min_correlation: f64,
}

/// A match: the left pixel the window was centred on and its right-view correspondence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoMatch {
    pub left_px: [f64; 2],
    pub right_px: [f64; 2],
    pub correlation: f64,
}

/// The matcher and its window buffer.
#[derive(Debug, Clone)]
pub struct StereoMatcher {
    params: MatchParams,
    /// The left window, zero-mean grey.
    window: Vec<f64>,
    /// Correlation per search step.
    scores: Vec<f64>,
    /// The right view's grey levels around the search (row-major, sized for any line direction).
    region: Vec<f64>,
}

/// Windows whose grey-level spread (root of the summed squared deviations) is below this are
/// flat: nothing to match.
const MIN_WINDOW_CONTRAST: f64 = 1.0;

fn grey(view: &View, x: usize, y: usize) -> f64 {
    let i = y * view.row_stride + 3 * x;
    match view.pixels.get(i..i + 3) {
        Some(p) => (f64::from(p[0]) + f64::from(p[1]) + f64::from(p[2])) / 3.0,
        None => 0.0,
    }
}

impl StereoMatcher {
    pub fn new(params: MatchParams) -> Self {
        let side = 2 * params.half_window_px + 1;
        let region_side = side + 2 * params.search_px + 4;
        Self {
            params,
            window: vec![0.0; side * side],
            scores: vec![0.0; 2 * params.search_px + 1],
            region: vec![0.0; region_side * region_side],
        }
    }

    /// The right-view point seen at `left_px`, searched within ± `search_px` of `right_guess_px`
    /// (projected onto the epipolar line). None when a window leaves a view, the left window is
    /// flat, the best score is at the search's edge (the true match may lie outside) or below
    /// `min_correlation`.
    pub fn refine(
        &mut self,
        calibration: &StereoCalibration,
        left: &View,
        right: &View,
        left_px: [f64; 2],
        right_guess_px: [f64; 2],
    ) -> Option<StereoMatch> {
        let h = self.params.half_window_px as f64;
        let (cu, cv) = (left_px[0].round(), left_px[1].round());
        let inside = |view: &View, u: f64, v: f64| {
            u - h >= 0.0 && v - h >= 0.0 && u + h + 1.0 < view.width as f64 && v + h + 1.0 < view.height as f64
        };
        if !(cu.is_finite() && cv.is_finite() && inside(left, cu, cv)) {
            return None;
        }
        let half = self.params.half_window_px as isize;
        let (cx, cy) = (cu as isize, cv as isize);
        let mut i = 0;
        for dy in -half..=half {
            for dx in -half..=half {
                self.window[i] = grey(left, (cx + dx) as usize, (cy + dy) as usize);
                i += 1;
            }
        }
        let mean = self.window.iter().sum::<f64>() / self.window.len() as f64;
        self.window.iter_mut().for_each(|g| *g -= mean);
        let window_norm = self.window.iter().map(|g| g * g).sum::<f64>().sqrt();
        if window_norm < MIN_WINDOW_CONTRAST {
            return None;
        }

        let (origin, dir) = calibration.epipolar_line([cu, cv])?;
        let along = |p: [f64; 2]| (p[0] - origin[0]) * dir[0] + (p[1] - origin[1]) * dir[1];
        let s0 = along(right_guess_px).round();
        if !s0.is_finite() {
            return None;
        }
        let at = |s: f64| [origin[0] + dir[0] * s, origin[1] + dir[1] * s];
        let search = self.params.search_px as isize;
        // The right view's grey levels over every candidate window, converted once.
        let (first, last) = (at(s0 - search as f64), at(s0 + search as f64));
        let x0 = first[0].min(last[0]).floor() - h;
        let y0 = first[1].min(last[1]).floor() - h;
        let x1 = first[0].max(last[0]).ceil() + h + 1.0;
        let y1 = first[1].max(last[1]).ceil() + h + 1.0;
        if !(x0 >= 0.0 && y0 >= 0.0 && x1 < right.width as f64 && y1 < right.height as f64) {
            return None;
        }
        let (rx, ry) = (x0 as usize, y0 as usize);
        let (rw, rh) = (x1 as usize - rx + 1, y1 as usize - ry + 1);
        if rw * rh > self.region.len() {
            return None;
        }
        for y in 0..rh {
            for x in 0..rw {
                self.region[y * rw + x] = grey(right, rx + x, ry + y);
            }
        }
        let region = &self.region;
        let grey_at = |x: f64, y: f64| {
            let (fx, fy) = (x - x.floor(), y - y.floor());
            let i = (y.floor() as usize - ry) * rw + (x.floor() as usize - rx);
            let top = region[i] * (1.0 - fx) + region[i + 1] * fx;
            let bottom = region[i + rw] * (1.0 - fx) + region[i + rw + 1] * fx;
            top * (1.0 - fy) + bottom * fy
        };
        for (k, step) in (-search..=search).enumerate() {
            let [u, v] = at(s0 + step as f64);
            let (mut sum, mut sum_sq, mut cross) = (0.0, 0.0, 0.0);
            let mut i = 0;
            for dy in -half..=half {
                for dx in -half..=half {
                    let g = grey_at(u + dx as f64, v + dy as f64);
                    sum += g;
                    sum_sq += g * g;
                    cross += g * self.window[i];
                    i += 1;
                }
            }
            let n = self.window.len() as f64;
            // Σ (g − ḡ)·w = Σ g·w because w is zero-mean.
            let spread = (sum_sq - sum * sum / n).max(0.0).sqrt();
            self.scores[k] = if spread < MIN_WINDOW_CONTRAST { -1.0 } else { cross / (window_norm * spread) };
        }
        let (best, &score) = self.scores.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
        let weak = score.is_nan() || score < self.params.min_correlation;
        if best == 0 || best + 1 == self.scores.len() || weak {
            return None;
        }
        let (a, b, c) = (self.scores[best - 1], score, self.scores[best + 1]);
        let curvature = a - 2.0 * b + c;
        let offset = if curvature < 0.0 { (0.5 * (a - c) / curvature).clamp(-0.5, 0.5) } else { 0.0 };
        let s = s0 + (best as isize - search) as f64 + offset;
        Some(StereoMatch { left_px: [cu, cv], right_px: at(s), correlation: score })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::stereo::tests::rig;

    /// A textured background (smooth stripes) with a dark bar whose left edge is at `edge_u`
    /// (sub-pixel, area-antialiased).
    fn image(edge_u: f64, background_shift: f64) -> Vec<u8> {
        let (w, h) = (960, 540);
        let mut px = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let xf = x as f64;
                let bg = 150.0 + 20.0 * ((xf + background_shift) * 0.21).sin() + 10.0 * (y as f64 * 0.13).cos();
                let cover = ((xf + 1.0 - edge_u).clamp(0.0, 1.0)) * f64::from(u8::from(xf < edge_u + 40.0));
                let g = bg * (1.0 - cover) + 20.0 * cover;
                px[(y * w + x) * 3..][..3].fill(g.round() as u8);
            }
        }
        px
    }

    fn view(px: &[u8]) -> View<'_> {
        View { pixels: px, width: 960, height: 540, row_stride: 960 * 3 }
    }

    const PARAMS: MatchParams = MatchParams { half_window_px: 12, search_px: 8, min_correlation: 0.8 };

    #[test]
    fn the_match_recovers_a_sub_pixel_disparity_from_a_poor_guess() {
        let cal = rig();
        let (l, r) = (image(500.0, 0.0), image(475.3, 26.0));
        let mut m = StereoMatcher::new(PARAMS);
        // The left keypoint 2 px off the edge, the right guess 3 px off the truth.
        let got = m.refine(&cal, &view(&l), &view(&r), [502.2, 300.0], [480.0, 300.4]).unwrap();
        let disparity = got.left_px[0] - got.right_px[0];
        assert!((disparity - 24.7).abs() < 0.15, "{got:?}");
        assert!((got.right_px[1] - 300.0).abs() < 1e-9, "on the epipolar line: {got:?}");
    }

    #[test]
    fn a_flat_window_or_one_at_the_border_gives_no_match() {
        let cal = rig();
        let flat = vec![128u8; 960 * 540 * 3];
        let mut m = StereoMatcher::new(PARAMS);
        assert_eq!(m.refine(&cal, &view(&flat), &view(&flat), [500.0, 300.0], [475.0, 300.0]), None);
        let (l, r) = (image(500.0, 0.0), image(475.3, 26.0));
        assert_eq!(m.refine(&cal, &view(&l), &view(&r), [5.0, 300.0], [475.0, 300.0]), None);
        assert_eq!(m.refine(&cal, &view(&l), &view(&r), [f64::NAN, 300.0], [475.0, 300.0]), None);
    }

    #[test]
    fn a_match_outside_the_search_is_refused() {
        let cal = rig();
        let (l, r) = (image(500.0, 0.0), image(475.3, 26.0));
        let mut m = StereoMatcher::new(PARAMS);
        // A guess 20 px away: the best score sits at the search's edge.
        assert_eq!(m.refine(&cal, &view(&l), &view(&r), [502.0, 300.0], [455.0, 300.0]), None);
    }
}
