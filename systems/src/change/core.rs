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

/// Quantile of the Gaussians' means bounding an instance without a node box (each side): stray Gaussians
/// do not set its size.
const EXTENT_QUANTILE: f32 = 0.05;

/// An instance's core: its rows, in row order, and its node box when it has one.
#[derive(Clone, Debug, Default)]
pub struct Core {
    pub rows: Vec<u32>,
    pub node_box: Option<(Vec3, Vec3)>,
}

impl Core {
    /// Centre and size: the node box, or, for an instance with none yet, its Gaussians' means between the
    /// 5 % and 95 % quantiles per axis. The node's box, because Gaussians re-labelled by a few spilled masks
    /// (the table around a laptop) would double an object's size.
    pub fn extent(&self, scene: &SplatScene) -> Option<(Vec3, Vec3)> {
        let (min, max) = self.node_box.or_else(|| {
            let means = &scene.params().means;
            let points: Vec<Vec3> =
                self.rows.iter().map(|&r| Vec3::from(means[r as usize])).filter(|p| p.is_finite()).collect();
            crate::graph::bounds::robust_box(&points, EXTENT_QUANTILE)
        })?;
        Some(((min + max) / 2.0, max - min))
    }
}

/// `instance`'s core (see the module documentation). An instance with no consistently voted Gaussian (one
/// detected in a few frames) is all core.
pub fn core_of(
    scene: &SplatScene,
    instance: Entity,
    id: u32,
    voxel_index: &VoxelIndex,
    blocks: &Query<&VoxelBlock>,
    config: &Config,
) -> Core {
    let rows = scene.rows_of(instance);
    let node_box = crate::graph::instance_box(instance, id, scene, voxel_index, blocks, &config.graph);
    let Some((min, max)) = node_box else {
        return Core { rows: rows.to_vec(), node_box };
    };
    let margin = Vec3::splat(CORE_MARGIN_VOXELS * config.voxel.size);
    let (lo, hi) = (min - margin, max + margin);
    let means = &scene.params().means;
    let rows = rows
        .iter()
        .copied()
        .filter(|&r| {
            let p = Vec3::from(means[r as usize]);
            p.cmpge(lo).all() && p.cmple(hi).all()
        })
        .collect();
    Core { rows, node_box }
}
