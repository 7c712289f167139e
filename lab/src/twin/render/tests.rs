use super::*;
use nalgebra::{Point3, Vector3};

const SURFACE_Z_M: f64 = -0.125;

/// Viewpoint 0 of the shipped silicone suite.
fn viewpoint() -> Viewpoint {
    Viewpoint {
        eye_m: [0.0, -0.0996, -0.0414],
        look_at_m: [0.0, 0.0, SURFACE_Z_M],
        up: [0.0, 0.0, 1.0],
        baseline_m: 0.005,
        focal_px: 1000.0,
    }
}

/// A rotation whose z axis is `z` (row-major), x axis as close to `x_hint` as possible.
fn rotation(z: [f64; 3], x_hint: [f64; 3]) -> [f64; 9] {
    let z = Vector3::from(z).normalize();
    let x = Vector3::from(x_hint);
    let x = (x - z * x.dot(&z)).normalize();
    let y = z.cross(&x);
    [x.x, y.x, z.x, x.y, y.y, z.y, x.z, y.z, z.z]
}

/// The tool above (`height_m` > 0) or pressing into (dent depth > 0) the tissue at the origin.
fn scene(height_m: f64, dent_depth_m: f64, jaw_rad: f64) -> SceneState {
    SceneState {
        tip_pos_m: [0.0, 0.0, SURFACE_Z_M + height_m - dent_depth_m.max(0.0)],
        tip_rotation: rotation([0.55, 0.35, -1.0], [1.0, -0.2, 0.0]),
        jaw_rad,
        surface_z_m: SURFACE_Z_M,
        dent_center_m: [0.0, 0.0, SURFACE_Z_M],
        dent_depth_m,
        in_contact: dent_depth_m != 0.0,
    }
}

/// The same scene with the tool moved far out of view (background, nothing else).
fn without_tool(s: &SceneState) -> SceneState {
    SceneState { tip_pos_m: [5.0, 5.0, SURFACE_Z_M + 0.05], dent_depth_m: 0.0, in_contact: false, ..*s }
}

fn render(r: &mut StereoRenderer, s: &SceneState) -> Vec<u8> {
    let mut out = vec![0u8; STEREO_FRAME_BYTES];
    let kps = r.render_into(s, &mut out).expect("renders");
    assert_eq!(kps, r.project(s), "render_into and project agree");
    out
}

/// RGB of a pixel of view `vi`.
fn pixel(frame: &[u8], vi: usize, u: usize, v: usize) -> [u8; 3] {
    let i = vi * VIEW_BYTES + (v * FRAME_WIDTH_PX as usize + u) * 3;
    [frame[i], frame[i + 1], frame[i + 2]]
}

fn diff(a: [u8; 3], b: [u8; 3]) -> u32 {
    a.iter().zip(&b).map(|(x, y)| x.abs_diff(*y) as u32).sum()
}

/// Writes the left view over the right view as one PNG.
fn save_png(path: &std::path::Path, frame: &[u8]) {
    let file = std::fs::File::create(path).expect("create png");
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), FRAME_WIDTH_PX, 2 * FRAME_HEIGHT_PX);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header().expect("header").write_image_data(frame).expect("png data");
}

/// Writes `render_check_{look}_{free,press,pull}.png` (left view above right view) to the temp
/// directory, for a person to look at.
#[test]
fn writes_pngs_to_look_at() {
    let dir = std::env::temp_dir();
    for (look, name) in [(TissueLook::Silicone, "silicone"), (TissueLook::ChickenSkin, "chicken")] {
        let mut r = StereoRenderer::new(&viewpoint(), look, 7).expect("renderer");
        for (s, what) in
            [(scene(0.012, 0.0, 0.5), "free"), (scene(0.0, 0.004, 0.0), "press"), (scene(0.0, -0.003, 0.2), "pull")]
        {
            save_png(&dir.join(format!("render_check_{name}_{what}.png")), &render(&mut r, &s));
        }
    }
}

#[test]
fn keypoints_land_on_the_instrument() {
    for look in [TissueLook::Silicone, TissueLook::ChickenSkin] {
        let mut r = StereoRenderer::new(&viewpoint(), look, 3).expect("renderer");
        for s in [scene(0.012, 0.0, 0.6), scene(0.0, 0.003, 0.0), scene(0.004, 0.0, 1.0)] {
            assert!(r.in_frame(&s), "test scene is in frame: {:?}", r.camera().out_of_frame(&s));
            let frame = render(&mut r, &s);
            let background = render(&mut r, &without_tool(&s));
            let kps = r.project(&s);
            let visible = kps.iter().filter(|k| k.score == 1.0).count();
            assert!(visible >= 12, "most keypoints visible, got {visible}");
            for (i, k) in kps.iter().enumerate().filter(|(_, k)| k.score == 1.0) {
                let (u, v) = (k.u_px as usize, k.v_px as usize);
                let d = diff(pixel(&frame, i / 8, u, v), pixel(&background, i / 8, u, v));
                assert!(d > 30, "{look:?} keypoint {i} at ({u}, {v}) is not on the tool (diff {d})");
            }
        }
    }
}

#[test]
fn stereo_disparity_matches_baseline_over_depth() {
    let r = StereoRenderer::new(&viewpoint(), TissueLook::Silicone, 1).expect("renderer");
    let vp = viewpoint();
    for s in [scene(0.02, 0.0, 0.3), scene(0.0, 0.002, 0.0)] {
        let kps = r.project(&s);
        for (i, p) in instrument_keypoints_m(&s).iter().enumerate() {
            let (l, rt) = (kps[i], kps[i + 8]);
            let depth = r.camera().views[0].to_camera(&Point3::from(*p)).z;
            let expected = vp.focal_px * vp.baseline_m / depth;
            let disparity = f64::from(l.u_px - rt.u_px);
            assert!(disparity > 0.0, "keypoint {i}: disparity {disparity} must be positive");
            assert!((disparity - expected).abs() < 0.01, "keypoint {i}: disparity {disparity} vs f·b/z {expected}");
            assert!((l.v_px - rt.v_px).abs() < 1e-3, "keypoint {i}: rectified views share rows");
        }
    }
}

#[test]
fn projection_of_the_look_at_point_is_the_image_centre() {
    let r = StereoRenderer::new(&viewpoint(), TissueLook::Silicone, 1).expect("renderer");
    let c = Point3::from(viewpoint().look_at_m);
    let (ul, vl, z) = r.camera().views[0].project(&c).expect("in front");
    let (ur, vr, _) = r.camera().views[1].project(&c).expect("in front");
    let half = 1000.0 * 0.0025 / z;
    assert!((ul - (480.0 + half)).abs() < 1e-6 && (ur - (480.0 - half)).abs() < 1e-6, "{ul} {ur}");
    assert!((vl - 270.0).abs() < 1e-6 && (vr - 270.0).abs() < 1e-6);
}

#[test]
fn contact_dent_changes_the_tissue_around_the_tip() {
    for (look, depth) in
        [(TissueLook::Silicone, 0.004), (TissueLook::ChickenSkin, 0.004), (TissueLook::Silicone, -0.003)]
    {
        let mut r = StereoRenderer::new(&viewpoint(), look, 5).expect("renderer");
        let touching = scene(0.0, depth, 0.0);
        let flat = SceneState { dent_depth_m: 0.0, in_contact: false, ..touching };
        let (a, b) = (render(&mut r, &touching), render(&mut r, &flat));
        let c = Point3::new(0.0, 0.0, SURFACE_Z_M);
        let (u0, v0, _) = r.camera().views[0].project(&c).expect("visible");
        let (mut sum, mut n) = (0u64, 0u64);
        for v in (v0 as usize - 50)..(v0 as usize + 50) {
            for u in (u0 as usize - 50)..(u0 as usize + 50) {
                sum += u64::from(diff(pixel(&a, 0, u, v), pixel(&b, 0, u, v)));
                n += 1;
            }
        }
        let mean = sum as f64 / n as f64;
        assert!(mean > 6.0, "{look:?} depth {depth}: mean change near the dent {mean:.2}");
        // Far from the dent nothing changes.
        assert_eq!(pixel(&a, 0, 20, 520), pixel(&b, 0, 20, 520));
    }
}

#[test]
fn shadow_offset_is_proportional_to_height_and_vanishes_at_the_surface() {
    let light = tissue::Lighting::of(&viewpoint(), 9);
    let foot = |h: f64| {
        let p = Point3::new(0.01, -0.02, SURFACE_Z_M + h);
        (light.shadow_on_plane(&p, SURFACE_Z_M) - Point3::new(p.x, p.y, SURFACE_Z_M)).norm()
    };
    assert!(foot(0.0) < 1e-12 && foot(-0.002) < 1e-12);
    assert!((foot(0.02) - 2.0 * foot(0.01)).abs() < 1e-12 && foot(0.01) > 0.002);
}

#[test]
fn wrong_buffer_size_is_an_error() {
    let mut r = StereoRenderer::new(&viewpoint(), TissueLook::Silicone, 1).expect("renderer");
    for len in [0, VIEW_BYTES, STEREO_FRAME_BYTES + 1] {
        let mut out = vec![0u8; len];
        assert_eq!(
            r.render_into(&scene(0.01, 0.0, 0.0), &mut out),
            Err(RenderError::BufferSize { expected_bytes: STEREO_FRAME_BYTES, actual_bytes: len })
        );
    }
}

#[test]
fn bad_viewpoints_and_scenes_are_errors_not_panics() {
    let vp = viewpoint();
    for bad in [
        Viewpoint { baseline_m: 0.0, ..vp.clone() },
        Viewpoint { focal_px: f64::NAN, ..vp.clone() },
        Viewpoint { look_at_m: vp.eye_m, ..vp.clone() },
        Viewpoint { up: [0.0, -0.0996 - 0.0, -0.0414 - SURFACE_Z_M], ..vp.clone() },
    ] {
        assert!(matches!(StereoRenderer::new(&bad, TissueLook::Silicone, 1), Err(RenderError::InvalidViewpoint(_))));
        assert!(frames_tool(&bad, [scene(0.01, 0.0, 0.0)]).is_err());
    }
    let mut r = StereoRenderer::new(&vp, TissueLook::Silicone, 1).expect("renderer");
    let mut out = vec![0u8; STEREO_FRAME_BYTES];
    let mut nan = scene(0.01, 0.0, 0.0);
    nan.tip_pos_m[1] = f64::NAN;
    assert!(matches!(r.render_into(&nan, &mut out), Err(RenderError::InvalidScene(_))));
    let zero = SceneState { tip_rotation: [0.0; 9], ..scene(0.01, 0.0, 0.0) };
    assert!(matches!(r.render_into(&zero, &mut out), Err(RenderError::InvalidScene(_))));
    // Projection alone never panics either; non-finite keypoints score 0.
    assert!(r.project(&nan).iter().all(|k| k.score == 0.0 || k.u_px.is_finite()));
}

#[test]
fn same_seed_same_bytes_other_seed_other_texture() {
    let s = scene(0.006, 0.0, 0.4);
    let frame = |seed| render(&mut StereoRenderer::new(&viewpoint(), TissueLook::ChickenSkin, seed).expect("r"), &s);
    let a = frame(11);
    assert_eq!(a, frame(11));
    assert_ne!(a, frame(12));
}

#[test]
fn hidden_and_out_of_image_keypoints_score_zero() {
    let r = StereoRenderer::new(&viewpoint(), TissueLook::Silicone, 1).expect("renderer");
    // Tip 6 mm under an undeformed surface: the jaw tips and middles are buried.
    let buried = SceneState { tip_pos_m: [0.0, 0.0, SURFACE_Z_M - 0.006], ..scene(0.0, 0.0, 0.0) };
    let kps = r.project(&buried);
    for i in [6, 7, 14, 15] {
        assert_eq!(kps[i].score, 0.0, "keypoint {i} is under the tissue");
    }
    assert_eq!(kps[0].score, 1.0, "the shaft is above the tissue");
    // Looking down the shaft from just beside it: the shaft hides the jaws.
    let tip = Vector3::new(0.0, 0.0, SURFACE_Z_M + 0.01);
    let eye = Vector3::new(0.01, 0.0, -0.02);
    let down = Viewpoint { eye_m: eye.into(), look_at_m: tip.into(), up: [0.0, 1.0, 0.0], ..viewpoint() };
    let top = StereoRenderer::new(&down, TissueLook::Silicone, 1).expect("renderer");
    let shaft_up = eye + Vector3::new(0.0, 0.007, 0.0) - tip;
    let along = SceneState {
        tip_pos_m: tip.into(),
        tip_rotation: rotation((-shaft_up).into(), [1.0, 0.0, 0.0]),
        ..scene(0.01, 0.0, 0.0)
    };
    let kps = top.project(&along);
    assert!(kps[0].score == 1.0 && kps[4].score == 0.0 && kps[6].score == 0.0, "{kps:?}");
    // Moved far sideways: out of the image.
    let away = SceneState { tip_pos_m: [0.2, 0.0, SURFACE_Z_M + 0.01], ..scene(0.0, 0.0, 0.0) };
    assert!(r.project(&away).iter().all(|k| k.score == 0.0));
    assert!(!r.in_frame(&away));
    let err = frames_tool(&viewpoint(), [scene(0.01, 0.0, 0.0), away]).expect_err("leaves the image");
    assert!(err.starts_with("scene 1:"), "{err}");
    assert_eq!(frames_tool(&viewpoint(), [scene(0.01, 0.0, 0.0), scene(0.0, 0.003, 0.5)]), Ok(()));
}

#[test]
fn keypoint_geometry_matches_the_documented_dimensions() {
    let closed = instrument_keypoints_m(&scene(0.01, 0.0, 0.0)).map(Point3::from);
    let tip = Point3::from(scene(0.01, 0.0, 0.0).tip_pos_m);
    let mid_tips = Point3::from((closed[6].coords + closed[7].coords) / 2.0);
    assert!((mid_tips - tip).norm() < 1e-9, "closed jaw tips straddle tip_pos_m");
    assert!(((closed[3] - tip).norm() - instrument::JAW_LENGTH_M).abs() < 1e-9);
    assert!(((closed[0] - closed[3]).norm() - instrument::SHAFT_KEYPOINT_ABOVE_WRIST_M).abs() < 1e-9);
    let joint = Point3::from((closed[1].coords + closed[2].coords) / 2.0);
    assert!(((joint - closed[3]).norm() - instrument::WRIST_LENGTH_M).abs() < 1e-9);
    assert!(((closed[1] - closed[2]).norm() - instrument::SHAFT_DIAMETER_M).abs() < 1e-9);
    let open = instrument_keypoints_m(&scene(0.01, 0.0, 1.0)).map(Point3::from);
    assert!((open[6] - open[7]).norm() > (closed[6] - closed[7]).norm() + 0.005, "jaws open");
    assert!(((open[4] - open[3]).norm() - (closed[4] - closed[3]).norm()).abs() < 1e-9, "rigid jaws");
}

#[test]
fn region_rendering_is_bit_identical_to_whole_frames() {
    // Frames in sequence (the region of the last frame is restored, a new one drawn): hovering,
    // pressing (dimple), pulling (tent with stretch lines), out of view and back, a tissue height
    // change (background rebuilt), jaws open and closed.
    let mut scenes = Vec::new();
    for i in 0..24 {
        let f = i as f64 / 23.0;
        scenes.push(scene(0.02 * (1.0 - f), 0.0, 0.3 * f));
    }
    for i in 0..12 {
        scenes.push(scene(0.0, 0.004 * i as f64 / 11.0, 0.1));
        scenes.push(scene(0.0, -0.003 * i as f64 / 11.0, 0.5));
    }
    scenes.push(without_tool(&scenes[3]));
    scenes.push(scenes[30]);
    let lower = SceneState { surface_z_m: SURFACE_Z_M - 0.002, ..scene(0.001, 0.002, 0.2) };
    scenes.push(lower);
    scenes.push(scene(0.005, 0.0, 0.0));
    let mut regions = StereoRenderer::new(&viewpoint(), TissueLook::Silicone, 7).unwrap();
    let mut whole = StereoRenderer::new(&viewpoint(), TissueLook::Silicone, 7).unwrap();
    let mut expected = vec![0u8; STEREO_FRAME_BYTES];
    for (i, s) in scenes.iter().enumerate() {
        // A loaned sample holds an older frame: every byte must be written.
        let mut got = vec![0xA5u8; STEREO_FRAME_BYTES];
        regions.render_into(s, &mut got).unwrap();
        whole.render_whole_into(s, &mut expected).unwrap();
        if let Some(at) = got.iter().zip(&expected).position(|(a, b)| a != b) {
            let px = (at % VIEW_BYTES) / 3;
            panic!(
                "scene {i}: byte {at} differs (view {}, pixel {}, {})",
                at / VIEW_BYTES,
                px % FRAME_WIDTH_PX as usize,
                px / FRAME_WIDTH_PX as usize
            );
        }
    }
}

/// The runtime's window matching as the shipped configs set it (`[vision.position.matching]`).
const MATCHING: haptics_runtime::vision::stereo_match::MatchParams =
    haptics_runtime::vision::stereo_match::MatchParams { half_window_px: 12, search_px: 8, min_correlation: 0.8 };

/// A renderer prepared over the tissue and its stereo calibration.
fn stereo_rig() -> (StereoRenderer, haptics_runtime::vision::stereo::StereoCalibration) {
    let mut r = StereoRenderer::new(&viewpoint(), TissueLook::Silicone, 7).expect("renderer");
    r.prepare(SURFACE_Z_M).expect("background");
    let calibration = r.camera().calibration();
    (r, calibration)
}

/// The left and right views of a rendered stereo frame.
fn stereo_views(frame: &[u8]) -> (haptics_runtime::vision::View<'_>, haptics_runtime::vision::View<'_>) {
    let (w, h) = (FRAME_WIDTH_PX as usize, FRAME_HEIGHT_PX as usize);
    let (lp, rp) = frame.split_at(VIEW_BYTES);
    let view = |pixels| haptics_runtime::vision::View { pixels, width: w, height: h, row_stride: 3 * w };
    (view(lp), view(rp))
}

/// The runtime's stereo steps on rendered frames: window matching places the triangulated tip
/// within 2 mm (9–11 mm without it) from right-view detections 3 px off,
/// and the tip's height above the tissue comes out of the tissue windows around it.
#[test]
fn window_matching_and_the_tip_height_hold_on_rendered_frames() {
    use haptics_runtime::vision::clearance::tip_height_m;
    use haptics_runtime::vision::stereo_match::{StereoMatcher, match_tip_keypoints};
    let (mut r, cal) = stereo_rig();
    let mut matcher = StereoMatcher::new(MATCHING);
    for (height_m, dent_m) in [(0.012, 0.0), (0.006, 0.0), (0.003, 0.0), (0.0, 0.002), (0.0, 0.004)] {
        let s = scene(height_m, dent_m, 0.2);
        let frame = render(&mut r, &s);
        let (left, right) = stereo_views(&frame);
        let exact = r.project(&s);
        let mut detected = exact;
        for k in &mut detected[KEYPOINTS_PER_VIEW..] {
            k.u_px += 3.0;
            k.v_px -= 2.0;
        }
        let m = match_tip_keypoints(&mut matcher, &cal, &left, &right, &detected, 0.5);
        assert_eq!((m.matched, m.unmatched), (5, 0));
        let err_mm = |kp| {
            let t = cal.tip_m(kp, 0.5).expect("a tip");
            (0..3).map(|i| (t[i] - s.tip_pos_m[i]).powi(2)).sum::<f64>().sqrt() * 1e3
        };
        let (before, after) = (err_mm(&detected), err_mm(&m.keypoints));
        eprintln!("height {height_m}, dent {dent_m}: tip error {before:.2} → {after:.2} mm");
        assert!(before > 5.0 && after < 2.0, "height {height_m}, dent {dent_m}: tip error {before:.2} → {after:.2} mm");
        let pivot = [f64::from(exact[3].u_px), f64::from(exact[3].v_px)];
        let got = tip_height_m(&mut matcher, &cal, &left, &right, s.tip_pos_m, pivot).expect("a tissue plane");
        let truth = s.tip_pos_m[2] - SURFACE_Z_M;
        assert!((got - truth).abs() < 0.0015, "height {truth:.4}: measured {got:.4}");
    }
}

/// A wrist pivot the keypoint model scores weak (half hidden behind the jaws on some camera
/// poses) still gives the tool's image axis: extrapolated from the jaw middles and tips of the
/// rendered tool, it lands near the true pivot, and the tip's height comes out as with it.
#[test]
fn a_weak_pivot_is_extrapolated_from_the_jaws_and_the_tip_height_still_holds() {
    use haptics_runtime::vision::clearance::{pivot_left_px, tip_height_m};
    use haptics_runtime::vision::stereo_match::StereoMatcher;
    let (mut r, cal) = stereo_rig();
    let mut matcher = StereoMatcher::new(MATCHING);
    for (height_m, jaw_rad) in [(0.008, 0.05), (0.003, 0.2), (0.006, 0.7)] {
        let s = scene(height_m, 0.0, jaw_rad);
        let frame = render(&mut r, &s);
        let (left, right) = stereo_views(&frame);
        let mut kp = r.project(&s);
        let exact = [f64::from(kp[3].u_px), f64::from(kp[3].v_px)];
        kp[3].score = 0.2;
        let pivot = pivot_left_px(&kp, 0.5).expect("a pivot from the jaws");
        let axis_px = (f64::from(kp[6].u_px + kp[7].u_px) / 2.0 - exact[0])
            .hypot(f64::from(kp[6].v_px + kp[7].v_px) / 2.0 - exact[1]);
        let off_px = (pivot[0] - exact[0]).hypot(pivot[1] - exact[1]);
        eprintln!("jaw {jaw_rad}: extrapolated pivot {off_px:.2} px off, axis {axis_px:.1} px");
        assert!(off_px < 0.05 * axis_px, "jaw {jaw_rad}: extrapolated pivot {off_px:.1} px off, axis {axis_px:.1} px");
        let got = tip_height_m(&mut matcher, &cal, &left, &right, s.tip_pos_m, pivot).expect("a tissue plane");
        let truth = s.tip_pos_m[2] - SURFACE_Z_M;
        assert!((got - truth).abs() < 0.0015, "jaw {jaw_rad}, height {truth:.4}: measured {got:.4}");
    }
}

/// What `[vision.contact_geometry]` publishes for rendered frames of the tool, in sequence.
struct GeometryRig {
    renderer: StereoRenderer,
    calibration: haptics_runtime::vision::stereo::StereoCalibration,
    post: haptics_runtime::vision::PostProcess,
    t_ns: u64,
}

impl GeometryRig {
    fn new(
        free_height_m: Option<f64>,
        evidence: Option<haptics_runtime::vision::height_evidence::HeightEvidence>,
    ) -> Self {
        use haptics_runtime::vision::postprocess::PositionSettings;
        use haptics_runtime::vision::stereo::PositionBox;
        let (renderer, calibration) = stereo_rig();
        let settings = PositionSettings {
            triangulate: true,
            position_box: PositionBox { min_m: [-0.01, -0.01, -0.14], max_m: [0.01, 0.01, -0.11] },
            session_median_frames: Some(5),
            box_relative_to_start: false,
            matching: Some(MATCHING),
        };
        let post = haptics_runtime::vision::PostProcess::new(None, settings, 0.5, free_height_m, evidence);
        Self { renderer, calibration, post, t_ns: 0 }
    }

    /// The next frame (33 ms on) of scene `s` with the classifier saying `p`: the published
    /// probability, whether it was vetoed, the measured height.
    fn publish(&mut self, s: &SceneState, p: f32) -> (f32, bool, Option<f64>) {
        use haptics_runtime::contract::{VisionEstimate, vision_flags};
        use haptics_runtime::vision::StereoViews;
        let frame = render(&mut self.renderer, s);
        let (left, right) = stereo_views(&frame);
        let mut est = VisionEstimate {
            frame_capture_ns: self.t_ns,
            contact_probability: p,
            flags: vision_flags::CONTACT_VALID,
            keypoints: self.renderer.project(s),
            ..Default::default()
        };
        self.t_ns += 33_000_000;
        let views = StereoViews { left, right };
        let raw = self.post.apply(&mut est, Some(&self.calibration), Some(views));
        (est.contact_probability, raw.contact_vetoed, raw.tip_height_m)
    }
}

/// `[vision.contact_geometry]` on rendered frames: a confident contact estimate with the tool
/// 12 mm above the tissue is published as no contact; at the surface it passes, and once in
/// contact the tool lifted (a pull) keeps it.
#[test]
fn a_contact_onset_above_the_tissue_is_vetoed_but_a_held_contact_is_not() {
    let mut rig = GeometryRig::new(Some(0.004), None);
    let (p, vetoed, height) = rig.publish(&scene(0.012, 0.0, 0.2), 0.9);
    assert!(vetoed && p == 0.0, "12 mm above: {p} {vetoed} {height:?}");
    let (p, vetoed, _) = rig.publish(&scene(0.0, 0.002, 0.2), 0.9);
    assert!(!vetoed && p == 0.9, "pressing: {p}");
    let (p, vetoed, height) = rig.publish(&scene(0.008, -0.003, 0.2), 0.9);
    assert!(!vetoed && p == 0.9 && height.is_some_and(|h| h > 0.004), "pulled up, held: {p} {height:?}");
}

/// `height_evidence` on rendered frames: a contact the classifier still half-holds while the
/// tool hovers above the tissue after a release ends there (the onset veto alone keeps it),
/// a confident one at the same height (a pull) and one at the surface keep their probability.
#[test]
fn a_doubtful_contact_held_while_the_tool_hovers_above_the_tissue_is_ended_by_its_height() {
    use haptics_runtime::vision::height_evidence::{HeightEvidence, HeightHinge};
    // The shape of models/results/vision_calibration_silicone.json's fit.
    let evidence = HeightEvidence::new(&[
        HeightHinge { above_mm: 2.0, weight_per_mm: -1.26, logit_weight_per_mm: 0.55 },
        HeightHinge { above_mm: 4.0, weight_per_mm: 0.02, logit_weight_per_mm: 0.11 },
    ]);
    let press = scene(0.0, 0.002, 0.2);
    let hover = scene(0.008, 0.0, 0.2);
    let pull = scene(0.008, -0.003, 0.2);
    for (evidence, hover_ends) in [(None, false), (evidence, true)] {
        let mut rig = GeometryRig::new(Some(0.0065), evidence);
        assert_eq!(rig.publish(&press, 0.9).0, 0.9, "pressing");
        let (p, vetoed, height) = rig.publish(&hover, 0.7);
        assert!(!vetoed && height.is_some_and(|h| (h - 0.008).abs() < 0.0015), "hover height {height:?}");
        assert_eq!(p < 0.5, hover_ends, "hovering 8 mm up at 0.7 after a press: published {p}");
        assert_eq!(rig.publish(&press, 0.9).0, 0.9, "pressing again");
        let (p, _, height) = rig.publish(&pull, 0.995);
        assert!(p == 0.995 && height.is_some_and(|h| h > 0.004), "pulled up, confident: {p} {height:?}");
    }
}
