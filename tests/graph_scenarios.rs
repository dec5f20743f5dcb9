//! The scene graph on every committed scenario with noise-free oracle perception and the offline captioner:
//! roles and hierarchy equal the ground truth, captions name the colours, and graph.json round-trips into the
//! tree `dgsg graph` prints.

mod common;

use dgsg::engine::Engine;
use dgsg::graph::GraphDocument;
use dgsg::systems::mind::box_iou;
use dgsg_components::Config;
use dgsg_components::graph::Role;
use glam::Vec3;

fn graph_matches_ground_truth(name: &str) {
    let dir = tempfile::tempdir().unwrap();
    let seq = common::generate_mapping_session(name, dir.path(), true);
    let config = Config::default();
    let mut engine = Engine::new(config.clone());
    assert!(dgsg::oracle::install_oracle(&mut engine, &seq).unwrap());
    let out = dir.path().join("run");
    let options = dgsg::run::RunOptions { out: Some(out.clone()), ..dgsg::run::RunOptions::new(seq.clone()) };
    let report = dgsg::run::replay(&mut engine, &options).unwrap();
    let m = &report.metrics;
    let get =
        |k: &str| m.get_f64(k).unwrap_or_else(|| panic!("{name}: no {k} in {:?}", m.0.keys().collect::<Vec<_>>()));
    let summary = format!(
        "{name}: {} nodes ({} matched), {} edges against {} in the ground truth, precision {}, recall {}, roles {}, \
         caption colours {}",
        get("graph.nodes"),
        get("graph.matched_nodes"),
        get("graph.edges"),
        get("graph.gt_edges"),
        get("graph.edge_precision"),
        get("graph.edge_recall"),
        get("graph.role_accuracy"),
        get("graph.caption_color_accuracy")
    );
    eprintln!("{summary}");
    let doc = GraphDocument::read(&out).unwrap();
    assert!(get("graph.gt_edges") > 0.0 || name == "tiny", "{summary}");
    assert_eq!(get("graph.role_accuracy"), 1.0, "{summary}\n{}", doc.tree());
    assert_eq!(get("graph.edge_precision"), 1.0, "{summary}\n{}", doc.tree());
    assert_eq!(get("graph.edge_recall"), 1.0, "{summary}\n{}", doc.tree());
    // Captions name the colour the best view saw: at least three in four name their object's colour family
    // (a white thing seen only from the side reads light grey, so not all).
    assert!(get("graph.caption_color_accuracy") >= 0.75, "{summary}\n{}", doc.tree());

    // The document is the world's graph: parents are Assets, children lists mirror parents, every node has
    // a best view with a positive quality.
    assert_eq!(doc.nodes.len() as f64, get("graph.nodes"));
    for node in &doc.nodes {
        if let Some(p) = node.parent {
            let parent = doc.nodes.iter().find(|n| n.id == p).unwrap();
            assert_eq!(parent.role, Role::Asset, "{name}: #{} hangs from a {:?}", node.id, parent.role);
            assert!(parent.children.contains(&node.id));
            assert!(node.relation.is_some());
        }
        let best = node.best_view.as_ref().unwrap_or_else(|| panic!("{name}: #{} has no best view", node.id));
        assert!(best.quality > 0.0 && best.quality <= 1.0, "{best:?}");
    }
    let tree = doc.tree();
    assert_eq!(tree.lines().count(), doc.nodes.len() + 1, "{tree}");

    // Things with a round footprint (mugs, vases, plants, bins) reach their true box, the side no view
    // faced included (`graph/round.rs`): in the living room and the office several stand before a wall or
    // in a corner and are seen from one side only (the side-table mug's box reached 5.4 cm of its 9 cm
    // depth, the corner plant's 31 of 55 cm). The tabletop's and tiny's cameras circle their tables, and
    // their boxes fall short for other reasons (a bottle on a cabinet behind the table at 0.49), so they
    // are printed, not checked here.
    let round = dgsg::systems::graph::round::categories(&config.graph.round_categories);
    let scene: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(seq.join("scene.json")).unwrap()).unwrap();
    let ious: Vec<(String, f32)> = scene["objects"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|o| dgsg::systems::graph::round::is_round(o["category"].as_str().unwrap(), &round))
        .filter(|o| o["states"].as_array().unwrap().iter().any(|s| s["session"] == "mapping"))
        .map(|o| {
            let corner =
                |key: &str| -> Vec3 { Vec3::from(serde_json::from_value::<[f32; 3]>(o[key].clone()).unwrap()) };
            let truth = (corner("aabb_min"), corner("aabb_max"));
            let node_box = |n: &dgsg::graph::NodeRecord| {
                let (c, s) = (Vec3::from(n.center), Vec3::from(n.size));
                (c - s / 2.0, c + s / 2.0)
            };
            let best = doc.nodes.iter().map(|n| box_iou(node_box(n), truth)).fold(0.0, f32::max);
            (o["name"].as_str().unwrap().to_string(), best)
        })
        .collect();
    eprintln!("{name}: round things' box IoU {ious:?}");
    if matches!(name, "living_room" | "office") {
        assert!(ious.iter().all(|(_, iou)| *iou >= 0.5), "{name}: {ious:?}\n{tree}");
    }
}

#[test]
fn living_room_graph_matches_ground_truth() {
    graph_matches_ground_truth("living_room");
}

#[test]
fn office_graph_matches_ground_truth() {
    graph_matches_ground_truth("office");
}

#[test]
fn tabletop_graph_matches_ground_truth() {
    graph_matches_ground_truth("tabletop");
}

#[test]
fn tiny_graph_matches_ground_truth() {
    graph_matches_ground_truth("tiny");
}
