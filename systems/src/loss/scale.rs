//! Scale anisotropy, the paper's L_scale:
//! L = (1/|G*|) Σ_{G ∈ G*} max(0, log(max(s) / (min(s)·r_allow))), G* the Gaussians that violate the ratio.
//!
//! With log-scales ℓ this is max(ℓ) − min(ℓ) − ln r_allow per violator, so the gradient is +1/|G*| on the
//! largest log-scale and −1/|G*| on the smallest (the first of equal ones). The mean is over the violators,
//! as in the paper, not over all Gaussians: the penalty does not fade as the map grows.

/// L_scale and ∂L/∂log_scales. Gaussians with non-finite log-scales are left out (the rasterizer culls them).
pub fn scale_anisotropy(log_scales: &[[f32; 3]], r_allow: f32) -> (f32, Vec<[f32; 3]>) {
    let limit = r_allow.ln();
    let mut grad = vec![[0.0f32; 3]; log_scales.len()];
    let mut violators = Vec::new();
    let mut sum = 0.0f64;
    for (i, ls) in log_scales.iter().enumerate() {
        if !ls.iter().all(|v| v.is_finite()) {
            continue;
        }
        let (mut hi, mut lo) = (0, 0);
        for k in 1..3 {
            if ls[k] > ls[hi] {
                hi = k;
            }
            if ls[k] < ls[lo] {
                lo = k;
            }
        }
        let excess = ls[hi] - ls[lo] - limit;
        if excess > 0.0 {
            sum += excess as f64;
            violators.push((i, hi, lo));
        }
    }
    if violators.is_empty() {
        return (0.0, grad);
    }
    let share = 1.0 / violators.len() as f32;
    for (i, hi, lo) in violators.iter().copied() {
        grad[i][hi] += share;
        grad[i][lo] -= share;
    }
    ((sum / violators.len() as f64) as f32, grad)
}

/// Beyond the paper (`loss.lambda_flat`): the mean smallest standard deviation
/// of the Gaussians, metres, L = (1/N) Σ min(s), and ∂L/∂log_scales (s_min/N on the smallest log-scale of
/// each). A surface's Gaussians are flat along its normal; without it they grow round (the maps' smallest
/// scales have their median at 1.1–1.4 cm), which thickens thin objects' boxes. Non-finite log-scales are
/// left out.
pub fn flatness(log_scales: &[[f32; 3]]) -> (f32, Vec<[f32; 3]>) {
    let mut grad = vec![[0.0f32; 3]; log_scales.len()];
    let value = add_flatness(log_scales, 1.0, &mut grad);
    (value, grad)
}

/// [`flatness`]'s value, its gradient times `weight` added to `v_log_scales` in place (the optimizer's
/// buffer: no per-Gaussian allocation at each iteration).
pub fn add_flatness(log_scales: &[[f32; 3]], weight: f32, v_log_scales: &mut [[f32; 3]]) -> f32 {
    let finite = |ls: &[f32; 3]| ls.iter().all(|v| v.is_finite());
    let count = log_scales.iter().filter(|ls| finite(ls)).count();
    if count == 0 {
        return 0.0;
    }
    let share = 1.0 / count as f32;
    let mut sum = 0.0f64;
    for (ls, out) in log_scales.iter().zip(v_log_scales.iter_mut()).filter(|(ls, _)| finite(ls)) {
        let lo = (1..3).fold(0, |lo, k| if ls[k] < ls[lo] { k } else { lo });
        let s = ls[lo].exp();
        sum += s as f64;
        out[lo] += weight * (s * share);
    }
    (sum * share as f64) as f32
}
