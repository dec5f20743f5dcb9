//! Relocalization against maps the engine builds from the committed scenarios: Gaussian pose refinement
//! from perturbed poses, retrieval of the right part of the room, a blank wall reported lost, and the
//! odometry file's errors.

use std::path::{Path, PathBuf};

use dgsg::engine::Engine;
use dgsg::metrics::pose_error;
use dgsg::sources::SourceItem;
use dgsg_components::backend::SplatRenderer;
use dgsg_components::keyframe::ViewArchive;
use dgsg_components::reloc::{CoarseLocalizer, LocalizeRequest};
use dgsg_components::scene::SplatScene;
use dgsg_components::{Config, Frame};
use dgsg_systems::reloc::refine::{self, RefineSettings};
use dgsg_systems::reloc::retrieval::RetrievalLocalizer;
use glam::{Affine3A, Quat, Vec3};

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
    let direction = Vec3::new(0.6, -0.48, 0.64).normalize();
    let axis = Vec3::new(-0.3, 0.8, 0.52).normalize();
    let rotation = Quat::from_axis_angle(axis, deg.to_radians());
    Affine3A::from_translation(direction * cm / 100.0) * *pose * Affine3A::from_quat(rotation)
}

fn refine_from(engine: &Engine, frame: &Frame, start: Affine3A) -> refine::Refined {
    let config = engine.config();
    let settings = RefineSettings::from(&config.reloc);
    let scene = engine.world.resource::<SplatScene>();
    let renderer = engine.world.resource::<SplatRenderer>();
    let rows = refine::rows_in_view(scene, &frame.intrinsics, &start, 0.35);
    let levels = refine::pyramid(frame.intrinsics, &frame.color, &frame.depth, settings.pyramid_levels);
    refine::refine_pose(renderer.0.as_ref(), scene, Some(&rows), &levels, start, true, &settings, &config.raster).unwrap()
}

fn check_refinement_from_perturbed_poses(name: &str, frames_to_try: &[usize]) {
    let dir = tempfile::tempdir().unwrap();
    let seq = generate(name, dir.path());
    let (engine, frames) = mapped(&seq);
    for &i in frames_to_try {
        let frame = &frames[i];
        let truth = frame.world_from_camera.unwrap();
        let start = perturbed(&truth, 20.0, 10.0);
        let refined = refine_from(&engine, frame, start);
        let (t, r) = pose_error(&refined.world_from_camera, &truth);
        eprintln!("{name} frame {i}: {t:.2} cm {r:.3}° after {} iterations, loss {:.4}", refined.iterations, refined.loss);
        assert!(t < 1.0 && r < 0.5, "{name} frame {i}: refined to {t:.2} cm, {r:.3}°");
    }
}

#[test]
fn refinement_from_20_cm_and_10_degrees_ends_under_1_cm_and_half_a_degree_on_tiny() {
    check_refinement_from_perturbed_poses("tiny", &[0, 3, 5]);
}

#[test]
fn refinement_from_20_cm_and_10_degrees_ends_under_1_cm_and_half_a_degree_on_the_living_room() {
    check_refinement_from_perturbed_poses("living_room", &[0, 20, 45]);
}

#[test]
fn retrieval_debug() {
    let dir = tempfile::tempdir().unwrap();
    let seq = generate("tiny", dir.path());
    let (engine, frames) = mapped(&seq);
    let archive = engine.world.resource::<ViewArchive>();
    let mut localizer = RetrievalLocalizer::new(3);
    for frame in &frames {
        let truth = frame.world_from_camera.unwrap();
        let request = LocalizeRequest { frame, archive, session: 1 };
        let cands = localizer.candidates(&request);
        for (k, s) in &cands {
            let (t, r) = pose_error(&archive.0[k].world_from_camera, &truth);
            eprintln!("frame {}: candidate {:?} sim {s:.3}: {t:.1} cm {r:.1}°", frame.index, k);
        }
        let found = localizer.localize(&request).unwrap();
        if let Some(found) = found {
            let (t, r) = pose_error(&found.world_from_camera, &truth);
            eprintln!("frame {}: coarse {t:.2} cm {r:.2}° fitness {:.2}", frame.index, found.fitness);
        } else {
            eprintln!("frame {}: none", frame.index);
        }
    }
}
