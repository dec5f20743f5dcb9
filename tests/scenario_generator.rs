//! The generator end to end on the tiny scenario: reproducible bytes, a round trip through the native
//! reader, the ground-truth files, and the command line (`scenario generate`, `run scenario.toml`).

mod common;

use dgsg::scenario::pointcloud::read_ply;
use dgsg::scenario::render::RenderScene;
use dgsg::scenario::{self, queries};
use dgsg::sequence::{GtRole, QuerySet, SceneChange, SceneGroundTruth, SequenceManifest};
use dgsg_components::SessionMode;
use dgsg_components::config::SourceConfig;
use glam::Vec3;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

fn tiny() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/tiny.toml")
}

fn generate(out: &Path) {
    scenario::write::generate_file(&tiny(), out, false).unwrap_or_else(|e| panic!("{e}"));
}

#[test]
fn the_same_file_gives_the_same_bytes_and_another_seed_does_not() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    generate(&a);
    generate(&b);
    let (fa, fb) = (common::files_under(&a), common::files_under(&b));
    assert!(fa.len() > 16 * 3 + 5, "{} files", fa.len());
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (path, bytes) in &fa {
        assert!(bytes == &fb[path], "{} differs between two generations", path.display());
    }
    // Another seed changes textures' noise, odometry drift and the oracle's seed.
    let text = std::fs::read_to_string(tiny()).unwrap().replace("seed = 11", "seed = 12");
    let other = scenario::from_toml_str(&text, "tiny-12.toml").unwrap();
    let c = tmp.path().join("c");
    scenario::write::generate(&other, &c, None, false).unwrap();
    let fc = common::files_under(&c);
    let name = PathBuf::from("sessions/revisit/odometry.txt");
    assert_ne!(fa[&name], fc[&name]);
    assert_ne!(fa[&PathBuf::from("perception.json")], fc[&PathBuf::from("perception.json")]);
    let wall_texture_changed = (0..10).any(|i| {
        let p = PathBuf::from(format!("sessions/mapping/color/{i:06}.png"));
        fa[&p] != fc[&p]
    });
    assert!(wall_texture_changed);
    let depth = PathBuf::from("sessions/mapping/depth/000000.png");
    assert_eq!(fa[&depth], fc[&depth], "geometry does not depend on the seed");
}

#[test]
fn the_native_reader_replays_poses_depth_and_instances() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("tiny");
    generate(&dir);
    let s = scenario::load(&tiny()).unwrap();
    let sessions = dgsg::sources::open(&dir, &SourceConfig::default()).unwrap();
    assert_eq!(sessions.iter().map(|x| x.name.as_str()).collect::<Vec<_>>(), ["mapping", "revisit"]);
    assert_eq!(sessions.iter().map(|x| x.mode).collect::<Vec<_>>(), [SessionMode::Mapping, SessionMode::Revisit]);
    for (mut session, plan) in sessions.into_iter().zip(&s.sessions) {
        let scene = RenderScene::new(&s.room, &s.lighting, &s.objects, &plan.placed);
        let mut count = 0;
        while let Some(item) = session.source.next_item() {
            let dgsg::sources::SourceItem::Frame(frame) = item.unwrap() else { panic!("no frame is skipped") };
            let i = frame.index;
            let truth = plan.poses[i];
            let pose = frame.world_from_camera.unwrap();
            assert!((Vec3::from(pose.translation) - Vec3::from(truth.translation)).length() < 1e-5);
            assert!(pose.matrix3.abs_diff_eq(truth.matrix3, 1e-5));
            let expected_time = plan.start_time + i as f64 / scenario::FRAME_RATE;
            assert!((frame.timestamp - expected_time).abs() < 1e-6);
            let rendered = scene.render(&s.intrinsics, &truth, 1);
            // Millimetre quantization: at most half a millimetre off.
            for (got, want) in frame.depth.pixels.iter().zip(&rendered.depth) {
                assert!((got - want).abs() <= 0.5e-3 + 1e-6, "{got} vs {want}");
            }
            assert_eq!(frame.gt_instances.as_ref().unwrap().pixels, rendered.instances);
            match (&plan.odometry, frame.odometry_world_from_camera) {
                (Some(odometry), Some(prior)) => {
                    assert!((Vec3::from(prior.translation) - Vec3::from(odometry[i].translation)).length() < 1e-5);
                    if i == 0 {
                        // The configured start error: offset [0.2, -0.1, 0].
                        let error = Vec3::from(prior.translation) - Vec3::from(truth.translation);
                        assert!((error - Vec3::new(0.2, -0.1, 0.0)).length() < 1e-4, "{error}");
                    }
                }
                (None, None) => {}
                other => panic!("odometry presence differs: {:?}", other.1.is_some()),
            }
            count += 1;
        }
        assert_eq!(count, plan.poses.len());
    }
}

#[test]
fn scene_points_and_queries_describe_the_ground_truth() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("tiny");
    generate(&dir);
    let read = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap();
    let manifest: SequenceManifest = serde_json::from_str(&read("sequence.json")).unwrap();
    let scene: SceneGroundTruth = serde_json::from_str(&read("scene.json")).unwrap();
    let queries: QuerySet = serde_json::from_str(&read("queries.json")).unwrap();
    let id = |name: &str| scene.objects.iter().find(|o| o.name == name).unwrap().id;

    // Structure: floor, ceiling and four walls, in every session.
    let structure: Vec<_> = scene.objects.iter().filter(|o| o.role == GtRole::Structure).collect();
    assert_eq!(structure.len(), 6);
    assert!(structure.iter().all(|o| o.sessions == ["mapping", "revisit"]));

    // The revisit's changes, and the per-session states they imply.
    let revisit = &manifest.sessions[1];
    assert!(revisit.has_odometry && !manifest.sessions[0].has_odometry);
    assert!(matches!(revisit.changes[0], SceneChange::Remove { object } if object == id("mug_2")));
    assert!(matches!(revisit.changes[1], SceneChange::Move { object, .. } if object == id("box")));
    assert!(matches!(revisit.changes[2], SceneChange::Add { object } if object == id("ball")));
    let mug_2 = scene.object(id("mug_2")).unwrap();
    assert_eq!(mug_2.sessions, ["mapping"]);
    assert!(mug_2.state_in("revisit").is_none());
    assert_eq!(mug_2.parent, Some(id("table")));
    assert_eq!(mug_2.relation.as_deref(), Some("on"));
    let book = scene.object(id("book")).unwrap();
    assert_eq!((book.parent, book.relation.as_deref()), (Some(id("shelf")), Some("in")));
    let box_ = scene.object(id("box")).unwrap();
    let (before, after) = (box_.state_in("mapping").unwrap(), box_.state_in("revisit").unwrap());
    assert!((after.position[0] - 2.4).abs() < 1e-5 && (after.position[1] - 0.6).abs() < 1e-5);
    assert!((before.position[0] - 2.5).abs() < 1e-5);
    assert_eq!(scene.object(id("ball")).unwrap().sessions, ["revisit"]);

    // Ground-truth points: labelled with existing ids, on the objects' boxes, at the configured spacing.
    for session in &scene.sessions {
        let points = read_ply(&dir.join(session.points.as_ref().unwrap())).unwrap();
        let mut by_id: BTreeMap<u32, Vec<[f32; 3]>> = BTreeMap::new();
        for p in &points {
            by_id.entry(p.instance).or_default().push(p.position);
        }
        let present: BTreeSet<u32> =
            scene.objects.iter().filter(|o| o.state_in(&session.name).is_some()).map(|o| o.id).collect();
        assert_eq!(by_id.keys().copied().collect::<BTreeSet<_>>(), present, "session {}", session.name);
        for (object_id, pts) in &by_id {
            let state = scene.object(*object_id).unwrap().state_in(&session.name).unwrap();
            let (min, max) = (Vec3::from(state.aabb_min), Vec3::from(state.aabb_max));
            assert!(
                pts.iter().all(|p| Vec3::from(*p).cmpge(min - 1e-3).all() && Vec3::from(*p).cmple(max + 1e-3).all())
            );
        }
        // The free-standing box, 0.35 × 0.3 × 0.3 m: its five faces above the floor (the bottom rests on it)
        // at 1.5 cm spacing, (0.105 + 2 × 0.09 + 2 × 0.105) m² / 0.015² ≈ 2200 points.
        let n = by_id[&id("box")].len() as f32;
        assert!((n - 2200.0).abs() < 250.0, "{n}");
    }

    // Every query resolves to exactly its target under the written ground truth.
    assert!(!queries.queries.is_empty());
    let mut ids = BTreeSet::new();
    for q in &queries.queries {
        assert!(ids.insert(q.id), "duplicate query id {}", q.id);
        let objects = queries::session_objects(&scene, &q.session);
        assert_eq!(queries::resolve(&q.text, &objects).unwrap(), vec![q.target], "{}", q.text);
        let same = objects.iter().filter(|o| o.category == scene.object(q.target).unwrap().category).count();
        assert_eq!(q.difficulty, if same == 1 { "unique" } else { "multiple" }, "{}", q.text);
    }
    assert!(queries.queries.iter().any(|q| q.text == "the largest mug on the table" && q.target == id("mug_2")));
}

fn dgsg() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dgsg"));
    c.env("RUST_LOG", "warn");
    c
}

#[test]
fn the_cli_generates_and_runs_scenario_files() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("gen");
    let output = dgsg()
        .args(["scenario", "generate", tiny().to_str().unwrap(), "-o", out.to_str().unwrap(), "--quiet"])
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert!(String::from_utf8_lossy(&output.stdout).contains("16 frames"));
    assert!(out.join("sequence.json").is_file() && out.join("scenario.toml").is_file());
    // Regenerating over a sequence replaces it; another folder is never replaced.
    let output = dgsg()
        .args(["scenario", "generate", tiny().to_str().unwrap(), "-o", out.to_str().unwrap(), "--quiet"])
        .output()
        .unwrap();
    assert!(output.status.success());
    let precious = tmp.path().join("precious");
    std::fs::create_dir_all(&precious).unwrap();
    std::fs::write(precious.join("notes.txt"), "keep me").unwrap();
    let output = dgsg()
        .args(["scenario", "generate", tiny().to_str().unwrap(), "-o", precious.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("refusing"));
    assert_eq!(std::fs::read_to_string(precious.join("notes.txt")).unwrap(), "keep me");
    let leftovers: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .filter(|n| n.to_string_lossy().starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "staging folders left behind: {leftovers:?}");

    // A bad file is named with its field.
    let bad = tmp.path().join("bad.toml");
    std::fs::write(
        &bad,
        std::fs::read_to_string(tiny()).unwrap().replace("on = \"table\"\noffset = [-0.25, 0.05]", "on = \"desk\""),
    )
    .unwrap();
    let output = dgsg()
        .args(["scenario", "generate", bad.to_str().unwrap(), "-o", tmp.path().join("x").to_str().unwrap()])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success() && stderr.contains("bad.toml") && stderr.contains("mug_1") && stderr.contains("desk"),
        "{stderr}"
    );

    // `run scenario.toml` generates into the cache once, then replays from it.
    let cache = tmp.path().join("cache");
    // One optimization iteration per keyframe keeps the replay short; the map's quality is not tested here.
    let config = tmp.path().join("fast.toml");
    std::fs::write(&config, "[keyframe]\niterations = 1\n").unwrap();
    let run = || {
        dgsg()
            .env("DGSG_CACHE", &cache)
            .args(["run", tiny().to_str().unwrap(), "--quiet", "--config", config.to_str().unwrap()])
            .output()
            .unwrap()
    };
    let first = run();
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    assert!(String::from_utf8_lossy(&first.stdout).contains("perceive"));
    let cached: Vec<PathBuf> = std::fs::read_dir(cache.join("scenarios")).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(cached.len(), 1, "{cached:?}");
    assert!(cached[0].file_name().unwrap().to_string_lossy().starts_with("tiny-"));
    let stamp = std::fs::metadata(cached[0].join("sequence.json")).unwrap().modified().unwrap();
    let second = run();
    assert!(second.status.success());
    assert_eq!(
        std::fs::metadata(cached[0].join("sequence.json")).unwrap().modified().unwrap(),
        stamp,
        "the cache was regenerated"
    );
}

#[test]
fn the_cache_is_keyed_by_content() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("scenarios");
    let file = tmp.path().join("room.toml");
    std::fs::write(&file, std::fs::read_to_string(tiny()).unwrap()).unwrap();
    let a = scenario::cache::ensure_generated_in(&file, &root).unwrap();
    assert_eq!(scenario::cache::ensure_generated_in(&file, &root).unwrap(), a);
    std::fs::write(&file, std::fs::read_to_string(tiny()).unwrap().replace("frames = 6", "frames = 5")).unwrap();
    let b = scenario::cache::ensure_generated_in(&file, &root).unwrap();
    assert_ne!(a, b);
    let manifest: SequenceManifest =
        serde_json::from_str(&std::fs::read_to_string(b.join("sequence.json")).unwrap()).unwrap();
    assert_eq!(manifest.sessions[1].frames, 5);
    // Only complete folders are in the cache.
    let names: Vec<String> =
        std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert_eq!(names.len(), 2, "{names:?}");
    assert!(names.iter().all(|n| n.starts_with("room-")));
}

#[test]
fn a_damaged_cache_entry_is_generated_again() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("scenarios");
    let file = tmp.path().join("room.toml");
    std::fs::write(&file, std::fs::read_to_string(tiny()).unwrap()).unwrap();
    let dir = scenario::cache::ensure_generated_in(&file, &root).unwrap();
    let lost = dgsg::sequence::frame_paths(&dir.join("sessions/revisit"), 3).depth;
    let original = std::fs::read(&lost).unwrap();
    std::fs::remove_file(&lost).unwrap();
    assert_eq!(scenario::cache::ensure_generated_in(&file, &root).unwrap(), dir);
    assert_eq!(std::fs::read(&lost).unwrap(), original, "the lost frame is back, as generated");

    // A manifest cut short is damage too.
    let manifest = dir.join("sequence.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    std::fs::write(&manifest, &text[..text.len() / 2]).unwrap();
    assert_eq!(scenario::cache::ensure_generated_in(&file, &root).unwrap(), dir);
    assert_eq!(std::fs::read_to_string(&manifest).unwrap(), text);
    dgsg::sources::native::check_complete(&dir).unwrap();
    let names: Vec<String> =
        std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert_eq!(names.len(), 1, "no staging or retired folder is left: {names:?}");
}
