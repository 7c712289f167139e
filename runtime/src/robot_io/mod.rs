//! Robot input parsing: sawSocketStreamer JSON datagrams, upsampling a slow stream to 1 kHz, and
//! recordings.
pub mod crtk_udp;
pub mod replay;
pub mod upsample;

/// How far past the configured arm's joint limits (rad; insertion in m) a joint position may
/// read and still be a robot state. Generous: the check is for what no arm can do (a corrupt
/// or foreign stream: 1e300 rad, 5 m of insertion), not a limit monitor, and a measured joint
/// can overshoot a soft limit.
pub const JOINT_LIMIT_MARGIN: [f64; 6] = [0.5, 0.5, 0.05, 0.5, 0.5, 0.5];

/// Largest joint effort (N·m, insertion N) or Cartesian force (N) taken as measured: far above
/// what a PSM's motors produce (well under 10), far below the values that saturate the force
/// path on every tick.
pub const MAX_PLAUSIBLE_EFFORT: f64 = 100.0;

/// Largest tip position component (m) taken as measured: a PSM's workspace lies well within
/// half a metre of its base.
pub const MAX_PLAUSIBLE_POS_M: f64 = 1.0;

/// A number for a message: plain when it is of ordinary size, else in exponent form (a
/// corrupt 1e300 is not printed with 300 digits).
pub(crate) fn short(v: f64) -> String {
    if v == 0.0 || (1e-4..1e7).contains(&v.abs()) { format!("{v}") } else { format!("{v:e}") }
}

/// The plausible position range of each chain joint: the arm's `limits` (`Psm::joint_limits`)
/// widened by [`JOINT_LIMIT_MARGIN`].
pub fn plausible_joint_range(limits: &[(f64, f64); 6]) -> [(f64, f64); 6] {
    std::array::from_fn(|j| (limits[j].0 - JOINT_LIMIT_MARGIN[j], limits[j].1 + JOINT_LIMIT_MARGIN[j]))
}

/// The first of `values` outside its range (`range(index)`): its index, the value and the range.
pub fn first_implausible(values: &[f64], range: impl Fn(usize) -> (f64, f64)) -> Option<(usize, f64, (f64, f64))> {
    values.iter().enumerate().find_map(|(i, &v)| {
        let (lo, hi) = range(i);
        (!(lo..=hi).contains(&v)).then_some((i, v, (lo, hi)))
    })
}

#[cfg(test)]
mod fuzz;
