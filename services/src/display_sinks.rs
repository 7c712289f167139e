//! Where display frames leave the host: a UDP socket (unicast or IPv4 multicast, binary or JSON)
//! or a serial line (COBS framing). Every send is non-blocking: a device that stops reading costs
//! a counted drop, never a wait.

use haptics_runtime::display::wire::{self, DisplayFrame, FRAME_BYTES, SERIAL_FRAME_BYTES};
use haptics_runtime::output_config::{SerialSpec, UdpFormat, UdpSpec};
use std::io::{ErrorKind, Write};
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, UdpSocket};
use std::time::Duration;

/// Opening an output failed; names the output's key.
#[derive(Debug, thiserror::Error)]
pub enum SinkError {
    #[error("{key}.address: cannot send to {address}: {source}")]
    Udp { key: String, address: SocketAddr, source: std::io::Error },
    #[error("{key}.device: cannot open {device} at {baud} baud: {message}")]
    Serial { key: String, device: String, baud: u32, message: String },
}

/// What one send did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sent {
    /// Handed to the kernel (for serial: possibly partly, the rest goes on the next flush).
    Yes,
    /// The socket or line would have blocked: dropped and counted.
    WouldBlock,
    /// Any other error (e.g. nobody listening on a connected UDP port): dropped and counted.
    Error,
}

/// A UDP destination.
pub struct UdpSink {
    socket: UdpSocket,
    format: UdpFormat,
    binary: [u8; FRAME_BYTES],
    json: Vec<u8>,
}

impl UdpSink {
    /// Binds an ephemeral local port, sets multicast TTL and interface when the address is a
    /// group, and connects to the destination (so an unreachable network fails here, named).
    pub fn open(key: &str, spec: &UdpSpec) -> Result<Self, SinkError> {
        let err = |source| SinkError::Udp { key: key.to_owned(), address: spec.address, source };
        let local: SocketAddr = match spec.address.ip() {
            IpAddr::V4(_) => (Ipv4Addr::UNSPECIFIED, 0).into(),
            IpAddr::V6(_) => (Ipv6Addr::UNSPECIFIED, 0).into(),
        };
        let socket = UdpSocket::bind(local).map_err(err)?;
        if spec.is_multicast() {
            socket.set_multicast_ttl_v4(spec.ttl).map_err(err)?;
            if let Some(interface) = spec.interface {
                set_multicast_interface_v4(&socket, interface).map_err(err)?;
            }
        }
        socket.connect(spec.address).map_err(err)?;
        socket.set_nonblocking(true).map_err(err)?;
        Ok(Self { socket, format: spec.format, binary: [0; FRAME_BYTES], json: Vec::with_capacity(2048) })
    }

    pub fn send(&mut self, frame: &DisplayFrame) -> Sent {
        let bytes: &[u8] = match self.format {
            UdpFormat::Binary => {
                let n = wire::encode(frame, &mut self.binary);
                &self.binary[..n]
            }
            UdpFormat::Json => {
                self.json.clear();
                if wire::encode_json(frame, &mut self.json).is_err() {
                    return Sent::Error;
                }
                &self.json
            }
        };
        match self.socket.send(bytes) {
            Ok(_) => Sent::Yes,
            Err(e) if e.kind() == ErrorKind::WouldBlock => Sent::WouldBlock,
            Err(_) => Sent::Error,
        }
    }
}

fn set_multicast_interface_v4(socket: &UdpSocket, interface: Ipv4Addr) -> std::io::Result<()> {
    use std::os::fd::AsRawFd;
    let addr = libc::in_addr { s_addr: u32::from_ne_bytes(interface.octets()) };
    // SAFETY: setsockopt reads `size_of::<in_addr>()` bytes from a live local value; the fd is
    // the socket we own for the duration of the call.
    let rc = unsafe {
        libc::setsockopt(
            socket.as_raw_fd(),
            libc::IPPROTO_IP,
            libc::IP_MULTICAST_IF,
            (&addr as *const libc::in_addr).cast(),
            std::mem::size_of::<libc::in_addr>() as libc::socklen_t,
        )
    };
    if rc == 0 { Ok(()) } else { Err(std::io::Error::last_os_error()) }
}

/// A serial line. A frame the line could not take whole is finished on later flushes; a new
/// frame while one is still pending is dropped (counted), so framing stays intact.
pub struct SerialSink {
    port: serialport::TTYPort,
    frame: [u8; SERIAL_FRAME_BYTES],
    pending: [u8; SERIAL_FRAME_BYTES],
    pending_from: usize,
    pending_to: usize,
}

impl SerialSink {
    pub fn open(key: &str, spec: &SerialSpec) -> Result<Self, SinkError> {
        let port = serialport::new(spec.device.to_string_lossy(), spec.baud)
            .timeout(Duration::ZERO)
            .open_native()
            .map_err(|e| SinkError::Serial {
                key: key.to_owned(),
                device: spec.device.display().to_string(),
                baud: spec.baud,
                message: e.to_string(),
            })?;
        Ok(Self {
            port,
            frame: [0; SERIAL_FRAME_BYTES],
            pending: [0; SERIAL_FRAME_BYTES],
            pending_from: 0,
            pending_to: 0,
        })
    }

    /// Writes what is pending; true when nothing is left.
    pub fn flush(&mut self) -> bool {
        while self.pending_from < self.pending_to {
            match self.port.write(&self.pending[self.pending_from..self.pending_to]) {
                Ok(0) => return false,
                Ok(n) => self.pending_from += n,
                Err(_) => return false,
            }
        }
        true
    }

    pub fn send(&mut self, frame: &DisplayFrame) -> Sent {
        if !self.flush() {
            return Sent::WouldBlock;
        }
        let n = wire::encode_serial(frame, &mut self.frame);
        match self.port.write(&self.frame[..n]) {
            Ok(written) => {
                if written < n {
                    self.pending[..n - written].copy_from_slice(&self.frame[written..n]);
                    self.pending_from = 0;
                    self.pending_to = n - written;
                }
                Sent::Yes
            }
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => Sent::WouldBlock,
            Err(_) => Sent::Error,
        }
    }
}

/// One output's transport.
#[allow(clippy::large_enum_variant, reason = "one per output, built once at start; its buffers live inline on purpose")]
pub enum Sink {
    Udp(UdpSink),
    Serial(SerialSink),
}

impl Sink {
    pub fn send(&mut self, frame: &DisplayFrame) -> Sent {
        match self {
            Sink::Udp(s) => s.send(frame),
            Sink::Serial(s) => s.send(frame),
        }
    }

    /// Finishes partly written serial frames (no-op for UDP).
    pub fn flush(&mut self) {
        if let Sink::Serial(s) = self {
            s.flush();
        }
    }
}
