//! Replica in the NICE-SLAM layout: `results/frame%06d.jpg`, `results/depth%06d.png` (depth / 6553.5),
//! `traj.txt` with one row-major camera-to-world 4×4 per line (OpenCV camera axes).

use dgsg_components::config::SourceConfig;
use dgsg_components::{Frame, Intrinsics};
use glam::Affine3A;
use std::path::{Path, PathBuf};

use super::read::{data_lines, parse_floats, pose_from_row_major, read_color, read_depth, read_text, size_of};
use super::{FrameSource, SourceError, SourceItem};

/// The NICE-SLAM Replica camera: 1200×680, f = 600, principal point at the image centre.
pub const REPLICA_INTRINSICS: Intrinsics =
    Intrinsics { width: 1200, height: 680, fx: 600.0, fy: 600.0, cx: 599.5, cy: 339.5 };
pub const REPLICA_DEPTH_SCALE: f32 = 6553.5;

pub struct ReplicaSource {
    root: PathBuf,
    intrinsics: Intrinsics,
    depth_scale: f32,
    poses: Vec<Option<Affine3A>>,
    next: usize,
}

impl ReplicaSource {
    pub fn open(root: &Path, config: &SourceConfig) -> Result<Self, SourceError> {
        let traj = root.join("traj.txt");
        let text = read_text(&traj, "trajectory")?;
        let mut poses = Vec::new();
        for (line_no, line) in data_lines(&text) {
            let v = parse_floats(&traj, line_no, line)?;
            if v.len() != 16 {
                return Err(SourceError::Parse {
                    path: traj.clone(),
                    line: line_no,
                    message: format!("expected 16 numbers (a row-major 4×4 pose), found {}", v.len()),
                });
            }
            poses.push(pose_from_row_major(&v));
        }
        Ok(Self {
            root: root.to_path_buf(),
            intrinsics: config.intrinsics.unwrap_or(REPLICA_INTRINSICS),
            depth_scale: config.depth_scale.unwrap_or(REPLICA_DEPTH_SCALE),
            poses,
            next: 0,
        })
    }
}

impl FrameSource for ReplicaSource {
    fn describe(&self) -> String {
        format!("Replica (NICE-SLAM layout) {}", self.root.display())
    }

    fn len(&self) -> usize {
        self.poses.len()
    }

    fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    fn next_item(&mut self) -> Option<Result<SourceItem, SourceError>> {
        let index = self.next;
        let pose = *self.poses.get(index)?;
        self.next += 1;
        let Some(pose) = pose else {
            return Some(Ok(SourceItem::Skipped {
                index,
                reason: format!("non-finite or invalid pose on line {} of traj.txt", index + 1),
            }));
        };
        let results = self.root.join("results");
        let size = size_of(&self.intrinsics);
        let frame = (|| {
            let color = read_color(&results.join(format!("frame{index:06}.jpg")), size, false)?;
            let depth = read_depth(&results.join(format!("depth{index:06}.png")), size, self.depth_scale)?;
            Ok(Frame {
                index,
                // Replica has no timestamps; 30 Hz keeps time monotone for logging.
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
