//! Relocalization's data: the coarse localizer backend, the tracking state through a revisit, and the record
//! of every revisit frame's poses (for metrics.json and Rerun).
//!
//! Poses are camera-to-world (`world_from_camera`), like everywhere else.

use bevy_ecs::resource::Resource;
use glam::Affine3A;

use crate::frame::Frame;
use crate::keyframe::{ViewArchive, ViewKey};

/// What a coarse localizer sees: the frame (colour, depth, intrinsics, odometry prior, recorded pose), the
/// views of the map, and the map itself when it can be rendered.
pub struct LocalizeRequest<'a> {
    pub frame: &'a Frame,
    pub archive: &'a ViewArchive,
    /// Only views of sessions before this one are the map's: later ones carry estimated poses.
    pub session: u32,
    /// The Gaussian map and a renderer, for localizers that render the map at poses no session took.
    pub map: Option<MapAccess<'a>>,
}

/// The map as a localizer may render it.
#[derive(Clone, Copy)]
pub struct MapAccess<'a> {
    pub scene: &'a crate::scene::SplatScene,
    pub renderer: &'a dyn crate::splat::SplatBackend,
    pub options: crate::splat::RenderOptions,
}

/// A coarse pose and how much the localizer trusts it.
#[derive(Clone, Debug, PartialEq)]
pub struct CoarsePose {
    pub world_from_camera: Affine3A,
    /// Share of the frame's valid-depth samples that agree with the pose (ICP or RANSAC inliers), in [0, 1].
    pub fitness: f32,
    /// The archived views it was aligned against (retrieval), best first.
    pub views: Vec<ViewKey>,
    /// Other poses the localizer found plausible, next best first: a room can look alike from two places
    /// (a box room after a half-turn). Relocalization renders the map at each and keeps the one it explains
    /// best.
    pub alternatives: Vec<Affine3A>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct LocalizeError(pub String);

/// A source of coarse poses for revisit frames (`reloc.localizer`). `localize` takes `&mut self` so that a
/// localizer can cache what it derives from the archive (descriptors) between frames.
pub trait CoarseLocalizer: Send + Sync {
    fn name(&self) -> &str;

    /// A coarse pose for the frame, `Ok(None)` when the localizer cannot tell (nothing in the map resembles
    /// the frame, too few inliers). An `Err` is a fault of the localizer itself (a model that fails to run).
    fn localize(&mut self, request: &LocalizeRequest) -> Result<Option<CoarsePose>, LocalizeError>;
}

/// The configured coarse localizer.
#[derive(Resource)]
pub struct CoarseLocalizerBackend(pub Box<dyn CoarseLocalizer>);

/// Where the pose a refinement started from came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseOrigin {
    /// The configured localizer (first frame, or after a failure).
    Localizer,
    /// The previous refined pose moved by the odometry increment (or kept, without odometry).
    Tracking,
    /// Retrieval, after the configured localizer's or tracking's pose failed the test.
    Fallback,
}

/// One revisit frame's poses: the recording's (the truth, when it has one), the coarse start of the
/// refinement and the refined result.
#[derive(Clone, Debug)]
pub struct RelocRecord {
    pub session: u32,
    pub frame: usize,
    pub truth: Option<Affine3A>,
    pub coarse: Option<Affine3A>,
    pub origin: Option<PoseOrigin>,
    /// `None` when the frame was lost.
    pub refined: Option<Affine3A>,
    /// The last refined pose the failure test refused (kept for diagnosis: reloc.json).
    pub refused: Option<Affine3A>,
    /// Masked loss of the kept pose, and the mask's share of the frame's pixels.
    pub loss: f32,
    pub mask_share: f32,
    /// The frame's contrast inside the mask (the loss against its own mean; `loss / contrast` compares
    /// across rooms).
    pub contrast: f32,
    /// Refinement iterations run, over all levels and attempts.
    pub iterations: u32,
    /// Seconds spent on the coarse pose(s) and on the refinement(s).
    pub coarse_s: f64,
    pub refine_s: f64,
    /// The share of `refine_s` spent on the geometric alignment before the masked iterations (the wide ICP
    /// of a far start and the dense alignment); the rest is the paper's masked refinement.
    pub align_s: f64,
}

impl RelocRecord {
    pub fn lost(&self) -> bool {
        self.refined.is_none()
    }
}

/// Tracking through the current revisit session, and every frame's record.
#[derive(Resource, Default, Debug)]
pub struct Relocalization {
    /// The last frame's refined pose and its odometry, while tracking holds.
    pub last: Option<(Affine3A, Option<Affine3A>)>,
    /// The session `last` belongs to: tracking does not carry over into another session.
    pub last_session: Option<u32>,
    pub records: Vec<RelocRecord>,
}
