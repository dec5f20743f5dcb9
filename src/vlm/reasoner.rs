//! The VLM reasoner of the 3D Gaussian Mind (paper Sec. III-F, the final step): the query, the serialized
//! scene graph, the Target and Anchor candidate sets with their captions and, by `inputs`, the annotated
//! RoI views or the Target candidates' best views go to the VLM, which names one Target candidate as
//! strict JSON `{"node": <id>, "reason": "<one sentence>"}`. An answer that is not that is asked for again
//! (`vlm.json_retries` times), then the offline reasoner's answer stands, with a warning.

use std::sync::Arc;

use dgsg_components::image::ColorImage;
use dgsg_systems::mind::{Answer, MindNode};

use super::reply::{ask_until_read, reply_object, unread_why};
use super::{ChatMessage, ChatRole, ContentPart, VlmClient};

/// What the VLM is shown besides text (the paper's input ablation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum VlmInputs {
    /// The graph and the candidates as text only.
    Text,
    /// Each Target candidate's best view (the map rendered at it, labelled).
    BestView,
    /// Algorithm S1's relation-aware views.
    Roi,
}

impl From<dgsg_components::config::VlmInputsKind> for VlmInputs {
    fn from(kind: dgsg_components::config::VlmInputsKind) -> Self {
        use dgsg_components::config::VlmInputsKind;
        match kind {
            VlmInputsKind::Text => Self::Text,
            VlmInputsKind::BestView => Self::BestView,
            VlmInputsKind::Roi => Self::Roi,
        }
    }
}

impl VlmInputs {
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "text" => Some(Self::Text),
            "bestview" | "best_view" => Some(Self::BestView),
            "roi" => Some(Self::Roi),
            _ => None,
        }
    }
}

const SYSTEM_PROMPT: &str = "You find the one object of a 3D indoor scene that a query refers to. You get the \
query, the scene graph as JSON (every node with its id, category, caption, role, box centre and size in metres \
with z up, parent and relation), the Target candidates and the Anchor candidates that retrieval found for the \
query's phrases, and possibly images of the scene in which Target candidates are labelled with red ids and \
Anchor candidates with blue ids. Decide which Target candidate the query means, using the spatial relation, \
sizes and the images. Reply with only a JSON object {\"node\": <the id of one Target candidate>, \"reason\": \
\"<one sentence>\"} and nothing else.";

/// The reasoner's verdict.
#[derive(Clone, Debug, PartialEq)]
pub struct Reasoned {
    pub node: u32,
    pub reason: String,
    /// `vlm:<model>`, or `offline (fallback)` when the VLM gave no usable answer.
    pub source: String,
}

/// The VLM reasoner over one endpoint.
pub struct VlmReasoner {
    client: VlmClient,
    json_retries: u32,
}

impl VlmReasoner {
    pub fn new(client: VlmClient, json_retries: u32) -> Self {
        Self { client, json_retries }
    }

    /// Asks the VLM which of `offline`'s Target candidates the query means; `images` are (Target
    /// candidate, its view), shown in that order. Falls back to `offline`'s node.
    pub fn reason(
        &self,
        nodes: &[MindNode],
        graph_json: &str,
        offline: &Answer,
        images: &[(u32, ColorImage)],
    ) -> Reasoned {
        let allowed: Vec<u32> = offline.target_candidates.iter().map(|c| c.0).collect();
        let mut parts = vec![ContentPart::Text(request_text(nodes, graph_json, offline))];
        for (target, image) in images {
            parts.push(ContentPart::Text(format!("View of Target candidate {target}:")));
            parts.push(ContentPart::Image(Arc::new(image.clone())));
        }
        let messages = vec![ChatMessage::system(SYSTEM_PROMPT), ChatMessage::new(ChatRole::User, parts)];
        let format = format!(
            "Reply with only the JSON object {{\"node\": <one of {allowed:?}>, \"reason\": \"<one sentence>\"}} and \
             nothing else."
        );
        let read = |answer: &str| parse_answer(answer, &allowed);
        let why = match ask_until_read(&self.client, messages, self.json_retries, None, &format, read) {
            Ok((node, reason)) => return Reasoned { node, reason, source: format!("vlm:{}", self.client.model()) },
            Err(unread) => unread_why(unread),
        };
        tracing::warn!(query = %offline.query, "VLM reasoning unavailable, using the offline answer: {why}");
        Reasoned { node: offline.node, reason: offline.reason.clone(), source: "offline (fallback)".into() }
    }
}

/// The query, the graph and the candidate sets with captions, as the request's text.
fn request_text(nodes: &[MindNode], graph_json: &str, offline: &Answer) -> String {
    let describe = |(id, score): &(u32, f32)| {
        let n = nodes.iter().find(|n| n.id == *id);
        let (category, caption) = n.map_or(("?", ""), |n| (n.category.as_str(), n.caption.as_str()));
        format!("  - node {id} ({category}, similarity {score:.2}): {caption}")
    };
    let mut text =
        format!("Query: {}\n\nTarget phrase \"{}\"; Target candidates:\n", offline.query, offline.parsed.target);
    for c in &offline.target_candidates {
        text.push_str(&describe(c));
        text.push('\n');
    }
    for (phrase, set) in offline.parsed.anchors.iter().zip(&offline.anchor_candidates) {
        text.push_str(&format!("Anchor phrase \"{phrase}\"; Anchor candidates:\n"));
        for c in set {
            text.push_str(&describe(c));
            text.push('\n');
        }
    }
    text.push_str(&format!("\nScene graph:\n{graph_json}\n"));
    text
}

/// Reads `{"node": <id>, "reason": "…"}`, alone or in one ```json fence; the node must be one of
/// `allowed`. The error completes the sentence "the reply …".
pub fn parse_answer(answer: &str, allowed: &[u32]) -> Result<(u32, String), String> {
    let object = reply_object(answer)?;
    let node = object.get("node").ok_or("has no \"node\" field")?;
    let node = node
        .as_u64()
        .or_else(|| node.as_str().and_then(|s| s.trim().trim_start_matches('#').parse().ok()))
        .and_then(|n| u32::try_from(n).ok())
        .ok_or("has a \"node\" that is not a node id")?;
    if !allowed.contains(&node) {
        return Err(format!("names node {node}, which is not one of the Target candidates {allowed:?}"));
    }
    let reason = object.get("reason").and_then(|r| r.as_str()).unwrap_or("").to_string();
    Ok((node, reason))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn answers_are_read_strictly() {
        assert_eq!(parse_answer(r#"{"node": 4, "reason": "on the table"}"#, &[3, 4]), Ok((4, "on the table".into())));
        assert_eq!(parse_answer("```json\n{\"node\": \"#3\"}\n```", &[3, 4]).map(|a| a.0), Ok(3));
        assert!(parse_answer("node 4", &[4]).unwrap_err().contains("not a JSON object"));
        assert!(parse_answer(r#"{"id": 4}"#, &[4]).unwrap_err().contains("no \"node\""));
        assert!(parse_answer(r#"{"node": 9}"#, &[3, 4]).unwrap_err().contains("not one of the Target candidates"));
        assert!(parse_answer(r#"[4]"#, &[4]).unwrap_err().contains("not an object"));
    }
}
