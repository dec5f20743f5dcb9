//! The VLM endpoint: a blocking client of an OpenAI-compatible chat-completions API (vLLM, Ollama,
//! llama.cpp server, a hosted API) and the captioner built on it. Configured by `[vlm]`
//! ([`VlmConfig`](dgsg_components::config::VlmConfig)).
//!
//! # Request
//!
//! [`VlmClient::chat`] sends `POST {base_url}/chat/completions` (a trailing `/` of `base_url` is ignored)
//! with a JSON body of only `model` and `messages`; no `temperature`, `top_p` or token limit, so the
//! model decodes with its own defaults, as in the paper. A message that is a single text part is sent
//! with `content` as a plain string; any other message as an array of parts:
//!
//! ```json
//! {"role": "user", "content": [
//!   {"type": "image_url", "image_url": {"url": "data:image/png;base64,iVBORw0…"}},
//!   {"type": "text", "text": "Describe the main object in this image."}]}
//! ```
//!
//! Images are RGB8 PNGs in base64 data URLs. Each is encoded before anything is sent, and one whose PNG
//! is over `max_image_bytes` fails the call with [`VlmError::ImageTooLarge`] without a request. The
//! answer is `choices[0].message.content` (a string, or an array of text parts, concatenated); any
//! other 2xx body, including an `error` object, is [`VlmError::BadResponse`]. Response bodies over
//! 16 MiB are refused.
//!
//! # Timeouts and retries
//!
//! `timeout_s` bounds each attempt end to end (connect, send, wait, read the body). A timeout, a
//! connection error, HTTP 429 or a 5xx is retried up to `retries` more times, waiting `backoff_ms`
//! before the first retry and doubling the wait for each further one (at most 60 s a wait). Other
//! statuses (4xx, and 3xx: redirects are not followed, a POST must not silently become a GET) fail at
//! once, as do TLS and configuration errors. Every error names the URL and the attempt count; a
//! status error quotes the start of the body (300 characters, on one line).
//!
//! # API key
//!
//! The key is read once, in [`VlmClient::new`], from the environment variable named by `api_key_env`
//! (`DGSG_VLM_API_KEY` by default) and sent as `Authorization: Bearer <key>`. An unset or empty
//! variable sends no Authorization header (local servers need none). The key never enters a log
//! line, an error or `Debug` output: `Debug` is written by hand and prints `<redacted>`, and body
//! excerpts and server messages have the key replaced in case a server echoes it. Credentials in
//! `base_url` (`http://user:password@host/v1`, sent as HTTP Basic authentication) are treated the same
//! way: every URL shown reads `http://<redacted>@host/v1`.
//!
//! # Captioner
//!
//! [`VlmCaptioner`] asks twice per node: a one- or two-sentence physical description from the masked
//! best view (or, without a view, from the perceived category, mean colour and size as text), then a
//! category and a role (asset, standalone or ordinary, with their definitions in the prompt) as one
//! JSON object, `{"category": "...", "role": "..."}`, alone or in one ```` ```json ```` fence. A reply
//! that is not exactly that is asked for again, with the problem and the format, up to `json_retries`
//! more times. When the endpoint fails (after the client's retries) or no usable JSON comes, the
//! node gets the fallback captioner's description with `source` = "offline (fallback)" and a warning
//! naming the instance and the reason.
//!
//! # Deadline
//!
//! The Graph stage describes a session's nodes in one pass bounded by `graph.caption_deadline_s`
//! ([`VlmClient::chat_until`] cuts each attempt's timeout to the time left and waits for no retry past
//! it). Nodes not described by then keep their offline description, marked as a fallback, with one
//! warning naming how many.

mod captioner;
mod client;
mod parser;
mod reasoner;
mod reply;

pub use captioner::{FALLBACK_SOURCE, VlmCaptioner, parse_category_role};
pub use client::{ChatMessage, ChatRole, ContentPart, VlmClient, VlmError, redact_userinfo};
pub use parser::{VlmParseError, VlmParsed, VlmParser, parse_phrases};
pub use reasoner::{Reasoned, VlmInputs, VlmReasoner, parse_answer as parse_reasoner_answer};

use dgsg_components::backend::Captioner;
use dgsg_components::config::CaptionerKind;

/// The captioner `graph.captioner` asks for: the VLM captioner (falling back to `fallback` per node)
/// for "vlm", `fallback` itself otherwise.
pub fn captioner_from_config(
    config: &dgsg_components::Config,
    fallback: Box<dyn Captioner>,
) -> Result<Box<dyn Captioner>, VlmError> {
    if config.graph.captioner != CaptionerKind::Vlm {
        return Ok(fallback);
    }
    let client = VlmClient::new(&config.vlm)?;
    Ok(Box::new(VlmCaptioner::new(client, config.vlm.json_retries, fallback)))
}

/// Installs the captioner `graph.captioner` names into `engine` (nothing for "offline", which the Graph
/// stage runs by default). Returns whether a VLM captioner was installed.
pub fn install_captioner(engine: &mut crate::engine::Engine) -> Result<bool, VlmError> {
    let config = engine.config().clone();
    if config.graph.captioner != CaptionerKind::Vlm {
        return Ok(false);
    }
    let fallback = Box::new(dgsg_systems::graph::offline::OfflineCaptioner::new(&config.graph));
    let captioner = captioner_from_config(&config, fallback)?;
    let url = client::redact_userinfo(&config.vlm.base_url);
    tracing::info!("captions, categories and roles from {} at {url}", captioner.name());
    engine.insert_resource(dgsg_components::backend::CaptionerBackend(captioner));
    Ok(true)
}
