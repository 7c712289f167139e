//! The twin's mechanics at 1 kHz: a PSM following a demonstration path, a tissue block with
//! per-axis stiffness (separate Z tension / compression) and optional plastic flow, and a force
//! sensor under the tissue.
//!
//! Pure and deterministic: no I/O, no clock reads; one [`Simulation`] step is 1 ms of simulated
//! time and everything random comes from the demonstration's seed, so two processes stepping their
//! own copy to the same time hold identical states (the camera and the kinematics processes rely
//! on this).
//!
//! Per step:
//! 1. the desired tip pose of the path (minimum-jerk between waypoints; orientation from a
//!    straight-shaft reference with per-demonstration wrist angles) → `q_des` by inverse
//!    kinematics, seeded with the previous solution;
//! 2. the joint servo: second-order tracking of `q_des`, deflected by the contact torque through a
//!    per-joint servo stiffness (this deflection is what `PosDiff` sees);
//! 3. contact: onset when the tip crosses the surface, force `k·(p − anchor)` per axis; retraction
//!    grasps hold the tissue in tension until released; plastic tissue lets the anchor creep
//!    towards the tip (grasped, nearly no force);
//! 4. efforts `τ = J_bᵀ·[Rᵀ F; 0]` plus unmodelled dynamics (Coulomb and viscous friction, a
//!    gravity residual, an inertia residual, a drifting bias, white noise), plus errors that scale
//!    with the load: transmission friction proportional to the contact torque (opposing the joint
//!    motion) and a per-joint gain error of the current→torque constants (a systematic part, the
//!    robot's calibration, and a per-demonstration part). The measured effort per chain joint is
//!    `g_j·(τ_c + μ_j·|τ_c|·sgn(q̇) + unmodelled) + noise`. The gains give F_PSM a direction and
//!    magnitude error that a per-demonstration offset cannot absorb, so stiffness fitted from
//!    F_PSM (K_PSM) differs from stiffness fitted from the sensor (K_FS), as on a real dVRK.
//!    F_PSM is not computed here: consumers get it from the efforts with
//!    `Psm::wrench_from_efforts`, whose nominal model has unit gains.
//!
//! Calibration: `twin::calibration` (test) checks the baselines against the paper and lists the
//! figures reached; `config/suites/README.md` repeats them.

use crate::twin::scenario::{
    CHAIN_JOINTS, DemoKind, DemoSpec, DynamicsSpec, Scenario, ScenarioSpec, SitePattern, workspace_corners,
};
use crate::twin::scene::{SceneState, TissueLook, Viewpoint};
use haptics_runtime::contract::PSM_JOINTS;
use haptics_runtime::kinematics::{Arm, Psm, Tool};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Simulation step (1 kHz).
pub const STEP_NS: u64 = 1_000_000;
const DT_S: f64 = 1e-3;
/// Jaw opening while approaching a grasp.
const JAW_OPEN_RAD: f64 = 0.7;
/// Jaw angle while closed on tissue (or closed in the air for palpation).
const JAW_CLOSED_RAD: f64 = 0.05;
/// The measured jaw must be below this for a grasp to hold tissue.
const JAW_GRASP_RAD: f64 = 0.2;
/// Per-demonstration wrist pose range (roll, wrist pitch, wrist yaw), ± this.
const WRIST_RANGE_RAD: [f64; 3] = [0.3, 0.3, 0.2];
/// Correlation time of the effort bias drift.
const DRIFT_TIME_S: f64 = 2.0;
/// Velocity scale of the smoothed Coulomb friction (avoids a discontinuity at rest).
const FRICTION_VELOCITY: [f64; CHAIN_JOINTS] = [0.01, 0.01, 0.001, 0.01, 0.01, 0.01];
/// Mixed into a demonstration's seed for the draws of its effort gains: a stream of their own, so
/// the path, noise and drift draws do not depend on whether a scenario sets these terms.
const GAIN_SEED_MIX: u64 = 0x6A09_E667_F3BC_C908;
/// Per-demonstration gain draws are clamped to ± this many standard deviations.
const GAIN_CLAMP_STD: f64 = 2.5;

/// Errors building a simulation.
#[derive(Debug, thiserror::Error)]
pub enum SimulationError {
    /// The schedule names no demonstration.
    #[error("the demonstration schedule is empty")]
    EmptySchedule,
    /// A schedule entry is not a demonstration of the scenario.
    #[error("demonstration {id} does not exist (the scenario has {count})")]
    UnknownDemo { id: u32, count: u32 },
    /// The start of a demonstration's path is out of the PSM's reach.
    #[error("demonstration {id}: the start pose is out of reach: {source}")]
    Unreachable { id: u32, source: haptics_runtime::kinematics::IkError },
}

/// One 1 kHz sample of the twin: the robot state a dVRK would report plus the ground truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwinSample {
    /// Simulated time since the simulation started.
    pub t_ns: u64,
    /// Time since the current demonstration started.
    pub demo_t_ns: u64,
    /// Demonstration being performed.
    pub demo_id: u32,
    /// Measured joints: 6 chain joints + jaw (rad, insertion m).
    pub q: [f64; PSM_JOINTS],
    /// Setpoint joints (inverse kinematics of the path).
    pub q_des: [f64; PSM_JOINTS],
    /// Measured joint efforts (N·m, insertion N), contact plus unmodelled dynamics plus noise.
    pub effort: [f64; PSM_JOINTS],
    /// Measured tip position (FK of `q`).
    pub tip_pos_m: [f64; 3],
    /// Measured tip rotation, row-major (FK of `q`).
    pub tip_rotation: [f64; 9],
    /// Tip position of the setpoint (FK of `q_des`).
    pub desired_pos_m: [f64; 3],
    /// Force-sensor reading under the tissue (true force + bias + noise).
    pub sensor_force_n: [f64; 3],
    /// Force the tool exerts on the tissue, noise free.
    pub true_force_n: [f64; 3],
    /// The tool touches (or holds) the tissue.
    pub in_contact: bool,
    /// The jaw holds the tissue.
    pub grasped: bool,
}

/// One waypoint of a demonstration path: reached at `t_s` (from the demonstration start).
#[derive(Debug, Clone, Copy)]
struct Waypoint {
    t_s: f64,
    pos_m: [f64; 3],
    jaw_rad: f64,
    /// The segment ending here keeps (or takes) hold of the tissue.
    grasp: bool,
}

/// A demonstration path: a start pose and timed waypoints.
#[derive(Debug, Clone)]
struct Path {
    waypoints: Vec<Waypoint>,
}

fn min_jerk(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)
}

impl Path {
    /// Desired tip position, jaw angle and grasp intent at `t_s`.
    fn at(&self, t_s: f64) -> ([f64; 3], f64, bool) {
        let w = &self.waypoints;
        let i = w.partition_point(|p| p.t_s <= t_s);
        if i == 0 {
            return (w[0].pos_m, w[0].jaw_rad, w[0].grasp);
        }
        if i >= w.len() {
            let last = w[w.len() - 1];
            return (last.pos_m, last.jaw_rad, last.grasp);
        }
        let (a, b) = (w[i - 1], w[i]);
        let s = min_jerk((t_s - a.t_s) / (b.t_s - a.t_s).max(1e-9));
        let lerp = |x: f64, y: f64| x + (y - x) * s;
        (
            [lerp(a.pos_m[0], b.pos_m[0]), lerp(a.pos_m[1], b.pos_m[1]), lerp(a.pos_m[2], b.pos_m[2])],
            lerp(a.jaw_rad, b.jaw_rad),
            b.grasp,
        )
    }
}

/// Builds the path of one demonstration from its seed: repeated press/release (palpation) or
/// grasp/pull/release (retraction) cycles at varied places, depths and speeds, from and back to a
/// hover pose, filling the demonstration's duration.
fn build_path(s: &ScenarioSpec, demo: &DemoSpec, rng: &mut ChaCha8Rng) -> Path {
    let m = &s.motion;
    let u = |rng: &mut ChaCha8Rng, r: [f64; 2]| {
        if r[1] > r[0] { rng.random_range(r[0]..=r[1]) } else { r[0] }
    };
    let [cx, cy] = s.arms[demo.arm].tissue_center_m;
    let z0 = s.surface_z_m;
    let duration_s = demo.duration_ns as f64 * 1e-9;
    let radius = m.workspace_radius_m;
    let lateral_max = m.lateral_m[1];
    let hover = u(rng, m.hover_height_m);
    let mut wps = Vec::new();
    let jaw_idle = match demo.kind {
        DemoKind::Palpation => JAW_CLOSED_RAD,
        DemoKind::Retraction => JAW_OPEN_RAD,
    };
    let start = [cx, cy, z0 + hover];
    wps.push(Waypoint { t_s: 0.0, pos_m: start, jaw_rad: jaw_idle, grasp: false });
    let mut t = 0.5; // hold still briefly: the servo settles before the first motion
    wps.push(Waypoint { t_s: t, pos_m: start, jaw_rad: jaw_idle, grasp: false });
    let mut here = start;
    // Time kept free at the end for the return to the hover pose.
    let reserve_s = 1.5;
    loop {
        let speed = u(rng, m.speed_m_per_s);
        let mut cycle: Vec<([f64; 3], f64, bool, f64)> = Vec::new(); // pos, jaw, grasp, dwell after
        // A contact point that leaves room for the lateral motion inside the workspace.
        let rim = (radius - lateral_max).max(0.0);
        let radial = rng.random::<f64>();
        let a = rng.random_range(0.0..std::f64::consts::TAU);
        let random_dir = rng.random_range(0.0..std::f64::consts::TAU);
        let (r, dir) = match m.site_pattern {
            SitePattern::Disk => (rim * radial.sqrt(), random_dir),
            // Along the rim (tangential), so the lateral travel stays inside the workspace box.
            SitePattern::Ring => (rim, a + std::f64::consts::FRAC_PI_2),
        };
        let (px, py) = (cx + r * a.cos(), cy + r * a.sin());
        let lat = u(rng, m.lateral_m);
        let (dx, dy) = (lat * dir.cos(), lat * dir.sin());
        let h = z0 + hover;
        match demo.kind {
            DemoKind::Palpation => {
                let depth = u(rng, m.press_depth_m);
                let depth2 = depth * rng.random_range(0.6..1.1);
                cycle.push(([px, py, h], JAW_CLOSED_RAD, false, 0.2));
                cycle.push(([px, py, z0 - depth], JAW_CLOSED_RAD, false, rng.random_range(0.1..0.6)));
                cycle.push(([px + dx, py + dy, z0 - depth2], JAW_CLOSED_RAD, false, rng.random_range(0.0..0.4)));
                cycle.push(([px - 0.5 * dx, py - 0.5 * dy, z0 - depth], JAW_CLOSED_RAD, false, 0.1));
                cycle.push(([px - 0.5 * dx, py - 0.5 * dy, h], JAW_CLOSED_RAD, false, rng.random_range(0.3..1.0)));
            }
            DemoKind::Retraction => {
                let pull = u(rng, m.pull_height_m);
                let bite = 0.0015;
                cycle.push(([px, py, h], JAW_OPEN_RAD, false, 0.2));
                cycle.push(([px, py, z0 - bite], JAW_OPEN_RAD, false, 0.2));
                // Close the jaw in place, then hold on.
                cycle.push(([px, py, z0 - bite], JAW_CLOSED_RAD, true, 0.3));
                cycle.push((
                    [px + 0.5 * dx, py + 0.5 * dy, z0 + pull],
                    JAW_CLOSED_RAD,
                    true,
                    rng.random_range(0.3..1.5),
                ));
                cycle.push(([px + dx, py + dy, z0 + pull * rng.random_range(0.6..1.0)], JAW_CLOSED_RAD, true, 0.3));
                cycle.push(([px, py, z0 + 0.0005], JAW_CLOSED_RAD, true, 0.2));
                // Open the jaw: the tissue is released.
                cycle.push(([px, py, z0 + 0.0005], JAW_OPEN_RAD, false, 0.1));
                cycle.push(([px, py, h], JAW_OPEN_RAD, false, rng.random_range(0.3..1.0)));
            }
        }
        // Plan the cycle's timing; keep it only if it fits before the end.
        let mut planned = Vec::with_capacity(cycle.len() * 2);
        let mut tt = t;
        let mut from = here;
        let mut jaw_from = wps.last().map_or(jaw_idle, |w| w.jaw_rad);
        for (pos, jaw, grasp, dwell) in cycle {
            let dist = ((pos[0] - from[0]).powi(2) + (pos[1] - from[1]).powi(2) + (pos[2] - from[2]).powi(2)).sqrt();
            let jaw_time = (jaw - jaw_from).abs() / 2.0; // jaw moves at ~2 rad/s
            tt += (dist / speed).max(jaw_time).max(0.25);
            planned.push(Waypoint { t_s: tt, pos_m: pos, jaw_rad: jaw, grasp });
            if dwell > 0.0 {
                tt += dwell;
                planned.push(Waypoint { t_s: tt, pos_m: pos, jaw_rad: jaw, grasp });
            }
            from = pos;
            jaw_from = jaw;
        }
        if tt > duration_s - reserve_s {
            break;
        }
        wps.extend(planned);
        t = tt;
        here = from;
    }
    // Back to the hover start and hold until the end.
    let back = (t + 1.0).min(duration_s);
    wps.push(Waypoint { t_s: back, pos_m: start, jaw_rad: jaw_idle, grasp: false });
    Path { waypoints: wps }
}

/// Scenes at the corners of the box an arm's tool tip can reach, in the jaw and wrist poses it
/// takes there: what a viewpoint must keep in frame (the scenario validator projects them).
pub(crate) fn workspace_scenes(s: &ScenarioSpec, arm: &crate::twin::scenario::ArmSpec) -> Vec<SceneState> {
    let psm = Psm::new(Arm::Psm, Tool::LargeNeedleDriver);
    let mut scenes = Vec::new();
    for p in workspace_corners(s, arm) {
        for wrist in [
            [WRIST_RANGE_RAD[0], WRIST_RANGE_RAD[1], WRIST_RANGE_RAD[2]],
            [-WRIST_RANGE_RAD[0], -WRIST_RANGE_RAD[1], -WRIST_RANGE_RAD[2]],
        ] {
            let r = psm.forward(&reference_joints(p, wrist)).rotation.to_rotation_matrix();
            let tip_rotation = std::array::from_fn(|i| r[(i / 3, i % 3)]);
            scenes.push(SceneState {
                tip_pos_m: p,
                tip_rotation,
                jaw_rad: JAW_OPEN_RAD,
                surface_z_m: s.surface_z_m,
                dent_center_m: [p[0], p[1], s.surface_z_m],
                dent_depth_m: 0.0,
                in_contact: false,
            });
        }
    }
    scenes
}

/// State of a contact with the tissue.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Contact {
    /// Tissue point the tool holds or presses (moves with plastic flow).
    anchor_m: [f64; 3],
    /// Where the contact began on the undeformed surface (drawn as the dent centre).
    onset_m: [f64; 3],
    grasped: bool,
}

/// The running state of one demonstration.
#[derive(Debug, Clone)]
struct DemoRun {
    spec: DemoSpec,
    path: Path,
    rng: ChaCha8Rng,
    /// Per-demonstration wrist pose of the reference orientation (roll, wrist pitch, wrist yaw).
    wrist_rad: [f64; 3],
    /// Per-demonstration scale of the unmodelled dynamics.
    dynamics_scale: f64,
    /// Phase of the gravity residual per joint.
    gravity_phase: [f64; CHAIN_JOINTS],
    /// Measured over true effort per chain joint (torque-constant errors).
    effort_gain: [f64; CHAIN_JOINTS],
    q: [f64; CHAIN_JOINTS],
    qd: [f64; CHAIN_JOINTS],
    q_des: [f64; CHAIN_JOINTS],
    jaw_rad: f64,
    jaw_des_rad: f64,
    contact: Option<Contact>,
    drift: [f64; CHAIN_JOINTS],
    sensor_bias_n: [f64; 3],
    t_ns: u64,
}

/// A simulated benchtop performing one demonstration, or a looping schedule of several.
#[derive(Debug, Clone)]
pub struct Simulation {
    spec: ScenarioSpec,
    psm: Psm,
    schedule: Vec<DemoSpec>,
    index: usize,
    run: DemoRun,
    t_ns: u64,
    sample: TwinSample,
}

/// Reference joints whose straight shaft passes through the remote centre (the base origin) and
/// the tip: the seed and orientation source of the path's inverse kinematics.
fn reference_joints(p: [f64; 3], wrist: [f64; 3]) -> [f64; CHAIN_JOINTS] {
    let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt().max(1e-6);
    let d = [p[0] / n, p[1] / n, p[2] / n];
    // FK of this arm: tip = L·(sin q1 cos q2, −sin q2, −cos q1 cos q2), L = q3 − 0.0065.
    let q2 = (-d[1]).clamp(-1.0, 1.0).asin();
    let q1 = d[0].atan2(-d[2]);
    [q1, q2, n + 0.0065, wrist[0], wrist[1], wrist[2]]
}

/// The desired tip pose at `t_s` (path position, reference orientation), jaw angle, grasp intent
/// and the reference joints (an IK seed).
fn desired(psm: &Psm, path: &Path, wrist: [f64; 3], t_s: f64) -> (Isometry3<f64>, f64, bool, [f64; CHAIN_JOINTS]) {
    let (p, jaw, grasp) = path.at(t_s);
    // Small slow wrist motion on top of the per-demonstration pose keeps the orientation lively.
    let wobble = 0.05 * (0.7 * t_s + wrist[0] * 10.0).sin();
    let q_ref = reference_joints(p, [wrist[0] + wobble, wrist[1] - wobble, wrist[2]]);
    let rotation: UnitQuaternion<f64> = psm.forward(&q_ref).rotation;
    (Isometry3::from_parts(Translation3::new(p[0], p[1], p[2]), rotation), jaw, grasp, q_ref)
}

/// Per-joint effort gains of one demonstration: `1 + bias + spread·N(0, 1)`, the normal draw
/// clamped to ±[`GAIN_CLAMP_STD`], from the demonstration's seed alone (deterministic in every
/// process that simulates it).
fn draw_effort_gains(dy: &DynamicsSpec, demo_seed: u64) -> [f64; CHAIN_JOINTS] {
    let mut rng = ChaCha8Rng::seed_from_u64(demo_seed ^ GAIN_SEED_MIX);
    std::array::from_fn(|j| {
        let z: f64 = rng.sample(StandardNormal);
        1.0 + dy.torque_gain_bias[j] + dy.torque_gain_spread[j] * z.clamp(-GAIN_CLAMP_STD, GAIN_CLAMP_STD)
    })
}

impl DemoRun {
    fn new(spec: &ScenarioSpec, psm: &Psm, demo: &DemoSpec) -> Result<Self, SimulationError> {
        let mut rng = ChaCha8Rng::seed_from_u64(demo.seed);
        let path = build_path(spec, demo, &mut rng);
        let wrist_rad = [rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3), rng.random_range(-0.2..0.2)];
        let dynamics_scale = rng.random_range(0.7..1.3);
        let mut gravity_phase = [0.0; CHAIN_JOINTS];
        for g in &mut gravity_phase {
            *g = rng.random_range(0.0..std::f64::consts::TAU);
        }
        let mut sensor_bias_n = [0.0; 3];
        for b in &mut sensor_bias_n {
            *b = spec.sensor.bias_n * rng.sample::<f64, _>(StandardNormal);
        }
        let mut drift = [0.0; CHAIN_JOINTS];
        for (j, d) in drift.iter_mut().enumerate() {
            *d = spec.dynamics.effort_drift[j] * rng.sample::<f64, _>(StandardNormal);
        }
        let effort_gain = draw_effort_gains(&spec.dynamics, demo.seed);
        let (target, jaw0, _, q_ref) = desired(psm, &path, wrist_rad, 0.0);
        let q0 = psm.inverse(&target, &q_ref).map_err(|source| SimulationError::Unreachable { id: demo.id, source })?;
        Ok(Self {
            spec: demo.clone(),
            path,
            rng,
            wrist_rad,
            dynamics_scale,
            gravity_phase,
            effort_gain,
            q: q0,
            qd: [0.0; CHAIN_JOINTS],
            q_des: q0,
            jaw_rad: jaw0,
            jaw_des_rad: jaw0,
            contact: None,
            drift,
            sensor_bias_n,
            t_ns: 0,
        })
    }

    fn gauss(&mut self) -> f64 {
        self.rng.sample(StandardNormal)
    }

    /// Force the tool exerts on the tissue for tip position `p`, updating the contact state.
    fn contact_force(
        &mut self,
        stiffness: &crate::twin::scenario::Stiffness,
        surface_z_m: f64,
        p: [f64; 3],
        want_grasp: bool,
    ) -> [f64; 3] {
        let jaw_closed = self.jaw_rad < JAW_GRASP_RAD;
        let c = match &mut self.contact {
            None if p[2] < surface_z_m => {
                let onset = [p[0], p[1], surface_z_m];
                self.contact.insert(Contact { anchor_m: onset, onset_m: onset, grasped: false })
            }
            None => return [0.0; 3],
            Some(c) => {
                if c.grasped && !(want_grasp && jaw_closed) {
                    // Released: the tissue springs back; the tool may still rest on it.
                    c.grasped = false;
                }
                c
            }
        };
        if !c.grasped && want_grasp && jaw_closed {
            c.grasped = true;
        }
        let s = [p[0] - c.anchor_m[0], p[1] - c.anchor_m[1], p[2] - c.anchor_m[2]];
        if !c.grasped && s[2] >= 0.0 {
            // Lifted off the surface: no tension without a grasp.
            self.contact = None;
            return [0.0; 3];
        }
        if let Some(tau) = self.spec.plastic_time_constant_s {
            // Plastic flow: the tissue yields towards the tool, so held displacement stops loading it.
            let rate = (DT_S / tau).min(1.0);
            for (a, pi) in c.anchor_m.iter_mut().zip(p) {
                *a += (pi - *a) * rate;
            }
        }
        let kz = if s[2] < 0.0 { stiffness.z_compression_n_per_m } else { stiffness.z_tension_n_per_m };
        [stiffness.x_n_per_m * s[0], stiffness.y_n_per_m * s[1], kz * s[2]]
    }
}

impl Simulation {
    /// A simulation of `scenario` performing the demonstrations `schedule` (ids) in order, looping.
    pub fn new(scenario: &Scenario, schedule: &[u32]) -> Result<Self, SimulationError> {
        let all = scenario.demonstrations();
        let count = all.len() as u32;
        let schedule: Vec<DemoSpec> = schedule
            .iter()
            .map(|&id| all.get(id as usize).cloned().ok_or(SimulationError::UnknownDemo { id, count }))
            .collect::<Result<_, _>>()?;
        let first = schedule.first().ok_or(SimulationError::EmptySchedule)?;
        let spec = scenario.spec().clone();
        let psm = Psm::new(Arm::Psm, Tool::LargeNeedleDriver);
        let run = DemoRun::new(&spec, &psm, first)?;
        let mut sim = Self { spec, psm, schedule, index: 0, run, t_ns: 0, sample: zero_sample() };
        sim.sample = sim.observe([0.0; 3], [0.0; CHAIN_JOINTS]);
        Ok(sim)
    }

    /// Advances 1 ms and returns the new sample.
    pub fn step(&mut self) -> &TwinSample {
        if self.run.t_ns + STEP_NS > self.run.spec.duration_ns {
            self.index = (self.index + 1) % self.schedule.len();
            // Every demonstration start was checked reachable in `new` or a previous pass.
            match DemoRun::new(&self.spec, &self.psm, &self.schedule[self.index]) {
                Ok(run) => self.run = run,
                Err(_) => self.run.t_ns = 0,
            }
        } else {
            self.run.t_ns += STEP_NS;
        }
        self.t_ns += STEP_NS;
        let (force, qdd) = self.advance();
        self.sample = self.observe(force, qdd);
        &self.sample
    }

    /// Steps until `time_ns() >= t_ns` and returns the latest sample (for a camera at 30 Hz).
    pub fn advance_to(&mut self, t_ns: u64) -> &TwinSample {
        while self.t_ns < t_ns {
            self.step();
        }
        &self.sample
    }

    /// Simulated time since the start.
    pub fn time_ns(&self) -> u64 {
        self.t_ns
    }

    /// The latest sample.
    pub fn sample(&self) -> &TwinSample {
        &self.sample
    }

    /// The demonstration being performed.
    pub fn demo(&self) -> &DemoSpec {
        &self.run.spec
    }

    /// The PSM model the twin drives (the kinematics service must use the same to compute F_PSM).
    pub fn psm(&self) -> &Psm {
        &self.psm
    }

    /// The viewpoint of the current demonstration.
    pub fn viewpoint(&self) -> &Viewpoint {
        &self.spec.viewpoints[self.run.spec.viewpoint]
    }

    /// The tissue's appearance.
    pub fn look(&self) -> TissueLook {
        self.spec.look
    }

    /// The world as the renderer draws it now.
    pub fn scene(&self) -> SceneState {
        let s = &self.sample;
        let surface = self.spec.surface_z_m;
        let (dent_center_m, dent_depth_m) = match &self.run.contact {
            Some(c) => (c.onset_m, surface - s.tip_pos_m[2]),
            None => (s.tip_pos_m, 0.0),
        };
        SceneState {
            tip_pos_m: s.tip_pos_m,
            tip_rotation: s.tip_rotation,
            jaw_rad: s.q[6],
            surface_z_m: surface,
            dent_center_m: [dent_center_m[0], dent_center_m[1], surface],
            dent_depth_m,
            in_contact: s.in_contact,
        }
    }

    /// One 1 ms step of servo, contact and jaw; returns the contact force and joint accelerations.
    fn advance(&mut self) -> ([f64; 3], [f64; CHAIN_JOINTS]) {
        let t_s = self.run.t_ns as f64 * 1e-9;
        let (target, jaw_des, want_grasp, _) = desired(&self.psm, &self.run.path, self.run.wrist_rad, t_s);
        // A failed solve keeps the previous setpoint, as a real arm holds on a rejected command.
        if let Ok(q) = self.psm.inverse(&target, &self.run.q_des) {
            self.run.q_des = q;
        }
        self.run.jaw_des_rad = jaw_des;

        // Contact torque at the current configuration deflects the servo.
        let p = self.psm.forward(&self.run.q);
        let p_m: [f64; 3] = p.translation.vector.into();
        let stiffness = self.run.spec.stiffness;
        let force = self.run.contact_force(&stiffness, self.spec.surface_z_m, p_m, want_grasp);
        let tau_c = self.contact_torque(&self.run.q, &p, force);

        let c = &self.spec.controller;
        let omega = std::f64::consts::TAU * c.bandwidth_hz;
        let mut qdd = [0.0; CHAIN_JOINTS];
        for j in 0..CHAIN_JOINTS {
            let target = self.run.q_des[j] - tau_c[j] / c.joint_stiffness[j];
            qdd[j] = omega * omega * (target - self.run.q[j]) - 2.0 * c.damping_ratio * omega * self.run.qd[j];
            // Semi-implicit Euler: stable at this bandwidth and step.
            self.run.qd[j] += qdd[j] * DT_S;
            self.run.q[j] += self.run.qd[j] * DT_S;
        }
        // The jaw follows its setpoint with a first-order lag (~50 ms).
        self.run.jaw_rad += (self.run.jaw_des_rad - self.run.jaw_rad) * (DT_S / 0.05);
        (force, qdd)
    }

    /// Joint torques that hold a tip force `force_n` (base axes) at configuration `q` with pose `tip`.
    fn contact_torque(&self, q: &[f64; CHAIN_JOINTS], tip: &Isometry3<f64>, force_n: [f64; 3]) -> [f64; CHAIN_JOINTS] {
        if force_n == [0.0; 3] {
            return [0.0; CHAIN_JOINTS];
        }
        let body = tip.rotation.inverse() * Vector3::from(force_n);
        self.psm.efforts_from_wrench(q, &body, &Vector3::zeros())
    }

    /// Builds the sample of the current state: measured efforts and the sensor reading.
    fn observe(&mut self, force_n: [f64; 3], qdd: [f64; CHAIN_JOINTS]) -> TwinSample {
        let tip = self.psm.forward(&self.run.q);
        let tau_c = self.contact_torque(&self.run.q, &tip, force_n);
        let dy = &self.spec.dynamics;
        let k = self.run.dynamics_scale;
        let drift_keep = (-DT_S / DRIFT_TIME_S).exp();
        let drift_kick = (1.0 - drift_keep * drift_keep).sqrt();
        let mut effort = [0.0; PSM_JOINTS];
        for j in 0..CHAIN_JOINTS {
            let v = self.run.qd[j];
            let direction = (v / FRICTION_VELOCITY[j]).tanh();
            let friction = dy.coulomb_friction[j] * direction + dy.viscous_friction[j] * v;
            // Transmission friction that grows with the load the joint carries.
            let load_friction = dy.load_friction[j] * tau_c[j].abs() * direction;
            // Imperfect gravity compensation: a residual that varies with the arm's configuration.
            let gravity =
                dy.gravity_residual[j] * (self.run.q[1] + self.run.q[0] * 0.5 + self.run.gravity_phase[j]).sin();
            let inertia = dy.inertia_residual[j] * qdd[j];
            let g = self.run.gauss();
            self.run.drift[j] = drift_keep * self.run.drift[j] + drift_kick * dy.effort_drift[j] * g;
            let noise = dy.effort_noise[j] * self.run.gauss();
            let true_effort = tau_c[j] + load_friction + k * (friction + gravity + inertia + self.run.drift[j]);
            effort[j] = self.run.effort_gain[j] * true_effort + noise;
        }
        let grasped = self.run.contact.is_some_and(|c| c.grasped);
        // Jaw effort: the grasp squeeze, plus noise.
        effort[6] = if grasped { 0.08 } else { 0.0 } + 0.002 * self.run.gauss();

        let mut sensor = [0.0; 3];
        for (i, s) in sensor.iter_mut().enumerate() {
            *s = force_n[i] + self.run.sensor_bias_n[i] + self.spec.sensor.noise_n * self.run.gauss();
        }
        let r = tip.rotation.to_rotation_matrix();
        let mut tip_rotation = [0.0; 9];
        for row in 0..3 {
            for col in 0..3 {
                tip_rotation[row * 3 + col] = r[(row, col)];
            }
        }
        let chain7 = |q: &[f64; CHAIN_JOINTS], jaw: f64| [q[0], q[1], q[2], q[3], q[4], q[5], jaw];
        TwinSample {
            t_ns: self.t_ns,
            demo_t_ns: self.run.t_ns,
            demo_id: self.run.spec.id,
            q: chain7(&self.run.q, self.run.jaw_rad),
            q_des: chain7(&self.run.q_des, self.run.jaw_des_rad),
            effort,
            tip_pos_m: tip.translation.vector.into(),
            tip_rotation,
            desired_pos_m: self.psm.forward(&self.run.q_des).translation.vector.into(),
            sensor_force_n: sensor,
            true_force_n: force_n,
            in_contact: self.run.contact.is_some(),
            grasped,
        }
    }
}

fn zero_sample() -> TwinSample {
    TwinSample {
        t_ns: 0,
        demo_t_ns: 0,
        demo_id: 0,
        q: [0.0; PSM_JOINTS],
        q_des: [0.0; PSM_JOINTS],
        effort: [0.0; PSM_JOINTS],
        tip_pos_m: [0.0; 3],
        tip_rotation: [0.0; 9],
        desired_pos_m: [0.0; 3],
        sensor_force_n: [0.0; 3],
        true_force_n: [0.0; 3],
        in_contact: false,
        grasped: false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::twin::scenario::{Split, Stiffness};

    fn suite(name: &str) -> Scenario {
        Scenario::suite(name).expect("shipped suite")
    }

    fn run_for(name: &str, demo: u32) -> DemoRun {
        let s = suite(name);
        let psm = Psm::new(Arm::Psm, Tool::LargeNeedleDriver);
        DemoRun::new(s.spec(), &psm, &s.demonstrations()[demo as usize]).expect("reachable")
    }

    const K: Stiffness =
        Stiffness { x_n_per_m: 150.0, y_n_per_m: 170.0, z_tension_n_per_m: 100.0, z_compression_n_per_m: 300.0 };

    #[test]
    fn two_simulations_from_the_same_seed_are_equal_at_the_same_step() {
        let s = suite("silicone");
        let mut a = Simulation::new(&s, &[3, 4]).unwrap();
        let mut b = Simulation::new(&s, &[3, 4]).unwrap();
        for _ in 0..5_000 {
            a.step();
        }
        // The second copy gets there differently (advance_to) and must still agree exactly.
        b.advance_to(5_000 * STEP_NS);
        assert_eq!(a.sample(), b.sample());
        assert_eq!(a.scene(), b.scene());
        let mut c = Simulation::new(&s, &[5]).unwrap();
        c.advance_to(5_000 * STEP_NS);
        assert_ne!(a.sample().q, c.sample().q, "a different demonstration differs");
    }

    #[test]
    fn effort_gains_are_drawn_per_demonstration_from_its_seed() {
        let dy = suite("silicone").spec().dynamics.clone();
        assert_eq!(draw_effort_gains(&dy, 7), draw_effort_gains(&dy, 7));
        assert_ne!(draw_effort_gains(&dy, 7), draw_effort_gains(&dy, 8));
        for seed in 0..200 {
            for (j, g) in draw_effort_gains(&dy, seed).iter().enumerate() {
                let mid = 1.0 + dy.torque_gain_bias[j];
                assert!((g - mid).abs() <= GAIN_CLAMP_STD * dy.torque_gain_spread[j] + 1e-12);
            }
        }
        let none =
            DynamicsSpec { torque_gain_bias: [0.0; CHAIN_JOINTS], torque_gain_spread: [0.0; CHAIN_JOINTS], ..dy };
        assert_eq!(draw_effort_gains(&none, 7), [1.0; CHAIN_JOINTS]);
    }

    #[test]
    fn an_insertion_gain_error_scales_f_psm_along_the_shaft() {
        // Only the contact torque and a +20 % gain on the insertion joint: F_PSM in Z (along the
        // near-vertical shaft) reads about 20 % high, and exactly the truth without the gain.
        let zero = "[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]";
        let base: String = include_str!("../../../config/suites/silicone.toml")
            .lines()
            .map(|l| {
                let key = l.split(" = ").next().unwrap_or("");
                let zeroed = [
                    "coulomb_friction",
                    "viscous_friction",
                    "gravity_residual",
                    "inertia_residual",
                    "effort_noise",
                    "effort_drift",
                    "torque_gain_bias",
                    "torque_gain_spread",
                    "load_friction",
                ];
                if zeroed.contains(&key) { format!("{key} = {zero}\n") } else { format!("{l}\n") }
            })
            .collect();
        let ratio_z = |text: &str| {
            let s = Scenario::from_toml_str(text, "t").unwrap();
            let demo = s.demonstrations().into_iter().find(|d| d.kind == DemoKind::Palpation).unwrap();
            let mut sim = Simulation::new(&s, &[demo.id]).unwrap();
            for _ in 0..demo.duration_ns / STEP_NS {
                let x = *sim.step();
                if x.true_force_n[2] < -1.0 {
                    let q: [f64; 6] = std::array::from_fn(|j| x.q[j]);
                    let e: [f64; 6] = std::array::from_fn(|j| x.effort[j]);
                    let w = sim.psm().wrench_from_efforts(&q, &e, haptics_runtime::kinematics::WrenchFrame::Base);
                    return w.force_n.z / x.true_force_n[2];
                }
            }
            panic!("no press above 1 N");
        };
        let exact = ratio_z(&base);
        assert!((exact - 1.0).abs() < 1e-6, "no gain error: {exact}");
        let gained = base.replacen(
            &format!("torque_gain_bias = {zero}"),
            "torque_gain_bias = [0.0, 0.0, 0.2, 0.0, 0.0, 0.0]",
            1,
        );
        let r = ratio_z(&gained);
        assert!((1.12..1.25).contains(&r), "F_PSM z / true z = {r}");
    }

    #[test]
    fn a_schedule_loops_through_its_demonstrations() {
        let s = suite("realistic");
        let demos = s.demonstrations();
        let mut sim = Simulation::new(&s, &[1, 2]).unwrap();
        sim.advance_to(demos[1].duration_ns + 10 * STEP_NS);
        assert_eq!(sim.sample().demo_id, 2);
        assert_eq!(sim.demo().side, demos[2].side);
        sim.advance_to(demos[1].duration_ns + demos[2].duration_ns + 10 * STEP_NS);
        assert_eq!(sim.sample().demo_id, 1);
        assert!(matches!(Simulation::new(&s, &[99]), Err(SimulationError::UnknownDemo { id: 99, .. })));
        assert!(matches!(Simulation::new(&s, &[]), Err(SimulationError::EmptySchedule)));
    }

    #[test]
    fn stiffness_draws_centre_on_the_preset() {
        for (name, preset) in [("silicone", [168.0, 182.0, 108.0, 332.0]), ("realistic", [126.0, 131.0, 96.0, 245.0])] {
            let demos = suite(name).demonstrations();
            let n = demos.len() as f64;
            let mean = |f: &dyn Fn(&Stiffness) -> f64| demos.iter().map(|d| f(&d.stiffness)).sum::<f64>() / n;
            let got = [
                mean(&|k| k.x_n_per_m),
                mean(&|k| k.y_n_per_m),
                mean(&|k| k.z_tension_n_per_m),
                mean(&|k| k.z_compression_n_per_m),
            ];
            for (g, p) in got.iter().zip(preset) {
                // 40 draws with the paper's spreads: the mean lands well within 20 % of the preset.
                assert!((g / p - 1.0).abs() < 0.2, "{name}: mean stiffness {got:?} vs preset {preset:?}");
            }
            let distinct = demos.windows(2).filter(|w| w[0].stiffness != w[1].stiffness).count();
            assert_eq!(distinct, demos.len() - 1, "{name}: drawn per demonstration");
        }
    }

    #[test]
    fn contact_begins_at_the_surface_and_compression_pushes_down() {
        let mut run = run_for("silicone", 0);
        run.spec.plastic_time_constant_s = None;
        let z0 = -0.125;
        assert_eq!(run.contact_force(&K, z0, [0.0, 0.0, z0 + 1e-6], false), [0.0; 3]);
        assert!(run.contact.is_none(), "above the surface is no contact");
        // Onset exactly where the tip crosses: the anchor sits on the surface.
        let f = run.contact_force(&K, z0, [0.001, 0.0, z0 - 1e-6], false);
        assert!(run.contact.is_some());
        assert!((f[2] + 300.0 * 1e-6).abs() < 1e-9, "{f:?}");
        let f = run.contact_force(&K, z0, [0.003, 0.0, z0 - 0.004], false);
        assert!((f[2] + 300.0 * 0.004).abs() < 1e-9, "compression uses k_z−: {f:?}");
        assert!((f[0] - 150.0 * 0.002).abs() < 1e-9, "lateral drag from the onset point: {f:?}");
        // Without a grasp, lifting off ends the contact: no tension.
        assert_eq!(run.contact_force(&K, z0, [0.003, 0.0, z0 + 0.001], false), [0.0; 3]);
        assert!(run.contact.is_none());
    }

    #[test]
    fn a_grasp_pulls_the_tissue_up_with_tension_stiffness() {
        let mut run = run_for("silicone", 0);
        run.spec.plastic_time_constant_s = None;
        let z0 = -0.125;
        run.jaw_rad = JAW_CLOSED_RAD;
        run.contact_force(&K, z0, [0.0, 0.0, z0 - 0.001], true);
        assert!(run.contact.is_some_and(|c| c.grasped));
        let f = run.contact_force(&K, z0, [0.0, 0.0, z0 + 0.010], true);
        assert!((f[2] - 100.0 * 0.010).abs() < 1e-9, "tension uses k_z+ and points up: {f:?}");
        // Opening the jaw releases the tissue.
        run.jaw_rad = JAW_OPEN_RAD;
        assert_eq!(run.contact_force(&K, z0, [0.0, 0.0, z0 + 0.010], false), [0.0; 3]);
    }

    #[test]
    fn plastic_tissue_relaxes_to_nearly_no_force_while_grasped() {
        let z0 = -0.125;
        let hold = |plastic: Option<f64>| {
            let mut run = run_for("realistic", 0);
            run.spec.plastic_time_constant_s = plastic;
            run.jaw_rad = JAW_CLOSED_RAD;
            run.contact_force(&K, z0, [0.0, 0.0, z0 - 0.001], true);
            let mut f = [0.0; 3];
            for _ in 0..3_000 {
                f = run.contact_force(&K, z0, [0.0, 0.0, z0 + 0.010], true);
            }
            (f[2], run.contact.is_some_and(|c| c.grasped))
        };
        let (elastic, _) = hold(None);
        let (plastic, still_grasped) = hold(Some(1.0));
        assert!(elastic > 0.9, "elastic tissue keeps pulling: {elastic}");
        assert!(plastic < 0.1 * elastic && still_grasped, "plastic: {plastic} N while grasped");
    }

    #[test]
    fn realistic_plastic_demonstrations_hold_contact_with_little_sensor_force() {
        // Over the realistic suite, plastic demonstrations spend a larger share of their contact
        // time below the 0.2 N sensor threshold (grasped, nearly no force) than elastic ones.
        let s = suite("realistic");
        let share_low = |d: &DemoSpec| {
            let mut sim = Simulation::new(&s, &[d.id]).unwrap();
            let (mut contact, mut low) = (0usize, 0usize);
            for _ in 0..d.duration_ns / STEP_NS {
                let x = sim.step();
                if x.in_contact {
                    contact += 1;
                    let f = x.true_force_n;
                    low += usize::from((f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt() < 0.2);
                }
            }
            low as f64 / contact.max(1) as f64
        };
        let demos = s.demonstrations();
        let pick = |plastic: bool| {
            demos
                .iter()
                .filter(|d| d.split == Split::Test && d.plastic_time_constant_s.is_some() == plastic)
                .take(3)
                .map(share_low)
                .sum::<f64>()
                / 3.0
        };
        let (plastic, elastic) = (pick(true), pick(false));
        assert!(plastic > elastic + 0.05, "low-force share of contact: plastic {plastic:.2}, elastic {elastic:.2}");
    }

    #[test]
    fn the_tip_follows_the_setpoint_and_points_into_the_tissue() {
        let s = suite("silicone");
        let demo = &s.demonstrations()[0];
        let mut sim = Simulation::new(&s, &[demo.id]).unwrap();
        let mut max_err: f64 = 0.0;
        let mut any_contact = false;
        for _ in 0..demo.duration_ns / STEP_NS {
            let x = *sim.step();
            let e = (0..3).map(|i| (x.desired_pos_m[i] - x.tip_pos_m[i]).powi(2)).sum::<f64>().sqrt();
            max_err = max_err.max(e);
            any_contact |= x.in_contact;
            // Tip z axis (third column) points down-ish: the shaft enters the tissue from above.
            assert!(
                x.tip_rotation[8] < -0.6,
                "tip z axis {:?}",
                [x.tip_rotation[2], x.tip_rotation[5], x.tip_rotation[8]]
            );
        }
        assert!(any_contact);
        assert!(max_err < 0.003, "tracking error {max_err} m");
    }
}
