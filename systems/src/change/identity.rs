//! Additions and moves. An instance a revisit found (its `Born` session is the current one) becomes an
//! addition once it has `graph.min_detections` detections, the evidence the scene graph asks of any node.
//! Beyond the paper, which gives a moved object a new identity: an addition that matches an instance removed
//! in this session takes over its id, its views and detections (and so its caption, which the graph keys by
//! id), and the change log turns the removal into a move from the old centre to the new one.
//!
//! A match needs all three of:
//! - fused-feature cosine ≥ [`MOVE_MIN_FEATURE_COSINE`], the association's merge threshold (same-category
//!   features of the oracle and of CLIP sit above it, different categories below);
//! - the same perceived category, when both instances have one;
//! - sizes within [`MOVE_SIZE_FACTOR`] axis by axis (sorted extents, plus [`MOVE_SIZE_SLACK`]): the new
//!   instance has been seen from few views, so its box is partial, but a mug does not become a sofa;
//! - mean colours (of the Gaussians, sRGB) within [`MOVE_MAX_COLOR_DISTANCE`]: a red apple taken away and
//!   a yellow one brought are two changes, not a move, though their category features agree.
//!
//! Of several removed candidates, the most similar feature wins; each removed instance is adopted once.

use bevy_ecs::prelude::*;
use dgsg_components::change::{ChangeKind, ChangeLog, ChangeRecord};
use dgsg_components::frame::FeedStatus;
use dgsg_components::instance::{
    Born, DetectionCount, FusedFeature, InstanceId, InstanceIndex, Observations, ViewObservation,
};
use dgsg_components::scene::SplatScene;
use dgsg_components::voxel::{VoxelBlock, VoxelIndex};
use dgsg_components::{Config, CurrentFrame};
use glam::Vec3;
use std::collections::BTreeSet;

use crate::associate::{MERGE_MIN_FEATURE_COSINE, cosine, move_votes};

pub const MOVE_MIN_FEATURE_COSINE: f32 = MERGE_MIN_FEATURE_COSINE;
/// A partial view's box can be half the object's along an axis; twice is the other way round.
pub const MOVE_SIZE_FACTOR: f32 = 2.0;
/// Metres added to the size tolerance: thin objects (a book, a laptop) differ by a voxel or two in height.
pub const MOVE_SIZE_SLACK: f32 = 0.06;
/// Euclidean sRGB distance of two mean colours that still count as one object: lighting and a partial view
/// shift an object's mean colour by about 0.1; a red and a yellow apple are 0.6 apart.
pub const MOVE_MAX_COLOR_DISTANCE: f32 = 0.25;

/// What is kept of a removed instance, for a later addition that turns out to be the same object moved.
#[derive(Clone, Debug)]
pub struct RemovedInstance {
    pub id: u32,
    pub session: u32,
    pub frame: usize,
    pub category: Option<String>,
    pub feature: Vec<f32>,
    pub size: Vec3,
    pub center: Vec3,
    /// Mean sRGB colour of its Gaussians.
    pub color: Vec3,
    pub observations: Vec<ViewObservation>,
    pub detections: u32,
    pub adopted: bool,
    /// Its Gaussians as they were, so that the localized refinement can find where it used to be seen.
    pub gaussians: dgsg_components::splat::GaussianParams,
}

/// The instances removed so far, and the ids whose addition or move is already logged.
#[derive(Resource, Default, Debug)]
pub struct RemovedInstances(pub Vec<RemovedInstance>);

impl RemovedInstances {
    /// The boxes of the instances removed in `session`, grown by two voxels of `voxel_size`: where a removal
    /// uncovered the surface behind and beside it (Densify may seed there, Refine may move what it seeded).
    pub fn uncovered_boxes(&self, session: u32, voxel_size: f32) -> Vec<(Vec3, Vec3)> {
        let margin = 2.0 * voxel_size;
        self.0
            .iter()
            .filter(|r| r.session == session)
            .map(|r| (r.center - r.size / 2.0 - margin, r.center + r.size / 2.0 + margin))
            .collect()
    }
}

/// Whether `p` lies in one of `boxes`.
pub fn inside_any(boxes: &[(Vec3, Vec3)], p: Vec3) -> bool {
    boxes.iter().any(|&(lo, hi)| p.cmpge(lo).all() && p.cmple(hi).all())
}

/// Instance ids logged as additions (which may still become moves), and those that took an old identity.
#[derive(Resource, Default, Debug)]
pub struct SettledAdditions {
    pub added: BTreeSet<u32>,
    pub moved: BTreeSet<u32>,
}

/// Mean sRGB colour of the Gaussians of `rows` (clamped to [0, 1]): an instance's core.
pub fn instance_color(scene: &SplatScene, rows: &[u32]) -> Vec3 {
    let params = scene.params();
    let sum: Vec3 = rows
        .iter()
        .map(|&r| {
            dgsg_components::gaussian::rgb_from_sh0(Vec3::from(params.sh0[r as usize])).clamp(Vec3::ZERO, Vec3::ONE)
        })
        .sum();
    sum / rows.len().max(1) as f32
}

/// Whether two boxes' sizes are compatible (see the module documentation).
pub fn sizes_match(a: Vec3, b: Vec3) -> bool {
    let sorted = |v: Vec3| {
        let mut s = v.to_array();
        s.sort_by(f32::total_cmp);
        s
    };
    sorted(a)
        .iter()
        .zip(sorted(b))
        .all(|(&x, y)| x <= MOVE_SIZE_FACTOR * y + MOVE_SIZE_SLACK && y <= MOVE_SIZE_FACTOR * x + MOVE_SIZE_SLACK)
}

/// Whether a removed instance could be `category`/`feature`/`size`/`color` moved: its feature cosine if so,
/// else the first check that failed, in words (for the change log).
pub fn match_removed(
    removed: &RemovedInstance,
    category: Option<&str>,
    feature: &[f32],
    size: Vec3,
    color: Vec3,
) -> Result<f32, String> {
    if let (Some(a), Some(b)) = (removed.category.as_deref(), category)
        && a != b
    {
        return Err(format!("category {b} is not {a}"));
    }
    let similarity = cosine(&removed.feature, feature);
    if similarity < MOVE_MIN_FEATURE_COSINE {
        return Err(format!("feature cosine {similarity:.2} < {MOVE_MIN_FEATURE_COSINE}"));
    }
    if !sizes_match(removed.size, size) {
        let cm = |v: Vec3| format!("{:.0}×{:.0}×{:.0} cm", v.x * 100.0, v.y * 100.0, v.z * 100.0);
        return Err(format!("size {} against {}", cm(size), cm(removed.size)));
    }
    let distance = removed.color.distance(color);
    if distance > MOVE_MAX_COLOR_DISTANCE {
        return Err(format!("colour {distance:.2} apart (> {MOVE_MAX_COLOR_DISTANCE})"));
    }
    Ok(similarity)
}

type NewInstance<'a> =
    (Entity, &'a mut InstanceId, &'a FusedFeature, &'a mut DetectionCount, &'a mut Observations, &'a Born);

/// Logs the revisit's confirmed new instances as additions, or gives them the id of the removed instance
/// they are (a move); see the module documentation.
#[allow(clippy::too_many_arguments)]
pub fn settle_additions(
    config: Res<Config>,
    status: Res<FeedStatus>,
    current: Res<CurrentFrame>,
    scene: Res<SplatScene>,
    mut removed: ResMut<RemovedInstances>,
    mut settled: ResMut<SettledAdditions>,
    mut log: ResMut<ChangeLog>,
    mut index: ResMut<InstanceIndex>,
    mut voxel_index: ResMut<VoxelIndex>,
    mut blocks: Query<&mut VoxelBlock>,
    mut instances: Query<NewInstance>,
) {
    let session = status.session();
    let frame = current.frame.as_ref().map_or(0, |f| f.index);
    // Every confirmed instance of this revisit that has not taken an old identity: one logged as an addition
    // may still turn out to be a move, when the old place is found empty only later.
    let mut fresh: Vec<(Entity, u32)> = instances
        .iter()
        .filter(|(_, id, _, detections, _, born)| {
            born.session == session
                && session > 0
                && detections.confirmed(config.graph.min_detections)
                && !settled.moved.contains(&id.0)
        })
        .map(|(e, id, ..)| (e, id.0))
        .collect();
    fresh.sort_by_key(|&(_, id)| id);
    // An addition already logged is looked at again only while some removal of this session is unclaimed.
    let unclaimed = removed.0.iter().any(|r| !r.adopted && r.session == session);
    for (entity, new_id) in fresh {
        if !unclaimed && settled.added.contains(&new_id) {
            continue;
        }
        let Ok((_, mut id, fused, mut detections, mut observations, born)) = instances.get_mut(entity) else {
            continue;
        };
        let core = super::core::core_of(&scene, entity, id.0, &voxel_index, &blocks.as_readonly(), &config);
        let Some((center, size)) = core.extent(&scene) else { continue };
        let category = crate::graph::perceived_category(&observations);
        let color = instance_color(&scene, &core.rows);
        let verdicts: Vec<(usize, Result<f32, String>)> = removed
            .0
            .iter()
            .enumerate()
            .filter(|(_, r)| !r.adopted && r.session == session)
            .map(|(i, r)| (i, match_removed(r, category.as_deref(), &fused.feature, size, color)))
            .collect();
        let best =
            verdicts.iter().filter_map(|(i, v)| v.as_ref().ok().map(|&s| (*i, s))).max_by(|a, b| a.1.total_cmp(&b.1));
        let Some((which, similarity)) = best else {
            // The change log says why the closest candidate (by feature) was not this object moved.
            let closest = verdicts
                .iter()
                .filter_map(|(i, v)| v.as_ref().err().map(|why| (&removed.0[*i], why)))
                .max_by(|a, b| cosine(&a.0.feature, &fused.feature).total_cmp(&cosine(&b.0.feature, &fused.feature)));
            let mut reason = format!("new: first seen in frame {}, detected {} times", born.frame, detections.0);
            if let Some((candidate, why)) = closest {
                reason += &format!("; not instance {} moved: {why}", candidate.id);
            }
            if settled.added.insert(new_id) {
                log.records.push(ChangeRecord {
                    session,
                    frame,
                    instance: new_id,
                    kind: ChangeKind::Added,
                    category,
                    from: None,
                    to: Some(center.to_array()),
                    size: Some(size.to_array()),
                    checks: Vec::new(),
                    reason,
                });
            } else if let Some(record) =
                log.records.iter_mut().rev().find(|r| r.instance == new_id && r.kind == ChangeKind::Added)
            {
                record.to = Some(center.to_array());
                record.size = Some(size.to_array());
                record.reason = reason;
            }
            continue;
        };
        let old = &mut removed.0[which];
        old.adopted = true;
        let old_id = old.id;
        // The votes, the index and the views move to the old id; the entity (and its Gaussians) stay.
        let new_blocks = voxel_index.blocks_of(new_id);
        move_votes(&mut blocks, &new_blocks, new_id, old_id);
        voxel_index.merge_instance_blocks(new_id, old_id);
        index.entities.remove(&new_id);
        index.entities.insert(old_id, entity);
        id.0 = old_id;
        detections.0 += old.detections;
        let mut views = std::mem::take(&mut old.observations);
        views.append(&mut observations.0);
        observations.0 = views;
        settled.moved.insert(old_id);
        if settled.added.remove(&new_id) {
            log.records.retain(|r| !(r.instance == new_id && r.kind == ChangeKind::Added));
        }
        let from = old.center;
        let reason = format!(
            "moved {:.2} m: removed in frame {}, found again in frame {} as instance {new_id} (feature cosine {similarity:.2})",
            (center - from).length(),
            old.frame,
            born.frame,
        );
        match log.records.iter_mut().rev().find(|r| r.instance == old_id && r.kind == ChangeKind::Removed) {
            Some(record) => {
                record.kind = ChangeKind::Moved;
                record.to = Some(center.to_array());
                record.size = Some(size.to_array());
                record.reason = reason;
            }
            None => log.records.push(ChangeRecord {
                session,
                frame,
                instance: old_id,
                kind: ChangeKind::Moved,
                category,
                from: Some(from.to_array()),
                to: Some(center.to_array()),
                size: Some(size.to_array()),
                checks: Vec::new(),
                reason,
            }),
        }
    }
}

/// A revisit's Densify region for the current frame (see `DensifyRegion`): the voxels of observations that
/// went to an instance this revisit found (residual detections: additions and moved objects), those inside
/// the box of an instance removed in this revisit, grown by two voxels (what the removal uncovered), and
/// voxels no frame had observed before (space the map never covered: the map grows there as it would have
/// in the mapping session, and nothing it already held is touched).
#[allow(clippy::too_many_arguments)]
pub fn residual_densify_region(
    config: Res<Config>,
    status: Res<FeedStatus>,
    current: Res<CurrentFrame>,
    associations: Res<dgsg_components::voxel::FrameAssociations>,
    frame_voxels: Res<dgsg_components::voxel::FrameVoxels>,
    removed: Res<RemovedInstances>,
    index: Res<InstanceIndex>,
    voxel_index: Res<VoxelIndex>,
    born: Query<&Born>,
    blocks: Query<&VoxelBlock>,
    mut region: ResMut<dgsg_components::voxel::DensifyRegion>,
) {
    let Some(frame) = current.frame.as_ref() else { return };
    let session = status.session();
    region.stamp = Some((session, frame.index));
    region.voxels.clear();
    region.found.clear();
    if associations.stamp == region.stamp {
        for (instance, voxels) in associations.instances.iter().zip(&frame_voxels.of_observation) {
            let Some(id) = *instance else { continue };
            let found_now =
                index.entities.get(&id).and_then(|&e| born.get(e).ok()).is_some_and(|b| b.session == session);
            if found_now {
                region.voxels.extend(voxels.iter().copied());
                region.found.extend(voxels.iter().map(|&v| (v, id)));
            }
        }
    }
    // Never observed before this frame (Densify counts the frames that saw a voxel, after this system).
    for observed in &frame_voxels.observed {
        let (block, local) = dgsg_components::voxel::block_and_local(observed.voxel);
        let unseen = voxel_index
            .blocks
            .get(&block)
            .and_then(|&e| blocks.get(e).ok())
            .is_none_or(|b| b.voxels[VoxelBlock::voxel_index(local)].seen == 0);
        if unseen {
            region.voxels.insert(observed.voxel);
        }
    }
    let boxes = removed.uncovered_boxes(session, config.voxel.size);
    if boxes.is_empty() {
        return;
    }
    for observed in &frame_voxels.observed {
        if inside_any(&boxes, dgsg_components::voxel::voxel_center(observed.voxel, config.voxel.size)) {
            region.voxels.insert(observed.voxel);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_compare_sorted_extents_with_a_factor_and_slack() {
        let chair = Vec3::new(0.45, 0.45, 0.9);
        assert!(sizes_match(chair, Vec3::new(0.9, 0.3, 0.4)));
        assert!(!sizes_match(chair, Vec3::new(2.0, 0.9, 0.8)));
        // A thin book seen from above: its height differs by a voxel.
        assert!(sizes_match(Vec3::new(0.2, 0.15, 0.03), Vec3::new(0.18, 0.14, 0.07)));
        assert!(!sizes_match(Vec3::new(0.09, 0.09, 0.11), Vec3::new(0.45, 0.45, 0.9)));
    }

    #[test]
    fn a_move_needs_feature_category_and_size() {
        let removed = RemovedInstance {
            id: 7,
            session: 1,
            frame: 3,
            category: Some("chair".into()),
            feature: vec![1.0, 0.0],
            size: Vec3::new(0.45, 0.45, 0.9),
            center: Vec3::ZERO,
            color: Vec3::new(0.35, 0.22, 0.14),
            observations: vec![],
            detections: 5,
            adopted: false,
            gaussians: Default::default(),
        };
        let size = Vec3::new(0.4, 0.5, 0.85);
        let brown = Vec3::new(0.3, 0.25, 0.15);
        let refusal = |category: Option<&str>, feature: &[f32], size: Vec3, color: Vec3| {
            match_removed(&removed, category, feature, size, color).err().unwrap_or_default()
        };
        assert!(match_removed(&removed, Some("chair"), &[0.99, 0.1], size, brown).is_ok());
        assert!(match_removed(&removed, None, &[0.99, 0.1], size, brown).is_ok());
        assert!(refusal(Some("table"), &[0.99, 0.1], size, brown).starts_with("category"));
        assert!(refusal(Some("chair"), &[0.6, 0.8], size, brown).starts_with("feature"));
        assert!(refusal(Some("chair"), &[1.0, 0.0], Vec3::new(2.0, 1.0, 0.9), brown).starts_with("size"));
        // A yellow chair brought in is not the brown one moved.
        assert!(refusal(Some("chair"), &[1.0, 0.0], size, Vec3::new(0.85, 0.7, 0.15)).starts_with("colour"));
    }
}
