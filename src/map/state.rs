//! The world as a map generation's files, and back: [`snapshot`] reads every entity and resource that a
//! later session depends on into named file contents; [`restore`] spawns them into a fresh engine's world.
//!
//! What is kept is what makes a loaded map continue exactly as the map in memory would: the Gaussians in
//! the scene's row order with their instance, the session that spawned them and the voxel that seeded them;
//! every instance with its fused feature, votes, detections, observations (masks included) and change
//! evidence; the voxel grid with its voxel→Gaussian table and each instance's blocks; the keyframe policy's
//! memory; the view archive; the graph's nodes and cached descriptions; the change log and what removals
//! remember; the feed's counters. What a frame or a session makes and drops (the current frame, per-frame
//! voxels, a revisit's held-out views, the optimizer's moments and the keyframes, which the next session
//! starts afresh: `optimize::start_session_optimization`) is not kept; the keyframes only when `[map]
//! keyframes` asks for them, for other tools. Blocks, instances and keyframes are saved in their query order
//! and spawned back in it, the Gaussians in the scene's row order with each instance's row list, so that the
//! loaded world walks them in the same order.

use anyhow::{Context, bail};
use bevy_ecs::entity::Entity;
use bevy_ecs::query::With;
use bevy_ecs::world::World;
use dgsg_components::change::{ChangeEvidence, ChangeLog, ConsistencyCheck, ConsistencyScores};
use dgsg_components::frame::FeedStatus;
use dgsg_components::gaussian::{Gaussian, OfInstance, SeededBy, SpawnedIn};
use dgsg_components::graph::{BestView, GraphNode, GraphParent, NodeOf, ParentRelation, Relation, Role};
use dgsg_components::instance::{
    Born, DetectionCount, FusedFeature, InstanceId, InstanceIndex, MaskCrop, Observations, ViewObservation, VoxelCount,
};
use dgsg_components::keyframe::{ArchivedView, Keyframe, KeyframeImages, KeyframeState, ViewArchive, ViewKey};
use dgsg_components::scene::{GaussianRow, SplatScene};
use dgsg_components::splat::{GaussianMoments, GaussianParams};
use dgsg_components::voxel::{BLOCK_VOXELS, BlockCoord, CANDIDATE_SLOTS, Voxel, VoxelBlock, VoxelIndex};
use dgsg_components::{Config, Intrinsics};
use dgsg_systems::change::identity::{RemovedInstance, RemovedInstances, SettledAdditions};
use dgsg_systems::graph::{GraphState, SavedDescription};
use glam::{Affine3A, IVec3, Vec3};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use super::bin::{ByteReader, ByteWriter, decode_part, decode_versioned_part, encode_part, unzigzag, zigzag};
use super::images::{self, DepthEncoding};
use super::{MapHistory, ply};
use crate::graph::GraphDocument;

pub const GAUSSIAN_STATE_FILE: &str = "gaussian_state.bin";
pub const VOXELS_FILE: &str = "voxels.bin";
pub const INSTANCES_FILE: &str = crate::grounding::INSTANCES_FILE;
pub const OBSERVATIONS_FILE: &str = "observations.bin";
pub const KEYFRAMES_FILE: &str = "keyframes.json";
pub const KEYFRAMES_DIR: &str = "keyframes";
pub const VIEWS_FILE: &str = "views.json";
pub const VIEWS_DIR: &str = "views";
pub const GRAPH_FILE: &str = crate::graph::GRAPH_FILE;
pub const CHANGES_FILE: &str = "changes.json";
pub const REMOVED_FILE: &str = "removed.bin";
pub const STATE_FILE: &str = "state.json";
pub const CONFIG_FILE: &str = "config.toml";

const GAUSSIAN_STATE_MAGIC: &[u8; 8] = b"DGSGGSTA";
const VOXELS_MAGIC: &[u8; 8] = b"DGSGVOXL";
const OBSERVATIONS_MAGIC: &[u8; 8] = b"DGSGOBSV";
const REMOVED_MAGIC: &[u8; 8] = b"DGSGRMVD";
/// Version of every binary part; each reads versions up to its own. Version 2 changed gaussian_state.bin
/// (columns, steps) and voxels.bin (a seeding voxel's link by reference); the other parts are the same.
pub const PART_VERSION: u32 = 2;

/// A generation's files: relative path → bytes, in a fixed order.
pub type Files = BTreeMap<String, Vec<u8>>;

fn pose_array(pose: &Affine3A) -> [f32; 12] {
    pose.to_cols_array()
}

fn pose_from(a: [f32; 12]) -> Affine3A {
    Affine3A::from_cols_array(&a)
}

/// A map document as one line of JSON: machines read these, `jq .` shows them to a person, and the
/// indentation of pretty JSON was a sixth of their bytes (0.28 MB of a living room's map).
fn json<T: Serialize>(value: &T) -> Vec<u8> {
    let mut bytes = serde_json::to_vec(value).expect("serializing map state");
    bytes.push(b'\n');
    bytes
}

// ---------------------------------------------------------------------------------------------------------
// Documents

/// `instances.json` of a map: every instance (not only graph nodes), under the header of a run folder's
/// file (the same reader takes both).
pub type MapInstancesDocument = crate::grounding::InstancesDocument<MapInstanceRecord>;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapInstanceRecord {
    pub id: u32,
    pub detections: u32,
    pub feature: Vec<f32>,
    /// The fused feature's accumulated weight W.
    pub weight: f32,
    /// Voxels voting for it.
    pub voxels: u32,
    pub born: Option<BornRecord>,
    /// Its graph node, when it has one: category, caption, role, box and best view.
    pub node: Option<NodeState>,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BornRecord {
    pub session: u32,
    pub frame: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NodeState {
    pub category: String,
    pub caption: String,
    pub role: Role,
    pub center: [f32; 3],
    pub box_min: [f32; 3],
    pub box_max: [f32; 3],
    pub parent: Option<u32>,
    pub relation: Option<Relation>,
    pub best_view: Option<BestViewState>,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BestViewState {
    pub session: u32,
    pub frame: usize,
    /// Camera-to-world, glam's column order (x axis, y axis, z axis, translation).
    pub world_from_camera: [f32; 12],
    pub quality: f32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeyframeRecord {
    pub frame: usize,
    pub world_from_camera: [f32; 12],
    pub intrinsics: Intrinsics,
    pub color: String,
    pub depth: String,
    pub depth_encoding: DepthEncoding,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeyframesDocument {
    pub format: String,
    pub keyframes: Vec<KeyframeRecord>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewRecord {
    pub session: u32,
    pub frame: usize,
    pub world_from_camera: [f32; 12],
    pub intrinsics: Intrinsics,
    pub depth_stride: u32,
    /// The colour JPEG (absent when the archive could not encode it).
    pub color: Option<String>,
    pub depth: String,
    pub depth_encoding: DepthEncoding,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewsDocument {
    pub format: String,
    pub views: Vec<ViewRecord>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChangesState {
    pub format: String,
    pub changes: Vec<dgsg_components::change::ChangeRecord>,
    pub checks: Vec<(u32, ConsistencyCheck)>,
    pub occluded: Vec<(u32, usize, u32)>,
}

/// `state.json`: the counters and small memories of the stages.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StateDocument {
    pub format: String,
    /// Frames ingested and skipped so far, and feeds (sessions) attached: a loaded map's next session
    /// continues the numbering.
    pub frames: usize,
    pub skipped: usize,
    pub feeds: u32,
    pub next_instance_id: u32,
    pub keyframe_last: Option<(usize, [f32; 12])>,
    pub keyframe_updates: u32,
    /// `None` for NaN (no update ran), which JSON cannot hold.
    pub keyframe_last_loss: Option<f32>,
    pub graph_builds: u32,
    pub descriptions: Vec<SavedDescription>,
    pub settled_added: Vec<u32>,
    pub settled_moved: Vec<u32>,
    pub voxel_size: f32,
}

// ---------------------------------------------------------------------------------------------------------
// Snapshot

/// Every file of a generation, from the world as it is.
pub fn snapshot(world: &mut World, history: &MapHistory) -> anyhow::Result<Files> {
    crate::systems::scene::resync_splat_scene(world);
    let mut files = Files::new();
    let id_of_instance: HashMap<Entity, u32> =
        world.query::<(Entity, &InstanceId)>().iter(world).map(|(e, id)| (e, id.0)).collect();

    // Blocks in query order (spawned back in it, a loaded world iterates them as this one does).
    let mut block_query = world.query::<(Entity, &BlockCoord, &VoxelBlock)>();
    let mut gaussian_query = world.query_filtered::<(Entity, Option<&SpawnedIn>, Option<&SeededBy>), With<Gaussian>>();
    let block_ordinal: HashMap<Entity, usize> =
        block_query.iter(world).enumerate().map(|(i, (e, ..))| (e, i)).collect();

    // Gaussians in the scene's row order.
    let scene = world.resource::<SplatScene>();
    let n = scene.len();
    let rows: Vec<GaussianRow> = (0..n as u32).map(|r| scene.gaussian(r)).collect();
    let instance_ids: Vec<u32> = scene
        .instances_of_rows()
        .iter()
        .map(|i| i.and_then(|e| id_of_instance.get(&e).copied()).unwrap_or(0))
        .collect();
    files.insert(ply::PLY_NAME.into(), ply::write(&rows, &instance_ids));

    // Each row's session and seeding voxel, from one pass over the Gaussians.
    let mut links: Vec<(u32, Option<(usize, u16)>)> = vec![(0, None); n];
    for (entity, spawned, seed) in gaussian_query.iter(world) {
        if let Some(row) = scene.row(entity) {
            let seed = seed.and_then(|s| Some((*block_ordinal.get(&s.block)?, s.voxel)));
            links[row as usize] = (spawned.map_or(0, |s| s.0), seed);
        }
    }
    // How many rows each voxel seeded: a voxel whose link is the one row it seeded needs no row of its own
    // in voxels.bin (the link is the seed link read backwards).
    let mut rows_seeded: HashMap<(usize, u16), u32> = HashMap::new();
    for seed in links.iter().filter_map(|(_, seed)| *seed) {
        *rows_seeded.entry(seed).or_default() += 1;
    }
    // Columns, so that deflate sees like next to like: every row's session, then every row's seed block
    // as the step from the previous seeded row's (rows spawn in batches from neighbouring blocks), then the
    // seeded rows' voxels. Part version 2; version 1 interleaved them per row with absolute ordinals.
    let mut w = ByteWriter::default();
    w.var(n as u64);
    for (spawned, _) in &links {
        w.var(u64::from(*spawned));
    }
    let mut previous_block = 0i64;
    for (_, seed) in &links {
        match seed {
            // 0: no seed; else the zig-zag step plus one.
            Some((block, _)) => {
                let step = *block as i64 - previous_block;
                w.var(zigzag(step) + 1);
                previous_block = *block as i64;
            }
            None => w.var(0),
        }
    }
    for (_, seed) in &links {
        if let Some((_, voxel)) = seed {
            w.u16(*voxel);
        }
    }
    // The optimizer-state flag: 0, no moments. A session starts its optimizer afresh
    // (`optimize::start_session_optimization`), so moments saved at a session's end would never be used;
    // maps written before that (flag 1) are still read.
    w.u8(0);
    // Each instance's rows in the order the scene lists them (its history of joins and swap-removes):
    // walks over an instance's Gaussians (its mean colour, its extent) then sum in the same order. Rows as
    // zig-zag steps from the previous one: an instance's rows mostly come in runs.
    let mut listed: Vec<(u32, Vec<u32>)> =
        scene.instances().filter_map(|(e, rows)| Some((*id_of_instance.get(&e)?, rows.to_vec()))).collect();
    listed.sort_by_key(|(id, _)| *id);
    w.var(listed.len() as u64);
    for (id, rows) in listed {
        w.var(u64::from(id));
        w.var(rows.len() as u64);
        let mut previous = 0i64;
        for r in rows {
            w.var_i(i64::from(r) - previous);
            previous = i64::from(r);
        }
    }
    files.insert(GAUSSIAN_STATE_FILE.into(), encode_part(GAUSSIAN_STATE_MAGIC, PART_VERSION, &w.bytes));

    // Voxel grid.
    let voxel_size = world.resource::<Config>().voxel.size;
    let mut w = ByteWriter::default();
    w.f32(voxel_size);
    w.var(block_ordinal.len() as u64);
    for (ordinal, (_, coord, block)) in block_query.iter(world).enumerate() {
        for c in coord.0.to_array() {
            w.var_i(i64::from(c));
        }
        let mut occupied = [0u64; BLOCK_VOXELS / 64];
        for (i, v) in block.voxels.iter().enumerate() {
            if *v != Voxel::default() {
                occupied[i / 64] |= 1 << (i % 64);
            }
        }
        for word in occupied {
            w.u64(word);
        }
        for (i, v) in block.voxels.iter().enumerate().filter(|(_, v)| **v != Voxel::default()) {
            for slot in 0..CANDIDATE_SLOTS {
                w.var(u64::from(v.candidate_ids[slot]));
                w.var(u64::from(v.candidate_hits[slot]));
            }
            w.var(u64::from(v.total_hits));
            w.var(u64::from(v.seen));
            // 0: never seeded; 1: seeded a Gaussian the optimizer pruned (the voxel keeps the dead link so
            // that it is not seeded again); 2: the one row this voxel seeded (gaussian_state.bin names it);
            // r + 3: row r otherwise. Part version 1 wrote r + 2 for every live link.
            w.var(match v.gaussian.map(|g| scene.row(g)) {
                None => 0,
                Some(None) => 1,
                Some(Some(r))
                    if links[r as usize].1 == Some((ordinal, i as u16))
                        && rows_seeded.get(&(ordinal, i as u16)) == Some(&1) =>
                {
                    2
                }
                Some(Some(r)) => u64::from(r) + 3,
            });
        }
    }
    let voxel_index = world.resource::<VoxelIndex>();
    let by_instance = voxel_index.blocks_by_instance();
    w.var(by_instance.len() as u64);
    for (id, list) in by_instance {
        w.var(u64::from(id));
        let ordinals: Vec<usize> =
            list.iter().filter_map(|c| voxel_index.blocks.get(c).and_then(|e| block_ordinal.get(e)).copied()).collect();
        w.var(ordinals.len() as u64);
        for o in ordinals {
            w.var(o as u64);
        }
    }
    files.insert(VOXELS_FILE.into(), encode_part(VOXELS_MAGIC, PART_VERSION, &w.bytes));

    // Instances, their nodes, observations and evidence.
    let graph = GraphDocument::from_world(world);
    let parents: HashMap<u32, (Option<u32>, Option<Relation>)> =
        graph.nodes.iter().map(|n| (n.id, (n.parent, n.relation))).collect();
    let mut nodes = world.query::<(&GraphNode, &NodeOf)>();
    let node_of: HashMap<Entity, GraphNode> = nodes.iter(world).map(|(node, of)| (of.0, node.clone())).collect();
    let mut instances = world.query::<(
        Entity,
        &InstanceId,
        &FusedFeature,
        Option<&VoxelCount>,
        Option<&DetectionCount>,
        Option<&Born>,
        Option<&Observations>,
        Option<&ChangeEvidence>,
    )>();
    // observations.bin lists the instances in query order (the order they are spawned back in), the
    // document by id.
    let rows_of_instances: Vec<_> = instances.iter(world).collect();
    let mut instance_records = Vec::new();
    let mut w = ByteWriter::default();
    w.var(rows_of_instances.len() as u64);
    for (entity, id, fused, voxels, detections, born, observations, evidence) in rows_of_instances {
        instance_records.push(MapInstanceRecord {
            id: id.0,
            detections: detections.map_or(0, |d| d.0),
            feature: fused.feature.clone(),
            weight: fused.weight,
            voxels: voxels.map_or(0, |v| v.0),
            born: born.map(|b| BornRecord { session: b.session, frame: b.frame }),
            node: node_of.get(&entity).map(|node| {
                let (parent, relation) = parents.get(&id.0).copied().unwrap_or((None, None));
                NodeState {
                    category: node.category.clone(),
                    caption: node.caption.clone(),
                    role: node.role,
                    center: node.center.to_array(),
                    box_min: node.aabb_min.to_array(),
                    box_max: node.aabb_max.to_array(),
                    parent,
                    relation,
                    best_view: node.best_view.map(|b| BestViewState {
                        session: b.view.session,
                        frame: b.view.frame,
                        world_from_camera: pose_array(&b.world_from_camera),
                        quality: b.quality,
                    }),
                }
            }),
        });
        w.var(u64::from(id.0));
        write_observations(&mut w, observations.map_or(&[][..], |o| &o.0));
        match evidence {
            Some(e) => {
                w.u8(1);
                w.var(e.checks.len() as u64);
                for c in &e.checks {
                    write_check(&mut w, c);
                }
            }
            None => w.u8(0),
        }
    }
    files.insert(OBSERVATIONS_FILE.into(), encode_part(OBSERVATIONS_MAGIC, PART_VERSION, &w.bytes));
    instance_records.sort_by_key(|r| r.id);
    files.insert(INSTANCES_FILE.into(), json(&MapInstancesDocument::new(world, instance_records)));
    files.insert(GRAPH_FILE.into(), json(&graph));

    // Keyframes (only on request, for other tools), in query order.
    let keep_keyframes = world.resource::<Config>().map.keyframes;
    let mut keyframes = world.query::<(&Keyframe, &KeyframeImages)>();
    let mut records = Vec::new();
    for (i, (kf, images)) in keyframes.iter(world).enumerate().filter(|_| keep_keyframes) {
        let color = format!("{KEYFRAMES_DIR}/kf-{i:05}.png");
        let (depth_bytes, depth_encoding) = images::encode_depth(&images.depth);
        let depth = format!("{KEYFRAMES_DIR}/kf-{i:05}.{}", depth_encoding.extension());
        files.insert(color.clone(), images::encode_color_png(&images.color));
        files.insert(depth.clone(), depth_bytes);
        records.push(KeyframeRecord {
            frame: kf.frame_index,
            world_from_camera: pose_array(&kf.world_from_camera),
            intrinsics: kf.intrinsics,
            color,
            depth,
            depth_encoding,
        });
    }
    files.insert(
        KEYFRAMES_FILE.into(),
        json(&KeyframesDocument { format: "dgsg-keyframes".into(), keyframes: records }),
    );

    // The view archive.
    let mut records = Vec::new();
    for (key, view) in &world.resource::<ViewArchive>().0 {
        let stem = format!("{VIEWS_DIR}/s{}-f{:06}", key.session, key.frame);
        let color = (!view.color_jpeg.is_empty()).then(|| format!("{stem}.jpg"));
        if let Some(color) = &color {
            files.insert(color.clone(), view.color_jpeg.clone());
        }
        let (depth_bytes, depth_encoding) = images::encode_depth(&view.depth);
        let depth = format!("{stem}.{}", depth_encoding.extension());
        files.insert(depth.clone(), depth_bytes);
        records.push(ViewRecord {
            session: key.session,
            frame: key.frame,
            world_from_camera: pose_array(&view.world_from_camera),
            intrinsics: view.intrinsics,
            depth_stride: view.depth_stride,
            color,
            depth,
            depth_encoding,
        });
    }
    files.insert(VIEWS_FILE.into(), json(&ViewsDocument { format: "dgsg-views".into(), views: records }));

    // The change log and what removals remember.
    let log = world.get_resource::<ChangeLog>();
    files.insert(
        CHANGES_FILE.into(),
        json(&ChangesState {
            format: "dgsg-changes".into(),
            changes: log.map(|l| l.records.clone()).unwrap_or_default(),
            checks: log.map(|l| l.checks.clone()).unwrap_or_default(),
            occluded: log.map(|l| l.occluded.clone()).unwrap_or_default(),
        }),
    );
    let mut w = ByteWriter::default();
    let removed = world.get_resource::<RemovedInstances>().map(|r| r.0.as_slice()).unwrap_or(&[]);
    w.var(removed.len() as u64);
    for r in removed {
        write_removed(&mut w, r);
    }
    files.insert(REMOVED_FILE.into(), encode_part(REMOVED_MAGIC, PART_VERSION, &w.bytes));

    // Counters and small memories.
    let status = world.resource::<FeedStatus>();
    let keyframe = world.get_resource::<KeyframeState>().cloned().unwrap_or_default();
    let graph_state = world.get_resource::<GraphState>();
    let settled = world.get_resource::<SettledAdditions>();
    let state = StateDocument {
        format: "dgsg-map-state".into(),
        frames: status.frames,
        skipped: status.skipped,
        feeds: status.feeds,
        next_instance_id: world.get_resource::<InstanceIndex>().map_or(1, |i| i.next_id),
        keyframe_last: keyframe.last.map(|(i, p)| (i, pose_array(&p))),
        keyframe_updates: keyframe.updates,
        keyframe_last_loss: keyframe.last_loss.is_finite().then_some(keyframe.last_loss),
        graph_builds: graph_state.map_or(0, |g| g.builds),
        descriptions: graph_state.map(|g| g.saved_descriptions()).unwrap_or_default(),
        settled_added: settled.map(|s| s.added.iter().copied().collect()).unwrap_or_default(),
        settled_moved: settled.map(|s| s.moved.iter().copied().collect()).unwrap_or_default(),
        voxel_size,
    };
    files.insert(STATE_FILE.into(), json(&state));
    files.insert(CONFIG_FILE.into(), world.resource::<Config>().to_toml().into_bytes());
    files.insert(super::HISTORY_FILE.into(), json(history));
    Ok(files)
}

fn write_observations(w: &mut ByteWriter, observations: &[ViewObservation]) {
    w.var(observations.len() as u64);
    for o in observations {
        w.var(u64::from(o.view.session));
        w.var(o.view.frame as u64);
        w.f32s(&pose_array(&o.world_from_camera));
        w.var(u64::from(o.mask_pixels));
        w.var(u64::from(o.image_pixels));
        match &o.label {
            Some(label) => {
                w.u8(1);
                w.str(label);
            }
            None => w.u8(0),
        }
        for b in o.mask.bbox {
            w.var(u64::from(b));
        }
        w.var(o.mask.bits.len() as u64);
        for word in &o.mask.bits {
            w.u64(*word);
        }
    }
}

fn write_check(w: &mut ByteWriter, c: &ConsistencyCheck) {
    w.var(u64::from(c.session));
    w.var(c.frame as u64);
    w.f32(c.scores.geo);
    w.f32(c.scores.app);
    match c.scores.sem {
        Some(s) => {
            w.u8(1);
            w.f32(s);
        }
        None => w.u8(0),
    }
    w.f32(c.scores.total);
    w.var(u64::from(c.scores.pixels));
    w.u8(u8::from(c.inconsistent));
}

fn write_removed(w: &mut ByteWriter, r: &RemovedInstance) {
    w.var(u64::from(r.id));
    w.var(u64::from(r.session));
    w.var(r.frame as u64);
    match &r.category {
        Some(c) => {
            w.u8(1);
            w.str(c);
        }
        None => w.u8(0),
    }
    w.shuffled_f32s(&r.feature);
    w.f32s(&r.size.to_array());
    w.f32s(&r.center.to_array());
    w.f32s(&r.color.to_array());
    write_observations(w, &r.observations);
    w.var(u64::from(r.detections));
    w.u8(u8::from(r.adopted));
    let g = &r.gaussians;
    w.shuffled_f32s(&g.means.concat());
    w.shuffled_f32s(&g.log_scales.concat());
    w.shuffled_f32s(&g.rotations.concat());
    w.shuffled_f32s(&g.sh0.concat());
    w.shuffled_f32s(&g.opacity_logits);
}

// ---------------------------------------------------------------------------------------------------------
// Restore

/// Whether `name` (from a generation's own documents) names a file inside the generation: relative, no
/// `..`, never a path out of it.
pub fn inside_generation(name: &str) -> bool {
    Path::new(name).components().all(|c| matches!(c, std::path::Component::Normal(_)))
}

/// A generation's files, read once (and checked against its contents list by `super::load`), handed to
/// the decoders by name.
pub struct GenerationReader<'a> {
    pub dir: &'a Path,
    pub files: Files,
}

impl GenerationReader<'_> {
    pub fn path(&self, name: &str) -> std::path::PathBuf {
        self.dir.join(name)
    }

    pub fn bytes(&self, name: &str) -> anyhow::Result<&[u8]> {
        if !inside_generation(name) {
            bail!("{}: `{name}` is not a file name inside the generation", self.dir.display());
        }
        match self.files.get(name) {
            Some(bytes) => Ok(bytes),
            None => bail!("{}: missing from the generation", self.path(name).display()),
        }
    }

    pub fn json<T: serde::de::DeserializeOwned>(&self, name: &str) -> anyhow::Result<T> {
        serde_json::from_slice(self.bytes(name)?).with_context(|| format!("parsing {}", self.path(name).display()))
    }

    fn part(&self, name: &str, magic: &[u8; 8]) -> anyhow::Result<Vec<u8>> {
        Ok(decode_part(&self.path(name), self.bytes(name)?, magic, PART_VERSION)?)
    }

    fn versioned_part(&self, name: &str, magic: &[u8; 8]) -> anyhow::Result<(u32, Vec<u8>)> {
        Ok(decode_versioned_part(&self.path(name), self.bytes(name)?, magic, PART_VERSION)?)
    }
}

fn chunks<const N: usize>(flat: Vec<f32>, n: usize, path: &Path, what: &str) -> anyhow::Result<Vec<[f32; N]>> {
    if flat.len() != n * N {
        bail!("{}: `{what}` holds {} values, expected {} ({n} × {N})", path.display(), flat.len(), n * N);
    }
    Ok(flat.chunks_exact(N).map(|c| c.try_into().expect("exact chunks")).collect())
}

fn read_params(r: &mut ByteReader, path: &Path, what: &str) -> anyhow::Result<GaussianParams> {
    let means = r.shuffled_f32s(what)?;
    let n = means.len() / 3;
    Ok(GaussianParams {
        means: chunks(means, n, path, what)?,
        log_scales: chunks(r.shuffled_f32s(what)?, n, path, what)?,
        rotations: chunks(r.shuffled_f32s(what)?, n, path, what)?,
        sh0: chunks(r.shuffled_f32s(what)?, n, path, what)?,
        opacity_logits: chunks::<1>(r.shuffled_f32s(what)?, n, path, what)?.into_iter().map(|[v]| v).collect(),
    })
}

fn read_moments(r: &mut ByteReader, path: &Path, n: usize) -> anyhow::Result<GaussianMoments> {
    let mut m = GaussianMoments::new(0);
    for which in 0..2 {
        let p = read_params(r, path, "Adam moments")?;
        if p.means.len() != n {
            bail!("{}: Adam moments of {} Gaussians, the map has {n}", path.display(), p.means.len());
        }
        let grads = if which == 0 { &mut m.first } else { &mut m.second };
        grads.v_means = p.means;
        grads.v_log_scales = p.log_scales;
        grads.v_rotations = p.rotations;
        grads.v_sh0 = p.sh0;
        grads.v_opacity_logits = p.opacity_logits;
    }
    let count = r.count("Adam steps", 1)?;
    if count != n {
        bail!("{}: Adam steps of {count} Gaussians, the map has {n}", path.display());
    }
    m.steps = (0..count).map(|_| r.var_u32("Adam step")).collect::<Result<_, _>>()?;
    Ok(m)
}

fn read_observations(r: &mut ByteReader) -> anyhow::Result<Vec<ViewObservation>> {
    let n = r.count("observations", 60)?;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let session = r.var_u32("observation session")?;
        let frame = r.var("observation frame")? as usize;
        let pose = pose_from(r.f32s::<12>("observation pose")?);
        let mask_pixels = r.var_u32("mask pixels")?;
        let image_pixels = r.var_u32("image pixels")?;
        let label = match r.u8("label flag")? {
            0 => None,
            1 => Some(r.str("label")?),
            f => return Err(r.error("label flag", format!("{f}, expected 0 or 1")).into()),
        };
        let bbox = [r.var_u32("mask box")?, r.var_u32("mask box")?, r.var_u32("mask box")?, r.var_u32("mask box")?];
        if bbox[0] > bbox[2] || bbox[1] > bbox[3] {
            return Err(r.error("mask box", format!("{bbox:?} is not min then max")).into());
        }
        let words = r.count("mask words", 8)?;
        let area = u64::from(bbox[2] - bbox[0]) * u64::from(bbox[3] - bbox[1]);
        if words as u64 != area.div_ceil(64) {
            return Err(r.error("mask words", format!("{words} words for a box of {area} pixels")).into());
        }
        let bits = (0..words).map(|_| r.u64("mask bits")).collect::<Result<Vec<_>, _>>()?;
        out.push(ViewObservation {
            view: ViewKey { session, frame },
            world_from_camera: pose,
            mask_pixels,
            image_pixels,
            label,
            mask: MaskCrop { bbox, bits },
        });
    }
    Ok(out)
}

fn read_check(r: &mut ByteReader) -> anyhow::Result<ConsistencyCheck> {
    let session = r.var_u32("check session")?;
    let frame = r.var("check frame")? as usize;
    let geo = r.f32("S_geo")?;
    let app = r.f32("S_app")?;
    let sem = match r.u8("S_sem flag")? {
        0 => None,
        _ => Some(r.f32("S_sem")?),
    };
    let total = r.f32("S_change")?;
    let pixels = r.var_u32("check pixels")?;
    let inconsistent = r.u8("verdict")? != 0;
    Ok(ConsistencyCheck { session, frame, scores: ConsistencyScores { geo, app, sem, total, pixels }, inconsistent })
}

fn read_removed(r: &mut ByteReader, path: &Path) -> anyhow::Result<RemovedInstance> {
    let id = r.var_u32("removed id")?;
    let session = r.var_u32("removed session")?;
    let frame = r.var("removed frame")? as usize;
    let category = match r.u8("category flag")? {
        0 => None,
        _ => Some(r.str("category")?),
    };
    let feature = r.shuffled_f32s("feature")?;
    let size = Vec3::from(r.f32s::<3>("size")?);
    let center = Vec3::from(r.f32s::<3>("center")?);
    let color = Vec3::from(r.f32s::<3>("colour")?);
    let observations = read_observations(r)?;
    let detections = r.var_u32("detections")?;
    let adopted = r.u8("adopted")? != 0;
    let gaussians = read_params(r, path, "removed Gaussians")?;
    Ok(RemovedInstance {
        id,
        session,
        frame,
        category,
        feature,
        size,
        center,
        color,
        observations,
        detections,
        adopted,
        gaussians,
    })
}

/// What [`restore`] put into the world.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    pub gaussians: usize,
    pub instances: usize,
    pub nodes: usize,
    pub voxel_blocks: usize,
    pub keyframes: usize,
    pub views: usize,
    pub changes: usize,
}

/// Spawns a generation into `world` (a fresh engine's: no map entities yet). The world's configuration
/// must be the one the map was made with in what shapes the data (the voxel size).
pub fn restore(world: &mut World, g: &GenerationReader) -> anyhow::Result<(Counts, MapHistory)> {
    let state: StateDocument = g.json(STATE_FILE)?;
    let config_voxel = world.resource::<Config>().voxel.size;
    if state.voxel_size != config_voxel {
        bail!(
            "{}: the map's voxel size is {} m, the configuration's `voxel.size` is {config_voxel} m; use the map's \
             configuration ({})",
            g.path(STATE_FILE).display(),
            state.voxel_size,
            g.path(CONFIG_FILE).display()
        );
    }
    let history: MapHistory = g.json(super::HISTORY_FILE)?;

    // Instances first: Gaussians and nodes refer to them.
    let doc = MapInstancesDocument::parse(&g.path(INSTANCES_FILE), g.bytes(INSTANCES_FILE)?)?;
    let obs_path = g.path(OBSERVATIONS_FILE);
    let obs_body = g.part(OBSERVATIONS_FILE, OBSERVATIONS_MAGIC)?;
    let mut r = ByteReader::new(&obs_path, &obs_body);
    let count = r.count("instances", 3)?;
    if count != doc.instances.len() {
        bail!("{}: {count} instances, {} has {}", obs_path.display(), INSTANCES_FILE, doc.instances.len());
    }
    let mut entity_of_id: HashMap<u32, Entity> = HashMap::new();
    let mut index = InstanceIndex { next_id: state.next_instance_id, ..Default::default() };
    let record_of: HashMap<u32, &MapInstanceRecord> = doc.instances.iter().map(|r| (r.id, r)).collect();
    if record_of.len() != doc.instances.len() {
        bail!("{}: an instance id appears twice", g.path(INSTANCES_FILE).display());
    }
    for _ in 0..count {
        let id = r.var_u32("instance id")?;
        let Some(&record) = record_of.get(&id) else {
            bail!("{}: instance {id}, which {INSTANCES_FILE} does not list", obs_path.display());
        };
        if entity_of_id.contains_key(&id) {
            bail!("{}: instance {id} appears twice", obs_path.display());
        }
        let observations = read_observations(&mut r)?;
        let evidence = match r.u8("evidence flag")? {
            0 => None,
            _ => {
                let n = r.count("checks", 14)?;
                let checks = (0..n).map(|_| read_check(&mut r)).collect::<anyhow::Result<_>>()?;
                Some(ChangeEvidence { checks })
            }
        };
        let mut e = world.spawn((
            InstanceId(id),
            FusedFeature { feature: record.feature.clone(), weight: record.weight },
            VoxelCount(record.voxels),
            DetectionCount(record.detections),
            Observations(observations),
        ));
        if let Some(b) = record.born {
            e.insert(Born { session: b.session, frame: b.frame });
        }
        if let Some(evidence) = evidence {
            e.insert(evidence);
        }
        entity_of_id.insert(id, e.id());
        index.entities.insert(id, e.id());
    }
    r.finish(OBSERVATIONS_FILE)?;
    if let Some(&max) = entity_of_id.keys().max()
        && index.next_id <= max
    {
        bail!(
            "{}: `next_instance_id` {} is not above the largest id {max}",
            g.path(STATE_FILE).display(),
            index.next_id
        );
    }

    // Voxel blocks (their Gaussian links after the Gaussians exist).
    let vox_path = g.path(VOXELS_FILE);
    let (vox_version, vox_body) = g.versioned_part(VOXELS_FILE, VOXELS_MAGIC)?;
    let mut r = ByteReader::new(&vox_path, &vox_body);
    let size = r.f32("voxel size")?;
    if size != state.voxel_size {
        return Err(r.error("voxel size", format!("{size}, state.json says {}", state.voxel_size)).into());
    }
    let n_blocks = r.count("blocks", 67)?;
    let mut voxel_index = VoxelIndex::default();
    let mut block_entities = Vec::with_capacity(n_blocks);
    let mut block_coords: Vec<(Entity, IVec3)> = Vec::with_capacity(n_blocks);
    // Per block, its voxels' links to Gaussian rows (set once the Gaussians exist), and the voxels linked to
    // the one Gaussian they seeded (by block ordinal and voxel, claimed as the seeds are read).
    let mut gaussian_links: Vec<Vec<(usize, u32)>> = Vec::with_capacity(n_blocks);
    let mut seed_linked: HashMap<(usize, u16), Option<u32>> = HashMap::new();
    for _ in 0..n_blocks {
        let coord = IVec3::new(r.var_i32("block x")?, r.var_i32("block y")?, r.var_i32("block z")?);
        let mut occupied = [0u64; BLOCK_VOXELS / 64];
        for word in &mut occupied {
            *word = r.u64("occupancy")?;
        }
        let mut block = VoxelBlock::default();
        let mut links = Vec::new();
        for (i, voxel) in block.voxels.iter_mut().enumerate() {
            if occupied[i / 64] >> (i % 64) & 1 == 0 {
                continue;
            }
            for slot in 0..CANDIDATE_SLOTS {
                voxel.candidate_ids[slot] = r.var_u32("candidate id")?;
                voxel.candidate_hits[slot] = r.var_u32("candidate hits")?;
            }
            voxel.total_hits = r.var_u32("total hits")?;
            voxel.seen = r.var_u32("seen")?;
            match (r.var_u32("gaussian row")?, vox_version) {
                (0, _) => {}
                (1, _) => voxel.gaussian = Some(Entity::PLACEHOLDER),
                (2, 2..) => {
                    seed_linked.insert((block_entities.len(), i as u16), None);
                }
                (link, 1) => links.push((i, link - 2)),
                (link, _) => links.push((i, link - 3)),
            }
        }
        if voxel_index.blocks.contains_key(&coord) {
            return Err(r.error("block", format!("block {coord} appears twice")).into());
        }
        let entity = world.spawn((BlockCoord(coord), block)).id();
        voxel_index.blocks.insert(coord, entity);
        block_entities.push(entity);
        block_coords.push((entity, coord));
        gaussian_links.push(links);
    }
    let n_lists = r.count("instance block lists", 2)?;
    for _ in 0..n_lists {
        let id = r.var_u32("instance id")?;
        let n = r.count("instance blocks", 1)?;
        for _ in 0..n {
            let o = r.var("block ordinal")? as usize;
            let &(_, coord) =
                block_coords.get(o).ok_or_else(|| r.error("block ordinal", format!("{o} of {n_blocks} blocks")))?;
            voxel_index.note_vote(id, coord);
        }
    }
    r.finish(VOXELS_FILE)?;

    // Gaussians, in row order, then the scene mirrored in that order.
    let ply_path = g.path(ply::PLY_NAME);
    let gaussians = ply::read(&ply_path, g.bytes(ply::PLY_NAME)?)?;
    let n = gaussians.rows.len();
    let ids = gaussians.instance_ids.unwrap_or_else(|| vec![0; n]);
    let state_path = g.path(GAUSSIAN_STATE_FILE);
    let (state_version, state_body) = g.versioned_part(GAUSSIAN_STATE_FILE, GAUSSIAN_STATE_MAGIC)?;
    let mut r = ByteReader::new(&state_path, &state_body);
    let count = r.count("Gaussians", 1)?;
    if count != n {
        bail!("{}: {count} Gaussians, {} has {n}", state_path.display(), ply::PLY_NAME);
    }
    let seed_voxel = |r: &mut ByteReader| -> anyhow::Result<u16> {
        let voxel = r.u16("seed voxel")?;
        if usize::from(voxel) >= BLOCK_VOXELS {
            return Err(r.error("seed voxel", format!("{voxel}, a block has {BLOCK_VOXELS}")).into());
        }
        Ok(voxel)
    };
    // Per row: its session and (block ordinal, voxel) seed.
    let mut links: Vec<(u32, Option<(usize, u16)>)> = Vec::with_capacity(n);
    if state_version == 1 {
        for _ in 0..n {
            let spawned = r.var_u32("spawned in")?;
            let seed = match r.var("seed block")? {
                0 => None,
                b => {
                    let voxel = seed_voxel(&mut r)?;
                    if b as usize > n_blocks {
                        return Err(r.error("seed block", format!("block {} of {n_blocks}", b - 1)).into());
                    }
                    Some((b as usize - 1, voxel))
                }
            };
            links.push((spawned, seed));
        }
    } else {
        for _ in 0..n {
            links.push((r.var_u32("spawned in")?, None));
        }
        let mut blocks: Vec<Option<usize>> = Vec::with_capacity(n);
        let mut previous = 0i64;
        for _ in 0..n {
            blocks.push(match r.var("seed block step")? {
                0 => None,
                code => {
                    let step = unzigzag(code - 1);
                    let Some(block) = previous.checked_add(step).filter(|b| (0..n_blocks as i64).contains(b)) else {
                        let why = format!("a step of {step} from block {previous}, of {n_blocks}");
                        return Err(r.error("seed block step", why).into());
                    };
                    previous = block;
                    Some(block as usize)
                }
            });
        }
        for (link, block) in links.iter_mut().zip(blocks) {
            if let Some(b) = block {
                link.1 = Some((b, seed_voxel(&mut r)?));
            }
        }
    }
    // Voxels linked by reference get the one row they seeded.
    for (row, (_, seed)) in links.iter().enumerate() {
        if let Some(claim) = seed.and_then(|s| seed_linked.get_mut(&s)) {
            if let Some(first) = *claim {
                let why = format!("rows {first} and {row} both seeded by a voxel that links its one seed");
                return Err(r.error("seed voxel", why).into());
            }
            *claim = Some(row as u32);
        }
    }
    let links: Vec<(u32, Option<SeededBy>)> = links
        .into_iter()
        .map(|(spawned, seed)| (spawned, seed.map(|(b, voxel)| SeededBy { block: block_entities[b], voxel })))
        .collect();
    let moments = match r.u8("optimizer state flag")? {
        0 => GaussianMoments::new(n),
        1 => read_moments(&mut r, &state_path, n)?,
        f => return Err(r.error("optimizer state flag", format!("{f}, expected 0 or 1")).into()),
    };
    let n_lists = r.count("instance row lists", 2)?;
    let mut lists: Vec<(Entity, Vec<u32>)> = Vec::with_capacity(n_lists);
    for _ in 0..n_lists {
        let id = r.var_u32("instance id")?;
        let &instance =
            entity_of_id.get(&id).ok_or_else(|| r.error("instance id", format!("{id} is not an instance")))?;
        let count = r.count("instance rows", 1)?;
        let mut rows = Vec::with_capacity(count);
        let mut previous = 0i64;
        for _ in 0..count {
            let row = match state_version {
                1 => r.var_u32("instance row")?,
                _ => {
                    let step = r.var_i("instance row step")?;
                    let row = previous
                        .checked_add(step)
                        .and_then(|row| u32::try_from(row).ok())
                        .ok_or_else(|| r.error("instance row step", format!("a step of {step} from row {previous}")))?;
                    previous = i64::from(row);
                    row
                }
            };
            if row as usize >= n || ids[row as usize] != id {
                return Err(r.error("instance row", format!("row {row} is not a Gaussian of instance {id}")).into());
            }
            rows.push(row);
        }
        lists.push((instance, rows));
    }
    r.finish(GAUSSIAN_STATE_FILE)?;
    // Each Gaussian spawned with all its components at once (no archetype move per Gaussian).
    let mut row_entities = Vec::with_capacity(n);
    for ((row, &(spawned, seed)), &id) in gaussians.rows.iter().zip(&links).zip(&ids) {
        let instance = match id {
            0 => None,
            id => Some(*entity_of_id.get(&id).ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: a Gaussian of instance {id}, which {INSTANCES_FILE} does not list",
                    ply_path.display()
                )
            })?),
        };
        let core = (Gaussian::from_row(row), SpawnedIn(spawned));
        let entity = match (seed, instance) {
            (Some(seed), Some(instance)) => world.spawn((core, seed, OfInstance(instance))).id(),
            (Some(seed), None) => world.spawn((core, seed)).id(),
            (None, Some(instance)) => world.spawn((core, OfInstance(instance))).id(),
            (None, None) => world.spawn(core).id(),
        };
        row_entities.push(entity);
    }
    let listed: usize = lists.iter().map(|(_, rows)| rows.len()).sum();
    if listed != ids.iter().filter(|&&id| id != 0).count() {
        bail!(
            "{}: the instances list {listed} rows, {} has {} instanced Gaussians",
            state_path.display(),
            ply::PLY_NAME,
            ids.iter().filter(|&&id| id != 0).count()
        );
    }
    for ((ordinal, voxel), claim) in seed_linked {
        let row = claim.ok_or_else(|| {
            anyhow::anyhow!(
                "{}: voxel {voxel} of block {ordinal} links the Gaussian it seeded, and no row of {} names it",
                vox_path.display(),
                GAUSSIAN_STATE_FILE
            )
        })?;
        gaussian_links[ordinal].push((usize::from(voxel), row));
    }
    for (&block, links) in block_entities.iter().zip(gaussian_links).filter(|(_, links)| !links.is_empty()) {
        let mut block = world.get_mut::<VoxelBlock>(block).expect("spawned above");
        for (voxel, row) in links {
            let &gaussian = row_entities
                .get(row as usize)
                .ok_or_else(|| anyhow::anyhow!("{}: a voxel links Gaussian {row} of {n}", vox_path.display()))?;
            block.voxels[voxel].gaussian = Some(gaussian);
        }
    }
    {
        // Rows in their order, then each instance's rows joined in its saved order.
        let mut scene = SplatScene::default();
        for (entity, row) in row_entities.iter().zip(&gaussians.rows) {
            scene.upsert(*entity, *row, None);
        }
        for (instance, rows) in &lists {
            for &row in rows {
                scene.set_instance(row_entities[row as usize], Some(*instance));
            }
        }
        *scene.params_and_moments_mut().1 = moments;
        world.insert_resource(scene);
    }

    // Graph nodes, then their parents.
    let mut node_of_id: HashMap<u32, Entity> = HashMap::new();
    let mut edges = Vec::new();
    for record in &doc.instances {
        let Some(node) = &record.node else { continue };
        let entity = world
            .spawn((
                GraphNode {
                    center: Vec3::from(node.center),
                    aabb_min: Vec3::from(node.box_min),
                    aabb_max: Vec3::from(node.box_max),
                    category: node.category.clone(),
                    caption: node.caption.clone(),
                    role: node.role,
                    best_view: node.best_view.map(|b| BestView {
                        view: ViewKey { session: b.session, frame: b.frame },
                        world_from_camera: pose_from(b.world_from_camera),
                        quality: b.quality,
                    }),
                },
                NodeOf(entity_of_id[&record.id]),
            ))
            .id();
        node_of_id.insert(record.id, entity);
        if let Some(parent) = node.parent {
            edges.push((entity, parent, node.relation.unwrap_or(Relation::Supported), record.id));
        }
    }
    for (child, parent, relation, id) in edges {
        let &p = node_of_id.get(&parent).ok_or_else(|| {
            anyhow::anyhow!("{}: node {id}'s parent {parent} is not a node", g.path(INSTANCES_FILE).display())
        })?;
        world.entity_mut(child).insert((GraphParent(p), ParentRelation(relation)));
    }

    // Keyframes.
    let keyframes: KeyframesDocument = g.json(KEYFRAMES_FILE)?;
    for k in &keyframes.keyframes {
        let i = k.intrinsics;
        let color = images::decode_color(&g.path(&k.color), g.bytes(&k.color)?, i.width, i.height)?;
        let depth = images::decode_depth(&g.path(&k.depth), g.bytes(&k.depth)?, k.depth_encoding, i.width, i.height)?;
        world.spawn((
            Keyframe { frame_index: k.frame, world_from_camera: pose_from(k.world_from_camera), intrinsics: i },
            KeyframeImages { color, depth },
        ));
    }

    // The view archive.
    let views: ViewsDocument = g.json(VIEWS_FILE)?;
    let mut archive = ViewArchive::default();
    for v in &views.views {
        if v.depth_stride == 0 {
            bail!("{}: view {}/{} has depth stride 0", g.path(VIEWS_FILE).display(), v.session, v.frame);
        }
        let (w, h) = (v.intrinsics.width.div_ceil(v.depth_stride), v.intrinsics.height.div_ceil(v.depth_stride));
        let depth = images::decode_depth(&g.path(&v.depth), g.bytes(&v.depth)?, v.depth_encoding, w, h)?;
        let color_jpeg = match &v.color {
            Some(c) => g.bytes(c)?.to_vec(),
            None => Vec::new(),
        };
        archive.0.insert(
            ViewKey { session: v.session, frame: v.frame },
            ArchivedView {
                world_from_camera: pose_from(v.world_from_camera),
                intrinsics: v.intrinsics,
                depth,
                depth_stride: v.depth_stride,
                color_jpeg,
            },
        );
    }

    let changes: ChangesState = g.json(CHANGES_FILE)?;
    let rm_path = g.path(REMOVED_FILE);
    let rm_body = g.part(REMOVED_FILE, REMOVED_MAGIC)?;
    let mut r = ByteReader::new(&rm_path, &rm_body);
    let n_removed = r.count("removed instances", 10)?;
    let removed = (0..n_removed).map(|_| read_removed(&mut r, &rm_path)).collect::<anyhow::Result<Vec<_>>>()?;
    r.finish(REMOVED_FILE)?;

    let counts = Counts {
        gaussians: n,
        instances: entity_of_id.len(),
        nodes: node_of_id.len(),
        voxel_blocks: n_blocks,
        keyframes: keyframes.keyframes.len(),
        views: archive.0.len(),
        changes: changes.changes.len(),
    };
    world.insert_resource(index);
    world.insert_resource(voxel_index);
    world.insert_resource(archive);
    world.insert_resource(KeyframeState {
        last: state.keyframe_last.map(|(i, p)| (i, pose_from(p))),
        updates: state.keyframe_updates,
        last_loss: state.keyframe_last_loss.unwrap_or(f32::NAN),
    });
    world.insert_resource(GraphState::restored(state.graph_builds, state.descriptions));
    world.insert_resource(ChangeLog { records: changes.changes, checks: changes.checks, occluded: changes.occluded });
    world.insert_resource(RemovedInstances(removed));
    world.insert_resource(SettledAdditions {
        added: state.settled_added.into_iter().collect(),
        moved: state.settled_moved.into_iter().collect(),
    });
    {
        let mut status = world.resource_mut::<FeedStatus>();
        status.frames = state.frames;
        status.skipped = state.skipped;
        status.feeds = state.feeds;
    }
    // The extract sees every restored Gaussian once and updates its row in place (the order stays).
    crate::systems::scene::sync_splat_scene(world);
    Ok((counts, history))
}
