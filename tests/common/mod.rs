//! Fixtures the tests write themselves: tiny recordings in every supported layout.
#![allow(dead_code)]

pub mod loopback;

use dgsg::sequence::{self, SequenceManifest, SessionInfo};
use dgsg_components::image::ColorImage;
use dgsg_components::{Config, Intrinsics, SessionMode};
use glam::{Affine3A, Quat, Vec3};
use std::path::Path;

pub const W: u32 = 32;
pub const H: u32 = 24;

pub fn intrinsics() -> Intrinsics {
    Intrinsics { width: W, height: H, fx: 30.0, fy: 30.0, cx: W as f32 / 2.0, cy: H as f32 / 2.0 }
}

/// A config whose source intrinsics match the fixtures (Replica and TUM carry none of their own).
pub fn fixture_config() -> Config {
    let mut c = Config::default();
    c.source.intrinsics = Some(intrinsics());
    c
}

/// Frame `i`'s pose: a slow translation along x with a small yaw, so every frame differs.
pub fn pose(i: usize) -> Affine3A {
    Affine3A::from_rotation_translation(Quat::from_rotation_z(0.05 * i as f32), Vec3::new(0.1 * i as f32, 0.2, 1.5))
}

pub fn color(i: usize, w: u32, h: u32) -> ColorImage {
    let pixels = (0..h)
        .flat_map(|y| (0..w).map(move |x| [(x * 7 + i as u32 * 13) as u8, (y * 9) as u8, (128 + i * 5) as u8]))
        .collect();
    ColorImage { width: w, height: h, pixels }
}

/// Depth in metres; tests compare within one stored unit. Pixel (0, 0) is invalid (0).
pub fn depth(i: usize, w: u32, h: u32) -> Vec<f32> {
    (0..h)
        .flat_map(|y| {
            (0..w).map(
                move |x| if x == 0 && y == 0 { 0.0 } else { 1.0 + 0.01 * x as f32 + 0.1 * i as f32 + 0.005 * y as f32 },
            )
        })
        .collect()
}

pub fn row_major(p: &Affine3A) -> String {
    let m = glam::Mat4::from(*p).transpose().to_cols_array();
    m.iter().map(|v| format!("{v:.9}")).collect::<Vec<_>>().join(" ")
}

pub fn write_color_jpg(path: &Path, image: &ColorImage) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let flat: Vec<u8> = image.pixels.iter().flatten().copied().collect();
    let buffer = image::RgbImage::from_raw(image.width, image.height, flat).unwrap();
    buffer.save_with_format(path, image::ImageFormat::Jpeg).unwrap();
}

pub fn write_depth_png(path: &Path, depth: &[f32], w: u32, h: u32, scale: f32) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    sequence::write_u16_png(path, w, h, &sequence::depth_to_units(depth, scale)).unwrap();
}

/// Replica (NICE-SLAM layout) with `n` frames.
pub fn write_replica(dir: &Path, n: usize) {
    write_replica_sized(dir, n, (W, H), 6553.5);
}

/// Replica (NICE-SLAM layout) with `n` frames of `width`×`height`, depth stored at `depth_scale` units per
/// metre.
pub fn write_replica_sized(dir: &Path, n: usize, (width, height): (u32, u32), depth_scale: f32) {
    let results = dir.join("results");
    let mut traj = String::new();
    for i in 0..n {
        write_color_jpg(&results.join(format!("frame{i:06}.jpg")), &color(i, width, height));
        let depth = depth(i, width, height);
        write_depth_png(&results.join(format!("depth{i:06}.png")), &depth, width, height, depth_scale);
        traj.push_str(&row_major(&pose(i)));
        traj.push('\n');
    }
    std::fs::write(dir.join("traj.txt"), traj).unwrap();
}

/// ScanNet export with `n` frames; colour at twice the depth resolution, as real exports have.
pub fn write_scannet(dir: &Path, n: usize) {
    for i in 0..n {
        write_color_jpg(&dir.join("color").join(format!("{i}.jpg")), &color(i, W * 2, H * 2));
        write_depth_png(&dir.join("depth").join(format!("{i}.png")), &depth(i, W, H), W, H, 1000.0);
        write_scannet_pose(dir, i, &pose(i));
    }
    write_scannet_intrinsics(dir, &intrinsics());
}

/// A ScanNet export's `pose/{i}.txt`: the camera-to-world pose as four rows.
pub fn write_scannet_pose(dir: &Path, i: usize, pose: &Affine3A) {
    let m = glam::Mat4::from(*pose).transpose().to_cols_array();
    let rows: Vec<String> =
        m.chunks(4).map(|r| r.iter().map(|v| format!("{v:.9}")).collect::<Vec<_>>().join(" ")).collect();
    std::fs::create_dir_all(dir.join("pose")).unwrap();
    std::fs::write(dir.join("pose").join(format!("{i}.txt")), rows.join("\n") + "\n").unwrap();
}

/// A ScanNet export's depth camera, `intrinsic/intrinsic_depth.txt`.
pub fn write_scannet_intrinsics(dir: &Path, k: &Intrinsics) {
    std::fs::create_dir_all(dir.join("intrinsic")).unwrap();
    std::fs::write(
        dir.join("intrinsic/intrinsic_depth.txt"),
        format!("{} 0 {} 0\n0 {} {} 0\n0 0 1 0\n0 0 0 1\n", k.fx, k.cx, k.fy, k.cy),
    )
    .unwrap();
}

/// The tools scripts/setup.sh installs, from the environment variables `vars`; `None`, after saying so, when
/// any is unset (scripts/test.sh sources them all), so that the test needing them passes as skipped.
pub fn tools<const N: usize>(vars: [&str; N], purpose: &str) -> Option<[std::ffi::OsString; N]> {
    let values = vars.map(std::env::var_os);
    if values.iter().any(Option::is_none) {
        eprintln!(
            "skipping: {} must be set {purpose} (scripts/setup.sh writes them to ~/.cache/dgsg/tools/env.sh; \
             scripts/test.sh sources it)",
            vars.join(", ")
        );
        return None;
    }
    Some(values.map(Option::unwrap))
}

/// scripts/make_test_models.py run by `python` into a new temporary folder.
pub fn make_test_models(python: &std::ffi::OsStr) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/make_test_models.py");
    let run = std::process::Command::new(python).arg(&script).arg(dir.path()).output().expect("run DGSG_PYTHON");
    assert_script_ran(python, &script, &run);
    dir
}

/// Fails the test with the script's stderr when `python script` did not succeed.
pub fn assert_script_ran(python: &std::ffi::OsStr, script: &Path, run: &std::process::Output) {
    assert!(
        run.status.success(),
        "{} {} failed: {}",
        python.to_string_lossy(),
        script.display(),
        String::from_utf8_lossy(&run.stderr)
    );
}

/// TUM RGB-D with `n` frames at 30 Hz, depth 5 ms after colour, ground truth at 100 Hz.
pub fn write_tum(dir: &Path, n: usize) {
    let mut rgb = String::from("# color images\n# timestamp filename\n");
    let mut dep = String::from("# depth maps\n# timestamp filename\n");
    for i in 0..n {
        let t = 1000.0 + i as f64 / 30.0;
        write_color_jpg(&dir.join(format!("rgb/{t:.6}.png")).with_extension("jpg"), &color(i, W, H));
        write_depth_png(&dir.join(format!("depth/{:.6}.png", t + 0.005)), &depth(i, W, H), W, H, 5000.0);
        rgb.push_str(&format!("{t:.6} rgb/{t:.6}.jpg\n"));
        dep.push_str(&format!("{:.6} depth/{:.6}.png\n", t + 0.005, t + 0.005));
    }
    let mut gt = String::from("# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n");
    // Ground truth is the same pose path sampled on its own clock; frame i's pose is at t_i exactly.
    for i in 0..n {
        let t = 1000.0 + i as f64 / 30.0;
        let (_, q, x) = pose(i).to_scale_rotation_translation();
        gt.push_str(&format!("{t:.6} {} {} {} {} {} {} {}\n", x.x, x.y, x.z, q.x, q.y, q.z, q.w));
    }
    std::fs::write(dir.join("rgb.txt"), rgb).unwrap();
    std::fs::write(dir.join("depth.txt"), dep).unwrap();
    std::fs::write(dir.join("groundtruth.txt"), gt).unwrap();
}

/// A native sequence: a mapping session of `n_map` frames and a revisit of `n_revisit` frames with an
/// odometry prior and instance images.
pub fn write_native(dir: &Path, n_map: usize, n_revisit: usize) {
    let k = intrinsics();
    let mut sessions = Vec::new();
    for (name, mode, n) in [("map", SessionMode::Mapping, n_map), ("revisit", SessionMode::Revisit, n_revisit)] {
        if n == 0 {
            continue;
        }
        let session_dir = dir.join("sessions").join(name);
        let mut poses = Vec::new();
        let mut odometry = Vec::new();
        for i in 0..n {
            let paths = sequence::frame_paths(&session_dir, i);
            sequence::write_color_png(&paths.color, &color(i, W, H)).unwrap();
            write_depth_png(&paths.depth, &depth(i, W, H), W, H, 1000.0);
            let ids: Vec<u16> = (0..W * H).map(|p| if p % W < W / 2 { 1 } else { 2 }).collect();
            sequence::write_u16_png(&paths.instance, W, H, &ids).unwrap();
            poses.push((i, i as f64 / 30.0, pose(i)));
            odometry.push((i, i as f64 / 30.0, Affine3A::from_translation(Vec3::new(0.01, 0.0, 0.0)) * pose(i)));
        }
        sequence::write_poses(&session_dir.join("poses.txt"), &poses).unwrap();
        let has_odometry = mode == SessionMode::Revisit;
        if has_odometry {
            sequence::write_poses(&session_dir.join("odometry.txt"), &odometry).unwrap();
        }
        sessions.push(SessionInfo {
            name: name.into(),
            mode,
            dir: format!("sessions/{name}"),
            intrinsics: k,
            frames: n,
            has_instances: true,
            has_odometry,
            changes: vec![],
        });
    }
    let manifest = SequenceManifest {
        format: sequence::FORMAT_NAME.into(),
        version: sequence::FORMAT_VERSION,
        name: "fixture".into(),
        depth_scale: 1000.0,
        sessions,
        scene: None,
        queries: None,
    };
    sequence::write_manifest(dir, &manifest).unwrap();
}

/// Replaces a line of a text file (1-based).
pub fn replace_line(path: &Path, line: usize, text: &str) {
    let content = std::fs::read_to_string(path).unwrap();
    let mut lines: Vec<String> = content.lines().map(str::to_string).collect();
    lines[line - 1] = text.to_string();
    std::fs::write(path, lines.join("\n") + "\n").unwrap();
}

/// A frame of an analytic scene seen from (x0, 0, 0) looking along +z: `pixel(rx, ry)` gives, for the ray
/// through normalized image coordinates (rx, ry), its depth, ground-truth id and colour. Ids are kept
/// only `with_ids`.
pub fn ray_frame(
    index: usize,
    k: Intrinsics,
    x0: f32,
    with_ids: bool,
    pixel: impl Fn(f32, f32) -> (f32, u16, [u8; 3]),
) -> dgsg_components::Frame {
    let (mut depth, mut ids, mut color) = (Vec::new(), Vec::new(), Vec::new());
    for y in 0..k.height {
        for x in 0..k.width {
            let (d, id, c) = pixel((x as f32 + 0.5 - k.cx) / k.fx, (y as f32 + 0.5 - k.cy) / k.fy);
            depth.push(d);
            ids.push(id);
            color.push(c);
        }
    }
    fn image<T>(k: &Intrinsics, pixels: Vec<T>) -> dgsg_components::Image<T> {
        dgsg_components::Image::from_pixels(k.width, k.height, pixels).unwrap()
    }
    dgsg_components::Frame {
        index,
        timestamp: index as f64,
        intrinsics: k,
        color: image(&k, color),
        depth: image(&k, depth),
        world_from_camera: Some(Affine3A::from_translation(Vec3::new(x0, 0.0, 0.0))),
        odometry_world_from_camera: None,
        gt_instances: with_ids.then(|| image(&k, ids)),
    }
}

/// Generates the committed `scenarios/<name>.toml` into `dir/seq`, mapping session only, with every
/// perception noise rate set to zero when `noise_free`.
pub fn generate_mapping_session(name: &str, dir: &Path, noise_free: bool) -> std::path::PathBuf {
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("scenarios/{name}.toml"));
    let mut text = std::fs::read_to_string(&file).unwrap();
    if noise_free {
        for key in
            ["miss_rate", "boundary_px", "split_rate", "merge_rate", "false_positives_per_frame", "feature_noise"]
        {
            let start = text.find(&format!("\n{key} = ")).unwrap_or_else(|| panic!("{name}: no {key}")) + 1;
            let end = start + text[start..].find('\n').unwrap();
            text.replace_range(start..end, &format!("{key} = 0"));
        }
    }
    std::fs::create_dir_all(dir).unwrap();
    let toml = dir.join(format!("{name}.toml"));
    std::fs::write(&toml, text).unwrap();
    let out = dir.join("seq");
    dgsg::scenario::write::generate_file(&toml, &out, false).unwrap();
    let mut manifest = dgsg::sources::native::read_manifest(&out).unwrap();
    manifest.sessions.truncate(1);
    dgsg::sequence::write_manifest(&out, &manifest).unwrap();
    out
}

/// A perception stand-in: two observations per frame, the left and right halves of the image.
pub fn halves(mut current: bevy_ecs::system::ResMut<dgsg_components::CurrentFrame>) {
    let Some(frame) = current.frame.as_ref() else {
        return;
    };
    let (w, h) = (frame.color.width, frame.color.height);
    current.observations = (0..2u32)
        .map(|side| {
            let pixels = (0..w * h).map(|p| (p % w < w / 2) == (side == 0)).collect();
            let mask = dgsg_components::Image::from_pixels(w, h, pixels).unwrap();
            let area = mask.pixels.iter().filter(|m| **m).count() as u32;
            dgsg_components::Observation {
                bbox: [side * w / 2, 0, (side + 1) * w / 2, h],
                mask,
                area,
                feature: vec![1.0, 0.0],
                score: 0.9,
                label: Some(["chair", "table"][side as usize].into()),
            }
        })
        .collect();
}

/// A native sequence of one mapping session holding `frames` as they are (their poses, colour and depth).
pub fn write_native_frames(dir: &Path, frames: &[dgsg_components::Frame]) {
    let session_dir = dir.join("sessions").join("map");
    let mut poses = Vec::new();
    for (i, frame) in frames.iter().enumerate() {
        let paths = sequence::frame_paths(&session_dir, i);
        sequence::write_color_png(&paths.color, &frame.color).unwrap();
        write_depth_png(&paths.depth, &frame.depth.pixels, frame.depth.width, frame.depth.height, 1000.0);
        poses.push((i, i as f64 / 30.0, frame.world_from_camera.unwrap()));
    }
    sequence::write_poses(&session_dir.join("poses.txt"), &poses).unwrap();
    let manifest = SequenceManifest {
        format: sequence::FORMAT_NAME.into(),
        version: sequence::FORMAT_VERSION,
        name: "frames".into(),
        depth_scale: 1000.0,
        sessions: vec![SessionInfo {
            name: "map".into(),
            mode: SessionMode::Mapping,
            dir: "sessions/map".into(),
            intrinsics: frames[0].intrinsics,
            frames: frames.len(),
            has_instances: false,
            has_odometry: false,
            changes: vec![],
        }],
        scene: None,
        queries: None,
    };
    sequence::write_manifest(dir, &manifest).unwrap();
}

/// Generates the committed `scenarios/tiny.toml` (default noise, every session) into `dir/tiny`.
pub fn generate_tiny(dir: &Path) -> std::path::PathBuf {
    let toml = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/tiny.toml");
    let seq = dir.join("tiny");
    dgsg::scenario::write::generate_file(&toml, &seq, false).unwrap();
    seq
}

/// The default pipeline under `config` with the scenario oracle of the dgsg sequence `source`.
pub fn engine_with_oracle(config: Config, source: &Path) -> dgsg::engine::Engine {
    let mut engine = dgsg::engine::Engine::new(config);
    assert!(dgsg::oracle::install_oracle(&mut engine, source).unwrap());
    engine
}

/// An engine with the scenario oracle that replayed only the mapping session of `options.source` under
/// `config`, and the replay's report.
pub fn map_with_oracle(
    mut config: Config,
    options: &dgsg::run::RunOptions,
) -> (dgsg::engine::Engine, dgsg::run::RunReport) {
    config.source.sessions = vec!["mapping".into()];
    let mut engine = engine_with_oracle(config, &options.source);
    let report = dgsg::run::replay(&mut engine, options).unwrap();
    (engine, report)
}

/// Every file under `root` with its bytes, by path relative to `root`.
pub fn files_under(root: &Path) -> std::collections::BTreeMap<std::path::PathBuf, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                out.insert(path.strip_prefix(root).unwrap().to_path_buf(), std::fs::read(&path).unwrap());
            }
        }
    }
    out
}

/// `cp -r from to`.
pub fn copy_dir(from: &Path, to: &Path) {
    assert!(std::process::Command::new("cp").arg("-r").arg(from).arg(to).status().unwrap().success());
}

/// Runs the Rerun CLI (`DGSG_RERUN_CLI`, else `rerun` on PATH; scripts/setup.sh installs it) with `args`.
pub fn rerun_cli(args: &[&str]) -> std::process::Output {
    let cli = std::env::var("DGSG_RERUN_CLI").unwrap_or_else(|_| "rerun".into());
    std::process::Command::new(&cli).args(args).env("RERUN_ANALYTICS", "false").output().unwrap_or_else(|e| {
        panic!("cannot run the Rerun CLI `{cli}` ({e}); run scripts/setup.sh or set DGSG_RERUN_CLI")
    })
}

/// `rerun rrd print -vv` of a recording, which must succeed.
pub fn rrd_print(rrd: &Path) -> String {
    let print = rerun_cli(&["rrd", "print", "-vv", rrd.to_str().unwrap()]);
    assert!(print.status.success(), "{}", String::from_utf8_lossy(&print.stderr));
    String::from_utf8_lossy(&print.stdout).into_owned()
}
