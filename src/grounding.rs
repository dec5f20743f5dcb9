//! Grounding on a run's map (the 3D Gaussian Mind, `dgsg_systems::mind`): the scene graph as
//! [`MindNode`]s, from the world or from a run folder (`graph.json` and `instances.json`), `dgsg query`,
//! and the grounding metrics over a scenario's `queries.json`.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::{Context, bail};
use bevy_ecs::world::World;
use dgsg_components::backend::{TextEncoder, TextEncoderBackend};
use dgsg_components::instance::{DetectionCount, FusedFeature, InstanceId};
use dgsg_systems::mind::{self, MindNode};
use glam::Vec3;
use serde::{Deserialize, Serialize};

use crate::graph::GraphDocument;
use crate::metrics::Metrics;
use crate::sequence::{GtQuery, SceneGroundTruth};

pub const INSTANCES_FILE: &str = "instances.json";
pub const INSTANCES_FORMAT: &str = "dgsg-instances";
pub const INSTANCES_VERSION: u32 = 1;
/// Every scored query of a run, one record each (`dgsg run --out` on a sequence with `queries.json`).
pub const GROUNDING_FILE: &str = "grounding.json";
pub const GROUNDING_FORMAT: &str = "dgsg-grounding";
pub const GROUNDING_VERSION: u32 = 1;

/// `instances.json`: each graph node's fused feature, so that a run folder can be queried later. A map
/// folder's `instances.json` has the same header and richer records (`crate::map::state::MapInstanceRecord`);
/// each reader takes its own record type, and `read` of the plain records takes both files.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InstancesDocument<R = InstanceRecord> {
    pub format: String,
    pub version: u32,
    /// The text encoder whose space the features live in (`oracle-text`, …): a query must be encoded by
    /// the same one.
    pub text_encoder: String,
    pub instances: Vec<R>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InstanceRecord {
    pub id: u32,
    pub detections: u32,
    pub feature: Vec<f32>,
}

impl InstancesDocument {
    /// The features of the instances that are graph nodes.
    pub fn from_world(world: &mut World, graph: &GraphDocument) -> Self {
        let in_graph: std::collections::HashSet<u32> = graph.nodes.iter().map(|n| n.id).collect();
        let mut query = world.query::<(&InstanceId, &FusedFeature, Option<&DetectionCount>)>();
        let mut instances: Vec<InstanceRecord> = query
            .iter(world)
            .filter(|(id, ..)| in_graph.contains(&id.0))
            .map(|(id, f, d)| InstanceRecord { id: id.0, detections: d.map_or(0, |d| d.0), feature: f.feature.clone() })
            .collect();
        instances.sort_by_key(|r| r.id);
        Self::new(world, instances)
    }
}

impl<R: serde::de::DeserializeOwned> InstancesDocument<R> {
    /// The document of `instances`, with the world's text encoder named.
    pub fn new(world: &World, instances: Vec<R>) -> Self {
        let encoder = world.get_resource::<TextEncoderBackend>().map_or("none".to_string(), |e| e.0.name().to_string());
        Self { format: INSTANCES_FORMAT.into(), version: INSTANCES_VERSION, text_encoder: encoder, instances }
    }

    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let text = dgsg_components::textfile::read_text_file(path, dgsg_components::textfile::MAX_DOCUMENT_BYTES)
            .with_context(|| format!("reading {}", path.display()))?;
        Self::parse(path, text.as_bytes())
    }

    /// The document in `bytes` (read from `path`), its format and version checked.
    pub fn parse(path: &Path, bytes: &[u8]) -> anyhow::Result<Self> {
        let doc: Self = serde_json::from_slice(bytes).with_context(|| format!("parsing {}", path.display()))?;
        if doc.format != INSTANCES_FORMAT {
            bail!("{}: `format` is `{}`, expected `{INSTANCES_FORMAT}`", path.display(), doc.format);
        }
        if doc.version > INSTANCES_VERSION {
            bail!("{}: `version` {} is newer than this dgsg reads ({INSTANCES_VERSION})", path.display(), doc.version);
        }
        Ok(doc)
    }
}

/// The graph's nodes with their features and best-view positions.
pub fn nodes_of(graph: &GraphDocument, features: &HashMap<u32, Vec<f32>>) -> Vec<MindNode> {
    graph
        .nodes
        .iter()
        .map(|n| MindNode {
            id: n.id,
            category: n.category.clone(),
            caption: n.caption.clone(),
            center: Vec3::from(n.center),
            size: Vec3::from(n.size),
            parent: n.parent,
            relation: n.relation,
            view: n.best_view.as_ref().map(|v| {
                let [x, y, z, w] = v.rotation_xyzw;
                glam::Affine3A::from_rotation_translation(
                    glam::Quat::from_xyzw(x, y, z, w).normalize(),
                    Vec3::from(v.position),
                )
            }),
            feature: features.get(&n.id).cloned().unwrap_or_default(),
        })
        .collect()
}

/// The world's scene graph as grounding reads it, now.
pub fn nodes_from_world(world: &mut World) -> Vec<MindNode> {
    let graph = GraphDocument::from_world(world);
    let features =
        InstancesDocument::from_world(world, &graph).instances.into_iter().map(|r| (r.id, r.feature)).collect();
    nodes_of(&graph, &features)
}

/// A run folder's nodes and the name of the text encoder of their features.
pub fn nodes_from_run(dir: &Path) -> anyhow::Result<(Vec<MindNode>, String, usize)> {
    let graph = GraphDocument::read(dir)?;
    let path = dir.join(INSTANCES_FILE);
    if !path.is_file() {
        bail!("{} is missing: the run folder was written by a dgsg without grounding; run it again", path.display());
    }
    let instances: InstancesDocument = InstancesDocument::read(&path)?;
    let dim = instances.instances.first().map_or(0, |r| r.feature.len());
    if let Some(bad) = instances.instances.iter().find(|r| r.feature.len() != dim) {
        bail!(
            "{}: instance {} has a feature of {} values, the others {dim}",
            path.display(),
            bad.id,
            bad.feature.len()
        );
    }
    let features = instances.instances.into_iter().map(|r| (r.id, r.feature)).collect();
    Ok((nodes_of(&graph, &features), instances.text_encoder, dim))
}

/// The text encoder a run's features were made with, when this build can make it without the recording:
/// the oracle's, or CLIP's through ONNX from `config`'s `[perception.onnx.clip]` (a map folder's own
/// configuration, or the one `dgsg query --config` names).
pub fn text_encoder_named(
    name: &str,
    dim: usize,
    config: Option<&dgsg_components::Config>,
) -> anyhow::Result<Box<dyn TextEncoder>> {
    match name {
        "oracle-text" => Ok(Box::new(crate::oracle::OracleTextEncoder::new(dim))),
        crate::onnx::clip::ENCODER_NAME => {
            let Some(config) = config else {
                bail!(
                    "the features come from CLIP through ONNX (`{name}`): pass --config with the [perception.onnx] that \
                     made them, so the query is encoded by the same text model"
                );
            };
            let text = crate::onnx::clip::ClipText::configured(&config.perception.onnx)?;
            let model = &text.model;
            if dim != 0 && text.dim() != dim {
                bail!(
                    "the features have {dim} dimensions and the CLIP text encoder {} gives {}: not the CLIP that made them",
                    model.display(),
                    text.dim()
                );
            }
            Ok(Box::new(text))
        }
        other => bail!(
            "the run's features come from the text encoder `{other}`, which `dgsg query` cannot load on its own \
             (it knows `oracle-text` and `{}`)",
            crate::onnx::clip::ENCODER_NAME
        ),
    }
}

/// The camera the map was made with: the first archived view's (the mapping session's first observed
/// frame), else a keyframe's. Keyframes last only through their session and a saved map keeps them only on
/// request, while the archive is always saved.
fn mapping_intrinsics(world: &mut World) -> Option<dgsg_components::frame::Intrinsics> {
    let archived = world.get_resource::<dgsg_components::keyframe::ViewArchive>();
    if let Some((_, view)) = archived.and_then(|a| a.0.iter().next()) {
        return Some(view.intrinsics);
    }
    world.query::<&dgsg_components::keyframe::Keyframe>().iter(world).next().map(|k| k.intrinsics)
}

/// Algorithm S1's annotated views of an answer's Target candidates, rendered from the world's map at the
/// mapping keyframes' intrinsics, the eye kept inside the map's XY extent.
pub fn roi_images(
    world: &mut World,
    nodes: &[MindNode],
    answer: &mind::Answer,
) -> anyhow::Result<Vec<(mind::lookatfit::RoiView, mind::roi::RoiImage)>> {
    let Some(intrinsics) = mapping_intrinsics(world) else {
        bail!("the map has no archived view or keyframe, so no camera to render its views with");
    };
    let scene = world.resource::<dgsg_components::scene::SplatScene>();
    let means = &scene.params().means;
    if means.is_empty() {
        bail!("the map has no Gaussians to render");
    }
    let (mut lo, mut hi) = (glam::Vec2::splat(f32::MAX), glam::Vec2::splat(f32::MIN));
    for m in means {
        lo = lo.min(glam::Vec2::new(m[0], m[1]));
        hi = hi.max(glam::Vec2::new(m[0], m[1]));
    }
    // Without a best view, the room's middle at a standing camera's height.
    let middle = ((lo + hi) / 2.0).extend(1.5);
    let targets: Vec<u32> = answer.target_candidates.iter().map(|c| c.0).collect();
    let anchors: Vec<Vec<u32>> = answer.anchor_candidates.iter().map(|s| s.iter().map(|c| c.0).collect()).collect();
    let views = mind::lookatfit::roi_views(&targets, &anchors, nodes, &intrinsics, (lo, hi), middle);
    let renderer = world.resource::<dgsg_components::backend::SplatRenderer>();
    let options = world.resource::<dgsg_components::Config>().raster.options();
    let mut out = Vec::with_capacity(views.len());
    for view in views {
        let image = mind::roi::render_roi(&view, nodes, scene, renderer.0.as_ref(), intrinsics, &options)?;
        out.push((view, image));
    }
    Ok(out)
}

/// The images the VLM reasoner is shown for `answer`'s Target candidates: none (`text`), the map rendered at
/// each candidate's best view with its id (`best_view`), or Algorithm S1's views (`roi`).
pub fn vlm_images(
    world: &mut World,
    nodes: &[MindNode],
    answer: &mind::Answer,
    inputs: crate::vlm::VlmInputs,
) -> anyhow::Result<Vec<(u32, dgsg_components::image::ColorImage)>> {
    use crate::vlm::VlmInputs;
    let to_color = |image: mind::roi::RoiImage| dgsg_components::image::ColorImage {
        width: image.width,
        height: image.height,
        pixels: image.pixels,
    };
    match inputs {
        VlmInputs::Text => Ok(Vec::new()),
        VlmInputs::Roi => {
            Ok(roi_images(world, nodes, answer)?.into_iter().map(|(v, i)| (v.target, to_color(i))).collect())
        }
        VlmInputs::BestView => {
            let Some(intrinsics) = mapping_intrinsics(world) else {
                bail!("the map has no archived view or keyframe, so no camera to render its views with");
            };
            let scene = world.resource::<dgsg_components::scene::SplatScene>();
            let renderer = world.resource::<dgsg_components::backend::SplatRenderer>();
            let options = world.resource::<dgsg_components::Config>().raster.options();
            let mut out = Vec::new();
            for &(id, _) in &answer.target_candidates {
                let Some(node) = nodes.iter().find(|n| n.id == id) else { continue };
                let Some(pose) = node.view else { continue };
                let view = mind::lookatfit::RoiView {
                    target: id,
                    anchors: Vec::new(),
                    world_from_camera: pose,
                    look_at: node.center,
                    step: 0,
                    fits: true,
                };
                let image = mind::roi::render_roi(&view, nodes, scene, renderer.0.as_ref(), intrinsics, &options)?;
                out.push((id, to_color(image)));
            }
            Ok(out)
        }
    }
}

/// `grounding.json`: each session's scored queries, what the metrics' accuracies count, one by one, for
/// reading a miss (which node answered, how far its box is from the target's).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GroundingDocument {
    pub format: String,
    pub version: u32,
    pub sessions: Vec<SessionGrounding>,
}

impl GroundingDocument {
    pub fn new(sessions: Vec<SessionGrounding>) -> Self {
        Self { format: GROUNDING_FORMAT.into(), version: GROUNDING_VERSION, sessions }
    }
}

/// The queries of one session, scored on the map as that session left it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionGrounding {
    pub session: String,
    pub queries: Vec<QueryRecord>,
}

/// One scored query: the query as `queries.json` gives it, the answer as `dgsg query --json` prints it (none
/// when it could not be grounded, with `error` saying why) and the 3D IoU of the answer's box with the
/// target's true box in the session.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct QueryRecord {
    pub id: u32,
    pub text: String,
    pub kind: String,
    pub difficulty: String,
    pub target: u32,
    /// The target object's name in the scene's ground truth.
    pub target_name: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub answer: Option<mind::Answer>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    pub iou: f32,
    /// IoU ≥ 0.25 and ≥ 0.5: what `acc25` and `acc50` count.
    pub hit25: bool,
    pub hit50: bool,
    /// Without RoI views.
    pub latency_ms: f64,
}

/// The 3D IoU with the target's box at which an answer counts for Acc@0.25 and for Acc@0.5 (ScanRefer's).
pub const HIT25_IOU: f32 = 0.25;
pub const HIT50_IOU: f32 = 0.5;

/// Acc@0.25 and Acc@0.5 over a set of queries, by difficulty and kind, and the latency.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GroundingScores {
    /// (queries, hits at 0.25, hits at 0.5) per group; "" is all queries.
    pub groups: BTreeMap<String, (usize, usize, usize)>,
    pub latencies_ms: Vec<f64>,
    /// The latency of each answered query with its RoI views rendered (Algorithm S1's views of every Target
    /// candidate, what a VLM reasoner is shown), when they were.
    pub roi_latencies_ms: Vec<f64>,
    /// Queries that could not be grounded (parse error, no candidate): counted as misses.
    pub failed: usize,
    /// Queries the VLM parser / reasoner gave no usable answer for, which the offline step answered.
    pub vlm_parse_fallbacks: usize,
    pub vlm_reason_fallbacks: usize,
    /// Every scored query, in the order scored, with its answer.
    pub records: Vec<QueryRecord>,
}

impl GroundingScores {
    /// `other`'s queries added to these: the scores over both sets (a scenario's `queries.json` whole, its
    /// sessions' queries pooled). The records stay with their own session's scores.
    pub fn merge(&mut self, other: &GroundingScores) {
        for (group, &(n, hit25, hit50)) in &other.groups {
            let g = self.groups.entry(group.clone()).or_default();
            g.0 += n;
            g.1 += hit25;
            g.2 += hit50;
        }
        self.latencies_ms.extend_from_slice(&other.latencies_ms);
        self.roi_latencies_ms.extend_from_slice(&other.roi_latencies_ms);
        self.failed += other.failed;
        self.vlm_parse_fallbacks += other.vlm_parse_fallbacks;
        self.vlm_reason_fallbacks += other.vlm_reason_fallbacks;
    }

    fn add(&mut self, group: String, iou: f32) {
        let g = self.groups.entry(group).or_default();
        g.0 += 1;
        g.1 += (iou >= HIT25_IOU) as usize;
        g.2 += (iou >= HIT50_IOU) as usize;
    }

    /// `prefix.acc25`, `prefix.acc50`, `prefix.queries`, `prefix.<difficulty>.acc25`, …,
    /// `prefix.kind.<kind>.acc25`, …, `prefix.latency_ms.{mean,p95}`, `prefix.failed`.
    pub fn write(&self, m: &mut Metrics, prefix: &str) {
        for (group, &(n, hit25, hit50)) in &self.groups {
            let key = if group.is_empty() { prefix.to_string() } else { format!("{prefix}.{group}") };
            m.set(&format!("{key}.queries"), n);
            if n > 0 {
                m.set(&format!("{key}.acc25"), hit25 as f64 / n as f64);
                m.set(&format!("{key}.acc50"), hit50 as f64 / n as f64);
            }
        }
        m.set(&format!("{prefix}.failed"), self.failed);
        if self.vlm_parse_fallbacks > 0 || self.vlm_reason_fallbacks > 0 {
            m.set(&format!("{prefix}.vlm_parse_fallbacks"), self.vlm_parse_fallbacks);
            m.set(&format!("{prefix}.vlm_reason_fallbacks"), self.vlm_reason_fallbacks);
        }
        for (key, latencies) in [("latency_ms", &self.latencies_ms), ("latency_roi_ms", &self.roi_latencies_ms)] {
            if !latencies.is_empty() {
                let mut sorted = latencies.clone();
                sorted.sort_by(f64::total_cmp);
                m.set(&format!("{prefix}.{key}.mean"), sorted.iter().sum::<f64>() / sorted.len() as f64);
                m.set(&format!("{prefix}.{key}.p95"), dgsg_components::timing::percentile(&sorted, 0.95));
            }
        }
    }
}

/// Answers the queries of `session` on `nodes` and scores each answer's box against the target's
/// ground-truth box in that session.
pub fn score_queries(
    nodes: &[MindNode],
    encoder: &dyn TextEncoder,
    scene: &SceneGroundTruth,
    queries: &[GtQuery],
    session: &str,
) -> GroundingScores {
    score_queries_with(scene, queries, session, |q| mind::ground(&q.text, nodes, encoder).map_err(|e| e.to_string()))
}

/// [`score_queries`] with any way of answering a query.
pub fn score_queries_with(
    scene: &SceneGroundTruth,
    queries: &[GtQuery],
    session: &str,
    mut answer_of: impl FnMut(&GtQuery) -> Result<mind::Answer, String>,
) -> GroundingScores {
    let mut scores = GroundingScores::default();
    let boxes: HashMap<u32, (Vec3, Vec3)> = scene
        .objects
        .iter()
        .filter_map(|o| o.state_in(session).map(|s| (o.id, (Vec3::from(s.aabb_min), Vec3::from(s.aabb_max)))))
        .collect();
    let names: HashMap<u32, &str> = scene.objects.iter().map(|o| (o.id, o.name.as_str())).collect();
    for q in queries.iter().filter(|q| q.session == session) {
        let Some(&truth) = boxes.get(&q.target) else { continue };
        let t0 = std::time::Instant::now();
        let answer = answer_of(q);
        let latency_ms = t0.elapsed().as_secs_f64() * 1e3;
        scores.latencies_ms.push(latency_ms);
        let (iou, recorded, error) = match answer {
            Ok(a) => {
                let (c, s) = (Vec3::from(a.center), Vec3::from(a.size));
                (mind::box_iou((c - s / 2.0, c + s / 2.0), truth), Some(a), None)
            }
            Err(e) => {
                tracing::debug!("query {} `{}`: {e}", q.id, q.text);
                scores.failed += 1;
                (0.0, None, Some(e))
            }
        };
        scores.records.push(QueryRecord {
            id: q.id,
            text: q.text.clone(),
            kind: q.kind.clone(),
            difficulty: q.difficulty.clone(),
            target: q.target,
            target_name: names.get(&q.target).map_or_else(String::new, |n| n.to_string()),
            answer: recorded,
            error,
            iou,
            hit25: iou >= HIT25_IOU,
            hit50: iou >= HIT50_IOU,
            latency_ms,
        });
        scores.add(String::new(), iou);
        scores.add(q.difficulty.clone(), iou);
        scores.add(format!("kind.{}", q.kind), iou);
    }
    scores
}

/// A sequence's queries (`queries.json`, named by its manifest), when it has any.
pub fn load_queries(source: &Path) -> anyhow::Result<Vec<GtQuery>> {
    if !source.join(crate::sequence::MANIFEST).is_file() {
        return Ok(Vec::new());
    }
    let manifest = crate::sources::native::read_manifest(source)?;
    let Some(file) = manifest.queries else { return Ok(Vec::new()) };
    let path = source.join(file);
    let text = dgsg_components::textfile::read_text_file(&path, dgsg_components::textfile::MAX_DOCUMENT_BYTES)
        .with_context(|| format!("reading {}", path.display()))?;
    let set: crate::sequence::QuerySet =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    Ok(set.queries)
}

/// The VLM steps `[mind]` asks for, on the `[vlm]` endpoint; a step whose client cannot be made is left to
/// the offline code, with a warning.
struct VlmSteps {
    parser: Option<crate::vlm::VlmParser>,
    reasoner: Option<(crate::vlm::VlmReasoner, crate::vlm::VlmInputs)>,
}

impl VlmSteps {
    fn from_world(world: &World, mind: &dgsg_components::config::MindConfig) -> Self {
        use dgsg_components::config::MindStepKind;
        let vlm = &world.resource::<dgsg_components::Config>().vlm;
        let client = || match crate::vlm::VlmClient::new(vlm) {
            Ok(c) => Some(c),
            Err(e) => {
                tracing::warn!("the [vlm] endpoint cannot be used for grounding, answering offline: {e}");
                None
            }
        };
        let parser = (mind.parser == MindStepKind::Vlm)
            .then(client)
            .flatten()
            .map(|c| crate::vlm::VlmParser::new(c, vlm.json_retries));
        let reasoner = (mind.reasoner == MindStepKind::Vlm)
            .then(client)
            .flatten()
            .map(|c| (crate::vlm::VlmReasoner::new(c, vlm.json_retries), mind.vlm_inputs.into()));
        Self { parser, reasoner }
    }
}

/// The grounding metrics of the map as the world holds it, for the queries of `session`, parsed and
/// reasoned as `[mind]` says.
pub fn collect(
    world: &mut World,
    scene: &SceneGroundTruth,
    queries: &[GtQuery],
    session: &str,
) -> Option<GroundingScores> {
    if !queries.iter().any(|q| q.session == session) {
        return None;
    }
    let nodes = nodes_from_world(world);
    world.get_resource::<TextEncoderBackend>()?;
    let mind_config = world.resource::<dgsg_components::Config>().mind.clone();
    let vlm = VlmSteps::from_world(world, &mind_config);
    let graph_json = match &vlm.reasoner {
        Some(_) => serde_json::to_string(&GraphDocument::from_world(world)).unwrap_or_default(),
        None => String::new(),
    };
    let (mut parse_fallbacks, mut reason_fallbacks) = (0, 0);
    let mut scores = world.resource_scope::<TextEncoderBackend, _>(|world, encoder| {
        let encoder = encoder.0.as_ref();
        score_queries_with(scene, queries, session, |q| {
            let parsed = match &vlm.parser {
                None => mind::parse::parse(&q.text).map_err(|e| e.to_string())?,
                Some(parser) => {
                    let p = parser.parse(&q.text).map_err(|e| e.to_string())?;
                    parse_fallbacks += usize::from(!p.source.starts_with("vlm:"));
                    p.parsed
                }
            };
            let mut answer = mind::ground_parsed(&q.text, parsed, &nodes, encoder).map_err(|e| e.to_string())?;
            if let Some((reasoner, inputs)) = &vlm.reasoner {
                let images = vlm_images(world, &nodes, &answer, *inputs).unwrap_or_else(|e| {
                    tracing::warn!("query {}: no images for the VLM reasoner: {e:#}", q.id);
                    Vec::new()
                });
                let reasoned = reasoner.reason(&nodes, &graph_json, &answer, &images);
                reason_fallbacks += usize::from(!reasoned.source.starts_with("vlm:"));
                if let Some(node) = nodes.iter().find(|n| n.id == reasoned.node) {
                    answer.choose(node, reasoned.reason, reasoned.source);
                }
            }
            Ok(answer)
        })
    });
    scores.vlm_parse_fallbacks = parse_fallbacks;
    scores.vlm_reason_fallbacks = reason_fallbacks;
    // Each answer's RoI views, rendered from the map as it is: their time is the latency with RoI views,
    // and with a Rerun stream they are logged with the answer.
    let mut roi_latencies_ms = Vec::new();
    let answered = scores.records.iter().filter_map(|r| r.answer.as_ref().map(|a| (r.id, a, r.latency_ms)));
    for (query, answer, latency_ms) in answered {
        let t0 = std::time::Instant::now();
        let views = roi_images(world, &nodes, answer);
        if views.is_ok() {
            roi_latencies_ms.push(latency_ms + t0.elapsed().as_secs_f64() * 1e3);
        }
        #[cfg(feature = "rerun")]
        if let Err(e) = crate::logging::log_grounding(world, &format!("{session}/q{query}"), answer, &nodes, views.ok())
        {
            tracing::warn!("Rerun logging of query {query} failed: {e:#}");
        }
        #[cfg(not(feature = "rerun"))]
        let _ = (query, views);
    }
    scores.roi_latencies_ms = roi_latencies_ms;
    Some(scores)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sequence::{GtObject, GtRole};

    fn query(id: u32, session: &str, kind: &str) -> GtQuery {
        GtQuery {
            id,
            text: "the box".into(),
            session: session.into(),
            target: 1,
            anchors: vec![],
            kind: kind.into(),
            difficulty: "unique".into(),
        }
    }

    /// An answer whose box is the unit cube moved by `dx` along x.
    fn answer_at(dx: f32) -> mind::Answer {
        mind::Answer {
            query: "the box".into(),
            parsed: mind::parse::parse("the box").unwrap(),
            node: 7,
            category: "box".into(),
            caption: String::new(),
            center: [0.5 + dx, 0.5, 0.5],
            size: [1.0; 3],
            score: 1.0,
            satisfied: true,
            reason: String::new(),
            target_candidates: vec![(7, 1.0)],
            anchor_candidates: vec![],
            anchors: vec![],
            reasoner: "offline".into(),
        }
    }

    /// Each query scored against the target's box in its session, recorded one by one, and the sessions
    /// pooled by `merge` as the records add up: the unit cube answered exactly (IoU 1), half a cube off
    /// (IoU 1/3: a hit at 0.25, not at 0.5) and not at all (a miss, counted as failed).
    #[test]
    fn sessions_pool_into_the_scores_their_records_give() {
        let scene = SceneGroundTruth {
            room_min: [0.0; 3],
            room_max: [4.0; 3],
            objects: vec![GtObject {
                id: 1,
                name: "box_1".into(),
                category: "box".into(),
                role: GtRole::Ordinary,
                aabb_min: [0.0; 3],
                aabb_max: [1.0; 3],
                parent: None,
                relation: None,
                sessions: vec!["a".into(), "b".into()],
                shape: None,
                color: None,
                color2: None,
                size: None,
                states: vec![],
            }],
            sessions: vec![],
        };
        let queries =
            [query(1, "a", "category"), query(2, "a", "near"), query(3, "a", "near"), query(4, "b", "category")];
        let offsets = HashMap::from([(1, Some(0.0)), (2, Some(0.5)), (3, None), (4, Some(0.0))]);
        let answer = |q: &GtQuery| offsets[&q.id].map(answer_at).ok_or_else(|| "no candidate".to_string());
        let a = score_queries_with(&scene, &queries, "a", answer);
        let b = score_queries_with(&scene, &queries, "b", answer);
        let ious: Vec<f32> = a.records.iter().map(|r| r.iou).collect();
        assert!((ious[0] - 1.0).abs() < 1e-6 && (ious[1] - 1.0 / 3.0).abs() < 1e-6 && ious[2] == 0.0, "{ious:?}");
        assert_eq!(
            a.records.iter().map(|r| (r.hit25, r.hit50)).collect::<Vec<_>>(),
            [(true, true), (true, false), (false, false)]
        );
        assert_eq!(a.records[2].error.as_deref(), Some("no candidate"));
        assert!(a.records[2].answer.is_none());
        assert_eq!(a.records[0].target_name, "box_1");
        assert_eq!(a.groups[""], (3, 2, 1));
        assert_eq!(a.groups["kind.near"], (2, 1, 0));
        let mut all = a.clone();
        all.merge(&b);
        assert_eq!(all.groups[""], (4, 3, 2));
        assert_eq!(all.groups["kind.category"], (2, 2, 2));
        assert_eq!(all.groups["kind.near"], (2, 1, 0));
        assert_eq!(all.failed, 1);
        assert_eq!(all.latencies_ms.len(), 4);
        let mut m = Metrics::default();
        all.write(&mut m, "grounding_all");
        assert_eq!(m.get_f64("grounding_all.acc50"), Some(0.5));
        assert_eq!(m.get_f64("grounding_all.kind.category.acc50"), Some(1.0));
    }
}
