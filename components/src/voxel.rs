//! Sparse probabilistic voxel grid: blocks of 8³ voxels are the entities, each voxel keeps up to three
//! candidate instance ids with hit counts, its total hit count, and the Gaussian it seeded.

use bevy_ecs::component::Component;
use bevy_ecs::entity::Entity;
use bevy_ecs::resource::Resource;
use glam::IVec3;
use std::collections::{BTreeSet, HashMap};

/// Voxels along one edge of a block.
pub const BLOCK_EDGE: i32 = 8;
/// Voxels in a block.
pub const BLOCK_VOXELS: usize = (BLOCK_EDGE * BLOCK_EDGE * BLOCK_EDGE) as usize;
/// Candidate instance slots per voxel (the paper keeps three).
pub const CANDIDATE_SLOTS: usize = 3;

/// Integer coordinate of a block: world position / (voxel size · 8), floored.
#[derive(Component, Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct BlockCoord(pub IVec3);

/// The statistics of one voxel.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Voxel {
    /// Candidate instance ids; 0 marks a free slot.
    pub candidate_ids: [u32; CANDIDATE_SLOTS],
    pub candidate_hits: [u32; CANDIDATE_SLOTS],
    /// Every observation that hit this voxel, whatever its instance: c(v).
    pub total_hits: u32,
    /// Mapping frames whose depth landed in this voxel, in a detection's mask or not: with the votes, the
    /// share of the views that saw the voxel in which it was inside an instance's mask.
    pub seen: u32,
    /// The Gaussian this voxel seeded, if any (the voxel→Gaussian table).
    pub gaussian: Option<Entity>,
}

impl Voxel {
    /// P_k(v) = c_k(v) / c(v); zero for an id not among the candidates.
    pub fn probability(&self, instance_id: u32) -> f32 {
        if self.total_hits == 0 || instance_id == 0 {
            return 0.0;
        }
        self.candidate_ids
            .iter()
            .zip(self.candidate_hits.iter())
            .find(|(id, _)| **id == instance_id)
            .map_or(0.0, |(_, hits)| *hits as f32 / self.total_hits as f32)
    }
}

/// 8³ voxels, x fastest.
#[derive(Component, Clone, Debug)]
pub struct VoxelBlock {
    pub voxels: Box<[Voxel; BLOCK_VOXELS]>,
}

impl Default for VoxelBlock {
    fn default() -> Self {
        Self { voxels: Box::new([Voxel::default(); BLOCK_VOXELS]) }
    }
}

impl VoxelBlock {
    #[inline]
    pub fn voxel_index(local: IVec3) -> usize {
        (local.x + BLOCK_EDGE * (local.y + BLOCK_EDGE * local.z)) as usize
    }
}

/// Block coordinate → block entity, and instance → the blocks it votes in.
#[derive(Resource, Default, Debug)]
pub struct VoxelIndex {
    pub blocks: HashMap<IVec3, Entity>,
    /// The blocks each instance id has voted in, so that merging, removing or measuring an instance visits
    /// those blocks and not every voxel of the map. A superset: an instance evicted from every voxel of a
    /// block keeps the block listed (it costs one block's scan). Kept by coordinate (z, y, x), so walks are
    /// deterministic whatever entities the blocks got: a map loaded from disk walks them as the map in
    /// memory did.
    blocks_of_instance: HashMap<u32, BTreeSet<[i32; 3]>>,
}

fn ordered(block: IVec3) -> [i32; 3] {
    [block.z, block.y, block.x]
}

impl VoxelIndex {
    /// Notes that `instance` voted in the block at `block`.
    pub fn note_vote(&mut self, instance: u32, block: IVec3) {
        self.blocks_of_instance.entry(instance).or_default().insert(ordered(block));
    }

    /// The blocks `instance` has voted in, in coordinate order (z, then y, then x).
    pub fn blocks_of(&self, instance: u32) -> Vec<Entity> {
        self.blocks_of_instance
            .get(&instance)
            .map(|b| b.iter().filter_map(|&[z, y, x]| self.blocks.get(&IVec3::new(x, y, z)).copied()).collect())
            .unwrap_or_default()
    }

    /// Every instance with the coordinates of the blocks it has voted in, in id order (what a saved map
    /// keeps).
    pub fn blocks_by_instance(&self) -> Vec<(u32, Vec<IVec3>)> {
        let mut out: Vec<(u32, Vec<IVec3>)> = self
            .blocks_of_instance
            .iter()
            .map(|(&id, b)| (id, b.iter().map(|&[z, y, x]| IVec3::new(x, y, z)).collect()))
            .collect();
        out.sort_by_key(|(id, _)| *id);
        out
    }

    /// `gone`'s votes moved to `keep`: its blocks are `keep`'s now.
    pub fn merge_instance_blocks(&mut self, gone: u32, keep: u32) {
        if let Some(blocks) = self.blocks_of_instance.remove(&gone) {
            self.blocks_of_instance.entry(keep).or_default().extend(blocks);
        }
    }

    /// `instance`'s votes are gone.
    pub fn forget_instance(&mut self, instance: u32) {
        self.blocks_of_instance.remove(&instance);
    }
}

/// Block coordinate and voxel index inside it of a global voxel coordinate.
#[inline]
pub fn block_and_local(voxel: IVec3) -> (IVec3, IVec3) {
    let block = voxel.div_euclid(IVec3::splat(BLOCK_EDGE));
    (block, voxel - block * BLOCK_EDGE)
}

/// One voxel the current frame's valid depth fell into.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObservedVoxel {
    pub voxel: IVec3,
    /// Mean observed sRGB colour of the pixels that fell into it, in [0, 1].
    pub rgb: [f32; 3],
    /// Mean of the world points of those pixels: where the frame saw the surface inside the voxel.
    pub centroid: [f32; 3],
    /// Unit world-frame surface normal of those pixels, from the frame's depth; zero where they give none
    /// or disagree (an edge, a corner), and when no seed needs it (`gaussian.seed_thickness` = 1).
    pub normal: [f32; 3],
    pub pixels: u32,
}

/// What Integrate found in the current frame, for Associate and Densify.
#[derive(Resource, Default, Debug)]
pub struct FrameVoxels {
    /// Every voxel hit by valid depth, sorted by coordinate, each once.
    pub observed: Vec<ObservedVoxel>,
    /// V_i^t: the occupied voxels of each 2D observation (same order as `CurrentFrame::observations`),
    /// sorted, each once.
    pub of_observation: Vec<Vec<IVec3>>,
}

/// The instance each of the current frame's observations went to (same order as
/// `CurrentFrame::observations`; `None` for one Associate skipped), stamped with the (session, frame).
#[derive(Resource, Default, Debug)]
pub struct FrameAssociations {
    pub stamp: Option<(u32, usize)>,
    pub instances: Vec<Option<u32>>,
}

/// In a revisit, the voxels Densify may seed in the current frame: those of observations that went to an
/// instance the revisit found, and those inside what a removal uncovered. Stamped with the (session, frame)
/// it was made for; Densify seeds everywhere when the stamp is not the current frame's (a mapping session).
#[derive(Resource, Default, Debug)]
pub struct DensifyRegion {
    pub stamp: Option<(u32, usize)>,
    pub voxels: std::collections::HashSet<IVec3>,
    /// The voxels of observations that went to an instance the revisit found, with its id: where such a
    /// voxel already holds a Gaussian of an instance of an earlier session (the table under a laptop put on
    /// it, in the same 3 cm voxel), Densify seeds one for the new instance there too.
    pub found: std::collections::HashMap<IVec3, u32>,
}

/// Global voxel coordinate of a world point.
#[inline]
pub fn voxel_of(point: glam::Vec3, voxel_size: f32) -> IVec3 {
    (point / voxel_size).floor().as_ivec3()
}

/// World centre of a voxel.
#[inline]
pub fn voxel_center(voxel: IVec3, voxel_size: f32) -> glam::Vec3 {
    (voxel.as_vec3() + glam::Vec3::splat(0.5)) * voxel_size
}
