//! The Gaussian scene and its renderer handle: the mirror equals the entities after every frame (spawns,
//! optimizer write-backs, pruning, re-labelling, merges), a sync with nothing changed changes nothing, and a
//! renderer a plug-in puts in is the one every stage that renders calls.

mod common;

use bevy_ecs::prelude::*;
use common::{fixture_config, halves};
use dgsg::engine::{Engine, Plugin};
use dgsg_components::gaussian::{Gaussian, OfInstance};
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{
    ImageGrads, RenderOptions, Rendered, SplatBackend, SplatCamera, SplatError, SplatGrads, Subset,
};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

/// A checkered wall at 1.5 m seen from x = 2 cm · i: the same surface frame after frame, so observations
/// associate with the instances of earlier frames.
fn wall_frame(i: usize) -> dgsg_components::Frame {
    let k = dgsg_components::Intrinsics { width: 48, height: 36, fx: 40.0, fy: 40.0, cx: 24.0, cy: 18.0 };
    let x0 = 0.02 * i as f32;
    common::ray_frame(i, k, x0, false, |rx, ry| {
        let (wx, wy) = (x0 + rx * 1.5, ry * 1.5);
        let on = ((wx / 0.1).floor() as i32 + (wy / 0.1).floor() as i32).rem_euclid(2) == 0;
        (1.5, 0, if on { [220, 200, 60] } else { [30, 60, 140] })
    })
}

/// The mirror holds exactly the world's Gaussians, with their values and instances.
fn assert_mirrors_the_world(world: &mut World, frame: usize) {
    let mut query = world.query::<(Entity, &Gaussian, Option<&OfInstance>)>();
    let gaussians: Vec<_> = query.iter(world).map(|(e, g, of)| (e, *g, of.map(|o| o.0))).collect();
    let scene = world.resource::<SplatScene>();
    scene.check_consistency().unwrap_or_else(|e| panic!("frame {frame}: {e}"));
    assert_eq!(scene.len(), gaussians.len(), "frame {frame}");
    for (entity, gaussian, instance) in gaussians {
        let row = scene.row(entity).unwrap_or_else(|| panic!("frame {frame}: {entity:?} has no row"));
        assert_eq!(scene.gaussian(row), gaussian.row(), "frame {frame}: {entity:?}");
        assert_eq!(scene.instance(row), instance, "frame {frame}: {entity:?}");
    }
}

#[test]
fn the_scene_mirrors_the_world_after_every_frame() {
    let mut engine = Engine::new(fixture_config());
    engine.replace_system("perceive", halves).unwrap();
    engine.attach_frames((0..16).map(wall_frame));
    let mut frame = 0;
    let mut pruned = false;
    let mut last_len = 0;
    while engine.step().unwrap() {
        assert_mirrors_the_world(&mut engine.world, frame);
        let len = engine.world.resource::<SplatScene>().len();
        pruned |= len < last_len;
        last_len = len;
        if frame == 6 {
            // Some Gaussians made transparent: the next keyframe prunes them, and rows are swap-removed.
            let mut query = engine.world.query::<&mut Gaussian>();
            for mut g in query.iter_mut(&mut engine.world).step_by(7) {
                g.opacity_logit = -20.0;
            }
        }
        frame += 1;
    }
    assert!(frame >= 14 && last_len > 0);
    let instances = engine.world.query::<&dgsg_components::instance::InstanceId>().iter(&engine.world).count();
    assert_eq!(instances, 2, "the wall's halves are associated across frames");
    assert!(pruned, "the test should see Gaussians pruned");

    // Nothing changed: a sync stamps nothing.
    let generation = engine.world.resource::<SplatScene>().generation();
    dgsg_systems::scene::sync_splat_scene(&mut engine.world);
    assert_eq!(engine.world.resource::<SplatScene>().generation(), generation);

    // A change made outside any schedule, then a full resync.
    let victim = engine.world.resource::<SplatScene>().entity(0);
    engine.world.despawn(victim);
    let mut query = engine.world.query::<&mut Gaussian>();
    for mut g in query.iter_mut(&mut engine.world).take(5) {
        g.mean.x += 0.01;
    }
    dgsg_systems::scene::resync_splat_scene(&mut engine.world);
    assert_mirrors_the_world(&mut engine.world, frame);
}

/// How often each kind of call reached the plug-in's renderer.
#[derive(Default)]
struct Calls {
    instance_renders: AtomicUsize,
    full_renders: AtomicUsize,
    backwards: AtomicUsize,
    prepares: AtomicUsize,
}

/// The CPU renderer, counting its calls.
struct CountingRenderer {
    inner: dgsg_systems::splat::CpuSplat,
    calls: Arc<Calls>,
}

impl SplatBackend for CountingRenderer {
    fn name(&self) -> &str {
        "counting"
    }

    fn prepare(&self, scene: &SplatScene) -> Result<(), SplatError> {
        self.calls.prepares.fetch_add(1, Ordering::SeqCst);
        self.inner.prepare(scene)
    }

    fn render(
        &self,
        scene: &SplatScene,
        subset: Subset,
        camera: &SplatCamera,
        options: &RenderOptions,
    ) -> Result<Rendered, SplatError> {
        let counter = match subset {
            Subset::Instance(_) => &self.calls.instance_renders,
            _ => &self.calls.full_renders,
        };
        counter.fetch_add(1, Ordering::SeqCst);
        self.inner.render(scene, subset, camera, options)
    }

    fn backward(
        &self,
        scene: &SplatScene,
        rendered: &Rendered,
        v_images: &ImageGrads,
    ) -> Result<SplatGrads, SplatError> {
        self.calls.backwards.fetch_add(1, Ordering::SeqCst);
        self.inner.backward(scene, rendered, v_images)
    }
}

struct CountingRendererPlugin(Arc<Calls>);

impl Plugin for CountingRendererPlugin {
    fn build(&self, engine: &mut Engine) {
        engine.set_renderer(CountingRenderer { inner: dgsg_systems::splat::CpuSplat, calls: self.0.clone() });
    }
}

#[test]
fn a_plugin_renderer_is_the_one_every_stage_renders_with() {
    let calls = Arc::new(Calls::default());
    let mut engine = Engine::new(fixture_config());
    engine.replace_system("perceive", halves).unwrap();
    engine.add_plugin(CountingRendererPlugin(calls.clone()));
    // Ten frames: the 10th is held out for evaluation.
    engine.attach_frames((0..10).map(wall_frame));
    engine.run_feed(|_| {}).unwrap();
    let count = |c: &AtomicUsize| c.load(Ordering::SeqCst);
    // Associate renders each candidate instance's mask.
    assert!(count(&calls.instance_renders) > 0, "associate");
    // Optimize renders the keyframes and back-propagates through the same renderer.
    assert!(count(&calls.backwards) > 0, "optimize");
    assert!(count(&calls.full_renders) >= count(&calls.backwards));
    assert!(count(&calls.prepares) > 0, "the renderer is prepared after each sync and optimizer step");

    // Evaluation: every held-out view and keyframe is rendered by it.
    let before = count(&calls.full_renders);
    let metrics = dgsg::metrics::collect_mapping(&mut engine, "map", std::path::Path::new("."), None, None).unwrap();
    let keyframes = engine.world.query::<&dgsg_components::keyframe::Keyframe>().iter(&engine.world).count();
    assert!(metrics.get_f64("recon.psnr").is_some());
    assert_eq!(count(&calls.full_renders) - before, 1 + keyframes, "evaluation");

    // Logging: the rendered view beside the input image.
    engine.world.resource_mut::<dgsg_components::CurrentFrame>().frame = Some(wall_frame(3));
    engine.insert_resource(dgsg::logging::RerunLog { stream: rerun::RecordingStream::disabled() });
    let before = count(&calls.full_renders);
    dgsg::logging::log_map_now(&mut engine.world).unwrap();
    assert_eq!(count(&calls.full_renders) - before, 1, "logging");
}

/// Fails every instance-mask render; everything else goes to the CPU renderer.
struct MaskFailingRenderer;

impl SplatBackend for MaskFailingRenderer {
    fn name(&self) -> &str {
        "mask-failing"
    }

    fn render(
        &self,
        scene: &SplatScene,
        subset: Subset,
        camera: &SplatCamera,
        options: &RenderOptions,
    ) -> Result<Rendered, SplatError> {
        match subset {
            Subset::Instance(_) => Err(SplatError::Settings("the test's renderer refuses masks".into())),
            _ => dgsg_systems::splat::CpuSplat.render(scene, subset, camera, options),
        }
    }

    fn backward(
        &self,
        scene: &SplatScene,
        rendered: &Rendered,
        v_images: &ImageGrads,
    ) -> Result<SplatGrads, SplatError> {
        dgsg_systems::splat::CpuSplat.backward(scene, rendered, v_images)
    }
}

#[test]
fn failed_renders_are_counted_in_run_json_and_the_run_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    common::write_native_frames(&seq, &(0..8).map(wall_frame).collect::<Vec<_>>());
    let mut engine = Engine::new(dgsg_components::Config::default());
    engine.replace_system("perceive", halves).unwrap();
    engine.set_renderer(MaskFailingRenderer);
    let out = dir.path().join("out");
    let options = dgsg::run::RunOptions { out: Some(out.clone()), ..dgsg::run::RunOptions::new(&seq) };
    let report = dgsg::run::replay(&mut engine, &options).unwrap();
    assert_eq!(report.frames, 8, "the run went on");
    let run: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    let failed = run["render_failures"]["associate"].as_u64().unwrap_or(0);
    assert!(failed > 0, "{run}");
    assert!(run["render_failures"].get("optimize").is_none(), "the optimizer's renders did not fail");
}
