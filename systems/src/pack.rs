//! Packing Gaussian entities into the rasterizer's contiguous arrays: hot loops run on `GaussianParams`,
//! never on per-entity lookups.

use bevy_ecs::prelude::*;
use dgsg_components::gaussian::{LogScale, Mean, OpacityLogit, Rotation, Sh0};
use dgsg_components::splat::GaussianParams;

/// Appends one Gaussian's components (rotation stored w first, as the rasterizer reads it).
#[inline]
pub fn push_gaussian(params: &mut GaussianParams, mean: &Mean, scale: &LogScale, rotation: &Rotation, sh0: &Sh0, opacity: &OpacityLogit) {
    let q = rotation.0;
    params.means.push(mean.0.to_array());
    params.log_scales.push(scale.0.to_array());
    params.rotations.push([q.w, q.x, q.y, q.z]);
    params.sh0.push(sh0.0.to_array());
    params.opacity_logits.push(opacity.0);
}

/// Every Gaussian of the world, packed.
pub fn pack_gaussians(world: &mut World) -> GaussianParams {
    let mut query = world.query::<(&Mean, &LogScale, &Rotation, &Sh0, &OpacityLogit)>();
    let mut params = GaussianParams::with_capacity(query.iter(world).len());
    for (m, s, r, c, o) in query.iter(world) {
        push_gaussian(&mut params, m, s, r, c, o);
    }
    params
}
