//! Components of a Gaussian entity, and the activations between stored and rendered values. Hot loops read the
//! mirror of these in `SplatScene` (`crate::scene`), never the entities.

use bevy_ecs::component::Component;
use bevy_ecs::entity::Entity;
use glam::{Quat, Vec3};

/// SH degree-0 basis constant Y_0^0 = 1 / (2 sqrt(pi)); rgb = 0.5 + SH_C0 * sh0.
pub const SH_C0: f32 = 0.282_094_8;

#[derive(Component, Clone, Copy, Debug, PartialEq)]
pub struct Mean(pub Vec3);

/// Natural log of the per-axis standard deviations, in metres.
#[derive(Component, Clone, Copy, Debug, PartialEq)]
pub struct LogScale(pub Vec3);

/// Unit quaternion; renderers normalize, so a drifting norm changes nothing.
#[derive(Component, Clone, Copy, Debug, PartialEq)]
pub struct Rotation(pub Quat);

/// Degree-0 spherical-harmonic colour coefficient.
#[derive(Component, Clone, Copy, Debug, PartialEq)]
pub struct Sh0(pub Vec3);

/// Opacity before the sigmoid.
#[derive(Component, Clone, Copy, Debug, PartialEq)]
pub struct OpacityLogit(pub f32);

/// The instance this Gaussian belongs to; its semantic label follows the instance.
#[derive(Component, Clone, Copy, Debug, PartialEq, Eq)]
pub struct OfInstance(pub Entity);

/// The voxel that seeded this Gaussian: its block entity and the voxel's index inside the block.
#[derive(Component, Clone, Copy, Debug, PartialEq, Eq)]
pub struct SeededBy {
    pub block: Entity,
    pub voxel: u16,
}

#[inline]
pub fn rgb_from_sh0(sh0: Vec3) -> Vec3 {
    Vec3::splat(0.5) + SH_C0 * sh0
}

#[inline]
pub fn sh0_from_rgb(rgb: Vec3) -> Vec3 {
    (rgb - Vec3::splat(0.5)) / SH_C0
}

#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Inverse of the sigmoid, for p in (0, 1).
#[inline]
pub fn logit(p: f32) -> f32 {
    (p / (1.0 - p)).ln()
}
