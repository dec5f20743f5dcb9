//! L1 depth: mean |D̂ − D| over pixels with a valid observation (D > 0 and finite; depth 0 means invalid).

use super::{check_len, counts, sign};
use dgsg_components::splat::RenderOutput;

/// Rendered depth counts where the accumulated alpha exceeds this: the depth is divided by alpha, and at
/// lower alpha it is mostly the background's zero.
pub const RENDERED_ALPHA_MIN: f32 = 0.5;

/// A render's depth divided by its alpha where alpha exceeds [`RENDERED_ALPHA_MIN`], 0 elsewhere.
pub fn depth_over_alpha(images: &RenderOutput) -> Vec<f32> {
    images.depth.iter().zip(&images.alpha).map(|(&d, &a)| if a > RENDERED_ALPHA_MIN { d / a } else { 0.0 }).collect()
}

/// The gradient `v` of a loss with respect to one pixel's D/A, chained to its depth D and alpha A:
/// (∂/∂D, ∂/∂A) = (v/A, −v·D/A²). Relocalization's masked loss and the mapping loss share it.
#[inline]
pub fn over_alpha_chain(v: f32, depth: f32, alpha: f32) -> (f32, f32) {
    let inv = 1.0 / alpha;
    (v * inv, -v * depth * inv * inv)
}

/// Chains the gradient `v_over` of a loss with respect to D/A (see [`depth_over_alpha`]) to the render's
/// depth and alpha (see [`over_alpha_chain`]), adding `weight` times it to `v_depth` and `v_alpha`. Pixels
/// at or under [`RENDERED_ALPHA_MIN`] have no D/A and get nothing.
pub fn chain_over_alpha(images: &RenderOutput, v_over: &[f32], weight: f32, v_depth: &mut [f32], v_alpha: &mut [f32]) {
    for p in 0..v_over.len() {
        let a = images.alpha[p];
        if a > RENDERED_ALPHA_MIN && v_over[p] != 0.0 {
            let (d, da) = over_alpha_chain(weight * v_over[p], images.depth[p], a);
            v_depth[p] += d;
            v_alpha[p] += da;
        }
    }
}

/// Whether an observed depth is a measurement.
#[inline]
pub fn valid_depth(d: f32) -> bool {
    d > 0.0 && d.is_finite()
}

/// The loss and ∂L/∂rendered; pixels without a valid observation (or outside `mask`) do not count.
///
/// # Panics
/// When the slices differ in length.
pub fn l1_depth(rendered: &[f32], observed: &[f32], mask: Option<&[bool]>) -> (f32, Vec<f32>) {
    check_len("observed depth", observed.len(), rendered.len());
    if let Some(m) = mask {
        check_len("mask", m.len(), rendered.len());
    }
    let valid = |p: usize| counts(mask, p) && valid_depth(observed[p]);
    let pixels = (0..rendered.len()).filter(|&p| valid(p)).count();
    let mut grad = vec![0.0f32; rendered.len()];
    if pixels == 0 {
        return (0.0, grad);
    }
    let scale = 1.0 / pixels as f32;
    let mut sum = 0.0f64;
    for p in 0..rendered.len() {
        if valid(p) {
            let d = rendered[p] - observed[p];
            sum += d.abs() as f64;
            grad[p] = sign(d) * scale;
        }
    }
    ((sum / pixels as f64) as f32, grad)
}
