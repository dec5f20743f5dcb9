//! Instance bookkeeping after optimization: an instance whose Gaussians were all pruned is removed, with its
//! votes in the voxel grid.

use bevy_ecs::prelude::*;
use dgsg_components::gaussian::OfInstance;
use dgsg_components::instance::{InstanceId, InstanceIndex};
use dgsg_components::voxel::VoxelBlock;
use std::collections::{HashMap, HashSet};

/// Marks an instance that has had Gaussians, so that losing them all means they were pruned (an instance
/// whose voxels were all seeded by others never had any, and is kept for its votes).
#[derive(Component, Clone, Copy, Debug, Default)]
pub struct HadGaussians;

/// Removes the votes of `removed` instance ids from every voxel, and their hits from the totals so that
/// the other candidates' probabilities P_k(v) = c_k(v)/c(v) stay those of the remaining observations.
pub fn remove_votes(blocks: &mut Query<&mut VoxelBlock>, removed: &HashSet<u32>) {
    for mut block in blocks.iter_mut() {
        for voxel in block.voxels.iter_mut() {
            for slot in 0..voxel.candidate_ids.len() {
                if voxel.candidate_ids[slot] != 0 && removed.contains(&voxel.candidate_ids[slot]) {
                    voxel.total_hits = voxel.total_hits.saturating_sub(voxel.candidate_hits[slot]);
                    voxel.candidate_ids[slot] = 0;
                    voxel.candidate_hits[slot] = 0;
                }
            }
        }
    }
}

pub fn remove_pruned_instances(
    mut commands: Commands,
    mut index: ResMut<InstanceIndex>,
    instances: Query<(Entity, &InstanceId, Has<HadGaussians>)>,
    labels: Query<&OfInstance>,
    mut blocks: Query<&mut VoxelBlock>,
) {
    let mut counts: HashMap<Entity, u32> = HashMap::new();
    for label in &labels {
        *counts.entry(label.0).or_default() += 1;
    }
    let mut removed = HashSet::new();
    for (entity, id, had) in &instances {
        match (counts.get(&entity).copied().unwrap_or(0), had) {
            (0, true) => {
                commands.entity(entity).despawn();
                index.entities.remove(&id.0);
                removed.insert(id.0);
            }
            (n, false) if n > 0 => {
                commands.entity(entity).insert(HadGaussians);
            }
            _ => {}
        }
    }
    if !removed.is_empty() {
        tracing::debug!("removed {} instances whose Gaussians were all pruned", removed.len());
        remove_votes(&mut blocks, &removed);
    }
}
