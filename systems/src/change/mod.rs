//! DetectChange (paper Sec. III-E, "Dynamic Detection and Refinement"): under the refined pose of each
//! revisit frame, every instance with more than `change.min_in_view` of its Gaussians in the frustum and not
//! occluded is scored for joint consistency ([`consistency`]); one below δ is inconsistent in that frame.
//!
//! Beyond the paper, whose failure cases are single-view artefacts: an instance is removed only once it was
//! inconsistent in `change.remove_after` (k) of the last `change.evidence_frames` (n) frames that saw it
//! unoccluded, and never in a frame where it is occluded. Removal ([`removal`]) prunes its Gaussians, clears
//! its voxel votes and the voxels' links to its Gaussians (so the space can be mapped again), and despawns
//! it; its graph node goes at the next build. An Asset's removal takes with it what it supported and was not
//! seen consistent in this session; what was seen stays, and the next build re-parents it.
//!
//! Additions and moves ([`identity`]): a confirmed instance the revisit found is logged as added, or, when
//! it matches an instance removed in this session, takes over its identity (a move).
//!
//! An instance is judged, and removed, by its core ([`core`]): its Gaussians inside its node's box, not
//! every Gaussian its label spread to; against the map as the session found it (without the instances the
//! revisit found, which are not judged themselves).
//!
//! When the revisit ends, the Gaussians its unconfirmed instances seeded over the map go ([`unconfirmed`]).
//!
//! Systems: [`check_consistency`] (scores and evidence), [`removal::apply_removals`],
//! [`identity::settle_additions`], then the scene's extract, so Integrate, Associate and Densify see the map
//! without what was removed.

pub mod consistency;
pub mod core;
pub mod identity;
pub mod local_refine;
pub mod removal;
pub mod unconfirmed;

use bevy_ecs::entity::EntityHashSet;
use bevy_ecs::prelude::*;
use dgsg_components::backend::{ImageCrop, ImageEncoderBackend, RenderFailures, SplatRenderer};
use dgsg_components::change::{ChangeEvidence, ChangeLog, ConsistencyCheck, ConsistencyScores};
use dgsg_components::frame::FeedStatus;
use dgsg_components::instance::{Born, FusedFeature, InstanceId};
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{SplatCamera, Subset};
use dgsg_components::voxel::{VoxelBlock, VoxelIndex};
use dgsg_components::{Config, CurrentFrame};

use crate::associate::cosine;
use crate::reloc::{MAX_DEPTH, depth_over_alpha};

/// The instances the current frame found inconsistent often enough to remove, in id order.
#[derive(Resource, Default, Debug)]
pub struct PendingRemovals(pub Vec<(Entity, u32)>);

/// The DetectChange stage's scoring: see the module documentation.
#[allow(clippy::too_many_arguments)]
pub fn check_consistency(
    mut commands: Commands,
    config: Res<Config>,
    status: Res<FeedStatus>,
    current: Res<CurrentFrame>,
    scene: Res<SplatScene>,
    renderer: Res<SplatRenderer>,
    encoder: Option<Res<ImageEncoderBackend>>,
    mut log: ResMut<ChangeLog>,
    mut pending: ResMut<PendingRemovals>,
    mut failures: ResMut<RenderFailures>,
    voxel_index: Res<VoxelIndex>,
    blocks: Query<&VoxelBlock>,
    born: Query<(Entity, &Born)>,
    mut instances: Query<(Entity, &InstanceId, &FusedFeature, Option<&mut ChangeEvidence>)>,
) {
    pending.0.clear();
    let Some(frame) = current.frame.as_ref() else { return };
    let Some(pose) = frame.world_from_camera else { return };
    if scene.is_empty() {
        return;
    }
    let c = &config.change;
    let renderer = renderer.0.as_ref();
    let options = config.raster.options();
    let camera = SplatCamera { intrinsics: frame.intrinsics, world_from_camera: pose };
    let (width, height) = (frame.intrinsics.width, frame.intrinsics.height);
    // The map as this session found it: what the revisit itself added (the instances it found) is what the
    // frame shows, not what it is checked against. A mug put where a laptop stood hides half the laptop in
    // a render that holds the mug; against the old map those pixels show something in front of it
    // (occluded), and the laptop's other half still says that it is gone.
    let found_now: EntityHashSet = born.iter().filter(|(_, b)| b.session == status.session()).map(|(e, _)| e).collect();
    let rows: Vec<u32> = crate::reloc::refine::rows_in_view(&scene, &frame.intrinsics, &pose, 0.0)
        .into_iter()
        .filter(|&r| scene.instance(r).is_none_or(|e| !found_now.contains(&e)))
        .collect();
    let map = match renderer.render(&scene, Subset::Rows(&rows), &camera, &options) {
        Ok(r) => r.images,
        Err(e) => {
            failures.record("detect_change", renderer.name(), &e);
            return;
        }
    };
    let map_depth = depth_over_alpha(&map);
    let observed_depth: Vec<f32> =
        frame.depth.pixels.iter().map(|&d| if d > 0.0 && d <= MAX_DEPTH { d } else { 0.0 }).collect();
    let observed_rgb: Vec<[f32; 3]> = frame.color.pixels.iter().map(|p| p.map(|v| v as f32 / 255.0)).collect();
    let session = status.session();
    let params = scene.params();
    let window = c.evidence_frames as usize;

    let mut order: Vec<(Entity, u32)> = instances.iter().map(|(e, id, ..)| (e, id.0)).collect();
    order.sort_by_key(|&(_, id)| id);
    for (entity, id) in order {
        // What this session found is judged by its detections, not against the map it was not in.
        if found_now.contains(&entity) {
            continue;
        }
        // No Gaussian of it in view: nor of its core, whose voxels need not be walked.
        let all_means = scene.rows_of(entity).iter().map(|&r| params.means[r as usize]);
        if consistency::in_view_share(all_means, &frame.intrinsics, &pose, config.raster.near) == 0.0 {
            continue;
        }
        // The object, not every Gaussian its label spread to (see `core`).
        let instance_rows = core::core_of(&scene, entity, id, &voxel_index, &blocks, &config).rows;
        if instance_rows.is_empty() {
            continue;
        }
        let means = instance_rows.iter().map(|&r| params.means[r as usize]);
        let share = consistency::in_view_share(means, &frame.intrinsics, &pose, config.raster.near);
        if share <= c.min_in_view {
            continue;
        }
        let alone = match renderer.render(&scene, Subset::Rows(&instance_rows), &camera, &options) {
            Ok(r) => r.images,
            Err(e) => {
                failures.record("detect_change", renderer.name(), &e);
                continue;
            }
        };
        let alone_depth = depth_over_alpha(&alone);
        let masks = consistency::instance_mask(&alone.alpha, &alone_depth, &map_depth, &observed_depth, c.tau_depth);
        if masks.silhouette_pixels < c.min_mask_pixels {
            continue;
        }
        // Mostly behind other parts of the map, or behind something new: this view says nothing about it.
        if masks.unhidden_share() < 1.0 - c.max_occluded || masks.occluded_share() > c.max_occluded {
            log.occluded.push((session, frame.index, id));
            continue;
        }
        if masks.mask_pixels < c.min_mask_pixels || masks.omega_pixels < c.min_mask_pixels / 2 {
            continue;
        }
        let geo = consistency::geometric_consistency(&map_depth, &observed_depth, &masks.omega, c.tau_depth);
        let app = crate::loss::ssim::masked_ssim_value(&map.color, &observed_rgb, width, height, &masks.mask);
        let sem = semantic_consistency(
            encoder.as_deref(),
            &instances,
            entity,
            &masks.mask,
            &map.color,
            &observed_rgb,
            frame,
            width,
        );
        let total = consistency::change_score(geo, app, sem, c);
        let check = ConsistencyCheck {
            session,
            frame: frame.index,
            scores: ConsistencyScores { geo, app, sem, total, pixels: masks.mask_pixels },
            inconsistent: total < c.delta,
        };
        log.checks.push((id, check));
        let Ok((_, _, _, evidence)) = instances.get_mut(entity) else { continue };
        let inconsistent = match evidence {
            Some(mut evidence) => {
                evidence.push(check, window);
                evidence.inconsistent()
            }
            None => {
                let mut evidence = ChangeEvidence::default();
                evidence.push(check, window);
                let n = evidence.inconsistent();
                commands.entity(entity).insert(evidence);
                n
            }
        };
        if inconsistent >= c.remove_after as usize {
            pending.0.push((entity, id));
        }
    }
}

/// S_sem: the cosine of the encoder's features of the rendered and the observed crop of the mask. An encoder
/// that cannot read a render (the oracle) stands the instance's fused feature in for the rendered crop: a
/// render of the instance shows the instance. `None` without an encoder, or when it cannot read the observed
/// crop either.
#[allow(clippy::too_many_arguments)]
fn semantic_consistency(
    encoder: Option<&ImageEncoderBackend>,
    instances: &Query<(Entity, &InstanceId, &FusedFeature, Option<&mut ChangeEvidence>)>,
    entity: Entity,
    mask: &[bool],
    rendered: &[[f32; 3]],
    observed: &[[f32; 3]],
    frame: &dgsg_components::Frame,
    width: u32,
) -> Option<f32> {
    let encoder = encoder?.0.as_ref();
    let bbox = consistency::mask_box(mask, width)?;
    let (w, h) = (bbox[2] - bbox[0], bbox[3] - bbox[1]);
    let mask_crop = consistency::crop(mask, width, bbox);
    let labels = frame.gt_instances.as_ref().map(|l| consistency::crop(&l.pixels, width, bbox));
    let observed_rgb = consistency::crop(observed, width, bbox);
    let observed_crop =
        ImageCrop { width: w, height: h, rgb: &observed_rgb, mask: &mask_crop, labels: labels.as_deref() };
    let observed_feature = match encoder.encode_crop(&observed_crop) {
        Ok(f) => f?,
        Err(e) => {
            tracing::warn!("frame {}: image encoder {} failed: {e}", frame.index, encoder.name());
            return None;
        }
    };
    let rendered_rgb = consistency::crop(rendered, width, bbox);
    let rendered_crop = ImageCrop { width: w, height: h, rgb: &rendered_rgb, mask: &mask_crop, labels: None };
    let rendered_feature = match encoder.encode_crop(&rendered_crop) {
        Ok(Some(f)) => f,
        Ok(None) => instances.get(entity).ok()?.2.feature.clone(),
        Err(e) => {
            tracing::warn!("frame {}: image encoder {} failed: {e}", frame.index, encoder.name());
            return None;
        }
    };
    Some(cosine(&rendered_feature, &observed_feature).max(0.0))
}
