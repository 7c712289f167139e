//! The link between hosts over Zenoh: the one module that names zenoh (as `transport.rs` is the
//! one naming iceoryx2). A [`Link`] is one Zenoh session in peer or client mode on explicit TCP
//! endpoints (multicast scouting off: a lab network is not assumed to carry it, and a test on
//! loopback must not find other tests' sessions); it declares publishers with a per-service
//! congestion control and priority, callback subscribers, and the clock-sync query/reply.
//!
//! Zenoh runs its own threads (a tokio runtime inside the crate); every call here is its
//! synchronous API (`wait()`), so nothing else in the project is async.

use std::sync::Arc;
use std::time::Duration;
use zenoh::Wait;
use zenoh::qos::{CongestionControl, Priority};

/// Peer or client session (`[bridge] mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkMode {
    Peer,
    Client,
}

/// What opens a session.
#[derive(Debug, Clone)]
pub struct LinkConfig {
    pub mode: LinkMode,
    /// Endpoints to connect to (`tcp/<host>:<port>`).
    pub connect: Vec<String>,
    /// Endpoints to listen on (peer mode).
    pub listen: Vec<String>,
}

/// How a publisher treats a congested link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PublishQos {
    /// true: wait for room (nothing lost: recordings); false: drop the sample (latest wins).
    pub block: bool,
    /// Zenoh's real-time priority (state and force) instead of data.
    pub realtime: bool,
    /// Send at once, unbatched (lowest latency for small messages).
    pub express: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum LinkOpenError {
    #[error("bridge config for zenoh: {key}: {message}")]
    Config { key: &'static str, message: String },
    #[error("cannot open the zenoh session (mode {mode:?}, connect {connect:?}, listen {listen:?}): {message}")]
    Open { mode: LinkMode, connect: Vec<String>, listen: Vec<String>, message: String },
}

#[derive(Debug, thiserror::Error)]
pub enum LinkPortError {
    #[error("cannot declare a zenoh {port} on `{key}`: {message}")]
    Declare { port: &'static str, key: String, message: String },
}

#[derive(Debug, thiserror::Error)]
#[error("cannot publish on zenoh key `{key}`: {message}")]
pub struct LinkSendError {
    pub key: String,
    pub message: String,
}

/// One Zenoh session.
pub struct Link {
    session: zenoh::Session,
}

fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).unwrap_or_else(|_| "[]".into())
}

impl Link {
    /// Opens the session; returns once it is up (connections to peers that are not there yet
    /// are retried by Zenoh in the background).
    pub fn open(config: &LinkConfig) -> Result<Self, LinkOpenError> {
        let mut z = zenoh::Config::default();
        let mode = match config.mode {
            LinkMode::Peer => "\"peer\"",
            LinkMode::Client => "\"client\"",
        };
        let set = |z: &mut zenoh::Config, key: &'static str, value: &str| {
            z.insert_json5(key, value).map_err(|e| LinkOpenError::Config { key, message: e.to_string() })
        };
        set(&mut z, "mode", mode)?;
        set(&mut z, "connect/endpoints", &json_list(&config.connect))?;
        set(&mut z, "listen/endpoints", &json_list(&config.listen))?;
        set(&mut z, "scouting/multicast/enabled", "false")?;
        // Keep retrying a peer that is not up yet (the other host may start later), in the
        // background: opening does not wait for it.
        set(&mut z, "connect/timeout_ms", "0")?;
        set(&mut z, "connect/exit_on_failure", "false")?;
        let session = zenoh::open(z).wait().map_err(|e| LinkOpenError::Open {
            mode: config.mode,
            connect: config.connect.clone(),
            listen: config.listen.clone(),
            message: e.to_string(),
        })?;
        Ok(Self { session })
    }

    /// A publisher on `key`.
    pub fn publisher(&self, key: &str, qos: PublishQos) -> Result<LinkPublisher, LinkPortError> {
        let inner = self
            .session
            .declare_publisher(key.to_owned())
            .congestion_control(if qos.block { CongestionControl::Block } else { CongestionControl::Drop })
            .priority(if qos.realtime { Priority::RealTime } else { Priority::Data })
            .express(qos.express)
            .wait()
            .map_err(|e| LinkPortError::Declare { port: "publisher", key: key.to_owned(), message: e.to_string() })?;
        Ok(LinkPublisher { inner, key: key.to_owned() })
    }

    /// A subscriber on `key`; `on_payload` runs on a Zenoh thread for every sample (keep it
    /// short: hand the bytes to a channel).
    pub fn subscriber(
        &self,
        key: &str,
        on_payload: impl Fn(&[u8]) + Send + Sync + 'static,
    ) -> Result<LinkSubscriber, LinkPortError> {
        let inner = self
            .session
            .declare_subscriber(key.to_owned())
            .callback(move |sample| on_payload(&sample.payload().to_bytes()))
            .wait()
            .map_err(|e| LinkPortError::Declare { port: "subscriber", key: key.to_owned(), message: e.to_string() })?;
        Ok(LinkSubscriber { _inner: inner })
    }

    /// Answers queries on `key` with `answer(request payload)` (the clock-sync server).
    pub fn queryable(
        &self,
        key: &str,
        answer: impl Fn(&[u8]) -> Vec<u8> + Send + Sync + 'static,
    ) -> Result<LinkQueryable, LinkPortError> {
        let answer = Arc::new(answer);
        let inner = self
            .session
            .declare_queryable(key.to_owned())
            .callback(move |query| {
                let request = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                let reply = answer(&request);
                // A reply that cannot go out is a lost exchange; the asker times out and retries.
                let _ = query.reply(query.key_expr().clone(), reply).wait();
            })
            .wait()
            .map_err(|e| LinkPortError::Declare { port: "queryable", key: key.to_owned(), message: e.to_string() })?;
        Ok(LinkQueryable { _inner: inner })
    }

    /// Sends one query with `payload` to `key` and returns the first reply's payload, or `None`
    /// when nobody answered within `timeout`. Blocks the calling thread.
    pub fn query(&self, key: &str, payload: Vec<u8>, timeout: Duration) -> Option<Vec<u8>> {
        let replies = self.session.get(key.to_owned()).payload(payload).timeout(timeout).wait().ok()?;
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                return Some(sample.payload().to_bytes().into_owned());
            }
        }
        None
    }
}

/// A declared publisher.
pub struct LinkPublisher {
    inner: zenoh::pubsub::Publisher<'static>,
    key: String,
}

impl LinkPublisher {
    /// Publishes `payload` (copied into Zenoh's buffers). With `block = false` a congested link
    /// drops it inside Zenoh, without an error.
    pub fn put(&self, payload: &[u8]) -> Result<(), LinkSendError> {
        self.inner
            .put(payload.to_vec())
            .wait()
            .map_err(|e| LinkSendError { key: self.key.clone(), message: e.to_string() })
    }

    pub fn key(&self) -> &str {
        &self.key
    }
}

/// A declared subscriber: samples flow to its callback until it is dropped.
pub struct LinkSubscriber {
    _inner: zenoh::pubsub::Subscriber<()>,
}

/// A declared queryable: queries are answered until it is dropped.
pub struct LinkQueryable {
    _inner: zenoh::query::Queryable<()>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc;

    fn free_port() -> u16 {
        std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
    }

    /// Two sessions on loopback TCP (one listens, one connects, no scouting) exchange a sample
    /// and a query, in peer and in client mode.
    #[test]
    fn two_sessions_on_loopback_exchange_samples_and_queries() {
        for mode in [LinkMode::Peer, LinkMode::Client] {
            let endpoint = format!("tcp/127.0.0.1:{}", free_port());
            let a = Link::open(&LinkConfig { mode: LinkMode::Peer, connect: vec![], listen: vec![endpoint.clone()] })
                .unwrap();
            let b = Link::open(&LinkConfig { mode, connect: vec![endpoint], listen: vec![] }).unwrap();
            let (tx, rx) = mpsc::sync_channel::<Vec<u8>>(16);
            let _sub = a.subscriber("haptics/t/x", move |p| drop(tx.try_send(p.to_vec()))).unwrap();
            let _q = a.queryable("haptics/t/q", |req| [req, b"!"].concat()).unwrap();
            let publisher =
                b.publisher("haptics/t/x", PublishQos { block: false, realtime: true, express: true }).unwrap();
            // Declarations propagate asynchronously: publish until the first sample arrives.
            let mut got = None;
            for _ in 0..200 {
                publisher.put(b"hello").unwrap();
                if let Ok(p) = rx.recv_timeout(Duration::from_millis(20)) {
                    got = Some(p);
                    break;
                }
            }
            assert_eq!(got.as_deref(), Some(&b"hello"[..]), "{mode:?}");
            // The queryable's declaration can reach `b` after the subscriber's: a query before
            // then finds no queryable and returns at once, so query until one answers.
            let mut reply = None;
            for _ in 0..100 {
                reply = b.query("haptics/t/q", b"ping".to_vec(), Duration::from_secs(2));
                if reply.is_some() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            assert_eq!(reply.as_deref(), Some(&b"ping!"[..]), "{mode:?}");
        }
    }
}
