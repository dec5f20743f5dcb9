//! End-of-run metrics (`metrics.json`): dotted keys grouped as in the design (`recon.*`, `instances.*`,
//! `map.*`, `runtime.*`, …). A key keeps its name and meaning once it exists.

use anyhow::Context;
use dgsg_components::backend::SplatRenderer;
use dgsg_components::instance::InstanceId;
use dgsg_components::keyframe::{Keyframe, KeyframeImages};
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::SplatCamera;
use dgsg_components::voxel::VoxelBlock;
use dgsg_systems::evaluate::{
    EvalView, HeldOutViews, ViewRender, depth_l1_cm, masked_psnr, render_views, score_renders, view_metrics,
};
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::Path;

use crate::engine::Engine;
use crate::run::RunReport;
use crate::sequence::{GtRole, SceneChange, SceneGroundTruth};

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Metrics(pub BTreeMap<String, Value>);

impl Metrics {
    pub fn set(&mut self, key: &str, value: impl Into<Value>) {
        self.0.insert(key.to_string(), value.into());
    }

    /// Sets `key` when the metric has data; a ratio with nothing to count is left out rather than written
    /// as a perfect or a zero score.
    pub fn set_some(&mut self, key: &str, value: Option<impl Into<Value>>) {
        if let Some(value) = value {
            self.set(key, value);
        }
    }

    pub fn extend(&mut self, other: Metrics) {
        self.0.extend(other.0);
    }

    pub fn get_f64(&self, key: &str) -> Option<f64> {
        self.0.get(key).and_then(Value::as_f64)
    }

    /// Two columns for the terminal.
    pub fn table(&self) -> String {
        let mut out = String::new();
        for (k, v) in &self.0 {
            let shown = match v {
                Value::Number(n) if n.is_f64() => format!("{:.4}", n.as_f64().unwrap_or_default()),
                other => other.to_string(),
            };
            out.push_str(&format!("{k:<28} {shown}\n"));
        }
        out
    }
}

/// The metrics of the map at the end of the mapping session `session`: reconstruction on its held-out
/// frames and keyframes, instance count, and segmentation against its labelled ground-truth cloud (read
/// from `source`). With `renders`, each held-out view is also written there as a PNG.
pub fn collect_mapping(
    engine: &mut Engine,
    session: &str,
    source: &Path,
    scene: Option<&SceneGroundTruth>,
    renders: Option<&Path>,
) -> anyhow::Result<Metrics> {
    let cloud = load_cloud_logged(scene, session, source);
    collect_mapping_with(engine, session, scene, cloud.as_ref(), renders)
}

/// The session's labelled cloud, or `None` (with a warning when reading it failed).
pub fn load_cloud_logged(scene: Option<&SceneGroundTruth>, session: &str, source: &Path) -> Option<GroundTruthCloud> {
    match scene.map(|scene| GroundTruthCloud::load(scene, session, source)) {
        Some(Ok(cloud)) => cloud,
        Some(Err(e)) => {
            tracing::warn!("segmentation, scene-graph and change metrics of session {session} skipped: {e}");
            None
        }
        None => None,
    }
}

/// [`collect_mapping`] with the session's cloud already read.
pub fn collect_mapping_with(
    engine: &mut Engine,
    session: &str,
    scene: Option<&SceneGroundTruth>,
    cloud: Option<&GroundTruthCloud>,
    renders: Option<&Path>,
) -> anyhow::Result<Metrics> {
    let mut m = Metrics::default();
    let world = &mut engine.world;

    // Reconstruction: held-out frames, and the training keyframes.
    let held_out = world.get_resource::<HeldOutViews>().map(|v| v.0.clone()).unwrap_or_default();
    let mut keyframes = world.query::<(&Keyframe, &KeyframeImages)>();
    let training: Vec<EvalView> = keyframes
        .iter(world)
        .map(|(k, images)| EvalView {
            frame_index: k.frame_index,
            camera: SplatCamera { intrinsics: k.intrinsics, world_from_camera: k.world_from_camera },
            color: images.color.clone(),
            // Only the held-out views' depth is scored.
            depth: Vec::new(),
            gt_instances: None,
        })
        .collect();
    let options = world.resource::<dgsg_components::Config>().raster.options();
    let (splats, renderer) = (world.resource::<SplatScene>(), world.resource::<SplatRenderer>().0.as_ref());
    let held_out_renders = render_views(splats, &held_out, renderer, &options);
    if let Some((psnr, ssim)) = score_renders(&held_out_renders, &held_out) {
        m.set("recon.psnr", psnr);
        m.set("recon.ssim", ssim);
    }
    if let Some((l1, covered)) = depth_l1_cm(&held_out_renders, &held_out) {
        m.set("recon.depth_l1_cm", l1);
        m.set("recon.depth_covered", covered);
    }
    m.set("recon.heldout_frames", held_out.len());
    if let Some((psnr, _)) = view_metrics(splats, &training, renderer, &options) {
        m.set("recon.psnr_train", psnr);
    }
    if let Some(dir) = renders {
        write_renders(dir, &held_out_renders, &held_out)?;
    }

    m.extend(scene_metrics(world, session, scene, cloud));
    Ok(m)
}

/// The map's instances, segmentation and scene graph against the ground truth of `session` (its objects and
/// labelled cloud): `instances.*`, `semseg.*` and `graph.*`. Taken when the mapping session ends, and again
/// under `revisit.<session>.` when a revisit ends, against that session's ground truth.
pub fn scene_metrics(
    world: &mut bevy_ecs::world::World,
    session: &str,
    scene: Option<&SceneGroundTruth>,
    cloud: Option<&GroundTruthCloud>,
) -> Metrics {
    let mut m = Metrics::default();
    let min_detections = world.resource::<dgsg_components::Config>().graph.min_detections;
    let mut instances = world.query::<(&InstanceId, &dgsg_components::instance::DetectionCount)>();
    let live = instances.iter(world).count();
    let confirmed = instances.iter(world).filter(|(_, d)| d.confirmed(min_detections)).count();
    m.set("instances.count", live);
    // Hypotheses fused from at least graph.min_detections detections: the ones the scene graph keeps.
    m.set("instances.confirmed", confirmed);
    if let Some(scene) = scene {
        let gt = scene
            .objects
            .iter()
            .filter(|o| o.role != GtRole::Structure && o.sessions.iter().any(|s| s == session))
            .count();
        m.set("instances.gt_count", gt);
    }

    // Segmentation and the graph, against the session's labelled ground-truth cloud.
    if let (Some(scene), Some(cloud)) = (scene, cloud) {
        match semseg_scores(world, session, scene, cloud) {
            Ok(Some(scores)) => set_semseg(&mut m, &scores),
            Ok(None) => {}
            Err(e) => tracing::warn!("semantic segmentation metrics skipped: {e}"),
        }
    }
    if let (Some(scene), Some(cloud)) = (scene, cloud) {
        match graph_scores(world, session, scene, cloud) {
            Ok(Some(g)) => set_graph(&mut m, &g),
            Ok(None) => {}
            Err(e) => tracing::warn!("scene-graph metrics skipped: {e}"),
        }
    }
    m
}

/// A revisit's metrics when it ends, under `revisit.<session>.`: the reconstruction at its held-out frames
/// (their recorded poses), with the map as the revisit found it (`recon.psnr_before`) and as it left it
/// (`recon.{psnr,ssim,psnr_before,ssim_before,heldout_frames}`), and the instances, segmentation and scene
/// graph against the session's own ground truth (`instances.*`, `semseg.*`, `graph.*`, as the mapping
/// session's keys). With the session's ground-truth `changes` and instance images, the held-out PSNR is
/// also split into the changed region and the rest (see [`changed_regions`]). With `renders`, the held-out
/// views after the update go to `renders/<session>/`.
pub fn collect_revisit(
    engine: &mut Engine,
    session: &str,
    scene: Option<&SceneGroundTruth>,
    cloud: Option<&GroundTruthCloud>,
    changes: &[SceneChange],
    renders: Option<&Path>,
) -> anyhow::Result<Metrics> {
    let mut m = Metrics::default();
    let world = &mut engine.world;
    for (key, value) in scene_metrics(world, session, scene, cloud).0 {
        m.0.insert(format!("revisit.{session}.{key}"), value);
    }
    let Some(held) = world.get_resource::<dgsg_systems::evaluate::RevisitHeldOut>() else { return Ok(m) };
    let options = world.resource::<dgsg_components::Config>().raster.options();
    let renderer = world.resource::<SplatRenderer>().0.as_ref();
    let prefix = format!("revisit.{session}.recon");
    m.set(&format!("{prefix}.heldout_frames"), held.views.len());
    let after = render_views(world.resource::<SplatScene>(), &held.views, renderer, &options);
    if let Some((psnr, ssim)) = score_renders(&after, &held.views) {
        m.set(&format!("{prefix}.psnr"), psnr);
        m.set(&format!("{prefix}.ssim"), ssim);
    }
    let before = held.before.as_ref().map(|b| render_views(b, &held.views, renderer, &options));
    if let Some(before) = before.as_ref()
        && let Some((psnr, ssim)) = score_renders(before, &held.views)
    {
        m.set(&format!("{prefix}.psnr_before"), psnr);
        m.set(&format!("{prefix}.ssim_before"), ssim);
    }
    for (name, renders) in [("", Some(&after)), ("_before", before.as_ref())] {
        if let Some((l1, _)) = renders.and_then(|r| depth_l1_cm(r, &held.views)) {
            m.set(&format!("{prefix}.depth_l1_cm{name}"), l1);
        }
    }
    if let Some(changed) = scene.and_then(|scene| changed_regions(scene, session, changes, &held.views)) {
        let unchanged: Vec<Vec<bool>> = changed.iter().map(|c| c.iter().map(|v| !v).collect()).collect();
        let pixels = changed.iter().map(Vec::len).sum::<usize>().max(1);
        let share = changed.iter().map(|c| c.iter().filter(|v| **v).count()).sum::<usize>() as f64 / pixels as f64;
        m.set(&format!("{prefix}.changed_pixel_share"), share);
        for (name, renders) in [("", Some(&after)), ("_before", before.as_ref())] {
            let Some(renders) = renders else { continue };
            if let Some(psnr) = masked_psnr(renders, &held.views, &changed) {
                m.set(&format!("{prefix}.psnr_changed{name}"), psnr);
            }
            if let Some(psnr) = masked_psnr(renders, &held.views, &unchanged) {
                m.set(&format!("{prefix}.psnr_unchanged{name}"), psnr);
            }
        }
    }
    // Beside the mapping session's views, one folder per revisit: the map as the revisit left it. A native
    // sequence's session may be named anything: the folder keeps only the characters safe in a path.
    if let Some(dir) = renders {
        let folder: String =
            session.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' || c == '-' { c } else { '_' }).collect();
        write_renders(&dir.join(folder), &after, &held.views)?;
    }
    Ok(m)
}

/// Per view, the pixels a revisit's ground-truth changes touch: where an object added or moved in `session`
/// shows now (its ids in the view's instance image), and where a removed or moved object stood in the
/// session before, as the image box of its old axis-aligned box's corners (a hull: it also takes what
/// stood in front of the old place; corners behind the camera are left out). The rest is what the revisit
/// found as the map had it: there the update should change nothing, and the map's quality on these views
/// is what the changed region is to be compared with. `None` without instance images, without changes or
/// when the session has no predecessor in `scene.sessions`.
pub fn changed_regions(
    scene: &SceneGroundTruth,
    session: &str,
    changes: &[SceneChange],
    views: &[EvalView],
) -> Option<Vec<Vec<bool>>> {
    let at = scene.sessions.iter().position(|s| s.name == session)?;
    let previous = &scene.sessions[at.checked_sub(1)?].name;
    if changes.is_empty() {
        return None;
    }
    let mut now: std::collections::HashSet<u32> = Default::default();
    let mut old_boxes: Vec<(glam::Vec3, glam::Vec3)> = Vec::new();
    for change in changes {
        let (object, was_there, is_there) = match *change {
            SceneChange::Remove { object } => (object, true, false),
            SceneChange::Move { object, .. } => (object, true, true),
            SceneChange::Add { object } => (object, false, true),
        };
        if is_there {
            now.insert(object);
        }
        if was_there && let Some(state) = scene.object(object).and_then(|o| o.state_in(previous)) {
            old_boxes.push((glam::Vec3::from(state.aabb_min), glam::Vec3::from(state.aabb_max)));
        }
    }
    views
        .iter()
        .map(|view| {
            let ids = view.gt_instances.as_ref()?;
            let intrinsics = view.camera.intrinsics;
            let (w, h) = (intrinsics.width, intrinsics.height);
            if ids.width != w || ids.height != h {
                return None;
            }
            let mut mask: Vec<bool> = ids.pixels.iter().map(|&id| now.contains(&(id as u32))).collect();
            let camera_from_world = view.camera.world_from_camera.inverse();
            for (min, max) in &old_boxes {
                // A corner nearer than 1 cm is behind the image plane for this purpose.
                let pixels: Vec<[f32; 2]> = dgsg_systems::graph::bounds::box_corners(*min, *max)
                    .into_iter()
                    .map(|c| camera_from_world.transform_point3(c))
                    .filter(|c| c.z > 0.01)
                    .map(|c| intrinsics.project(c))
                    .collect();
                if pixels.is_empty() {
                    continue;
                }
                let lo = |a: usize| pixels.iter().map(|p| p[a]).fold(f32::INFINITY, f32::min).floor().max(0.0) as u32;
                let hi = |a: usize, n: u32| {
                    pixels.iter().map(|p| p[a]).fold(f32::NEG_INFINITY, f32::max).ceil().clamp(0.0, n as f32) as u32
                };
                for y in lo(1).min(h)..hi(1, h) {
                    for x in lo(0).min(w)..hi(0, w) {
                        mask[(y * w + x) as usize] = true;
                    }
                }
            }
            Some(mask)
        })
        .collect()
}

/// Segmentation scores as metrics. Without a single matched primitive every class ratio is 0/0: the
/// scores are left out (no data), not written as zeros.
fn set_semseg(m: &mut Metrics, scores: &crate::semseg::SegmentationScores) {
    if scores.matched > 0 {
        m.set("semseg.macc", scores.macc);
        m.set("semseg.miou", scores.miou);
        m.set("semseg.fmiou", scores.fmiou);
    }
    m.set("semseg.primitives", scores.matched);
}

/// Graph scores as metrics; a ratio without data is left out.
fn set_graph(m: &mut Metrics, g: &GraphScores) {
    m.set("graph.nodes", g.nodes);
    m.set("graph.matched_nodes", g.matched_nodes);
    m.set("graph.edges", g.edges);
    m.set("graph.gt_edges", g.gt_edges);
    m.set_some("graph.edge_precision", g.edge_precision);
    m.set_some("graph.edge_recall", g.edge_recall);
    m.set_some("graph.role_accuracy", g.role_accuracy);
    m.set_some("graph.caption_color_accuracy", g.caption_color_accuracy);
}

/// The scene graph against the ground truth of a session.
#[derive(Clone, Debug, PartialEq)]
pub struct GraphScores {
    pub nodes: usize,
    /// Nodes matched to a ground-truth object (not to a wall, floor or ceiling).
    pub matched_nodes: usize,
    pub edges: usize,
    pub gt_edges: usize,
    /// Predicted edges whose matched child and parent are a ground-truth edge, over predicted edges; `None`
    /// without predicted edges (0/0 is no measurement).
    pub edge_precision: Option<f64>,
    /// Ground-truth edges some predicted edge matches, over ground-truth edges; `None` when the ground truth
    /// has none.
    pub edge_recall: Option<f64>,
    /// Matched nodes whose role is their object's, over matched nodes; `None` without matched nodes.
    pub role_accuracy: Option<f64>,
    /// Matched nodes whose caption names a colour of their object's material, over matched nodes whose
    /// object has a known colour; `None` without such nodes. A caption colour counts when its family (the
    /// hue or grey, without "dark" / "light": [`color_family`](dgsg_systems::graph::offline::color_family))
    /// is that of the material's colour, of its texture's second colour, or of their mix.
    pub caption_color_accuracy: Option<f64>,
}

/// Whether `caption` names a colour of `object`'s material (see [`GraphScores::caption_color_accuracy`]);
/// `None` when the ground truth has no colour for it.
pub fn caption_names_object_color(caption: &str, object: &crate::sequence::GtObject) -> Option<bool> {
    use dgsg_systems::graph::offline::{color_family, color_name, colors_in};
    let color = object.color?;
    let mut families = vec![color_family(color_name(color))];
    if let Some(second) = object.color2 {
        let mix = [0, 1, 2].map(|i| (color[i] + second[i]) / 2.0);
        families.push(color_family(color_name(second)));
        families.push(color_family(color_name(mix)));
    }
    Some(colors_in(caption).iter().any(|named| families.contains(&color_family(named))))
}

/// The graph as the world holds it, and each node matched to the ground-truth object most of its Gaussians
/// inside its box lie on (nearest point of the labelled cloud). Node ids are instance ids.
pub fn node_objects(
    world: &mut bevy_ecs::world::World,
    cloud: &GroundTruthCloud,
) -> (crate::graph::GraphDocument, std::collections::HashMap<u32, u32>) {
    let GroundTruthCloud { points, grid } = cloud;
    let mut ids = world.query::<(bevy_ecs::entity::Entity, &InstanceId)>();
    let id_of: std::collections::HashMap<bevy_ecs::entity::Entity, u32> =
        ids.iter(world).map(|(e, id)| (e, id.0)).collect();
    let doc = crate::graph::GraphDocument::from_world(world);
    // Only a node's Gaussians inside its box (grown by a voxel) vote: the box is the node's claim, and
    // what an instance holds outside it (a mask's spill onto the floor) is not part of the node.
    let boxes: std::collections::HashMap<u32, (glam::Vec3, glam::Vec3)> = doc
        .nodes
        .iter()
        .map(|n| {
            let (c, h) = (glam::Vec3::from(n.center), glam::Vec3::from(n.size) / 2.0 + 0.03);
            (n.id, (c - h, c + h))
        })
        .collect();
    let mut votes: std::collections::HashMap<u32, std::collections::HashMap<u32, u32>> = Default::default();
    let no_scene = SplatScene::default();
    let splats = world.get_resource::<SplatScene>().unwrap_or(&no_scene);
    for (of, mean) in splats.instances_of_rows().iter().zip(&splats.params().means) {
        let Some(&instance) = of.as_ref().and_then(|of| id_of.get(of)) else { continue };
        let Some(&(lo, hi)) = boxes.get(&instance) else { continue };
        let mean = glam::Vec3::from(*mean);
        if !(mean.cmpge(lo).all() && mean.cmple(hi).all()) {
            continue;
        }
        let Some(nearest) = grid.nearest(mean) else { continue };
        *votes.entry(instance).or_default().entry(points[nearest].instance).or_default() += 1;
    }
    // Ties go to the smaller object id, so the match does not depend on hash order.
    let object_of: std::collections::HashMap<u32, u32> = votes
        .into_iter()
        .filter_map(|(instance, v)| {
            v.into_iter().max_by_key(|&(object, n)| (n, std::cmp::Reverse(object))).map(|(o, _)| (instance, o))
        })
        .collect();
    (doc, object_of)
}

/// Each node is matched to the ground-truth object most of its Gaussians inside its box lie on (nearest
/// point of the session's labelled cloud, within the cloud's 10 cm reach); edges and roles are compared
/// through that match.
pub fn graph_scores(
    world: &mut bevy_ecs::world::World,
    session: &str,
    scene: &SceneGroundTruth,
    cloud: &GroundTruthCloud,
) -> anyhow::Result<Option<GraphScores>> {
    use dgsg_components::graph::Role;
    let (doc, object_of) = node_objects(world, cloud);
    let objects: std::collections::HashMap<u32, &crate::sequence::GtObject> = scene
        .objects
        .iter()
        .filter(|o| o.role != GtRole::Structure && o.state_in(session).is_some())
        .map(|o| (o.id, o))
        .collect();
    let gt_parent = |object: u32| objects.get(&object).and_then(|o| o.state_in(session)).and_then(|s| s.parent);
    let matched = |node: u32| object_of.get(&node).copied().filter(|o| objects.contains_key(o));
    let predicted: Vec<(u32, u32)> = doc.nodes.iter().filter_map(|n| n.parent.map(|p| (n.id, p))).collect();
    let correct = predicted
        .iter()
        .filter(|&&(child, parent)| match (matched(child), matched(parent)) {
            (Some(c), Some(p)) => gt_parent(c) == Some(p),
            _ => false,
        })
        .count();
    let gt_edges: Vec<(u32, u32)> = objects.keys().filter_map(|&o| gt_parent(o).map(|p| (o, p))).collect();
    let found = gt_edges
        .iter()
        .filter(|&&(c, p)| predicted.iter().any(|&(pc, pp)| matched(pc) == Some(c) && matched(pp) == Some(p)))
        .count();
    let ratio = |n: usize, d: usize| (d > 0).then(|| n as f64 / d as f64);
    let role_of = |r: GtRole| match r {
        GtRole::Asset => Some(Role::Asset),
        GtRole::Standalone => Some(Role::Standalone),
        GtRole::Ordinary => Some(Role::Ordinary),
        GtRole::Structure => None,
    };
    let matched_nodes: Vec<_> = doc.nodes.iter().filter_map(|n| matched(n.id).map(|o| (n, objects[&o]))).collect();
    let right_roles = matched_nodes.iter().filter(|(n, o)| role_of(o.role) == Some(n.role)).count();
    let colors: Vec<bool> =
        matched_nodes.iter().filter_map(|(n, o)| caption_names_object_color(&n.caption, o)).collect();
    Ok(Some(GraphScores {
        nodes: doc.nodes.len(),
        matched_nodes: matched_nodes.len(),
        edges: predicted.len(),
        gt_edges: gt_edges.len(),
        edge_precision: ratio(correct, predicted.len()),
        edge_recall: ratio(found, gt_edges.len()),
        role_accuracy: ratio(right_roles, matched_nodes.len()),
        caption_color_accuracy: ratio(colors.iter().filter(|&&c| c).count(), colors.len()),
    }))
}

/// The metrics of the whole run, taken at its end: map size and runtime.
pub fn collect_run(engine: &mut Engine, report: &RunReport) -> Metrics {
    let mut m = Metrics::default();
    let world = &mut engine.world;
    let gaussians = world.resource::<SplatScene>().len();
    let blocks = world.query::<&VoxelBlock>().iter(world).count();
    m.set("map.gaussians", gaussians);
    m.set("map.voxel_blocks", blocks);

    if let Some(reloc) = world.get_resource::<dgsg_components::reloc::Relocalization>() {
        m.extend(relocalization(&reloc.records));
    }

    let t = &report.timings;
    m.set("runtime.fps", t.fps);
    m.set("runtime.frames", t.frames);
    for s in &t.stages {
        m.set(&format!("runtime.{}_ms", s.stage), s.mean_ms);
    }
    // What ran when each session ended (a revisit's Refine, the final graph): seconds over all session ends.
    for s in &t.session_end {
        m.set(&format!("runtime.session_end.{}_s", s.stage), s.total_s);
    }
    m
}

/// A pose's error against the truth: translation in centimetres, rotation in degrees.
pub fn pose_error(estimate: &glam::Affine3A, truth: &glam::Affine3A) -> (f64, f64) {
    let t = glam::Vec3::from(estimate.translation - truth.translation).length() as f64 * 100.0;
    (t, (dgsg_systems::reloc::rotation_angle(estimate, truth) as f64).to_degrees())
}

/// Oblique (direction, rotation axis) pairs that relocalization starts are moved along, shared by the tests
/// and `examples/reloc_probe.rs` so that their figures start from the same poses.
pub const PERTURBATIONS: [([f32; 3], [f32; 3]); 3] = [
    ([0.6, -0.48, 0.64], [-0.3, 0.8, 0.52]),
    ([-0.7, 0.1, 0.3], [0.9, 0.1, -0.2]),
    ([0.2, 0.9, -0.4], [0.1, -0.3, 0.95]),
];

/// `pose` moved by `cm` centimetres (in world axes) and turned by `deg` degrees (in camera axes) along the
/// `k`-th of [`PERTURBATIONS`] (cyclically).
pub fn perturbed_pose(pose: &glam::Affine3A, cm: f32, deg: f32, k: usize) -> glam::Affine3A {
    let (direction, axis) = PERTURBATIONS[k % PERTURBATIONS.len()];
    let rotation = glam::Quat::from_axis_angle(glam::Vec3::from(axis).normalize(), deg.to_radians());
    glam::Affine3A::from_translation(glam::Vec3::from(direction).normalize() * cm / 100.0)
        * *pose
        * glam::Affine3A::from_quat(rotation)
}

/// Revisit frames with a refined pose under both (cm, degrees) count as relocalized (the usual 5 cm / 5°).
const SUCCESS_CM: f64 = 5.0;
const SUCCESS_DEG: f64 = 5.0;

/// `reloc.*`: the errors of the refined and the coarse poses against the recorded ones (mean, median, p95),
/// the share relocalized, the lost frames, how each start pose came, and the time per frame.
pub fn relocalization(records: &[dgsg_components::reloc::RelocRecord]) -> Metrics {
    use dgsg_components::reloc::PoseOrigin;
    let mut m = Metrics::default();
    if records.is_empty() {
        return m;
    }
    let put = |m: &mut Metrics, key: &str, mut values: Vec<f64>| {
        if values.is_empty() {
            return;
        }
        values.sort_by(f64::total_cmp);
        m.set(&format!("{key}.mean"), values.iter().sum::<f64>() / values.len() as f64);
        m.set(&format!("{key}.median"), dgsg_components::timing::percentile(&values, 0.5));
        m.set(&format!("{key}.p95"), dgsg_components::timing::percentile(&values, 0.95));
    };
    let refined: Vec<(f64, f64)> =
        records.iter().filter_map(|r| Some(pose_error(r.refined.as_ref()?, r.truth.as_ref()?))).collect();
    let coarse: Vec<(f64, f64)> =
        records.iter().filter_map(|r| Some(pose_error(r.coarse.as_ref()?, r.truth.as_ref()?))).collect();
    put(&mut m, "reloc.t_err_cm", refined.iter().map(|e| e.0).collect());
    put(&mut m, "reloc.r_err_deg", refined.iter().map(|e| e.1).collect());
    put(&mut m, "reloc.coarse.t_err_cm", coarse.iter().map(|e| e.0).collect());
    put(&mut m, "reloc.coarse.r_err_deg", coarse.iter().map(|e| e.1).collect());
    let with_truth = records.iter().filter(|r| r.truth.is_some()).count();
    if with_truth > 0 {
        let ok = refined.iter().filter(|(t, r)| *t < SUCCESS_CM && *r < SUCCESS_DEG).count();
        m.set("reloc.success", ok as f64 / with_truth as f64);
        m.set("reloc.integrated_over_5cm", refined.iter().filter(|(t, _)| *t > SUCCESS_CM).count());
    }
    m.set("reloc.frames", records.len());
    m.set("reloc.lost", records.iter().filter(|r| r.lost()).count());
    for (name, origin) in
        [("localizer", PoseOrigin::Localizer), ("tracking", PoseOrigin::Tracking), ("fallback", PoseOrigin::Fallback)]
    {
        m.set(&format!("reloc.start.{name}"), records.iter().filter(|r| r.origin == Some(origin)).count());
    }
    let iterations: f64 = records.iter().map(|r| r.iterations as f64).sum();
    m.set("reloc.iterations.mean", iterations / records.len() as f64);
    put(&mut m, "reloc.coarse_ms", records.iter().map(|r| r.coarse_s * 1e3).collect());
    put(&mut m, "reloc.refine_ms", records.iter().map(|r| r.refine_s * 1e3).collect());
    put(&mut m, "reloc.align_ms", records.iter().map(|r| r.align_s * 1e3).collect());
    put(&mut m, "reloc.total_ms", records.iter().map(|r| (r.coarse_s + r.refine_s) * 1e3).collect());
    m
}

/// `reloc.json`: one entry per revisit frame, in replay order, so that a user can see which frames failed
/// and why (where the start came from, the loss and mask share the failure test saw, the errors).
#[derive(serde::Serialize)]
pub struct RelocDocument {
    pub format: &'static str,
    pub frames: Vec<RelocFrameEntry>,
}

#[derive(serde::Serialize)]
pub struct RelocFrameEntry {
    pub session: u32,
    pub frame: usize,
    pub origin: Option<dgsg_components::reloc::PoseOrigin>,
    pub lost: bool,
    /// Camera-to-world, row-major 3×4 (the rotation's rows, each followed by the translation's entry).
    pub coarse: Option<[[f32; 4]; 3]>,
    pub refined: Option<[[f32; 4]; 3]>,
    /// The last refined pose the failure test refused, and its error.
    pub refused: Option<[[f32; 4]; 3]>,
    pub refused_error: Option<(f64, f64)>,
    /// Errors against the recorded pose, centimetres and degrees (absent without one).
    pub coarse_error: Option<(f64, f64)>,
    pub refined_error: Option<(f64, f64)>,
    /// The kept pose's masked loss (absent when no refinement ran).
    pub loss: Option<f32>,
    pub mask_share: f32,
    /// `loss` over the frame's contrast inside the mask (see `reloc.max_relative_loss`).
    pub relative_loss: Option<f32>,
    pub iterations: u32,
    pub coarse_ms: f64,
    pub refine_ms: f64,
    /// The part of `refine_ms` spent on the geometric alignment (wide ICP, dense alignment).
    pub align_ms: f64,
}

fn rows_3x4(pose: &glam::Affine3A) -> [[f32; 4]; 3] {
    let m = glam::Mat4::from(*pose);
    std::array::from_fn(|r| {
        let row = m.row(r);
        [row.x, row.y, row.z, row.w]
    })
}

pub fn reloc_document(records: &[dgsg_components::reloc::RelocRecord]) -> RelocDocument {
    let frames = records
        .iter()
        .map(|r| RelocFrameEntry {
            session: r.session,
            frame: r.frame,
            origin: r.origin,
            lost: r.lost(),
            coarse: r.coarse.as_ref().map(rows_3x4),
            refined: r.refined.as_ref().map(rows_3x4),
            refused: r.refused.as_ref().map(rows_3x4),
            refused_error: r.refused.as_ref().zip(r.truth.as_ref()).map(|(e, t)| pose_error(e, t)),
            coarse_error: r.coarse.as_ref().zip(r.truth.as_ref()).map(|(e, t)| pose_error(e, t)),
            refined_error: r.refined.as_ref().zip(r.truth.as_ref()).map(|(e, t)| pose_error(e, t)),
            loss: r.loss.is_finite().then_some(r.loss),
            mask_share: r.mask_share,
            relative_loss: (r.loss.is_finite() && r.contrast > 0.0).then(|| r.loss / r.contrast),
            iterations: r.iterations,
            coarse_ms: r.coarse_s * 1e3,
            refine_ms: r.refine_s * 1e3,
            align_ms: r.align_s * 1e3,
        })
        .collect();
    RelocDocument { format: "dgsg-reloc", frames }
}

/// Writes each view as `heldout_<frame>.png`: ground truth, render and the absolute error (×4, so that
/// small errors show) side by side. A view whose render failed is left out.
fn write_renders(dir: &Path, renders: &[Option<ViewRender>], views: &[EvalView]) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for (render, view) in renders.iter().zip(views) {
        let Some(render) = render else { continue };
        let (w, h) = (view.color.width, view.color.height);
        let mut strip = image::RgbImage::new(3 * w, h);
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) as usize;
                let truth = view.color.pixels[i];
                let shown = render.color[i].map(|c| (c * 255.0).round() as u8);
                let error =
                    std::array::from_fn(|c| ((truth[c] as i32 - shown[c] as i32).unsigned_abs() * 4).min(255) as u8);
                strip.put_pixel(x, y, image::Rgb(truth));
                strip.put_pixel(w + x, y, image::Rgb(shown));
                strip.put_pixel(2 * w + x, y, image::Rgb(error));
            }
        }
        let path = dir.join(format!("heldout_{:05}.png", view.frame_index));
        let mut png = std::io::Cursor::new(Vec::new());
        strip.write_to(&mut png, image::ImageFormat::Png)?;
        crate::atomic::write_atomic(&path, png.get_ref()).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// A session's labelled ground-truth cloud with its nearest-point index.
pub struct GroundTruthCloud {
    pub points: Vec<crate::scenario::pointcloud::GtPoint>,
    pub grid: crate::semseg::PointGrid,
}

impl GroundTruthCloud {
    /// The cloud of `session`, or `None` when the scene lists none for it.
    pub fn load(scene: &SceneGroundTruth, session: &str, source: &Path) -> anyhow::Result<Option<Self>> {
        let Some(file) = scene.sessions.iter().find(|s| s.name == session).and_then(|s| s.points.clone()) else {
            return Ok(None);
        };
        let path = source.join(file);
        let points =
            crate::scenario::pointcloud::read_ply(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let grid = crate::semseg::PointGrid::new(points.iter().map(|p| glam::Vec3::from(p.position)).collect());
        Ok(Some(Self { points, grid }))
    }
}

pub fn write(out: &Path, metrics: &Metrics) -> anyhow::Result<()> {
    std::fs::create_dir_all(out)?;
    crate::atomic::write_json_atomic(&out.join("metrics.json"), &json!(metrics.0))?;
    Ok(())
}

/// The segmentation scores, or `None` when the sequence has no ground-truth cloud or no text encoder runs.
fn semseg_scores(
    world: &mut bevy_ecs::world::World,
    session: &str,
    scene: &SceneGroundTruth,
    cloud: &GroundTruthCloud,
) -> anyhow::Result<Option<crate::semseg::SegmentationScores>> {
    use crate::semseg::{Confusion, classify};
    use dgsg_components::backend::TextEncoderBackend;
    use dgsg_components::instance::FusedFeature;
    let Some(encoder) = world.get_resource::<TextEncoderBackend>() else {
        return Ok(None);
    };
    let GroundTruthCloud { points, grid } = cloud;
    // Classes: the categories of the session's objects, walls, floor and ceiling excluded.
    let mut classes: Vec<String> = scene
        .objects
        .iter()
        .filter(|o| o.role != GtRole::Structure && o.sessions.iter().any(|s| s == session))
        .map(|o| o.category.clone())
        .collect();
    classes.sort();
    classes.dedup();
    let class_features = classes.iter().map(|c| encoder.0.encode(c)).collect::<Result<Vec<_>, _>>()?;
    let class_of_object: std::collections::HashMap<u32, Option<usize>> = scene
        .objects
        .iter()
        .map(|o| (o.id, if o.role == GtRole::Structure { None } else { classes.iter().position(|c| *c == o.category) }))
        .collect();
    let labels: Vec<Option<usize>> =
        points.iter().map(|p| class_of_object.get(&p.instance).copied().flatten()).collect();
    let mut instances = world.query::<(bevy_ecs::entity::Entity, &FusedFeature)>();
    let predicted: std::collections::HashMap<bevy_ecs::entity::Entity, usize> =
        instances.iter(world).filter_map(|(e, f)| classify(&f.feature, &class_features).map(|c| (e, c))).collect();
    let mut confusion = Confusion::new(classes.len());
    let splats = world.resource::<SplatScene>();
    for (of, mean) in splats.instances_of_rows().iter().zip(&splats.params().means) {
        let (Some(&pred), Some(nearest)) = (of.as_ref().and_then(|of| predicted.get(of)), grid.nearest((*mean).into()))
        else {
            continue;
        };
        if let Some(gt) = labels[nearest] {
            confusion.add(gt, pred);
        }
    }
    Ok(Some(confusion.scores()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sequence::GtObject;

    fn object(id: u32, role: GtRole, parent: Option<u32>) -> GtObject {
        GtObject {
            id,
            name: format!("object_{id}"),
            category: "thing".into(),
            role,
            aabb_min: [0.0; 3],
            aabb_max: [0.5; 3],
            parent,
            relation: parent.map(|_| "on".into()),
            sessions: vec!["map".into()],
            shape: None,
            color: None,
            color2: None,
            size: None,
            states: vec![],
        }
    }

    #[test]
    fn a_caption_colour_counts_by_family_against_both_texture_colours() {
        let mut sofa = object(1, GtRole::Asset, None);
        assert_eq!(caption_names_object_color("a blue sofa", &sofa), None, "no colour in the ground truth");
        sofa.color = Some([0.25, 0.38, 0.55]);
        assert_eq!(caption_names_object_color("a dark blue sofa, about 200 cm", &sofa), Some(true));
        assert_eq!(caption_names_object_color("a dark grey sofa", &sofa), Some(false));
        assert_eq!(caption_names_object_color("a sofa", &sofa), Some(false));
        // Teal and white stripes: teal, white, or their pale teal mix.
        let mut vase = object(2, GtRole::Ordinary, None);
        vase.color = Some([0.20, 0.55, 0.60]);
        vase.color2 = Some([0.90, 0.92, 0.90]);
        assert_eq!(caption_names_object_color("a white vase", &vase), Some(true));
        assert_eq!(caption_names_object_color("a light teal vase", &vase), Some(true));
        assert_eq!(caption_names_object_color("a red vase", &vase), Some(false));
    }

    #[test]
    fn a_revisit_view_splits_into_what_changed_and_what_did_not() {
        use dgsg_components::frame::Intrinsics;
        use dgsg_components::image::{ColorImage, LabelImage};
        let (w, h) = (40u32, 30u32);
        let intrinsics = Intrinsics { width: w, height: h, fx: 30.0, fy: 30.0, cx: 20.0, cy: 15.0 };
        // Object 1 stood 2 m in front of the camera in "map" and is gone in "revisit"; object 2 was added
        // (its pixels: the left column band); object 3 did not change (the right band).
        let mut removed = object(1, GtRole::Ordinary, None);
        removed.states = vec![crate::sequence::GtObjectState {
            session: "map".into(),
            aabb_min: [-0.1, -0.1, 1.9],
            aabb_max: [0.1, 0.1, 2.1],
            position: [0.0, 0.1, 2.0],
            yaw: 0.0,
            parent: None,
            relation: None,
        }];
        let scene = SceneGroundTruth {
            room_min: [-3.0; 3],
            room_max: [3.0; 3],
            objects: vec![removed, object(2, GtRole::Ordinary, None), object(3, GtRole::Ordinary, None)],
            sessions: ["map", "revisit"]
                .map(|name| crate::sequence::GtSession { name: name.into(), points: None })
                .to_vec(),
        };
        let ids: Vec<u16> = (0..w * h)
            .map(|p| {
                if p % w < 5 {
                    2
                } else if p % w >= 35 {
                    3
                } else {
                    0
                }
            })
            .collect();
        let view = EvalView {
            frame_index: 0,
            camera: SplatCamera { intrinsics, world_from_camera: glam::Affine3A::IDENTITY },
            color: ColorImage { width: w, height: h, pixels: vec![[128; 3]; (w * h) as usize] },
            depth: Vec::new(),
            gt_instances: Some(LabelImage { width: w, height: h, pixels: ids }),
        };
        let changes = [SceneChange::Remove { object: 1 }, SceneChange::Add { object: 2 }];
        let masks = changed_regions(&scene, "revisit", &changes, std::slice::from_ref(&view)).unwrap();
        let at = |x: u32, y: u32| masks[0][(y * w + x) as usize];
        // The old place: ±0.1 m at 1.9 m is ±1.6 px around the centre.
        assert!(at(20, 15) && at(18, 14) && !at(23, 15) && !at(20, 18));
        assert!(at(0, 0) && at(4, 29), "the added object's pixels");
        assert!(!at(36, 15) && !at(10, 5), "the unchanged object and the rest");
        // No predecessor session, or no change: nothing to split.
        assert!(changed_regions(&scene, "map", &changes, std::slice::from_ref(&view)).is_none());
        assert!(changed_regions(&scene, "revisit", &[], std::slice::from_ref(&view)).is_none());

        // A render that is right except where the scene changed scores 100 dB outside the region.
        let truth = 128.0 / 255.0;
        let render: Vec<[f32; 3]> = masks[0].iter().map(|&c| if c { [0.0; 3] } else { [truth; 3] }).collect();
        let unchanged: Vec<bool> = masks[0].iter().map(|c| !c).collect();
        let renders = [Some(ViewRender { color: render, depth: Vec::new() })];
        let views = std::slice::from_ref(&view);
        assert_eq!(masked_psnr(&renders, views, std::slice::from_ref(&unchanged)), Some(100.0));
        let changed = masked_psnr(&renders, views, &masks).unwrap();
        assert!((changed - 10.0 * (1.0 / (truth as f64).powi(2)).log10()).abs() < 1e-3, "{changed}");
        assert_eq!(masked_psnr(&renders, views, &[vec![false; (w * h) as usize]]), None);
    }

    #[test]
    fn ratios_without_data_are_left_out_not_perfect() {
        // A session with a table and a mug on it, and a map without a single graph node.
        let scene = SceneGroundTruth {
            room_min: [0.0; 3],
            room_max: [3.0; 3],
            objects: vec![object(1, GtRole::Asset, None), object(2, GtRole::Ordinary, Some(1))],
            sessions: vec![],
        };
        let points = vec![crate::scenario::pointcloud::GtPoint { position: [0.2; 3], instance: 1 }];
        let cloud = GroundTruthCloud { grid: crate::semseg::PointGrid::new(vec![glam::Vec3::splat(0.2)]), points };
        let mut world = bevy_ecs::world::World::new();
        let g = graph_scores(&mut world, "map", &scene, &cloud).unwrap().unwrap();
        assert_eq!((g.nodes, g.matched_nodes, g.edges, g.gt_edges), (0, 0, 0, 1));
        assert_eq!(g.role_accuracy, None, "no matched node: no role accuracy");
        assert_eq!(g.edge_precision, None, "no predicted edge: no precision");
        assert_eq!(g.edge_recall, Some(0.0), "one ground-truth edge, not found: a real zero");
        let mut m = Metrics::default();
        set_graph(&mut m, &g);
        assert!(!m.0.contains_key("graph.role_accuracy") && !m.0.contains_key("graph.edge_precision"), "{m:?}");
        assert_eq!((m.get_f64("graph.edge_recall"), m.get_f64("graph.nodes")), (Some(0.0), Some(0.0)));

        // Nothing in the ground truth either: recall has no data.
        let empty = SceneGroundTruth { objects: vec![], ..scene };
        let g = graph_scores(&mut world, "map", &empty, &cloud).unwrap().unwrap();
        assert_eq!(g.edge_recall, None);

        let mut m = Metrics::default();
        set_semseg(&mut m, &crate::semseg::SegmentationScores { macc: 0.0, miou: 0.0, fmiou: 0.0, matched: 0 });
        assert_eq!(m.0.keys().collect::<Vec<_>>(), ["semseg.primitives"], "no primitive: no class scores");
    }
}
