//! Periodic-loop wake-up lateness on one core: the force loop's mechanics against a bare
//! sleep+spin loop and `cyclictest` (when installed), at several rates, with and without a vision
//! load, all in the same run.
//!
//! - force loop: the runtime's `Cycle` (absolute deadlines, sleep then spin) and each tick's work
//!   as force-synthesis does it — the estimator's push_* + tick (all six methods) + output shaping,
//!   a `ForceCommand` published over iceoryx2. Lateness = wake-up − deadline.
//! - bare loop: `clock_nanosleep` to (deadline − spin), spin to the deadline, no work: the floor
//!   of this loop design on this core.
//! - cyclictest: its own thread on the same core (`-a`), `clock_nanosleep` only (no spin), 1 µs
//!   histogram buckets; SCHED_FIFO (`-p`) only with `--realtime-priority`.
//! - vision load: a second process running the vision pipeline back to back on full frames,
//!   placed as the config places the vision service (`[vision] cpu`, `nice`, model `threads`):
//!   unpinned with the default config, on core 0 with the 2-core rig's.

use crate::Series;
use crate::micro::estimator_inputs;
use crate::report::{Row, Section};
use anyhow::{Context, bail};
use haptics_runtime::clock::{now_ns, sleep_until_ns};
use haptics_runtime::contract::ForceCommand;
use haptics_runtime::cycle::Cycle;
use haptics_runtime::estimation::{Estimator, EstimatorParams, Shaper, ShapingParams};
use haptics_runtime::transport::{self, Endpoint};
use std::io::BufRead;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

pub const FORCE_LOOP: &str = "force loop (Cycle + estimator + publish)";
pub const BARE_LOOP: &str = "bare sleep+spin loop";
pub const CYCLICTEST: &str = "cyclictest (clock_nanosleep)";
pub const IDLE: &str = "no load";
pub const VISION_LOAD: &str = "vision load";

/// Spin before each deadline: the force service's default (`force.spin_us`), at most half a period.
const SPIN_NS: u64 = 150_000;
/// The force and bare loops alternate in up to this many slices per rate and load (each slice at
/// least 200 ticks): this machine's stalls come in bursts of a second or more, which a few long
/// slices hand to one loop only.
const SLICES: u32 = 20;
/// The rate of the force loop, which the report's checks compare with the bare loop.
pub const CHECKED_RATE_HZ: u64 = 1000;

/// Time the hypervisor gave CPU `cpu` to something else (`steal` in /proc/stat), in ns; `None`
/// when the kernel does not report it.
fn steal_ns(cpu: usize) -> Option<u64> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let line = stat.lines().find(|l| l.split_whitespace().next() == Some(&format!("cpu{cpu}")))?;
    let ticks: u64 = line.split_whitespace().nth(8)?.parse().ok()?;
    // SAFETY: sysconf has no memory-safety preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    (hz > 0).then(|| ticks * (1_000_000_000 / hz as u64))
}

pub struct Plan {
    pub rates_hz: Vec<u64>,
    /// Per loop, rate and load.
    pub duration: Duration,
    /// Per loop and load at [`CHECKED_RATE_HZ`], the rate the checks compare: longer, because a
    /// host stall of tens of ms makes tens of late ticks in a row, which in a short loop is
    /// enough to move its p99 (this machine shows a few per minute).
    pub checked_duration: Duration,
    pub cpu: usize,
    pub realtime_priority: Option<i32>,
    /// Config whose `[vision]` models make the load; `None`: no load condition.
    pub vision_config: Option<std::path::PathBuf>,
    /// The config's `force.cpu_dma_latency_us`: held for the whole part, so all three loops
    /// run under the same idle-state limit (cyclictest is told not to set its own).
    pub cpu_dma_latency_us: Option<u32>,
}

/// Runs `f` on a new thread pinned to `cpu`, at SCHED_FIFO `priority` when given; returns its
/// result and what the OS refused.
pub fn on_measuring_thread<T: Send + 'static>(
    cpu: Option<usize>,
    priority: Option<i32>,
    f: impl FnOnce() -> anyhow::Result<T> + Send + 'static,
) -> anyhow::Result<(T, Vec<String>)> {
    std::thread::spawn(move || {
        let outcome = haptics_runtime::lifecycle::make_realtime(cpu, priority, false);
        f().map(|v| (v, outcome.refused))
    })
    .join()
    .map_err(|_| anyhow::anyhow!("a measuring thread panicked"))?
}

fn force_loop(period_ns: u64, duration: Duration) -> anyhow::Result<Series> {
    let instance = format!("bl{}-{period_ns}", std::process::id());
    transport::remove_stale_resources(&instance)?;
    let endpoint = Endpoint::open(&instance, "force")?;
    let publisher = endpoint.publisher::<ForceCommand>()?;
    let params = EstimatorParams::default();
    let mut estimator = Estimator::new(&params)?;
    let mut shaper = Shaper::new(&ShapingParams::default())?;
    let ticks = duration.as_nanos() as u64 / period_ns;
    // Inputs are made before the loop so the tick does what force-synthesis does, no more.
    let inputs: Vec<_> = (0..ticks.min(20_000)).map(estimator_inputs).collect();
    let mut series = Series::new(FORCE_LOOP);
    let mut cycle = Cycle::new(now_ns() + 2 * period_ns, period_ns, SPIN_NS.min(period_ns / 2), period_ns);
    for i in 0..ticks {
        let tick = cycle.wait_next();
        series.record_ns(tick.lateness_ns());
        let (k, g, v) = &inputs[(i as usize) % inputs.len()];
        estimator.push_kinematics(k);
        estimator.push_ground_truth(g);
        if let Some(v) = v {
            estimator.push_vision(v);
        }
        let out = estimator.tick(k.sample_ns);
        let shaped = shaper.shape(tick.woke_ns, &out.force_n, out.faults);
        publisher.send(ForceCommand {
            tick_seq: tick.seq,
            deadline_ns: tick.deadline_ns,
            published_ns: now_ns(),
            force_n: shaped.force_n,
            raw_force_n: out.force_n,
            faults: out.faults | shaped.flags,
            ..Default::default()
        })?;
        cycle.finish(&tick, now_ns());
    }
    Ok(series)
}

fn bare_loop(period_ns: u64, duration: Duration) -> Series {
    let spin_ns = SPIN_NS.min(period_ns / 2);
    let ticks = duration.as_nanos() as u64 / period_ns;
    let mut series = Series::new(BARE_LOOP);
    let start = now_ns() + 2 * period_ns;
    for i in 0..ticks {
        let deadline = start + i * period_ns;
        sleep_until_ns(deadline.saturating_sub(spin_ns));
        let mut woke = now_ns();
        while woke < deadline {
            std::hint::spin_loop();
            woke = now_ns();
        }
        series.record_ns(woke - deadline);
    }
    series
}

/// Parses cyclictest's `-h` histogram (`<µs> <count>` lines after `# Histogram`; overflows as
/// `# Histogram Overflows: <n>` are recorded at the histogram's limit).
pub fn parse_cyclictest(text: &str, limit_us: u64) -> anyhow::Result<Series> {
    let mut series = Series::new(CYCLICTEST);
    // Buckets run from `# Histogram` to the next comment line (the overflow cycle numbers that
    // may follow later are not buckets).
    let mut in_histogram = false;
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("# Histogram Overflows:") {
            let n: u64 = rest.trim().parse().with_context(|| format!("cyclictest line `{line}`"))?;
            if n > 0 {
                series.hist.record_n(limit_us * 1000, n).context("record cyclictest overflow")?;
            }
            in_histogram = false;
        } else if line == "# Histogram" {
            in_histogram = true;
        } else if line.starts_with('#') {
            in_histogram = false;
        } else if in_histogram {
            let mut cols = line.split_whitespace();
            let (Some(us), Some(n)) = (cols.next(), cols.next()) else { continue };
            let (us, n): (u64, u64) = (us.parse()?, n.parse()?);
            if n > 0 {
                series.hist.record_n((us * 1000).max(1), n).context("record cyclictest bucket")?;
            }
        }
    }
    if series.hist.is_empty() {
        bail!("cyclictest printed no histogram");
    }
    Ok(series)
}

fn cyclictest(period_ns: u64, duration: Duration, cpu: usize, priority: Option<i32>) -> anyhow::Result<Series> {
    const LIMIT_US: u64 = 20_000;
    let loops = duration.as_nanos() as u64 / period_ns;
    let mut cmd = Command::new("cyclictest");
    // --laptop: cyclictest would otherwise hold /dev/cpu_dma_latency at 0 for itself alone,
    // which the other loops do not get (see Plan::cpu_dma_latency_us).
    cmd.args(["-t1", "-q", "-m", "--laptop"])
        .arg(format!("-a{cpu}"))
        .arg(format!("-i{}", period_ns / 1000))
        .arg(format!("-l{loops}"))
        .arg(format!("-h{LIMIT_US}"));
    if let Some(p) = priority {
        cmd.arg(format!("-p{p}"));
    }
    let out = cmd.stdin(Stdio::null()).output().context("run cyclictest")?;
    if !out.status.success() {
        bail!("cyclictest failed ({}): {}", out.status, String::from_utf8_lossy(&out.stderr).trim());
    }
    parse_cyclictest(&String::from_utf8_lossy(&out.stdout), LIMIT_US)
}

pub fn cyclictest_installed() -> bool {
    Command::new("cyclictest").arg("--help").stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok()
}

/// A vision-load process, stopped (stdin closed, then waited for) when dropped.
struct VisionLoad {
    child: Child,
}

impl VisionLoad {
    fn start(exe: &Path, config: &Path, seconds: f64) -> anyhow::Result<Self> {
        let mut child = Command::new(exe)
            .arg("bench")
            .arg("--worker")
            .arg(format!("vision-load:{seconds}:{}", config.display()))
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("start the vision load")?;
        let stdout = child.stdout.take().context("vision load stdout")?;
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut line = String::new();
            let _ = std::io::BufReader::new(stdout).read_line(&mut line);
            let _ = tx.send(line);
        });
        let load = Self { child };
        match rx.recv_timeout(Duration::from_secs(60)) {
            Ok(line) if line.trim() == "ready" => Ok(load),
            Ok(line) => bail!("the vision load did not start (said `{}`)", line.trim()),
            Err(_) => bail!("the vision load was not ready within 60 s"),
        }
    }
}

impl Drop for VisionLoad {
    fn drop(&mut self) {
        drop(self.child.stdin.take());
        let deadline = std::time::Instant::now() + Duration::from_secs(5);
        while std::time::Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn run(plan: &Plan, exe: &Path, mut progress: impl FnMut(&str)) -> anyhow::Result<(Section, Vec<String>)> {
    let mut section = Section::new(
        "lateness",
        "Periodic-loop wake-up lateness on one core",
        &format!(
            "All loops on CPU {}, per rate and load; the force and bare loops alternate in up to 20 slices each, then cyclictest. force loop = the runtime's Cycle \
             (sleep, then spin {} µs) + estimator tick + shaping + a ForceCommand published over iceoryx2; \
             bare = the same sleep+spin with no work; cyclictest = clock_nanosleep only, 1 µs buckets. \
             vision load = the vision pipeline back to back on full frames in another process, on the \
             config's [vision] cpu, nice and model threads. \
             Ratio: p99 ÷ the bare loop's p99 at the same rate and load.",
            plan.cpu,
            SPIN_NS / 1000
        ),
    );
    section.x_name = Some("rate_hz".into());
    section.baseline = Some(BARE_LOOP.into());
    let mut refused = Vec::new();
    let have_cyclictest = cyclictest_installed();
    if !have_cyclictest {
        section.notes.push("cyclictest is not installed (apt package rt-tests): its rows are missing.".into());
    }
    let (_wakeup_latency, note) = crate::hold_wakeup_latency(plan.cpu_dma_latency_us);
    section.notes.push(note);
    let mut loads = vec![IDLE];
    if let Some(config) = &plan.vision_config {
        loads.push(VISION_LOAD);
        if let Ok(v) = crate::vision::vision_config(config) {
            let threads = v.models.keypoints.as_ref().map_or(1, |m| m.threads);
            let cpu = v.cpu.map_or("unpinned".to_owned(), |c| format!("on CPU {c}"));
            section
                .notes
                .push(format!("vision load: {cpu}, keypoint model at {threads} thread(s) ({}).", config.display()));
        }
    } else {
        section.notes.push("no vision models: the vision-load rows are missing.".into());
    }
    for load in loads {
        let _running = match (load, &plan.vision_config) {
            (VISION_LOAD, Some(config)) => {
                let seconds = (plan.duration.as_secs_f64() * plan.rates_hz.len() as f64
                    + plan.checked_duration.as_secs_f64())
                    * 3.0
                    + 30.0;
                Some(VisionLoad::start(exe, config, seconds)?)
            }
            _ => None,
        };
        for &rate in &plan.rates_hz {
            let period_ns = 1_000_000_000 / rate;
            let (cpu, prio) = (plan.cpu, plan.realtime_priority);
            // The two loops alternate in slices, so a burst of the machine's noise (another
            // tenant, the hypervisor) lands on both rather than on whichever ran at the time.
            let duration = if rate == CHECKED_RATE_HZ { plan.checked_duration } else { plan.duration };
            let slices = SLICES.min(((duration.as_nanos() as u64 / period_ns) / 200).max(1) as u32);
            let d = duration / slices;
            let (mut force, mut bare) = (Series::new(FORCE_LOOP), Series::new(BARE_LOOP));
            // Steal during each loop's slices: a host stall shows up here, not as the loop's cost.
            let mut stolen_ns = [Some(0u64); 2];
            let mut add_steal = |i: usize, before: Option<u64>| {
                stolen_ns[i] = match (stolen_ns[i], before, steal_ns(cpu)) {
                    (Some(sum), Some(b), Some(a)) => Some(sum + a.saturating_sub(b)),
                    _ => None,
                };
            };
            for _ in 0..slices {
                let before = steal_ns(cpu);
                let (f, r) = on_measuring_thread(Some(cpu), prio, move || force_loop(period_ns, d))?;
                add_steal(0, before);
                refused.extend(r);
                force.hist.add(&f.hist).context("merging force-loop slices")?;
                let before = steal_ns(cpu);
                let (b, _) = on_measuring_thread(Some(cpu), prio, move || Ok(bare_loop(period_ns, d)))?;
                add_steal(1, before);
                bare.hist.add(&b.hist).context("merging bare-loop slices")?;
            }
            if let [Some(f), Some(b)] = stolen_ns {
                section.notes.push(format!(
                    "{rate} Hz, {load}: the hypervisor stole {:.0} ms of CPU {cpu} during the force loop's \
                     {:.1} s and {:.0} ms during the bare loop's (/proc/stat steal, 10 ms resolution).",
                    f as f64 / 1e6,
                    duration.as_secs_f64(),
                    b as f64 / 1e6
                ));
            }
            section.rows.push(Row::of(&force, Some(rate as f64), load));
            section.rows.push(Row::of(&bare, Some(rate as f64), load));
            if have_cyclictest {
                match cyclictest(period_ns, duration, cpu, prio) {
                    Ok(s) => section.rows.push(Row::of(&s, Some(rate as f64), load)),
                    Err(e) => section.notes.push(format!("cyclictest at {rate} Hz ({load}): {e:#}")),
                }
            }
            progress(&format!("lateness {rate} Hz, {load}"));
        }
    }
    section.compute_ratios();
    refused.sort();
    refused.dedup();
    Ok((section, refused))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cyclictest_histogram_and_overflows_are_read() {
        let text = "# /dev/cpu_dma_latency set to 0us\n# Histogram\n000003 000010\n000004 000000\n000050 000002\n# Total: 000000012\n# Histogram Overflows: 00001\n# Thread 0:\n 00042\n";
        let s = parse_cyclictest(text, 100).expect("parses");
        assert_eq!(s.hist.len(), 13);
        assert!(s.hist.max() >= 99_000, "the overflow is recorded at the limit");
        assert!(parse_cyclictest("no histogram here", 100).is_err());
        let none = parse_cyclictest("# Histogram\n000003 000002\n# Histogram Overflows: 00000\n", 100).expect("parses");
        assert_eq!((none.hist.len(), none.hist.max() < 4_000), (2, true), "no overflow, no sample at the limit");
    }
}
