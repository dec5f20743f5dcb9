//! Adam over the Gaussian parameters, one learning rate per parameter group, moments stored per Gaussian as
//! structure of arrays; and Adam over a camera pose's SE(3) tangent.
//!
//! The state follows the map: `append_zeroed` gives densified Gaussians zero moments and a zero step count,
//! `gather` (used by pruning) compacts the moments with the parameters. Each Gaussian keeps its own step
//! count for the bias correction, so a Gaussian added late is not treated as if it had been optimized since
//! the start.

use dgsg_components::config::OptimConfig;
use dgsg_components::splat::{GROUP_WIDTHS, GaussianGrads, GaussianParams};
use glam::Affine3A;
use rayon::prelude::*;

use crate::splat::camera::apply_pose_delta;

pub use dgsg_components::splat::GaussianMoments;

/// Elements per parallel task of the update.
const ADAM_CHUNK: usize = 8192;

/// One Adam group update over flat arrays with `k` values per Gaussian.
#[allow(clippy::too_many_arguments)]
fn update_group(
    params: &mut [f32],
    first: &mut [f32],
    second: &mut [f32],
    grads: &[f32],
    steps: &[u32],
    active: &[bool],
    k: usize,
    lr: f32,
    config: &OptimConfig,
) {
    let (b1, b2, eps) = (config.beta1, config.beta2, config.epsilon);
    let chunk = ADAM_CHUNK * k;
    params
        .par_chunks_mut(chunk)
        .zip(first.par_chunks_mut(chunk))
        .zip(second.par_chunks_mut(chunk))
        .zip(grads.par_chunks(chunk))
        .enumerate()
        .for_each(|(c, (((p, m), v), g))| {
            for (j, values) in (0..p.len()).step_by(k).enumerate() {
                let gaussian = c * ADAM_CHUNK + j;
                if !active[gaussian] {
                    continue;
                }
                // Bias correction with this Gaussian's own step count, once for its k values (`powi` is a
                // libm call).
                let t = steps[gaussian] as i32;
                let (c1, c2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
                for i in values..values + k {
                    m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                    v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                    let m_hat = m[i] / c1;
                    let v_hat = v[i] / c2;
                    p[i] -= lr * m_hat / (v_hat.sqrt() + eps);
                }
            }
        });
}

/// Whether Gaussian `i` takes a step: not frozen, and its gradient finite and not all zero.
fn takes_step(grads: &GaussianGrads, i: usize, frozen: Option<&[bool]>) -> bool {
    if frozen.is_some_and(|f| f[i]) {
        return false;
    }
    let values = grads.v_means[i]
        .iter()
        .chain(&grads.v_log_scales[i])
        .chain(&grads.v_rotations[i])
        .chain(&grads.v_sh0[i])
        .chain(std::iter::once(&grads.v_opacity_logits[i]));
    let (mut finite, mut nonzero) = (true, false);
    for v in values {
        finite &= v.is_finite();
        nonzero |= *v != 0.0;
    }
    finite && nonzero
}

/// One Adam step. A Gaussian is updated (and its step count advanced) only when its gradient is finite and
/// not all zero, and it is not `frozen`: Gaussians outside the view keep still instead of coasting on old
/// momentum, frozen background stays where it is, and a non-finite gradient cannot poison the moments.
/// Returns which Gaussians moved.
///
/// # Panics
/// When the gradients, `frozen` or the moments do not have one entry per Gaussian.
pub fn step(
    moments: &mut GaussianMoments,
    params: &mut GaussianParams,
    grads: &GaussianGrads,
    config: &OptimConfig,
    frozen: Option<&[bool]>,
) -> Vec<bool> {
    let n = params.len();
    assert!(
        params.consistent() && grads.len() == n && moments.len() == n,
        "adam: parameters, gradients and state differ in length"
    );
    if let Some(f) = frozen {
        assert_eq!(f.len(), n, "adam: frozen has {} entries for {n} Gaussians", f.len());
    }
    let active: Vec<bool> = (0..n).into_par_iter().map(|i| takes_step(grads, i, frozen)).collect();
    moments.steps.par_iter_mut().zip(&active).for_each(|(t, &a)| *t += a as u32);
    let lrs = [config.lr_mean, config.lr_log_scale, config.lr_rotation, config.lr_sh0, config.lr_opacity];
    let GaussianMoments { first, second, steps } = moments;
    let groups = params.groups_mut().into_iter().zip(first.groups_mut()).zip(second.groups_mut()).zip(grads.groups());
    for ((((p, m), v), g), (k, lr)) in groups.zip(GROUP_WIDTHS.into_iter().zip(lrs)) {
        update_group(p, m, v, g, steps, &active, k, lr, config);
    }
    active
}

/// Adam on the 6-vector pose tangent (translation, rotation; see `splat::camera`), with separate learning rates.
/// Each step applies `world_from_camera ← world_from_camera · exp(−lr · m̂ / (√v̂ + ε))`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseAdam {
    pub lr_translation: f32,
    pub lr_rotation: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub epsilon: f32,
    first: [f32; 6],
    second: [f32; 6],
    steps: u32,
}

impl PoseAdam {
    pub fn new(lr_translation: f32, lr_rotation: f32) -> Self {
        // ε relative to gradients of order 1e-3..1: small enough not to damp them, large enough to avoid 0/0.
        Self {
            lr_translation,
            lr_rotation,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-12,
            first: [0.0; 6],
            second: [0.0; 6],
            steps: 0,
        }
    }

    pub fn step(&mut self, world_from_camera: &Affine3A, v_pose: [f32; 6]) -> Affine3A {
        if !v_pose.iter().all(|v| v.is_finite()) {
            return *world_from_camera;
        }
        self.steps += 1;
        let t = self.steps as i32;
        let mut delta = [0.0f32; 6];
        for k in 0..6 {
            let g = v_pose[k];
            self.first[k] = self.beta1 * self.first[k] + (1.0 - self.beta1) * g;
            self.second[k] = self.beta2 * self.second[k] + (1.0 - self.beta2) * g * g;
            let m_hat = self.first[k] / (1.0 - self.beta1.powi(t));
            let v_hat = self.second[k] / (1.0 - self.beta2.powi(t));
            let lr = if k < 3 { self.lr_translation } else { self.lr_rotation };
            delta[k] = -lr * m_hat / (v_hat.sqrt() + self.epsilon);
        }
        apply_pose_delta(world_from_camera, delta)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(n: usize) -> GaussianParams {
        let mut p = GaussianParams::default();
        for i in 0..n {
            p.push(
                glam::Vec3::splat(i as f32),
                glam::Vec3::splat(-3.0),
                [1.0, 0.0, 0.0, 0.0],
                glam::Vec3::splat(0.5),
                0.5,
            );
        }
        p
    }

    #[test]
    fn first_step_moves_each_parameter_by_its_learning_rate_against_the_gradient() {
        let config = OptimConfig::default();
        let mut p = params(3);
        let before = p.clone();
        let mut g = GaussianGrads::zeros(3);
        g.v_means[0] = [2.0, -0.5, 0.0];
        g.v_opacity_logits[0] = 1.0;
        g.v_sh0[2] = [-4.0, 0.0, 0.0];
        let mut adam = GaussianMoments::new(3);
        step(&mut adam, &mut p, &g, &config, None);
        // Bias-corrected first step: Δ = −lr·sign(g) (|g| ≫ ε).
        assert!((p.means[0][0] - (before.means[0][0] - config.lr_mean)).abs() < 1e-6);
        assert!((p.means[0][1] - (before.means[0][1] + config.lr_mean)).abs() < 1e-6);
        assert_eq!(p.means[0][2], before.means[0][2]);
        assert!((p.opacity_logits[0] - (before.opacity_logits[0] - config.lr_opacity)).abs() < 1e-6);
        assert!((p.sh0[2][0] - (before.sh0[2][0] + config.lr_sh0)).abs() < 1e-6);
        // Gaussian 1 had no gradient: untouched, no step counted.
        assert_eq!(p.means[1], before.means[1]);
        assert_eq!(adam.steps, vec![1, 0, 1]);
    }

    #[test]
    fn frozen_and_non_finite_gradients_do_not_move_or_count() {
        let config = OptimConfig::default();
        let mut p = params(2);
        let before = p.clone();
        let mut g = GaussianGrads::zeros(2);
        g.v_means[0] = [1.0, 1.0, 1.0];
        g.v_means[1] = [f32::NAN, 1.0, 1.0];
        let mut adam = GaussianMoments::new(2);
        step(&mut adam, &mut p, &g, &config, Some(&[true, false]));
        assert_eq!(p, before);
        assert_eq!(adam.steps, vec![0, 0]);
        assert!(adam.first.v_means.iter().flatten().all(|v| *v == 0.0));
    }

    #[test]
    fn appended_gaussians_start_from_zero_and_gather_keeps_state_with_its_gaussian() {
        let config = OptimConfig::default();
        let mut p = params(2);
        let mut adam = GaussianMoments::new(2);
        let mut g = GaussianGrads::zeros(2);
        g.v_means = vec![[1.0; 3], [2.0; 3]];
        step(&mut adam, &mut p, &g, &config, None);
        adam.append_zeroed(1);
        assert_eq!(adam.len(), 3);
        assert_eq!(adam.steps, vec![1, 1, 0]);
        assert_eq!(adam.first.v_means[2], [0.0; 3]);
        let m1 = adam.first.v_means[1];
        adam.gather(&[2, 1]);
        assert_eq!(adam.steps, vec![0, 1]);
        assert_eq!(adam.first.v_means, vec![[0.0; 3], m1]);
    }
}
