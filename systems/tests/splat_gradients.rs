//! Every gradient of the rasterizer against central finite differences.
//!
//! The scalar is L = Σₚ v_C·C + v_D·D + v_A·alpha with fixed random weight images, so its gradient is
//! exactly what the backward pass computes from (v_C, v_D, v_A). Renders are f32; L is summed in f64. Scenes
//! keep away from the cut-offs: smooth settings (alpha_min 1e-7, no early termination, opacities < 0.8 so the
//! 0.99 clamp never acts) and means well inside the image (no Jacobian clamp).

mod common;

use common::{Rng, camera, random_scene, smooth_options};
use dgsg_components::splat::{GaussianParams, ImageGrads, RenderOptions, SplatCamera};
use dgsg_systems::splat::camera::se3_exp;
use dgsg_systems::splat::{backward, backward_free, forward};

fn weight_images(rng: &mut Rng, width: u32, height: u32) -> ImageGrads {
    let n = (width * height) as usize;
    ImageGrads {
        v_color: (0..n).map(|_| [rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)]).collect(),
        v_depth: (0..n).map(|_| rng.uniform(-1.0, 1.0)).collect(),
        v_alpha: (0..n).map(|_| rng.uniform(-1.0, 1.0)).collect(),
    }
}

fn scalar(params: &GaussianParams, camera: &SplatCamera, options: &RenderOptions, v: &ImageGrads) -> f64 {
    let (out, _) = forward(params, None, camera, options).unwrap();
    let mut sum = 0.0f64;
    for p in 0..out.color.len() {
        for ch in 0..3 {
            sum += (v.v_color[p][ch] * out.color[p][ch]) as f64;
        }
        sum += (v.v_depth[p] * out.depth[p]) as f64 + (v.v_alpha[p] * out.alpha[p]) as f64;
    }
    sum
}

/// Compares analytic and numeric gradients of one parameter group; the absolute part of the tolerance is
/// relative to the group's largest gradient, since f32 rendering noise in L is the same for every entry.
fn check_group(name: &str, pairs: &[(f64, f64)], rtol: f64, atol: f64) {
    let scale = pairs.iter().map(|(a, _)| a.abs()).fold(0.0, f64::max);
    assert!(scale > 0.0, "{name}: all gradients are zero, the test would prove nothing");
    let mut worst = (0.0, 0usize);
    for (i, &(a, fd)) in pairs.iter().enumerate() {
        let err = (a - fd).abs();
        let allowed = rtol * a.abs().max(fd.abs()) + atol * scale;
        if err / allowed > worst.0 {
            worst = (err / allowed, i);
        }
    }
    let (a, fd) = pairs[worst.1];
    eprintln!("{name}: worst ratio {:.3} at {} ({a} vs {fd}), scale {scale}", worst.0, worst.1);
    assert!(worst.0 <= 1.0, "{name}: entry {} analytic {a} vs finite difference {fd} (scale {scale})", worst.1);
}

/// The means' and opacity logits' gradients of one backward pass against central differences (step 1e-3).
fn check_means_and_opacities(
    what: &str,
    params: &GaussianParams,
    cam: &SplatCamera,
    options: &RenderOptions,
    v: &ImageGrads,
) {
    let (_, saved) = forward(params, None, cam, options).unwrap();
    let grads = backward(params, &saved, v).unwrap().gaussians;
    let fd = |perturb: &dyn Fn(&mut GaussianParams, f32)| {
        let mut plus = params.clone();
        perturb(&mut plus, 1e-3);
        let mut minus = params.clone();
        perturb(&mut minus, -1e-3);
        (scalar(&plus, cam, options, v) - scalar(&minus, cam, options, v)) / 2e-3
    };
    let mut means = Vec::new();
    let mut opacities = Vec::new();
    for i in 0..params.len() {
        for k in 0..3 {
            means.push((grads.v_means[i][k] as f64, fd(&|p, e| p.means[i][k] += e)));
        }
        opacities.push((grads.v_opacity_logits[i] as f64, fd(&|p, e| p.opacity_logits[i] += e)));
    }
    check_group(&format!("means ({what})"), &means, 1e-2, 1e-3);
    check_group(&format!("opacity_logits ({what})"), &opacities, 1e-2, 1e-3);
}

#[test]
fn gaussian_parameter_gradients_match_finite_differences() {
    let mut rng = Rng::new(1);
    let cam = camera(48, 40);
    let params = random_scene(&mut rng, &cam, 12, [2.0, 3.5], [0.08, 0.25]);
    let options = smooth_options([0.2, 0.3, 0.4]);
    let v = weight_images(&mut rng, 48, 40);
    let (_, saved) = forward(&params, None, &cam, &options).unwrap();
    assert_eq!(saved.stats.visible, 12);
    let grads = backward(&params, &saved, &v).unwrap().gaussians;

    let fd = |perturb: &dyn Fn(&mut GaussianParams, f32), eps: f32| -> f64 {
        let mut plus = params.clone();
        perturb(&mut plus, eps);
        let mut minus = params.clone();
        perturb(&mut minus, -eps);
        (scalar(&plus, &cam, &options, &v) - scalar(&minus, &cam, &options, &v)) / (2.0 * eps as f64)
    };
    let n = params.len();
    let mut means = Vec::new();
    let mut scales = Vec::new();
    let mut rotations = Vec::new();
    let mut colours = Vec::new();
    let mut opacities = Vec::new();
    for i in 0..n {
        for k in 0..3 {
            means.push((grads.v_means[i][k] as f64, fd(&|p, e| p.means[i][k] += e, 1e-3)));
            scales.push((grads.v_log_scales[i][k] as f64, fd(&|p, e| p.log_scales[i][k] += e, 1e-3)));
            colours.push((grads.v_sh0[i][k] as f64, fd(&|p, e| p.sh0[i][k] += e, 1e-2)));
        }
        for k in 0..4 {
            rotations.push((grads.v_rotations[i][k] as f64, fd(&|p, e| p.rotations[i][k] += e, 1e-3)));
        }
        opacities.push((grads.v_opacity_logits[i] as f64, fd(&|p, e| p.opacity_logits[i] += e, 1e-3)));
    }
    check_group("means", &means, 1e-2, 1e-3);
    check_group("log_scales", &scales, 1e-2, 1e-3);
    check_group("rotations", &rotations, 1e-2, 1e-3);
    check_group("sh0", &colours, 1e-2, 1e-3);
    check_group("opacity_logits", &opacities, 1e-2, 1e-3);
}

#[test]
fn camera_pose_gradient_matches_finite_differences_of_the_right_perturbation() {
    let mut rng = Rng::new(2);
    let cam = camera(48, 40);
    let params = random_scene(&mut rng, &cam, 25, [1.5, 3.0], [0.05, 0.2]);
    let options = smooth_options([0.1, 0.1, 0.1]);
    let v = weight_images(&mut rng, 48, 40);
    let (_, saved) = forward(&params, None, &cam, &options).unwrap();
    let v_pose = backward(&params, &saved, &v).unwrap().v_pose;
    let mut pairs = Vec::new();
    for k in 0..6 {
        let eps = 1e-3f32;
        let at = |sign: f32| {
            let mut d = [0.0f32; 6];
            d[k] = sign * eps;
            let moved = SplatCamera { world_from_camera: cam.world_from_camera * se3_exp(d), ..cam };
            scalar(&params, &moved, &options, &v)
        };
        pairs.push((v_pose[k] as f64, (at(1.0) - at(-1.0)) / (2.0 * eps as f64)));
    }
    check_group("pose", &pairs, 1e-2, 1e-3);
}

#[test]
fn pose_only_backward_equals_the_full_backward_pose_gradient_and_finite_differences() {
    let mut rng = Rng::new(5);
    let cam = camera(48, 40);
    let params = random_scene(&mut rng, &cam, 40, [1.5, 3.0], [0.05, 0.2]);
    let options = smooth_options([0.0, 0.0, 0.0]);
    let v = weight_images(&mut rng, 48, 40);
    // A subset, as pose refinement renders the rows in view: the compact order must map back correctly.
    let rows: Vec<u32> = (0..40).filter(|i| i % 3 != 0).collect();
    let (_, saved) = forward(&params, Some(&rows), &cam, &options).unwrap();
    let full = backward(&params, &saved, &v).unwrap().v_pose;
    let pose_only = dgsg_systems::splat::backward_pose(&params, &saved, &v).unwrap();
    // The same terms summed in the same chunks up to the chunk boundaries: equal to float rounding.
    for k in 0..6 {
        assert!((full[k] - pose_only[k]).abs() <= 1e-5 * (1.0 + full[k].abs()), "k {k}: {full:?} vs {pose_only:?}");
    }
    let subset = params.gather(&rows);
    let mut pairs = Vec::new();
    for k in 0..6 {
        let eps = 1e-3f32;
        let at = |sign: f32| {
            let mut d = [0.0f32; 6];
            d[k] = sign * eps;
            let moved = SplatCamera { world_from_camera: cam.world_from_camera * se3_exp(d), ..cam };
            scalar(&subset, &moved, &options, &v)
        };
        pairs.push((pose_only[k] as f64, (at(1.0) - at(-1.0)) / (2.0 * eps as f64)));
    }
    check_group("pose (pose-only backward)", &pairs, 1e-2, 1e-3);
}

#[test]
fn backward_of_the_free_rows_equals_the_full_backward_there_bit_for_bit_and_leaves_the_frozen_at_zero() {
    // With and without the transmittance-share terms (a background and an alpha gradient, or neither), on a
    // subset (compact order ≠ row order) with default settings (the alpha clamp and early termination act).
    for (seed, background, alpha_loss) in [(6, [0.2, 0.3, 0.4], true), (7, [0.0; 3], false)] {
        let mut rng = Rng::new(seed);
        let cam = camera(48, 40);
        let params = random_scene(&mut rng, &cam, 60, [1.5, 3.5], [0.05, 0.25]);
        let options = RenderOptions { background, ..RenderOptions::default() };
        let mut v = weight_images(&mut rng, 48, 40);
        if !alpha_loss {
            v.v_alpha.iter_mut().for_each(|a| *a = 0.0);
        }
        let rows: Vec<u32> = (0..60).filter(|i| i % 5 != 0).collect();
        let frozen: Vec<bool> = (0..60).map(|i| i % 3 != 1).collect();
        let (_, saved) = forward(&params, Some(&rows), &cam, &options).unwrap();
        let full = backward(&params, &saved, &v).unwrap().gaussians;
        let free = backward_free(&params, &saved, &v, &frozen).unwrap();
        let mut compared = 0;
        for (i, &frozen_row) in frozen.iter().enumerate() {
            let pick = |g: &dgsg_components::splat::GaussianGrads| {
                (g.v_means[i], g.v_log_scales[i], g.v_rotations[i], g.v_sh0[i], g.v_opacity_logits[i])
            };
            if frozen_row {
                assert_eq!(pick(&free), Default::default(), "seed {seed}: frozen row {i} got a gradient");
            } else {
                assert_eq!(pick(&free), pick(&full), "seed {seed}: free row {i} differs from the full backward");
                compared += (full.v_means[i] != [0.0; 3]) as usize;
            }
        }
        assert!(compared >= 10, "seed {seed}: only {compared} free rows with a gradient: the test would say little");
        let short = backward_free(&params, &saved, &v, &frozen[..59]);
        assert!(short.is_err(), "a frozen mask of the wrong length must be refused");
        // Parameters of another scene than the forward pass's are refused too, not read past their end.
        let fewer = params.gather(&(0..30).collect::<Vec<u32>>());
        assert!(backward_free(&fewer, &saved, &v, &frozen[..30]).is_err());
    }
}

#[test]
fn gradients_through_the_frustum_clamp_match_finite_differences() {
    // Large Gaussians centred beyond the image edge, so x/z or y/z is clamped in the Jacobian but their
    // footprints still reach the image: the clamp's constant tangent must be differentiated as such.
    let mut rng = Rng::new(3);
    let cam = camera(48, 40);
    let mut params = GaussianParams::default();
    let (w, h) = (48.0, 40.0);
    for (u, v) in [(-1.2 * w, 0.5 * h), (2.2 * w, 0.4 * h), (0.5 * w, -1.1 * h), (0.6 * w, 2.3 * h)] {
        let mean = common::world_point(&cam, u, v, 2.0);
        let q = rng.unit_quat();
        params.push(
            mean,
            glam::Vec3::new(0.5f32.ln(), 0.9f32.ln(), 0.3f32.ln()),
            [q.w, q.x, q.y, q.z],
            glam::Vec3::new(0.8, 0.4, 0.2),
            0.6,
        );
    }
    let options = smooth_options([0.0; 3]);
    let v = weight_images(&mut rng, 48, 40);
    let (_, saved) = forward(&params, None, &cam, &options).unwrap();
    assert_eq!(saved.stats.visible, 4, "all four must reach the image for the test to mean anything");
    let grads = backward(&params, &saved, &v).unwrap().gaussians;
    let mut means = Vec::new();
    let mut scales = Vec::new();
    for i in 0..params.len() {
        for k in 0..3 {
            let fd = |field: &dyn Fn(&mut GaussianParams, f32)| {
                let mut plus = params.clone();
                field(&mut plus, 1e-3);
                let mut minus = params.clone();
                field(&mut minus, -1e-3);
                (scalar(&plus, &cam, &options, &v) - scalar(&minus, &cam, &options, &v)) / 2e-3
            };
            means.push((grads.v_means[i][k] as f64, fd(&|p, e| p.means[i][k] += e)));
            scales.push((grads.v_log_scales[i][k] as f64, fd(&|p, e| p.log_scales[i][k] += e)));
        }
    }
    check_group("clamped means", &means, 1e-2, 1e-3);
    check_group("clamped log_scales", &scales, 1e-2, 1e-3);
}

#[test]
fn gradients_without_background_or_alpha_loss_match_finite_differences() {
    // Black background and no alpha gradient: the backward kernel then skips the transmittance-share terms.
    let mut rng = Rng::new(4);
    let cam = camera(48, 40);
    let params = random_scene(&mut rng, &cam, 12, [2.0, 3.5], [0.08, 0.25]);
    // And the default depth of the means, without depth planes.
    let mut options = smooth_options([0.0; 3]);
    options.settings.depth_planes = false;
    let mut v = weight_images(&mut rng, 48, 40);
    v.v_alpha.iter_mut().for_each(|a| *a = 0.0);
    check_means_and_opacities("no alpha terms", &params, &cam, &options, &v);
}

#[test]
fn gradients_of_a_loss_on_part_of_the_image_match_finite_differences() {
    // Weights only in the top-left 16 × 16 tile (a masked loss, as Refine's crops and the relocalizer's
    // masks give): the backward pass skips the tiles with no gradient, and what it returns must still be
    // the whole gradient, zero for Gaussians the region does not see.
    let mut rng = Rng::new(5);
    let cam = camera(48, 40);
    let params = random_scene(&mut rng, &cam, 16, [2.0, 3.5], [0.05, 0.2]);
    let options = smooth_options([0.2, 0.3, 0.4]);
    let mut v = weight_images(&mut rng, 48, 40);
    for p in 0..(48 * 40) {
        if p % 48 >= 16 || p / 48 >= 16 {
            v.v_color[p] = [0.0; 3];
            v.v_depth[p] = 0.0;
            v.v_alpha[p] = 0.0;
        }
    }
    check_means_and_opacities("part of the image", &params, &cam, &options, &v);
}
