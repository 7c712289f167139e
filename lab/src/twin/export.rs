//! Dataset export: simulates every demonstration of a scenario and writes what a benchtop
//! recording would hold, plus exact ground truth.
//!
//! Layout of `out_dir`:
//! - `manifest.json`: scenario, split counts, label downsampling, one entry per demonstration;
//! - `demo_NNN/kinematics.csv`: the 1 kHz table (time, q, q_des, efforts, tip and setpoint
//!   positions, sensor force, ground-truth contact) with CRTK column names, written by
//!   `robot_io::replay::KinematicsCsvWriter` (so `replay` reads it back);
//! - `demo_NNN/frames.csv`: one row per 30 Hz frame: time, 16 keypoints (u, v, visible), crowd
//!   label and votes on contact-labelled frames, ground-truth and visible contact, tip position,
//!   split, viewpoint, and the image file names when rendered;
//! - `demo_NNN/images/FFFFFF_{left,right}.png`: 960×540 RGB views of the labelled frames only
//!   (the scenario's `[labels]`; by default contact frames every 45th of the first 3000 and
//!   position frames every 10th, as in the paper), or of every Nth
//!   frame on request; never all frames.
//!
//! Everything is written into a sibling temporary directory that is renamed into place at the
//! end, so a failed export leaves nothing half-written at `out_dir`.

use crate::twin::labels::{self, CrowdLabel};
use crate::twin::mechanics::{STEP_NS, Simulation, SimulationError, TwinSample};
use crate::twin::render::{RenderError, StereoRenderer};
use crate::twin::scenario::{DemoSpec, Scenario, Split, mix_seed};
use haptics_runtime::contract::{KEYPOINTS_PER_VIEW, Keypoint, STEREO_FRAME_BYTES, STEREO_KEYPOINTS, VIEW_BYTES};
use haptics_runtime::estimation::contact::sensor_in_contact;
use haptics_runtime::robot_io::replay::{KinematicsCsvWriter, RecordedSample};
use serde::Serialize;
use std::collections::BTreeSet;
use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// What to export.
#[derive(Debug, Clone, Default)]
pub struct ExportOptions {
    /// Render every Nth frame instead of the labelled frames (N ≥ 2: never all frames).
    pub image_every_nth_frame: Option<usize>,
    /// Only these demonstration ids (all when `None`).
    pub demos: Option<Vec<u32>>,
    /// Replace an existing `out_dir`.
    pub overwrite: bool,
}

/// What an export wrote.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExportSummary {
    /// The dataset directory.
    pub out_dir: PathBuf,
    /// Demonstrations written.
    pub demonstrations: usize,
    /// Frame rows written over all demonstrations.
    pub frames: usize,
    /// Stereo images rendered (each is a left and a right PNG).
    pub images: usize,
    /// Demonstrations per split.
    pub split_counts: SplitCounts,
}

/// Demonstrations per split.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct SplitCounts {
    /// Training demonstrations.
    pub train: usize,
    /// Validation demonstrations.
    pub validation: usize,
    /// Test demonstrations.
    pub test: usize,
}

/// Why an export failed; nothing is left at the destination.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The destination exists and `overwrite` is off.
    #[error("{0} already exists (pass overwrite to replace it)")]
    Exists(PathBuf),
    /// Options that cannot be honoured.
    #[error("invalid export options: {0}")]
    Options(String),
    /// A file could not be written.
    #[error("cannot write {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    /// A demonstration could not be simulated.
    #[error(transparent)]
    Simulation(#[from] SimulationError),
    /// A frame could not be rendered.
    #[error("demonstration {demo}, frame {frame}: {source}")]
    Render { demo: u32, frame: usize, source: RenderError },
    /// A PNG could not be encoded.
    #[error("cannot encode {path}: {message}")]
    Png { path: PathBuf, message: String },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ExportError + '_ {
    move |source| ExportError::Io { path: path.to_owned(), source }
}

/// One demonstration's manifest entry.
#[derive(Debug, Serialize)]
struct ManifestDemo<'a> {
    #[serde(flatten)]
    spec: &'a DemoSpec,
    dir: String,
    frames: usize,
    images: usize,
    contact_labelled_frames: usize,
}

#[derive(Debug, Serialize)]
struct Manifest<'a> {
    scenario: &'a str,
    origin: &'a str,
    seed: u64,
    look: crate::twin::scene::TissueLook,
    frame_rate_hz: u64,
    image_width_px: u32,
    image_height_px: u32,
    kinematics_rate_hz: u64,
    contact_label_stride: usize,
    contact_label_prefix_frames: usize,
    position_label_stride: usize,
    labelers: usize,
    image_every_nth_frame: Option<usize>,
    split_counts: SplitCounts,
    demonstrations: Vec<ManifestDemo<'a>>,
}

/// Simulates and writes `scenario`'s demonstrations to `out_dir`; `progress(done, total)` is
/// called after each demonstration.
pub fn export_dataset(
    scenario: &Scenario,
    out_dir: &Path,
    options: &ExportOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<ExportSummary, ExportError> {
    if options.image_every_nth_frame.is_some_and(|n| n < 2) {
        return Err(ExportError::Options("image_every_nth_frame must be at least 2".into()));
    }
    if out_dir.exists() && !options.overwrite {
        return Err(ExportError::Exists(out_dir.to_owned()));
    }
    let all = scenario.demonstrations();
    let demos: Vec<&DemoSpec> = match &options.demos {
        None => all.iter().collect(),
        Some(ids) => ids
            .iter()
            .map(|&id| {
                all.get(id as usize).ok_or_else(|| {
                    ExportError::Options(format!("demonstration {id} does not exist ({} in the scenario)", all.len()))
                })
            })
            .collect::<Result<_, _>>()?,
    };
    let name = out_dir.file_name().map_or_else(|| "dataset".into(), |n| n.to_string_lossy().into_owned());
    let tmp = out_dir.with_file_name(format!(".{name}.partial-{}", std::process::id()));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
    let result = write_all(scenario, &demos, &tmp, options, progress);
    let mut summary = match result {
        Ok(s) => s,
        Err(e) => {
            // Best effort: the error that matters is the first one.
            let _ = fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    if out_dir.exists() {
        fs::remove_dir_all(out_dir).map_err(io_err(out_dir))?;
    }
    fs::rename(&tmp, out_dir).map_err(io_err(out_dir))?;
    summary.out_dir = out_dir.to_owned();
    Ok(summary)
}

fn write_all(
    scenario: &Scenario,
    demos: &[&DemoSpec],
    dir: &Path,
    options: &ExportOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<ExportSummary, ExportError> {
    let spec = scenario.spec();
    let mut counts = SplitCounts::default();
    let mut entries = Vec::with_capacity(demos.len());
    let (mut frames, mut images) = (0, 0);
    for (i, demo) in demos.iter().enumerate() {
        match demo.split {
            Split::Train => counts.train += 1,
            Split::Validation => counts.validation += 1,
            Split::Test => counts.test += 1,
        }
        let entry = write_demo(scenario, demo, dir, options)?;
        frames += entry.frames;
        images += entry.images;
        entries.push(entry);
        progress(i + 1, demos.len());
    }
    let manifest = Manifest {
        scenario: &spec.name,
        origin: scenario.origin(),
        seed: spec.seed,
        look: spec.look,
        frame_rate_hz: labels::FRAME_RATE_HZ,
        image_width_px: haptics_runtime::contract::FRAME_WIDTH_PX,
        image_height_px: haptics_runtime::contract::FRAME_HEIGHT_PX,
        kinematics_rate_hz: 1_000_000_000 / STEP_NS,
        contact_label_stride: spec.labels.contact_stride_frames,
        contact_label_prefix_frames: spec.labels.contact_prefix_frames,
        position_label_stride: spec.labels.position_stride_frames,
        labelers: labels::LABELERS,
        image_every_nth_frame: options.image_every_nth_frame,
        split_counts: counts,
        demonstrations: entries,
    };
    let path = dir.join("manifest.json");
    let text = serde_json::to_string_pretty(&manifest)
        .map_err(|e| ExportError::Io { path: path.clone(), source: e.into() })?;
    fs::write(&path, text).map_err(io_err(&path))?;
    Ok(ExportSummary { out_dir: dir.to_owned(), demonstrations: demos.len(), frames, images, split_counts: counts })
}

/// What a frame row needs, recorded while simulating.
struct FrameRecord {
    sample: TwinSample,
    keypoints: [Keypoint; STEREO_KEYPOINTS],
    image: bool,
}

fn write_demo<'a>(
    scenario: &Scenario,
    demo: &'a DemoSpec,
    dir: &Path,
    options: &ExportOptions,
) -> Result<ManifestDemo<'a>, ExportError> {
    let spec = scenario.spec();
    let rel = format!("demo_{:03}", demo.id);
    let demo_dir = dir.join(&rel);
    let image_dir = demo_dir.join("images");
    fs::create_dir_all(&image_dir).map_err(io_err(&image_dir))?;

    let n_steps = (demo.duration_ns / STEP_NS) as usize;
    let n_frames = (0..).take_while(|&k| labels::frame_time_ns(k) < demo.duration_ns).count();
    let contact_frames: Vec<usize> = labels::contact_label_frames(&spec.labels, n_frames).collect();
    let image_frames: BTreeSet<usize> = match options.image_every_nth_frame {
        Some(n) => (0..n_frames).step_by(n).collect(),
        None => contact_frames.iter().copied().chain(labels::position_label_frames(&spec.labels, n_frames)).collect(),
    };

    let mut sim = Simulation::new(scenario, &[demo.id])?;
    let mut renderer = StereoRenderer::new(&spec.viewpoints[demo.viewpoint], spec.look, mix_seed(demo.seed, 0x7E))
        .map_err(|source| ExportError::Render { demo: demo.id, frame: 0, source })?;
    let mut pixels = vec![0u8; STEREO_FRAME_BYTES];

    let kin_path = demo_dir.join("kinematics.csv");
    let file = File::create(&kin_path).map_err(io_err(&kin_path))?;
    let mut kin = KinematicsCsvWriter::new(BufWriter::new(file)).map_err(io_err(&kin_path))?;
    let mut records: Vec<FrameRecord> = Vec::with_capacity(n_frames);
    for step in 0..n_steps {
        let s = if step == 0 { *sim.sample() } else { *sim.step() };
        kin.write(&RecordedSample {
            time_s: s.demo_t_ns as f64 * 1e-9,
            joint_pos: s.q,
            joint_pos_desired: s.q_des,
            joint_effort: s.effort,
            measured_pos_m: s.tip_pos_m,
            setpoint_pos_m: s.desired_pos_m,
            sensor_force_n: Some(s.sensor_force_n),
            contact: Some(sensor_in_contact(&s.sensor_force_n)),
            demo_id: Some(s.demo_id),
        })
        .map_err(io_err(&kin_path))?;
        // A frame is captured at the first kinematics sample at or after its time.
        while records.len() < n_frames && labels::frame_time_ns(records.len()) <= s.demo_t_ns {
            let frame = records.len();
            let scene = sim.scene();
            let image = image_frames.contains(&frame);
            let keypoints = if image {
                let kp = renderer.render_into(&scene, &mut pixels).map_err(|source| ExportError::Render {
                    demo: demo.id,
                    frame,
                    source,
                })?;
                for (view, side) in ["left", "right"].iter().enumerate() {
                    let path = image_dir.join(format!("{frame:06}_{side}.png"));
                    write_png(&path, &pixels[view * VIEW_BYTES..(view + 1) * VIEW_BYTES])?;
                }
                kp
            } else {
                renderer.project(&scene)
            };
            records.push(FrameRecord { sample: s, keypoints, image });
        }
    }
    kin.finish().and_then(|mut w| w.flush()).map_err(io_err(&kin_path))?;

    let visible: Vec<bool> = records.iter().map(|r| r.sample.in_contact).collect();
    let crowd = labels::crowd_labels(&visible, &contact_frames, mix_seed(demo.seed, 0xC20D));
    let mut crowd_at: Vec<Option<CrowdLabel>> = vec![None; records.len()];
    for (f, l) in contact_frames.iter().zip(crowd) {
        crowd_at[*f] = Some(l);
    }
    let frames_path = demo_dir.join("frames.csv");
    write_frames_csv(&frames_path, demo, &records, &crowd_at, spec.labels.position_stride_frames)?;

    Ok(ManifestDemo {
        spec: demo,
        dir: rel,
        frames: records.len(),
        images: records.iter().filter(|r| r.image).count(),
        contact_labelled_frames: contact_frames.len(),
    })
}

fn write_frames_csv(
    path: &Path,
    demo: &DemoSpec,
    records: &[FrameRecord],
    crowd: &[Option<CrowdLabel>],
    position_stride_frames: usize,
) -> Result<(), ExportError> {
    let file = File::create(path).map_err(io_err(path))?;
    let mut w = BufWriter::new(file);
    let mut header = String::from(
        "frame,time_s,demo_id,split,viewpoint,contact_gt,contact_visible,crowd_label,crowd_votes,position_label,tip_x_m,tip_y_m,tip_z_m,left_image,right_image",
    );
    for k in 0..STEREO_KEYPOINTS {
        let (view, i) = if k < KEYPOINTS_PER_VIEW { ("left", k) } else { ("right", k - KEYPOINTS_PER_VIEW) };
        header.push_str(&format!(",kp_{view}_{i}_u_px,kp_{view}_{i}_v_px,kp_{view}_{i}_visible"));
    }
    writeln!(w, "{header}").map_err(io_err(path))?;
    for (f, r) in records.iter().enumerate() {
        let s = &r.sample;
        let (label, votes) = match &crowd[f] {
            Some(l) => (l.mean.to_string(), l.votes.iter().map(|v| if *v { '1' } else { '0' }).collect::<String>()),
            None => (String::new(), String::new()),
        };
        let (left, right) = if r.image {
            (format!("images/{f:06}_left.png"), format!("images/{f:06}_right.png"))
        } else {
            (String::new(), String::new())
        };
        let mut row = format!(
            "{f},{},{},{},{},{},{},{label},{votes},{},{},{},{},{left},{right}",
            labels::frame_time_ns(f) as f64 * 1e-9,
            demo.id,
            demo.split.as_str(),
            demo.viewpoint,
            u8::from(sensor_in_contact(&s.sensor_force_n)),
            u8::from(s.in_contact),
            u8::from(f % position_stride_frames.max(1) == 0),
            s.tip_pos_m[0],
            s.tip_pos_m[1],
            s.tip_pos_m[2],
        );
        for k in &r.keypoints {
            row.push_str(&format!(",{},{},{}", k.u_px, k.v_px, u8::from(k.score > 0.5)));
        }
        writeln!(w, "{row}").map_err(io_err(path))?;
    }
    w.flush().map_err(io_err(path))
}

fn write_png(path: &Path, rgb: &[u8]) -> Result<(), ExportError> {
    let file = File::create(path).map_err(io_err(path))?;
    let mut enc = png::Encoder::new(
        BufWriter::new(file),
        haptics_runtime::contract::FRAME_WIDTH_PX,
        haptics_runtime::contract::FRAME_HEIGHT_PX,
    );
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let png_err = |e: png::EncodingError| ExportError::Png { path: path.to_owned(), message: e.to_string() };
    let mut writer = enc.write_header().map_err(png_err)?;
    writer.write_image_data(rgb).map_err(png_err)?;
    writer.finish().map_err(png_err)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmpdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("twin-export-{tag}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn exports_tables_labelled_images_and_a_manifest() {
        let scenario = Scenario::suite("realistic").unwrap();
        let root = tmpdir("ok");
        let out = root.join("ds");
        let mut calls = Vec::new();
        let opts = ExportOptions { demos: Some(vec![0, 13]), ..Default::default() };
        let summary = export_dataset(&scenario, &out, &opts, &mut |d, t| calls.push((d, t))).unwrap();
        assert_eq!(calls, [(1, 2), (2, 2)]);
        assert_eq!(summary.split_counts, SplitCounts { train: 1, validation: 0, test: 1 });
        let demos = scenario.demonstrations();
        let d0 = &demos[0];
        let n_frames = (0..).take_while(|&k| labels::frame_time_ns(k) < d0.duration_ns).count();
        // Images: the union of the contact- and position-labelled frames only.
        let l = &scenario.spec().labels;
        let expected: BTreeSet<usize> =
            labels::contact_label_frames(l, n_frames).chain(labels::position_label_frames(l, n_frames)).collect();
        let pngs = fs::read_dir(out.join("demo_000/images")).unwrap().count();
        assert_eq!(pngs, 2 * expected.len());
        assert!(pngs < 2 * n_frames);
        // The kinematics table reads back through the replay parser.
        let rec = haptics_runtime::robot_io::replay::read_kinematics_csv(&out.join("demo_000/kinematics.csv")).unwrap();
        assert_eq!(rec.len() as u64, d0.duration_ns / STEP_NS);
        let frames = fs::read_to_string(out.join("demo_000/frames.csv")).unwrap();
        let rows: Vec<&str> = frames.lines().collect();
        assert_eq!(rows.len(), n_frames + 1);
        assert_eq!(rows[0].split(',').count(), 15 + 3 * STEREO_KEYPOINTS);
        let labelled = rows[1..].iter().filter(|r| !r.split(',').nth(7).unwrap().is_empty()).count();
        assert_eq!(labelled, labels::contact_label_frames(l, n_frames).count());
        let manifest: serde_json::Value =
            serde_json::from_str(&fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
        assert_eq!(manifest["split_counts"]["test"], 1);
        assert_eq!(manifest["demonstrations"][1]["id"], 13);
        // Nothing left behind but the dataset.
        assert_eq!(fs::read_dir(&root).unwrap().count(), 1);
        // A second export refuses to overwrite unless asked.
        assert!(matches!(export_dataset(&scenario, &out, &opts, &mut |_, _| {}), Err(ExportError::Exists(_))));
        fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_failed_export_leaves_nothing_behind() {
        let scenario = Scenario::suite("silicone").unwrap();
        let root = tmpdir("fail");
        let out = root.join("ds");
        // An unknown demonstration is caught before anything is written.
        let opts = ExportOptions { demos: Some(vec![1, 999]), ..Default::default() };
        assert!(matches!(export_dataset(&scenario, &out, &opts, &mut |_, _| {}), Err(ExportError::Options(_))));
        let bad = ExportOptions { image_every_nth_frame: Some(1), ..Default::default() };
        assert!(matches!(export_dataset(&scenario, &out, &bad, &mut |_, _| {}), Err(ExportError::Options(_))));
        // A destination whose parent is a file cannot be written: an error, and nothing created.
        let opts = ExportOptions { demos: Some(vec![2]), ..Default::default() };
        let blocked = root.join("file");
        fs::write(&blocked, b"x").unwrap();
        let r = export_dataset(&scenario, &blocked.join("ds"), &opts, &mut |_, _| {});
        assert!(matches!(r, Err(ExportError::Io { .. })), "{r:?}");
        assert!(!out.exists());
        assert_eq!(fs::read_dir(&root).unwrap().count(), 1, "only the blocking file remains");
        fs::remove_dir_all(&root).unwrap();
    }
}
