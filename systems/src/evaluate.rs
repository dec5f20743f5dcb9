//! Evaluation helpers: the held-out views of a mapping session, and image metrics of the map rendered at
//! given views (PSNR, SSIM with the loss's 11-tap Gaussian window).

use bevy_ecs::prelude::*;
use dgsg_components::image::{ColorImage, LabelImage};
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{RenderOptions, SplatBackend, SplatCamera, Subset};
use dgsg_components::{Config, CurrentFrame};
use rayon::prelude::*;

/// A view with its ground-truth colour (and instance ids, where the source has them and a metric reads
/// them: a revisit's held-out views, split into what changed and what did not).
#[derive(Clone, Debug)]
pub struct EvalView {
    pub frame_index: usize,
    pub camera: SplatCamera,
    pub color: ColorImage,
    pub gt_instances: Option<LabelImage>,
}

/// The held-out frames of the mapping session(s), kept for the end-of-run reconstruction metrics.
#[derive(Resource, Default, Debug)]
pub struct HeldOutViews(pub Vec<EvalView>);

/// Keeps the current frame when it is held out. Runs in the mapping schedule only.
pub fn keep_held_out_view(config: Res<Config>, current: Res<CurrentFrame>, mut views: ResMut<HeldOutViews>) {
    let Some(frame) = current.frame.as_ref() else { return };
    let Some(world_from_camera) = frame.world_from_camera else { return };
    if config.keyframe.is_held_out(frame.index) {
        views.0.push(EvalView {
            frame_index: frame.index,
            camera: SplatCamera { intrinsics: frame.intrinsics, world_from_camera },
            color: frame.color.clone(),
            gt_instances: None,
        });
    }
}

/// A revisit's held-out frames (at their recorded poses) and the map as it was when the revisit began, so
/// that the update is scored on views it never used: before (the map it came back to) and after.
#[derive(Resource, Default, Debug)]
pub struct RevisitHeldOut {
    pub session: Option<u32>,
    pub views: Vec<EvalView>,
    /// The Gaussians at the revisit's first frame.
    pub before: Option<SplatScene>,
}

/// Keeps a revisit's held-out frames, and the map at its first frame. Runs in the revisit schedule only.
pub fn keep_revisit_held_out_view(
    config: Res<Config>,
    status: Res<dgsg_components::frame::FeedStatus>,
    current: Res<CurrentFrame>,
    scene: Res<SplatScene>,
    mut held: ResMut<RevisitHeldOut>,
) {
    let Some(frame) = current.frame.as_ref() else { return };
    if held.session != Some(status.session()) {
        held.session = Some(status.session());
        held.views.clear();
        held.before = Some(SplatScene::from_params(scene.params().clone()));
    }
    let Some(world_from_camera) = frame.world_from_camera else { return };
    if config.keyframe.is_held_out(frame.index) {
        held.views.push(EvalView {
            frame_index: frame.index,
            camera: SplatCamera { intrinsics: frame.intrinsics, world_from_camera },
            color: frame.color.clone(),
            gt_instances: frame.gt_instances.clone(),
        });
    }
}

/// PSNR in dB of a render (clamped to [0, 1], as it would be displayed) against 8-bit ground truth.
pub fn psnr(rendered: &[[f32; 3]], target: &ColorImage) -> f64 {
    let mse = rendered.iter().zip(&target.pixels).map(|(r, t)| squared_error(r, t)).sum::<f64>()
        / (3 * rendered.len().max(1)) as f64;
    psnr_of_mse(mse)
}

/// The squared error of a rendered pixel (clamped to [0, 1], as displayed) against an 8-bit one, summed over
/// the channels.
fn squared_error(rendered: &[f32; 3], target: &[u8; 3]) -> f64 {
    (0..3).map(|c| (rendered[c].clamp(0.0, 1.0) as f64 - target[c] as f64 / 255.0).powi(2)).sum()
}

/// PSNR in dB of a mean squared error on [0, 1] values. A perfect render would give +∞; 100 dB stands for it
/// so that means stay finite.
fn psnr_of_mse(mse: f64) -> f64 {
    if mse <= 1e-10 { 100.0 } else { 10.0 * (1.0 / mse).log10() }
}

/// The map rendered at each of `views`, clamped to [0, 1] as it would be displayed (`None` where the
/// renderer failed, with a warning).
pub fn render_views(
    scene: &SplatScene,
    views: &[EvalView],
    renderer: &dyn SplatBackend,
    options: &RenderOptions,
) -> Vec<Option<Vec<[f32; 3]>>> {
    views
        .par_iter()
        .map(|view| match renderer.render(scene, Subset::All, &view.camera, options) {
            Ok(out) => Some(out.images.color.iter().map(|c| c.map(|v| v.clamp(0.0, 1.0))).collect()),
            Err(e) => {
                tracing::warn!(
                    "frame {}: renderer {} failed ({e}); the view scores 0",
                    view.frame_index,
                    renderer.name()
                );
                None
            }
        })
        .collect()
}

/// Mean PSNR and SSIM of `renders` against their views (a failed render scores 0); 0 views: `None`.
pub fn score_renders(renders: &[Option<Vec<[f32; 3]>>], views: &[EvalView]) -> Option<(f64, f64)> {
    if views.is_empty() {
        return None;
    }
    let scores: Vec<(f64, f64)> = renders
        .par_iter()
        .zip(views)
        .map(|(render, view)| {
            let Some(render) = render else { return (0.0, 0.0) };
            let target: Vec<[f32; 3]> = view.color.pixels.iter().map(|p| p.map(|c| c as f32 / 255.0)).collect();
            let (ssim, _) = crate::loss::ssim::ssim(render, &target, view.color.width, view.color.height, None);
            (psnr(render, &view.color), ssim as f64)
        })
        .collect();
    let n = scores.len() as f64;
    Some((scores.iter().map(|s| s.0).sum::<f64>() / n, scores.iter().map(|s| s.1).sum::<f64>() / n))
}

/// PSNR in dB over the pixels `masks` select in every view, their squared errors pooled (one MSE over all
/// of them, so that a view where the region is a few pixels weighs as little as it covers); `None` when no
/// pixel is selected or a render failed.
pub fn masked_psnr(renders: &[Option<Vec<[f32; 3]>>], views: &[EvalView], masks: &[Vec<bool>]) -> Option<f64> {
    let (mut sum, mut count) = (0.0f64, 0usize);
    for ((render, view), mask) in renders.iter().zip(views).zip(masks) {
        let render = render.as_ref()?;
        for ((r, t), _) in render.iter().zip(&view.color.pixels).zip(mask).filter(|(_, m)| **m) {
            sum += squared_error(r, t);
            count += 3;
        }
    }
    if count == 0 {
        return None;
    }
    Some(psnr_of_mse(sum / count as f64))
}

/// Mean PSNR and SSIM of the map rendered at `views` (0 views: `None`).
pub fn view_metrics(
    scene: &SplatScene,
    views: &[EvalView],
    renderer: &dyn SplatBackend,
    options: &RenderOptions,
) -> Option<(f64, f64)> {
    score_renders(&render_views(scene, views, renderer, options), views)
}
