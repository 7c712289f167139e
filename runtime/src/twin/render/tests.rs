use super::*;
use nalgebra::Vector3;

const SURFACE_Z_M: f64 = -0.13;

fn viewpoint() -> Viewpoint {
    Viewpoint {
        eye_m: [0.01, -0.075, -0.06],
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
        tip_rotation: rotation([0.35, 0.25, -1.0], [1.0, -0.3, 0.0]),
        jaw_rad,
        surface_z_m: SURFACE_Z_M,
        dent_center_m: [0.0, 0.0, SURFACE_Z_M],
        dent_depth_m,
        in_contact: dent_depth_m != 0.0,
    }
}

fn render(r: &mut StereoRenderer, s: &SceneState) -> (Vec<u8>, [Keypoint; STEREO_KEYPOINTS]) {
    let mut out = vec![0u8; STEREO_FRAME_BYTES];
    let kps = r.render_into(s, &mut out).expect("renders");
    (out, kps)
}

/// Writes the left view over the right view as one PNG.
fn save_png(path: &std::path::Path, frame: &[u8]) {
    let file = std::fs::File::create(path).expect("create png");
    let mut enc = png::Encoder::new(
        std::io::BufWriter::new(file),
        FRAME_WIDTH_PX,
        2 * FRAME_HEIGHT_PX,
    );
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()
        .expect("header")
        .write_image_data(frame)
        .expect("png data");
}

#[test]
fn writes_pngs_to_look_at() {
    let dir = std::env::temp_dir();
    for (look, name) in [
        (TissueLook::Silicone, "silicone"),
        (TissueLook::ChickenSkin, "chicken"),
    ] {
        let mut r = StereoRenderer::new(&viewpoint(), look, 7).expect("renderer");
        for (s, what) in [
            (scene(0.012, 0.0, 0.5), "free"),
            (scene(0.0, 0.004, 0.0), "press"),
            (scene(0.0, -0.003, 0.2), "pull"),
        ] {
            let (frame, _) = render(&mut r, &s);
            save_png(&dir.join(format!("render_check_{name}_{what}.png")), &frame);
        }
    }
}
