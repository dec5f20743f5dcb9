//! Gaussian pose refinement (paper Sec. III-E): the map frozen, only the camera pose optimized with the masked
//! RGB-D loss, the pose of minimum loss kept.
//!
//! Loss at a pose P, over the mask M = {rendered depth > 0, observed depth > 0, accumulated alpha > λ8}:
//!   L(P) = 1/|M| Σ_M ( ‖Ĉ − C‖₁ + λ9 |D̂ − D| ),
//! Ĉ, D̂ the render at P, C, D the frame (colour in [0, 1], depth in metres). The mask is a constant of each
//! step (no gradient flows through alpha), as in the paper.
//!
//! Beyond the paper, all optional (`[reloc]`):
//! - an image pyramid, coarsest first: the coarse levels are cheap and see a smoother loss, so they carry the
//!   pose most of the way, and each level starts from the previous level's best pose;
//! - an early stop per level once the loss stops improving;
//! - pixels whose depth residual exceeds `outlier_factor` × the median residual leave the mask: what changed
//!   since the map was made (a removed mug, a moved chair) must not pull the pose.
//! - D̂ is the rendered depth divided by the accumulated alpha (`depth_over_alpha`): the sum Σ wᵢzᵢ is short by
//!   the (1 − alpha) share, up to 2 % at the mask's alpha of 0.98, and that pulls the pose towards the wall.
//!   The gradient then reaches alpha too (∂(D/A)/∂A = −D/A²), the mask itself staying constant.

use dgsg_components::config::RelocConfig;
use dgsg_components::frame::Intrinsics;
use dgsg_components::image::{ColorImage, DepthImage};
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{ImageGrads, RasterSettings, SplatBackend, SplatCamera, SplatError, Subset};
use glam::{Affine3A, Vec3A};
use rayon::prelude::*;

use super::icp;
use crate::optim::adam::PoseAdam;

/// The refinement's parameters (from `[reloc]`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RefineSettings {
    pub iterations: u32,
    pub silhouette: f32,
    pub lambda_depth: f32,
    pub lr_translation: f32,
    pub lr_rotation: f32,
    pub pyramid_levels: u32,
    pub early_stop_patience: u32,
    pub early_stop_tolerance: f32,
    pub geometric_rounds: u32,
    pub outlier_factor: f32,
    pub depth_over_alpha: bool,
}

impl From<&RelocConfig> for RefineSettings {
    fn from(c: &RelocConfig) -> Self {
        Self {
            iterations: c.iterations,
            silhouette: c.silhouette,
            lambda_depth: c.lambda_depth,
            lr_translation: c.lr_translation,
            lr_rotation: c.lr_rotation,
            pyramid_levels: c.pyramid_levels,
            early_stop_patience: c.early_stop_patience,
            early_stop_tolerance: c.early_stop_tolerance,
            geometric_rounds: c.geometric_rounds,
            outlier_factor: c.outlier_factor,
            depth_over_alpha: c.depth_over_alpha,
        }
    }
}

impl RefineSettings {
    /// The paper's procedure alone: full resolution, every iteration, no outlier rejection.
    pub fn paper(c: &RelocConfig) -> Self {
        Self {
            pyramid_levels: 1,
            early_stop_patience: 0,
            geometric_rounds: 0,
            outlier_factor: 0.0,
            depth_over_alpha: false,
            ..Self::from(c)
        }
    }
}

/// One pyramid level of the observed frame: colour as f32 in [0, 1], depth in metres (0 invalid).
#[derive(Clone, Debug)]
pub struct Level {
    pub intrinsics: Intrinsics,
    pub color: Vec<[f32; 3]>,
    pub depth: Vec<f32>,
}

impl Level {
    pub fn from_frame(intrinsics: Intrinsics, color: &ColorImage, depth: &DepthImage) -> Self {
        Self {
            intrinsics,
            color: color.pixels.iter().map(|c| c.map(|v| v as f32 / 255.0)).collect(),
            depth: depth.pixels.clone(),
        }
    }

    /// Half the resolution: 2×2 box filter on colour, the mean of the valid depths of each 2×2 block (invalid
    /// where none is). Odd last rows and columns are dropped, so that pixel U covers full pixels 2U and 2U + 1
    /// and the intrinsics halve exactly (pixel centres at +0.5 map to (2U + 1)/2 = U + 0.5).
    pub fn half(&self) -> Self {
        let (w, h) = (self.intrinsics.width as usize, self.intrinsics.height as usize);
        let (hw, hh) = (w / 2, h / 2);
        let mut color = Vec::with_capacity(hw * hh);
        let mut depth = Vec::with_capacity(hw * hh);
        for y in 0..hh {
            for x in 0..hw {
                let at = [
                    (2 * y) * w + 2 * x,
                    (2 * y) * w + 2 * x + 1,
                    (2 * y + 1) * w + 2 * x,
                    (2 * y + 1) * w + 2 * x + 1,
                ];
                let mut c = [0.0f32; 3];
                let (mut d, mut n) = (0.0f32, 0u32);
                for i in at {
                    for (sum, v) in c.iter_mut().zip(self.color[i]) {
                        *sum += 0.25 * v;
                    }
                    if self.depth[i] > 0.0 {
                        d += self.depth[i];
                        n += 1;
                    }
                }
                color.push(c);
                depth.push(if n > 0 { d / n as f32 } else { 0.0 });
            }
        }
        let k = self.intrinsics;
        let intrinsics = Intrinsics {
            width: hw as u32,
            height: hh as u32,
            fx: k.fx * 0.5,
            fy: k.fy * 0.5,
            cx: k.cx * 0.5,
            cy: k.cy * 0.5,
        };
        Self { intrinsics, color, depth }
    }
}

/// The frame at each pyramid level, finest first; levels that would be smaller than 16×12 pixels are not made.
pub fn pyramid(intrinsics: Intrinsics, color: &ColorImage, depth: &DepthImage, levels: u32) -> Vec<Level> {
    let mut out = vec![Level::from_frame(intrinsics, color, depth)];
    while out.len() < levels as usize {
        let last = out.last().expect("one level at least");
        // 16×12: one tile wide, and still a few hundred pixels for six unknowns.
        if last.intrinsics.width / 2 < 16 || last.intrinsics.height / 2 < 12 {
            break;
        }
        out.push(last.half());
    }
    out
}

/// The masked loss of one render and its gradients with respect to the images.
#[derive(Clone, Debug)]
pub struct MaskedLoss {
    pub loss: f32,
    /// Pixels in the mask (after outlier rejection).
    pub pixels: usize,
    /// The frame's own variation inside the mask: the same loss against the mask's mean colour and depth
    /// instead of the render. A render at an unrelated pose scores about as badly as that mean (or worse),
    /// one at the right pose far better, whatever the room's texture, so `loss / contrast` is comparable
    /// across scenes where the loss itself is not.
    pub contrast: f32,
    pub grads: ImageGrads,
}

/// The paper's masked L1 loss of a render against the frame at the same level, and its image gradients.
pub fn masked_loss(
    rendered_color: &[[f32; 3]],
    rendered_depth: &[f32],
    rendered_alpha: &[f32],
    level: &Level,
    settings: &RefineSettings,
) -> MaskedLoss {
    let n = level.depth.len();
    let in_mask = |i: usize| rendered_depth[i] > 0.0 && level.depth[i] > 0.0 && rendered_alpha[i] > settings.silhouette;
    // The depth the frame is compared with; in the mask alpha exceeds λ8 > 0, so the division is safe.
    let depth_at = |i: usize| {
        if settings.depth_over_alpha { rendered_depth[i] / rendered_alpha[i] } else { rendered_depth[i] }
    };
    let mut cutoff = f32::INFINITY;
    if settings.outlier_factor > 0.0 {
        let mut residuals: Vec<f32> =
            (0..n).filter(|&i| in_mask(i)).map(|i| (depth_at(i) - level.depth[i]).abs()).collect();
        if !residuals.is_empty() {
            // The lower median: of two residuals it is the smaller, so one outlier beside one inlier still goes.
            let mid = (residuals.len() - 1) / 2;
            let (_, median, _) = residuals.select_nth_unstable_by(mid, f32::total_cmp);
            // A floor of 1 cm: on a perfectly aligned, noise-free frame the median is ~0 and would reject
            // every pixel that is not exact.
            cutoff = settings.outlier_factor * median.max(0.01);
        }
    }
    let mut grads = ImageGrads::zeros(level.intrinsics.width, level.intrinsics.height);
    let (mut sum, mut pixels) = (0.0f64, 0usize);
    let mut kept: Vec<u32> = Vec::new();
    for i in 0..n {
        if !in_mask(i) {
            continue;
        }
        let dd = depth_at(i) - level.depth[i];
        if dd.abs() > cutoff {
            continue;
        }
        pixels += 1;
        kept.push(i as u32);
        let mut term = settings.lambda_depth * dd.abs();
        for (ch, (rendered, observed)) in rendered_color[i].iter().zip(level.color[i]).enumerate() {
            let dc = rendered - observed;
            term += dc.abs();
            grads.v_color[i][ch] = sign(dc);
        }
        let v_depth_at = settings.lambda_depth * sign(dd);
        if settings.depth_over_alpha {
            (grads.v_depth[i], grads.v_alpha[i]) =
                crate::loss::depth::over_alpha_chain(v_depth_at, rendered_depth[i], rendered_alpha[i]);
        } else {
            grads.v_depth[i] = v_depth_at;
        }
        sum += term as f64;
    }
    if pixels == 0 {
        return MaskedLoss { loss: f32::INFINITY, pixels, contrast: 0.0, grads };
    }
    let scale = 1.0 / pixels as f32;
    grads.v_color.par_iter_mut().for_each(|c| *c = c.map(|v| v * scale));
    grads.v_depth.par_iter_mut().for_each(|d| *d *= scale);
    grads.v_alpha.par_iter_mut().for_each(|a| *a *= scale);
    let contrast = frame_contrast(level, &kept, settings.lambda_depth);
    MaskedLoss { loss: (sum / pixels as f64) as f32, pixels, contrast, grads }
}

/// The masked loss of the frame's pixels `kept` against their own mean colour and depth (see
/// [`MaskedLoss::contrast`]).
fn frame_contrast(level: &Level, kept: &[u32], lambda_depth: f32) -> f32 {
    if kept.is_empty() {
        return 0.0;
    }
    let n = kept.len() as f64;
    let (mut mean_color, mut mean_depth) = ([0.0f64; 3], 0.0f64);
    for &i in kept {
        let i = i as usize;
        for (m, c) in mean_color.iter_mut().zip(level.color[i]) {
            *m += c as f64 / n;
        }
        mean_depth += level.depth[i] as f64 / n;
    }
    let mut sum = 0.0f64;
    for &i in kept {
        let i = i as usize;
        let color: f64 = level.color[i].iter().zip(mean_color).map(|(&c, m)| (c as f64 - m).abs()).sum();
        sum += color + lambda_depth as f64 * (level.depth[i] as f64 - mean_depth).abs();
    }
    (sum / n) as f32
}

/// sign with sign(0) = 0: the subgradient of |x| that leaves an exact pixel alone.
#[inline]
fn sign(x: f32) -> f32 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// The rows of the scene that can appear in the frame for poses near `world_from_camera`: in front of the
/// camera and inside the field of view widened by `margin` (a fraction of its half-tangent) plus three
/// standard deviations. Rendering only these keeps each iteration's cost at what the camera sees.
pub fn rows_in_view(
    scene: &SplatScene,
    intrinsics: &Intrinsics,
    world_from_camera: &Affine3A,
    margin: f32,
) -> Vec<u32> {
    let camera_from_world = world_from_camera.inverse();
    let k = intrinsics;
    let tan = [
        (k.cx / k.fx) * (1.0 + margin),
        ((k.width as f32 - k.cx) / k.fx) * (1.0 + margin),
        (k.cy / k.fy) * (1.0 + margin),
        ((k.height as f32 - k.cy) / k.fy) * (1.0 + margin),
    ];
    let params = scene.params();
    (0..params.len() as u32)
        .into_par_iter()
        .with_min_len(4096)
        .filter(|&row| {
            let i = row as usize;
            let p = camera_from_world.transform_point3a(Vec3A::from_array(params.means[i]));
            let s = params.log_scales[i];
            let radius = 3.0 * s[0].max(s[1]).max(s[2]).exp();
            // Behind the camera by more than its size: it cannot reach the image for any nearby pose.
            if p.z + radius <= 0.0 {
                return false;
            }
            let z = p.z.max(1e-3);
            let r = radius / z;
            p.x / z >= -tan[0] - r && p.x / z <= tan[1] + r && p.y / z >= -tan[2] - r && p.y / z <= tan[3] + r
        })
        .collect()
}

/// The result of a refinement.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Refined {
    /// The pose of minimum loss at the finest level.
    pub world_from_camera: Affine3A,
    /// Its loss, the frame's contrast in its mask (see [`MaskedLoss::contrast`]), and its mask's share of
    /// the finest level's pixels.
    pub loss: f32,
    pub contrast: f32,
    pub mask_share: f32,
    /// Iterations run over all levels (each a render and a pose-only backward pass).
    pub iterations: u32,
    /// Seconds of the geometric alignment that preceded the masked iterations (0 without one).
    pub align_s: f64,
}

/// Refines `start` against the frozen map. `rows` limits the render to those Gaussians (see
/// [`rows_in_view`]); `levels` is the frame's pyramid, finest first. The iterations are shared out over the
/// levels, coarsest with the most (half of them with three levels, then a third of the rest, …: the coarse
/// levels are cheap and have the furthest to go), and the learning rate halves at each finer level, so the
/// final steps are small enough for millimetres.
#[allow(clippy::too_many_arguments)]
pub fn refine_pose(
    renderer: &dyn SplatBackend,
    scene: &SplatScene,
    rows: Option<&[u32]>,
    levels: &[Level],
    start: Affine3A,
    far: bool,
    settings: &RefineSettings,
    raster: &RasterSettings,
) -> Result<Refined, SplatError> {
    let options = raster.options();
    let subset = rows.map_or(Subset::All, Subset::Rows);
    let mut pose = start;
    let mut iterations = 0;
    let mut levels = levels;
    let mut lr_start = 1.0;
    let aligning = std::time::Instant::now();
    if settings.geometric_rounds > 0 && !levels.is_empty() {
        if far {
            // ICP's wide basin at half resolution, where the render is cheap and a pose 20 cm off still pairs.
            let level = levels.get(1).unwrap_or(&levels[0]);
            pose = align_to_rendered_depth(renderer, scene, subset, level, pose, FAR_ROUNDS, raster)?;
        }
        if let Some(found) = super::dense::align_to_map(
            renderer,
            scene,
            subset,
            &levels[0],
            pose,
            settings.geometric_rounds,
            DENSE_ITERATIONS,
            super::RENDERED_ALPHA_MIN,
            raster,
        )? {
            pose = found.world_from_camera;
            // Dense alignment at full resolution leaves millimetres to a centimetre: the masked refinement then
            // polishes at full resolution only, with a fifth of the step (2 mm and 0.11° with the default rates:
            // the coarse levels' large steps would only leave the optimum; with a tenth the early stop came as
            // soon and the office's revisit ended 1.06 cm off at the median instead of 0.96, docs/BENCHMARKS.md),
            // and keeps the aligned pose unless it lowers the loss.
            levels = &levels[..1];
            lr_start = POLISH_STEP;
        }
    }
    let align_s = aligning.elapsed().as_secs_f64();
    let budgets = level_budgets(settings.iterations, levels.len());
    let mut result = None;
    for (step, level) in levels.iter().rev().enumerate() {
        let finest = step + 1 == levels.len();
        let lr_scale = lr_start * 0.5f32.powi(step as i32);
        let mut adam = PoseAdam::new(settings.lr_translation * lr_scale, settings.lr_rotation * lr_scale);
        let mut best = (f32::INFINITY, pose, 0usize, 0.0f32);
        let mut since_improvement = 0u32;
        let mut current = pose;
        // One more evaluation than steps: the pose after the last step is scored too.
        for i in 0..=budgets[step] {
            let camera = SplatCamera { intrinsics: level.intrinsics, world_from_camera: current };
            let rendered = renderer.render(scene, subset, &camera, &options)?;
            let images = &rendered.images;
            let loss = masked_loss(&images.color, &images.depth, &images.alpha, level, settings);
            iterations += 1;
            if loss.loss < best.0 {
                let improved = loss.loss < best.0 * (1.0 - settings.early_stop_tolerance);
                best = (loss.loss, current, loss.pixels, loss.contrast);
                if improved {
                    since_improvement = 0;
                } else {
                    since_improvement += 1;
                }
            } else {
                since_improvement += 1;
            }
            let plateau = settings.early_stop_patience > 0 && since_improvement >= settings.early_stop_patience;
            if i == budgets[step] || plateau || loss.pixels == 0 {
                break;
            }
            let v_pose = renderer.backward_pose(scene, &rendered, &loss.grads)?;
            current = adam.step(&current, v_pose);
        }
        pose = best.1;
        if finest {
            let pixels = level.depth.len().max(1);
            result = Some(Refined {
                world_from_camera: best.1,
                loss: best.0,
                contrast: best.3,
                mask_share: best.2 as f32 / pixels as f32,
                iterations,
                align_s,
            });
        }
    }
    Ok(result.unwrap_or(Refined {
        world_from_camera: start,
        loss: f32::INFINITY,
        contrast: 0.0,
        mask_share: 0.0,
        iterations,
        align_s,
    }))
}

/// The polish's learning rates after a dense alignment, as a share of `[reloc] lr_translation` and
/// `lr_rotation` (see `refine_pose`).
const POLISH_STEP: f32 = 0.2;
/// Renders of the map for the wide ICP of a far start (each round re-renders at the improved pose).
const FAR_ROUNDS: u32 = 3;
/// Gauss–Newton steps per render of the dense alignment: it converges in 3–6 from a centimetre.
const DENSE_ITERATIONS: u32 = 10;

/// Beyond the paper: `rounds` of robust point-to-plane ICP of the frame's depth (at `level`) against the
/// map's depth rendered at the current pose. Geometry converges from tens of centimetres in a few
/// Gauss–Newton steps where the photometric loss's sign gradients crawl, so the masked refinement that
/// follows starts within its basin. A round whose alignment is refused (a plane, too few points) keeps
/// the pose it had.
pub fn align_to_rendered_depth(
    renderer: &dyn SplatBackend,
    scene: &SplatScene,
    subset: Subset,
    level: &Level,
    start: Affine3A,
    rounds: u32,
    raster: &RasterSettings,
) -> Result<Affine3A, SplatError> {
    let k = level.intrinsics;
    let frame_depth = DepthImage { width: k.width, height: k.height, pixels: level.depth.clone() };
    let source = super::retrieval::camera_cloud(&frame_depth, &k, 1);
    let mut pose = start;
    // The map is rendered with the frame's focal length over twice its width and height: from a pose that is
    // off by 10°, what the frame sees lies partly outside the frame's own field of view.
    let wide = Intrinsics {
        width: 2 * k.width,
        height: 2 * k.height,
        cx: k.cx + 0.5 * k.width as f32,
        cy: k.cy + 0.5 * k.height as f32,
        ..k
    };
    let _ = subset;
    for _ in 0..rounds {
        let camera = SplatCamera { intrinsics: wide, world_from_camera: pose };
        let images = renderer.render(scene, Subset::All, &camera, &raster.options())?.images;
        let rendered = DepthImage { width: wide.width, height: wide.height, pixels: super::depth_over_alpha(&images) };
        let target = super::retrieval::camera_cloud(&rendered, &wide, 1).transformed(&pose);
        let Some(found) = icp::align(&source, &target, pose, &WIDE_SCHEDULE) else { break };
        if found.conditioning < super::retrieval::MIN_CONDITIONING || found.fitness < super::retrieval::MIN_FITNESS {
            break;
        }
        let moved = (found.world_from_camera.translation - pose.translation).length();
        pose = found.world_from_camera;
        // Under a millimetre the next render would give the same target.
        if moved < 1e-3 {
            break;
        }
    }
    Ok(pose)
}

/// ICP from far: a first level at 60 cm pulls in a pose 20 cm and 10° off (points 2–3 m away move 35–50 cm).
const WIDE_SCHEDULE: [icp::IcpLevel; 4] = [
    icp::IcpLevel { max_distance: 0.60, source_step: 16, iterations: 15 },
    icp::IcpLevel { max_distance: 0.30, source_step: 8, iterations: 10 },
    icp::IcpLevel { max_distance: 0.10, source_step: 3, iterations: 8 },
    icp::IcpLevel { max_distance: 0.04, source_step: 1, iterations: 8 },
];

/// Iterations per level, coarsest first: each level takes half of what is left (the finest takes the rest).
fn level_budgets(total: u32, levels: usize) -> Vec<u32> {
    let mut left = total;
    let mut out = Vec::with_capacity(levels);
    for i in 0..levels {
        let take = if i + 1 == levels { left } else { left / 2 };
        out.push(take);
        left -= take;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budgets_add_up_and_favour_the_coarse_levels() {
        assert_eq!(level_budgets(200, 1), vec![200]);
        assert_eq!(level_budgets(200, 3), vec![100, 50, 50]);
        assert_eq!(level_budgets(7, 3).iter().sum::<u32>(), 7);
    }

    #[test]
    fn half_resolution_keeps_pixel_centres_and_ignores_invalid_depth() {
        let k = Intrinsics { width: 5, height: 4, fx: 10.0, fy: 10.0, cx: 2.5, cy: 2.0 };
        let color = ColorImage::filled(5, 4, [255, 0, 51]);
        let mut depth = DepthImage::filled(5, 4, 2.0);
        depth.pixels[0] = 0.0;
        depth.pixels[1] = 4.0;
        let half = Level::from_frame(k, &color, &depth).half();
        assert_eq!((half.intrinsics.width, half.intrinsics.height), (2, 2));
        assert_eq!((half.intrinsics.fx, half.intrinsics.cx), (5.0, 1.25));
        // Block (0, 0) holds depths 0, 4, 2, 2: the mean of the valid ones.
        assert!((half.depth[0] - 8.0 / 3.0).abs() < 1e-6);
        assert!((half.color[0][0] - 1.0).abs() < 1e-6 && (half.color[0][2] - 0.2).abs() < 1e-6);
        // The point seen at full-resolution pixel centre (1, 1) — between pixels 0 and 1 — is half-pixel
        // (0.5, 0.5), the centre of half pixel 0.
        let p = k.unproject(1.0, 1.0, 2.0);
        let [u, v] = half.intrinsics.project(p);
        assert!((u - 0.5).abs() < 1e-6 && (v - 0.5).abs() < 1e-6);
    }

    /// The settings the masked loss reads (λ8 = 0.98, λ9 = 0.5), the optimizer's left at rest.
    fn loss_settings(outlier_factor: f32, depth_over_alpha: bool) -> RefineSettings {
        RefineSettings {
            iterations: 1,
            silhouette: 0.98,
            lambda_depth: 0.5,
            lr_translation: 0.0,
            lr_rotation: 0.0,
            pyramid_levels: 1,
            early_stop_patience: 0,
            early_stop_tolerance: 0.0,
            geometric_rounds: 0,
            outlier_factor,
            depth_over_alpha,
        }
    }

    #[test]
    fn masked_loss_counts_only_confident_pixels_and_rejects_depth_outliers() {
        let k = Intrinsics { width: 4, height: 1, fx: 4.0, fy: 4.0, cx: 2.0, cy: 0.5 };
        let level = Level { intrinsics: k, color: vec![[0.5; 3]; 4], depth: vec![2.0, 2.0, 0.0, 2.0] };
        let color = vec![[0.6, 0.5, 0.4]; 4];
        // Pixel 1 has low alpha, pixel 2 no observed depth, pixel 3 a residual of 1 m (an outlier).
        let depth = vec![2.02, 2.0, 2.0, 3.0];
        let alpha = vec![0.99, 0.5, 0.99, 0.99];
        let settings = loss_settings(10.0, false);
        let loss = masked_loss(&color, &depth, &alpha, &level, &settings);
        assert_eq!(loss.pixels, 1);
        assert!((loss.loss - (0.2 + 0.5 * 0.02)).abs() < 1e-5, "{}", loss.loss);
        assert_eq!(loss.grads.v_color[0], [1.0, 0.0, -1.0]);
        assert_eq!(loss.grads.v_depth[0], 0.5);
        assert!(loss.grads.v_depth[1..].iter().all(|&g| g == 0.0));
        // Without the rejection the 1 m residual counts.
        let kept = masked_loss(&color, &depth, &alpha, &level, &RefineSettings { outlier_factor: 0.0, ..settings });
        assert_eq!(kept.pixels, 2);
    }

    #[test]
    fn the_depth_over_alpha_term_and_its_gradients_match_finite_differences() {
        let k = Intrinsics { width: 3, height: 1, fx: 3.0, fy: 3.0, cx: 1.5, cy: 0.5 };
        let level = Level { intrinsics: k, color: vec![[0.5; 3]; 3], depth: vec![2.0, 1.5, 3.0] };
        let color = vec![[0.55, 0.45, 0.5]; 3];
        // Σ wᵢzᵢ short of the observed depth by the missing alpha, and then some: 1.97 / 0.985 = 2.0 exactly
        // would be a kink, so each pixel sits off it.
        let depth = vec![1.95, 1.52, 2.90];
        let alpha = vec![0.985, 0.99, 0.995];
        let settings = loss_settings(0.0, true);
        let loss = masked_loss(&color, &depth, &alpha, &level, &settings);
        assert_eq!(loss.pixels, 3);
        let want: f32 = (0..3).map(|i| 0.1 + 0.5 * (depth[i] / alpha[i] - level.depth[i]).abs()).sum::<f32>() / 3.0;
        assert!((loss.loss - want).abs() < 1e-6, "{} vs {want}", loss.loss);
        let h = 1e-3f32;
        for i in 0..3 {
            let bumped = |d: f32, a: f32| {
                let (mut depth, mut alpha) = (depth.clone(), alpha.clone());
                depth[i] += d;
                alpha[i] += a;
                masked_loss(&color, &depth, &alpha, &level, &settings).loss
            };
            let fd_depth = (bumped(h, 0.0) - bumped(-h, 0.0)) / (2.0 * h);
            let fd_alpha = (bumped(0.0, h) - bumped(0.0, -h)) / (2.0 * h);
            assert!((loss.grads.v_depth[i] - fd_depth).abs() < 2e-3, "{i}: {} vs {fd_depth}", loss.grads.v_depth[i]);
            assert!((loss.grads.v_alpha[i] - fd_alpha).abs() < 2e-3, "{i}: {} vs {fd_alpha}", loss.grads.v_alpha[i]);
            assert!(loss.grads.v_alpha[i] != 0.0);
        }
    }
}
