//! ScanNet export (the SensReader layout): `color/<i>.jpg`, `depth/<i>.png` (millimetres), `pose/<i>.txt`
//! (camera-to-world 4×4; frames whose pose holds `-inf` are skipped), `intrinsic/intrinsic_depth.txt`.
//! Colour is resized to the depth resolution, which the depth intrinsics describe.

use dgsg_components::config::SourceConfig;
use dgsg_components::{Frame, Intrinsics};
use std::path::{Path, PathBuf};

use super::read::{data_lines, parse_floats, pose_from_row_major, read_color, read_depth, read_text, size_of};
use super::{FrameSource, SourceError, SourceItem};

pub const SCANNET_DEPTH_SCALE: f32 = 1000.0;

pub struct ScanNetSource {
    root: PathBuf,
    intrinsics: Intrinsics,
    depth_scale: f32,
    /// Frame ids in numeric order, with the colour file of each.
    frames: Vec<(usize, PathBuf)>,
    next: usize,
}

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

impl ScanNetSource {
    pub fn open(root: &Path, config: &SourceConfig) -> Result<Self, SourceError> {
        let color_dir = root.join("color");
        let entries =
            std::fs::read_dir(&color_dir).map_err(|source| SourceError::Io { path: color_dir.clone(), source })?;
        let mut frames: Vec<(usize, PathBuf)> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter_map(|p| {
                let id = p.file_stem()?.to_str()?.parse::<usize>().ok()?;
                let ext = p.extension()?.to_str()?.to_ascii_lowercase();
                matches!(ext.as_str(), "jpg" | "jpeg" | "png").then_some((id, p))
            })
            .collect();
        frames.sort_by_key(|(id, _)| *id);
        if frames.is_empty() {
            return Err(SourceError::Missing { path: color_dir, what: "colour frames named <index>.jpg".into() });
        }
        let intrinsics = match config.intrinsics {
            Some(k) => k,
            None => {
                let k_path = root.join("intrinsic").join("intrinsic_depth.txt");
                let k = read_matrix(&k_path, "depth intrinsics")?;
                // The depth resolution is not in the intrinsics file; the first depth image gives it.
                let first_depth = root.join("depth").join(format!("{}.png", frames[0].0));
                let (width, height) = image::image_dimensions(&first_depth)
                    .map_err(|e| SourceError::Image { path: first_depth.clone(), message: e.to_string() })?;
                let intrinsics = Intrinsics {
                    width,
                    height,
                    fx: k[0] as f32,
                    fy: k[5] as f32,
                    cx: k[2] as f32,
                    cy: k[6] as f32,
                };
                if !intrinsics.is_valid() {
                    return Err(SourceError::Format {
                        path: k_path,
                        field: "fx, fy".into(),
                        found: format!("{}, {}", k[0], k[5]),
                        expected: "finite focal lengths > 0".into(),
                    });
                }
                intrinsics
            }
        };
        Ok(Self {
            root: root.to_path_buf(),
            intrinsics,
            depth_scale: config.depth_scale.unwrap_or(SCANNET_DEPTH_SCALE),
            frames,
            next: 0,
        })
    }
}

impl FrameSource for ScanNetSource {
    fn describe(&self) -> String {
        format!("ScanNet export {}", self.root.display())
    }

    fn len(&self) -> usize {
        self.frames.len()
    }

    fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    fn next_item(&mut self) -> Option<Result<SourceItem, SourceError>> {
        let (index, color_path) = self.frames.get(self.next)?.clone();
        self.next += 1;
        let pose_path = self.root.join("pose").join(format!("{index}.txt"));
        let matrix = match read_matrix(&pose_path, "pose") {
            Ok(m) => m,
            Err(e) => return Some(Err(e)),
        };
        let Some(pose) = pose_from_row_major(&matrix) else {
            return Some(Ok(SourceItem::Skipped {
                index,
                reason: format!("invalid pose (inf or not a rotation) in {}", pose_path.display()),
            }));
        };
        let size = size_of(&self.intrinsics);
        let frame = (|| {
            let color = read_color(&color_path, size, true)?;
            let depth = read_depth(&self.root.join("depth").join(format!("{index}.png")), size, self.depth_scale)?;
            Ok(Frame {
                index,
                timestamp: index as f64 / 30.0,
                intrinsics: self.intrinsics,
                color,
                depth,
                world_from_camera: Some(pose),
                odometry_world_from_camera: None,
                gt_instances: None,
            })
        })();
        Some(frame.map(|f| SourceItem::Frame(Box::new(f))))
    }
}
