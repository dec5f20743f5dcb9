//! Stage 1, project: cull each Gaussian, and give the survivors a 2D mean, conic, depth, colour, opacity and
//! the pixel rectangle of their footprint.
//!
//! Comparisons are written negated (`!(x >= near)`) where NaN must fail them.
//!
//! EWA splatting as in the reference 3DGS: Σ₂ = J W Σ₃ Wᵀ Jᵀ + blur·I with Σ₃ = R S Sᵀ Rᵀ, W the rotation of
//! camera_from_world and J the Jacobian of the perspective projection at the mean, whose x/z, y/z are clamped
//! to a widened frustum.
//!
//! With `depth_planes` (the default: see docs/ARCHITECTURE.md), depth is a plane per Gaussian, not the
//! depth of its mean: under the same affine approximation, the pixel
//! offset Δ = J W δ and the depth offset δz = w_z·δ (w_z the third row of W) of a point δ from the mean are
//! jointly Gaussian, and the depth where the ray of pixel Δ meets the Gaussian's peak density is the
//! conditional mean z + sᵀΔ with s = Σ₂⁻¹ c, c = J W Σ₃ w_z (the covariance of pixel and depth). For a flat
//! Gaussian that is the depth of its plane at that pixel; the depth of the mean over the whole footprint
//! instead makes an obliquely seen floor render centimetres nearer than it is, because the front-to-back
//! weights favour the Gaussians nearer the camera. Σ₂ includes the blur, which only tempers s. Without
//! `depth_planes` s = 0: the plane is flat in the image, and every kernel computes the mean's depth exactly.

#![allow(clippy::neg_cmp_op_on_partial_ord)]

use dgsg_components::gaussian::SH_C0;
use dgsg_components::splat::{GaussianParams, RasterSettings};
use glam::{Mat3A, Vec3A};
use rayon::prelude::*;

use super::camera::{CameraModel, to_camera};
use super::fast_exp::exp_fast;

/// One projected Gaussian: one 64-byte cache line, because the tile kernels read these in the random order of
/// their tile lists, and one line per read beats six scattered arrays.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[repr(C, align(64))]
pub struct Splat2d {
    /// Pixel coordinates of the mean (pixel centres at +0.5).
    pub xy: [f32; 2],
    /// Camera-space z of the mean, metres: the sort key, and the depth plane's value at the mean.
    pub depth: f32,
    /// Upper triangle (a, b, c) of Σ₂⁻¹: power = −½(a dx² + c dy²) − b dx dy.
    pub conic: [f32; 3],
    /// sigmoid(opacity logit).
    pub opacity: f32,
    /// 0.5 + SH_C0·sh0, not clamped: with degree-0 SH the colour is linear in sh0, and a clamp would only add
    /// a flat region with zero gradient; the losses pull colours back into [0, 1] where it matters.
    pub color: [f32; 3],
    /// Pixels [x0, y0, x1, y1) (max exclusive) of the ellipse where opacity·G ≥ alpha_min, clipped to the image;
    /// never empty. This is the Gaussian's support: the kernels never let it touch a pixel outside.
    pub rect: [u32; 4],
    /// ∂depth/∂(pixel x, y) of the Gaussian's depth plane: a pixel p sees depth `depth + s·(p − xy)`
    /// ([`super::rasterize::RowDepth`]).
    pub depth_slope: [f32; 2],
}

/// The projected, visible Gaussians in compact order (ascending global index).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Projected {
    pub global_from_compact: Vec<u32>,
    pub splats: Vec<Splat2d>,
    /// `splats[i].depth` and `splats[i].rect` again, contiguous: the depth sort and the intersection pass
    /// read only these, the latter in depth order (at random), and 4 or 16 bytes beat 64 per read.
    pub depth: Vec<f32>,
    pub rect: Vec<[u32; 4]>,
}

impl Projected {
    pub fn len(&self) -> usize {
        self.global_from_compact.len()
    }

    pub fn is_empty(&self) -> bool {
        self.global_from_compact.is_empty()
    }

    fn push(&mut self, global: u32, s: Splat2d) {
        self.global_from_compact.push(global);
        self.depth.push(s.depth);
        self.rect.push(s.rect);
        self.splats.push(s);
    }

    /// Moves `other`'s splats to the end; `other` keeps its buffers for the next use.
    fn append(&mut self, other: &mut Projected) {
        self.global_from_compact.append(&mut other.global_from_compact);
        self.splats.append(&mut other.splats);
        self.depth.append(&mut other.depth);
        self.rect.append(&mut other.rect);
    }

    /// Empties it, keeping its buffers.
    pub fn clear(&mut self) {
        self.global_from_compact.clear();
        self.splats.clear();
        self.depth.clear();
        self.rect.clear();
    }

    fn reserve(&mut self, n: usize) {
        self.global_from_compact.reserve(n);
        self.splats.reserve(n);
        self.depth.reserve(n);
        self.rect.reserve(n);
    }
}

/// Intermediate values of the projection of one Gaussian, shared by the forward pass and its backward pass
/// (which recomputes them rather than storing 40 floats per Gaussian).
#[derive(Clone, Copy, Debug)]
pub struct EwaTerms {
    /// Normalized rotation [w, x, y, z] and the norm it had.
    pub quat: [f32; 4],
    pub quat_norm: f32,
    pub rotation: Mat3A,
    pub scale: Vec3A,
    /// M = R·diag(scale), so Σ₃ = M Mᵀ.
    pub rs: Mat3A,
    pub cov3d: Mat3A,
    pub p_cam: Vec3A,
    /// x/z and y/z after the frustum clamp, and whether the clamp was active.
    pub u: f32,
    pub v: f32,
    pub u_clamped: bool,
    pub v_clamped: bool,
    /// Rows of J (2×3) and of T = J W (2×3).
    pub j_rows: [Vec3A; 2],
    pub t_rows: [Vec3A; 2],
    /// Σ₂ upper triangle (a, b, c), blur included.
    pub cov2d: [f32; 3],
    /// Σ₃ w_z, and c = (T₀·Σ₃w_z, T₁·Σ₃w_z): the covariance of the pixel offset with the depth offset.
    pub cov_depth: Vec3A,
    pub depth_cross: [f32; 2],
}

/// Rotation matrix of a unit quaternion [w, x, y, z].
#[inline]
pub fn rotation_from_quat(q: [f32; 4]) -> Mat3A {
    let [w, x, y, z] = q;
    // Columns (glam is column-major) of the usual row-major formula.
    Mat3A::from_cols(
        Vec3A::new(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)),
        Vec3A::new(2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)),
        Vec3A::new(2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)),
    )
}

/// Quaternions shorter than this are culled: their direction is noise, and normalizing them would scale
/// their rotation gradient by 1/|q|.
pub const MIN_QUAT_NORM: f32 = 1e-6;

/// The EWA terms of Gaussian `index`, or `None` when it is culled: a non-finite parameter, a quaternion
/// shorter than [`MIN_QUAT_NORM`], a mean before the near plane, or a covariance that is not finite and
/// positive definite (huge scales overflow here).
pub fn ewa_terms(
    params: &GaussianParams,
    index: usize,
    camera: &CameraModel,
    settings: &RasterSettings,
) -> Option<EwaTerms> {
    let mean = Vec3A::from_array(params.means[index]);
    let log_scale = Vec3A::from_array(params.log_scales[index]);
    let q_raw = params.rotations[index];
    if !(mean.is_finite() && log_scale.is_finite() && q_raw.iter().all(|c| c.is_finite())) {
        return None;
    }
    let p_cam = to_camera(camera, mean);
    // `!(z >= near)` also culls a NaN depth.
    if !(p_cam.z >= settings.near) || !p_cam.is_finite() {
        return None;
    }
    let quat_norm = q_raw.iter().map(|c| c * c).sum::<f32>().sqrt();
    if !(quat_norm >= MIN_QUAT_NORM) || !quat_norm.is_finite() {
        return None;
    }
    let quat = q_raw.map(|c| c / quat_norm);
    let rotation = rotation_from_quat(quat);
    let scale = Vec3A::new(exp_fast(log_scale.x), exp_fast(log_scale.y), exp_fast(log_scale.z));
    let rs = Mat3A::from_cols(rotation.x_axis * scale.x, rotation.y_axis * scale.y, rotation.z_axis * scale.z);
    let cov3d = rs * rs.transpose();

    let z = p_cam.z;
    let u_raw = p_cam.x / z;
    let v_raw = p_cam.y / z;
    let u = u_raw.clamp(camera.tan_x[0], camera.tan_x[1]);
    let v = v_raw.clamp(camera.tan_y[0], camera.tan_y[1]);
    let j_rows =
        [Vec3A::new(camera.fx / z, 0.0, -camera.fx * u / z), Vec3A::new(0.0, camera.fy / z, -camera.fy * v / z)];
    // Row i of T = J W is Wᵀ Jᵢ.
    let wt = camera.rotation.transpose();
    let t_rows = [wt * j_rows[0], wt * j_rows[1]];
    let c0 = cov3d * t_rows[0];
    let c1 = cov3d * t_rows[1];
    let cov2d = [t_rows[0].dot(c0) + settings.blur, t_rows[0].dot(c1), t_rows[1].dot(c1) + settings.blur];
    if !cov2d.iter().all(|c| c.is_finite()) {
        return None;
    }
    let cov_depth = cov3d * camera.depth_axis;
    let depth_cross = [t_rows[0].dot(cov_depth), t_rows[1].dot(cov_depth)];
    Some(EwaTerms {
        quat,
        quat_norm,
        rotation,
        scale,
        rs,
        cov3d,
        p_cam,
        u,
        v,
        u_clamped: u != u_raw,
        v_clamped: v != v_raw,
        j_rows,
        t_rows,
        cov2d,
        cov_depth,
        depth_cross,
    })
}

/// The depth plane's slope s = Σ₂⁻¹ c (see the module comment), from the conic (a, b, c) and the cross
/// covariance c.
#[inline]
pub fn depth_slope(conic: [f32; 3], cross: [f32; 2]) -> [f32; 2] {
    [conic[0] * cross[0] + conic[1] * cross[1], conic[1] * cross[0] + conic[2] * cross[1]]
}

/// Inverse of a symmetric 2×2 given as (a, b, c), or `None` when it is not positive definite in f32.
#[inline]
pub fn conic_from_cov2d(cov: [f32; 3]) -> Option<[f32; 3]> {
    let [a, b, c] = cov;
    let det = a * c - b * b;
    // det ≤ 0 is a degenerate or (by rounding) indefinite covariance; a non-finite det means overflow.
    if !(det > 0.0) || !det.is_finite() {
        return None;
    }
    let inv = 1.0 / det;
    let conic = [c * inv, -b * inv, a * inv];
    conic.iter().all(|v| v.is_finite()).then_some(conic)
}

#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp_fast(-x))
}

/// ceil(x) for x first clamped to [−1, size + 1]: `f32::ceil` is a libm call on the baseline x86-64 target,
/// and truncation plus a correction is exact in this range.
#[inline]
fn ceil_within(x: f32, size: u32) -> i32 {
    let x = x.clamp(-1.0, size as f32 + 1.0);
    let t = x as i32;
    if (t as f32) < x { t + 1 } else { t }
}

/// floor(x) for x first clamped to [−1, size + 1] (see [`ceil_within`]).
#[inline]
fn floor_within(x: f32, size: u32) -> i32 {
    let x = x.clamp(-1.0, size as f32 + 1.0);
    let t = x as i32;
    if (t as f32) > x { t - 1 } else { t }
}

/// Projects Gaussian `index`; `None` when it is culled or its footprint misses the image.
pub fn project_gaussian(
    params: &GaussianParams,
    index: usize,
    camera: &CameraModel,
    settings: &RasterSettings,
) -> Option<Splat2d> {
    let sh0 = params.sh0[index];
    let logit = params.opacity_logits[index];
    if !(sh0.iter().all(|c| c.is_finite()) && logit.is_finite()) {
        return None;
    }
    let opacity = sigmoid(logit);
    // α = opacity·G ≤ opacity, so below alpha_min it can reach no pixel.
    if !(opacity >= settings.alpha_min) {
        return None;
    }
    let ewa = ewa_terms(params, index, camera, settings)?;
    let conic = conic_from_cov2d(ewa.cov2d)?;
    let xy = [camera.fx * ewa.p_cam.x / ewa.p_cam.z + camera.cx, camera.fy * ewa.p_cam.y / ewa.p_cam.z + camera.cy];
    // The ellipse opacity·exp(−½ dᵀΣ₂⁻¹d) = alpha_min has half-extents sqrt(k·Σ₂ₓₓ), sqrt(k·Σ₂ᵧᵧ) with
    // k = 2 ln(opacity/alpha_min): an exact bound on where the Gaussian can pass the alpha_min test, so that
    // restricting work to it changes no pixel (unlike the reference's 3σ radius, which depends on opacity and
    // lets the tile grid decide which faint tails are drawn).
    let k = 2.0 * (opacity / settings.alpha_min).ln();
    let ext = [(k * ewa.cov2d[0]).sqrt(), (k * ewa.cov2d[2]).sqrt()];
    let slope = if settings.depth_planes { depth_slope(conic, ewa.depth_cross) } else { [0.0; 2] };
    if !(xy.iter().chain(&ext).chain(&slope).all(|v| v.is_finite())) {
        return None;
    }
    // Pixel i has its centre at i + 0.5: it is inside when |i + 0.5 − x| ≤ ext.
    let span = |centre: f32, half: f32, size: u32| -> [u32; 2] {
        let lo = ceil_within(centre - half - 0.5, size);
        let hi = floor_within(centre + half - 0.5, size) + 1;
        [lo.clamp(0, size as i32) as u32, hi.clamp(0, size as i32) as u32]
    };
    let [x0, x1] = span(xy[0], ext[0], camera.width);
    let [y0, y1] = span(xy[1], ext[1], camera.height);
    if x0 >= x1 || y0 >= y1 {
        return None;
    }
    let color = [0.5 + SH_C0 * sh0[0], 0.5 + SH_C0 * sh0[1], 0.5 + SH_C0 * sh0[2]];
    Some(Splat2d { xy, depth: ewa.p_cam.z, conic, opacity, color, rect: [x0, y0, x1, y1], depth_slope: slope })
}

/// Gaussians per parallel task: large enough to amortize a task, small enough to balance two to many cores.
const PROJECT_CHUNK: usize = 4096;

/// Projects the Gaussians listed in `candidates` (ascending, unique, in range) or all of them.
pub fn project(
    params: &GaussianParams,
    candidates: Option<&[u32]>,
    camera: &CameraModel,
    settings: &RasterSettings,
) -> Projected {
    let mut out = Projected::default();
    project_into(params, candidates, camera, settings, &mut Vec::new(), &mut out);
    out
}

/// [`project`] into `out`, through one buffer per parallel chunk in `chunks`: both keep their memory for
/// the next call (the CPU backend's workspace).
pub fn project_into(
    params: &GaussianParams,
    candidates: Option<&[u32]>,
    camera: &CameraModel,
    settings: &RasterSettings,
    chunks: &mut Vec<Projected>,
    out: &mut Projected,
) {
    let items = candidates.map_or(params.len(), <[u32]>::len);
    let n_chunks = items.div_ceil(PROJECT_CHUNK);
    if chunks.len() < n_chunks {
        chunks.resize_with(n_chunks, Projected::default);
    }
    // Chunks are filled in parallel and joined in order, so the compact order is ascending global index
    // whatever the thread count.
    chunks[..n_chunks].par_iter_mut().enumerate().for_each(|(c, chunk)| {
        chunk.clear();
        // Sized for all of the chunk up front: growing records of 64 bytes by doubling copies them repeatedly.
        chunk.reserve(PROJECT_CHUNK);
        let (start, end) = (c * PROJECT_CHUNK, ((c + 1) * PROJECT_CHUNK).min(items));
        let mut push = |g: u32| {
            if let Some(s) = project_gaussian(params, g as usize, camera, settings) {
                chunk.push(g, s);
            }
        };
        match candidates {
            Some(list) => list[start..end].iter().for_each(|&g| push(g)),
            None => (start as u32..end as u32).for_each(push),
        }
    });
    out.clear();
    out.reserve(chunks[..n_chunks].iter().map(Projected::len).sum());
    for chunk in &mut chunks[..n_chunks] {
        out.append(chunk);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dgsg_components::frame::Intrinsics;
    use dgsg_components::splat::SplatCamera;
    use glam::{Affine3A, Quat};

    fn camera() -> CameraModel {
        let intrinsics = Intrinsics { width: 64, height: 48, fx: 60.0, fy: 60.0, cx: 32.0, cy: 24.0 };
        CameraModel::new(&SplatCamera { intrinsics, world_from_camera: Affine3A::IDENTITY }, &RasterSettings::default())
    }

    fn one(mean: [f32; 3], log_scale: [f32; 3], rotation: [f32; 4]) -> GaussianParams {
        GaussianParams {
            means: vec![mean],
            log_scales: vec![log_scale],
            rotations: vec![rotation],
            sh0: vec![[0.0; 3]],
            opacity_logits: vec![0.0],
        }
    }

    #[test]
    fn quaternion_matrix_matches_glam() {
        let q = Quat::from_euler(glam::EulerRot::XYZ, 0.3, -1.1, 2.0);
        let m = rotation_from_quat([q.w, q.x, q.y, q.z]);
        assert!(m.abs_diff_eq(Mat3A::from_quat(q), 1e-6));
    }

    #[test]
    fn isotropic_gaussian_on_axis_projects_to_centre_with_scaled_variance() {
        // σ = 0.1 m at z = 2 with f = 60: σ_px = 3, Σ₂ = 9 + 0.3 on the diagonal.
        let p = one([0.0, 0.0, 2.0], [0.1f32.ln(); 3], [1.0, 0.0, 0.0, 0.0]);
        let s = project_gaussian(&p, 0, &camera(), &RasterSettings::default()).unwrap();
        assert!((s.xy[0] - 32.0).abs() < 1e-5 && (s.xy[1] - 24.0).abs() < 1e-5);
        assert!(
            (s.conic[0] - 1.0 / 9.3).abs() < 1e-5 && s.conic[1].abs() < 1e-6 && (s.conic[2] - 1.0 / 9.3).abs() < 1e-5
        );
        assert_eq!(s.depth, 2.0);
        // Half extent sqrt(2 ln(0.5·255)·9.3) ≈ 9.4 px about the centre 32.
        let half = (2.0 * (0.5f32 * 255.0).ln() * 9.3).sqrt();
        assert_eq!(s.rect[0], (32.0 - half - 0.5).ceil() as u32);
        assert_eq!(s.rect[2], (32.0 + half - 0.5).floor() as u32 + 1);
    }

    #[test]
    fn bad_gaussians_are_culled() {
        let cam = camera();
        let st = RasterSettings::default();
        let unit = [1.0, 0.0, 0.0, 0.0];
        let ls = [-3.0; 3];
        for p in [
            one([0.0, 0.0, -1.0], ls, unit),                       // behind the camera
            one([0.0, 0.0, 0.005], ls, unit),                      // before the near plane
            one([f32::NAN, 0.0, 2.0], ls, unit),                   // NaN mean
            one([0.0, 0.0, 2.0], [f32::INFINITY, 0.0, 0.0], unit), // infinite scale
            one([0.0, 0.0, 2.0], [60.0, 0.0, 0.0], unit),          // scale whose square overflows
            one([0.0, 0.0, 2.0], ls, [0.0; 4]),                    // zero quaternion
            one([0.0, 0.0, 2.0], ls, [f32::NAN, 0.0, 0.0, 0.0]),
            one([50.0, 0.0, 2.0], ls, unit), // outside the image
        ] {
            assert!(project_gaussian(&p, 0, &cam, &st).is_none(), "{p:?}");
        }
        let mut p = one([0.0, 0.0, 2.0], ls, unit);
        p.opacity_logits[0] = f32::NAN;
        assert!(project_gaussian(&p, 0, &cam, &st).is_none());
        p.opacity_logits[0] = -10.0; // opacity 4.5e-5 < 1/255: can reach no pixel
        assert!(project_gaussian(&p, 0, &cam, &st).is_none());
    }

    #[test]
    fn projection_order_is_ascending_global_whatever_the_chunking() {
        let mut p = GaussianParams::default();
        for i in 0..10_000 {
            let x = ((i * 37) % 101) as f32 / 50.0 - 1.0;
            p.means.push([x, 0.0, if i % 3 == 0 { -1.0 } else { 2.0 }]);
            p.log_scales.push([-3.0; 3]);
            p.rotations.push([1.0, 0.0, 0.0, 0.0]);
            p.sh0.push([0.0; 3]);
            p.opacity_logits.push(0.0);
        }
        let all = project(&p, None, &camera(), &RasterSettings::default());
        assert!(all.global_from_compact.windows(2).all(|w| w[0] < w[1]));
        assert!(all.global_from_compact.iter().all(|g| g % 3 != 0));
        let listed: Vec<u32> = (0..10_000).collect();
        assert_eq!(project(&p, Some(&listed), &camera(), &RasterSettings::default()), all);
    }
}
