//! PSM forward kinematics, Jacobians, wrench mapping and inverse kinematics (`reference/dvrk.md` §1–2).
//!
//! Pure math: no I/O, no clock reads, no heap allocation per call (all matrices are fixed-size
//! nalgebra types on the stack), so it is safe on a 1 kHz hot path.

use crate::contract::{KinematicState, PSM_JOINTS, kinematic_flags};
use nalgebra::{Isometry3, Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};
use std::fmt;
use std::str::FromStr;

/// The dVRK writes π/2 as 1.5708 in its kinematic JSON files; we use the same value so that our
/// FK matches the robot's own `measured_cp` rather than an idealised arm.
#[allow(clippy::approx_constant)]
const HALF_PI_DVRK: f64 = 1.5708;

/// The tool-tip offset appended after joint 6: a rotation only (dvrk.md §1).
const TOOLTIP_ROTATION: [[f64; 3]; 3] = [[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]];

/// Below this smallest singular value of `J_bᵀ` the wrench pseudo-inverse is damped.
///
/// `J_b` mixes metres and radians. The smallest singular value is roughly the distance of the
/// wrist from the remote centre of motion (about `q3 − 0.0156` m for the classic PSM): 0.024 at
/// 5 cm insertion, 0 when the wrist sits on the remote centre. Below 5 mm an effort error of
/// 0.01 N·m would already read as more than 2 N, so damping starts there.
pub const WRENCH_SINGULAR_THRESHOLD: f64 = 5e-3;
/// Damping used at an exact singularity; it fades to zero at [`WRENCH_SINGULAR_THRESHOLD`].
const WRENCH_MAX_DAMPING: f64 = 5e-3;

/// IK stops when the position error is below this (m).
pub const IK_POSITION_TOLERANCE_M: f64 = 1e-7;
/// IK stops when the rotation error is below this (rad).
pub const IK_ROTATION_TOLERANCE_RAD: f64 = 1e-6;
/// Upper bound on IK iterations.
const IK_MAX_ITERATIONS: usize = 200;

/// A PSM arm variant (rows 1–3 of the DH table).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Arm {
    /// Classic dVRK PSM: insertion offset −0.4318 m, insertion 0 … 0.24 m.
    Psm,
    /// PSM on an S/Si patient-side cart: insertion offset −0.4826 m, insertion 0 … 0.29 m.
    PsmSi,
}

impl Arm {
    /// Every arm, in CLI order.
    pub const ALL: [Arm; 2] = [Arm::Psm, Arm::PsmSi];

    /// The CLI / config name of the arm.
    pub fn name(self) -> &'static str {
        match self {
            Arm::Psm => "psm",
            Arm::PsmSi => "psm-si",
        }
    }

    fn insertion_offset_m(self) -> f64 {
        match self {
            Arm::Psm => -0.4318,
            Arm::PsmSi => -0.4826,
        }
    }

    fn insertion_max_m(self) -> f64 {
        match self {
            Arm::Psm => 0.24,
            Arm::PsmSi => 0.29,
        }
    }
}

impl fmt::Display for Arm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A name that is not one of the known arms, tools or frames.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {kind} `{name}`; valid names: {valid}")]
pub struct UnknownNameError {
    /// What was being parsed ("arm", "tool", "wrench frame").
    pub kind: &'static str,
    /// The rejected input.
    pub name: String,
    /// The accepted names, comma separated.
    pub valid: &'static str,
}

impl FromStr for Arm {
    type Err = UnknownNameError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Arm::ALL.into_iter().find(|a| a.name() == s).ok_or_else(|| UnknownNameError {
            kind: "arm",
            name: s.to_owned(),
            valid: "psm, psm-si",
        })
    }
}

/// Names in config files: parsed once, by [`FromStr`], so a bad name is a config error that
/// lists the valid ones.
macro_rules! deserialize_from_str {
    ($t:ty) => {
        impl<'de> serde::Deserialize<'de> for $t {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let name = String::deserialize(d)?;
                name.parse().map_err(serde::de::Error::custom)
            }
        }
    };
}
deserialize_from_str!(Arm);
deserialize_from_str!(Tool);

/// An EndoWrist instrument (rows 4–6 of the DH table).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Tool {
    /// Large Needle Driver (A_tool 0.0091 m).
    LargeNeedleDriver,
    /// Cadiere forceps (A_tool 0.0091 m).
    Cadiere,
    /// DeBakey forceps (A_tool 0.0091 m).
    DeBakey,
    /// Maryland bipolar forceps (A_tool 0.0107 m).
    MarylandBipolar,
    /// ProGrasp forceps (A_tool 0.0107 m).
    ProGrasp,
}

impl Tool {
    /// Every tool, in CLI order.
    pub const ALL: [Tool; 5] =
        [Tool::LargeNeedleDriver, Tool::Cadiere, Tool::DeBakey, Tool::MarylandBipolar, Tool::ProGrasp];

    /// The CLI / config name of the tool.
    pub fn name(self) -> &'static str {
        match self {
            Tool::LargeNeedleDriver => "large-needle-driver",
            Tool::Cadiere => "cadiere",
            Tool::DeBakey => "debakey",
            Tool::MarylandBipolar => "maryland-bipolar",
            Tool::ProGrasp => "prograsp",
        }
    }

    /// Wrist pitch-to-yaw link length A of row 6 (m).
    pub fn wrist_length_m(self) -> f64 {
        match self {
            Tool::LargeNeedleDriver | Tool::Cadiere | Tool::DeBakey => 0.0091,
            Tool::MarylandBipolar | Tool::ProGrasp => 0.0107,
        }
    }
}

impl fmt::Display for Tool {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Tool {
    type Err = UnknownNameError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Tool::ALL.into_iter().find(|t| t.name() == s).ok_or_else(|| UnknownNameError {
            kind: "tool",
            name: s.to_owned(),
            valid: "large-needle-driver, cadiere, debakey, maryland-bipolar, prograsp",
        })
    }
}

/// Which axes a wrench is expressed along.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WrenchFrame {
    /// The tip frame (`body/measured_cf`).
    Body,
    /// Base axes, the tip rotation applied (`measured_cs`, and the paper's F_PSM).
    Base,
}

impl WrenchFrame {
    /// The CLI name of the frame.
    pub fn name(self) -> &'static str {
        match self {
            WrenchFrame::Body => "body",
            WrenchFrame::Base => "base",
        }
    }
}

impl FromStr for WrenchFrame {
    type Err = UnknownNameError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "body" => Ok(WrenchFrame::Body),
            "base" => Ok(WrenchFrame::Base),
            _ => Err(UnknownNameError { kind: "wrench frame", name: s.to_owned(), valid: "body, base" }),
        }
    }
}

/// A force/torque pair at the tool tip.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wrench {
    /// Force (N).
    pub force_n: Vector3<f64>,
    /// Torque (N·m).
    pub torque_nm: Vector3<f64>,
    /// The pseudo-inverse was damped (near a singularity) or the inputs were non-finite (then the
    /// wrench is zero): the value is not the exact least-squares estimate.
    pub damped: bool,
}

/// Why inverse kinematics failed.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum IkError {
    /// The target pose or the seed holds NaN or infinity.
    #[error("inverse kinematics: target pose or seed is not finite")]
    NonFiniteInput,
    /// The solver stopped without reaching the tolerances (target out of reach, outside the
    /// joint limits, or the seed too far from a solution).
    #[error(
        "inverse kinematics did not converge after {iterations} iterations: \
         position error {position_error_m:.3e} m, rotation error {rotation_error_rad:.3e} rad"
    )]
    NotConverged {
        /// Iterations spent.
        iterations: usize,
        /// Remaining position error (m).
        position_error_m: f64,
        /// Remaining rotation error (rad).
        rotation_error_rad: f64,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum JointKind {
    Revolute,
    Prismatic,
}

/// One row of the modified-DH table.
#[derive(Debug, Clone, Copy)]
struct Link {
    alpha_rad: f64,
    a_m: f64,
    theta_rad: f64,
    d_m: f64,
    offset: f64,
    kind: JointKind,
}

impl Link {
    const fn revolute(alpha_rad: f64, a_m: f64, d_m: f64, offset: f64) -> Self {
        Link { alpha_rad, a_m, theta_rad: 0.0, d_m, offset, kind: JointKind::Revolute }
    }

    const fn prismatic(alpha_rad: f64, offset: f64) -> Self {
        Link { alpha_rad, a_m: 0.0, theta_rad: 0.0, d_m: 0.0, offset, kind: JointKind::Prismatic }
    }

    /// `Rx(α) · Tx(A) · Rz(θ) · Tz(D)` in closed form.
    fn transform(&self, q: f64) -> Isometry3<f64> {
        let (theta, d) = match self.kind {
            JointKind::Revolute => (self.theta_rad + self.offset + q, self.d_m),
            JointKind::Prismatic => (self.theta_rad, self.d_m + self.offset + q),
        };
        let (sa, ca) = self.alpha_rad.sin_cos();
        let (st, ct) = theta.sin_cos();
        #[rustfmt::skip]
        let rotation = Matrix3::new(
            ct,      -st,      0.0,
            ca * st, ca * ct, -sa,
            sa * st, sa * ct,  ca,
        );
        Isometry3::from_parts(
            Translation3::new(self.a_m, -sa * d, ca * d),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rotation)),
        )
    }
}

/// Kinematic model of one PSM with one tool.
#[derive(Debug, Clone)]
pub struct Psm {
    arm: Arm,
    tool: Tool,
    links: [Link; 6],
    tooltip: Isometry3<f64>,
    limits: [(f64, f64); 6],
}

impl Psm {
    /// The model of `arm` carrying `tool`.
    pub fn new(arm: Arm, tool: Tool) -> Self {
        let h = HALF_PI_DVRK;
        let links = [
            Link::revolute(h, 0.0, 0.0, h),
            Link::revolute(-h, 0.0, 0.0, -h),
            Link::prismatic(h, arm.insertion_offset_m()),
            Link::revolute(0.0, 0.0, 0.4162, 0.0),
            Link::revolute(-h, 0.0, 0.0, -h),
            Link::revolute(-h, tool.wrist_length_m(), 0.0, -h),
        ];
        let r = TOOLTIP_ROTATION;
        #[rustfmt::skip]
        let tooltip_rotation = Matrix3::new(
            r[0][0], r[0][1], r[0][2],
            r[1][0], r[1][1], r[1][2],
            r[2][0], r[2][1], r[2][2],
        );
        let tooltip = Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(tooltip_rotation)),
        );
        let limits = [
            (-1.588, 1.588),
            (-0.925, 0.925),
            (0.0, arm.insertion_max_m()),
            (-4.538, 4.538),
            (-1.396, 1.396),
            (-1.396, 1.396),
        ];
        Psm { arm, tool, links, tooltip, limits }
    }

    /// The arm variant of this model.
    pub fn arm(&self) -> Arm {
        self.arm
    }

    /// The tool of this model.
    pub fn tool(&self) -> Tool {
        self.tool
    }

    /// Lower and upper limit per chain joint (rad, insertion in m).
    pub fn joint_limits(&self) -> [(f64, f64); 6] {
        self.limits
    }

    /// Frames 1…6 in the base frame (joint i's axis is frame i's z axis) and the tip pose.
    fn frames(&self, q: &[f64; 6]) -> ([Isometry3<f64>; 6], Isometry3<f64>) {
        let mut frames = [Isometry3::identity(); 6];
        let mut t = Isometry3::identity();
        for (i, link) in self.links.iter().enumerate() {
            t *= link.transform(q[i]);
            frames[i] = t;
        }
        (frames, t * self.tooltip)
    }

    /// Tip pose in the base frame (tool-tip offset included).
    pub fn forward(&self, q: &[f64; 6]) -> Isometry3<f64> {
        self.frames(q).1
    }

    /// Geometric Jacobian at the tip, rows `[v; ω]`, in base coordinates.
    pub fn jacobian_spatial(&self, q: &[f64; 6]) -> Matrix6<f64> {
        self.tip_and_spatial_jacobian(q).1
    }

    /// Body Jacobian at the tip: `diag(Rᵀ, Rᵀ) · J0`, rows `[v; ω]` in the tip frame.
    pub fn jacobian_body(&self, q: &[f64; 6]) -> Matrix6<f64> {
        let (tip, spatial) = self.tip_and_spatial_jacobian(q);
        to_body(&tip, &spatial)
    }

    /// The tip pose and `J0` from one pass over the chain.
    fn tip_and_spatial_jacobian(&self, q: &[f64; 6]) -> (Isometry3<f64>, Matrix6<f64>) {
        let (frames, tip) = self.frames(q);
        let p = tip.translation.vector;
        let mut j = Matrix6::zeros();
        for (i, (frame, link)) in frames.iter().zip(&self.links).enumerate() {
            let z = frame.rotation * Vector3::z();
            let (v, w) = match link.kind {
                JointKind::Revolute => (z.cross(&(p - frame.translation.vector)), z),
                JointKind::Prismatic => (z, Vector3::zeros()),
            };
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&w);
        }
        (tip, j)
    }

    /// The tip wrench that explains the joint efforts: `pinv(J_bᵀ) · τ`, as the dVRK computes
    /// `body/measured_cf` (or, with [`WrenchFrame::Base`], the wrench of `measured_cs`).
    ///
    /// Near a singularity the pseudo-inverse is damped (singular-value damping that fades in
    /// below [`WRENCH_SINGULAR_THRESHOLD`]) and `damped` is set. Non-finite inputs give a zero
    /// wrench with `damped` set; the result is never NaN.
    pub fn wrench_from_efforts(&self, q: &[f64; 6], effort: &[f64; 6], frame: WrenchFrame) -> Wrench {
        let unusable = Wrench { force_n: Vector3::zeros(), torque_nm: Vector3::zeros(), damped: true };
        if !all_finite(q) || !all_finite(effort) {
            return unusable;
        }
        let (tip, spatial) = self.tip_and_spatial_jacobian(q);
        let jb = to_body(&tip, &spatial);
        let (w, damped) = match damped_pinv_solve(&jb.transpose(), &Vector6::from_column_slice(effort)) {
            Some(solution) => solution,
            None => return unusable,
        };
        let (mut force_n, mut torque_nm) = (w.fixed_rows::<3>(0).into_owned(), w.fixed_rows::<3>(3).into_owned());
        if frame == WrenchFrame::Base {
            force_n = tip.rotation * force_n;
            torque_nm = tip.rotation * torque_nm;
        }
        Wrench { force_n, torque_nm, damped }
    }

    /// Joint efforts that hold a tip wrench given in the tip frame: `J_bᵀ · [f; m]`.
    pub fn efforts_from_wrench(
        &self,
        q: &[f64; 6],
        body_force_n: &Vector3<f64>,
        body_torque_nm: &Vector3<f64>,
    ) -> [f64; 6] {
        let mut w = Vector6::zeros();
        w.fixed_rows_mut::<3>(0).copy_from(body_force_n);
        w.fixed_rows_mut::<3>(3).copy_from(body_torque_nm);
        let tau = self.jacobian_body(q).transpose() * w;
        tau.into()
    }

    /// Joint positions that put the tip at `target`, by damped least squares
    /// (Levenberg–Marquardt) from `seed`, every iterate clamped to the joint limits.
    ///
    /// The PSM has several solutions for some poses (roll ± π with the wrist flipped); the one
    /// nearest the seed is usually found, so pass the previous solution as the seed.
    pub fn inverse(&self, target: &Isometry3<f64>, seed: &[f64; 6]) -> Result<[f64; 6], IkError> {
        let target_finite = target.translation.vector.iter().all(|v| v.is_finite())
            && target.rotation.coords.iter().all(|v| v.is_finite());
        if !target_finite || !all_finite(seed) {
            return Err(IkError::NonFiniteInput);
        }
        let mut q = self.clamp(seed);
        let mut err = pose_error(target, &self.forward(&q));
        let mut lambda = 1e-3;
        for iteration in 0..IK_MAX_ITERATIONS {
            if converged(&err) {
                return Ok(q);
            }
            let j = self.jacobian_spatial(&q);
            // Δq = Jᵀ (J Jᵀ + λ² I)⁻¹ e: well posed even when J is singular.
            let normal = j * j.transpose() + Matrix6::identity() * (lambda * lambda);
            let Some(step) = normal.cholesky().map(|c| j.transpose() * c.solve(&err)) else {
                lambda *= 10.0;
                continue;
            };
            let mut trial = q;
            for (k, qk) in trial.iter_mut().enumerate() {
                *qk += step[k];
            }
            let trial = self.clamp(&trial);
            let trial_err = pose_error(target, &self.forward(&trial));
            if trial_err.norm() < err.norm() {
                q = trial;
                err = trial_err;
                lambda = (lambda * 0.3).max(1e-9);
            } else {
                lambda *= 5.0;
                if lambda > 1e3 {
                    return Err(not_converged(iteration + 1, &err));
                }
            }
        }
        if converged(&err) { Ok(q) } else { Err(not_converged(IK_MAX_ITERATIONS, &err)) }
    }

    /// Fills the kinematic fields of `out` from a 7-joint state (6 chain joints + jaw): tip pose,
    /// desired tip position (FK of `q_des`), F_PSM and its torque along base axes, the joint
    /// arrays and the validity bits.
    ///
    /// A part holding any non-finite value (pass `[f64::NAN; 7]` for a part the source lacks)
    /// gets its valid bit cleared and its outputs zeroed. Efforts need valid measured joints.
    /// Other flag bits (e.g. `STALE`) and the seq/timestamp/demo fields are left untouched.
    pub fn fill_state(
        &self,
        q: &[f64; PSM_JOINTS],
        q_des: &[f64; PSM_JOINTS],
        effort: &[f64; PSM_JOINTS],
        out: &mut KinematicState,
    ) {
        use kinematic_flags::{EFFORT_VALID, MEASURED_VALID, SETPOINT_VALID, WRENCH_DAMPED};
        out.flags &= !(MEASURED_VALID | SETPOINT_VALID | EFFORT_VALID | WRENCH_DAMPED);
        let chain = |v: &[f64; PSM_JOINTS]| -> [f64; 6] { [v[0], v[1], v[2], v[3], v[4], v[5]] };

        let measured_valid = all_finite(q);
        if measured_valid {
            let tip = self.forward(&chain(q));
            out.tip_pos_m = tip.translation.vector.into();
            let r = tip.rotation.to_rotation_matrix();
            for row in 0..3 {
                for col in 0..3 {
                    out.tip_rotation[row * 3 + col] = r[(row, col)];
                }
            }
            out.joint_pos = *q;
            out.flags |= MEASURED_VALID;
        } else {
            out.tip_pos_m = [0.0; 3];
            out.tip_rotation = [0.0; 9];
            out.joint_pos = [0.0; PSM_JOINTS];
        }

        if all_finite(q_des) {
            out.desired_pos_m = self.forward(&chain(q_des)).translation.vector.into();
            out.joint_pos_desired = *q_des;
            out.flags |= SETPOINT_VALID;
        } else {
            out.desired_pos_m = [0.0; 3];
            out.joint_pos_desired = [0.0; PSM_JOINTS];
        }

        if measured_valid && all_finite(effort) {
            let wrench = self.wrench_from_efforts(&chain(q), &chain(effort), WrenchFrame::Base);
            out.f_psm_n = wrench.force_n.into();
            out.torque_psm_nm = wrench.torque_nm.into();
            out.joint_effort = *effort;
            out.flags |= EFFORT_VALID;
            if wrench.damped {
                out.flags |= WRENCH_DAMPED;
            }
        } else {
            out.f_psm_n = [0.0; 3];
            out.torque_psm_nm = [0.0; 3];
            out.joint_effort = [0.0; PSM_JOINTS];
        }
    }

    fn clamp(&self, q: &[f64; 6]) -> [f64; 6] {
        let mut out = *q;
        for (v, (lo, hi)) in out.iter_mut().zip(self.limits) {
            *v = v.clamp(lo, hi);
        }
        out
    }
}

fn all_finite(values: &[f64]) -> bool {
    values.iter().all(|v| v.is_finite())
}

fn to_body(tip: &Isometry3<f64>, spatial: &Matrix6<f64>) -> Matrix6<f64> {
    let rt = tip.rotation.to_rotation_matrix().into_inner().transpose();
    let mut body = Matrix6::zeros();
    body.fixed_view_mut::<3, 6>(0, 0).copy_from(&(rt * spatial.fixed_view::<3, 6>(0, 0)));
    body.fixed_view_mut::<3, 6>(3, 0).copy_from(&(rt * spatial.fixed_view::<3, 6>(3, 0)));
    body
}

/// Solves `a · x = b` in the least-squares sense with singular-value damping:
/// `x = Σ σᵢ / (σᵢ² + λ²) · vᵢ uᵢᵀ b`, λ = 0 unless the smallest σ is below the threshold.
/// Returns the solution and whether damping was applied; `None` if the SVD did not converge.
fn damped_pinv_solve(a: &Matrix6<f64>, b: &Vector6<f64>) -> Option<(Vector6<f64>, bool)> {
    let svd = a.try_svd(true, true, f64::EPSILON, 100)?;
    let (u, v_t) = (svd.u?, svd.v_t?);
    let sigma_min = svd.singular_values.min();
    let damped = sigma_min < WRENCH_SINGULAR_THRESHOLD;
    let lambda_sq = if damped {
        let ratio = sigma_min / WRENCH_SINGULAR_THRESHOLD;
        (1.0 - ratio * ratio) * WRENCH_MAX_DAMPING * WRENCH_MAX_DAMPING
    } else {
        0.0
    };
    let ut_b = u.transpose() * b;
    let mut scaled = Vector6::zeros();
    for i in 0..6 {
        let s = svd.singular_values[i];
        let denom = s * s + lambda_sq;
        // An exact zero σ with zero damping cannot occur (damped would be set); guard anyway.
        scaled[i] = if denom > 0.0 { s / denom * ut_b[i] } else { 0.0 };
    }
    Some((v_t.transpose() * scaled, damped))
}

/// `[p_target − p; ω]` with ω the rotation vector of `R_target · Rᵀ`, in base coordinates.
fn pose_error(target: &Isometry3<f64>, current: &Isometry3<f64>) -> Vector6<f64> {
    let dp = target.translation.vector - current.translation.vector;
    let dr = (target.rotation * current.rotation.inverse()).scaled_axis();
    Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
}

fn converged(err: &Vector6<f64>) -> bool {
    err.fixed_rows::<3>(0).norm() < IK_POSITION_TOLERANCE_M && err.fixed_rows::<3>(3).norm() < IK_ROTATION_TOLERANCE_RAD
}

fn not_converged(iterations: usize, err: &Vector6<f64>) -> IkError {
    IkError::NotConverged {
        iterations,
        position_error_m: err.fixed_rows::<3>(0).norm(),
        rotation_error_rad: err.fixed_rows::<3>(3).norm(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn lnd() -> Psm {
        Psm::new(Arm::Psm, Tool::LargeNeedleDriver)
    }

    /// A random configuration inside the limits, insertion kept away from the remote-centre
    /// singularity (≈ 0.0156 m) where finite differences and IK are ill-conditioned.
    fn random_q(psm: &Psm, rng: &mut ChaCha8Rng) -> [f64; 6] {
        let mut q = [0.0; 6];
        for (i, (lo, hi)) in psm.joint_limits().into_iter().enumerate() {
            let (lo, hi) = if i == 2 { (0.05, hi) } else { (lo * 0.9, hi * 0.9) };
            q[i] = rng.random_range(lo..hi);
        }
        q
    }

    #[test]
    fn forward_matches_dvrk_sanity_values() {
        let psm = lnd();
        let p0 = psm.forward(&[0.0; 6]).translation.vector;
        assert!((p0 - Vector3::new(0.0, 0.0, 0.0065)).norm() < 1e-5, "q=0 gave {p0:?}");
        let p1 = psm.forward(&[0.0, 0.0, 0.12, 0.0, 0.0, 0.0]).translation.vector;
        assert!((p1 - Vector3::new(0.0, 0.0, -0.1135)).norm() < 1e-5, "q3=0.12 gave {p1:?}");
    }

    #[test]
    fn si_arm_and_long_wrist_tools_shift_the_tip() {
        let q = [0.0, 0.0, 0.12, 0.0, 0.0, 0.0];
        let classic = lnd().forward(&q).translation.vector;
        let si = Psm::new(Arm::PsmSi, Tool::LargeNeedleDriver).forward(&q).translation.vector;
        // Larger insertion offset: the tip sits 0.0508 m further along the insertion axis.
        assert!((si.z - (classic.z + 0.0508)).abs() < 1e-6, "{si:?} vs {classic:?}");
        let prograsp = Psm::new(Arm::Psm, Tool::ProGrasp).forward(&q).translation.vector;
        // The longer wrist moves the tip 0.0016 m further along the insertion direction (−z).
        assert!((prograsp.z - (classic.z - 0.0016)).abs() < 1e-5, "{prograsp:?} vs {classic:?}");
        assert_eq!(Psm::new(Arm::PsmSi, Tool::Cadiere).joint_limits()[2], (0.0, 0.29));
    }

    #[test]
    fn jacobian_matches_finite_differences_of_forward() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let h = 1e-6;
        for tool in Tool::ALL {
            for arm in Arm::ALL {
                let psm = Psm::new(arm, tool);
                for _ in 0..40 {
                    let q = random_q(&psm, &mut rng);
                    let j = psm.jacobian_spatial(&q);
                    let base = psm.forward(&q);
                    for i in 0..6 {
                        let (mut qp, mut qm) = (q, q);
                        qp[i] += h;
                        qm[i] -= h;
                        let (tp, tm) = (psm.forward(&qp), psm.forward(&qm));
                        let v = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
                        // ω from the rotation that takes the minus pose to the plus pose.
                        let w = (tp.rotation * tm.rotation.inverse()).scaled_axis() / (2.0 * h);
                        let col = j.column(i);
                        let dv = (v - col.fixed_rows::<3>(0)).norm();
                        let dw = (w - col.fixed_rows::<3>(3)).norm();
                        assert!(dv < 1e-6 && dw < 1e-6, "{arm} {tool} q={q:?} joint {i}: dv={dv:e} dw={dw:e}");
                    }
                    // Body Jacobian: the same twist seen from the tip frame.
                    let jb = psm.jacobian_body(&q);
                    let r = base.rotation.to_rotation_matrix().into_inner();
                    let back = r * jb.fixed_view::<3, 6>(0, 0);
                    assert!((back - j.fixed_view::<3, 6>(0, 0)).norm() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn wrench_round_trips_through_efforts() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let psm = lnd();
        for _ in 0..200 {
            let q = random_q(&psm, &mut rng);
            let f = Vector3::new(rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0));
            let m = Vector3::new(rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1));
            let tau = psm.efforts_from_wrench(&q, &f, &m);
            let body = psm.wrench_from_efforts(&q, &tau, WrenchFrame::Body);
            assert!(!body.damped, "q={q:?} should be regular");
            assert!((body.force_n - f).norm() < 1e-6 * (1.0 + f.norm()), "q={q:?}: {:?} vs {f:?}", body.force_n);
            assert!((body.torque_nm - m).norm() < 1e-6, "q={q:?}");
            let base = psm.wrench_from_efforts(&q, &tau, WrenchFrame::Base);
            let r = psm.forward(&q).rotation;
            assert!((base.force_n - r * f).norm() < 1e-6 * (1.0 + f.norm()));
            assert!((base.torque_nm - r * m).norm() < 1e-6);
        }
    }

    #[test]
    fn pure_insertion_force_maps_to_insertion_effort() {
        // With yaw and pitch at zero the shaft runs along base z and the straight wrist keeps the
        // tip on the shaft axis: a push along the shaft is carried by the insertion joint alone.
        let psm = lnd();
        let q = [0.0, 0.0, 0.12, 0.7, 0.0, 0.0];
        let along_shaft_body = psm.forward(&q).rotation.inverse() * Vector3::z();
        let tau = psm.efforts_from_wrench(&q, &along_shaft_body, &Vector3::zeros());
        assert!((tau[2].abs() - 1.0).abs() < 1e-9, "{tau:?}");
        for (i, t) in tau.iter().enumerate().filter(|(i, _)| *i != 2) {
            assert!(t.abs() < 1e-3, "joint {i} effort {t}");
        }
    }

    #[test]
    fn wrench_is_damped_and_finite_at_the_remote_centre() {
        let psm = lnd();
        // Wrist centre on the remote centre of motion: yaw and pitch produce no translation.
        let q = [0.2, -0.1, 0.4318 - 0.4162, 0.3, 0.0, 0.0];
        let w = psm.wrench_from_efforts(&q, &[0.5, -0.3, 1.0, 0.01, 0.02, 0.0], WrenchFrame::Base);
        assert!(w.damped);
        assert!(w.force_n.iter().chain(w.torque_nm.iter()).all(|v| v.is_finite()), "{w:?}");
        let regular = psm.wrench_from_efforts(&[0.2, -0.1, 0.12, 0.3, 0.0, 0.0], &[0.0; 6], WrenchFrame::Base);
        assert!(!regular.damped);
    }

    #[test]
    fn wrench_of_non_finite_input_is_zero_and_flagged() {
        let psm = lnd();
        let w = psm.wrench_from_efforts(
            &[0.0, 0.0, 0.1, 0.0, 0.0, 0.0],
            &[f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0],
            WrenchFrame::Body,
        );
        assert!(w.damped && w.force_n == Vector3::zeros() && w.torque_nm == Vector3::zeros());
        let w = psm.wrench_from_efforts(&[f64::INFINITY, 0.0, 0.1, 0.0, 0.0, 0.0], &[0.0; 6], WrenchFrame::Base);
        assert!(w.damped && w.force_n == Vector3::zeros());
    }

    #[test]
    fn inverse_round_trips_at_random_configurations() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for tool in [Tool::LargeNeedleDriver, Tool::ProGrasp] {
            let psm = Psm::new(Arm::Psm, tool);
            for _ in 0..100 {
                let q = random_q(&psm, &mut rng);
                let target = psm.forward(&q);
                let mut seed = q;
                for (i, s) in seed.iter_mut().enumerate() {
                    *s += if i == 2 { rng.random_range(-0.02..0.02) } else { rng.random_range(-0.2..0.2) };
                }
                let solved = psm.inverse(&target, &seed).unwrap_or_else(|e| panic!("q={q:?} seed={seed:?}: {e}"));
                let err = pose_error(&target, &psm.forward(&solved));
                assert!(converged(&err), "q={q:?}: error {err:?}");
                for (v, (lo, hi)) in solved.iter().zip(psm.joint_limits()) {
                    assert!((lo..=hi).contains(v), "{solved:?} outside limits");
                }
            }
        }
    }

    #[test]
    fn inverse_reports_unreachable_and_non_finite_targets() {
        let psm = lnd();
        let far = Isometry3::translation(0.0, 0.0, -1.0);
        assert!(matches!(psm.inverse(&far, &[0.0, 0.0, 0.1, 0.0, 0.0, 0.0]), Err(IkError::NotConverged { .. })));
        let nan = Isometry3::translation(f64::NAN, 0.0, 0.0);
        assert_eq!(psm.inverse(&nan, &[0.0; 6]), Err(IkError::NonFiniteInput));
    }

    #[test]
    fn inverse_does_not_leave_the_joint_limits_to_reach_a_target() {
        // Insertion 0.26 m is past the classic PSM's 0.24 m limit but within the Si's 0.29 m.
        let q = [0.1, 0.2, 0.26, 0.3, 0.1, -0.1];
        let target = lnd().forward(&q);
        let seed = [0.1, 0.2, 0.2, 0.3, 0.1, -0.1];
        assert!(matches!(lnd().inverse(&target, &seed), Err(IkError::NotConverged { .. })));
        let si = Psm::new(Arm::PsmSi, Tool::LargeNeedleDriver);
        let si_target = si.forward(&q);
        let solved = si.inverse(&si_target, &seed).expect("reachable on the Si arm");
        assert!((solved[2] - 0.26).abs() < 1e-6, "{solved:?}");
    }

    #[test]
    fn names_parse_and_unknown_names_list_the_valid_ones() {
        for tool in Tool::ALL {
            assert_eq!(tool.name().parse::<Tool>(), Ok(tool));
        }
        for arm in Arm::ALL {
            assert_eq!(arm.name().parse::<Arm>(), Ok(arm));
        }
        let err = "scalpel".parse::<Tool>().unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("scalpel") && text.contains("large-needle-driver") && text.contains("prograsp"),
            "{text}"
        );
        assert!("psm3".parse::<Arm>().unwrap_err().to_string().contains("psm-si"));
        assert_eq!("base".parse::<WrenchFrame>(), Ok(WrenchFrame::Base));
        assert!("world".parse::<WrenchFrame>().is_err());
    }

    #[test]
    fn fill_state_computes_pose_f_psm_and_flags() {
        let psm = lnd();
        let q6 = [0.1, -0.2, 0.12, 0.4, 0.2, -0.1];
        let f_body = Vector3::new(0.5, -1.0, 2.0);
        let tau6 = psm.efforts_from_wrench(&q6, &f_body, &Vector3::zeros());
        let q = [q6[0], q6[1], q6[2], q6[3], q6[4], q6[5], 0.3];
        let effort = [tau6[0], tau6[1], tau6[2], tau6[3], tau6[4], tau6[5], 0.05];
        let mut q_des = q;
        q_des[2] += 0.01;
        let mut state = KinematicState { flags: kinematic_flags::STALE, ..Default::default() };
        psm.fill_state(&q, &q_des, &effort, &mut state);

        let tip = psm.forward(&q6);
        let r = tip.rotation.to_rotation_matrix();
        assert_eq!(state.tip_pos_m, <[f64; 3]>::from(tip.translation.vector));
        assert!((state.tip_rotation[1] - r[(0, 1)]).abs() < 1e-15 && (state.tip_rotation[3] - r[(1, 0)]).abs() < 1e-15);
        let f_base = Vector3::from(state.f_psm_n);
        assert!((f_base - r * f_body).norm() < 1e-6, "{f_base:?}");
        let des = Vector3::from(state.desired_pos_m);
        assert!(((des - tip.translation.vector).norm() - 0.01).abs() < 1e-9);
        use kinematic_flags::*;
        assert!(state.has(MEASURED_VALID | SETPOINT_VALID | EFFORT_VALID | STALE));
        assert!(!state.has(WRENCH_DAMPED));

        // A missing setpoint clears only its own bit and zeroes its outputs.
        psm.fill_state(&q, &[f64::NAN; 7], &effort, &mut state);
        assert!(state.has(MEASURED_VALID | EFFORT_VALID) && !state.has(SETPOINT_VALID));
        assert_eq!(state.desired_pos_m, [0.0; 3]);
        // Without measured joints there is no F_PSM either.
        psm.fill_state(&[f64::NAN; 7], &q_des, &effort, &mut state);
        assert!(!state.has(MEASURED_VALID) && !state.has(EFFORT_VALID) && state.has(SETPOINT_VALID));
        assert_eq!(state.f_psm_n, [0.0; 3]);
    }
}
