//! Queries during a live run: a plug-in or a test writes a [`GroundingRequest`] message; the Reason stage
//! answers it against the scene graph as it is at that frame, in a [`GroundingResponse`] message.

use bevy_ecs::prelude::*;
use dgsg_components::CurrentFrame;
use dgsg_components::backend::TextEncoderBackend;
use dgsg_components::graph::{GraphNode, GraphParent, NodeOf, ParentRelation};
use dgsg_components::instance::{FusedFeature, InstanceId};

use super::{Answer, MindNode, ground};

/// A query for the Reason stage; `id` is the sender's, echoed in the response.
#[derive(Message, Clone, Debug, PartialEq)]
pub struct GroundingRequest {
    pub id: u64,
    pub text: String,
}

/// The answer to a [`GroundingRequest`], with the frame whose map answered it.
#[derive(Message, Clone, Debug)]
pub struct GroundingResponse {
    pub id: u64,
    pub frame: Option<usize>,
    /// The answer, or why there is none (the query's parse, no candidate, no text encoder).
    pub answer: Result<Answer, String>,
}

/// The graph's nodes as grounding reads them.
pub type NodeItem<'a> = (&'a GraphNode, &'a NodeOf, Option<&'a GraphParent>, Option<&'a ParentRelation>);

/// The world's nodes, from the ECS (the shell's `grounding::nodes_from_world` reads the same through the
/// graph document).
pub fn nodes_of(graph: &Query<NodeItem>, instances: &Query<(&InstanceId, Option<&FusedFeature>)>) -> Vec<MindNode> {
    let id_of_node =
        |node: Entity| graph.get(node).ok().and_then(|(_, of, ..)| instances.get(of.0).ok()).map(|(id, _)| id.0);
    let mut nodes: Vec<MindNode> = graph
        .iter()
        .filter_map(|(node, of, parent, relation)| {
            let (id, feature) = instances.get(of.0).ok()?;
            Some(MindNode {
                id: id.0,
                category: node.category.clone(),
                caption: node.caption.clone(),
                center: (node.aabb_min + node.aabb_max) / 2.0,
                size: node.aabb_max - node.aabb_min,
                parent: parent.and_then(|p| id_of_node(p.0)),
                relation: relation.map(|r| r.0),
                view: node.best_view.map(|v| v.world_from_camera),
                feature: feature.map(|f| f.feature.clone()).unwrap_or_default(),
            })
        })
        .collect();
    nodes.sort_by_key(|n| n.id);
    nodes
}

/// The Reason stage's system: answers this frame's requests.
pub fn answer_queries(
    mut requests: MessageReader<GroundingRequest>,
    mut responses: MessageWriter<GroundingResponse>,
    encoder: Option<Res<TextEncoderBackend>>,
    current: Res<CurrentFrame>,
    graph: Query<NodeItem>,
    instances: Query<(&InstanceId, Option<&FusedFeature>)>,
) {
    let pending: Vec<GroundingRequest> = requests.read().cloned().collect();
    if pending.is_empty() {
        return;
    }
    let nodes = nodes_of(&graph, &instances);
    let frame = current.frame.as_ref().map(|f| f.index);
    for request in pending {
        let answer = match encoder.as_deref() {
            Some(encoder) => ground(&request.text, &nodes, encoder.0.as_ref()).map_err(|e| e.to_string()),
            None => Err("no text encoder is installed, so no query can be grounded".to_string()),
        };
        responses.write(GroundingResponse { id: request.id, frame, answer });
    }
}
