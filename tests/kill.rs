//! SIGKILL at many moments: `dgsg run --out` and `dgsg scenario generate -o` leave, at every instant, the
//! previous output or the new one, whole, and the next start clears what the killed process left.

mod common;

use common::{fixture_config, write_native};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn dgsg() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dgsg"));
    c.env("RUST_LOG", "error").stdout(Stdio::null()).stderr(Stdio::null());
    c
}

/// Kill moments spread over `0..1.25·duration`, so some land before the process writes anything, most in
/// its work, and the last ones around its final swap.
fn kill_points(duration: Duration, count: u32) -> Vec<Duration> {
    (0..count).map(|i| duration.mul_f64(1.25 * f64::from(i) / f64::from(count - 1))).collect()
}

/// Starts `command`, SIGKILLs it after `after` (unless it finished), and waits for it.
fn run_and_kill(mut command: Command, after: Duration) {
    let mut child = command.spawn().unwrap();
    let started = Instant::now();
    while started.elapsed() < after {
        if child.try_wait().unwrap().is_some() {
            return;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let _ = child.kill();
    let _ = child.wait();
}

fn timed(mut command: Command) -> Duration {
    let started = Instant::now();
    assert!(command.status().unwrap().success());
    started.elapsed()
}

fn json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn run_command(seq: &Path, config: &Path, out: &Path) -> Command {
    let mut c = dgsg();
    c.args(["run", seq.to_str().unwrap(), "--config", config.to_str().unwrap(), "--quiet", "--out"]).arg(out);
    c
}

/// The output folder holds exactly one run's files: run.json, metrics.json and graph.json of the same run
/// (their frame counts agree), and that run is one of `allowed` (by frame count).
fn assert_one_whole_run(out: &Path, allowed: &[u64], moment: Duration) {
    let run = json(&out.join("run.json"));
    let frames = run["frames"].as_u64().unwrap();
    assert!(allowed.contains(&frames), "after a kill at {moment:?}: a run of {frames} frames");
    assert_eq!(run["complete"], true, "after a kill at {moment:?}");
    let metrics = json(&out.join("metrics.json"));
    assert_eq!(metrics["runtime.frames"].as_u64(), Some(frames), "after a kill at {moment:?}: metrics of another run");
    assert!(json(&out.join("graph.json"))["nodes"].is_array());
}

#[test]
fn sigkill_during_run_leaves_the_old_or_the_new_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    write_native(&seq, 8, 4);
    let config = dir.path().join("all.toml");
    std::fs::write(&config, fixture_config().to_toml()).unwrap();
    let mut short = fixture_config();
    short.source.max_frames = 2;
    let short_config = dir.path().join("short.toml");
    std::fs::write(&short_config, short.to_toml()).unwrap();
    let out = dir.path().join("out");
    // The old outputs: a run of 2 + 2 frames. The new one replays all 12.
    timed(run_command(&seq, &short_config, &out));
    let duration = timed(run_command(&seq, &config, &out));
    timed(run_command(&seq, &short_config, &out));
    for moment in kill_points(duration, 16) {
        run_and_kill(run_command(&seq, &config, &out), moment);
        assert_one_whole_run(&out, &[4, 12], moment);
    }
    // The next start cleans what the killed runs left, and the folder still takes a run.
    timed(run_command(&seq, &config, &out));
    assert_one_whole_run(&out, &[12], Duration::ZERO);
    let left = dgsg::atomic::leftovers_of(&out);
    assert!(left.is_empty(), "{left:?}");
}

/// Every file a sequence's manifest promises is there and readable.
fn assert_whole_sequence(seq: &Path, names: &[&str], moment: Duration) -> String {
    let manifest = dgsg::sources::native::read_manifest(seq)
        .unwrap_or_else(|e| panic!("after a kill at {moment:?}: no readable sequence: {e}"));
    assert!(names.contains(&manifest.name.as_str()), "after a kill at {moment:?}: {}", manifest.name);
    for session in &manifest.sessions {
        let dir = seq.join(&session.dir);
        for i in 0..session.frames {
            let paths = dgsg::sequence::frame_paths(&dir, i);
            for path in [&paths.color, &paths.depth, &paths.instance] {
                assert!(image::image_dimensions(path).is_ok(), "after a kill at {moment:?}: {}", path.display());
            }
        }
    }
    json(&seq.join("scene.json"));
    json(&seq.join("queries.json"));
    manifest.name
}

fn generate_command(toml: &Path, out: &Path) -> Command {
    let mut c = dgsg();
    c.args(["scenario", "generate", toml.to_str().unwrap(), "--quiet", "-o"]).arg(out);
    c
}

#[test]
fn sigkill_during_generate_leaves_the_old_or_the_new_sequence() {
    let dir = tempfile::tempdir().unwrap();
    let tiny = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/tiny.toml");
    let text = std::fs::read_to_string(&tiny).unwrap();
    let renamed: PathBuf = dir.path().join("tiny_b.toml");
    std::fs::write(&renamed, text.replacen("name = \"tiny\"", "name = \"tiny_b\"", 1)).unwrap();
    let out = dir.path().join("seq");
    timed(generate_command(&tiny, &out));
    let duration = timed(generate_command(&renamed, &out));
    timed(generate_command(&tiny, &out));
    for moment in kill_points(duration, 12) {
        run_and_kill(generate_command(&renamed, &out), moment);
        assert_whole_sequence(&out, &["tiny", "tiny_b"], moment);
    }
    // Killed exactly between the two halves of a swap, too.
    for point in ["generate:before_swap", "replace_dir:exchanged"] {
        let mut c = generate_command(&tiny, &out);
        c.env(dgsg::failpoint::ENV, point);
        assert!(!c.status().unwrap().success(), "{point}: the process died");
        assert_whole_sequence(&out, &["tiny", "tiny_b"], Duration::ZERO);
    }
    timed(generate_command(&renamed, &out));
    assert_eq!(assert_whole_sequence(&out, &["tiny_b"], Duration::ZERO), "tiny_b");
    let left = dgsg::atomic::leftovers_of(&out);
    assert!(left.is_empty(), "{left:?}");
}
