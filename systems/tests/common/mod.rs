//! Scenes, cameras and a seeded generator shared by the splat tests.
#![allow(dead_code)]

use dgsg_components::frame::Intrinsics;
use dgsg_components::rng::SplitMix64;
use dgsg_components::splat::{GaussianParams, RasterSettings, RenderOptions, SplatCamera};
use glam::{Affine3A, EulerRot, Quat, Vec3};

/// The project's SplitMix64 with the draws these tests use.
pub struct Rng(SplitMix64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(SplitMix64::new(seed))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        self.0.range_f32(lo, hi)
    }

    /// Standard normal (Box–Muller, in f32 from the draws above, as these tests' scenes were made).
    pub fn normal(&mut self) -> f32 {
        let u1 = self.uniform(1e-7, 1.0);
        let u2 = self.uniform(0.0, 1.0);
        (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
    }

    pub fn unit_quat(&mut self) -> Quat {
        Quat::from_xyzw(self.normal(), self.normal(), self.normal(), self.normal()).normalize()
    }
}

/// A camera looking roughly along +y of the world (Z up), off the origin, with an off-centre principal point so
/// that asymmetric code paths are exercised.
pub fn camera(width: u32, height: u32) -> SplatCamera {
    let f = 1.2 * width as f32;
    let intrinsics =
        Intrinsics { width, height, fx: f, fy: f * 1.02, cx: width as f32 * 0.52, cy: height as f32 * 0.47 };
    // OpenCV camera (z forward, y down) turned to look along world +y with world z up, then tilted a little.
    let look_along_y = Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2);
    let tilt = Quat::from_euler(EulerRot::XYZ, 0.05, -0.08, 0.03);
    SplatCamera {
        intrinsics,
        world_from_camera: Affine3A::from_rotation_translation(look_along_y * tilt, Vec3::new(0.3, -0.5, 1.2)),
    }
}

/// A camera-space point of pixel (u, v) at depth z, in world coordinates.
pub fn world_point(camera: &SplatCamera, u: f32, v: f32, z: f32) -> Vec3 {
    camera.world_from_camera.transform_point3(camera.intrinsics.unproject(u, v, z))
}

/// Settings for finite differences: alpha_min tiny, so that a Gaussian's footprint edge (where α jumps from 0
/// to alpha_min) is a jump of ~1e-7 instead of 1/255, and no early termination (a jump too). With opacities
/// below 0.8 the alpha_max clamp never acts.
pub fn smooth_options(background: [f32; 3]) -> RenderOptions {
    RenderOptions {
        background,
        // Depth planes on: their slope's gradient is the most intricate, and the mean's depth is their case s = 0.
        settings: RasterSettings { alpha_min: 1e-7, transmittance_min: 0.0, depth_planes: true, ..Default::default() },
    }
}

/// `n` random Gaussians whose means project inside the image (away from the border), at depths in
/// [z_near, z_far], with per-axis scales in [scale_lo, scale_hi] metres and opacities in [0.3, 0.75].
pub fn random_scene(
    rng: &mut Rng,
    camera: &SplatCamera,
    n: usize,
    z_range: [f32; 2],
    scale_range: [f32; 2],
) -> GaussianParams {
    let (w, h) = (camera.intrinsics.width as f32, camera.intrinsics.height as f32);
    let mut p = GaussianParams::default();
    for _ in 0..n {
        let u = rng.uniform(0.15 * w, 0.85 * w);
        let v = rng.uniform(0.15 * h, 0.85 * h);
        let z = rng.uniform(z_range[0], z_range[1]);
        let mean = world_point(camera, u, v, z);
        let log_scale = Vec3::new(
            rng.uniform(scale_range[0].ln(), scale_range[1].ln()),
            rng.uniform(scale_range[0].ln(), scale_range[1].ln()),
            rng.uniform(scale_range[0].ln(), scale_range[1].ln()),
        );
        let q = rng.unit_quat();
        // Unnormalized on purpose (norm 0.5–2): the rasterizer must normalize.
        let norm = rng.uniform(0.5, 2.0);
        let rgb = Vec3::new(rng.uniform(0.1, 0.9), rng.uniform(0.1, 0.9), rng.uniform(0.1, 0.9));
        p.push(mean, log_scale, [q.w * norm, q.x * norm, q.y * norm, q.z * norm], rgb, rng.uniform(0.3, 0.75));
    }
    p
}

/// A textured wall of Gaussians facing the camera at depth `z`, covering the view with a margin, with smooth
/// random colour blobs: a scene with enough texture for pose estimation.
pub fn textured_wall(rng: &mut Rng, camera: &SplatCamera, z: f32, spacing_px: f32, tilt: f32) -> GaussianParams {
    let (w, h) = (camera.intrinsics.width as f32, camera.intrinsics.height as f32);
    let mut p = GaussianParams::default();
    let blobs: Vec<(f32, f32, Vec3)> = (0..12)
        .map(|_| {
            (
                rng.uniform(-0.1, 1.1) * w,
                rng.uniform(-0.1, 1.1) * h,
                Vec3::new(rng.uniform(0.0, 1.0), rng.uniform(0.0, 1.0), rng.uniform(0.0, 1.0)),
            )
        })
        .collect();
    let sigma_m = spacing_px * z / camera.intrinsics.fx * 0.7;
    let mut v = -0.15 * h;
    while v < 1.15 * h {
        let mut u = -0.15 * w;
        while u < 1.15 * w {
            // Depth varies across the wall (a tilted plane), so depth carries geometry too.
            let depth = z + tilt * (u / w - 0.5);
            let mean = world_point(camera, u, v, depth);
            let mut rgb = Vec3::splat(0.15);
            for (bu, bv, c) in &blobs {
                let d2 = ((u - bu) / w).powi(2) + ((v - bv) / h).powi(2);
                rgb += *c * (-d2 / 0.01).exp();
            }
            let rgb = rgb.clamp(Vec3::splat(0.02), Vec3::splat(0.98));
            let q = camera.world_from_camera.to_scale_rotation_translation().1;
            p.push(mean, Vec3::new(sigma_m.ln(), sigma_m.ln(), (0.3 * sigma_m).ln()), [q.w, q.x, q.y, q.z], rgb, 0.9);
            u += spacing_px;
        }
        v += spacing_px;
    }
    p
}

pub fn psnr(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    let mse: f64 = a.iter().zip(b).flat_map(|(x, y)| (0..3).map(move |c| ((x[c] - y[c]) as f64).powi(2))).sum::<f64>()
        / (3 * a.len()) as f64;
    10.0 * (1.0 / mse).log10()
}

/// Gaussians that must all be culled, with what makes each one so.
pub fn culled_gaussians(cam: &SplatCamera) -> Vec<(&'static str, GaussianParams)> {
    let unit = [1.0, 0.0, 0.0, 0.0];
    let ok_scale = Vec3::splat(0.05f32.ln());
    let centre = world_point(cam, 24.0, 20.0, 2.0);
    let one = |mean: Vec3, log_scale: Vec3, rot: [f32; 4], sh0: [f32; 3], logit: f32| GaussianParams {
        means: vec![mean.to_array()],
        log_scales: vec![log_scale.to_array()],
        rotations: vec![rot],
        sh0: vec![sh0],
        opacity_logits: vec![logit],
    };
    let behind = cam.world_from_camera.transform_point3(Vec3::new(0.0, 0.0, -2.0));
    let before_near = world_point(cam, 24.0, 20.0, 0.005);
    let outside = world_point(cam, -300.0, 20.0, 2.0);
    vec![
        ("behind the camera", one(behind, Vec3::splat(0.5f32.ln()), unit, [1.0; 3], 2.0)),
        ("before the near plane", one(before_near, ok_scale, unit, [1.0; 3], 2.0)),
        ("outside the image", one(outside, ok_scale, unit, [1.0; 3], 2.0)),
        ("NaN mean", one(Vec3::new(f32::NAN, 0.0, 0.0), ok_scale, unit, [1.0; 3], 2.0)),
        ("infinite mean", one(Vec3::new(0.0, f32::INFINITY, 0.0), ok_scale, unit, [1.0; 3], 2.0)),
        ("infinite log-scale", one(centre, Vec3::new(f32::INFINITY, 0.0, 0.0), unit, [1.0; 3], 2.0)),
        ("NaN log-scale", one(centre, Vec3::new(0.0, f32::NAN, 0.0), unit, [1.0; 3], 2.0)),
        ("overflowing scale", one(centre, Vec3::splat(60.0), unit, [1.0; 3], 2.0)),
        ("zero quaternion", one(centre, ok_scale, [0.0; 4], [1.0; 3], 2.0)),
        ("NaN quaternion", one(centre, ok_scale, [f32::NAN, 0.0, 0.0, 1.0], [1.0; 3], 2.0)),
        ("infinite quaternion", one(centre, ok_scale, [f32::INFINITY, 0.0, 0.0, 1.0], [1.0; 3], 2.0)),
        ("NaN colour", one(centre, ok_scale, unit, [f32::NAN, 0.0, 0.0], 2.0)),
        ("infinite colour", one(centre, ok_scale, unit, [0.0, f32::NEG_INFINITY, 0.0], 2.0)),
        ("NaN opacity", one(centre, ok_scale, unit, [1.0; 3], f32::NAN)),
        ("infinite opacity", one(centre, ok_scale, unit, [1.0; 3], f32::INFINITY)),
        ("transparent", one(centre, ok_scale, unit, [1.0; 3], -20.0)),
    ]
}
