//! Reader of the native recorded-sequence format (docs/FORMATS.md).
//!
//! Everything that can be checked without reading images is checked at open: the manifest's fields, that
//! sessions are one mapping session followed by revisits with distinct names and folders inside the
//! sequence, that `scene.json` and `queries.json` parse, that every change names an object of the scene,
//! and that `poses.txt` (and `odometry.txt`) number their frames 0, 1, 2, … line by line.

use dgsg_components::config::SourceConfig;
use dgsg_components::{Intrinsics, SessionMode};
use glam::Affine3A;
use std::path::{Component, Path};

use super::read::{data_lines, parse_floats, read_text};
use super::recorded::{Entry, EntryPose, FrameEntry, RecordedSource};
use super::{Session, SourceError};
use crate::sequence::{
    FORMAT_NAME, FORMAT_VERSION, MANIFEST, QuerySet, SceneChange, SceneGroundTruth, SequenceManifest, SessionInfo,
    frame_paths, pose_from_parts,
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
        check_session(&manifest.sessions, i, s)
            .map_err(|(field, found, expected)| field_error(&field, found, &expected))?;
        check_inside(root, &s.dir)
            .map_err(|why| field_error(&format!("sessions[{i}].dir"), format!("\"{}\"", s.dir), &why))?;
    }
    for (field, file) in [("scene", &manifest.scene), ("queries", &manifest.queries)] {
        if let Some(file) = file {
            check_inside(root, file).map_err(|why| field_error(field, format!("\"{file}\""), &why))?;
        }
    }
    Ok(manifest)
}

/// A manifest field's problem: the field, what it holds, what was expected.
type FieldProblem = (String, String, String);

/// One session's own fields, and its place among the others: one mapping session, first, then revisits,
/// every name used once.
fn check_session(sessions: &[SessionInfo], i: usize, s: &SessionInfo) -> Result<(), FieldProblem> {
    let problem = |field: &str, found: String, expected: &str| {
        Err((format!("sessions[{i}].{field}"), found, expected.to_string()))
    };
    if !s.intrinsics.is_valid() {
        return problem("intrinsics", s.intrinsics.to_string(), "positive size and focal lengths");
    }
    if s.frames == 0 {
        return problem("frames", "0".into(), "at least 1 (a session without frames is no recording)");
    }
    let mode = |m: SessionMode| format!("\"{}\"", m.name());
    match (i, s.mode) {
        (0, SessionMode::Mapping) | (1.., SessionMode::Revisit) => {}
        (0, m) => {
            return problem("mode", mode(m), "\"mapping\": the first session builds the map the revisits come back to");
        }
        (_, m) => {
            return problem("mode", mode(m), "\"revisit\": only the first session maps, every later one revisits");
        }
    }
    if s.mode == SessionMode::Mapping && !s.changes.is_empty() {
        return problem(
            "changes",
            format!("{} changes", s.changes.len()),
            "none: changes lead from one session to the next, and nothing precedes the mapping session",
        );
    }
    if s.name.is_empty() {
        return problem("name", "\"\"".into(), "a non-empty session name");
    }
    if let Some(j) = sessions[..i].iter().position(|other| other.name == s.name) {
        return problem(
            "name",
            format!("\"{}\"", s.name),
            &format!("a name no other session has (sessions[{j}] is \"{}\" too)", s.name),
        );
    }
    Ok(())
}

/// Whether `relative` names something inside the sequence folder `root`: a relative path of plain names
/// (no `..`, not absolute) that does not leave `root` through a symbolic link either. The reason when not.
fn check_inside(root: &Path, relative: &str) -> Result<(), String> {
    let path = Path::new(relative);
    let plain = path.components().all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    if relative.is_empty() || !plain || !path.components().any(|c| matches!(c, Component::Normal(_))) {
        return Err("a path relative to the sequence folder, without `..`, that names something in it".into());
    }
    // Only what exists can be resolved; a missing file is reported by whoever reads it.
    if let (Ok(resolved), Ok(root)) = (root.join(path).canonicalize(), root.canonicalize())
        && !resolved.starts_with(&root)
    {
        return Err(format!("a path inside the sequence folder (it resolves to {}, outside it)", resolved.display()));
    }
    Ok(())
}

/// The sessions of a native sequence, every file but the images read and checked.
pub fn open_sessions(root: &Path, config: &SourceConfig) -> Result<Vec<Session>, SourceError> {
    let manifest = read_manifest(root)?;
    let scene = read_json_file::<SceneGroundTruth>(root, manifest.scene.as_deref(), "ground-truth scene")?;
    read_json_file::<QuerySet>(root, manifest.queries.as_deref(), "query file")?;
    if let Some(scene) = &scene {
        check_changes(root, &manifest, scene)?;
    }
    let depth_scale = config.depth_scale.unwrap_or(manifest.depth_scale);
    manifest
        .sessions
        .iter()
        .map(|info| {
            let source = open_session(root, &manifest.name, info, depth_scale, config.intrinsics)?;
            Ok(Session { name: info.name.clone(), mode: info.mode, source: Box::new(source) })
        })
        .collect()
}

/// The JSON file `relative` names, parsed; `None` when the manifest names none. A file that does not parse is
/// an error with its line and column.
fn read_json_file<T: serde::de::DeserializeOwned>(
    root: &Path,
    relative: Option<&str>,
    what: &str,
) -> Result<Option<T>, SourceError> {
    let Some(relative) = relative else {
        return Ok(None);
    };
    let path = root.join(relative);
    let text = read_text(&path, what)?;
    serde_json::from_str(&text).map(Some).map_err(|e| SourceError::Parse {
        path,
        line: e.line(),
        message: e.to_string(),
    })
}

/// Every change names an object `scene.json` has.
fn check_changes(root: &Path, manifest: &SequenceManifest, scene: &SceneGroundTruth) -> Result<(), SourceError> {
    for (i, session) in manifest.sessions.iter().enumerate() {
        for (c, change) in session.changes.iter().enumerate() {
            let object = match change {
                SceneChange::Remove { object } | SceneChange::Move { object, .. } | SceneChange::Add { object } => {
                    *object
                }
            };
            if scene.object(object).is_none() {
                return Err(SourceError::Format {
                    path: root.join(MANIFEST),
                    field: format!("sessions[{i}].changes[{c}].object"),
                    found: object.to_string(),
                    expected: format!("the id of an object in {}", manifest.scene.as_deref().unwrap_or("scene.json")),
                });
            }
        }
    }
    Ok(())
}

struct PoseRow {
    line: usize,
    index: usize,
    timestamp: f64,
    pose: Result<Affine3A, String>,
}

/// Parses `poses.txt` or `odometry.txt`: `index timestamp tx ty tz qx qy qz qw` per line. A malformed line
/// is an error; a non-finite pose or a zero-length quaternion is kept with its reason (the frame is then
/// skipped).
fn read_pose_rows(path: &Path) -> Result<Vec<PoseRow>, SourceError> {
    let text = read_text(path, "pose file")?;
    let mut rows = Vec::new();
    for (line_no, line) in data_lines(&text) {
        let parse_error = |message: String| SourceError::Parse { path: path.to_path_buf(), line: line_no, message };
        let v = parse_floats(path, line_no, line)?;
        if v.len() != 9 {
            return Err(parse_error(format!(
                "expected 9 fields (index timestamp tx ty tz qx qy qz qw), found {}",
                v.len()
            )));
        }
        if !(v[0] >= 0.0 && v[0].fract() == 0.0) {
            return Err(parse_error(format!("frame index `{}` is not a non-negative integer", v[0])));
        }
        if !v[1].is_finite() {
            return Err(parse_error(format!("timestamp `{}` is not a finite number", v[1])));
        }
        rows.push(PoseRow {
            line: line_no,
            index: v[0] as usize,
            timestamp: v[1],
            pose: pose_from_parts([v[2], v[3], v[4]], [v[5], v[6], v[7], v[8]]),
        });
    }
    Ok(rows)
}

/// Frame `k` of a session is line `k` of `poses.txt` and has index `k`: the index names its image files, so an
/// index out of order or repeated would pair an image with another frame's pose.
fn check_pose_indices(path: &Path, rows: &[PoseRow]) -> Result<(), SourceError> {
    for (expected, row) in rows.iter().enumerate() {
        if row.index != expected {
            return Err(SourceError::Parse {
                path: path.to_path_buf(),
                line: row.line,
                message: format!(
                    "frame index is {}, expected {expected} (frames are numbered 0, 1, 2, … one per line, in order)",
                    row.index
                ),
            });
        }
    }
    Ok(())
}

/// `odometry.txt` describes the same frames as `poses.txt`, line by line.
fn check_odometry_indices(path: &Path, rows: &[PoseRow], poses: &[PoseRow]) -> Result<(), SourceError> {
    if rows.len() != poses.len() {
        return Err(SourceError::Format {
            path: path.to_path_buf(),
            field: "pose lines".into(),
            found: rows.len().to_string(),
            expected: format!("{} (as many as poses.txt)", poses.len()),
        });
    }
    for (row, truth) in rows.iter().zip(poses) {
        if row.index != truth.index {
            return Err(SourceError::Parse {
                path: path.to_path_buf(),
                line: row.line,
                message: format!(
                    "frame index is {}, expected {} (the index on the same data line of poses.txt, line {})",
                    row.index, truth.index, truth.line
                ),
            });
        }
    }
    Ok(())
}

/// One session as a frame source.
pub fn open_session(
    root: &Path,
    name: &str,
    info: &SessionInfo,
    depth_scale: f32,
    intrinsics_override: Option<Intrinsics>,
) -> Result<RecordedSource, SourceError> {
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
    check_pose_indices(&poses_path, &poses)?;
    let odometry = if info.has_odometry {
        let path = dir.join("odometry.txt");
        let rows = read_pose_rows(&path)?;
        check_odometry_indices(&path, &rows, &poses)?;
        Some(rows)
    } else {
        None
    };
    let entries = poses
        .iter()
        .enumerate()
        .map(|(k, row)| entry(&dir, info.has_instances, row, odometry.as_ref().map(|rows| &rows[k])))
        .collect();
    Ok(RecordedSource::new(
        format!("dgsg sequence {name}, session {} ({})", info.name, dir.display()),
        intrinsics_override.unwrap_or(info.intrinsics),
        depth_scale,
        false,
        entries,
    ))
}

fn entry(dir: &Path, has_instances: bool, row: &PoseRow, odometry: Option<&PoseRow>) -> Entry {
    let skip = |file: &str, line: usize, why: &str| Entry::Skipped {
        index: row.index,
        reason: format!("{file}:{line}: {why}"),
    };
    let pose = match &row.pose {
        Ok(pose) => *pose,
        Err(why) => return skip("poses.txt", row.line, why),
    };
    let odometry = match odometry.map(|r| (r.line, &r.pose)) {
        Some((line, Err(why))) => return skip("odometry.txt", line, why),
        Some((_, Ok(pose))) => Some(*pose),
        None => None,
    };
    let paths = frame_paths(dir, row.index);
    Entry::Frame(Box::new(FrameEntry {
        index: row.index,
        timestamp: row.timestamp,
        color: paths.color,
        depth: paths.depth,
        instance: has_instances.then_some(paths.instance),
        pose: EntryPose::Known(pose),
        odometry,
    }))
}

/// Whether a generated sequence is whole: it opens (every check above), and every session's image files
/// exist and are not empty. Cheap (no image is decoded), for reusing a cached sequence.
pub fn check_complete(root: &Path) -> Result<(), SourceError> {
    let manifest = read_manifest(root)?;
    open_sessions(root, &SourceConfig::default())?;
    for info in &manifest.sessions {
        let dir = root.join(&info.dir);
        for index in 0..info.frames {
            let paths = frame_paths(&dir, index);
            let mut files = vec![("colour image", paths.color), ("depth image", paths.depth)];
            if info.has_instances {
                files.push(("instance image", paths.instance));
            }
            for (what, path) in files {
                if !std::fs::metadata(&path).is_ok_and(|m| m.is_file() && m.len() > 0) {
                    return Err(SourceError::Missing { path, what: what.into() });
                }
            }
        }
    }
    Ok(())
}
