//! Reader of the native recorded-sequence format (docs/FORMATS.md).

use dgsg_components::config::SourceConfig;
use dgsg_components::{Frame, Intrinsics};
use glam::Affine3A;
use std::path::{Path, PathBuf};

use super::read::{data_lines, parse_floats, read_color, read_depth, read_labels, read_text, size_of};
use super::{FrameSource, Session, SourceError, SourceItem};
use crate::sequence::{
    FORMAT_NAME, FORMAT_VERSION, MANIFEST, SequenceManifest, SessionInfo, frame_paths, pose_from_parts,
};

/// Reads and checks `sequence.json`.
pub fn read_manifest(root: &Path) -> Result<SequenceManifest, SourceError> {
    let path = root.join(MANIFEST);
    let text = read_text(&path, "sequence manifest")?;
    let manifest: SequenceManifest = serde_json::from_str(&text).map_err(|e| SourceError::Parse {
        path: path.clone(),
        line: e.line(),
        message: e.to_string(),
    })?;
    let field_error = |field: &str, found: String, expected: &str| SourceError::Format {
        path: path.clone(),
        field: field.to_string(),
        found,
        expected: expected.to_string(),
    };
    if manifest.format != FORMAT_NAME {
        return Err(field_error("format", format!("\"{}\"", manifest.format), &format!("\"{FORMAT_NAME}\"")));
    }
    if manifest.version != FORMAT_VERSION {
        return Err(field_error("version", manifest.version.to_string(), &FORMAT_VERSION.to_string()));
    }
    if !(manifest.depth_scale.is_finite() && manifest.depth_scale > 0.0) {
        return Err(field_error("depth_scale", manifest.depth_scale.to_string(), "a finite number > 0"));
    }
    if manifest.sessions.is_empty() {
        return Err(field_error("sessions", "empty".into(), "at least one session"));
    }
    for (i, s) in manifest.sessions.iter().enumerate() {
        if !s.intrinsics.is_valid() {
            return Err(field_error(
                &format!("sessions[{i}].intrinsics"),
                format!("{:?}", s.intrinsics),
                "positive size and focal lengths",
            ));
        }
    }
    Ok(manifest)
}

pub fn open_sessions(root: &Path, config: &SourceConfig) -> Result<Vec<Session>, SourceError> {
    let manifest = read_manifest(root)?;
    let depth_scale = config.depth_scale.unwrap_or(manifest.depth_scale);
    manifest
        .sessions
        .iter()
        .map(|info| {
            let source = NativeSource::open(root, &manifest.name, info, depth_scale, config.intrinsics)?;
            Ok(Session { name: info.name.clone(), mode: info.mode, source: Box::new(source) })
        })
        .collect()
}

struct PoseRow {
    index: usize,
    timestamp: f64,
    pose: Option<Affine3A>,
}

/// Parses `poses.txt` or `odometry.txt`: `index timestamp tx ty tz qx qy qz qw` per line. A malformed line
/// is an error; a non-finite or zero-norm pose is kept as `None` (the frame is then skipped).
fn read_pose_rows(path: &Path) -> Result<Vec<PoseRow>, SourceError> {
    let text = read_text(path, "pose file")?;
    let mut rows = Vec::new();
    for (line_no, line) in data_lines(&text) {
        let v = parse_floats(path, line_no, line)?;
        if v.len() != 9 {
            return Err(SourceError::Parse {
                path: path.to_path_buf(),
                line: line_no,
                message: format!("expected 9 fields (index timestamp tx ty tz qx qy qz qw), found {}", v.len()),
            });
        }
        if !(v[0] >= 0.0 && v[0].fract() == 0.0) {
            return Err(SourceError::Parse {
                path: path.to_path_buf(),
                line: line_no,
                message: format!("frame index `{}` is not a non-negative integer", v[0]),
            });
        }
        rows.push(PoseRow {
            index: v[0] as usize,
            timestamp: v[1],
            pose: pose_from_parts([v[2], v[3], v[4]], [v[5], v[6], v[7], v[8]]),
        });
    }
    Ok(rows)
}

pub struct NativeSource {
    describe: String,
    dir: PathBuf,
    intrinsics: Intrinsics,
    depth_scale: f32,
    has_instances: bool,
    poses: Vec<PoseRow>,
    odometry: Option<Vec<PoseRow>>,
    next: usize,
}

impl NativeSource {
    pub fn open(
        root: &Path,
        name: &str,
        info: &SessionInfo,
        depth_scale: f32,
        intrinsics_override: Option<Intrinsics>,
    ) -> Result<Self, SourceError> {
        let dir = root.join(&info.dir);
        let poses_path = dir.join("poses.txt");
        let poses = read_pose_rows(&poses_path)?;
        if poses.len() != info.frames {
            return Err(SourceError::Format {
                path: poses_path,
                field: "pose lines".into(),
                found: poses.len().to_string(),
                expected: format!("{} (sessions[{}].frames in {MANIFEST})", info.frames, info.name),
            });
        }
        let odometry = if info.has_odometry {
            let path = dir.join("odometry.txt");
            let rows = read_pose_rows(&path)?;
            if rows.len() != poses.len() {
                return Err(SourceError::Format {
                    path,
                    field: "pose lines".into(),
                    found: rows.len().to_string(),
                    expected: format!("{} (as many as poses.txt)", poses.len()),
                });
            }
            Some(rows)
        } else {
            None
        };
        Ok(Self {
            describe: format!("dgsg sequence {name}, session {} ({})", info.name, dir.display()),
            dir,
            intrinsics: intrinsics_override.unwrap_or(info.intrinsics),
            depth_scale,
            has_instances: info.has_instances,
            poses,
            odometry,
            next: 0,
        })
    }

    fn read_frame(&self, row: &PoseRow, odometry: Option<Affine3A>) -> Result<Frame, SourceError> {
        let paths = frame_paths(&self.dir, row.index);
        let size = size_of(&self.intrinsics);
        let color = read_color(&paths.color, size, false)?;
        let depth = read_depth(&paths.depth, size, self.depth_scale)?;
        let gt_instances = if self.has_instances { Some(read_labels(&paths.instance, size)?) } else { None };
        Ok(Frame {
            index: row.index,
            timestamp: row.timestamp,
            intrinsics: self.intrinsics,
            color,
            depth,
            world_from_camera: row.pose,
            odometry_world_from_camera: odometry,
            gt_instances,
        })
    }
}

impl FrameSource for NativeSource {
    fn describe(&self) -> String {
        self.describe.clone()
    }

    fn len(&self) -> usize {
        self.poses.len()
    }

    fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    fn next_item(&mut self) -> Option<Result<SourceItem, SourceError>> {
        let row = self.poses.get(self.next)?;
        let odometry_row = self.odometry.as_ref().map(|rows| &rows[self.next]);
        self.next += 1;
        if row.pose.is_none() {
            return Some(Ok(SourceItem::Skipped { index: row.index, reason: "non-finite pose in poses.txt".into() }));
        }
        let odometry = match odometry_row {
            Some(r) if r.pose.is_none() => {
                return Some(Ok(SourceItem::Skipped {
                    index: row.index,
                    reason: "non-finite pose in odometry.txt".into(),
                }));
            }
            Some(r) => r.pose,
            None => None,
        };
        Some(self.read_frame(row, odometry).map(|f| SourceItem::Frame(Box::new(f))))
    }
}
