//! Optimize: the keyframe policy and multi-view optimization of the Gaussian map (paper Sec. III-C).
//!
//! A frame becomes a keyframe every δn frames, or when the camera moved more than the translation or
//! rotation threshold since the last keyframe. Each keyframe update runs `keyframe.iterations` Adam steps
//! on the paper's total loss, cycling over the new keyframe and up to δm earlier keyframes sampled with a
//! seeded shuffle; then prunes nearly transparent and oversized Gaussians. The map is packed into
//! contiguous arrays once per update and written back once.

use bevy_ecs::prelude::*;
use dgsg_components::backend::{RenderFailures, SplatRenderer};
use dgsg_components::config::{KeyframeConfig, OptimConfig};
use dgsg_components::gaussian::Gaussian;
use dgsg_components::image::{ColorImage, DepthImage};
use dgsg_components::keyframe::{Keyframe, KeyframeImages, KeyframeState};
use dgsg_components::rng::SplitMix64;
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{
    GaussianGrads, ImageGrads, Rendered, SplatBackend, SplatCamera, SplatError, Subset, TileMask,
};
use dgsg_components::{Config, CurrentFrame, Intrinsics};
use glam::{Affine3A, Quat};

use crate::loss::total::{TargetView, total_loss};
use crate::optim::adam;
use crate::optim::prune::keeps;
use crate::optim::split::SplitStats;

/// A session's optimization starts afresh: every Gaussian's Adam moments back to zero, the keyframes of
/// earlier sessions despawned, so the window samples only this session's, and the session's first frame a
/// keyframe (frame indices restart with each recording, so the last one of another session says nothing).
/// Run when a feed is attached (`Engine::attach_feed`). A revisit's refinement keeps its own keyframes
/// already (`change::local_refine`).
///
/// Why not carry them over: a session is another day in a changing room. Moments average the gradients of
/// the previous session's images, and its keyframes show the room as it was: a removed mug, a chair where it
/// no longer stands, other light. Optimizing Thursday's map against Monday's images would paint back what
/// the revisit removed; Python SLAM systems build a new optimizer far more often (SplaTAM, every frame). It
/// also makes a saved map the whole state a later session needs (no moments, no images: docs/FORMATS.md),
/// and keeps memory bounded over many sessions.
pub fn start_session_optimization(world: &mut World) {
    if let Some(mut scene) = world.get_resource_mut::<SplatScene>() {
        scene.reset_optimizer();
    }
    let earlier: Vec<Entity> = world.query_filtered::<Entity, With<Keyframe>>().iter(world).collect();
    for entity in earlier {
        world.despawn(entity);
    }
    if let Some(mut state) = world.get_resource_mut::<KeyframeState>() {
        state.last = None;
    }
}

/// Whether a frame is a keyframe given the last one (`None`: the first frame always is).
pub fn is_keyframe(policy: &KeyframeConfig, index: usize, pose: &Affine3A, last: Option<&(usize, Affine3A)>) -> bool {
    let Some((last_index, last_pose)) = last else { return true };
    if index >= last_index + policy.every_frames as usize {
        return true;
    }
    let translation = (pose.translation - last_pose.translation).length();
    let relative = Quat::from_mat3a(&last_pose.matrix3).inverse() * Quat::from_mat3a(&pose.matrix3);
    let angle = 2.0 * relative.normalize().w.abs().min(1.0).acos();
    translation > policy.translation || angle > policy.rotation
}

/// Up to `count` of `0..n`, in a shuffled order fixed by `seed` (SplitMix64, so runs are reproducible).
pub fn sample_indices(n: usize, count: usize, seed: u64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    let mut rng = SplitMix64::new(seed);
    for i in (1..n).rev() {
        order.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
    }
    order.truncate(count);
    order
}

/// A view to optimize against.
pub struct View<'a> {
    pub camera: SplatCamera,
    pub color: Vec<[f32; 3]>,
    pub depth: &'a [f32],
    /// The pixels the loss counts (all when `None`): a revisit's refinement counts only its update region.
    pub mask: Option<Vec<bool>>,
    /// The rows to render (all when `None`): those that can reach the view, so that a step costs what the
    /// camera sees rather than the whole map.
    pub rows: Option<Vec<u32>>,
    /// The tiles to render (all when `None`): those the masked loss can reach (see [`View::with_mask`]).
    pub tiles: Option<TileMask>,
}

impl<'a> View<'a> {
    pub fn new(intrinsics: Intrinsics, world_from_camera: Affine3A, color: &ColorImage, depth: &'a DepthImage) -> Self {
        Self {
            camera: SplatCamera { intrinsics, world_from_camera },
            color: color.pixels.iter().map(|p| p.map(|c| c as f32 / 255.0)).collect(),
            depth: &depth.pixels,
            mask: None,
            rows: None,
            tiles: None,
        }
    }

    /// The view with the loss counting only `mask`'s pixels, and the render drawing only the tiles within
    /// the loss's `reach` of them (SSIM's window half-width): no other pixel enters the loss or its gradient,
    /// so the steps are the same as with the whole image drawn.
    pub fn with_mask(mut self, mask: Vec<bool>, reach: u32) -> Self {
        let (w, h) = (self.camera.intrinsics.width, self.camera.intrinsics.height);
        self.tiles = Some(TileMask::around(&mask, w, h, reach));
        self.mask = Some(mask);
        self
    }
}

/// What [`optimize_views`] did.
#[derive(Clone, Debug, Default)]
pub struct Optimized {
    /// Total loss of the last iteration that ran (NaN when none did).
    pub last_loss: f32,
    /// The rows any step moved.
    pub changed: Vec<bool>,
    /// Renders or backward passes that failed; their iterations were skipped.
    pub failures: Vec<SplatError>,
}

/// Runs `iterations` Adam steps over `views` in turn on the scene's parameters and moments, stamping the
/// rows each step moves and preparing the renderer's copy after each. `frozen` rows keep still.
pub fn optimize_views(
    scene: &mut SplatScene,
    views: &[View],
    iterations: u32,
    frozen: Option<&[bool]>,
    renderer: &dyn SplatBackend,
    config: &Config,
) -> Optimized {
    optimize_views_gathering(scene, views, 0..iterations as usize, frozen, renderer, config, None)
}

/// [`optimize_views`] over the steps `steps` (step i optimizes against view i mod the count, so that a run
/// cut into parts cycles the views as one run does), adding each step's position gradients to `stats` when
/// given (see [`crate::optim::split`]). Gathering reads the gradients on the host, so a backend's
/// [`dgsg_components::splat::DeviceAdam`] is not used for those steps: the same steps on every backend.
pub fn optimize_views_gathering(
    scene: &mut SplatScene,
    views: &[View],
    steps: std::ops::Range<usize>,
    frozen: Option<&[bool]>,
    renderer: &dyn SplatBackend,
    config: &Config,
    mut stats: Option<&mut SplitStats>,
) -> Optimized {
    let options = config.raster.options();
    let mut out = Optimized { last_loss: f32::NAN, changed: vec![false; scene.len()], failures: Vec::new() };
    if views.is_empty() {
        return out;
    }
    // The pixels each view's loss counts, for the split statistic (fixed per view).
    let loss_pixels: Vec<usize> = if stats.is_some() {
        views.iter().map(|v| v.mask.as_ref().map_or(v.color.len(), |m| m.iter().filter(|&&c| c).count())).collect()
    } else {
        Vec::new()
    };
    for it in steps {
        let at = it % views.len();
        let view = &views[at];
        let subset = view.rows.as_deref().map_or(Subset::All, Subset::Rows);
        let rendered = match &view.tiles {
            Some(tiles) => renderer.render_tiles(scene, subset, &view.camera, &options, tiles),
            None => renderer.render(scene, subset, &view.camera, &options),
        };
        let rendered = match rendered {
            Ok(r) => r,
            Err(e) => {
                out.failures.push(e);
                continue;
            }
        };
        let target = TargetView {
            color: &view.color,
            depth: Some(view.depth),
            mask: view.mask.as_deref(),
            intrinsics: view.camera.intrinsics,
        };
        let loss = total_loss(&rendered.images, &target, &scene.params().log_scales, &config.loss);
        let (v_images, v_log_scales) = (&loss.v_images, &loss.v_log_scales);
        let moved = match (renderer.device_adam(), stats.as_deref_mut()) {
            (Some(device), None) => {
                device.backward_adam(scene, &rendered, v_images, v_log_scales, &config.optim, frozen)
            }
            (_, gathering) => host_gradients(scene, &rendered, v_images, v_log_scales, renderer, frozen).map(|grads| {
                if let Some(stats) = gathering {
                    stats.add(&grads, scene.params(), &view.camera, loss_pixels[at]);
                }
                adam_on_host(scene, &grads, &config.optim, frozen)
            }),
        };
        let rows = match moved {
            Ok(rows) => rows,
            Err(e) => {
                out.failures.push(e);
                continue;
            }
        };
        for &r in &rows {
            out.changed[r as usize] = true;
        }
        if let Err(e) = renderer.prepare(scene) {
            out.failures.push(e);
        }
        out.last_loss = loss.terms.total;
    }
    out
}

/// The host's side of [`dgsg_components::splat::DeviceAdam`]'s contract, which a backend may run instead:
/// `renderer`'s backward with the gradients read back, `v_log_scales` added, then Adam on the scene's
/// parameters and moments; stamps and returns the rows that moved, in ascending order.
pub fn backward_then_adam(
    scene: &mut SplatScene,
    rendered: &Rendered,
    v_images: &ImageGrads,
    v_log_scales: &[[f32; 3]],
    renderer: &dyn SplatBackend,
    optim: &OptimConfig,
    frozen: Option<&[bool]>,
) -> Result<Vec<u32>, SplatError> {
    let grads = host_gradients(scene, rendered, v_images, v_log_scales, renderer, frozen)?;
    Ok(adam_on_host(scene, &grads, optim, frozen))
}

/// `renderer`'s backward with the gradients read back, plus the loss's own gradient of the log-scales; with
/// `frozen`, only the free rows' (Adam takes no step on the others, and the split statistic skips them).
fn host_gradients(
    scene: &SplatScene,
    rendered: &Rendered,
    v_images: &ImageGrads,
    v_log_scales: &[[f32; 3]],
    renderer: &dyn SplatBackend,
    frozen: Option<&[bool]>,
) -> Result<GaussianGrads, SplatError> {
    let mut grads = match frozen {
        Some(frozen) => renderer.backward_free(scene, rendered, v_images, frozen)?,
        None => renderer.backward(scene, rendered, v_images)?.gaussians,
    };
    grads.add_log_scales(v_log_scales);
    Ok(grads)
}

/// Adam on the scene's parameters and moments; stamps and returns the rows that moved, ascending.
fn adam_on_host(
    scene: &mut SplatScene,
    grads: &GaussianGrads,
    optim: &OptimConfig,
    frozen: Option<&[bool]>,
) -> Vec<u32> {
    let (params, moments) = scene.params_and_moments_mut();
    let moved = adam::step(moments, params, grads, optim, frozen);
    let rows: Vec<u32> = (0..moved.len() as u32).filter(|&r| moved[r as usize]).collect();
    scene.mark_changed(rows.iter().copied());
    rows
}

/// The Optimize stage's system: on a keyframe, multi-view Adam on the scene, then pruning (despawns, which
/// the extract mirrors) and the write-back of the rows that moved.
#[allow(clippy::too_many_arguments)]
pub fn optimize_map(
    mut commands: Commands,
    config: Res<Config>,
    current: Res<CurrentFrame>,
    mut state: ResMut<KeyframeState>,
    mut scene: ResMut<SplatScene>,
    renderer: Res<SplatRenderer>,
    mut failures: ResMut<RenderFailures>,
    keyframes: Query<(&Keyframe, &KeyframeImages)>,
    mut gaussians: Query<&mut Gaussian>,
) {
    let Some(frame) = current.frame.as_ref() else { return };
    let Some(pose) = frame.world_from_camera else { return };
    if !is_keyframe(&config.keyframe, frame.index, &pose, state.last.as_ref()) {
        return;
    }
    state.last = Some((frame.index, pose));
    commands.spawn((
        Keyframe { frame_index: frame.index, world_from_camera: pose, intrinsics: frame.intrinsics },
        KeyframeImages { color: frame.color.clone(), depth: frame.depth.clone() },
    ));
    if scene.is_empty() {
        return;
    }
    // The new keyframe first, then up to δm earlier ones.
    let earlier: Vec<_> = keyframes.iter().collect();
    let sampled = sample_indices(earlier.len(), config.keyframe.window as usize, frame.index as u64);
    let mut views = vec![View::new(frame.intrinsics, pose, &frame.color, &frame.depth)];
    views.extend(sampled.iter().map(|&i| {
        let (k, images) = earlier[i];
        View::new(k.intrinsics, k.world_from_camera, &images.color, &images.depth)
    }));
    let optimized = optimize_views(&mut scene, &views, config.keyframe.iterations, None, renderer.0.as_ref(), &config);
    for e in &optimized.failures {
        failures.record("optimize", renderer.0.name(), e);
    }
    state.last_loss = optimized.last_loss;
    state.updates += 1;

    // Prune; write back only what moved and stays.
    let params = scene.params();
    for (row, moved) in optimized.changed.iter().enumerate() {
        let entity = scene.entity(row as u32);
        if !keeps(params, row, &config.optim) {
            // The seeding voxel keeps its link to the despawned entity, so it is not seeded again: the
            // optimizer decided that this surface element is not needed.
            commands.entity(entity).despawn();
            continue;
        }
        if !moved {
            continue;
        }
        if let Ok(mut gaussian) = gaussians.get_mut(entity) {
            *gaussian = Gaussian::from_row(&scene.gaussian(row as u32));
        }
    }
}
