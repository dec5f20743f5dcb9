//! The VLM client and captioner against a scripted chat-completions server on a loopback socket.

mod common;

use std::sync::{Arc, Once};
use std::time::{Duration, Instant};

use common::loopback::{MODEL, Reply, Server, completion, ok, status};

use base64::Engine as _;
use dgsg::vlm::{
    ChatMessage, ChatRole, ContentPart, FALLBACK_SOURCE, VlmCaptioner, VlmClient, VlmError, captioner_from_config,
};
use dgsg_components::backend::{BackendError, CaptionRequest, Captioner, Description};
use dgsg_components::config::VlmConfig;
use dgsg_components::graph::Role;
use dgsg_components::image::ColorImage;
use serde_json::json;

const KEY_ENV: &str = "DGSG_TEST_VLM_CLIENT_KEY_3F9A";
const KEY: &str = "sk-test-3f9a-do-not-leak";

/// Sets the key before any test reaches the network: every test calls this first, so no other test
/// thread is resolving an address (which reads the environment in libc) while the variable is written.
fn setup() {
    static SET_KEY: Once = Once::new();
    SET_KEY.call_once(|| unsafe { std::env::set_var(KEY_ENV, KEY) });
}

/// A deterministic image whose pixels differ, so a decoded PNG can be compared pixel by pixel.
fn test_image(width: u32, height: u32) -> ColorImage {
    let pixels = (0..width * height)
        .map(|i| {
            let h = i.wrapping_mul(2_654_435_761);
            [(h >> 24) as u8, (h >> 16) as u8, (h >> 8) as u8]
        })
        .collect();
    ColorImage::from_pixels(width, height, pixels).unwrap()
}

fn image_message(image: ColorImage, text: &str) -> ChatMessage {
    ChatMessage::new(ChatRole::User, vec![ContentPart::Image(Arc::new(image)), ContentPart::Text(text.into())])
}

#[test]
fn success_sends_model_key_and_png_and_returns_the_content() {
    setup();
    let server = Server::start(|_, _| ok(completion("a red mug")));
    let client = VlmClient::new(&server.config(KEY_ENV)).unwrap();
    let image = test_image(7, 5);
    let messages = [ChatMessage::system("You describe objects."), image_message(image.clone(), "Describe it.")];

    assert_eq!(client.chat(&messages).unwrap(), "a red mug");

    let requests = server.requests();
    assert_eq!(requests.len(), 1);
    let request = &requests[0];
    assert_eq!((request.method.as_str(), request.path.as_str()), ("POST", "/v1/chat/completions"));
    assert_eq!(request.header("authorization"), Some(format!("Bearer {KEY}").as_str()));
    assert!(request.header("content-type").is_some_and(|v| v.starts_with("application/json")));
    let body = request.json();
    assert_eq!(body["model"], MODEL);
    assert!(body.get("temperature").is_none() && body.get("top_p").is_none(), "decoding must stay the model's: {body}");
    assert_eq!(body["messages"][0], json!({"role": "system", "content": "You describe objects."}));
    let user = &body["messages"][1];
    assert_eq!(user["role"], "user");
    assert_eq!(user["content"][0]["type"], "image_url");
    assert_eq!(user["content"][1], json!({"type": "text", "text": "Describe it."}));
    let url = user["content"][0]["image_url"]["url"].as_str().unwrap();
    let encoded = url.strip_prefix("data:image/png;base64,").expect("a PNG data URL");
    let png = base64::engine::general_purpose::STANDARD.decode(encoded).unwrap();
    let decoded = image::load_from_memory_with_format(&png, image::ImageFormat::Png).unwrap().to_rgb8();
    assert_eq!(decoded.dimensions(), (7, 5));
    assert_eq!(decoded.as_raw().as_slice(), image.pixels.as_flattened());
}

#[test]
fn no_authorization_header_without_the_key_variable() {
    setup();
    let server = Server::start(|_, _| ok(completion("fine")));
    let config = VlmConfig { api_key_env: "DGSG_TEST_VLM_CLIENT_UNSET_3F9A".into(), ..server.config(KEY_ENV) };
    VlmClient::new(&config).unwrap().chat(&[ChatMessage::user("hi")]).unwrap();
    assert_eq!(server.requests()[0].header("authorization"), None);
}

#[test]
fn timeout_is_retried_then_reported_with_the_attempts() {
    setup();
    let server = Server::start(|_, _| Reply { delay: Duration::from_secs(2), ..ok(completion("too late")) });
    let config = VlmConfig { timeout_s: 0.3, retries: 1, ..server.config(KEY_ENV) };
    let client = VlmClient::new(&config).unwrap();

    let start = Instant::now();
    let error = client.chat(&[ChatMessage::user("hi")]).unwrap_err();
    let elapsed = start.elapsed();

    assert!(matches!(error, VlmError::Timeout { attempts: 2, .. }), "{error:?}");
    let message = error.to_string();
    assert!(message.contains("timeout") && message.contains(&server.base_url), "{message}");
    // Two attempts of 0.3 s and a 10 ms wait; well under one sleeping answer (2 s).
    assert!(elapsed >= Duration::from_millis(600) && elapsed < Duration::from_millis(1500), "{elapsed:?}");
    assert_eq!(server.count(), 2);
}

#[test]
fn http_500_then_success_is_retried() {
    setup();
    let server =
        Server::start(|i, _| if i == 0 { status(500, "worker crashed") } else { ok(completion("second try")) });
    let client = VlmClient::new(&server.config(KEY_ENV)).unwrap();
    assert_eq!(client.chat(&[ChatMessage::user("hi")]).unwrap(), "second try");
    assert_eq!(server.count(), 2);
}

#[test]
fn http_429_then_success_is_retried() {
    setup();
    let server = Server::start(|i, _| if i == 0 { status(429, "slow down") } else { ok(completion("after the wait")) });
    let client = VlmClient::new(&server.config(KEY_ENV)).unwrap();
    assert_eq!(client.chat(&[ChatMessage::user("hi")]).unwrap(), "after the wait");
    assert_eq!(server.count(), 2);
}

#[test]
fn http_500_forever_names_the_status_and_the_attempts() {
    setup();
    let server = Server::start(|_, _| status(500, "{\"error\": {\"message\": \"CUDA out of memory\"}}"));
    let client = VlmClient::new(&server.config(KEY_ENV)).unwrap();
    let error = client.chat(&[ChatMessage::user("hi")]).unwrap_err();
    assert!(matches!(error, VlmError::Status { status: 500, attempts: 3, .. }), "{error:?}");
    let message = error.to_string();
    assert!(message.contains("HTTP 500") && message.contains("3 attempt"), "{message}");
    assert!(message.contains("CUDA out of memory") && message.contains("/v1/chat/completions"), "{message}");
    assert_eq!(server.count(), 3);
}

#[test]
fn http_400_is_not_retried_and_an_echoed_key_is_redacted() {
    setup();
    let server = Server::start(|_, request| {
        let echoed = request.header("authorization").unwrap_or("").to_string();
        status(400, &format!("{{\"error\": \"bad request from {echoed}\"}}"))
    });
    let client = VlmClient::new(&server.config(KEY_ENV)).unwrap();
    let error = client.chat(&[ChatMessage::user("hi")]).unwrap_err();
    assert!(matches!(error, VlmError::Status { status: 400, attempts: 1, .. }), "{error:?}");
    assert_eq!(server.count(), 1);
    for shown in [error.to_string(), format!("{error:?}")] {
        assert!(!shown.contains(KEY) && shown.contains("<redacted>"), "{shown}");
    }
}

#[test]
fn a_body_that_is_not_chat_completions_is_a_clear_error() {
    setup();
    let server = Server::start(|i, _| match i {
        0 => ok(json!({"result": "a red mug"}).to_string()),
        1 => ok(json!({"choices": []}).to_string()),
        _ => ok("<html>gateway</html>".into()),
    });
    let client = VlmClient::new(&server.config(KEY_ENV)).unwrap();
    for expected in ["no \"choices\" array", "\"choices\" is empty", "not JSON"] {
        let error = client.chat(&[ChatMessage::user("hi")]).unwrap_err();
        assert!(matches!(error, VlmError::BadResponse { attempts: 1, .. }), "{error:?}");
        let message = error.to_string();
        assert!(message.contains("not a chat-completions response") && message.contains(expected), "{message}");
    }
    assert_eq!(server.count(), 3, "a malformed 200 is not retried");
}

#[test]
fn an_image_over_max_image_bytes_fails_before_anything_is_sent() {
    setup();
    let server = Server::start(|_, _| ok(completion("should not be asked")));
    let config = VlmConfig { max_image_bytes: 1000, ..server.config(KEY_ENV) };
    let client = VlmClient::new(&config).unwrap();
    let error = client.chat(&[image_message(test_image(64, 64), "Describe it.")]).unwrap_err();
    match error {
        VlmError::ImageTooLarge { bytes, limit } => {
            assert!(limit == 1000 && bytes > 1000, "{bytes} {limit}")
        }
        other => panic!("expected ImageTooLarge, got {other:?}"),
    }
    assert_eq!(server.count(), 0);
}

#[test]
fn debug_output_does_not_contain_the_key() {
    setup();
    let client =
        VlmClient::new(&VlmConfig { model: MODEL.into(), api_key_env: KEY_ENV.into(), ..VlmConfig::default() })
            .unwrap();
    let shown = format!("{client:?}");
    assert!(!shown.contains(KEY) && shown.contains("<redacted>"), "{shown}");
    let captioner = VlmCaptioner::new(client, 1, Box::new(OfflineStandIn));
    let shown = format!("{captioner:?}");
    assert!(!shown.contains(KEY), "{shown}");
}

/// The fallback: what the offline captioner would say, marked so a test can tell it apart.
struct OfflineStandIn;

impl Captioner for OfflineStandIn {
    fn name(&self) -> &str {
        "offline"
    }

    fn describe(&self, request: &CaptionRequest) -> Result<Description, BackendError> {
        Ok(Description {
            caption: "offline caption".into(),
            category: request.perceived_category.unwrap_or("object").into(),
            role: Role::Ordinary,
            source: "offline".into(),
        })
    }
}

fn caption_request(view: Option<&ColorImage>) -> CaptionRequest<'_> {
    CaptionRequest {
        instance_id: 42,
        perceived_category: Some("lamp"),
        color: [0.9, 0.8, 0.2],
        size: [0.3, 0.3, 1.6],
        masked_view: view,
    }
}

fn captioner(server: &Server, json_retries: u32) -> VlmCaptioner {
    VlmCaptioner::new(VlmClient::new(&server.config(KEY_ENV)).unwrap(), json_retries, Box::new(OfflineStandIn))
}

const CAPTION: &str = "A tall floor lamp with a brass pole and a cream fabric shade.";

#[test]
fn prose_then_json_in_the_category_step_succeeds_on_the_reminder() {
    setup();
    let server = Server::start(|i, _| match i {
        0 => ok(completion(CAPTION)),
        1 => ok(completion("This is a floor lamp, so I would call it standalone.")),
        _ => ok(completion("```json\n{\"category\": \"floor lamp\", \"role\": \"standalone\"}\n```")),
    });
    let view = test_image(16, 12);
    let description = captioner(&server, 2).describe(&caption_request(Some(&view))).unwrap();

    assert_eq!(
        description,
        Description {
            caption: CAPTION.into(),
            category: "floor lamp".into(),
            role: Role::Standalone,
            source: format!("vlm:{MODEL}"),
        }
    );
    let requests = server.requests();
    assert_eq!(requests.len(), 3);
    let caption_content = &requests[0].json()["messages"][1]["content"];
    assert_eq!(caption_content[0]["type"], "image_url", "the caption request shows the masked view");
    let category_messages = requests[1].json()["messages"].clone();
    assert!(category_messages.to_string().contains(CAPTION) && category_messages.to_string().contains("lamp"));
    // The re-ask carries the unusable reply and a reminder of the format.
    let retry_messages = requests[2].json()["messages"].clone();
    let retry = retry_messages.as_array().unwrap();
    assert_eq!(retry.len(), 4);
    assert_eq!(retry[2]["role"], "assistant");
    assert!(retry[3]["content"].as_str().unwrap().contains("\"category\""));
}

#[test]
fn malformed_json_every_time_falls_back() {
    setup();
    let server = Server::start(|i, _| match i {
        0 => ok(completion(CAPTION)),
        _ => ok(completion("{\"category\": \"floor lamp\", \"role\": \"light source\"}")),
    });
    let view = test_image(16, 12);
    let description = captioner(&server, 2).describe(&caption_request(Some(&view))).unwrap();
    assert_eq!(description.source, FALLBACK_SOURCE);
    assert_eq!(description.caption, "offline caption");
    assert_eq!((description.category.as_str(), description.role), ("lamp", Role::Ordinary));
    assert_eq!(server.count(), 1 + 3, "one caption request, then the category request and two re-asks");
}

#[test]
fn a_failed_caption_request_falls_back() {
    setup();
    let server = Server::start(|_, _| status(503, "loading model"));
    let config = VlmConfig { retries: 0, ..server.config(KEY_ENV) };
    let captioner = VlmCaptioner::new(VlmClient::new(&config).unwrap(), 2, Box::new(OfflineStandIn));
    let description = captioner.describe(&caption_request(None)).unwrap();
    assert_eq!(description.source, FALLBACK_SOURCE);
    assert_eq!(server.count(), 1);
}

#[test]
fn without_a_view_the_caption_is_asked_from_the_measurements() {
    setup();
    let server = Server::start(|i, _| match i {
        0 => ok(completion(CAPTION)),
        _ => ok(completion("{\"category\": \"floor lamp\", \"role\": \"standalone\"}")),
    });
    let description = captioner(&server, 0).describe(&caption_request(None)).unwrap();
    assert_eq!((description.category.as_str(), description.role), ("floor lamp", Role::Standalone));
    let caption_body = server.requests()[0].json().to_string();
    assert!(!caption_body.contains("image_url"), "{caption_body}");
    assert!(caption_body.contains("lamp") && caption_body.contains("1.60 m"), "{caption_body}");
}

#[test]
fn captioner_from_config_follows_graph_captioner() {
    setup();
    let mut config = dgsg_components::Config::default();
    assert_eq!(captioner_from_config(&config, Box::new(OfflineStandIn)).unwrap().name(), "offline");
    config.graph.captioner = dgsg_components::config::CaptionerKind::Vlm;
    config.vlm.model = MODEL.into();
    assert_eq!(captioner_from_config(&config, Box::new(OfflineStandIn)).unwrap().name(), format!("vlm:{MODEL}"));
}

/// The whole run with `graph.captioner = "vlm"`: the Graph stage asks the endpoint once per node at the
/// session's end (periodic builds describe new nodes offline), sends the masked best view, and the nodes
/// carry the model's caption, category and role.
#[test]
fn a_run_with_the_vlm_captioner_describes_every_node_once_from_its_masked_view() {
    setup();
    const CAPTION: &str = "A matte object with rounded edges.";
    let server = Server::start(|_, request| {
        let body = String::from_utf8_lossy(&request.body);
        if body.contains("JSON") {
            ok(completion(r#"{"category": "widget", "role": "standalone"}"#))
        } else {
            ok(completion(CAPTION))
        }
    });
    let dir = tempfile::tempdir().unwrap();
    let seq = common::generate_mapping_session("tiny", dir.path(), false);

    let mut config = dgsg_components::Config::default();
    config.graph.captioner = dgsg_components::config::CaptionerKind::Vlm;
    config.vlm = server.config(KEY_ENV);
    // One optimization step per keyframe: this test is about the graph's descriptions, not the map.
    config.keyframe.iterations = 1;
    let mut engine = dgsg::Engine::new(config.clone());
    assert!(dgsg::oracle::install_oracle(&mut engine, &seq).unwrap());
    assert!(dgsg::vlm::install_captioner(&mut engine).unwrap());
    let out = dir.path().join("run");
    let options = dgsg::run::RunOptions { out: Some(out.clone()), ..dgsg::run::RunOptions::new(seq) };
    dgsg::run::replay(&mut engine, &options).unwrap();

    let doc = dgsg::graph::GraphDocument::read(&out).unwrap();
    assert!(!doc.nodes.is_empty());
    for node in &doc.nodes {
        assert_eq!(
            (node.caption.as_str(), node.category.as_str(), node.role),
            (CAPTION, "widget", Role::Standalone),
            "{node:?}"
        );
        assert!(node.parent.is_none(), "a Standalone node hangs from the root");
    }
    // Two requests per node (caption, then category and role), all at the session's end.
    let requests = server.requests();
    assert_eq!(requests.len(), 2 * doc.nodes.len());
    let with_image =
        requests.iter().filter(|r| String::from_utf8_lossy(&r.body).contains("data:image/png;base64,")).count();
    assert_eq!(with_image, doc.nodes.len(), "every caption request carries the masked best view");
}

/// A request whose perceived category tells the scripted server how to behave ("fast" or "stalled").
fn request_for(id: u32, behaviour: &'static str) -> CaptionRequest<'static> {
    CaptionRequest {
        instance_id: id,
        perceived_category: Some(behaviour),
        color: [0.5; 3],
        size: [0.2; 3],
        masked_view: None,
    }
}

#[test]
fn a_stalled_endpoint_is_cut_off_at_the_pass_deadline_and_the_rest_fall_back() {
    setup();
    // Nodes 1 and 2 are answered at once; every request about a "stalled" node is accepted and never
    // answered in time (the server sleeps far longer than the deadline).
    let server = Server::start(|_, request| {
        let body = String::from_utf8_lossy(&request.body);
        if body.contains("stalled") {
            Reply { delay: Duration::from_secs(30), ..ok(completion("too late")) }
        } else if body.contains("JSON") {
            ok(completion(r#"{"category": "widget", "role": "ordinary"}"#))
        } else {
            ok(completion(CAPTION))
        }
    });
    // Per-request timeouts and retries that alone would hold each stalled node for 3 × 60 s.
    let config = VlmConfig { timeout_s: 60.0, retries: 2, ..server.config(KEY_ENV) };
    let captioner = VlmCaptioner::new(VlmClient::new(&config).unwrap(), 2, Box::new(OfflineStandIn));
    let offline = dgsg_systems::graph::offline::OfflineCaptioner::new(&dgsg_components::config::GraphConfig::default());
    let requests: Vec<CaptionRequest> =
        (1..=7).map(|id| request_for(id, if id <= 2 { "fast" } else { "stalled" })).collect();
    let deadline = Duration::from_millis(1500);

    let start = Instant::now();
    let described = dgsg_systems::graph::describe_concurrently(&captioner, &offline, &requests, 2, deadline);
    let elapsed = start.elapsed();

    // The deadline, plus the moment a cut request takes to notice: far from the minutes of the retries.
    assert!(elapsed >= deadline && elapsed < deadline + Duration::from_millis(1000), "{elapsed:?}");
    assert_eq!(described.len(), 7);
    for (request, description) in requests.iter().zip(&described) {
        let expected = if request.instance_id <= 2 { format!("vlm:{MODEL}") } else { FALLBACK_SOURCE.to_string() };
        assert_eq!(description.source, expected, "node {}", request.instance_id);
    }
    // Two stalled nodes were in flight when the deadline came; the other three never started.
    let stalled = server.requests().iter().filter(|r| String::from_utf8_lossy(&r.body).contains("stalled")).count();
    assert_eq!(stalled, 2, "one caption request per worker, none retried past the deadline");
}

#[test]
fn credentials_in_the_base_url_are_redacted_everywhere_it_is_shown() {
    setup();
    let server = Server::start(|_, request| {
        let echoed = request.header("authorization").unwrap_or("").to_string();
        status(500, &format!("{{\"error\": \"who is {echoed}?\"}}"))
    });
    let with_credentials = server.base_url.replace("http://", "http://robot:s3cret-pw@");
    // No API key: an Authorization header of our own would stop ureq from sending the URL's credentials.
    let config = VlmConfig {
        base_url: with_credentials,
        retries: 0,
        api_key_env: "DGSG_TEST_VLM_CLIENT_UNSET_3F9A".into(),
        ..server.config(KEY_ENV)
    };
    let client = VlmClient::new(&config).unwrap();
    let error = client.chat(&[ChatMessage::user("hi")]).unwrap_err();
    // ureq sends URL credentials as HTTP Basic authentication: the server did see them.
    let sent = server.requests()[0].header("authorization").unwrap_or("").to_string();
    assert!(sent.starts_with("Basic "), "{sent}");
    let encoded = sent.trim_start_matches("Basic ").to_string();
    for shown in [error.to_string(), format!("{error:?}"), format!("{client:?}"), client.url().to_string()] {
        assert!(!shown.contains("s3cret-pw") && !shown.contains("robot:") && !shown.contains(&encoded), "{shown}");
        assert!(shown.contains("<redacted>@127.0.0.1"), "{shown}");
    }
    let bad = VlmConfig { base_url: "ftp://robot:s3cret-pw@example.org/v1".into(), ..server.config(KEY_ENV) };
    let shown = VlmClient::new(&bad).unwrap_err().to_string();
    assert!(!shown.contains("s3cret-pw") && shown.contains("ftp://<redacted>@example.org/v1"), "{shown}");
}

#[test]
fn the_caption_deadline_must_be_a_positive_number_of_seconds() {
    let default = dgsg_components::Config::default();
    assert!(default.graph.caption_deadline_s > 0.0);
    for value in ["0", "-1", "nan", "inf"] {
        let text = format!("[graph]\ncaption_deadline_s = {value}\n");
        let e = dgsg_components::Config::from_toml_str(&text, "c.toml").unwrap_err().to_string();
        assert!(e.contains("graph.caption_deadline_s") && e.contains("> 0"), "{value}: {e}");
    }
}
