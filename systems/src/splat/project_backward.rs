//! Backward of stage 1: from each Gaussian's 2D gradients (summed over its tile intersections) to its
//! parameters, and to the camera pose.
//!
//! Chain, for one Gaussian (see `project` for the forward):
//!   conic Q = Σ₂⁻¹:       ∂L/∂Σ₂ = −Q (∂L/∂Q) Q
//!   Σ₂ = T Σ₃ Tᵀ + blur:  ∂L/∂T = 2 (∂L/∂Σ₂) T Σ₃,   ∂L/∂Σ₃ = Tᵀ (∂L/∂Σ₂) T
//!   Σ₃ = M Mᵀ, M = R S:   ∂L/∂M = 2 (∂L/∂Σ₃) M,  ∂L/∂R = (∂L/∂M) S,  ∂L/∂sₖ = ⟨(∂L/∂M)ₖ, Rₖ⟩
//!   T = J W:              ∂L/∂J = (∂L/∂T) Wᵀ,  ∂L/∂W += Jᵀ (∂L/∂T)
//!   J(p), xy(p), z(p):    ∂L/∂p_c;  p_c = W μ + t:  ∂L/∂μ = Wᵀ ∂L/∂p_c,  ∂L/∂W += (∂L/∂p_c) μᵀ,  ∂L/∂t = ∂L/∂p_c
//!   depth plane s = Q c:  ∂L/∂Q += (∂L/∂s) cᵀ,  ∂L/∂c = Q ∂L/∂s,  ∂L/∂xy −= s·∂L/∂z (z(p) = z + s·(p − xy))
//!   c = T Σ₃ w_z:         ∂L/∂T += (∂L/∂c) (Σ₃w_z)ᵀ,  ∂L/∂Σ₃ += sym(Tᵀ∂L/∂c · w_zᵀ),  ∂L/∂w_z = Σ₃ Tᵀ ∂L/∂c,
//!                         w_z the third row of W
//! The symmetric 2×2 conic is stored as (a, b, c) with b used twice in the power, so its matrix gradient has
//! b's gradient split over both off-diagonal entries.

use dgsg_components::gaussian::SH_C0;
use dgsg_components::splat::{GaussianGrads, GaussianParams, RasterSettings};
use glam::{Mat3A, Vec3A};
use rayon::prelude::*;

use super::camera::{CameraFromWorldGrad, CameraModel};
use super::project::{EwaTerms, Projected, conic_from_cov2d, depth_slope, ewa_terms, sigmoid};
use super::rasterize_backward::{ISECT_GRAD_LEN, IsectGrad, V_COLOR, V_CONIC, V_DEPTH, V_DEPTH_SLOPE, V_OPACITY, V_XY};

/// Gradients of one Gaussian's parameters.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ParamGrad {
    pub v_mean: [f32; 3],
    pub v_log_scale: [f32; 3],
    pub v_rotation: [f32; 4],
    pub v_sh0: [f32; 3],
    pub v_opacity_logit: f32,
}

/// One Gaussian's parameter gradients and its contribution (∂L/∂W, ∂L/∂t) to the camera gradient, from its
/// 2D gradients. `None` when the Gaussian is culled (then it received no 2D gradient either).
pub fn gaussian_backward(
    params: &GaussianParams,
    index: usize,
    camera: &CameraModel,
    settings: &RasterSettings,
    v2d: &IsectGrad,
) -> Option<(ParamGrad, Mat3A, Vec3A)> {
    gaussian_backward_with(params, index, camera, settings, v2d, true)
}

/// [`gaussian_backward`]'s camera terms alone (∂L/∂W, ∂L/∂t): the parameter gradients are left at zero and
/// not computed (pose refinement, where the map is frozen).
pub fn gaussian_camera_backward(
    params: &GaussianParams,
    index: usize,
    camera: &CameraModel,
    settings: &RasterSettings,
    v2d: &IsectGrad,
) -> Option<(Mat3A, Vec3A)> {
    gaussian_backward_with(params, index, camera, settings, v2d, false).map(|(_, v_w, v_t)| (v_w, v_t))
}

fn gaussian_backward_with(
    params: &GaussianParams,
    index: usize,
    camera: &CameraModel,
    settings: &RasterSettings,
    v2d: &IsectGrad,
    with_params: bool,
) -> Option<(ParamGrad, Mat3A, Vec3A)> {
    let e: EwaTerms = ewa_terms(params, index, camera, settings)?;
    let conic = conic_from_cov2d(e.cov2d)?;
    let [qa, qb, qc] = conic;

    // The depth plane's slope s = Q c: s₀ = a c₀ + b c₁, s₁ = b c₀ + c c₁ (b the scalar used twice).
    // Without depth planes s is the constant 0, and no gradient flows through it.
    let (slope, v_s0, v_s1) = if settings.depth_planes {
        (depth_slope(conic, e.depth_cross), v2d[V_DEPTH_SLOPE], v2d[V_DEPTH_SLOPE + 1])
    } else {
        ([0.0; 2], 0.0, 0.0)
    };
    let [cross0, cross1] = e.depth_cross;
    let v_qa = v2d[V_CONIC] + v_s0 * cross0;
    let v_qb = v2d[V_CONIC + 1] + v_s0 * cross1 + v_s1 * cross0;
    let v_qc = v2d[V_CONIC + 2] + v_s1 * cross1;
    let v_cross = [qa * v_s0 + qb * v_s1, qb * v_s0 + qc * v_s1];

    // ∂L/∂Q as a symmetric matrix, then ∂L/∂Σ₂ = −Q G Q.
    let (ga, gb, gc) = (v_qa, 0.5 * v_qb, v_qc);
    let m00 = ga * qa + gb * qb;
    let m01 = ga * qb + gb * qc;
    let m10 = gb * qa + gc * qb;
    let m11 = gb * qb + gc * qc;
    let s00 = -(qa * m00 + qb * m10);
    let s01 = -(qa * m01 + qb * m11);
    let s11 = -(qb * m01 + qc * m11);

    let [t0, t1] = e.t_rows;
    let (c0, c1) = (e.cov3d * t0, e.cov3d * t1);
    // cᵢ = Tᵢ·Σ₃w_z.
    let v_t0 = 2.0 * (s00 * c0 + s01 * c1) + v_cross[0] * e.cov_depth;
    let v_t1 = 2.0 * (s01 * c0 + s11 * c1) + v_cross[1] * e.cov_depth;
    let v_cov_depth = v_cross[0] * t0 + v_cross[1] * t1;

    // T rows are Wᵀ Jᵢ; w_z is W's third row.
    let w = camera.rotation;
    let v_j0 = w * v_t0;
    let v_j1 = w * v_t1;
    let v_w_cov = outer(e.j_rows[0], v_t0) + outer(e.j_rows[1], v_t1) + outer(Vec3A::Z, e.cov3d * v_cov_depth);

    let (x, y, z) = (e.p_cam.x, e.p_cam.y, e.p_cam.z);
    let (fx, fy) = (camera.fx, camera.fy);
    let (iz, iz2) = (1.0 / z, 1.0 / (z * z));
    let mut v_p = Vec3A::ZERO;
    // J = [[fx/z, 0, −fx·u/z], [0, fy/z, −fy·v/z]].
    v_p.z += -fx * iz2 * v_j0.x - fy * iz2 * v_j1.y + fx * e.u * iz2 * v_j0.z + fy * e.v * iz2 * v_j1.z;
    let v_u = -fx * iz * v_j0.z;
    let v_v = -fy * iz * v_j1.z;
    // A clamped tangent is a constant: no gradient flows through it to x (or y), as in the reference.
    if !e.u_clamped {
        v_p.x += v_u * iz;
        v_p.z -= v_u * e.u * iz;
    }
    if !e.v_clamped {
        v_p.y += v_v * iz;
        v_p.z -= v_v * e.v * iz;
    }
    // xy = (fx·x/z + cx, fy·y/z + cy), moved by alpha and by the depth plane (∂z(p)/∂xy = −s).
    let v_z = v2d[V_DEPTH];
    let (v_mx, v_my) = (v2d[V_XY] - slope[0] * v_z, v2d[V_XY + 1] - slope[1] * v_z);
    v_p.x += v_mx * fx * iz;
    v_p.y += v_my * fy * iz;
    v_p.z -= (v_mx * fx * x + v_my * fy * y) * iz2;
    v_p.z += v_z;

    let mean = Vec3A::from_array(params.means[index]);
    let v_w = v_w_cov + outer(v_p, mean);
    if !with_params {
        return (v_w.is_finite() && v_p.is_finite()).then_some((ParamGrad::default(), v_w, v_p));
    }
    let v_mean = (w.transpose() * v_p).to_array();
    let axis = camera.depth_axis;
    let v_cov3d = s00 * outer(t0, t0)
        + s01 * (outer(t0, t1) + outer(t1, t0))
        + s11 * outer(t1, t1)
        + 0.5 * (outer(v_cov_depth, axis) + outer(axis, v_cov_depth));
    let v_rs = 2.0 * (v_cov3d * e.rs);
    let v_rotation_matrix = Mat3A::from_cols(v_rs.x_axis * e.scale.x, v_rs.y_axis * e.scale.y, v_rs.z_axis * e.scale.z);
    let v_scale = Vec3A::new(
        v_rs.x_axis.dot(e.rotation.x_axis),
        v_rs.y_axis.dot(e.rotation.y_axis),
        v_rs.z_axis.dot(e.rotation.z_axis),
    );
    let v_log_scale = (v_scale * e.scale).to_array();
    let v_rotation = quat_backward(e.quat, e.quat_norm, &v_rotation_matrix);
    let opacity = sigmoid(params.opacity_logits[index]);
    let v_opacity_logit = v2d[V_OPACITY] * opacity * (1.0 - opacity);
    let v_sh0 = [0, 1, 2].map(|ch| SH_C0 * v2d[V_COLOR + ch]);
    let grads = ParamGrad { v_mean, v_log_scale, v_rotation, v_sh0, v_opacity_logit };
    // Overflow in a near-degenerate Gaussian must not leak into the pose sum or the optimizer.
    let finite = grads
        .v_mean
        .iter()
        .chain(&grads.v_log_scale)
        .chain(&grads.v_rotation)
        .chain(&grads.v_sh0)
        .all(|v| v.is_finite())
        && grads.v_opacity_logit.is_finite()
        && v_w.is_finite()
        && v_p.is_finite();
    finite.then_some((grads, v_w, v_p))
}

#[inline]
fn outer(a: Vec3A, b: Vec3A) -> Mat3A {
    Mat3A::from_cols(a * b.x, a * b.y, a * b.z)
}

/// ∂L/∂q (stored, unnormalized) from ∂L/∂R, R the rotation of the normalized q̂ = q/|q|.
pub fn quat_backward(q: [f32; 4], norm: f32, v_r: &Mat3A) -> [f32; 4] {
    let [w, x, y, z] = q;
    // g(i, j) = ∂L/∂R[i][j] (glam is column-major).
    let g = |i: usize, j: usize| v_r.col(j)[i];
    let dw = 2.0 * (-z * g(0, 1) + y * g(0, 2) + z * g(1, 0) - x * g(1, 2) - y * g(2, 0) + x * g(2, 1));
    let dx = 2.0
        * (y * g(0, 1) + z * g(0, 2) + y * g(1, 0) - 2.0 * x * g(1, 1) - w * g(1, 2) + z * g(2, 0) + w * g(2, 1)
            - 2.0 * x * g(2, 2));
    let dy = 2.0
        * (-2.0 * y * g(0, 0) + x * g(0, 1) + w * g(0, 2) + x * g(1, 0) + z * g(1, 2) - w * g(2, 0) + z * g(2, 1)
            - 2.0 * y * g(2, 2));
    let dz = 2.0
        * (-2.0 * z * g(0, 0) - w * g(0, 1) + x * g(0, 2) + w * g(1, 0) - 2.0 * z * g(1, 1)
            + y * g(1, 2)
            + x * g(2, 0)
            + y * g(2, 1));
    // Through the normalization: remove the radial part and divide by the norm.
    let v = [dw, dx, dy, dz];
    let radial: f32 = (0..4).map(|i| q[i] * v[i]).sum();
    [0, 1, 2, 3].map(|i| (v[i] - q[i] * radial) / norm)
}

/// Global Gaussians per parallel task of the backward projection.
const BACKWARD_CHUNK: usize = 4096;

/// Where each compact Gaussian's intersection gradients are: its depth rank, the rank's range of unsorted
/// intersections, and where each of those went in the tile-sorted gradient buffer.
pub struct IsectLookup<'a> {
    pub rank_of_compact: &'a [u32],
    pub offsets: &'a [usize],
    pub sorted_from_unsorted: &'a [u32],
    pub isect_grads: &'a [IsectGrad],
}

impl IsectLookup<'_> {
    /// Σ of each depth rank's intersection gradients, in intersection order (deterministic), indexed by rank.
    ///
    /// By rank, not by compact index: a rank's intersections are contiguous in `sorted_from_unsorted`, so the
    /// only random reads are of the gradients themselves, and they are independent of each other — the
    /// processor overlaps them, where a lookup chain compact → rank → offset → slot → gradient would stall on
    /// every step.
    ///
    /// With `wanted`, only the ranks it marks are summed; the others' sums are zero.
    pub fn sum_by_rank(&self, wanted: Option<&[bool]>) -> Vec<IsectGrad> {
        let ranks = self.offsets.len().saturating_sub(1);
        (0..ranks)
            .into_par_iter()
            .with_min_len(1024)
            .map(|rank| {
                let mut sum = [0.0f32; ISECT_GRAD_LEN];
                if wanted.is_some_and(|w| !w[rank]) {
                    return sum;
                }
                for u in self.offsets[rank]..self.offsets[rank + 1] {
                    let g = &self.isect_grads[self.sorted_from_unsorted[u] as usize];
                    for q in 0..ISECT_GRAD_LEN {
                        sum[q] += g[q];
                    }
                }
                sum
            })
            .collect()
    }
}

/// Compact Gaussians per parallel task of the pose-only backward projection.
const POSE_CHUNK: usize = 2048;

/// The camera gradient alone (pose refinement: the map is frozen). Visits only the projected Gaussians and
/// writes no per-Gaussian gradient, so its cost follows what the camera sees, not the size of the map. The
/// same per-Gaussian terms as [`project_backward`], reduced in fixed chunks: deterministic.
pub fn project_backward_pose(
    params: &GaussianParams,
    camera: &CameraModel,
    settings: &RasterSettings,
    projected: &Projected,
    lookup: &IsectLookup<'_>,
) -> CameraFromWorldGrad {
    let v2d_by_rank = lookup.sum_by_rank(None);
    let compact = projected.global_from_compact.len();
    let chunks: Vec<usize> = (0..compact.div_ceil(POSE_CHUNK)).collect();
    let partial: Vec<CameraFromWorldGrad> = chunks
        .into_par_iter()
        .map(|chunk| {
            let mut camera_grad = CameraFromWorldGrad::default();
            for c in chunk * POSE_CHUNK..((chunk + 1) * POSE_CHUNK).min(compact) {
                let v2d = v2d_by_rank[lookup.rank_of_compact[c] as usize];
                if v2d.iter().all(|&v| v == 0.0) {
                    continue;
                }
                let global = projected.global_from_compact[c] as usize;
                if let Some((v_w, v_t)) = gaussian_camera_backward(params, global, camera, settings, &v2d) {
                    camera_grad.add(v_w, v_t);
                }
            }
            camera_grad
        })
        .collect();
    partial.iter().fold(CameraFromWorldGrad::default(), |acc, p| acc.merged(p))
}

/// Parameter gradients of every Gaussian (zero for those not projected) and the camera gradient. With
/// `wanted_by_rank`, only of the Gaussians it marks by depth rank: theirs are the same bit for bit, every
/// other Gaussian's gradients are zero and left out of the camera gradient.
pub fn project_backward(
    params: &GaussianParams,
    camera: &CameraModel,
    settings: &RasterSettings,
    projected: &Projected,
    lookup: &IsectLookup<'_>,
    wanted_by_rank: Option<&[bool]>,
) -> (GaussianGrads, CameraFromWorldGrad) {
    let n = params.len();
    let v2d_by_rank = lookup.sum_by_rank(wanted_by_rank);
    let mut grads = GaussianGrads::zeros(n);
    // Fixed chunks of global indices, each writing only its own slices; compact order is ascending global
    // order, so a chunk's compact Gaussians are one contiguous range found by binary search.
    let jobs: Vec<_> = grads
        .v_means
        .chunks_mut(BACKWARD_CHUNK)
        .zip(grads.v_log_scales.chunks_mut(BACKWARD_CHUNK))
        .zip(grads.v_rotations.chunks_mut(BACKWARD_CHUNK))
        .zip(grads.v_sh0.chunks_mut(BACKWARD_CHUNK))
        .zip(grads.v_opacity_logits.chunks_mut(BACKWARD_CHUNK))
        .enumerate()
        .collect();
    let partial_camera: Vec<CameraFromWorldGrad> = jobs
        .into_par_iter()
        .map(|(chunk, ((((v_means, v_log_scales), v_rotations), v_sh0), v_logits))| {
            let g0 = (chunk * BACKWARD_CHUNK) as u32;
            let g1 = g0 + v_means.len() as u32;
            let c0 = projected.global_from_compact.partition_point(|&g| g < g0);
            let c1 = projected.global_from_compact.partition_point(|&g| g < g1);
            let mut camera_grad = CameraFromWorldGrad::default();
            // Gathered in one tight loop first: the reads are random but independent, so they overlap, where
            // one read per iteration of the long loop below would wait for memory every time.
            let v2ds: Vec<IsectGrad> = (c0..c1).map(|c| v2d_by_rank[lookup.rank_of_compact[c] as usize]).collect();
            for (compact, v2d) in (c0..c1).zip(v2ds) {
                if v2d.iter().all(|&v| v == 0.0) {
                    continue;
                }
                let global = projected.global_from_compact[compact] as usize;
                let Some((pg, v_w, v_t)) = gaussian_backward(params, global, camera, settings, &v2d) else { continue };
                let at = global - g0 as usize;
                v_means[at] = pg.v_mean;
                v_log_scales[at] = pg.v_log_scale;
                v_rotations[at] = pg.v_rotation;
                v_sh0[at] = pg.v_sh0;
                v_logits[at] = pg.v_opacity_logit;
                camera_grad.add(v_w, v_t);
            }
            camera_grad
        })
        .collect();
    // Reduced in chunk order: the same sum whatever the number of threads.
    let camera_grad = partial_camera.iter().fold(CameraFromWorldGrad::default(), |acc, p| acc.merged(p));
    (grads, camera_grad)
}
