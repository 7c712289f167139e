//! What the bridge between hosts puts on the wire (pure: no I/O, no clock reads).
//!
//! Every Zenoh payload is a fixed 80-byte [`WireHeader`] followed by the body: the message's
//! `#[repr(C)]` bytes (the contract's layout, little-endian as on every supported host) or, for a
//! frame, its [`StereoFrameHeader`] and the pixels (raw or JPEG, `frame_codec`). The header names
//! the message type and its layout version, so a peer built from another contract is rejected
//! with an error naming both, never reinterpreted; its sequence counts losses, its `sent_ns` is
//! the sender's CLOCK_MONOTONIC at publish, which the receiver maps onto its own clock with the
//! offset estimated by [`OffsetEstimator`] (an NTP-style exchange).
//!
//! Layout (little-endian):
//!
//! | offset | type | field |
//! |---:|---|---|
//! | 0 | `u8[4]` | magic `HXZB` |
//! | 4 | `u16` | wire version (1) |
//! | 6 | `u16` | header bytes (80) |
//! | 8 | `u8[40]` | type name, NUL-padded (`haptics::VisionEstimate`) |
//! | 48 | `u32` | layout version of that type |
//! | 52 | `u32` | body bytes |
//! | 56 | `u64` | sequence (per exported service, from 0) |
//! | 64 | `u64` | sender's CLOCK_MONOTONIC at publish (ns) |
//! | 72 | `u32` | body encoding ([`BodyEncoding`]) |
//! | 76 | `u32` | reserved, 0 |

use crate::contract::{ForceCommand, GroundTruth, KinematicState, StereoFrameHeader, VisionEstimate};

pub const MAGIC: [u8; 4] = *b"HXZB";
pub const WIRE_VERSION: u16 = 1;
pub const HEADER_BYTES: usize = 80;
/// Longest type name the header holds.
pub const TYPE_NAME_BYTES: usize = 40;

/// How the body after the header is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BodyEncoding {
    /// The message's bytes as they are (frames: header, then the payload's pixels).
    Raw = 0,
    /// A frame: its header, then each view as a baseline JPEG (`frame_codec`).
    Jpeg = 1,
}

/// The header of one bridged message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WireHeader {
    pub type_name: [u8; TYPE_NAME_BYTES],
    pub layout_version: u32,
    pub body_bytes: u32,
    pub seq: u64,
    pub sent_ns: u64,
    pub encoding: BodyEncoding,
}

/// Why a received payload was rejected; each names what it expected and what came.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("payload of {0} bytes is shorter than the {HEADER_BYTES}-byte bridge header")]
    Short(usize),
    #[error("not a haptics bridge payload (magic {0:02x?}, expected `HXZB`)")]
    Magic([u8; 4]),
    #[error("bridge wire version {got}, this build speaks {WIRE_VERSION}")]
    WireVersion { got: u16 },
    #[error("bridge header of {got} bytes, this build's is {HEADER_BYTES}")]
    HeaderBytes { got: u16 },
    #[error("type `{got}` layout version {got_version}, expected `{expected}` layout version {expected_version}")]
    Type { got: String, got_version: u32, expected: &'static str, expected_version: u32 },
    #[error("`{type_name}` layout version {version}: body of {got} bytes, expected {expected}")]
    Size { type_name: &'static str, version: u32, got: usize, expected: usize },
    #[error("`{type_name}`: unknown body encoding {0}", .code)]
    Encoding { type_name: String, code: u32 },
}

/// The type name as text (lossy: it is for error messages).
fn name_text(name: &[u8; TYPE_NAME_BYTES]) -> String {
    let end = name.iter().position(|b| *b == 0).unwrap_or(TYPE_NAME_BYTES);
    String::from_utf8_lossy(&name[..end]).into_owned()
}

/// A type name padded into the header's field (longer names are cut; the contract's are short).
pub fn type_name_field(name: &str) -> [u8; TYPE_NAME_BYTES] {
    let mut field = [0u8; TYPE_NAME_BYTES];
    let n = name.len().min(TYPE_NAME_BYTES);
    field[..n].copy_from_slice(&name.as_bytes()[..n]);
    field
}

impl WireHeader {
    /// The header of a message of `type_name` / `layout_version`.
    pub fn new(type_name: &str, layout_version: u32, body_bytes: usize, seq: u64, sent_ns: u64) -> Self {
        Self {
            type_name: type_name_field(type_name),
            layout_version,
            body_bytes: u32::try_from(body_bytes).unwrap_or(u32::MAX),
            seq,
            sent_ns,
            encoding: BodyEncoding::Raw,
        }
    }

    /// Writes the header into `out[..HEADER_BYTES]`.
    pub fn encode(&self, out: &mut [u8; HEADER_BYTES]) {
        out.fill(0);
        out[0..4].copy_from_slice(&MAGIC);
        out[4..6].copy_from_slice(&WIRE_VERSION.to_le_bytes());
        out[6..8].copy_from_slice(&(HEADER_BYTES as u16).to_le_bytes());
        out[8..48].copy_from_slice(&self.type_name);
        out[48..52].copy_from_slice(&self.layout_version.to_le_bytes());
        out[52..56].copy_from_slice(&self.body_bytes.to_le_bytes());
        out[56..64].copy_from_slice(&self.seq.to_le_bytes());
        out[64..72].copy_from_slice(&self.sent_ns.to_le_bytes());
        out[72..76].copy_from_slice(&(self.encoding as u32).to_le_bytes());
    }

    /// Parses the header of `payload` and returns it with the body. The body's length must be
    /// the header's `body_bytes`; what the type and size must be is [`expect`]'s business.
    pub fn decode(payload: &[u8]) -> Result<(Self, &[u8]), DecodeError> {
        let Some((head, body)) = payload.split_first_chunk::<HEADER_BYTES>() else {
            return Err(DecodeError::Short(payload.len()));
        };
        let u16_at = |i: usize| u16::from_le_bytes([head[i], head[i + 1]]);
        let u32_at = |i: usize| u32::from_le_bytes([head[i], head[i + 1], head[i + 2], head[i + 3]]);
        let u64_at = |i: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&head[i..i + 8]);
            u64::from_le_bytes(b)
        };
        let magic = [head[0], head[1], head[2], head[3]];
        if magic != MAGIC {
            return Err(DecodeError::Magic(magic));
        }
        if u16_at(4) != WIRE_VERSION {
            return Err(DecodeError::WireVersion { got: u16_at(4) });
        }
        if usize::from(u16_at(6)) != HEADER_BYTES {
            return Err(DecodeError::HeaderBytes { got: u16_at(6) });
        }
        let mut type_name = [0u8; TYPE_NAME_BYTES];
        type_name.copy_from_slice(&head[8..48]);
        let encoding = match u32_at(72) {
            0 => BodyEncoding::Raw,
            1 => BodyEncoding::Jpeg,
            code => return Err(DecodeError::Encoding { type_name: name_text(&type_name), code }),
        };
        let header = Self {
            type_name,
            layout_version: u32_at(48),
            body_bytes: u32_at(52),
            seq: u64_at(56),
            sent_ns: u64_at(64),
            encoding,
        };
        Ok((header, body))
    }

    /// The type name as text.
    pub fn type_name(&self) -> String {
        name_text(&self.type_name)
    }

    /// Checks that this header announces `type_name` at `layout_version` and that `body` has the
    /// announced length (and, when `exact_bytes` is given, exactly that many bytes).
    pub fn expect(
        &self,
        body: &[u8],
        type_name: &'static str,
        layout_version: u32,
        exact_bytes: Option<usize>,
    ) -> Result<(), DecodeError> {
        if self.type_name != type_name_field(type_name) || self.layout_version != layout_version {
            return Err(DecodeError::Type {
                got: self.type_name(),
                got_version: self.layout_version,
                expected: type_name,
                expected_version: layout_version,
            });
        }
        let expected = exact_bytes.unwrap_or(self.body_bytes as usize);
        if body.len() != self.body_bytes as usize || body.len() != expected {
            return Err(DecodeError::Size { type_name, version: layout_version, got: body.len(), expected });
        }
        Ok(())
    }
}

/// A fixed-size message the bridge carries as its bytes.
///
/// # Safety
/// The type is `#[repr(C)]`, has no padding bytes (every byte of a value is initialised) and
/// every bit pattern of its size is a valid value (integers and floats only), so a value may be
/// viewed as bytes and rebuilt from any bytes of its size.
pub unsafe trait Bridged: Copy + Default + 'static {
    /// The contract's type name (as iceoryx2's `#[type_name]`).
    const TYPE_NAME: &'static str;
    /// Bumped whenever the type's layout changes; a peer on another version is rejected.
    const LAYOUT_VERSION: u32;
    /// Moves every CLOCK_MONOTONIC stamp of the message (non-zero ones: zero means "none") by
    /// `delta_ns`: onto the receiver's clock when `delta_ns` = −(sender − receiver offset).
    fn shift_stamps(&mut self, delta_ns: i64);

    /// The value's bytes.
    fn as_bytes(&self) -> &[u8] {
        // SAFETY: the trait's contract: no padding, so all size_of::<Self>() bytes are initialised.
        unsafe { std::slice::from_raw_parts((self as *const Self).cast::<u8>(), std::mem::size_of::<Self>()) }
    }

    /// The value of `bytes`, which must be exactly `size_of::<Self>()` long.
    fn from_bytes(bytes: &[u8]) -> Option<Self> {
        if bytes.len() != std::mem::size_of::<Self>() {
            return None;
        }
        // SAFETY: the length is checked; every bit pattern is a valid value (the trait's
        // contract); read_unaligned does not need the bytes to be aligned.
        Some(unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<Self>()) })
    }
}

/// A stamp moved by `delta_ns`, zero kept zero ("none"), clamped at the ends of u64.
pub fn shift(stamp_ns: u64, delta_ns: i64) -> u64 {
    if stamp_ns == 0 { 0 } else { stamp_ns.saturating_add_signed(delta_ns).max(1) }
}

// The contract's messages are #[repr(C)] of u64/u32/f64/f32 fields laid out without padding
// (checked by `layouts_have_no_padding` below) and hold no enums or pointers.
// SAFETY: see above.
unsafe impl Bridged for KinematicState {
    const TYPE_NAME: &'static str = "haptics::KinematicState";
    const LAYOUT_VERSION: u32 = 1;
    fn shift_stamps(&mut self, d: i64) {
        self.sample_ns = shift(self.sample_ns, d);
        self.published_ns = shift(self.published_ns, d);
    }
}
// SAFETY: see above.
unsafe impl Bridged for VisionEstimate {
    const TYPE_NAME: &'static str = "haptics::VisionEstimate";
    const LAYOUT_VERSION: u32 = 1;
    fn shift_stamps(&mut self, d: i64) {
        self.frame_capture_ns = shift(self.frame_capture_ns, d);
        self.received_ns = shift(self.received_ns, d);
        self.published_ns = shift(self.published_ns, d);
    }
}
// SAFETY: see above.
unsafe impl Bridged for ForceCommand {
    const TYPE_NAME: &'static str = "haptics::ForceCommand";
    const LAYOUT_VERSION: u32 = 1;
    fn shift_stamps(&mut self, d: i64) {
        self.deadline_ns = shift(self.deadline_ns, d);
        self.published_ns = shift(self.published_ns, d);
        self.frame_capture_ns = shift(self.frame_capture_ns, d);
        self.kinematics_sample_ns = shift(self.kinematics_sample_ns, d);
    }
}
// SAFETY: see above.
unsafe impl Bridged for GroundTruth {
    const TYPE_NAME: &'static str = "haptics::GroundTruth";
    const LAYOUT_VERSION: u32 = 1;
    fn shift_stamps(&mut self, d: i64) {
        self.sample_ns = shift(self.sample_ns, d);
        self.published_ns = shift(self.published_ns, d);
    }
}
// SAFETY: see above.
unsafe impl Bridged for StereoFrameHeader {
    const TYPE_NAME: &'static str = "haptics::StereoFrameHeader";
    const LAYOUT_VERSION: u32 = 1;
    fn shift_stamps(&mut self, d: i64) {
        self.capture_ns = shift(self.capture_ns, d);
        self.published_ns = shift(self.published_ns, d);
    }
}

/// One message (header + bytes) into `out` (cleared first; its capacity is reused).
pub fn encode_message<T: Bridged>(message: &T, seq: u64, sent_ns: u64, out: &mut Vec<u8>) {
    let bytes = message.as_bytes();
    let mut head = [0u8; HEADER_BYTES];
    WireHeader::new(T::TYPE_NAME, T::LAYOUT_VERSION, bytes.len(), seq, sent_ns).encode(&mut head);
    out.clear();
    out.extend_from_slice(&head);
    out.extend_from_slice(bytes);
}

/// A received message of type `T`, checked against its type, version and size.
pub fn decode_message<T: Bridged>(payload: &[u8]) -> Result<(WireHeader, T), DecodeError> {
    let (header, body) = WireHeader::decode(payload)?;
    header.expect(body, T::TYPE_NAME, T::LAYOUT_VERSION, Some(std::mem::size_of::<T>()))?;
    if header.encoding != BodyEncoding::Raw {
        return Err(DecodeError::Encoding { type_name: T::TYPE_NAME.to_owned(), code: header.encoding as u32 });
    }
    let value = T::from_bytes(body).ok_or(DecodeError::Size {
        type_name: T::TYPE_NAME,
        version: T::LAYOUT_VERSION,
        got: body.len(),
        expected: std::mem::size_of::<T>(),
    })?;
    Ok((header, value))
}

/// One NTP-style exchange: t1 request sent (local), t2 request received (remote), t3 reply sent
/// (remote), t4 reply received (local); all CLOCK_MONOTONIC ns of their host.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Exchange {
    pub t1_ns: u64,
    pub t2_ns: u64,
    pub t3_ns: u64,
    pub t4_ns: u64,
}

impl Exchange {
    /// remote − local clock (ns), assuming symmetric paths: ((t2 − t1) + (t3 − t4)) / 2.
    pub fn offset_ns(&self) -> i64 {
        let a = self.t2_ns as i128 - self.t1_ns as i128;
        let b = self.t3_ns as i128 - self.t4_ns as i128;
        ((a + b) / 2) as i64
    }

    /// The round trip minus the remote's hold time; the offset's error is at most half of it.
    pub fn rtt_ns(&self) -> u64 {
        let total = self.t4_ns.saturating_sub(self.t1_ns);
        total.saturating_sub(self.t3_ns.saturating_sub(self.t2_ns))
    }
}

/// Clock-offset estimate from the latest exchanges: the one with the shortest round trip of a
/// window wins (NTP's clock filter: queueing only ever adds delay, and asymmetric delay is what
/// biases the offset, so the least-delayed sample is the least biased).
#[derive(Debug, Clone)]
pub struct OffsetEstimator {
    window: [Option<Exchange>; Self::WINDOW],
    next: usize,
    pub exchanges: u64,
}

/// The current estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OffsetEstimate {
    /// remote − local clock.
    pub offset_ns: i64,
    /// Bound on the estimate's error (half the best round trip).
    pub error_bound_ns: u64,
}

impl Default for OffsetEstimator {
    fn default() -> Self {
        Self { window: [None; Self::WINDOW], next: 0, exchanges: 0 }
    }
}

impl OffsetEstimator {
    pub const WINDOW: usize = 16;

    /// Adds an exchange; one whose stamps run backwards is ignored (returns false).
    pub fn push(&mut self, e: Exchange) -> bool {
        if e.t4_ns < e.t1_ns || e.t3_ns < e.t2_ns {
            return false;
        }
        self.window[self.next] = Some(e);
        self.next = (self.next + 1) % Self::WINDOW;
        self.exchanges += 1;
        true
    }

    /// The estimate, once an exchange was made.
    pub fn estimate(&self) -> Option<OffsetEstimate> {
        let best = self.window.iter().flatten().min_by_key(|e| e.rtt_ns())?;
        Some(OffsetEstimate { offset_ns: best.offset_ns(), error_bound_ns: best.rtt_ns() / 2 })
    }
}

/// The 32-byte payload of a clock-sync request (t1) and reply (t1, t2, t3), and the heartbeat.
pub fn encode_stamps(stamps: &[u64]) -> Vec<u8> {
    stamps.iter().flat_map(|s| s.to_le_bytes()).collect()
}

/// The stamps of a clock-sync payload; `None` unless it holds exactly `n` of them.
pub fn decode_stamps<const N: usize>(bytes: &[u8]) -> Option<[u64; N]> {
    if bytes.len() != N * 8 {
        return None;
    }
    let mut out = [0u64; N];
    for (o, chunk) in out.iter_mut().zip(bytes.chunks_exact(8)) {
        let mut b = [0u8; 8];
        b.copy_from_slice(chunk);
        *o = u64::from_le_bytes(b);
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn layouts_have_no_padding() {
        // Field sums, by hand from contract.rs: a padding hole would make size_of larger.
        assert_eq!(std::mem::size_of::<KinematicState>(), 3 * 8 + (3 + 9 + 3 + 3 + 3 + 7 * 3) * 8 + 2 * 4);
        assert_eq!(std::mem::size_of::<VisionEstimate>(), 5 * 8 + 4 + 4 + 16 * 12 + 12 + 4 + 6 * 8);
        assert_eq!(std::mem::size_of::<ForceCommand>(), 304);
        assert_eq!(std::mem::size_of::<ForceCommand>(), 3 * 8 + (3 + 3 + 4) * 8 + 2 * 4 + 4 * 8 + 4 * 4 + 18 * 8);
        assert_eq!(std::mem::size_of::<GroundTruth>(), 3 * 8 + 6 * 8 + 2 * 4);
        assert_eq!(std::mem::size_of::<StereoFrameHeader>(), 3 * 8 + 6 * 4 + 3 * 8);
    }

    #[test]
    fn a_message_round_trips_with_its_header() {
        let mut k = KinematicState { seq: 7, sample_ns: 100, published_ns: 120, ..Default::default() };
        k.tip_pos_m = [0.1, -0.2, 0.3];
        let mut buf = Vec::new();
        encode_message(&k, 42, 999, &mut buf);
        assert_eq!(buf.len(), HEADER_BYTES + std::mem::size_of::<KinematicState>());
        let (h, back) = decode_message::<KinematicState>(&buf).unwrap();
        assert_eq!((h.seq, h.sent_ns, h.type_name()), (42, 999, "haptics::KinematicState".to_owned()));
        assert_eq!((back.seq, back.sample_ns, back.tip_pos_m), (7, 100, [0.1, -0.2, 0.3]));
    }

    #[test]
    fn another_type_or_version_or_size_is_named_in_the_error() {
        let mut buf = Vec::new();
        encode_message(&GroundTruth::default(), 0, 1, &mut buf);
        let err = decode_message::<KinematicState>(&buf).unwrap_err().to_string();
        assert!(err.contains("haptics::GroundTruth") && err.contains("haptics::KinematicState"), "{err}");
        assert!(err.contains("layout version 1"), "{err}");
        // Another layout version of the same type.
        buf[48] = 2;
        let err = decode_message::<GroundTruth>(&buf).unwrap_err().to_string();
        assert!(err.contains("layout version 2") && err.contains("expected `haptics::GroundTruth` layout version 1"));
        buf[48] = 1;
        // A body cut short.
        buf.pop();
        let err = decode_message::<GroundTruth>(&buf).unwrap_err().to_string();
        assert!(err.contains("haptics::GroundTruth") && err.contains("bytes"), "{err}");
    }

    #[test]
    fn stamps_shift_but_zero_stays_none() {
        let mut c = ForceCommand { deadline_ns: 1_000, published_ns: 1_010, frame_capture_ns: 0, ..Default::default() };
        c.shift_stamps(-500);
        assert_eq!((c.deadline_ns, c.published_ns, c.frame_capture_ns), (500, 510, 0));
        assert_eq!(shift(10, -100), 1, "a stamp never becomes 0 (none) or wraps");
    }

    #[test]
    fn the_offset_of_a_symmetric_exchange_is_exact_and_the_best_round_trip_wins() {
        // Remote clock 1 s ahead; 100 µs each way, 10 µs hold.
        let e = Exchange { t1_ns: 0, t2_ns: 1_000_100_000, t3_ns: 1_000_110_000, t4_ns: 210_000 };
        assert_eq!(e.offset_ns(), 1_000_000_000);
        assert_eq!(e.rtt_ns(), 200_000);
        let mut est = OffsetEstimator::default();
        assert!(est.estimate().is_none());
        est.push(e);
        // A queued exchange: 5 ms more on the way back biases the offset by -2.5 ms.
        est.push(Exchange { t1_ns: 0, t2_ns: 1_000_100_000, t3_ns: 1_000_110_000, t4_ns: 5_210_000 });
        let got = est.estimate().unwrap();
        assert_eq!(got, OffsetEstimate { offset_ns: 1_000_000_000, error_bound_ns: 100_000 });
        assert!(!est.push(Exchange { t1_ns: 10, t2_ns: 0, t3_ns: 0, t4_ns: 5 }), "time running backwards");
    }

    proptest! {
        /// Fuzz: any bytes decode to a message or to an error, never a panic; what decodes
        /// re-encodes to the same bytes.
        #[test]
        fn the_header_decoder_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            if let Ok((h, body)) = WireHeader::decode(&bytes) {
                let mut head = [0u8; HEADER_BYTES];
                h.encode(&mut head);
                prop_assert_eq!(&head[..76], &bytes[..76]);
                prop_assert_eq!(body.len(), bytes.len() - HEADER_BYTES);
            }
            let _ = decode_message::<ForceCommand>(&bytes);
            let _ = decode_message::<VisionEstimate>(&bytes);
            let _ = decode_stamps::<3>(&bytes);
        }

        /// Fuzz: a valid message with one byte of its header changed is rejected or still decodes
        /// to a message of its type (a changed seq/stamp), never misread as another type.
        #[test]
        fn a_corrupted_header_is_rejected_or_harmless(at in 0usize..HEADER_BYTES, value in any::<u8>()) {
            let mut buf = Vec::new();
            encode_message(&VisionEstimate { frame_seq: 3, ..Default::default() }, 1, 2, &mut buf);
            buf[at] = value;
            if let Ok((h, v)) = decode_message::<VisionEstimate>(&buf) {
                prop_assert_eq!(h.type_name(), "haptics::VisionEstimate");
                prop_assert_eq!(v.frame_seq, 3);
            }
        }
    }
}
