//! Associate: cross-modal instance association (paper Sec. III-B). Each 2D observation O_i is scored
//! against the instances its voxels V_i^t already vote for,
//!
//! S(i, k) = λ1·S_geo + λ2·S_iou + λ3·S_sem,
//!
//! with S_geo the mean of P_k(v) = c_k(v)/c(v) over V_i^t, S_iou the IoU of the observed mask with the
//! rendered mask of instance k's Gaussians alone, and S_sem the cosine of the observation's feature with the
//! instance's fused feature. The best instance above τ absorbs the observation; otherwise it starts a new
//! instance. Scores are computed for all observations of a frame against the map as it was at the start of
//! the frame (in parallel), then applied in observation order.

use bevy_ecs::prelude::*;
use dgsg_components::backend::{RenderFailures, SplatRenderer};
use dgsg_components::frame::FeedStatus;
use dgsg_components::gaussian::OfInstance;
use dgsg_components::instance::{
    DetectionCount, FusedFeature, InstanceId, InstanceIndex, Observations, ViewObservation, VoxelCount,
};
use dgsg_components::keyframe::ViewKey;
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{SplatBackend, SplatCamera, SplatError, Subset};
use dgsg_components::voxel::{CANDIDATE_SLOTS, FrameVoxels, Voxel, VoxelBlock, VoxelIndex, block_and_local};
use dgsg_components::{Config, CurrentFrame, Observation};
use glam::IVec3;
use rayon::prelude::*;
use std::collections::HashMap;

/// Rendered alpha above this counts as inside an instance's silhouette: half coverage is the symmetric
/// choice between an opaque core and its soft falloff.
pub const SILHOUETTE_ALPHA: f32 = 0.5;

/// Two instances merge only when their fused features are at least this similar: same-category features of
/// the oracle and of CLIP sit above it, different categories below.
pub const MERGE_MIN_FEATURE_COSINE: f32 = 0.9;

/// The three terms of one (observation, instance) score.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScoreTerms {
    pub geo: f32,
    pub iou: f32,
    pub sem: f32,
}

impl ScoreTerms {
    pub fn total(&self, config: &dgsg_components::config::AssociationConfig) -> f32 {
        config.lambda_geo * self.geo + config.lambda_iou * self.iou + config.lambda_sem * self.sem
    }
}

/// The decision for one observation.
#[derive(Clone, Debug, PartialEq)]
pub enum Association {
    Fuse {
        instance_id: u32,
        score: f32,
    },
    New,
    /// Too small or without voxels: ignored.
    Skip,
}

/// Cosine similarity; 0 when either vector is empty, zero or of another length.
pub fn cosine(a: &[f32], b: &[f32]) -> f32 {
    if a.len() != b.len() || a.is_empty() {
        return 0.0;
    }
    let (mut dot, mut na, mut nb) = (0.0f32, 0.0f32, 0.0f32);
    for (x, y) in a.iter().zip(b) {
        dot += x * y;
        na += x * x;
        nb += y * y;
    }
    if na <= 0.0 || nb <= 0.0 { 0.0 } else { dot / (na.sqrt() * nb.sqrt()) }
}

/// IoU of a rendered alpha silhouette with an observed mask.
pub fn mask_iou(alpha: &[f32], mask: &[bool]) -> f32 {
    let (mut inter, mut union) = (0u32, 0u32);
    for (&a, &m) in alpha.iter().zip(mask) {
        let r = a > SILHOUETTE_ALPHA;
        inter += (r && m) as u32;
        union += (r || m) as u32;
    }
    if union == 0 { 0.0 } else { inter as f32 / union as f32 }
}

/// Adds one observation of `instance_id` to a voxel: its slot's count goes up, or it takes a free slot.
/// When all three slots are taken, the weakest candidate is evicted and the newcomer inherits its count
/// plus one (the Space-Saving rule: a candidate's count then over-estimates its true hits by at most the
/// evicted count, so a persistent instance is never locked out by older noise). The total c(v) always
/// counts. Returns (the id that gained a slot, the id that lost one), for the instances' voxel counts.
pub fn vote(voxel: &mut Voxel, instance_id: u32) -> (Option<u32>, Option<u32>) {
    voxel.total_hits += 1;
    if let Some(slot) = voxel.candidate_ids.iter().position(|&id| id == instance_id) {
        voxel.candidate_hits[slot] += 1;
        return (None, None);
    }
    if let Some(slot) = voxel.candidate_ids.iter().position(|&id| id == 0) {
        voxel.candidate_ids[slot] = instance_id;
        voxel.candidate_hits[slot] = 1;
        return (Some(instance_id), None);
    }
    let weakest = (0..CANDIDATE_SLOTS).min_by_key(|&s| voxel.candidate_hits[s]).expect("three slots");
    let evicted = voxel.candidate_ids[weakest];
    voxel.candidate_ids[weakest] = instance_id;
    voxel.candidate_hits[weakest] += 1;
    (Some(instance_id), Some(evicted))
}

/// Read-only view of the voxel grid for scoring.
pub struct VoxelLookup<'a> {
    pub index: &'a VoxelIndex,
    pub blocks: HashMap<Entity, &'a VoxelBlock>,
}

impl VoxelLookup<'_> {
    pub fn voxel(&self, v: IVec3) -> Option<&Voxel> {
        let (block, local) = block_and_local(v);
        let entity = self.index.blocks.get(&block)?;
        Some(&self.blocks.get(entity)?.voxels[VoxelBlock::voxel_index(local)])
    }
}

/// S_geo for every candidate of one observation: mean over its voxels of P_k(v) (voxels without
/// statistics count as 0).
pub fn geometric_scores(voxels: &[IVec3], lookup: &VoxelLookup) -> HashMap<u32, f32> {
    let mut sums: HashMap<u32, f32> = HashMap::new();
    for &v in voxels {
        let Some(voxel) = lookup.voxel(v) else {
            continue;
        };
        for &id in voxel.candidate_ids.iter().filter(|id| **id != 0) {
            *sums.entry(id).or_default() += voxel.probability(id);
        }
    }
    let n = voxels.len().max(1) as f32;
    sums.into_iter().map(|(id, s)| (id, s / n)).collect()
}

/// An instance as `decide` scores it: its entity, fused feature and detections so far.
#[derive(Clone, Copy, Debug)]
pub struct Candidate<'a> {
    pub entity: Entity,
    pub feature: &'a [f32],
    pub detections: u32,
}

/// Fragments of one object that an observation explains together (beyond the paper). An object seen
/// small (the living room's mug on its side table: 30–80 pixels, detected in a dozen frames of 90) starts
/// an instance at its first detection; at the next its voxels' votes are mostly the table's (3 cm voxels
/// hold both), the young instance's rendered mask is a few Gaussians, so its score stays under τ and the
/// detection starts another, which splits the object's votes further: the mug ended as five instances of
/// one detection each, none a node. The fragments that the observation's feature and each other's agree
/// on ([`MERGE_MIN_FEATURE_COSINE`]) and that are not yet confirmed objects (fewer detections than
/// `graph.min_detections`) are scored as one: their geometric terms add (they are shares of the same
/// voxels' votes, so the sum is at most 1), the mask and semantic terms are the best fragment's (the
/// union's mask would match at least as well). Above τ the observation joins the oldest fragment and the
/// others merge into it. Confirmed instances never enter a group: two books on a shelf stay two.
/// Returns (the instance kept, the group's score, the fragments merged into it).
pub fn fragment_group(
    terms: &HashMap<u32, ScoreTerms>,
    features: &HashMap<u32, Candidate>,
    observed: &[f32],
    config: &Config,
) -> Option<(u32, f32, Vec<u32>)> {
    let mut young: Vec<u32> = terms
        .keys()
        .copied()
        .filter(|id| {
            features.get(id).is_some_and(|c| {
                c.detections < config.graph.min_detections && cosine(observed, c.feature) >= MERGE_MIN_FEATURE_COSINE
            })
        })
        .collect();
    young.sort_unstable();
    let &oldest = young.first()?;
    let kept = features.get(&oldest)?.feature;
    young.retain(|id| {
        *id == oldest || features.get(id).is_some_and(|c| cosine(kept, c.feature) >= MERGE_MIN_FEATURE_COSINE)
    });
    if young.len() < 2 {
        return None;
    }
    let (mut geo, mut iou, mut sem) = (0.0f32, 0.0f32, 0.0f32);
    for id in &young {
        let t = terms[id];
        geo += t.geo;
        iou = iou.max(t.iou);
        sem = sem.max(t.sem);
    }
    let score = ScoreTerms { geo: geo.min(1.0), iou, sem }.total(&config.association);
    (score > config.association.tau).then(|| (oldest, score, young[1..].to_vec()))
}

/// What `decide` concluded for one observation.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    pub association: Association,
    pub terms: HashMap<u32, ScoreTerms>,
    /// Other instances the observation also explains above τ and whose features agree with the chosen one:
    /// one object first seen in parts, to merge into one.
    pub merge_with: Vec<u32>,
    /// Renders of candidate masks that failed (their IoU counted as 0).
    pub render_failures: Vec<SplatError>,
}

/// Scores every observation of the frame against the map as it was at the frame's start (in parallel) and
/// decides what to do with each. `features` are the instances' fused features by id.
#[allow(clippy::too_many_arguments)]
pub fn decide(
    observations: &[Observation],
    voxels_of_observation: &[Vec<IVec3>],
    lookup: &VoxelLookup,
    features: &HashMap<u32, Candidate>,
    scene: &SplatScene,
    renderer: &dyn SplatBackend,
    camera: Option<&SplatCamera>,
    config: &Config,
) -> Vec<Decision> {
    let options = config.raster.options();
    observations
        .par_iter()
        .zip(voxels_of_observation.par_iter())
        .map(|(obs, voxels)| {
            let mut decision = Decision {
                association: Association::Skip,
                terms: HashMap::new(),
                merge_with: Vec::new(),
                render_failures: Vec::new(),
            };
            if obs.area < config.association.min_mask_pixels || voxels.is_empty() {
                return decision;
            }
            let weights = &config.association;
            for (id, geo) in geometric_scores(voxels, lookup) {
                let Some(&Candidate { entity, feature, .. }) = features.get(&id) else {
                    continue;
                };
                let sem = cosine(&obs.feature, feature);
                // A candidate that could not pass τ even with a perfect mask match can neither be chosen nor
                // merged: its mask is not rendered (it is most of the stage's time), and its IoU counts as 0.
                let could_pass = weights.lambda_geo * geo + weights.lambda_iou + weights.lambda_sem * sem > weights.tau;
                let iou = match camera {
                    Some(camera) if could_pass && !scene.rows_of(entity).is_empty() => {
                        match renderer.render_alpha(scene, Subset::Instance(entity), camera, &options) {
                            Ok(alpha) => mask_iou(&alpha, &obs.mask.pixels),
                            Err(e) => {
                                decision.render_failures.push(e);
                                0.0
                            }
                        }
                    }
                    _ => 0.0,
                };
                decision.terms.insert(id, ScoreTerms { geo, iou, sem });
            }
            let best = decision
                .terms
                .iter()
                .map(|(&id, t)| (id, t.total(&config.association)))
                // Ties go to the older (smaller) id, so the outcome does not depend on hash order.
                .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)));
            decision.association = match best {
                Some((instance_id, score)) if score > config.association.tau => {
                    Association::Fuse { instance_id, score }
                }
                _ => Association::New,
            };
            if decision.association == Association::New
                && config.association.group_fragments
                && let Some((instance_id, score, rest)) =
                    fragment_group(&decision.terms, features, &obs.feature, config)
            {
                decision.association = Association::Fuse { instance_id, score };
                decision.merge_with = rest;
                return decision;
            }
            // An observation that two instances both explain above τ shows that they are one object seen in
            // parts (a first view too partial for its rendered mask to match a later, fuller one). A
            // detection that merged two neighbouring objects also scores on both, so the instances must agree
            // semantically too.
            if let Association::Fuse { instance_id, .. } = decision.association {
                let chosen = features.get(&instance_id).map(|f| f.feature);
                let mut merge_with: Vec<u32> = decision
                    .terms
                    .iter()
                    .filter(|&(&other, t)| {
                        other != instance_id
                            && t.total(&config.association) > config.association.tau
                            && matches!((chosen, features.get(&other)), (Some(a), Some(b)) if cosine(a, b.feature) >= MERGE_MIN_FEATURE_COSINE)
                    })
                    .map(|(&other, _)| other)
                    .collect();
                merge_with.sort_unstable();
                decision.merge_with = merge_with;
            }
            decision
        })
        .collect()
}

type InstanceItem<'a> =
    (Entity, &'a InstanceId, &'a mut FusedFeature, &'a mut VoxelCount, &'a mut DetectionCount, &'a mut Observations);

/// The Associate stage's system.
#[allow(clippy::too_many_arguments)]
pub fn associate_observations(
    mut commands: Commands,
    config: Res<Config>,
    current: Res<CurrentFrame>,
    status: Res<FeedStatus>,
    frame_voxels: Res<FrameVoxels>,
    mut voxel_index: ResMut<VoxelIndex>,
    mut instance_index: ResMut<InstanceIndex>,
    scene: Res<SplatScene>,
    renderer: Res<SplatRenderer>,
    mut failures: ResMut<RenderFailures>,
    mut merges: ResMut<PendingMerges>,
    mut associations: ResMut<dgsg_components::voxel::FrameAssociations>,
    mut blocks: Query<&mut VoxelBlock>,
    mut instances: Query<InstanceItem>,
) {
    let Some(frame) = current.frame.as_ref() else {
        return;
    };
    associations.stamp = Some((status.session(), frame.index));
    associations.instances.clear();
    if current.observations.is_empty() {
        return;
    }
    let camera = frame
        .world_from_camera
        .map(|world_from_camera| SplatCamera { intrinsics: frame.intrinsics, world_from_camera });
    let decisions = {
        // The map as it was at the start of the frame: scores and merges read it, applying changes it.
        let features: HashMap<u32, Candidate> = instances
            .iter()
            .map(|(entity, id, f, _, detections, _)| {
                (id.0, Candidate { entity, feature: f.feature.as_slice(), detections: detections.0 })
            })
            .collect();
        let block_refs: HashMap<Entity, &VoxelBlock> =
            voxel_index.blocks.values().filter_map(|&e| blocks.get(e).ok().map(|b| (e, b))).collect();
        let lookup = VoxelLookup { index: &voxel_index, blocks: block_refs };
        decide(
            &current.observations,
            &frame_voxels.of_observation,
            &lookup,
            &features,
            &scene,
            renderer.0.as_ref(),
            camera.as_ref(),
            &config,
        )
    };
    let image_pixels = frame.depth.len() as u32;
    let key = status.view_key(frame.index);
    for ((obs, voxels), decision) in current.observations.iter().zip(&frame_voxels.of_observation).zip(decisions) {
        for e in &decision.render_failures {
            failures.record("associate", renderer.0.name(), e);
        }
        if tracing::enabled!(tracing::Level::TRACE) {
            let mut terms: Vec<_> = decision.terms.iter().map(|(id, t)| (*id, t.geo, t.iou, t.sem)).collect();
            terms.sort_by_key(|t| t.0);
            tracing::trace!(
                frame = frame.index,
                label = obs.label.as_deref().unwrap_or(""),
                area = obs.area,
                voxels = voxels.len(),
                "{:?}; candidates (id, geo, iou, sem): {terms:?}",
                decision.association
            );
        }
        let (instance_id, score) = match decision.association {
            Association::Skip => {
                associations.instances.push(None);
                continue;
            }
            Association::Fuse { instance_id, score } => {
                merges
                    .0
                    .extend(decision.merge_with.iter().map(|&other| (instance_id.min(other), instance_id.max(other))));
                (instance_id, score)
            }
            Association::New => {
                let id = instance_index.next_id;
                instance_index.next_id += 1;
                let entity = commands
                    .spawn((
                        InstanceId(id),
                        FusedFeature { feature: obs.feature.clone(), weight: 1.0 },
                        VoxelCount(0),
                        DetectionCount(1),
                        Observations(vec![view(key, frame, obs, image_pixels)]),
                        dgsg_components::instance::Born { session: status.session(), frame: frame.index },
                    ))
                    .id();
                instance_index.entities.insert(id, entity);
                (id, f32::NAN)
            }
        };
        associations.instances.push(Some(instance_id));
        let (gained, lost) = apply_votes(&mut blocks, &mut voxel_index, voxels, instance_id);
        adjust_voxel_counts(&mut instances, &mut commands, &instance_index, instance_id, gained, &lost);
        if score.is_finite() {
            let Some(&entity) = instance_index.entities.get(&instance_id) else {
                continue;
            };
            let Ok((_, _, mut fused, count, mut detections, mut observations)) = instances.get_mut(entity) else {
                continue;
            };
            // w = |V_i^t| / V̂ · S: a detection covering more of the instance, and matching it better, moves
            // the fused feature more.
            let w = voxels.len() as f32 / count.0.max(1) as f32 * score;
            fuse_feature(&mut fused, &obs.feature, w);
            detections.0 += 1;
            observations.0.push(view(key, frame, obs, image_pixels));
        }
    }
}

fn view(key: ViewKey, frame: &dgsg_components::Frame, obs: &Observation, image_pixels: u32) -> ViewObservation {
    ViewObservation {
        view: key,
        world_from_camera: frame.world_from_camera.unwrap_or_default(),
        mask_pixels: obs.area,
        image_pixels,
        label: obs.label.clone(),
        mask: dgsg_components::instance::MaskCrop::from_mask(&obs.mask, obs.bbox),
    }
}

/// F ← (F·W + f·w) / (W + w), W ← W + w, renormalized to unit length (features are compared by cosine).
pub fn fuse_feature(fused: &mut FusedFeature, feature: &[f32], w: f32) {
    if !(w.is_finite() && w > 0.0) || feature.len() != fused.feature.len() {
        return;
    }
    let total = fused.weight + w;
    for (f, x) in fused.feature.iter_mut().zip(feature) {
        *f = (*f * fused.weight + x * w) / total;
    }
    let norm = fused.feature.iter().map(|v| v * v).sum::<f32>().sqrt();
    if norm > 0.0 {
        fused.feature.iter_mut().for_each(|v| *v /= norm);
    }
    fused.weight = total;
}

/// Votes `instance_id` into every voxel of `voxels`, block by block, and notes the blocks it votes in.
/// Returns how many voxels it newly entered and, per evicted instance, how many it left.
fn apply_votes(
    blocks: &mut Query<&mut VoxelBlock>,
    index: &mut VoxelIndex,
    voxels: &[IVec3],
    instance_id: u32,
) -> (u32, HashMap<u32, u32>) {
    let mut gained = 0;
    let mut lost: HashMap<u32, u32> = HashMap::new();
    let mut by_block: Vec<(IVec3, usize)> = voxels
        .iter()
        .map(|&v| {
            let (b, l) = block_and_local(v);
            (b, VoxelBlock::voxel_index(l))
        })
        .collect();
    by_block.sort_by_key(|(b, i)| (b.z, b.y, b.x, *i));
    let mut i = 0;
    while i < by_block.len() {
        let block = by_block[i].0;
        let end = i + by_block[i..].iter().take_while(|(b, _)| *b == block).count();
        if let Some(mut voxels) = index.blocks.get(&block).and_then(|&e| blocks.get_mut(e).ok()) {
            index.note_vote(instance_id, block);
            for &(_, local) in &by_block[i..end] {
                let (g, l) = vote(&mut voxels.voxels[local], instance_id);
                gained += g.is_some() as u32;
                if let Some(l) = l {
                    *lost.entry(l).or_default() += 1;
                }
            }
        }
        i = end;
    }
    (gained, lost)
}

fn adjust_voxel_counts(
    instances: &mut Query<InstanceItem>,
    commands: &mut Commands,
    index: &InstanceIndex,
    instance_id: u32,
    gained: u32,
    lost: &HashMap<u32, u32>,
) {
    let mut add = |id: u32, delta: i64| {
        let Some(&entity) = index.entities.get(&id) else {
            return;
        };
        match instances.get_mut(entity) {
            Ok((_, _, _, mut count, ..)) => count.0 = (count.0 as i64 + delta).max(0) as u32,
            // Created this frame: its components are not applied yet, so the count goes in with a command.
            Err(_) => {
                commands.entity(entity).insert(VoxelCount(delta.max(0) as u32));
            }
        }
    };
    add(instance_id, gained as i64);
    for (&id, &n) in lost {
        add(id, -(n as i64));
    }
}

/// Pairs of instance ids (kept, merged into it) that the Associate stage found to be one object.
#[derive(Resource, Default, Debug)]
pub struct PendingMerges(pub Vec<(u32, u32)>);

/// Moves `gone`'s votes to `keep` in the blocks `gone` votes in: its hits join `keep`'s slot, or take over
/// its own slot where `keep` has none. Returns the voxels only `gone` voted for, which `keep` gains.
pub fn move_votes(blocks: &mut Query<&mut VoxelBlock>, block_entities: &[Entity], gone: u32, keep: u32) -> u32 {
    let mut gained = 0;
    for &entity in block_entities {
        let Ok(mut block) = blocks.get_mut(entity) else { continue };
        for voxel in block.voxels.iter_mut() {
            let Some(g) = voxel.candidate_ids.iter().position(|&id| id == gone) else {
                continue;
            };
            let hits = voxel.candidate_hits[g];
            voxel.candidate_ids[g] = 0;
            voxel.candidate_hits[g] = 0;
            match voxel.candidate_ids.iter().position(|&id| id == keep) {
                Some(k) => voxel.candidate_hits[k] += hits,
                None => {
                    voxel.candidate_ids[g] = keep;
                    voxel.candidate_hits[g] = hits;
                    gained += 1;
                }
            }
        }
    }
    gained
}

/// Merges the instances of `PendingMerges`: the older (smaller) id keeps the object; the other's
/// Gaussians, voxel votes, fused feature, detections and views move to it, and it is despawned. Only the
/// blocks the merged instance votes in and its own Gaussians are visited.
#[allow(clippy::too_many_arguments)]
pub fn merge_instances(
    mut commands: Commands,
    mut merges: ResMut<PendingMerges>,
    mut index: ResMut<InstanceIndex>,
    mut voxel_index: ResMut<VoxelIndex>,
    scene: Res<SplatScene>,
    mut instances: Query<InstanceItem>,
    mut labels: Query<&mut OfInstance>,
    mut blocks: Query<&mut VoxelBlock>,
) {
    if merges.0.is_empty() {
        return;
    }
    let mut merged_into: HashMap<u32, u32> = HashMap::new();
    let resolve = |map: &HashMap<u32, u32>, mut id: u32| {
        while let Some(&next) = map.get(&id) {
            id = next;
        }
        id
    };
    let mut despawned: Vec<(u32, Entity)> = Vec::new();
    for (keep, gone) in std::mem::take(&mut merges.0) {
        let (keep, gone) = (resolve(&merged_into, keep), resolve(&merged_into, gone));
        let (keep, gone) = (keep.min(gone), keep.max(gone));
        if keep == gone {
            continue;
        }
        let (Some(&keep_entity), Some(&gone_entity)) = (index.entities.get(&keep), index.entities.get(&gone)) else {
            continue;
        };
        let gone_blocks = voxel_index.blocks_of(gone);
        let gained_voxels = move_votes(&mut blocks, &gone_blocks, gone, keep);
        voxel_index.merge_instance_blocks(gone, keep);
        let Ok([mut kept, mut taken]) = instances.get_many_mut([keep_entity, gone_entity]) else {
            continue;
        };
        let gone_feature = std::mem::take(&mut taken.2.feature);
        let gone_weight = taken.2.weight;
        fuse_feature(&mut kept.2, &gone_feature, gone_weight);
        // V̂ counts the voxels the instance holds a slot in; those both held are counted once.
        kept.3.0 += gained_voxels;
        kept.4.0 += taken.4.0;
        let views = std::mem::take(&mut taken.5.0);
        kept.5.0.extend(views);
        commands.entity(gone_entity).despawn();
        index.entities.remove(&gone);
        merged_into.insert(gone, keep);
        despawned.push((gone, gone_entity));
        tracing::debug!("merged instance {gone} into {keep}");
    }
    // Each merged instance's Gaussians go straight to the instance that finally holds the object (the
    // scene lists them as they were when the frame's merges began).
    for (gone, gone_entity) in despawned {
        let Some(&root) = index.entities.get(&resolve(&merged_into, gone)) else { continue };
        for &row in scene.rows_of(gone_entity) {
            if let Ok(mut label) = labels.get_mut(scene.entity(row)) {
                label.0 = root;
            }
        }
    }
}
