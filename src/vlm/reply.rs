//! Reading a model's JSON reply, shared by the captioner, the parser and the reasoner: the object alone or
//! in one ```` ```json ```` fence, and the re-ask when a reply is not what was asked for.

use std::time::Instant;

use serde_json::{Map, Value};

use super::{ChatMessage, VlmClient, VlmError};

/// The JSON object a reply holds, alone or in one ```` ```json ```` fence. The error completes the
/// sentence "the reply …", so it can be told back to the model.
pub fn reply_object(answer: &str) -> Result<Map<String, Value>, String> {
    let json = unfence(answer.trim())?;
    let value: Value = serde_json::from_str(json).map_err(|_| "is not a JSON object".to_string())?;
    match value {
        Value::Object(object) => Ok(object),
        _ => Err("is JSON but not an object".into()),
    }
}

/// The inside of a single ```json fence, or the text itself when it is not fenced.
fn unfence(text: &str) -> Result<&str, String> {
    let Some(rest) = text.strip_prefix("```") else {
        return Ok(text);
    };
    let (info, body) = rest.split_once('\n').ok_or("has an unterminated code fence")?;
    if !info.trim().eq_ignore_ascii_case("json") {
        return Err("has a code fence that is not ```json".into());
    }
    let inner = body.trim_end().strip_suffix("```").ok_or("has an unterminated code fence or text after it")?;
    if inner.contains("```") {
        return Err("has more than one code fence".into());
    }
    Ok(inner.trim())
}

/// Why [`ask_until_read`] got nothing usable.
#[derive(Debug)]
pub enum Unread {
    /// A request failed (after the client's own retries).
    Request(VlmError),
    /// Every reply was unusable; the last one and what was wrong with it.
    Reply { attempts: u32, problem: String, reply: String },
}

/// Why nothing usable came, for a fallback's warning: "the request failed: …" or "attempt N: the reply …".
pub fn unread_why(unread: Unread) -> String {
    match unread {
        Unread::Request(e) => format!("the request failed: {e}"),
        Unread::Reply { attempts, problem, .. } => format!("attempt {attempts}: the reply {problem}"),
    }
}

/// Sends `messages` until `read` accepts a reply: after an unusable one, the reply and "That reply could
/// not be used: it <problem>. <format>" go back to the model, `json_retries` more times at most.
pub fn ask_until_read<T>(
    client: &VlmClient,
    mut messages: Vec<ChatMessage>,
    json_retries: u32,
    deadline: Option<Instant>,
    format: &str,
    read: impl Fn(&str) -> Result<T, String>,
) -> Result<T, Unread> {
    let attempts = json_retries.saturating_add(1);
    let mut attempt = 1;
    loop {
        let reply = client.chat_until(&messages, deadline).map_err(Unread::Request)?;
        let problem = match read(&reply) {
            Ok(read) => return Ok(read),
            Err(problem) => problem,
        };
        if attempt >= attempts {
            return Err(Unread::Reply { attempts, problem, reply });
        }
        tracing::debug!(attempt, "VLM reply unusable ({problem}), asking again");
        messages.push(ChatMessage::assistant(reply));
        messages.push(ChatMessage::user(format!("That reply could not be used: it {problem}. {format}")));
        attempt += 1;
    }
}

/// A model's text quoted in a message: one line, bounded.
pub fn short(text: &str) -> String {
    const CHARS: usize = 120;
    let one_line = text.split_whitespace().collect::<Vec<_>>().join(" ");
    match one_line.char_indices().nth(CHARS) {
        Some((cut, _)) => format!("{}…", &one_line[..cut]),
        None => one_line,
    }
}
