//! The VLM parser of the 3D Gaussian Mind (paper Sec. III-F, the first step; the supplement's Prompt 2):
//! the query → the Target phrase and the Anchor phrase(s) as strict JSON, `{"Target": "chair", "Anchor":
//! "wooden table"}` with a string for one Anchor, a list for several and `""` for none. A reply that is
//! not that is asked for again (`vlm.json_retries` times), then the offline parse stands, with a warning.
//!
//! The prompt asks for the phrases only, as the paper's does; the relation and the superlative, which the
//! offline reasoner needs, are read from the query's words ([`parse::modifiers`]), or taken from the
//! offline parse when it read the query too.

use dgsg_systems::mind::parse::{self, ParseError, ParsedQuery, SpatialRelation};

use super::reply::{ask_until_read, reply_object, unread_why};
use super::{ChatMessage, VlmClient};

/// The paper's parse prompt, its task and examples; the query follows it.
const PARSE_PROMPT: &str = "You are an assistant designed to identify relationships between objects in a scene. \
Determine the Target, the object being located, and the Anchor(s), the reference object(s) providing spatial or \
contextual information.\n\nExamples.\nQuery: Find the chair that is next to the wooden table.\nOutput: \
{\"Target\": \"chair\", \"Anchor\": \"wooden table\"}\nQuery: The largest table in the room.\nOutput: \
{\"Target\": \"table\", \"Anchor\": \"\"}\nQuery: The office chair that is between the desk and the sofa.\n\
Output: {\"Target\": \"office chair\", \"Anchor\": [\"desk\", \"sofa\"]}\n\nReturn exactly one JSON object. Use a \
string for one Anchor, a list for multiple Anchors, and an empty string when no Anchor is present.\n\nQuery: ";

/// A parse and who made it.
#[derive(Clone, Debug, PartialEq)]
pub struct VlmParsed {
    pub parsed: ParsedQuery,
    /// `vlm:<model>`, or `offline (fallback)` when the VLM gave no usable parse.
    pub source: String,
}

#[derive(Debug, thiserror::Error)]
pub enum VlmParseError {
    /// The VLM gave no usable parse and the offline parser cannot read the query either.
    #[error("the VLM gave no usable parse ({why}) and the offline parser failed: {offline}")]
    Unparsed { why: String, offline: ParseError },
}

/// The VLM parser over one endpoint.
pub struct VlmParser {
    client: VlmClient,
    json_retries: u32,
}

impl VlmParser {
    pub fn new(client: VlmClient, json_retries: u32) -> Self {
        Self { client, json_retries }
    }

    /// Parses `query` through the VLM; falls back to the offline parse.
    pub fn parse(&self, query: &str) -> Result<VlmParsed, VlmParseError> {
        let messages = vec![ChatMessage::user(format!("{PARSE_PROMPT}{query}"))];
        let format = "Return exactly one JSON object {\"Target\": \"<phrase>\", \"Anchor\": \"<phrase>\" or \
                      [\"<phrase>\", …] or \"\"} and nothing else.";
        let why = match ask_until_read(&self.client, messages, self.json_retries, None, format, parse_phrases) {
            Ok((target, anchors)) => {
                let parsed = combine(query, target, anchors);
                return Ok(VlmParsed { parsed, source: format!("vlm:{}", self.client.model()) });
            }
            Err(unread) => unread_why(unread),
        };
        match parse::parse(query) {
            Ok(parsed) => {
                tracing::warn!(%query, "VLM parse unavailable, using the offline parse: {why}");
                Ok(VlmParsed { parsed, source: "offline (fallback)".into() })
            }
            Err(offline) => Err(VlmParseError::Unparsed { why, offline }),
        }
    }
}

/// The VLM's phrases with the relation and superlative of the query's words. Phrases are cleaned as the
/// offline parser's ([`parse::clean_phrase`]), so that both retrieve alike; a superlative the VLM left in
/// the Target phrase ("largest table") is taken out of it.
fn combine(query: &str, target: String, anchors: Vec<String>) -> ParsedQuery {
    let (mut relation, superlative, rank) = parse::modifiers(query);
    let offline = parse::parse(query).ok();
    let clean = parse::clean_phrase;
    let mut target = clean(&target);
    if superlative.is_some() {
        // The offline parse's Target has the superlative word removed; so must the VLM's.
        if let Some(off) = offline.as_ref().filter(|o| target.ends_with(&o.target)) {
            target = off.target.clone();
        }
    }
    let anchors: Vec<String> = anchors.iter().map(|a| clean(a)).filter(|a| !a.is_empty()).collect();
    if anchors.is_empty() {
        relation = SpatialRelation::None;
    }
    // "between the two armchairs": one Anchor phrase for both anchors.
    let two_of_one = relation == SpatialRelation::Between && anchors.len() == 1;
    let anchors = if two_of_one { anchors.iter().map(|a| parse::singular_phrase(a)).collect() } else { anchors };
    ParsedQuery { target, anchors, relation, superlative, rank, two_of_one }
}

/// Reads `{"Target": "…", "Anchor": "…" | ["…", …] | ""}`, alone or in one ```json fence. The error
/// completes the sentence "the reply …".
pub fn parse_phrases(answer: &str) -> Result<(String, Vec<String>), String> {
    let object = reply_object(answer)?;
    let field = |name: &str| object.iter().find(|(k, _)| k.eq_ignore_ascii_case(name)).map(|(_, v)| v);
    let target = field("target")
        .ok_or("has no \"Target\" field")?
        .as_str()
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .ok_or("has a \"Target\" that is not a non-empty string")?
        .to_string();
    let anchors = match field("anchor").or_else(|| field("anchors")) {
        None | Some(serde_json::Value::Null) => Vec::new(),
        Some(serde_json::Value::String(s)) => {
            if s.trim().is_empty() {
                Vec::new()
            } else {
                vec![s.trim().to_string()]
            }
        }
        Some(serde_json::Value::Array(items)) => {
            let mut anchors = Vec::with_capacity(items.len());
            for item in items {
                let s = item.as_str().ok_or("has an \"Anchor\" list with an entry that is not a string")?;
                if !s.trim().is_empty() {
                    anchors.push(s.trim().to_string());
                }
            }
            anchors
        }
        Some(_) => return Err("has an \"Anchor\" that is neither a string nor a list of strings".into()),
    };
    Ok((target, anchors))
}

#[cfg(test)]
mod tests {
    use super::*;
    use dgsg_systems::mind::parse::Superlative;

    #[test]
    fn phrases_are_read_strictly() {
        assert_eq!(
            parse_phrases(r#"{"Target": "chair", "Anchor": "wooden table"}"#),
            Ok(("chair".into(), vec!["wooden table".into()]))
        );
        assert_eq!(
            parse_phrases("```json\n{\"Target\": \"table\", \"Anchor\": \"\"}\n```"),
            Ok(("table".into(), vec![]))
        );
        assert_eq!(
            parse_phrases(r#"{"target": "office chair", "anchor": ["desk", "sofa"]}"#).map(|p| p.1),
            Ok(vec!["desk".to_string(), "sofa".to_string()])
        );
        assert!(parse_phrases("The target is the chair.").unwrap_err().contains("not a JSON object"));
        assert!(parse_phrases(r#"{"Anchor": "desk"}"#).unwrap_err().contains("no \"Target\""));
        assert!(parse_phrases(r#"{"Target": ""}"#).unwrap_err().contains("non-empty"));
        assert!(parse_phrases(r#"{"Target": "mug", "Anchor": 3}"#).unwrap_err().contains("neither"));
    }

    #[test]
    fn the_relation_and_superlative_come_from_the_query() {
        let q =
            combine("Find the chair that is next to the wooden table.", "chair".into(), vec!["wooden table".into()]);
        assert_eq!(
            (q.target.as_str(), q.relation, q.anchors.clone()),
            ("chair", SpatialRelation::NextTo, vec!["wooden table".to_string()])
        );
        let q = combine("The largest table in the room.", "largest table".into(), vec![]);
        assert_eq!(
            (q.target.as_str(), q.relation, q.superlative),
            ("table", SpatialRelation::None, Some(Superlative::Largest))
        );
        let q = combine("the side table between the two armchairs", "side table".into(), vec!["armchairs".into()]);
        assert_eq!((q.anchors.clone(), q.two_of_one), (vec!["armchair".to_string()], true));
        let q = combine(
            "the cushion between the sofa and the lamp",
            "The cushion".into(),
            vec!["sofa".into(), "lamp".into()],
        );
        assert_eq!((q.target.as_str(), q.relation, q.two_of_one), ("cushion", SpatialRelation::Between, false));
    }
}
