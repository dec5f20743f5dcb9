//! TUM RGB-D: `rgb.txt` and `depth.txt` (`timestamp filename`), `groundtruth.txt`
//! (`timestamp tx ty tz qx qy qz qw`), depth / 5000. Each colour image takes the nearest depth image
//! within `source.tum_max_dt`; its pose is interpolated between the bracketing ground-truth samples.

use dgsg_components::config::SourceConfig;
use dgsg_components::{Frame, Intrinsics};
use glam::Affine3A;
use std::path::{Path, PathBuf};

use super::read::{data_lines, parse_floats, read_color, read_depth, read_text, size_of};
use super::{FrameSource, SourceError, SourceItem};
use crate::sequence::pose_from_parts;

pub const TUM_DEPTH_SCALE: f32 = 5000.0;

/// Calibrations published with the dataset, chosen by the `freiburgN` in the folder name; the ROS default
/// otherwise.
pub fn tum_intrinsics(root: &Path) -> Intrinsics {
    let name = root.to_string_lossy();
    let (fx, fy, cx, cy) = if name.contains("freiburg1") {
        (517.3, 516.5, 318.6, 255.3)
    } else if name.contains("freiburg2") {
        (520.9, 521.0, 325.1, 249.7)
    } else if name.contains("freiburg3") {
        (535.4, 539.2, 320.1, 247.6)
    } else {
        (525.0, 525.0, 319.5, 239.5)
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
    for (line_no, line) in data_lines(&text) {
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
        out.push(Stamped { t, file: file.to_string() });
    }
    Ok(out)
}

/// Ground-truth samples; non-finite ones are kept as `None` so frames near them are skipped, not fatal.
fn read_groundtruth(path: &Path) -> Result<Vec<(f64, Option<Affine3A>)>, SourceError> {
    let text = read_text(path, "ground-truth trajectory")?;
    let mut out = Vec::new();
    for (line_no, line) in data_lines(&text) {
        let v = parse_floats(path, line_no, line)?;
        if v.len() != 8 {
            return Err(SourceError::Parse {
                path: path.to_path_buf(),
                line: line_no,
                message: format!("expected 8 fields (timestamp tx ty tz qx qy qz qw), found {}", v.len()),
            });
        }
        out.push((v[0], pose_from_parts([v[1], v[2], v[3]], [v[4], v[5], v[6], v[7]])));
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

struct Pairing {
    t: f64,
    color: PathBuf,
    depth: PathBuf,
    pose: Result<Affine3A, String>,
}

pub struct TumSource {
    root: PathBuf,
    intrinsics: Intrinsics,
    depth_scale: f32,
    pairs: Vec<Pairing>,
    next: usize,
}

impl TumSource {
    pub fn open(root: &Path, config: &SourceConfig) -> Result<Self, SourceError> {
        let colors = read_list(&root.join("rgb.txt"))?;
        let mut depths = read_list(&root.join("depth.txt"))?;
        depths.sort_by(|a, b| a.t.total_cmp(&b.t));
        let depth_t: Vec<f64> = depths.iter().map(|d| d.t).collect();
        let gt = read_groundtruth(&root.join("groundtruth.txt"))?;
        let gt_t: Vec<f64> = gt.iter().map(|g| g.0).collect();
        let max_dt = config.tum_max_dt;
        let mut pairs = Vec::new();
        for c in &colors {
            let Some(d) = nearest(&depth_t, c.t).filter(|&d| (depth_t[d] - c.t).abs() <= max_dt) else {
                continue; // an unpaired colour image is not a frame of the sequence
            };
            pairs.push(Pairing {
                t: c.t,
                color: root.join(&c.file),
                depth: root.join(&depths[d].file),
                pose: interpolate_pose(&gt, &gt_t, c.t, max_dt),
            });
        }
        Ok(Self {
            root: root.to_path_buf(),
            intrinsics: config.intrinsics.unwrap_or_else(|| tum_intrinsics(root)),
            depth_scale: config.depth_scale.unwrap_or(TUM_DEPTH_SCALE),
            pairs,
            next: 0,
        })
    }
}

/// Pose at `t` by linear interpolation of translation and slerp of rotation between the bracketing
/// samples, each within `max_dt` of `t`.
fn interpolate_pose(gt: &[(f64, Option<Affine3A>)], gt_t: &[f64], t: f64, max_dt: f64) -> Result<Affine3A, String> {
    let i = gt_t.partition_point(|&s| s < t);
    let after = gt.get(i);
    let before = i.checked_sub(1).and_then(|j| gt.get(j));
    let near = |s: &&(f64, Option<Affine3A>)| (s.0 - t).abs() <= max_dt;
    match (before.filter(near), after.filter(near)) {
        // A non-finite sample next to the frame poisons it: interpolating past it, or falling back to
        // the other side, would hand out a pose the recording does not support.
        (Some((_, None)), _) | (_, Some((_, None))) => Err("non-finite ground-truth pose".into()),
        (Some((t0, Some(p0))), Some((t1, Some(p1)))) if t1 > t0 => {
            let w = ((t - t0) / (t1 - t0)) as f32;
            let (_, r0, x0) = p0.to_scale_rotation_translation();
            let (_, r1, x1) = p1.to_scale_rotation_translation();
            Ok(Affine3A::from_rotation_translation(r0.slerp(r1, w), x0.lerp(x1, w)))
        }
        (Some((_, Some(p))), _) | (_, Some((_, Some(p)))) => Ok(*p),
        (None, None) => Err(format!("no ground-truth pose within {max_dt} s")),
    }
}

impl FrameSource for TumSource {
    fn describe(&self) -> String {
        format!("TUM RGB-D {}", self.root.display())
    }

    fn len(&self) -> usize {
        self.pairs.len()
    }

    fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    fn next_item(&mut self) -> Option<Result<SourceItem, SourceError>> {
        let index = self.next;
        let pair = self.pairs.get(index)?;
        self.next += 1;
        let pose = match &pair.pose {
            Ok(p) => *p,
            Err(reason) => return Some(Ok(SourceItem::Skipped { index, reason: reason.clone() })),
        };
        let size = size_of(&self.intrinsics);
        let frame = (|| {
            Ok(Frame {
                index,
                timestamp: pair.t,
                intrinsics: self.intrinsics,
                color: read_color(&pair.color, size, false)?,
                depth: read_depth(&pair.depth, size, self.depth_scale)?,
                world_from_camera: Some(pose),
                odometry_world_from_camera: None,
                gt_instances: None,
            })
        })();
        Some(frame.map(|f| SourceItem::Frame(Box::new(f))))
    }
}
