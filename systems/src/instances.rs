//! Instance bookkeeping after optimization: an instance that had Gaussians and lost them all (pruned, or
//! taken by the instances their voxels vote for now) is removed, with its votes in the voxel grid.

use bevy_ecs::prelude::*;
use dgsg_components::instance::{InstanceId, InstanceIndex};
use dgsg_components::scene::SplatScene;
use dgsg_components::voxel::{VoxelBlock, VoxelIndex};

/// Removes the votes of instance `id` from the voxels of the blocks it voted in, and its hits from the
/// totals, so the other candidates' probabilities P_k(v) = c_k(v)/c(v) stay those of the remaining
/// observations.
pub fn remove_votes(blocks: &mut Query<&mut VoxelBlock>, index: &mut VoxelIndex, id: u32) {
    for entity in index.blocks_of(id) {
        let Ok(mut block) = blocks.get_mut(entity) else { continue };
        for voxel in block.voxels.iter_mut() {
            for slot in 0..voxel.candidate_ids.len() {
                if voxel.candidate_ids[slot] == id {
                    voxel.total_hits = voxel.total_hits.saturating_sub(voxel.candidate_hits[slot]);
                    voxel.candidate_ids[slot] = 0;
                    voxel.candidate_hits[slot] = 0;
                }
            }
        }
    }
    index.forget_instance(id);
}

/// Removes the instances the scene reports emptied (an instance whose voxels were all seeded by others never
/// had Gaussians, and is kept for its votes). Reads the scene, so it runs after the extract.
pub fn remove_emptied_instances(
    mut commands: Commands,
    mut scene: ResMut<SplatScene>,
    mut index: ResMut<InstanceIndex>,
    mut voxel_index: ResMut<VoxelIndex>,
    instances: Query<&InstanceId>,
    mut blocks: Query<&mut VoxelBlock>,
) {
    let emptied = scene.take_emptied();
    let mut removed = 0;
    for entity in emptied {
        // Merged away already, or holding Gaussians again.
        let Ok(id) = instances.get(entity) else { continue };
        if !scene.rows_of(entity).is_empty() {
            continue;
        }
        commands.entity(entity).despawn();
        index.entities.remove(&id.0);
        remove_votes(&mut blocks, &mut voxel_index, id.0);
        removed += 1;
    }
    if removed > 0 {
        tracing::debug!("removed {removed} instances whose Gaussians were all pruned or re-labelled");
    }
}
