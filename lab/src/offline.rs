//! Offline evaluation of one recorded demonstration, for `haptics eval` (paper Tables 3–4).
//!
//! Two paths over the same samples:
//! - [`evaluate_offline`]: the paper's protocol, non-causal: per-demonstration least-squares
//!   fits over the whole demonstration; contact is the latest frame's probability above a
//!   threshold (no hysteresis), onset at the first sample in contact; output `k·s` in contact,
//!   0 otherwise. FullVision's scale is fitted to the sensor force (benchmarking).
//! - [`replay_online`]: the live, causal path: every sample through [`Estimator`] with the
//!   frames delivered `vision_latency_ns` after capture.
//!
//! Both return one force series per method, aligned with `sample_ns`.

use haptics_runtime::contract::{GroundTruth, KinematicState, VisionEstimate, kinematic_flags, vision_flags};
use haptics_runtime::estimation::EstimationError;
use haptics_runtime::estimation::contact::sensor_in_contact;
use haptics_runtime::estimation::methods::{Estimator, EstimatorParams, Method, TickOutput};
use haptics_runtime::estimation::stiffness::{DirectionalFit, LineFit, apply_stiffness, fit_directional, fit_line};
use thiserror::Error;

/// One processed video frame of a recording.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameRecord {
    /// When the frame was captured.
    pub capture_ns: u64,
    /// The contact classifier's probability; `None` when the pipeline could not judge the frame
    /// (an invalid estimate): the paper protocol scores it as no contact (as Table 1 does), the
    /// online replay delivers it without `CONTACT_VALID`, as vision-inference publishes it.
    pub contact_probability: Option<f64>,
    /// The position estimator's normalised position p̂, if it produced one.
    pub normalised_position: Option<[f64; 3]>,
    /// This frame's measured capture → estimate latency; `None`: the replay's default.
    pub latency_ns: Option<u64>,
}

/// One demonstration's per-sample arrays (all the same length) and its frames.
#[derive(Debug, Clone, Copy)]
pub struct DemoRecording<'a> {
    /// Sample times, strictly increasing (1 kHz).
    pub sample_ns: &'a [u64],
    /// Measured tip position p.
    pub tip_pos_m: &'a [[f64; 3]],
    /// Setpoint position p_des.
    pub desired_pos_m: &'a [[f64; 3]],
    /// The robot's force estimate F_PSM.
    pub f_psm_n: &'a [[f64; 3]],
    /// Ground-truth sensor force.
    pub sensor_force_n: &'a [[f64; 3]],
    /// Frames in increasing capture time.
    pub frames: &'a [FrameRecord],
}

/// The owned arrays behind a [`DemoRecording`], for code that records a demonstration sample by
/// sample (the evaluation driver, tests).
#[derive(Debug, Clone, Default)]
pub struct DemoSeries {
    /// Sample times, strictly increasing (1 kHz).
    pub sample_ns: Vec<u64>,
    /// Measured tip position p.
    pub tip_pos_m: Vec<[f64; 3]>,
    /// Setpoint position p_des.
    pub desired_pos_m: Vec<[f64; 3]>,
    /// The robot's force estimate F_PSM.
    pub f_psm_n: Vec<[f64; 3]>,
    /// Ground-truth sensor force.
    pub sensor_force_n: Vec<[f64; 3]>,
    /// Frames in increasing capture time.
    pub frames: Vec<FrameRecord>,
}

impl DemoSeries {
    /// Empty series with room for `samples` samples.
    pub fn with_capacity(samples: usize) -> Self {
        Self {
            sample_ns: Vec::with_capacity(samples),
            tip_pos_m: Vec::with_capacity(samples),
            desired_pos_m: Vec::with_capacity(samples),
            f_psm_n: Vec::with_capacity(samples),
            sensor_force_n: Vec::with_capacity(samples),
            frames: Vec::new(),
        }
    }

    /// The borrowed view the evaluation functions take.
    pub fn recording(&self) -> DemoRecording<'_> {
        DemoRecording {
            sample_ns: &self.sample_ns,
            tip_pos_m: &self.tip_pos_m,
            desired_pos_m: &self.desired_pos_m,
            f_psm_n: &self.f_psm_n,
            sensor_force_n: &self.sensor_force_n,
            frames: &self.frames,
        }
    }
}

/// Why a recording could not be evaluated.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum OfflineError {
    /// No samples.
    #[error("the demonstration has no samples")]
    Empty,
    /// An array's length differs from `sample_ns`.
    #[error("`{field}` has {got} entries, `sample_ns` has {expected}")]
    LengthMismatch { field: &'static str, expected: usize, got: usize },
    /// Times not strictly increasing.
    #[error("`{field}` is not strictly increasing at index {index}")]
    NotIncreasing { field: &'static str, index: usize },
    /// NaN or infinity in an input.
    #[error("`{field}` holds a non-finite value at index {index}")]
    NonFinite { field: &'static str, index: usize },
    /// The estimator parameters are invalid.
    #[error(transparent)]
    Params(#[from] EstimationError),
}

impl DemoRecording<'_> {
    /// Checks lengths, time order and finiteness; returns the sample count.
    pub fn check(&self) -> Result<usize, OfflineError> {
        let n = self.sample_ns.len();
        if n == 0 {
            return Err(OfflineError::Empty);
        }
        let arrays: [(&'static str, &[[f64; 3]]); 4] = [
            ("tip_pos_m", self.tip_pos_m),
            ("desired_pos_m", self.desired_pos_m),
            ("f_psm_n", self.f_psm_n),
            ("sensor_force_n", self.sensor_force_n),
        ];
        for (field, a) in arrays {
            if a.len() != n {
                return Err(OfflineError::LengthMismatch { field, expected: n, got: a.len() });
            }
            if let Some(index) = a.iter().position(|v| !v.iter().all(|x| x.is_finite())) {
                return Err(OfflineError::NonFinite { field, index });
            }
        }
        if let Some(i) = self.sample_ns.windows(2).position(|w| w[1] <= w[0]) {
            return Err(OfflineError::NotIncreasing { field: "sample_ns", index: i + 1 });
        }
        if let Some(i) = self.frames.windows(2).position(|w| w[1].capture_ns <= w[0].capture_ns) {
            return Err(OfflineError::NotIncreasing { field: "frames.capture_ns", index: i + 1 });
        }
        let bad_frame = |f: &FrameRecord| {
            f.contact_probability.is_some_and(|p| !p.is_finite())
                || f.normalised_position.is_some_and(|p| !p.iter().all(|x| x.is_finite()))
        };
        if let Some(index) = self.frames.iter().position(bad_frame) {
            return Err(OfflineError::NonFinite { field: "frames", index });
        }
        Ok(n)
    }
}

/// One force series per method, each aligned with `sample_ns`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MethodSeries {
    /// Indexed by [`Method::index`].
    pub force_n: [Vec<[f64; 3]>; Method::COUNT],
}

impl MethodSeries {
    /// One method's series.
    pub fn get(&self, m: Method) -> &[[f64; 3]] {
        &self.force_n[m.index()]
    }
}

/// The per-demonstration fits of the paper protocol (Table 3 uses the `k`s).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OfflineFits {
    /// C_FS-K_FS: sensor contact, sensor force.
    pub k_fs_sensor_contact: DirectionalFit,
    /// C_V-K_FS: vision contact, sensor force.
    pub k_fs_vision_contact: DirectionalFit,
    /// C_V-K_PSM: vision contact, F_PSM.
    pub k_psm: DirectionalFit,
    /// PosDiff `d, e` per axis, against F_PSM over all samples.
    pub pos_diff: [Option<LineFit>; 3],
    /// FullVision scale per direction, against the sensor force over vision contact.
    pub full_vision: DirectionalFit,
}

/// Result of [`evaluate_offline`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct OfflineResult {
    /// Forces per method.
    pub forces: MethodSeries,
    /// The fits that produced them.
    pub fits: OfflineFits,
    /// Vision contact per sample (latest frame's probability above the threshold).
    pub vision_contact: Vec<bool>,
    /// Sensor contact per sample (‖F‖ > 0.2 N).
    pub sensor_contact: Vec<bool>,
}

/// `p_t − p_τ` with `τ` the first sample of the current contact run; zero out of contact.
pub fn displacement_since_onset(pos: &[[f64; 3]], in_contact: &[bool]) -> Vec<[f64; 3]> {
    let mut onset: Option<[f64; 3]> = None;
    pos.iter()
        .zip(in_contact)
        .map(|(p, &c)| {
            if !c {
                onset = None;
                return [0.0; 3];
            }
            let t = *onset.get_or_insert(*p);
            [p[0] - t[0], p[1] - t[1], p[2] - t[2]]
        })
        .collect()
}

/// The paper's Eq. 2: `k·s` in contact, 0 otherwise.
fn contact_conditional(fit: &DirectionalFit, s: &[[f64; 3]], in_contact: &[bool]) -> Vec<[f64; 3]> {
    let k = fit.k_or_zero();
    s.iter().zip(in_contact).map(|(s, &c)| if c { apply_stiffness(&k, s) } else { [0.0; 3] }).collect()
}

/// Index of the newest frame captured at or before `t_ns`, advancing `cursor` (times increase).
fn latest_frame(frames: &[FrameRecord], cursor: &mut usize, t_ns: u64) -> Option<usize> {
    while *cursor < frames.len() && frames[*cursor].capture_ns <= t_ns {
        *cursor += 1;
    }
    cursor.checked_sub(1)
}

/// The paper's protocol on one demonstration; `contact_threshold` is the vision probability
/// threshold (the paper's classifier threshold, 0.5).
pub fn evaluate_offline(demo: &DemoRecording<'_>, contact_threshold: f64) -> Result<OfflineResult, OfflineError> {
    let n = demo.check()?;
    let sensor_contact: Vec<bool> = demo.sensor_force_n.iter().map(sensor_in_contact).collect();
    let (mut cursor, mut pos_cursor) = (0, 0);
    let mut vision_contact = Vec::with_capacity(n);
    let mut phat = Vec::with_capacity(n);
    let position_frames: Vec<FrameRecord> =
        demo.frames.iter().copied().filter(|f| f.normalised_position.is_some()).collect();
    for &t in demo.sample_ns {
        let c = latest_frame(demo.frames, &mut cursor, t)
            .is_some_and(|i| demo.frames[i].contact_probability.is_some_and(|p| p > contact_threshold));
        vision_contact.push(c);
        phat.push(
            latest_frame(&position_frames, &mut pos_cursor, t).and_then(|i| position_frames[i].normalised_position),
        );
    }
    // FullVision has contact only where a position exists.
    let fv_contact: Vec<bool> = vision_contact.iter().zip(&phat).map(|(&c, p)| c && p.is_some()).collect();
    let phat: Vec<[f64; 3]> = phat.into_iter().map(|p| p.unwrap_or_default()).collect();

    let s_v = displacement_since_onset(demo.tip_pos_m, &vision_contact);
    let s_fs = displacement_since_onset(demo.tip_pos_m, &sensor_contact);
    let s_hat = displacement_since_onset(&phat, &fv_contact);
    let fits = OfflineFits {
        k_fs_sensor_contact: fit_directional(&s_fs, demo.sensor_force_n, &sensor_contact),
        k_fs_vision_contact: fit_directional(&s_v, demo.sensor_force_n, &vision_contact),
        k_psm: fit_directional(&s_v, demo.f_psm_n, &vision_contact),
        pos_diff: std::array::from_fn(|a| {
            let xs: Vec<f64> = (0..n).map(|i| demo.desired_pos_m[i][a] - demo.tip_pos_m[i][a]).collect();
            let ys: Vec<f64> = demo.f_psm_n.iter().map(|f| f[a]).collect();
            fit_line(&xs, &ys)
        }),
        full_vision: fit_directional(&s_hat, demo.sensor_force_n, &fv_contact),
    };
    let pos_diff: Vec<[f64; 3]> = (0..n)
        .map(|i| {
            std::array::from_fn(|a| {
                fits.pos_diff[a].map_or(0.0, |f| f.k * (demo.desired_pos_m[i][a] - demo.tip_pos_m[i][a]) + f.c)
            })
        })
        .collect();
    let forces = MethodSeries {
        force_n: [
            demo.f_psm_n.to_vec(),
            contact_conditional(&fits.k_fs_sensor_contact, &s_fs, &sensor_contact),
            contact_conditional(&fits.k_fs_vision_contact, &s_v, &vision_contact),
            contact_conditional(&fits.k_psm, &s_v, &vision_contact),
            pos_diff,
            contact_conditional(&fits.full_vision, &s_hat, &fv_contact),
        ],
    };
    Ok(OfflineResult { forces, fits, vision_contact, sensor_contact })
}

/// Result of [`replay_online`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct OnlineResult {
    /// Forces per method, one per sample.
    pub forces: MethodSeries,
    /// Every tick's full output (contact codes, stiffness in use, faults, provenance).
    pub ticks: Vec<TickOutput>,
}

impl OnlineResult {
    /// The last tick's stiffness per method (Table 3, live column).
    pub fn final_stiffness(&self, m: Method) -> Option<[f64; 4]> {
        self.ticks.last().map(|t| t.stiffness_of(m))
    }
}

/// Replays the demonstration through the live [`Estimator`]: sample `i` is pushed (kinematics
/// and ground truth) and ticked at `sample_ns[i]`; a frame is pushed at the first sample at or
/// after `capture_ns` plus its own measured latency (else `vision_latency_ns`), in capture order
/// (one vision process: a frame is never delivered before the one captured before it).
pub fn replay_online(
    demo: &DemoRecording<'_>,
    params: &EstimatorParams,
    vision_latency_ns: u64,
) -> Result<OnlineResult, OfflineError> {
    let n = demo.check()?;
    let mut est = Estimator::new(params)?;
    let mut result = OnlineResult { ticks: Vec::with_capacity(n), ..Default::default() };
    for series in &mut result.forces.force_n {
        series.reserve(n);
    }
    let mut next_frame = 0;
    for i in 0..n {
        let t = demo.sample_ns[i];
        est.push_kinematics(&KinematicState {
            seq: i as u64,
            sample_ns: t,
            published_ns: t,
            tip_pos_m: demo.tip_pos_m[i],
            desired_pos_m: demo.desired_pos_m[i],
            f_psm_n: demo.f_psm_n[i],
            flags: kinematic_flags::MEASURED_VALID | kinematic_flags::SETPOINT_VALID | kinematic_flags::EFFORT_VALID,
            ..Default::default()
        });
        est.push_ground_truth(&GroundTruth {
            seq: i as u64,
            sample_ns: t,
            published_ns: t,
            sensor_force_n: demo.sensor_force_n[i],
            in_contact: sensor_in_contact(&demo.sensor_force_n[i]) as u32,
            ..Default::default()
        });
        while let Some(f) = demo
            .frames
            .get(next_frame)
            .filter(|f| f.capture_ns.saturating_add(f.latency_ns.unwrap_or(vision_latency_ns)) <= t)
        {
            let mut v = VisionEstimate {
                frame_seq: next_frame as u64,
                frame_capture_ns: f.capture_ns,
                received_ns: t,
                published_ns: t,
                contact_probability: f.contact_probability.unwrap_or(0.0) as f32,
                flags: if f.contact_probability.is_some() { vision_flags::CONTACT_VALID } else { 0 },
                ..Default::default()
            };
            if let Some(p) = f.normalised_position {
                v.normalised_position = p.map(|x| x as f32);
                v.flags |= vision_flags::POSITION_VALID;
            }
            est.push_vision(&v);
            next_frame += 1;
        }
        let out = est.tick(t);
        for (series, f) in result.forces.force_n.iter_mut().zip(out.method_force_n) {
            series.push(f);
        }
        result.ticks.push(*out);
    }
    Ok(result)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::offline_tests::{K_TRUE, MS, sim_demo};

    #[test]
    fn paper_protocol_recovers_stiffness_and_tracks_force() {
        let demo = sim_demo(5, 0.0);
        let r = evaluate_offline(&demo.recording(), 0.5).unwrap();
        // Sensor contact and sensor force: exact k in X, Y, Z−. Z+ is off by the sign-boundary
        // samples: the sensor onset (‖F‖ > 0.2 N) comes after the true onset, so a few samples with
        // s_z > 0 are still in true compression.
        let k = r.fits.k_fs_sensor_contact.k_or_zero();
        for d in [0, 1, 3] {
            assert!((k[d] - K_TRUE[d]).abs() < 1e-6 * K_TRUE[d], "dir {d}: {}", k[d]);
        }
        assert!((k[2] - K_TRUE[2]).abs() < 0.1 * K_TRUE[2], "z+ {}", k[2]);
        // Vision contact holds one frame past the release (sample-and-hold of 30 Hz): X and Z−,
        // loaded while contact is unambiguous, stay within 1 %.
        let kv = r.fits.k_fs_vision_contact.k_or_zero();
        assert!((kv[0] - K_TRUE[0]).abs() < 0.01 * K_TRUE[0] && (kv[3] - K_TRUE[3]).abs() < 0.01 * K_TRUE[3], "{kv:?}");
        let cfs = r.forces.get(Method::CfsKfs);
        let err = cfs.iter().zip(demo.sensor_force_n.iter()).map(|(a, b)| (a[2] - b[2]).abs()).fold(0.0, f64::max);
        // Only the onset sample (force exactly 0 there, just above the threshold after) differs.
        assert!(err < 0.25, "max error {err}");
        // F_PSM = 0.9 F + 0.1: K_PSM = 0.9 k, the offset absorbed by c.
        let kp = r.fits.k_psm.k_or_zero();
        assert!((kp[3] - 0.9 * K_TRUE[3]).abs() < 0.01 * K_TRUE[3], "{kp:?}");
        // PosDiff: p_des − p = F_PSM / 400 → d = 400, e = 0.
        let pd = r.fits.pos_diff[2].unwrap();
        assert!((pd.k - 400.0).abs() < 1e-6 && pd.c.abs() < 1e-9, "{pd:?}");
        assert_eq!(r.forces.get(Method::FPsm), demo.f_psm_n.as_slice());
    }

    #[test]
    fn online_replay_tracks_offline_within_tolerance() {
        let demo = sim_demo(6, 0.02);
        let rec = demo.recording();
        let on = replay_online(&rec, &EstimatorParams::default(), 60 * MS).unwrap();
        assert_eq!(on.forces.get(Method::CvKfs).len(), demo.sample_ns.len());
        let rmse = |est: &[[f64; 3]]| {
            (est.iter().zip(&demo.sensor_force_n).map(|(a, b)| (a[2] - b[2]).powi(2)).sum::<f64>() / est.len() as f64)
                .sqrt()
        };
        // Causal, 60 ms late contact: worse than the paper protocol but tracking (peak ~3.3 N).
        let e = rmse(on.forces.get(Method::CvKfs));
        assert!(e < 0.4, "online C_V-K_FS z RMSE {e}");
        assert!(on.final_stiffness(Method::CfsKfs).is_some());
    }

    #[test]
    fn rejects_malformed_recordings() {
        let demo = sim_demo(7, 0.0);
        let mut rec = demo.recording();
        rec.f_psm_n = &demo.f_psm_n[1..];
        assert_eq!(
            evaluate_offline(&rec, 0.5).unwrap_err(),
            OfflineError::LengthMismatch { field: "f_psm_n", expected: 3000, got: 2999 }
        );
        let times = vec![5u64, 5];
        let two = [[0.0; 3]; 2];
        let rec = DemoRecording {
            sample_ns: &times,
            tip_pos_m: &two,
            desired_pos_m: &two,
            f_psm_n: &two,
            sensor_force_n: &two,
            frames: &[],
        };
        assert_eq!(
            evaluate_offline(&rec, 0.5).unwrap_err(),
            OfflineError::NotIncreasing { field: "sample_ns", index: 1 }
        );
    }
}
