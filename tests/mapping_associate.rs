//! Associate on a constructed scene: two planes side by side, seen from a slowly moving camera, with
//! ground-truth masks as observations. Each plane must become exactly one instance, by geometry and
//! semantics together, and by the rendered-mask IoU alone.

mod common;

use bevy_ecs::prelude::*;
use dgsg::engine::Engine;
use dgsg_components::gaussian::{Gaussian, OfInstance};
use dgsg_components::instance::{DetectionCount, InstanceId};
use dgsg_components::{Config, CurrentFrame, Frame, Image, Intrinsics, Observation};
use dgsg_systems::associate::{Candidate, ScoreTerms, cosine, fragment_group, fuse_feature, mask_iou, vote};

use std::collections::HashMap;

const W: u32 = 64;
const H: u32 = 48;

/// The camera looks along +z from (x0, 0, 0); the plane z = 2 holds object 1 for x < 0 and object 2 for
/// x ≥ 0 (object 2 sits 0.3 m further back, so the two never share voxels).
fn frame(index: usize, x0: f32) -> Frame {
    common::ray_frame(index, intrinsics(), x0, true, |rx, _| {
        // World x of the ray at z = 2.
        if x0 + rx * 2.0 < 0.0 { (2.0, 1, [200, 40, 40]) } else { (2.3, 2, [40, 40, 200]) }
    })
}

fn intrinsics() -> Intrinsics {
    Intrinsics { width: W, height: H, fx: 50.0, fy: 50.0, cx: W as f32 / 2.0, cy: H as f32 / 2.0 }
}

/// Observations straight from the ground-truth ids; the feature is a one-hot of the id.
fn gt_perception(mut current: ResMut<CurrentFrame>) {
    let Some(f) = current.frame.as_ref() else { return };
    let ids = f.gt_instances.clone().unwrap();
    current.observations = [1u16, 2]
        .into_iter()
        .map(|id| {
            let mask = Image::from_pixels(W, H, ids.pixels.iter().map(|&v| v == id).collect()).unwrap();
            let area = mask.pixels.iter().filter(|m| **m).count() as u32;
            let mut feature = vec![0.0; 4];
            feature[id as usize] = 1.0;
            Observation { bbox: [0, 0, W, H], mask, area, feature, score: 1.0, label: None }
        })
        .collect();
}

fn run(config: Config, frames: usize) -> Engine {
    let mut engine = Engine::new(config);
    engine.replace_system("perceive", gt_perception).unwrap();
    engine.attach_frames((0..frames).map(|i| frame(i, -0.1 + 0.05 * i as f32)));
    assert_eq!(engine.run_feed(|_| {}).unwrap(), frames);
    engine
}

fn check_two_instances(engine: &mut Engine, frames: u32) {
    let world = &mut engine.world;
    let mut instances = world.query::<(Entity, &InstanceId, &DetectionCount)>();
    let found: Vec<_> = instances.iter(world).map(|(e, id, d)| (e, id.0, d.0)).collect();
    assert_eq!(found.len(), 2, "{found:?}");
    assert!(found.iter().all(|(_, _, detections)| *detections == frames), "{found:?}");
    // Every Gaussian belongs to the instance of the plane it sits on.
    let mut gaussians = world.query::<(&Gaussian, &OfInstance)>();
    let mut instance_of_plane = [None, None];
    let mut count = 0;
    for (mean, of) in gaussians.iter(world) {
        let plane = if mean.mean.z < 2.15 { 0 } else { 1 };
        assert_eq!(*instance_of_plane[plane].get_or_insert(of.0), of.0);
        count += 1;
    }
    assert!(count > 100);
    assert_ne!(instance_of_plane[0], instance_of_plane[1]);
}

#[test]
fn each_plane_becomes_one_instance() {
    let mut engine = run(Config::default(), 5);
    check_two_instances(&mut engine, 5);
}

#[test]
fn rendered_mask_iou_alone_associates_across_views() {
    // With only the IoU term, fusing needs the rendered silhouette of the instance's Gaussians to overlap
    // the new mask: this fails unless the subset render, the camera and the voxel→Gaussian links agree.
    let mut config = Config::default();
    config.association.lambda_geo = 0.0;
    config.association.lambda_sem = 0.0;
    config.association.lambda_iou = 1.0;
    config.association.tau = 0.5;
    let mut engine = run(config, 4);
    check_two_instances(&mut engine, 4);
}

#[test]
fn without_any_evidence_every_observation_is_new() {
    let mut config = Config::default();
    config.association.tau = 1.0; // no score can exceed it
    let mut engine = run(config, 3);
    let n = engine.world.query::<&InstanceId>().iter(&engine.world).count();
    assert_eq!(n, 6);
}

#[test]
fn voxel_slots_evict_the_weakest_with_space_saving_counts() {
    let mut v = dgsg_components::voxel::Voxel::default();
    assert_eq!(vote(&mut v, 7), (Some(7), None));
    vote(&mut v, 7);
    vote(&mut v, 8);
    vote(&mut v, 9);
    vote(&mut v, 9);
    assert_eq!(v.candidate_ids, [7, 8, 9]);
    assert_eq!(v.candidate_hits, [2, 1, 2]);
    // A fourth instance replaces the weakest (8) and inherits its count plus one.
    assert_eq!(vote(&mut v, 10), (Some(10), Some(8)));
    assert_eq!(v.candidate_ids, [7, 10, 9]);
    assert_eq!(v.candidate_hits, [2, 2, 2]);
    assert_eq!(v.total_hits, 6);
    assert!((v.probability(7) - 2.0 / 6.0).abs() < 1e-6);
    assert_eq!(v.probability(8), 0.0);
}

#[test]
fn young_fragments_of_one_object_are_scored_together_and_confirmed_instances_never() {
    let config = Config::default();
    const MUG: &[f32] = &[1.0, 0.0];
    const TABLE: &[f32] = &[0.0, 1.0];
    let candidate =
        |feature: &'static [f32], detections| Candidate { entity: Entity::PLACEHOLDER, feature, detections };
    // Two fragments of a mug, one detection each, and the table it stands on. Alone each fragment scores
    // 0.4·0.15 + 0.4·0.3 + 0.2·1 = 0.38 < τ = 0.4 (the living room's mug at frame 65).
    let mut features: HashMap<u32, Candidate> = HashMap::new();
    features.insert(14, candidate(MUG, 1));
    features.insert(52, candidate(MUG, 1));
    features.insert(6, candidate(TABLE, 30));
    let mut terms = HashMap::new();
    terms.insert(14, ScoreTerms { geo: 0.15, iou: 0.3, sem: 1.0 });
    terms.insert(52, ScoreTerms { geo: 0.15, iou: 0.1, sem: 1.0 });
    terms.insert(6, ScoreTerms { geo: 0.6, iou: 0.1, sem: 0.0 });
    assert!(terms.values().all(|t| t.total(&config.association) < config.association.tau));
    // Together: 0.4·(0.15 + 0.15) + 0.4·0.3 + 0.2·1 = 0.44, into the older fragment.
    let (kept, score, merged) = fragment_group(&terms, &features, MUG, &config).expect("one object");
    assert_eq!((kept, merged), (14, vec![52]));
    assert!((score - 0.44).abs() < 1e-6, "{score}");
    // A fragment that is already a confirmed object (3 detections) is not a fragment: no group.
    features.insert(52, candidate(MUG, config.graph.min_detections));
    assert_eq!(fragment_group(&terms, &features, MUG, &config), None);
    // Nor one whose feature is another object's.
    features.insert(52, candidate(TABLE, 1));
    assert_eq!(fragment_group(&terms, &features, MUG, &config), None);
    // Together still under τ: no group.
    features.insert(52, candidate(MUG, 1));
    terms.insert(52, ScoreTerms { geo: 0.0, iou: 0.0, sem: 1.0 });
    assert_eq!(fragment_group(&terms, &features, MUG, &config), None);
}

#[test]
fn scoring_helpers_are_exact_on_small_cases() {
    assert!((cosine(&[1.0, 0.0], &[1.0, 1.0]) - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-6);
    assert_eq!(cosine(&[1.0], &[1.0, 0.0]), 0.0);
    assert_eq!(cosine(&[0.0, 0.0], &[1.0, 0.0]), 0.0);
    let alpha = [0.9, 0.9, 0.1, 0.6];
    let mask = [true, false, true, true];
    assert!((mask_iou(&alpha, &mask) - 2.0 / 4.0).abs() < 1e-6);
    let mut fused = dgsg_components::instance::FusedFeature { feature: vec![1.0, 0.0], weight: 1.0 };
    fuse_feature(&mut fused, &[0.0, 1.0], 1.0);
    assert!((fused.feature[0] - fused.feature[1]).abs() < 1e-6 && (fused.weight - 2.0).abs() < 1e-6);
    fuse_feature(&mut fused, &[0.0, 1.0], f32::NAN);
    assert_eq!(fused.weight, 2.0);
}

#[test]
fn an_instance_whose_gaussians_are_all_pruned_is_removed_with_its_votes() {
    use dgsg_components::instance::InstanceIndex;
    use dgsg_components::voxel::VoxelBlock;
    let mut engine = run(Config::default(), 3);
    // Make every Gaussian of one instance transparent; the next keyframe update prunes them.
    let victim = {
        let world = &mut engine.world;
        let mut q = world.query::<(&OfInstance, &mut Gaussian)>();
        let victim = q.iter(world).next().unwrap().0.0;
        for (of, mut opacity) in q.iter_mut(world) {
            if of.0 == victim {
                opacity.opacity_logit = -20.0;
            }
        }
        victim
    };
    let victim_id = engine.world.get::<InstanceId>(victim).unwrap().0;
    // Frame 3, the new session's first, is a keyframe; its update prunes the victim, and the next frames'
    // observations of the victim's plane then start a new instance, because the victim's votes are gone.
    engine.attach_frames((3..6).map(|i| frame(i, -0.1 + 0.05 * i as f32)));
    engine.run_feed(|_| {}).unwrap();
    let world = &mut engine.world;
    assert!(world.get_entity(victim).is_err(), "the emptied instance is despawned");
    assert!(!world.resource::<InstanceIndex>().entities.contains_key(&victim_id));
    let mut blocks = world.query::<&VoxelBlock>();
    assert!(blocks.iter(world).all(|b| b.voxels.iter().all(|v| !v.candidate_ids.contains(&victim_id))));
    let mut gaussians = world.query::<&OfInstance>();
    assert!(gaussians.iter(world).all(|of| of.0 != victim));
}

#[test]
fn without_perception_the_map_is_uninstanced() {
    let mut engine = Engine::new(Config::default());
    engine.attach_frames((0..3).map(|i| frame(i, 0.05 * i as f32)));
    engine.run_feed(|_| {}).unwrap();
    let world = &mut engine.world;
    assert_eq!(world.query::<&InstanceId>().iter(world).count(), 0);
    assert!(world.query::<&Gaussian>().iter(world).count() > 100);
    assert_eq!(world.query::<&OfInstance>().iter(world).count(), 0);
}

/// A small object (a 0.3 m square 0.1 m in front of) on a large one (a plane at 2 m). In the first three
/// frames the detector reports both as one object; from then on it separates them. The small object's
/// voxels then already vote for the large object's instance.
fn small_on_large(index: usize) -> Frame {
    let x0 = 0.02 * index as f32;
    common::ray_frame(index, intrinsics(), x0, true, |rx, ry| {
        let small = (x0 + rx * 1.9).abs() < 0.15 && (ry * 1.9).abs() < 0.15;
        if small { (1.9, 2, [230, 200, 30]) } else { (2.0, 1, [90, 60, 40]) }
    })
}

/// One merged detection in frames 0–2, two separate ones after. Features are one-hot per object.
fn merging_then_separating_perception(mut current: ResMut<CurrentFrame>) {
    let Some(f) = current.frame.as_ref() else { return };
    let ids = f.gt_instances.clone().unwrap();
    let groups: Vec<Vec<u16>> = if f.index < 3 { vec![vec![1, 2]] } else { vec![vec![1], vec![2]] };
    current.observations = groups
        .into_iter()
        .map(|group| {
            let mask = Image::from_pixels(W, H, ids.pixels.iter().map(|v| group.contains(v)).collect()).unwrap();
            let area = mask.pixels.iter().filter(|m| **m).count() as u32;
            let mut feature = vec![0.0; 4];
            feature[group[group.len() - 1] as usize] = 1.0;
            Observation { bbox: [0, 0, W, H], mask, area, feature, score: 1.0, label: None }
        })
        .collect();
}

/// Detections fused into the instance of the large object (the first instance).
fn large_instance_detections(lambda: [f32; 3]) -> u32 {
    let mut config = Config::default();
    (config.association.lambda_geo, config.association.lambda_iou, config.association.lambda_sem) =
        (lambda[0], lambda[1], lambda[2]);
    let mut engine = Engine::new(config);
    engine.replace_system("perceive", merging_then_separating_perception).unwrap();
    engine.attach_frames((0..6).map(small_on_large));
    engine.run_feed(|_| {}).unwrap();
    let world = &mut engine.world;
    world.query::<(&InstanceId, &DetectionCount)>().iter(world).find(|(id, _)| id.0 == 1).map(|(_, d)| d.0).unwrap()
}

#[test]
fn geometry_alone_merges_a_small_object_into_its_support_and_the_rendered_mask_separates_it() {
    // Six detections of the large object (three merged, three alone) and three of the small one.
    // S_geo of the small object against the large instance is ~1, since its voxels were voted for it.
    assert_eq!(large_instance_detections([1.0, 0.0, 0.0]), 9, "geometry alone merges the small object in");
    // The large instance's rendered silhouette covers the image; its IoU with the small mask is ~0.05.
    assert_eq!(large_instance_detections([0.0, 1.0, 0.0]), 6, "the rendered-mask IoU keeps it apart");
}

/// Two instances merged: votes move only through the blocks the merged one voted in, and the kept
/// instance's voxel count gains only the voxels the merged one held alone (a voxel both voted for is one
/// voxel, not two).
#[test]
fn a_merge_moves_votes_through_the_index_and_counts_shared_voxels_once() {
    use dgsg_components::instance::{FusedFeature, InstanceIndex, Observations, VoxelCount};
    use dgsg_components::scene::SplatScene;
    use dgsg_components::voxel::{Voxel, VoxelBlock, VoxelIndex};
    use dgsg_systems::associate::{PendingMerges, merge_instances};

    let mut world = World::new();
    let voxel = |ids: [u32; 3], hits: [u32; 3]| Voxel {
        candidate_ids: ids,
        candidate_hits: hits,
        total_hits: hits.iter().sum(),
        ..Default::default()
    };
    let mut shared = VoxelBlock::default();
    shared.voxels[0] = voxel([1, 2, 0], [2, 1, 0]); // both
    shared.voxels[1] = voxel([1, 0, 0], [1, 0, 0]); // 1 alone
    shared.voxels[2] = voxel([0, 2, 0], [0, 4, 0]); // 2 alone
    let mut only_two = VoxelBlock::default();
    only_two.voxels[7] = voxel([2, 0, 0], [1, 0, 0]); // 2 alone
    let mut elsewhere = VoxelBlock::default();
    elsewhere.voxels[0] = voxel([2, 0, 0], [5, 0, 0]); // 2, in a block the index does not list for it
    let blocks = [world.spawn(shared).id(), world.spawn(only_two).id(), world.spawn(elsewhere).id()];
    let mut index = VoxelIndex::default();
    let coords = [glam::IVec3::new(0, 0, 0), glam::IVec3::new(1, 0, 0), glam::IVec3::new(0, 1, 0)];
    for (coord, block) in coords.iter().zip(blocks) {
        index.blocks.insert(*coord, block);
    }
    index.note_vote(1, coords[0]);
    index.note_vote(2, coords[0]);
    index.note_vote(2, coords[1]);
    let instance = |world: &mut World, id: u32, voxels: u32| {
        world
            .spawn((
                InstanceId(id),
                FusedFeature { feature: vec![1.0, 0.0], weight: 1.0 },
                VoxelCount(voxels),
                DetectionCount(1),
                Observations(Vec::new()),
            ))
            .id()
    };
    let (one, two) = (instance(&mut world, 1, 2), instance(&mut world, 2, 3));
    let mut instances = InstanceIndex::default();
    instances.entities.extend([(1, one), (2, two)]);
    world.insert_resource(instances);
    world.insert_resource(index);
    world.insert_resource(PendingMerges(vec![(1, 2)]));
    world.init_resource::<SplatScene>();
    world.run_system_cached(merge_instances).unwrap();
    world.flush();

    assert!(world.get_entity(two).is_err(), "the younger instance is gone");
    assert_eq!(world.get::<VoxelCount>(one).unwrap().0, 4, "2 of its own + the 2 only instance 2 held");
    let voxels = |world: &World, b: usize| world.get::<VoxelBlock>(blocks[b]).unwrap().voxels.clone();
    let shared = voxels(&world, 0);
    assert_eq!((shared[0].candidate_ids, shared[0].candidate_hits), ([1, 0, 0], [3, 0, 0]));
    assert_eq!((shared[2].candidate_ids, shared[2].candidate_hits), ([0, 1, 0], [0, 4, 0]));
    assert_eq!(voxels(&world, 1)[7].candidate_ids, [1, 0, 0]);
    assert_eq!(voxels(&world, 2)[0].candidate_ids, [2, 0, 0], "only the indexed blocks are visited");
    let index = world.resource::<VoxelIndex>();
    let mut of_one = index.blocks_of(1);
    of_one.sort_by_key(|b| blocks.iter().position(|x| x == b));
    assert_eq!(of_one, vec![blocks[0], blocks[1]]);
    assert!(index.blocks_of(2).is_empty());
}
