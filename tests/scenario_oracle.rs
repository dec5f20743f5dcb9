//! The oracle perception: measured noise rates against the configured ones over many synthetic frames,
//! exact detections without noise, determinism, and the hook into the engine on a generated sequence.

use dgsg::oracle::{OracleNoise, OraclePerception, OracleTextEncoder, install_oracle, oracle_for_sequence};
use dgsg::scenario::layout::FLOOR_ID;
use dgsg_components::Frame;
use dgsg_components::backend::{Perception, TextEncoder};
use dgsg_components::frame::{Intrinsics, Observation};
use dgsg_components::image::{ColorImage, DepthImage, LabelImage};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

const W: u32 = 160;
const H: u32 = 120;

/// Rectangles [x0, y0, x1, y1) with their ids, on a floor background.
fn frame(index: usize, timestamp: f64, rects: &[(u16, [u32; 4])]) -> Frame {
    let mut labels = LabelImage::filled(W, H, FLOOR_ID);
    for &(id, [x0, y0, x1, y1]) in rects {
        for y in y0..y1 {
            for x in x0..x1 {
                labels.pixels[(y * W + x) as usize] = id;
            }
        }
    }
    Frame {
        index,
        timestamp,
        intrinsics: Intrinsics { width: W, height: H, fx: 100.0, fy: 100.0, cx: 80.0, cy: 60.0 },
        color: ColorImage::filled(W, H, [0, 0, 0]),
        depth: DepthImage::filled(W, H, 1.0),
        world_from_camera: Some(glam::Affine3A::IDENTITY),
        odometry_world_from_camera: None,
        gt_instances: Some(labels),
    }
}

/// Twelve separated 30 × 24 rectangles, ids 1–12.
fn grid() -> Vec<(u16, [u32; 4])> {
    (0..12u32)
        .map(|i| {
            let (c, r) = (i % 4, i / 4);
            (i as u16 + 1, [4 + c * 39, 4 + r * 39, 34 + c * 39, 28 + r * 39])
        })
        .collect()
}

fn categories() -> HashMap<u16, String> {
    let names = ["mug", "chair", "coffee table", "book"];
    (1..=12u16).map(|id| (id, names[id as usize % 4].to_string())).collect()
}

fn quiet() -> OracleNoise {
    OracleNoise {
        seed: Some(7),
        min_area: 50,
        miss_rate: 0.0,
        boundary_px: 0,
        split_rate: 0.0,
        merge_rate: 0.0,
        false_positives_per_frame: 0.0,
        feature_noise: 0.0,
        feature_dim: 64,
    }
}

fn oracle(noise: OracleNoise) -> OraclePerception {
    OraclePerception::new(noise, categories(), BTreeSet::from([FLOOR_ID]))
}

/// The ids under an observation's mask, with pixel counts.
fn ids_under(o: &Observation, f: &Frame) -> BTreeMap<u16, u32> {
    let labels = f.gt_instances.as_ref().unwrap();
    let mut out = BTreeMap::new();
    for (i, &m) in o.mask.pixels.iter().enumerate() {
        if m {
            *out.entry(labels.pixels[i]).or_insert(0) += 1;
        }
    }
    out
}

fn run(noise: OracleNoise, rects: &[(u16, [u32; 4])], frames: usize) -> Vec<(Frame, Vec<Observation>)> {
    let mut o = oracle(noise);
    (0..frames)
        .map(|i| {
            let f = frame(i, i as f64 / 30.0, rects);
            let obs = o.detect(&f).unwrap();
            (f, obs)
        })
        .collect()
}

#[test]
fn without_noise_every_object_is_detected_exactly() {
    let results = run(quiet(), &grid(), 3);
    let encoder = OracleTextEncoder::new(64);
    for (f, obs) in &results {
        assert_eq!(obs.len(), 12);
        for (o, &(id, rect)) in obs.iter().zip(&grid()) {
            assert_eq!(ids_under(o, f), BTreeMap::from([(id, 720)]));
            assert_eq!((o.bbox, o.area), (rect, 720));
            assert_eq!(o.mask.width, W);
            let label = o.label.clone().unwrap();
            assert_eq!(label, categories()[&id]);
            assert_eq!(o.feature, encoder.encode(&label).unwrap());
            assert!(o.score > 0.0 && o.score <= 1.0);
        }
    }
}

#[test]
fn small_and_structure_regions_are_not_detected() {
    let rects = [(1, [10, 10, 15, 15]), (2, [40, 40, 80, 80])];
    let results = run(quiet(), &rects, 1);
    let (f, obs) = &results[0];
    assert_eq!(obs.len(), 1, "5×5 px is below min_area and the floor is structure");
    assert_eq!(ids_under(&obs[0], f).keys().copied().collect::<Vec<_>>(), vec![2]);
}

#[test]
fn missed_detections_happen_at_the_configured_rate() {
    let results = run(OracleNoise { miss_rate: 0.2, ..quiet() }, &grid(), 500);
    let detected: usize = results.iter().map(|(_, o)| o.len()).sum();
    let rate = 1.0 - detected as f64 / (500.0 * 12.0);
    // σ of the estimate is √(0.2·0.8/6000) ≈ 0.005; the tolerance is six of those.
    assert!((rate - 0.2).abs() < 0.03, "{rate}");
}

#[test]
fn splits_happen_at_the_configured_rate_and_halve_the_object() {
    let results = run(OracleNoise { split_rate: 0.25, ..quiet() }, &grid(), 400);
    let mut split = 0;
    for (f, obs) in &results {
        let mut per_id: BTreeMap<u16, Vec<u32>> = BTreeMap::new();
        for o in obs {
            let ids = ids_under(o, f);
            assert_eq!(ids.len(), 1, "a piece covers one object");
            per_id.entry(*ids.keys().next().unwrap()).or_default().push(o.area);
        }
        assert_eq!(per_id.len(), 12);
        for areas in per_id.values() {
            assert_eq!(areas.iter().sum::<u32>(), 720, "the pieces partition the mask");
            if areas.len() == 2 {
                split += 1;
                assert!(areas.iter().all(|&a| a >= 25));
            }
        }
    }
    let rate = split as f64 / (400.0 * 12.0);
    assert!((rate - 0.25).abs() < 0.03, "{rate}");
}

#[test]
fn merges_happen_at_the_configured_rate_with_touching_neighbours() {
    // Six pairs of touching rectangles: (1, 2), (3, 4), … side by side.
    let rects: Vec<(u16, [u32; 4])> = (0..6u32)
        .flat_map(|p| {
            let (x, y) = (4 + (p % 3) * 52, 10 + (p / 3) * 50);
            [(2 * p as u16 + 1, [x, y, x + 24, y + 30]), (2 * p as u16 + 2, [x + 24, y, x + 48, y + 30])]
        })
        .collect();
    let results = run(OracleNoise { merge_rate: 0.3, ..quiet() }, &rects, 500);
    let mut merged = 0;
    for (f, obs) in &results {
        for o in obs {
            let ids = ids_under(o, f);
            if ids.len() == 2 {
                let pair: Vec<u16> = ids.keys().copied().collect();
                assert_eq!(pair[1], pair[0] + 1, "only neighbours merge");
                assert_eq!(pair[0] % 2, 1);
                merged += 1;
            }
        }
        let covered: u32 = obs.iter().map(|o| o.area).sum();
        assert_eq!(covered, 12 * 720, "merging loses no pixel");
    }
    // The first of each pair draws the merge; the second then has no free neighbour.
    let rate = merged as f64 / (500.0 * 6.0);
    assert!((rate - 0.3).abs() < 0.04, "{rate}");
}

#[test]
fn false_positives_arrive_at_the_configured_mean() {
    let results = run(OracleNoise { false_positives_per_frame: 0.5, ..quiet() }, &grid(), 600);
    let spurious: usize = results.iter().map(|(_, o)| o.len() - 12).sum();
    let mean = spurious as f64 / 600.0;
    // Poisson σ of the mean: √(0.5/600) ≈ 0.03.
    assert!((mean - 0.5).abs() < 0.12, "{mean}");
    let vocabulary: BTreeSet<String> = categories().into_values().collect();
    for (_, obs) in &results {
        for o in &obs[12..] {
            assert!(vocabulary.contains(o.label.as_ref().unwrap()));
            assert!(o.score < 0.6, "spurious detections score lower");
            assert!(o.area > 0);
        }
    }
}

#[test]
fn boundaries_erode_and_dilate_within_the_configured_radius() {
    let results = run(OracleNoise { boundary_px: 2, ..quiet() }, &grid(), 200);
    let mut radii = BTreeMap::new();
    for (_, obs) in &results {
        for (o, &(_, [x0, y0, x1, y1])) in obs.iter().zip(&grid()) {
            let r = x0 as i32 - o.bbox[0] as i32;
            assert!((-2..=2).contains(&r), "{r}");
            assert_eq!(
                o.bbox,
                [(x0 as i32 - r) as u32, (y0 as i32 - r) as u32, (x1 as i32 + r) as u32, (y1 as i32 + r) as u32]
            );
            assert_eq!(o.area as i32, (30 + 2 * r) * (24 + 2 * r), "a rectangle stays a rectangle");
            *radii.entry(r).or_insert(0) += 1;
        }
    }
    assert_eq!(radii.len(), 5, "every radius occurs: {radii:?}");
    for (r, n) in &radii {
        let share = *n as f64 / (200.0 * 12.0);
        assert!((share - 0.2).abs() < 0.04, "radius {r}: {share}");
    }
}

#[test]
fn feature_noise_has_the_configured_strength() {
    let sigma = 0.3f32;
    let results = run(OracleNoise { feature_noise: sigma, feature_dim: 128, ..quiet() }, &grid(), 100);
    let encoder = OracleTextEncoder::new(128);
    let mut cosines = Vec::new();
    for (_, obs) in &results {
        for o in obs {
            let clean = encoder.encode(o.label.as_ref().unwrap()).unwrap();
            let norm: f32 = o.feature.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!((norm - 1.0).abs() < 1e-4);
            cosines.push(o.feature.iter().zip(&clean).map(|(a, b)| a * b).sum::<f32>() as f64);
        }
    }
    let mean = cosines.iter().sum::<f64>() / cosines.len() as f64;
    let expected = 1.0 / (1.0 + (sigma * sigma) as f64).sqrt();
    assert!((mean - expected).abs() < 0.01, "{mean} vs {expected}");
    // Noisy features still point at their own category rather than another.
    let other = encoder.encode("chair").unwrap();
    let mugs: Vec<&Observation> =
        results.iter().flat_map(|(_, o)| o).filter(|o| o.label.as_deref() == Some("mug")).collect();
    assert!(mugs.iter().all(|o| { o.feature.iter().zip(&other).map(|(a, b)| a * b).sum::<f32>() < 0.6 }));
}

#[test]
fn noise_is_a_function_of_seed_frame_and_object() {
    let noisy = OracleNoise {
        miss_rate: 0.3,
        boundary_px: 2,
        split_rate: 0.3,
        false_positives_per_frame: 1.0,
        feature_noise: 0.3,
        ..quiet()
    };
    let summary = |obs: &[Observation]| obs.iter().map(|o| (o.bbox, o.area, o.feature.clone())).collect::<Vec<_>>();
    let f = frame(3, 0.1, &grid());
    let a = oracle(noisy.clone()).detect(&f).unwrap();
    // Another oracle, after other frames: the same frame gives the same detections.
    let mut b_oracle = oracle(noisy.clone());
    for i in 0..5 {
        b_oracle.detect(&frame(i + 10, 2.0 + i as f64, &grid())).unwrap();
    }
    assert_eq!(summary(&a), summary(&b_oracle.detect(&f).unwrap()));
    // The same index in another session (another timestamp) is noised differently, as is another seed.
    assert_ne!(summary(&a), summary(&oracle(noisy.clone()).detect(&frame(3, 3600.1, &grid())).unwrap()));
    assert_ne!(summary(&a), summary(&oracle(OracleNoise { seed: Some(8), ..noisy }).detect(&f).unwrap()));
}

#[test]
fn a_frame_without_instances_is_an_error() {
    let mut f = frame(0, 0.0, &grid());
    f.gt_instances = None;
    let e = oracle(quiet()).detect(&f).unwrap_err().to_string();
    assert!(e.contains("oracle") && e.contains("instance"), "{e}");
}

#[derive(bevy_ecs::resource::Resource, Default)]
struct Seen {
    frames: usize,
    observations: usize,
    labels: BTreeSet<String>,
}

fn count_observations(
    current: bevy_ecs::system::Res<dgsg_components::CurrentFrame>,
    mut seen: bevy_ecs::system::ResMut<Seen>,
) {
    // The Graph stage also runs once, frameless, at each session's end.
    if current.frame.is_none() {
        return;
    }
    seen.frames += 1;
    seen.observations += current.observations.len();
    seen.labels.extend(current.observations.iter().filter_map(|o| o.label.clone()));
}

#[test]
fn the_engine_perceives_a_generated_sequence_through_the_oracle() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("tiny");
    dgsg::scenario::write::generate_file(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/tiny.toml"),
        &dir,
        false,
    )
    .unwrap();
    let oracle = oracle_for_sequence(&dir).expect("a generated sequence has an oracle");
    assert_eq!(oracle.noise().miss_rate, 0.05, "settings come from the scenario's [perception]");
    assert!(oracle_for_sequence(tmp.path()).is_none(), "no sequence, no oracle");

    let mut config = dgsg_components::Config::default();
    // One optimization iteration per keyframe: this test is about perception, not the map's quality.
    config.keyframe.iterations = 1;
    let mut engine = dgsg::Engine::new(config.clone());
    assert!(install_oracle(&mut engine, &dir).unwrap());
    engine.insert_resource(Seen::default());
    // Graph runs on every frame (Integrate skips the frames a mapping session holds out).
    engine.add_systems(dgsg_components::Stage::Graph, count_observations);
    let options = dgsg::run::RunOptions::new(dir.clone());
    dgsg::run::replay(&mut engine, &options).unwrap();
    let seen = engine.world.resource::<Seen>();
    assert_eq!(seen.frames, 16);
    // Seven objects, most visible in most frames.
    assert!(seen.observations > 40, "{}", seen.observations);
    for label in ["table", "mug", "chair"] {
        assert!(seen.labels.contains(label), "{:?}", seen.labels);
    }
    assert!(!seen.labels.iter().any(|l| l == "wall" || l == "floor" || l == "ceiling"));
}
