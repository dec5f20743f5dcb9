//! Camera pose from 2D–3D correspondences: a minimal P3P solver (Grunert's elimination to a quartic), RANSAC
//! over seeded random minimal samples scored by inlier count, and Levenberg–Marquardt on the reprojection error
//! of the best hypothesis's inliers.
//!
//! Pixels follow the frame's convention (pixel centres at +0.5, OpenCV camera: x right, y down, z forward);
//! the result is camera-to-world like every pose in dgsg. The arithmetic is f64: the quartic's coefficients are
//! products of squared distances, and f32 loses the millimetres of a room-sized scene in them.

use dgsg_components::frame::Intrinsics;
use dgsg_components::rng::SplitMix64;
use glam::{Affine3A, DMat3, DVec3, Mat3, Vec2, Vec3};

/// A pixel (in pixel coordinates, centres at +0.5) and the world point seen there.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Correspondence {
    pub pixel: Vec2,
    pub world: Vec3,
}

/// How RANSAC draws, scores and accepts hypotheses.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RansacSettings {
    /// Minimal samples drawn (each gives up to four P3P hypotheses).
    pub hypotheses: u32,
    /// A correspondence is an inlier of a pose when it reprojects within this many pixels.
    pub inlier_px: f32,
    /// The best pose is returned only with at least this many inliers (never fewer than
    /// [`MIN_CORRESPONDENCES`]: a minimal sample fits its own three points whatever they are).
    pub min_inliers: usize,
    /// Seed of the sampling stream: the same inputs and seed give the same pose.
    pub seed: u64,
}

/// A pose found by [`pnp_ransac`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PnpPose {
    pub world_from_camera: Affine3A,
    /// Correspondences that reproject within `inlier_px` of their pixel under the returned pose.
    pub inliers: usize,
    /// `inliers` over all correspondences given, in [0, 1].
    pub inlier_share: f32,
}

/// Fewest correspondences that determine a pose without ambiguity: P3P gives up to four poses for three.
pub const MIN_CORRESPONDENCES: usize = 4;

/// A rigid transform from world to camera coordinates, in f64 (`x_camera = rotation · x_world + translation`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraFromWorld {
    pub rotation: DMat3,
    pub translation: DVec3,
}

impl CameraFromWorld {
    pub fn apply(&self, world: DVec3) -> DVec3 {
        self.rotation * world + self.translation
    }

    /// The inverse, camera-to-world, in f32 like every pose of the engine.
    pub fn world_from_camera(&self) -> Affine3A {
        let rotation = self.rotation.transpose();
        let translation = -(rotation * self.translation);
        Affine3A::from_mat3_translation(
            Mat3::from_cols_array(&rotation.to_cols_array().map(|v| v as f32)),
            translation.as_vec3(),
        )
    }

    pub fn from_world_from_camera(world_from_camera: &Affine3A) -> Self {
        let rotation = Mat3::from(world_from_camera.matrix3).as_dmat3().transpose();
        let translation = -(rotation * Vec3::from(world_from_camera.translation).as_dvec3());
        Self { rotation, translation }
    }
}

/// Points closer to the camera plane than this (metres) count as behind it: their projection is meaningless.
/// A micrometre is far below any scene's scale and far above f64 rounding of room-sized coordinates.
const MIN_DEPTH: f64 = 1e-6;

/// A minimal sample whose world triangle is flatter than this (height over longest edge) is skipped: the
/// rotation about its long axis would rest on less than a millimetre per metre of geometry, which no
/// regressed scene coordinate (centimetres of error) resolves, and exactly collinear points give none.
const MIN_TRIANGLE_FLATNESS: f64 = 1e-3;

/// A P3P root is kept only when its camera-space triangle matches the world triangle's side lengths to this
/// relative tolerance. True solutions match to rounding (about 1e-12); what fails is a spurious root of the
/// elimination (where its denominator vanishes) or one lost to ill-conditioning.
const P3P_SIDE_TOLERANCE: f64 = 1e-4;

/// Poses of a calibrated camera that see three world points along three bearings (any non-zero length; they
/// are normalized): the real, positive-depth solutions of P3P, up to four.
///
/// Grunert's elimination: with the depths s₁, s₂ = u·s₁, s₃ = v·s₁ along the unit bearings j₁, j₂, j₃, the
/// law of cosines for the three sides (a = |P₂P₃|, b = |P₁P₃|, c = |P₁P₂|) gives, after dividing out s₁²,
/// two equations quadratic in u. Their difference is linear in u, so u = N(v)/D(v); substituting it into
/// one of them and clearing D² leaves a quartic in v. Each real root gives u, then s₁ from the b-side, the
/// three camera points, and the rigid transform that carries the world triangle onto them.
pub fn p3p(bearings: [DVec3; 3], world: [DVec3; 3]) -> Vec<CameraFromWorld> {
    let j = bearings.map(|b| b.normalize_or_zero());
    if j.contains(&DVec3::ZERO) {
        return Vec::new();
    }
    let side2 = |p: DVec3, q: DVec3| (p - q).length_squared();
    let (a2, b2, c2) = (side2(world[1], world[2]), side2(world[0], world[2]), side2(world[0], world[1]));
    if !(a2 > 0.0 && b2 > 0.0 && c2 > 0.0 && a2.is_finite() && b2.is_finite() && c2.is_finite()) {
        return Vec::new();
    }
    // The equations are homogeneous in the squared sides: scaling them by 1/b² keeps the coefficients near 1.
    let (a2n, c2n) = (a2 / b2, c2 / b2);
    let cos_alpha = j[1].dot(j[2]);
    let cos_beta = j[0].dot(j[2]);
    let cos_gamma = j[0].dot(j[1]);

    // Polynomials in v, lowest degree first.
    // Q(v) = 1 + v² − 2v·cosβ, so that s₁²·Q(v) = b² (the side P₁P₃).
    let q = [1.0, -2.0 * cos_beta, 1.0];
    // From b²(u² + v² − 2uv·cosα) = a²·Q(v) and b²(1 + u² − 2u·cosγ) = c²·Q(v), with b² = 1:
    // the difference is −2u(v·cosα − cosγ) + v² − 1 + (c² − a²)·Q(v) = 0, so u = N(v)/D(v).
    let k = c2n - a2n;
    let n = [-1.0 + k * q[0], k * q[1], 1.0 + k * q[2]];
    let d = [-2.0 * cos_gamma, 2.0 * cos_alpha];
    // The c-side equation times D²: N² − 2cosγ·N·D + (1 − c²·Q)·D² = 0.
    let n2 = poly_mul(&n, &n);
    let nd = poly_mul(&n, &d);
    let d2 = poly_mul(&d, &d);
    let one_minus_cq = [1.0 - c2n * q[0], -c2n * q[1], -c2n * q[2]];
    let rest = poly_mul(&one_minus_cq, &d2);
    let mut quartic = [0.0; 5];
    for (i, c) in quartic.iter_mut().enumerate() {
        *c = n2.get(i).copied().unwrap_or(0.0) - 2.0 * cos_gamma * nd.get(i).copied().unwrap_or(0.0)
            + rest.get(i).copied().unwrap_or(0.0);
    }

    let sides = [a2.sqrt(), b2.sqrt(), c2.sqrt()];
    let mut solutions = Vec::with_capacity(4);
    for v in real_roots(&quartic) {
        let dv = d[0] + d[1] * v;
        let qv = q[0] + q[1] * v + q[2] * v * v;
        if v <= 0.0 || dv.abs() < 1e-12 || qv <= 0.0 {
            continue;
        }
        let u = (n[0] + n[1] * v + n[2] * v * v) / dv;
        if u <= 0.0 || !u.is_finite() {
            continue;
        }
        let s1 = b2.sqrt() / qv.sqrt();
        let camera = [j[0] * s1, j[1] * (u * s1), j[2] * (v * s1)];
        let matches = [(1, 2, 0), (0, 2, 1), (0, 1, 2)].iter().all(|&(p, r, side)| {
            ((camera[p] - camera[r]).length() - sides[side]).abs() <= P3P_SIDE_TOLERANCE * sides[side]
        });
        if !matches {
            continue;
        }
        if let Some(pose) = align_triangles(world, camera) {
            solutions.push(pose);
        }
    }
    solutions
}

/// The rigid transform that carries the world triangle onto the congruent camera triangle: each triangle
/// gets an orthonormal frame (first edge, normal, their cross product), rotation = camera frame · world
/// frameᵀ, and the translation matches the centroids. Exact for congruent triangles.
fn align_triangles(world: [DVec3; 3], camera: [DVec3; 3]) -> Option<CameraFromWorld> {
    let frame = |p: [DVec3; 3]| -> Option<DMat3> {
        let e1 = (p[1] - p[0]).try_normalize()?;
        let e3 = e1.cross(p[2] - p[0]).try_normalize()?;
        Some(DMat3::from_cols(e1, e3.cross(e1), e3))
    };
    let rotation = frame(camera)? * frame(world)?.transpose();
    let centroid = |p: [DVec3; 3]| (p[0] + p[1] + p[2]) / 3.0;
    let translation = centroid(camera) - rotation * centroid(world);
    (rotation.is_finite() && translation.is_finite()).then_some(CameraFromWorld { rotation, translation })
}

/// Product of two polynomials given lowest degree first.
fn poly_mul(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; a.len() + b.len() - 1];
    for (i, x) in a.iter().enumerate() {
        for (k, y) in b.iter().enumerate() {
            out[i + k] += x * y;
        }
    }
    out
}

fn poly_eval(coefficients: &[f64], x: f64) -> f64 {
    coefficients.iter().rev().fold(0.0, |acc, c| acc * x + c)
}

/// The real roots of a polynomial (lowest degree first), ascending. The critical points (roots of the
/// derivative, found the same way) cut the line into intervals on which the polynomial is monotone, so each
/// holds at most one root, found by bisection; the outer intervals end at Cauchy's bound, which every root's magnitude is below. A
/// critical point where the value vanishes is a double root, with no sign change to bracket, and is taken
/// as is. Robust where closed forms (Ferrari) lose roots to cancellation.
pub fn real_roots(coefficients: &[f64]) -> Vec<f64> {
    let scale = coefficients.iter().fold(0.0f64, |m, c| m.max(c.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return Vec::new();
    }
    // A leading coefficient this far below the largest is rounding of a lower-degree polynomial: treating it as
    // real would put a spurious root near ±1e12 (beyond any scene's depth ratio).
    let mut degree = coefficients.len() - 1;
    while degree > 0 && coefficients[degree].abs() <= 1e-12 * scale {
        degree -= 1;
    }
    let p = &coefficients[..=degree];
    match degree {
        0 => return Vec::new(),
        1 => return vec![-p[0] / p[1]],
        _ => {}
    }
    let bound = 1.0 + p[..degree].iter().fold(0.0f64, |m, c| m.max((c / p[degree]).abs()));
    let derivative: Vec<f64> = (1..=degree).map(|i| p[i] * i as f64).collect();
    let mut ends = vec![-bound];
    ends.extend(real_roots(&derivative).into_iter().filter(|c| c.abs() < bound));
    ends.push(bound);

    let mut roots: Vec<f64> = Vec::with_capacity(degree);
    let magnitude = |x: f64| p.iter().rev().fold(0.0, |acc, c| acc * x.abs() + c.abs());
    for pair in ends.windows(2) {
        let (mut lo, mut hi) = (pair[0], pair[1]);
        let (mut f_lo, f_hi) = (poly_eval(p, lo), poly_eval(p, hi));
        // A value within rounding of zero (relative to the sum of the terms' magnitudes) is a root.
        let at_zero = |x: f64, f: f64| f.abs() <= 1e-14 * magnitude(x);
        if at_zero(lo, f_lo) {
            roots.push(lo);
            continue;
        }
        if at_zero(hi, f_hi) || f_lo.signum() == f_hi.signum() {
            continue;
        }
        // 200 halvings take any bracket within Cauchy's bound (< 1e300) to adjacent doubles; the loop stops at
        // that resolution much sooner.
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if mid <= lo || mid >= hi {
                break;
            }
            let f_mid = poly_eval(p, mid);
            if f_mid == 0.0 {
                (lo, hi) = (mid, mid);
                break;
            }
            if f_mid.signum() == f_lo.signum() {
                lo = mid;
                f_lo = f_mid;
            } else {
                hi = mid;
            }
        }
        roots.push(0.5 * (lo + hi));
    }
    roots.dedup_by(|a, b| (*a - *b).abs() <= 1e-12 * (1.0 + b.abs()));
    roots
}

/// The camera model, in f64 for the residuals.
#[derive(Clone, Copy)]
struct Pinhole {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
}

impl Pinhole {
    fn new(k: &Intrinsics) -> Self {
        Self { fx: k.fx as f64, fy: k.fy as f64, cx: k.cx as f64, cy: k.cy as f64 }
    }

    /// The bearing (on the z = 1 plane) through a pixel.
    fn bearing(&self, pixel: Vec2) -> DVec3 {
        DVec3::new((pixel.x as f64 - self.cx) / self.fx, (pixel.y as f64 - self.cy) / self.fy, 1.0)
    }

    /// Reprojection residual (projection − pixel) of a camera-space point, `None` behind the camera.
    fn residual(&self, camera: DVec3, pixel: Vec2) -> Option<[f64; 2]> {
        (camera.z > MIN_DEPTH).then(|| {
            [
                self.fx * camera.x / camera.z + self.cx - pixel.x as f64,
                self.fy * camera.y / camera.z + self.cy - pixel.y as f64,
            ]
        })
    }
}

fn is_inlier(pinhole: &Pinhole, pose: &CameraFromWorld, point: &Correspondence, inlier_px2: f64) -> bool {
    pinhole
        .residual(pose.apply(point.world.as_dvec3()), point.pixel)
        .is_some_and(|[ru, rv]| ru * ru + rv * rv < inlier_px2)
}

fn count_inliers(pinhole: &Pinhole, pose: &CameraFromWorld, points: &[Correspondence], inlier_px2: f64) -> usize {
    points.iter().filter(|p| is_inlier(pinhole, pose, p, inlier_px2)).count()
}

/// Rounds of (refine on the inliers, re-score): the inlier set grows as the pose sharpens, and settles within
/// two or three rounds in the tests; four bounds the cost.
const REFINE_ROUNDS: usize = 4;

/// The camera pose that best explains the correspondences: RANSAC over P3P hypotheses from seeded random
/// minimal samples, scored by inlier count (reprojection error below `inlier_px`); the best is refined by
/// Levenberg–Marquardt on its inliers' reprojection error and re-scored. `None` for fewer than
/// [`MIN_CORRESPONDENCES`] correspondences, when every sample is degenerate (collinear world points), or when
/// the best pose has fewer than `min_inliers` inliers.
pub fn pnp_ransac(points: &[Correspondence], intrinsics: &Intrinsics, settings: &RansacSettings) -> Option<PnpPose> {
    let usable = points.iter().all(|p| p.pixel.is_finite() && p.world.is_finite());
    if points.len() < MIN_CORRESPONDENCES || !usable || !intrinsics.is_valid() {
        return None;
    }
    if !(settings.inlier_px.is_finite() && settings.inlier_px > 0.0) {
        return None;
    }
    let pinhole = Pinhole::new(intrinsics);
    let inlier_px2 = (settings.inlier_px as f64).powi(2);
    let mut rng = SplitMix64::new(settings.seed);

    let mut best: Option<(CameraFromWorld, usize)> = None;
    for _ in 0..settings.hypotheses {
        let sample = draw_three(&mut rng, points.len());
        let world = sample.map(|i| points[i].world.as_dvec3());
        if flatness(world) < MIN_TRIANGLE_FLATNESS {
            continue;
        }
        let bearings = sample.map(|i| pinhole.bearing(points[i].pixel));
        for pose in p3p(bearings, world) {
            let inliers = count_inliers(&pinhole, &pose, points, inlier_px2);
            if best.is_none_or(|(_, most)| inliers > most) {
                best = Some((pose, inliers));
            }
        }
    }
    let (mut pose, mut inliers) = best?;

    for _ in 0..REFINE_ROUNDS {
        let kept: Vec<Correspondence> =
            points.iter().filter(|p| is_inlier(&pinhole, &pose, p, inlier_px2)).copied().collect();
        let refined = refine_pose(&pinhole, &pose, &kept);
        let refined_inliers = count_inliers(&pinhole, &refined, points, inlier_px2);
        // Least squares over the inliers can, rarely, trade a few marginal inliers for a lower error on the rest;
        // the pose that explains more correspondences is the better-supported one, so a refinement that loses
        // inliers is not taken.
        if refined_inliers < inliers {
            break;
        }
        let settled = refined_inliers == inliers;
        pose = refined;
        inliers = refined_inliers;
        if settled {
            break;
        }
    }

    (inliers >= settings.min_inliers.max(MIN_CORRESPONDENCES)).then(|| PnpPose {
        world_from_camera: pose.world_from_camera(),
        inliers,
        inlier_share: inliers as f32 / points.len() as f32,
    })
}

/// Three distinct indices below `n` (n ≥ 3), uniformly.
fn draw_three(rng: &mut SplitMix64, n: usize) -> [usize; 3] {
    // Drawing from shrinking ranges and shifting past the earlier picks is exact, with no rejection loop.
    let a = rng.index(n);
    let mut b = rng.index(n - 1);
    if b >= a {
        b += 1;
    }
    let (lo, hi) = (a.min(b), a.max(b));
    let mut c = rng.index(n - 2);
    if c >= lo {
        c += 1;
    }
    if c >= hi {
        c += 1;
    }
    [a, b, c]
}

/// A triangle's height over its longest edge (0 for collinear points, √3/2 for an equilateral one).
fn flatness(p: [DVec3; 3]) -> f64 {
    let longest2 = [(p[1] - p[0]), (p[2] - p[1]), (p[0] - p[2])].iter().fold(0.0f64, |m, e| m.max(e.length_squared()));
    if longest2 <= 0.0 {
        return 0.0;
    }
    // |cross| is twice the area = longest edge · height.
    (p[1] - p[0]).cross(p[2] - p[0]).length() / longest2
}

/// Levenberg–Marquardt iterations: the minimal-sample pose is within a pixel or two of the optimum, where
/// Gauss–Newton converges quadratically; 30 is a wide margin.
const LM_ITERATIONS: usize = 30;

/// Levenberg–Marquardt on the squared reprojection error of the given correspondences, over the pose's
/// tangent: a step δ = (ω, ν) moves the camera-space points as x ↦ exp([ω]×)·x + ν (a left perturbation of
/// camera-from-world; the same as SE(3)'s exponential to first order). The Jacobian of a residual is
/// ∂π/∂x · [−[x]× | I] with ∂π/∂x = [[fx/z, 0, −fx·x/z²], [0, fy/z, −fy·y/z²]].
fn refine_pose(pinhole: &Pinhole, start: &CameraFromWorld, points: &[Correspondence]) -> CameraFromWorld {
    // Six unknowns need more than three points to be over-determined.
    if points.len() < MIN_CORRESPONDENCES {
        return *start;
    }
    let cost = |pose: &CameraFromWorld| -> Option<f64> {
        points.iter().try_fold(0.0, |sum, p| {
            let [ru, rv] = pinhole.residual(pose.apply(p.world.as_dvec3()), p.pixel)?;
            Some(sum + ru * ru + rv * rv)
        })
    };
    let mut pose = *start;
    let Some(mut current) = cost(&pose) else { return pose };
    // Damping relative to the normal matrix's diagonal (Marquardt's scaling), starting near Gauss–Newton since
    // the start is close; ×10 on a rejected step and ÷10 on an accepted one is the classic schedule.
    let mut lambda = 1e-4;
    for _ in 0..LM_ITERATIONS {
        let mut h = [[0.0f64; 6]; 6];
        let mut g = [0.0f64; 6];
        for p in points {
            let x = pose.apply(p.world.as_dvec3());
            let Some([ru, rv]) = pinhole.residual(x, p.pixel) else { continue };
            let (iz, iz2) = (1.0 / x.z, 1.0 / (x.z * x.z));
            // ∂π/∂x rows.
            let du = [pinhole.fx * iz, 0.0, -pinhole.fx * x.x * iz2];
            let dv = [0.0, pinhole.fy * iz, -pinhole.fy * x.y * iz2];
            // ∂x/∂ω = −[x]×, ∂x/∂ν = I; row · [−[x]× | I] for each residual.
            let row = |d: [f64; 3]| -> [f64; 6] {
                // (d · (ω × x)) = ω · (x × d): the ω part of the row is x × d.
                let w = DVec3::new(x.x, x.y, x.z).cross(DVec3::new(d[0], d[1], d[2]));
                [w.x, w.y, w.z, d[0], d[1], d[2]]
            };
            for (jac, r) in [(row(du), ru), (row(dv), rv)] {
                for a in 0..6 {
                    g[a] += jac[a] * r;
                    for b in 0..6 {
                        h[a][b] += jac[a] * jac[b];
                    }
                }
            }
        }
        let mut improved = false;
        while lambda < 1e10 {
            let mut damped = h;
            for (a, row) in damped.iter_mut().enumerate() {
                // The floor keeps a direction the points do not constrain (a zero diagonal) from a zero pivot.
                row[a] += lambda * h[a][a].max(1e-12);
            }
            let Some(step) = solve_spd6(damped, g.map(|v| -v)) else {
                lambda *= 10.0;
                continue;
            };
            let candidate = apply_step(&pose, step);
            match cost(&candidate) {
                Some(c) if c < current => {
                    let gain = current - c;
                    pose = candidate;
                    current = c;
                    lambda = (lambda / 10.0).max(1e-12);
                    // Converged when the step buys less than a part in 10¹² of the cost: rounding level.
                    improved = gain > 1e-12 * current.max(1e-300);
                    break;
                }
                _ => lambda *= 10.0,
            }
        }
        if !improved {
            break;
        }
    }
    pose
}

/// x ↦ exp([ω]×)·x + ν applied to camera-from-world.
fn apply_step(pose: &CameraFromWorld, step: [f64; 6]) -> CameraFromWorld {
    let omega = DVec3::new(step[0], step[1], step[2]);
    let nu = DVec3::new(step[3], step[4], step[5]);
    let angle = omega.length();
    let rotation = if angle > 0.0 { DMat3::from_axis_angle(omega / angle, angle) } else { DMat3::IDENTITY };
    CameraFromWorld { rotation: rotation * pose.rotation, translation: rotation * pose.translation + nu }
}

/// Solves A·x = b for a symmetric positive definite 6×6 A by Cholesky; `None` when A is not (numerically) so.
fn solve_spd6(a: [[f64; 6]; 6], b: [f64; 6]) -> Option<[f64; 6]> {
    let mut l = [[0.0f64; 6]; 6];
    for i in 0..6 {
        for k in 0..=i {
            let sum: f64 = (0..k).map(|m| l[i][m] * l[k][m]).sum();
            if i == k {
                let d = a[i][i] - sum;
                if !(d > 0.0 && d.is_finite()) {
                    return None;
                }
                l[i][i] = d.sqrt();
            } else {
                l[i][k] = (a[i][k] - sum) / l[k][k];
            }
        }
    }
    let mut y = [0.0; 6];
    for i in 0..6 {
        y[i] = (b[i] - (0..i).map(|m| l[i][m] * y[m]).sum::<f64>()) / l[i][i];
    }
    let mut x = [0.0; 6];
    for i in (0..6).rev() {
        x[i] = (y[i] - (i + 1..6).map(|m| l[m][i] * x[m]).sum::<f64>()) / l[i][i];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Quat;

    fn intrinsics() -> Intrinsics {
        Intrinsics { width: 640, height: 480, fx: 525.0, fy: 525.0, cx: 320.0, cy: 240.0 }
    }

    /// A camera somewhere in a room, turned arbitrarily.
    fn random_pose(rng: &mut SplitMix64) -> Affine3A {
        let axis = Vec3::new(rng.range_f32(-1.0, 1.0), rng.range_f32(-1.0, 1.0), rng.range_f32(-1.0, 1.0));
        let rotation = Quat::from_axis_angle(axis.normalize_or(Vec3::X), rng.range_f32(0.0, std::f32::consts::PI));
        let translation = Vec3::new(rng.range_f32(-2.0, 2.0), rng.range_f32(-1.0, 1.0), rng.range_f32(-2.0, 2.0));
        Affine3A::from_rotation_translation(rotation, translation)
    }

    /// A world point seen at a random pixel at a random depth (0.5 to 6 m), and that pixel.
    fn visible_point(rng: &mut SplitMix64, world_from_camera: &Affine3A) -> Correspondence {
        let k = intrinsics();
        let pixel = Vec2::new(rng.range_f32(0.0, k.width as f32), rng.range_f32(0.0, k.height as f32));
        let camera = k.unproject(pixel.x, pixel.y, rng.range_f32(0.5, 6.0));
        Correspondence { pixel, world: world_from_camera.transform_point3(camera) }
    }

    fn pose_error(a: &Affine3A, b: &Affine3A) -> (f32, f32) {
        let translation = (Vec3::from(a.translation) - Vec3::from(b.translation)).length();
        // The angle from the relative rotation's quaternion, 2·atan2(|xyz|, |w|): acos of the trace loses
        // everything below about 0.02° in f32.
        let relative = Quat::from_mat3(&(Mat3::from(a.matrix3).transpose() * Mat3::from(b.matrix3)));
        (translation, (2.0 * relative.xyz().length().atan2(relative.w.abs())).to_degrees())
    }

    #[test]
    fn real_roots_of_known_polynomials() {
        // (x − 1)(x + 2)(x − 3)(x − 0.5) = x⁴ − 2.5x³ − 4x² + 8.5x − 3
        let roots = real_roots(&[-3.0, 8.5, -4.0, -2.5, 1.0]);
        assert_eq!(roots.len(), 4, "{roots:?}");
        for (r, t) in roots.iter().zip([-2.0, 0.5, 1.0, 3.0]) {
            assert!((r - t).abs() < 1e-9, "{roots:?}");
        }
        // x² + 1 has none; (x − 2)² is a double root; a vanishing leading term is a lower degree.
        assert!(real_roots(&[1.0, 0.0, 1.0]).is_empty());
        let double = real_roots(&[4.0, -4.0, 1.0]);
        assert!(double.len() == 1 && (double[0] - 2.0).abs() < 1e-6, "{double:?}");
        let linear = real_roots(&[-6.0, 3.0, 0.0]);
        assert!(linear.len() == 1 && (linear[0] - 2.0).abs() < 1e-12, "{linear:?}");
        assert!(real_roots(&[0.0, 0.0]).is_empty());
    }

    #[test]
    fn p3p_solutions_contain_the_true_pose() {
        let mut rng = SplitMix64::new(7);
        for case in 0..200 {
            let truth = random_pose(&mut rng);
            let points = [0; 3].map(|_| visible_point(&mut rng, &truth));
            let world = points.map(|p| p.world.as_dvec3());
            let pinhole = Pinhole::new(&intrinsics());
            let solutions = p3p(points.map(|p| pinhole.bearing(p.pixel)), world);
            assert!(!solutions.is_empty() && solutions.len() <= 4, "case {case}: {} solutions", solutions.len());
            let best = solutions
                .iter()
                .map(|s| pose_error(&s.world_from_camera(), &truth))
                .min_by(|a, b| (a.0 + a.1).total_cmp(&(b.0 + b.1)))
                .unwrap();
            // f32 inputs (pixels, world points) limit the match to about 1e-5 of the scene's size.
            assert!(best.0 < 1e-3 && best.1 < 0.01, "case {case}: nearest solution off by {best:?} (m, °)");
            // Every solution reprojects the three points onto their pixels.
            for s in &solutions {
                for p in &points {
                    let [ru, rv] = pinhole.residual(s.apply(p.world.as_dvec3()), p.pixel).unwrap();
                    assert!(ru.hypot(rv) < 1e-2, "case {case}: a solution misses its point by {ru}, {rv} px");
                }
            }
        }
    }

    fn settings(min_inliers: usize) -> RansacSettings {
        RansacSettings { hypotheses: 256, inlier_px: 10.0, min_inliers, seed: 11 }
    }

    /// `n` correspondences, a share of them outliers (a random world point in the room at a random pixel),
    /// the rest seen by `truth` with Gaussian pixel noise of `noise_px`.
    fn scene(
        rng: &mut SplitMix64,
        truth: &Affine3A,
        n: usize,
        outlier_share: f32,
        noise_px: f32,
    ) -> Vec<Correspondence> {
        let k = intrinsics();
        (0..n)
            .map(|_| {
                let mut p = visible_point(rng, truth);
                if rng.chance(outlier_share) {
                    p.world = Vec3::new(rng.range_f32(-3.0, 3.0), rng.range_f32(-1.5, 1.5), rng.range_f32(-3.0, 3.0));
                } else {
                    p.pixel += Vec2::new(rng.gaussian(), rng.gaussian()) * noise_px;
                }
                p.pixel = p.pixel.clamp(Vec2::ZERO, Vec2::new(k.width as f32, k.height as f32));
                p
            })
            .collect()
    }

    #[test]
    fn ransac_recovers_the_pose_from_noisy_correspondences_with_outliers() {
        let mut rng = SplitMix64::new(3);
        for case in 0..10 {
            let truth = random_pose(&mut rng);
            let points = scene(&mut rng, &truth, 500, 0.4, 0.5);
            let pose = pnp_ransac(&points, &intrinsics(), &settings(50)).expect("a pose");
            let (t, r) = pose_error(&pose.world_from_camera, &truth);
            eprintln!("case {case}: off by {:.2} mm, {:.4}°, inlier share {:.3}", t * 1e3, r, pose.inlier_share);
            assert!(t < 0.005 && r < 0.2, "case {case}: off by {t} m, {r}°");
            // About 60 % are inliers by construction; a few outliers land within 10 px by chance.
            assert!((0.5..0.7).contains(&pose.inlier_share), "case {case}: inlier share {}", pose.inlier_share);
        }
    }

    #[test]
    fn ransac_is_deterministic_for_a_seed() {
        let mut rng = SplitMix64::new(5);
        let truth = random_pose(&mut rng);
        let points = scene(&mut rng, &truth, 300, 0.4, 1.0);
        let a = pnp_ransac(&points, &intrinsics(), &settings(30)).unwrap();
        let b = pnp_ransac(&points, &intrinsics(), &settings(30)).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn degenerate_inputs_give_none() {
        let mut rng = SplitMix64::new(9);
        let truth = random_pose(&mut rng);
        let k = intrinsics();
        // Fewer than four: three points fit up to four poses exactly.
        let three = scene(&mut rng, &truth, 3, 0.0, 0.0);
        assert_eq!(pnp_ransac(&three, &k, &settings(0)), None);
        assert_eq!(pnp_ransac(&[], &k, &settings(0)), None);
        // Collinear world points (seen by the true camera): the rotation about their line is free.
        let collinear: Vec<Correspondence> = (0..50)
            .map(|i| {
                let camera = Vec3::new(-0.5 + 0.02 * i as f32, 0.1, 2.0 + 0.01 * i as f32);
                let [u, v] = k.project(camera);
                Correspondence { pixel: Vec2::new(u, v), world: truth.transform_point3(camera) }
            })
            .collect();
        assert_eq!(pnp_ransac(&collinear, &k, &settings(0)), None);
        // All outliers: a wrong pose explains its own three samples and, by chance, a few more. 200 random
        // pixels each fall within 10 px of a prediction with probability π·10²/(640·480) ≈ 0.1 %.
        let outliers = scene(&mut rng, &truth, 200, 1.0, 0.0);
        assert_eq!(pnp_ransac(&outliers, &k, &settings(20)), None);
        // Non-finite input is refused rather than propagated.
        let mut bad = scene(&mut rng, &truth, 50, 0.0, 0.0);
        bad[7].world.x = f32::NAN;
        assert_eq!(pnp_ransac(&bad, &k, &settings(10)), None);
        // The pose conversion round-trips.
        let back = CameraFromWorld::from_world_from_camera(&truth).world_from_camera();
        assert!(pose_error(&back, &truth).0 < 1e-6);
    }
}
