//! The Gaussians an unconfirmed instance of a revisit seeded over the map, dropped when the revisit ends.
//!
//! An instance a revisit finds reseeds the voxels its observations cover, over the Gaussians already there
//! (Densify's `ReseededOver`): a small object put on a surface shares that surface's 3 cm voxels, and
//! without Gaussians of its own it could not be associated again (the living room's laptop on the dining
//! table, detected 4 times). It reseeds from its first detection, before it has the evidence an addition
//! needs (`graph.min_detections`). One that never gets it (a false positive, a piece of a split mask) left
//! its copies of the surface in the map: in the living room's revisit one detection put 593 Gaussians over
//! the rug's 829, and the semantic map counted them as the trash bin its feature was nearest to (revisit
//! mIoU 0.86 against the mapping session's 0.95; the office's 0.77 against 0.95). When the revisit ends,
//! those copies go and each voxel links back to the Gaussian it held before.

use bevy_ecs::entity::EntityHashSet;
use bevy_ecs::prelude::*;
use dgsg_components::Config;
use dgsg_components::frame::FeedStatus;
use dgsg_components::gaussian::{OfInstance, ReseededOver, SeededBy};
use dgsg_components::instance::{Born, DetectionCount};
use dgsg_components::scene::SplatScene;
use dgsg_components::voxel::VoxelBlock;

/// Whether an instance is one this `session` found and never confirmed.
pub fn unconfirmed_in(session: u32, born: &Born, detections: &DetectionCount, min_detections: u32) -> bool {
    born.session == session && !detections.confirmed(min_detections)
}

/// The Refine stage's first step when a revisit ends (run condition [`crate::session_ended`]; before the
/// localized refinement fits the region):
/// despawns the reseeded Gaussians of the instances the revisit found and never confirmed, and points their
/// voxels back at the Gaussians they were seeded over (a tombstone where that one was pruned since, as
/// pruning leaves it). The instances themselves stay, with their votes: they never make a node.
pub fn drop_unconfirmed_reseeds(
    mut commands: Commands,
    config: Res<Config>,
    status: Res<FeedStatus>,
    scene: Res<SplatScene>,
    reseeded: Query<(Entity, &ReseededOver, &OfInstance, &SeededBy)>,
    instances: Query<(Entity, &Born, &DetectionCount)>,
    mut blocks: Query<&mut VoxelBlock>,
) {
    let session = status.session();
    let min_detections = config.graph.min_detections;
    // The few instances first, so the walk over the reseeded Gaussians looks each label up in a set.
    let unconfirmed: EntityHashSet = instances
        .iter()
        .filter(|(_, born, detections)| unconfirmed_in(session, born, detections, min_detections))
        .map(|(instance, ..)| instance)
        .collect();
    if unconfirmed.is_empty() {
        return;
    }
    let mut dropped: Vec<(u32, Entity, Entity, SeededBy)> = reseeded
        .iter()
        .filter(|(_, _, label, _)| unconfirmed.contains(&label.0))
        .filter_map(|(gaussian, over, _, seeded)| scene.row(gaussian).map(|row| (row, gaussian, over.0, *seeded)))
        .collect();
    // In row order, not the query's: despawns swap-remove rows, and the order they come in decides the rows'
    // layout (which must not depend on the entities' ids).
    dropped.sort_by_key(|&(row, ..)| row);
    for &(_, gaussian, over, seeded) in &dropped {
        if let Ok(mut block) = blocks.get_mut(seeded.block) {
            let voxel = &mut block.voxels[seeded.voxel as usize];
            if voxel.gaussian == Some(gaussian) {
                voxel.gaussian = Some(over);
            }
        }
        commands.entity(gaussian).despawn();
    }
    if !dropped.is_empty() {
        tracing::debug!(session, dropped = dropped.len(), "dropped the reseeds of unconfirmed instances");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_this_sessions_instances_below_the_evidence_are_unconfirmed() {
        let born = |session| Born { session, frame: 0 };
        assert!(unconfirmed_in(1, &born(1), &DetectionCount(2), 3));
        assert!(!unconfirmed_in(1, &born(1), &DetectionCount(3), 3), "confirmed at the evidence");
        assert!(!unconfirmed_in(1, &born(0), &DetectionCount(1), 3), "an older instance is not the revisit's");
    }
}
