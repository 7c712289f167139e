//! Renders stereo frames of the silicone suite's test demonstrations, 33 ms of twin time apart,
//! and prints a checksum of every pixel: the renderer's workload for a profiler (instruction
//! counts with `valgrind --tool=callgrind` or `perf stat -e instructions:u` are stable on a noisy
//! machine) and a check that a change to the renderer left its output bit-identical.
//!
//! `cargo run --release -p haptics-lab --example render_frames -- [FRAMES]` (default 120).

use haptics_lab::twin::mechanics::Simulation;
use haptics_lab::twin::render::StereoRenderer;
use haptics_lab::twin::scenario::Scenario;
use haptics_runtime::contract::STEREO_FRAME_BYTES;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let frames: usize = match std::env::args().nth(1) {
        Some(a) => a.parse().map_err(|e| anyhow::anyhow!("FRAMES `{a}`: {e}"))?,
        None => 120,
    };
    let scenario = Scenario::suite("silicone")?;
    let test: Vec<u32> =
        scenario.demonstrations().iter().filter(|d| d.split.as_str() == "test").map(|d| d.id).collect();
    let mut sim = Simulation::new(&scenario, &test)?;
    // Scenes first, so that only drawing is timed and profiled.
    let scenes: Vec<_> = (1..=frames as u64)
        .map(|i| {
            // 4 s apart every 30 frames: several demonstrations and contact phases in one run.
            sim.advance_to(i * 33_333_333 + (i / 30) * 4_000_000_000);
            (sim.demo().viewpoint, sim.viewpoint().clone(), sim.scene())
        })
        .collect();
    let mut renderers = std::collections::HashMap::new();
    let mut out = vec![0u8; STEREO_FRAME_BYTES];
    // FNV-1a over every frame's bytes, in order.
    let mut hash = 0xcbf2_9ce4_8422_2325u64;
    let started = Instant::now();
    for (vp, viewpoint, scene) in &scenes {
        let renderer = match renderers.entry(*vp) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => {
                e.insert(StereoRenderer::new(viewpoint, scenario.spec().look, scenario.spec().seed ^ *vp as u64)?)
            }
        };
        renderer.render_into(scene, &mut out)?;
        for &b in out.iter() {
            hash = (hash ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    }
    let elapsed = started.elapsed();
    println!(
        "{frames} stereo frames, checksum {hash:016x}, {:.2} ms a frame with the checksum (wall, not a benchmark)",
        elapsed.as_secs_f64() * 1e3 / frames as f64
    );
    Ok(())
}
