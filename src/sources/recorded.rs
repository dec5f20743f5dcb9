//! The shape every layout shares: at open, a layout lists its frames as [`Entry`]s (index, timestamp, image
//! paths and pose, or the reason the frame is skipped); [`RecordedSource`] then reads them in order. Layouts
//! differ only in how they build the list, so skipping, counting and image checks are the same everywhere.

use dgsg_components::{Frame, Intrinsics};
use glam::Affine3A;
use std::path::{Path, PathBuf};

use super::read::{read_color, read_depth, read_labels, size_of};
use super::{FrameSource, SourceError, SourceItem};

/// Reads a per-frame pose file: `Ok(Err(reason))` when the pose is unusable (the frame is skipped), `Err`
/// when the file itself is malformed (the source fails).
pub type PoseFileReader = fn(&Path) -> Result<Result<Affine3A, String>, SourceError>;

/// Where a frame's pose comes from.
pub enum EntryPose {
    /// Read at open, from a trajectory file.
    Known(Affine3A),
    /// In a file of its own, read with the frame (ScanNet's `pose/<i>.txt`), so a long export is not read
    /// twice.
    File { path: PathBuf, read: PoseFileReader },
}

/// A frame the layout lists, with everything needed to read it.
pub struct FrameEntry {
    pub index: usize,
    pub timestamp: f64,
    pub color: PathBuf,
    pub depth: PathBuf,
    /// Ground-truth instance image (native sequences that have them).
    pub instance: Option<PathBuf>,
    pub pose: EntryPose,
    /// The drifting odometry prior (native revisits).
    pub odometry: Option<Affine3A>,
}

impl FrameEntry {
    /// A frame with colour, depth and a known pose, and nothing else.
    pub fn posed(index: usize, timestamp: f64, color: PathBuf, depth: PathBuf, pose: Affine3A) -> Self {
        Self { index, timestamp, color, depth, instance: None, pose: EntryPose::Known(pose), odometry: None }
    }
}

/// One frame of a recording: to be read, or skipped (and counted) for a reason known at open.
pub enum Entry {
    Frame(Box<FrameEntry>),
    Skipped { index: usize, reason: String },
}

/// A recording in any layout, read from its entry list.
pub struct RecordedSource {
    describe: String,
    intrinsics: Intrinsics,
    depth_scale: f32,
    /// Whether colour of another size is resized to the intrinsics' (ScanNet exports colour larger than
    /// depth) instead of refused.
    resize_color: bool,
    entries: Vec<Entry>,
    next: usize,
}

impl RecordedSource {
    pub fn new(
        describe: String,
        intrinsics: Intrinsics,
        depth_scale: f32,
        resize_color: bool,
        entries: Vec<Entry>,
    ) -> Self {
        Self { describe, intrinsics, depth_scale, resize_color, entries, next: 0 }
    }

    fn read_frame(&self, entry: &FrameEntry, pose: Affine3A) -> Result<Frame, SourceError> {
        let size = size_of(&self.intrinsics);
        // Depth first: its decoding is bounded and its size checked, so colour is never resized to a size
        // only a corrupt header claims (ScanNet takes its resolution from the first depth image's header).
        let depth = read_depth(&entry.depth, size, self.depth_scale)?;
        let color = read_color(&entry.color, size, self.resize_color)?;
        let gt_instances = match &entry.instance {
            Some(path) => Some(read_labels(path, size)?),
            None => None,
        };
        Ok(Frame {
            index: entry.index,
            timestamp: entry.timestamp,
            intrinsics: self.intrinsics,
            color,
            depth,
            world_from_camera: Some(pose),
            odometry_world_from_camera: entry.odometry,
            gt_instances,
        })
    }
}

impl FrameSource for RecordedSource {
    fn describe(&self) -> String {
        self.describe.clone()
    }

    fn len(&self) -> usize {
        self.entries.len()
    }

    fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    fn next_item(&mut self) -> Option<Result<SourceItem, SourceError>> {
        let entry = self.entries.get(self.next)?;
        self.next += 1;
        let entry = match entry {
            Entry::Skipped { index, reason } => {
                return Some(Ok(SourceItem::Skipped { index: *index, reason: reason.clone() }));
            }
            Entry::Frame(entry) => entry,
        };
        let pose = match &entry.pose {
            EntryPose::Known(pose) => *pose,
            EntryPose::File { path, read } => match read(path) {
                Ok(Ok(pose)) => pose,
                Ok(Err(reason)) => return Some(Ok(SourceItem::Skipped { index: entry.index, reason })),
                Err(e) => return Some(Err(e)),
            },
        };
        Some(self.read_frame(entry, pose).map(|f| SourceItem::Frame(Box::new(f))))
    }
}
