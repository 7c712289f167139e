//! Fan-out: one publisher, 1, 2, 4, 8 subscribers (threads of a second process, one iceoryx2 port
//! each) of `ForceCommand` at 1 kHz and of the stereo frame at 100 Hz. Per subscriber count:
//! the publisher's `send` (it writes one offset per subscriber) and the delivery latency of every
//! reception (receive − `published_ns`). ForceCommand subscribers poll and yield between polls;
//! frame subscribers sleep on the arrival event, as the vision service does. Subscribers run at
//! normal priority (eight real-time spinners would starve a 2-core machine).

use crate::Series;
use crate::lateness::on_measuring_thread;
use crate::report::{Row, Section};
use anyhow::{Context, bail};
use haptics_runtime::clock::now_ns;
use haptics_runtime::contract::{ForceCommand, STEREO_FRAME_BYTES};
use haptics_runtime::cycle::Cycle;
use haptics_runtime::transport::{self, Endpoint, FRAME_MAX_SUBSCRIBERS, FrameShape};
use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

pub const COUNTS: [usize; 4] = [1, 2, 4, 8];
const SHAPE: FrameShape = FrameShape { frame_bytes: STEREO_FRAME_BYTES, max_subscribers: 8 };
const FRAME_PERIOD_NS: u64 = 10_000_000;
const FORCE_PERIOD_NS: u64 = 1_000_000;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Force,
    Frame,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::Force => "force",
            Kind::Frame => "frame",
        }
    }
}

pub struct Plan {
    pub counts: Vec<usize>,
    pub duration: Duration,
    pub realtime_priority: Option<i32>,
}

pub fn run(plan: &Plan, exe: &Path, mut progress: impl FnMut(&str)) -> anyhow::Result<Section> {
    let mut section = Section::new(
        "fanout",
        "Fan-out to 1, 2, 4, 8 subscribers",
        &format!(
            "One publisher (this process, measuring thread), N subscriber threads in a second process. \
             ForceCommand at 1 kHz (subscribers poll + yield), stereo frames ({STEREO_FRAME_BYTES} B) at 100 Hz \
             (subscribers wait on the arrival event; the pipeline itself admits {FRAME_MAX_SUBSCRIBERS}). \
             delivery = every reception, receive − published_ns; send = the publisher's send call. \
             Ratio: p99 ÷ the same series' p99 with 1 subscriber."
        ),
    );
    section.x_name = Some("subscribers".into());
    for kind in [Kind::Force, Kind::Frame] {
        for &n in &plan.counts {
            let (delivery, send, expected) = measure(plan, exe, kind, n)?;
            let lost = expected.saturating_mul(n as u64).saturating_sub(delivery.hist.len());
            if lost > 0 {
                section.notes.push(format!(
                    "{} × {n}: {lost} of {} receptions missed (a subscriber that was not scheduled before the next message lost the older one: newest wins).",
                    kind.name(),
                    expected * n as u64
                ));
            }
            section.rows.push(Row::of(&delivery, Some(n as f64), ""));
            section.rows.push(Row::of(&send, Some(n as f64), ""));
            progress(&format!("fan-out {} × {n}", kind.name()));
        }
    }
    let firsts: Vec<Row> = section.rows.iter().filter(|r| r.x == Some(1.0)).cloned().collect();
    for row in &mut section.rows {
        let base = firsts.iter().find(|b| b.series == row.series).filter(|b| b.p99_ns > 0);
        row.p99_ratio_to_baseline = base.map(|b| row.p99_ns as f64 / b.p99_ns as f64);
    }
    Ok(section)
}

/// (delivery, send, messages sent) for `n` subscribers of `kind`.
fn measure(plan: &Plan, exe: &Path, kind: Kind, n: usize) -> anyhow::Result<(Series, Series, u64)> {
    let instance = format!("bf{}-{}-{n}", std::process::id(), kind.name());
    transport::remove_stale_resources(&instance)?;
    let mut child = Command::new(exe)
        .arg("bench")
        .arg("--worker")
        .arg(format!("fanout:{instance}:{}:{n}", kind.name()))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .context("start the fan-out subscribers")?;
    let result = (|| {
        let stdout = child.stdout.take().context("fan-out stdout")?;
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        // The publisher comes first (it creates the services), then the subscribers say ready.
        let (inst, d, prio) = (instance.clone(), plan.duration, plan.realtime_priority);
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<()>();
        let (go_tx, go_rx) = std::sync::mpsc::channel::<()>();
        let publisher = std::thread::spawn(move || {
            on_measuring_thread(None, prio, move || publish(&inst, kind, d, ready_tx, go_rx)).map(|(v, _)| v)
        });
        ready_rx.recv_timeout(Duration::from_secs(10)).context("the fan-out publisher did not start")?;
        match rx.recv_timeout(Duration::from_secs(20)) {
            Ok(line) if line == "ready" => {}
            Ok(line) => bail!("fan-out subscribers said `{line}` instead of ready"),
            Err(_) => bail!("fan-out subscribers were not ready within 20 s"),
        }
        go_tx.send(()).context("start the fan-out publisher")?;
        let (send, sent) = publisher.join().map_err(|_| anyhow::anyhow!("fan-out publisher panicked"))??;
        drop(child.stdin.take());
        let mut delivery = Series::new(format!("{} delivery", kind_label(kind)));
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match rx.recv_timeout(left) {
                Ok(line) if line == "done" => break,
                Ok(line) => delivery.record_ns(line.parse().with_context(|| format!("fan-out line `{line}`"))?),
                Err(_) => bail!("fan-out subscribers did not finish within 20 s"),
            }
        }
        Ok((delivery, send, sent))
    })();
    if result.is_err() {
        let _ = child.kill();
    }
    let status = child.wait().context("wait for the fan-out subscribers")?;
    let measured = result?;
    if !status.success() {
        bail!("fan-out subscribers failed ({status})");
    }
    Ok(measured)
}

fn kind_label(kind: Kind) -> &'static str {
    match kind {
        Kind::Force => "ForceCommand",
        Kind::Frame => "frame",
    }
}

fn publish(
    instance: &str,
    kind: Kind,
    duration: Duration,
    ready: std::sync::mpsc::Sender<()>,
    go: std::sync::mpsc::Receiver<()>,
) -> anyhow::Result<(Series, u64)> {
    let endpoint = Endpoint::open(instance, "publisher")?;
    let mut send = Series::new(format!("{} send", kind_label(kind)));
    let period_ns = if kind == Kind::Force { FORCE_PERIOD_NS } else { FRAME_PERIOD_NS };
    let ticks = duration.as_nanos() as u64 / period_ns;
    let force = (kind == Kind::Force).then(|| endpoint.publisher::<ForceCommand>()).transpose()?;
    let frames = (kind == Kind::Frame).then(|| endpoint.frame_publisher_shaped(SHAPE)).transpose()?;
    let _ = ready.send(());
    go.recv_timeout(Duration::from_secs(30)).context("no start from the fan-out driver")?;
    let mut cycle = Cycle::new(now_ns() + period_ns, period_ns, 150_000, period_ns);
    for seq in 0..ticks {
        let tick = cycle.wait_next();
        if let Some(p) = &force {
            let t0 = now_ns();
            p.send(ForceCommand {
                tick_seq: seq,
                deadline_ns: tick.deadline_ns,
                published_ns: t0,
                ..Default::default()
            })?;
            send.record_ns(now_ns() - t0);
        }
        if let Some(f) = &frames {
            let mut loan = f.loan()?;
            loan.header_mut().seq = seq;
            let t0 = now_ns();
            loan.send(t0)?;
            send.record_ns(now_ns() - t0);
        }
    }
    Ok((send, ticks))
}

/// The subscriber process: `spec` is `<instance>:<force|frame>:<n>`. Prints `ready` when every
/// port exists, one latency (ns) per reception after stdin closes, then `done`.
pub fn worker(spec: &str) -> anyhow::Result<()> {
    let parts: Vec<&str> = spec.split(':').collect();
    let [instance, kind, n] = parts[..] else { bail!("fan-out worker spec `{spec}` is not <instance>:<kind>:<n>") };
    let kind = match kind {
        "force" => Kind::Force,
        "frame" => Kind::Frame,
        other => bail!("fan-out worker kind `{other}` is not force or frame"),
    };
    let n: usize = n.parse().with_context(|| format!("fan-out worker count `{n}`"))?;
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<anyhow::Result<()>>();
    let threads: Vec<_> = (0..n)
        .map(|i| {
            let (instance, stop, ready) = (instance.to_owned(), stop.clone(), ready_tx.clone());
            std::thread::spawn(move || -> anyhow::Result<Vec<u64>> {
                let endpoint = Endpoint::open(&instance, &format!("sub{i}"))?;
                let mut latencies = Vec::new();
                match kind {
                    Kind::Force => {
                        let sub = endpoint.subscriber::<ForceCommand>()?;
                        let _ = ready.send(Ok(()));
                        while !stop.load(Ordering::Relaxed) {
                            sub.drain(|c| latencies.push(now_ns().saturating_sub(c.published_ns)))?;
                            std::thread::yield_now();
                        }
                    }
                    Kind::Frame => {
                        let sub = endpoint.frame_subscriber_shaped(SHAPE)?;
                        let _ = ready.send(Ok(()));
                        while !stop.load(Ordering::Relaxed) {
                            if let Some(f) = sub.wait_for_frame(Duration::from_millis(50))? {
                                latencies.push(now_ns().saturating_sub(f.header().published_ns));
                            }
                        }
                    }
                }
                Ok(latencies)
            })
        })
        .collect();
    drop(ready_tx);
    for _ in 0..n {
        ready_rx.recv_timeout(Duration::from_secs(10)).context("a fan-out subscriber did not start")??;
    }
    let mut out = std::io::stdout().lock();
    writeln!(out, "ready")?;
    out.flush()?;
    let _ = std::io::stdin().read_to_end(&mut Vec::new());
    stop.store(true, Ordering::Relaxed);
    for t in threads {
        let latencies = t.join().map_err(|_| anyhow::anyhow!("a fan-out subscriber panicked"))??;
        for ns in latencies {
            writeln!(out, "{ns}")?;
        }
    }
    writeln!(out, "done")?;
    out.flush()?;
    Ok(())
}
