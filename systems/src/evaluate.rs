//! Evaluation helpers: the held-out views of a mapping session, and image metrics of the map rendered at
//! given views (PSNR, SSIM with the loss's 11-tap Gaussian window, the depth's L1 error).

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
    /// The measured depth, metres, row-major (0 where there is none); empty where the view has none.
    pub depth: Vec<f32>,
    pub gt_instances: Option<LabelImage>,
}

/// The map rendered at one view: its colour clamped to [0, 1] as it would be displayed, and its depth as the
/// mapping loss reads it, D/A where the accumulated alpha exceeds one half and 0 elsewhere
/// (`loss::depth::depth_over_alpha`; empty for a view without a measured depth).
#[derive(Clone, Debug)]
pub struct ViewRender {
    pub color: Vec<[f32; 3]>,
    pub depth: Vec<f32>,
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
            depth: frame.depth.pixels.clone(),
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
            depth: frame.depth.pixels.clone(),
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

/// The map rendered at each of `views` (`None` where the renderer failed, with a warning); the depth only for
/// the views that carry a measured one (empty otherwise: nothing would score it).
pub fn render_views(
    scene: &SplatScene,
    views: &[EvalView],
    renderer: &dyn SplatBackend,
    options: &RenderOptions,
) -> Vec<Option<ViewRender>> {
    views
        .par_iter()
        .map(|view| match renderer.render(scene, Subset::All, &view.camera, options) {
            Ok(out) => Some(ViewRender {
                color: out.images.color.iter().map(|c| c.map(|v| v.clamp(0.0, 1.0))).collect(),
                depth: if view.depth.is_empty() {
                    Vec::new()
                } else {
                    crate::loss::depth::depth_over_alpha(&out.images)
                },
            }),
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

/// The mean absolute error in centimetres of the rendered depth against the measured, over the pixels of
/// all views that have both (SplaTAM's "Depth L1", pooled over pixels), and the share of the measured
/// pixels that have a rendered depth; `None` when no view has a measured pixel or a render failed.
pub fn depth_l1_cm(renders: &[Option<ViewRender>], views: &[EvalView]) -> Option<(f64, f64)> {
    let (mut sum, mut both, mut measured) = (0.0f64, 0usize, 0usize);
    for (render, view) in renders.iter().zip(views) {
        let render = render.as_ref()?;
        for (&rendered, &observed) in render.depth.iter().zip(&view.depth) {
            if !crate::loss::depth::valid_depth(observed) {
                continue;
            }
            measured += 1;
            if rendered > 0.0 {
                sum += (rendered as f64 - observed as f64).abs();
                both += 1;
            }
        }
    }
    (both > 0).then(|| (100.0 * sum / both as f64, both as f64 / measured as f64))
}

/// Mean PSNR and SSIM of `renders` against their views (a failed render scores 0); 0 views: `None`.
pub fn score_renders(renders: &[Option<ViewRender>], views: &[EvalView]) -> Option<(f64, f64)> {
    if views.is_empty() {
        return None;
    }
    let scores: Vec<(f64, f64)> = renders
        .par_iter()
        .zip(views)
        .map(|(render, view)| {
            let Some(render) = render else { return (0.0, 0.0) };
            let target: Vec<[f32; 3]> = view.color.pixels.iter().map(|p| p.map(|c| c as f32 / 255.0)).collect();
            let (ssim, _) = crate::loss::ssim::ssim(&render.color, &target, view.color.width, view.color.height, None);
            (psnr(&render.color, &view.color), ssim as f64)
        })
        .collect();
    let n = scores.len() as f64;
    Some((scores.iter().map(|s| s.0).sum::<f64>() / n, scores.iter().map(|s| s.1).sum::<f64>() / n))
}

/// PSNR in dB over the pixels `masks` select in every view, their squared errors pooled (one MSE over all
/// of them, so that a view where the region is a few pixels weighs as little as it covers); `None` when no
/// pixel is selected or a render failed.
pub fn masked_psnr(renders: &[Option<ViewRender>], views: &[EvalView], masks: &[Vec<bool>]) -> Option<f64> {
    let (mut sum, mut count) = (0.0f64, 0usize);
    for ((render, view), mask) in renders.iter().zip(views).zip(masks) {
        let render = render.as_ref()?;
        for ((r, t), _) in render.color.iter().zip(&view.color.pixels).zip(mask).filter(|(_, m)| **m) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use dgsg_components::Intrinsics;

    fn view(depth: Vec<f32>) -> EvalView {
        let intrinsics = Intrinsics { width: 2, height: 2, fx: 2.0, fy: 2.0, cx: 1.0, cy: 1.0 };
        EvalView {
            frame_index: 0,
            camera: SplatCamera { intrinsics, world_from_camera: glam::Affine3A::IDENTITY },
            color: ColorImage { width: 2, height: 2, pixels: vec![[0; 3]; 4] },
            depth,
            gt_instances: None,
        }
    }

    #[test]
    fn the_depth_error_pools_the_pixels_that_have_both_depths() {
        // View 1: errors of 1 and 3 cm, a pixel without a measurement, one without a rendered depth.
        // View 2: one exact pixel. Pooled: (1 + 3 + 0) / 3 cm, over 3 of the 4 measured pixels.
        let views = [view(vec![2.0, 2.0, 0.0, 1.5]), view(vec![1.0, 0.0, 0.0, 0.0])];
        let render = |depth: Vec<f32>| Some(ViewRender { color: vec![[0.0; 3]; 4], depth });
        let renders = [render(vec![2.01, 1.97, 1.0, 0.0]), render(vec![1.0, 0.0, 0.0, 0.0])];
        let (l1, covered) = depth_l1_cm(&renders, &views).unwrap();
        assert!((l1 - 4.0 / 3.0).abs() < 1e-4, "{l1}");
        assert!((covered - 0.75).abs() < 1e-9, "{covered}");
        // A failed render, or nothing to compare: no figure.
        assert_eq!(depth_l1_cm(&[renders[0].clone(), None], &views), None);
        assert_eq!(depth_l1_cm(&renders[..1], &[view(vec![0.0; 4])]), None);
    }
}
