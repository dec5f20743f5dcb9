//! Nothing a user already has is lost, and nothing hangs: the `dgsg` binary against real folders, files,
//! processes and loopback sockets (issue 10, points 1–5 and 12).

mod common;

use common::{fixture_config, write_native};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn dgsg() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dgsg"));
    c.env("RUST_LOG", "warn");
    c
}

fn rerun_cli() -> String {
    std::env::var("DGSG_RERUN_CLI").unwrap_or_else(|_| "rerun".into())
}

fn text(output: &Output) -> String {
    format!("{}\n{}", String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr))
}

fn tiny_scenario() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/tiny.toml")
}

/// A small config file for the fixtures, with the map logged every frame so recordings have content.
fn config_file(dir: &Path) -> PathBuf {
    let path = dir.join("fixture.toml");
    std::fs::write(&path, fixture_config().to_toml()).unwrap();
    path
}

fn run(source: &Path, config: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["run", source.to_str().unwrap(), "--config", config.to_str().unwrap(), "--quiet"];
    args.extend_from_slice(extra);
    dgsg().args(&args).output().unwrap()
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

/// Nothing beside `target` that a run or generation uses for staging, retiring or temporary files.
fn no_leftovers(target: &Path) {
    let left = dgsg::atomic::leftovers_of(target);
    assert!(left.is_empty(), "left beside {}: {left:?}", target.display());
}

// 1. `scenario generate -o` replaces only a dgsg sequence.

#[test]
fn generate_refuses_a_folder_that_only_looks_like_a_sequence() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().join("d");
    std::fs::create_dir(&d).unwrap();
    std::fs::write(d.join("sequence.json"), "{}").unwrap();
    std::fs::write(d.join("important.txt"), "keep").unwrap();
    let output =
        dgsg().args(["scenario", "generate", tiny_scenario().to_str().unwrap(), "-o"]).arg(&d).output().unwrap();
    assert!(!output.status.success(), "{}", text(&output));
    assert!(text(&output).contains("not a dgsg sequence"), "{}", text(&output));
    assert_eq!(std::fs::read_to_string(d.join("important.txt")).unwrap(), "keep");
    assert_eq!(std::fs::read_to_string(d.join("sequence.json")).unwrap(), "{}");
    no_leftovers(&d);
}

#[test]
fn generate_refuses_a_sequence_that_holds_other_files_and_replaces_a_clean_one() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    write_native(&seq, 2, 0);
    std::fs::write(seq.join("notes.txt"), "mine").unwrap();
    let output =
        dgsg().args(["scenario", "generate", tiny_scenario().to_str().unwrap(), "-o"]).arg(&seq).output().unwrap();
    assert!(!output.status.success());
    assert!(text(&output).contains("notes.txt"), "{}", text(&output));
    assert!(seq.join("notes.txt").exists());
    std::fs::remove_file(seq.join("notes.txt")).unwrap();
    let output = dgsg()
        .args(["scenario", "generate", tiny_scenario().to_str().unwrap(), "--quiet", "-o"])
        .arg(&seq)
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", text(&output));
    let manifest = dgsg::sources::native::read_manifest(&seq).unwrap();
    assert_eq!(manifest.name, "tiny", "the fixture was replaced by the generated sequence");
    no_leftovers(&seq);
}

// 2. `--rerun save:FILE` never replaces a good recording with a fragment.

#[test]
fn a_failed_run_keeps_the_earlier_recording_and_saves_its_own_beside_it() {
    let dir = tempfile::tempdir().unwrap();
    let config = config_file(dir.path());
    let seq = dir.path().join("seq");
    write_native(&seq, 4, 3);
    let rrd = dir.path().join("rec/run.rrd");
    let save = format!("save:{}", rrd.display());
    let good = run(&seq, &config, &["--rerun", &save]);
    assert!(good.status.success(), "{}", text(&good));
    let good_bytes = std::fs::read(&rrd).unwrap();
    // One bad frame in the revisit.
    std::fs::write(dgsg::sequence::frame_paths(&seq.join("sessions/revisit"), 1).color, b"not a png").unwrap();
    let failed = run(&seq, &config, &["--rerun", &save]);
    assert!(!failed.status.success());
    assert!(text(&failed).contains("000001.png"), "the error names the file: {}", text(&failed));
    assert_eq!(std::fs::read(&rrd).unwrap(), good_bytes, "the earlier recording is untouched");
    let incomplete = dir.path().join("rec/run.incomplete.rrd");
    let verify = Command::new(rerun_cli()).args(["rrd", "verify"]).arg(&incomplete).output().unwrap();
    assert!(verify.status.success(), "the failed run's recording is whole: {}", text(&verify));
    no_leftovers(&rrd);
}

#[test]
fn a_killed_run_leaves_the_earlier_recording_and_the_next_run_cleans_up() {
    let dir = tempfile::tempdir().unwrap();
    let config = config_file(dir.path());
    let seq = dir.path().join("seq");
    write_native(&seq, 6, 0);
    let rrd = dir.path().join("run.rrd");
    let save = format!("save:{}", rrd.display());
    assert!(run(&seq, &config, &["--rerun", &save]).status.success());
    let good_bytes = std::fs::read(&rrd).unwrap();
    // Dies right before the outputs would be put in place, with the recording's temporary file open.
    let killed = dgsg()
        .env(dgsg::failpoint::ENV, "outputs:before_commit")
        .args(["run", seq.to_str().unwrap(), "--config", config.to_str().unwrap(), "--quiet", "--rerun", &save])
        .args(["--out", dir.path().join("out").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!killed.status.success());
    assert_eq!(std::fs::read(&rrd).unwrap(), good_bytes);
    assert!(!dgsg::atomic::leftovers_of(&rrd).is_empty(), "the killed run's temporary recording is there");
    assert!(run(&seq, &config, &["--rerun", &save]).status.success());
    no_leftovers(&rrd);
    let verify = Command::new(rerun_cli()).args(["rrd", "verify"]).arg(&rrd).output().unwrap();
    assert!(verify.status.success(), "{}", text(&verify));
}

// 3. Outputs are checked before the replay; a failure mid-run still writes what was computed.

#[test]
fn a_bad_frame_in_the_revisit_still_writes_the_mapping_results_marked_incomplete() {
    let dir = tempfile::tempdir().unwrap();
    let config = config_file(dir.path());
    let seq = dir.path().join("seq");
    write_native(&seq, 5, 3);
    std::fs::write(dgsg::sequence::frame_paths(&seq.join("sessions/revisit"), 2).depth, b"broken").unwrap();
    let out = dir.path().join("out");
    let output = run(&seq, &config, &["--out", out.to_str().unwrap()]);
    assert!(!output.status.success());
    assert!(text(&output).contains("marked incomplete"), "{}", text(&output));
    let report = json(&out.join("run.json"));
    assert_eq!(report["complete"], false);
    let error = report["error"].as_str().unwrap();
    assert!(error.contains("000002.png") && error.contains("revisit"), "{error}");
    assert_eq!(report["sessions"][0]["complete"], true);
    assert_eq!(report["sessions"][1]["complete"], false);
    assert_eq!(report["sessions"][1]["frames"], 2, "the revisit's frames before the bad one");
    let metrics = json(&out.join("metrics.json"));
    assert!(metrics["recon.psnr_train"].as_f64().is_some(), "the mapping session's metrics: {metrics}");
    assert!(json(&out.join("graph.json"))["nodes"].is_array());
    no_leftovers(&out);
}

#[test]
fn a_bad_output_folder_fails_before_the_replay() {
    let dir = tempfile::tempdir().unwrap();
    let config = config_file(dir.path());
    let seq = dir.path().join("seq");
    write_native(&seq, 3, 0);
    let file = dir.path().join("a_file");
    std::fs::write(&file, "keep").unwrap();
    // /proc refuses new folders even to root.
    for (out, expected) in [(file.clone(), "not a folder"), (PathBuf::from("/proc/dgsg-test/out"), "cannot")] {
        let started = Instant::now();
        let output = dgsg()
            .env("RUST_LOG", "info")
            .args(["run", seq.to_str().unwrap(), "--config", config.to_str().unwrap(), "--quiet", "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(!output.status.success());
        let all = text(&output);
        assert!(all.contains(expected) && all.contains("--out"), "{all}");
        assert!(!all.contains("session map"), "no session was replayed: {all}");
        assert!(started.elapsed() < Duration::from_secs(30));
    }
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "keep");
}

#[test]
fn an_output_folder_of_someone_else_is_refused_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let config = config_file(dir.path());
    let seq = dir.path().join("seq");
    write_native(&seq, 2, 0);
    let mine = dir.path().join("results");
    std::fs::create_dir(&mine).unwrap();
    std::fs::write(mine.join("thesis.tex"), "keep").unwrap();
    let output = run(&seq, &config, &["--out", mine.to_str().unwrap()]);
    assert!(!output.status.success());
    assert!(text(&output).contains("not the output folder of an earlier dgsg run"), "{}", text(&output));
    assert_eq!(std::fs::read_dir(&mine).unwrap().count(), 1);
}

// 4. A run's outputs are one unit: no stale file survives, no kill mixes two runs.

#[test]
fn a_reused_output_folder_is_replaced_whole() {
    let dir = tempfile::tempdir().unwrap();
    let config = config_file(dir.path());
    let seq = dir.path().join("seq");
    write_native(&seq, 10, 0);
    let out = dir.path().join("out");
    let first = run(&seq, &config, &["--out", out.to_str().unwrap(), "--renders"]);
    assert!(first.status.success(), "{}", text(&first));
    assert!(out.join("renders").read_dir().unwrap().next().is_some(), "held-out frame 9 was rendered");
    let second = run(&seq, &config, &["--out", out.to_str().unwrap()]);
    assert!(second.status.success(), "{}", text(&second));
    assert!(!out.join("renders").exists(), "no stale renders/ from the first run");
    assert_eq!(json(&out.join("run.json"))["complete"], true);
    no_leftovers(&out);
}

#[test]
fn a_run_killed_at_the_swap_leaves_the_old_outputs_or_the_new_ones_whole() {
    let dir = tempfile::tempdir().unwrap();
    let config = config_file(dir.path());
    let seq = dir.path().join("seq");
    write_native(&seq, 3, 0);
    let out = dir.path().join("out");
    assert!(run(&seq, &config, &["--out", out.to_str().unwrap()]).status.success());
    let old = json(&out.join("run.json"));
    assert_eq!(old["frames"], 3);
    let mut longer = fixture_config();
    longer.source.max_frames = 2;
    let other_config = dir.path().join("other.toml");
    std::fs::write(&other_config, longer.to_toml()).unwrap();
    for (point, expect_new) in [("outputs:before_commit", false), ("replace_dir:exchanged", true)] {
        let killed = dgsg()
            .env(dgsg::failpoint::ENV, point)
            .args(["run", seq.to_str().unwrap(), "--config", other_config.to_str().unwrap(), "--quiet"])
            .args(["--out", out.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(!killed.status.success(), "{point}: the process died");
        let now = json(&out.join("run.json"));
        let frames = if expect_new { 2 } else { 3 };
        assert_eq!(now["frames"], frames, "{point}");
        assert_eq!(json(&out.join("metrics.json"))["runtime.frames"], frames, "{point}: metrics of the same run");
        assert!(out.join("graph.json").is_file());
        // The next start removes what the killed one left; then the folder takes runs again.
        assert!(run(&seq, &config, &["--out", out.to_str().unwrap()]).status.success());
        no_leftovers(&out);
    }
}

// 5. A viewer that is not there is an error up front; one that never answers costs a bounded wait.

#[test]
fn connecting_to_a_missing_viewer_fails_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let config = config_file(dir.path());
    let seq = dir.path().join("seq");
    write_native(&seq, 2, 0);
    // A port nobody listens on: bind, note it, close.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let started = Instant::now();
    let url = format!("connect:rerun+http://127.0.0.1:{port}/proxy");
    let output = run(&seq, &config, &["--rerun", &url, "--out", dir.path().join("out").to_str().unwrap()]);
    assert!(!output.status.success());
    assert!(text(&output).contains("no Rerun viewer answers"), "{}", text(&output));
    assert!(started.elapsed() < Duration::from_secs(20), "{:?}", started.elapsed());
    assert!(!dir.path().join("out").exists(), "refused before anything was written");
}

#[test]
fn a_viewer_that_accepts_but_never_answers_does_not_hang_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let config = config_file(dir.path());
    let seq = dir.path().join("seq");
    // Long enough that the messages outgrow every queue on the way to the viewer.
    write_native(&seq, 150, 0);
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    // Accepts every connection and holds it without a byte.
    std::thread::spawn(move || {
        let mut held = Vec::new();
        for stream in listener.incoming().flatten() {
            held.push(stream);
        }
    });
    let out = dir.path().join("out");
    let url = format!("connect:rerun+http://127.0.0.1:{port}/proxy");
    let mut child = dgsg()
        .args(["run", seq.to_str().unwrap(), "--config", config.to_str().unwrap(), "--quiet", "--rerun", &url])
        .args(["--out", out.to_str().unwrap()])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > Duration::from_secs(120) {
            let _ = child.kill();
            panic!("dgsg run did not finish within 120 s against a silent viewer");
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let output = child.wait_with_output().unwrap();
    assert!(status.success(), "{}", text(&output));
    assert!(text(&output).contains("did not take the end of the stream"), "{}", text(&output));
    assert_eq!(json(&out.join("run.json"))["complete"], true, "the outputs were written");
}

// 12. Options that would be ignored or would overwrite each other.

#[test]
fn clashing_or_ignored_options_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let config = config_file(dir.path());
    let seq = dir.path().join("seq");
    write_native(&seq, 2, 0);
    let output = run(&seq, &config, &["--renders"]);
    assert!(!output.status.success());
    assert!(text(&output).contains("--renders") && text(&output).contains("--out"), "{}", text(&output));
    let out = dir.path().join("o/x");
    let save = format!("save:{}", out.join("run.json").display());
    let output = run(&seq, &config, &["--out", out.to_str().unwrap(), "--rerun", &save]);
    assert!(!output.status.success());
    assert!(text(&output).contains("would overwrite the run output run.json"), "{}", text(&output));
    // A recording inside the output folder under its own name is part of the unit.
    let save = format!("save:{}", out.join("rec.rrd").display());
    let output = run(&seq, &config, &["--out", out.to_str().unwrap(), "--rerun", &save]);
    assert!(output.status.success(), "{}", text(&output));
    assert!(out.join("rec.rrd").is_file() && out.join("run.json").is_file());
    assert_eq!(json(&out.join("run.json"))["recording"], out.join("rec.rrd").display().to_string());
}

#[test]
fn a_config_from_a_device_or_fifo_is_refused_without_reading_it() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("config.fifo");
    let status = Command::new("mkfifo").arg(&fifo).status().unwrap();
    assert!(status.success());
    for path in [PathBuf::from("/dev/zero"), fifo] {
        let started = Instant::now();
        let output = dgsg().args(["config", "--config"]).arg(&path).output().unwrap();
        assert!(!output.status.success());
        let all = text(&output);
        assert!(all.contains("not a regular file") && all.contains(path.to_str().unwrap()), "{all}");
        assert!(started.elapsed() < Duration::from_secs(10));
    }
    // The OS error is said once.
    let output = dgsg().args(["config", "--config"]).arg(dir.path()).output().unwrap();
    let all = text(&output);
    assert_eq!(all.matches("directory").count(), 1, "{all}");
}

// Ctrl-C: the run stops after its frame, writes what it computed, and its recording is whole.

#[test]
fn an_interrupt_writes_the_outputs_so_far_and_a_whole_recording() {
    let dir = tempfile::tempdir().unwrap();
    let config = config_file(dir.path());
    let seq = dir.path().join("seq");
    write_native(&seq, 200, 0);
    let out = dir.path().join("out");
    let rrd = dir.path().join("run.rrd");
    let save = format!("save:{}", rrd.display());
    let mut child = dgsg()
        .env("RUST_LOG", "info")
        .args(["run", seq.to_str().unwrap(), "--config", config.to_str().unwrap(), "--quiet", "--rerun", &save])
        .args(["--out", out.to_str().unwrap()])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Once the replay runs (its temporary recording exists), interrupt it.
    let started = Instant::now();
    while dgsg::atomic::leftovers_of(&rrd).is_empty() && started.elapsed() < Duration::from_secs(60) {
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(500));
    // SAFETY: signals a child process this test owns.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130));
    let report = json(&out.join("run.json"));
    assert_eq!(report["complete"], false);
    assert!(report["error"].as_str().unwrap().contains("interrupted"));
    let frames = report["frames"].as_u64().unwrap();
    assert!(frames < 200, "stopped early: {frames} frames");
    let verify = Command::new(rerun_cli()).args(["rrd", "verify"]).arg(&rrd).output().unwrap();
    assert!(verify.status.success(), "{}", text(&verify));
    no_leftovers(&rrd);
    no_leftovers(&out);
}

#[test]
fn a_live_rerun_server_takes_the_whole_stream() {
    let dir = tempfile::tempdir().unwrap();
    let config = config_file(dir.path());
    let seq = dir.path().join("seq");
    write_native(&seq, 20, 0);
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    // A headless gRPC server of the Rerun CLI (scripts/setup.sh installs it), as a viewer would host.
    let mut server = Command::new(rerun_cli())
        .args(["--serve-grpc", "--port", &port.to_string()])
        .env("RERUN_ANALYTICS", "false")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("the Rerun CLI (scripts/setup.sh installs it; DGSG_RERUN_CLI names it)");
    let started = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(started.elapsed() < Duration::from_secs(60), "the Rerun server did not start");
        std::thread::sleep(Duration::from_millis(100));
    }
    let url = format!("connect:rerun+http://127.0.0.1:{port}/proxy");
    let output = run(&seq, &config, &["--rerun", &url]);
    let _ = server.kill();
    let _ = server.wait();
    assert!(output.status.success(), "{}", text(&output));
    let all = text(&output);
    assert!(!all.contains("did not take") && !all.contains("dropped"), "{all}");
}
