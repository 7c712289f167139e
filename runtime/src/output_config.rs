//! The display side of the config: `[display]` (the display-output process) and every
//! `[[output]]` table (one device each). Every key is documented in `config/README.md`.
//!
//! An output table is parsed loosely (every key optional) and then *resolved* into a typed
//! [`OutputSpec`] for its `kind`, so that each mistake (an unknown kind, a key that belongs to the
//! other kind, an address that does not parse, a serial line too slow for its rate, a mapping that
//! is not monotone) is reported with its key path, all at once, before any process starts.

use crate::display::mapping::MappingParams;
use crate::display::wire;
use crate::validate::{Problem, Problems, key};
use serde::Deserialize;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;

/// `[display]`: the display-output process.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DisplayConfig {
    /// Core to pin display-output to. Absent: any core except `force.cpu` (when that is set).
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority (absent: normal scheduling); on a 2-core rig, the real-time core's
    /// lowest, so its 1 ms wake-ups are not held up by vision.
    pub realtime_priority: Option<i32>,
    /// The loop wakes on absolute deadlines this far apart (≤ 1000 µs, so silence is noticed
    /// within a millisecond), drains every command that arrived and sends.
    pub poll_us: u64,
    /// No new command for longer than this → every channel is driven to zero.
    pub watchdog_timeout_ms: f64,
    /// A command older than this when it arrives (a backlog after a stall) is not sent as live.
    pub max_command_age_ms: f64,
}

impl Default for DisplayConfig {
    fn default() -> Self {
        Self { cpu: None, realtime_priority: None, poll_us: 250, watchdog_timeout_ms: 3.0, max_command_age_ms: 50.0 }
    }
}

impl DisplayConfig {
    pub fn validate(&self, p: &mut Problems) {
        if let Some(cpu) = self.cpu {
            p.count("display.cpu", cpu as u64, 0, 1023);
        }
        if let Some(prio) = self.realtime_priority {
            p.count("display.realtime_priority", prio.max(0) as u64, 1, 99);
        }
        p.count("display.poll_us", self.poll_us, 50, 1000);
        // Timeout + one wake-up + one send stays within the 5 ms rule at the upper bound only if
        // the timeout itself is short; longer is allowed for slow devices but never beyond 1 s.
        p.range("display.watchdog_timeout_ms", self.watchdog_timeout_ms, 0.5, 1000.0);
        p.range("display.max_command_age_ms", self.max_command_age_ms, 1.0, 10_000.0);
    }
}

/// One `[[output]]` table as written (every key optional; [`OutputConfig::resolve`] checks them
/// against the `kind`).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OutputConfig {
    /// `udp` or `serial`.
    pub kind: String,
    /// A label for log lines and counters (default `output[i]`).
    pub name: Option<String>,
    /// UDP: destination `ip:port` (unicast or multicast).
    pub address: Option<String>,
    /// UDP: `binary` (the versioned datagram, default) or `json`.
    pub format: Option<String>,
    /// UDP: send every Nth command (tick_seq divisible by N); 1 = every command.
    pub every_nth: Option<u32>,
    /// UDP multicast: hop limit (default 1: the local network only).
    pub ttl: Option<u32>,
    /// UDP multicast: IPv4 address of the interface to send from (default: the routing table's).
    pub interface: Option<String>,
    /// Serial: the device path (`/dev/ttyACM0`, `/dev/ttyUSB0`, a pty).
    pub device: Option<PathBuf>,
    /// Serial: line speed (8N1).
    pub baud: Option<u32>,
    /// Serial: frames per second; must fit the line (`rate_hz · 206 B · 10 bit ≤ baud`).
    pub rate_hz: Option<f64>,
    /// Force → channel intensity.
    pub mapping: MappingParams,
}

/// The encoding of a UDP output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UdpFormat {
    Binary,
    Json,
}

/// A checked UDP output.
#[derive(Debug, Clone, PartialEq)]
pub struct UdpSpec {
    pub address: SocketAddr,
    pub format: UdpFormat,
    pub every_nth: u32,
    /// Multicast only.
    pub ttl: u32,
    /// Multicast only: the sending interface.
    pub interface: Option<Ipv4Addr>,
}

impl UdpSpec {
    pub fn is_multicast(&self) -> bool {
        self.address.ip().is_multicast()
    }
}

/// A checked serial output.
#[derive(Debug, Clone, PartialEq)]
pub struct SerialSpec {
    pub device: PathBuf,
    pub baud: u32,
    pub rate_hz: f64,
    /// Every Nth command is sent (tick_seq divisible by N) so the line never exceeds `rate_hz`.
    pub every_nth: u32,
}

/// What one output is, once checked.
#[derive(Debug, Clone, PartialEq)]
pub enum OutputKind {
    Udp(UdpSpec),
    Serial(SerialSpec),
}

/// One checked output.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputSpec {
    pub name: String,
    /// Its key path, `output[i]`.
    pub key: String,
    pub kind: OutputKind,
    pub mapping: MappingParams,
}

/// Default serial line speed.
pub const DEFAULT_BAUD: u32 = 115_200;
/// Default serial frame rate (fits 115200 baud: at most 55.9 Hz).
pub const DEFAULT_SERIAL_RATE_HZ: f64 = 50.0;

impl OutputConfig {
    /// Checks the table at index `index` for a force loop running at `command_period_us`, and
    /// returns the typed output or every problem (named `output[index].<key>`).
    pub fn resolve(&self, index: usize, command_period_us: u64) -> Result<OutputSpec, Vec<Problem>> {
        let parent = format!("output[{index}]");
        let k = |child: &str| key(&parent, child);
        let mut p = Problems::new();
        let only = |p: &mut Problems, present: bool, child: &str, kind: &str| {
            if present {
                p.push(k(child), format!("is only used with kind = \"{kind}\""));
            }
        };
        let kind = match self.kind.as_str() {
            "udp" => {
                only(&mut p, self.device.is_some(), "device", "serial");
                only(&mut p, self.baud.is_some(), "baud", "serial");
                only(&mut p, self.rate_hz.is_some(), "rate_hz", "serial");
                self.resolve_udp(&k, &mut p).map(OutputKind::Udp)
            }
            "serial" => {
                for (present, child) in [
                    (self.address.is_some(), "address"),
                    (self.format.is_some(), "format"),
                    (self.every_nth.is_some(), "every_nth"),
                    (self.ttl.is_some(), "ttl"),
                    (self.interface.is_some(), "interface"),
                ] {
                    only(&mut p, present, child, "udp");
                }
                self.resolve_serial(&k, &mut p, command_period_us).map(OutputKind::Serial)
            }
            "" => {
                p.push(k("kind"), "required: \"udp\" or \"serial\"");
                None
            }
            other => {
                p.push(k("kind"), format!("unknown output kind `{other}`: use \"udp\" or \"serial\""));
                None
            }
        };
        p.0.extend(self.mapping.validate(&k("mapping")));
        match kind {
            Some(kind) if p.is_empty() => Ok(OutputSpec {
                name: self.name.clone().unwrap_or_else(|| parent.clone()),
                key: parent,
                kind,
                mapping: self.mapping.clone(),
            }),
            _ => Err(p.0),
        }
    }

    fn resolve_udp(&self, k: &dyn Fn(&str) -> String, p: &mut Problems) -> Option<UdpSpec> {
        let address = match &self.address {
            None => {
                p.push(k("address"), "required for kind = \"udp\" (e.g. \"127.0.0.1:9000\")");
                None
            }
            Some(text) => match text.parse::<SocketAddr>() {
                Ok(a) if a.port() == 0 => {
                    p.push(k("address"), format!("`{text}` has port 0: give the receiver's port"));
                    None
                }
                Ok(a) if a.ip().is_unspecified() => {
                    p.push(k("address"), format!("`{text}` is the unspecified address: give the receiver's"));
                    None
                }
                Ok(a) => Some(a),
                Err(_) => {
                    p.push(k("address"), format!("`{text}` is not an ip:port (e.g. \"127.0.0.1:9000\")"));
                    None
                }
            },
        };
        let format = match self.format.as_deref() {
            None | Some("binary") => UdpFormat::Binary,
            Some("json") => UdpFormat::Json,
            Some(other) => {
                p.push(k("format"), format!("unknown format `{other}`: use \"binary\" or \"json\""));
                UdpFormat::Binary
            }
        };
        let every_nth = self.every_nth.unwrap_or(1);
        p.count(&k("every_nth"), u64::from(every_nth), 1, 1_000_000);
        let multicast = address.is_some_and(|a: SocketAddr| a.ip().is_multicast());
        if !multicast {
            for (present, child) in [(self.ttl.is_some(), "ttl"), (self.interface.is_some(), "interface")] {
                if present && address.is_some() {
                    p.push(k(child), "is only used with a multicast address");
                }
            }
        }
        let ttl = self.ttl.unwrap_or(1);
        p.count(&k("ttl"), u64::from(ttl), 1, 255);
        let interface = match &self.interface {
            None => None,
            Some(text) => match text.parse::<Ipv4Addr>() {
                Ok(ip) => Some(ip),
                Err(_) => {
                    p.push(k("interface"), format!("`{text}` is not an IPv4 address of a local interface"));
                    None
                }
            },
        };
        if let Some(a) = address
            && multicast
            && matches!(a.ip(), IpAddr::V6(_))
        {
            p.push(k("address"), format!("`{a}`: IPv6 multicast is not supported; use an IPv4 group (224.0.0.0/4)"));
        }
        if let Some(a) = address
            && !multicast
            && let Err(e) = route_exists(a)
        {
            p.push(
                k("address"),
                format!("`{a}` cannot be sent to from this host (no route, or a broadcast address): {e}"),
            );
        }
        Some(UdpSpec { address: address?, format, every_nth, ttl, interface })
    }

    fn resolve_serial(
        &self,
        k: &dyn Fn(&str) -> String,
        p: &mut Problems,
        command_period_us: u64,
    ) -> Option<SerialSpec> {
        let device = match &self.device {
            None => {
                p.push(k("device"), "required for kind = \"serial\" (e.g. \"/dev/ttyACM0\")");
                None
            }
            Some(d) if !d.exists() => {
                p.push(k("device"), format!("{} does not exist (is the device plugged in?)", d.display()));
                None
            }
            Some(d) => Some(d.clone()),
        };
        let baud = self.baud.unwrap_or(DEFAULT_BAUD);
        p.count(&k("baud"), u64::from(baud), 300, 20_000_000);
        let rate_hz = self.rate_hz.unwrap_or(DEFAULT_SERIAL_RATE_HZ);
        let max_hz = wire::max_rate_hz_for_baud(baud);
        let command_rate_hz = 1e6 / command_period_us.max(1) as f64;
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            p.push(k("rate_hz"), format!("must be a finite number > 0, got {rate_hz}"));
            return None;
        }
        if rate_hz > max_hz {
            p.push(
                k("rate_hz"),
                format!(
                    "{rate_hz} Hz does not fit {baud} baud: a frame is {} bytes (8N1, 10 bits each), so the line carries at most {max_hz:.1} Hz; lower rate_hz or raise baud (1 kHz needs {} baud)",
                    wire::SERIAL_FRAME_BYTES,
                    wire::SERIAL_FRAME_BYTES as u64 * u64::from(wire::BITS_PER_BYTE_8N1) * 1000
                ),
            );
        }
        let every_nth = serial_every_nth(rate_hz, command_rate_hz);
        Some(SerialSpec { device: device?, baud, rate_hz, every_nth })
    }
}

/// The decimation that keeps a serial output at or below `rate_hz` for commands at
/// `command_rate_hz`: the smallest N with `command_rate_hz / N <= rate_hz`.
pub fn serial_every_nth(rate_hz: f64, command_rate_hz: f64) -> u32 {
    let n = (command_rate_hz / rate_hz - 1e-9).ceil();
    if n.is_finite() && n >= 1.0 { n.min(1e6) as u32 } else { 1 }
}

/// At most this many `[[output]]` tables: display-output sends to every one on every command,
/// from one thread. On a 2-core machine under load, the command → send latency p50 was 0.28 ms
/// with 64 UDP outputs, 0.8 ms with 128 and 39 ms with 192, unflagged; 32 leaves a wide margin.
pub const MAX_OUTPUTS: usize = 32;

/// Checks every output table (and `[display]`), appending problems to `p`.
pub fn validate_outputs(display: &DisplayConfig, outputs: &[OutputConfig], command_period_us: u64, p: &mut Problems) {
    display.validate(p);
    if outputs.len() > MAX_OUTPUTS {
        p.push(
            "output",
            format!(
                "{} [[output]] tables: at most {MAX_OUTPUTS} (each is sent every command from one thread; fan out downstream, e.g. to a UDP multicast group, for more receivers)",
                outputs.len()
            ),
        );
    }
    for (i, output) in outputs.iter().enumerate() {
        if let Err(problems) = output.resolve(i, command_period_us) {
            p.0.extend(problems);
        }
    }
}

/// Whether the host has a route to `address`: connecting a UDP socket sends nothing but asks the
/// routing table, so "network unreachable" is a config error before any service starts.
fn route_exists(address: SocketAddr) -> std::io::Result<()> {
    let local: SocketAddr = match address {
        SocketAddr::V4(_) => (std::net::Ipv4Addr::UNSPECIFIED, 0).into(),
        SocketAddr::V6(_) => (std::net::Ipv6Addr::UNSPECIFIED, 0).into(),
    };
    std::net::UdpSocket::bind(local)?.connect(address)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys(text: &str) -> Vec<String> {
        #[derive(Deserialize)]
        struct Doc {
            output: Vec<OutputConfig>,
        }
        let doc: Doc = toml::from_str(text).unwrap();
        let mut p = Problems::new();
        validate_outputs(&DisplayConfig::default(), &doc.output, 1000, &mut p);
        p.0.into_iter().map(|p| p.key).collect()
    }

    #[test]
    fn a_good_udp_output_resolves() {
        assert!(keys("[[output]]\nkind = \"udp\"\naddress = \"127.0.0.1:9000\"\n").is_empty());
        assert!(
            keys("[[output]]\nkind = \"udp\"\naddress = \"239.1.2.3:9000\"\nttl = 2\ninterface = \"127.0.0.1\"\n")
                .is_empty()
        );
    }

    #[test]
    fn bad_outputs_name_their_keys() {
        assert_eq!(keys("[[output]]\nkind = \"tcp\"\n"), ["output[0].kind"]);
        assert_eq!(keys("[[output]]\nkind = \"udp\"\naddress = \"localhost\"\n"), ["output[0].address"]);
        // The limited broadcast address without SO_BROADCAST: Linux refuses to route to it, on
        // any host (a host without a route to a destination is refused the same way).
        assert_eq!(keys("[[output]]\nkind = \"udp\"\naddress = \"255.255.255.255:9000\"\n"), ["output[0].address"]);
        assert_eq!(keys("[[output]]\nkind = \"udp\"\naddress = \"127.0.0.1:9\"\nttl = 3\n"), ["output[0].ttl"]);
        assert_eq!(keys("[[output]]\nkind = \"serial\"\ndevice = \"/nonexistent/tty\"\n"), ["output[0].device"]);
        assert_eq!(
            keys(
                "[[output]]\nkind = \"udp\"\naddress = \"127.0.0.1:9\"\nmapping.exponent = nan\nmapping.curve = \"power\"\n"
            ),
            ["output[0].mapping.exponent"]
        );
        assert_eq!(
            keys(
                "[[output]]\nkind = \"udp\"\naddress = \"127.0.0.1:9\"\nmapping.deadband_n = 5.0\nmapping.saturation_n = 1.0\n"
            ),
            ["output[0].mapping.saturation_n"]
        );
    }

    #[test]
    fn more_outputs_than_one_thread_can_serve_are_refused() {
        let one = "[[output]]\nkind = \"udp\"\naddress = \"127.0.0.1:9000\"\n";
        assert!(keys(&one.repeat(MAX_OUTPUTS)).is_empty());
        assert_eq!(keys(&one.repeat(MAX_OUTPUTS + 1)), ["output"]);
    }

    #[test]
    fn a_serial_rate_the_line_cannot_carry_gives_the_figure() {
        let text = "[[output]]\nkind = \"serial\"\ndevice = \"/dev/null\"\nbaud = 115200\nrate_hz = 1000\n";
        #[derive(Deserialize)]
        struct Doc {
            output: Vec<OutputConfig>,
        }
        let doc: Doc = toml::from_str(text).unwrap();
        let err = doc.output[0].resolve(0, 1000).unwrap_err();
        assert_eq!(err[0].key, "output[0].rate_hz");
        assert!(err[0].message.contains("55.9 Hz"), "{}", err[0].message);
    }

    #[test]
    fn serial_decimation_keeps_the_rate_at_or_below_the_limit() {
        assert_eq!(serial_every_nth(50.0, 1000.0), 20);
        assert_eq!(serial_every_nth(55.9, 1000.0), 18);
        assert_eq!(serial_every_nth(1000.0, 1000.0), 1);
        assert_eq!(serial_every_nth(5000.0, 1000.0), 1);
    }
}
