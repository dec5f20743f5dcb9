//! Replica in the NICE-SLAM layout: `results/frame%06d.jpg`, `results/depth%06d.png` (depth / 6553.5),
//! `traj.txt` with one row-major camera-to-world 4×4 per line (OpenCV camera axes).
//!
//! The frames are those `traj.txt` has a line for, and any frame `results/` has images of beyond them:
//! those have no pose and are skipped (counted, with the reason). A pose whose images are missing fails the source
//! when the frame is read, naming the image: the folder is incomplete.

use dgsg_components::Intrinsics;
use dgsg_components::config::SourceConfig;
use std::path::Path;

use super::SourceError;
use super::read::{non_empty_data_lines, parse_floats, pose_from_row_major, read_text};
use super::recorded::{Entry, FrameEntry, RecordedSource};

/// The NICE-SLAM Replica camera: 1200×680, f = 600, principal point at the image centre.
pub const REPLICA_INTRINSICS: Intrinsics =
    Intrinsics { width: 1200, height: 680, fx: 600.0, fy: 600.0, cx: 599.5, cy: 339.5 };
pub const REPLICA_DEPTH_SCALE: f32 = 6553.5;
/// Replica has no timestamps; 30 Hz keeps time monotone for logging.
const FRAME_RATE: f64 = 30.0;

pub fn open(root: &Path, config: &SourceConfig) -> Result<RecordedSource, SourceError> {
    let traj = root.join("traj.txt");
    let poses = read_trajectory(&traj)?;
    let results = root.join("results");
    let unposed: Vec<usize> = image_indices(&results)?.into_iter().filter(|&i| i >= poses.len()).collect();
    let mut entries: Vec<Entry> = poses
        .iter()
        .enumerate()
        .map(|(index, (line, pose))| match pose {
            Ok(pose) => Entry::Frame(Box::new(FrameEntry::posed(
                index,
                index as f64 / FRAME_RATE,
                results.join(format!("frame{index:06}.jpg")),
                results.join(format!("depth{index:06}.png")),
                *pose,
            ))),
            Err(why) => Entry::Skipped { index, reason: format!("traj.txt:{line}: {why}") },
        })
        .collect();
    entries.extend(unposed.into_iter().map(|index| Entry::Skipped {
        index,
        reason: format!("no pose: results/ has images of frame {index}, traj.txt only {} poses", poses.len()),
    }));
    Ok(RecordedSource::new(
        format!("Replica (NICE-SLAM layout) {}", root.display()),
        config.intrinsics.unwrap_or(REPLICA_INTRINSICS),
        config.depth_scale.unwrap_or(REPLICA_DEPTH_SCALE),
        false,
        entries,
    ))
}

/// A line of `traj.txt`: its number, and its pose or why the pose is unusable.
type TrajectoryLine = (usize, Result<glam::Affine3A, String>);

/// The poses of `traj.txt` with their line numbers.
fn read_trajectory(traj: &Path) -> Result<Vec<TrajectoryLine>, SourceError> {
    let text = read_text(traj, "trajectory")?;
    let lines = non_empty_data_lines(traj, &text, "one row-major 4×4 camera-to-world pose per frame and line")?;
    let mut poses = Vec::with_capacity(lines.len());
    for (line_no, line) in lines {
        let v = parse_floats(traj, line_no, line)?;
        if v.len() != 16 {
            return Err(SourceError::Parse {
                path: traj.to_path_buf(),
                line: line_no,
                message: format!("expected 16 numbers (a row-major 4×4 pose), found {}", v.len()),
            });
        }
        poses.push((line_no, pose_from_row_major(&v)));
    }
    Ok(poses)
}

/// The frame indices `results/` has a `frame%06d.jpg` or `depth%06d.png` of, in order.
fn image_indices(results: &Path) -> Result<std::collections::BTreeSet<usize>, SourceError> {
    let entries = std::fs::read_dir(results).map_err(|error| SourceError::Io { path: results.to_path_buf(), error })?;
    Ok(entries
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter_map(|name| {
            let digits = name
                .strip_prefix("frame")
                .and_then(|n| n.strip_suffix(".jpg"))
                .or_else(|| name.strip_prefix("depth").and_then(|n| n.strip_suffix(".png")))?;
            digits.parse::<usize>().ok()
        })
        .collect())
}
