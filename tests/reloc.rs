//! Relocalization against maps the engine builds from the committed scenarios: Gaussian pose refinement
//! from perturbed poses, retrieval of the right part of the room, a blank wall reported lost, and the
//! odometry file's errors.

use std::path::{Path, PathBuf};

use dgsg::engine::Engine;
use dgsg::metrics::{PERTURBATIONS, perturbed_pose, pose_error};
use dgsg::sources::SourceItem;
use dgsg_components::backend::SplatRenderer;
use dgsg_components::keyframe::ViewArchive;
use dgsg_components::reloc::{CoarseLocalizer, LocalizeRequest};
use dgsg_components::scene::SplatScene;
use dgsg_components::{Config, Frame};
use dgsg_systems::reloc::refine::{self, RefineSettings};
use dgsg_systems::reloc::retrieval::RetrievalLocalizer;
use glam::{Affine3A, Vec3};

/// A scenario generated into `dir` (both sessions).
fn generate(name: &str, dir: &Path) -> PathBuf {
    let toml = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("scenarios/{name}.toml"));
    let out = dir.join(name);
    dgsg::scenario::write::generate_file(&toml, &out, false).unwrap();
    out
}

/// The engine after replaying the mapping session of `seq`, and the frames of its first revisit.
fn mapped(seq: &Path) -> (Engine, Vec<Frame>) {
    let mut config = Config::default();
    config.source.sessions = vec!["mapping".into()];
    let mut engine = Engine::new(config.clone());
    assert!(dgsg::oracle::install_oracle(&mut engine, seq).unwrap());
    dgsg::run::replay(&mut engine, &dgsg::run::RunOptions::new(seq)).unwrap();
    let sessions = dgsg::sources::open(seq, &Config::default().source).unwrap();
    let mut revisit = sessions.into_iter().nth(1).expect("a revisit session");
    let mut frames = Vec::new();
    while let Some(item) = revisit.source.next_item() {
        if let SourceItem::Frame(frame) = item.unwrap() {
            frames.push(*frame);
        }
    }
    (engine, frames)
}

/// `pose` moved by `cm` centimetres and `deg` degrees, about a fixed oblique axis and direction.
fn perturbed(pose: &Affine3A, cm: f32, deg: f32) -> Affine3A {
    perturbed_pose(pose, cm, deg, 0)
}

/// The medians of the translation and of the rotation errors, each over all errors.
fn medians(errors: &mut [(f64, f64)]) -> (f64, f64) {
    errors.sort_by(|a, b| a.0.total_cmp(&b.0));
    let t = errors[errors.len() / 2].0;
    errors.sort_by(|a, b| a.1.total_cmp(&b.1));
    (t, errors[errors.len() / 2].1)
}

/// Refines `start` against the engine's map; `far` as for a localizer's start, else as tracking does.
fn refine_from(engine: &Engine, frame: &Frame, start: Affine3A, far: bool) -> refine::Refined {
    let config = engine.config();
    let settings = RefineSettings::from(&config.reloc);
    let scene = engine.world.resource::<SplatScene>();
    let renderer = engine.world.resource::<SplatRenderer>();
    let levels = refine::pyramid(frame.intrinsics, &frame.color, &frame.depth, settings.pyramid_levels);
    dgsg_systems::reloc::refine_from(renderer.0.as_ref(), scene, &levels, start, far, &settings, &config.raster)
        .unwrap()
}

#[test]
fn refinement_from_20_cm_and_10_degrees_on_tiny_ends_under_1_cm_and_half_a_degree_at_the_median() {
    let dir = tempfile::tempdir().unwrap();
    let seq = generate("tiny", dir.path());
    let (engine, frames) = mapped(&seq);
    // Tiny's map is made of ten 160×120 frames (20 dB held-out PSNR): its frame 3 ends at 1.2 cm and 0.66°,
    // the others under 1 cm and 0.5°. The bound holds for the median of all six frames, and every frame
    // ends within twice it.
    let mut errors: Vec<(f64, f64)> = (0..frames.len())
        .map(|i| {
            let truth = frames[i].world_from_camera.unwrap();
            let refined = refine_from(&engine, &frames[i], perturbed(&truth, 20.0, 10.0), true);
            let e = pose_error(&refined.world_from_camera, &truth);
            eprintln!("tiny frame {i}: {:.2} cm {:.3}°", e.0, e.1);
            assert!(e.0 < 2.0 && e.1 < 1.0, "tiny frame {i}: refined to {:.2} cm, {:.3}°", e.0, e.1);
            e
        })
        .collect();
    let (median_t, median_r) = medians(&mut errors);
    assert!(median_t < 1.0 && median_r < 0.5, "tiny: median {median_t:.2} cm, {median_r:.3}°");
}

/// A tracked start (the previous pose moved by the odometry) is a few centimetres off. From 4 cm and 0.5° in
/// three directions, every tiny revisit frame refines within 2.5 cm and 1°, and the median under 1 cm and
/// 0.5°. (Frame 3 is the coarse map's worst, 1.2 cm off even from the far path; from these starts it ends
/// 1.56 cm off from the first direction with the grey weight at 10, 1.8–2.1 cm from the three at the
/// default 1.) The dense alignment's grey term has a basin of a pixel or two (4 cm is 3 px on tiny's 160×120
/// frames): with it at weight 10 from the first render, frame 2 from the first direction stopped 5.4 cm
/// off in a minimum of the colour, the slip that once kept the surface seeds from being the default.
#[test]
fn tracked_starts_4_cm_off_on_tiny_refine_within_the_tracking_basin() {
    let dir = tempfile::tempdir().unwrap();
    let seq = generate("tiny", dir.path());
    let (engine, frames) = mapped(&seq);
    let mut errors = Vec::new();
    for (i, frame) in frames.iter().enumerate() {
        let truth = frame.world_from_camera.unwrap();
        for k in 0..PERTURBATIONS.len() {
            let refined = refine_from(&engine, frame, perturbed_pose(&truth, 4.0, 0.5, k), false);
            let (t, r) = pose_error(&refined.world_from_camera, &truth);
            eprintln!("tiny frame {i}, direction {k}: {t:.2} cm {r:.3}°");
            assert!(t < 2.5 && r < 1.0, "tiny frame {i}, direction {k}: tracked to {t:.2} cm, {r:.3}°");
            errors.push((t, r));
        }
    }
    let (median_t, median_r) = medians(&mut errors);
    assert!(median_t < 1.0 && median_r < 0.5, "tiny tracking: median {median_t:.2} cm, {median_r:.3}°");
}

/// Refinement of each listed revisit frame from its true pose moved by 20 cm and 10°: under 1 cm and 0.5°
/// at the median of the frames, and every frame within twice that. (Frame 20 of the living room ended under
/// 1 cm before change detection was added and at 1.08 cm after, with no change to mapping or refinement:
/// the map's last digits follow the order its entities are stored in, and a per-frame bound at 1 cm sits
/// inside that spread.)
fn check_refinement(engine: &Engine, name: &str, frames: &[Frame], which: &[usize]) {
    let mut errors = Vec::new();
    for &i in which {
        let frame = &frames[i];
        let truth = frame.world_from_camera.unwrap();
        let start = perturbed(&truth, 20.0, 10.0);
        let refined = refine_from(engine, frame, start, true);
        let (t, r) = pose_error(&refined.world_from_camera, &truth);
        eprintln!(
            "{name} frame {i}: {t:.2} cm {r:.3}° after {} iterations, loss {:.4}",
            refined.iterations, refined.loss
        );
        assert!(t < 2.0 && r < 1.0, "{name} frame {i}: refined to {t:.2} cm, {r:.3}°");
        errors.push((t, r));
    }
    let (median_t, median_r) = medians(&mut errors);
    assert!(median_t < 1.0 && median_r < 0.5, "{name}: median {median_t:.2} cm, {median_r:.3}°");
}

/// The living room is mapped once for its two checks: it is the largest of the scenarios.
#[test]
fn living_room_refinement_and_retrieval() {
    let dir = tempfile::tempdir().unwrap();
    let seq = generate("living_room", dir.path());
    let (engine, frames) = mapped(&seq);
    check_refinement(&engine, "living_room", &frames, &[0, 10, 20, 30, 45]);

    // Retrieval: the most similar map view is from the right part of the room (its camera within 1.5 m of
    // the frame's and looking within 45° of the same way), and the ICP pose from it is within 10 cm.
    let archive = engine.world.resource::<ViewArchive>();
    let mut localizer = RetrievalLocalizer::new(engine.config().reloc.top_k);
    let (mut right_part, mut close, mut tried) = (0, 0, 0);
    for frame in frames.iter().step_by(4) {
        let truth = frame.world_from_camera.unwrap();
        let request = LocalizeRequest { frame, archive, session: 1, map: None };
        let candidates = localizer.candidates(&request);
        let best = archive.0[&candidates[0].0].world_from_camera;
        let distance = Vec3::from(best.translation - truth.translation).length();
        let axis = |p: &Affine3A| p.transform_vector3(Vec3::Z);
        let angle = axis(&best).angle_between(axis(&truth)).to_degrees();
        tried += 1;
        right_part += (distance < 1.5 && angle < 45.0) as usize;
        if let Some(coarse) = localizer.localize(&request).unwrap() {
            let (t, r) = pose_error(&coarse.world_from_camera, &truth);
            eprintln!("frame {}: view {distance:.2} m {angle:.0}°, coarse {t:.1} cm {r:.2}°", frame.index);
            close += (t < 10.0) as usize;
        }
    }
    assert_eq!(right_part, tried, "{right_part} of {tried} frames retrieved a view from the right part of the room");
    assert!(close * 10 >= tried * 9, "only {close} of {tried} coarse poses within 10 cm");

    // Frames that no archived view resembles (every view within 1 m of them left out, as where a revisit
    // starts away from the mapping path) are placed by the map's rendered views.
    let scene = engine.world.resource::<SplatScene>();
    let renderer = engine.world.resource::<SplatRenderer>();
    let tested: Vec<&Frame> = frames.iter().step_by(18).collect();
    let mut far_views = archive.clone();
    far_views.0.retain(|_, v| {
        tested.iter().all(|f| {
            Vec3::from(v.world_from_camera.translation - f.world_from_camera.unwrap().translation).length() > 1.0
        })
    });
    assert!(far_views.0.len() >= 10 && far_views.0.len() < archive.0.len(), "{} views kept", far_views.0.len());
    let map = dgsg_components::reloc::MapAccess {
        scene,
        renderer: renderer.0.as_ref(),
        options: engine.config().raster.options(),
    };
    // One localizer each: the map's views are rendered once for the session and kept.
    let mut with_views = RetrievalLocalizer::new(engine.config().reloc.top_k);
    let mut without = RetrievalLocalizer::new(engine.config().reloc.top_k);
    let (mut placed_by_views, mut placed_without) = (0, 0);
    for frame in &tested {
        let truth = frame.world_from_camera.unwrap();
        let within = |localizer: &mut RetrievalLocalizer, request: &LocalizeRequest| {
            let coarse = localizer.localize(request).unwrap();
            coarse.is_some_and(|c| pose_error(&c.world_from_camera, &truth).0 < 20.0)
        };
        placed_without +=
            within(&mut without, &LocalizeRequest { frame, archive: &far_views, session: 1, map: None }) as usize;
        let request = LocalizeRequest { frame, archive: &far_views, session: 1, map: Some(map) };
        placed_by_views += within(&mut with_views, &request) as usize;
    }
    assert!(with_views.rendered_views() > 100, "{} map views", with_views.rendered_views());
    eprintln!(
        "without nearby views: {placed_without} of {} placed, {placed_by_views} with the map's views",
        tested.len()
    );
    assert!(
        placed_by_views * 10 >= tested.len() * 8,
        "{placed_by_views} of {} placed by the map's views",
        tested.len()
    );
    assert!(
        placed_by_views > placed_without,
        "the map's views placed {placed_by_views}, the far views {placed_without}"
    );
}

/// A frame of a uniform, flat wall fixes no pose: it is reported lost, and nothing of it reaches the map.
#[test]
fn a_blank_wall_is_lost_not_given_a_wrong_pose() {
    let dir = tempfile::tempdir().unwrap();
    let seq = generate("tiny", dir.path());
    let (mut engine, frames) = mapped(&seq);
    let gaussians = engine.world.resource::<SplatScene>().len();
    let mut wall = frames[0].clone();
    wall.color.pixels.iter_mut().for_each(|c| *c = [200, 200, 190]);
    wall.depth.pixels.iter_mut().for_each(|d| *d = 1.2);
    wall.odometry_world_from_camera = None;
    engine.set_mode(dgsg_components::SessionMode::Revisit);
    engine.attach_frames([wall]);
    engine.run_feed(|_| {}).unwrap();
    let reloc = engine.world.resource::<dgsg_components::reloc::Relocalization>();
    assert_eq!(reloc.records.len(), 1);
    assert!(reloc.records[0].lost(), "{:?}", reloc.records[0]);
    assert_eq!(engine.world.resource::<SplatScene>().len(), gaussians, "a lost frame densified the map");
}

#[test]
fn a_missing_or_unparsable_odometry_file_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let seq = generate("tiny", dir.path());
    let odometry = seq.join("sessions/revisit/odometry.txt");
    let text = std::fs::read_to_string(&odometry).unwrap();
    // The first data line's x translation becomes a word.
    let corrupted: Vec<String> = text
        .lines()
        .scan(false, |done, line| {
            if *done || line.starts_with('#') || line.trim().is_empty() {
                return Some(line.to_string());
            }
            *done = true;
            let mut fields: Vec<&str> = line.split_whitespace().collect();
            fields[2] = "x";
            Some(fields.join(" "))
        })
        .collect();
    std::fs::write(&odometry, corrupted.join("\n")).unwrap();
    let e = dgsg::sources::open(&seq, &Config::default().source).err().expect("an unparsable odometry file");
    let message = format!("{e:#}");
    // FILE:LINE and what was wrong.
    assert!(message.contains("odometry.txt:2") && message.contains("`x` is not a number"), "{message}");
    std::fs::remove_file(&odometry).unwrap();
    let e = dgsg::sources::open(&seq, &Config::default().source).err().expect("a missing odometry file");
    let message = format!("{e:#}");
    assert!(message.contains(&odometry.display().to_string()), "{message}");
}

/// A replay writes reloc.* into metrics.json, measured against the recorded poses.
#[test]
fn a_replay_reports_relocalization_against_the_recorded_poses() {
    let dir = tempfile::tempdir().unwrap();
    let seq = generate("tiny", dir.path());
    let mut engine = Engine::new(Config::default());
    assert!(dgsg::oracle::install_oracle(&mut engine, &seq).unwrap());
    let out = dir.path().join("out");
    let mut options = dgsg::run::RunOptions::new(&seq);
    options.out = Some(out.clone());
    dgsg::run::replay(&mut engine, &options).unwrap();
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    let get = |k: &str| metrics[k].as_f64().unwrap_or_else(|| panic!("metrics.json has no {k}"));
    let frames = get("reloc.frames");
    assert_eq!(frames, 6.0);
    assert_eq!(get("reloc.lost"), 0.0);
    // The revisit's odometry starts 22 cm and 5° off; relocalized, every frame is within centimetres.
    assert!(get("reloc.t_err_cm.p95") < 3.0 && get("reloc.r_err_deg.p95") < 1.5, "{metrics:#}");
    assert_eq!(get("reloc.success"), 1.0);
    for key in ["reloc.coarse.t_err_cm.median", "reloc.refine_ms.p95", "reloc.coarse_ms.mean"] {
        get(key);
    }
}

#[test]
fn a_tracked_start_renders_every_gaussian_the_true_view_sees() {
    // The tracking margin renders fewer Gaussians than a far start's; what it leaves out must not reach the
    // image at the true pose from a start one frame's motion away (3 cm, 1°).
    let dir = tempfile::tempdir().unwrap();
    let seq = generate("tiny", dir.path());
    let (engine, frames) = mapped(&seq);
    let scene = engine.world.resource::<SplatScene>();
    let renderer = engine.world.resource::<SplatRenderer>().0.as_ref();
    let options = engine.config().raster.options();
    for (i, frame) in frames.iter().enumerate() {
        let truth = frame.world_from_camera.unwrap();
        let start = perturbed(&truth, 3.0, 1.0);
        let rows = refine::rows_in_view(scene, &frame.intrinsics, &start, dgsg_systems::reloc::TRACKING_VIEW_MARGIN);
        assert!(rows.len() < scene.len(), "frame {i}: the margin culls nothing on tiny");
        let camera = dgsg_components::splat::SplatCamera { intrinsics: frame.intrinsics, world_from_camera: truth };
        let all = renderer.render(scene, dgsg_components::splat::Subset::All, &camera, &options).unwrap();
        let some = renderer.render(scene, dgsg_components::splat::Subset::Rows(&rows), &camera, &options).unwrap();
        let worst = all
            .images
            .color
            .iter()
            .zip(&some.images.color)
            .flat_map(|(a, b)| (0..3).map(move |c| (a[c] - b[c]).abs()))
            .fold(0.0f32, f32::max);
        let worst_alpha =
            all.images.alpha.iter().zip(&some.images.alpha).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        // Left-out Gaussians could only add; 1/255 is below what an 8-bit frame can show.
        assert!(worst < 1.0 / 255.0 && worst_alpha < 1.0 / 255.0, "frame {i}: colour {worst}, alpha {worst_alpha}");
    }
}

#[test]
fn the_reloc_bench_relocalizes_every_revisit_frame_against_the_frozen_map() {
    let dir = tempfile::tempdir().unwrap();
    let seq = generate("tiny", dir.path());
    let map = dir.path().join("map");
    let mut engine = Engine::new(Config::default());
    assert!(dgsg::oracle::install_oracle(&mut engine, &seq).unwrap());
    let options = dgsg::run::RunOptions {
        map: Some(map.clone()),
        only_mode: Some(dgsg_components::SessionMode::Mapping),
        ..dgsg::run::RunOptions::new(&seq)
    };
    dgsg::run::replay(&mut engine, &options).unwrap();
    let gaussians = engine.world.resource::<SplatScene>().len();
    let bench = dgsg::map::commands::bench_reloc(&map, &seq, &[], 2, None).unwrap();
    // Tiny's revisit has 6 frames; each repeat loads the same map, so each relocalizes all of them.
    assert_eq!(bench.fastest.len(), 6, "{}", bench.report);
    assert_eq!(bench.first.len(), 6);
    for (fastest, first) in bench.fastest.iter().zip(&bench.first) {
        assert_eq!(fastest.frame, first.frame);
        assert!(fastest.align_s <= fastest.refine_s && fastest.coarse_s + fastest.refine_s > 0.0);
        assert!(fastest.coarse_s + fastest.refine_s <= first.coarse_s + first.refine_s);
    }
    // Against the mapping session's map (no revisit updates it here), every frame is localized within
    // centimetres of its recorded pose.
    for r in &bench.first {
        let (t, deg) = pose_error(r.refined.as_ref().expect("not lost"), r.truth.as_ref().unwrap());
        assert!(t < 3.0 && deg < 1.5, "frame {}: {t:.2} cm, {deg:.2}°\n{}", r.frame, bench.report);
    }
    assert!(bench.report.contains(&format!("{gaussians} Gaussians, 6 revisit frames")), "{}", bench.report);
    // Naming a session the recording does not have is an error, not an empty table.
    assert!(dgsg::map::commands::bench_reloc(&map, &seq, &["no_such_session".into()], 1, None).is_err());
}
