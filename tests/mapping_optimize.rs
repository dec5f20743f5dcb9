//! Optimize: the keyframe policy, and multi-view optimization improving the rendered training views.

mod common;

use dgsg::engine::Engine;
use dgsg_components::keyframe::{Keyframe, KeyframeState};
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{RenderOptions, SplatCamera, Subset};
use dgsg_components::{Config, Frame, Intrinsics};
use dgsg_systems::optimize::{is_keyframe, sample_indices};
use glam::{Affine3A, Quat, Vec3};

const W: u32 = 48;
const H: u32 = 36;

fn k() -> Intrinsics {
    Intrinsics { width: W, height: H, fx: 40.0, fy: 40.0, cx: W as f32 / 2.0, cy: H as f32 / 2.0 }
}

/// A textured wall at z = 1.5 (a checker of 0.1 m squares), seen from x0.
fn frame(index: usize, x0: f32) -> Frame {
    common::ray_frame(index, k(), x0, false, |rx, ry| {
        let (wx, wy) = (x0 + rx * 1.5, ry * 1.5);
        let on = ((wx / 0.1).floor() as i32 + (wy / 0.1).floor() as i32).rem_euclid(2) == 0;
        (1.5, 0, if on { [220, 200, 60] } else { [30, 60, 140] })
    })
}

fn x_of(i: usize) -> f32 {
    0.02 * i as f32
}

fn run(config: Config, frames: usize) -> Engine {
    let mut engine = Engine::new(config);
    engine.attach_frames((0..frames).map(|i| frame(i, x_of(i))));
    engine.run_feed(|_| {}).unwrap();
    engine
}

/// Mean PSNR of the map rendered at the training frames.
fn training_psnr(engine: &Engine, frames: usize) -> f64 {
    let scene = engine.world.resource::<dgsg_components::scene::SplatScene>();
    let renderer = &engine.world.resource::<dgsg_components::backend::SplatRenderer>().0;
    let mut total = 0.0;
    for i in 0..frames {
        let f = frame(i, x_of(i));
        let camera = SplatCamera { intrinsics: k(), world_from_camera: f.world_from_camera.unwrap() };
        let out = renderer.render(scene, Subset::All, &camera, &RenderOptions::default()).unwrap().images;
        let mse: f64 = out
            .color
            .iter()
            .zip(&f.color.pixels)
            .map(|(r, g)| (0..3).map(|c| (r[c].clamp(0.0, 1.0) as f64 - g[c] as f64 / 255.0).powi(2)).sum::<f64>())
            .sum::<f64>()
            / (3.0 * out.color.len() as f64);
        total += 10.0 * (1.0 / mse).log10();
    }
    total / frames as f64
}

#[test]
fn optimization_improves_the_training_views() {
    let frames = 8;
    let mut frozen = Config::default();
    frozen.keyframe.iterations = 0;
    let before = run(frozen, frames);
    let mut config = Config::default();
    config.keyframe.iterations = 30;
    let after = run(config, frames);
    let (p0, p1) = (training_psnr(&before, frames), training_psnr(&after, frames));
    eprintln!("training-view PSNR: {p0:.2} dB seeded, {p1:.2} dB optimized");
    assert!(p1 > p0 + 1.0, "PSNR {p0:.2} dB before, {p1:.2} dB after optimization");
    let state = after.world.resource::<KeyframeState>();
    assert!(state.updates >= 2 && state.last_loss.is_finite());
}

#[test]
fn keyframes_follow_the_policy() {
    let policy = Config::default().keyframe;
    let pose = Affine3A::IDENTITY;
    assert!(is_keyframe(&policy, 0, &pose, None));
    let last = (10, pose);
    assert!(!is_keyframe(&policy, 12, &pose, Some(&last)));
    assert!(is_keyframe(&policy, 15, &pose, Some(&last)), "every δn = 5 frames");
    let moved = Affine3A::from_translation(Vec3::new(0.11, 0.0, 0.0));
    assert!(is_keyframe(&policy, 11, &moved, Some(&last)), "translation > 0.1 m");
    let turned = Affine3A::from_quat(Quat::from_rotation_y(0.11));
    assert!(is_keyframe(&policy, 11, &turned, Some(&last)), "rotation > 0.1 rad");
    let small = Affine3A::from_quat(Quat::from_rotation_y(0.09));
    assert!(!is_keyframe(&policy, 11, &small, Some(&last)));

    // In a run, keyframes are exactly the frames the policy picks; held-out frames are never keyframes.
    let mut engine = run(Config::default(), 12);
    let mut q = engine.world.query::<&Keyframe>();
    let mut indices: Vec<usize> = q.iter(&engine.world).map(|k| k.frame_index).collect();
    indices.sort();
    // Camera moves 2 cm per frame: keyframes every 5 frames, frame 9 is held out (the 10th frame).
    assert_eq!(indices, [0, 5, 10]);
}

#[test]
fn keyframe_sampling_is_a_seeded_subset() {
    let a = sample_indices(20, 10, 7);
    assert_eq!(a, sample_indices(20, 10, 7));
    assert_ne!(a, sample_indices(20, 10, 8));
    let mut sorted = a.clone();
    sorted.sort();
    sorted.dedup();
    assert_eq!(sorted.len(), 10);
    assert!(sorted.iter().all(|&i| i < 20));
    assert_eq!(sample_indices(3, 10, 1).len(), 3);
}

#[test]
fn each_session_starts_its_optimizer_afresh() {
    let mut engine = run(Config::default(), 12);
    let steps = |engine: &Engine| engine.world.resource::<SplatScene>().moments().steps.clone();
    let keyframes = |engine: &mut Engine| {
        let mut indices: Vec<usize> =
            engine.world.query::<&Keyframe>().iter(&engine.world).map(|k| k.frame_index).collect();
        indices.sort();
        indices
    };
    assert!(steps(&engine).iter().any(|&s| s > 0), "the first session optimized");
    let generation = engine.world.resource::<SplatScene>().generation();

    // A second session of the same wall, further along: its first keyframe update starts every moment from
    // zero and samples no keyframe of the first session.
    engine.attach_frames((12..14).map(|i| frame(i, x_of(i))));
    assert!(steps(&engine).iter().all(|&s| s == 0), "moments reset when the session starts");
    assert!(keyframes(&mut engine).is_empty(), "the first session's keyframes are gone");
    let scene = engine.world.resource::<SplatScene>();
    assert_eq!(scene.rows_changed_since(generation).count(), scene.len(), "every row stamped for a device copy");
    let moments = scene.moments();
    assert!(moments.first.v_means.iter().chain(&moments.second.v_means).all(|m| *m == [0.0; 3]));

    engine.run_feed(|_| {}).unwrap();
    assert_eq!(keyframes(&mut engine), [12]);
    let iterations = Config::default().keyframe.iterations;
    let steps = steps(&engine);
    assert!(steps.iter().any(|&s| s > 0) && steps.iter().all(|&s| s <= iterations), "one update of {iterations}");
}
