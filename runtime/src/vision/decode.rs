//! Model outputs → numbers: DeepLabCut heatmap decoding (as DLC-Live does it,
//! `reference/dvrk.md` §6), contact activations, and the position model's input features.
//! Pure: no allocation, no I/O.

use crate::contract::{Keypoint, STEREO_KEYPOINTS};

/// Heatmap decoding parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeatmapDecoding {
    /// Network input pixels per heatmap cell.
    pub stride: f32,
    /// Scale of the locref offsets.
    pub locref_stdev: f32,
    /// Full-frame pixels per network input pixel, x and y (960 / input width, 540 / input height).
    pub scale: [f32; 2],
}

pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Why outputs cannot be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("heatmaps hold {actual} values, {keypoints} keypoints × {height} × {width} need {expected}")]
    Heatmaps { keypoints: usize, height: usize, width: usize, expected: usize, actual: usize },
    #[error("locref holds {actual} values, 2 × {keypoints} × {height} × {width} need {expected}")]
    Locref { keypoints: usize, height: usize, width: usize, expected: usize, actual: usize },
}

/// Decodes one image's heatmaps `[K, H, W]` (logits) and locref `[2K, H, W]` into `out` (K
/// keypoints, full-frame pixels). Per keypoint: the cell of the largest logit (= the largest
/// sigmoid; first on ties) gives `x = ix·stride + stride/2 + locref_x·locref_stdev` (y likewise),
/// scaled to the frame; score = sigmoid at that cell. A keypoint whose map holds no finite
/// value, or whose offsets are not finite, gets score 0 at (0, 0): never a made-up position.
pub fn decode_heatmaps(
    heatmaps: &[f32],
    locref: &[f32],
    height: usize,
    width: usize,
    p: &HeatmapDecoding,
    out: &mut [Keypoint],
) -> Result<(), DecodeError> {
    let k = out.len();
    let cells = height * width;
    if heatmaps.len() != k * cells {
        return Err(DecodeError::Heatmaps { keypoints: k, height, width, expected: k * cells, actual: heatmaps.len() });
    }
    if locref.len() != 2 * k * cells {
        return Err(DecodeError::Locref { keypoints: k, height, width, expected: 2 * k * cells, actual: locref.len() });
    }
    for (i, kp) in out.iter_mut().enumerate() {
        let map = &heatmaps[i * cells..][..cells];
        let mut best: Option<(usize, f32)> = None;
        for (cell, &v) in map.iter().enumerate() {
            if v.is_finite() && best.is_none_or(|(_, b)| v > b) {
                best = Some((cell, v));
            }
        }
        *kp = Keypoint::default();
        let Some((cell, logit)) = best else { continue };
        let (iy, ix) = (cell / width, cell % width);
        let dx = locref[2 * i * cells + cell];
        let dy = locref[(2 * i + 1) * cells + cell];
        if !(dx.is_finite() && dy.is_finite()) {
            continue;
        }
        let x = ix as f32 * p.stride + p.stride / 2.0 + dx * p.locref_stdev;
        let y = iy as f32 * p.stride + p.stride / 2.0 + dy * p.locref_stdev;
        *kp = Keypoint { u_px: x * p.scale[0], v_px: y * p.scale[1], score: sigmoid(logit) };
    }
    Ok(())
}

/// Contact probability from logits: `softmax2` (two logits, p = softmax[1]) or `sigmoid1`. None
/// for a wrong count or a non-finite result.
pub fn contact_probability(logits: &[f32], two_class: bool) -> Option<f32> {
    let p = match (two_class, logits) {
        // softmax([a, b])[1] = sigmoid(b − a), stable for large logits.
        (true, [a, b]) => sigmoid(b - a),
        (false, [a]) => sigmoid(*a),
        _ => return None,
    };
    p.is_finite().then_some(p)
}

/// The position model's input: for keypoints 0..16 (left view 0..8, then right 0..8),
/// `u / frame_width, v / frame_height`, interleaved.
pub fn position_features(
    keypoints: &[Keypoint; STEREO_KEYPOINTS],
    frame_width: f32,
    frame_height: f32,
    out: &mut [f32; 2 * STEREO_KEYPOINTS],
) {
    for (kp, pair) in keypoints.iter().zip(out.chunks_exact_mut(2)) {
        pair[0] = kp.u_px / frame_width;
        pair[1] = kp.v_px / frame_height;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: HeatmapDecoding = HeatmapDecoding { stride: 8.0, locref_stdev: 7.2801, scale: [2.0, 2.0] };

    #[test]
    fn decoding_matches_a_hand_computed_case() {
        // 2 keypoints on a 3×4 map. Keypoint 0 peaks at (ix 2, iy 1), keypoint 1 at (ix 0, iy 2).
        let (h, w) = (3, 4);
        let mut heat = vec![-4.0; 2 * h * w];
        heat[w + 2] = 2.0;
        heat[h * w + 2 * w] = 0.0;
        let mut locref = vec![9.0; 4 * h * w];
        locref[w + 2] = 0.5; // k0 x
        locref[h * w + w + 2] = -0.25; // k0 y
        locref[2 * h * w + 2 * w] = 0.0; // k1 x
        locref[3 * h * w + 2 * w] = 1.0; // k1 y
        let mut out = [Keypoint::default(); 2];
        decode_heatmaps(&heat, &locref, h, w, &P, &mut out).unwrap();
        // k0: x = 2·8 + 4 + 0.5·7.2801 = 23.64005 → 47.2801; y = 8 + 4 − 1.820025 = 10.179975 → 20.35995.
        assert!((out[0].u_px - 47.2801).abs() < 1e-4, "{out:?}");
        assert!((out[0].v_px - 20.35995).abs() < 1e-4, "{out:?}");
        assert!((out[0].score - 1.0 / (1.0 + (-2.0f32).exp())).abs() < 1e-6);
        // k1: x = 0 + 4 + 0 = 4 → 8; y = 16 + 4 + 7.2801 = 27.2801 → 54.5602; score sigmoid(0) = 0.5.
        assert!((out[1].u_px - 8.0).abs() < 1e-4 && (out[1].v_px - 54.5602).abs() < 1e-4, "{out:?}");
        assert_eq!(out[1].score, 0.5);
    }

    #[test]
    fn ties_take_the_first_cell_and_nan_is_skipped() {
        let heat = [f32::NAN, 1.0, 1.0, 0.0];
        let locref = [0.0; 8];
        let mut out = [Keypoint::default(); 1];
        decode_heatmaps(&heat, &locref, 2, 2, &P, &mut out).unwrap();
        assert_eq!((out[0].u_px, out[0].v_px), ((8.0 + 4.0) * 2.0, 4.0 * 2.0));
    }

    #[test]
    fn a_map_without_finite_values_scores_zero() {
        let heat = [f32::NAN; 4];
        let mut out = [Keypoint { u_px: 5.0, v_px: 5.0, score: 1.0 }; 1];
        decode_heatmaps(&heat, &[0.0; 8], 2, 2, &P, &mut out).unwrap();
        assert_eq!(out[0], Keypoint::default());
        let mut locref = [0.0; 8];
        locref[0] = f32::INFINITY;
        decode_heatmaps(&[1.0, 0.0, 0.0, 0.0], &locref, 2, 2, &P, &mut out).unwrap();
        assert_eq!(out[0].score, 0.0);
    }

    #[test]
    fn wrong_sizes_are_errors() {
        let mut out = [Keypoint::default(); 2];
        assert!(matches!(
            decode_heatmaps(&[0.0; 7], &[0.0; 16], 2, 2, &P, &mut out),
            Err(DecodeError::Heatmaps { .. })
        ));
        assert!(matches!(decode_heatmaps(&[0.0; 8], &[0.0; 8], 2, 2, &P, &mut out), Err(DecodeError::Locref { .. })));
    }

    #[test]
    fn contact_activations() {
        assert_eq!(contact_probability(&[0.0, 0.0], true), Some(0.5));
        let p = contact_probability(&[1.0, 3.0], true).unwrap();
        let want = 3.0f32.exp() / (1.0f32.exp() + 3.0f32.exp());
        assert!((p - want).abs() < 1e-6);
        assert!(contact_probability(&[-1000.0, 1000.0], true).unwrap() > 0.999);
        assert_eq!(contact_probability(&[0.0], false), Some(0.5));
        assert_eq!(contact_probability(&[0.0], true), None);
        assert_eq!(contact_probability(&[f32::NAN, 0.0], true), None);
    }

    #[test]
    fn position_features_are_interleaved_left_then_right() {
        let mut kps = [Keypoint::default(); STEREO_KEYPOINTS];
        for (i, k) in kps.iter_mut().enumerate() {
            *k = Keypoint { u_px: 96.0 * i as f32, v_px: 54.0 * i as f32, score: 1.0 };
        }
        let mut out = [0.0; 32];
        position_features(&kps, 960.0, 540.0, &mut out);
        assert_eq!(&out[..4], &[0.0, 0.0, 0.1, 0.1]);
        assert!(
            (out[16] - 0.8).abs() < 1e-6 && (out[17] - 0.8).abs() < 1e-6,
            "right keypoint 0 is feature 16: {out:?}"
        );
    }
}
