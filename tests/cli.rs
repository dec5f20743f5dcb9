//! The `dgsg` binary end to end: `run` on a Replica-layout fixture, `config` and `graph`.

mod common;

use std::process::Command;

fn dgsg() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dgsg"));
    c.env("RUST_LOG", "warn");
    c
}

#[test]
fn run_prints_stage_timings_and_writes_run_json() {
    let dir = tempfile::tempdir().unwrap();
    let (output, out) = run_fixture(dir.path(), "out", &[], &[]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&output.stderr));
    for stage in ["ingest", "perceive", "integrate", "optimize", "log", "frames/s"] {
        assert!(stdout.contains(stage), "missing {stage} in\n{stdout}");
    }
    let run: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    assert_eq!(run["frames"], 5);
    assert_eq!(run["config_hash"], common::fixture_config().hash_hex());
    assert!(run["source"].as_str().unwrap().ends_with("replica"));
    let stages = run["timings"]["stages"].as_array().unwrap();
    assert_eq!(stages.len(), 9, "the mapping schedule's nine stages");
    assert!(stages.iter().all(|s| s["p95_ms"].as_f64().unwrap() >= 0.0));
}

#[test]
fn run_names_a_bad_source() {
    let dir = tempfile::tempdir().unwrap();
    let output = dgsg().args(["run", dir.path().to_str().unwrap(), "--quiet"]).output().unwrap();
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("not a recognised source layout"));
}

#[test]
fn config_prints_the_effective_configuration() {
    let output = dgsg().arg("config").output().unwrap();
    assert!(output.status.success());
    let text = String::from_utf8(output.stdout).unwrap();
    let parsed = dgsg_components::Config::from_toml_str(&text, "stdout").unwrap();
    assert_eq!(parsed, dgsg_components::Config::default());

    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("c.toml");
    std::fs::write(&file, "[association]\ntau = 0.3\n").unwrap();
    let output = dgsg().args(["config", "--config", file.to_str().unwrap()]).output().unwrap();
    let text = String::from_utf8(output.stdout).unwrap();
    assert!(text.contains("tau = 0.3"), "{text}");

    std::fs::write(&file, "[association]\ntau_typo = 0.3\n").unwrap();
    let output = dgsg().args(["config", "--config", file.to_str().unwrap()]).output().unwrap();
    assert!(!output.status.success());
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(err.contains("tau_typo") && err.contains("c.toml"), "{err}");
}

#[test]
fn bad_rerun_sinks_are_explained() {
    let output = dgsg().args(["run", ".", "--rerun", "savefile.rrd"]).output().unwrap();
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("save:FILE.rrd"));
}

#[test]
fn graph_prints_a_runs_scene_graph_as_a_tree_and_names_a_bad_file() {
    use dgsg::graph::{BestViewRecord, GRAPH_FORMAT, GRAPH_VERSION, GraphDocument, NodeRecord};
    use dgsg_components::graph::{Relation, Role};
    let dir = tempfile::tempdir().unwrap();
    let node = |id: u32, category: &str, role: Role, parent: Option<u32>, children: Vec<u32>| NodeRecord {
        id,
        category: category.into(),
        caption: format!("a {category}"),
        role,
        center: [1.0, 2.0, 0.5],
        size: [0.5, 0.5, 0.5],
        parent,
        children,
        relation: parent.map(|_| Relation::Supported),
        best_view: Some(BestViewRecord {
            session: 0,
            frame: 4,
            position: [0.0; 3],
            rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
            quality: 0.1,
        }),
    };
    let doc = GraphDocument {
        format: GRAPH_FORMAT.into(),
        version: GRAPH_VERSION,
        nodes: vec![
            node(1, "table", Role::Asset, None, vec![2]),
            node(2, "mug", Role::Ordinary, Some(1), vec![]),
            node(3, "lamp", Role::Standalone, None, vec![]),
        ],
    };
    doc.write(&dir.path().join("graph.json")).unwrap();
    let output = dgsg().args(["graph", dir.path().to_str().unwrap()]).output().unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines[0], "root (3 nodes)");
    assert!(lines[1].starts_with("  #1 table [asset]"), "{stdout}");
    assert!(lines[2].starts_with("    #2 mug [ordinary on parent]"), "{stdout}");
    assert!(lines[3].starts_with("  #3 lamp [standalone]"), "{stdout}");
    // --json round-trips.
    let output = dgsg().args(["graph", dir.path().to_str().unwrap(), "--json"]).output().unwrap();
    let back: GraphDocument = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(back, doc);

    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, r#"{"format": "dgsg-scene-graph", "version": 1, "nodes": [{"id": "one"}]}"#).unwrap();
    let output = dgsg().args(["graph", bad.to_str().unwrap()]).output().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(stderr.contains("bad.json") && stderr.contains("id"), "{stderr}");
    std::fs::write(&bad, r#"{"format": "something-else", "version": 1, "nodes": []}"#).unwrap();
    let stderr =
        String::from_utf8_lossy(&dgsg().args(["graph", bad.to_str().unwrap()]).output().unwrap().stderr).to_string();
    assert!(stderr.contains("format") && stderr.contains("dgsg-scene-graph"), "{stderr}");
}

#[test]
fn os_errors_are_reported_once() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-recording");
    let output = dgsg().args(["run", missing.to_str().unwrap(), "--quiet"]).output().unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr).to_lowercase();
    assert!(stderr.contains("no-such-recording"), "{stderr}");
    assert_eq!(stderr.matches("no such file or directory").count(), 1, "{stderr}");

    // A folder where the scenario file should be: the OS says "Is a directory", once.
    let folder = dir.path().join("room.toml");
    std::fs::create_dir(&folder).unwrap();
    let out = dir.path().join("seq");
    let output =
        dgsg().args(["scenario", "generate", folder.to_str().unwrap(), "-o", out.to_str().unwrap()]).output().unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr).to_lowercase();
    assert!(stderr.contains("room.toml"), "{stderr}");
    assert_eq!(stderr.matches("is a directory").count(), 1, "{stderr}");
}

/// The replica fixture (written into `dir` once) replayed with the fixture config and `args`, into
/// `dir/out_name`; the output and that folder.
fn run_fixture(
    dir: &std::path::Path,
    out_name: &str,
    args: &[&str],
    envs: &[(&str, &str)],
) -> (std::process::Output, std::path::PathBuf) {
    let replica = dir.join("replica");
    if !replica.exists() {
        common::write_replica(&replica, 5);
    }
    let config = dir.join("small.toml");
    std::fs::write(&config, common::fixture_config().to_toml()).unwrap();
    let out = dir.join(out_name);
    let mut command = dgsg();
    command.args([
        "run",
        replica.to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    command.args(args).envs(envs.iter().copied());
    (command.output().unwrap(), out)
}

/// [`run_fixture`] with `--backend BACKEND`, into `dir/out-BACKEND`.
fn run_with_backend(
    dir: &std::path::Path,
    backend: &str,
    envs: &[(&str, &str)],
) -> (std::process::Output, std::path::PathBuf) {
    run_fixture(dir, &format!("out-{backend}"), &["--backend", backend], envs)
}

fn read_json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn the_gpu_backend_maps_like_the_cpu_backend() {
    let dir = tempfile::tempdir().unwrap();
    let (cpu, cpu_out) = run_with_backend(dir.path(), "cpu", &[]);
    assert!(cpu.status.success(), "{}", String::from_utf8_lossy(&cpu.stderr));
    assert_eq!(read_json(&cpu_out.join("run.json"))["renderer"], "cpu");
    if dgsg_wgpu::GpuSplat::new(dgsg_wgpu::AdapterChoice::Any).is_err() {
        eprintln!("SKIPPED the GPU half: no Vulkan adapter on this machine");
        return;
    }
    let (gpu, gpu_out) = run_with_backend(dir.path(), "gpu", &[]);
    assert!(gpu.status.success(), "{}", String::from_utf8_lossy(&gpu.stderr));
    let run = read_json(&gpu_out.join("run.json"));
    assert!(run["renderer"].as_str().unwrap().starts_with("gpu ("), "{}", run["renderer"]);
    assert_eq!(run["render_failures"], serde_json::json!({}), "no render may fail on the GPU");
    // The same map to rounding: the Gaussians' count, and each shared metric within 1 %.
    let (c, g) = (read_json(&cpu_out.join("metrics.json")), read_json(&gpu_out.join("metrics.json")));
    let (c, g) = (c.as_object().unwrap(), g.as_object().unwrap());
    let mut compared = 0;
    for (key, cv) in c {
        if key.starts_with("runtime.") || key.contains("_ms") || key.contains("_s") {
            continue;
        }
        if let (Some(cv), Some(gv)) = (cv.as_f64(), g.get(key).and_then(|v| v.as_f64())) {
            assert!((cv - gv).abs() <= 0.01 * cv.abs().max(1.0), "{key}: cpu {cv}, gpu {gv}");
            compared += 1;
        }
    }
    assert!(compared > 0, "no metric to compare in {c:?}");
}

#[test]
fn a_gpu_backend_without_an_adapter_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    // An ICD list that names no driver: the Vulkan loader finds no adapter.
    let empty = dir.path().join("none.json");
    std::fs::write(&empty, "{}").unwrap();
    let env = [("VK_ICD_FILENAMES", empty.to_str().unwrap()), ("VK_DRIVER_FILES", empty.to_str().unwrap())];
    let (output, _) = run_with_backend(dir.path(), "gpu", &env);
    assert!(!output.status.success());
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(err.contains("--backend gpu") && err.contains("no GPU adapter"), "{err}");
    // auto falls back to the CPU.
    let (output, out) = run_with_backend(dir.path(), "auto", &env);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert_eq!(read_json(&out.join("run.json"))["renderer"], "cpu");
    // A backend that does not exist is refused by name.
    let (output, _) = run_with_backend(dir.path(), "warp", &[]);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("cpu, gpu or auto"));
}
