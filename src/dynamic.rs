//! `dynamic.*`: how the map followed a revisit's ground-truth changes (the paper's Table IV, with the
//! failure kinds it does not count).
//!
//! Nodes are matched to objects at the end of each session, against that session's labelled cloud
//! ([`crate::metrics::node_objects`]); node ids are instance ids, so a node "survives" when its id is still a
//! node. For the changes of a revisit (relative to the session before it):
//!
//! - a removal is correct when no node that was the object before survives;
//! - an addition is correct when some node now is the object;
//! - a move is correct when some node now is the object (at its new place: the revisit's cloud has it only
//!   there) and no node that was the object before survives as something else (a stale copy at the old
//!   place); its identity is kept when that node was the object before;
//! - an unchanged object's node that did not survive is a false removal; an object now held by more than one
//!   node, or a moved object's stale copy, is a duplicate.
//!
//! A removed or moved object no node matched before the revisit is not counted (`dynamic.unmapped`): nothing
//! of it was in the map to change.

use std::collections::{BTreeSet, HashMap};

use crate::metrics::Metrics;
use crate::sequence::{GtRole, SceneChange, SceneGroundTruth};

/// The node → object match at the end of one session.
#[derive(Clone, Debug, Default)]
pub struct SessionMatch {
    pub session: String,
    /// Node (instance) id → ground-truth object id.
    pub object_of: HashMap<u32, u32>,
    /// Every node id at the end of the session.
    pub nodes: BTreeSet<u32>,
}

impl SessionMatch {
    fn nodes_of(&self, object: u32) -> Vec<u32> {
        let mut v: Vec<u32> = self.object_of.iter().filter(|&(_, &o)| o == object).map(|(&n, _)| n).collect();
        v.sort_unstable();
        v
    }
}

/// The scores of one revisit.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DynamicScores {
    pub removed: usize,
    pub removed_gt: usize,
    pub added: usize,
    pub added_gt: usize,
    pub moved: usize,
    pub moved_gt: usize,
    pub identity_kept: usize,
    pub false_removals: usize,
    pub duplicates: usize,
    pub unmapped: usize,
}

impl DynamicScores {
    pub fn add(&mut self, o: &DynamicScores) {
        self.removed += o.removed;
        self.removed_gt += o.removed_gt;
        self.added += o.added;
        self.added_gt += o.added_gt;
        self.moved += o.moved;
        self.moved_gt += o.moved_gt;
        self.identity_kept += o.identity_kept;
        self.false_removals += o.false_removals;
        self.duplicates += o.duplicates;
        self.unmapped += o.unmapped;
    }

    pub fn correct(&self) -> usize {
        self.removed + self.added + self.moved
    }

    pub fn total(&self) -> usize {
        self.removed_gt + self.added_gt + self.moved_gt
    }

    /// Writes `prefix.removed`, `prefix.removed_gt`, …, `prefix.success`.
    pub fn write(&self, m: &mut Metrics, prefix: &str) {
        for (key, v) in [
            ("removed", self.removed),
            ("removed_gt", self.removed_gt),
            ("added", self.added),
            ("added_gt", self.added_gt),
            ("moved", self.moved),
            ("moved_gt", self.moved_gt),
            ("identity_kept", self.identity_kept),
            ("false_removals", self.false_removals),
            ("duplicates", self.duplicates),
            ("unmapped", self.unmapped),
        ] {
            m.set(&format!("{prefix}.{key}"), v);
        }
        if self.total() > 0 {
            m.set(&format!("{prefix}.success"), self.correct() as f64 / self.total() as f64);
        }
        if self.moved_gt > 0 {
            m.set(&format!("{prefix}.identity_kept_share"), self.identity_kept as f64 / self.moved_gt as f64);
        }
    }
}

/// Scores the revisit that ended with `now`, against the session before it (`before`) and the revisit's
/// ground-truth `changes`.
pub fn score_revisit(
    scene: &SceneGroundTruth,
    before: &SessionMatch,
    now: &SessionMatch,
    changes: &[SceneChange],
) -> DynamicScores {
    let mut s = DynamicScores::default();
    let survives = |node: &u32| now.nodes.contains(node);
    let mut changed: BTreeSet<u32> = BTreeSet::new();
    for change in changes {
        match *change {
            SceneChange::Remove { object } => {
                changed.insert(object);
                let was = before.nodes_of(object);
                if was.is_empty() {
                    s.unmapped += 1;
                    continue;
                }
                s.removed_gt += 1;
                if !was.iter().any(survives) {
                    s.removed += 1;
                } else {
                    tracing::debug!("dynamic: removed object {object} is still nodes {was:?}");
                }
            }
            SceneChange::Add { object } => {
                changed.insert(object);
                s.added_gt += 1;
                if !now.nodes_of(object).is_empty() {
                    s.added += 1;
                } else {
                    tracing::debug!("dynamic: addition of object {object} has no node");
                }
            }
            SceneChange::Move { object, .. } => {
                changed.insert(object);
                let was = before.nodes_of(object);
                if was.is_empty() {
                    s.unmapped += 1;
                    continue;
                }
                s.moved_gt += 1;
                let holders = now.nodes_of(object);
                // A node that was the object and survives as something else (or nothing): left at the old place.
                let stale = was.iter().filter(|n| survives(n) && now.object_of.get(n) != Some(&object)).count();
                s.duplicates += stale;
                if stale > 0 || holders.is_empty() {
                    tracing::debug!("dynamic: move of object {object}: was {was:?}, now held by {holders:?}");
                }
                if !holders.is_empty() && stale == 0 {
                    s.moved += 1;
                    if holders.iter().any(|h| was.contains(h)) {
                        s.identity_kept += 1;
                    }
                }
            }
        }
    }
    for object in scene.objects.iter().filter(|o| o.role != GtRole::Structure) {
        let holders = now.nodes_of(object.id).len();
        if holders > 1 {
            tracing::debug!("dynamic: {} ({}) is held by nodes {:?}", object.name, object.id, now.nodes_of(object.id));
        }
        s.duplicates += holders.saturating_sub(1);
        if changed.contains(&object.id) {
            continue;
        }
        let was = before.nodes_of(object.id);
        if !was.is_empty() && !was.iter().any(survives) && holders == 0 {
            tracing::debug!("dynamic: {} ({}) was removed but did not change (nodes {was:?})", object.name, object.id);
            s.false_removals += 1;
        }
    }
    s
}

/// The node → object match of the world's graph against `session`'s labelled cloud.
pub fn session_match(
    world: &mut bevy_ecs::world::World,
    cloud: &crate::metrics::GroundTruthCloud,
    session: &str,
) -> SessionMatch {
    let (doc, object_of) = crate::metrics::node_objects(world, cloud);
    SessionMatch { session: session.to_string(), object_of, nodes: doc.nodes.iter().map(|n| n.id).collect() }
}

/// The ground-truth changes of a native sequence's session (empty for other layouts).
pub fn session_changes(source: &std::path::Path, session: &str) -> Vec<SceneChange> {
    crate::sources::native::read_manifest(source)
        .ok()
        .and_then(|m| m.sessions.into_iter().find(|s| s.name == session))
        .map(|s| s.changes)
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matched(pairs: &[(u32, u32)], extra_nodes: &[u32]) -> SessionMatch {
        SessionMatch {
            session: String::new(),
            object_of: pairs.iter().copied().collect(),
            nodes: pairs.iter().map(|p| p.0).chain(extra_nodes.iter().copied()).collect(),
        }
    }

    fn scene(ids: &[u32]) -> SceneGroundTruth {
        let objects = ids
            .iter()
            .map(|&id| {
                serde_json::from_value(serde_json::json!({
                    "id": id, "name": format!("o{id}"), "category": "thing", "role": "Ordinary",
                    "aabb_min": [0.0, 0.0, 0.0], "aabb_max": [1.0, 1.0, 1.0], "sessions": ["a", "b"]
                }))
                .unwrap()
            })
            .collect();
        SceneGroundTruth { room_min: [0.0; 3], room_max: [1.0; 3], objects, sessions: vec![] }
    }

    #[test]
    fn each_change_kind_and_failure_is_counted() {
        // Objects 1 (removed), 2 (moved), 3 (added), 4 and 5 unchanged.
        let scene = scene(&[1, 2, 3, 4, 5]);
        let changes = [
            SceneChange::Remove { object: 1 },
            SceneChange::Move { object: 2, from: [0.0; 3], to: [1.0; 3] },
            SceneChange::Add { object: 3 },
        ];
        let before = matched(&[(10, 1), (20, 2), (40, 4), (50, 5)], &[]);
        // All right: 10 gone, 20 now on the moved object, 30 the new one, 40 and 50 kept.
        let good = matched(&[(20, 2), (30, 3), (40, 4), (50, 5)], &[]);
        let s = score_revisit(&scene, &before, &good, &changes);
        assert_eq!((s.removed, s.moved, s.added, s.identity_kept), (1, 1, 1, 1));
        assert_eq!((s.false_removals, s.duplicates, s.correct(), s.total()), (0, 0, 3, 3));
        // All wrong: 10 kept, 20 left at the old place (matching nothing) beside a new 21, 30 missing,
        // 40 removed, 50 held twice.
        let bad = matched(&[(10, 1), (21, 2), (50, 5), (51, 5)], &[20]);
        let s = score_revisit(&scene, &before, &bad, &changes);
        assert_eq!((s.removed, s.moved, s.added, s.identity_kept), (0, 0, 0, 0));
        assert_eq!((s.false_removals, s.duplicates), (1, 2));
    }
}
