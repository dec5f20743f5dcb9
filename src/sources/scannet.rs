//! ScanNet export (the SensReader layout): `color/<i>.jpg`, `depth/<i>.png` (millimetres), `pose/<i>.txt`
//! (camera-to-world 4×4; frames whose pose holds `-inf` are skipped), `intrinsic/intrinsic_depth.txt`.
//! Colour is resized to the depth resolution, which the depth intrinsics describe.
//!
//! The frames are every id any of `color/`, `depth/` and `pose/` has a file for; a frame missing one of the
//! three is skipped (counted, with the reason), so a lost image cannot pass unnoticed.

use dgsg_components::Intrinsics;
use dgsg_components::config::SourceConfig;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use super::SourceError;
use super::read::{data_lines, parse_floats, pose_from_row_major, read_text};
use super::recorded::{Entry, EntryPose, FrameEntry, RecordedSource};

pub const SCANNET_DEPTH_SCALE: f32 = 1000.0;
/// ScanNet exports carry no timestamps; the sensor's 30 Hz keeps time monotone for logging.
const FRAME_RATE: f64 = 30.0;

/// Parses a 4×4 matrix file (four lines of four numbers).
fn read_matrix(path: &Path, what: &str) -> Result<Vec<f64>, SourceError> {
    let text = read_text(path, what)?;
    let mut values = Vec::with_capacity(16);
    for (line_no, line) in data_lines(&text) {
        let row = parse_floats(path, line_no, line)?;
        if row.len() != 4 {
            return Err(SourceError::Parse {
                path: path.to_path_buf(),
                line: line_no,
                message: format!("expected 4 numbers per row of a 4×4 matrix, found {}", row.len()),
            });
        }
        values.extend(row);
    }
    if values.len() != 16 {
        return Err(SourceError::Parse {
            path: path.to_path_buf(),
            line: text.lines().count(),
            message: format!("expected 4 rows of a 4×4 matrix, found {}", values.len() / 4),
        });
    }
    Ok(values)
}

/// A frame's pose file: malformed is an error, an unusable pose (`-inf` rows) a skip.
fn read_pose_file(path: &Path) -> Result<Result<glam::Affine3A, String>, SourceError> {
    let matrix = read_matrix(path, "pose")?;
    Ok(pose_from_row_major(&matrix).map_err(|why| format!("{}: {why}", path.display())))
}

/// The files of `dir` named `<id>.<ext>` with one of `extensions`, by id (the first name in order when an
/// id has several).
fn files_by_id(dir: &Path, extensions: &[&str]) -> Result<BTreeMap<usize, PathBuf>, SourceError> {
    let entries = std::fs::read_dir(dir).map_err(|error| SourceError::Io { path: dir.to_path_buf(), error })?;
    let mut paths: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    paths.sort();
    let mut by_id = BTreeMap::new();
    for path in paths {
        let id = path.file_stem().and_then(|s| s.to_str()).and_then(|s| s.parse::<usize>().ok());
        let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
        if let (Some(id), Some(ext)) = (id, ext)
            && extensions.contains(&ext.as_str())
        {
            by_id.entry(id).or_insert(path);
        }
    }
    Ok(by_id)
}

pub fn open(root: &Path, config: &SourceConfig) -> Result<RecordedSource, SourceError> {
    let colors = files_by_id(&root.join("color"), &["jpg", "jpeg", "png"])?;
    let depths = files_by_id(&root.join("depth"), &["png"])?;
    let poses = files_by_id(&root.join("pose"), &["txt"])?;
    let ids: BTreeSet<usize> = colors.keys().chain(depths.keys()).chain(poses.keys()).copied().collect();
    if ids.is_empty() {
        return Err(SourceError::Missing {
            path: root.to_path_buf(),
            what: "frames: no color/<i>.jpg, depth/<i>.png or pose/<i>.txt".into(),
        });
    }
    let intrinsics = match config.intrinsics {
        Some(k) => k,
        None => read_intrinsics(root, &depths)?,
    };
    let entries = ids
        .into_iter()
        .map(|index| {
            let missing = |what: &str| Entry::Skipped { index, reason: format!("no {what} in {}", root.display()) };
            match (colors.get(&index), depths.get(&index), poses.get(&index)) {
                (None, _, _) => missing(&format!("colour image color/{index}.jpg")),
                (_, None, _) => missing(&format!("depth image depth/{index}.png")),
                (_, _, None) => missing(&format!("pose file pose/{index}.txt")),
                (Some(color), Some(depth), Some(pose)) => Entry::Frame(Box::new(FrameEntry {
                    index,
                    timestamp: index as f64 / FRAME_RATE,
                    color: color.clone(),
                    depth: depth.clone(),
                    instance: None,
                    pose: EntryPose::File { path: pose.clone(), read: read_pose_file },
                    odometry: None,
                })),
            }
        })
        .collect();
    Ok(RecordedSource::new(
        format!("ScanNet export {}", root.display()),
        intrinsics,
        config.depth_scale.unwrap_or(SCANNET_DEPTH_SCALE),
        true,
        entries,
    ))
}

/// The depth camera from `intrinsic/intrinsic_depth.txt`; its resolution, which that file does not hold,
/// from the first depth image.
fn read_intrinsics(root: &Path, depths: &BTreeMap<usize, PathBuf>) -> Result<Intrinsics, SourceError> {
    let k_path = root.join("intrinsic").join("intrinsic_depth.txt");
    let k = read_matrix(&k_path, "depth intrinsics")?;
    let Some(first_depth) = depths.values().next() else {
        return Err(SourceError::Missing {
            path: root.join("depth"),
            what: "depth images <i>.png (their size is the camera's resolution)".into(),
        });
    };
    let (width, height) = image::image_dimensions(first_depth)
        .map_err(|e| SourceError::Image { path: first_depth.clone(), message: e.to_string() })?;
    let intrinsics = Intrinsics { width, height, fx: k[0] as f32, fy: k[5] as f32, cx: k[2] as f32, cy: k[6] as f32 };
    if !intrinsics.is_valid() {
        return Err(SourceError::Format {
            path: k_path,
            field: "fx, fy".into(),
            found: format!("{}, {}", k[0], k[5]),
            expected: "finite focal lengths > 0".into(),
        });
    }
    Ok(intrinsics)
}
