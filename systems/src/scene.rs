//! The extract step of the Gaussian scene: [`extract_splat_scene`] mirrors the Gaussian entities into
//! [`SplatScene`] from bevy's change detection, then lets the renderer prepare its copy.
//!
//! It runs after every stage that changes Gaussians ([`sync_splat_scene`], placed by the plug-ins that own
//! those stages) and once more at the end of each frame, always as the same cached system, so each change is
//! seen once and no removal is missed. Outside a schedule, [`resync_splat_scene`] rebuilds the mirror from
//! whatever the world holds.

use bevy_ecs::prelude::*;
use dgsg_components::backend::SplatRenderer;
use dgsg_components::gaussian::{Gaussian, OfInstance};
use dgsg_components::scene::{GaussianRow, SplatScene};

/// A Gaussian changed (or is new), or moved to another instance.
pub type GaussianChanged = Or<(Changed<Gaussian>, Changed<OfInstance>)>;

/// The components of a Gaussian entity, as a query reads them.
pub type GaussianItem<'a> = (Entity, &'a Gaussian, Option<&'a OfInstance>);

/// Mirrors what changed since its last run: despawned Gaussians leave (swap-remove), new and changed ones
/// are written, re-labelled ones change instance. Unchanged Gaussians are not visited beyond bevy's
/// change-tick test.
///
/// New rows and instance changes are applied in the order of the Gaussians' parameters, not in the order
/// the change query visits them: that order follows the ECS tables' history (moves between archetypes
/// swap-remove), which differs between a world that mapped and the same map loaded from disk. With a canonical order, the
/// rows and each instance's row list come out the same in both, and so does everything computed over them.
pub fn extract_splat_scene(
    mut scene: ResMut<SplatScene>,
    mut despawned: RemovedComponents<Gaussian>,
    mut unlabelled: RemovedComponents<OfInstance>,
    changed: Query<GaussianItem, GaussianChanged>,
) {
    // Read first, so that a scene with nothing to do is not marked changed by the `ResMut` access.
    let gone: Vec<Entity> = despawned.read().collect();
    let unlabelled: Vec<Entity> = unlabelled.read().collect();
    if gone.is_empty() && unlabelled.is_empty() && changed.is_empty() {
        return;
    }
    for entity in gone {
        scene.remove(entity);
    }
    // Removals come in the order their commands ran, which does not depend on the tables.
    for entity in unlabelled {
        scene.set_instance(entity, None);
    }
    let mut ordered: Vec<(Entity, GaussianRow, Option<Entity>)> = Vec::new();
    for (entity, gaussian, of) in &changed {
        let instance = of.map(|o| o.0);
        match scene.row(entity) {
            // A value change in place: order does not matter.
            Some(row) if scene.instance(row) == instance => {
                scene.upsert(entity, gaussian.row(), instance);
            }
            _ => ordered.push((entity, gaussian.row(), instance)),
        }
    }
    ordered.sort_by_key(|o| row_order_key(&o.1));
    for (entity, row, instance) in ordered {
        scene.upsert(entity, row, instance);
    }
}

/// The parameters' bits, mean first: two Gaussians with the same key are the same Gaussian.
fn row_order_key(row: &GaussianRow) -> [u32; 14] {
    let mut key = [0u32; 14];
    let values = row.mean.iter().chain(&row.log_scale).chain(&row.rotation).chain(&row.sh0).chain([&row.opacity_logit]);
    for (k, v) in key.iter_mut().zip(values) {
        *k = v.to_bits();
    }
    key
}

/// Brings the renderer's copy of the scene up to date.
pub fn prepare_renderer(world: &mut World) {
    let (Some(renderer), Some(scene)) = (world.get_resource::<SplatRenderer>(), world.get_resource::<SplatScene>())
    else {
        return;
    };
    if let Err(e) = renderer.0.prepare(scene) {
        tracing::warn!("renderer {}: preparing the scene failed: {e}", renderer.0.name());
    }
}

/// The extract as one system instance wherever it is placed (so each change is mirrored once), followed by
/// the renderer's prepare.
pub fn sync_splat_scene(world: &mut World) {
    if let Err(e) = world.run_system_cached(extract_splat_scene) {
        tracing::error!("extracting the Gaussian scene failed: {e}");
    }
    prepare_renderer(world);
}

/// Rebuilds the mirror from the world as it is, for code outside a schedule that changed Gaussians
/// directly: every Gaussian is written (unchanged rows stay unstamped), and rows whose entity is no longer a
/// Gaussian are removed. O(Gaussians).
pub fn resync_splat_scene(world: &mut World) {
    world.init_resource::<SplatScene>();
    let mut query = world.query::<GaussianItem>();
    let rows: Vec<(Entity, GaussianRow, Option<Entity>)> =
        query.iter(world).map(|(e, g, of)| (e, g.row(), of.map(|o| o.0))).collect();
    let alive: bevy_ecs::entity::EntityHashSet = rows.iter().map(|r| r.0).collect();
    let mut scene = world.resource_mut::<SplatScene>();
    let stale: Vec<Entity> = scene.entities().iter().copied().filter(|e| !alive.contains(e)).collect();
    for entity in stale {
        scene.remove(entity);
    }
    for (entity, row, instance) in rows {
        scene.upsert(entity, row, instance);
    }
    // Later extracts see only what changes from here on.
    let _ = world.run_system_cached(extract_splat_scene);
    prepare_renderer(world);
}
