//! Cost of the digital twin: one 1 kHz mechanics step, and rendering one stereo frame, each
//! against a same-run baseline (reading the latest sample, and copying one stereo frame buffer).

use haptics_bench::{print_table, time_each};
use haptics_lab::twin::mechanics::Simulation;
use haptics_lab::twin::render::StereoRenderer;
use haptics_lab::twin::scenario::Scenario;
use haptics_runtime::contract::STEREO_FRAME_BYTES;
use std::hint::black_box;

fn main() -> anyhow::Result<()> {
    for suite in ["silicone", "realistic"] {
        let scenario = Scenario::suite(suite)?;
        let mut sim = Simulation::new(&scenario, &[0, 1, 2, 3])?;
        let read = time_each("read latest sample (baseline)", 1_000, 50_000, || {
            black_box(sim.sample());
        });
        let step = time_each("mechanics step (1 ms)", 1_000, 50_000, || {
            black_box(sim.step());
        });
        let scene = time_each("scene() for the renderer", 1_000, 50_000, || {
            black_box(sim.scene());
        });
        print_table(
            &format!("twin mechanics, {suite}"),
            &[&read, &step, &scene],
            Some("read latest sample (baseline)"),
        );

        let mut renderer = StereoRenderer::new(sim.viewpoint(), sim.look(), 1)?;
        let mut out = vec![0u8; STEREO_FRAME_BYTES];
        let src = vec![7u8; STEREO_FRAME_BYTES];
        let copy = time_each("copy one stereo frame (baseline)", 5, 200, || {
            out.copy_from_slice(black_box(&src));
        });
        // Scenes 33 ms apart, simulated up front so only drawing is timed.
        let scenes: Vec<_> = (0..205)
            .map(|_| {
                let t = sim.time_ns() + 33_333_333;
                sim.advance_to(t);
                sim.scene()
            })
            .collect();
        let mut next = scenes.iter().cycle();
        let render = time_each("render one stereo frame", 5, 200, || {
            let scene = next.next().expect("cycle never ends");
            black_box(renderer.render_into(scene, &mut out).ok());
        });
        let project = time_each("project 16 keypoints", 100, 10_000, || {
            black_box(renderer.project(&sim.scene()));
        });
        print_table(
            &format!("twin rendering (960×540 stereo), {suite}"),
            &[&copy, &render, &project],
            Some("copy one stereo frame (baseline)"),
        );
    }
    Ok(())
}
