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
