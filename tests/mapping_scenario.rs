//! Mapping on the tiny generated scenario with the oracle perception: instance counts against the ground
//! truth, and segmentation under noise against the noise-free run.

mod common;

use dgsg::engine::Engine;
use dgsg::sources::{self, spawn_reader};
use dgsg_components::Config;
use dgsg_components::instance::InstanceId;
use std::path::{Path, PathBuf};

/// The tiny scenario's mapping session, noise-free when `clean`.
fn generate(dir: &Path, clean: bool) -> PathBuf {
    common::generate_mapping_session("tiny", dir, clean)
}

fn replay_metrics(seq: &Path, config: Config) -> dgsg::metrics::Metrics {
    let mut engine = Engine::new(config.clone());
    assert!(dgsg::oracle::install_oracle(&mut engine, seq).unwrap());
    let options = dgsg::run::RunOptions::new(seq);
    dgsg::run::replay(&mut engine, &options).unwrap().metrics
}

/// Replays the mapping session only.
fn map(seq: &Path, config: Config) -> Engine {
    let mut engine = Engine::new(config.clone());
    assert!(dgsg::oracle::install_oracle(&mut engine, seq).unwrap());
    let session = sources::open(seq, &config.source).unwrap().remove(0);
    assert_eq!(session.mode, dgsg_components::SessionMode::Mapping);
    let reader = spawn_reader(session.source, &config.source);
    engine.attach_feed(reader.feed);
    engine.run_feed(|_| {}).unwrap();
    engine
}

#[test]
fn noise_free_objects_become_one_instance_each() {
    let dir = tempfile::tempdir().unwrap();
    let seq = generate(dir.path(), true);
    let mut engine = map(&seq, Config::default());
    let world = &mut engine.world;
    let live = world.query::<&InstanceId>().iter(world).count();
    let scene = dgsg::run::load_scene(&seq).unwrap().unwrap();
    let mapping = &scene.sessions[0].name;
    let objects = scene
        .objects
        .iter()
        .filter(|o| o.role != dgsg::sequence::GtRole::Structure && o.sessions.contains(mapping))
        .count();
    assert_eq!(live, objects);
}

/// Margin of mIoU between the default-noise and the noise-free run. The tiny scenario's oracle misses 5 % of
/// detections, splits and merges 5 %, adds false positives and feature noise; measured 0.977 noise-free, 0.943 with the noise.
const NOISE_MIOU_MARGIN: f64 = 0.10;
/// Training-view PSNR floor on the tiny scenario (160×120, 10 frames; measured 30.1 dB).
const TINY_TRAIN_PSNR_DB: f64 = 27.0;

#[test]
fn default_noise_keeps_segmentation_close_to_the_noise_free_run() {
    let dir = tempfile::tempdir().unwrap();
    let clean = replay_metrics(&generate(&dir.path().join("clean"), true), Config::default());
    let noisy = replay_metrics(&generate(&dir.path().join("noisy"), false), Config::default());
    let (c, n) = (clean.get_f64("semseg.miou").unwrap(), noisy.get_f64("semseg.miou").unwrap());
    eprintln!(
        "tiny mIoU: noise-free {c:.3}, default noise {n:.3}; train PSNR {:.2} dB",
        noisy.get_f64("recon.psnr_train").unwrap()
    );
    assert!(c > 0.8, "noise-free mIoU {c}");
    assert!(n >= c - NOISE_MIOU_MARGIN, "default-noise mIoU {n} vs noise-free {c}");
    assert!(noisy.get_f64("recon.psnr_train").unwrap() > TINY_TRAIN_PSNR_DB);
    assert!(noisy.get_f64("recon.psnr").is_some(), "held-out frames are evaluated");
}

#[test]
fn mapping_renders_the_measured_depth_closer_than_its_seeds() {
    // The seeds sit on the measured points but render their blend of round 1.5 cm Gaussians; the mapping
    // loss's depth term fits what the map renders. Scored on the held-out frame, which neither saw.
    let dir = tempfile::tempdir().unwrap();
    let seq = generate(dir.path(), true);
    let mut seeds_only = Config::default();
    seeds_only.keyframe.iterations = 0;
    let depth_l1 = |config: Config| {
        let m = replay_metrics(&seq, config);
        (m.get_f64("recon.depth_l1_cm").unwrap(), m.get_f64("recon.depth_covered").unwrap())
    };
    let (seeded, _) = depth_l1(seeds_only);
    let (mapped, covered) = depth_l1(Config::default());
    eprintln!("tiny held-out depth L1: seeds {seeded:.2} cm, mapped {mapped:.2} cm ({:.1} % covered)", 100.0 * covered);
    assert!(mapped < 0.8 * seeded, "mapped {mapped} cm against the seeds' {seeded} cm");
    assert!(covered > 0.9, "the rendered depth covers {covered} of the measured pixels");
}
