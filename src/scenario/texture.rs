//! Procedural solid textures: a colour as a function of a 3D point in the surface owner's frame (an
//! object's local frame, or the world for walls, floor and ceiling). Solid rather than UV textures need
//! no parametrization of composites and stay attached to an object when it moves.

use glam::Vec3;

use super::rng::{finalize, mix};
use super::spec::{Axis, MaterialSpec, TextureKind};

/// A material ready to shade: colours in linear light.
#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    pub kind: TextureKind,
    pub color: Vec3,
    pub color2: Vec3,
    pub scale: f32,
    pub axis: usize,
    /// Keys the value-noise lattice, so two noisy objects do not share a pattern.
    pub noise_seed: u64,
}

/// sRGB transfer function to linear light.
pub fn srgb_to_linear(c: f32) -> f32 {
    if c <= 0.04045 { c / 12.92 } else { ((c + 0.055) / 1.055).powf(2.4) }
}

pub fn linear_to_srgb(c: f32) -> f32 {
    if c <= 0.003_130_8 { c * 12.92 } else { 1.055 * c.powf(1.0 / 2.4) - 0.055 }
}

fn srgb3(c: [f32; 3]) -> Vec3 {
    Vec3::new(srgb_to_linear(c[0]), srgb_to_linear(c[1]), srgb_to_linear(c[2]))
}

impl Material {
    pub fn from_spec(spec: &MaterialSpec, noise_seed: u64) -> Self {
        // Without a second colour a pattern alternates with the same hue at 55 % brightness (in sRGB),
        // enough contrast to be visible and to give the mapper texture to track.
        let color2 = spec.color2.unwrap_or([spec.color[0] * 0.55, spec.color[1] * 0.55, spec.color[2] * 0.55]);
        Self {
            kind: spec.texture,
            color: srgb3(spec.color),
            color2: srgb3(color2),
            scale: spec.scale,
            axis: match spec.axis {
                Axis::X => 0,
                Axis::Y => 1,
                Axis::Z => 2,
            },
            noise_seed,
        }
    }

    /// The default trim of a composite: the primary material, darker.
    pub fn darker(&self, factor: f32) -> Self {
        Self { color: self.color * factor, color2: self.color2 * factor, ..self.clone() }
    }

    /// Linear albedo at `p`. The caller passes a point nudged slightly inside the surface, so that a
    /// face lying exactly on a cell boundary takes one cell consistently instead of flickering.
    pub fn albedo(&self, p: Vec3) -> Vec3 {
        let t = match self.kind {
            TextureKind::Solid => return self.color,
            TextureKind::Checker => {
                let q = (p / self.scale).floor();
                let parity = (q.x as i64 + q.y as i64 + q.z as i64).rem_euclid(2);
                parity as f32
            }
            TextureKind::Stripes => {
                if (p[self.axis] / self.scale).rem_euclid(1.0) < 0.5 {
                    0.0
                } else {
                    1.0
                }
            }
            TextureKind::Noise => {
                // Two octaves of value noise; weights sum to 1 so t stays in [0, 1].
                let q = p / self.scale;
                0.65 * value_noise(q, self.noise_seed) + 0.35 * value_noise(q * 2.0, self.noise_seed ^ 0x5bd1_e995)
            }
        };
        self.color.lerp(self.color2, t)
    }
}

/// Lattice value in [0, 1] at an integer point.
fn lattice(x: i64, y: i64, z: i64, seed: u64) -> f32 {
    (finalize(mix(&[seed, x as u64, y as u64, z as u64])) >> 40) as f32 / (1u64 << 24) as f32
}

/// Trilinear value noise with smoothstep weights, in [0, 1].
pub fn value_noise(p: Vec3, seed: u64) -> f32 {
    let base = p.floor();
    let f = p - base;
    let w = f * f * (Vec3::splat(3.0) - 2.0 * f);
    let (x, y, z) = (base.x as i64, base.y as i64, base.z as i64);
    let mut acc = 0.0;
    for corner in 0..8 {
        let (dx, dy, dz) = (corner & 1, (corner >> 1) & 1, (corner >> 2) & 1);
        let weight = (if dx == 1 { w.x } else { 1.0 - w.x })
            * (if dy == 1 { w.y } else { 1.0 - w.y })
            * (if dz == 1 { w.z } else { 1.0 - w.z });
        acc += weight * lattice(x + dx as i64, y + dy as i64, z + dz as i64, seed);
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(kind: TextureKind) -> MaterialSpec {
        MaterialSpec { texture: kind, color: [1.0, 0.0, 0.0], color2: Some([0.0, 0.0, 1.0]), scale: 0.1, axis: Axis::X }
    }

    #[test]
    fn patterns_alternate() {
        let c = Material::from_spec(&spec(TextureKind::Checker), 0);
        assert_ne!(c.albedo(Vec3::new(0.05, 0.05, 0.05)), c.albedo(Vec3::new(0.15, 0.05, 0.05)));
        assert_eq!(c.albedo(Vec3::new(0.05, 0.05, 0.05)), c.albedo(Vec3::new(0.15, 0.15, 0.05)));
        let s = Material::from_spec(&spec(TextureKind::Stripes), 0);
        assert_ne!(s.albedo(Vec3::new(0.02, 0.0, 0.0)), s.albedo(Vec3::new(0.07, 0.0, 0.0)));
        assert_eq!(s.albedo(Vec3::new(0.02, 0.0, 0.0)), s.albedo(Vec3::new(0.02, 5.0, 3.0)));
    }

    #[test]
    fn noise_is_bounded_continuous_and_seeded() {
        let mut prev = value_noise(Vec3::new(0.0, 0.3, 0.7), 3);
        for i in 1..200 {
            let v = value_noise(Vec3::new(i as f32 * 0.01, 0.3, 0.7), 3);
            assert!((0.0..=1.0).contains(&v));
            assert!((v - prev).abs() < 0.1);
            prev = v;
        }
        assert_ne!(value_noise(Vec3::new(0.5, 0.5, 0.5), 3), value_noise(Vec3::new(0.5, 0.5, 0.5), 4));
    }

    #[test]
    fn srgb_round_trip() {
        for i in 0..=20 {
            let c = i as f32 / 20.0;
            assert!((linear_to_srgb(srgb_to_linear(c)) - c).abs() < 1e-5);
        }
    }
}
