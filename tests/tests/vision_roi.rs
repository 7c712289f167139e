//! `[vision.roi]` with the trained keypoint model on frames the twin renders now: after the first
//! (full) frame, keypoints run on the region around the tool, and they are as close to the true
//! keypoints as the full frame's on the same frames.

use haptics_lab::twin::mechanics::Simulation;
use haptics_lab::twin::render::StereoRenderer;
use haptics_lab::twin::scenario::Scenario;
use haptics_runtime::config::Config;
use haptics_runtime::contract::{STEREO_FRAME_BYTES, VIEW_BYTES, VisionEstimate};
use haptics_runtime::inference;
use haptics_runtime::vision::{self, View};
use std::path::Path;

fn full_view(pixels: &[u8]) -> View<'_> {
    View { pixels, width: 960, height: 540, row_stride: 960 * 3 }
}

fn median(mut v: Vec<f32>) -> f32 {
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

#[test]
fn keypoints_on_the_region_match_the_full_frames_accuracy_on_consecutive_frames() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_owned();
    let keypoints = root.join("models/onnx/keypoints.onnx");
    let text = |roi: &str| format!("[vision]\n{roi}\n[vision.models.keypoints]\nfile = \"{}\"\n", keypoints.display());
    let load = |roi: &str| {
        let v = Config::from_toml_str(&text(roi), &root.join("config/roi-test.toml")).unwrap().vision;
        inference::load_pipeline(vision::setup(&v).unwrap(), None, &mut |_| {}).unwrap()
    };
    let mut full = load("");
    // Never a forced full frame: every frame after the first is on the region unless lost.
    let mut region = load("[vision.roi]\nsize = [144, 256]\nfull_frame_every = 0\nmin_confident_keypoints = 3");

    let scenario = Scenario::suite("silicone").unwrap();
    let demo = scenario.demonstrations().into_iter().find(|d| d.split.as_str() == "test").unwrap();
    let mut sim = Simulation::new(&scenario, &[demo.id]).unwrap();
    let mut renderer =
        StereoRenderer::new(sim.viewpoint(), scenario.spec().look, scenario.spec().seed ^ demo.viewpoint as u64)
            .unwrap();
    let mut frame = vec![0u8; STEREO_FRAME_BYTES];
    let (mut full_errors, mut region_errors) = (Vec::new(), Vec::new());
    let (mut region_frames, mut max_gap_px) = (0usize, 0.0f32);
    const FRAMES: u64 = 45;
    // 1.5 s at 30 Hz from 5 s into the demonstration (the tool moving).
    for i in 0..FRAMES {
        sim.advance_to(5_000_000_000 + i * 1_000_000_000 / 30);
        let truth = renderer.render_into(&sim.scene(), &mut frame).unwrap();
        let (l, r) = frame.split_at(VIEW_BYTES);
        let (mut a, mut b) = (VisionEstimate::default(), VisionEstimate::default());
        full.process(&full_view(l), &full_view(r), &haptics_runtime::clock::now_ns, &mut a).unwrap();
        let outcome = region.process(&full_view(l), &full_view(r), &haptics_runtime::clock::now_ns, &mut b).unwrap();
        assert!(!(i == 0 && outcome.keypoints_from_region), "the first frame acquires on the full frame");
        region_frames += outcome.keypoints_from_region as usize;
        for ((ka, kb), want) in a.keypoints.iter().zip(&b.keypoints).zip(&truth) {
            if want.score > 0.0 {
                let err = |k: &haptics_runtime::contract::Keypoint| {
                    ((k.u_px - want.u_px).powi(2) + (k.v_px - want.v_px).powi(2)).sqrt()
                };
                full_errors.push(err(ka));
                region_errors.push(err(kb));
                if ka.score >= 0.5 {
                    max_gap_px = max_gap_px.max(((ka.u_px - kb.u_px).powi(2) + (ka.v_px - kb.v_px).powi(2)).sqrt());
                }
            }
        }
    }
    assert!(region_frames as u64 >= FRAMES - 3, "only {region_frames} of {FRAMES} frames ran on the region");
    let (mf, mr) = (median(full_errors), median(region_errors));
    eprintln!("median keypoint error: full frame {mf:.2} px, region {mr:.2} px; largest gap {max_gap_px:.1} px");
    assert!(mr <= mf + 1.0, "region keypoints {mr:.2} px vs full frame {mf:.2} px (median error to the truth)");
}
