//! Stereo render cost per frame (twin camera), against a same-run baseline: a memcpy of one
//! stereo frame (what any producer pays at least to fill the shared-memory sample).
//!
//! `cargo run --release -p haptics-bench --bin render`

use haptics_bench::{print_table, time_each};
use haptics_lab::twin::render::StereoRenderer;
use haptics_lab::twin::scene::{SceneState, TissueLook, Viewpoint};
use haptics_runtime::contract::STEREO_FRAME_BYTES;
use std::hint::black_box;

const SURFACE_Z_M: f64 = -0.125;
const FRAMES: usize = 400;

/// A palpation: the tip descends, presses up to 5.6 mm, releases; jaws open and close.
fn palpation(i: usize) -> SceneState {
    let phase = (i % 120) as f64 / 120.0 * std::f64::consts::TAU;
    let height = 0.006 * phase.cos() - 0.001;
    let dent = (-height).max(0.0) * 0.8;
    let (s, c) = (0.3f64.sin(), 0.3f64.cos());
    SceneState {
        tip_pos_m: [0.002 * phase.sin(), 0.0, SURFACE_Z_M + height.max(0.0) - dent],
        // Shaft tilted 0.3 rad about the x axis.
        tip_rotation: [1.0, 0.0, 0.0, 0.0, c, s, 0.0, -s, c],
        jaw_rad: 0.4 * (1.0 + phase.sin()),
        surface_z_m: SURFACE_Z_M,
        dent_center_m: [0.0, 0.0, SURFACE_Z_M],
        dent_depth_m: dent,
        in_contact: dent > 0.0,
    }
}

fn main() -> anyhow::Result<()> {
    let viewpoint = Viewpoint {
        eye_m: [0.0, -0.0996, -0.0414],
        look_at_m: [0.0, 0.0, SURFACE_Z_M],
        up: [0.0, 0.0, 1.0],
        baseline_m: 0.005,
        focal_px: 1000.0,
    };
    let mut out = vec![0u8; STEREO_FRAME_BYTES];
    let src = vec![7u8; STEREO_FRAME_BYTES];
    let memcpy = time_each("memcpy stereo frame (baseline)", 50, FRAMES, || {
        out.copy_from_slice(black_box(&src));
        black_box(&out);
    });
    let mut rows = vec![memcpy];
    for (look, name) in [(TissueLook::Silicone, "silicone"), (TissueLook::ChickenSkin, "chicken")] {
        let mut r = StereoRenderer::new(&viewpoint, look, 1)?;
        let mut i = 0;
        rows.push(time_each(&format!("render stereo, {name} palpation"), 20, FRAMES, || {
            black_box(r.render_into(&palpation(i), &mut out).expect("renders"));
            i += 1;
        }));
        let mut free = palpation(0);
        free.tip_pos_m[2] += 0.02;
        rows.push(time_each(&format!("render stereo, {name} free (no dent)"), 20, FRAMES, || {
            black_box(r.render_into(&free, &mut out).expect("renders"));
        }));
    }
    // Background copy + RGB pack and little else: the tool is far out of view.
    let mut r = StereoRenderer::new(&viewpoint, TissueLook::Silicone, 1)?;
    let mut away = palpation(0);
    away.tip_pos_m = [5.0, 5.0, SURFACE_Z_M + 0.05];
    rows.push(time_each("background copy + RGB pack (tool away)", 20, FRAMES, || {
        black_box(r.render_into(&away, &mut out).expect("renders"));
    }));
    let mut i = 0;
    rows.push(time_each("project keypoints only", 20, FRAMES, || {
        black_box(r.project(&palpation(i)));
        i += 1;
    }));
    rows.push(time_each("new renderer (texture generation)", 1, 5, || {
        black_box(StereoRenderer::new(&viewpoint, TissueLook::ChickenSkin, 2).expect("renderer"));
    }));
    let refs: Vec<_> = rows.iter().collect();
    print_table("twin stereo renderer, 2×960×540 RGB per frame", &refs, Some("memcpy stereo frame (baseline)"));
    Ok(())
}
