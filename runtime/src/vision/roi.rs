//! Keypoints on a region of interest: after a frame whose keypoints were confident, the next
//! frame's keypoint model runs on a fixed-size region of each view centred on where the tool was
//! (a fraction of the full frame's pixels), and only to acquire or re-acquire the tool — at the
//! start, when a view has too few confident keypoints, and at least every `full_frame_every`
//! frames — on the whole view. Pure: no I/O, no clock, no allocation.
//!
//! The keypoint network is fully convolutional (stride 8), so the same weights run on the
//! smaller input when the model file leaves its spatial dims dynamic
//! (`models/make_spatial_dynamic.py`). Regions start on multiples of `stride × downscale` frame
//! pixels so the heatmap grid stays aligned with the full frame's, as in training (random crops
//! at multiples of 8 input pixels).

use super::preprocess::View;
use crate::contract::Keypoint;
use crate::validate::Problems;
use serde::Deserialize;

/// `[vision.roi]`: present = keypoints on a region of interest after acquisition.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RoiConfig {
    /// Region `[height, width]` in keypoint-model input pixels (each a multiple of the model's
    /// stride); frame pixels are these × the downscale factor (frame / `models.keypoints.size`).
    pub size: [usize; 2],
    /// A full frame at least every this many frames, whatever the tracking says (0: only to
    /// acquire and re-acquire).
    pub full_frame_every: u32,
    /// A view with fewer keypoints at or above `vision.min_keypoint_score` is lost: the next
    /// frame runs on the full frame.
    pub min_confident_keypoints: usize,
}

impl Default for RoiConfig {
    fn default() -> Self {
        Self { size: [144, 256], full_frame_every: 30, min_confident_keypoints: 3 }
    }
}

impl RoiConfig {
    /// Checks against the keypoint model's full-frame input `[height, width]` and stride.
    pub fn validate(
        &self,
        key: &str,
        model_size: [usize; 2],
        stride: f64,
        keypoints_per_view: usize,
        p: &mut Problems,
    ) {
        let [h, w] = self.size;
        let stride = stride.max(1.0) as usize;
        if h == 0
            || w == 0
            || !h.is_multiple_of(stride)
            || !w.is_multiple_of(stride)
            || h > model_size[0]
            || w > model_size[1]
        {
            p.push(
                format!("{key}.size"),
                format!(
                    "[{h}, {w}] must be multiples of the keypoint model's stride {stride} and at most its input [{}, {}], e.g. [144, 256]",
                    model_size[0], model_size[1]
                ),
            );
        }
        p.count(&format!("{key}.full_frame_every"), u64::from(self.full_frame_every), 0, 1_000_000);
        p.count(
            &format!("{key}.min_confident_keypoints"),
            self.min_confident_keypoints as u64,
            1,
            keypoints_per_view as u64,
        );
    }
}

/// What the tracker needs, in frame pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RoiParams {
    /// Region `[height, width]` in model input pixels.
    pub size: [usize; 2],
    /// Frame pixels per model input pixel `[rows, columns]` (integers, as the area downscale).
    pub downscale: [usize; 2],
    /// Region origins are multiples of this many frame pixels `[rows, columns]` (model stride ×
    /// downscale).
    pub align_px: [usize; 2],
    pub full_frame_every: u32,
    pub min_confident: usize,
}

/// A region of a view, in frame pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Rect {
    pub x0: usize,
    pub y0: usize,
    pub width: usize,
    pub height: usize,
}

/// The part of `view` inside `rect` (which must lie inside the view), without copying.
pub fn sub_view<'a>(view: &View<'a>, rect: &Rect) -> View<'a> {
    let start = (rect.y0 * view.row_stride + rect.x0 * 3).min(view.pixels.len());
    View { pixels: &view.pixels[start..], width: rect.width, height: rect.height, row_stride: view.row_stride }
}

/// Moves keypoints decoded in a region's coordinates into the frame's.
pub fn shift(keypoints: &mut [Keypoint], rect: &Rect) {
    for k in keypoints {
        k.u_px += rect.x0 as f32;
        k.v_px += rect.y0 as f32;
    }
}

/// Where the tool was, per view, and how long since the last full frame.
#[derive(Debug, Clone)]
pub struct RoiTracker {
    params: RoiParams,
    /// Centre of the confident keypoints of the last frame, per view (frame pixels).
    centres: Option<[(f32, f32); 2]>,
    regions_since_full: u32,
}

impl RoiTracker {
    pub fn new(params: RoiParams) -> Self {
        Self { params, centres: None, regions_since_full: 0 }
    }

    pub fn params(&self) -> &RoiParams {
        &self.params
    }

    /// The regions (left, right) the next frame's keypoints run on, or None for the full frame
    /// (nothing tracked, a full frame is due, or the region does not fit in the view).
    pub fn plan(&self, width: usize, height: usize) -> Option<[Rect; 2]> {
        let centres = self.centres?;
        let every = self.params.full_frame_every;
        if every > 0 && self.regions_since_full + 1 >= every {
            return None;
        }
        let [down_y, down_x] = self.params.downscale;
        let (rw, rh) = (self.params.size[1] * down_x, self.params.size[0] * down_y);
        if rw > width || rh > height {
            return None;
        }
        let place = |centre: f32, extent: usize, limit: usize, align: usize| -> usize {
            let align = align.max(1);
            let highest = (limit - extent) / align * align;
            let wanted = (centre - extent as f32 / 2.0).max(0.0);
            // Nearest aligned origin, kept inside the view.
            let origin = ((wanted / align as f32).round() as usize) * align;
            origin.min(highest)
        };
        let [align_y, align_x] = self.params.align_px;
        Some(centres.map(|(u, v)| Rect {
            x0: place(u, rw, width, align_x),
            y0: place(v, rh, height, align_y),
            width: rw,
            height: rh,
        }))
    }

    /// Takes a frame's keypoints (left view's `per_view` first, then the right's): confident
    /// ones re-centre each view's region; a view with too few loses the tool (full frame next).
    /// `from_region` says whether these came from a region.
    pub fn update(&mut self, keypoints: &[Keypoint], per_view: usize, floor: f32, from_region: bool) {
        self.regions_since_full = if from_region { self.regions_since_full + 1 } else { 0 };
        let mut centres = [(0.0, 0.0); 2];
        for (view, centre) in centres.iter_mut().enumerate() {
            let Some(view_keypoints) = keypoints.get(view * per_view..(view + 1) * per_view) else {
                self.centres = None;
                return;
            };
            let (mut lo, mut hi, mut n) = ((f32::MAX, f32::MAX), (f32::MIN, f32::MIN), 0usize);
            for k in view_keypoints.iter().filter(|k| k.score >= floor && k.u_px.is_finite() && k.v_px.is_finite()) {
                lo = (lo.0.min(k.u_px), lo.1.min(k.v_px));
                hi = (hi.0.max(k.u_px), hi.1.max(k.v_px));
                n += 1;
            }
            if n < self.params.min_confident.max(1) {
                self.centres = None;
                return;
            }
            *centre = ((lo.0 + hi.0) / 2.0, (lo.1 + hi.1) / 2.0);
        }
        self.centres = Some(centres);
    }

    /// Forgets the tool (e.g. a new scene): the next frame is a full frame.
    pub fn reset(&mut self) {
        self.centres = None;
        self.regions_since_full = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(every: u32) -> RoiParams {
        RoiParams { size: [144, 256], downscale: [2, 2], align_px: [16, 16], full_frame_every: every, min_confident: 3 }
    }

    /// 8 keypoints per view: the first `confident` at score 0.8 around (u, v), the rest at 0.1.
    fn keypoints(left: (f32, f32), right: (f32, f32), confident: usize) -> Vec<Keypoint> {
        let mut out = Vec::new();
        for (u, v) in [left, right] {
            for i in 0..8 {
                let score = if i < confident { 0.8 } else { 0.1 };
                // Spread ±20 px so the bounding-box centre is (u, v); low-score ones far away.
                let d = if i % 2 == 0 { -20.0 } else { 20.0 };
                let (ku, kv) = if i < confident { (u + d, v - d) } else { (5.0, 5.0) };
                out.push(Keypoint { u_px: ku, v_px: kv, score });
            }
        }
        out
    }

    #[test]
    fn full_frame_until_acquired_then_aligned_regions_around_the_tool() {
        let mut t = RoiTracker::new(params(0));
        assert_eq!(t.plan(960, 540), None, "nothing tracked yet");
        t.update(&keypoints((480.0, 270.0), (300.0, 100.0), 4), 8, 0.5, false);
        let [l, r] = t.plan(960, 540).unwrap();
        assert_eq!((l.width, l.height), (512, 288));
        // Left: centre 480 → origin 224 (a multiple of 16), 270 − 144 = 126 → 128.
        assert_eq!((l.x0, l.y0), (224, 128));
        // Right: 300 − 256 = 44 → 48; 100 − 144 < 0 → 0.
        assert_eq!((r.x0, r.y0), (48, 0));
        for rect in [l, r] {
            assert_eq!(rect.x0 % 16, 0);
            assert_eq!(rect.y0 % 16, 0);
        }
    }

    #[test]
    fn regions_stay_inside_the_view_at_its_edges() {
        let mut t = RoiTracker::new(params(0));
        t.update(&keypoints((955.0, 535.0), (2.0, 538.0), 8), 8, 0.5, false);
        let [l, r] = t.plan(960, 540).unwrap();
        assert!(l.x0 + l.width <= 960 && l.y0 + l.height <= 540, "{l:?}");
        assert!(r.x0 + r.width <= 960 && r.y0 + r.height <= 540, "{r:?}");
        assert_eq!((l.x0, r.x0), (448, 0));
        // 540 − 288 = 252: the highest aligned origin is 240.
        assert_eq!((l.y0, r.y0), (240, 240));
    }

    #[test]
    fn a_view_with_too_few_confident_keypoints_reacquires_on_the_full_frame() {
        let mut t = RoiTracker::new(params(0));
        t.update(&keypoints((480.0, 270.0), (480.0, 270.0), 4), 8, 0.5, false);
        assert!(t.plan(960, 540).is_some());
        // Right view has 2 confident keypoints, fewer than 3.
        t.update(&keypoints((480.0, 270.0), (480.0, 270.0), 2), 8, 0.5, true);
        assert_eq!(t.plan(960, 540), None);
        t.update(&keypoints((400.0, 200.0), (400.0, 200.0), 3), 8, 0.5, false);
        assert!(t.plan(960, 540).is_some(), "re-acquired by the full frame");
    }

    #[test]
    fn non_finite_keypoints_do_not_count_as_confident() {
        let mut t = RoiTracker::new(params(0));
        let mut k = keypoints((480.0, 270.0), (480.0, 270.0), 3);
        k[0].u_px = f32::NAN;
        t.update(&k, 8, 0.5, false);
        assert_eq!(t.plan(960, 540), None);
    }

    #[test]
    fn a_full_frame_is_due_every_n_frames() {
        let mut t = RoiTracker::new(params(3));
        let k = keypoints((480.0, 270.0), (480.0, 270.0), 4);
        t.update(&k, 8, 0.5, false);
        let mut pattern = Vec::new();
        for _ in 0..7 {
            let region = t.plan(960, 540).is_some();
            pattern.push(region);
            t.update(&k, 8, 0.5, region);
        }
        // Full, then region, region, full, region, region, full, …
        assert_eq!(pattern, [true, true, false, true, true, false, true]);
    }

    #[test]
    fn a_region_larger_than_the_view_falls_back_to_the_full_frame() {
        let mut t = RoiTracker::new(params(0));
        t.update(&keypoints((100.0, 100.0), (100.0, 100.0), 4), 8, 0.5, false);
        assert_eq!(t.plan(480, 270), None);
    }

    #[test]
    fn sub_view_and_shift_address_the_same_pixels() {
        // 4×3 view, 3 bytes per pixel, stride 12; pixel (x, y) holds 10·y + x.
        let pixels: Vec<u8> = (0..3).flat_map(|y| (0..4).flat_map(move |x| [10 * y + x; 3])).collect();
        let view = View { pixels: &pixels, width: 4, height: 3, row_stride: 12 };
        let rect = Rect { x0: 2, y0: 1, width: 2, height: 2 };
        let sub = sub_view(&view, &rect);
        assert_eq!(sub.pixels[0], 12);
        assert_eq!(sub.pixels[sub.row_stride + 3], 23);
        let mut k = [Keypoint { u_px: 1.0, v_px: 0.5, score: 0.9 }];
        shift(&mut k, &rect);
        assert_eq!((k[0].u_px, k[0].v_px), (3.0, 1.5));
    }

    #[test]
    fn config_errors_name_the_key() {
        let bad = RoiConfig { size: [140, 256], full_frame_every: 30, min_confident_keypoints: 0 };
        let mut p = Problems::new();
        bad.validate("vision.roi", [270, 480], 8.0, 8, &mut p);
        let keys: Vec<String> = p.into_result().unwrap_err().into_iter().map(|p| p.key).collect();
        assert_eq!(keys, ["vision.roi.size", "vision.roi.min_confident_keypoints"]);
        let mut ok = Problems::new();
        RoiConfig::default().validate("vision.roi", [270, 480], 8.0, 8, &mut ok);
        assert!(ok.is_empty());
    }
}
