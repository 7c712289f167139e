//! kinematics: publishes KinematicState at 1 kHz (and, from the twin or a recording with a force
//! sensor, GroundTruth) with sample times on the shared monotonic clock.
//!
//! Lifecycle: create (config, ports, source) → tick (on absolute 1 ms deadlines: sample the
//! source, FK + F_PSM, publish) → stop (report). Sources: the digital twin's joint states, a
//! replayed recording, live dVRK state over UDP (sawSocketStreamer JSON, any streamer version
//! and period: a slower stream is upsampled, see `robot_io::upsample`).

use crate::common::{self, ServiceArgs};
use anyhow::Context;
use haptics_runtime::config::{Config, KinematicsSource};
use haptics_runtime::contract::{GroundTruth, KinematicState};
use haptics_runtime::cycle::{Cycle, Tick};
use haptics_runtime::kinematics::psm::Psm;
use haptics_runtime::latency::StageSet;
use haptics_runtime::robot_io::crtk_udp::{
    DatagramCounters, Filled, PollReport, REASON_COUNT, RESYNC_AFTER, StreamerState, Topic, UdpStateSource,
};
use haptics_runtime::robot_io::upsample::StaleRule;
use haptics_runtime::{clock, lifecycle};

/// Service name (node name, report file name).
pub const SERVICE: &str = "kinematics";

/// What a source produced for one tick.
pub struct Produced {
    /// A state to publish (false: nothing yet, e.g. no datagram has arrived).
    pub state: bool,
    /// A ground-truth sample to publish.
    pub truth: bool,
}

/// A source of robot state, sampled once per tick.
pub trait StateSource {
    /// Fills `state` (and `truth`, where the source knows it) for `tick`. `epoch_ns` is the run's
    /// start. Time fields are set by the source.
    fn sample(
        &mut self,
        tick: &Tick,
        epoch_ns: u64,
        psm: &Psm,
        state: &mut KinematicState,
        truth: &mut GroundTruth,
    ) -> Produced;
    /// Counters for the report.
    fn counters(&self) -> Vec<(&'static str, u64)>;
    /// Why nothing was published, when a whole run produced no state (the service then fails).
    fn no_input(&self) -> String {
        "the source produced no state".to_owned()
    }
}

/// Live state from sawSocketStreamer, upsampled to the publishing rate.
pub struct UdpSource {
    inner: UdpStateSource,
    bind: String,
    states: [u64; 3],
    stream_stops: u64,
    /// The stale state was published and nothing fresh came since: publish nothing more.
    stopped_at_ns: Option<u64>,
    first_input_warned: bool,
    reason_logged: [bool; REASON_COUNT],
    summary_at_ns: u64,
    rejected_at_summary: u64,
    period_logged_s: Option<f64>,
}

/// No usable `measured_js` this long after the start is worth a warning (the run goes on).
pub const FIRST_INPUT_WARNING_NS: u64 = 2_000_000_000;
/// Rejections after the first of each reason are summarised at most this often.
pub const REJECTION_SUMMARY_NS: u64 = 5_000_000_000;

impl UdpSource {
    /// Binds `kinematics.udp.bind`.
    pub fn open(config: &Config) -> anyhow::Result<Self> {
        let udp = &config.kinematics.udp;
        let rule = StaleRule::from_config_ms(udp.stale_after_ms);
        // Joint positions far outside the configured arm's limits are a corrupt or foreign stream.
        let state = StreamerState::new(rule).with_joint_limits(psm_of(config)?.joint_limits());
        let inner = UdpStateSource::bind_with(&udp.bind, state).context("kinematics.udp.bind")?;
        Ok(UdpSource {
            inner,
            bind: udp.bind.clone(),
            states: [0; 3],
            stream_stops: 0,
            stopped_at_ns: None,
            first_input_warned: false,
            reason_logged: [false; REASON_COUNT],
            summary_at_ns: 0,
            rejected_at_summary: 0,
            period_logged_s: None,
        })
    }

    /// Logs what the input did this tick: the first rejection of each reason, a summary of later
    /// ones every few seconds, every resync, and the measured period when it is first known or
    /// changes.
    fn log_input(&mut self, report: &PollReport, now_ns: u64) {
        let counters = *self.inner.state().counters();
        if let Some(from) = report.sender_adopted {
            eprintln!(
                "[{SERVICE}] reading the streamer at {from} on {}; datagrams from any other sender are rejected while its measured_js is fresh",
                self.bind
            );
        }
        if let Some(e) = &report.first_error {
            for (k, (reason, n)) in counters.reasons().iter().enumerate() {
                if *n > 0 && !self.reason_logged[k] {
                    self.reason_logged[k] = true;
                    eprintln!("[{SERVICE}] first message rejected as {reason}: {e}; {}", counters.summary());
                }
            }
        }
        if counters.rejected() > self.rejected_at_summary && now_ns >= self.summary_at_ns + REJECTION_SUMMARY_NS {
            if self.summary_at_ns > 0 {
                eprintln!(
                    "[{SERVICE}] {} messages rejected since the last summary; {}",
                    counters.rejected() - self.rejected_at_summary,
                    counters.summary()
                );
            }
            self.summary_at_ns = now_ns;
            self.rejected_at_summary = counters.rejected();
        }
        if report.resynced != 0 {
            for topic in Topic::ALL.iter().filter(|t| report.resynced & (1 << t.index()) != 0) {
                eprintln!(
                    "[{SERVICE}] {} timeline resynchronised after {RESYNC_AFTER} messages that agreed with one another but not with the last accepted stamp (a restarted streamer, or a bad stamp accepted first); {}",
                    topic.name(),
                    counters.summary()
                );
            }
        }
        let period = self.inner.state().measured_period_s();
        if let Some(p) = period
            && self.period_logged_s.is_none_or(|l| (p - l).abs() > 0.2 * l)
        {
            self.period_logged_s = Some(p);
            eprintln!(
                "[{SERVICE}] streamer period {:.2} ms (measured_js, robot clock): publishing every tick, joints interpolated between samples, stale after {:.1} ms",
                p * 1e3,
                self.inner.state().stale_bound_ns() as f64 / 1e6
            );
        }
    }
}

impl StateSource for UdpSource {
    fn sample(
        &mut self,
        tick: &Tick,
        epoch_ns: u64,
        psm: &Psm,
        state: &mut KinematicState,
        _truth: &mut GroundTruth,
    ) -> Produced {
        let now_ns = tick.woke_ns;
        let report = self.inner.poll(now_ns);
        self.log_input(&report, now_ns);
        let nothing = Produced { state: false, truth: false };
        match self.inner.fill_kinematic_state(psm, now_ns, state) {
            Filled::Nothing => {
                if !self.first_input_warned && now_ns.saturating_sub(epoch_ns) >= FIRST_INPUT_WARNING_NS {
                    self.first_input_warned = true;
                    common::warn(
                        SERVICE,
                        format!(
                            "no usable measured_js on {} in the first {:.1} s; {}",
                            self.bind,
                            FIRST_INPUT_WARNING_NS as f64 / 1e9,
                            self.inner.state().counters().summary()
                        ),
                    );
                }
                nothing
            }
            Filled::Stale => {
                if self.stopped_at_ns.is_some() {
                    // Already said once; republishing an unchanged state every tick would only
                    // be rejected downstream as not newer.
                    return nothing;
                }
                self.stopped_at_ns = Some(now_ns);
                self.stream_stops += 1;
                self.states[2] += 1;
                let last = self.inner.state().last_recv_ns(Topic::MeasuredJs).unwrap_or(now_ns);
                common::warn(
                    SERVICE,
                    format!(
                        "measured_js on {} stopped: nothing usable for {:.1} ms (stale after {:.1} ms); {}",
                        self.bind,
                        now_ns.saturating_sub(last) as f64 / 1e6,
                        self.inner.state().stale_bound_ns() as f64 / 1e6,
                        self.inner.state().counters().summary()
                    ),
                );
                Produced { state: true, truth: false }
            }
            filled => {
                if let Some(at) = self.stopped_at_ns.take() {
                    eprintln!(
                        "[{SERVICE}] measured_js on {} resumed after {:.1} s",
                        self.bind,
                        now_ns.saturating_sub(at) as f64 / 1e9
                    );
                }
                self.states[usize::from(filled == Filled::Interpolated)] += 1;
                Produced { state: true, truth: false }
            }
        }
    }

    fn counters(&self) -> Vec<(&'static str, u64)> {
        // Per reason as well as in total: a report that only says "rejected" cannot tell a
        // misconfigured streamer (wrong joint count) from a lossy link (truncated datagrams).
        let c = self.inner.state().counters();
        let mut out = vec![
            ("udp_datagrams", c.datagrams),
            ("udp_messages_applied", c.applied),
            ("udp_messages_ignored", c.ignored),
            ("udp_rejected", c.rejected()),
        ];
        for (reason, n) in c.reasons() {
            out.push((REJECTED_COUNTER_NAMES[reason_index(reason)], n));
        }
        let period_us = self.inner.state().measured_period_s().map_or(0, |p| (p * 1e6).round() as u64);
        out.extend([
            ("udp_resyncs", c.resyncs),
            ("udp_states_fresh", self.states[0]),
            ("udp_states_interpolated", self.states[1]),
            ("udp_states_stale", self.states[2]),
            ("udp_stream_stops", self.stream_stops),
            ("udp_period_us", period_us),
        ]);
        out
    }

    fn no_input(&self) -> String {
        format!("no usable measured_js arrived on {}; {}", self.bind, self.inner.state().counters().summary())
    }
}

/// Report counter names of the rejection reasons, in [`DatagramCounters::reasons`] order.
const REJECTED_COUNTER_NAMES: [&str; REASON_COUNT] = [
    "udp_rejected_malformed",
    "udp_rejected_truncated",
    "udp_rejected_missing_field",
    "udp_rejected_wrong_joint_count",
    "udp_rejected_non_finite",
    "udp_rejected_out_of_order",
    "udp_rejected_timestamp_jump",
    "udp_rejected_invalid",
    "udp_rejected_unknown_topic",
    "udp_rejected_out_of_range",
    "udp_rejected_other_sender",
];

fn reason_index(reason: &str) -> usize {
    DatagramCounters::default().reasons().iter().position(|(r, _)| *r == reason).unwrap_or(0)
}

/// Builds the configured source.
pub fn open_source(config: &Config) -> anyhow::Result<Box<dyn StateSource>> {
    Ok(match config.kinematics.source {
        KinematicsSource::Udp => Box::new(UdpSource::open(config)?),
        KinematicsSource::Replay => Box::new(crate::replay_source::ReplaySource::open(config)?),
        KinematicsSource::Twin => Box::new(crate::twin_source::TwinKinematics::open(config)?),
    })
}

/// The PSM model named by the config.
pub fn psm_of(config: &Config) -> anyhow::Result<Psm> {
    let (arm, tool) = (config.kinematics.arm, config.kinematics.tool);
    Ok(Psm::new(arm, tool))
}

/// The kinematics process.
pub fn run(args: &ServiceArgs) -> anyhow::Result<()> {
    let started = common::start(args, SERVICE)?;
    let config = &started.config;
    let states = started.endpoint.publisher::<KinematicState>()?;
    let truths = started.endpoint.publisher::<GroundTruth>()?;
    let psm = psm_of(config)?;
    let mut stages = StageSet::new(SERVICE, clock::now_ns());
    let compute = stages.add("kinematics.compute");
    let publish = stages.add("kinematics.publish");
    // After the latency writer thread exists (it stays best-effort), before the source's set-up.
    let k = &config.kinematics;
    for r in lifecycle::schedule(k.cpu, k.realtime_priority, None).refused {
        common::warn(SERVICE, r);
    }
    let mut source = open_source(config)?;
    let epoch_ns = common::wait_for_epoch(args)?;
    common::begin_stages(args, &mut stages, epoch_ns);
    let period_ns = config.kinematics.period_us * 1000;
    let mut cycle = Cycle::new(epoch_ns, period_ns, period_ns / 10, period_ns / 2).joined_at(clock::now_ns());
    // No demonstration until a source says which (live robots never do): `demo_id` none.
    let mut state = KinematicState { demo_id: u32::MAX, ..KinematicState::default() };
    let mut truth = GroundTruth::default();
    let (mut published, mut truths_published) = (0u64, 0u64);
    while !lifecycle::stop_requested() {
        let tick = cycle.wait_next();
        let t0 = clock::now_ns();
        stages.rotate(t0);
        let produced = source.sample(&tick, epoch_ns, &psm, &mut state, &mut truth);
        let t1 = clock::now_ns();
        stages.record(compute, t1 - t0);
        if produced.state {
            state.seq = published;
            state.published_ns = clock::now_ns();
            states.send(state)?;
            published += 1;
        }
        if produced.truth {
            truth.seq = truths_published;
            truth.published_ns = clock::now_ns();
            truths.send(truth)?;
            truths_published += 1;
        }
        let t2 = clock::now_ns();
        stages.record(publish, t2 - t1);
        cycle.finish(&tick, t2);
    }
    let counts = cycle.counts();
    let mut counters = vec![
        ("kinematics_published", published),
        ("ground_truth_published", truths_published),
        ("kinematics_late_ticks", counts.late),
        ("kinematics_overruns", counts.overruns),
    ];
    counters.extend(source.counters());
    common::finish(args, &mut stages, SERVICE, &counters)?;
    // A run without any kinematics is a failed run, whatever else worked: say why and exit
    // non-zero so the launcher reports it.
    anyhow::ensure!(published > 0, "no KinematicState was published in this run: {}", source.no_input());
    Ok(())
}
