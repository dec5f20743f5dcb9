//! Fuzzing the map loaders (issue 15): the PLY reader, `manifest.json`, and every file of a map generation
//! handed to its decoder damaged (past the CRC check, which would otherwise refuse them first). No case may
//! panic; every failure is an error that names the file. `DGSG_FUZZ_CASES` runs more cases.

mod common;

use dgsg::fuzz::{cases_from_env, fuzz_cases, fuzz_cases_repaired, repair_png_checksums, seed_from_env};
use dgsg_components::Config;
use std::path::{Path, PathBuf};

/// A small map: one frame of the tiny scenario on 10 cm voxels (a few hundred Gaussians), so that a case
/// costs milliseconds.
fn small_map(dir: &Path) -> PathBuf {
    let seq = common::generate_tiny(dir);
    let mut config = Config::default();
    config.source.max_frames = 2;
    config.voxel.size = 0.1;
    // The keyframes' files too, so that their readers are fuzzed.
    config.map.keyframes = true;
    let map = dir.join("map");
    let mut engine = common::engine_with_oracle(config, &seq);
    let options = dgsg::run::RunOptions {
        map: Some(map.clone()),
        only_mode: Some(dgsg_components::SessionMode::Mapping),
        ..dgsg::run::RunOptions::new(&seq)
    };
    dgsg::run::replay(&mut engine, &options).unwrap();
    map
}

#[test]
fn ply_reader_never_panics() {
    let dir = tempfile::tempdir().unwrap();
    let map = small_map(dir.path());
    let ply = dgsg::map::current_generation(&map).unwrap().join("gaussians.ply");
    let binary = std::fs::read(&ply).unwrap();
    let gaussians = dgsg::map::ply::read(&ply, &binary).unwrap();
    assert!(gaussians.rows.len() > 50, "{} Gaussians", gaussians.rows.len());
    // The same Gaussians as ASCII, the other format tools write.
    let mut ascii = String::from("ply\nformat ascii 1.0\nelement vertex 40\n");
    for name in dgsg::map::ply::INRIA_PROPERTIES {
        ascii.push_str(&format!("property float {name}\n"));
    }
    ascii.push_str("property uint instance_id\nend_header\n");
    for g in gaussians.rows.iter().take(40) {
        let v = [g.mean, [0.0; 3], g.sh0].concat();
        let w = [vec![g.opacity_logit], g.log_scale.to_vec(), g.rotation.to_vec()].concat();
        let words: Vec<String> = v.iter().chain(&w).map(|x| x.to_string()).collect();
        ascii.push_str(&format!("{} 3\n", words.join(" ")));
    }
    assert_eq!(dgsg::map::ply::read(Path::new("a.ply"), ascii.as_bytes()).unwrap().rows.len(), 40);
    let seed = seed_from_env(15);
    let cases = cases_from_env(400);
    // A whole file of 60 Gaussians, so that the cases reach every record and the file's end.
    let ids: Vec<u32> = gaussians.instance_ids.as_ref().unwrap().iter().take(60).copied().collect();
    let small = dgsg::map::ply::write(&gaussians.rows[..60], &ids);
    for (name, valid) in [("binary", &small[..]), ("ascii", ascii.as_bytes())] {
        let report = fuzz_cases(seed, cases, valid, |bytes| {
            if let Err(e) = dgsg::map::ply::read(Path::new("fuzz.ply"), bytes) {
                assert!(e.to_string().contains("fuzz.ply"), "{e}");
            }
        });
        report.assert_no_failures(&format!("PLY reader ({name})"));
    }
}

#[test]
fn map_loaders_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let map = small_map(dir.path());
    let gen_dir = dgsg::map::current_generation(&map).unwrap();
    let config = dgsg::map::map_config(&map).unwrap();
    // The valid generation loads through the same entry point the cases use.
    let mut engine = dgsg::engine::Engine::bare(config.clone());
    dgsg::map::restore_unverified(&mut engine.world, &gen_dir).unwrap();
    let seed = seed_from_env(1515);
    // Large files get fewer cases: each case rewrites the file.
    let files = common::files_under(&gen_dir);
    assert!(files.contains_key(Path::new("voxels.bin")) && files.keys().any(|f| f.starts_with("keyframes")));
    let scratch = dir.path().join("scratch");
    common::copy_dir(&gen_dir, &scratch);
    for (file, valid) in files.iter().filter(|(f, _)| !f.ends_with("config.toml")) {
        let file = file.display().to_string();
        let cases = cases_from_env(if valid.len() > 200_000 { 20 } else { 60 });
        let target = scratch.join(&file);
        // PNG chunks carry CRCs: repaired, the damaged pixels reach the decoder and the size checks.
        let repair: dgsg::fuzz::Repair = if file.ends_with(".png") { repair_png_checksums } else { |_| {} };
        let report = fuzz_cases_repaired(seed, cases, valid, repair, |bytes| {
            std::fs::write(&target, bytes).unwrap();
            let mut engine = dgsg::engine::Engine::bare(config.clone());
            if let Err(e) = dgsg::map::restore_unverified(&mut engine.world, &scratch) {
                // Every error names the generation's folder (the file it read, or the name it refused).
                let message = format!("{e:#}");
                assert!(message.contains(&*scratch.to_string_lossy()), "{file}: {message}");
            }
        });
        std::fs::write(&target, valid).unwrap();
        report.assert_no_failures(&format!("map loader ({file})"));
    }
    // The manifest, through the public loader (a damaged manifest must not be trusted to name a folder).
    let manifest = std::fs::read(map.join("manifest.json")).unwrap();
    let report = fuzz_cases(seed, cases_from_env(200), &manifest, |bytes| {
        std::fs::write(map.join("manifest.json"), bytes).unwrap();
        let mut engine = dgsg::engine::Engine::bare(config.clone());
        if let Err(e) = dgsg::map::load(&mut engine.world, &map) {
            assert!(format!("{e:#}").contains("manifest.json") || format!("{e:#}").contains("gen-"), "{e:#}");
        }
    });
    report.assert_no_failures("map manifest");
}
