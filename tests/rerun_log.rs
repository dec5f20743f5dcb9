//! The Log stage's recording: saved, verified by the Rerun CLI, and holding the camera, colour, depth and
//! observation entities on the `frame` timeline, the map and the scene graph.
#![cfg(feature = "rerun")]

mod common;

use common::*;
use dgsg::engine::Engine;
use dgsg::run::{RerunSink, RunOptions, replay};
use std::path::Path;

fn record(path: &Path, config: dgsg_components::Config) {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 4, 2);
    let mut engine = Engine::new(config);
    engine.replace_system("perceive", common::halves).unwrap();
    let options = RunOptions { rerun: Some(RerunSink::Save(path.to_path_buf())), ..RunOptions::new(dir.path()) };
    let report = replay(&mut engine, &options).unwrap();
    assert_eq!(report.frames, 6);
}

#[test]
fn saved_recording_verifies_and_holds_the_frame_entities() {
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("nested/run.rrd");
    // The map (and the rendered view) every other frame, so that it is logged at mapping frames: the fixture's
    // revisit frames are not relocalizable (its colours are not the map's), so they have no pose to render at.
    let mut config = fixture_config();
    config.log.map_every = 2;
    record(&rrd, config);
    assert!(std::fs::metadata(&rrd).unwrap().len() > 0);

    let verify = rerun_cli(&["rrd", "verify", rrd.to_str().unwrap()]);
    assert!(
        verify.status.success(),
        "rerun rrd verify failed:\n{}\n{}",
        String::from_utf8_lossy(&verify.stdout),
        String::from_utf8_lossy(&verify.stderr)
    );

    let print = rerun_cli(&["rrd", "print", "-vv", rrd.to_str().unwrap()]);
    assert!(print.status.success(), "{}", String::from_utf8_lossy(&print.stderr));
    let text = String::from_utf8_lossy(&print.stdout);
    for entity in [
        "/world/camera",
        "/world/camera/image/rgb",
        "/world/camera/image/depth",
        "/world/camera/image/observations",
        "/world/camera/image/boxes",
        "/world/camera/image/render",
        "/world/map/gaussians",
        "/world/map/instances",
        "/world/graph/nodes",
        "/world/graph/edges",
        // The revisit's frames: their recorded pose, beside the coarse and refined ones when they have them.
        "/world/reloc/true",
    ] {
        assert!(text.lines().any(|l| l.contains(entity)), "entity {entity} not in the recording");
    }
    for archetype in [
        "Pinhole",
        "Transform3D",
        "Image",
        "DepthImage",
        "SegmentationImage",
        "AnnotationContext",
        "Boxes2D",
        "Points3D",
        "Boxes3D",
        "LineStrips3D",
        "GraphNodes",
        "GraphEdges",
    ] {
        assert!(text.contains(archetype), "no {archetype} in the recording");
    }
    assert!(text.contains("index_name: frame"), "no `frame` timeline in the recording");
    assert!(text.contains("index_name: session_frame"), "no `session_frame` timeline in the recording");
}

#[test]
fn gaussians_can_be_logged_as_ellipsoids_coloured_by_instance() {
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("ellipsoids.rrd");
    let mut config = fixture_config();
    config.log.gaussians = dgsg_components::config::GaussianGlyph::Ellipsoids;
    config.log.color_by = dgsg_components::config::ColorBy::Instance;
    config.log.map_every = 1;
    record(&rrd, config);
    let verify = rerun_cli(&["rrd", "verify", rrd.to_str().unwrap()]);
    assert!(verify.status.success(), "{}", String::from_utf8_lossy(&verify.stderr));
    let print = rerun_cli(&["rrd", "print", "-vv", rrd.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&print.stdout);
    assert!(text.contains("Ellipsoids3D") && !text.contains("Points3D"), "ellipsoids expected");
}
