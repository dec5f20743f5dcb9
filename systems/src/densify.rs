//! Densify: one Gaussian per newly observed voxel, linked to its voxel (the voxel→Gaussian table) and to
//! the instance the voxel votes for. It also counts, per voxel, the frames that observed it.

use bevy_ecs::prelude::*;
use dgsg_components::Config;
use dgsg_components::config::SeedPosition;
use dgsg_components::frame::FeedStatus;
use dgsg_components::gaussian::{Gaussian, OfInstance, ReseededOver, SeededBy, SpawnedIn, logit, sh0_from_rgb};
use dgsg_components::instance::{Born, InstanceIndex};
use dgsg_components::voxel::{FrameVoxels, Voxel, VoxelBlock, VoxelIndex, block_and_local, voxel_center};
use glam::{Quat, Vec3};

/// The instance id a voxel votes for: the candidate with the most hits (0 when it has none). Ties go to
/// the earlier slot, which holds the older instance.
pub fn voted_instance(voxel: &Voxel) -> u32 {
    let mut best = (0u32, 0u32);
    for (&id, &hits) in voxel.candidate_ids.iter().zip(&voxel.candidate_hits) {
        if id != 0 && hits > best.1 {
            best = (id, hits);
        }
    }
    best.0
}

/// The Densify stage's system.
#[allow(clippy::too_many_arguments)]
pub fn densify_new_voxels(
    mut commands: Commands,
    config: Res<Config>,
    status: Res<FeedStatus>,
    frame_voxels: Res<FrameVoxels>,
    current: Res<dgsg_components::CurrentFrame>,
    region: Res<dgsg_components::voxel::DensifyRegion>,
    index: Res<VoxelIndex>,
    instances: Res<InstanceIndex>,
    mut blocks: Query<&mut VoxelBlock>,
    labels: Query<&OfInstance>,
    born: Query<&Born>,
) {
    // In a revisit, only what is new (see `DensifyRegion`); in a mapping session, every voxel.
    let stamp = current.frame.as_ref().map(|f| (status.session(), f.index));
    let restricted = stamp.is_some() && region.stamp == stamp;
    let log_scale = Vec3::splat(config.gaussian.log_scale);
    let thin = config.gaussian.seed_thickness.ln();
    let opacity_logit = logit(config.gaussian.opacity);
    // Group by block so that each block is fetched once, not once per voxel.
    let mut by_block: Vec<_> = frame_voxels
        .observed
        .iter()
        .map(|o| {
            let (block, local) = block_and_local(o.voxel);
            (block, VoxelBlock::voxel_index(local), o)
        })
        .collect();
    by_block.sort_by_key(|(b, i, _)| (b.z, b.y, b.x, *i));
    let mut current: Option<(glam::IVec3, Entity)> = None;
    for (block, voxel_index, observed) in by_block {
        let block_entity = match current {
            Some((b, e)) if b == block => e,
            _ => {
                let Some(&e) = index.blocks.get(&block) else { continue };
                current = Some((block, e));
                e
            }
        };
        let Ok(mut voxels) = blocks.get_mut(block_entity) else { continue };
        let voxel = &mut voxels.voxels[voxel_index];
        voxel.seen += 1;
        if restricted && !region.voxels.contains(&observed.voxel) {
            continue;
        }
        // The instance a revisit found here, where the voxel already holds a Gaussian of an older instance:
        // a new object in the voxel of the surface it stands on (a 2 cm laptop on a table). Its own Gaussian
        // takes the voxel's link; the old one stays, labelled as it was (the surface beneath).
        let found = region.found.get(&observed.voxel).and_then(|id| instances.entities.get(id).copied());
        let reseed_for = match (voxel.gaussian, found) {
            (None, _) => None,
            (Some(existing), Some(instance))
                if restricted && older_owner(existing, status.session(), &labels, &born) =>
            {
                Some(instance)
            }
            (Some(_), _) => continue,
        };
        // A disc in the plane the frame measured (local z along the normal), a sphere where it measured none.
        let normal = Vec3::from(observed.normal);
        let (rotation, log_scale) = if normal != Vec3::ZERO && thin < 0.0 {
            (Quat::from_rotation_arc(Vec3::Z, normal), log_scale + Vec3::new(0.0, 0.0, thin))
        } else {
            (Quat::IDENTITY, log_scale)
        };
        let mut gaussian = commands.spawn((
            Gaussian {
                mean: match config.gaussian.seed {
                    SeedPosition::Centroid => Vec3::from(observed.centroid),
                    SeedPosition::VoxelCenter => voxel_center(observed.voxel, config.voxel.size),
                },
                log_scale,
                rotation,
                sh0: sh0_from_rgb(Vec3::from(observed.rgb)),
                opacity_logit,
            },
            SeededBy { block: block_entity, voxel: voxel_index as u16 },
            SpawnedIn(status.session()),
        ));
        if let (Some(_), Some(existing)) = (reseed_for, voxel.gaussian) {
            gaussian.insert(ReseededOver(existing));
        }
        if let Some(instance) = reseed_for.or_else(|| instances.entities.get(&voted_instance(voxel)).copied()) {
            gaussian.insert(OfInstance(instance));
        }
        voxel.gaussian = Some(gaussian.id());
    }
}

/// Whether Gaussian `gaussian` belongs to an instance found before `session` (or to none).
fn older_owner(gaussian: Entity, session: u32, labels: &Query<&OfInstance>, born: &Query<&Born>) -> bool {
    match labels.get(gaussian) {
        Ok(label) => born.get(label.0).is_ok_and(|b| b.session < session),
        // Unlabelled (background), or pruned: its voxel link is a tombstone.
        Err(_) => true,
    }
}

/// Keeps each re-observed Gaussian on the instance its voxel votes for now: when later views split what an
/// early view merged, the Gaussians follow the voxel statistics to the instance that won. Except a Gaussian
/// of an instance this session found, where the vote is still an older instance's: those votes were cast
/// on what was there before (the table top under a laptop brought in), and a revisit is too short to
/// outvote a whole mapping session.
#[allow(clippy::too_many_arguments)]
pub fn relabel_observed_gaussians(
    mut commands: Commands,
    status: Res<FeedStatus>,
    frame_voxels: Res<FrameVoxels>,
    index: Res<VoxelIndex>,
    instances: Res<InstanceIndex>,
    blocks: Query<&VoxelBlock>,
    labels: Query<Option<&OfInstance>>,
    born: Query<&Born>,
) {
    let session = status.session();
    let born_now = |instance: Entity| born.get(instance).is_ok_and(|b| b.session == session);
    let mut current: Option<(glam::IVec3, &VoxelBlock)> = None;
    for observed in &frame_voxels.observed {
        let (block, local) = block_and_local(observed.voxel);
        let voxels = match current {
            Some((b, v)) if b == block => v,
            _ => {
                let Some(v) = index.blocks.get(&block).and_then(|&e| blocks.get(e).ok()) else { continue };
                current = Some((block, v));
                v
            }
        };
        let voxel = &voxels.voxels[VoxelBlock::voxel_index(local)];
        let Some(gaussian) = voxel.gaussian else { continue };
        let Some(&instance) = instances.entities.get(&voted_instance(voxel)) else { continue };
        // Pruned Gaussians keep their voxel link as a tombstone; they are gone from the world.
        let Ok(label) = labels.get(gaussian) else { continue };
        match label.map(|l| l.0) {
            Some(now) if now == instance => {}
            Some(now) if session > 0 && born_now(now) && !born_now(instance) => {}
            _ => {
                commands.entity(gaussian).insert(OfInstance(instance));
            }
        }
    }
}
