//! Optimize: the keyframe policy and multi-view optimization of the Gaussian map (paper Sec. III-C).
//!
//! A frame becomes a keyframe every δn frames, or when the camera moved more than the translation or
//! rotation threshold since the last keyframe. Each keyframe update runs `keyframe.iterations` Adam steps
//! on the paper's total loss, cycling over the new keyframe and up to δm earlier keyframes sampled with a
//! seeded shuffle; then prunes nearly transparent and oversized Gaussians. The map is packed into
//! contiguous arrays once per update and written back once.

use bevy_ecs::prelude::*;
use dgsg_components::backend::SplatRenderer;
use dgsg_components::config::KeyframeConfig;
use dgsg_components::gaussian::{AdamMoments, Frozen, LogScale, Mean, OpacityLogit, Rotation, Sh0};
use dgsg_components::image::{ColorImage, DepthImage};
use dgsg_components::keyframe::{Keyframe, KeyframeImages, KeyframeState};
use dgsg_components::splat::{GaussianParams, RenderOptions, SplatBackend, SplatCamera};
use dgsg_components::{Config, CurrentFrame, Intrinsics};
use glam::{Affine3A, Quat, Vec3};

use crate::loss::total::{TargetView, total_loss};
use crate::optim::adam::GaussianAdam;
use crate::optim::prune::kept_indices;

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
    let mut state = seed;
    let mut next = || {
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    };
    for i in (1..n).rev() {
        order.swap(i, (next() % (i as u64 + 1)) as usize);
    }
    order.truncate(count);
    order
}

/// A view to optimize against.
pub struct View<'a> {
    pub camera: SplatCamera,
    pub color: Vec<[f32; 3]>,
    pub depth: &'a [f32],
}

impl<'a> View<'a> {
    pub fn new(intrinsics: Intrinsics, world_from_camera: Affine3A, color: &ColorImage, depth: &'a DepthImage) -> Self {
        Self {
            camera: SplatCamera { intrinsics, world_from_camera },
            color: color.pixels.iter().map(|p| p.map(|c| c as f32 / 255.0)).collect(),
            depth: &depth.pixels,
        }
    }
}

/// Runs `iterations` Adam steps over `views` in turn. `frozen` Gaussians keep still. Returns the total loss
/// of the last iteration.
pub fn optimize_views(
    params: &mut GaussianParams,
    adam: &mut GaussianAdam,
    views: &[View],
    iterations: u32,
    frozen: Option<&[bool]>,
    renderer: &dyn SplatBackend,
    config: &Config,
) -> f32 {
    let options = RenderOptions::default();
    let mut last = f32::NAN;
    for it in 0..iterations as usize {
        let view = &views[it % views.len()];
        let Ok(rendered) = renderer.render(params, None, &view.camera, &options) else { return last };
        let target = TargetView { color: &view.color, depth: Some(view.depth), mask: None, intrinsics: view.camera.intrinsics };
        let loss = total_loss(&rendered.images, &target, &params.log_scales, &config.loss);
        let Ok(mut grads) = renderer.backward(params, &rendered, &loss.v_images) else { return last };
        for (g, s) in grads.gaussians.v_log_scales.iter_mut().zip(&loss.v_log_scales) {
            for c in 0..3 {
                g[c] += s[c];
            }
        }
        adam.step(params, &grads.gaussians, &config.optim, frozen);
        last = loss.terms.total;
    }
    last
}

type GaussianItem<'a> = (
    Entity,
    &'a mut Mean,
    &'a mut LogScale,
    &'a mut Rotation,
    &'a mut Sh0,
    &'a mut OpacityLogit,
    Option<&'a mut AdamMoments>,
    Has<Frozen>,
);

/// The Optimize stage's system.
#[allow(clippy::too_many_arguments)]
pub fn optimize_map(
    mut commands: Commands,
    config: Res<Config>,
    current: Res<CurrentFrame>,
    mut state: ResMut<KeyframeState>,
    renderer: Option<Res<SplatRenderer>>,
    keyframes: Query<(&Keyframe, &KeyframeImages)>,
    mut gaussians: Query<GaussianItem>,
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
    // The new keyframe first, then up to δm earlier ones.
    let earlier: Vec<_> = keyframes.iter().collect();
    let sampled = sample_indices(earlier.len(), config.keyframe.window as usize, frame.index as u64);
    let mut views = vec![View::new(frame.intrinsics, pose, &frame.color, &frame.depth)];
    views.extend(sampled.iter().map(|&i| {
        let (k, images) = earlier[i];
        View::new(k.intrinsics, k.world_from_camera, &images.color, &images.depth)
    }));

    // Pack.
    let n = gaussians.iter().len();
    if n == 0 {
        return;
    }
    let mut entities = Vec::with_capacity(n);
    let mut params = GaussianParams::with_capacity(n);
    let mut adam = GaussianAdam::new(n);
    let mut frozen = Vec::with_capacity(n);
    for (row, (entity, mean, scale, rotation, sh0, opacity, moments, is_frozen)) in gaussians.iter().enumerate() {
        entities.push(entity);
        crate::pack::push_gaussian(&mut params, mean, scale, rotation, sh0, opacity);
        frozen.push(is_frozen);
        if let Some(m) = moments {
            unpack_moments(&mut adam, row, m);
        }
    }
    let cpu = crate::splat::CpuSplat;
    let renderer: &dyn SplatBackend = match renderer.as_deref() {
        Some(r) => r.0.as_ref(),
        None => &cpu,
    };
    let any_frozen = frozen.iter().any(|f| *f);
    state.last_loss =
        optimize_views(&mut params, &mut adam, &views, config.keyframe.iterations, any_frozen.then_some(&frozen[..]), renderer, &config);
    state.updates += 1;

    // Prune, then write back once.
    let kept = kept_indices(&params, &config.optim);
    let mut keep = vec![false; n];
    for &i in &kept {
        keep[i as usize] = true;
    }
    for (row, item) in gaussians.iter_mut().enumerate() {
        let (entity, mut mean, mut scale, mut rotation, mut sh0, mut opacity, moments, _) = item;
        debug_assert_eq!(entity, entities[row]);
        if !keep[row] {
            // The seeding voxel keeps its link to the despawned entity, so it is not seeded again: the
            // optimizer decided that this surface element is not needed.
            commands.entity(entity).despawn();
            continue;
        }
        mean.0 = Vec3::from(params.means[row]);
        scale.0 = Vec3::from(params.log_scales[row]);
        let [w, x, y, z] = params.rotations[row];
        rotation.0 = Quat::from_xyzw(x, y, z, w);
        sh0.0 = Vec3::from(params.sh0[row]);
        opacity.0 = params.opacity_logits[row];
        let packed = pack_moments(&adam, row);
        match moments {
            Some(mut m) => *m = packed,
            None => {
                commands.entity(entity).insert(packed);
            }
        }
    }
}

/// Moments of Gaussian `row` from the SoA state, in `AdamMoments` order: mean, log-scale, rotation, sh0,
/// opacity.
fn pack_moments(adam: &GaussianAdam, row: usize) -> AdamMoments {
    let flat = |g: &dgsg_components::splat::GaussianGrads| {
        let mut out = [0.0f32; 14];
        out[0..3].copy_from_slice(&g.v_means[row]);
        out[3..6].copy_from_slice(&g.v_log_scales[row]);
        out[6..10].copy_from_slice(&g.v_rotations[row]);
        out[10..13].copy_from_slice(&g.v_sh0[row]);
        out[13] = g.v_opacity_logits[row];
        out
    };
    AdamMoments { first: flat(&adam.first), second: flat(&adam.second), steps: adam.steps[row] }
}

fn unpack_moments(adam: &mut GaussianAdam, row: usize, m: &AdamMoments) {
    let fill = |g: &mut dgsg_components::splat::GaussianGrads, v: &[f32; 14]| {
        g.v_means[row].copy_from_slice(&v[0..3]);
        g.v_log_scales[row].copy_from_slice(&v[3..6]);
        g.v_rotations[row].copy_from_slice(&v[6..10]);
        g.v_sh0[row].copy_from_slice(&v[10..13]);
        g.v_opacity_logits[row] = v[13];
    };
    fill(&mut adam.first, &m.first);
    fill(&mut adam.second, &m.second);
    adam.steps[row] = m.steps;
}
