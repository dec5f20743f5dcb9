//! Change detection on revisits of the tiny room, each change kind alone, measured against the generator's
//! ground truth: a removal, a move (which keeps the object's id), an addition, a revisit with no change
//! (nothing removed or added, the graph's nodes as they were), an object hidden behind a new one (kept),
//! and the localized refinement (every Gaussian outside the update region bit-identical).
//!
//! The revisits orbit the room in 16 frames (the committed tiny revisit has 6, too few views of each object
//! for the k-of-n evidence).

mod common;

use std::path::{Path, PathBuf};

use dgsg::engine::Engine;
use dgsg_components::Config;
use dgsg_components::change::{ChangeKind, ChangeLog};

const REVISIT: &str = r#"
[[revisit]]
name = "revisit"

[revisit.trajectory]
kind = "orbit"
frames = 16
center = [1.5, 1.5]
radius = 0.9
height = 1.3
start_deg = 60
look_at = [1.5, 1.5, 0.6]

[revisit.odometry]
offset = [0.2, -0.1, 0.0]
yaw_deg = 5.0
"#;

/// The tiny room with a 16-frame revisit and `changes` (TOML `[[revisit.change]]` tables), generated into
/// `dir`.
fn tiny_with(dir: &Path, name: &str, changes: &str) -> PathBuf {
    tiny_perceived(dir, name, changes, |perception| perception.to_string())
}

/// The same, with the tiny room's `[perception]` table as `perceive` rewrites it.
fn tiny_perceived(dir: &Path, name: &str, changes: &str, perceive: impl Fn(&str) -> String) -> PathBuf {
    let tiny = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/tiny.toml")).unwrap();
    let head = &tiny[..tiny.find("[[revisit]]").unwrap()];
    let perception = perceive(&tiny[tiny.find("[perception]").unwrap()..]);
    let text =
        format!("{}{REVISIT}\n{changes}\n{perception}", head.replace("name = \"tiny\"", &format!("name = \"{name}\"")));
    let toml = dir.join(format!("{name}.toml"));
    std::fs::write(&toml, text).unwrap();
    let out = dir.join(name);
    dgsg::scenario::write::generate_file(&toml, &out, false).unwrap();
    out
}

/// Replays the sessions of `seq` that `config` selects.
fn replay(seq: &Path, config: Config) -> (Engine, dgsg::metrics::Metrics) {
    replay_logged(seq, config, None)
}

/// The same, saving a Rerun recording to `rrd` when given.
fn replay_logged(seq: &Path, config: Config, rrd: Option<&Path>) -> (Engine, dgsg::metrics::Metrics) {
    let mut engine = Engine::new(config);
    assert!(dgsg::oracle::install_oracle(&mut engine, seq).unwrap());
    let options = dgsg::run::RunOptions {
        rerun: rrd.map(|p| dgsg::run::RerunSink::Save(p.to_path_buf())),
        ..dgsg::run::RunOptions::new(seq)
    };
    let report = dgsg::run::replay(&mut engine, &options).unwrap();
    (engine, report.metrics)
}

fn metric(m: &dgsg::metrics::Metrics, key: &str) -> f64 {
    m.get_f64(key).unwrap_or_else(|| panic!("metrics.json has no {key}: {}", m.table()))
}

fn kinds(engine: &Engine) -> Vec<(ChangeKind, u32)> {
    engine.world.resource::<ChangeLog>().records.iter().map(|r| (r.kind, r.instance)).collect()
}

#[test]
fn a_removed_mug_is_removed_and_nothing_else() {
    let dir = tempfile::tempdir().unwrap();
    let seq = tiny_with(dir.path(), "tiny_remove", "[[revisit.change]]\nremove = \"mug_2\"\n");
    let (engine, m) = replay(&seq, Config::default());
    assert_eq!(metric(&m, "dynamic.removed"), 1.0, "{}", m.table());
    assert_eq!(metric(&m, "dynamic.false_removals"), 0.0);
    assert_eq!(metric(&m, "dynamic.duplicates"), 0.0);
    let log = engine.world.resource::<ChangeLog>();
    let removed: Vec<_> = log.records.iter().filter(|r| r.kind == ChangeKind::Removed).collect();
    assert_eq!(removed.len(), 1, "{:?}", kinds(&engine));
    // The evidence that decided it: at least k inconsistent checks among the last n, each below δ.
    let c = &Config::default().change;
    let inconsistent: Vec<_> = removed[0].checks.iter().filter(|k| k.inconsistent).collect();
    assert!(inconsistent.len() >= c.remove_after as usize);
    assert!(inconsistent.iter().all(|k| k.scores.total < c.delta));
    assert_eq!(removed[0].category.as_deref(), Some("mug"));
    // The revisit's own metrics, against its ground truth: one object fewer, and its node gone.
    assert_eq!(metric(&m, "revisit.revisit.instances.gt_count"), metric(&m, "instances.gt_count") - 1.0);
    assert_eq!(metric(&m, "revisit.revisit.graph.nodes"), metric(&m, "graph.nodes") - 1.0, "{}", m.table());
    assert!(metric(&m, "revisit.revisit.semseg.miou") > 0.9 * metric(&m, "semseg.miou"), "{}", m.table());
    // Refine ran over what the removal uncovered, and says so.
    assert_eq!(metric(&m, "revisit.revisit.refine.iterations"), c.refine_iterations as f64);
    assert!(metric(&m, "revisit.revisit.refine.keyframes") >= 1.0, "{}", m.table());
    assert!(metric(&m, "revisit.revisit.refine.free_gaussians") >= 1.0, "{}", m.table());
}

#[test]
fn a_moved_box_keeps_its_id_and_leaves_no_copy() {
    let dir = tempfile::tempdir().unwrap();
    let seq = tiny_with(dir.path(), "tiny_move", "[[revisit.change]]\nmove = \"box\"\nposition = [2.4, 0.6]\n");
    let rrd = dir.path().join("move.rrd");
    let (mut engine, m) = replay_logged(&seq, Config::default(), Some(&rrd));
    assert_eq!(metric(&m, "dynamic.moved"), 1.0, "{}", m.table());
    assert_eq!(metric(&m, "dynamic.identity_kept"), 1.0);
    assert_eq!(metric(&m, "dynamic.duplicates"), 0.0);
    assert_eq!(metric(&m, "dynamic.false_removals"), 0.0);
    let log = engine.world.resource::<ChangeLog>();
    let moved: Vec<_> = log.records.iter().filter(|r| r.kind == ChangeKind::Moved).cloned().collect();
    assert_eq!(moved.len(), 1, "{:?}", kinds(&engine));
    // From the box's place by the wall to its new one by the chair: about 1.8 m.
    let (from, to) = (glam::Vec3::from(moved[0].from.unwrap()), glam::Vec3::from(moved[0].to.unwrap()));
    assert!((from.truncate() - glam::Vec2::new(2.5, 2.4)).length() < 0.3, "from {from}");
    assert!((to.truncate() - glam::Vec2::new(2.4, 0.6)).length() < 0.3, "to {to}");
    let graph = dgsg::graph::GraphDocument::from_world(&mut engine.world);
    let node = graph.nodes.iter().find(|n| n.id == moved[0].instance).expect("the moved box's node, under its old id");
    assert!((glam::Vec2::new(node.center[0], node.center[1]) - glam::Vec2::new(2.4, 0.6)).length() < 0.3);
    // The viewer shows the move as an arrow and the change log as text (the recording is complete once the
    // engine, which holds the stream, is gone).
    drop(engine);
    let text = common::rrd_print(&rrd);
    let arrow = format!("/world/changes/moved/{}", moved[0].instance);
    assert!(text.lines().any(|l| l.contains(&arrow)), "no {arrow} in the recording");
    assert!(text.contains("Arrows3D") && text.contains("TextLog"), "no arrow or change log in the recording");
}

#[test]
fn a_new_ball_is_added() {
    let dir = tempfile::tempdir().unwrap();
    let ball = r#"
[[revisit.change]]
[revisit.change.add]
name = "ball"
category = "ball"
role = "ordinary"
shape = "sphere"
size = [0.2, 0.2, 0.2]
on = "table"
offset = [0.2, 0.1]
material = { texture = "checker", color = [0.95, 0.8, 0.1], color2 = [0.1, 0.1, 0.1], scale = 0.05 }
"#;
    let seq = tiny_with(dir.path(), "tiny_add", ball);
    let (engine, m) = replay(&seq, Config::default());
    assert_eq!(metric(&m, "dynamic.added"), 1.0, "{}", m.table());
    assert_eq!(metric(&m, "dynamic.false_removals"), 0.0);
    assert_eq!(metric(&m, "dynamic.duplicates"), 0.0);
    let added: Vec<_> =
        engine.world.resource::<ChangeLog>().records.iter().filter(|r| r.kind == ChangeKind::Added).cloned().collect();
    assert!(added.iter().any(|r| r.category.as_deref() == Some("ball")), "{added:?}");
}

#[test]
fn a_revisit_without_changes_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let seq = tiny_with(dir.path(), "tiny_same", "");
    // The graph after the mapping session alone, then after mapping and the revisit.
    let mut mapping_only = Config::default();
    mapping_only.source.sessions = vec!["mapping".into()];
    let (mut engine, _) = replay(&seq, mapping_only);
    let before = dgsg::graph::GraphDocument::from_world(&mut engine.world);
    let (mut engine, m) = replay(&seq, Config::default());
    let log = engine.world.resource::<ChangeLog>();
    let removals = log.records.iter().filter(|r| r.kind != ChangeKind::Added).count();
    let additions: Vec<_> = log.records.iter().filter(|r| r.kind == ChangeKind::Added).collect();
    assert_eq!(removals, 0, "{:?}", log.records);
    assert!(additions.is_empty(), "{additions:?}");
    assert!(!log.checks.is_empty(), "the revisit checked instances");
    assert_eq!(m.get_f64("dynamic.false_removals").unwrap_or(0.0), 0.0);
    drop(additions);
    let after = dgsg::graph::GraphDocument::from_world(&mut engine.world);
    let shape = |g: &dgsg::graph::GraphDocument| -> Vec<(u32, String, Option<u32>)> {
        g.nodes.iter().map(|n| (n.id, n.category.clone(), n.parent)).collect()
    };
    assert_eq!(shape(&before), shape(&after));
}

#[test]
fn a_mug_hidden_behind_a_new_panel_is_kept() {
    let dir = tempfile::tempdir().unwrap();
    // A tall panel on the table right beside mug_1, between it and half of the orbit.
    let panel = r#"
[[revisit.change]]
[revisit.change.add]
name = "panel"
category = "panel"
role = "ordinary"
shape = "box"
size = [0.04, 0.5, 0.4]
on = "table"
offset = [-0.33, 0.05]
material = { color = [0.2, 0.6, 0.9] }
"#;
    let seq = tiny_with(dir.path(), "tiny_hidden", panel);
    let (mut engine, m) = replay(&seq, Config::default());
    assert_eq!(metric(&m, "dynamic.false_removals"), 0.0, "{}", m.table());
    let log = engine.world.resource::<ChangeLog>();
    assert!(!log.records.iter().any(|r| r.kind == ChangeKind::Removed), "{:?}", log.records);
    let hidden_frames = log.occluded.len();
    // The mug stays a node, and some frames saw it hidden (no verdict there).
    let graph = dgsg::graph::GraphDocument::from_world(&mut engine.world);
    let mug = graph
        .nodes
        .iter()
        .find(|n| n.category == "mug" && (n.center[0] - 1.25).abs() < 0.15)
        .unwrap_or_else(|| panic!("{:?}", graph.nodes.iter().map(|n| (&n.category, n.center)).collect::<Vec<_>>()));
    let log = engine.world.resource::<ChangeLog>();
    let mug_hidden = log.occluded.iter().filter(|(_, _, id)| *id == mug.id).count();
    assert!(mug_hidden > 0, "the panel never hid the mug ({hidden_frames} occluded checks in all)");
}

#[test]
fn localized_refinement_leaves_every_gaussian_outside_the_update_region_bit_identical() {
    // The paper's Refine: no splits.
    let mut config = Config::default();
    config.change.refine_split_rounds = 0;
    let refined = refine_tiny_removal(config);
    assert_eq!(refined.split_children, 0, "{refined:?}");
}

#[test]
fn refinement_with_splits_fits_the_children_and_still_leaves_the_rest_bit_identical() {
    let mut config = Config::default();
    config.change.refine_split_rounds = 2;
    // Every free Gaussian wide enough splits in each round.
    config.optim.split_gradient = 0.0;
    let refined = refine_tiny_removal(config);
    assert!(refined.split_children > 0, "{refined:?}");
}

/// The tiny room's mapping session, then a revisit that removes a mug: checks that the refinement at the
/// revisit's end moved only the update region (the revisit's own Gaussians, the splits' children, and the
/// map's Gaussians inside what the removal uncovered), every other Gaussian bit-identical, and that each
/// split's children are Gaussians of their parent's instance. Returns the refinement's report.
fn refine_tiny_removal(base: Config) -> dgsg_systems::change::local_refine::RefineReport {
    use dgsg_components::scene::SplatScene;
    let dir = tempfile::tempdir().unwrap();
    let seq = tiny_with(dir.path(), "tiny_refine", "[[revisit.change]]\nremove = \"mug_2\"\n");
    // The mapping session, then the revisit frame by frame, so that the scene can be read just before the
    // session's end (the refinement runs when the revisit's feed ends).
    let mut config = base.clone();
    config.source.sessions = vec!["mapping".into()];
    let mut engine = Engine::new(config);
    assert!(dgsg::oracle::install_oracle(&mut engine, &seq).unwrap());
    dgsg::run::replay(&mut engine, &dgsg::run::RunOptions::new(&seq)).unwrap();
    let sessions = dgsg::sources::open(&seq, &base.source).unwrap();
    let revisit = sessions.into_iter().nth(1).unwrap();
    let mut frames = Vec::new();
    let mut source = revisit.source;
    while let Some(item) = source.next_item() {
        if let dgsg::sources::SourceItem::Frame(f) = item.unwrap() {
            frames.push(*f);
        }
    }
    let count = frames.len();
    engine.set_mode(dgsg_components::SessionMode::Revisit);
    engine.attach_frames(frames);
    for _ in 0..count {
        assert!(engine.step().unwrap());
    }
    let snapshot = |engine: &mut Engine| {
        let scene = engine.world.resource::<SplatScene>();
        let entities = scene.entities().to_vec();
        entities.into_iter().enumerate().map(|(row, e)| (e, scene.gaussian(row as u32))).collect::<Vec<_>>()
    };
    let before = snapshot(&mut engine);
    // The feed is empty: this step is the session's end (Refine, then the final graph).
    assert!(!engine.step().unwrap());
    let report = engine.world.resource::<dgsg_systems::change::local_refine::RevisitRefinement>();
    let refined = report.last.clone().expect("the revisit ended with a refinement");
    assert!(refined.free_gaussians > 0 && refined.keyframes > 0, "{refined:?}");
    let session = engine.world.resource::<dgsg_components::frame::FeedStatus>().session();
    let free: std::collections::HashSet<bevy_ecs::entity::Entity> = {
        let mut spawned = engine.world.query::<(bevy_ecs::entity::Entity, &dgsg_components::gaussian::SpawnedIn)>();
        spawned.iter(&engine.world).filter(|(_, s)| s.0 == session).map(|(e, _)| e).collect()
    };
    let uncovered = engine
        .world
        .resource::<dgsg_systems::change::identity::RemovedInstances>()
        .uncovered_boxes(session, engine.world.resource::<Config>().voxel.size);
    assert!(!uncovered.is_empty(), "the mug was removed");
    let after_rows = snapshot(&mut engine);
    // Children of splits: new Gaussians of this session, each of an instance that some parent had.
    let known: std::collections::HashSet<_> = before.iter().map(|(e, _)| *e).collect();
    let children: Vec<_> = after_rows.iter().map(|(e, _)| *e).filter(|e| !known.contains(e)).collect();
    assert_eq!(children.len(), refined.split_children, "every child is in the scene");
    for &child in &children {
        let spawned = engine.world.get::<dgsg_components::gaussian::SpawnedIn>(child).map(|s| s.0);
        assert_eq!(spawned, Some(session), "a child is a Gaussian of the revisit");
        let gaussian = engine.world.get::<dgsg_components::gaussian::Gaussian>(child).expect("a Gaussian entity");
        let scene = engine.world.resource::<SplatScene>();
        let row = scene.row(child).expect("mirrored");
        assert_eq!(gaussian.row(), scene.gaussian(row), "the entity holds the child's fitted values");
    }
    let after: std::collections::HashMap<_, _> = after_rows.into_iter().collect();
    let (mut frozen, mut moved) = (0, 0);
    for (entity, row) in &before {
        let Some(now) = after.get(entity) else { continue };
        let in_uncovered = dgsg_systems::change::identity::inside_any(&uncovered, glam::Vec3::from(row.mean));
        if free.contains(entity) || in_uncovered {
            moved += (now != row) as usize;
            continue;
        }
        // Instances the revisit found may move too; the map the revisit came back to may not.
        frozen += 1;
        let same = now.mean.map(f32::to_bits) == row.mean.map(f32::to_bits)
            && now.log_scale.map(f32::to_bits) == row.log_scale.map(f32::to_bits)
            && now.rotation.map(f32::to_bits) == row.rotation.map(f32::to_bits)
            && now.sh0.map(f32::to_bits) == row.sh0.map(f32::to_bits)
            && now.opacity_logit.to_bits() == row.opacity_logit.to_bits();
        let born_now = {
            let scene = engine.world.resource::<SplatScene>();
            scene.row(*entity).and_then(|r| scene.instance(r)).is_some_and(|i| {
                engine.world.get::<dgsg_components::instance::Born>(i).is_some_and(|b| b.session == session)
            })
        };
        assert!(same || born_now, "a frozen Gaussian moved: {row:?} → {now:?}");
    }
    assert!(frozen > 1000, "{frozen} frozen Gaussians");
    assert!(moved > 0, "the update region moved");
    refined
}

#[test]
fn a_false_detection_in_a_revisit_seeds_nothing_over_the_map() {
    // Many false detections (2 per frame, the oracle's boxes on whatever lies there): each becomes an
    // instance of the revisit that is never confirmed. When the revisit ends, none may have Gaussians left
    // over the mapping session's: its copies of the surfaces go with the evidence it never got.
    let dir = tempfile::tempdir().unwrap();
    let seq = tiny_perceived(dir.path(), "tiny_false", "", |perception| {
        assert!(perception.contains("false_positives_per_frame = 0.2"), "the tiny room's perception changed");
        perception.replace("false_positives_per_frame = 0.2", "false_positives_per_frame = 2.0")
    });
    let config = Config::default();
    let min_detections = config.graph.min_detections;
    let (mut engine, _) = replay(&seq, config);
    let world = &mut engine.world;
    use dgsg_components::gaussian::{OfInstance, SeededBy, SpawnedIn};
    use dgsg_components::instance::{Born, DetectionCount};
    let mut instances = world.query::<(bevy_ecs::entity::Entity, &Born, &DetectionCount)>();
    let unconfirmed: std::collections::HashSet<_> = instances
        .iter(world)
        .filter(|(_, born, detections)| born.session == 1 && detections.0 < min_detections)
        .map(|(e, ..)| e)
        .collect();
    assert!(!unconfirmed.is_empty(), "the revisit's false detections made no instance");
    let mut gaussians = world.query::<(&SeededBy, &SpawnedIn, Option<&OfInstance>)>();
    let mapped: std::collections::HashSet<(bevy_ecs::entity::Entity, u16)> = gaussians
        .iter(world)
        .filter(|(_, spawned, _)| spawned.0 == 0)
        .map(|(seed, ..)| (seed.block, seed.voxel))
        .collect();
    let over_the_map: Vec<_> = gaussians
        .iter(world)
        .filter(|(seed, spawned, label)| {
            spawned.0 == 1
                && mapped.contains(&(seed.block, seed.voxel))
                && label.is_some_and(|l| unconfirmed.contains(&l.0))
        })
        .collect();
    assert!(over_the_map.is_empty(), "{} Gaussians of unconfirmed instances over the map's", over_the_map.len());
}
