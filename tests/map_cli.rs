//! The map folder from the command line (issue 15): `dgsg map / update / query / render / export / import`,
//! crash safety under kills at every step of a save, clear errors for corrupt, truncated and newer maps, and
//! real clients (Python's `plyfile`) reading and writing the PLY.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn dgsg(args: &[&dyn AsRef<std::ffi::OsStr>]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dgsg"));
    c.env("RUST_LOG", "error").args(args.iter().map(|a| a.as_ref()));
    c.output().unwrap()
}

fn ok(out: Output) -> String {
    assert!(out.status.success(), "{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn failed(out: Output) -> String {
    assert!(!out.status.success(), "expected a failure: {}", String::from_utf8_lossy(&out.stdout));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The tiny scenario generated once per test, and a map of its mapping session.
fn tiny_map(dir: &Path) -> (PathBuf, PathBuf) {
    let seq = common::generate_tiny(dir);
    let map = dir.join("map");
    ok(dgsg(&[&"map", &seq, &"--map", &map, &"--quiet"]));
    (seq, map)
}

fn python() -> String {
    std::env::var("DGSG_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn generation(map: &Path) -> u64 {
    dgsg::map::read_manifest(map).unwrap().generation
}

/// Loads the map in a fresh engine (the check every kill must pass).
fn loads(map: &Path) -> Result<dgsg::map::Loaded, String> {
    let config = dgsg::map::map_config(map).map_err(|e| format!("{e:#}"))?;
    let mut engine = dgsg::engine::Engine::new(config);
    dgsg::map::load(&mut engine.world, map).map_err(|e| format!("{e:#}"))
}

#[test]
fn commands_on_a_saved_map() {
    let dir = tempfile::tempdir().unwrap();
    let (seq, map) = tiny_map(dir.path());
    assert_eq!(generation(&map), 1);
    // Query, render and export work on the saved map alone.
    let answer = ok(dgsg(&[&"query", &map, &"the table", &"--json"]));
    let answer: serde_json::Value = serde_json::from_str(&answer).unwrap();
    assert_eq!(answer["answers"][0]["category"], "table", "{answer}");
    // --views writes one annotated RoI view per Target candidate, at the mapping resolution.
    let views = dir.path().join("views");
    let answer = ok(dgsg(&[&"query", &map, &"the book", &"--views", &views, &"--json"]));
    let answer: serde_json::Value = serde_json::from_str(&answer).unwrap();
    let candidates = answer["answers"][0]["target_candidates"].as_array().unwrap().len();
    let written: Vec<_> = std::fs::read_dir(&views).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(written.len(), candidates, "{written:?}");
    for path in &written {
        let view = image::open(path).unwrap();
        let red = view.to_rgb8().pixels().filter(|p| p.0[0] > 200 && p.0[1] < 60 && p.0[2] < 60).count();
        assert!(red > 20, "{}: no red Target label", path.display());
    }
    let png = dir.path().join("frame0.png");
    ok(dgsg(&[&"render", &map, &"--frame", &"0", &"-o", &png]));
    let image = image::open(&png).unwrap();
    let archived = loads(&map).unwrap();
    assert!(archived.counts.views > 0);
    assert!(image.width() > 0 && image.height() > 0);
    // A pose file renders the same view as --frame.
    let pose = dir.path().join("pose.txt");
    let (_, first_pose) = first_view(&map);
    std::fs::write(&pose, common::row_major(&first_pose)).unwrap();
    let png2 = dir.path().join("pose.png");
    ok(dgsg(&[&"render", &map, &"--pose", &pose, &"-o", &png2]));
    assert_eq!(image::open(&png2).unwrap().to_rgb8(), image.to_rgb8());
    let err = failed(dgsg(&[&"render", &map, &"--frame", &"999", &"-o", &png2]));
    assert!(err.contains("frame 999"), "{err}");
    std::fs::write(&pose, "1 2 3").unwrap();
    let err = failed(dgsg(&[&"render", &map, &"--pose", &pose, &"-o", &png2]));
    assert!(err.contains("pose.txt") && err.contains("expected 16"), "{err}");

    let ply = dir.path().join("out.ply");
    ok(dgsg(&[&"export", &map, &"--ply", &ply]));
    let gen_dir = dgsg::map::current_generation(&map).unwrap();
    assert_eq!(std::fs::read(&ply).unwrap(), std::fs::read(gen_dir.join("gaussians.ply")).unwrap());

    // The exported PLY imported as an uninstanced map takes a revisit with the prior localizer (no view
    // archive to retrieve from): every frame relocalized, and the revisit's detections become instances.
    let imported = dir.path().join("imported");
    ok(dgsg(&[&"import", &ply, &"--map", &imported]));
    let prior = dir.path().join("prior.toml");
    std::fs::write(&prior, "[reloc]\nlocalizer = \"prior\"\n").unwrap();
    let out = dir.path().join("imported_out");
    ok(dgsg(&[&"update", &imported, &seq, &"--config", &prior, &"--out", &out, &"--quiet"]));
    let metrics: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(metrics["reloc.success"], 1.0, "{metrics}");
    assert!(dgsg::map::read_manifest(&imported).unwrap().counts.instances > 0);

    // An update is a new generation; the previous one is kept, the manifest lists both sessions.
    ok(dgsg(&[&"update", &map, &seq, &"--quiet"]));
    assert_eq!(generation(&map), 2);
    assert!(map.join("gen-000001").is_dir() && map.join("gen-000002").is_dir());
    let manifest = dgsg::map::read_manifest(&map).unwrap();
    let modes: Vec<_> = manifest.sessions.iter().map(|s| s.mode).collect();
    assert_eq!(modes, [dgsg_components::SessionMode::Mapping, dgsg_components::SessionMode::Revisit]);
    // A third save retires the first generation.
    ok(dgsg(&[&"update", &map, &seq, &"--quiet", &"--session", &"revisit"]));
    assert!(!map.join("gen-000001").exists() && map.join("gen-000002").is_dir() && map.join("gen-000003").is_dir());
    let err = failed(dgsg(&[&"update", &map, &seq, &"--session", &"nosuch"]));
    assert!(err.contains("nosuch"), "{err}");

    // A folder that is not a map is never written into.
    let other = dir.path().join("other");
    std::fs::create_dir(&other).unwrap();
    std::fs::write(other.join("notes.txt"), "mine").unwrap();
    let err = failed(dgsg(&[&"map", &seq, &"--map", &other, &"--quiet"]));
    assert!(err.contains("not a dgsg map"), "{err}");
    assert_eq!(std::fs::read_dir(&other).unwrap().count(), 1);
}

fn first_view(map: &Path) -> (dgsg_components::keyframe::ViewKey, glam::Affine3A) {
    let config = dgsg::map::map_config(map).unwrap();
    let mut engine = dgsg::engine::Engine::new(config);
    dgsg::map::load(&mut engine.world, map).unwrap();
    let archive = engine.world.resource::<dgsg_components::keyframe::ViewArchive>();
    let (key, view) = archive.0.iter().find(|(k, _)| k.frame == 0).unwrap();
    (*key, view.world_from_camera)
}

#[test]
fn corrupt_truncated_and_newer_maps_are_clear_errors_and_nothing_is_overwritten() {
    let dir = tempfile::tempdir().unwrap();
    let (seq, map) = tiny_map(dir.path());
    let generation_dir = |m: &Path| dgsg::map::current_generation(m).unwrap();
    type Damage = fn(&Path);
    let cases: [(&str, Damage, &[&str]); 5] = [
        ("flipped", |m| flip_byte(&m.join("voxels.bin")), &["voxels.bin", "corrupt"]),
        ("truncated", |m| truncate(&m.join("gaussians.ply")), &["gaussians.ply", "truncated"]),
        ("missing", |m| std::fs::remove_file(m.join("keyframes.json")).unwrap(), &["keyframes.json"]),
        ("newer", |_| {}, &["manifest.json", "newer"]),
        ("garbled", |_| {}, &["manifest.json"]),
    ];
    for (name, damage, expected) in cases {
        let m = dir.path().join(name);
        common::copy_dir(&map, &m);
        damage(&generation_dir(&m));
        if name == "newer" {
            let path = m.join("manifest.json");
            let text = std::fs::read_to_string(&path).unwrap().replacen("\"version\": 1", "\"version\": 7", 1);
            std::fs::write(path, text).unwrap();
        }
        if name == "garbled" {
            std::fs::write(m.join("manifest.json"), "{\"format\": \"dgsg-map\", \"vers").unwrap();
        }
        let before = common::files_under(&m);
        let err = loads(&m).err().unwrap_or_else(|| panic!("{name}: the damaged map loaded"));
        for word in expected {
            assert!(err.contains(word), "{name}: {err}");
        }
        let err = failed(dgsg(&[&"update", &m, &seq, &"--quiet"]));
        assert!(err.contains(expected[0]), "{name}: {err}");
        assert!(common::files_under(&m) == before, "{name}: a failed update changed the map folder");
    }
}

fn flip_byte(path: &Path) {
    let mut bytes = std::fs::read(path).unwrap();
    let i = bytes.len() / 2;
    bytes[i] ^= 0x5a;
    std::fs::write(path, bytes).unwrap();
}

fn truncate(path: &Path) {
    let bytes = std::fs::read(path).unwrap();
    std::fs::write(path, &bytes[..bytes.len() * 2 / 3]).unwrap();
}

#[test]
fn a_save_killed_anywhere_leaves_the_previous_or_the_new_generation() {
    let dir = tempfile::tempdir().unwrap();
    let (seq, map) = tiny_map(dir.path());
    // Two revisit frames are enough to make a new generation; the save is what is killed.
    let config = dir.path().join("short.toml");
    std::fs::write(&config, "[source]\nmax_frames = 2\n").unwrap();
    let update = |m: &Path| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_dgsg"));
        c.env("RUST_LOG", "error").stdout(Stdio::null()).stderr(Stdio::null());
        c.arg("update").arg(m).arg(&seq).arg("--quiet").arg("--config").arg(&config);
        c
    };
    // Every named step of the save.
    let points = [
        ("map:save_half_written", 1),
        ("map:save_before_rename", 1),
        ("map:save_before_manifest", 1),
        ("map:save_before_manifest_rename", 1),
        ("map:save_after_manifest", 2),
    ];
    for (i, (point, expected)) in points.iter().enumerate() {
        let m = dir.path().join(format!("fp{i}"));
        common::copy_dir(&map, &m);
        let status = update(&m).env(dgsg::failpoint::ENV, point).status().unwrap();
        assert!(!status.success(), "{point}: the update did not die");
        loads(&m).unwrap_or_else(|e| panic!("after a kill at {point}: {e}"));
        assert_eq!(generation(&m), *expected, "after a kill at {point}");
        // The next save finishes and clears what the killed one left.
        assert!(update(&m).status().unwrap().success(), "{point}: the next update failed");
        loads(&m).unwrap();
        let leftovers: Vec<_> = std::fs::read_dir(&m)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with('.'))
            .collect();
        assert!(leftovers.is_empty(), "{point}: {leftovers:?} left");
    }
    // SIGKILL at moments spread over a whole update (most land in the replay, the last ones in the save).
    let m = dir.path().join("timed");
    common::copy_dir(&map, &m);
    let started = Instant::now();
    assert!(update(&m).status().unwrap().success());
    let duration = started.elapsed();
    let mut seen = std::collections::BTreeSet::new();
    for k in 0..8u32 {
        let after = duration.mul_f64(0.4 + 0.7 * f64::from(k) / 7.0);
        let before = generation(&m);
        let mut child = update(&m).spawn().unwrap();
        let t = Instant::now();
        while t.elapsed() < after && child.try_wait().unwrap().is_none() {
            std::thread::sleep(Duration::from_millis(2));
        }
        let _ = child.kill();
        let _ = child.wait();
        loads(&m).unwrap_or_else(|e| panic!("after a kill at {after:?}: {e}"));
        let now = generation(&m);
        assert!(now == before || now == before + 1, "after a kill at {after:?}: generation {before} → {now}");
        seen.insert(now - before);
    }
    assert!(update(&m).status().unwrap().success());
    loads(&m).unwrap();
    eprintln!("timed kills: generation advanced {seen:?}");
}

#[test]
fn plyfile_reads_the_map_and_import_reads_plyfile() {
    let dir = tempfile::tempdir().unwrap();
    let (_, map) = tiny_map(dir.path());
    let ply = dgsg::map::current_generation(&map).unwrap().join("gaussians.ply");
    let ours = dgsg::map::ply::read_file(&ply).unwrap();
    // Python's plyfile: the property names in order, the count, and every value (as printed by repr).
    let script = r#"
import sys, json, plyfile
v = plyfile.PlyData.read(sys.argv[1])["vertex"]
names = [p.name for p in v.properties]
# Bit patterns, so that the comparison is exact (a decimal float need not parse back to the same bits).
rows = [[int(v[n][i:i + 1].view("uint32")[0]) for n in names] for i in range(0, v.count, 97)]
print(json.dumps({"names": names, "count": int(v.count), "types": [str(v[n].dtype) for n in names], "rows": rows}))
"#;
    let out = Command::new(python()).arg("-c").arg(script).arg(&ply).output().unwrap();
    assert!(out.status.success(), "plyfile: {}", String::from_utf8_lossy(&out.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut expected: Vec<&str> = dgsg::map::ply::INRIA_PROPERTIES.to_vec();
    expected.push("instance_id");
    assert_eq!(doc["names"], serde_json::json!(expected));
    assert_eq!(doc["count"].as_u64().unwrap() as usize, ours.rows.len());
    assert!(doc["types"].as_array().unwrap()[..17].iter().all(|t| t == "float32"));
    assert_eq!(doc["types"][17], "uint32");
    let ids = ours.instance_ids.as_ref().unwrap();
    for (k, row) in doc["rows"].as_array().unwrap().iter().enumerate() {
        let i = k * 97;
        let g = &ours.rows[i];
        let want = [
            g.mean[0],
            g.mean[1],
            g.mean[2],
            0.0,
            0.0,
            0.0,
            g.sh0[0],
            g.sh0[1],
            g.sh0[2],
            g.opacity_logit,
            g.log_scale[0],
            g.log_scale[1],
            g.log_scale[2],
            g.rotation[0],
            g.rotation[1],
            g.rotation[2],
            g.rotation[3],
        ];
        let got: Vec<u32> = row.as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect();
        for (p, (a, b)) in want.iter().zip(&got).enumerate() {
            assert_eq!(a.to_bits(), *b, "vertex {i}, {}", expected[p]);
        }
        assert_eq!(got[17], ids[i]);
    }

    // A PLY written by plyfile in the INRIA layout (with higher SH bands and normals, as the INRIA trainer
    // writes it) imports as an uninstanced map that renders.
    let written = dir.path().join("from_python.ply");
    let script = r#"
import sys, numpy as np, plyfile
n = 500
rng = np.random.default_rng(7)
names = ["x","y","z","nx","ny","nz","f_dc_0","f_dc_1","f_dc_2"] + [f"f_rest_{i}" for i in range(45)] + ["opacity","scale_0","scale_1","scale_2","rot_0","rot_1","rot_2","rot_3"]
a = np.zeros(n, dtype=[(k, "f4") for k in names])
a["x"] = rng.uniform(-1, 1, n); a["y"] = rng.uniform(-1, 1, n); a["z"] = rng.uniform(1.5, 3, n)
for k in ["f_dc_0","f_dc_1","f_dc_2"]: a[k] = rng.uniform(-1, 1, n)
a["opacity"] = 2.0
for k in ["scale_0","scale_1","scale_2"]: a[k] = np.log(0.05)
a["rot_0"] = 1.0
plyfile.PlyData([plyfile.PlyElement.describe(a, "vertex")]).write(sys.argv[1])
"#;
    let out = Command::new(python()).arg("-c").arg(script).arg(&written).output().unwrap();
    assert!(out.status.success(), "plyfile: {}", String::from_utf8_lossy(&out.stderr));
    let imported = dir.path().join("imported");
    ok(dgsg(&[&"import", &written, &"--map", &imported]));
    let loaded = loads(&imported).unwrap();
    assert_eq!((loaded.counts.gaussians, loaded.counts.instances), (500, 0));
    let back =
        dgsg::map::ply::read_file(&dgsg::map::current_generation(&imported).unwrap().join("gaussians.ply")).unwrap();
    let source = dgsg::map::ply::read_file(&written).unwrap();
    assert_eq!(back.rows, source.rows);
    assert_eq!(source.dropped_sh_rest, 45);
    // Rendered from the origin looking down +z (the OpenCV camera), the Gaussians cover the image centre.
    let pose = dir.path().join("origin.txt");
    std::fs::write(&pose, "0 0 0 0 0 0 1\n").unwrap();
    let png = dir.path().join("imported.png");
    ok(dgsg(&[&"render", &imported, &"--pose", &pose, &"--intrinsics", &"64,48,60,60,32,24", &"-o", &png]));
    let image = image::open(&png).unwrap().to_rgb8();
    assert_eq!(image.dimensions(), (64, 48));
    let center = image.get_pixel(32, 24).0;
    assert!(center != [0, 0, 0], "the centre of the render is background");
    let err = failed(dgsg(&[&"import", &written, &"--map", &imported]));
    assert!(err.contains("already a map"), "{err}");
}
