//! Stereo frames across the bridge (pure: no I/O, no clock reads): raw, or each view as a
//! baseline JPEG, chosen per link (`[bridge.service."camera/stereo"] frames`).
//!
//! Body after the [`WireHeader`]: the frame's [`StereoFrameHeader`] bytes, then
//! - raw: the payload's first `payload_bytes` bytes as they are;
//! - JPEG: `u32` length + JPEG of the left view, `u32` length + JPEG of the right view.
//!
//! JPEG: `jpeg-encoder` (pure Rust, no dependencies of its own) encodes and `jpeg-decoder` (already
//! the camera's image-sequence decoder) decodes, so the bridge adds one small crate and no C
//! library. A decoded frame is written tight: stride = width × 3, left at 0, right after it.

use crate::bridge_wire::{BodyEncoding, Bridged, DecodeError, HEADER_BYTES, WireHeader};
use crate::contract::{RGB_BYTES_PER_PX, StereoFrameHeader};

const FRAME_HEADER_BYTES: usize = std::mem::size_of::<StereoFrameHeader>();

#[derive(Debug, thiserror::Error)]
pub enum FrameCodecError {
    #[error(transparent)]
    Wire(#[from] DecodeError),
    #[error("frame {seq}: {message}")]
    Frame { seq: u64, message: String },
    #[error("frame {seq}: JPEG of the {view} view: {message}")]
    Jpeg { seq: u64, view: &'static str, message: String },
}

/// Encodes one frame (header + payload pixels) into `out` (cleared first).
pub fn encode_frame(
    frame: &StereoFrameHeader,
    pixels: &[u8],
    encoding: BodyEncoding,
    jpeg_quality: u8,
    seq: u64,
    sent_ns: u64,
    out: &mut Vec<u8>,
) -> Result<(), FrameCodecError> {
    let err = |message: String| FrameCodecError::Frame { seq: frame.seq, message };
    out.clear();
    out.resize(HEADER_BYTES, 0);
    out.extend_from_slice(frame.as_bytes());
    match encoding {
        BodyEncoding::Raw => {
            let n = usize::try_from(frame.payload_bytes).unwrap_or(usize::MAX);
            let body =
                pixels.get(..n).ok_or_else(|| err(format!("payload_bytes {n} > the sample's {}", pixels.len())))?;
            out.extend_from_slice(body);
        }
        BodyEncoding::Jpeg => {
            let (w, h) = (frame.width_px as usize, frame.height_px as usize);
            let (Ok(w16), Ok(h16)) = (u16::try_from(w), u16::try_from(h)) else {
                return Err(err(format!("{w}×{h} px is too large for JPEG")));
            };
            let mut tight = Vec::new();
            for (right, view) in [(false, "left"), (true, "right")] {
                let range = frame
                    .view_range(right, pixels.len())
                    .ok_or_else(|| err(format!("the {view} view lies outside the payload")))?;
                let src = &pixels[range];
                let stride = frame.row_stride_bytes as usize;
                let row = w * RGB_BYTES_PER_PX as usize;
                let data = if stride == row {
                    src
                } else {
                    tight.clear();
                    tight.extend(src.chunks(stride).take(h).flat_map(|r| &r[..row]));
                    &tight[..]
                };
                let len_at = out.len();
                out.extend_from_slice(&[0; 4]);
                let encoder = jpeg_encoder::Encoder::new(&mut *out, jpeg_quality);
                encoder.encode(data, w16, h16, jpeg_encoder::ColorType::Rgb).map_err(|e| FrameCodecError::Jpeg {
                    seq: frame.seq,
                    view,
                    message: e.to_string(),
                })?;
                let len = u32::try_from(out.len() - len_at - 4).unwrap_or(u32::MAX);
                out[len_at..len_at + 4].copy_from_slice(&len.to_le_bytes());
            }
        }
    }
    let mut head = [0u8; HEADER_BYTES];
    let mut wire = WireHeader::new(
        StereoFrameHeader::TYPE_NAME,
        StereoFrameHeader::LAYOUT_VERSION,
        out.len() - HEADER_BYTES,
        seq,
        sent_ns,
    );
    wire.encoding = encoding;
    wire.encode(&mut head);
    out[..HEADER_BYTES].copy_from_slice(&head);
    Ok(())
}

/// Decodes a frame payload into `pixels` (the loaned sample); returns the wire header and the
/// frame header describing what was written.
pub fn decode_frame(payload: &[u8], pixels: &mut [u8]) -> Result<(WireHeader, StereoFrameHeader), FrameCodecError> {
    let (wire, body) = WireHeader::decode(payload)?;
    wire.expect(body, StereoFrameHeader::TYPE_NAME, StereoFrameHeader::LAYOUT_VERSION, None)?;
    let Some((head, rest)) = body.split_at_checked(FRAME_HEADER_BYTES) else {
        return Err(DecodeError::Size {
            type_name: StereoFrameHeader::TYPE_NAME,
            version: StereoFrameHeader::LAYOUT_VERSION,
            got: body.len(),
            expected: FRAME_HEADER_BYTES,
        }
        .into());
    };
    let mut frame = StereoFrameHeader::from_bytes(head).unwrap_or_default();
    let err = |message: String| FrameCodecError::Frame { seq: frame.seq, message };
    match wire.encoding {
        BodyEncoding::Raw => {
            if frame.payload_bytes != rest.len() as u64 {
                return Err(err(format!("payload_bytes {} but {} pixel bytes came", frame.payload_bytes, rest.len())));
            }
            let capacity = pixels.len();
            let dst = pixels
                .get_mut(..rest.len())
                .ok_or_else(|| err(format!("{} pixel bytes do not fit the {capacity}-byte sample", rest.len())))?;
            if frame.view_range(false, rest.len()).is_none() || frame.view_range(true, rest.len()).is_none() {
                return Err(err("a view lies outside the payload".into()));
            }
            dst.copy_from_slice(rest);
        }
        BodyEncoding::Jpeg => {
            let (w, h) = (frame.width_px as usize, frame.height_px as usize);
            let view_bytes = w * h * RGB_BYTES_PER_PX as usize;
            if 2 * view_bytes > pixels.len() {
                return Err(err(format!("{w}×{h} px stereo does not fit the {}-byte sample", pixels.len())));
            }
            let mut at = rest;
            for (i, view) in ["left", "right"].into_iter().enumerate() {
                let jerr = |message: String| FrameCodecError::Jpeg { seq: frame.seq, view, message };
                let Some((len, tail)) = at.split_first_chunk::<4>() else {
                    return Err(jerr("missing length".into()));
                };
                let len = u32::from_le_bytes(*len) as usize;
                let jpeg =
                    tail.get(..len).ok_or_else(|| jerr(format!("{len} bytes announced, {} left", tail.len())))?;
                at = &tail[len..];
                let mut decoder = jpeg_decoder::Decoder::new(jpeg);
                let decoded = decoder.decode().map_err(|e| jerr(e.to_string()))?;
                let info = decoder.info().ok_or_else(|| jerr("no image info".into()))?;
                if (info.width as usize, info.height as usize) != (w, h)
                    || info.pixel_format != jpeg_decoder::PixelFormat::RGB24
                    || decoded.len() != view_bytes
                {
                    return Err(jerr(format!(
                        "{}×{} {:?}, the header says {w}×{h} RGB",
                        info.width, info.height, info.pixel_format
                    )));
                }
                pixels[i * view_bytes..(i + 1) * view_bytes].copy_from_slice(&decoded);
            }
            frame.row_stride_bytes = (w * RGB_BYTES_PER_PX as usize) as u32;
            frame.left_offset_bytes = 0;
            frame.right_offset_bytes = view_bytes as u64;
            frame.payload_bytes = 2 * view_bytes as u64;
        }
    }
    Ok((wire, frame))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract::{FRAME_WIDTH_PX, STEREO_FRAME_BYTES, VIEW_BYTES};

    fn test_frame() -> (StereoFrameHeader, Vec<u8>) {
        let header = StereoFrameHeader { seq: 9, capture_ns: 100, published_ns: 200, ..StereoFrameHeader::packed() };
        // Smooth gradients (what JPEG is for), different per view.
        let mut pixels = vec![0u8; STEREO_FRAME_BYTES];
        for (i, p) in pixels.chunks_exact_mut(3).enumerate() {
            let (view, px) = (i / (VIEW_BYTES / 3), i % (VIEW_BYTES / 3));
            let (x, y) = (px % FRAME_WIDTH_PX as usize, px / FRAME_WIDTH_PX as usize);
            p.copy_from_slice(&[(x / 4) as u8, (y / 3) as u8, if view == 0 { 40 } else { 200 }]);
        }
        (header, pixels)
    }

    #[test]
    fn raw_frames_round_trip_exactly() {
        let (header, pixels) = test_frame();
        let mut buf = Vec::new();
        encode_frame(&header, &pixels, BodyEncoding::Raw, 85, 3, 77, &mut buf).unwrap();
        let mut out = vec![0u8; STEREO_FRAME_BYTES];
        let (wire, back) = decode_frame(&buf, &mut out).unwrap();
        assert_eq!((wire.seq, wire.sent_ns, back.seq, back.capture_ns), (3, 77, 9, 100));
        assert!(out == pixels);
    }

    #[test]
    fn jpeg_frames_round_trip_close_and_much_smaller() {
        let (header, pixels) = test_frame();
        let mut buf = Vec::new();
        encode_frame(&header, &pixels, BodyEncoding::Jpeg, 85, 3, 77, &mut buf).unwrap();
        assert!(buf.len() * 10 < STEREO_FRAME_BYTES, "{} bytes", buf.len());
        let mut out = vec![0u8; STEREO_FRAME_BYTES];
        let (_, back) = decode_frame(&buf, &mut out).unwrap();
        assert_eq!(back.payload_bytes, STEREO_FRAME_BYTES as u64);
        let mean_err =
            out.iter().zip(&pixels).map(|(a, b)| (*a as f64 - *b as f64).abs()).sum::<f64>() / pixels.len() as f64;
        assert!(mean_err < 3.0, "mean abs error {mean_err}");
    }

    #[test]
    fn a_truncated_or_foreign_frame_is_an_error() {
        let (header, pixels) = test_frame();
        let mut buf = Vec::new();
        encode_frame(&header, &pixels, BodyEncoding::Jpeg, 85, 3, 77, &mut buf).unwrap();
        let mut out = vec![0u8; STEREO_FRAME_BYTES];
        let cut = buf.len() - 100;
        assert!(decode_frame(&buf[..cut], &mut out).is_err());
        let mut small = vec![0u8; 100];
        assert!(decode_frame(&buf, &mut small).is_err());
        let mut k = Vec::new();
        crate::bridge_wire::encode_message(&crate::contract::KinematicState::default(), 0, 0, &mut k);
        let e = decode_frame(&k, &mut out).unwrap_err().to_string();
        assert!(e.contains("haptics::KinematicState") && e.contains("haptics::StereoFrameHeader"), "{e}");
    }
}
