//! The VLM captioner: a caption from the masked best view, then a category and role as JSON.

use std::sync::Arc;
use std::time::Instant;

use dgsg_components::backend::{BackendError, CaptionRequest, Captioner, Description};
use dgsg_components::graph::Role;
use serde_json::Value;

use super::client::{ChatMessage, ChatRole, ContentPart, VlmClient};
use super::reply::{Unread, ask_until_read, reply_object, short};

/// What a fallback description's `source` says.
/// The source of a description that fell back to the offline captioner.
pub use dgsg_systems::graph::FALLBACK_SOURCE;

const CAPTION_SYSTEM_PROMPT: &str = "\
You write object descriptions for the scene graph of a 3D-scanned indoor room. \
You see one object of the room; every pixel outside the object's segmentation mask is black. \
Describe that main, unmasked object in one or two sentences of fine-grained physical detail: \
its colours, its material, its shape and any distinctive parts (legs, handles, drawers, patterns, text). \
Describe only the object itself, not the black background, the mask, the image or the camera. \
Reply with the description alone.";

const CAPTION_TEXT_ONLY_SYSTEM_PROMPT: &str = "\
You write object descriptions for the scene graph of a 3D-scanned indoor room. \
No picture of the object is available, only what the 3D map measured about it. \
From those measurements write one or two sentences describing the object physically: \
its likely colour, material, shape and distinctive parts. \
Stay consistent with the measurements and do not invent specific details they cannot support. \
Reply with the description alone.";

const CATEGORY_SYSTEM_PROMPT: &str = "\
You organise the objects of an indoor room into a scene graph. \
Given the description of one object, name its category with a short, concrete noun phrase \
(such as \"office chair\" or \"ceramic mug\") and give it exactly one functional role:\n\
- asset: large furniture standing on the floor that supports people or objects or stores things: \
chairs, tables, cabinets, sofas, beds. Parts of furniture, small containers, lamps, vases and \
decorations are never assets.\n\
- standalone: an object or fixture rooted in the room by itself rather than resting on furniture: \
hung from the ceiling, built into or mounted on a wall, or placed on its own without being an asset, \
such as ceiling lights, wall pictures, stools and trash bins.\n\
- ordinary: everything else, typically small movable things that rest on or in an asset.\n\
Reply with exactly one JSON object and no other text: \
{\"category\": \"<noun phrase>\", \"role\": \"asset\" | \"standalone\" | \"ordinary\"}";

/// A [`Captioner`] backed by an OpenAI-compatible VLM; any failure falls back per node to `fallback`.
pub struct VlmCaptioner {
    client: VlmClient,
    json_retries: u32,
    fallback: Box<dyn Captioner>,
    name: String,
}

impl std::fmt::Debug for VlmCaptioner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VlmCaptioner")
            .field("client", &self.client)
            .field("json_retries", &self.json_retries)
            .field("fallback", &self.fallback.name())
            .finish()
    }
}

impl VlmCaptioner {
    /// `json_retries`: further attempts at the category/role step when the answer is not the JSON asked for.
    pub fn new(client: VlmClient, json_retries: u32, fallback: Box<dyn Captioner>) -> VlmCaptioner {
        let name = format!("vlm:{}", client.model());
        VlmCaptioner { client, json_retries, fallback, name }
    }

    fn caption(&self, request: &CaptionRequest, deadline: Option<Instant>) -> Result<String, String> {
        let messages = match request.masked_view {
            Some(view) => vec![
                ChatMessage::system(CAPTION_SYSTEM_PROMPT),
                ChatMessage::new(
                    ChatRole::User,
                    vec![
                        ContentPart::Image(Arc::new(view.clone())),
                        ContentPart::Text("Describe the main object in this image.".into()),
                    ],
                ),
            ],
            None => {
                vec![ChatMessage::system(CAPTION_TEXT_ONLY_SYSTEM_PROMPT), ChatMessage::user(measurements(request))]
            }
        };
        let answer =
            self.client.chat_until(&messages, deadline).map_err(|e| format!("the caption request failed: {e}"))?;
        let caption = answer.split_whitespace().collect::<Vec<_>>().join(" ");
        if caption.is_empty() {
            return Err("the caption answer was empty".into());
        }
        Ok(caption)
    }

    fn category_and_role(
        &self,
        request: &CaptionRequest,
        caption: &str,
        deadline: Option<Instant>,
    ) -> Result<(String, Role), String> {
        let hint = match request.perceived_category {
            Some(category) => format!(
                "Perception labelled it \"{category}\"; use that as a hint only, it may be wrong or too generic."
            ),
            None => "Perception gave it no category.".into(),
        };
        let messages = vec![
            ChatMessage::system(CATEGORY_SYSTEM_PROMPT),
            ChatMessage::user(format!("Object description: {caption}\n{hint}")),
        ];
        let format = "Reply with only the JSON object {\"category\": \"<noun phrase>\", \"role\": \"asset\" | \
                      \"standalone\" | \"ordinary\"} and nothing else.";
        ask_until_read(&self.client, messages, self.json_retries, deadline, format, parse_category_role).map_err(
            |unread| match unread {
                Unread::Request(e) => format!("the category/role request failed: {e}"),
                Unread::Reply { attempts, problem, reply } => format!(
                    "no usable category/role answer in {attempts} attempt(s), the last {problem}: {}",
                    short(&reply)
                ),
            },
        )
    }

    fn fall_back(&self, request: &CaptionRequest, why: &str) -> Result<Description, BackendError> {
        tracing::warn!(
            instance = request.instance_id,
            captioner = %self.name,
            fallback = self.fallback.name(),
            "VLM description unavailable, using the fallback's: {why}"
        );
        let mut description = self.fallback.describe(request)?;
        description.source = FALLBACK_SOURCE.into();
        Ok(description)
    }
}

impl Captioner for VlmCaptioner {
    fn name(&self) -> &str {
        &self.name
    }

    fn describe(&self, request: &CaptionRequest) -> Result<Description, BackendError> {
        self.describe_within(request, None)
    }

    fn describe_until(&self, request: &CaptionRequest, deadline: Instant) -> Result<Description, BackendError> {
        self.describe_within(request, Some(deadline))
    }
}

impl VlmCaptioner {
    /// Both requests, bounded by `deadline`. A failure once the deadline has passed is the pass's, not this
    /// node's: it is returned as an error for the pass to count (one warning for all such nodes), not
    /// warned about here.
    fn describe_within(
        &self,
        request: &CaptionRequest,
        deadline: Option<Instant>,
    ) -> Result<Description, BackendError> {
        let described = self
            .caption(request, deadline)
            .and_then(|caption| self.category_and_role(request, &caption, deadline).map(|cr| (caption, cr)));
        match described {
            Ok((caption, (category, role))) => Ok(Description { caption, category, role, source: self.name.clone() }),
            Err(why) if deadline.is_some_and(|d| Instant::now() >= d) => {
                Err(BackendError::Failed { backend: self.name.clone(), message: format!("deadline passed: {why}") })
            }
            Err(why) => self.fall_back(request, &why),
        }
    }
}

/// What the map knows about a node without a view, as the text of the caption request.
fn measurements(request: &CaptionRequest) -> String {
    let category = request.perceived_category.unwrap_or("unknown");
    let [r, g, b] = request.color.map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8);
    let [x, y, z] = request.size;
    format!(
        "Perceived category: {category}.\n\
         Colour of its surface as observed: sRGB ({r}, {g}, {b}), #{r:02x}{g:02x}{b:02x}.\n\
         Bounding box: {x:.2} m × {y:.2} m × {z:.2} m (x × y × z).\n\
         Describe this object."
    )
}

/// Reads `{"category": "...", "role": "..."}`, alone or in one ```json fence. The error completes the
/// sentence "the reply …", so it can be told back to the model.
pub fn parse_category_role(answer: &str) -> Result<(String, Role), String> {
    let object = reply_object(answer)?;
    let category = match object.get("category") {
        None => return Err("has no \"category\" key".into()),
        Some(Value::String(category)) => category.split_whitespace().collect::<Vec<_>>().join(" "),
        Some(_) => return Err("has a \"category\" that is not a string".into()),
    };
    if category.is_empty() {
        return Err("has an empty \"category\"".into());
    }
    let role = match object.get("role") {
        None => return Err("has no \"role\" key".into()),
        Some(Value::String(role)) => Role::from_name(role)
            .ok_or_else(|| format!("has role \"{}\", not asset, standalone or ordinary", short(role)))?,
        Some(_) => return Err("has a \"role\" that is not a string".into()),
    };
    Ok((category, role))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_bare_and_fenced_objects() {
        let expected = Ok(("wooden chair".to_string(), Role::Asset));
        assert_eq!(parse_category_role(r#"{"category": "wooden chair", "role": "asset"}"#), expected);
        assert_eq!(
            parse_category_role("```json\n{\"category\": \"wooden chair\", \"role\": \"Asset\"}\n```"),
            expected
        );
        assert_eq!(parse_category_role("  {\"role\":\"asset\",\"category\":\" wooden  chair \"}\n"), expected);
    }

    #[test]
    fn rejects_what_is_not_exactly_the_object() {
        for answer in [
            "Sure! {\"category\": \"mug\", \"role\": \"ordinary\"}",
            "{\"category\": \"mug\", \"role\": \"ordinary\"} Hope this helps.",
            "```\n{\"category\": \"mug\", \"role\": \"ordinary\"}\n```",
            "```json\n{\"category\": \"mug\", \"role\": \"ordinary\"}",
            "```json\n{\"category\": \"mug\", \"role\": \"ordinary\"}\n```\n```json\n{}\n```",
            "{\"category\": \"mug\"}",
            "{\"role\": \"ordinary\"}",
            "{\"category\": \"  \", \"role\": \"ordinary\"}",
            "{\"category\": \"mug\", \"role\": \"small object\"}",
            "{\"category\": 3, \"role\": \"ordinary\"}",
            "[{\"category\": \"mug\", \"role\": \"ordinary\"}]",
            "",
        ] {
            assert!(parse_category_role(answer).is_err(), "accepted {answer:?}");
        }
    }
}
