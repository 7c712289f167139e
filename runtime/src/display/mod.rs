//! The pure, device-facing half of "force reaches the hand": what a display output does with a
//! [`ForceCommand`](crate::contract::ForceCommand) before it leaves the host.
//!
//! - [`mapping`]: force in newtons → per-channel actuator intensity in [0, 1] (deadband, gain
//!   curve, saturation, minimum perceptible level, channel layout, vibrotactile modulation);
//! - [`wire`]: the versioned binary datagram (UDP), its JSON form, and serial framing (COBS);
//! - [`watchdog`]: the zero-on-silence state machine every hop downstream runs.
//!
//! Like the other math modules this reads no clock and does no I/O: time comes in as `now_ns`.
//! The protocol a device builder needs is in `docs/display-protocol.md`.

pub mod mapping;
pub mod watchdog;
pub mod wire;

/// Fault bits the display side adds to a command's [`fault_flags`](crate::contract::fault_flags).
///
/// The command's own bits use the low 16 bits; the display side owns the high 16, so the two never
/// collide and a device sees both in one `faults` word.
pub mod display_faults {
    /// Upstream (force synthesis) has been silent longer than the watchdog timeout; every channel
    /// is forced to zero until a new sequence arrives.
    pub const WATCHDOG_ZEROED: u32 = 1 << 16;
    /// At least one channel reached the mapping's saturation force this frame.
    pub const SATURATED: u32 = 1 << 17;
    /// The command carried a non-finite or out-of-range force; the frame's force is zeroed.
    pub const NON_FINITE_FORCE: u32 = 1 << 18;
    /// Bits reserved for the display side.
    pub const DISPLAY_MASK: u32 = 0xFFFF_0000;
}

/// Most channels one output drives (and one datagram carries): fixed so mapping and encoding never
/// allocate.
pub const MAX_CHANNELS: usize = 16;
