//! The digital twin as a frame source (camera-ingest) and as a kinematics source (kinematics).
//!
//! One simulated clock: each process runs its own copy of the same deterministic
//! [`Simulation`], and both map simulated time 0 to the run's epoch. So the frame captured at
//! `epoch + t` shows exactly the state the kinematics process publishes for `epoch + t`.

use crate::camera::{FrameProducer, ProduceError};
use crate::kinematics::{Produced, StateSource};
use anyhow::Context;
use haptics_lab::twin::mechanics::Simulation;
use haptics_lab::twin::render::StereoRenderer;
use haptics_lab::twin::scenario::Scenario;
use haptics_runtime::config::{Config, KinematicsSource};
use haptics_runtime::contract::{FrameSource, GroundTruth, KinematicState};
use haptics_runtime::cycle::Tick;
use haptics_runtime::estimation::EstimatorParams;
use haptics_runtime::kinematics::psm::Psm;
use std::collections::HashMap;

/// The estimator's parameters for this run: with the twin as the world, a config without
/// `stiffness.prior_k_n_per_m` takes the scenario's tissue as its prior; a note says when an
/// explicit prior lies outside that tissue.
pub fn estimator_params(config: &Config) -> anyhow::Result<(EstimatorParams, Option<String>)> {
    let mut params = config.force.estimator.clone();
    if config.kinematics.source != KinematicsSource::Twin {
        return Ok((params, None));
    }
    let scenario = Scenario::load(&config.twin.scenario).context("twin.scenario")?;
    let note = haptics_lab::twin::apply_tissue_prior(&mut params, &scenario);
    Ok((params, note))
}

/// The stereo calibration of every demonstration the live twin plays (its viewpoint's camera),
/// by demonstration id: what vision-inference triangulates keypoints with.
pub fn stereo_calibrations(
    config: &Config,
) -> anyhow::Result<HashMap<u32, haptics_runtime::vision::stereo::StereoCalibration>> {
    let scenario = Scenario::load(&config.twin.scenario).context("twin.scenario")?;
    let mut out = HashMap::new();
    for demo in scenario.demos_in(config.twin.split) {
        let camera = haptics_lab::twin::render::StereoCamera::new(&scenario.spec().viewpoints[demo.viewpoint])?;
        out.insert(demo.id, camera.calibration());
    }
    Ok(out)
}

fn live_simulation(config: &Config) -> anyhow::Result<(Scenario, Simulation)> {
    let scenario = Scenario::load(&config.twin.scenario).context("twin.scenario")?;
    let schedule = scenario.demo_ids(config.twin.split);
    anyhow::ensure!(
        !schedule.is_empty(),
        "twin.split: scenario {} has no `{}` demonstrations",
        scenario.origin(),
        config.twin.split.as_str()
    );
    let sim = Simulation::new(&scenario, &schedule)?;
    Ok((scenario, sim))
}

/// Rendered stereo frames of the live twin.
pub struct TwinFrames {
    sim: Simulation,
    renderers: HashMap<usize, StereoRenderer>,
}

impl TwinFrames {
    /// Builds the simulation and a renderer for every viewpoint the schedule visits, textures and
    /// tissue backgrounds drawn up front: a demonstration change switches viewpoint, and drawing
    /// a background then cost ~8 frame periods (a spurious VISION_STALE in a fault-free run).
    pub fn open(config: &Config) -> anyhow::Result<Self> {
        let (scenario, sim) = live_simulation(config)?;
        let mut renderers = HashMap::new();
        for demo in scenario.demos_in(config.twin.split) {
            if let std::collections::hash_map::Entry::Vacant(slot) = renderers.entry(demo.viewpoint) {
                let vp = &scenario.spec().viewpoints[demo.viewpoint];
                let mut renderer =
                    StereoRenderer::new(vp, scenario.spec().look, scenario.spec().seed ^ demo.viewpoint as u64)?;
                renderer.prepare(scenario.spec().surface_z_m)?;
                slot.insert(renderer);
            }
        }
        Ok(Self { sim, renderers })
    }
}

impl FrameProducer for TwinFrames {
    fn kind(&self) -> FrameSource {
        FrameSource::Twin
    }

    fn produce(&mut self, _index: u64, since_epoch_ns: u64, pixels: &mut [u8]) -> Result<u32, ProduceError> {
        self.sim.advance_to(since_epoch_ns);
        let scene = self.sim.scene();
        let viewpoint = self.sim.demo().viewpoint;
        let renderer = self
            .renderers
            .get_mut(&viewpoint)
            .ok_or_else(|| ProduceError::Source(format!("no renderer for viewpoint {viewpoint}")))?;
        renderer.render_into(&scene, pixels).map_err(|e| ProduceError::Source(e.to_string()))?;
        Ok(self.sim.sample().demo_id)
    }
}

/// Joint states and ground truth of the live twin.
pub struct TwinKinematics {
    sim: Simulation,
    published: u64,
}

impl TwinKinematics {
    pub fn open(config: &Config) -> anyhow::Result<Self> {
        Ok(Self { sim: live_simulation(config)?.1, published: 0 })
    }
}

impl StateSource for TwinKinematics {
    fn sample(
        &mut self,
        tick: &Tick,
        epoch_ns: u64,
        _config_psm: &Psm,
        state: &mut KinematicState,
        truth: &mut GroundTruth,
    ) -> Produced {
        // The twin drives its own PSM model; FK and F_PSM use it, as a real dVRK's own would.
        let s = *self.sim.advance_to(tick.deadline_ns.saturating_sub(epoch_ns));
        self.sim.psm().fill_state(&s.q, &s.q_des, &s.effort, state);
        let sample_ns = epoch_ns + s.t_ns;
        state.sample_ns = sample_ns;
        state.demo_id = s.demo_id;
        *truth = GroundTruth {
            sample_ns,
            sensor_force_n: s.sensor_force_n,
            true_tip_pos_m: s.tip_pos_m,
            in_contact: u32::from(haptics_runtime::estimation::contact::sensor_in_contact(&s.sensor_force_n)),
            demo_id: s.demo_id,
            ..GroundTruth::default()
        };
        self.published += 1;
        Produced { state: true, truth: true }
    }

    fn counters(&self) -> Vec<(&'static str, u64)> {
        vec![("twin_samples", self.published)]
    }
}
