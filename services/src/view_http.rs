//! The view's HTTP side: a small HTTP/1.1 server on std's `TcpListener` (a thread per
//! connection, bounded), the page's embedded assets, and Server-Sent Events fed by a [`Hub`].
//!
//! Nothing here touches the pipeline: the view's data loop publishes events into the hub, each
//! connected page has a bounded queue, and a page that reads too slowly loses events (counted)
//! instead of slowing anything down.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

/// Connections served at once; more are answered 503.
const MAX_CONNECTIONS: usize = 16;
/// …of which at most this many event streams (pages that stay connected), so streams that are
/// held open without being read cannot lock the page itself out.
const MAX_EVENT_STREAMS: usize = 8;
/// The whole request head must arrive within this (a client trickling a byte at a time would
/// otherwise hold a connection for as long as it likes).
const REQUEST_HEAD_DEADLINE: Duration = Duration::from_secs(5);
/// Events a page may be behind before newer ones are dropped for it.
const CLIENT_QUEUE: usize = 256;
/// Longest request head accepted.
const MAX_REQUEST_BYTES: usize = 8192;
/// A stream with nothing to say sends a comment this often, so a dead page is noticed.
const KEEPALIVE: Duration = Duration::from_secs(1);

/// One embedded file.
struct Asset {
    path: &'static str,
    content_type: &'static str,
    body: &'static [u8],
}

/// The page and its vendored plotting library (uPlot, MIT licence, `assets/view/vendor/uplot/`).
const ASSETS: [Asset; 6] = [
    Asset { path: "/", content_type: "text/html; charset=utf-8", body: include_bytes!("../assets/view/index.html") },
    Asset { path: "/view.js", content_type: "text/javascript", body: include_bytes!("../assets/view/view.js") },
    Asset { path: "/view.css", content_type: "text/css", body: include_bytes!("../assets/view/view.css") },
    Asset {
        path: "/vendor/uplot/uPlot.iife.min.js",
        content_type: "text/javascript",
        body: include_bytes!("../assets/view/vendor/uplot/uPlot.iife.min.js"),
    },
    Asset {
        path: "/vendor/uplot/uPlot.min.css",
        content_type: "text/css",
        body: include_bytes!("../assets/view/vendor/uplot/uPlot.min.css"),
    },
    Asset {
        path: "/vendor/uplot/LICENSE",
        content_type: "text/plain; charset=utf-8",
        body: include_bytes!("../assets/view/vendor/uplot/LICENSE"),
    },
];

/// The vendored uPlot script and stylesheet, for pages that inline them (the report page).
pub fn uplot_assets() -> (&'static str, &'static str) {
    (
        include_str!("../assets/view/vendor/uplot/uPlot.iife.min.js"),
        include_str!("../assets/view/vendor/uplot/uPlot.min.css"),
    )
}

/// Where events go: every connected page's queue, plus the latest event of each "sticky" kind
/// (sent to a page when it connects, so it needs not wait for the next one).
#[derive(Default)]
pub struct Hub {
    clients: Mutex<Vec<crossbeam_channel::Sender<Arc<str>>>>,
    sticky: Mutex<BTreeMap<&'static str, Arc<str>>>,
    /// The latest thumbnail (PNG) and its frame sequence number.
    thumbnail: Mutex<Option<(u64, Arc<Vec<u8>>)>>,
    /// Events dropped because a page's queue was full.
    pub dropped: AtomicU64,
    connections: AtomicUsize,
    event_streams: AtomicUsize,
}

fn sse(kind: &str, data: &str) -> Arc<str> {
    format!("event: {kind}\ndata: {data}\n\n").into()
}

impl Hub {
    /// Sends an event to every page; a page whose queue is full loses it, a closed one is removed.
    pub fn broadcast(&self, kind: &'static str, data: &str) {
        self.send(sse(kind, data));
    }

    /// Like [`Self::broadcast`], and keeps the event for pages that connect later.
    pub fn broadcast_sticky(&self, kind: &'static str, data: &str) {
        let event = sse(kind, data);
        self.sticky.lock().unwrap_or_else(PoisonError::into_inner).insert(kind, event.clone());
        self.send(event);
    }

    fn send(&self, event: Arc<str>) {
        let mut clients = self.clients.lock().unwrap_or_else(PoisonError::into_inner);
        clients.retain(|c| match c.try_send(event.clone()) {
            Ok(()) => true,
            Err(crossbeam_channel::TrySendError::Full(_)) => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(crossbeam_channel::TrySendError::Disconnected(_)) => false,
        });
    }

    /// Pages connected to the event stream.
    pub fn clients(&self) -> usize {
        self.clients.lock().unwrap_or_else(PoisonError::into_inner).len()
    }

    /// Replaces the thumbnail served at `/thumbnail.png`.
    pub fn set_thumbnail(&self, frame_seq: u64, png: Vec<u8>) {
        *self.thumbnail.lock().unwrap_or_else(PoisonError::into_inner) = Some((frame_seq, Arc::new(png)));
    }

    fn subscribe(&self) -> crossbeam_channel::Receiver<Arc<str>> {
        let (tx, rx) = crossbeam_channel::bounded(CLIENT_QUEUE);
        for event in self.sticky.lock().unwrap_or_else(PoisonError::into_inner).values() {
            let _ = tx.try_send(event.clone());
        }
        self.clients.lock().unwrap_or_else(PoisonError::into_inner).push(tx);
        rx
    }
}

/// Binds `addr` (port 0: any free port); returns the listener and the address it got.
pub fn bind(addr: SocketAddr) -> std::io::Result<(TcpListener, SocketAddr)> {
    let listener = TcpListener::bind(addr)?;
    let local = listener.local_addr()?;
    Ok((listener, local))
}

/// Serves connections on a thread of its own until the process ends.
pub fn serve(listener: TcpListener, hub: Arc<Hub>) -> std::io::Result<()> {
    std::thread::Builder::new().name("view-http".into()).spawn(move || {
        for stream in listener.incoming() {
            let Ok(stream) = stream else { continue };
            let hub = hub.clone();
            if hub.connections.fetch_add(1, Ordering::AcqRel) >= MAX_CONNECTIONS {
                hub.connections.fetch_sub(1, Ordering::AcqRel);
                let _ = respond(&stream, "503 Service Unavailable", "text/plain", b"too many connections\n");
                continue;
            }
            let spawned = std::thread::Builder::new().name("view-conn".into()).spawn({
                let hub = hub.clone();
                move || {
                    let _ = handle(stream, &hub);
                    hub.connections.fetch_sub(1, Ordering::AcqRel);
                }
            });
            if spawned.is_err() {
                hub.connections.fetch_sub(1, Ordering::AcqRel);
            }
        }
    })?;
    Ok(())
}

fn respond(mut stream: &TcpStream, status: &str, content_type: &str, body: &[u8]) -> std::io::Result<()> {
    write!(
        stream,
        "HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n",
        body.len()
    )?;
    stream.write_all(body)?;
    stream.flush()
}

/// Reads the request head, within [`REQUEST_HEAD_DEADLINE`] of the call; returns the method and
/// the path without its query.
fn read_request(stream: &mut TcpStream) -> std::io::Result<Option<(String, String)>> {
    let deadline = std::time::Instant::now() + REQUEST_HEAD_DEADLINE;
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 1024];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        if left.is_zero() {
            return Ok(None);
        }
        stream.set_read_timeout(Some(left))?;
        let n = stream.read(&mut buf)?;
        if n == 0 || head.len() + n > MAX_REQUEST_BYTES {
            return Ok(None);
        }
        head.extend_from_slice(&buf[..n]);
    }
    let text = String::from_utf8_lossy(&head);
    let mut parts = text.lines().next().unwrap_or_default().split_whitespace();
    let (Some(method), Some(target)) = (parts.next(), parts.next()) else { return Ok(None) };
    let path = target.split('?').next().unwrap_or(target);
    Ok(Some((method.to_owned(), path.to_owned())))
}

fn handle(mut stream: TcpStream, hub: &Hub) -> std::io::Result<()> {
    stream.set_write_timeout(Some(Duration::from_secs(5)))?;
    let Some((method, path)) = read_request(&mut stream)? else {
        return respond(&stream, "400 Bad Request", "text/plain", b"bad request\n");
    };
    if method != "GET" {
        return respond(&stream, "405 Method Not Allowed", "text/plain", b"only GET\n");
    }
    if path == "/events" {
        if hub.event_streams.fetch_add(1, Ordering::AcqRel) >= MAX_EVENT_STREAMS {
            hub.event_streams.fetch_sub(1, Ordering::AcqRel);
            return respond(&stream, "503 Service Unavailable", "text/plain", b"too many event streams\n");
        }
        let streamed = stream_events(stream, hub);
        hub.event_streams.fetch_sub(1, Ordering::AcqRel);
        return streamed;
    }
    if path == "/thumbnail.png" {
        let thumbnail = hub.thumbnail.lock().unwrap_or_else(PoisonError::into_inner).clone();
        return match thumbnail {
            Some((_, png)) => respond(&stream, "200 OK", "image/png", &png),
            None => respond(&stream, "404 Not Found", "text/plain", b"no frame yet\n"),
        };
    }
    match ASSETS.iter().find(|a| a.path == path || (a.path == "/" && path == "/index.html")) {
        Some(a) => respond(&stream, "200 OK", a.content_type, a.body),
        None => respond(&stream, "404 Not Found", "text/plain", b"not found\n"),
    }
}

/// A Server-Sent Events stream until the page goes away or the view stops.
fn stream_events(mut stream: TcpStream, hub: &Hub) -> std::io::Result<()> {
    let events = hub.subscribe();
    write!(
        stream,
        "HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\nCache-Control: no-store\r\nConnection: keep-alive\r\n\r\nretry: 1000\n\n"
    )?;
    stream.flush()?;
    while !haptics_runtime::lifecycle::stop_requested() {
        match events.recv_timeout(KEEPALIVE) {
            Ok(event) => stream.write_all(event.as_bytes())?,
            Err(crossbeam_channel::RecvTimeoutError::Timeout) => stream.write_all(b": keepalive\n\n")?,
            Err(crossbeam_channel::RecvTimeoutError::Disconnected) => break,
        }
        stream.flush()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn get(addr: SocketAddr, path: &str) -> String {
        let mut s = TcpStream::connect(addr).unwrap();
        write!(s, "GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        out
    }

    #[test]
    fn serves_the_page_its_library_and_a_stream_with_sticky_events() {
        let hub = Arc::new(Hub::default());
        let (listener, addr) = bind("127.0.0.1:0".parse().unwrap()).unwrap();
        serve(listener, hub.clone()).unwrap();
        let page = get(addr, "/");
        assert!(page.starts_with("HTTP/1.1 200 OK") && page.contains("text/html"), "{page}");
        assert!(page.contains("/vendor/uplot/uPlot.iife.min.js"));
        assert!(get(addr, "/vendor/uplot/LICENSE").contains("MIT"));
        assert!(get(addr, "/nothing").starts_with("HTTP/1.1 404"));
        assert!(get(addr, "/thumbnail.png").starts_with("HTTP/1.1 404"));

        hub.broadcast_sticky("meta", "{\"a\":1}");
        let mut s = TcpStream::connect(addr).unwrap();
        write!(s, "GET /events HTTP/1.1\r\n\r\n").unwrap();
        // The sticky event arrives first; a broadcast once the page is subscribed follows it.
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        while hub.clients() == 0 {
            assert!(std::time::Instant::now() < deadline, "the page never subscribed");
            std::thread::sleep(Duration::from_millis(2));
        }
        hub.broadcast("tick", "{\"b\":2}");
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let mut got = String::new();
        let mut buf = [0u8; 512];
        while !got.contains("event: tick") {
            let n = s.read(&mut buf).unwrap();
            assert!(n > 0, "stream closed: {got}");
            got.push_str(&String::from_utf8_lossy(&buf[..n]));
        }
        assert!(got.contains("text/event-stream"), "{got}");
        let meta = got.find("event: meta\ndata: {\"a\":1}").unwrap();
        assert!(meta < got.find("event: tick\ndata: {\"b\":2}").unwrap(), "{got}");
    }

    #[test]
    fn event_streams_held_open_do_not_lock_the_page_out() {
        let hub = Arc::new(Hub::default());
        let (listener, addr) = bind("127.0.0.1:0".parse().unwrap()).unwrap();
        serve(listener, hub.clone()).unwrap();
        // Streams that are never read, as many as are allowed.
        let held: Vec<TcpStream> = (0..MAX_EVENT_STREAMS)
            .map(|_| {
                let mut s = TcpStream::connect(addr).unwrap();
                write!(s, "GET /events HTTP/1.1\r\n\r\n").unwrap();
                s
            })
            .collect();
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        while hub.clients() < MAX_EVENT_STREAMS {
            assert!(std::time::Instant::now() < deadline, "{} of {MAX_EVENT_STREAMS} subscribed", hub.clients());
            std::thread::sleep(Duration::from_millis(2));
        }
        assert!(get(addr, "/events").starts_with("HTTP/1.1 503"), "one stream too many");
        assert!(get(addr, "/").starts_with("HTTP/1.1 200 OK"), "the page still loads");
        drop(held);
    }
}
