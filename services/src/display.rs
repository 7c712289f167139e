//! display-output: force reaches the hand. Subscribes to `ForceCommand` and drives every
//! configured `[[output]]` (UDP datagrams, serial frames) through its own mapping.
//!
//! The loop wakes on absolute deadlines every `display.poll_us` (≤ 1 ms), whether or not a
//! command arrived, so silence is noticed: it drains what arrived, sends each new command to the
//! outputs it is due on, then asks the watchdog whether upstream has been silent longer than
//! `display.watchdog_timeout_ms`. While it has, every output gets a zero frame carrying
//! `WATCHDOG_ZEROED` at its own rate, so the device sees the zero. One line is logged when the
//! watchdog trips and one when commands resume.
//!
//! It is a separate process from force synthesis: a device that stops reading costs counted drops
//! here and can never block or slow the force loop.

use crate::common::{self, ServiceArgs};
use crate::display_sinks::{Sent, SerialSink, Sink, UdpSink};
use anyhow::Context;
use haptics_runtime::contract::{ForceCommand, fault_flags};
use haptics_runtime::cycle::Cycle;
use haptics_runtime::display::display_faults;
use haptics_runtime::display::mapping::{ChannelOutputs, Mapping};
use haptics_runtime::display::watchdog::{Arrival, Watchdog};
use haptics_runtime::display::wire::DisplayFrame;
use haptics_runtime::latency::{StageId, StageSet};
use haptics_runtime::output_config::{OutputKind, OutputSpec};
use haptics_runtime::{clock, lifecycle};

/// Service name (node name, report file name).
pub const SERVICE: &str = "display-output";

/// After a stop request, how long display-output keeps forwarding while force synthesis fades out.
const STOP_GRACE_NS: u64 = 2_000_000_000;

/// Sends per output.
#[derive(Debug, Default, Clone, Copy)]
pub struct OutputCounts {
    pub frames_sent: u64,
    pub zero_frames_sent: u64,
    pub drops_would_block: u64,
    pub send_errors: u64,
}

/// One configured output: mapping, transport, rate, counts.
pub struct Output {
    pub name: String,
    mapping: Mapping,
    sink: Sink,
    every_nth: u64,
    /// While silent, a zero frame this often.
    zero_period_ns: u64,
    next_zero_ns: u64,
    stage: StageId,
    pub counts: OutputCounts,
}

impl Output {
    fn send(&mut self, frame: &DisplayFrame) -> bool {
        match self.sink.send(frame) {
            Sent::Yes => {
                self.counts.frames_sent += 1;
                true
            }
            Sent::WouldBlock => {
                self.counts.drops_would_block += 1;
                false
            }
            Sent::Error => {
                self.counts.send_errors += 1;
                false
            }
        }
    }

    /// A new live command: mapped and sent when this output is due on its sequence.
    fn on_command(&mut self, command: &ForceCommand, stages: &mut StageSet) {
        if !command.tick_seq.is_multiple_of(self.every_nth) {
            return;
        }
        let channels = self.mapping.map(command.force_n);
        let sent_ns = clock::now_ns();
        let frame = DisplayFrame::from_command(command, &channels, 0, sent_ns);
        if self.send(&frame) {
            stages.record_between(self.stage, command.published_ns, sent_ns);
        }
    }

    /// Upstream is silent: a zero frame at this output's rate.
    fn on_silent(&mut self, last: &ForceCommand, now_ns: u64, force: bool) {
        if !force && now_ns < self.next_zero_ns {
            return;
        }
        self.next_zero_ns = (self.next_zero_ns + self.zero_period_ns).max(now_ns + self.zero_period_ns / 2);
        let channels = ChannelOutputs::zero(self.mapping.channel_count());
        let mut frame = DisplayFrame::from_command(last, &channels, display_faults::WATCHDOG_ZEROED, clock::now_ns());
        frame.zero_outputs();
        if self.send(&frame) {
            self.counts.zero_frames_sent += 1;
        }
    }
}

/// Opens every output of the config (binding sockets, opening serial lines).
pub fn open_outputs(
    specs: &[OutputSpec],
    command_period_ns: u64,
    stages: &mut StageSet,
) -> anyhow::Result<Vec<Output>> {
    let mut udp_stage = None;
    let mut serial_stage = None;
    let mut outputs = Vec::with_capacity(specs.len());
    for spec in specs {
        let mapping = Mapping::new(&spec.mapping, &format!("{}.mapping", spec.key))
            .map_err(|p| anyhow::anyhow!(haptics_runtime::validate::join_problems(&p)))?;
        let (sink, every_nth, stage) = match &spec.kind {
            OutputKind::Udp(u) => (
                Sink::Udp(UdpSink::open(&spec.key, u)?),
                u.every_nth,
                *udp_stage.get_or_insert_with(|| stages.add("display.command_to_send.udp")),
            ),
            OutputKind::Serial(s) => (
                Sink::Serial(SerialSink::open(&spec.key, s)?),
                s.every_nth,
                *serial_stage.get_or_insert_with(|| stages.add("display.command_to_send.serial")),
            ),
        };
        let every_nth = u64::from(every_nth.max(1));
        outputs.push(Output {
            name: spec.name.clone(),
            mapping,
            sink,
            every_nth,
            zero_period_ns: every_nth * command_period_ns,
            next_zero_ns: 0,
            stage,
            counts: OutputCounts::default(),
        });
    }
    Ok(outputs)
}

/// Pins to `display.cpu`, else to a core other than `force.cpu` when that is set.
fn pin(config: &haptics_runtime::config::Config) {
    let cpu = config.display.cpu.or_else(|| {
        let force = config.force.cpu?;
        lifecycle::online_cpus().into_iter().find(|id| *id != force)
    });
    // Sharing the force core is the 2-core rig's design when both are SCHED_FIFO (display lower).
    if config.display.cpu.is_some()
        && config.display.cpu == config.force.cpu
        && config.display.realtime_priority.is_none()
    {
        common::warn(SERVICE, "display.cpu is the force loop's core (force.cpu); they will compete");
    }
    if cpu.is_some() || config.display.realtime_priority.is_some() {
        let rt = lifecycle::make_realtime(cpu, config.display.realtime_priority, false);
        if !rt.refused.is_empty() {
            common::warn(SERVICE, format!("not pinned: {}", rt.refused.join("; ")));
        }
    }
}

/// The display-output process.
pub fn run(args: &ServiceArgs) -> anyhow::Result<()> {
    let started = common::start(args, SERVICE)?;
    let config = &started.config;
    let specs = config
        .output
        .iter()
        .enumerate()
        .map(|(i, o)| o.resolve(i, config.force.period_us))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|p| anyhow::anyhow!(haptics_runtime::validate::join_problems(&p)))?;
    let command_period_ns = config.force.period_us * 1000;
    let mut stages = StageSet::new(SERVICE, clock::now_ns());
    let wake_lateness = stages.add("display.wake_lateness");
    let mut outputs = open_outputs(&specs, command_period_ns, &mut stages).context("opening the outputs")?;
    let commands = started.endpoint.subscriber::<ForceCommand>()?;
    let timeout_ns = (config.display.watchdog_timeout_ms * 1e6) as u64;
    let mut watchdog = Watchdog::new(timeout_ns).with_max_stamp_age((config.display.max_command_age_ms * 1e6) as u64);

    let epoch_ns = common::wait_for_epoch(args)?;
    common::begin_stages(args, &mut stages, epoch_ns);
    pin(config);
    if outputs.is_empty() {
        // Nothing configured: stay a member of the run (supervised, reported) without waking.
        while !lifecycle::stop_requested() {
            std::thread::sleep(std::time::Duration::from_millis(20));
            stages.rotate(clock::now_ns());
        }
        return common::finish(args, &mut stages, SERVICE, &[("display_outputs", 0)]);
    }
    for o in &outputs {
        eprintln!("[{SERVICE}] output {} ready", o.name);
    }
    let poll_ns = config.display.poll_us * 1000;
    let mut cycle = Cycle::new(epoch_ns, poll_ns, 0, poll_ns).joined_at(clock::now_ns());
    let mut last = ForceCommand::default();
    let mut was_zeroed = true;
    let mut ever_live = false;
    let mut stop_since: Option<u64> = None;
    let mut accepted = 0u64;
    loop {
        let tick = cycle.wait_next();
        stages.record(wake_lateness, tick.lateness_ns());
        stages.rotate(clock::now_ns());
        commands.drain(|c| match watchdog.on_arrival(clock::now_ns(), c.tick_seq, c.published_ns) {
            Arrival::New { .. } | Arrival::Restarted => {
                accepted += 1;
                last = *c;
                for o in outputs.iter_mut() {
                    o.on_command(c, &mut stages);
                }
            }
            Arrival::Duplicate | Arrival::Reordered | Arrival::Stale => {}
        })?;
        let now_ns = clock::now_ns();
        let zeroed = watchdog.must_zero(now_ns);
        if zeroed != was_zeroed {
            if zeroed {
                eprintln!(
                    "[{SERVICE}] watchdog tripped: no command for {:.1} ms after seq {}; every channel driven to zero",
                    watchdog.silence_ns(now_ns).unwrap_or(0) as f64 / 1e6,
                    last.tick_seq
                );
            } else {
                eprintln!(
                    "[{SERVICE}] commands {} at seq {}; outputs live",
                    if ever_live { "resumed" } else { "arrived" },
                    last.tick_seq
                );
                ever_live = true;
            }
        }
        for o in outputs.iter_mut() {
            if zeroed {
                o.on_silent(&last, now_ns, zeroed && !was_zeroed);
            }
            o.sink.flush();
        }
        was_zeroed = zeroed;
        if lifecycle::stop_requested() {
            let since = *stop_since.get_or_insert(now_ns);
            // Keep forwarding while force synthesis fades out; stop once it is silent or done.
            let upstream_done = last.faults & fault_flags::SHUTTING_DOWN != 0 && last.force_n == [0.0; 3];
            if zeroed || upstream_done || now_ns - since > STOP_GRACE_NS {
                for o in outputs.iter_mut() {
                    o.on_silent(&last, now_ns, true);
                    o.sink.flush();
                }
                break;
            }
        }
        cycle.finish(&tick, clock::now_ns());
    }
    let w = watchdog.counts();
    let total = |f: fn(&OutputCounts) -> u64| outputs.iter().map(|o| f(&o.counts)).sum::<u64>();
    let counters = [
        ("display_outputs", outputs.len() as u64),
        ("display_commands", accepted),
        ("display_frames_sent", total(|c| c.frames_sent)),
        ("display_zero_frames_sent", total(|c| c.zero_frames_sent)),
        ("display_drops_would_block", total(|c| c.drops_would_block)),
        ("display_send_errors", total(|c| c.send_errors)),
        ("display_watchdog_trips", w.trips),
        ("display_command_gaps", w.gaps),
        ("display_commands_missed", w.missed),
        ("display_commands_stale", w.stale),
        ("display_commands_duplicate", w.duplicates),
        ("display_wake_late", cycle.counts().late),
    ];
    for o in &outputs {
        let c = o.counts;
        eprintln!(
            "[{SERVICE}] {}: sent={} zero={} would_block={} errors={}",
            o.name, c.frames_sent, c.zero_frames_sent, c.drops_would_block, c.send_errors
        );
    }
    common::finish(args, &mut stages, SERVICE, &counters)
}

#[cfg(test)]
mod tests {
    use super::*;
    use haptics_runtime::display::wire;
    use haptics_runtime::output_config::OutputConfig;
    use std::net::UdpSocket;

    #[test]
    fn an_output_sends_due_commands_then_zero_frames_at_its_rate_while_silent() {
        let rx = UdpSocket::bind("127.0.0.1:0").unwrap();
        rx.set_read_timeout(Some(std::time::Duration::from_millis(200))).unwrap();
        let table = OutputConfig {
            kind: "udp".into(),
            address: Some(rx.local_addr().unwrap().to_string()),
            every_nth: Some(2),
            ..OutputConfig::default()
        };
        let spec = table.resolve(0, 1000).unwrap();
        let mut stages = StageSet::new(SERVICE, clock::now_ns());
        let mut outputs = open_outputs(&[spec], 1_000_000, &mut stages).unwrap();
        let o = &mut outputs[0];
        for seq in 0..4 {
            let now = clock::now_ns();
            let c = ForceCommand { tick_seq: seq, published_ns: now, force_n: [0.0, 0.0, 2.0], ..Default::default() };
            o.on_command(&c, &mut stages);
        }
        let last = ForceCommand { tick_seq: 3, force_n: [0.0, 0.0, 2.0], ..Default::default() };
        let t = clock::now_ns();
        o.on_silent(&last, t, true);
        // Not due again until one rate period (2 ms) later.
        o.on_silent(&last, t + 100_000, false);
        o.on_silent(&last, t + 2_100_000, false);
        let mut buf = [0u8; 512];
        let mut frames = Vec::new();
        for _ in 0..4 {
            let n = rx.recv(&mut buf).unwrap();
            frames.push(wire::decode(&buf[..n]).unwrap());
        }
        assert_eq!(frames.iter().map(|f| f.seq).collect::<Vec<_>>(), [0, 2, 3, 3]);
        assert!(frames[0].amplitudes()[0] > 0.0 && frames[0].faults & display_faults::WATCHDOG_ZEROED == 0);
        for f in &frames[2..] {
            assert_eq!(f.faults & display_faults::WATCHDOG_ZEROED, display_faults::WATCHDOG_ZEROED);
            assert_eq!(f.amplitudes(), [0.0]);
            assert_eq!(f.force_n, [0.0; 3]);
        }
        assert_eq!(o.counts.frames_sent, 4);
        assert_eq!(o.counts.zero_frames_sent, 2);
        assert_eq!(stages.histogram(o.stage).len(), 2);
    }
}
