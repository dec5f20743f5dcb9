//! The Gaussian scene every stage renders: the Gaussian entities mirrored into structure-of-arrays rows,
//! the way bevy's render world mirrors the main world.
//!
//! The entities stay the truth. One extract system (`dgsg_systems::scene::extract_splat_scene`) keeps the
//! mirror in step with them from bevy's change detection, so an unchanged Gaussian costs nothing; a despawned
//! one is swap-removed. Stages read the mirror to render (through the `SplatBackend` handle), to find an
//! instance's Gaussians, or to read every Gaussian's parameters without a query. Stages that optimize change
//! rows here, mark them ([`SplatScene::mark_changed`]) and write back to the entities only those rows.
//!
//! One thing is kept here and not on the entities: the Adam moments, which are the optimizer's state rather
//! than the scene's. They follow their row through swap-removes; a Gaussian new to the mirror starts with
//! zero moments and a zero step count, as a densified one does; and every session starts them afresh
//! ([`SplatScene::reset_optimizer`]), so they never outlive the session whose gradients they average.
//!
//! Every change (a row added, changed, moved or re-labelled) advances [`SplatScene::generation`] and stamps
//! the row, so a GPU backend uploads only the rows stamped after the generation it holds
//! ([`SplatScene::rows_changed_since`]).

use bevy_ecs::entity::{Entity, EntityHashMap};
use bevy_ecs::resource::Resource;

use crate::splat::{GaussianMoments, GaussianParams};

/// One Gaussian's parameters as the rasterizer stores them (see [`GaussianParams`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GaussianRow {
    pub mean: [f32; 3],
    pub log_scale: [f32; 3],
    /// `[w, x, y, z]`.
    pub rotation: [f32; 4],
    pub sh0: [f32; 3],
    pub opacity_logit: f32,
}

/// A number unique to each scene object in the process, so a backend holding a copy can tell two scenes apart
/// even when they have the same generation (two scenes made [`SplatScene::from_params`], say).
#[derive(Debug)]
struct SceneUid(u64);

impl Default for SceneUid {
    fn default() -> Self {
        static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
        Self(NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed))
    }
}

/// The mirror; see the module documentation.
#[derive(Resource, Debug, Default)]
pub struct SplatScene {
    uid: SceneUid,
    params: GaussianParams,
    moments: GaussianMoments,
    entity_of_row: Vec<Entity>,
    row_of_entity: EntityHashMap<u32>,
    instance_of_row: Vec<Option<Entity>>,
    /// Where each row sits in its instance's list, so leaving the list is O(1).
    slot_in_instance: Vec<u32>,
    rows_of_instance: EntityHashMap<Vec<u32>>,
    /// The generation at which each row last changed.
    changed_at: Vec<u64>,
    generation: u64,
    /// Instances whose last row left (pruned, despawned or re-labelled), until taken.
    emptied: Vec<Entity>,
}

impl SplatScene {
    /// Unique to this scene object within the process (see `SceneUid`).
    pub fn uid(&self) -> u64 {
        self.uid.0
    }

    /// A scene of bare parameters, with no entities behind its rows (for kernels, tests and benchmarks).
    pub fn from_params(params: GaussianParams) -> Self {
        let n = params.len();
        Self {
            moments: GaussianMoments::new(n),
            entity_of_row: vec![Entity::PLACEHOLDER; n],
            instance_of_row: vec![None; n],
            slot_in_instance: vec![0; n],
            changed_at: vec![1; n],
            generation: 1,
            params,
            ..Default::default()
        }
    }

    pub fn len(&self) -> usize {
        self.entity_of_row.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entity_of_row.is_empty()
    }

    pub fn params(&self) -> &GaussianParams {
        &self.params
    }

    pub fn moments(&self) -> &GaussianMoments {
        &self.moments
    }

    /// Parameters and moments to change in place (an optimizer); follow with [`Self::mark_changed`] for the
    /// rows changed, and write those rows back to their entities.
    pub fn params_and_moments_mut(&mut self) -> (&mut GaussianParams, &mut GaussianMoments) {
        (&mut self.params, &mut self.moments)
    }

    /// Advances with every change; see [`Self::rows_changed_since`].
    pub fn generation(&self) -> u64 {
        self.generation
    }

    /// The rows changed after `generation` (all rows for 0), for a backend that holds a copy.
    pub fn rows_changed_since(&self, generation: u64) -> impl Iterator<Item = u32> + '_ {
        self.changed_at.iter().enumerate().filter(move |(_, g)| **g > generation).map(|(r, _)| r as u32)
    }

    /// The entity behind a row (`Entity::PLACEHOLDER` in a scene made [`Self::from_params`]).
    pub fn entity(&self, row: u32) -> Entity {
        self.entity_of_row[row as usize]
    }

    pub fn entities(&self) -> &[Entity] {
        &self.entity_of_row
    }

    pub fn row(&self, entity: Entity) -> Option<u32> {
        self.row_of_entity.get(&entity).copied()
    }

    /// The instance a row belongs to.
    pub fn instance(&self, row: u32) -> Option<Entity> {
        self.instance_of_row[row as usize]
    }

    pub fn instances_of_rows(&self) -> &[Option<Entity>] {
        &self.instance_of_row
    }

    /// The rows of an instance, in no particular order.
    pub fn rows_of(&self, instance: Entity) -> &[u32] {
        self.rows_of_instance.get(&instance).map_or(&[], Vec::as_slice)
    }

    /// Every instance with rows, and its rows.
    pub fn instances(&self) -> impl Iterator<Item = (Entity, &[u32])> {
        self.rows_of_instance.iter().map(|(e, rows)| (*e, rows.as_slice()))
    }

    pub fn gaussian(&self, row: u32) -> GaussianRow {
        let r = row as usize;
        let p = &self.params;
        GaussianRow {
            mean: p.means[r],
            log_scale: p.log_scales[r],
            rotation: p.rotations[r],
            sh0: p.sh0[r],
            opacity_logit: p.opacity_logits[r],
        }
    }

    fn stamp(&mut self, row: usize) {
        self.generation += 1;
        self.changed_at[row] = self.generation;
    }

    /// Starts the optimizer afresh: every row's Adam moments and step count back to zero, as at a new
    /// optimizer's first step. Every row is stamped, so a backend that holds a copy of the moments replaces it.
    pub fn reset_optimizer(&mut self) {
        self.moments = GaussianMoments::new(self.len());
        self.mark_changed(0..self.len() as u32);
    }

    /// Stamps rows an optimizer changed in place.
    pub fn mark_changed(&mut self, rows: impl IntoIterator<Item = u32>) {
        for row in rows {
            self.stamp(row as usize);
        }
    }

    /// Adds the Gaussian of `entity`, or updates its row. Returns whether the row changed (an update to the
    /// values it already has, such as an optimizer's write-back seen again, changes nothing).
    pub fn upsert(&mut self, entity: Entity, gaussian: GaussianRow, instance: Option<Entity>) -> bool {
        let Some(row) = self.row(entity) else {
            let row = self.len();
            let p = &mut self.params;
            p.means.push(gaussian.mean);
            p.log_scales.push(gaussian.log_scale);
            p.rotations.push(gaussian.rotation);
            p.sh0.push(gaussian.sh0);
            p.opacity_logits.push(gaussian.opacity_logit);
            self.moments.append_zeroed(1);
            self.entity_of_row.push(entity);
            self.row_of_entity.insert(entity, row as u32);
            self.instance_of_row.push(None);
            self.slot_in_instance.push(0);
            self.changed_at.push(0);
            self.join_instance(row, instance);
            self.stamp(row);
            return true;
        };
        let changed_values = self.gaussian(row) != gaussian;
        if changed_values {
            let (r, p) = (row as usize, &mut self.params);
            p.means[r] = gaussian.mean;
            p.log_scales[r] = gaussian.log_scale;
            p.rotations[r] = gaussian.rotation;
            p.sh0[r] = gaussian.sh0;
            p.opacity_logits[r] = gaussian.opacity_logit;
            self.stamp(r);
        }
        self.set_instance(entity, instance) || changed_values
    }

    /// Moves the Gaussian of `entity` to another instance (or none). Returns whether it moved.
    pub fn set_instance(&mut self, entity: Entity, instance: Option<Entity>) -> bool {
        let Some(row) = self.row(entity) else { return false };
        let row = row as usize;
        if self.instance_of_row[row] == instance {
            return false;
        }
        self.leave_instance(row);
        self.join_instance(row, instance);
        self.stamp(row);
        true
    }

    /// Removes the Gaussian of `entity`: the last row takes its place. Returns whether it was there.
    pub fn remove(&mut self, entity: Entity) -> bool {
        let Some(row) = self.row_of_entity.remove(&entity) else { return false };
        let (row, last) = (row as usize, self.len() - 1);
        self.leave_instance(row);
        if row != last {
            // The last row moves into `row`: its instance list entry follows it.
            if let Some(instance) = self.instance_of_row[last] {
                let slot = self.slot_in_instance[last];
                if let Some(list) = self.rows_of_instance.get_mut(&instance) {
                    list[slot as usize] = row as u32;
                }
            }
            self.row_of_entity.insert(self.entity_of_row[last], row as u32);
        }
        self.params.swap_remove(row);
        self.moments.swap_remove(row);
        self.entity_of_row.swap_remove(row);
        self.instance_of_row.swap_remove(row);
        self.slot_in_instance.swap_remove(row);
        self.changed_at.swap_remove(row);
        if row != last {
            self.stamp(row);
        } else {
            self.generation += 1;
        }
        true
    }

    fn join_instance(&mut self, row: usize, instance: Option<Entity>) {
        self.instance_of_row[row] = instance;
        if let Some(instance) = instance {
            let list = self.rows_of_instance.entry(instance).or_default();
            self.slot_in_instance[row] = list.len() as u32;
            list.push(row as u32);
        }
    }

    fn leave_instance(&mut self, row: usize) {
        let Some(instance) = self.instance_of_row[row].take() else { return };
        let slot = self.slot_in_instance[row] as usize;
        let Some(list) = self.rows_of_instance.get_mut(&instance) else { return };
        list.swap_remove(slot);
        if let Some(&moved) = list.get(slot) {
            self.slot_in_instance[moved as usize] = slot as u32;
        }
        if list.is_empty() {
            self.rows_of_instance.remove(&instance);
            self.emptied.push(instance);
        }
    }

    /// The instances that lost their last Gaussian since the last call, for the stage that removes them.
    /// One may have gained rows again since; check [`Self::rows_of`].
    pub fn take_emptied(&mut self) -> Vec<Entity> {
        std::mem::take(&mut self.emptied)
    }

    /// Checks every index of the mirror against the others (tests; O(n)).
    pub fn check_consistency(&self) -> Result<(), String> {
        let n = self.len();
        if !self.params.consistent() || self.params.len() != n || self.moments.len() != n {
            return Err("arrays differ in length".into());
        }
        for (row, &entity) in self.entity_of_row.iter().enumerate() {
            if entity != Entity::PLACEHOLDER && self.row(entity) != Some(row as u32) {
                return Err(format!("row {row}: its entity maps to {:?}", self.row(entity)));
            }
            if let Some(instance) = self.instance_of_row[row] {
                let slot = self.slot_in_instance[row] as usize;
                if self.rows_of(instance).get(slot) != Some(&(row as u32)) {
                    return Err(format!("row {row}: not at its slot {slot} in its instance's list"));
                }
            }
        }
        let listed: usize = self.rows_of_instance.values().map(Vec::len).sum();
        let labelled = self.instance_of_row.iter().filter(|i| i.is_some()).count();
        if listed != labelled {
            return Err(format!("{listed} rows listed under instances, {labelled} labelled"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gaussian(x: f32) -> GaussianRow {
        GaussianRow {
            mean: [x, 0.0, 1.0],
            log_scale: [-3.0; 3],
            rotation: [1.0, 0.0, 0.0, 0.0],
            sh0: [0.0; 3],
            opacity_logit: 0.0,
        }
    }

    #[test]
    fn rows_follow_entities_through_swap_removes() {
        let mut world = bevy_ecs::world::World::new();
        let entities: Vec<Entity> = (0..5).map(|_| world.spawn_empty().id()).collect();
        let (a, b) = (world.spawn_empty().id(), world.spawn_empty().id());
        let mut scene = SplatScene::default();
        for (i, &e) in entities.iter().enumerate() {
            assert!(scene.upsert(e, gaussian(i as f32), Some(if i % 2 == 0 { a } else { b })));
        }
        scene.check_consistency().unwrap();
        assert_eq!(scene.rows_of(a).len(), 3);
        let before = scene.generation();
        // The same values again change nothing.
        assert!(!scene.upsert(entities[1], gaussian(1.0), Some(b)));
        assert_eq!(scene.generation(), before);
        assert!(scene.remove(entities[0]));
        scene.check_consistency().unwrap();
        assert_eq!(scene.len(), 4);
        let row = scene.row(entities[4]).unwrap();
        assert_eq!(scene.gaussian(row).mean[0], 4.0, "the last row moved into the removed one");
        assert!(scene.rows_changed_since(before).any(|r| r == row), "a moved row is stamped");
        assert!(scene.set_instance(entities[4], Some(b)));
        scene.check_consistency().unwrap();
        assert_eq!(scene.rows_of(a).len(), 1);
        assert_eq!(scene.rows_of(b).len(), 3);
        assert!(scene.set_instance(entities[2], None));
        assert!(scene.rows_of(a).is_empty() && scene.instances().all(|(i, _)| i == b));
        for &e in &entities[1..] {
            assert!(scene.remove(e));
            scene.check_consistency().unwrap();
        }
        assert!(scene.is_empty() && !scene.remove(entities[1]));
    }
}
