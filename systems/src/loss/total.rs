//! The paper's joint loss:
//! L = (1 − λ_ssim)·L1 + λ_ssim·(1 − SSIM) + λ_depth·L_depth + λ_normal·L_normal + λ_scale·L_scale,
//! with the weights of `LossConfig` (paper: 0.2, 0.1, 0.1, 1.0; r_allow = 10). Beyond the paper, and on by
//! default (see `LossConfig`): a term λ_flat·L_flat, the mean smallest scale (`loss.lambda_flat`), and the
//! depth and normal terms taken on the rendered depth over alpha (`loss.depth_over_alpha`).

use dgsg_components::config::LossConfig;
use dgsg_components::frame::Intrinsics;
use dgsg_components::splat::{ImageGrads, RenderOutput};

use super::depth::{chain_over_alpha, depth_over_alpha, l1_depth};
use super::l1::l1_color;
use super::normal::normal_consistency;
use super::scale::{add_flatness, scale_anisotropy};
use super::ssim::ssim;

/// An observed view to compare a render with.
#[derive(Clone, Copy, Debug)]
pub struct TargetView<'a> {
    pub color: &'a [[f32; 3]],
    /// Metres, 0 = invalid. Without it the depth and normal terms are 0.
    pub depth: Option<&'a [f32]>,
    /// Pixels that count (all when `None`), e.g. M_new ∪ M_remove during localized refinement.
    pub mask: Option<&'a [bool]>,
    pub intrinsics: Intrinsics,
}

/// Every term's value (unweighted), the combination, and the total.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossTerms {
    pub l1: f32,
    /// Mean SSIM (1 = identical); the loss uses 1 − ssim.
    pub ssim: f32,
    pub depth: f32,
    pub normal: f32,
    pub scale: f32,
    /// The mean smallest scale, metres (`loss.lambda_flat`).
    pub flat: f32,
    pub rgb: f32,
    pub total: f32,
}

/// The loss and its gradients: with respect to the render images, and to the log-scales (L_scale).
#[derive(Clone, Debug, Default)]
pub struct TotalLoss {
    pub terms: LossTerms,
    pub v_images: ImageGrads,
    pub v_log_scales: Vec<[f32; 3]>,
}

/// Evaluates the joint loss. A term whose weight is 0 is not computed (its value reads 0; SSIM reads 1).
///
/// # Panics
/// When the target's images do not match the render's size.
pub fn total_loss(
    rendered: &RenderOutput,
    target: &TargetView<'_>,
    log_scales: &[[f32; 3]],
    config: &LossConfig,
) -> TotalLoss {
    let mut v = ImageGrads::zeros(rendered.width, rendered.height);
    let mut terms = LossTerms { ssim: 1.0, ..Default::default() };
    let w_l1 = 1.0 - config.lambda_ssim;
    if w_l1 != 0.0 {
        let (value, grad) = l1_color(&rendered.color, target.color, target.mask);
        terms.l1 = value;
        for (out, g) in v.v_color.iter_mut().zip(&grad) {
            for ch in 0..3 {
                out[ch] += w_l1 * g[ch];
            }
        }
    }
    if config.lambda_ssim != 0.0 {
        let (value, grad) = ssim(&rendered.color, target.color, rendered.width, rendered.height, target.mask);
        terms.ssim = value;
        // d(1 − SSIM) = −dSSIM.
        for (out, g) in v.v_color.iter_mut().zip(&grad) {
            for ch in 0..3 {
                out[ch] -= config.lambda_ssim * g[ch];
            }
        }
    }
    terms.rgb = w_l1 * terms.l1 + config.lambda_ssim * (1.0 - terms.ssim);
    if let Some(observed) = target.depth {
        // With `depth_over_alpha` the terms see D/A (0 where A ≤ ½), and only the pixels that have it.
        let over_alpha = config.depth_over_alpha.then(|| depth_over_alpha(rendered));
        let covered: Option<Vec<bool>> = over_alpha
            .as_ref()
            .map(|d| d.iter().enumerate().map(|(p, &d)| d > 0.0 && target.mask.is_none_or(|m| m[p])).collect());
        let (depth, mask) = match (&over_alpha, &covered) {
            (Some(d), Some(c)) => (d.as_slice(), Some(c.as_slice())),
            _ => (rendered.depth.as_slice(), target.mask),
        };
        let add = |weight: f32, grad: &[f32], v: &mut ImageGrads| {
            if over_alpha.is_some() {
                chain_over_alpha(rendered, grad, weight, &mut v.v_depth, &mut v.v_alpha);
            } else {
                for (out, g) in v.v_depth.iter_mut().zip(grad) {
                    *out += weight * g;
                }
            }
        };
        if config.lambda_depth != 0.0 {
            let (value, grad) = l1_depth(depth, observed, mask);
            terms.depth = value;
            add(config.lambda_depth, &grad, &mut v);
        }
        if config.lambda_normal != 0.0 {
            let (value, grad) = normal_consistency(depth, observed, &target.intrinsics, mask);
            terms.normal = value;
            add(config.lambda_normal, &grad, &mut v);
        }
    }
    let mut v_log_scales = vec![[0.0f32; 3]; log_scales.len()];
    if config.lambda_scale != 0.0 {
        let (value, grad) = scale_anisotropy(log_scales, config.r_allow);
        terms.scale = value;
        for (out, g) in v_log_scales.iter_mut().zip(&grad) {
            *out = g.map(|x| config.lambda_scale * x);
        }
    }
    if config.lambda_flat != 0.0 {
        terms.flat = add_flatness(log_scales, config.lambda_flat, &mut v_log_scales);
    }
    terms.total = terms.rgb
        + config.lambda_flat * terms.flat
        + config.lambda_depth * terms.depth
        + config.lambda_normal * terms.normal
        + config.lambda_scale * terms.scale;
    TotalLoss { terms, v_images: v, v_log_scales }
}
