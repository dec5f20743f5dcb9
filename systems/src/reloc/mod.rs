//! Relocalize (paper Sec. III-E, first paragraph): every revisit frame gets its pose from the map itself.
//!
//! - [`retrieval`]: the built-in coarse localizer (global descriptors of archived views, then [`icp`]);
//! - [`prior`]: the recording's prior pose (odometry, else the recorded pose);
//! - [`refine`]: Gaussian pose refinement against the frozen map with the masked RGB-D loss;
//! - [`relocalize_frame`]: tracking through a revisit — the first frame (and any after a failure) starts from
//!   the configured localizer, later ones from the previous refined pose moved by the odometry increment; a
//!   pose that fails the test falls back to retrieval (then to the map's rendered views), and a frame still
//!   failing is lost: its pose is cleared, so the update stages skip it, and it is counted. A placed (not
//!   tracked) pose refines up to `reloc.localizer_refinements` of the localizer's answers, and is taken only
//!   when the best explains the frame twice as well as the test asks ([`PLACED_SHARE`]); otherwise the later
//!   sources are tried, and a frame none of them places so is lost.

pub mod dense;
pub mod icp;
pub mod linalg;
pub mod map_views;
pub mod prior;
pub mod refine;
pub mod retrieval;

use std::time::Instant;

use bevy_ecs::prelude::*;
use dgsg_components::backend::{RenderFailures, SplatRenderer};
use dgsg_components::config::{LocalizerKind, RelocConfig};
use dgsg_components::frame::{FeedStatus, Frame};
use dgsg_components::keyframe::ViewArchive;
use dgsg_components::reloc::{
    CoarseLocalizer, CoarseLocalizerBackend, LocalizeRequest, MapAccess, PoseOrigin, RelocRecord, Relocalization,
};
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::SplatBackend;
use dgsg_components::{Config, CurrentFrame};
use glam::Affine3A;

use refine::{RefineSettings, Refined};
use retrieval::RetrievalLocalizer;

/// Depth beyond which neither a frame's, a view's nor a render's depth is used: far readings are the noisiest.
pub const MAX_DEPTH: f32 = 8.0;

pub use crate::loss::depth::{RENDERED_ALPHA_MIN, depth_over_alpha};

/// Rec. 601 luma of a colour in [0, 1].
#[inline]
pub fn luma([r, g, b]: [f32; 3]) -> f32 {
    0.299 * r + 0.587 * g + 0.114 * b
}

/// Luma in [0, 1] of an 8-bit colour.
#[inline]
pub fn luma_u8(c: [u8; 3]) -> f32 {
    luma(c.map(|v| v as f32 / 255.0))
}

/// The pose with its rotation re-orthonormalized, so that products of many updates stay rigid.
pub fn rigid(pose: Affine3A) -> Affine3A {
    let (_, rotation, translation) = pose.to_scale_rotation_translation();
    Affine3A::from_rotation_translation(rotation.normalize(), translation)
}

/// The angle of the rotation between two poses, radians.
pub fn rotation_angle(a: &Affine3A, b: &Affine3A) -> f32 {
    let qa = glam::Quat::from_mat3a(&a.matrix3).normalize();
    let qb = glam::Quat::from_mat3a(&b.matrix3).normalize();
    qa.angle_between(qb)
}

/// The built-in retrieval localizer: the default coarse localizer, and the fallback of every other.
#[derive(Resource)]
pub struct RetrievalFallback(pub RetrievalLocalizer);

/// The field of view is widened by this share of its half-tangent when choosing the Gaussians to render:
/// 10° of rotation is a sixth of a 60° field, and a pose refined from a coarse start moves that much at most.
const VIEW_MARGIN: f32 = 0.35;
/// The same for a tracked start, which is one frame's motion from the truth: at 30 Hz a handheld camera turns
/// about a degree and moves a few centimetres between frames, and a tenth of the half-tangent (3° at the
/// edge of a 60° field) covers that with room to spare. The refinement's cost follows the Gaussians
/// rendered, and the wider margin's culled view is (1.35 / 1.1)² ≈ 1.5 times the area.
pub const TRACKING_VIEW_MARGIN: f32 = 0.1;

/// The pyramid level (1/4 resolution) at which a localizer's alternatives are compared: one cheap render each.
const CHOICE_LEVEL: u32 = 2;

/// A refinement's loss relative to the frame's contrast in its mask: what the failure test bounds by
/// `reloc.max_relative_loss`, and what ranks the poses that pass it.
fn relative_loss(refined: &Refined) -> f32 {
    refined.loss / refined.contrast
}

/// A pose a localizer placed (no earlier pose of the session to continue) is taken only at a relative loss
/// of at most this share of `reloc.max_relative_loss`. Right placements scored 0.037–0.080 on the six
/// revisits measured (the three scenarios, and recordings of them along other paths in
/// `scenarios/paths/`); wrong ones that passed the test scored 0.21–0.26 (the office recording's room turned
/// by 89°, 171 cm off; on earlier maps the office turned by 179°, and poses 31 and 42 cm off), all under its
/// 0.35. Tracking from the 89° one agreed with the odometry to 2–3 cm over 2 m, since a room turned round is
/// consistent with every relative motion, and 44 frames were integrated in the wrong place.
pub const PLACED_SHARE: f32 = 0.5;

/// Whether a refinement's result passes the failure test of `[reloc]`.
pub fn refined_ok(refined: &Refined, config: &RelocConfig) -> bool {
    refined.mask_share >= config.min_mask_share
        && refined.loss.is_finite()
        && refined.loss <= config.max_loss
        && refined.loss <= config.max_relative_loss * refined.contrast
}

/// Whether a refinement of a start from `origin` gives the frame its pose: it passes the failure test, and
/// a placed pose explains the frame at least [`PLACED_SHARE`] times as well as the test asks.
pub fn taken(origin: PoseOrigin, refined: &Refined, config: &RelocConfig) -> bool {
    refined_ok(refined, config)
        && (origin == PoseOrigin::Tracking || relative_loss(refined) <= PLACED_SHARE * config.max_relative_loss)
}

/// Notes a refinement the frame did not take in its record: the refused pose, its loss and mask.
fn record_refused(record: &mut RelocRecord, refined: &Refined) {
    record.loss = refined.loss;
    record.mask_share = refined.mask_share;
    record.contrast = refined.contrast;
    record.refused = Some(refined.world_from_camera);
}

/// The Relocalize stage's system: see the module documentation.
#[allow(clippy::too_many_arguments)]
pub fn relocalize_frame(
    config: Res<Config>,
    status: Res<FeedStatus>,
    mut current: ResMut<CurrentFrame>,
    archive: Res<ViewArchive>,
    scene: Res<SplatScene>,
    renderer: Res<SplatRenderer>,
    configured: Option<ResMut<CoarseLocalizerBackend>>,
    mut fallback: ResMut<RetrievalFallback>,
    mut reloc: ResMut<Relocalization>,
    mut failures: ResMut<RenderFailures>,
) {
    let Some(frame) = current.frame.as_mut() else { return };
    let session = status.session();
    if reloc.last_session != Some(session) {
        reloc.last = None;
        reloc.last_session = Some(session);
    }
    let settings = RefineSettings::from(&config.reloc);
    // The frame's pyramid, made once for every attempt: the refinement's levels, and the 1/4-resolution level
    // at which a localizer's alternatives are compared.
    let levels =
        refine::pyramid(frame.intrinsics, &frame.color, &frame.depth, settings.pyramid_levels.max(CHOICE_LEVEL + 1));
    let refinement_levels = &levels[..(settings.pyramid_levels as usize).min(levels.len())];
    let choice_level = &levels[(CHOICE_LEVEL as usize).min(levels.len() - 1)];
    let mut configured = configured;
    let mut record = RelocRecord {
        session,
        frame: frame.index,
        truth: frame.world_from_camera,
        coarse: None,
        origin: None,
        refined: None,
        refused: None,
        loss: f32::INFINITY,
        mask_share: 0.0,
        contrast: 0.0,
        iterations: 0,
        coarse_s: 0.0,
        refine_s: 0.0,
        align_s: 0.0,
    };
    let observable = pose_observable(frame);
    // Each attempt's origin, and whether retrieval also ranks rendered views of the map.
    let mut attempts: Vec<(PoseOrigin, bool)> = Vec::new();
    if observable {
        let first = if reloc.last.is_some() { PoseOrigin::Tracking } else { PoseOrigin::Localizer };
        attempts.push((first, false));
        // Retrieval is the fallback of tracking and of every other localizer; retrying retrieval itself from
        // the same frame would give the same answer.
        let configured_is_retrieval = configured.is_none();
        if first == PoseOrigin::Tracking || !configured_is_retrieval {
            attempts.push((PoseOrigin::Fallback, false));
        }
        // The map's rendered views only when the archived views did not place the frame: rendering them
        // takes seconds once per revisit, and a revisit that starts where the mapping camera stood never
        // needs them.
        if config.reloc.map_views {
            let (last, _) = attempts[attempts.len() - 1];
            attempts.push((last, true));
        }
        // Not the odometry as a last resort: on the office its first pose refined into a wrong minimum that
        // passed the failure test, and tracking carried 6 cm errors into 37 integrated frames; a lost frame
        // costs less than a wrong one.
    }
    let renderer = renderer.0.as_ref();
    // The best passing refinement so far: its origin, start and result.
    let mut held: Option<(PoseOrigin, Affine3A, Refined)> = None;
    for (origin, with_map_views) in attempts {
        let t0 = Instant::now();
        let starts: Vec<Affine3A> = match origin {
            PoseOrigin::Tracking => {
                reloc.last.map(|(pose, odometry)| tracked_start(pose, odometry, frame)).into_iter().collect()
            }
            PoseOrigin::Localizer | PoseOrigin::Fallback => {
                let map = MapAccess { scene: &scene, renderer, options: config.raster.options() };
                let map = with_map_views.then_some(map);
                let request = LocalizeRequest { frame, archive: &archive, session, map };
                let localizer: &mut dyn CoarseLocalizer = match (&mut configured, origin) {
                    (Some(backend), PoseOrigin::Localizer) => backend.0.as_mut(),
                    _ => &mut fallback.0,
                };
                let keep = config.reloc.localizer_refinements.max(1) as usize;
                match localizer.localize(&request) {
                    Ok(found) => found
                        .map(|c| ranked_starts(renderer, &scene, choice_level, &c, &settings, &config, keep))
                        .unwrap_or_default(),
                    Err(e) => {
                        tracing::warn!("frame {}: localizer {} failed: {e}", frame.index, localizer.name());
                        Vec::new()
                    }
                }
            }
        };
        record.coarse_s += t0.elapsed().as_secs_f64();
        let Some(&first_start) = starts.first() else { continue };
        if record.coarse.is_none() || origin != PoseOrigin::Tracking {
            record.coarse = Some(first_start);
            record.origin = Some(origin);
        }
        let far = origin != PoseOrigin::Tracking;
        // Of the starts' refinements, the passing one with the lowest loss relative to the frame's contrast.
        let mut best: Option<(Affine3A, Refined)> = None;
        for start in starts {
            let t1 = Instant::now();
            let refined = refine_from(renderer, &scene, refinement_levels, start, far, &settings, &config.raster);
            record.refine_s += t1.elapsed().as_secs_f64();
            match refined {
                Ok(refined) => {
                    record.iterations += refined.iterations;
                    record.align_s += refined.align_s;
                    if refined_ok(&refined, &config.reloc) {
                        if best.as_ref().is_none_or(|(_, b)| relative_loss(&refined) < relative_loss(b)) {
                            best = Some((start, refined));
                        }
                    } else {
                        record_refused(&mut record, &refined);
                    }
                }
                Err(e) => failures.record("relocalize", renderer.name(), &e),
            }
        }
        let Some((start, refined)) = best else { continue };
        // A tracked pose that passes is taken. A placed one only when it explains the frame at least
        // `PLACED_SHARE` times as well as the test asks: a room's alias passes the test, and tracking then
        // follows it for the rest of the session, since relative motion cannot tell a room from itself turned
        // round (see `PLACED_SHARE`). Otherwise the next attempts (the fallback, the map's rendered views)
        // are tried; a frame none of them places confidently is lost, and the next frame is placed anew.
        if !taken(origin, &refined, &config.reloc) {
            record_refused(&mut record, &refined);
            continue;
        }
        held = Some((origin, start, refined));
        break;
    }
    if let Some((origin, start, refined)) = held {
        record.coarse = Some(start);
        record.origin = Some(origin);
        record.loss = refined.loss;
        record.mask_share = refined.mask_share;
        record.contrast = refined.contrast;
        record.refined = Some(refined.world_from_camera);
    }
    match record.refined {
        Some(pose) => {
            frame.world_from_camera = Some(pose);
            reloc.last = Some((pose, frame.odometry_world_from_camera));
        }
        None => {
            tracing::debug!(
                "frame {}: lost (loss {:.3}, mask share {:.2})",
                frame.index,
                record.loss,
                record.mask_share
            );
            // Never integrated with a wrong pose: without one the update stages skip the frame.
            frame.world_from_camera = None;
            reloc.last = None;
        }
    }
    reloc.records.push(record);
}

/// A localizer's answer and its alternatives ranked by how well the map's render at each explains the frame
/// (the masked loss at the coarsest pyramid level: one cheap render each), the best `keep` of them; past
/// the best, poses whose view of the map covers too little of the frame are left out.
fn ranked_starts(
    renderer: &dyn SplatBackend,
    scene: &SplatScene,
    coarsest: &refine::Level,
    coarse: &dgsg_components::reloc::CoarsePose,
    settings: &RefineSettings,
    config: &Config,
    keep: usize,
) -> Vec<Affine3A> {
    if coarse.alternatives.is_empty() {
        return vec![coarse.world_from_camera];
    }
    let options = config.raster.options();
    let loss_at = |pose: &Affine3A| -> f32 {
        let camera = dgsg_components::splat::SplatCamera { intrinsics: coarsest.intrinsics, world_from_camera: *pose };
        let rows = refine::rows_in_view(scene, &coarsest.intrinsics, pose, 0.0);
        match renderer.render(scene, dgsg_components::splat::Subset::Rows(&rows), &camera, &options) {
            Ok(r) => {
                let loss = refine::masked_loss(&r.images.color, &r.images.depth, &r.images.alpha, coarsest, settings);
                // A pose whose view of the map covers little of the frame explains little of it.
                let share = loss.pixels as f32 / coarsest.depth.len().max(1) as f32;
                if share < config.reloc.min_mask_share { f32::INFINITY } else { loss.loss }
            }
            Err(_) => f32::INFINITY,
        }
    };
    let mut ranked: Vec<(f32, Affine3A)> = std::iter::once(coarse.world_from_camera)
        .chain(coarse.alternatives.iter().copied())
        .map(|pose| (loss_at(&pose), pose))
        .collect();
    // Stable: equal losses keep the localizer's order. Past the first, only poses that cover enough of the
    // frame are worth a refinement.
    ranked.sort_by(|a, b| a.0.total_cmp(&b.0));
    ranked
        .into_iter()
        .enumerate()
        .filter(|(i, (loss, _))| *i == 0 || loss.is_finite())
        .take(keep.max(1))
        .map(|(_, (_, pose))| pose)
        .collect()
}

/// The previous refined pose moved by the odometry's increment since the previous frame; without odometry,
/// the previous pose (the motion between two frames at 30 Hz is within the refinement's reach).
fn tracked_start(previous: Affine3A, previous_odometry: Option<Affine3A>, frame: &Frame) -> Affine3A {
    match (previous_odometry, frame.odometry_world_from_camera) {
        (Some(before), Some(now)) => previous * (before.inverse() * now),
        _ => previous,
    }
}

/// Refines `start` against the map over the frame's pyramid `levels` (finest first), rendering only the rows
/// in view of `start` (widened by [`VIEW_MARGIN`], or [`TRACKING_VIEW_MARGIN`] when not `far`); `far` for a
/// start from a localizer (see `refine::refine_pose`).
pub fn refine_from(
    renderer: &dyn SplatBackend,
    scene: &SplatScene,
    levels: &[refine::Level],
    start: Affine3A,
    far: bool,
    settings: &RefineSettings,
    raster: &dgsg_components::splat::RasterSettings,
) -> Result<Refined, dgsg_components::splat::SplatError> {
    let margin = if far { VIEW_MARGIN } else { TRACKING_VIEW_MARGIN };
    let rows = refine::rows_in_view(scene, &levels[0].intrinsics, &start, margin);
    refine::refine_pose(renderer, scene, Some(&rows), levels, start, far, settings, raster)
}

/// Whether the frame can fix a pose at all: its geometry constrains every motion (not a plane), or its
/// colour has texture for the photometric term. A blank wall has neither, and any pose along it would
/// explain it equally well.
pub fn pose_observable(frame: &Frame) -> bool {
    let cloud = retrieval::frame_cloud(frame);
    if cloud.len() >= 50 && geometric_conditioning(&cloud) >= retrieval::MIN_CONDITIONING {
        return true;
    }
    texture_share(frame) >= MIN_TEXTURE_SHARE
}

/// Share of pixels (sampled every 2) that must have a colour gradient for a planar frame to be observable.
const MIN_TEXTURE_SHARE: f32 = 0.02;
/// A grey-level difference between neighbours of 4/255 is above 8-bit quantization and sensor noise.
const TEXTURE_STEP: f32 = 4.0;

fn texture_share(frame: &Frame) -> f32 {
    let c = &frame.color;
    let grey = |x: u32, y: u32| 255.0 * luma_u8(*c.get(x, y));
    let (mut textured, mut total) = (0u32, 0u32);
    for y in (0..c.height.saturating_sub(1)).step_by(2) {
        for x in (0..c.width.saturating_sub(1)).step_by(2) {
            let g = grey(x, y);
            total += 1;
            if (grey(x + 1, y) - g).abs() > TEXTURE_STEP || (grey(x, y + 1) - g).abs() > TEXTURE_STEP {
                textured += 1;
            }
        }
    }
    if total == 0 { 0.0 } else { textured as f32 / total as f32 }
}

/// The conditioning of the point-to-plane problem of the frame's own cloud (see `icp::Alignment`).
fn geometric_conditioning(cloud: &icp::Cloud) -> f64 {
    let mut a = [[0.0f64; 6]; 6];
    let mut b = [0.0f64; 6];
    for (p, n) in cloud.points.iter().zip(&cloud.normals) {
        let pxn = p.cross(*n);
        let jac = [n.x as f64, n.y as f64, n.z as f64, pxn.x as f64, pxn.y as f64, pxn.z as f64];
        linalg::accumulate(&mut a, &mut b, &jac, 0.0, 1.0);
    }
    linalg::symmetrize(&mut a);
    icp::conditioning_of(&a, icp::mean_depth(cloud))
}

/// The coarse localizer a configuration names, when it is built in (`prior`); `retrieval` is the
/// [`RetrievalFallback`] itself and `onnx` is made by the shell (it needs ONNX Runtime).
pub fn built_in_localizer(config: &RelocConfig) -> Option<Box<dyn CoarseLocalizer>> {
    match config.localizer {
        LocalizerKind::Prior => Some(Box::new(prior::PriorLocalizer)),
        LocalizerKind::Retrieval | LocalizerKind::Onnx => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refined(relative: f32, mask_share: f32) -> Refined {
        let contrast = 0.5;
        Refined {
            world_from_camera: Affine3A::IDENTITY,
            loss: relative * contrast,
            contrast,
            mask_share,
            iterations: 1,
            align_s: 0.0,
        }
    }

    #[test]
    fn a_placed_pose_must_explain_the_frame_twice_as_well_as_a_tracked_one() {
        let config = RelocConfig::default();
        let bound = config.max_relative_loss;
        // The office recording's alias (89° off) passed the test at 0.213: refused as a placement, and it
        // would be taken as a tracked pose.
        let alias = refined(0.213, 0.22);
        assert!(refined_ok(&alias, &config));
        assert!(!taken(PoseOrigin::Localizer, &alias, &config));
        assert!(!taken(PoseOrigin::Fallback, &alias, &config));
        assert!(taken(PoseOrigin::Tracking, &alias, &config));
        // A right placement (0.04–0.08 measured) is taken from every source.
        let right = refined(0.08, 0.19);
        for origin in [PoseOrigin::Localizer, PoseOrigin::Fallback, PoseOrigin::Tracking] {
            assert!(taken(origin, &right, &config), "{origin:?}");
        }
        // At the share's edge, and past the test's bound or under its mask share: never.
        assert!(taken(PoseOrigin::Localizer, &refined(PLACED_SHARE * bound * 0.999, 0.5), &config));
        assert!(!taken(PoseOrigin::Tracking, &refined(bound * 1.01, 0.5), &config));
        assert!(!taken(PoseOrigin::Tracking, &refined(0.05, config.min_mask_share * 0.5), &config));
    }
}
