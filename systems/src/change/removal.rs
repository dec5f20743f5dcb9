//! Removal of the instances change detection found gone: their Gaussians pruned (the core's, see
//! [`super::core`]; the others carried the label onto another surface and stay, relabelled), their voxel votes cleared
//! and the voxels' links to their Gaussians dropped (so that what is there now can be seeded again), the
//! instance despawned (its graph node goes at the next build), the change logged. An Asset takes with it the
//! instances its node supported or contained that were not seen consistent in this session.

use bevy_ecs::entity::EntityHashSet;
use bevy_ecs::prelude::*;
use dgsg_components::CurrentFrame;
use dgsg_components::change::{ChangeEvidence, ChangeKind, ChangeLog, ChangeRecord};
use dgsg_components::frame::FeedStatus;
use dgsg_components::gaussian::{OfInstance, SeededBy};
use dgsg_components::graph::GraphNode;
use dgsg_components::graph::{GraphParent, NodeOf, Role};
use dgsg_components::instance::{DetectionCount, FusedFeature, InstanceId, InstanceIndex, Observations};
use dgsg_components::scene::SplatScene;
use dgsg_components::voxel::{VoxelBlock, VoxelIndex};

use super::PendingRemovals;
use super::identity::{RemovedInstance, RemovedInstances, instance_color};

/// Whether an instance was seen consistent in `session` (a check that passed).
fn seen_consistent(evidence: Option<&ChangeEvidence>, session: u32) -> bool {
    evidence.is_some_and(|e| e.checks.iter().any(|c| c.session == session && !c.inconsistent))
}

type RemovedItem<'a> =
    (&'a InstanceId, Option<&'a Observations>, Option<&'a ChangeEvidence>, &'a FusedFeature, &'a DetectionCount);

/// Applies the pending removals; see the module documentation.
#[allow(clippy::too_many_arguments)]
pub fn apply_removals(
    mut commands: Commands,
    config: Res<dgsg_components::Config>,
    status: Res<FeedStatus>,
    current: Res<CurrentFrame>,
    scene: Res<SplatScene>,
    mut pending: ResMut<PendingRemovals>,
    mut log: ResMut<ChangeLog>,
    mut index: ResMut<InstanceIndex>,
    mut voxel_index: ResMut<VoxelIndex>,
    mut removed: ResMut<RemovedInstances>,
    mut blocks: Query<&mut VoxelBlock>,
    instances: Query<RemovedItem>,
    seeded_by: Query<&SeededBy>,
    nodes: Query<(Entity, &NodeOf, &GraphNode, Option<&GraphParent>)>,
) {
    if pending.0.is_empty() {
        return;
    }
    let session = status.session();
    let frame = current.frame.as_ref().map_or(0, |f| f.index);
    // Each removed instance, then (for an Asset) what its node held that this session never saw.
    let mut queue: Vec<(Entity, u32, String)> =
        pending.0.drain(..).map(|(e, id)| (e, id, "inconsistent in enough recent views".to_string())).collect();
    let mut done = EntityHashSet::default();
    while let Some((entity, id, reason)) = queue.pop() {
        if !done.insert(entity) {
            continue;
        }
        let Ok((_, observations, evidence, feature, detections)) = instances.get(entity) else { continue };
        let core = super::core::core_of(&scene, entity, id, &voxel_index, &blocks.as_readonly(), &config);
        let extent = core.extent(&scene);
        let core = core.rows;
        let center = extent.map(|(c, _)| c.to_array());
        let category = observations.and_then(crate::graph::perceived_category);
        if let Some((center, size)) = extent {
            removed.0.push(RemovedInstance {
                id,
                session,
                frame,
                category: category.clone(),
                feature: feature.feature.clone(),
                size,
                center,
                color: instance_color(&scene, &core),
                observations: observations.map(|o| o.0.clone()).unwrap_or_default(),
                detections: detections.0,
                adopted: false,
                gaussians: scene.params().gather(&core),
            });
        }
        let gaussians: EntityHashSet = core.iter().map(|&r| scene.entity(r)).collect();
        clear_voxels(&mut blocks, &mut voxel_index, id, &gaussians);
        // In row order, not the set's hash order: despawns swap-remove rows, and the order they come in
        // decides the rows' layout (which must not depend on the entities' ids).
        for &r in &core {
            commands.entity(scene.entity(r)).despawn();
        }
        // The rest of what carried its label is another surface: it stays, with its voxel's vote now.
        let strays = scene.rows_of(entity).iter().map(|&r| scene.entity(r)).filter(|g| !gaussians.contains(g));
        relabel_strays(&mut commands, strays, &seeded_by, &blocks.as_readonly(), &index);
        commands.entity(entity).despawn();
        index.entities.remove(&id);
        log.records.push(ChangeRecord {
            session,
            frame,
            instance: id,
            kind: ChangeKind::Removed,
            category,
            from: center,
            to: None,
            size: extent.map(|(_, size)| size.to_array()),
            checks: evidence.map(|e| e.checks.iter().copied().collect()).unwrap_or_default(),
            reason,
        });
        // An Asset's node: what it supported or contained goes with it unless this session saw it.
        let Some((node, _, graph_node, _)) = nodes.iter().find(|(_, of, ..)| of.0 == entity) else { continue };
        if graph_node.role != Role::Asset {
            continue;
        }
        for (_, of, _, parent) in nodes.iter() {
            if parent.map(|p| p.0) != Some(node) || done.contains(&of.0) {
                continue;
            }
            let Ok((child_id, _, child_evidence, ..)) = instances.get(of.0) else { continue };
            if !seen_consistent(child_evidence, session) {
                queue.push((of.0, child_id.0, format!("went with its supporter, instance {id}")));
            }
        }
    }
}

/// Gives each of `strays` (Gaussians of a removed instance outside its core) the instance its seeding voxel
/// votes for now that the removed one's votes are gone, or no instance where none is left.
fn relabel_strays(
    commands: &mut Commands,
    strays: impl Iterator<Item = Entity>,
    seeded_by: &Query<&SeededBy>,
    blocks: &Query<&VoxelBlock>,
    index: &InstanceIndex,
) {
    for gaussian in strays {
        let voted = seeded_by
            .get(gaussian)
            .ok()
            .and_then(|s| blocks.get(s.block).ok().map(|b| crate::densify::voted_instance(&b.voxels[s.voxel as usize])))
            .and_then(|id| index.entities.get(&id).copied());
        match voted {
            Some(instance) => commands.entity(gaussian).insert(OfInstance(instance)),
            None => commands.entity(gaussian).remove::<OfInstance>(),
        };
    }
}

/// Removes `id`'s votes from the voxels it voted in and unlinks the voxels seeded by `gaussians`.
fn clear_voxels(blocks: &mut Query<&mut VoxelBlock>, voxel_index: &mut VoxelIndex, id: u32, gaussians: &EntityHashSet) {
    for block in voxel_index.blocks_of(id) {
        let Ok(mut block) = blocks.get_mut(block) else { continue };
        for voxel in block.voxels.iter_mut() {
            if voxel.gaussian.is_some_and(|g| gaussians.contains(&g)) {
                voxel.gaussian = None;
            }
        }
    }
    crate::instances::remove_votes(blocks, voxel_index, id);
}
