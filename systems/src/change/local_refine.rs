//! Refine (paper Sec. III-E): when a revisit ends, `change.refine_iterations` Adam steps over the revisit's
//! keyframes with the loss restricted to the update region M_new ∪ M_remove and every other Gaussian frozen
//! (its parameters bit-identical before and after).
//!
//! - The Gaussians that may move: those of instances the revisit found (additions and moved objects), and
//!   those Densify spawned in this revisit where a removed instance was (what the removal uncovered) and,
//!   with `change.refine_first_seen` (the default), on surfaces the map had never observed.
//! - M_new in a keyframe: where those Gaussians render (alpha above the silhouette threshold);
//!   M_remove: where the Gaussians of the instances removed in this revisit rendered (from the copy kept at
//!   removal), so that what now shows there is fitted.
//!
//! Keyframes follow the mapping's policy (`keyframe.*`); a keyframe whose update region is empty is skipped,
//! and each other one is cropped to its region's box, so a step costs what the region covers.

use bevy_ecs::prelude::*;
use dgsg_components::backend::{RenderFailures, SplatRenderer};
use dgsg_components::frame::{FeedStatus, Intrinsics};
use dgsg_components::gaussian::{Gaussian, OfInstance, SeededBy, SpawnedIn};
use dgsg_components::image::{ColorImage, DepthImage};
use dgsg_components::instance::Born;
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{SplatCamera, Subset};
use dgsg_components::{Config, CurrentFrame};
use glam::Affine3A;

use super::identity::{RemovedInstances, inside_any};
use crate::associate::SILHOUETTE_ALPHA;
use crate::optim::split::{SplitStats, quad_split, rows_to_split};
use crate::optimize::{View, is_keyframe, optimize_views_gathering};

/// One revisit keyframe.
#[derive(Clone, Debug)]
pub struct RevisitKeyframe {
    pub frame: usize,
    pub intrinsics: Intrinsics,
    pub world_from_camera: Affine3A,
    pub color: ColorImage,
    pub depth: DepthImage,
}

/// The current revisit's keyframes, and what the last refinement did.
#[derive(Resource, Default, Debug)]
pub struct RevisitRefinement {
    pub session: Option<u32>,
    pub keyframes: Vec<RevisitKeyframe>,
    /// The last refinement: session, keyframes used, Gaussians free to move, iterations, seconds.
    pub last: Option<RefineReport>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct RefineReport {
    pub session: u32,
    pub keyframes: usize,
    pub free_gaussians: usize,
    /// Gaussians the splits added (`change.refine_split_rounds`).
    pub split_children: usize,
    pub iterations: u32,
    pub seconds: f64,
    pub last_loss: f32,
}

/// Keeps the revisit's keyframes (the mapping's keyframe policy), with their relocalized poses.
pub fn keep_revisit_keyframe(
    config: Res<Config>,
    status: Res<FeedStatus>,
    current: Res<CurrentFrame>,
    mut state: ResMut<RevisitRefinement>,
) {
    let Some(frame) = current.frame.as_ref() else { return };
    let Some(pose) = frame.world_from_camera else { return };
    let session = status.session();
    if state.session != Some(session) {
        state.session = Some(session);
        state.keyframes.clear();
    }
    let last = state.keyframes.last().map(|k| (k.frame, k.world_from_camera));
    if !is_keyframe(&config.keyframe, frame.index, &pose, last.as_ref()) {
        return;
    }
    state.keyframes.push(RevisitKeyframe {
        frame: frame.index,
        intrinsics: frame.intrinsics,
        world_from_camera: pose,
        color: frame.color.clone(),
        depth: frame.depth.clone(),
    });
}

/// How far the loss reads around a counted pixel: the SSIM window's half-width (the normal term reads one
/// pixel). The crop keeps this much around the update region, so the loss at the region's border sees the
/// same neighbourhood as on the whole image, and the render draws the tiles this close to the region.
const LOSS_REACH: u32 = crate::loss::ssim::WINDOW as u32 / 2;

/// A keyframe cropped to its update region.
struct Crop {
    intrinsics: Intrinsics,
    world_from_camera: Affine3A,
    color: ColorImage,
    depth: DepthImage,
    mask: Vec<bool>,
}

impl Crop {
    /// The crop of `k` to the box of `mask` grown by [`LOSS_REACH`]; `None` for an empty mask.
    fn of(k: &RevisitKeyframe, mask: &[bool]) -> Option<Self> {
        let (w, h) = (k.intrinsics.width, k.intrinsics.height);
        let [x0, y0, x1, y1] = super::consistency::mask_box(mask, w)?;
        let (x0, y0) = (x0.saturating_sub(LOSS_REACH), y0.saturating_sub(LOSS_REACH));
        let (x1, y1) = ((x1 + LOSS_REACH).min(w), (y1 + LOSS_REACH).min(h));
        let bbox = [x0, y0, x1, y1];
        let (cw, ch) = (x1 - x0, y1 - y0);
        let intrinsics = Intrinsics {
            width: cw,
            height: ch,
            cx: k.intrinsics.cx - x0 as f32,
            cy: k.intrinsics.cy - y0 as f32,
            ..k.intrinsics
        };
        Some(Self {
            intrinsics,
            world_from_camera: k.world_from_camera,
            color: ColorImage { width: cw, height: ch, pixels: super::consistency::crop(&k.color.pixels, w, bbox) },
            depth: DepthImage { width: cw, height: ch, pixels: super::consistency::crop(&k.depth.pixels, w, bbox) },
            mask: super::consistency::crop(mask, w, bbox),
        })
    }

    /// The rows of `scene` that can reach the crop: the others add nothing to its render or its gradient.
    fn rows_in_view(&self, scene: &SplatScene) -> Vec<u32> {
        crate::reloc::refine::rows_in_view(scene, &self.intrinsics, &self.world_from_camera, 0.0)
    }
}

/// The rows free to move in `session`'s refinement: the Gaussians of instances the revisit found (additions
/// and moved objects), and those Densify spawned in this revisit — inside `uncovered` (the boxes of what it
/// removed: see `RemovedInstances::uncovered_boxes`), and anywhere with `first_seen` (surfaces the map had
/// never observed, seeded from one frame and never fitted); with `uncovered_map`, every Gaussian inside
/// `uncovered` (the surface a removed object stood on or in front of, which the map had fitted with the
/// object in the way: a floor under a chair painted the chair's colour where the chair's own Gaussians
/// left gaps). Visits the revisit's own instances and Gaussians, and every row only with `uncovered_map`
/// and something removed.
pub fn free_rows(
    scene: &SplatScene,
    session: u32,
    uncovered: &[(glam::Vec3, glam::Vec3)],
    first_seen: bool,
    uncovered_map: bool,
    spawned: &Query<(Entity, &SpawnedIn)>,
    born: &Query<(Entity, &Born)>,
) -> Vec<bool> {
    let mut free = vec![false; scene.len()];
    for (instance, _) in born.iter().filter(|(_, b)| b.session == session) {
        for &row in scene.rows_of(instance) {
            free[row as usize] = true;
        }
    }
    if first_seen || !uncovered.is_empty() {
        let means = &scene.params().means;
        for (gaussian, _) in spawned.iter().filter(|(_, s)| s.0 == session) {
            if let Some(row) = scene.row(gaussian)
                && (first_seen || inside_any(uncovered, glam::Vec3::from(means[row as usize])))
            {
                free[row as usize] = true;
            }
        }
    }
    if uncovered_map && !uncovered.is_empty() {
        for (f, mean) in free.iter_mut().zip(&scene.params().means) {
            *f |= inside_any(uncovered, glam::Vec3::from(*mean));
        }
    }
    free
}

/// The Refine stage's system: runs once, when a revisit ends.
#[allow(clippy::too_many_arguments)]
pub fn refine_update_region(
    mut commands: Commands,
    config: Res<Config>,
    status: Res<FeedStatus>,
    mut scene: ResMut<SplatScene>,
    renderer: Res<SplatRenderer>,
    removed: Res<RemovedInstances>,
    mut state: ResMut<RevisitRefinement>,
    mut failures: ResMut<RenderFailures>,
    spawned: Query<(Entity, &SpawnedIn)>,
    born: Query<(Entity, &Born)>,
    links: Query<(Option<&OfInstance>, Option<&SeededBy>)>,
    mut gaussians: Query<&mut Gaussian>,
) {
    if !status.ended || status.error.is_some() {
        return;
    }
    let session = status.session();
    if state.session != Some(session) || state.keyframes.is_empty() || config.change.refine_iterations == 0 {
        return;
    }
    let t0 = std::time::Instant::now();
    let renderer = renderer.0.as_ref();
    let options = config.raster.options();
    let uncovered = removed.uncovered_boxes(session, config.voxel.size);
    let free = free_rows(
        &scene,
        session,
        &uncovered,
        config.change.refine_first_seen,
        config.change.refine_uncovered_map,
        &spawned,
        &born,
    );
    let free_list: Vec<u32> = free.iter().enumerate().filter(|(_, f)| **f).map(|(r, _)| r as u32).collect();
    let gone: Vec<SplatScene> = removed
        .0
        .iter()
        .filter(|r| r.session == session && !r.gaussians.is_empty())
        .map(|r| SplatScene::from_params(r.gaussians.clone()))
        .collect();
    if free_list.is_empty() && gone.is_empty() {
        return;
    }
    let keyframes = std::mem::take(&mut state.keyframes);
    // Each keyframe cropped to its update region's box (grown by the SSIM window's reach): the loss counts
    // no pixel outside it, so the crop's render is exact where it matters and costs what the region covers.
    let mut crops: Vec<Crop> = Vec::new();
    for k in &keyframes {
        let camera = SplatCamera { intrinsics: k.intrinsics, world_from_camera: k.world_from_camera };
        let mut mask = vec![false; (k.intrinsics.width * k.intrinsics.height) as usize];
        let mut silhouette =
            |scene: &SplatScene, subset: Subset| match renderer.render(scene, subset, &camera, &options) {
                Ok(r) => {
                    for (m, a) in mask.iter_mut().zip(&r.images.alpha) {
                        *m |= *a > SILHOUETTE_ALPHA;
                    }
                }
                Err(e) => failures.record("refine", renderer.name(), &e),
            };
        if !free_list.is_empty() {
            silhouette(&scene, Subset::Rows(&free_list));
        }
        for g in &gone {
            silhouette(g, Subset::All);
        }
        if let Some(crop) = Crop::of(k, &mask) {
            crops.push(crop);
        }
    }
    let views: Vec<View> = crops
        .iter()
        .map(|c| {
            let mut view =
                View::new(c.intrinsics, c.world_from_camera, &c.color, &c.depth).with_mask(c.mask.clone(), LOSS_REACH);
            view.rows = Some(c.rows_in_view(&scene));
            view
        })
        .collect();
    if views.is_empty() {
        return;
    }
    // Nothing outside the update region moves: frozen rows get no Adam step at all.
    let mut frozen: Vec<bool> = free.iter().map(|f| !f).collect();
    let iterations = config.change.refine_iterations;
    let mut views = views;
    let mut changed = vec![false; scene.len()];
    let mut last_loss = f32::NAN;
    let mut children: Vec<Entity> = Vec::new();
    let parts = split_parts(iterations, config.change.refine_split_rounds);
    for (part, steps) in parts.iter().enumerate() {
        let splitting = part + 1 < parts.len();
        let mut stats = splitting.then(|| SplitStats::new(scene.len()));
        let part_start = std::time::Instant::now();
        let optimized = optimize_views_gathering(
            &mut scene,
            &views,
            steps.clone(),
            Some(&frozen),
            renderer,
            &config,
            stats.as_mut(),
        );
        for e in &optimized.failures {
            failures.record("refine", renderer.name(), e);
        }
        tracing::debug!(
            "refine part {part}: {} steps over {} rows in {:.2} s",
            steps.len(),
            scene.len(),
            part_start.elapsed().as_secs_f64()
        );
        for (c, moved) in changed.iter_mut().zip(&optimized.changed) {
            *c |= *moved;
        }
        if !optimized.last_loss.is_nan() {
            last_loss = optimized.last_loss;
        }
        let Some(stats) = stats else { continue };
        let split = split_free_rows(&mut commands, &mut scene, &stats, &frozen, &config, session, &links);
        if split.is_empty() {
            continue;
        }
        for &(parent, _) in &split {
            changed[parent as usize] = true;
        }
        children.extend(split.iter().flat_map(|(_, c)| c.iter().copied()));
        // The children are free and new; every view that could see the map before may see them.
        frozen.resize(scene.len(), false);
        changed.resize(scene.len(), false);
        for (view, crop) in views.iter_mut().zip(&crops) {
            view.rows = Some(crop.rows_in_view(&scene));
        }
        if let Err(e) = renderer.prepare(&scene) {
            failures.record("refine", renderer.name(), &e);
        }
    }
    for (row, moved) in changed.iter().enumerate() {
        if !moved {
            continue;
        }
        if let Ok(mut gaussian) = gaussians.get_mut(scene.entity(row as u32)) {
            *gaussian = Gaussian::from_row(&scene.gaussian(row as u32));
        }
    }
    // The children's entities were spawned with their first values; they leave with their last.
    for &child in &children {
        if let Some(row) = scene.row(child) {
            commands.entity(child).insert(Gaussian::from_row(&scene.gaussian(row)));
        }
    }
    state.last = Some(RefineReport {
        session,
        keyframes: views.len(),
        free_gaussians: free_list.len(),
        split_children: children.len(),
        iterations,
        seconds: t0.elapsed().as_secs_f64(),
        last_loss,
    });
    tracing::debug!("refined the update region of session {session}: {:?}", state.last);
}

/// Refine's steps cut into `rounds` + 1 parts of about equal length (fewer when there are too few steps),
/// a split after each part but the last.
fn split_parts(iterations: u32, rounds: u32) -> Vec<std::ops::Range<usize>> {
    let parts = (rounds as usize + 1).min(iterations.max(1) as usize);
    let n = iterations as usize;
    (0..parts).map(|p| p * n / parts..(p + 1) * n / parts).collect()
}

/// Splits the free rows whose gradient stayed high (`crate::optim::split`): each parent's row becomes its
/// first child in place, the other three are spawned as Gaussians of the parent's instance and voxel, born
/// in `session`, and mirrored into `scene` at once so that the next steps fit them. Returns each split
/// row with its new children's entities.
fn split_free_rows(
    commands: &mut Commands,
    scene: &mut SplatScene,
    stats: &SplitStats,
    frozen: &[bool],
    config: &Config,
    session: u32,
    links: &Query<(Option<&OfInstance>, Option<&SeededBy>)>,
) -> Vec<(u32, [Entity; 3])> {
    let rows = rows_to_split(
        scene.params(),
        stats,
        Some(frozen),
        config.optim.split_gradient,
        config.optim.split_min_scale,
        1,
    );
    if tracing::enabled!(tracing::Level::DEBUG) {
        let mut means: Vec<f32> =
            (0..scene.len()).filter(|&r| !frozen[r] && stats.steps[r] > 0).map(|r| stats.mean(r)).collect();
        means.sort_by(f32::total_cmp);
        let q = |p: f32| means.get(((means.len() as f32 * p) as usize).min(means.len().saturating_sub(1))).copied();
        tracing::debug!(
            "refine split statistic over {} free rows: median {:?}, p90 {:?}, p99 {:?}; {} rows to split",
            means.len(),
            q(0.5),
            q(0.9),
            q(0.99),
            rows.len()
        );
    }
    let mut out = Vec::with_capacity(rows.len());
    for row in rows {
        let parent = scene.entity(row);
        let instance = scene.instance(row);
        let [first, rest @ ..] = quad_split(&scene.gaussian(row));
        scene.upsert(parent, first, instance);
        let (of, seeded) = links.get(parent).map(|(o, s)| (o.copied(), s.copied())).unwrap_or((None, None));
        let spawned = rest.map(|child| {
            let mut entity = commands.spawn((Gaussian::from_row(&child), SpawnedIn(session)));
            if let Some(of) = of {
                entity.insert(of);
            }
            if let Some(seeded) = seeded {
                entity.insert(seeded);
            }
            let id = entity.id();
            scene.upsert(id, child, instance);
            id
        });
        out.push((row, spawned));
    }
    tracing::debug!("refine split {} Gaussians", out.len());
    out
}
