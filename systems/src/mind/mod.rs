//! The 3D Gaussian Mind (paper Sec. III-F): visual grounding of a language query on the scene graph.
//!
//! parse ([`parse`]: Target, Anchors, relation) → retrieve ([`retrieve`]: each phrase's candidates by the
//! text feature against the nodes' fused instance features) → reason ([`reason`]: the relation over the
//! candidates' boxes and parents, offline). The nodes are a plain snapshot ([`MindNode`]) taken from the
//! world or read from a run's `graph.json` and `instances.json`, so that a live run and `dgsg query` answer
//! through the same code.
//!
//! [`lookatfit`] and [`roi`] make Algorithm S1's relation-aware views: one per Target candidate, the map
//! rendered there with the Target's id in red and the Anchors' in blue. The offline reasoner does not read
//! them; they are what the VLM reasoner (the binary's `vlm` module, beside the VLM parser) is shown.

pub mod live;
pub mod lookatfit;
pub mod parse;
pub mod reason;
pub mod retrieve;
pub mod roi;

use dgsg_components::backend::{BackendError, TextEncoder};
pub use dgsg_components::graph::Relation;
use glam::Vec3;
use serde::{Deserialize, Serialize};

/// A scene-graph node as grounding reads it.
#[derive(Clone, Debug, PartialEq)]
pub struct MindNode {
    /// The instance id (graph.json's node id).
    pub id: u32,
    pub category: String,
    pub caption: String,
    /// Box centre and extent, metres, world frame (Z up).
    pub center: Vec3,
    pub size: Vec3,
    pub parent: Option<u32>,
    pub relation: Option<Relation>,
    /// The best view's camera pose (camera-to-world), when the node has one.
    pub view: Option<glam::Affine3A>,
    /// The fused instance feature (the text encoder's space).
    pub feature: Vec<f32>,
}

impl MindNode {
    /// A node with only a box (tests, and maps without features).
    pub fn at(id: u32, category: &str, center: Vec3, size: Vec3) -> Self {
        Self {
            id,
            category: category.to_string(),
            caption: String::new(),
            center,
            size,
            parent: None,
            relation: None,
            view: None,
            feature: Vec::new(),
        }
    }

    /// The best view's camera centre.
    pub fn view_position(&self) -> Option<Vec3> {
        self.view.map(|v| Vec3::from(v.translation))
    }

    /// The box's corners, min and max.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        (self.center - self.size / 2.0, self.center + self.size / 2.0)
    }
}

/// A grounded query.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Answer {
    pub query: String,
    pub parsed: parse::ParsedQuery,
    /// The chosen node.
    pub node: u32,
    pub category: String,
    pub caption: String,
    pub center: [f32; 3],
    pub size: [f32; 3],
    /// Its retrieval score times its anchors'.
    pub score: f32,
    /// Whether the relation held for the answer.
    pub satisfied: bool,
    pub reason: String,
    /// The candidates of the Target and of each Anchor: (node, score), best first.
    pub target_candidates: Vec<(u32, f32)>,
    pub anchor_candidates: Vec<Vec<(u32, f32)>>,
    pub anchors: Vec<u32>,
    /// Who chose the node: `offline`, `vlm:<model>`, or `offline (fallback)` when the VLM gave no answer.
    pub reasoner: String,
}

impl Answer {
    /// The same query answered with another of the nodes (a VLM reasoner's choice).
    pub fn choose(&mut self, node: &MindNode, reason: String, reasoner: String) {
        self.node = node.id;
        self.category = node.category.clone();
        self.caption = node.caption.clone();
        self.center = node.center.to_array();
        self.size = node.size.to_array();
        self.reason = reason;
        self.reasoner = reasoner;
    }
}

#[derive(Debug, thiserror::Error)]
pub enum GroundError {
    #[error(transparent)]
    Parse(#[from] parse::ParseError),
    #[error("the text encoder failed on the query: {0}")]
    Encoder(#[from] BackendError),
    #[error("no node of the graph is like `{0}`")]
    NoCandidate(String),
    #[error("no node of the graph is like the anchor `{0}`")]
    NoAnchor(String),
    /// A parser other than the offline one (the VLM's) could not read the query.
    #[error("{0}")]
    Unparsed(String),
}

/// Grounds `query` on `nodes` with the offline parser and reasoner.
pub fn ground(query: &str, nodes: &[MindNode], encoder: &dyn TextEncoder) -> Result<Answer, GroundError> {
    ground_parsed(query, parse::parse(query)?, nodes, encoder)
}

/// Grounds `query`, already parsed (by the offline parser or a VLM's), with the offline reasoner.
pub fn ground_parsed(
    query: &str,
    parsed: parse::ParsedQuery,
    nodes: &[MindNode],
    encoder: &dyn TextEncoder,
) -> Result<Answer, GroundError> {
    let (targets, target_phrase) = retrieve::candidates(&parsed.target, nodes, encoder)?;
    if targets.is_empty() {
        return Err(GroundError::NoCandidate(target_phrase));
    }
    let mut anchor_sets = Vec::with_capacity(parsed.anchors.len());
    for phrase in &parsed.anchors {
        let (found, used) = retrieve::candidates(phrase, nodes, encoder)?;
        if found.is_empty() {
            return Err(GroundError::NoAnchor(used));
        }
        anchor_sets.push(found);
    }
    let decision = reason::decide(&parsed, nodes, &targets, &anchor_sets)
        .ok_or_else(|| GroundError::NoCandidate(target_phrase.clone()))?;
    let node = nodes.iter().find(|n| n.id == decision.node).expect("the reasoner picks among the nodes");
    Ok(Answer {
        query: query.to_string(),
        parsed,
        node: node.id,
        category: node.category.clone(),
        caption: node.caption.clone(),
        center: node.center.to_array(),
        size: node.size.to_array(),
        score: decision.score,
        satisfied: decision.satisfied,
        reason: decision.reason,
        target_candidates: targets,
        anchor_candidates: anchor_sets,
        anchors: decision.anchors,
        reasoner: "offline".into(),
    })
}

/// 3D IoU of two axis-aligned boxes given as (min, max).
pub fn box_iou(a: (Vec3, Vec3), b: (Vec3, Vec3)) -> f32 {
    let lo = a.0.max(b.0);
    let hi = a.1.min(b.1);
    let inter = (hi - lo).max(Vec3::ZERO);
    let inter = inter.x * inter.y * inter.z;
    let vol = |(l, h): (Vec3, Vec3)| {
        let d = (h - l).max(Vec3::ZERO);
        d.x * d.y * d.z
    };
    let union = vol(a) + vol(b) - inter;
    if union <= 0.0 { 0.0 } else { inter / union }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Word-bag features over a fixed vocabulary: enough to test the pipeline without a model.
    struct Words;
    const VOCAB: [&str; 8] = ["mug", "table", "coffee", "sofa", "lamp", "book", "shelf", "chair"];
    impl TextEncoder for Words {
        fn name(&self) -> &str {
            "words"
        }
        fn dim(&self) -> usize {
            VOCAB.len()
        }
        fn encode(&self, text: &str) -> Result<Vec<f32>, BackendError> {
            let v: Vec<f32> = VOCAB.iter().map(|w| text.split(' ').filter(|x| x == w).count() as f32).collect();
            Ok(v)
        }
    }

    fn node(id: u32, category: &str, center: [f32; 3], size: [f32; 3]) -> MindNode {
        MindNode { feature: Words.encode(category).unwrap(), ..MindNode::at(id, category, center.into(), size.into()) }
    }

    fn room() -> Vec<MindNode> {
        let mut nodes = vec![
            node(1, "coffee table", [2.0, 2.0, 0.2], [1.0, 0.6, 0.4]),
            node(2, "sofa", [2.0, 3.2, 0.4], [2.0, 0.9, 0.8]),
            node(3, "lamp", [4.0, 3.2, 0.8], [0.3, 0.3, 1.6]),
            node(4, "mug", [1.8, 2.0, 0.45], [0.08, 0.08, 0.1]),
            node(5, "mug", [4.5, 2.6, 0.07], [0.12, 0.12, 0.14]),
            node(6, "book", [3.0, 3.2, 0.05], [0.2, 0.3, 0.05]),
            node(7, "shelf", [0.2, 0.5, 0.9], [0.4, 0.8, 1.8]),
            node(8, "book", [0.2, 0.5, 1.0], [0.05, 0.2, 0.25]),
        ];
        nodes[3].parent = Some(1);
        nodes[3].relation = Some(Relation::Supported);
        nodes[7].parent = Some(7);
        nodes[7].relation = Some(Relation::Contained);
        nodes
    }

    #[test]
    fn each_relation_picks_the_node_it_describes() {
        let nodes = room();
        let answer = |q: &str| ground(q, &nodes, &Words).unwrap_or_else(|e| panic!("{q}: {e}")).node;
        assert_eq!(answer("the sofa"), 2);
        assert_eq!(answer("the mug on the coffee table"), 4);
        assert_eq!(answer("the largest mug"), 5);
        assert_eq!(answer("the smallest mug"), 4);
        assert_eq!(answer("the book in the shelf"), 8);
        assert_eq!(answer("the book between the sofa and the lamp"), 6);
        assert_eq!(answer("the mug near the lamp"), 5);
        assert_eq!(answer("the book next to the sofa"), 6);
        assert_eq!(answer("the coffee table under the mug"), 1);
        assert_eq!(answer("the tallest book"), 8);
    }

    #[test]
    fn what_cannot_be_grounded_is_an_error() {
        let nodes = room();
        assert!(matches!(ground("the piano", &nodes, &Words), Err(GroundError::NoCandidate(_))));
        assert!(matches!(ground("the mug on the piano", &nodes, &Words), Err(GroundError::NoAnchor(_))));
        assert!(matches!(ground("the", &nodes, &Words), Err(GroundError::Parse(_))));
    }

    #[test]
    fn box_iou_of_known_boxes() {
        let a = (Vec3::ZERO, Vec3::ONE);
        assert!((box_iou(a, a) - 1.0).abs() < 1e-6);
        assert!((box_iou(a, (Vec3::new(0.5, 0.0, 0.0), Vec3::new(1.5, 1.0, 1.0))) - 1.0 / 3.0).abs() < 1e-6);
        assert_eq!(box_iou(a, (Vec3::splat(2.0), Vec3::splat(3.0))), 0.0);
    }
}
