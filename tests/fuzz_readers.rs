//! The four dataset readers fuzzed (issue 15, point 5): from a tiny valid fixture of each layout, one file at
//! a time is replaced by mutants of itself (see `dgsg::fuzz`), the recording is opened and every frame of
//! every session read. Whatever the bytes, the reader must not panic, every failure must be an error whose
//! message starts with the path of a file of the fixture, and every frame it yields must be usable (finite
//! poses and depth, images of the intrinsics' size).
//!
//! `DGSG_FUZZ_CASES` sets the cases per file (default below; a few thousand for a longer run) and
//! `DGSG_FUZZ_SEED` the seed. A failure prints its seed and case, which `dgsg::fuzz::mutant` replays.

mod common;

use common::*;
use dgsg::fuzz::{self, FuzzReport};
use dgsg::sources::{self, SourceItem};
use dgsg_components::Frame;
use dgsg_components::config::SourceConfig;
use std::path::{Path, PathBuf};

/// Cases per mutated file: 800 to 1 400 per reader, about a second for all four in the test profile.
const DEFAULT_CASES: u64 = 200;
const DEFAULT_SEED: u64 = 15;

/// Reads every session of the recording at `root` to its end: the frames read, or the first error.
fn read_everything(root: &Path, config: &SourceConfig) -> Result<usize, String> {
    let mut frames = 0;
    for mut session in sources::open(root, config).map_err(|e| e.to_string())? {
        while let Some(item) = session.source.next_item() {
            match item.map_err(|e| e.to_string())? {
                SourceItem::Frame(frame) => {
                    assert_usable(&frame);
                    frames += 1;
                }
                SourceItem::Skipped { reason, .. } => assert!(!reason.is_empty(), "a skip without a reason"),
            }
        }
    }
    Ok(frames)
}

/// What the engine relies on in a frame a reader hands it.
fn assert_usable(frame: &Frame) {
    let k = frame.intrinsics;
    assert!(k.is_valid(), "frame {}: invalid intrinsics {k}", frame.index);
    assert_eq!((frame.color.width, frame.color.height), (k.width, k.height), "frame {}: colour size", frame.index);
    assert_eq!((frame.depth.width, frame.depth.height), (k.width, k.height), "frame {}: depth size", frame.index);
    assert!(frame.timestamp.is_finite(), "frame {}: timestamp {}", frame.index, frame.timestamp);
    assert!(
        frame.depth.pixels.iter().all(|d| d.is_finite() && *d >= 0.0),
        "frame {}: depth not finite or negative",
        frame.index
    );
    for (what, pose) in [("pose", frame.world_from_camera), ("odometry", frame.odometry_world_from_camera)] {
        if let Some(pose) = pose {
            let m = glam::Mat4::from(pose).to_cols_array();
            assert!(m.iter().all(|v| v.is_finite()), "frame {}: {what} not finite: {pose:?}", frame.index);
        }
    }
}

/// A recording to fuzz: where it lives, the folder every error must name a file of (the recording's, or
/// the dataset folder above it for Replica), how to open it, and the files to mutate.
struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
    named_within: PathBuf,
    config: SourceConfig,
    targets: Vec<String>,
}

/// Mutates each target file of `fixture` in turn, `cases` times, restoring it afterwards.
fn fuzz_fixture(name: &str, fixture: &Fixture) -> FuzzReport {
    let frames = read_everything(&fixture.root, &fixture.config)
        .unwrap_or_else(|e| panic!("{name}: the unmutated fixture must read: {e}"));
    assert!(frames > 0, "{name}: the unmutated fixture has frames");
    let seed = fuzz::seed_from_env(DEFAULT_SEED);
    let cases = fuzz::cases_from_env(DEFAULT_CASES);
    let prefix = fixture.named_within.display().to_string();
    let mut report = FuzzReport::default();
    for (k, target) in fixture.targets.iter().enumerate() {
        let path = fixture.root.join(target);
        let valid = std::fs::read(&path).unwrap_or_else(|e| panic!("{name}: {}: {e}", path.display()));
        let check = |input: &[u8]| {
            std::fs::write(&path, input).unwrap();
            if let Err(message) = read_everything(&fixture.root, &fixture.config) {
                assert!(message.starts_with(&prefix), "the error names no file of the fixture: {message}");
            }
        };
        // Each file its own stream, so that adding a target does not change the others' cases.
        let file_seed = dgsg_components::rng::mix(&[seed, k as u64]);
        let mut file_report = if target.ends_with(".png") {
            fuzz::fuzz_cases_repaired(file_seed, cases, &valid, fuzz::repair_png_checksums, check)
        } else {
            fuzz::fuzz_cases(file_seed, cases, &valid, check)
        };
        for failure in &mut file_report.failures {
            failure.message = format!("{target}: {}", failure.message);
        }
        report.absorb(file_report);
        std::fs::write(&path, &valid).unwrap();
    }
    eprintln!("{name}: {report}");
    report
}

fn names(paths: &[&str]) -> Vec<String> {
    paths.iter().map(|p| p.to_string()).collect()
}

fn replica_cam_params() -> String {
    let k = intrinsics();
    format!(
        "{{\"camera\": {{\"w\": {}, \"h\": {}, \"fx\": {}, \"fy\": {}, \"cx\": {}, \"cy\": {}, \"scale\": 6553.5}}}}\n",
        k.width, k.height, k.fx, k.fy, k.cx, k.cy
    )
}

#[test]
fn native_sequences_survive_mutated_files() {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 2, 2);
    let fixture = Fixture {
        root: dir.path().to_path_buf(),
        named_within: dir.path().to_path_buf(),
        config: SourceConfig::default(),
        targets: names(&[
            "sequence.json",
            "sessions/map/poses.txt",
            "sessions/revisit/poses.txt",
            "sessions/revisit/odometry.txt",
            "sessions/map/color/000000.png",
            "sessions/map/depth/000000.png",
            "sessions/revisit/instance/000001.png",
        ]),
        _dir: dir,
    };
    fuzz_fixture("native", &fixture).assert_no_failures("native");
}

#[test]
fn replica_folders_survive_mutated_files() {
    let dir = tempfile::tempdir().unwrap();
    let room = dir.path().join("room0");
    write_replica(&room, 2);
    std::fs::write(dir.path().join("cam_params.json"), replica_cam_params()).unwrap();
    let fixture = Fixture {
        root: room,
        named_within: dir.path().to_path_buf(),
        // No intrinsics: they come from the mutated cam_params.json.
        config: SourceConfig::default(),
        targets: names(&["traj.txt", "../cam_params.json", "results/depth000000.png", "results/frame000001.jpg"]),
        _dir: dir,
    };
    fuzz_fixture("replica", &fixture).assert_no_failures("replica");
}

#[test]
fn scannet_exports_survive_mutated_files() {
    let dir = tempfile::tempdir().unwrap();
    write_scannet(dir.path(), 2);
    let fixture = Fixture {
        root: dir.path().to_path_buf(),
        named_within: dir.path().to_path_buf(),
        config: SourceConfig::default(),
        targets: names(&["pose/0.txt", "pose/1.txt", "intrinsic/intrinsic_depth.txt", "depth/0.png", "color/1.jpg"]),
        _dir: dir,
    };
    let mut report = fuzz_fixture("scannet", &fixture);

    // The colour camera, scaled, when the depth camera's file is missing.
    let dir = tempfile::tempdir().unwrap();
    write_scannet(dir.path(), 2);
    let k = intrinsics();
    let intrinsic = dir.path().join("intrinsic");
    std::fs::remove_file(intrinsic.join("intrinsic_depth.txt")).unwrap();
    let color_k = format!("{} 0 {} 0\n0 {} {} 0\n0 0 1 0\n0 0 0 1\n", 2.0 * k.fx, 2.0 * k.cx, 2.0 * k.fy, 2.0 * k.cy);
    std::fs::write(intrinsic.join("intrinsic_color.txt"), color_k).unwrap();
    let fixture = Fixture {
        root: dir.path().to_path_buf(),
        named_within: dir.path().to_path_buf(),
        config: SourceConfig::default(),
        targets: names(&["intrinsic/intrinsic_color.txt", "color/0.jpg"]),
        _dir: dir,
    };
    report.absorb(fuzz_fixture("scannet (colour intrinsics)", &fixture));
    report.assert_no_failures("scannet");
}

#[test]
fn tum_folders_survive_mutated_files() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("rgbd_dataset_freiburg2_xyz");
    write_tum(&root, 3);
    let depth_image = std::fs::read_to_string(root.join("depth.txt")).unwrap();
    let depth_image = depth_image.lines().nth(2).unwrap().split_whitespace().nth(1).unwrap().to_string();
    let fixture = Fixture {
        root,
        named_within: dir.path().to_path_buf(),
        // The fixture's images are smaller than the freiburg cameras'.
        config: fixture_config().source,
        targets: vec!["rgb.txt".into(), "depth.txt".into(), "groundtruth.txt".into(), depth_image],
        _dir: dir,
    };
    fuzz_fixture("tum", &fixture).assert_no_failures("tum");
}

// ---- what the fuzzer found, kept as regression cases ----

fn skip_reasons(root: &Path, config: &SourceConfig) -> Vec<(usize, String)> {
    let mut reasons = Vec::new();
    for mut session in sources::open(root, config).unwrap() {
        while let Some(item) = session.source.next_item() {
            if let SourceItem::Skipped { index, reason } = item.unwrap() {
                reasons.push((index, reason));
            }
        }
    }
    reasons
}

fn frames_of(root: &Path, config: &SourceConfig) -> Vec<Frame> {
    let mut frames = Vec::new();
    for mut session in sources::open(root, config).unwrap() {
        while let Some(item) = session.source.next_item() {
            if let SourceItem::Frame(frame) = item.unwrap() {
                frames.push(*frame);
            }
        }
    }
    frames
}

/// Native seed 17862018141149321998 case 2 (`1e308` for a translation) and Replica, ScanNet and TUM alike:
/// finite as f64 but infinite as the f32 of a pose. Such a frame is skipped with the reason.
#[test]
fn pose_values_beyond_f32_are_skipped_not_handed_out_infinite() {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 3, 0);
    replace_line(&dir.path().join("sessions/map/poses.txt"), 3, "1 0.033 1e308 0 0 0 0 0 1");
    let reasons = skip_reasons(dir.path(), &SourceConfig::default());
    assert!(reasons.len() == 1 && reasons[0].0 == 1 && reasons[0].1.contains("beyond the range of f32"), "{reasons:?}");

    let dir = tempfile::tempdir().unwrap();
    write_replica(dir.path(), 3);
    let line = row_major(&pose(1)).replacen("0.100000001", "1e39", 1);
    assert!(line.contains("1e39"), "{line}");
    replace_line(&dir.path().join("traj.txt"), 2, &line);
    let reasons = skip_reasons(dir.path(), &fixture_config().source);
    assert!(reasons.len() == 1 && reasons[0].0 == 1 && reasons[0].1.contains("beyond the range of f32"), "{reasons:?}");

    let dir = tempfile::tempdir().unwrap();
    write_scannet(dir.path(), 2);
    std::fs::write(dir.path().join("pose/1.txt"), "1 0 0 1e39\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").unwrap();
    let reasons = skip_reasons(dir.path(), &SourceConfig::default());
    assert!(reasons.len() == 1 && reasons[0].1.contains("pose/1.txt") && reasons[0].1.contains("f32"), "{reasons:?}");

    let dir = tempfile::tempdir().unwrap();
    write_tum(dir.path(), 3);
    let gt = dir.path().join("groundtruth.txt");
    let t =
        std::fs::read_to_string(&gt).unwrap().lines().nth(3).unwrap().split_whitespace().next().unwrap().to_string();
    replace_line(&gt, 4, &format!("{t} 1e308 0 0 0 0 0 1"));
    // The frames on both sides of the sample (its neighbours' poses would be interpolated through it).
    let reasons = skip_reasons(dir.path(), &fixture_config().source);
    assert_eq!(reasons.iter().map(|r| r.0).collect::<Vec<_>>(), [1, 2]);
    assert!(
        reasons.iter().all(|r| r.1.contains("groundtruth.txt:4: translation (1e308, 0.0, 0.0) beyond")),
        "{reasons:?}"
    );
}

/// Native seed 2265994175247416276 case 15: a quaternion whose squared norm overflows f32 became a NaN
/// rotation. Any norm names a rotation; this one is 90° about z.
#[test]
fn a_quaternion_of_huge_norm_is_the_rotation_it_names() {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 2, 0);
    replace_line(&dir.path().join("sessions/map/poses.txt"), 3, "1 0.033 0 0 0 0 0 1e20 1e20");
    let frames = frames_of(dir.path(), &SourceConfig::default());
    let rotation = frames[1].world_from_camera.unwrap().matrix3;
    assert!(rotation.x_axis.abs_diff_eq(glam::Vec3A::Y, 1e-6), "{rotation:?}");
    assert!(rotation.z_axis.abs_diff_eq(glam::Vec3A::Z, 1e-6), "{rotation:?}");
}

/// ScanNet seed 2265994175247416276 (depth/0.png, `DGSG_FUZZ_CASES=3000`): a depth header claiming 32×134217752
/// became the ScanNet camera's size, and resizing colour to it aborted on a 137 GB allocation. Depth is now
/// read (and its decoding bounded) before colour, and no resize may exceed the decoder's limit.
#[test]
fn a_depth_header_claiming_a_huge_image_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    write_scannet(dir.path(), 2);
    let path = dir.path().join("depth/0.png");
    let mut png = std::fs::read(&path).unwrap();
    // IHDR's height, bytes 20..24, with the chunk's checksum made to match.
    png[20..24].copy_from_slice(&0x0800_0018u32.to_be_bytes());
    fuzz::repair_png_checksums(&mut png);
    std::fs::write(&path, &png).unwrap();
    let sessions = sources::open(dir.path(), &SourceConfig::default()).unwrap();
    assert_eq!(sessions[0].source.intrinsics().height, 0x0800_0018);
    let error = read_everything(dir.path(), &SourceConfig::default()).unwrap_err();
    assert!(error.contains("depth/0.png") && error.contains("decode"), "{error}");

    let e = dgsg::sources::read::read_color(&dir.path().join("color/0.jpg"), (100_000, 100_000), true)
        .expect_err("refused")
        .to_string();
    assert!(e.contains("color/0.jpg") && e.contains("64×48") && e.contains("512 MiB"), "{e}");
}

/// TUM seed 2265994175247416276 case 733 of depth.txt: an absolute image name read a file outside the
/// recording. Names must stay inside the folder.
#[test]
fn tum_image_names_must_stay_inside_the_folder() {
    for (list, name) in [("depth.txt", "/elsewhere/1.png"), ("rgb.txt", "../other/rgb/1.png")] {
        let dir = tempfile::tempdir().unwrap();
        write_tum(dir.path(), 2);
        let path = dir.path().join(list);
        let line = std::fs::read_to_string(&path).unwrap().lines().nth(2).unwrap().to_string();
        let t = line.split_whitespace().next().unwrap().to_string();
        replace_line(&path, 3, &format!("{t} {name}"));
        let e = sources::open(dir.path(), &fixture_config().source).err().expect("refused").to_string();
        assert!(e.contains(&format!("{list}:3")) && e.contains(name) && e.contains("inside the folder"), "{e}");
    }
}
