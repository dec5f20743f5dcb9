//! Pruning of nearly transparent and overly large Gaussians (Sec. III-C), compacting the parameters and the
//! optimizer state together.

use dgsg_components::config::OptimConfig;
use dgsg_components::splat::GaussianParams;

use crate::splat::project::sigmoid;
use dgsg_components::splat::GaussianMoments;

/// Whether Gaussian `i` stays: opacity ≥ prune_opacity, largest scale ≤ prune_max_scale, and every parameter
/// finite (a non-finite Gaussian is culled by the rasterizer and can never recover).
pub fn keeps(params: &GaussianParams, i: usize, config: &OptimConfig) -> bool {
    let finite = params.means[i]
        .iter()
        .chain(&params.log_scales[i])
        .chain(&params.rotations[i])
        .chain(&params.sh0[i])
        .all(|v| v.is_finite())
        && params.opacity_logits[i].is_finite();
    let max_log_scale = params.log_scales[i].iter().copied().fold(f32::NEG_INFINITY, f32::max);
    finite && sigmoid(params.opacity_logits[i]) >= config.prune_opacity && max_log_scale.exp() <= config.prune_max_scale
}

/// Indices of the Gaussians that stay, ascending: `old_from_new`.
pub fn kept_indices(params: &GaussianParams, config: &OptimConfig) -> Vec<u32> {
    (0..params.len()).filter(|&i| keeps(params, i, config)).map(|i| i as u32).collect()
}

/// Keeps the Gaussians listed in `old_from_new` in parameters and optimizer state alike.
pub fn compact(params: &mut GaussianParams, adam: &mut GaussianMoments, old_from_new: &[u32]) {
    *params = params.gather(old_from_new);
    adam.gather(old_from_new);
}

/// Prunes in place and returns `old_from_new`, so callers can compact their own per-Gaussian arrays (labels,
/// entity ids) the same way.
pub fn prune(params: &mut GaussianParams, adam: &mut GaussianMoments, config: &OptimConfig) -> Vec<u32> {
    let old_from_new = kept_indices(params, config);
    compact(params, adam, &old_from_new);
    old_from_new
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    #[test]
    fn transparent_large_and_broken_gaussians_go_and_state_follows() {
        let config = OptimConfig::default();
        let mut p = GaussianParams::default();
        let unit = [1.0, 0.0, 0.0, 0.0];
        p.push(Vec3::ZERO, Vec3::splat(-3.0), unit, Vec3::splat(0.5), 0.5); // keep
        p.push(Vec3::ONE, Vec3::splat(-3.0), unit, Vec3::splat(0.5), 0.001); // transparent
        p.push(Vec3::ONE, Vec3::new(-3.0, 0.0, -3.0), unit, Vec3::splat(0.5), 0.5); // 1 m > 0.5 m
        p.push(Vec3::new(f32::NAN, 0.0, 0.0), Vec3::splat(-3.0), unit, Vec3::splat(0.5), 0.5); // broken
        p.push(Vec3::splat(2.0), Vec3::splat(-2.0), unit, Vec3::splat(0.5), 0.9); // keep
        let mut adam = GaussianMoments::new(5);
        adam.steps = vec![10, 11, 12, 13, 14];
        let old_from_new = prune(&mut p, &mut adam, &config);
        assert_eq!(old_from_new, vec![0, 4]);
        assert_eq!(p.len(), 2);
        assert!(p.consistent());
        assert_eq!(p.means[1], [2.0; 3]);
        assert_eq!(adam.steps, vec![10, 14]);
        assert_eq!(adam.len(), 2);
    }
}
