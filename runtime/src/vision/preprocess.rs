//! Image → network input: area downscale of a whole view, and the contact crop. Both write
//! planar float32 (NCHW, channels R, G, B) straight into the caller's preallocated tensor buffer.
//! Pure: no allocation, no I/O.

/// Per-channel `(x / 255 − mean) / std`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normalisation {
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl Normalisation {
    /// ImageNet statistics (torchvision's), after /255.
    pub const IMAGENET: Self = Self { mean: [0.485, 0.456, 0.406], std: [0.229, 0.224, 0.225] };
    /// Plain `x / 255`.
    pub const UNIT: Self = Self { mean: [0.0; 3], std: [1.0; 3] };

    /// `(scale, offset)` per channel so that `value = sum_of_n_bytes · scale + offset`.
    fn affine(&self, n: usize) -> [(f32, f32); 3] {
        std::array::from_fn(|c| (1.0 / (255.0 * n as f32 * self.std[c]), -self.mean[c] / self.std[c]))
    }

    /// The normalised value of one byte of channel `c`.
    pub fn apply(&self, c: usize, byte: u8) -> f32 {
        (byte as f32 / 255.0 - self.mean[c]) / self.std[c]
    }
}

/// One RGB8 view in memory: `height` rows of `row_stride` bytes, `width` pixels used per row.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    pub pixels: &'a [u8],
    pub width: usize,
    pub height: usize,
    pub row_stride: usize,
}

/// Why an image cannot be preprocessed (a caller error: sizes are checked once at set-up).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PreprocessError {
    #[error("view of {width}×{height} (stride {row_stride}) does not fit its {len} bytes")]
    ViewBytes { width: usize, height: usize, row_stride: usize, len: usize },
    #[error("{width}×{height} cannot be area-downscaled to {out_width}×{out_height} by an integer factor")]
    Factor { width: usize, height: usize, out_width: usize, out_height: usize },
    #[error("output buffer holds {actual} values, {expected} needed")]
    Output { expected: usize, actual: usize },
    #[error("crop {crop_width}×{crop_height} does not fit in a {width}×{height} view")]
    CropSize { crop_width: usize, crop_height: usize, width: usize, height: usize },
}

impl View<'_> {
    fn check(&self) -> Result<(), PreprocessError> {
        let fits = self.row_stride >= self.width * 3
            && self
                .height
                .checked_mul(self.row_stride)
                .is_some_and(|n| n <= self.pixels.len() + self.row_stride - self.width * 3);
        if self.width == 0 || self.height == 0 || !fits {
            return Err(PreprocessError::ViewBytes {
                width: self.width,
                height: self.height,
                row_stride: self.row_stride,
                len: self.pixels.len(),
            });
        }
        Ok(())
    }
}

/// Area-downscales `view` to `out_w × out_h` (each output pixel the mean of an `fx × fy` block,
/// integer factors) and normalises it into `out` (3 planes of `out_h × out_w`).
pub fn downscale_into(
    view: &View<'_>,
    out_w: usize,
    out_h: usize,
    norm: &Normalisation,
    out: &mut [f32],
) -> Result<(), PreprocessError> {
    view.check()?;
    if out_w == 0 || out_h == 0 || !view.width.is_multiple_of(out_w) || !view.height.is_multiple_of(out_h) {
        return Err(PreprocessError::Factor {
            width: view.width,
            height: view.height,
            out_width: out_w,
            out_height: out_h,
        });
    }
    let plane = out_w * out_h;
    if out.len() != 3 * plane {
        return Err(PreprocessError::Output { expected: 3 * plane, actual: out.len() });
    }
    let (fx, fy) = (view.width / out_w, view.height / out_h);
    let affine = norm.affine(fx * fy);
    let (r_plane, rest) = out.split_at_mut(plane);
    let (g_plane, b_plane) = rest.split_at_mut(plane);
    if (fx, fy) == (2, 2) {
        // The contract's case (960×540 → 480×270): two rows at a time, six bytes per output pixel.
        for oy in 0..out_h {
            let top = &view.pixels[2 * oy * view.row_stride..][..out_w * 6];
            let bottom = &view.pixels[(2 * oy + 1) * view.row_stride..][..out_w * 6];
            let o = oy * out_w;
            let (r_row, g_row, b_row) =
                (&mut r_plane[o..o + out_w], &mut g_plane[o..o + out_w], &mut b_plane[o..o + out_w]);
            for (ox, (t, b)) in top.chunks_exact(6).zip(bottom.chunks_exact(6)).enumerate() {
                let sum = |c: usize| (t[c] as u32 + t[c + 3] as u32 + b[c] as u32 + b[c + 3] as u32) as f32;
                r_row[ox] = sum(0) * affine[0].0 + affine[0].1;
                g_row[ox] = sum(1) * affine[1].0 + affine[1].1;
                b_row[ox] = sum(2) * affine[2].0 + affine[2].1;
            }
        }
        return Ok(());
    }
    for oy in 0..out_h {
        let rows = &view.pixels[oy * fy * view.row_stride..];
        let (r_row, g_row, b_row) = (
            &mut r_plane[oy * out_w..][..out_w],
            &mut g_plane[oy * out_w..][..out_w],
            &mut b_plane[oy * out_w..][..out_w],
        );
        for ox in 0..out_w {
            let (mut r, mut g, mut b) = (0u32, 0u32, 0u32);
            for dy in 0..fy {
                let px = &rows[dy * view.row_stride + ox * fx * 3..][..fx * 3];
                for p in px.chunks_exact(3) {
                    r += p[0] as u32;
                    g += p[1] as u32;
                    b += p[2] as u32;
                }
            }
            r_row[ox] = r as f32 * affine[0].0 + affine[0].1;
            g_row[ox] = g as f32 * affine[1].0 + affine[1].1;
            b_row[ox] = b as f32 * affine[2].0 + affine[2].1;
        }
    }
    Ok(())
}

/// Top-left corner of the crop taken by [`crop_into`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CropRect {
    pub x: usize,
    pub y: usize,
    pub width: usize,
    pub height: usize,
}

/// The `width × height` rectangle centred on `(u, v)` (pixels), moved
/// inside a `view_w × view_h` image where it would cross a border. A non-finite centre gives the
/// image centre (the caller flags such a frame invalid anyway).
pub fn crop_rect(u: f32, v: f32, width: usize, height: usize, view_w: usize, view_h: usize) -> CropRect {
    let place = |centre: f32, size: usize, limit: usize| -> usize {
        let max = limit.saturating_sub(size);
        if !centre.is_finite() {
            return max / 2;
        }
        // floor(centre + 0.5) − size / 2 (integer half), clamped: the training pipeline's rule
        // (`models/common.py::crop_origin`), so a crop matches its training crops to the pixel.
        let start = (centre + 0.5).floor() as i64 - (size / 2) as i64;
        start.clamp(0, max as i64) as usize
    };
    CropRect { x: place(u, width, view_w), y: place(v, height, view_h), width, height }
}

/// Copies `rect` of `view` normalised into `out` (3 planes of `rect.height × rect.width`).
pub fn crop_into(
    view: &View<'_>,
    rect: CropRect,
    norm: &Normalisation,
    out: &mut [f32],
) -> Result<(), PreprocessError> {
    view.check()?;
    if rect.x + rect.width > view.width || rect.y + rect.height > view.height {
        return Err(PreprocessError::CropSize {
            crop_width: rect.width,
            crop_height: rect.height,
            width: view.width,
            height: view.height,
        });
    }
    let plane = rect.width * rect.height;
    if out.len() != 3 * plane {
        return Err(PreprocessError::Output { expected: 3 * plane, actual: out.len() });
    }
    let affine = norm.affine(1);
    let (r_plane, rest) = out.split_at_mut(plane);
    let (g_plane, b_plane) = rest.split_at_mut(plane);
    for row in 0..rect.height {
        let src = &view.pixels[(rect.y + row) * view.row_stride + rect.x * 3..][..rect.width * 3];
        let o = row * rect.width;
        for (i, p) in src.chunks_exact(3).enumerate() {
            r_plane[o + i] = p[0] as f32 * affine[0].0 + affine[0].1;
            g_plane[o + i] = p[1] as f32 * affine[1].0 + affine[1].1;
            b_plane[o + i] = p[2] as f32 * affine[2].0 + affine[2].1;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(w: usize, h: usize, f: impl Fn(usize, usize, usize) -> u8) -> Vec<u8> {
        let mut px = vec![0; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    px[(y * w + x) * 3 + c] = f(x, y, c);
                }
            }
        }
        px
    }

    #[test]
    fn downscale_averages_blocks_and_normalises() {
        // 4×2 image → 2×1: each output pixel averages a 2×2 block.
        let px = image(4, 2, |x, y, c| (10 * x + 100 * y + c) as u8);
        let view = View { pixels: &px, width: 4, height: 2, row_stride: 12 };
        let mut out = vec![0.0; 6];
        downscale_into(&view, 2, 1, &Normalisation::UNIT, &mut out).unwrap();
        // Block (0..2, 0..2), channel 0: (0 + 10 + 100 + 110) / 4 = 55.
        let want = [55.0, 75.0, 56.0, 76.0, 57.0, 77.0].map(|v: f32| v / 255.0);
        for (o, w) in out.iter().zip(want) {
            assert!((o - w).abs() < 1e-6, "{out:?}");
        }
        downscale_into(&view, 2, 1, &Normalisation::IMAGENET, &mut out).unwrap();
        let r = (55.0 / 255.0 - 0.485) / 0.229;
        let b = (77.0 / 255.0 - 0.406) / 0.225;
        assert!((out[0] - r).abs() < 1e-5 && (out[5] - b).abs() < 1e-5, "{out:?}");
    }

    #[test]
    fn the_2x2_path_matches_the_general_one() {
        // 8×4 → 4×2 takes the 2×2 path; the same image padded to 8×6 → 4×3 (factor 2) too, so
        // compare against the block means computed here.
        let px = image(8, 4, |x, y, c| ((x * 37 + y * 91 + c * 53) % 256) as u8);
        let view = View { pixels: &px, width: 8, height: 4, row_stride: 24 };
        let mut out = vec![0.0; 3 * 4 * 2];
        downscale_into(&view, 4, 2, &Normalisation::IMAGENET, &mut out).unwrap();
        for c in 0..3 {
            for oy in 0..2 {
                for ox in 0..4 {
                    let sum: u32 = [(0, 0), (1, 0), (0, 1), (1, 1)]
                        .iter()
                        .map(|(dx, dy)| px[((2 * oy + dy) * 8 + 2 * ox + dx) * 3 + c] as u32)
                        .sum();
                    let want =
                        (sum as f32 / 4.0 / 255.0 - Normalisation::IMAGENET.mean[c]) / Normalisation::IMAGENET.std[c];
                    assert!((out[c * 8 + oy * 4 + ox] - want).abs() < 1e-5);
                }
            }
        }
        // And a 4×4 block (factor 4) through the general path.
        let mut one = vec![0.0; 3 * 2];
        downscale_into(&view, 2, 1, &Normalisation::UNIT, &mut one).unwrap();
        let sum: u32 = (0..4).flat_map(|y| (0..4).map(move |x| (x, y))).map(|(x, y)| px[(y * 8 + x) * 3] as u32).sum();
        assert!((one[0] - sum as f32 / 16.0 / 255.0).abs() < 1e-6);
    }

    #[test]
    fn downscale_honours_the_row_stride() {
        // 2×2 image with 2 bytes of padding per row → 1×1.
        let px = [10, 20, 30, 30, 40, 50, 0, 0, 50, 60, 70, 70, 80, 90, 0, 0];
        let view = View { pixels: &px, width: 2, height: 2, row_stride: 8 };
        let mut out = [0.0; 3];
        downscale_into(&view, 1, 1, &Normalisation::UNIT, &mut out).unwrap();
        assert_eq!(out.map(|v| (v * 255.0).round()), [40.0, 50.0, 60.0]);
    }

    #[test]
    fn downscale_rejects_bad_sizes() {
        let px = image(4, 2, |_, _, _| 0);
        let view = View { pixels: &px, width: 4, height: 2, row_stride: 12 };
        assert!(matches!(
            downscale_into(&view, 3, 1, &Normalisation::UNIT, &mut [0.0; 9]),
            Err(PreprocessError::Factor { .. })
        ));
        assert!(matches!(
            downscale_into(&view, 2, 1, &Normalisation::UNIT, &mut [0.0; 5]),
            Err(PreprocessError::Output { .. })
        ));
        let short = View { pixels: &px[..20], width: 4, height: 2, row_stride: 12 };
        assert!(matches!(
            downscale_into(&short, 2, 1, &Normalisation::UNIT, &mut [0.0; 6]),
            Err(PreprocessError::ViewBytes { .. })
        ));
    }

    #[test]
    fn the_crop_is_centred_and_clamped_at_every_border() {
        let r = |u, v| crop_rect(u, v, 234, 234, 960, 540);
        assert_eq!((r(480.0, 270.0).x, r(480.0, 270.0).y), (363, 153));
        assert_eq!((r(10.0, 5.0).x, r(10.0, 5.0).y), (0, 0), "top-left");
        assert_eq!((r(-50.0, -9.0).x, r(-50.0, -9.0).y), (0, 0), "outside top-left");
        assert_eq!((r(950.0, 535.0).x, r(950.0, 535.0).y), (726, 306), "bottom-right");
        assert_eq!((r(5000.0, 1e9).x, r(5000.0, 1e9).y), (726, 306), "far outside");
        assert_eq!((r(117.0, 117.0).x, r(117.0, 117.0).y), (0, 0), "exactly touching");
        assert_eq!((r(843.0, 423.0).x, r(843.0, 423.0).y), (726, 306), "exactly touching");
        assert_eq!(r(f32::NAN, 270.0).x, 363);
        // Halves round up, as in the training pipeline: floor(480.5 + 0.5) = 481, 481.5 → 482.
        assert_eq!((r(480.5, 270.0).x, r(481.5, 270.0).x), (364, 365));
    }

    #[test]
    fn crop_copies_the_rectangle_planar() {
        let px = image(6, 4, |x, y, c| (x + 10 * y + 100 * c) as u8);
        let view = View { pixels: &px, width: 6, height: 4, row_stride: 18 };
        let rect = crop_rect(5.5, 3.5, 2, 2, 6, 4);
        assert_eq!(rect, CropRect { x: 4, y: 2, width: 2, height: 2 });
        let mut out = [0.0; 12];
        crop_into(&view, rect, &Normalisation::UNIT, &mut out).unwrap();
        let bytes = out.map(|v| (v * 255.0).round() as u32);
        assert_eq!(bytes, [24, 25, 34, 35, 124, 125, 134, 135, 224, 225, 234, 235]);
    }
}
