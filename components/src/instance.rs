//! Components of an instance entity: an object hypothesis fused over views.

use bevy_ecs::component::Component;
use glam::Affine3A;

/// Stable instance id, as stored in voxel candidate slots (0 is never used).
#[derive(Component, Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct InstanceId(pub u32);

/// Fused semantic feature F with its accumulated weight W: F ← (F·W + f·w) / (W + w).
#[derive(Component, Clone, Debug, Default, PartialEq)]
pub struct FusedFeature {
    pub feature: Vec<f32>,
    pub weight: f32,
}

/// Number of voxels voting for this instance, V̂.
#[derive(Component, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct VoxelCount(pub u32);

/// How many 2D detections were fused into it.
#[derive(Component, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DetectionCount(pub u32);

/// One view that observed the instance, kept for best-view selection.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewObservation {
    pub frame_index: usize,
    pub world_from_camera: Affine3A,
    pub mask_pixels: u32,
    pub image_pixels: u32,
    pub visible_gaussians: u32,
}

#[derive(Component, Clone, Debug, Default)]
pub struct Observations(pub Vec<ViewObservation>);

#[derive(Component, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum InstanceState {
    #[default]
    Live,
    /// Removed by change detection; kept until its Gaussians and votes are gone.
    Removed,
}

/// Instance id → instance entity, and the next id to hand out.
#[derive(bevy_ecs::resource::Resource, Debug)]
pub struct InstanceIndex {
    pub entities: std::collections::HashMap<u32, bevy_ecs::entity::Entity>,
    pub next_id: u32,
}

impl Default for InstanceIndex {
    fn default() -> Self {
        // Id 0 marks a free voxel slot, so ids start at 1.
        Self { entities: Default::default(), next_id: 1 }
    }
}
