//! `[bridge]` and `[part.<name>]`: the bridge between hosts and split deployments
//! (config/README.md documents every key; config/split-vision.toml is the example).

use crate::validate::Problems;
use serde::Deserialize;
use std::collections::BTreeMap;

/// The services a bridge can carry, by their name under `haptics/` (iceoryx2 service name
/// `haptics/<name>`, Zenoh key `haptics/<instance>/<name>`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum BridgedService {
    KinematicState,
    VisionEstimate,
    ForceCommand,
    GroundTruth,
    StereoFrame,
}

impl BridgedService {
    pub const ALL: [Self; 5] =
        [Self::KinematicState, Self::VisionEstimate, Self::ForceCommand, Self::GroundTruth, Self::StereoFrame];

    /// The name in `export`/`import` lists and in the Zenoh key.
    pub fn name(self) -> &'static str {
        match self {
            Self::KinematicState => "kinematics/state",
            Self::VisionEstimate => "vision/estimate",
            Self::ForceCommand => "force/command",
            Self::GroundTruth => "twin/ground_truth",
            Self::StereoFrame => "camera/stereo",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.name() == name)
    }

    /// The service that publishes it (whose liveness a remote copy stands in for).
    pub fn producer(self) -> &'static str {
        match self {
            Self::KinematicState | Self::GroundTruth => "kinematics",
            Self::VisionEstimate => "vision-inference",
            Self::ForceCommand => "force-synthesis",
            Self::StereoFrame => "camera-ingest",
        }
    }

    /// Latest-wins (drop on congestion) unless configured otherwise: state, force and frames are
    /// worthless late; a remote recorder of commands sets `congestion = "block"`.
    pub fn default_congestion(self) -> Congestion {
        Congestion::Drop
    }

    /// Zenoh's real-time priority and unbatched sends for the small 1 kHz messages.
    pub fn is_realtime(self) -> bool {
        !matches!(self, Self::StereoFrame)
    }

    fn names() -> String {
        Self::ALL.map(Self::name).join(", ")
    }
}

/// `[bridge] mode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BridgeMode {
    /// A peer: listens (`listen`) and/or connects (`connect`) to other peers directly.
    #[default]
    Peer,
    /// A client of a Zenoh router or peer at `connect`.
    Client,
}

/// What a publisher does when the link cannot take a sample now.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Congestion {
    /// Drop it: latest wins (state, force, frames).
    Drop,
    /// Wait for room: nothing is lost (recordings).
    Block,
}

/// How frames cross the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FrameEncoding {
    /// The 3.1 MB as they are (93 MB/s at 30 Hz: a 1 Gb/s link's worth).
    #[default]
    Raw,
    /// Each view as a baseline JPEG of `jpeg_quality`.
    Jpeg,
}

/// `[bridge.service."<name>"]`: one carried service's options.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServiceLinkConfig {
    /// Absent: the service's default (`drop`).
    pub congestion: Option<Congestion>,
    /// `camera/stereo` only.
    pub frames: FrameEncoding,
    /// `camera/stereo` with `frames = "jpeg"`: 1–100.
    pub jpeg_quality: u8,
}

impl Default for ServiceLinkConfig {
    fn default() -> Self {
        Self { congestion: None, frames: FrameEncoding::Raw, jpeg_quality: 85 }
    }
}

/// `[bridge]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BridgeConfig {
    pub mode: BridgeMode,
    /// Endpoints to connect to, `tcp/<host>:<port>` (no multicast scouting: explicit only).
    pub connect: Vec<String>,
    /// Endpoints to listen on, `tcp/<address>:<port>`.
    pub listen: Vec<String>,
    /// Local services published to `haptics/<this instance>/<name>`.
    pub export: Vec<String>,
    /// Remote services, `<instance>/<name>`, published into the local instance.
    pub import: Vec<String>,
    /// An importing bridge that hears nothing from a remote instance for this long (after the
    /// first contact) exits: its death is a producer loss for force-synthesis (fast fade).
    pub link_timeout_ms: f64,
    /// Heartbeat period of every bridge (what keeps a quiet link from looking dead).
    pub heartbeat_ms: f64,
    /// Period of the loop that drains the exported local services.
    pub poll_us: u64,
    /// Period of the clock-offset exchange with each remote instance.
    pub clock_sync_ms: f64,
    /// Per-service options, keyed by service name.
    pub service: BTreeMap<String, ServiceLinkConfig>,
}

impl Default for BridgeConfig {
    fn default() -> Self {
        Self {
            mode: BridgeMode::Peer,
            connect: Vec::new(),
            listen: Vec::new(),
            export: Vec::new(),
            import: Vec::new(),
            link_timeout_ms: 50.0,
            heartbeat_ms: 1.0,
            poll_us: 200,
            clock_sync_ms: 100.0,
            service: BTreeMap::new(),
        }
    }
}

/// One parsed `import` entry.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Import {
    pub instance: String,
    pub service: BridgedService,
}

impl BridgeConfig {
    /// The exported services (valid after validation).
    pub fn exports(&self) -> Vec<BridgedService> {
        self.export.iter().filter_map(|e| BridgedService::from_name(e)).collect()
    }

    /// The imports (valid after validation).
    pub fn imports(&self) -> Vec<Import> {
        self.import.iter().filter_map(|i| parse_import(i).ok()).collect()
    }

    /// The options of a service (its defaults when not configured).
    pub fn options(&self, service: BridgedService) -> ServiceLinkConfig {
        self.service.get(service.name()).cloned().unwrap_or_default()
    }

    pub fn congestion(&self, service: BridgedService) -> Congestion {
        self.options(service).congestion.unwrap_or(service.default_congestion())
    }

    pub fn validate(&self, prefix: &str, p: &mut Problems) {
        let key = |k: &str| format!("{prefix}.{k}");
        for (list, entries) in [("connect", &self.connect), ("listen", &self.listen)] {
            for (i, e) in entries.iter().enumerate() {
                if let Err(m) = check_endpoint(e) {
                    p.push(format!("{prefix}.{list}[{i}]"), m);
                }
            }
        }
        if self.mode == BridgeMode::Client && self.connect.is_empty() {
            p.push(key("connect"), "a client needs at least one endpoint to connect to");
        }
        if self.connect.is_empty() && self.listen.is_empty() {
            p.push(key("listen"), "give `listen` or `connect` endpoints: the bridge finds no peer by scouting");
        }
        for (i, e) in self.export.iter().enumerate() {
            if BridgedService::from_name(e).is_none() {
                p.push(
                    format!("{prefix}.export[{i}]"),
                    format!("unknown service `{e}`; one of {}", BridgedService::names()),
                );
            }
        }
        for (i, e) in self.import.iter().enumerate() {
            if let Err(m) = parse_import(e) {
                p.push(format!("{prefix}.import[{i}]"), m);
            }
        }
        for name in self.service.keys() {
            if BridgedService::from_name(name).is_none() {
                p.push(
                    format!("{prefix}.service.\"{name}\""),
                    format!("unknown service `{name}`; one of {}", BridgedService::names()),
                );
            }
        }
        for (name, s) in &self.service {
            if !(1..=100).contains(&s.jpeg_quality) {
                p.push(
                    format!("{prefix}.service.\"{name}\".jpeg_quality"),
                    format!("{} is out of range 1..=100", s.jpeg_quality),
                );
            }
            if s.frames == FrameEncoding::Jpeg && name != BridgedService::StereoFrame.name() {
                p.push(format!("{prefix}.service.\"{name}\".frames"), "only `camera/stereo` carries frames");
            }
        }
        p.range(&key("link_timeout_ms"), self.link_timeout_ms, 2.0, 60_000.0);
        p.range(&key("heartbeat_ms"), self.heartbeat_ms, 0.1, 1000.0);
        if self.heartbeat_ms.is_finite()
            && self.link_timeout_ms.is_finite()
            && self.heartbeat_ms * 2.0 > self.link_timeout_ms
        {
            p.push(key("heartbeat_ms"), format!("must be at most half of link_timeout_ms ({})", self.link_timeout_ms));
        }
        p.count(&key("poll_us"), self.poll_us, 50, 100_000);
        p.range(&key("clock_sync_ms"), self.clock_sync_ms, 10.0, 60_000.0);
    }
}

/// `tcp/<host>:<port>`: the only transport this build has.
fn check_endpoint(e: &str) -> Result<(), String> {
    let Some(addr) = e.strip_prefix("tcp/") else {
        return Err(format!("`{e}`: only `tcp/<host>:<port>` endpoints are supported"));
    };
    match addr.rsplit_once(':') {
        Some((host, port)) if !host.is_empty() && port.parse::<u16>().is_ok() => Ok(()),
        _ => Err(format!("`{e}`: expected `tcp/<host>:<port>` with a port 0-65535")),
    }
}

/// `<instance>/<service>` of an import entry.
pub fn parse_import(entry: &str) -> Result<Import, String> {
    let Some((instance, service)) = entry.split_once('/') else {
        return Err(format!("`{entry}`: expected `<instance>/<service>`, e.g. `vision-host/vision/estimate`"));
    };
    if !crate::transport::is_valid_instance(instance) {
        return Err(format!(
            "`{entry}`: instance `{instance}` is invalid: use 1-32 characters of a-z, 0-9, '-' or '_'"
        ));
    }
    let service = BridgedService::from_name(service)
        .ok_or_else(|| format!("`{entry}`: unknown service `{service}`; one of {}", BridgedService::names()))?;
    Ok(Import { instance: instance.to_owned(), service })
}

/// `[part.<name>]`: what one host of a split deployment runs (`haptics run --part <name>`).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PartConfig {
    /// Replaces `run.instance`.
    pub instance: Option<String>,
    /// Replaces `run.services`.
    pub services: Option<Vec<String>>,
    /// Replaces `[bridge]`.
    pub bridge: Option<BridgeConfig>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn problems(b: &BridgeConfig) -> Vec<String> {
        let mut p = Problems::new();
        b.validate("bridge", &mut p);
        p.0.into_iter().map(|p| p.to_string()).collect()
    }

    #[test]
    fn every_bad_entry_is_named_by_its_key() {
        let b = BridgeConfig {
            connect: vec!["udp/1.2.3.4:5".into(), "tcp/localhost:99999".into()],
            export: vec!["vision/estimates".into()],
            import: vec!["Host/vision/estimate".into(), "a/none".into(), "noslash".into()],
            link_timeout_ms: f64::NAN,
            ..Default::default()
        };
        let errs = problems(&b);
        for key in [
            "bridge.connect[0]",
            "bridge.connect[1]",
            "bridge.export[0]",
            "bridge.import[0]",
            "bridge.import[1]",
            "bridge.import[2]",
            "bridge.link_timeout_ms",
        ] {
            assert!(errs.iter().any(|e| e.starts_with(&format!("{key}:"))), "{key} not in {errs:?}");
        }
    }

    #[test]
    fn a_good_bridge_validates_and_resolves() {
        let b = BridgeConfig {
            listen: vec!["tcp/127.0.0.1:7447".into()],
            export: vec!["vision/estimate".into()],
            import: vec!["force-host/twin/ground_truth".into()],
            ..Default::default()
        };
        assert_eq!(problems(&b), Vec::<String>::new());
        assert_eq!(b.exports(), [BridgedService::VisionEstimate]);
        assert_eq!(b.imports(), [Import { instance: "force-host".into(), service: BridgedService::GroundTruth }]);
        assert_eq!(b.congestion(BridgedService::ForceCommand), Congestion::Drop);
    }
}
