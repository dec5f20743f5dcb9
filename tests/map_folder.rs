//! The map folder (issue 15): save → load → save is byte-identical, a loaded map continues as the map in
//! memory would, and `dgsg update` on a saved map scores a revisit as `dgsg run` does.

mod common;

use common::engine_with_oracle;
use dgsg::engine::Engine;
use dgsg::run::{RunOptions, replay};
use dgsg_components::{Config, SessionMode};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Every file of a map's current generation, by path.
fn generation_files(map: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    common::files_under(&dgsg::map::current_generation(map).unwrap())
}

fn assert_same_files(a: &Path, b: &Path) {
    let (fa, fb) = (generation_files(a), generation_files(b));
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    let differing: Vec<&PathBuf> = fa.iter().filter(|(name, bytes)| *bytes != &fb[*name]).map(|(n, _)| n).collect();
    assert!(differing.is_empty(), "{differing:?} differ between {} and {}", a.display(), b.display());
}

#[test]
fn save_load_save_is_byte_identical() {
    let dir = tempfile::tempdir().unwrap();
    let seq = common::generate_tiny(dir.path());
    let first = dir.path().join("first");
    let options =
        RunOptions { map: Some(first.clone()), only_mode: Some(SessionMode::Mapping), ..RunOptions::new(&seq) };
    // With the keyframes, which a default save leaves out, so that their files round trip too.
    let mut config = Config::default();
    config.map.keyframes = true;
    let mut engine = engine_with_oracle(config.clone(), &seq);
    replay(&mut engine, &options).unwrap();

    let mut loaded = engine_with_oracle(config, &seq);
    let info = dgsg::map::load(&mut loaded.world, &first).unwrap();
    assert!(
        info.counts.gaussians > 1000 && info.counts.instances > 3 && info.counts.keyframes > 0,
        "{:?}",
        info.counts
    );
    let second = dir.path().join("second");
    dgsg::map::save(&mut loaded.world, &second).unwrap();
    assert_same_files(&first, &second);
    let manifest = |m: &Path| std::fs::read(m.join("manifest.json")).unwrap();
    assert_eq!(manifest(&first), manifest(&second));
}

/// A map as a set, independent of the order of its rows and entities: every Gaussian with its instance,
/// session, seeding voxel and Adam moments; every voxel with its statistics and its Gaussian's parameters;
/// and the documents that do not depend on row order.
#[derive(Debug, PartialEq)]
struct Canonical {
    gaussians: Vec<Vec<u32>>,
    voxels: Vec<Vec<u32>>,
    documents: BTreeMap<PathBuf, Vec<u8>>,
}

fn canonical(map: &Path) -> Canonical {
    use dgsg_components::gaussian::{SeededBy, SpawnedIn};
    use dgsg_components::scene::SplatScene;
    use dgsg_components::voxel::{BlockCoord, VoxelBlock};
    let config = dgsg::map::map_config(map).unwrap();
    let mut engine = Engine::new(config);
    dgsg::map::load(&mut engine.world, map).unwrap();
    let world = &mut engine.world;
    let ids: std::collections::HashMap<_, _> = world
        .query::<(bevy_ecs::entity::Entity, &dgsg_components::instance::InstanceId)>()
        .iter(world)
        .map(|(e, id)| (e, id.0))
        .collect();
    let coords: std::collections::HashMap<_, _> =
        world.query::<(bevy_ecs::entity::Entity, &BlockCoord)>().iter(world).map(|(e, c)| (e, c.0)).collect();
    let blocks: Vec<(BlockCoord, VoxelBlock)> =
        world.query::<(&BlockCoord, &VoxelBlock)>().iter(world).map(|(c, b)| (*c, b.clone())).collect();
    let scene = world.resource::<SplatScene>();
    let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<u32>>();
    let row_key = |r: u32| {
        let g = scene.gaussian(r);
        let mut k = bits(&[g.mean, g.log_scale, g.sh0].concat());
        k.extend(bits(&g.rotation));
        k.push(g.opacity_logit.to_bits());
        k
    };
    let m = scene.moments();
    let mut gaussians = Vec::new();
    for r in 0..scene.len() as u32 {
        let e = scene.entity(r);
        let mut k = row_key(r);
        k.push(scene.instance(r).map_or(0, |i| ids[&i]));
        k.push(world.get::<SpawnedIn>(e).map_or(u32::MAX, |s| s.0));
        if let Some(seed) = world.get::<SeededBy>(e) {
            k.extend(coords[&seed.block].to_array().map(|c| c as u32));
            k.push(u32::from(seed.voxel));
        }
        let i = r as usize;
        for grads in [&m.first, &m.second] {
            k.extend(bits(&[grads.v_means[i], grads.v_log_scales[i], grads.v_sh0[i]].concat()));
            k.extend(bits(&grads.v_rotations[i]));
            k.push(grads.v_opacity_logits[i].to_bits());
        }
        k.push(m.steps[i]);
        gaussians.push(k);
    }
    gaussians.sort();
    let mut voxels = Vec::new();
    for (coord, block) in &blocks {
        for (i, v) in block.voxels.iter().enumerate() {
            let mut k: Vec<u32> = coord.0.to_array().map(|c| c as u32).to_vec();
            k.push(i as u32);
            k.extend(v.candidate_ids);
            k.extend(v.candidate_hits);
            k.extend([v.total_hits, v.seen]);
            if let Some(row) = v.gaussian.and_then(|g| scene.row(g)) {
                k.extend(row_key(row));
            }
            voxels.push(k);
        }
    }
    voxels.sort();
    let mut documents = generation_files(map);
    for row_ordered in ["contents.json", "gaussians.ply", "gaussian_state.bin", "voxels.bin"] {
        documents.remove(Path::new(row_ordered));
    }
    Canonical { gaussians, voxels, documents }
}

/// The same map: the same sets (whatever the order), and then the same files, byte for byte.
fn assert_same_map(a: &Path, b: &Path) {
    let (ca, cb) = (canonical(a), canonical(b));
    assert_eq!(ca.gaussians.len(), cb.gaussians.len());
    let differing = ca.gaussians.iter().zip(&cb.gaussians).filter(|(x, y)| x != y).count();
    if differing > 0 {
        // Diagnosis: match Gaussians by their seeding voxel and compare the parameters.
        let by_seed = |c: &Canonical| -> BTreeMap<Vec<u32>, Vec<u32>> {
            c.gaussians.iter().filter(|k| k.len() > 45).map(|k| (k[16..20].to_vec(), k.clone())).collect()
        };
        let (sa, sb) = (by_seed(&ca), by_seed(&cb));
        let common: Vec<_> = sa.keys().filter(|k| sb.contains_key(*k)).collect();
        let mut worst = 0f32;
        let mut params_differ = 0;
        for k in &common {
            let (x, y) = (&sa[*k], &sb[*k]);
            let d = (0..14).map(|i| (f32::from_bits(x[i]) - f32::from_bits(y[i])).abs()).fold(0.0, f32::max);
            if d > 0.0 {
                params_differ += 1;
            }
            worst = worst.max(d);
        }
        panic!(
            "{differing} of {} sorted Gaussians differ; by seed: {} common of {} / {}, {params_differ} with other parameters, largest difference {worst}",
            ca.gaussians.len(),
            common.len(),
            sa.len(),
            sb.len()
        );
    }
    assert!(ca.voxels == cb.voxels, "the voxel grids differ");
    let differing: Vec<&PathBuf> =
        ca.documents.iter().filter(|(name, bytes)| cb.documents.get(*name) != Some(*bytes)).map(|(n, _)| n).collect();
    assert!(differing.is_empty(), "{differing:?} differ");
    assert_eq!(ca.documents.len(), cb.documents.len());
    assert_same_files(a, b);
}

#[test]
fn mapping_continued_on_a_loaded_map_equals_continuing_in_memory() {
    let dir = tempfile::tempdir().unwrap();
    let seq = common::generate_tiny(dir.path());
    // The mapping session in two parts: its first five frames, then the rest.
    let mut first_part = Config::default();
    first_part.source.max_frames = 5;
    let mut second_part = Config::default();
    second_part.source.first_frame = 5;
    let options = |map: &Path| RunOptions {
        map: Some(map.to_path_buf()),
        only_mode: Some(SessionMode::Mapping),
        ..RunOptions::new(&seq)
    };

    let in_memory = dir.path().join("in_memory");
    let mut engine = engine_with_oracle(first_part.clone(), &seq);
    replay(&mut engine, &RunOptions { only_mode: Some(SessionMode::Mapping), ..RunOptions::new(&seq) }).unwrap();
    engine.world.insert_resource(second_part.clone());
    replay(&mut engine, &options(&in_memory)).unwrap();

    let saved = dir.path().join("saved");
    let mut engine = engine_with_oracle(first_part, &seq);
    replay(&mut engine, &options(&saved)).unwrap();
    drop(engine);
    let mut engine = engine_with_oracle(second_part, &seq);
    dgsg::map::load(&mut engine.world, &saved).unwrap();
    replay(&mut engine, &options(&saved)).unwrap();

    let sessions = dgsg::map::read_manifest(&saved).unwrap().sessions;
    assert_eq!(sessions.iter().map(|s| s.frames).collect::<Vec<_>>(), [5, 5], "{sessions:?}");
    assert_same_map(&in_memory, &saved);
}

#[test]
fn update_on_a_saved_map_scores_the_revisit_as_run_does() {
    let dir = tempfile::tempdir().unwrap();
    let seq = common::generate_tiny(dir.path());
    let whole = dir.path().join("whole");
    let out_whole = dir.path().join("out_whole");
    let mut engine = engine_with_oracle(Config::default(), &seq);
    let report =
        replay(&mut engine, &RunOptions { map: Some(whole.clone()), out: Some(out_whole), ..RunOptions::new(&seq) })
            .unwrap();
    drop(engine);

    let map = dir.path().join("map");
    let mut engine = engine_with_oracle(Config::default(), &seq);
    replay(
        &mut engine,
        &RunOptions { map: Some(map.clone()), only_mode: Some(SessionMode::Mapping), ..RunOptions::new(&seq) },
    )
    .unwrap();
    drop(engine);
    let mut engine = engine_with_oracle(dgsg::map::map_config(&map).unwrap(), &seq);
    dgsg::map::load(&mut engine.world, &map).unwrap();
    let updated = replay(
        &mut engine,
        &RunOptions { map: Some(map.clone()), only_mode: Some(SessionMode::Revisit), ..RunOptions::new(&seq) },
    )
    .unwrap();

    // Every revisit, change and relocalization figure agrees (times aside).
    let timed = |k: &str| k.contains("_ms") || k.ends_with("_s") || k.contains("_s_") || k.contains("latency");
    let scored = |k: &str| k.starts_with("revisit.") || k.starts_with("dynamic.") || k.starts_with("reloc.");
    let mut compared = 0;
    for (key, value) in &report.metrics.0 {
        if scored(key) && !timed(key) {
            assert_eq!(updated.metrics.0.get(key), Some(value), "{key}");
            compared += 1;
        }
    }
    assert!(compared > 30, "only {compared} metrics compared");
    assert!(report.metrics.0.contains_key("dynamic.success"));
    assert_same_map(&whole, &map);
}

#[test]
fn keyframes_kept_for_other_tools_change_nothing_a_revisit_does() {
    let dir = tempfile::tempdir().unwrap();
    let seq = common::generate_tiny(dir.path());
    let mut with_keyframes = Config::default();
    with_keyframes.map.keyframes = true;
    let mut revisits = Vec::new();
    let mut sizes = Vec::new();
    for (name, config) in [("default", Config::default()), ("keyframes", with_keyframes)] {
        let map = dir.path().join(name);
        let mut engine = engine_with_oracle(config.clone(), &seq);
        let mapped = replay(
            &mut engine,
            &RunOptions { map: Some(map.clone()), only_mode: Some(SessionMode::Mapping), ..RunOptions::new(&seq) },
        )
        .unwrap();
        sizes.push(mapped.metrics.0["map.bytes"].as_f64().unwrap());
        drop(engine);
        let mut engine = engine_with_oracle(dgsg::map::map_config(&map).unwrap(), &seq);
        let loaded = dgsg::map::load(&mut engine.world, &map).unwrap();
        // No map keeps the optimizer's moments: the next session starts them afresh.
        let moments = engine.world.resource::<dgsg_components::scene::SplatScene>().moments().steps.clone();
        assert!(moments.iter().all(|&s| s == 0));
        assert_eq!(loaded.counts.keyframes == 0, name == "default", "{name}: {} keyframes", loaded.counts.keyframes);
        let updated =
            replay(&mut engine, &RunOptions { only_mode: Some(SessionMode::Revisit), ..RunOptions::new(&seq) })
                .unwrap();
        revisits.push(updated.metrics);
    }
    assert!(sizes[0] < sizes[1], "without keyframes {} B, with {} B", sizes[0], sizes[1]);
    // The revisit drops the loaded keyframes when it starts: every figure it scores is the same.
    let timed = |k: &str| k.contains("_ms") || k.ends_with("_s") || k.contains("_s_") || k.contains("latency");
    let mut compared = 0;
    for (key, value) in &revisits[0].0 {
        // `map.*` sizes what each save keeps (the keyframes, and `keyframes = true` in its config.toml).
        if !timed(key) && !key.starts_with("runtime.") && !key.starts_with("map.") {
            assert_eq!(revisits[1].0.get(key), Some(value), "{key}");
            compared += 1;
        }
    }
    assert!(compared > 40, "{compared} metrics compared");
}
