//! An instance's core: the Gaussians that make up the object, as opposed to every Gaussian labelled with
//! it. A Gaussian follows its voxel's winning vote, and a voxel of the table beside a can that only the
//! can's spilled masks ever voted for (or a wall patch behind it that a boundary pixel caught once) keeps
//! the can's label for good: a mapped instance's Gaussians can spread metres past the object (a 9 cm mug
//! with Gaussians over 3 × 1.7 m on the tabletop). Change detection judges the object, and a removal takes
//! the object, by its core: the instance's Gaussians inside its graph node's box (the consistently voted
//! ones, [`crate::graph::instance_box`]) grown by [`CORE_MARGIN_VOXELS`] voxels.

use bevy_ecs::prelude::*;
use dgsg_components::Config;
use dgsg_components::scene::SplatScene;
use dgsg_components::voxel::{VoxelBlock, VoxelIndex};
use glam::Vec3;

/// Voxels the node box is grown by: the object's rim, whose voxels are shared with what it stands on and
/// are in its mask in fewer views than its middle, belongs to it.
pub const CORE_MARGIN_VOXELS: f32 = 1.0;

/// The rows of `instance`'s core (see the module documentation), in row order. An instance with no
/// consistently voted Gaussian (one detected in a few frames) is all core.
pub fn core_rows(
    scene: &SplatScene,
    instance: Entity,
    id: u32,
    voxel_index: &VoxelIndex,
    blocks: &Query<&VoxelBlock>,
    config: &Config,
) -> Vec<u32> {
    let rows = scene.rows_of(instance);
    let Some((min, max)) = crate::graph::instance_box(instance, id, scene, voxel_index, blocks, &config.graph) else {
        return rows.to_vec();
    };
    let margin = Vec3::splat(CORE_MARGIN_VOXELS * config.voxel.size);
    let (lo, hi) = (min - margin, max + margin);
    let means = &scene.params().means;
    rows.iter()
        .copied()
        .filter(|&r| {
            let p = Vec3::from(means[r as usize]);
            p.cmpge(lo).all() && p.cmple(hi).all()
        })
        .collect()
}
