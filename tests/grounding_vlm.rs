//! The VLM reasoner of the 3D Gaussian Mind against a scripted chat-completions server: the request carries
//! the query, the scene graph, the candidate sets with captions and the RoI images; a malformed answer is
//! asked for again; an endpoint that never answers usably leaves the offline answer.

mod common;

use std::path::Path;

use common::loopback::{Server, completion, ok};
use dgsg::engine::Engine;
use dgsg::vlm::{VlmClient, VlmInputs, VlmReasoner};
use dgsg_components::Config;

/// No such variable is set: the requests carry no key.
const KEY_ENV: &str = "DGSG_TEST_GROUNDING_VLM_UNSET_7C21";

fn mapped_tiny(dir: &Path) -> (Engine, std::path::PathBuf) {
    let toml = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/tiny.toml");
    let seq = dir.join("tiny");
    dgsg::scenario::write::generate_file(&toml, &seq, false).unwrap();
    let mut config = Config::default();
    config.source.sessions = vec!["mapping".into()];
    let mut engine = Engine::new(config);
    assert!(dgsg::oracle::install_oracle(&mut engine, &seq).unwrap());
    dgsg::run::replay(&mut engine, &dgsg::run::RunOptions::new(&seq)).unwrap();
    (engine, seq)
}

#[test]
fn the_vlm_sees_the_graph_the_candidates_and_the_roi_views_and_a_bad_answer_falls_back() {
    let dir = tempfile::tempdir().unwrap();
    let (mut engine, _) = mapped_tiny(dir.path());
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
