//! The VLM reasoner of the 3D Gaussian Mind against a scripted chat-completions server: the request carries
//! the query, the scene graph, the candidate sets with captions and the RoI images; a malformed answer is
//! asked for again; an endpoint that never answers usably leaves the offline answer.

mod common;

use common::loopback::{Server, completion, ok};
use dgsg::vlm::{VlmClient, VlmInputs, VlmReasoner};
use dgsg_components::Config;

/// No such variable is set: the requests carry no key.
const KEY_ENV: &str = "DGSG_TEST_GROUNDING_VLM_UNSET_7C21";

#[test]
fn the_vlm_sees_the_graph_the_candidates_and_the_roi_views_and_a_bad_answer_falls_back() {
    let dir = tempfile::tempdir().unwrap();
    let seq = common::generate_tiny(dir.path());
    let (mut engine, _) = common::map_with_oracle(Config::default(), &dgsg::run::RunOptions::new(&seq));
    let nodes = dgsg::grounding::nodes_from_world(&mut engine.world);
    let encoder = engine.world.resource::<dgsg_components::backend::TextEncoderBackend>();
    let offline = dgsg::systems::mind::ground("the largest mug on the table", &nodes, encoder.0.as_ref()).unwrap();
    assert!(offline.target_candidates.len() >= 2, "tiny has two mugs: {:?}", offline.target_candidates);
    let images = dgsg::grounding::vlm_images(&mut engine.world, &nodes, &offline, VlmInputs::Roi).unwrap();
    assert_eq!(images.len(), offline.target_candidates.len());
    let graph = serde_json::to_string(&dgsg::graph::GraphDocument::from_world(&mut engine.world)).unwrap();

    // The VLM first answers in prose, then, asked again, names the candidate the offline reasoner did not.
    let other = offline.target_candidates.iter().map(|c| c.0).find(|&id| id != offline.node).unwrap();
    let server = Server::start(move |i, _| {
        ok(completion(&if i == 0 {
            "It is the mug on the left.".to_string()
        } else {
            format!("{{\"node\": {other}, \"reason\": \"the red one\"}}")
        }))
    });
    let reasoner = VlmReasoner::new(VlmClient::new(&server.config(KEY_ENV)).unwrap(), 1);
    let reasoned = reasoner.reason(&nodes, &graph, &offline, &images);
    assert_eq!(reasoned.node, other);
    assert_eq!(reasoned.source, "vlm:test-vlm");
    let requests = server.requests();
    assert_eq!(requests.len(), 2);
    let body = requests[0].json();
    let user = &body["messages"][1]["content"];
    let parts = user.as_array().expect("text and image parts");
    let text: String = parts.iter().filter_map(|p| p["text"].as_str()).collect();
    assert!(text.contains("the largest mug on the table") && text.contains("dgsg-scene-graph"), "{text}");
    for (id, _) in &offline.target_candidates {
        let caption = &nodes.iter().find(|n| n.id == *id).unwrap().caption;
        assert!(text.contains(&format!("node {id} (")) && text.contains(caption.as_str()));
    }
    let pictures = parts.iter().filter(|p| p["type"] == "image_url").count();
    assert_eq!(pictures, images.len(), "one image part per RoI view");
    // The retry tells the model what was wrong.
    let retry = requests[1].json();
    let last = retry["messages"].as_array().unwrap().last().unwrap()["content"].as_str().unwrap().to_string();
    assert!(last.contains("not a JSON object"), "{last}");

    // A node that is not a candidate, every time: the offline answer stands.
    let stubborn = Server::start(|_, _| ok(completion("{\"node\": 999}")));
    let reasoner = VlmReasoner::new(VlmClient::new(&stubborn.config(KEY_ENV)).unwrap(), 1);
    let reasoned = reasoner.reason(&nodes, &graph, &offline, &[]);
    assert_eq!((reasoned.node, reasoned.source.as_str()), (offline.node, "offline (fallback)"));
    assert_eq!(stubborn.count(), 2);
}

#[test]
fn the_vlm_parser_sends_the_papers_prompt_and_a_bad_reply_falls_back_to_the_offline_parse() {
    use dgsg::systems::mind::parse::SpatialRelation;
    use dgsg::vlm::VlmParser;

    // First prose, then, asked again, the phrases as the prompt's examples give them.
    let server = Server::start(|i, _| {
        ok(completion(if i == 0 {
            "The target is the office chair."
        } else {
            r#"{"Target": "office chair", "Anchor": ["desk", "sofa"]}"#
        }))
    });
    let parser = VlmParser::new(VlmClient::new(&server.config(KEY_ENV)).unwrap(), 1);
    let query = "Which office chair stands between the desk and the sofa?";
    let parsed = parser.parse(query).unwrap();
    assert_eq!(parsed.source, "vlm:test-vlm");
    assert_eq!(parsed.parsed.target, "office chair");
    assert_eq!(parsed.parsed.anchors, vec!["desk".to_string(), "sofa".to_string()]);
    assert_eq!(parsed.parsed.relation, SpatialRelation::Between);
    let requests = server.requests();
    assert_eq!(requests.len(), 2);
    let first = requests[0].json();
    let prompt = first["messages"][0]["content"].as_str().unwrap().to_string();
    assert!(prompt.contains("Target") && prompt.contains("Anchor") && prompt.ends_with(query), "{prompt}");
    let retry = requests[1].json();
    let last = retry["messages"].as_array().unwrap().last().unwrap()["content"].as_str().unwrap().to_string();
    assert!(last.contains("not a JSON object"), "{last}");

    // Never a usable reply: the offline parse of the same query, marked as a fallback.
    let stubborn = Server::start(|_, _| ok(completion(r#"{"Anchor": "desk"}"#)));
    let parser = VlmParser::new(VlmClient::new(&stubborn.config(KEY_ENV)).unwrap(), 1);
    let fallback = parser.parse("the mug on the coffee table").unwrap();
    assert_eq!(fallback.source, "offline (fallback)");
    assert_eq!(fallback.parsed, dgsg::systems::mind::parse::parse("the mug on the coffee table").unwrap());
    assert_eq!(stubborn.count(), 2);
    // Neither the VLM nor the offline parser can read it: an error that says both.
    let e = parser.parse("on the").unwrap_err().to_string();
    assert!(e.contains("VLM") && e.contains("offline"), "{e}");
}

/// `[mind]` in a run: the scenario queries scored when the metrics are taken go through the VLM parser and
/// the VLM reasoner with the RoI views; parses the endpoint botches fall back to the offline parse and are
/// counted.
#[test]
fn a_run_with_the_vlm_mind_shows_the_reasoner_the_roi_views_and_counts_fallbacks() {
    use dgsg_components::config::{MindStepKind, VlmInputsKind};
    // Parse requests get prose (never usable); reasoning requests get the first Target candidate listed.
    let server = Server::start(|_, request| {
        let body = request.json();
        let messages = body["messages"].as_array().cloned().unwrap_or_default();
        let text: String = messages
            .iter()
            .flat_map(|m| match &m["content"] {
                serde_json::Value::String(s) => vec![s.clone()],
                serde_json::Value::Array(parts) => {
                    parts.iter().filter_map(|p| p["text"].as_str().map(String::from)).collect()
                }
                _ => vec![],
            })
            .collect();
        if text.contains("identify relationships between objects") {
            return ok(completion("The target is the one on the left."));
        }
        let first = text.split("Target candidates:\n  - node ").nth(1).and_then(|r| r.split(' ').next()).unwrap_or("0");
        ok(completion(&format!("{{\"node\": {first}, \"reason\": \"the best match\"}}")))
    });
    let dir = tempfile::tempdir().unwrap();
    let seq = common::generate_tiny(dir.path());
    let mut config = Config::default();
    config.vlm = server.config(KEY_ENV);
    config.vlm.json_retries = 0;
    config.mind.parser = MindStepKind::Vlm;
    config.mind.reasoner = MindStepKind::Vlm;
    config.mind.vlm_inputs = VlmInputsKind::Roi;
    let run = dir.path().join("run");
    let options = dgsg::run::RunOptions { out: Some(run.clone()), ..dgsg::run::RunOptions::new(&seq) };
    let (engine, report) = common::map_with_oracle(config, &options);
    drop(engine);
    let m = &report.metrics;
    let queries = m.get_f64("grounding.queries").expect("the tiny mapping queries were scored");
    assert_eq!(m.get_f64("grounding.vlm_parse_fallbacks"), Some(queries), "every parse fell back: {}", m.table());
    assert_eq!(m.get_f64("grounding.vlm_reason_fallbacks"), Some(0.0), "{}", m.table());
    let requests = server.requests();
    let reasoning: Vec<_> = requests
        .iter()
        .map(|r| r.json())
        .filter(|b| b["messages"][0]["content"].as_str().is_some_and(|s| s.contains("You find the one object")))
        .collect();
    assert_eq!(
        reasoning.len() as f64,
        queries - m.get_f64("grounding.failed").unwrap(),
        "one reasoning request per answered query"
    );
    for body in &reasoning {
        let parts = body["messages"][1]["content"].as_array().expect("text and image parts");
        let images = parts.iter().filter(|p| p["type"] == "image_url").count();
        let text: String = parts.iter().filter_map(|p| p["text"].as_str()).collect();
        let candidates =
            text.split("Target candidates:\n").nth(1).unwrap_or("").split("Anchor phrase").next().unwrap_or("");
        let listed = candidates.lines().filter(|l| l.trim_start().starts_with("- node ")).count();
        assert_eq!(images, listed, "one RoI view per Target candidate:\n{text}");
    }

    // `dgsg query` with that configuration: its [mind] picks the VLM parser and reasoner (shown text, as a
    // run folder has no Gaussians to render).
    let before = server.count();
    let config_file = dir.path().join("mind.toml");
    std::fs::write(
        &config_file,
        format!(
            "[vlm]\nbase_url = \"{}\"\nmodel = \"test-vlm\"\napi_key_env = \"{KEY_ENV}\"\njson_retries = 0\n\n\
             [mind]\nparser = \"vlm\"\nreasoner = \"vlm\"\n",
            server.base_url
        ),
    )
    .unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_dgsg"))
        .args(["query", run.to_str().unwrap(), "the mug on the table", "--json", "--config"])
        .arg(&config_file)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["answers"][0]["reasoner"], "vlm:test-vlm", "{json}");
    assert_eq!(server.count(), before + 2, "one parse and one reasoning request");
}
