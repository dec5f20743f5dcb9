//! Components of a keyframe entity.

use bevy_ecs::component::Component;
use glam::Affine3A;

use crate::frame::Intrinsics;
use crate::image::{ColorImage, DepthImage};

#[derive(Component, Clone, Debug)]
pub struct Keyframe {
    pub frame_index: usize,
    pub world_from_camera: Affine3A,
    pub intrinsics: Intrinsics,
}

/// The images of a keyframe, kept for multi-view optimization and relocalization.
#[derive(Component, Clone, Debug)]
pub struct KeyframeImages {
    pub color: ColorImage,
    pub depth: DepthImage,
}

/// The keyframe policy's memory: the last keyframe's frame index and pose.
#[derive(bevy_ecs::resource::Resource, Clone, Debug, Default)]
pub struct KeyframeState {
    pub last: Option<(usize, Affine3A)>,
    /// Keyframe updates run so far.
    pub updates: u32,
    /// Total loss of the last iteration of the last update.
    pub last_loss: f32,
}

/// A frame kept for the scene graph's best views: its pose, its depth at reduced resolution (to tell
/// which Gaussians the camera saw) and its colour image compressed (to show a captioner or a reasoner).
/// Every ingested frame is kept: best views are chosen among all views that observed an instance, not
/// only keyframes.
#[derive(Clone, Debug)]
pub struct ArchivedView {
    pub world_from_camera: Affine3A,
    pub intrinsics: Intrinsics,
    /// Depth sampled every `depth_stride` pixels in x and y (0: invalid).
    pub depth: DepthImage,
    pub depth_stride: u32,
    /// The colour image as JPEG.
    pub color_jpeg: Vec<u8>,
}

/// A view of the run: the session it belongs to (its ordinal among the feeds replayed so far) and its frame
/// index in that session's recording. Frame indices restart with every session, so the pair is the key.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
pub struct ViewKey {
    pub session: u32,
    pub frame: usize,
}

/// View → archived view.
#[derive(bevy_ecs::resource::Resource, Clone, Debug, Default)]
pub struct ViewArchive(pub std::collections::BTreeMap<ViewKey, ArchivedView>);
