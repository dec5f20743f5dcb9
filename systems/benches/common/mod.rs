//! The synthetic scene of the rasterizer benchmarks, shared by the CPU bench (`systems/benches/splat.rs`)
//! and the wgpu bench (`shaders/benches/splat_gpu.rs`) so that both measure the same work: see the CPU
//! bench's documentation for its definition.
#![allow(dead_code)]

use dgsg_components::frame::Intrinsics;
use dgsg_components::rng::SplitMix64;
use dgsg_components::splat::{GaussianParams, ImageGrads, SplatCamera};
use glam::{Affine3A, Quat, Vec3};

/// Normalized camera (width 1): the scene is defined in angles and metres, not pixels.
pub const FOCAL_PER_WIDTH: f32 = 0.8;

pub fn scene(n: usize) -> GaussianParams {
    let mut rng = SplitMix64::new(0x5eed);
    let aspect = 0.75;
    let mut p = GaussianParams::with_capacity(n);
    for _ in 0..n {
        let z = rng.range_f32(2.0, 6.0);
        // Tangents of the widened frustum: half width 0.5·1.2 over focal 0.8.
        let x = rng.range_f32(-0.6, 0.6) / FOCAL_PER_WIDTH * z;
        let y = rng.range_f32(-0.6, 0.6) * aspect / FOCAL_PER_WIDTH * z;
        let log_scale = Vec3::new(
            rng.range_f32(0.01f32.ln(), 0.04f32.ln()),
            rng.range_f32(0.01f32.ln(), 0.04f32.ln()),
            rng.range_f32(0.01f32.ln(), 0.04f32.ln()),
        );
        // Uniform rotation (Shoemake).
        let (u1, u2, u3) =
            (rng.next_f32(), rng.range_f32(0.0, std::f32::consts::TAU), rng.range_f32(0.0, std::f32::consts::TAU));
        let q = Quat::from_xyzw(
            (1.0 - u1).sqrt() * u2.sin(),
            (1.0 - u1).sqrt() * u2.cos(),
            u1.sqrt() * u3.sin(),
            u1.sqrt() * u3.cos(),
        );
        let rgb = Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32());
        p.push(Vec3::new(x, y, z), log_scale, [q.w, q.x, q.y, q.z], rgb, rng.range_f32(0.2, 0.9));
    }
    p
}

pub fn camera(width: u32, height: u32) -> SplatCamera {
    let f = FOCAL_PER_WIDTH * width as f32;
    SplatCamera {
        intrinsics: Intrinsics { width, height, fx: f, fy: f, cx: width as f32 / 2.0, cy: height as f32 / 2.0 },
        world_from_camera: Affine3A::IDENTITY,
    }
}

pub fn gradient_images(width: u32, height: u32) -> ImageGrads {
    let mut rng = SplitMix64::new(7);
    let n = (width * height) as usize;
    ImageGrads {
        v_color: (0..n)
            .map(|_| [rng.range_f32(-1.0, 1.0), rng.range_f32(-1.0, 1.0), rng.range_f32(-1.0, 1.0)])
            .collect(),
        v_depth: (0..n).map(|_| rng.range_f32(-1.0, 1.0)).collect(),
        v_alpha: vec![0.0; n],
    }
}
