//! The camera as the rasterizer sees it, the SE(3) exponential, and the camera-pose gradient.
//!
//! Pose tangent convention (used by the backward pass, the pose optimizer and the tests alike):
//! δ = (ρ, φ) ∈ R⁶, translation first, both in the camera frame, applied on the right of the camera-to-world
//! pose: `world_from_camera ← world_from_camera · exp(δ)`. Equivalently
//! `camera_from_world ← exp(−δ) · camera_from_world`, so a camera-space point moves as p_c ← exp(−δ)·p_c.

use dgsg_components::frame::Intrinsics;
use dgsg_components::splat::{RasterSettings, SplatCamera};
use glam::{Affine3A, DMat3, DVec3, Mat3A, Vec3, Vec3A};

/// Everything per camera that the per-Gaussian kernels need, computed once per render.
#[derive(Clone, Copy, Debug)]
pub struct CameraModel {
    /// Rotation (linear) part of camera_from_world, W.
    pub rotation: Mat3A,
    /// Translation part of camera_from_world, t.
    pub translation: Vec3A,
    /// The third row of W: the world direction whose dot product with an offset is its camera-space depth.
    pub depth_axis: Vec3A,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub width: u32,
    pub height: u32,
    /// Clamp range of x/z in the EWA Jacobian: [−clamp·cx/fx, clamp·(width − cx)/fx]. Per side because the
    /// principal point need not be centred; equals the reference's ±1.3·tan(fov/2) when it is.
    pub tan_x: [f32; 2],
    pub tan_y: [f32; 2],
}

impl CameraModel {
    pub fn new(camera: &SplatCamera, settings: &RasterSettings) -> Self {
        let Intrinsics { width, height, fx, fy, cx, cy } = camera.intrinsics;
        // The general affine inverse, not Rᵀ: a pose with a little scale or shear from accumulated float error
        // still projects consistently with itself; the pose gradient below does not assume orthogonality.
        let camera_from_world = camera.world_from_camera.inverse();
        let k = settings.frustum_clamp;
        Self {
            rotation: camera_from_world.matrix3,
            translation: camera_from_world.translation,
            depth_axis: camera_from_world.matrix3.row(2),
            fx,
            fy,
            cx,
            cy,
            width,
            height,
            tan_x: [-k * cx / fx, k * (width as f32 - cx) / fx],
            tan_y: [-k * cy / fy, k * (height as f32 - cy) / fy],
        }
    }
}

/// The SE(3) exponential of δ = (ρ, φ): rotation exp(φ) (Rodrigues) and translation V(φ)·ρ.
pub fn se3_exp(delta: [f32; 6]) -> Affine3A {
    // f64: the update is applied hundreds of times during pose refinement, and the small-angle series below
    // are only accurate when their terms are formed in more precision than the result.
    let rho = DVec3::new(delta[0] as f64, delta[1] as f64, delta[2] as f64);
    let phi = DVec3::new(delta[3] as f64, delta[4] as f64, delta[5] as f64);
    let theta2 = phi.length_squared();
    let theta = theta2.sqrt();
    let k = skew(phi);
    let k2 = k * k;
    // Series below 1e-4 rad, where 1 − cos θ and θ − sin θ lose all their digits to cancellation.
    let (a, b, c) = if theta < 1e-4 {
        (1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0, 1.0 / 6.0 - theta2 / 120.0)
    } else {
        (theta.sin() / theta, (1.0 - theta.cos()) / theta2, (theta - theta.sin()) / (theta2 * theta))
    };
    let rotation = DMat3::IDENTITY + a * k + b * k2;
    let v = DMat3::IDENTITY + b * k + c * k2;
    let translation = v * rho;
    Affine3A::from_mat3_translation(rotation.as_mat3(), translation.as_vec3())
}

/// `world_from_camera · exp(δ)`, re-orthonormalized so that repeated updates do not drift off SO(3).
pub fn apply_pose_delta(world_from_camera: &Affine3A, delta: [f32; 6]) -> Affine3A {
    let updated = *world_from_camera * se3_exp(delta);
    let rotation = glam::Quat::from_mat3a(&updated.matrix3).normalize();
    Affine3A::from_rotation_translation(rotation, Vec3::from(updated.translation))
}

fn skew(v: DVec3) -> DMat3 {
    DMat3::from_cols(DVec3::new(0.0, v.z, -v.y), DVec3::new(-v.z, 0.0, v.x), DVec3::new(v.y, -v.x, 0.0))
}

/// Sums of the per-Gaussian gradients with respect to camera_from_world = (W, t), in f64 because a pose
/// gradient is a sum over every visible Gaussian with much cancellation between them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraFromWorldGrad {
    pub v_rotation: DMat3,
    pub v_translation: DVec3,
}

// Not derived: glam's `Default` for matrices is the identity, and a gradient starts at zero.
impl Default for CameraFromWorldGrad {
    fn default() -> Self {
        Self { v_rotation: DMat3::ZERO, v_translation: DVec3::ZERO }
    }
}

impl CameraFromWorldGrad {
    #[inline]
    pub fn add(&mut self, v_rotation: Mat3A, v_translation: Vec3A) {
        self.v_rotation += v_rotation.as_dmat3();
        self.v_translation += v_translation.as_dvec3();
    }

    pub fn merged(mut self, other: &CameraFromWorldGrad) -> Self {
        self.v_rotation += other.v_rotation;
        self.v_translation += other.v_translation;
        self
    }
}

/// ∂L/∂δ for the convention of this module, from ∂L/∂W and ∂L/∂t of camera_from_world = (W, t).
///
/// With camera_from_world' = exp(−δ)·camera_from_world ≈ (I − [φ]×)(W, t) − (0, ρ):
/// ∂L/∂ρ = −∂L/∂t and ∂L/∂φₖ = −⟨[eₖ]×, G⟩ with G = (∂L/∂W)·Wᵀ + (∂L/∂t)·tᵀ.
pub fn pose_gradient(grad: &CameraFromWorldGrad, camera: &CameraModel) -> [f32; 6] {
    let w = camera.rotation.as_dmat3();
    let t = camera.translation.as_dvec3();
    let g = grad.v_rotation * w.transpose() + outer(grad.v_translation, t);
    // glam is column-major: g.col(j)[i] is G[i][j].
    let at = |i: usize, j: usize| g.col(j)[i];
    let v_rho = -grad.v_translation;
    let v_phi = DVec3::new(-(at(2, 1) - at(1, 2)), -(at(0, 2) - at(2, 0)), -(at(1, 0) - at(0, 1)));
    [v_rho.x as f32, v_rho.y as f32, v_rho.z as f32, v_phi.x as f32, v_phi.y as f32, v_phi.z as f32]
}

fn outer(a: DVec3, b: DVec3) -> DMat3 {
    DMat3::from_cols(a * b.x, a * b.y, a * b.z)
}

/// Camera-space position of a world point.
#[inline]
pub fn to_camera(camera: &CameraModel, world: Vec3A) -> Vec3A {
    camera.rotation * world + camera.translation
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Mat3;

    fn close(a: Affine3A, b: Affine3A, tol: f32) -> bool {
        a.matrix3.abs_diff_eq(b.matrix3, tol) && a.translation.abs_diff_eq(b.translation, tol)
    }

    #[test]
    fn exp_of_zero_is_identity_and_small_angles_are_continuous() {
        assert!(close(se3_exp([0.0; 6]), Affine3A::IDENTITY, 0.0));
        // Both sides of the series switch agree.
        let below = se3_exp([0.1, -0.2, 0.3, 0.0, 0.0, 0.999e-4]);
        let above = se3_exp([0.1, -0.2, 0.3, 0.0, 0.0, 1.001e-4]);
        assert!(close(below, above, 1e-6));
    }

    #[test]
    fn exp_matches_rotation_and_translation_of_a_screw_motion() {
        // A pure rotation about z by 90°: exp gives the same rotation as glam's axis-angle.
        let e = se3_exp([0.0, 0.0, 0.0, 0.0, 0.0, std::f32::consts::FRAC_PI_2]);
        let q = glam::Quat::from_rotation_z(std::f32::consts::FRAC_PI_2);
        assert!(e.matrix3.abs_diff_eq(Mat3A::from_quat(q), 1e-6));
        // A translation along the rotation axis is not bent by V(φ).
        let e = se3_exp([0.0, 0.0, 2.0, 0.0, 0.0, 1.0]);
        assert!(e.translation.abs_diff_eq(Vec3A::new(0.0, 0.0, 2.0), 1e-6));
        // exp(δ)·exp(−δ) = identity.
        let d = [0.3, -0.1, 0.2, 0.4, -0.5, 0.25];
        let inv = d.map(|x| -x);
        assert!(close(se3_exp(d) * se3_exp(inv), Affine3A::IDENTITY, 1e-6));
    }

    #[test]
    fn pose_gradient_of_a_linear_function_of_camera_points_matches_finite_differences() {
        // L = Σ aᵢ · p_c(xᵢ); its δ-gradient by the formula vs by perturbing the pose.
        let points = [Vec3::new(0.3, -0.2, 2.0), Vec3::new(-1.0, 0.5, 3.0), Vec3::new(0.1, 0.9, 1.5)];
        let weights = [Vec3::new(1.0, -2.0, 0.5), Vec3::new(0.3, 0.7, -1.1), Vec3::new(-0.4, 0.2, 0.9)];
        let pose = Affine3A::from_rotation_translation(
            glam::Quat::from_euler(glam::EulerRot::XYZ, 0.2, -0.4, 0.7),
            Vec3::new(0.5, -1.0, 0.25),
        );
        let intrinsics = Intrinsics { width: 64, height: 48, fx: 50.0, fy: 50.0, cx: 32.0, cy: 24.0 };
        let loss = |pose: Affine3A| -> f64 {
            let cam =
                CameraModel::new(&SplatCamera { intrinsics, world_from_camera: pose }, &RasterSettings::default());
            points.iter().zip(&weights).map(|(p, a)| a.dot(to_camera(&cam, Vec3A::from(*p)).into()) as f64).sum()
        };
        let cam = CameraModel::new(&SplatCamera { intrinsics, world_from_camera: pose }, &RasterSettings::default());
        let mut grad = CameraFromWorldGrad::default();
        for (p, a) in points.iter().zip(&weights) {
            // p_c = W p + t: ∂L/∂W = a pᵀ, ∂L/∂t = a.
            grad.add(Mat3A::from(Mat3::from_cols(*a * p.x, *a * p.y, *a * p.z)), Vec3A::from(*a));
        }
        let analytic = pose_gradient(&grad, &cam);
        for k in 0..6 {
            let eps = 1e-3;
            let mut d = [0.0f32; 6];
            d[k] = eps;
            let plus = loss(pose * se3_exp(d));
            d[k] = -eps;
            let minus = loss(pose * se3_exp(d));
            let fd = (plus - minus) / (2.0 * eps as f64);
            assert!(
                (fd - analytic[k] as f64).abs() < 2e-3 * (1.0 + fd.abs()),
                "k {k}: fd {fd} analytic {}",
                analytic[k]
            );
        }
    }
}
