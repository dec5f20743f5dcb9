//! Components of a Gaussian entity, and the activations between stored and rendered values. Hot loops read the
//! mirror of these in `SplatScene` (`crate::scene`), never the entities.

use bevy_ecs::component::Component;
use bevy_ecs::entity::Entity;
use glam::{Quat, Vec3};

/// SH degree-0 basis constant Y_0^0 = 1 / (2 sqrt(pi)); rgb = 0.5 + SH_C0 * sh0.
pub const SH_C0: f32 = 0.282_094_8;

/// A Gaussian's parameters, stored before activation: the mean (metres, world), the natural log of the
/// per-axis standard deviations (metres), the rotation (renderers normalize, so a drifting norm changes
/// nothing), the degree-0 spherical-harmonic colour coefficient and the opacity before the sigmoid.
///
/// One component, not five: every writer (densification, the optimizer's write-back) writes them together,
/// and one change tick per Gaussian is what the scene's extract tests (the cost of a sync with nothing
/// changed is one tick read per Gaussian instead of five).
#[derive(Component, Clone, Copy, Debug, PartialEq)]
pub struct Gaussian {
    pub mean: Vec3,
    pub log_scale: Vec3,
    pub rotation: Quat,
    pub sh0: Vec3,
    pub opacity_logit: f32,
}

impl Gaussian {
    /// sRGB colour, not clamped.
    pub fn rgb(&self) -> Vec3 {
        rgb_from_sh0(self.sh0)
    }

    pub fn opacity(&self) -> f32 {
        sigmoid(self.opacity_logit)
    }

    /// The row the rasterizer stores (rotation w first).
    pub fn row(&self) -> crate::scene::GaussianRow {
        let q = self.rotation;
        crate::scene::GaussianRow {
            mean: self.mean.to_array(),
            log_scale: self.log_scale.to_array(),
            rotation: [q.w, q.x, q.y, q.z],
            sh0: self.sh0.to_array(),
            opacity_logit: self.opacity_logit,
        }
    }

    pub fn from_row(row: &crate::scene::GaussianRow) -> Self {
        let [w, x, y, z] = row.rotation;
        Self {
            mean: Vec3::from(row.mean),
            log_scale: Vec3::from(row.log_scale),
            rotation: Quat::from_xyzw(x, y, z, w),
            sh0: Vec3::from(row.sh0),
            opacity_logit: row.opacity_logit,
        }
    }
}

/// The instance this Gaussian belongs to; its semantic label follows the instance.
#[derive(Component, Clone, Copy, Debug, PartialEq, Eq)]
pub struct OfInstance(pub Entity);

/// The session (its index in the run) in which Densify spawned this Gaussian: a revisit's localized
/// refinement may move only what that revisit added.
#[derive(Component, Clone, Copy, Debug, PartialEq, Eq)]
pub struct SpawnedIn(pub u32);

/// Densify seeded this Gaussian in a revisit, for an instance the revisit found, in a voxel that already
/// held the Gaussian named here (an older instance's: the table top under a laptop put on it). The voxel's
/// link moved to this one; the older one stays, labelled as it was.
#[derive(Component, Clone, Copy, Debug, PartialEq, Eq)]
pub struct ReseededOver(pub Entity);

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
