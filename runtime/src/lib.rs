//! `haptics-runtime`: the library behind every process of the haptics runtime.
//!
//! Layers, bottom up:
//! - [`contract`]: the messages every process exchanges (no logic);
//! - pure math, no I/O and no clock reads (time is passed in): [`kinematics`], [`estimation`],
//!   [`twin`] mechanics and rendering, [`vision`] pre/post-processing;
//! - [`config`], [`output_config`] and [`validate`]: the TOML config and its checks;
//! - [`clock`], [`cycle`], [`latency`]: time, absolute-deadline loops, per-stage histograms;
//! - [`transport`]: the one module that names iceoryx2;
//! - [`inference`]: the one module that names `ort` (ONNX Runtime, loaded at run time);
//! - [`robot_io`]: parsing of robot datagrams and recordings;
//! - [`zenoh_link`]: the one module that names zenoh (the bridge between hosts); what goes on
//!   its wire is [`bridge_wire`] (pure) and, for frames, [`frame_codec`].

pub mod bridge_config;
pub mod bridge_wire;
pub mod clock;
pub mod config;
pub mod contract;
pub mod cycle;
pub mod display;
pub mod estimation;
pub mod file_input;
pub mod frame_codec;
pub mod inference;
pub mod kinematics;
pub mod latency;
pub mod lifecycle;
pub mod liveness;
pub mod output_config;
pub mod robot_io;
pub mod transport;
pub mod validate;
pub mod vision;
pub mod vision_config;
pub mod zenoh_link;
