//! TUM RGB-D: `rgb.txt` and `depth.txt` (`timestamp filename`), `groundtruth.txt`
//! (`timestamp tx ty tz qx qy qz qw`), depth / 5000. Each colour image takes the nearest depth image
//! within `source.tum_max_dt`; its pose is interpolated between the bracketing ground-truth samples.
//!
//! Every line of `rgb.txt` is a frame (indexed in file order): one without a depth image or a ground-truth
//! pose within `tum_max_dt` is skipped (counted, with the reason), not dropped.

use dgsg_components::Intrinsics;
use dgsg_components::config::SourceConfig;
use glam::Affine3A;
use std::path::{Component, Path};

use super::SourceError;
use super::read::{non_empty_data_lines, parse_floats, read_text};
use super::recorded::{Entry, FrameEntry, RecordedSource};
use crate::sequence::pose_from_parts;

pub const TUM_DEPTH_SCALE: f32 = 5000.0;

/// Which of the dataset's three cameras recorded the sequence at `root`: the `freiburgN` (or `frN`, as
/// SLAM codebases abbreviate it) in the folder's name, as in `rgbd_dataset_freiburg2_xyz`. The innermost
/// folder that names one wins, so `tum/freiburg1_runs/rgbd_dataset_freiburg3_office` is a freiburg3
/// sequence; the resolved path is searched, so `.` inside a sequence folder works too.
pub fn tum_camera(root: &Path) -> Option<u8> {
    let resolved = root.canonicalize().unwrap_or_else(|_| root.to_path_buf());
    resolved.components().rev().find_map(|component| camera_in_name(&component.as_os_str().to_string_lossy()))
}

fn camera_in_name(name: &str) -> Option<u8> {
    let name = name.to_ascii_lowercase();
    let by_word = |word: &str| (1..=3u8).find(|n| word == format!("fr{n}") || word.contains(&format!("freiburg{n}")));
    name.split(|c: char| !c.is_ascii_alphanumeric()).find_map(by_word)
}

/// Calibrations published with the dataset for its three cameras ([`tum_camera`]); the ROS default
/// otherwise. All are 640×480.
pub fn tum_intrinsics(root: &Path) -> Intrinsics {
    freiburg_intrinsics(tum_camera(root))
}

fn freiburg_intrinsics(camera: Option<u8>) -> Intrinsics {
    let (fx, fy, cx, cy) = match camera {
        Some(1) => (517.3, 516.5, 318.6, 255.3),
        Some(2) => (520.9, 521.0, 325.1, 249.7),
        Some(3) => (535.4, 539.2, 320.1, 247.6),
        _ => (525.0, 525.0, 319.5, 239.5),
    };
    Intrinsics { width: 640, height: 480, fx, fy, cx, cy }
}

struct Stamped {
    t: f64,
    file: String,
}

fn read_list(path: &Path) -> Result<Vec<Stamped>, SourceError> {
    let text = read_text(path, "image list")?;
    let mut out = Vec::new();
    for (line_no, line) in non_empty_data_lines(path, &text, "one `timestamp filename` line per image")? {
        let mut parts = line.split_whitespace();
        let (Some(t), Some(file)) = (parts.next(), parts.next()) else {
            return Err(SourceError::Parse {
                path: path.to_path_buf(),
                line: line_no,
                message: "expected `timestamp filename`".into(),
            });
        };
        let t: f64 = t.parse().ok().filter(|t: &f64| t.is_finite()).ok_or_else(|| SourceError::Parse {
            path: path.to_path_buf(),
            line: line_no,
            message: format!("timestamp `{t}` is not a finite number"),
        })?;
        // TUM's lists name files relative to the folder (`rgb/1305031102.175304.png`); an absolute path or
        // `..` would read images of another recording, or any file, without a word.
        let relative = Path::new(file).components().all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
        if !relative {
            return Err(SourceError::Parse {
                path: path.to_path_buf(),
                line: line_no,
                message: format!("`{file}` is not a path inside the folder (relative, without `..`)"),
            });
        }
        out.push(Stamped { t, file: file.to_string() });
    }
    Ok(out)
}

/// A ground-truth sample: its time and pose, or why the pose is unusable (frames near it are then skipped,
/// not fatal).
type Sample = (f64, Result<Affine3A, String>);

fn read_groundtruth(path: &Path) -> Result<Vec<Sample>, SourceError> {
    let text = read_text(path, "ground-truth trajectory")?;
    let mut out = Vec::new();
    let expected = "one `timestamp tx ty tz qx qy qz qw` line per pose";
    for (line_no, line) in non_empty_data_lines(path, &text, expected)? {
        let v = parse_floats(path, line_no, line)?;
        if v.len() != 8 {
            return Err(SourceError::Parse {
                path: path.to_path_buf(),
                line: line_no,
                message: format!("expected 8 fields (timestamp tx ty tz qx qy qz qw), found {}", v.len()),
            });
        }
        if !v[0].is_finite() {
            return Err(SourceError::Parse {
                path: path.to_path_buf(),
                line: line_no,
                message: format!("timestamp `{}` is not a finite number", v[0]),
            });
        }
        let pose = pose_from_parts([v[1], v[2], v[3]], [v[4], v[5], v[6], v[7]])
            .map_err(|why| format!("groundtruth.txt:{line_no}: {why}"));
        out.push((v[0], pose));
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(out)
}

/// Index of the sample nearest `t` in a time-sorted list.
fn nearest(sorted_t: &[f64], t: f64) -> Option<usize> {
    let i = sorted_t.partition_point(|&s| s < t);
    [i.checked_sub(1), (i < sorted_t.len()).then_some(i)]
        .into_iter()
        .flatten()
        .min_by(|&a, &b| (sorted_t[a] - t).abs().total_cmp(&(sorted_t[b] - t).abs()))
}

pub fn open(root: &Path, config: &SourceConfig) -> Result<RecordedSource, SourceError> {
    let colors = read_list(&root.join("rgb.txt"))?;
    let mut depths = read_list(&root.join("depth.txt"))?;
    depths.sort_by(|a, b| a.t.total_cmp(&b.t));
    let depth_t: Vec<f64> = depths.iter().map(|d| d.t).collect();
    let gt = read_groundtruth(&root.join("groundtruth.txt"))?;
    let gt_t: Vec<f64> = gt.iter().map(|g| g.0).collect();
    let max_dt = config.tum_max_dt;
    let (intrinsics, camera_origin) = match (config.intrinsics, tum_camera(root)) {
        (Some(k), _) => (k, "[source.intrinsics]".to_string()),
        (None, Some(n)) => (freiburg_intrinsics(Some(n)), format!("the published freiburg{n} calibration")),
        (None, None) => (freiburg_intrinsics(None), "the ROS default, no freiburg1/2/3 in the folder name".to_string()),
    };
    let entries = colors
        .iter()
        .enumerate()
        .map(|(index, c)| {
            // A list is never empty here, so there is a nearest depth image.
            let d = nearest(&depth_t, c.t).unwrap_or(0);
            let dt = (depth_t[d] - c.t).abs();
            if dt > max_dt {
                let reason = format!(
                    "colour image {} at t = {:.6}: no depth image within source.tum_max_dt = {max_dt} s (the nearest is {dt:.3} s away)",
                    c.file, c.t
                );
                return Entry::Skipped { index, reason };
            }
            match interpolate_pose(&gt, &gt_t, c.t, max_dt) {
                Ok(pose) => {
                    Entry::Frame(Box::new(FrameEntry::posed(index, c.t, root.join(&c.file), root.join(&depths[d].file), pose)))
                }
                Err(reason) => Entry::Skipped { index, reason },
            }
        })
        .collect();
    Ok(RecordedSource::new(
        format!("TUM RGB-D {} (camera: {camera_origin})", root.display()),
        intrinsics,
        config.depth_scale.unwrap_or(TUM_DEPTH_SCALE),
        false,
        entries,
    ))
}

/// Pose at `t` by linear interpolation of translation and slerp of rotation between the bracketing
/// samples, each within `max_dt` of `t`.
fn interpolate_pose(gt: &[Sample], gt_t: &[f64], t: f64, max_dt: f64) -> Result<Affine3A, String> {
    let i = gt_t.partition_point(|&s| s < t);
    let after = gt.get(i);
    let before = i.checked_sub(1).and_then(|j| gt.get(j));
    let near = |s: &&Sample| (s.0 - t).abs() <= max_dt;
    match (before.filter(near), after.filter(near)) {
        // An unusable sample next to the frame poisons it: interpolating past it, or falling back to
        // the other side, would hand out a pose the recording does not support.
        (Some((_, Err(why))), _) | (_, Some((_, Err(why)))) => {
            Err(format!("ground-truth pose next to t = {t:.6} is unusable ({why})"))
        }
        (Some((t0, Ok(p0))), Some((t1, Ok(p1)))) if t1 > t0 => {
            let w = ((t - t0) / (t1 - t0)) as f32;
            let (_, r0, x0) = p0.to_scale_rotation_translation();
            let (_, r1, x1) = p1.to_scale_rotation_translation();
            Ok(Affine3A::from_rotation_translation(r0.slerp(r1, w), x0.lerp(x1, w)))
        }
        (Some((_, Ok(p))), _) | (_, Some((_, Ok(p)))) => Ok(*p),
        (None, None) => Err(format!("no ground-truth pose within source.tum_max_dt = {max_dt} s of t = {t:.6}")),
    }
}
