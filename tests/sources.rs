//! Every frame source on fixtures written here, and on bad input: each failure is an error naming the
//! file (and line), or a counted skip; never a panic.

mod common;

use common::*;
use dgsg::sources::{self, FrameSource, SourceItem, spawn_reader};
use dgsg_components::config::SourceConfig;
use dgsg_components::{FeedItem, Frame, SessionMode};
use std::path::Path;

fn source_config() -> SourceConfig {
    fixture_config().source
}

/// All items of the single-session source at `dir`.
fn read_all(dir: &Path, config: &SourceConfig) -> Result<Vec<SourceItem>, String> {
    let mut sessions = sources::open(dir, config).map_err(|e| e.to_string())?;
    assert_eq!(sessions.len(), 1);
    let source: &mut Box<dyn FrameSource> = &mut sessions[0].source;
    let mut items = Vec::new();
    while let Some(item) = source.next_item() {
        items.push(item.map_err(|e| e.to_string())?);
    }
    Ok(items)
}

fn frames(items: Vec<SourceItem>) -> Vec<Frame> {
    items
        .into_iter()
        .filter_map(|i| match i {
            SourceItem::Frame(f) => Some(*f),
            SourceItem::Skipped { .. } => None,
        })
        .collect()
}

fn assert_pose_close(frame: &Frame, i: usize) {
    let got = frame.world_from_camera.expect("pose");
    let want = pose(i);
    assert!(got.translation.abs_diff_eq(want.translation, 1e-5), "frame {i}: {got:?} vs {want:?}");
    assert!(got.matrix3.abs_diff_eq(want.matrix3, 1e-5), "frame {i}");
}

fn assert_depth_close(frame: &Frame, i: usize, unit: f32) {
    let want = depth(i, W, H);
    assert_eq!(frame.depth.pixels.len(), want.len());
    assert_eq!(frame.depth.pixels[0], 0.0, "invalid depth stays 0");
    for (g, w) in frame.depth.pixels.iter().zip(&want) {
        assert!((g - w).abs() <= unit, "depth {g} vs {w}");
    }
}

fn assert_color_close(frame: &Frame, i: usize, tolerance: i32) {
    let want = color(i, W, H);
    let mean_err: f64 = frame
        .color
        .pixels
        .iter()
        .zip(&want.pixels)
        .map(|(a, b)| (0..3).map(|c| (a[c] as i32 - b[c] as i32).abs() as f64).sum::<f64>() / 3.0)
        .sum::<f64>()
        / want.pixels.len() as f64;
    assert!(mean_err <= tolerance as f64, "mean colour error {mean_err}");
}

#[test]
fn replica_reads_poses_depth_and_colour() {
    let dir = tempfile::tempdir().unwrap();
    write_replica(dir.path(), 4);
    let frames = frames(read_all(dir.path(), &source_config()).unwrap());
    assert_eq!(frames.len(), 4);
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.index, i);
        assert_pose_close(f, i);
        assert_depth_close(f, i, 1.0 / 6553.5 + 1e-6);
        assert_color_close(f, i, 12);
        assert!(f.gt_instances.is_none());
    }
}

#[test]
fn scannet_resizes_colour_to_depth_and_reads_intrinsics() {
    let dir = tempfile::tempdir().unwrap();
    write_scannet(dir.path(), 3);
    let sessions = sources::open(dir.path(), &SourceConfig::default()).unwrap();
    assert_eq!(sessions[0].source.intrinsics(), intrinsics());
    let frames = frames(read_all(dir.path(), &SourceConfig::default()).unwrap());
    assert_eq!(frames.len(), 3);
    for (i, f) in frames.iter().enumerate() {
        assert_eq!((f.color.width, f.color.height), (W, H));
        assert_pose_close(f, i);
        assert_depth_close(f, i, 1e-3 + 1e-6);
    }
}

#[test]
fn scannet_skips_inf_poses() {
    let dir = tempfile::tempdir().unwrap();
    write_scannet(dir.path(), 3);
    std::fs::write(
        dir.path().join("pose/1.txt"),
        "-inf -inf -inf -inf\n-inf -inf -inf -inf\n-inf -inf -inf -inf\n-inf -inf -inf -inf\n",
    )
    .unwrap();
    let items = read_all(dir.path(), &SourceConfig::default()).unwrap();
    assert!(matches!(&items[1], SourceItem::Skipped { index: 1, reason } if reason.contains("pose/1.txt")));
    assert_eq!(frames(items).len(), 2);
}

#[test]
fn tum_associates_depth_and_interpolates_poses() {
    let dir = tempfile::tempdir().unwrap();
    write_tum(dir.path(), 5);
    let frames = frames(read_all(dir.path(), &source_config()).unwrap());
    assert_eq!(frames.len(), 5);
    for (i, f) in frames.iter().enumerate() {
        assert!((f.timestamp - (1000.0 + i as f64 / 30.0)).abs() < 1e-6);
        assert_pose_close(f, i);
        assert_depth_close(f, i, 1.0 / 5000.0 + 1e-6);
    }
}

#[test]
fn tum_default_intrinsics_follow_the_freiburg_camera() {
    let k = dgsg::sources::tum::tum_intrinsics(Path::new("/data/rgbd_dataset_freiburg1_desk"));
    assert_eq!((k.fx, k.fy, k.cx, k.cy), (517.3, 516.5, 318.6, 255.3));
}

#[test]
fn native_reads_sessions_in_order_with_odometry_and_instances() {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 3, 2);
    let mut sessions = sources::open(dir.path(), &SourceConfig::default()).unwrap();
    assert_eq!(
        sessions.iter().map(|s| (s.name.as_str(), s.mode)).collect::<Vec<_>>(),
        [("map", SessionMode::Mapping), ("revisit", SessionMode::Revisit)]
    );
    for (s, n) in sessions.iter_mut().zip([3, 2]) {
        let mut count = 0;
        while let Some(item) = s.source.next_item() {
            let SourceItem::Frame(f) = item.unwrap() else { panic!("no skips expected") };
            assert_pose_close(&f, count);
            assert_depth_close(&f, count, 1e-3 + 1e-6);
            assert_color_close(&f, count, 0);
            let ids = f.gt_instances.as_ref().expect("instance images");
            assert_eq!((ids.pixels[0], ids.pixels[W as usize - 1]), (1, 2));
            assert_eq!(f.odometry_world_from_camera.is_some(), s.mode == SessionMode::Revisit);
            count += 1;
        }
        assert_eq!(count, n);
    }
}

#[test]
fn source_sessions_selects_sessions_by_name_and_names_the_choices() {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 3, 2);
    let config = SourceConfig { sessions: vec!["revisit".into()], ..SourceConfig::default() };
    let sessions = sources::open(dir.path(), &config).unwrap();
    assert_eq!(sessions.iter().map(|s| s.name.as_str()).collect::<Vec<_>>(), ["revisit"]);
    let config = SourceConfig { sessions: vec!["evening".into()], ..SourceConfig::default() };
    let Err(e) = sources::open(dir.path(), &config) else { panic!("an unknown session must be an error") };
    let e = e.to_string();
    assert!(e.contains("source.sessions") && e.contains("evening") && e.contains("map, revisit"), "{e}");
}

// ---- bad input ----

fn error_of(dir: &Path, config: &SourceConfig) -> String {
    read_all(dir, config).expect_err("expected an error")
}

#[test]
fn missing_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    write_replica(dir.path(), 3);
    std::fs::remove_file(dir.path().join("results/depth000001.png")).unwrap();
    let e = error_of(dir.path(), &source_config());
    assert!(e.contains("depth000001.png") && e.contains("missing"), "{e}");

    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 2, 0);
    std::fs::remove_file(dir.path().join("sessions/map/poses.txt")).unwrap();
    let e = sources::open(dir.path(), &SourceConfig::default()).err().unwrap().to_string();
    assert!(e.contains("poses.txt") && e.contains("missing"), "{e}");

    let e = sources::open(Path::new("/definitely/not/here"), &SourceConfig::default()).err().unwrap().to_string();
    assert!(e.contains("/definitely/not/here"), "{e}");
}

#[test]
fn truncated_images_are_named() {
    let dir = tempfile::tempdir().unwrap();
    write_scannet(dir.path(), 2);
    let path = dir.path().join("depth/1.png");
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let e = error_of(dir.path(), &SourceConfig::default());
    assert!(e.contains("depth/1.png") && e.contains("decode"), "{e}");
}

#[test]
fn wrong_image_sizes_are_named() {
    let dir = tempfile::tempdir().unwrap();
    write_tum(dir.path(), 3);
    let depth_name = std::fs::read_to_string(dir.path().join("depth.txt"))
        .unwrap()
        .lines()
        .nth(3)
        .unwrap()
        .split_whitespace()
        .nth(1)
        .unwrap()
        .to_string();
    write_depth_png(&dir.path().join(&depth_name), &vec![1.0; 8 * 8], 8, 8, 5000.0);
    let e = error_of(dir.path(), &source_config());
    assert!(e.contains(&depth_name) && e.contains("8×8") && e.contains(&format!("{W}×{H}")), "{e}");

    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 2, 0);
    let path = sequence_color(dir.path(), 1);
    dgsg::sequence::write_color_png(&path, &color(1, W + 1, H)).unwrap();
    let mut sessions = sources::open(dir.path(), &SourceConfig::default()).unwrap();
    let source = &mut sessions[0].source;
    assert!(source.next_item().unwrap().is_ok());
    let e = source.next_item().unwrap().err().unwrap().to_string();
    assert!(e.contains("000001.png") && e.contains("size"), "{e}");
}

fn sequence_color(dir: &Path, i: usize) -> std::path::PathBuf {
    dgsg::sequence::frame_paths(&dir.join("sessions/map"), i).color
}

#[test]
fn eight_bit_depth_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    write_replica(dir.path(), 2);
    let path = dir.path().join("results/depth000000.png");
    image::GrayImage::new(W, H).save(&path).unwrap();
    let e = error_of(dir.path(), &source_config());
    assert!(e.contains("depth000000.png") && e.contains("16-bit"), "{e}");
}

#[test]
fn non_finite_poses_are_skipped_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    write_replica(dir.path(), 4);
    replace_line(&dir.path().join("traj.txt"), 2, &["nan"; 16].join(" "));
    let items = read_all(dir.path(), &source_config()).unwrap();
    assert_eq!(items.len(), 4);
    assert!(matches!(&items[1], SourceItem::Skipped { index: 1, .. }));
    assert_eq!(frames(items).len(), 3);

    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 3, 0);
    replace_line(&dir.path().join("sessions/map/poses.txt"), 3, "1 0.033 inf 0 0 0 0 0 1");
    let items = read_all(dir.path(), &SourceConfig::default()).unwrap();
    assert!(matches!(&items[1], SourceItem::Skipped { index: 1, .. }));

    let dir = tempfile::tempdir().unwrap();
    write_tum(dir.path(), 3);
    let gt = dir.path().join("groundtruth.txt");
    let line = std::fs::read_to_string(&gt).unwrap().lines().nth(3).unwrap().to_string();
    let t = line.split_whitespace().next().unwrap().to_string();
    replace_line(&gt, 4, &format!("{t} nan 0 0 0 0 0 1"));
    let items = read_all(dir.path(), &source_config()).unwrap();
    assert!(matches!(&items[1], SourceItem::Skipped { index: 1, reason } if reason.contains("non-finite")));
}

#[test]
fn malformed_lines_name_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    write_replica(dir.path(), 3);
    replace_line(&dir.path().join("traj.txt"), 2, "1 0 0 0 0 1 0 0");
    let e = sources::open(dir.path(), &source_config()).err().unwrap().to_string();
    assert!(e.contains("traj.txt:2") && e.contains("16 numbers"), "{e}");

    replace_line(&dir.path().join("traj.txt"), 2, &(["0.5"; 15].join(" ").replace("0.5 0.5 0.5", "0.5 x 0.5") + " 1"));
    let e = sources::open(dir.path(), &source_config()).err().unwrap().to_string();
    assert!(e.contains("traj.txt:2") && e.contains("`x`"), "{e}");

    let dir = tempfile::tempdir().unwrap();
    write_tum(dir.path(), 3);
    replace_line(&dir.path().join("rgb.txt"), 4, "oops");
    let e = sources::open(dir.path(), &source_config()).err().unwrap().to_string();
    assert!(e.contains("rgb.txt:4"), "{e}");

    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 3, 0);
    replace_line(&dir.path().join("sessions/map/poses.txt"), 2, "0 0.0 1 2 3");
    let e = sources::open(dir.path(), &SourceConfig::default()).err().unwrap().to_string();
    assert!(e.contains("poses.txt:2") && e.contains("9 fields"), "{e}");

    let dir = tempfile::tempdir().unwrap();
    write_scannet(dir.path(), 2);
    std::fs::write(dir.path().join("pose/0.txt"), "1 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").unwrap();
    let e = error_of(dir.path(), &SourceConfig::default());
    assert!(e.contains("pose/0.txt:1"), "{e}");
}

#[test]
fn bad_manifests_name_the_field() {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 2, 0);
    let path = dir.path().join("sequence.json");
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, text.replace("\"version\": 1", "\"version\": 7")).unwrap();
    let e = sources::open(dir.path(), &SourceConfig::default()).err().unwrap().to_string();
    assert!(e.contains("sequence.json") && e.contains("version") && e.contains('7'), "{e}");
    std::fs::write(&path, text.replace("\"frames\": 2", "\"frames\": \"two\"")).unwrap();
    let e = sources::open(dir.path(), &SourceConfig::default()).err().unwrap().to_string();
    assert!(e.contains("sequence.json:") && e.contains("frames") || e.contains("invalid type"), "{e}");
    std::fs::write(&path, text.replace("\"frames\": 2", "\"frames\": 5")).unwrap();
    let e = sources::open(dir.path(), &SourceConfig::default()).err().unwrap().to_string();
    assert!(e.contains("poses.txt") && e.contains("5"), "{e}");
}

#[test]
fn unknown_layouts_say_what_is_expected() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("readme.txt"), "hi").unwrap();
    let e = sources::open(dir.path(), &SourceConfig::default()).err().unwrap().to_string();
    assert!(e.contains("not a recognised source layout") && e.contains("traj.txt"), "{e}");
}

// ---- the reader thread ----

fn drain(reader: dgsg::sources::Reader) -> Vec<FeedItem> {
    let items: Vec<FeedItem> = reader.feed.receiver.iter().collect();
    reader.handle.join().unwrap();
    items
}

#[test]
fn reader_thread_applies_stride_and_limit_and_forwards_skips() {
    let dir = tempfile::tempdir().unwrap();
    write_replica(dir.path(), 7);
    replace_line(&dir.path().join("traj.txt"), 3, &["inf"; 16].join(" "));
    let mut config = source_config();
    config.stride = 2;
    config.read_ahead = 1;
    let session = sources::open(dir.path(), &config).unwrap().remove(0);
    let items = drain(spawn_reader(session.source, &config));
    let kept: Vec<usize> =
        items.iter().filter_map(|i| if let FeedItem::Frame(f) = i { Some(f.index) } else { None }).collect();
    assert_eq!(kept, [0, 4, 6]);
    assert!(items.iter().any(|i| matches!(i, FeedItem::Skipped { index: 2, .. })));

    config.stride = 1;
    config.max_frames = 2;
    let session = sources::open(dir.path(), &config).unwrap().remove(0);
    let items = drain(spawn_reader(session.source, &config));
    assert_eq!(items.iter().filter(|i| matches!(i, FeedItem::Frame(_))).count(), 2);
}

#[test]
fn reader_thread_reports_a_failing_source() {
    let dir = tempfile::tempdir().unwrap();
    write_replica(dir.path(), 3);
    std::fs::remove_file(dir.path().join("results/frame000002.jpg")).unwrap();
    let config = source_config();
    let session = sources::open(dir.path(), &config).unwrap().remove(0);
    let items = drain(spawn_reader(session.source, &config));
    match items.last().unwrap() {
        FeedItem::Failed(message) => assert!(message.contains("frame000002.jpg"), "{message}"),
        other => panic!("expected a failure, got {other:?}"),
    }
}

// ---- frames are counted, never dropped (issue 10, point 8) ----

fn skip_reason(item: &SourceItem) -> Option<(usize, &str)> {
    match item {
        SourceItem::Skipped { index, reason } => Some((*index, reason.as_str())),
        SourceItem::Frame(_) => None,
    }
}

#[test]
fn scannet_frames_missing_a_colour_image_are_skipped_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    write_scannet(dir.path(), 4);
    std::fs::remove_file(dir.path().join("color/1.jpg")).unwrap();
    std::fs::remove_file(dir.path().join("depth/2.png")).unwrap();
    let items = read_all(dir.path(), &SourceConfig::default()).unwrap();
    assert_eq!(items.len(), 4, "every frame with a pose is listed");
    let (index, reason) = skip_reason(&items[1]).expect("frame 1 is skipped");
    assert!(index == 1 && reason.contains("color/1.jpg"), "{reason}");
    let (index, reason) = skip_reason(&items[2]).expect("frame 2 is skipped");
    assert!(index == 2 && reason.contains("depth/2.png"), "{reason}");
    assert_eq!(frames(items).iter().map(|f| f.index).collect::<Vec<_>>(), [0, 3]);
}

#[test]
fn tum_colour_images_without_a_depth_image_in_reach_are_skipped_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    write_tum(dir.path(), 5);
    // Frame 2's depth image goes; its neighbours' are 28 and 38 ms away, beyond a 10 ms window.
    let depth_list = dir.path().join("depth.txt");
    let text = std::fs::read_to_string(&depth_list).unwrap();
    let kept: Vec<&str> = text.lines().enumerate().filter(|(i, _)| *i != 4).map(|(_, l)| l).collect();
    std::fs::write(&depth_list, kept.join("\n") + "\n").unwrap();
    let config = SourceConfig { tum_max_dt: 0.01, ..source_config() };
    let items = read_all(dir.path(), &config).unwrap();
    assert_eq!(items.len(), 5, "every colour image is a frame");
    let (index, reason) = skip_reason(&items[2]).expect("frame 2 is skipped");
    assert!(index == 2 && reason.contains("no depth image within") && reason.contains("0.01"), "{reason}");
    assert_eq!(frames(items).iter().map(|f| f.index).collect::<Vec<_>>(), [0, 1, 3, 4]);
}

#[test]
fn replica_images_beyond_the_trajectory_are_skipped_for_want_of_a_pose() {
    let dir = tempfile::tempdir().unwrap();
    write_replica(dir.path(), 5);
    let traj = dir.path().join("traj.txt");
    let text = std::fs::read_to_string(&traj).unwrap();
    std::fs::write(&traj, text.lines().take(3).collect::<Vec<_>>().join("\n") + "\n").unwrap();
    let items = read_all(dir.path(), &source_config()).unwrap();
    assert_eq!(items.len(), 5);
    for (i, item) in items.iter().enumerate().skip(3) {
        let (index, reason) = skip_reason(item).expect("no pose, skipped");
        assert!(index == i && reason.contains("no pose") && reason.contains("traj.txt"), "{reason}");
    }
    assert_eq!(frames(items).len(), 3);
}

#[test]
fn empty_trajectories_and_lists_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    write_replica(dir.path(), 2);
    std::fs::write(dir.path().join("traj.txt"), "# no poses\n\n").unwrap();
    let e = sources::open(dir.path(), &source_config()).err().expect("an empty traj.txt is refused").to_string();
    assert!(e.contains("traj.txt") && e.contains("no data lines"), "{e}");

    for file in ["rgb.txt", "depth.txt", "groundtruth.txt"] {
        let dir = tempfile::tempdir().unwrap();
        write_tum(dir.path(), 2);
        std::fs::write(dir.path().join(file), "# timestamp filename\n").unwrap();
        let e = sources::open(dir.path(), &source_config()).err().expect("an empty list is refused").to_string();
        assert!(e.contains(file) && e.contains("no data lines"), "{file}: {e}");
    }

    let dir = tempfile::tempdir().unwrap();
    write_scannet(dir.path(), 1);
    for file in ["color/0.jpg", "depth/0.png", "pose/0.txt"] {
        std::fs::remove_file(dir.path().join(file)).unwrap();
    }
    let e = sources::open(dir.path(), &SourceConfig::default()).err().expect("no frames is refused").to_string();
    assert!(e.contains(&dir.path().display().to_string()) && e.contains("no color/"), "{e}");
}

// ---- native sequences: poses.txt indices (point 7) ----

#[test]
fn native_pose_indices_must_be_0_1_2_in_order() {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 3, 0);
    let poses = dir.path().join("sessions/map/poses.txt");
    // Line 1 is the header comment; frame 1 is on line 3.
    let line = std::fs::read_to_string(&poses).unwrap().lines().nth(2).unwrap().to_string();
    for (index, found) in [("2", "is 2"), ("0", "is 0")] {
        replace_line(&poses, 3, &line.replacen('1', index, 1));
        let e = sources::open(dir.path(), &SourceConfig::default()).err().expect("refused").to_string();
        assert!(e.contains("poses.txt:3") && e.contains(found) && e.contains("expected 1"), "{e}");
    }

    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 2, 3);
    let odometry = dir.path().join("sessions/revisit/odometry.txt");
    let line = std::fs::read_to_string(&odometry).unwrap().lines().nth(2).unwrap().to_string();
    replace_line(&odometry, 3, &line.replacen('1', "2", 1));
    let e = sources::open(dir.path(), &SourceConfig::default()).err().expect("refused").to_string();
    assert!(e.contains("odometry.txt:3") && e.contains("is 2") && e.contains("expected 1"), "{e}");
    assert!(e.contains("poses.txt"), "{e}");
}

#[test]
fn a_zero_quaternion_is_called_a_zero_length_quaternion() {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 3, 0);
    replace_line(&dir.path().join("sessions/map/poses.txt"), 3, "1 0.033 0 0 0 0 0 0 0");
    let items = read_all(dir.path(), &SourceConfig::default()).unwrap();
    let (index, reason) = skip_reason(&items[1]).expect("skipped");
    assert!(index == 1 && reason.contains("zero-length quaternion") && !reason.contains("non-finite"), "{reason}");
    assert!(reason.contains("poses.txt:3"), "{reason}");
}

// ---- native sequences: manifests accepted but meaningless (point 9) ----

fn edit_manifest(dir: &Path, edit: impl FnOnce(&mut dgsg::sequence::SequenceManifest)) {
    let mut manifest = dgsg::sources::native::read_manifest(dir).unwrap();
    edit(&mut manifest);
    dgsg::sequence::write_manifest(dir, &manifest).unwrap();
}

/// The error opening a two-session native fixture after `edit`.
fn manifest_error(edit: impl FnOnce(&mut dgsg::sequence::SequenceManifest)) -> String {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 2, 2);
    edit_manifest(dir.path(), edit);
    sources::open(dir.path(), &SourceConfig::default()).err().expect("the manifest is refused").to_string()
}

fn assert_mentions(e: &str, parts: &[&str]) {
    assert!(e.contains("sequence.json"), "no file in: {e}");
    for p in parts {
        assert!(e.contains(p), "`{p}` missing in: {e}");
    }
}

#[test]
fn sessions_are_one_mapping_session_then_revisits_with_distinct_names() {
    let e = manifest_error(|m| m.sessions.reverse());
    assert_mentions(&e, &["sessions[0].mode", "\"revisit\"", "\"mapping\""]);
    let e = manifest_error(|m| m.sessions[1].mode = SessionMode::Mapping);
    assert_mentions(&e, &["sessions[1].mode", "\"mapping\"", "\"revisit\""]);
    let e = manifest_error(|m| m.sessions[1].name = "map".into());
    assert_mentions(&e, &["sessions[1].name", "\"map\"", "sessions[0]"]);
    let e = manifest_error(|m| m.sessions[0].frames = 0);
    assert_mentions(&e, &["sessions[0].frames", "at least 1"]);
}

#[test]
fn session_folders_and_files_must_stay_inside_the_sequence() {
    for dir in ["../../..", "/etc", "sessions/../../elsewhere", ""] {
        let e = manifest_error(|m| m.sessions[1].dir = dir.into());
        assert_mentions(&e, &["sessions[1].dir", &format!("\"{dir}\"")]);
    }
    let e = manifest_error(|m| m.scene = Some("../scene.json".into()));
    assert_mentions(&e, &["`scene`", "../scene.json"]);

    // A symbolic link out of the folder.
    let dir = tempfile::tempdir().unwrap();
    let outside = tempfile::tempdir().unwrap();
    write_native(dir.path(), 2, 2);
    std::fs::rename(dir.path().join("sessions/revisit"), outside.path().join("revisit")).unwrap();
    std::os::unix::fs::symlink(outside.path().join("revisit"), dir.path().join("sessions/revisit")).unwrap();
    let e = sources::open(dir.path(), &SourceConfig::default()).err().expect("refused").to_string();
    assert_mentions(&e, &["sessions[1].dir", "outside"]);
}

fn scene_with_objects(ids: &[u32]) -> dgsg::sequence::SceneGroundTruth {
    let object = |id: u32| dgsg::sequence::GtObject {
        id,
        name: format!("object_{id}"),
        category: "box".into(),
        role: dgsg::sequence::GtRole::Ordinary,
        aabb_min: [0.0; 3],
        aabb_max: [0.1; 3],
        parent: None,
        relation: None,
        sessions: vec!["map".into(), "revisit".into()],
        shape: None,
        color: None,
        color2: None,
        size: None,
        states: vec![],
    };
    dgsg::sequence::SceneGroundTruth {
        room_min: [0.0; 3],
        room_max: [3.0; 3],
        objects: ids.iter().map(|&id| object(id)).collect(),
        sessions: vec![],
    }
}

#[test]
fn changes_must_name_objects_of_the_scene() {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 2, 2);
    std::fs::write(dir.path().join("scene.json"), serde_json::to_string(&scene_with_objects(&[1, 2])).unwrap())
        .unwrap();
    edit_manifest(dir.path(), |m| {
        m.scene = Some("scene.json".into());
        m.sessions[1].changes =
            vec![dgsg::sequence::SceneChange::Remove { object: 2 }, dgsg::sequence::SceneChange::Remove { object: 99 }];
    });
    let e = sources::open(dir.path(), &SourceConfig::default()).err().expect("refused").to_string();
    assert_mentions(&e, &["sessions[1].changes[1].object", "99", "scene.json"]);
}

#[test]
fn corrupt_scene_and_query_files_are_refused_at_open_with_their_position() {
    for (field, file) in [("scene", "scene.json"), ("queries", "queries.json")] {
        let dir = tempfile::tempdir().unwrap();
        write_native(dir.path(), 2, 0);
        std::fs::write(dir.path().join(file), "{\n  \"objects\": [\n    {\"id\": 1,\n").unwrap();
        edit_manifest(dir.path(), |m| match field {
            "scene" => m.scene = Some(file.into()),
            _ => m.queries = Some(file.into()),
        });
        let e = sources::open(dir.path(), &SourceConfig::default()).err().expect("refused").to_string();
        assert!(e.contains(&format!("{file}:")) && e.contains("line") && e.contains("column"), "{e}");
    }
}

#[test]
fn invalid_intrinsics_are_shown_as_numbers() {
    let e = manifest_error(|m| m.sessions[0].intrinsics.fx = 0.0);
    assert_mentions(&e, &["sessions[0].intrinsics", "32×24, fx 0, fy 30"]);
    assert!(!e.contains("Intrinsics {"), "{e}");
}

// ---- recordings with zero configuration (issue 15, point 7) ----

/// NICE-SLAM's camera file; `wrapped` puts the fields inside `{"camera": …}` as the download has them.
fn cam_params(k: &dgsg_components::Intrinsics, scale: f32, wrapped: bool) -> String {
    let fields = format!(
        "\"w\": {}, \"h\": {}, \"fx\": {:.1}, \"fy\": {:.1}, \"cx\": {}, \"cy\": {}, \"scale\": {}",
        k.width, k.height, k.fx, k.fy, k.cx, k.cy, scale
    );
    if wrapped { format!("{{\"camera\": {{{fields}}}}}\n") } else { format!("{{{fields}}}\n") }
}

/// A 640×360 camera, not NICE-SLAM's 1200×680, with its depth in millimetres instead of 1/6553.5 m.
fn small_replica_camera() -> dgsg_components::Intrinsics {
    dgsg_components::Intrinsics { width: 640, height: 360, fx: 320.0, fy: 321.0, cx: 319.5, cy: 179.5 }
}

/// Opens the single-session source at `dir` and reads it; its intrinsics and frames.
fn open_and_read(dir: &Path, config: &SourceConfig) -> (dgsg_components::Intrinsics, Vec<Frame>) {
    let sessions = sources::open(dir, config).unwrap_or_else(|e| panic!("{e}"));
    let k = sessions[0].source.intrinsics();
    (k, frames(read_all(dir, config).unwrap()))
}

fn assert_depth_scale(frames: &[Frame], (w, h): (u32, u32), unit: f32) {
    for (i, f) in frames.iter().enumerate() {
        let want = depth(i, w, h);
        for (g, w) in f.depth.pixels.iter().zip(&want) {
            assert!((g - w).abs() <= unit + 1e-6, "frame {i}: depth {g} vs {w}");
        }
    }
}

#[test]
fn replica_reads_the_camera_from_cam_params_in_the_dataset_folder() {
    let dataset = tempfile::tempdir().unwrap();
    let room = dataset.path().join("room0");
    let k = small_replica_camera();
    write_replica_sized(&room, 2, (640, 360), 1000.0);
    std::fs::write(dataset.path().join("cam_params.json"), cam_params(&k, 1000.0, true)).unwrap();
    let (found, frames) = open_and_read(&room, &SourceConfig::default());
    assert_eq!(found, k);
    assert_eq!(frames.len(), 2);
    for f in &frames {
        assert_eq!(f.intrinsics, k);
        assert_eq!((f.color.width, f.color.height), (640, 360));
    }
    assert_depth_scale(&frames, (640, 360), 1e-3);
    let sessions = sources::open(&room, &SourceConfig::default()).unwrap();
    assert!(sessions[0].source.describe().contains("cam_params.json"), "{}", sessions[0].source.describe());
}

#[test]
fn replica_cam_params_in_the_sequence_folder_wins_and_needs_no_wrapper() {
    let dataset = tempfile::tempdir().unwrap();
    let room = dataset.path().join("office3");
    let k = small_replica_camera();
    write_replica_sized(&room, 2, (640, 360), 1000.0);
    // The dataset's file describes another camera; the room's own copy is the one that fits its images.
    let other = dgsg::sources::replica::REPLICA_INTRINSICS;
    std::fs::write(dataset.path().join("cam_params.json"), cam_params(&other, 6553.5, true)).unwrap();
    std::fs::write(room.join("cam_params.json"), cam_params(&k, 1000.0, false)).unwrap();
    let (found, frames) = open_and_read(&room, &SourceConfig::default());
    assert_eq!(found, k);
    assert_eq!(frames.len(), 2);
    assert_depth_scale(&frames, (640, 360), 1e-3);
}

#[test]
fn replica_configuration_overrides_cam_params_part_by_part() {
    let dataset = tempfile::tempdir().unwrap();
    let room = dataset.path().join("room0");
    write_replica(&room, 2);
    let file_camera = dgsg_components::Intrinsics { fx: 31.0, ..intrinsics() };
    std::fs::write(dataset.path().join("cam_params.json"), cam_params(&file_camera, 1000.0, true)).unwrap();

    // The depth scale overridden, the camera from the file.
    let config = SourceConfig { depth_scale: Some(6553.5), ..SourceConfig::default() };
    let (found, frames) = open_and_read(&room, &config);
    assert_eq!(found, file_camera);
    assert_depth_scale(&frames, (W, H), 1.0 / 6553.5);

    // The camera overridden, the depth scale from the file (the images hold 1/6553.5 m units, read as mm).
    let (found, frames) = open_and_read(&room, &source_config());
    assert_eq!(found, intrinsics());
    let ratio = frames[0].depth.pixels[1] / depth(0, W, H)[1];
    assert!((ratio - 6.5535).abs() < 1e-2, "depth read at the file's scale: ratio {ratio}");

    // Both overridden: the file is not needed, so even a broken one does not matter.
    std::fs::write(dataset.path().join("cam_params.json"), "{ broken").unwrap();
    let config = SourceConfig { depth_scale: Some(6553.5), ..source_config() };
    let (found, frames) = open_and_read(&room, &config);
    assert_eq!((found, frames.len()), (intrinsics(), 2));
}

#[test]
fn replica_without_cam_params_assumes_the_nice_slam_camera() {
    let dir = tempfile::tempdir().unwrap();
    let room = dir.path().join("room0");
    write_replica(&room, 1);
    let sessions = sources::open(&room, &SourceConfig::default()).unwrap();
    assert_eq!(sessions[0].source.intrinsics(), dgsg::sources::replica::REPLICA_INTRINSICS);
    let e = error_of(&room, &SourceConfig::default());
    assert!(e.contains("depth000000.png") && e.contains("1200×680") && e.contains(&format!("{W}×{H}")), "{e}");
}

#[test]
fn a_malformed_cam_params_is_an_error_naming_it_and_the_field() {
    let dataset = tempfile::tempdir().unwrap();
    let room = dataset.path().join("room0");
    write_replica(&room, 1);
    let file = dataset.path().join("cam_params.json");
    let valid = cam_params(&intrinsics(), 6553.5, true);
    for (text, parts) in [
        (valid.replace("\"fx\": 30.0", "\"fx\": \"thirty\""), &["camera.fx", "\"thirty\"", "focal length"][..]),
        (valid.replace("\"h\": 24, ", ""), &["camera.h", "absent"]),
        (valid.replace("\"w\": 32", "\"w\": 32.5"), &["camera.w", "32.5", "whole number"]),
        (valid.replace("\"w\": 32", "\"w\": -32"), &["camera.w", "-32"]),
        (valid.replace("\"fy\": 30.0", "\"fy\": 0"), &["camera.fy", "> 0"]),
        (valid.replace("\"scale\": 6553.5", "\"scale\": 1e39"), &["camera.scale", "1e+39", "> 0"]),
        (valid.replace("\"scale\": 6553.5", "\"scale\": null"), &["camera.scale", "null"]),
        ("{\"camera\": [600, 600]}".to_string(), &["`camera`", "[600,600]", "an object"]),
        ("{\"camera\": {\"w\": 32,\n".to_string(), &["cam_params.json:2", "EOF"]),
    ] {
        std::fs::write(&file, &text).unwrap();
        let e = sources::open(&room, &SourceConfig::default()).err().expect("refused").to_string();
        assert!(e.starts_with(&file.canonicalize().unwrap().display().to_string()), "{text}: {e}");
        for part in parts {
            assert!(e.contains(part), "{text}: `{part}` missing in: {e}");
        }
    }
}

#[test]
fn scannet_scales_the_colour_camera_when_the_depth_camera_file_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    write_scannet(dir.path(), 2);
    let intrinsic = dir.path().join("intrinsic");
    std::fs::remove_file(intrinsic.join("intrinsic_depth.txt")).unwrap();
    // The colour images are twice the depth images' size, and so is their camera.
    let k = intrinsics();
    let color_k = format!("{} 0 {} 0\n0 {} {} 0\n0 0 1 0\n0 0 0 1\n", 2.0 * k.fx, 2.0 * k.cx, 2.0 * k.fy, 2.0 * k.cy);
    std::fs::write(intrinsic.join("intrinsic_color.txt"), color_k).unwrap();
    let (found, frames) = open_and_read(dir.path(), &SourceConfig::default());
    assert_eq!(found, k);
    assert_eq!(frames.len(), 2);
    let sessions = sources::open(dir.path(), &SourceConfig::default()).unwrap();
    let describe = sessions[0].source.describe();
    assert!(describe.contains("intrinsic_color.txt scaled from 64×48 to the depth images' 32×24"), "{describe}");

    // The depth camera's file, when there, wins.
    let depth_k = format!("{} 0 {} 0\n0 {} {} 0\n0 0 1 0\n0 0 0 1\n", 29.0, k.cx, 29.0, k.cy);
    std::fs::write(intrinsic.join("intrinsic_depth.txt"), depth_k).unwrap();
    let (found, _) = open_and_read(dir.path(), &SourceConfig::default());
    assert_eq!((found.fx, found.fy), (29.0, 29.0));

    // Neither: an error naming the depth camera's file and the alternatives.
    std::fs::remove_file(intrinsic.join("intrinsic_depth.txt")).unwrap();
    std::fs::remove_file(intrinsic.join("intrinsic_color.txt")).unwrap();
    let e = sources::open(dir.path(), &SourceConfig::default()).err().expect("refused").to_string();
    assert!(e.contains("intrinsic/intrinsic_depth.txt: missing") && e.contains("intrinsic_color.txt"), "{e}");
    assert!(e.contains("[source.intrinsics]"), "{e}");
    // … which the configuration makes unnecessary.
    let (found, _) = open_and_read(dir.path(), &source_config());
    assert_eq!(found, intrinsics());
}

#[test]
fn tum_picks_the_freiburg_camera_by_folder_name_and_the_configuration_overrides_it() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("rgbd_dataset_freiburg2_xyz");
    write_tum(&root, 2);
    let sessions = sources::open(&root, &SourceConfig::default()).unwrap();
    let k = sessions[0].source.intrinsics();
    assert_eq!((k.width, k.height, k.fx, k.fy, k.cx, k.cy), (640, 480, 520.9, 521.0, 325.1, 249.7));
    assert!(sessions[0].source.describe().contains("freiburg2"), "{}", sessions[0].source.describe());

    // The override: the fixture's camera and another depth scale.
    let config = SourceConfig { depth_scale: Some(1000.0), ..source_config() };
    let (found, frames) = open_and_read(&root, &config);
    assert_eq!((found, frames.len()), (intrinsics(), 2));
    let ratio = frames[0].depth.pixels[1] / depth(0, W, H)[1];
    assert!((ratio - 5.0).abs() < 1e-2, "depth read at the configured scale: ratio {ratio}");
}

#[test]
fn tum_camera_names_follow_the_innermost_folder() {
    use dgsg::sources::tum::{tum_camera, tum_intrinsics};
    for (path, camera) in [
        ("/data/rgbd_dataset_freiburg1_xyz", Some(1)),
        ("/data/rgbd_dataset_freiburg2_pioneer_360/", Some(2)),
        ("/data/rgbd_dataset_freiburg3_walking_xyz_validation", Some(3)),
        ("/data/tum/fr2_desk", Some(2)),
        ("/data/freiburg1_runs/rgbd_dataset_freiburg3_long_office_household", Some(3)),
        ("/data/freiburg1_runs/evening", Some(1)),
        ("/data/my_recording", None),
        ("/data/frame_2", None),
    ] {
        assert_eq!(tum_camera(Path::new(path)), camera, "{path}");
    }
    let k = tum_intrinsics(Path::new("/data/my_recording"));
    assert_eq!((k.fx, k.fy, k.cx, k.cy), (525.0, 525.0, 319.5, 239.5));
}
