//! The blocking chat-completions client (see the module documentation of [`crate::vlm`]).

use std::fmt;
use std::sync::Arc;
use std::time::{Duration, Instant};

use base64::Engine as _;
use dgsg_components::config::VlmConfig;
use dgsg_components::image::ColorImage;
use serde_json::{Value, json};

/// Longest body excerpt an error carries: enough for a server's error message, short enough for a log line.
const EXCERPT_CHARS: usize = 300;
/// Largest response body read; a chat answer is a few kilobytes, so more means a misconfigured endpoint.
const MAX_RESPONSE_BYTES: u64 = 16 << 20;
/// Longest wait between two attempts, whatever `retries` and `backoff_ms` make of the doubling.
const MAX_BACKOFF: Duration = Duration::from_secs(60);

#[derive(Debug, thiserror::Error)]
pub enum VlmError {
    #[error("vlm config: {field} = {value}: {problem}")]
    Config { field: &'static str, value: String, problem: String },
    #[error("the API key in environment variable {env} cannot be sent in an HTTP header ({problem})")]
    InvalidApiKey { env: String, problem: &'static str },
    #[error("image {index} of the request ({width}×{height}, {pixels} pixels): {problem}")]
    InvalidImage { index: usize, width: u32, height: u32, pixels: usize, problem: String },
    #[error("an image of the request encodes to a {bytes}-byte PNG, over vlm.max_image_bytes = {limit}")]
    ImageTooLarge { bytes: usize, limit: usize },
    #[error("POST {url}: timeout: no complete answer within {timeout_s} s, {attempts} attempt(s)")]
    Timeout { url: String, timeout_s: f64, attempts: u32 },
    #[error("POST {url}: the captioning pass's deadline passed after {attempts} attempt(s), without an answer")]
    DeadlinePassed { url: String, attempts: u32 },
    #[error("POST {url}: HTTP {status} after {attempts} attempt(s): {body_excerpt}")]
    Status { url: String, status: u16, attempts: u32, body_excerpt: String },
    #[error("POST {url}: request failed after {attempts} attempt(s): {message}")]
    Transport { url: String, attempts: u32, message: String },
    #[error(
        "POST {url}: the answer is not a chat-completions response ({problem}), attempt {attempts}: {body_excerpt}"
    )]
    BadResponse { url: String, attempts: u32, problem: String, body_excerpt: String },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ChatRole {
    System,
    User,
    Assistant,
}

impl ChatRole {
    pub fn name(self) -> &'static str {
        match self {
            ChatRole::System => "system",
            ChatRole::User => "user",
            ChatRole::Assistant => "assistant",
        }
    }
}

/// One piece of a message. Images are shared so a conversation can be re-sent (a retry with a reminder)
/// or several messages can show the same view without copying pixels.
#[derive(Clone, Debug, PartialEq)]
pub enum ContentPart {
    Text(String),
    Image(Arc<ColorImage>),
}

#[derive(Clone, Debug, PartialEq)]
pub struct ChatMessage {
    pub role: ChatRole,
    pub parts: Vec<ContentPart>,
}

impl ChatMessage {
    pub fn new(role: ChatRole, parts: Vec<ContentPart>) -> Self {
        Self { role, parts }
    }

    pub fn system(text: impl Into<String>) -> Self {
        Self::new(ChatRole::System, vec![ContentPart::Text(text.into())])
    }

    pub fn user(text: impl Into<String>) -> Self {
        Self::new(ChatRole::User, vec![ContentPart::Text(text.into())])
    }

    pub fn assistant(text: impl Into<String>) -> Self {
        Self::new(ChatRole::Assistant, vec![ContentPart::Text(text.into())])
    }
}

/// A client of one OpenAI-compatible `/chat/completions` endpoint. Cheap to share: `chat` takes `&self`
/// and the connection pool is internal.
pub struct VlmClient {
    agent: ureq::Agent,
    /// Where requests go, credentials included.
    endpoint: String,
    /// `endpoint` with any credentials in it (`http://user:password@host/`) replaced: the URL every message
    /// shows.
    url: String,
    model: String,
    api_key_env: String,
    /// Read once at construction so a key rotated in the environment mid-run cannot mix keys in one run.
    api_key: Option<String>,
    /// The key and the URL's credentials, in every form a server might echo them, removed from messages.
    secrets: Vec<String>,
    timeout_s: f64,
    retries: u32,
    backoff: Duration,
    max_image_bytes: usize,
}

// By hand, so the key can never reach a log line through `{:?}`.
impl fmt::Debug for VlmClient {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("VlmClient")
            .field("url", &self.url)
            .field("model", &self.model)
            .field("api_key_env", &self.api_key_env)
            .field("api_key", &if self.api_key.is_some() { "<redacted>" } else { "<none>" })
            .field("timeout_s", &self.timeout_s)
            .field("retries", &self.retries)
            .field("backoff", &self.backoff)
            .field("max_image_bytes", &self.max_image_bytes)
            .finish()
    }
}

/// Why one attempt failed, before it is known whether it was the last.
enum AttemptFailure {
    Timeout,
    /// The connection could not be made or broke; worth another try.
    Connection(String),
    /// Something a retry cannot fix (a TLS certificate, an oversized body, a bad header).
    Fatal(String),
    Status {
        status: u16,
        body_excerpt: String,
    },
}

impl AttemptFailure {
    fn is_retryable(&self) -> bool {
        match self {
            AttemptFailure::Timeout | AttemptFailure::Connection(_) => true,
            AttemptFailure::Fatal(_) => false,
            // 429: rate limited; 5xx: the server's trouble (overloaded, restarting, a crashed worker).
            AttemptFailure::Status { status, .. } => *status == 429 || *status >= 500,
        }
    }

    fn describe(&self) -> String {
        match self {
            AttemptFailure::Timeout => "timeout".into(),
            AttemptFailure::Connection(message) | AttemptFailure::Fatal(message) => message.clone(),
            AttemptFailure::Status { status, .. } => format!("HTTP {status}"),
        }
    }
}

impl VlmClient {
    /// Checks the configuration and reads the API key from `config.api_key_env` (unset or empty: no
    /// Authorization header). Nothing is sent.
    pub fn new(config: &VlmConfig) -> Result<VlmClient, VlmError> {
        let base = config.base_url.trim().trim_end_matches('/');
        if !(base.starts_with("http://") || base.starts_with("https://")) {
            return Err(VlmError::Config {
                field: "vlm.base_url",
                value: format!("\"{}\"", redact_userinfo(&config.base_url)),
                problem: "an http:// or https:// URL is needed".into(),
            });
        }
        if config.model.trim().is_empty() {
            return Err(VlmError::Config {
                field: "vlm.model",
                value: "\"\"".into(),
                problem: "the model name the endpoint serves is needed".into(),
            });
        }
        let timeout = Duration::try_from_secs_f64(config.timeout_s).ok().filter(|t| !t.is_zero()).ok_or_else(|| {
            VlmError::Config {
                field: "vlm.timeout_s",
                value: config.timeout_s.to_string(),
                problem: "a finite number of seconds > 0 is needed".into(),
            }
        })?;
        if config.max_image_bytes == 0 {
            return Err(VlmError::Config {
                field: "vlm.max_image_bytes",
                value: "0".into(),
                problem: "an integer ≥ 1 is needed".into(),
            });
        }
        let api_key = read_api_key(&config.api_key_env)?;
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .timeout_global(Some(timeout))
            // Statuses are classified here (retry or not) and their bodies quoted in errors.
            .http_status_as_error(false)
            // A redirected POST would lose its body or turn into a GET; surface the 3xx instead.
            .max_redirects(0)
            .max_redirects_will_error(false)
            .user_agent(concat!("dgsg/", env!("CARGO_PKG_VERSION")))
            .build()
            .into();
        let url = format!("{base}/chat/completions");
        let mut secrets: Vec<String> = api_key.iter().cloned().collect();
        if let Some(userinfo) = userinfo(&url) {
            // ureq sends URL credentials as HTTP Basic authentication, so the encoded form may come back too.
            let basic = if userinfo.contains(':') { userinfo.to_owned() } else { format!("{userinfo}:") };
            secrets.push(base64::engine::general_purpose::STANDARD.encode(basic));
            secrets.push(userinfo.to_owned());
        }
        Ok(VlmClient {
            agent,
            url: redact_userinfo(&url),
            endpoint: url,
            model: config.model.clone(),
            api_key_env: config.api_key_env.clone(),
            api_key,
            secrets,
            timeout_s: config.timeout_s,
            retries: config.retries,
            backoff: Duration::from_millis(config.backoff_ms.into()),
            max_image_bytes: config.max_image_bytes as usize,
        })
    }

    /// The full URL requests go to, any credentials in it replaced by `<redacted>` (this is for messages).
    pub fn url(&self) -> &str {
        &self.url
    }

    pub fn model(&self) -> &str {
        &self.model
    }

    /// Sends one chat-completions request and returns the first choice's `message.content`. Images are
    /// encoded (and checked against `max_image_bytes`) before anything is sent.
    pub fn chat(&self, messages: &[ChatMessage]) -> Result<String, VlmError> {
        self.chat_until(messages, None)
    }

    /// As [`chat`](Self::chat), giving up at `deadline`: each attempt's timeout is cut to the time left and
    /// no retry waits past it, so the call returns by the deadline (plus the time a timeout takes to fire)
    /// with [`VlmError::DeadlinePassed`].
    pub fn chat_until(&self, messages: &[ChatMessage], deadline: Option<Instant>) -> Result<String, VlmError> {
        let body = self.request_body(messages)?;
        let attempts = self.retries.saturating_add(1);
        let mut attempt = 1;
        loop {
            let left = deadline.map(|d| d.saturating_duration_since(Instant::now()));
            if left.is_some_and(|l| l.is_zero()) {
                return Err(VlmError::DeadlinePassed { url: self.url.clone(), attempts: attempt - 1 });
            }
            let failure = match self.post_once(&body, left) {
                Ok(text) => return self.parse_response(&text, attempt),
                Err(failure) => failure,
            };
            if deadline.is_some_and(|d| Instant::now() >= d) {
                return Err(VlmError::DeadlinePassed { url: self.url.clone(), attempts: attempt });
            }
            if attempt >= attempts || !failure.is_retryable() {
                return Err(self.final_error(failure, attempt));
            }
            let wait = self.backoff_before_retry(attempt);
            if deadline.is_some_and(|d| Instant::now() + wait >= d) {
                return Err(VlmError::DeadlinePassed { url: self.url.clone(), attempts: attempt });
            }
            tracing::debug!(url = %self.url, attempt, of = attempts, wait_ms = wait.as_millis() as u64,
                "VLM request failed ({}), retrying", failure.describe());
            std::thread::sleep(wait);
            attempt += 1;
        }
    }

    /// `backoff`, doubled for each retry after the first.
    fn backoff_before_retry(&self, failed_attempt: u32) -> Duration {
        let factor = 1u32.checked_shl(failed_attempt - 1).unwrap_or(u32::MAX);
        self.backoff.saturating_mul(factor).min(MAX_BACKOFF)
    }

    fn request_body(&self, messages: &[ChatMessage]) -> Result<Vec<u8>, VlmError> {
        let mut image_index = 0;
        let mut encoded = Vec::with_capacity(messages.len());
        for message in messages {
            let content = match message.parts.as_slice() {
                // A lone text part goes as a plain string: some servers' chat templates accept nothing else
                // for system and assistant turns.
                [ContentPart::Text(text)] => Value::String(text.clone()),
                parts => {
                    let mut array = Vec::with_capacity(parts.len());
                    for part in parts {
                        array.push(match part {
                            ContentPart::Text(text) => json!({ "type": "text", "text": text }),
                            ContentPart::Image(image) => {
                                let url = self.image_data_url(image, image_index)?;
                                image_index += 1;
                                json!({ "type": "image_url", "image_url": { "url": url } })
                            }
                        });
                    }
                    Value::Array(array)
                }
            };
            encoded.push(json!({ "role": message.role.name(), "content": content }));
        }
        // No temperature or top_p: the model's own default decoding, as in the paper.
        let body = json!({ "model": self.model, "messages": encoded });
        Ok(body.to_string().into_bytes())
    }

    fn image_data_url(&self, image: &ColorImage, index: usize) -> Result<String, VlmError> {
        let invalid = |problem: String| VlmError::InvalidImage {
            index,
            width: image.width,
            height: image.height,
            pixels: image.pixels.len(),
            problem,
        };
        if image.width == 0 || image.height == 0 {
            return Err(invalid("the image is empty".into()));
        }
        if image.pixels.len() as u64 != image.width as u64 * image.height as u64 {
            return Err(invalid("the pixel count is not width × height".into()));
        }
        let png = encode_png(image).map_err(|e| invalid(format!("PNG encoding failed: {e}")))?;
        if png.len() > self.max_image_bytes {
            return Err(VlmError::ImageTooLarge { bytes: png.len(), limit: self.max_image_bytes });
        }
        let mut url = String::from("data:image/png;base64,");
        base64::engine::general_purpose::STANDARD.encode_string(&png, &mut url);
        Ok(url)
    }

    /// One attempt, within `timeout_s` or the `left` time, whichever is shorter.
    fn post_once(&self, body: &[u8], left: Option<Duration>) -> Result<String, AttemptFailure> {
        let mut request = self.agent.post(&self.endpoint).header("Content-Type", "application/json");
        if let Some(left) = left.filter(|&l| l < Duration::from_secs_f64(self.timeout_s)) {
            request = request.config().timeout_global(Some(left)).build();
        }
        if let Some(key) = &self.api_key {
            request = request.header("Authorization", format!("Bearer {key}"));
        }
        let mut response = request.send(body).map_err(|e| self.classify(e))?;
        let status = response.status().as_u16();
        let bytes =
            response.body_mut().with_config().limit(MAX_RESPONSE_BYTES).read_to_vec().map_err(|e| self.classify(e))?;
        // Lossy: an error page in some other encoding should still be quotable.
        let text = String::from_utf8_lossy(&bytes).into_owned();
        if (200..300).contains(&status) {
            Ok(text)
        } else {
            Err(AttemptFailure::Status { status, body_excerpt: self.excerpt(&text) })
        }
    }

    fn classify(&self, error: ureq::Error) -> AttemptFailure {
        match error {
            ureq::Error::Timeout(_) => AttemptFailure::Timeout,
            ureq::Error::Io(io)
                if matches!(io.kind(), std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock) =>
            {
                AttemptFailure::Timeout
            }
            ureq::Error::BodyExceedsLimit(limit) => {
                AttemptFailure::Fatal(format!("the response body is over {limit} bytes"))
            }
            ureq::Error::Io(_)
            | ureq::Error::ConnectionFailed
            | ureq::Error::HostNotFound
            | ureq::Error::Protocol(_)
            | ureq::Error::BodyStalled => AttemptFailure::Connection(self.redact(&error.to_string())),
            other => AttemptFailure::Fatal(self.redact(&other.to_string())),
        }
    }

    fn final_error(&self, failure: AttemptFailure, attempts: u32) -> VlmError {
        let url = self.url.clone();
        match failure {
            AttemptFailure::Timeout => VlmError::Timeout { url, timeout_s: self.timeout_s, attempts },
            AttemptFailure::Connection(message) | AttemptFailure::Fatal(message) => {
                VlmError::Transport { url, attempts, message }
            }
            AttemptFailure::Status { status, body_excerpt } => VlmError::Status { url, status, attempts, body_excerpt },
        }
    }

    fn parse_response(&self, text: &str, attempts: u32) -> Result<String, VlmError> {
        let bad = |problem: String| VlmError::BadResponse {
            url: self.url.clone(),
            attempts,
            problem,
            body_excerpt: self.excerpt(text),
        };
        let value: Value = serde_json::from_str(text).map_err(|e| bad(format!("not JSON: {e}")))?;
        if let Some(error) = value.get("error").filter(|e| !e.is_null()) {
            let message = error.get("message").and_then(Value::as_str).unwrap_or("no message");
            return Err(bad(format!("the server reported an error: {}", self.redact(message))));
        }
        let first = match value.get("choices").and_then(Value::as_array) {
            None => return Err(bad("no \"choices\" array".into())),
            Some(choices) => choices.first().ok_or_else(|| bad("\"choices\" is empty".into()))?,
        };
        let message = first.get("message").ok_or_else(|| bad("choices[0] has no \"message\"".into()))?;
        match message.get("content") {
            Some(Value::String(content)) => Ok(content.clone()),
            // Some servers answer in the multi-part form of the request.
            Some(Value::Array(parts)) => {
                let texts: Option<Vec<&str>> = parts
                    .iter()
                    .map(|part| match part.get("type").and_then(Value::as_str) {
                        Some("text") => part.get("text").and_then(Value::as_str),
                        _ => None,
                    })
                    .collect();
                texts
                    .map(|texts| texts.concat())
                    .ok_or_else(|| bad("choices[0].message.content has a part that is not text".into()))
            }
            _ => {
                let finish = first.get("finish_reason").and_then(Value::as_str).unwrap_or("none given");
                Err(bad(format!("choices[0].message.content is missing or not text (finish_reason: {finish})")))
            }
        }
    }

    /// The start of a body, on one line, with the key removed in case the server echoes it.
    fn excerpt(&self, text: &str) -> String {
        let one_line = text.split_whitespace().collect::<Vec<_>>().join(" ");
        let redacted = self.redact(&one_line);
        match redacted.char_indices().nth(EXCERPT_CHARS) {
            Some((cut, _)) => format!("{}…", &redacted[..cut]),
            None if redacted.is_empty() => "(empty body)".into(),
            None => redacted,
        }
    }

    fn redact(&self, text: &str) -> String {
        self.secrets.iter().fold(text.to_owned(), |text, secret| text.replace(secret.as_str(), "<redacted>"))
    }
}

use dgsg_components::config::url_credentials as userinfo;
pub use dgsg_components::config::url_without_credentials as redact_userinfo;

fn read_api_key(env: &str) -> Result<Option<String>, VlmError> {
    if env.is_empty() {
        return Ok(None);
    }
    let key = match std::env::var(env) {
        Ok(key) => key,
        Err(std::env::VarError::NotPresent) => return Ok(None),
        Err(std::env::VarError::NotUnicode(_)) => {
            return Err(VlmError::InvalidApiKey { env: env.into(), problem: "not valid Unicode" });
        }
    };
    // Surrounding whitespace is almost always a copy-paste accident, not part of a key.
    let key = key.trim();
    if key.is_empty() {
        return Ok(None);
    }
    if !key.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(VlmError::InvalidApiKey {
            env: env.into(),
            problem: "it holds spaces, control or non-ASCII characters",
        });
    }
    Ok(Some(key.to_owned()))
}

fn encode_png(image: &ColorImage) -> image::ImageResult<Vec<u8>> {
    use image::ImageEncoder as _;
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png).write_image(
        image.pixels.as_flattened(),
        image.width,
        image.height,
        image::ExtendedColorType::Rgb8,
    )?;
    Ok(png)
}
