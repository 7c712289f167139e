//! Force → actuator intensity, per display output.
//!
//! A display does not want newtons: a vibrotactile tactor has a threshold of perception, a
//! compressed range and a limited number of distinguishable steps. Each output's mapping turns a
//! force vector into up to [`MAX_CHANNELS`] channel intensities in [0, 1] in four steps:
//!
//! 1. **layout** — which scalar force each channel sees: the norm ‖F‖ (one channel), the axis
//!    magnitudes |Fx|, |Fy|, |Fz| (three channels), or the positive part of the projection of F
//!    onto N tactor directions `max(0, F·d_k)` (a ring of tactors around a wrist, or given
//!    explicitly);
//! 2. **deadband and saturation** — `u = clamp((f − deadband_n) / (saturation_n − deadband_n), 0, 1)`;
//! 3. **curve** — `linear` (u), `power` (u^exponent, Stevens' power law) or `log`
//!    (ln(1 + k·u) / ln(1 + k), k = `log_steepness`);
//! 4. **levels** — a nonzero result is lifted into `[min_level, max_level]` (so the weakest
//!    contact is still perceptible), zero stays exactly zero.
//!
//! For vibrotactile channels the level then modulates a carrier: its amplitude, its frequency in
//! `[f_min_hz, f_max_hz]`, or both. A non-finite force maps to zero on every channel: a display
//! must never act on a garbage value.
//!
//! [`Mapping::map`] is allocation-free: outputs live in a fixed array plus a count.

use super::MAX_CHANNELS;
use crate::validate::{Problem, Problems, key};
use serde::{Deserialize, Serialize};

/// The gain curve from normalised force `u ∈ [0, 1]` to level.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Curve {
    #[default]
    Linear,
    /// `u^exponent` (Stevens' power law; exponents below 1 expand small forces).
    Power,
    /// `ln(1 + k·u) / ln(1 + k)` with `k = log_steepness`.
    Log,
}

/// Which scalar force each channel sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// One channel: ‖F‖.
    #[default]
    Norm,
    /// Three channels: |Fx|, |Fy|, |Fz|.
    Axes,
    /// One channel per tactor direction d_k: `max(0, F·d_k)`.
    Tactors,
}

/// How a vibrotactile channel's level drives its carrier.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Modulation {
    /// Not vibrotactile (pressure, skin stretch, a console gauge): the level is the output;
    /// frequency is reported as 0.
    #[default]
    None,
    /// Amplitude = level at a fixed `carrier_hz`.
    Amplitude,
    /// Frequency = `f_min_hz + level·(f_max_hz − f_min_hz)` at a fixed `frequency_amplitude`
    /// (amplitude 0 when the level is 0).
    Frequency,
    /// Amplitude = level and frequency as for `frequency`.
    Both,
}

/// The plane of an evenly spaced tactor ring (`tactor_count`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Plane {
    /// Tactor 0 along +x, then towards +y.
    #[default]
    Xy,
    /// Tactor 0 along +y, then towards +z.
    Yz,
    /// Tactor 0 along +z, then towards +x.
    Zx,
}

/// One output's mapping parameters (the `mapping` table of an output in the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MappingParams {
    /// A channel force at or below this is zero.
    pub deadband_n: f64,
    /// The channel force at which the level reaches `max_level`.
    pub saturation_n: f64,
    pub curve: Curve,
    /// Exponent of `curve = "power"`.
    pub exponent: f64,
    /// `k` of `curve = "log"`.
    pub log_steepness: f64,
    /// The smallest nonzero level (perception threshold of the actuator), in [0, 1).
    pub min_level: f64,
    /// The level at saturation, in (min_level, 1].
    pub max_level: f64,
    pub layout: Layout,
    /// `layout = "tactors"`: N tactors evenly spaced in `tactor_plane` (give this or
    /// `tactor_directions`).
    pub tactor_count: Option<u32>,
    pub tactor_plane: Plane,
    /// Rotation of tactor 0 from the plane's first axis, degrees.
    pub tactor_phase_deg: f64,
    /// `layout = "tactors"`: explicit tactor directions along base axes (normalised on load).
    #[serde(deserialize_with = "crate::validate::exact_list")]
    pub tactor_directions: Option<Vec<[f64; 3]>>,
    pub modulation: Modulation,
    /// Carrier frequency of `modulation = "amplitude"`.
    pub carrier_hz: f64,
    pub f_min_hz: f64,
    pub f_max_hz: f64,
    /// Amplitude of `modulation = "frequency"` while the level is nonzero.
    pub frequency_amplitude: f64,
}

impl Default for MappingParams {
    fn default() -> Self {
        Self {
            deadband_n: 0.05,
            saturation_n: 4.0,
            curve: Curve::Linear,
            // Stevens' exponent for vibration amplitude at 250 Hz on the fingertip is ≈ 0.6.
            exponent: 0.6,
            log_steepness: 9.0,
            min_level: 0.0,
            max_level: 1.0,
            layout: Layout::Norm,
            tactor_count: None,
            tactor_plane: Plane::Xy,
            tactor_phase_deg: 0.0,
            tactor_directions: None,
            modulation: Modulation::None,
            // The Pacinian corpuscles are most sensitive around 250 Hz.
            carrier_hz: 250.0,
            f_min_hz: 80.0,
            f_max_hz: 250.0,
            frequency_amplitude: 1.0,
        }
    }
}

impl MappingParams {
    /// Every problem, each naming its key under `parent` (e.g. `output[0].mapping`).
    pub fn validate(&self, parent: &str) -> Vec<Problem> {
        let mut p = Problems::new();
        let k = |child: &str| key(parent, child);

        p.non_negative(&k("deadband_n"), self.deadband_n);
        if !(self.saturation_n.is_finite() && self.saturation_n > self.deadband_n) {
            p.push(
                k("saturation_n"),
                format!(
                    "must be a finite number greater than deadband_n ({}), got {}",
                    self.deadband_n, self.saturation_n
                ),
            );
        }
        p.positive(&k("exponent"), self.exponent);
        p.positive(&k("log_steepness"), self.log_steepness);
        if !(self.min_level.is_finite() && (0.0..1.0).contains(&self.min_level)) {
            p.push(k("min_level"), format!("must be a finite number in [0, 1), got {}", self.min_level));
        }
        if !(self.max_level.is_finite() && self.max_level > self.min_level && self.max_level <= 1.0) {
            p.push(
                k("max_level"),
                format!("must be a finite number in (min_level = {}, 1], got {}", self.min_level, self.max_level),
            );
        }
        if !self.tactor_phase_deg.is_finite() {
            p.push(k("tactor_phase_deg"), format!("must be a finite number, got {}", self.tactor_phase_deg));
        }
        self.validate_layout(&mut p, parent);
        self.validate_modulation(&mut p, parent);
        p.0
    }

    fn validate_layout(&self, p: &mut Problems, parent: &str) {
        let k = |child: &str| key(parent, child);
        let max = MAX_CHANNELS as u64;
        match (self.layout, self.tactor_count, &self.tactor_directions) {
            (Layout::Tactors, None, None) => {
                p.push(k("layout"), "`tactors` needs `tactor_count` or `tactor_directions`");
            }
            (Layout::Tactors, Some(_), Some(_)) => {
                p.push(k("tactor_directions"), "give `tactor_count` or `tactor_directions`, not both");
            }
            (Layout::Tactors, Some(n), None) => p.count(&k("tactor_count"), u64::from(n), 1, max),
            (Layout::Tactors, None, Some(dirs)) => {
                p.count(&k("tactor_directions"), dirs.len() as u64, 1, max);
                for (i, d) in dirs.iter().enumerate() {
                    let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                    if !(norm.is_finite() && norm > 1e-9) {
                        p.push(
                            format!("{}[{i}]", k("tactor_directions")),
                            format!("must be a finite nonzero vector, got {d:?}"),
                        );
                    }
                }
            }
            (_, count, dirs) => {
                // Silently ignoring them would hide a typo in `layout`.
                if count.is_some() {
                    p.push(k("tactor_count"), "is only used with layout = \"tactors\"");
                }
                if dirs.is_some() {
                    p.push(k("tactor_directions"), "is only used with layout = \"tactors\"");
                }
            }
        }
    }

    fn validate_modulation(&self, p: &mut Problems, parent: &str) {
        let k = |child: &str| key(parent, child);
        p.positive(&k("f_min_hz"), self.f_min_hz);
        let needs_span = matches!(self.modulation, Modulation::Frequency | Modulation::Both);
        let ordered = if needs_span { self.f_max_hz > self.f_min_hz } else { self.f_max_hz >= self.f_min_hz };
        if !(self.f_max_hz.is_finite() && ordered) {
            let rel = if needs_span { "greater than" } else { "at least" };
            p.push(
                k("f_max_hz"),
                format!("must be a finite number {rel} f_min_hz ({}), got {}", self.f_min_hz, self.f_max_hz),
            );
        }
        if !(self.carrier_hz.is_finite() && self.f_min_hz <= self.carrier_hz && self.carrier_hz <= self.f_max_hz) {
            p.push(
                k("carrier_hz"),
                format!(
                    "must be a finite number in [f_min_hz, f_max_hz] = [{}, {}], got {}",
                    self.f_min_hz, self.f_max_hz, self.carrier_hz
                ),
            );
        }
        if !(self.frequency_amplitude.is_finite() && self.frequency_amplitude > 0.0 && self.frequency_amplitude <= 1.0)
        {
            p.push(
                k("frequency_amplitude"),
                format!("must be a finite number in (0, 1], got {}", self.frequency_amplitude),
            );
        }
    }
}

/// One output's channels for one force: amplitude in [0, 1] and carrier frequency per channel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChannelOutputs {
    /// Channels in use (`<= MAX_CHANNELS`); entries past it are zero.
    pub count: usize,
    pub amplitude: [f32; MAX_CHANNELS],
    /// Carrier frequency per channel; 0 when the output is not vibrotactile.
    pub frequency_hz: [f32; MAX_CHANNELS],
    /// The channels carry a frequency (modulation other than `none`).
    pub frequency_valid: bool,
    /// At least one channel's force reached `saturation_n`.
    pub saturated: bool,
}

impl ChannelOutputs {
    /// `count` channels, all zero amplitude (and frequency).
    pub fn zero(count: usize) -> Self {
        Self {
            count: count.min(MAX_CHANNELS),
            amplitude: [0.0; MAX_CHANNELS],
            frequency_hz: [0.0; MAX_CHANNELS],
            frequency_valid: false,
            saturated: false,
        }
    }

    pub fn amplitudes(&self) -> &[f32] {
        &self.amplitude[..self.count.min(MAX_CHANNELS)]
    }

    pub fn frequencies_hz(&self) -> &[f32] {
        &self.frequency_hz[..self.count.min(MAX_CHANNELS)]
    }
}

/// A validated mapping, ready to run every tick (no allocation, no failure).
#[derive(Debug, Clone, PartialEq)]
pub struct Mapping {
    deadband_n: f64,
    saturation_n: f64,
    curve: Curve,
    exponent: f64,
    log_steepness: f64,
    log_norm: f64,
    min_level: f64,
    max_level: f64,
    layout: Layout,
    count: usize,
    directions: [[f64; 3]; MAX_CHANNELS],
    modulation: Modulation,
    carrier_hz: f64,
    f_min_hz: f64,
    f_max_hz: f64,
    frequency_amplitude: f64,
}

impl Mapping {
    /// Validates `params` (problems named under `parent`) and precomputes tactor directions.
    pub fn new(params: &MappingParams, parent: &str) -> Result<Self, Vec<Problem>> {
        let problems = params.validate(parent);
        if !problems.is_empty() {
            return Err(problems);
        }
        let mut directions = [[0.0; 3]; MAX_CHANNELS];
        let count = match params.layout {
            Layout::Norm => 1,
            Layout::Axes => 3,
            Layout::Tactors => match (&params.tactor_directions, params.tactor_count) {
                (Some(dirs), _) => {
                    for (slot, d) in directions.iter_mut().zip(dirs) {
                        let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                        *slot = [d[0] / norm, d[1] / norm, d[2] / norm];
                    }
                    dirs.len().min(MAX_CHANNELS)
                }
                (None, n) => {
                    let n = (n.unwrap_or(1) as usize).clamp(1, MAX_CHANNELS);
                    for (i, slot) in directions.iter_mut().take(n).enumerate() {
                        let angle = params.tactor_phase_deg.to_radians() + std::f64::consts::TAU * i as f64 / n as f64;
                        let (s, c) = angle.sin_cos();
                        // cos(π/2) is 6e-17, not 0: snap so a tactor at 90° to the force is exactly
                        // silent instead of buzzing at 1e-17.
                        let snap = |v: f64| if v.abs() < 1e-12 { 0.0 } else { v };
                        let (c, s) = (snap(c), snap(s));
                        *slot = match params.tactor_plane {
                            Plane::Xy => [c, s, 0.0],
                            Plane::Yz => [0.0, c, s],
                            Plane::Zx => [s, 0.0, c],
                        };
                    }
                    n
                }
            },
        };
        Ok(Self {
            deadband_n: params.deadband_n,
            saturation_n: params.saturation_n,
            curve: params.curve,
            exponent: params.exponent,
            log_steepness: params.log_steepness,
            log_norm: params.log_steepness.ln_1p(),
            min_level: params.min_level,
            max_level: params.max_level,
            layout: params.layout,
            count,
            directions,
            modulation: params.modulation,
            carrier_hz: params.carrier_hz,
            f_min_hz: params.f_min_hz,
            f_max_hz: params.f_max_hz,
            frequency_amplitude: params.frequency_amplitude,
        })
    }

    /// Channels this mapping drives.
    pub fn channel_count(&self) -> usize {
        self.count
    }

    /// The unit direction of each tactor channel (`layout = "tactors"`), else empty.
    pub fn tactor_directions(&self) -> &[[f64; 3]] {
        if self.layout == Layout::Tactors { &self.directions[..self.count] } else { &[] }
    }

    /// The level in [0, 1] of one channel force (N); NaN and forces within the deadband give 0.
    pub fn level(&self, channel_force_n: f64) -> f64 {
        // Written so that NaN also takes the zero branch.
        if channel_force_n.is_nan() || channel_force_n <= self.deadband_n {
            return 0.0;
        }
        let u = ((channel_force_n - self.deadband_n) / (self.saturation_n - self.deadband_n)).min(1.0);
        let g = match self.curve {
            Curve::Linear => u,
            Curve::Power => u.powf(self.exponent),
            Curve::Log => (self.log_steepness * u).ln_1p() / self.log_norm,
        }
        .clamp(0.0, 1.0);
        // `g` can underflow to 0 just above the deadband; that stays 0 (still monotone).
        if g > 0.0 { self.min_level + (self.max_level - self.min_level) * g } else { 0.0 }
    }

    /// Every channel for force `force_n` along base axes. Any non-finite component zeroes all.
    pub fn map(&self, force_n: [f64; 3]) -> ChannelOutputs {
        let mut out = ChannelOutputs::zero(self.count);
        out.frequency_valid = self.modulation != Modulation::None;
        let finite = force_n.iter().all(|f| f.is_finite());
        for ch in 0..self.count {
            let channel_force_n = if !finite {
                0.0
            } else {
                match self.layout {
                    Layout::Norm => {
                        (force_n[0] * force_n[0] + force_n[1] * force_n[1] + force_n[2] * force_n[2]).sqrt()
                    }
                    Layout::Axes => force_n[ch].abs(),
                    Layout::Tactors => {
                        let d = self.directions[ch];
                        (force_n[0] * d[0] + force_n[1] * d[1] + force_n[2] * d[2]).max(0.0)
                    }
                }
            };
            // Overflowing finite forces give +inf here, which saturates (not NaN: inputs are finite).
            out.saturated |= channel_force_n >= self.saturation_n;
            let level = self.level(channel_force_n);
            let (amplitude, frequency_hz) = match self.modulation {
                Modulation::None => (level, 0.0),
                Modulation::Amplitude => (level, self.carrier_hz),
                Modulation::Frequency => {
                    let a = if level > 0.0 { self.frequency_amplitude } else { 0.0 };
                    (a, self.f_min_hz + level * (self.f_max_hz - self.f_min_hz))
                }
                Modulation::Both => (level, self.f_min_hz + level * (self.f_max_hz - self.f_min_hz)),
            };
            out.amplitude[ch] = amplitude as f32;
            out.frequency_hz[ch] = frequency_hz as f32;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn mapping(params: &MappingParams) -> Mapping {
        Mapping::new(params, "mapping").expect("valid params")
    }

    #[test]
    fn display_mapping_linear_deadband_saturation_and_min_level() {
        let m = mapping(&MappingParams { deadband_n: 0.5, saturation_n: 2.5, min_level: 0.2, ..Default::default() });
        assert_eq!(m.level(0.0), 0.0);
        assert_eq!(m.level(0.5), 0.0);
        assert!((m.level(1.5) - (0.2 + 0.8 * 0.5)).abs() < 1e-12);
        assert_eq!(m.level(2.5), 1.0);
        assert_eq!(m.level(100.0), 1.0);
        // Just above the deadband the output is at least the perceptible minimum.
        assert!(m.level(0.500001) >= 0.2);
    }

    #[test]
    fn display_mapping_power_and_log_curves() {
        let p = mapping(&MappingParams {
            deadband_n: 0.0,
            saturation_n: 1.0,
            curve: Curve::Power,
            exponent: 0.5,
            ..Default::default()
        });
        assert!((p.level(0.25) - 0.5).abs() < 1e-12);
        let l = mapping(&MappingParams {
            deadband_n: 0.0,
            saturation_n: 1.0,
            curve: Curve::Log,
            log_steepness: 9.0,
            ..Default::default()
        });
        // ln(1 + 9·(1/9)) / ln(10) = ln 2 / ln 10.
        assert!((l.level(1.0 / 9.0) - 2f64.ln() / 10f64.ln()).abs() < 1e-12);
        assert_eq!(l.level(1.0), 1.0);
    }

    #[test]
    fn display_mapping_layouts() {
        let axes =
            mapping(&MappingParams { deadband_n: 0.0, saturation_n: 10.0, layout: Layout::Axes, ..Default::default() });
        let out = axes.map([-1.0, 2.0, 0.0]);
        assert_eq!(out.count, 3);
        assert_eq!(out.amplitudes(), &[0.1, 0.2, 0.0]);

        let ring = mapping(&MappingParams {
            deadband_n: 0.0,
            saturation_n: 10.0,
            layout: Layout::Tactors,
            tactor_count: Some(4),
            ..Default::default()
        });
        // Tactors at +x, +y, −x, −y: a force along +x drives only tactor 0; along (+x,+y) 0 and 1.
        let out = ring.map([5.0, 0.0, 3.0]);
        assert_eq!(out.count, 4);
        assert!((out.amplitude[0] - 0.5).abs() < 1e-6);
        assert!(out.amplitudes()[1..].iter().all(|a| a.abs() < 1e-6));
        let out = ring.map([3.0, 3.0, 0.0]);
        assert!((out.amplitude[0] - 0.3).abs() < 1e-6 && (out.amplitude[1] - 0.3).abs() < 1e-6);
        assert_eq!(out.amplitude[2], 0.0);

        let explicit = mapping(&MappingParams {
            deadband_n: 0.0,
            saturation_n: 10.0,
            layout: Layout::Tactors,
            tactor_directions: Some(vec![[0.0, 0.0, 2.0], [0.0, 0.0, -1.0]]),
            ..Default::default()
        });
        assert_eq!(explicit.tactor_directions(), &[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]);
        let out = explicit.map([0.0, 0.0, -4.0]);
        assert_eq!(out.amplitudes(), &[0.0, 0.4]);
    }

    #[test]
    fn display_mapping_modulation() {
        let base = MappingParams {
            deadband_n: 0.0,
            saturation_n: 1.0,
            f_min_hz: 100.0,
            f_max_hz: 300.0,
            carrier_hz: 200.0,
            ..Default::default()
        };
        let am = mapping(&MappingParams { modulation: Modulation::Amplitude, ..base.clone() });
        let out = am.map([0.5, 0.0, 0.0]);
        assert!(out.frequency_valid);
        assert_eq!((out.amplitude[0], out.frequency_hz[0]), (0.5, 200.0));
        let fm =
            mapping(&MappingParams { modulation: Modulation::Frequency, frequency_amplitude: 0.8, ..base.clone() });
        let out = fm.map([0.5, 0.0, 0.0]);
        assert_eq!((out.amplitude[0], out.frequency_hz[0]), (0.8, 200.0));
        assert_eq!(fm.map([0.0; 3]).amplitude[0], 0.0);
        let both = mapping(&MappingParams { modulation: Modulation::Both, ..base.clone() });
        let out = both.map([1.0, 0.0, 0.0]);
        assert_eq!((out.amplitude[0], out.frequency_hz[0]), (1.0, 300.0));
        assert!(out.saturated);
        let none = mapping(&base);
        assert!(!none.map([0.5, 0.0, 0.0]).frequency_valid);
    }

    #[test]
    fn display_mapping_validate_names_every_key() {
        let bad = MappingParams {
            deadband_n: 1.0,
            saturation_n: 1.0,
            exponent: 0.0,
            log_steepness: f64::NAN,
            min_level: 1.0,
            max_level: 0.5,
            tactor_count: Some(4),
            modulation: Modulation::Both,
            f_min_hz: 200.0,
            f_max_hz: 100.0,
            carrier_hz: f64::INFINITY,
            frequency_amplitude: 0.0,
            tactor_phase_deg: f64::NAN,
            ..Default::default()
        };
        let problems = bad.validate("output[0].mapping");
        let keys: Vec<_> = problems.iter().map(|p| p.key.as_str()).collect();
        assert_eq!(
            keys,
            [
                "output[0].mapping.saturation_n",
                "output[0].mapping.exponent",
                "output[0].mapping.log_steepness",
                "output[0].mapping.min_level",
                "output[0].mapping.max_level",
                "output[0].mapping.tactor_phase_deg",
                "output[0].mapping.tactor_count",
                "output[0].mapping.f_max_hz",
                "output[0].mapping.carrier_hz",
                "output[0].mapping.frequency_amplitude",
            ]
        );
        assert!(Mapping::new(&bad, "m").is_err());

        let tactors = |count, dirs| MappingParams {
            layout: Layout::Tactors,
            tactor_count: count,
            tactor_directions: dirs,
            ..Default::default()
        };
        let keys = |p: MappingParams| p.validate("m").into_iter().map(|p| p.key).collect::<Vec<_>>();
        assert_eq!(keys(tactors(None, None)), ["m.layout"]);
        assert_eq!(keys(tactors(Some(17), None)), ["m.tactor_count"]);
        assert_eq!(keys(tactors(Some(2), Some(vec![[1.0, 0.0, 0.0]]))), ["m.tactor_directions"]);
        assert_eq!(keys(tactors(None, Some(vec![[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]))), ["m.tactor_directions[1]"]);
        assert_eq!(keys(tactors(None, Some(vec![]))), ["m.tactor_directions"]);
        assert!(MappingParams::default().validate("m").is_empty());
    }

    #[test]
    fn display_mapping_params_from_toml_reject_unknown_keys() {
        let params: MappingParams = toml::from_str(
            "deadband_n = 0.1\nsaturation_n = 3.0\ncurve = \"power\"\nexponent = 0.67\nlayout = \"tactors\"\n\
             tactor_count = 8\ntactor_plane = \"xy\"\nmodulation = \"amplitude\"\n",
        )
        .expect("parses");
        assert_eq!(params.curve, Curve::Power);
        assert_eq!(mapping(&params).channel_count(), 8);
        let err = toml::from_str::<MappingParams>("exponnent = 0.5\n").expect_err("unknown key");
        assert!(err.to_string().contains("exponnent"), "{err}");
    }

    fn valid_params() -> impl Strategy<Value = MappingParams> {
        (
            (0.0..2.0f64, 0.001..20.0f64, 0usize..3, 0.05..4.0f64, 0.1..50.0f64),
            (0.0..0.95f64, 0.0..1.0f64),
            (0usize..3, 1u32..=16, 0usize..3, -360.0..360.0f64),
            (0usize..4, 1.0..200.0f64, 1.0..400.0f64, 0.0..1.0f64, 0.05..1.0f64),
        )
            .prop_map(|(gain, levels, layout, modulation)| {
                let (deadband_n, span, curve, exponent, log_steepness) = gain;
                let (min_level, max_frac) = levels;
                let (layout, tactors, plane, phase) = layout;
                let (modulation, f_min_hz, f_span, carrier_frac, frequency_amplitude) = modulation;
                let layout = [Layout::Norm, Layout::Axes, Layout::Tactors][layout];
                MappingParams {
                    deadband_n,
                    saturation_n: deadband_n + span,
                    curve: [Curve::Linear, Curve::Power, Curve::Log][curve],
                    exponent,
                    log_steepness,
                    min_level,
                    max_level: min_level + (1.0 - min_level) * max_frac.max(1e-3),
                    layout,
                    tactor_count: (layout == Layout::Tactors).then_some(tactors),
                    tactor_plane: [Plane::Xy, Plane::Yz, Plane::Zx][plane],
                    tactor_phase_deg: phase,
                    tactor_directions: None,
                    modulation: [Modulation::None, Modulation::Amplitude, Modulation::Frequency, Modulation::Both]
                        [modulation],
                    carrier_hz: f_min_hz + carrier_frac * f_span,
                    f_min_hz,
                    f_max_hz: f_min_hz + f_span,
                    frequency_amplitude,
                }
            })
    }

    fn direction() -> impl Strategy<Value = [f64; 3]> {
        prop::array::uniform3(-1.0..1.0f64).prop_filter("nonzero", |d| d.iter().any(|c| c.abs() > 1e-6))
    }

    proptest! {
        #[test]
        fn display_mapping_prop_monotone_in_magnitude(
            params in valid_params(), d in direction(), s1 in 0.0..30.0f64, ds in 0.0..30.0f64,
        ) {
            let m = mapping(&params);
            let s2 = s1 + ds;
            let lo = m.map([d[0] * s1, d[1] * s1, d[2] * s1]);
            let hi = m.map([d[0] * s2, d[1] * s2, d[2] * s2]);
            for ch in 0..m.channel_count() {
                prop_assert!(lo.amplitude[ch] <= hi.amplitude[ch], "channel {ch}: {lo:?} vs {hi:?}");
                if matches!(params.modulation, Modulation::Frequency | Modulation::Both) {
                    prop_assert!(lo.frequency_hz[ch] <= hi.frequency_hz[ch]);
                }
            }
        }

        #[test]
        fn display_mapping_prop_bounded(params in valid_params(), f in prop::array::uniform3(-1e6..1e6f64)) {
            let m = mapping(&params);
            let out = m.map(f);
            prop_assert_eq!(out.count, m.channel_count());
            for ch in 0..MAX_CHANNELS {
                prop_assert!((0.0..=1.0).contains(&out.amplitude[ch]));
                if ch >= out.count {
                    prop_assert_eq!(out.amplitude[ch], 0.0);
                }
                if ch < out.count && out.frequency_valid {
                    let f_hz = f64::from(out.frequency_hz[ch]);
                    // f32 rounding of the endpoints.
                    prop_assert!(f_hz >= params.f_min_hz * (1.0 - 1e-6) && f_hz <= params.f_max_hz * (1.0 + 1e-6));
                }
            }
        }

        #[test]
        fn display_mapping_prop_zero_and_nan_force_give_zero(
            params in valid_params(), axis in 0usize..3, other in -10.0..10.0f64,
            bad in prop::sample::select(vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY]),
        ) {
            let m = mapping(&params);
            prop_assert!(m.map([0.0; 3]).amplitudes().iter().all(|&a| a == 0.0));
            let mut f = [other; 3];
            f[axis] = bad;
            let out = m.map(f);
            prop_assert!(out.amplitudes().iter().all(|&a| a == 0.0), "{:?}", out);
            prop_assert!(!out.saturated);
        }
    }
}
