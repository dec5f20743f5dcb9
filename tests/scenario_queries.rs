//! Referring expressions of the committed scenarios: every kind is present, and every expression resolves
//! under the ground truth to exactly its target (by an independent parse of its text).

use dgsg::scenario::{self, queries, write};
use std::collections::BTreeSet;
use std::path::Path;

#[test]
fn every_generated_query_resolves_to_exactly_its_target() {
    for name in ["tiny", "living_room", "office", "tabletop"] {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios").join(format!("{name}.toml"));
        let s = scenario::load(&path).unwrap();
        let scene = write::scene_ground_truth(&s);
        let set = write::query_set(&s, &scene);
        let mut kinds = BTreeSet::new();
        let mut difficulties = BTreeSet::new();
        for q in &set.queries {
            let objects = queries::session_objects(&scene, &q.session);
            let resolved = queries::resolve(&q.text, &objects).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(resolved, vec![q.target], "{name}: `{}` ({})", q.text, q.kind);
            let target = scene.object(q.target).unwrap();
            assert!(
                target.state_in(&q.session).is_some(),
                "{name}: `{}` targets an object absent from {}",
                q.text,
                q.session
            );
            for anchor in &q.anchors {
                assert!(scene.object(*anchor).unwrap().state_in(&q.session).is_some());
                assert_ne!(*anchor, q.target);
            }
            kinds.insert(q.kind.clone());
            difficulties.insert(q.difficulty.clone());
        }
        if name != "tiny" {
            for kind in ["category", "relation", "superlative", "between", "near"] {
                assert!(kinds.contains(kind), "{name}: no {kind} query among {kinds:?}");
            }
            assert!(difficulties.contains("unique") && difficulties.contains("multiple"), "{name}");
            assert!(set.queries.len() >= 40, "{name}: {} queries", set.queries.len());
            // Revisits have their own expressions about the changed scene.
            assert!(set.queries.iter().any(|q| q.session != s.sessions[0].name), "{name}");
        }
    }
}

#[test]
fn resolving_detects_ambiguity_and_changes() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/living_room.toml");
    let s = scenario::load(&path).unwrap();
    let scene = write::scene_ground_truth(&s);
    let mapping = queries::session_objects(&scene, "mapping");
    let evening = queries::session_objects(&scene, "evening");
    let id = |name: &str| scene.objects.iter().find(|o| o.name == name).unwrap().id;
    // Three mugs: the category alone is ambiguous, a relation is not.
    assert_eq!(queries::resolve("the mug", &mapping).unwrap().len(), 3);
    assert_eq!(queries::resolve("the mug on the coffee table", &mapping).unwrap(), vec![id("mug_1")]);
    // mug_1 was removed before the evening.
    assert_eq!(queries::resolve("the mug on the coffee table", &evening).unwrap(), Vec::<u32>::new());
    assert_eq!(queries::resolve("the book on the coffee table", &evening).unwrap(), vec![id("book_2")]);
    assert_eq!(queries::resolve("the largest book in the bookshelf", &mapping).unwrap(), vec![id("book_2")]);
    assert_eq!(queries::resolve("the largest book in the bookshelf", &evening).unwrap(), vec![id("book_1")]);
    // An anchor must be unique.
    assert!(queries::resolve("the mug near the chair", &mapping).is_err());
    assert_eq!(queries::resolve("the plant", &evening).unwrap().len(), 2);
}
