//! ScanNet export (the SensReader layout): `color/<i>.jpg`, `depth/<i>.png` (millimetres), `pose/<i>.txt`
//! (camera-to-world 4×4; frames whose pose holds `-inf` are skipped), `intrinsic/intrinsic_depth.txt`
//! (else `intrinsic/intrinsic_color.txt`, scaled). Colour is resized to the depth resolution, which the
//! depth intrinsics describe.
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
    let (intrinsics, intrinsics_origin) = match config.intrinsics {
        Some(k) => (k, "[source.intrinsics]".to_string()),
        None => read_intrinsics(root, &colors, &depths)?,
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
        format!("ScanNet export {} (camera from {intrinsics_origin})", root.display()),
        intrinsics,
        config.depth_scale.unwrap_or(SCANNET_DEPTH_SCALE),
        true,
        entries,
    ))
}

/// The depth camera: `intrinsic/intrinsic_depth.txt` at the size of the first depth image (the file holds
/// no resolution), and where it came from. An export without that file but with
/// `intrinsic/intrinsic_color.txt` gets the colour camera, at the size of the first colour image, scaled to
/// the depth images' size: colour is resized to that size anyway, and a ScanNet sensor's two cameras are
/// close enough to start from (the depth file, when present, is the better calibration).
fn read_intrinsics(
    root: &Path,
    colors: &BTreeMap<usize, PathBuf>,
    depths: &BTreeMap<usize, PathBuf>,
) -> Result<(Intrinsics, String), SourceError> {
    let depth_k = root.join("intrinsic").join("intrinsic_depth.txt");
    let color_k = root.join("intrinsic").join("intrinsic_color.txt");
    let depth_size =
        first_image_size(root, "depth", depths, "depth images <i>.png (their size is the camera's resolution)")?;
    if depth_k.is_file() || !color_k.is_file() {
        let what = "depth intrinsics (intrinsic/intrinsic_depth.txt, or intrinsic/intrinsic_color.txt to scale; or [source.intrinsics])";
        let intrinsics = read_camera_matrix(&depth_k, what, depth_size)?;
        return Ok((intrinsics, depth_k.display().to_string()));
    }
    let color_size = first_image_size(
        root,
        "color",
        colors,
        "colour images <i>.jpg (their size is the colour camera's resolution)",
    )?;
    let color_camera = read_camera_matrix(&color_k, "colour intrinsics", color_size)?;
    let intrinsics = color_camera.scaled_to(depth_size.0, depth_size.1);
    let origin = format!(
        "{} scaled from {}×{} to the depth images' {}×{}",
        color_k.display(),
        color_size.0,
        color_size.1,
        depth_size.0,
        depth_size.1
    );
    Ok((intrinsics, origin))
}

/// The camera of a 4×4 matrix file (focal lengths and principal point) for images of `size`.
fn read_camera_matrix(path: &Path, what: &str, (width, height): (u32, u32)) -> Result<Intrinsics, SourceError> {
    let k = read_matrix(path, what)?;
    let intrinsics = Intrinsics { width, height, fx: k[0] as f32, fy: k[5] as f32, cx: k[2] as f32, cy: k[6] as f32 };
    // Checked after the cast: a number beyond f32's range would be infinite.
    if !intrinsics.is_valid() {
        return Err(SourceError::Format {
            path: path.to_path_buf(),
            field: "fx, fy, cx, cy".into(),
            found: format!("{}, {}, {}, {}", k[0], k[5], k[2], k[6]),
            expected: "finite focal lengths > 0 and a finite principal point".into(),
        });
    }
    Ok(intrinsics)
}

/// The size of the first image of `images` (by id), from its header alone; `dir` and `what` name them when
/// there is none.
fn first_image_size(
    root: &Path,
    dir: &str,
    images: &BTreeMap<usize, PathBuf>,
    what: &str,
) -> Result<(u32, u32), SourceError> {
    let Some(first) = images.values().next() else {
        return Err(SourceError::Missing { path: root.join(dir), what: what.into() });
    };
    let size = image::image_dimensions(first)
        .map_err(|e| SourceError::Image { path: first.clone(), message: e.to_string() })?;
    if size.0 == 0 || size.1 == 0 {
        return Err(SourceError::Format {
            path: first.clone(),
            field: "image size".into(),
            found: format!("{}×{}", size.0, size.1),
            expected: "at least 1×1 (its size is the camera's resolution)".into(),
        });
    }
    Ok(size)
}
