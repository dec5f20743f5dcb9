//! The frame loop: stage order per session mode, plug-ins (the worked example included), replacing a
//! default system, and the per-stage timing record.

mod common;

#[path = "../examples/depth_probe_plugin.rs"]
mod depth_probe_plugin;

use bevy_ecs::prelude::*;
use common::*;
use depth_probe_plugin::{DEPTH_PROBE, DepthProbeLog, DepthProbePlugin};
use dgsg::engine::{Engine, EngineError, Plugin};
use dgsg::run::{RunOptions, replay};
use dgsg_components::timing::StageTimings;
use dgsg_components::{CurrentFrame, Image, Observation, SessionMode, Stage};

/// (frame index, stage) for every run of a recording system, in execution order.
#[derive(Resource, Default)]
struct Trace(Vec<(usize, Stage)>);

fn tracer(stage: Stage) -> impl FnMut(Res<CurrentFrame>, ResMut<Trace>) + Clone + Send + Sync + 'static {
    move |current: Res<CurrentFrame>, mut trace: ResMut<Trace>| {
        if let Some(f) = current.frame.as_ref() {
            trace.0.push((f.index, stage));
        }
    }
}

struct TraceEveryStage;

impl Plugin for TraceEveryStage {
    fn build(&self, engine: &mut Engine) {
        engine.insert_resource(Trace::default());
        let mut stages: Vec<Stage> = SessionMode::ALL.iter().flat_map(|m| engine.stage_order(*m).to_vec()).collect();
        stages.sort();
        stages.dedup();
        for stage in stages {
            if stage == Stage::Ingest {
                // Inside a stage systems are unordered; the Ingest tracer must see the frame just taken.
                engine.add_systems_with(stage, move || tracer(stage).after(dgsg_systems::ingest::ingest_frame));
            } else {
                engine.add_systems(stage, tracer(stage));
            }
        }
    }
}

fn replay_native(engine: &mut Engine, n_map: usize, n_revisit: usize) -> dgsg::run::RunReport {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), n_map, n_revisit);
    replay(engine, &RunOptions::new(dir.path())).unwrap()
}

#[test]
fn each_mode_runs_its_stages_in_the_designed_order() {
    let mut engine = Engine::new(fixture_config());
    engine.add_plugin(TraceEveryStage);
    let report = replay_native(&mut engine, 3, 2);
    assert_eq!((report.frames, report.sessions.len()), (5, 2));
    let trace = &engine.world.resource::<Trace>().0;
    let mapping = SessionMode::Mapping.default_order();
    let revisit = SessionMode::Revisit.default_order();
    assert_eq!(trace.len(), 3 * mapping.len() + 2 * revisit.len());
    let (map_part, revisit_part) = trace.split_at(3 * mapping.len());
    for (frame, chunk) in map_part.chunks(mapping.len()).enumerate() {
        assert!(chunk.iter().all(|(i, _)| *i == frame));
        assert_eq!(chunk.iter().map(|(_, s)| *s).collect::<Vec<_>>(), mapping);
    }
    for (frame, chunk) in revisit_part.chunks(revisit.len()).enumerate() {
        assert!(chunk.iter().all(|(i, _)| *i == frame));
        assert_eq!(chunk.iter().map(|(_, s)| *s).collect::<Vec<_>>(), revisit);
    }
    // Relocalize and DetectChange only run in a revisit, Optimize only while mapping.
    assert!(!map_part.iter().any(|(_, s)| matches!(s, Stage::Relocalize | Stage::DetectChange | Stage::Refine)));
    assert!(!revisit_part.iter().any(|(_, s)| *s == Stage::Optimize));
}

/// A system added to a stage runs after every system of the stages before it, whatever the order in
/// which they were added (the order comes from the chained sets).
#[test]
fn order_comes_from_sets_not_from_insertion() {
    let mut engine = Engine::new(fixture_config());
    engine.insert_resource(Trace::default());
    engine.add_systems(Stage::Log, tracer(Stage::Log));
    engine.add_systems(Stage::Graph, tracer(Stage::Graph));
    engine.add_systems(Stage::Integrate, tracer(Stage::Integrate));
    replay_native(&mut engine, 2, 0);
    let stages: Vec<Stage> = engine.world.resource::<Trace>().0.iter().map(|(_, s)| *s).collect();
    assert_eq!(stages, [Stage::Integrate, Stage::Graph, Stage::Log, Stage::Integrate, Stage::Graph, Stage::Log]);
}

#[test]
fn example_plugin_runs_in_its_stage_in_order_once_per_frame() {
    let mut engine = Engine::new(fixture_config());
    engine.insert_resource(Trace::default());
    engine.add_plugin(DepthProbePlugin);
    // Neighbours that record themselves, and the probe's own record, go into one trace.
    engine.add_systems(Stage::Integrate, tracer(Stage::Integrate));
    engine.add_systems(Stage::Associate, tracer(Stage::Associate));
    engine.add_systems_with(DEPTH_PROBE, || tracer(DEPTH_PROBE).after(depth_probe_plugin::probe_depth));
    for mode in SessionMode::ALL {
        let order = engine.stage_order(mode);
        let at = order.iter().position(|s| *s == DEPTH_PROBE).expect("probe stage in every mode");
        assert_eq!(order[at - 1], Stage::Integrate);
    }
    let report = replay_native(&mut engine, 4, 3);
    assert_eq!(report.frames, 7);
    assert!(report.plugins.iter().any(|p| p.ends_with("DepthProbePlugin")));
    let trace = &engine.world.resource::<Trace>().0;
    assert_eq!(trace.len(), 7 * 3);
    for chunk in trace.chunks(3) {
        assert_eq!(
            chunk.iter().map(|(_, s)| *s).collect::<Vec<_>>(),
            [Stage::Integrate, DEPTH_PROBE, Stage::Associate]
        );
        assert!(chunk.iter().all(|(i, _)| *i == chunk[0].0));
    }
    // Once per frame, and it measured what the frames hold.
    let log = &engine.world.resource::<DepthProbeLog>().frames;
    assert_eq!(log.iter().map(|(i, _, _)| *i).collect::<Vec<_>>(), [0, 1, 2, 3, 0, 1, 2]);
    for &(i, mean, valid) in log {
        let d = depth(i, W, H);
        let want = d.iter().filter(|v| **v > 0.0).map(|v| *v as f64).sum::<f64>() / (d.len() - 1) as f64;
        assert!((mean as f64 - want).abs() < 1e-3, "frame {i}: {mean} vs {want}");
        assert!((valid - (d.len() - 1) as f32 / d.len() as f32).abs() < 1e-6);
    }
    // Its stage is timed like the built-in ones.
    let summary = engine.world.resource::<StageTimings>().summary();
    assert!(summary.stages.iter().any(|s| s.stage == "depth_probe"));
}

#[test]
fn replacing_a_default_system_swaps_its_behaviour() {
    let mut engine = Engine::new(fixture_config());
    assert!(engine.default_system_names().contains(&"perceive".to_string()));
    fn fake_perception(mut current: ResMut<CurrentFrame>) {
        let Some(frame) = current.frame.as_ref() else {
            return;
        };
        let mask = Image::filled(frame.color.width, frame.color.height, true);
        let area = mask.len() as u32;
        current.observations = vec![Observation {
            bbox: [0, 0, mask.width, mask.height],
            mask,
            area,
            feature: vec![1.0],
            score: 1.0,
            label: Some("everything".into()),
        }];
    }
    #[derive(Resource, Default)]
    struct Seen(usize);
    engine.replace_system("perceive", fake_perception).unwrap();
    engine.insert_resource(Seen::default());
    engine.add_systems(Stage::Associate, |current: Res<CurrentFrame>, mut seen: ResMut<Seen>| {
        seen.0 += current.observations.len();
    });
    replay_native(&mut engine, 3, 0);
    assert_eq!(engine.world.resource::<Seen>().0, 3);

    let err = engine.replace_system("no_such_stage_system", fake_perception).err().unwrap();
    assert!(matches!(err, EngineError::UnknownSystem(..)));
    assert!(err.to_string().contains("perceive"), "{err}");
}

#[test]
fn misplaced_stages_are_errors() {
    let mut engine = Engine::new(fixture_config());
    let err = engine.add_stage_after(None, Stage::Custom("x"), Stage::Custom("nowhere")).err().unwrap();
    assert!(matches!(err, EngineError::UnknownStage { .. }), "{err}");
    engine.add_stage_after(Some(SessionMode::Revisit), Stage::Custom("x"), Stage::Refine).unwrap();
    let err = engine.add_stage_after(Some(SessionMode::Revisit), Stage::Custom("x"), Stage::Ingest).err().unwrap();
    assert!(matches!(err, EngineError::DuplicateStage(_)));
    engine.add_systems(Stage::Custom("orphan"), || {});
    let err = engine.finalize().err().unwrap();
    assert!(matches!(err, EngineError::OrphanStage(_)), "{err}");
}

#[test]
fn timings_cover_every_stage_and_frame() {
    let mut engine = Engine::new(fixture_config());
    let report = replay_native(&mut engine, 4, 2);
    let timings = engine.world.resource::<StageTimings>();
    assert_eq!(timings.frames.len(), 6, "the final empty schedule run is not a frame");
    for frame in &timings.frames[..4] {
        assert_eq!(
            frame.iter().map(|(n, _)| *n).collect::<Vec<_>>(),
            SessionMode::Mapping.default_order().iter().map(|s| s.name()).collect::<Vec<_>>()
        );
    }
    let summary = &report.timings;
    assert_eq!(summary.frames, 6);
    assert!(summary.fps > 0.0);
    for s in &summary.stages {
        assert!(s.p50_ms <= s.p95_ms + 1e-9 && s.mean_ms >= 0.0, "{s:?}");
    }
    // Frame time bounds the sum of its stages' times.
    for (frame, total) in timings.frames.iter().zip(&timings.frame_seconds) {
        let sum: f64 = frame.iter().map(|(_, s)| s).sum();
        assert!(sum <= *total + 1e-6, "{sum} > {total}");
    }
}

#[test]
fn a_source_failure_stops_the_run_with_its_message() {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 3, 0);
    std::fs::remove_file(dgsg::sequence::frame_paths(&dir.path().join("sessions/map"), 2).depth).unwrap();
    let mut engine = Engine::new(fixture_config());
    let err = replay(&mut engine, &RunOptions::new(dir.path())).err().unwrap();
    let text = format!("{err:#}");
    assert!(text.contains("000002.png") && text.contains("session map"), "{text}");
}

#[test]
fn skipped_frames_are_counted_in_the_report() {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 4, 0);
    replace_line(&dir.path().join("sessions/map/poses.txt"), 3, "1 0.033 nan 0 0 0 0 0 1");
    let mut engine = Engine::new(fixture_config());
    let report = replay(&mut engine, &RunOptions::new(dir.path())).unwrap();
    assert_eq!((report.frames, report.skipped), (3, 1));
    assert!(report.sessions[0].skip_reasons[0].contains("frame 1"));
}
