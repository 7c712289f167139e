//! kinematics: publishes KinematicState at 1 kHz (and, from the twin or a recording with a force
//! sensor, GroundTruth) with sample times on the shared monotonic clock.
//!
//! Lifecycle: create (config, ports, source) → tick (on absolute 1 ms deadlines: sample the
//! source, FK + F_PSM, publish) → stop (report). Sources: the digital twin's joint states, a
//! replayed recording, live dVRK state over UDP (sawSocketStreamer JSON).

use crate::common::{self, ServiceArgs};
use anyhow::Context;
use haptics_runtime::config::{Config, KinematicsSource};
use haptics_runtime::contract::{GroundTruth, KinematicState};
use haptics_runtime::cycle::{Cycle, Tick};
use haptics_runtime::kinematics::psm::Psm;
use haptics_runtime::latency::StageSet;
use haptics_runtime::robot_io::crtk_udp::UdpStateSource;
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
}

/// Live state from sawSocketStreamer.
pub struct UdpSource {
    inner: UdpStateSource,
    published: u64,
    rejected_logged: u64,
}

impl StateSource for UdpSource {
    fn sample(
        &mut self,
        tick: &Tick,
        _epoch_ns: u64,
        psm: &Psm,
        state: &mut KinematicState,
        _truth: &mut GroundTruth,
    ) -> Produced {
        let report = self.inner.poll(tick.woke_ns);
        if let Some(e) = &report.last_error {
            // Logged at most once per 1000 rejections so a bad stream cannot flood the log.
            let rejected = self.inner.state().counters().rejected();
            if rejected >= self.rejected_logged + 1000 || self.rejected_logged == 0 {
                eprintln!("[{SERVICE}] datagram rejected ({rejected} so far): {e}");
                self.rejected_logged = rejected;
            }
        }
        if self.inner.state().last_recv_ns(haptics_runtime::robot_io::crtk_udp::Topic::MeasuredJs).is_none() {
            return Produced { state: false, truth: false };
        }
        self.inner.fill_kinematic_state(psm, tick.woke_ns, state);
        self.published += 1;
        Produced { state: true, truth: false }
    }

    fn counters(&self) -> Vec<(&'static str, u64)> {
        // Per reason as well as in total: a report that only says "rejected" cannot tell a
        // misconfigured streamer (wrong joint count) from a lossy link (truncated datagrams).
        let c = self.inner.state().counters();
        vec![
            ("datagrams_received", c.total()),
            ("datagrams_rejected", c.rejected()),
            ("datagrams_applied", c.applied),
            ("datagrams_ignored", c.ignored),
            ("datagrams_malformed", c.malformed),
            ("datagrams_truncated", c.truncated),
            ("datagrams_missing_field", c.missing_field),
            ("datagrams_wrong_joint_count", c.wrong_joint_count),
            ("datagrams_non_finite", c.non_finite),
            ("datagrams_out_of_order", c.out_of_order),
            ("datagrams_invalid", c.invalid),
            ("datagrams_unknown_topic", c.unknown_topic),
        ]
    }
}

/// Builds the configured source.
pub fn open_source(config: &Config) -> anyhow::Result<Box<dyn StateSource>> {
    Ok(match config.kinematics.source {
        KinematicsSource::Udp => {
            let stale_ns = (config.kinematics.udp.stale_after_ms * 1e6) as u64;
            let inner = UdpStateSource::bind(&config.kinematics.udp.bind, stale_ns).context("kinematics.udp.bind")?;
            Box::new(UdpSource { inner, published: 0, rejected_logged: 0 })
        }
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
    let mut source = open_source(config)?;
    let mut stages = StageSet::new(SERVICE, clock::now_ns());
    let compute = stages.add("kinematics.compute");
    let publish = stages.add("kinematics.publish");
    if let Some(cpu) = config.kinematics.cpu {
        for r in lifecycle::make_realtime(Some(cpu), None, false).refused {
            common::warn(SERVICE, r);
        }
    }
    let epoch_ns = common::wait_for_epoch(args)?;
    let period_ns = config.kinematics.period_us * 1000;
    let mut cycle = Cycle::new(epoch_ns, period_ns, period_ns / 10, period_ns / 2);
    let mut state = KinematicState::default();
    let mut truth = GroundTruth::default();
    let (mut published, mut truths_published) = (0u64, 0u64);
    while !lifecycle::stop_requested() {
        let tick = cycle.wait_next();
        let t0 = clock::now_ns();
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
    common::finish(args, &stages, SERVICE, &counters)
}
