//! Grounding on maps the engine builds (the 3D Gaussian Mind's offline path): every query of the tiny
//! room answered on its map hits its target's ground-truth box, the metrics report it, and `dgsg query`
//! answers from the run folder alone, with clear errors for what it cannot answer.

mod common;

use std::process::Command;

use dgsg_components::Config;
use glam::Vec3;

#[test]
fn every_tiny_query_is_answered_with_its_target_and_dgsg_query_reads_the_run_folder() {
    let dir = tempfile::tempdir().unwrap();
    let seq = common::generate_tiny(dir.path());
    let run = dir.path().join("run");
    let rrd = dir.path().join("grounding.rrd");
    #[cfg(feature = "rerun")]
    let rerun = Some(dgsg::run::RerunSink::Save(rrd.clone()));
    #[cfg(not(feature = "rerun"))]
    let rerun = None;
    let options = dgsg::run::RunOptions { out: Some(run.clone()), rerun, ..dgsg::run::RunOptions::new(&seq) };
    let (mut engine, report) = common::map_with_oracle(Config::default(), &options);

    // Each mapping query against the ground truth: the answered node's box overlaps its target's.
    let scene = dgsg::run::load_scene(&seq).unwrap().unwrap();
    let queries = dgsg::grounding::load_queries(&seq).unwrap();
    let mapping: Vec<_> = queries.iter().filter(|q| q.session == "mapping").collect();
    assert!(mapping.len() >= 5, "tiny has {} mapping queries", mapping.len());
    let nodes = dgsg::grounding::nodes_from_world(&mut engine.world);
    let encoder = engine.world.resource::<dgsg_components::backend::TextEncoderBackend>();
    for q in &mapping {
        let answer = dgsg::systems::mind::ground(&q.text, &nodes, encoder.0.as_ref())
            .unwrap_or_else(|e| panic!("query `{}`: {e}", q.text));
        let state = scene.objects.iter().find(|o| o.id == q.target).and_then(|o| o.state_in("mapping")).unwrap();
        let truth = (Vec3::from(state.aabb_min), Vec3::from(state.aabb_max));
        let (c, s) = (Vec3::from(answer.center), Vec3::from(answer.size));
        let iou = dgsg::systems::mind::box_iou((c - s / 2.0, c + s / 2.0), truth);
        eprintln!("`{}` → #{} {} (IoU {iou:.2}): {}", q.text, answer.node, answer.category, answer.reason);
        assert!(
            iou >= 0.25,
            "`{}` answered #{} {} with IoU {iou:.2} against its target",
            q.text,
            answer.node,
            answer.category
        );
    }
    // Algorithm S1's view of the first relation query: the Target and its anchors fit, the map is rendered
    // there, and the Target's id is drawn in red.
    let relation = mapping.iter().find(|q| !q.anchors.is_empty()).expect("a tiny query with an anchor");
    let answer = dgsg::systems::mind::ground(&relation.text, &nodes, encoder.0.as_ref()).unwrap();
    let views = dgsg::grounding::roi_images(&mut engine.world, &nodes, &answer).unwrap();
    assert_eq!(views.len(), answer.target_candidates.len(), "one view per Target candidate");
    for (view, image) in &views {
        assert!(view.fits, "`{}`: the view of #{} does not fit its region", relation.text, view.target);
        let lit = image.pixels.iter().filter(|p| p.iter().any(|&c| c > 10)).count();
        assert!(lit * 2 > image.pixels.len(), "the view of #{} is mostly empty", view.target);
        assert!(image.labels.iter().any(|&(id, _, target)| id == view.target && target));
        assert!(image.pixels.contains(&dgsg::systems::mind::roi::TARGET_COLOR));
        if !view.anchors.is_empty() {
            assert!(image.pixels.contains(&dgsg::systems::mind::roi::ANCHOR_COLOR));
        }
        // DGSG_ROI_DIR=… keeps the views as PNGs, to look at.
        if let Some(dir) = std::env::var_os("DGSG_ROI_DIR") {
            let flat: Vec<u8> = image.pixels.iter().flatten().copied().collect();
            let png = image::RgbImage::from_raw(image.width, image.height, flat).unwrap();
            png.save(std::path::Path::new(&dir).join(format!("roi_{}.png", view.target))).unwrap();
        }
    }
    let m = &report.metrics;
    assert_eq!(m.get_f64("grounding.acc25"), Some(1.0), "{}", m.table());
    assert_eq!(m.get_f64("grounding.queries"), Some(mapping.len() as f64));
    assert!(m.get_f64("grounding.kind.category.acc25").is_some());
    let (text_ms, roi_ms) = (m.get_f64("grounding.latency_ms.mean"), m.get_f64("grounding.latency_roi_ms.mean"));
    assert!(roi_ms.unwrap() > text_ms.unwrap(), "rendering the RoI views takes time: {roi_ms:?} vs {text_ms:?}");

    // grounding.json: each mapping query once, its answer's box scored against the target's true box as
    // the metrics count it.
    let text = std::fs::read_to_string(run.join(dgsg::grounding::GROUNDING_FILE)).unwrap();
    let document: dgsg::grounding::GroundingDocument = serde_json::from_str(&text).unwrap();
    assert_eq!(document.format, dgsg::grounding::GROUNDING_FORMAT);
    let session = document.sessions.iter().find(|s| s.session == "mapping").expect("the mapping session's queries");
    let mut ids: Vec<u32> = session.queries.iter().map(|r| r.id).collect();
    ids.sort_unstable();
    let mut expected: Vec<u32> = mapping.iter().map(|q| q.id).collect();
    expected.sort_unstable();
    assert_eq!(ids, expected, "one record per mapping query");
    for record in &session.queries {
        let answer =
            record.answer.as_ref().unwrap_or_else(|| panic!("`{}` unanswered: {:?}", record.text, record.error));
        let target = scene.objects.iter().find(|o| o.id == record.target).unwrap();
        assert_eq!(record.target_name, target.name);
        let state = target.state_in("mapping").unwrap();
        let (c, s) = (Vec3::from(answer.center), Vec3::from(answer.size));
        let iou =
            dgsg::systems::mind::box_iou((c - s / 2.0, c + s / 2.0), (state.aabb_min.into(), state.aabb_max.into()));
        assert!((iou - record.iou).abs() < 1e-5, "`{}`: IoU {} recorded, {iou} from its box", record.text, record.iou);
        assert_eq!((record.hit25, record.hit50), (iou >= 0.25, iou >= 0.5));
    }
    let hits50 = session.queries.iter().filter(|r| r.hit50).count() as f64;
    assert_eq!(m.get_f64("grounding.acc50"), Some(hits50 / session.queries.len() as f64));
    // The mapping session alone was replayed: its records, and no pooled scores of one session.
    assert_eq!(document.sessions.len(), 1);
    assert_eq!(m.get_f64("grounding_all.queries"), None);
    drop(engine);

    // The recording holds each query's candidates, answer and RoI views (complete now the engine is gone).
    #[cfg(feature = "rerun")]
    {
        let text = common::rrd_print(&rrd);
        let q = format!("/world/grounding/mapping/q{}", mapping[0].id);
        for entity in
            [format!("{q}/candidates"), format!("{q}/answer"), format!("/grounding/mapping/q{}/roi/", mapping[0].id)]
        {
            assert!(text.lines().any(|l| l.contains(&entity)), "no {entity} in the recording");
        }
        assert!(text.contains("TextLog"), "no grounding text log in the recording");
    }
    #[cfg(not(feature = "rerun"))]
    let _ = rrd;

    // The run folder alone: the same answer through the command line, as text and as JSON.
    let first = mapping[0];
    let out = Command::new(env!("CARGO_BIN_EXE_dgsg"))
        .args(["query", run.to_str().unwrap(), &first.text, "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let node = json["answers"][0]["node"].as_u64().expect("an answer with a node id");
    let graph = dgsg::graph::GraphDocument::read(&run).unwrap();
    assert!(graph.nodes.iter().any(|n| u64::from(n.id) == node));

    // What it cannot answer: an error naming the phrase, non-zero exit; a folder without instances.json.
    let out =
        Command::new(env!("CARGO_BIN_EXE_dgsg")).args(["query", run.to_str().unwrap(), "the piano"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("piano"));
    std::fs::remove_file(run.join(dgsg::grounding::INSTANCES_FILE)).unwrap();
    let out =
        Command::new(env!("CARGO_BIN_EXE_dgsg")).args(["query", run.to_str().unwrap(), &first.text]).output().unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("instances.json"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A query sent during a live run (a message to the Reason stage) is answered against the graph of that
/// frame: after a revisit frame, the mug that the mapping session put on the table.
#[test]
fn a_query_sent_during_a_live_run_is_answered_in_the_reason_stage() {
    use bevy_ecs::message::Messages;
    use dgsg::systems::mind::live::{GroundingRequest, GroundingResponse};
    let dir = tempfile::tempdir().unwrap();
    let seq = common::generate_tiny(dir.path());
    let (mut engine, _) = common::map_with_oracle(Config::default(), &dgsg::run::RunOptions::new(&seq));
    let sessions = dgsg::sources::open(&seq, &Config::default().source).unwrap();
    let mut source = sessions.into_iter().nth(1).unwrap().source;
    let mut frames = Vec::new();
    while let Some(item) = source.next_item() {
        if let dgsg::sources::SourceItem::Frame(f) = item.unwrap() {
            frames.push(*f);
        }
    }
    let first = frames[0].index;
    engine.set_mode(dgsg_components::SessionMode::Revisit);
    engine.attach_frames(frames);
    let mut requests = engine.world.resource_mut::<Messages<GroundingRequest>>();
    requests.write(GroundingRequest { id: 7, text: "the mug on the table".into() });
    requests.write(GroundingRequest { id: 8, text: "the piano".into() });
    assert!(engine.step().unwrap());
    let responses = engine.world.resource::<Messages<GroundingResponse>>();
    let mut cursor = responses.get_cursor();
    let answered: Vec<&GroundingResponse> = cursor.read(responses).collect();
    assert_eq!(answered.len(), 2, "both requests answered in the frame they were sent");
    let mug = answered.iter().find(|r| r.id == 7).unwrap();
    assert_eq!(mug.frame, Some(first));
    let answer = mug.answer.as_ref().unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(answer.category, "mug");
    assert!(answer.satisfied, "{}", answer.reason);
    let piano = answered.iter().find(|r| r.id == 8).unwrap();
    assert!(piano.answer.as_ref().is_err_and(|e| e.contains("piano")));
}
