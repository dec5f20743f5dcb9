//! Gradient-driven splitting of Gaussians (beyond the paper, whose only densification is voxel-guided:
//! one Gaussian per newly observed voxel). A voxel's Gaussian is about a voxel wide, so a texture finer
//! than that (a book's 1 cm stripes, a checker's edges) renders as its mean colour and stays wrong however
//! long it is optimized; what gives it away is the Gaussian's position gradient, which stays large while
//! the pixels on either side of it pull it both ways. As in 3DGS (Kerbl et al. 2023, Sec. 5), a Gaussian
//! whose mean screen-space position gradient over recent steps exceeds a threshold is split. Unlike 3DGS's
//! two children drawn at random from the parent, a surface Gaussian (a disc in the plane its voxel
//! measured) is split into four in its own plane: the quadtree step of the voxel grid it came from, the same
//! split on every run, and no child off the surface.
//!
//! [`SplitStats`] gathers the gradients during optimization (`crate::optimize::optimize_views_gathering`);
//! [`rows_to_split`] picks the rows; [`quad_split`] makes the children.

use dgsg_components::scene::GaussianRow;
use dgsg_components::splat::{GaussianGrads, GaussianParams, SplatCamera};
use glam::{Quat, Vec3};

/// Per row: the summed screen-space position gradient (see [`SplitStats::add`]) and the steps that gave it
/// one.
#[derive(Clone, Debug, Default)]
pub struct SplitStats {
    pub gradient_sum: Vec<f32>,
    pub steps: Vec<u32>,
}

impl SplitStats {
    pub fn new(rows: usize) -> Self {
        Self { gradient_sum: vec![0.0; rows], steps: vec![0; rows] }
    }

    /// Adds one step's gradients, taken against `camera` with a loss that counts `loss_pixels` pixels. A
    /// row's entry is the norm of its mean's gradient across the line of sight in pixels,
    /// |∂L/∂x_image| = |∂L/∂x_camera,⊥|·z/f, times the pixels the loss counts: the loss is a mean over its
    /// pixels, so this is the gradient of their sum, the same for a whole frame and for a crop of it.
    /// Rows without a gradient in this step (out of view, frozen) are not counted.
    pub fn add(&mut self, grads: &GaussianGrads, params: &GaussianParams, camera: &SplatCamera, loss_pixels: usize) {
        let n = grads.v_means.len().min(params.len());
        if self.gradient_sum.len() < n {
            self.gradient_sum.resize(n, 0.0);
            self.steps.resize(n, 0);
        }
        let camera_from_world = camera.world_from_camera.inverse();
        let rotation = camera.world_from_camera.matrix3;
        let focal = 0.5 * (camera.intrinsics.fx + camera.intrinsics.fy);
        let weight = loss_pixels as f32 / focal;
        for row in 0..n {
            let v = Vec3::from(grads.v_means[row]);
            if v == Vec3::ZERO || !v.is_finite() {
                continue;
            }
            let depth = camera_from_world.transform_point3(Vec3::from(params.means[row])).z;
            if depth <= 0.0 {
                continue;
            }
            // The gradient in camera axes: R is orthonormal, so Rᵀ·v.
            let v_camera = rotation.transpose() * glam::Vec3A::from(v);
            let across = (v_camera.x * v_camera.x + v_camera.y * v_camera.y).sqrt();
            self.gradient_sum[row] += across * depth * weight;
            self.steps[row] += 1;
        }
    }

    /// The mean over the steps that counted it (0 for none).
    pub fn mean(&self, row: usize) -> f32 {
        match self.steps.get(row) {
            Some(&s) if s > 0 => self.gradient_sum[row] / s as f32,
            _ => 0.0,
        }
    }
}

/// The rows to split: not frozen, a mean gradient (over at least `min_steps` steps) of at least `threshold`,
/// and a second-largest scale (the disc's smaller in-plane axis) of at least `min_scale` metres, so that the
/// children, half as wide, stay above half of it. Ascending.
pub fn rows_to_split(
    params: &GaussianParams,
    stats: &SplitStats,
    frozen: Option<&[bool]>,
    threshold: f32,
    min_scale: f32,
    min_steps: u32,
) -> Vec<u32> {
    (0..params.len())
        .filter(|&row| {
            !frozen.is_some_and(|f| f.get(row).copied().unwrap_or(false))
                && stats.steps.get(row).is_some_and(|&s| s >= min_steps.max(1))
                && stats.mean(row) >= threshold
                && in_plane_axes(params.log_scales[row]).1.1 >= min_scale.ln()
        })
        .map(|row| row as u32)
        .collect()
}

/// The two largest axes of a Gaussian with `log_scale`: (index, log-scale), the largest first. A disc's
/// in-plane axes; for a sphere, any two.
fn in_plane_axes(log_scale: [f32; 3]) -> ((usize, f32), (usize, f32)) {
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| log_scale[b].total_cmp(&log_scale[a]));
    ((order[0], log_scale[order[0]]), (order[1], log_scale[order[1]]))
}

/// Four children of `parent` in the plane of its two largest axes: each half as wide along both, centred a
/// half standard deviation from the parent's centre along each (the four quadrants of its core), with the
/// parent's thickness, rotation, colour and opacity. Their sum keeps the parent's footprint to first order
/// and leaves each child free to take one quadrant's colour.
pub fn quad_split(parent: &GaussianRow) -> [GaussianRow; 4] {
    let ((a, log_a), (b, log_b)) = in_plane_axes(parent.log_scale);
    let [w, x, y, z] = parent.rotation;
    let q = Quat::from_xyzw(x, y, z, w);
    let q = if q.length_squared() > 0.0 && q.is_finite() { q.normalize() } else { Quat::IDENTITY };
    let axis = |i: usize| q * Vec3::AXES[i];
    let step_a = axis(a) * (0.5 * log_a.exp());
    let step_b = axis(b) * (0.5 * log_b.exp());
    let mut log_scale = parent.log_scale;
    log_scale[a] -= std::f32::consts::LN_2;
    log_scale[b] -= std::f32::consts::LN_2;
    let mean = Vec3::from(parent.mean);
    [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)].map(|(sa, sb): (f32, f32)| GaussianRow {
        mean: (mean + step_a * sa + step_b * sb).to_array(),
        log_scale,
        ..*parent
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use dgsg_components::frame::Intrinsics;
    use glam::Affine3A;

    fn disc(normal: Vec3) -> GaussianRow {
        let q = Quat::from_rotation_arc(Vec3::Z, normal);
        GaussianRow {
            mean: [1.0, 2.0, 3.0],
            log_scale: [(0.02f32).ln(), (0.01f32).ln(), (0.002f32).ln()],
            rotation: [q.w, q.x, q.y, q.z],
            sh0: [0.1, 0.2, 0.3],
            opacity_logit: 0.4,
        }
    }

    #[test]
    fn a_disc_splits_into_its_four_quadrants_in_its_own_plane() {
        let normal = Vec3::new(1.0, 1.0, 0.5).normalize();
        let parent = disc(normal);
        let children = quad_split(&parent);
        let mean = Vec3::from(parent.mean);
        let centroid = children.iter().map(|c| Vec3::from(c.mean)).sum::<Vec3>() / 4.0;
        assert!((centroid - mean).length() < 1e-6, "the children are centred on the parent");
        for child in &children {
            let offset = Vec3::from(child.mean) - mean;
            assert!(offset.dot(normal).abs() < 1e-6, "a child off the surface: {offset:?}");
            // Half a standard deviation along each in-plane axis: √(0.01² + 0.005²).
            assert!((offset.length() - (0.01f32.powi(2) + 0.005f32.powi(2)).sqrt()).abs() < 1e-6);
            assert!((child.log_scale[0] - (0.01f32).ln()).abs() < 1e-6);
            assert!((child.log_scale[1] - (0.005f32).ln()).abs() < 1e-6);
            assert_eq!(child.log_scale[2], parent.log_scale[2], "the thickness stays");
            assert_eq!(
                (child.rotation, child.sh0, child.opacity_logit),
                (parent.rotation, parent.sh0, parent.opacity_logit)
            );
        }
        let mut means: Vec<[f32; 3]> = children.iter().map(|c| c.mean).collect();
        means.dedup();
        assert_eq!(means.len(), 4, "four distinct children");
    }

    fn camera() -> SplatCamera {
        SplatCamera {
            intrinsics: Intrinsics { width: 64, height: 48, fx: 50.0, fy: 50.0, cx: 32.0, cy: 24.0 },
            world_from_camera: Affine3A::IDENTITY,
        }
    }

    fn one_row(mean: [f32; 3], log_scale: f32) -> GaussianParams {
        let mut p = GaussianParams::default();
        p.push(Vec3::from(mean), Vec3::splat(log_scale), [1.0, 0.0, 0.0, 0.0], Vec3::splat(0.5), 0.5);
        p
    }

    fn grads(v_mean: [f32; 3]) -> GaussianGrads {
        GaussianGrads {
            v_means: vec![v_mean],
            v_log_scales: vec![[0.0; 3]],
            v_rotations: vec![[0.0; 4]],
            v_sh0: vec![[0.0; 3]],
            v_opacity_logits: vec![0.0],
        }
    }

    #[test]
    fn the_statistic_is_the_image_space_gradient_of_the_summed_loss_and_ignores_the_line_of_sight() {
        let params = one_row([0.0, 0.0, 2.0], (0.01f32).ln());
        let mut stats = SplitStats::new(1);
        // A step of δ pixels is δ·z/f metres across the line of sight at depth z: ∂L/∂x_image = ∂L/∂x·z/f.
        stats.add(&grads([0.3, 0.4, 0.0]), &params, &camera(), 100);
        assert!((stats.mean(0) - 0.5 * 2.0 / 50.0 * 100.0).abs() < 1e-5, "{}", stats.mean(0));
        // Along the line of sight the image does not move: nothing to add but a step.
        stats.add(&grads([0.0, 0.0, 7.0]), &params, &camera(), 100);
        assert_eq!(stats.steps[0], 2);
        assert!((stats.mean(0) - 1.0).abs() < 1e-5);
        // No gradient (out of view, frozen): not a step.
        stats.add(&grads([0.0; 3]), &params, &camera(), 100);
        assert_eq!(stats.steps[0], 2);
    }

    #[test]
    fn only_free_rows_above_the_threshold_and_wide_enough_split() {
        let mut params = one_row([0.0, 0.0, 2.0], (0.01f32).ln());
        params.push(Vec3::new(0.1, 0.0, 2.0), Vec3::splat((0.01f32).ln()), [1.0, 0.0, 0.0, 0.0], Vec3::splat(0.5), 0.5);
        params.push(
            Vec3::new(0.2, 0.0, 2.0),
            Vec3::splat((0.001f32).ln()),
            [1.0, 0.0, 0.0, 0.0],
            Vec3::splat(0.5),
            0.5,
        );
        params.push(Vec3::new(0.3, 0.0, 2.0), Vec3::splat((0.01f32).ln()), [1.0, 0.0, 0.0, 0.0], Vec3::splat(0.5), 0.5);
        let stats = SplitStats { gradient_sum: vec![2.0, 2.0, 2.0, 0.5], steps: vec![1, 1, 1, 1] };
        let frozen = [false, true, false, false];
        assert_eq!(rows_to_split(&params, &stats, Some(&frozen), 1.0, 0.004, 1), vec![0]);
        assert_eq!(rows_to_split(&params, &stats, None, 1.0, 0.004, 1), vec![0, 1]);
        assert_eq!(rows_to_split(&params, &stats, None, 1.0, 0.004, 2), Vec::<u32>::new());
    }
}
