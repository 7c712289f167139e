//! The display datagram: one fixed-layout, little-endian, versioned binary frame per force tick,
//! sent over UDP as is, or over a serial line COBS-encoded with a 0x00 delimiter; and the same
//! frame as JSON for users who prefer text.
//!
//! The layout is [`LAYOUT`]; `docs/display-protocol.md` documents it, and a test parses that
//! document's table and compares it with [`LAYOUT`] and the encoder, so the two cannot drift. Every
//! field sits at a multiple of its own size, so the C header's packed struct
//! (`examples/display/haptics_display.h`) is also naturally aligned.
//!
//! Force travels as `f32`: a device's FPU (if any) is single precision, and 24 bits of mantissa
//! resolve a 10 N display range to ~1 µN — far below anything a person feels.
//!
//! The CRC is CRC-32/IEEE (reflected, polynomial 0xEDB88320, init and final XOR 0xFFFFFFFF, the
//! zlib/Ethernet CRC) over every byte before it; `crc32fast` computes it and COBS comes from the
//! `cobs` crate, both already in the dependency tree (via `png` and `postcard`).

use super::MAX_CHANNELS;
use super::display_faults;
use super::mapping::ChannelOutputs;
use crate::contract::{ContactCode, ForceCommand};
use serde::{Deserialize, Serialize};

/// The first four bytes of every frame.
pub const MAGIC: [u8; 4] = *b"HXFC";
/// Layout version. It changes whenever any offset, size, type or meaning changes; a receiver
/// rejects a version it does not know.
pub const VERSION: u16 = 1;
/// Bytes of a version-1 frame, CRC included.
pub const FRAME_BYTES: usize = 204;

/// Bits of [`DisplayFrame::flags`]; unknown bits are ignored by receivers.
pub mod frame_flags {
    /// Each channel's `frequency_hz` holds a carrier frequency (vibrotactile output).
    pub const FREQUENCY_VALID: u16 = 1 << 0;
}

const OFF_MAGIC: usize = 0;
const OFF_VERSION: usize = 4;
const OFF_FRAME_BYTES: usize = 6;
const OFF_SEQ: usize = 8;
const OFF_DEADLINE: usize = 16;
const OFF_PUBLISHED: usize = 24;
const OFF_SENT: usize = 32;
const OFF_FORCE: usize = 40;
const OFF_NORM: usize = 52;
const OFF_CONTACT: usize = 56;
const OFF_FAULTS: usize = 60;
const OFF_METHOD: usize = 64;
const OFF_CHANNEL_COUNT: usize = 68;
const OFF_FLAGS: usize = 70;
const OFF_AMPLITUDE: usize = 72;
const OFF_FREQUENCY: usize = OFF_AMPLITUDE + 4 * MAX_CHANNELS;
const OFF_CRC: usize = OFF_FREQUENCY + 4 * MAX_CHANNELS;

/// Every field of a version-1 frame: (name, offset, size in bytes, type), in order. The doc's
/// table and the C header are checked against this.
pub const LAYOUT: &[(&str, usize, usize, &str)] = &[
    ("magic", OFF_MAGIC, 4, "u8[4]"),
    ("version", OFF_VERSION, 2, "u16"),
    ("frame_bytes", OFF_FRAME_BYTES, 2, "u16"),
    ("seq", OFF_SEQ, 8, "u64"),
    ("deadline_ns", OFF_DEADLINE, 8, "u64"),
    ("published_ns", OFF_PUBLISHED, 8, "u64"),
    ("sent_ns", OFF_SENT, 8, "u64"),
    ("force_n", OFF_FORCE, 12, "f32[3]"),
    ("force_norm_n", OFF_NORM, 4, "f32"),
    ("contact", OFF_CONTACT, 4, "u32"),
    ("faults", OFF_FAULTS, 4, "u32"),
    ("method", OFF_METHOD, 4, "u32"),
    ("channel_count", OFF_CHANNEL_COUNT, 2, "u16"),
    ("flags", OFF_FLAGS, 2, "u16"),
    ("amplitude", OFF_AMPLITUDE, 4 * MAX_CHANNELS, "f32[16]"),
    ("frequency_hz", OFF_FREQUENCY, 4 * MAX_CHANNELS, "f32[16]"),
    ("crc32", OFF_CRC, 4, "u32"),
];

const _: () = assert!(OFF_CRC + 4 == FRAME_BYTES);
const _: () = assert!(MAX_CHANNELS == 16, "LAYOUT's type strings say f32[16]");

/// One frame as a display receives it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DisplayFrame {
    /// The [`ForceCommand::tick_seq`] this frame carries (display-output may repeat the last one
    /// while upstream is silent, with every channel zero and `WATCHDOG_ZEROED` set).
    pub seq: u64,
    /// The command's tick deadline (CLOCK_MONOTONIC of the host).
    pub deadline_ns: u64,
    /// When force synthesis published the command.
    pub published_ns: u64,
    /// When display-output sent this frame.
    pub sent_ns: u64,
    /// Shaped force along the robot's base axes.
    pub force_n: [f32; 3],
    pub force_norm_n: f32,
    /// A [`ContactCode`] as u32.
    pub contact: u32,
    /// The command's [`fault_flags`](crate::contract::fault_flags) (low 16 bits) plus
    /// [`display_faults`] (high 16 bits).
    pub faults: u32,
    /// The estimation method id of the command.
    pub method: u32,
    /// Channels in use, `<= MAX_CHANNELS`.
    pub channel_count: u16,
    /// Bits of [`frame_flags`].
    pub flags: u16,
    /// Per channel intensity in [0, 1]; entries at and past `channel_count` are zero.
    pub amplitude: [f32; MAX_CHANNELS],
    /// Per channel carrier frequency (0 unless `FREQUENCY_VALID`).
    pub frequency_hz: [f32; MAX_CHANNELS],
}

impl Default for DisplayFrame {
    fn default() -> Self {
        Self {
            seq: 0,
            deadline_ns: 0,
            published_ns: 0,
            sent_ns: 0,
            force_n: [0.0; 3],
            force_norm_n: 0.0,
            contact: ContactCode::Free as u32,
            faults: 0,
            method: 0,
            channel_count: 0,
            flags: 0,
            amplitude: [0.0; MAX_CHANNELS],
            frequency_hz: [0.0; MAX_CHANNELS],
        }
    }
}

impl DisplayFrame {
    /// The frame for `command` with mapped `channels`, extra display-side fault bits, sent at
    /// `sent_ns`. A force that is not finite in `f32` zeroes force and channels and sets
    /// `NON_FINITE_FORCE`, so a frame never carries a value a device could not act on safely.
    pub fn from_command(command: &ForceCommand, channels: &ChannelOutputs, faults: u32, sent_ns: u64) -> Self {
        let force_n = command.force_n.map(|f| f as f32);
        let norm = force_n.iter().map(|f| f * f).sum::<f32>().sqrt();
        let mut frame = Self {
            seq: command.tick_seq,
            deadline_ns: command.deadline_ns,
            published_ns: command.published_ns,
            sent_ns,
            force_n,
            force_norm_n: norm,
            contact: command.contact,
            faults: command.faults | faults,
            method: command.method,
            channel_count: channels.count.min(MAX_CHANNELS) as u16,
            flags: if channels.frequency_valid { frame_flags::FREQUENCY_VALID } else { 0 },
            amplitude: [0.0; MAX_CHANNELS],
            frequency_hz: [0.0; MAX_CHANNELS],
        };
        if channels.saturated {
            frame.faults |= display_faults::SATURATED;
        }
        for ch in 0..usize::from(frame.channel_count) {
            // NaN fails the `>=` and becomes 0.
            let a = channels.amplitude[ch];
            frame.amplitude[ch] = if a >= 0.0 { a.min(1.0) } else { 0.0 };
            let f = channels.frequency_hz[ch];
            frame.frequency_hz[ch] = if f.is_finite() && f >= 0.0 { f } else { 0.0 };
        }
        if !(norm.is_finite() && force_n.iter().all(|f| f.is_finite())) {
            frame.faults |= display_faults::NON_FINITE_FORCE;
            frame.zero_outputs();
        }
        frame
    }

    /// Zero force and every channel's amplitude (frequencies stay: a zero amplitude is silent).
    pub fn zero_outputs(&mut self) {
        self.force_n = [0.0; 3];
        self.force_norm_n = 0.0;
        self.amplitude = [0.0; MAX_CHANNELS];
    }

    /// The channels in use.
    pub fn amplitudes(&self) -> &[f32] {
        &self.amplitude[..usize::from(self.channel_count).min(MAX_CHANNELS)]
    }

    pub fn frequencies_hz(&self) -> &[f32] {
        &self.frequency_hz[..usize::from(self.channel_count).min(MAX_CHANNELS)]
    }

    /// The device-side rule in one place: must a device zero its actuators for this frame's bits?
    /// (It must also zero when no new `seq` arrived for its watchdog timeout; see `watchdog`.)
    pub fn demands_zero(&self) -> bool {
        self.faults & (display_faults::WATCHDOG_ZEROED | crate::contract::fault_flags::SHUTTING_DOWN) != 0
    }
}

/// A received binary frame that cannot be used, naming the field that is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    #[error("frame too short: {got} bytes, a version-{VERSION} frame has {FRAME_BYTES}")]
    Short { got: usize },
    #[error("frame too long: {got} bytes, a version-{VERSION} frame has {FRAME_BYTES}")]
    Long { got: usize },
    #[error("field `magic`: expected \"HXFC\", got {found:02x?}")]
    BadMagic { found: [u8; 4] },
    #[error("field `version`: layout version {found} is not supported (this decoder reads version {VERSION})")]
    UnsupportedVersion { found: u16 },
    #[error("field `frame_bytes`: {found}, a version-{VERSION} frame has {FRAME_BYTES}")]
    FrameBytes { found: u16 },
    #[error("field `crc32`: stored {stored:#010x}, computed {computed:#010x} (corrupted frame)")]
    BadCrc { stored: u32, computed: u32 },
    #[error("field `channel_count`: {found} is more than the {MAX_CHANNELS} channels a frame holds")]
    ChannelCount { found: u16 },
    #[error("field `contact`: unknown contact code {found}")]
    Contact { found: u32 },
    #[error("field `{field}`: not a finite number")]
    NonFinite { field: &'static str },
    #[error("field `{field}[{channel}]`: {value} is outside {range}")]
    ChannelOutOfRange { field: &'static str, channel: usize, value: f32, range: &'static str },
}

fn put_u16(out: &mut [u8], off: usize, v: u16) {
    out[off..off + 2].copy_from_slice(&v.to_le_bytes());
}
fn put_u32(out: &mut [u8], off: usize, v: u32) {
    out[off..off + 4].copy_from_slice(&v.to_le_bytes());
}
fn put_u64(out: &mut [u8], off: usize, v: u64) {
    out[off..off + 8].copy_from_slice(&v.to_le_bytes());
}
fn put_f32(out: &mut [u8], off: usize, v: f32) {
    out[off..off + 4].copy_from_slice(&v.to_le_bytes());
}

// Readers take a frame already checked to be FRAME_BYTES long, so the fixed offsets are in range;
// `get` keeps them panic-free anyway.
fn bytes<const N: usize>(b: &[u8], off: usize) -> [u8; N] {
    let mut a = [0u8; N];
    if let Some(s) = b.get(off..off + N) {
        a.copy_from_slice(s);
    }
    a
}
fn get_u16(b: &[u8], off: usize) -> u16 {
    u16::from_le_bytes(bytes(b, off))
}
fn get_u32(b: &[u8], off: usize) -> u32 {
    u32::from_le_bytes(bytes(b, off))
}
fn get_u64(b: &[u8], off: usize) -> u64 {
    u64::from_le_bytes(bytes(b, off))
}
fn get_f32(b: &[u8], off: usize) -> f32 {
    f32::from_le_bytes(bytes(b, off))
}

/// Writes `frame` as one version-1 frame and returns its length ([`FRAME_BYTES`]).
/// `channel_count` is capped at [`MAX_CHANNELS`]; unused channels are written as zero.
pub fn encode(frame: &DisplayFrame, out: &mut [u8; FRAME_BYTES]) -> usize {
    let count = usize::from(frame.channel_count).min(MAX_CHANNELS);
    out[OFF_MAGIC..OFF_MAGIC + 4].copy_from_slice(&MAGIC);
    put_u16(out, OFF_VERSION, VERSION);
    put_u16(out, OFF_FRAME_BYTES, FRAME_BYTES as u16);
    put_u64(out, OFF_SEQ, frame.seq);
    put_u64(out, OFF_DEADLINE, frame.deadline_ns);
    put_u64(out, OFF_PUBLISHED, frame.published_ns);
    put_u64(out, OFF_SENT, frame.sent_ns);
    for (i, f) in frame.force_n.iter().enumerate() {
        put_f32(out, OFF_FORCE + 4 * i, *f);
    }
    put_f32(out, OFF_NORM, frame.force_norm_n);
    put_u32(out, OFF_CONTACT, frame.contact);
    put_u32(out, OFF_FAULTS, frame.faults);
    put_u32(out, OFF_METHOD, frame.method);
    put_u16(out, OFF_CHANNEL_COUNT, count as u16);
    put_u16(out, OFF_FLAGS, frame.flags);
    for ch in 0..MAX_CHANNELS {
        let (a, f) = if ch < count { (frame.amplitude[ch], frame.frequency_hz[ch]) } else { (0.0, 0.0) };
        put_f32(out, OFF_AMPLITUDE + 4 * ch, a);
        put_f32(out, OFF_FREQUENCY + 4 * ch, f);
    }
    let crc = crc32fast::hash(&out[..OFF_CRC]);
    put_u32(out, OFF_CRC, crc);
    FRAME_BYTES
}

/// Reads one frame, checking in this order: magic, version, `frame_bytes`, length, CRC, then
/// every field's range. Never panics.
pub fn decode(bytes: &[u8]) -> Result<DisplayFrame, WireError> {
    if bytes.len() < OFF_SEQ {
        return Err(WireError::Short { got: bytes.len() });
    }
    let magic: [u8; 4] = self::bytes(bytes, OFF_MAGIC);
    if magic != MAGIC {
        return Err(WireError::BadMagic { found: magic });
    }
    // Version before length: a newer, longer frame should say "unsupported version".
    let version = get_u16(bytes, OFF_VERSION);
    if version != VERSION {
        return Err(WireError::UnsupportedVersion { found: version });
    }
    let frame_bytes = get_u16(bytes, OFF_FRAME_BYTES);
    if usize::from(frame_bytes) != FRAME_BYTES {
        return Err(WireError::FrameBytes { found: frame_bytes });
    }
    if bytes.len() < FRAME_BYTES {
        return Err(WireError::Short { got: bytes.len() });
    }
    if bytes.len() > FRAME_BYTES {
        return Err(WireError::Long { got: bytes.len() });
    }
    let stored = get_u32(bytes, OFF_CRC);
    let computed = crc32fast::hash(&bytes[..OFF_CRC]);
    if stored != computed {
        return Err(WireError::BadCrc { stored, computed });
    }
    let mut frame = DisplayFrame {
        seq: get_u64(bytes, OFF_SEQ),
        deadline_ns: get_u64(bytes, OFF_DEADLINE),
        published_ns: get_u64(bytes, OFF_PUBLISHED),
        sent_ns: get_u64(bytes, OFF_SENT),
        force_n: [get_f32(bytes, OFF_FORCE), get_f32(bytes, OFF_FORCE + 4), get_f32(bytes, OFF_FORCE + 8)],
        force_norm_n: get_f32(bytes, OFF_NORM),
        contact: get_u32(bytes, OFF_CONTACT),
        faults: get_u32(bytes, OFF_FAULTS),
        method: get_u32(bytes, OFF_METHOD),
        channel_count: get_u16(bytes, OFF_CHANNEL_COUNT),
        flags: get_u16(bytes, OFF_FLAGS),
        amplitude: [0.0; MAX_CHANNELS],
        frequency_hz: [0.0; MAX_CHANNELS],
    };
    for ch in 0..usize::from(frame.channel_count).min(MAX_CHANNELS) {
        frame.amplitude[ch] = get_f32(bytes, OFF_AMPLITUDE + 4 * ch);
        frame.frequency_hz[ch] = get_f32(bytes, OFF_FREQUENCY + 4 * ch);
    }
    check_fields(&frame)?;
    Ok(frame)
}

/// The range checks shared by the binary and JSON decoders.
fn check_fields(frame: &DisplayFrame) -> Result<(), WireError> {
    if usize::from(frame.channel_count) > MAX_CHANNELS {
        return Err(WireError::ChannelCount { found: frame.channel_count });
    }
    if ![ContactCode::Free, ContactCode::InContact, ContactCode::Releasing].iter().any(|c| *c as u32 == frame.contact) {
        return Err(WireError::Contact { found: frame.contact });
    }
    if !frame.force_n.iter().all(|f| f.is_finite()) {
        return Err(WireError::NonFinite { field: "force_n" });
    }
    if !frame.force_norm_n.is_finite() {
        return Err(WireError::NonFinite { field: "force_norm_n" });
    }
    for ch in 0..usize::from(frame.channel_count) {
        let a = frame.amplitude[ch];
        if !(0.0..=1.0).contains(&a) {
            return Err(WireError::ChannelOutOfRange { field: "amplitude", channel: ch, value: a, range: "[0, 1]" });
        }
        let f = frame.frequency_hz[ch];
        if !(f.is_finite() && f >= 0.0) {
            return Err(WireError::ChannelOutOfRange {
                field: "frequency_hz",
                channel: ch,
                value: f,
                range: "[0, inf)",
            });
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// JSON form

/// The JSON form as written: channels are only those in use, so no `channel_count` key.
#[derive(Serialize)]
struct JsonFrameOut<'a> {
    magic: &'static str,
    version: u16,
    seq: u64,
    deadline_ns: u64,
    published_ns: u64,
    sent_ns: u64,
    force_n: [f32; 3],
    force_norm_n: f32,
    contact: u32,
    faults: u32,
    method: u32,
    flags: u16,
    amplitude: &'a [f32],
    frequency_hz: &'a [f32],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct JsonFrameIn {
    magic: String,
    version: u16,
    seq: u64,
    deadline_ns: u64,
    published_ns: u64,
    sent_ns: u64,
    force_n: [f32; 3],
    force_norm_n: f32,
    contact: u32,
    faults: u32,
    method: u32,
    flags: u16,
    amplitude: Vec<f32>,
    frequency_hz: Vec<f32>,
}

/// A JSON frame that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum JsonError {
    #[error("display frame JSON: {0}")]
    Syntax(#[from] serde_json::Error),
    #[error("display frame JSON: {0}")]
    Field(#[from] WireError),
    #[error("display frame JSON: field `frequency_hz` has {frequency} entries, `amplitude` has {amplitude}")]
    ChannelMismatch { amplitude: usize, frequency: usize },
}

/// Appends `frame` as one line of JSON (no newline) to `out`; reusing `out` avoids allocation
/// once it has grown. Fails only if a value cannot be represented (a non-finite float).
pub fn encode_json(frame: &DisplayFrame, out: &mut Vec<u8>) -> Result<(), JsonError> {
    // serde_json writes NaN as `null`, which no decoder would read back as a number: refuse it.
    check_fields(frame)?;
    let json = JsonFrameOut {
        magic: "HXFC",
        version: VERSION,
        seq: frame.seq,
        deadline_ns: frame.deadline_ns,
        published_ns: frame.published_ns,
        sent_ns: frame.sent_ns,
        force_n: frame.force_n,
        force_norm_n: frame.force_norm_n,
        contact: frame.contact,
        faults: frame.faults,
        method: frame.method,
        flags: frame.flags,
        amplitude: frame.amplitudes(),
        frequency_hz: frame.frequencies_hz(),
    };
    serde_json::to_writer(out, &json)?;
    Ok(())
}

/// Reads the JSON form, with the same field checks as [`decode`].
pub fn decode_json(text: &[u8]) -> Result<DisplayFrame, JsonError> {
    let j: JsonFrameIn = serde_json::from_slice(text)?;
    if j.magic.as_bytes() != MAGIC {
        let mut found = [0u8; 4];
        for (d, s) in found.iter_mut().zip(j.magic.bytes()) {
            *d = s;
        }
        return Err(WireError::BadMagic { found }.into());
    }
    if j.version != VERSION {
        return Err(WireError::UnsupportedVersion { found: j.version }.into());
    }
    if j.amplitude.len() > MAX_CHANNELS {
        return Err(WireError::ChannelCount { found: j.amplitude.len().min(usize::from(u16::MAX)) as u16 }.into());
    }
    if j.frequency_hz.len() != j.amplitude.len() {
        return Err(JsonError::ChannelMismatch { amplitude: j.amplitude.len(), frequency: j.frequency_hz.len() });
    }
    let mut frame = DisplayFrame {
        seq: j.seq,
        deadline_ns: j.deadline_ns,
        published_ns: j.published_ns,
        sent_ns: j.sent_ns,
        force_n: j.force_n,
        force_norm_n: j.force_norm_n,
        contact: j.contact,
        faults: j.faults,
        method: j.method,
        channel_count: j.amplitude.len() as u16,
        flags: j.flags,
        amplitude: [0.0; MAX_CHANNELS],
        frequency_hz: [0.0; MAX_CHANNELS],
    };
    frame.amplitude[..j.amplitude.len()].copy_from_slice(&j.amplitude);
    frame.frequency_hz[..j.frequency_hz.len()].copy_from_slice(&j.frequency_hz);
    check_fields(&frame)?;
    Ok(frame)
}

// ---------------------------------------------------------------------------------------------
// Serial framing: COBS(frame incl. CRC) followed by one 0x00 delimiter.

/// Bytes of a COBS-encoded frame (a payload under 254 bytes always takes exactly one more).
pub const COBS_FRAME_BYTES: usize = cobs::max_encoding_length(FRAME_BYTES);
/// Bytes one frame takes on a serial line: the COBS encoding plus the 0x00 delimiter.
pub const SERIAL_FRAME_BYTES: usize = COBS_FRAME_BYTES + 1;
/// Bits per byte on the line with 8N1 framing (start + 8 data + stop).
pub const BITS_PER_BYTE_8N1: u32 = 10;

/// Bytes per frame on a serial line (for `rate_hz · bytes · 10 <= baud`).
pub const fn bytes_per_serial_frame() -> usize {
    SERIAL_FRAME_BYTES
}

/// The highest frame rate an 8N1 serial line at `baud` carries (e.g. 115200 baud → 55.9 Hz;
/// 1 kHz needs ≥ 2.06 Mbaud).
pub fn max_rate_hz_for_baud(baud: u32) -> f64 {
    f64::from(baud) / (f64::from(BITS_PER_BYTE_8N1) * SERIAL_FRAME_BYTES as f64)
}

/// Encodes `frame` for a serial line: COBS of the binary frame, then 0x00. Returns the length.
pub fn encode_serial(frame: &DisplayFrame, out: &mut [u8; SERIAL_FRAME_BYTES]) -> usize {
    let mut raw = [0u8; FRAME_BYTES];
    encode(frame, &mut raw);
    // The output is sized for the worst case, so this cannot fail; 0 would be an empty frame.
    let n = cobs::try_encode(&raw, &mut out[..COBS_FRAME_BYTES]).unwrap_or(0);
    out[n] = 0x00;
    n + 1
}

/// A serial frame that cannot be used; the deframer has resynchronised on the next 0x00.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SerialError {
    #[error("serial frame: more than {COBS_FRAME_BYTES} bytes before a 0x00 delimiter (skipped to the next)")]
    TooLong,
    #[error("serial frame: invalid COBS encoding")]
    Cobs,
    #[error("serial frame: {0}")]
    Frame(#[from] WireError),
}

/// Incremental serial decoder: push bytes as they arrive, get a frame (or an error) at each 0x00.
/// After garbage, an overlong run or a bad frame it resynchronises on the next delimiter, so at
/// most one frame is lost. Holds a fixed buffer; never allocates.
#[derive(Debug, Clone)]
pub struct SerialDeframer {
    buf: [u8; COBS_FRAME_BYTES],
    len: usize,
    /// Skipping an overlong run up to the next delimiter.
    discarding: bool,
    pub frames_ok: u64,
    pub frames_bad: u64,
}

impl Default for SerialDeframer {
    fn default() -> Self {
        Self { buf: [0; COBS_FRAME_BYTES], len: 0, discarding: false, frames_ok: 0, frames_bad: 0 }
    }
}

impl SerialDeframer {
    pub fn new() -> Self {
        Self::default()
    }

    /// Feeds one byte; `Some` when it completed (or condemned) a frame.
    pub fn push(&mut self, byte: u8) -> Option<Result<DisplayFrame, SerialError>> {
        if byte == 0x00 {
            let len = std::mem::take(&mut self.len);
            if std::mem::take(&mut self.discarding) || len == 0 {
                // The overlong run was already reported; back-to-back delimiters are empty frames.
                return None;
            }
            let result = Self::decode_cobs(&self.buf[..len]);
            match result {
                Ok(_) => self.frames_ok += 1,
                Err(_) => self.frames_bad += 1,
            }
            return Some(result);
        }
        if self.discarding {
            return None;
        }
        if self.len == self.buf.len() {
            self.discarding = true;
            self.len = 0;
            self.frames_bad += 1;
            return Some(Err(SerialError::TooLong));
        }
        self.buf[self.len] = byte;
        self.len += 1;
        None
    }

    fn decode_cobs(encoded: &[u8]) -> Result<DisplayFrame, SerialError> {
        let mut raw = [0u8; FRAME_BYTES];
        let n = match cobs::decode(encoded, &mut raw) {
            Ok(n) => n,
            Err(cobs::DecodeError::TargetBufTooSmall) => return Err(SerialError::TooLong),
            Err(_) => return Err(SerialError::Cobs),
        };
        Ok(decode(&raw[..n])?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract::fault_flags;
    use proptest::prelude::*;

    fn sample_frame() -> DisplayFrame {
        let mut f = DisplayFrame {
            seq: 0x0102_0304_0506_0708,
            deadline_ns: 1_000_000_123,
            published_ns: 1_000_050_456,
            sent_ns: 1_000_080_789,
            force_n: [0.5, -1.25, 2.0],
            force_norm_n: 2.410_913,
            contact: ContactCode::InContact as u32,
            faults: fault_flags::CLAMPED | display_faults::SATURATED,
            method: 3,
            channel_count: 4,
            flags: frame_flags::FREQUENCY_VALID,
            ..Default::default()
        };
        f.amplitude[..4].copy_from_slice(&[0.0, 0.25, 0.5, 1.0]);
        f.frequency_hz[..4].copy_from_slice(&[80.0, 120.0, 200.0, 250.0]);
        f
    }

    fn offset(name: &str) -> usize {
        LAYOUT.iter().find(|(n, ..)| *n == name).map(|(_, o, ..)| *o).expect("field in LAYOUT")
    }

    #[test]
    fn display_wire_crc32_known_answer() {
        assert_eq!(crc32fast::hash(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32fast::hash(b""), 0);
    }

    #[test]
    fn display_wire_cobs_known_answers() {
        // The examples of Cheshire & Baker's COBS paper as tabulated on Wikipedia.
        let seq = |lo: u8, hi: u8| (lo..=hi).collect::<Vec<u8>>();
        let cases: Vec<(Vec<u8>, Vec<u8>)> = vec![
            (vec![0x00], vec![0x01, 0x01]),
            (vec![0x00, 0x00], vec![0x01, 0x01, 0x01]),
            (vec![0x00, 0x11, 0x00], vec![0x01, 0x02, 0x11, 0x01]),
            (vec![0x11, 0x22, 0x00, 0x33], vec![0x03, 0x11, 0x22, 0x02, 0x33]),
            (vec![0x11, 0x22, 0x33, 0x44], vec![0x05, 0x11, 0x22, 0x33, 0x44]),
            (vec![0x11, 0x00, 0x00, 0x00], vec![0x02, 0x11, 0x01, 0x01, 0x01]),
            (seq(0x01, 0xFE), [vec![0xFF], seq(0x01, 0xFE)].concat()),
            (seq(0x00, 0xFE), [vec![0x01, 0xFF], seq(0x01, 0xFE)].concat()),
            (seq(0x01, 0xFF), [vec![0xFF], seq(0x01, 0xFE), vec![0x02, 0xFF]].concat()),
            ([seq(0x02, 0xFF), vec![0x00]].concat(), [vec![0xFF], seq(0x02, 0xFF), vec![0x01, 0x01]].concat()),
            ([seq(0x03, 0xFF), vec![0x00, 0x01]].concat(), [vec![0xFE], seq(0x03, 0xFF), vec![0x02, 0x01]].concat()),
        ];
        for (raw, encoded) in cases {
            let mut out = vec![0u8; cobs::max_encoding_length(raw.len())];
            let n = cobs::try_encode(&raw, &mut out).expect("fits");
            assert_eq!(&out[..n], &encoded[..], "encoding {raw:02x?}");
            let mut back = vec![0u8; raw.len()];
            let m = cobs::decode(&[encoded.clone(), vec![0]].concat(), &mut back).expect("decodes");
            assert_eq!(&back[..m], &raw[..], "decoding {encoded:02x?}");
        }
    }

    #[test]
    fn display_wire_encode_places_fields_at_layout_offsets() {
        let f = sample_frame();
        let mut buf = [0u8; FRAME_BYTES];
        assert_eq!(encode(&f, &mut buf), FRAME_BYTES);
        assert_eq!(&buf[offset("magic")..][..4], b"HXFC");
        assert_eq!(get_u16(&buf, offset("version")), VERSION);
        assert_eq!(usize::from(get_u16(&buf, offset("frame_bytes"))), FRAME_BYTES);
        assert_eq!(get_u64(&buf, offset("seq")), f.seq);
        assert_eq!(get_u64(&buf, offset("deadline_ns")), f.deadline_ns);
        assert_eq!(get_u64(&buf, offset("published_ns")), f.published_ns);
        assert_eq!(get_u64(&buf, offset("sent_ns")), f.sent_ns);
        assert_eq!(get_f32(&buf, offset("force_n") + 4), f.force_n[1]);
        assert_eq!(get_f32(&buf, offset("force_norm_n")), f.force_norm_n);
        assert_eq!(get_u32(&buf, offset("contact")), f.contact);
        assert_eq!(get_u32(&buf, offset("faults")), f.faults);
        assert_eq!(get_u32(&buf, offset("method")), f.method);
        assert_eq!(get_u16(&buf, offset("channel_count")), 4);
        assert_eq!(get_u16(&buf, offset("flags")), frame_flags::FREQUENCY_VALID);
        assert_eq!(get_f32(&buf, offset("amplitude") + 4 * 3), 1.0);
        assert_eq!(get_f32(&buf, offset("frequency_hz") + 4 * 2), 200.0);
        assert_eq!(get_u32(&buf, offset("crc32")), crc32fast::hash(&buf[..offset("crc32")]));
        // Contiguous, in order, naturally aligned, covering the frame exactly.
        let mut next = 0;
        for (name, off, size, ty) in LAYOUT {
            assert_eq!(*off, next, "{name}");
            let elem = if ty.starts_with("u8") {
                1
            } else if ty.starts_with("u16") {
                2
            } else if ty.starts_with("u64") {
                8
            } else {
                4
            };
            assert_eq!(off % elem, 0, "{name} is not aligned");
            next = off + size;
        }
        assert_eq!(next, FRAME_BYTES);
    }

    /// Parses the layout table of docs/display-protocol.md (between its layout markers) and
    /// compares it with LAYOUT, so the document cannot drift from the encoder.
    #[test]
    fn display_wire_layout_matches_protocol_doc() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/display-protocol.md");
        let doc = std::fs::read_to_string(path).expect("docs/display-protocol.md is readable");
        let start = doc.find("<!-- layout:begin -->").expect("layout:begin marker");
        let end = doc.find("<!-- layout:end -->").expect("layout:end marker");
        let rows: Vec<(String, usize, usize, String)> = doc[start..end]
            .lines()
            .filter(|l| l.starts_with('|'))
            .map(|l| l.split('|').map(|c| c.trim().trim_matches('`').to_owned()).collect::<Vec<_>>())
            .filter(|cells| cells.get(1).is_some_and(|c| c.chars().all(|ch| ch.is_ascii_digit()) && !c.is_empty()))
            .map(|cells| {
                (cells[4].clone(), cells[1].parse().expect("offset"), cells[2].parse().expect("size"), cells[3].clone())
            })
            .collect();
        let expected: Vec<(String, usize, usize, String)> =
            LAYOUT.iter().map(|(n, o, s, t)| (n.to_string(), *o, *s, t.to_string())).collect();
        assert_eq!(rows, expected, "docs/display-protocol.md's layout table differs from wire::LAYOUT");
        assert!(doc.contains(&format!("{FRAME_BYTES} bytes")), "the doc states the frame length");
        assert!(doc.contains(&format!("{SERIAL_FRAME_BYTES} bytes")), "the doc states the serial frame length");
    }

    #[test]
    fn display_wire_decode_names_the_bad_field() {
        let mut buf = [0u8; FRAME_BYTES];
        encode(&sample_frame(), &mut buf);
        assert_eq!(decode(&buf), Ok(sample_frame()));
        assert_eq!(decode(&buf[..3]), Err(WireError::Short { got: 3 }));
        assert_eq!(decode(&buf[..100]), Err(WireError::Short { got: 100 }));
        assert_eq!(decode(&[&buf[..], &[0]].concat()), Err(WireError::Long { got: FRAME_BYTES + 1 }));

        let mut bad = buf;
        bad[0] = b'X';
        assert!(matches!(decode(&bad), Err(WireError::BadMagic { .. })));
        let mut bad = buf;
        bad[OFF_VERSION] = 2;
        assert_eq!(decode(&bad), Err(WireError::UnsupportedVersion { found: 2 }));
        let mut bad = buf;
        bad[OFF_SEQ] ^= 1;
        assert!(matches!(decode(&bad), Err(WireError::BadCrc { .. })));
        assert!(decode(&bad).unwrap_err().to_string().contains("crc32"));

        // Field checks run on frames whose CRC is right: re-encode with bad values.
        let reencode = |f: &mut dyn FnMut(&mut [u8; FRAME_BYTES])| {
            let mut b = buf;
            f(&mut b);
            let crc = crc32fast::hash(&b[..OFF_CRC]);
            put_u32(&mut b, OFF_CRC, crc);
            decode(&b)
        };
        assert_eq!(reencode(&mut |b| put_u16(b, OFF_CHANNEL_COUNT, 17)), Err(WireError::ChannelCount { found: 17 }));
        assert_eq!(reencode(&mut |b| put_u32(b, OFF_CONTACT, 9)), Err(WireError::Contact { found: 9 }));
        assert_eq!(
            reencode(&mut |b| put_f32(b, OFF_FORCE + 4, f32::NAN)),
            Err(WireError::NonFinite { field: "force_n" })
        );
        let err = reencode(&mut |b| put_f32(b, OFF_AMPLITUDE + 8, 1.5)).unwrap_err();
        assert_eq!(err.to_string(), "field `amplitude[2]`: 1.5 is outside [0, 1]");
    }

    #[test]
    fn display_wire_from_command_sanitises() {
        let cmd =
            ForceCommand { tick_seq: 7, force_n: [3.0, 4.0, 0.0], faults: fault_flags::CLAMPED, ..Default::default() };
        let mut ch = ChannelOutputs::zero(2);
        ch.amplitude[0] = f32::NAN;
        ch.amplitude[1] = 2.0;
        let f = DisplayFrame::from_command(&cmd, &ch, display_faults::WATCHDOG_ZEROED, 99);
        assert_eq!((f.seq, f.sent_ns, f.force_norm_n, f.channel_count), (7, 99, 5.0, 2));
        assert_eq!(f.amplitudes(), &[0.0, 1.0]);
        assert_eq!(f.faults, fault_flags::CLAMPED | display_faults::WATCHDOG_ZEROED);
        assert!(f.demands_zero());

        let huge = ForceCommand { force_n: [1e300, 0.0, 0.0], ..Default::default() };
        let f = DisplayFrame::from_command(&huge, &ChannelOutputs::zero(1), 0, 0);
        assert_eq!(f.force_n, [0.0; 3]);
        assert_ne!(f.faults & display_faults::NON_FINITE_FORCE, 0);
        let mut buf = [0u8; FRAME_BYTES];
        encode(&f, &mut buf);
        assert!(decode(&buf).is_ok());
    }

    #[test]
    fn display_wire_json_round_trip_and_errors() {
        let f = sample_frame();
        let mut out = Vec::new();
        encode_json(&f, &mut out).expect("encodes");
        let text = String::from_utf8(out.clone()).expect("utf8");
        assert!(text.starts_with("{\"magic\":\"HXFC\",\"version\":1,"), "{text}");
        assert!(text.contains("\"amplitude\":[0.0,0.25,0.5,1.0]"), "{text}");
        assert_eq!(decode_json(&out).expect("decodes"), f);

        let wrong = text.replace("\"version\":1", "\"version\":3");
        assert!(matches!(
            decode_json(wrong.as_bytes()),
            Err(JsonError::Field(WireError::UnsupportedVersion { found: 3 }))
        ));
        let unknown = text.replace("\"flags\"", "\"flagz\"");
        assert!(matches!(decode_json(unknown.as_bytes()), Err(JsonError::Syntax(_))));
        let mismatch = text.replace("\"frequency_hz\":[80.0,", "\"frequency_hz\":[");
        assert!(matches!(decode_json(mismatch.as_bytes()), Err(JsonError::ChannelMismatch { .. })));
        let mut nan = f;
        nan.force_norm_n = f32::NAN;
        assert!(encode_json(&nan, &mut Vec::new()).is_err());
    }

    #[test]
    fn display_wire_serial_frame_size_and_rate() {
        assert_eq!(SERIAL_FRAME_BYTES, FRAME_BYTES + 2);
        assert_eq!(bytes_per_serial_frame(), 206);
        let mut out = [0u8; SERIAL_FRAME_BYTES];
        assert_eq!(encode_serial(&sample_frame(), &mut out), SERIAL_FRAME_BYTES);
        assert_eq!(out[SERIAL_FRAME_BYTES - 1], 0);
        assert!(out[..SERIAL_FRAME_BYTES - 1].iter().all(|&b| b != 0));
        assert!((max_rate_hz_for_baud(115_200) - 55.92).abs() < 0.01);
        // 1 kHz needs 2.06 Mbaud: 2 Mbaud is not enough, 3 Mbaud is.
        assert!(max_rate_hz_for_baud(2_000_000) < 1000.0 && max_rate_hz_for_baud(3_000_000) >= 1000.0);
    }

    #[test]
    fn display_wire_serial_deframer_resynchronises() {
        let f = sample_frame();
        let mut one = [0u8; SERIAL_FRAME_BYTES];
        let n = encode_serial(&f, &mut one);
        let mut stream = vec![0x13, 0x37, 0xFF, 0x00]; // garbage, then a delimiter
        stream.extend_from_slice(&one[..n]);
        stream.extend_from_slice(&[0x42; 300]); // an overlong run with no delimiter
        stream.push(0x00);
        stream.extend_from_slice(&one[..n / 2]); // a torn frame …
        stream.extend_from_slice(&one[..n]); // … swallows the start of the next one
        stream.extend_from_slice(&one[..n]);
        let mut d = SerialDeframer::new();
        let results: Vec<_> = stream.iter().filter_map(|&b| d.push(b)).collect();
        assert!(results[0].is_err(), "garbage before the first delimiter");
        assert_eq!(results[1], Ok(f));
        assert_eq!(results[2], Err(SerialError::TooLong));
        assert!(results[3].is_err(), "torn frame");
        assert_eq!(results[4], Ok(f));
        assert_eq!(results.len(), 5);
        assert_eq!((d.frames_ok, d.frames_bad), (2, 3));
    }

    fn arb_frame() -> impl Strategy<Value = DisplayFrame> {
        let finite = || prop::num::f32::NORMAL | prop::num::f32::ZERO | prop::num::f32::SUBNORMAL;
        (
            (any::<u64>(), any::<u64>(), any::<u64>(), any::<u64>()),
            (prop::array::uniform3(finite()), finite(), 0u32..3, any::<u32>(), any::<u32>(), any::<u16>()),
            (0usize..=MAX_CHANNELS, prop::array::uniform16(0.0..=1.0f32), prop::array::uniform16(0.0..1000.0f32)),
        )
            .prop_map(|(stamps, values, channels)| {
                let (seq, deadline_ns, published_ns, sent_ns) = stamps;
                let (force_n, force_norm_n, contact, faults, method, flags) = values;
                let (count, amps, freqs) = channels;
                let mut f = DisplayFrame {
                    seq,
                    deadline_ns,
                    published_ns,
                    sent_ns,
                    force_n,
                    force_norm_n,
                    contact,
                    faults,
                    method,
                    channel_count: count as u16,
                    flags,
                    ..Default::default()
                };
                f.amplitude[..count].copy_from_slice(&amps[..count]);
                f.frequency_hz[..count].copy_from_slice(&freqs[..count]);
                f
            })
    }

    proptest! {
        #[test]
        fn display_wire_prop_binary_round_trip(f in arb_frame()) {
            let mut buf = [0u8; FRAME_BYTES];
            encode(&f, &mut buf);
            prop_assert_eq!(decode(&buf), Ok(f));
        }

        #[test]
        fn display_wire_prop_json_round_trip(f in arb_frame()) {
            let mut out = Vec::new();
            encode_json(&f, &mut out).expect("finite frame encodes");
            prop_assert_eq!(decode_json(&out).expect("decodes"), f);
        }

        #[test]
        fn display_wire_prop_serial_round_trip(frames in prop::collection::vec(arb_frame(), 1..5)) {
            let mut d = SerialDeframer::new();
            let mut got = Vec::new();
            for f in &frames {
                let mut out = [0u8; SERIAL_FRAME_BYTES];
                let n = encode_serial(f, &mut out);
                got.extend(out[..n].iter().filter_map(|&b| d.push(b)));
            }
            let want: Vec<_> = frames.into_iter().map(Ok).collect();
            prop_assert_eq!(got, want);
        }

        /// Fuzz-style: arbitrary bytes never panic any decoder, and a deframer fed garbage still
        /// decodes the next well-formed frame after a delimiter.
        #[test]
        fn display_wire_prop_decoders_never_panic(
            garbage in prop::collection::vec(any::<u8>(), 0..600), f in arb_frame(),
        ) {
            let _ = decode(&garbage);
            let _ = decode_json(&garbage);
            let mut d = SerialDeframer::new();
            for &b in &garbage {
                let _ = d.push(b);
            }
            let _ = d.push(0x00);
            let mut out = [0u8; SERIAL_FRAME_BYTES];
            let n = encode_serial(&f, &mut out);
            let results: Vec<_> = out[..n].iter().filter_map(|&b| d.push(b)).collect();
            prop_assert_eq!(results, vec![Ok(f)]);
        }

        /// A single corrupted byte (a burst of at most 8 bits) is always caught by the CRC; any
        /// number of flips never yields a frame that breaks a field check.
        #[test]
        fn display_wire_prop_corrupted_frames_are_rejected(
            f in arb_frame(), at in 0usize..FRAME_BYTES, x in 1u8..=255,
            flips in prop::collection::vec((0usize..FRAME_BYTES, 1u8..=255), 2..6),
        ) {
            let mut buf = [0u8; FRAME_BYTES];
            encode(&f, &mut buf);
            let mut one = buf;
            one[at] ^= x;
            prop_assert!(decode(&one).is_err());
            for (i, x) in flips {
                buf[i] ^= x;
            }
            if let Ok(g) = decode(&buf) {
                prop_assert!(check_fields(&g).is_ok());
            }
        }
    }
}
