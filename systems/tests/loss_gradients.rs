//! Gradients of the losses against central finite differences, and their basic values.

mod common;

use common::Rng;
use dgsg_components::config::LossConfig;
use dgsg_components::frame::Intrinsics;
use dgsg_components::splat::RenderOutput;
use dgsg_systems::loss::depth::l1_depth;
use dgsg_systems::loss::l1::l1_color;
use dgsg_systems::loss::normal::{normal_consistency, normals_from_depth};
use dgsg_systems::loss::scale::scale_anisotropy;
use dgsg_systems::loss::ssim::ssim;
use dgsg_systems::loss::total::{TargetView, total_loss};

fn assert_close(name: &str, analytic: f32, fd: f32, scale: f32) {
    let err = (analytic - fd).abs();
    assert!(
        err <= 2e-2 * analytic.abs().max(fd.abs()) + 2e-3 * scale,
        "{name}: analytic {analytic} vs finite difference {fd}"
    );
}

fn image(rng: &mut Rng, n: usize) -> Vec<[f32; 3]> {
    (0..n).map(|_| [rng.uniform(0.0, 1.0), rng.uniform(0.0, 1.0), rng.uniform(0.0, 1.0)]).collect()
}

/// A colour loss: its value and gradient for an image.
type ColorLoss<'a> = &'a dyn Fn(&[[f32; 3]]) -> (f32, Vec<[f32; 3]>);

/// Finite-difference check of a colour loss at every pixel and channel.
fn check_color_loss(name: &str, f: ColorLoss<'_>, x: &[[f32; 3]], eps: f32) {
    let (_, grad) = f(x);
    let scale = grad.iter().flatten().fold(0.0f32, |m, g| m.max(g.abs()));
    assert!(scale > 0.0, "{name}: zero gradient");
    for p in 0..x.len() {
        for ch in 0..3 {
            let mut plus = x.to_vec();
            plus[p][ch] += eps;
            let mut minus = x.to_vec();
            minus[p][ch] -= eps;
            let fd = (f(&plus).0 - f(&minus).0) / (2.0 * eps);
            assert_close(&format!("{name} pixel {p} channel {ch}"), grad[p][ch], fd, scale);
        }
    }
}

#[test]
fn l1_and_masked_l1_gradients() {
    let mut rng = Rng::new(1);
    let n = 30;
    let target = image(&mut rng, n);
    // Keep every difference away from the kink at 0.
    let rendered: Vec<[f32; 3]> =
        target.iter().map(|t| t.map(|v| v + if rng.uniform(0.0, 1.0) < 0.5 { -0.1 } else { 0.1 })).collect();
    let mask: Vec<bool> = (0..n).map(|p| p % 3 != 0).collect();
    check_color_loss("l1", &|x| l1_color(x, &target, None), &rendered, 1e-2);
    check_color_loss("masked l1", &|x| l1_color(x, &target, Some(&mask)), &rendered, 1e-2);
    let (value, grad) = l1_color(&rendered, &target, Some(&mask));
    assert!((value - 0.1).abs() < 1e-5, "every counted difference is 0.1");
    assert!(grad.iter().enumerate().all(|(p, g)| mask[p] || *g == [0.0; 3]));
    assert_eq!(l1_color(&rendered, &target, Some(&vec![false; n])).0, 0.0);
}

#[test]
fn ssim_and_masked_ssim_gradients() {
    let mut rng = Rng::new(2);
    let (w, h) = (14u32, 12u32);
    let n = (w * h) as usize;
    let target = image(&mut rng, n);
    let rendered: Vec<[f32; 3]> = target.iter().map(|t| t.map(|v| (v + 0.3 * rng.normal()).clamp(0.0, 1.0))).collect();
    let mask: Vec<bool> = (0..n).map(|p| (p / w as usize) % 4 != 1).collect();
    // eps 1e-2: SSIM is smooth, and its per-pixel gradients are ~1/N, so f32 rounding needs a wide step.
    check_color_loss("ssim", &|x| ssim(x, &target, w, h, None), &rendered, 1e-2);
    check_color_loss("masked ssim", &|x| ssim(x, &target, w, h, Some(&mask)), &rendered, 1e-2);
    // Identical images score 1 and sit at a maximum.
    let (same, grad) = ssim(&target, &target, w, h, None);
    assert!((same - 1.0).abs() < 1e-5, "{same}");
    assert!(grad.iter().flatten().all(|g| g.abs() < 1e-4));
    assert!(ssim(&rendered, &target, w, h, None).0 < 0.9);
}

#[test]
fn ssim_window_is_the_normalized_gaussian_of_sigma_1_5() {
    let w = dgsg_systems::loss::ssim::window();
    assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    assert!((w[5] / w[4] - (1.0f32 / (2.0 * 1.5 * 1.5)).exp()).abs() < 1e-5);
    assert_eq!(w[0], w[10]);
}

#[test]
fn depth_l1_counts_only_valid_observations() {
    let observed = vec![2.0, 0.0, 3.0, f32::NAN, 1.0];
    let rendered = vec![2.5, 9.0, 2.0, 1.0, 1.2];
    let (value, grad) = l1_depth(&rendered, &observed, None);
    assert!((value - (0.5 + 1.0 + 0.2) / 3.0).abs() < 1e-6);
    assert_eq!(grad, vec![1.0 / 3.0, 0.0, -1.0 / 3.0, 0.0, 1.0 / 3.0]);
    let (masked, _) = l1_depth(&rendered, &observed, Some(&[true, true, false, true, true]));
    assert!((masked - 0.35).abs() < 1e-6);
    // Finite differences (away from the kinks).
    for p in [0, 2, 4] {
        let at = |d: f32| {
            let mut r = rendered.clone();
            r[p] += d;
            l1_depth(&r, &observed, None).0
        };
        assert_close("depth", grad[p], (at(1e-3) - at(-1e-3)) / 2e-3, 1.0);
    }
}

fn wavy_depth(intrinsics: &Intrinsics, tilt: f32, phase: f32) -> Vec<f32> {
    let (w, h) = (intrinsics.width as usize, intrinsics.height as usize);
    (0..w * h)
        .map(|p| {
            let (x, y) = ((p % w) as f32, (p / w) as f32);
            2.0 + tilt * x / w as f32 + 0.1 * (0.7 * x + phase).sin() * (0.5 * y).cos()
        })
        .collect()
}

#[test]
fn normals_of_a_fronto_parallel_plane_face_along_the_optical_axis() {
    let k = Intrinsics { width: 9, height: 7, fx: 10.0, fy: 10.0, cx: 4.5, cy: 3.5 };
    let normals = normals_from_depth(&vec![2.0; 63], &k);
    // Interior pixels only; the border has no central difference.
    assert_eq!(normals[0], [0.0; 3]);
    for y in 1..6 {
        for x in 1..8 {
            let n = normals[y * 9 + x];
            assert!((n[2] - 1.0).abs() < 1e-6 && n[0].abs() < 1e-6 && n[1].abs() < 1e-6, "{n:?}");
        }
    }
    // A plane gives the same normal from any depth scale: zero loss.
    let (value, _) = normal_consistency(&vec![3.0; 63], &vec![2.0; 63], &k, None);
    assert!(value.abs() < 1e-6);
}

#[test]
fn normal_consistency_gradient() {
    let k = Intrinsics { width: 12, height: 10, fx: 14.0, fy: 15.0, cx: 6.3, cy: 4.8 };
    let observed = wavy_depth(&k, 0.3, 0.0);
    let mut rendered = wavy_depth(&k, -0.2, 1.0);
    // An invalid observation and a hole in the render: both remove pixels, not add NaN.
    let mut observed = observed;
    observed[3 * 12 + 5] = 0.0;
    rendered[6 * 12 + 7] = 0.0;
    let mask: Vec<bool> = (0..120).map(|p| p % 7 != 0).collect();
    for m in [None, Some(&mask[..])] {
        let (value, grad) = normal_consistency(&rendered, &observed, &k, m);
        assert!(value > 0.0 && value.is_finite());
        let scale = grad.iter().fold(0.0f32, |a, g| a.max(g.abs()));
        for p in 0..rendered.len() {
            if rendered[p] == 0.0 {
                continue; // moving the hole's depth off zero would change which pixels count
            }
            let at = |d: f32| {
                let mut r = rendered.clone();
                r[p] += d;
                normal_consistency(&r, &observed, &k, m).0
            };
            assert_close(&format!("normal pixel {p}"), grad[p], (at(1e-3) - at(-1e-3)) / 2e-3, scale);
        }
    }
}

#[test]
fn scale_anisotropy_penalizes_only_violators_beyond_r_allow() {
    let ln = |v: f32| v.ln();
    let log_scales = vec![
        [ln(1.0), ln(1.0), ln(1.0)],   // isotropic: fine
        [ln(5.0), ln(1.0), ln(0.6)],   // ratio 8.3: fine
        [ln(0.01), ln(0.5), ln(0.02)], // ratio 50: excess ln 5
        [ln(3.0), ln(0.1), ln(1.0)],   // ratio 30: excess ln 3
    ];
    let (value, grad) = scale_anisotropy(&log_scales, 10.0);
    assert!((value - (5f32.ln() + 3f32.ln()) / 2.0).abs() < 1e-5, "{value}");
    assert_eq!(grad[0], [0.0; 3]);
    assert_eq!(grad[1], [0.0; 3]);
    assert_eq!(grad[2], [-0.5, 0.5, 0.0]);
    assert_eq!(grad[3], [0.5, -0.5, 0.0]);
    for i in 0..4 {
        for c in 0..3 {
            let at = |d: f32| {
                let mut s = log_scales.clone();
                s[i][c] += d;
                scale_anisotropy(&s, 10.0).0
            };
            assert_close("scale", grad[i][c], (at(1e-3) - at(-1e-3)) / 2e-3, 1.0);
        }
    }
    assert_eq!(scale_anisotropy(&[[f32::NAN, 0.0, 9.0]], 10.0).0, 0.0);
}

#[test]
fn total_loss_combines_the_terms_with_their_weights_and_gradients() {
    let mut rng = Rng::new(5);
    let k = Intrinsics { width: 14, height: 12, fx: 16.0, fy: 16.0, cx: 7.0, cy: 6.0 };
    let n = 14 * 12;
    let target_color = image(&mut rng, n);
    let target_depth = wavy_depth(&k, 0.3, 0.0);
    let rendered = RenderOutput {
        width: 14,
        height: 12,
        color: target_color.iter().map(|t| t.map(|v| v + 0.2 * rng.normal())).collect(),
        depth: wavy_depth(&k, -0.1, 0.5),
        alpha: vec![1.0; n],
        dominant: vec![0; n],
    };
    let log_scales = vec![[0.0, -3.0, 0.5], [0.0, 0.0, 0.0]];
    // The paper's loss: the sum D, no flatness term (both checked on their own below).
    let config = LossConfig { depth_over_alpha: false, lambda_flat: 0.0, ..Default::default() };
    let target = TargetView { color: &target_color, depth: Some(&target_depth), mask: None, intrinsics: k };
    let loss = total_loss(&rendered, &target, &log_scales, &config);
    let t = loss.terms;
    assert!(t.l1 > 0.0 && t.ssim < 1.0 && t.depth > 0.0 && t.normal > 0.0 && t.scale > 0.0);
    let expected = 0.8 * t.l1 + 0.2 * (1.0 - t.ssim) + 0.1 * t.depth + 0.1 * t.normal + 1.0 * t.scale;
    assert!((t.total - expected).abs() < 1e-6);
    assert_eq!(loss.v_log_scales[0], [0.0, -1.0, 1.0]);
    // The image gradients are the weighted sums of the terms' gradients (each checked by finite
    // differences above).
    let (_, g_l1) = l1_color(&rendered.color, &target_color, None);
    let (_, g_ssim) = ssim(&rendered.color, &target_color, 14, 12, None);
    let (_, g_depth) = l1_depth(&rendered.depth, &target_depth, None);
    let (_, g_normal) = normal_consistency(&rendered.depth, &target_depth, &k, None);
    for p in 0..n {
        for ch in 0..3 {
            let expected = 0.8 * g_l1[p][ch] - 0.2 * g_ssim[p][ch];
            assert!((loss.v_images.v_color[p][ch] - expected).abs() <= 1e-7, "colour pixel {p}");
        }
        let expected = 0.1 * g_depth[p] + 0.1 * g_normal[p];
        assert!((loss.v_images.v_depth[p] - expected).abs() <= 1e-7, "depth pixel {p}");
        assert_eq!(loss.v_images.v_alpha[p], 0.0);
    }
    // Without observed depth, the geometric terms vanish.
    let colour_only = total_loss(&rendered, &TargetView { depth: None, ..target }, &log_scales, &config);
    assert_eq!((colour_only.terms.depth, colour_only.terms.normal), (0.0, 0.0));
    assert!(colour_only.v_images.v_depth.iter().all(|&g| g == 0.0));
}

/// With `depth_over_alpha` the geometric terms see D/A: their gradients reach the render's depth and alpha
/// (checked by finite differences of the total), pixels with alpha under one half have none, and a render
/// whose sum D falls short of the surface by (1 − A) scores as the surface itself.
#[test]
fn depth_over_alpha_terms_differentiate_through_depth_and_alpha() {
    let mut rng = Rng::new(9);
    let k = Intrinsics { width: 12, height: 10, fx: 14.0, fy: 15.0, cx: 6.3, cy: 4.8 };
    let n = 12 * 10;
    let target_depth = wavy_depth(&k, 0.3, 0.0);
    let color = image(&mut rng, n);
    // Alpha in (0.6, 1), but a few pixels under one half.
    let alpha: Vec<f32> = (0..n).map(|p| if p % 17 == 3 { 0.3 } else { rng.uniform(0.6, 0.99) }).collect();
    let surface = wavy_depth(&k, -0.2, 1.0);
    let rendered = RenderOutput {
        width: 12,
        height: 10,
        color: color.clone(),
        depth: surface.iter().zip(&alpha).map(|(z, a)| z * a).collect(),
        alpha: alpha.clone(),
        dominant: vec![0; n],
    };
    let config = LossConfig { lambda_ssim: 0.0, lambda_scale: 0.0, depth_over_alpha: true, ..Default::default() };
    let target = TargetView { color: &color, depth: Some(&target_depth), mask: None, intrinsics: k };
    let total = |r: &RenderOutput| total_loss(r, &target, &[], &config).terms.total;
    let loss = total_loss(&rendered, &target, &[], &config);
    assert!(loss.terms.depth > 0.0 && loss.terms.normal > 0.0);
    let scale = loss.v_images.v_depth.iter().chain(&loss.v_images.v_alpha).fold(0.0f32, |m, g| m.max(g.abs()));
    assert!(scale > 0.0);
    let eps = 1e-4;
    for p in 0..n {
        if alpha[p] < 0.5 {
            assert_eq!((loss.v_images.v_depth[p], loss.v_images.v_alpha[p]), (0.0, 0.0), "pixel {p}");
            continue;
        }
        let nudged = |depth: f32, alpha: f32| {
            let mut r = rendered.clone();
            r.depth[p] += depth;
            r.alpha[p] += alpha;
            total(&r)
        };
        let fd_depth = (nudged(eps, 0.0) - nudged(-eps, 0.0)) / (2.0 * eps);
        let fd_alpha = (nudged(0.0, eps) - nudged(0.0, -eps)) / (2.0 * eps);
        assert_close(&format!("depth pixel {p}"), loss.v_images.v_depth[p], fd_depth, scale);
        assert_close(&format!("alpha pixel {p}"), loss.v_images.v_alpha[p], fd_alpha, scale);
    }
    // The same surface at full alpha: the same depth term (the pixels under one half left out of both).
    let opaque = RenderOutput { depth: surface.clone(), alpha: vec![1.0; n], ..rendered.clone() };
    let covered: Vec<bool> = alpha.iter().map(|&a| a > 0.5).collect();
    let (at_full, _) = l1_depth(&opaque.depth, &target_depth, Some(&covered));
    assert!((loss.terms.depth - at_full).abs() < 1e-5, "{} vs {at_full}", loss.terms.depth);
    // The paper's sum instead sees the render short of the surface.
    let summed = total_loss(&rendered, &target, &[], &LossConfig { depth_over_alpha: false, ..config });
    assert!(summed.terms.depth > loss.terms.depth + 0.1);
}

/// The flatness term is the mean smallest standard deviation: its gradient, against finite differences,
/// falls on each Gaussian's smallest log-scale alone.
#[test]
fn flatness_is_the_mean_smallest_scale_and_pulls_only_on_it() {
    use dgsg_systems::loss::scale::flatness;
    let log_scales = vec![[-3.0, -4.5, -2.0], [-2.5, -2.2, -3.5], [f32::NAN, 0.0, 0.0], [-4.0, -1.0, -1.5]];
    let (value, grad) = flatness(&log_scales);
    let expected = ((-4.5f32).exp() + (-3.5f32).exp() + (-4.0f32).exp()) / 3.0;
    assert!((value - expected).abs() < 1e-7, "{value} vs {expected}");
    assert_eq!(grad[2], [0.0; 3], "a non-finite Gaussian is left out");
    let eps = 1e-3;
    for i in [0, 1, 3] {
        for k in 0..3 {
            let at = |d: f32| {
                let mut ls = log_scales.clone();
                ls[i][k] += d;
                flatness(&ls).0
            };
            let fd = (at(eps) - at(-eps)) / (2.0 * eps);
            assert_close(&format!("Gaussian {i} axis {k}"), grad[i][k], fd, 1e-3);
            let smallest = (0..3).all(|j| log_scales[i][k] <= log_scales[i][j]);
            assert_eq!(grad[i][k] != 0.0, smallest, "Gaussian {i} axis {k}");
        }
    }
}
