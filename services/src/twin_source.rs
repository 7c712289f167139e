//! The digital twin as a frame source and as a kinematics source (filled in when the twin lands).

use crate::camera::{FrameProducer, ProduceError};
use crate::kinematics::{Produced, StateSource};
use haptics_runtime::config::Config;
use haptics_runtime::contract::{FrameSource, GroundTruth, KinematicState};
use haptics_runtime::cycle::Tick;
use haptics_runtime::kinematics::psm::Psm;

pub struct TwinFrames;
impl TwinFrames {
    pub fn open(_config: &Config) -> anyhow::Result<Self> {
        anyhow::bail!("the digital twin source is not built yet")
    }
}
impl FrameProducer for TwinFrames {
    fn kind(&self) -> FrameSource {
        FrameSource::Twin
    }
    fn produce(&mut self, _index: u64, _capture_ns: u64, _pixels: &mut [u8]) -> Result<u32, ProduceError> {
        Err(ProduceError::Source("not built".into()))
    }
}
pub struct TwinKinematics;
impl TwinKinematics {
    pub fn open(_config: &Config) -> anyhow::Result<Self> {
        anyhow::bail!("the digital twin source is not built yet")
    }
}
impl StateSource for TwinKinematics {
    fn sample(&mut self, _: &Tick, _: u64, _: &Psm, _: &mut KinematicState, _: &mut GroundTruth) -> Produced {
        Produced { state: false, truth: false }
    }
    fn counters(&self) -> Vec<(&'static str, u64)> {
        vec![]
    }
}
