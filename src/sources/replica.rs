//! Replica in the NICE-SLAM layout: `results/frame%06d.jpg`, `results/depth%06d.png` (depth / 6553.5),
//! `traj.txt` with one row-major camera-to-world 4×4 per line (OpenCV camera axes).
//!
//! The camera comes from NICE-SLAM's `cam_params.json`: the download keeps one in the dataset folder, next
//! to `room0/`, `office0/`, …, so a room opens as downloaded, at any resolution. A copy in the sequence
//! folder itself wins (one room re-rendered at another size). `[source.intrinsics]` and
//! `source.depth_scale` override the file; without a file the NICE-SLAM camera below is assumed.
//!
//! The frames are those `traj.txt` has a line for, and any frame `results/` has images of beyond them:
//! those have no pose and are skipped (counted, with the reason). A pose whose images are missing fails the source
//! when the frame is read, naming the image: the folder is incomplete.

use dgsg_components::Intrinsics;
use dgsg_components::config::SourceConfig;
use std::path::{Path, PathBuf};

use super::SourceError;
use super::read::{non_empty_data_lines, parse_floats, pose_from_row_major, read_text};
use super::recorded::{Entry, FrameEntry, RecordedSource};

/// The NICE-SLAM Replica camera: 1200×680, f = 600, principal point at the image centre.
pub const REPLICA_INTRINSICS: Intrinsics =
    Intrinsics { width: 1200, height: 680, fx: 600.0, fy: 600.0, cx: 599.5, cy: 339.5 };
pub const REPLICA_DEPTH_SCALE: f32 = 6553.5;
/// Replica has no timestamps; 30 Hz keeps time monotone for logging.
const FRAME_RATE: f64 = 30.0;
/// NICE-SLAM's camera file.
pub const CAM_PARAMS: &str = "cam_params.json";

/// What a `cam_params.json` holds: the camera, and its depth scale when the file gives one.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CamParams {
    pub intrinsics: Intrinsics,
    pub depth_scale: Option<f32>,
}

/// The `cam_params.json` that describes the sequence at `root`: the sequence folder's own, else the dataset
/// folder's above it; `None` when neither exists.
pub fn find_cam_params(root: &Path) -> Option<PathBuf> {
    // The parent of the resolved folder, so that `.` or a path ending in `/` still finds the dataset folder.
    let parent = match root.canonicalize() {
        Ok(resolved) => resolved.parent().map(|p| p.join(CAM_PARAMS)),
        Err(_) => Some(root.join("..").join(CAM_PARAMS)),
    };
    std::iter::once(root.join(CAM_PARAMS)).chain(parent).find(|path| path.is_file())
}

/// Reads NICE-SLAM's `{"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}` (the `camera` wrapper may be
/// left out). The six intrinsics are required, `scale` (stored depth units per metre) is optional; a
/// missing or malformed field is an error naming it.
pub fn read_cam_params(path: &Path) -> Result<CamParams, SourceError> {
    let text = read_text(path, "camera parameters")?;
    let document: serde_json::Value = serde_json::from_str(&text).map_err(|e| SourceError::Parse {
        path: path.to_path_buf(),
        line: e.line(),
        message: e.to_string(),
    })?;
    let (camera, prefix) = match document.get("camera") {
        Some(camera) => (camera, "camera."),
        None => (&document, ""),
    };
    let format_error = |field: &str, found: String, expected: &str| SourceError::Format {
        path: path.to_path_buf(),
        field: format!("{prefix}{field}"),
        found,
        expected: expected.to_string(),
    };
    if !camera.is_object() {
        let field = if prefix.is_empty() { "(document)" } else { "camera" };
        return Err(SourceError::Format {
            path: path.to_path_buf(),
            field: field.into(),
            found: shown(camera),
            expected: "an object with w, h, fx, fy, cx, cy and scale".into(),
        });
    }
    let number = |field: &str, expected: &str, accept: fn(f64) -> bool| -> Result<f64, SourceError> {
        match camera.get(field) {
            None => Err(format_error(field, "absent".into(), expected)),
            Some(value) => match value.as_f64() {
                // Checked as f32 too: a value beyond its range would become infinite.
                Some(v) if accept(v) && (v as f32).is_finite() => Ok(v),
                _ => Err(format_error(field, shown(value), expected)),
            },
        }
    };
    let size = |field: &str| -> Result<u32, SourceError> {
        let expected = "the image size in pixels, a whole number ≥ 1";
        Ok(number(field, expected, |v| (1.0..=u32::MAX as f64).contains(&v) && v.fract() == 0.0)? as u32)
    };
    let focal = |field: &str| -> Result<f32, SourceError> {
        Ok(number(field, "a focal length in pixels, a finite number > 0", |v| v > 0.0)? as f32)
    };
    let centre = |field: &str| -> Result<f32, SourceError> {
        Ok(number(field, "a principal point coordinate in pixels, a finite number", f64::is_finite)? as f32)
    };
    let intrinsics = Intrinsics {
        width: size("w")?,
        height: size("h")?,
        fx: focal("fx")?,
        fy: focal("fy")?,
        cx: centre("cx")?,
        cy: centre("cy")?,
    };
    let depth_scale = match camera.get("scale") {
        None => None,
        Some(_) => Some(number("scale", "stored depth units per metre, a finite number > 0", |v| v > 0.0)? as f32),
    };
    Ok(CamParams { intrinsics, depth_scale })
}

/// A JSON value as an error message shows it: short, whatever it holds.
fn shown(value: &serde_json::Value) -> String {
    let text = value.to_string();
    match text.char_indices().nth(40) {
        Some((cut, _)) => format!("{}…", &text[..cut]),
        None => text,
    }
}

/// The camera of a Replica folder and where each part comes from (for the source's description): the
/// configuration, then `cam_params.json`, then the NICE-SLAM default.
fn camera(root: &Path, config: &SourceConfig) -> Result<(Intrinsics, f32, String), SourceError> {
    if let (Some(intrinsics), Some(depth_scale)) = (config.intrinsics, config.depth_scale) {
        // Nothing is left to the file, so a broken one cannot stop a user who has overridden it.
        return Ok((intrinsics, depth_scale, "camera and depth scale from the configuration".into()));
    }
    let (file, origin) = match find_cam_params(root) {
        Some(path) => (read_cam_params(&path)?, path.display().to_string()),
        None => (
            CamParams { intrinsics: REPLICA_INTRINSICS, depth_scale: None },
            format!("the NICE-SLAM default (no {CAM_PARAMS})"),
        ),
    };
    let (intrinsics, intrinsics_origin) = match config.intrinsics {
        Some(k) => (k, "[source.intrinsics]".to_string()),
        None => (file.intrinsics, origin.clone()),
    };
    let (depth_scale, scale_origin) = match (config.depth_scale, file.depth_scale) {
        (Some(s), _) => (s, "source.depth_scale".to_string()),
        (None, Some(s)) => (s, origin),
        (None, None) => (REPLICA_DEPTH_SCALE, "the NICE-SLAM default".to_string()),
    };
    Ok((intrinsics, depth_scale, format!("camera from {intrinsics_origin}, depth scale from {scale_origin}")))
}

pub fn open(root: &Path, config: &SourceConfig) -> Result<RecordedSource, SourceError> {
    let (intrinsics, depth_scale, camera_origin) = camera(root, config)?;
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
        format!("Replica (NICE-SLAM layout) {} ({camera_origin})", root.display()),
        intrinsics,
        depth_scale,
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
