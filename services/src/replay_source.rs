//! Replay of a recorded demonstration as a kinematics source: the loop sees the same messages as
//! from a live robot. Sample `i` of the 1 kHz recording is due at `epoch + i·1 ms / speed`; a
//! recording with a force sensor also publishes GroundTruth.

use crate::kinematics::{Produced, StateSource};
use haptics_runtime::config::Config;
use haptics_runtime::contract::{GroundTruth, KinematicState};
use haptics_runtime::cycle::Tick;
use haptics_runtime::estimation::contact::sensor_in_contact;
use haptics_runtime::kinematics::psm::Psm;
use haptics_runtime::robot_io::plausible_joint_range;
use haptics_runtime::robot_io::replay::{self, Recording};

/// A recording played back on the shared clock.
pub struct ReplaySource {
    recording: Recording,
    speed: f64,
    repeat: bool,
    played: u64,
    finished: bool,
}

impl ReplaySource {
    /// Loads `kinematics.replay.file` in its configured format.
    pub fn open(config: &Config) -> anyhow::Result<Self> {
        let r = &config.kinematics.replay;
        let (file, recording) = replay::open_replay(r)?;
        // What the live UDP input rejects is refused here too: values no arm produces.
        let joint_range = plausible_joint_range(&crate::kinematics::psm_of(config)?.joint_limits());
        replay::check_plausible(&recording, &joint_range, &file.display().to_string())?;
        eprintln!(
            "[kinematics] replaying {} ({} samples, {:.1} s) at {}×",
            file.display(),
            recording.len(),
            recording.duration_s(),
            r.speed
        );
        Ok(Self { recording, speed: r.speed, repeat: r.repeat, played: 0, finished: false })
    }
}

impl StateSource for ReplaySource {
    fn sample(
        &mut self,
        tick: &Tick,
        epoch_ns: u64,
        psm: &Psm,
        state: &mut KinematicState,
        truth: &mut GroundTruth,
    ) -> Produced {
        let elapsed_ms = (tick.deadline_ns.saturating_sub(epoch_ns) as f64 / 1e6 * self.speed) as usize;
        let Some(sample) = self.recording.playback(elapsed_ms, self.repeat) else {
            // The end of a recording is not a crash: the last state goes stale.
            self.finished = true;
            return Produced { state: false, truth: false };
        };
        sample.fill_kinematic_state(psm, state);
        state.sample_ns = tick.deadline_ns;
        self.played += 1;
        let Some(force) = sample.sensor_force_n else { return Produced { state: true, truth: false } };
        *truth = GroundTruth {
            sample_ns: tick.deadline_ns,
            sensor_force_n: force,
            true_tip_pos_m: state.tip_pos_m,
            in_contact: u32::from(sample.contact.unwrap_or_else(|| sensor_in_contact(&force))),
            demo_id: state.demo_id,
            ..GroundTruth::default()
        };
        Produced { state: true, truth: true }
    }

    fn counters(&self) -> Vec<(&'static str, u64)> {
        vec![("replay_samples_played", self.played), ("replay_finished", u64::from(self.finished))]
    }
}
