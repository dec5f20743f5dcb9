//! `perception.backend = "onnx"` on the small models scripts/make_test_models.py builds (stand-ins with the
//! real models' interfaces, each output a known function of its input): the loading and contract checks, the
//! tensor plumbing and post-processing against what the models are known to compute, every malformed model
//! refused with an error that names it and the tensor, `dgsg models check`, and a Replica-layout recording
//! replayed into an instanced map. Needs DGSG_PYTHON (with onnx), ORT_DYLIB_PATH and DGSG_CLIP_VOCAB, which
//! scripts/setup.sh provides and scripts/test.sh sources.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use dgsg::onnx::clip::ClipText;
use dgsg::onnx::detector::Detector;
use dgsg::onnx::{OnnxModels, OnnxPerception};
use dgsg_components::config::OnnxPerceptionConfig;
use dgsg_components::image::ColorImage;
use serde_json::Value;

struct Models {
    _dir: tempfile::TempDir,
    perception: PathBuf,
    vocab: PathBuf,
    spec: Value,
}

/// The models, built once per test process; `None` (with a message) when the tools are not installed.
fn models() -> Option<&'static Models> {
    static MODELS: OnceLock<Option<Models>> = OnceLock::new();
    MODELS
        .get_or_init(|| {
            let [python, _, vocab] =
                common::tools(["DGSG_PYTHON", "ORT_DYLIB_PATH", "DGSG_CLIP_VOCAB"], "to run the ONNX models")?;
            let dir = common::make_test_models(&python);
            let perception = dir.path().join("perception");
            let spec = serde_json::from_slice(&std::fs::read(perception.join("perception.json")).unwrap()).unwrap();
            Some(Models { perception, vocab: PathBuf::from(vocab), spec, _dir: dir })
        })
        .as_ref()
}

fn config(m: &Models) -> OnnxPerceptionConfig {
    let mut c = OnnxPerceptionConfig { dir: Some(m.perception.clone()), ..Default::default() };
    c.detector.model = Some("detector.onnx".into());
    c.segmenter.encoder = Some("sam_encoder.onnx".into());
    c.segmenter.decoder = Some("sam_decoder.onnx".into());
    c.clip.image = Some("clip_image.onnx".into());
    c.clip.text = Some("clip_text.onnx".into());
    c.clip.vocab = Some(m.vocab.clone());
    c
}

/// A 320×240 frame, left half `left`, right half `right`.
fn halves(left: [u8; 3], right: [u8; 3]) -> ColorImage {
    let pixels = (0..240).flat_map(|_| (0..320).map(move |x| if x < 160 { left } else { right })).collect();
    ColorImage { width: 320, height: 240, pixels }
}

/// What the stand-in CLIP image tower gives a `crop_w`×`crop_h` crop of one colour: fitted into the
/// 224×224 square, the rest CLIP's mean (zero once normalized), so the pooled colour is the normalized colour
/// times the share of the square the crop covers; then the affine map, made unit.
fn expected_feature(spec: &Value, rgb: [u8; 3], (crop_w, crop_h): (u32, u32)) -> Vec<f32> {
    let side = spec["clip_side"].as_f64().unwrap() as f32;
    let scale = side / crop_w.max(crop_h) as f32;
    let covered = (crop_w as f32 * scale).round() * (crop_h as f32 * scale).round() / (side * side);
    let mean = [0.481_454_66f32, 0.457_827_5, 0.408_210_73];
    let std = [0.268_629_54f32, 0.261_302_6, 0.275_777_1];
    let weight: Vec<Vec<f32>> = serde_json::from_value(spec["clip_weight"].clone()).unwrap();
    let bias: Vec<f32> = serde_json::from_value(spec["clip_bias"].clone()).unwrap();
    let normalized: Vec<f32> = (0..3).map(|c| covered * (rgb[c] as f32 / 255.0 - mean[c]) / std[c]).collect();
    let raw: Vec<f32> =
        (0..bias.len()).map(|d| bias[d] + (0..3).map(|c| normalized[c] * weight[c][d]).sum::<f32>()).collect();
    let n = raw.iter().map(|v| v * v).sum::<f32>().sqrt();
    raw.iter().map(|v| v / n).collect()
}

/// The frame box of a detector candidate for a 320×240 frame: 640 / 320 = 2, 80 rows of padding on top.
fn frame_box(candidate: &Value) -> [f32; 4] {
    let v: Vec<f32> = serde_json::from_value(candidate.clone()).unwrap();
    let (cx, cy, w, h) = (v[0], v[1], v[2], v[3]);
    [(cx - w / 2.0) / 2.0, (cy - h / 2.0 - 80.0) / 2.0, (cx + w / 2.0) / 2.0, (cy + h / 2.0 - 80.0) / 2.0]
}

#[test]
fn observations_are_what_the_models_compute() {
    let Some(m) = models() else { return };
    let mut c = config(m);
    // Without the mask on the background the crop of a one-colour region is that colour throughout.
    c.clip.mask_background = false;
    let models = OnnxModels::load(&c).unwrap();
    assert_eq!(models.text.dim(), 16);
    let (mut perception, _text) = OnnxPerception::new(models, &c);
    assert_eq!(perception.classes(), ["chair", "table", "lamp"]);
    let (red, blue) = ([200, 30, 40], [20, 60, 210]);
    let observations = perception.observe(&halves(red, blue)).unwrap();

    // Candidates 0, 2 and 3 survive: 1 overlaps 0 (suppressed), 4 is under 0.25, 5 lies in the padding.
    let candidates = m.spec["candidates"].as_array().unwrap();
    let labels: Vec<_> = observations.iter().map(|o| o.label.clone().unwrap()).collect();
    assert_eq!(labels, ["chair", "table", "lamp"]);
    assert_eq!(observations.iter().map(|o| o.score).collect::<Vec<_>>(), [0.9, 0.8, 0.3]);
    for (observation, index) in observations.iter().zip([0, 2, 3]) {
        // The stand-in decoder fills the prompted box: the pixels whose centres are inside it.
        let b = frame_box(&candidates[index]);
        let expected = [b[0].round() as u32, b[1].round() as u32, b[2].round() as u32, b[3].round() as u32];
        assert_eq!(observation.bbox, expected, "candidate {index}");
        assert_eq!(observation.area, (expected[2] - expected[0]) * (expected[3] - expected[1]));
        assert_eq!(observation.mask.pixels.iter().filter(|&&p| p).count() as u32, observation.area);
    }
    // The chair's box lies in the red half, the table's in the blue half: their features are those colours'.
    for (observation, colour) in observations.iter().zip([red, blue]) {
        // The crop: the mask's box grown by 10 % of its size on each side (crop_margin).
        let [x0, y0, x1, y1] = observation.bbox;
        let grown = |size: u32| size + 2 * (size as f32 * 0.1).round() as u32;
        let expected = expected_feature(&m.spec, colour, (grown(x1 - x0), grown(y1 - y0)));
        let cos: f32 = observation.feature.iter().zip(&expected).map(|(a, b)| a * b).sum();
        assert!(cos > 0.9999, "{:?}: cos {cos}", observation.label);
    }
    assert!(perception.times().frames == 1 && perception.times().boxes == 3);

    // With the background masked the feature is the object's, whatever surrounds it.
    let mut masked = config(m);
    masked.clip.mask_background = true;
    let (mut perception, _) = OnnxPerception::new(OnnxModels::load(&masked).unwrap(), &masked);
    let a = perception.observe(&halves(red, blue)).unwrap();
    let b = perception.observe(&halves(red, [240, 240, 240])).unwrap();
    assert_eq!(a[0].feature, b[0].feature);
}

#[test]
fn a_detector_taking_text_embeddings_scores_the_prompts_fed() {
    let Some(m) = models() else { return };
    let c = config(m);
    let text = ClipText::load(&m.perception.join("clip_text.onnx"), &m.vocab, &c.clip, None, 0).unwrap();
    let features: Vec<Vec<f32>> = serde_json::from_value(m.spec["box_features"].clone()).unwrap();
    let candidates = m.spec["candidates"].as_array().unwrap();
    for classes in [vec!["chair", "table", "lamp"], vec!["lamp", "sofa", "chair", "mug"]] {
        let mut d = c.detector.clone();
        d.classes = classes.iter().map(|s| s.to_string()).collect();
        d.score_threshold = 0.0;
        d.iou_threshold = 1.0;
        let mut detector = Detector::load(&m.perception.join("detector_text.onnx"), &d, None, 0, Some(&text)).unwrap();
        let detections = detector.detect(&halves([90; 3], [90; 3])).unwrap();
        let embeddings: Vec<Vec<f32>> = classes.iter().map(|name| text.embed(name).unwrap()).collect();
        // Every box outside the padding, each with the class of its highest sigmoid(10 · t_c · f_n).
        assert_eq!(detections.len(), 5);
        for detection in &detections {
            let n = (0..candidates.len())
                .find(|&n| frame_box(&candidates[n]).map(f32::round) == detection.bbox.map(f32::round))
                .unwrap();
            let scores: Vec<f32> = embeddings
                .iter()
                .map(|t| 1.0 / (1.0 + (-10.0 * t.iter().zip(&features[n]).map(|(a, b)| a * b).sum::<f32>()).exp()))
                .collect();
            let best = (0..scores.len()).max_by(|&a, &b| scores[a].total_cmp(&scores[b])).unwrap();
            assert_eq!(detection.class, best, "box {n} with {classes:?}");
            assert!((detection.score - scores[best]).abs() < 1e-5);
        }
    }
}

#[test]
fn every_malformed_model_is_refused_naming_the_model_and_the_tensor() {
    let Some(m) = models() else { return };
    for case in m.spec["malformed"].as_array().unwrap() {
        let (file, key, named) =
            (case["file"].as_str().unwrap(), case["key"].as_str().unwrap(), case["names"].as_str().unwrap());
        let mut c = config(m);
        let slot = match key {
            "detector.model" => &mut c.detector.model,
            "segmenter.encoder" => &mut c.segmenter.encoder,
            "segmenter.decoder" => &mut c.segmenter.decoder,
            "clip.image" => &mut c.clip.image,
            "clip.text" => &mut c.clip.text,
            other => panic!("unknown key {other}"),
        };
        *slot = Some(file.into());
        let error = format!("{:#}", OnnxModels::load(&c).err().unwrap_or_else(|| panic!("{file} was accepted")));
        assert!(error.contains(file), "{file}: {error}");
        assert!(error.contains(named), "{file} must name `{named}`: {error}");
    }
    // A truncated model, a missing one and a missing vocabulary.
    let truncated = m.perception.join("truncated.onnx");
    let bytes = std::fs::read(m.perception.join("sam_encoder.onnx")).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let mut c = config(m);
    c.segmenter.encoder = Some(truncated.clone());
    let error = format!("{:#}", OnnxModels::load(&c).err().unwrap());
    assert!(error.contains("truncated.onnx") && error.contains("perception.onnx.segmenter.encoder"), "{error}");
    let mut c = config(m);
    c.detector.model = Some("absent.onnx".into());
    let error = format!("{:#}", OnnxModels::load(&c).err().unwrap());
    assert!(error.contains("perception.onnx.detector.model") && error.contains("absent.onnx"), "{error}");
    let mut c = config(m);
    c.clip.vocab = Some(m.perception.join("detector.onnx"));
    let error = format!("{:#}", OnnxModels::load(&c).err().unwrap());
    assert!(error.contains("perception.onnx.clip.vocab"), "{error}");
    // A checksum that does not match.
    let mut c = config(m);
    c.detector.sha256 = Some("0".repeat(64));
    let error = format!("{:#}", OnnxModels::load(&c).err().unwrap());
    assert!(error.contains("perception.onnx.detector.sha256") && error.contains("detector.onnx"), "{error}");
}

/// The perception set as a config file, with `extra` appended.
fn config_toml(m: &Models, extra: &str) -> String {
    format!(
        "[perception]\nbackend = \"onnx\"\n[perception.onnx]\ndir = \"{}\"\nthreads = 1\n[perception.onnx.detector]\nmodel = \"detector.onnx\"\n\
         [perception.onnx.segmenter]\nencoder = \"sam_encoder.onnx\"\ndecoder = \"sam_decoder.onnx\"\n\
         [perception.onnx.clip]\nimage = \"clip_image.onnx\"\ntext = \"clip_text.onnx\"\nvocab = \"{}\"\n{extra}",
        m.perception.display(),
        m.vocab.display()
    )
}

#[test]
fn models_check_lists_the_tensors_and_times_a_frame() {
    let Some(m) = models() else { return };
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("models.toml");
    std::fs::write(&file, config_toml(m, "")).unwrap();
    let out =
        Command::new(env!("CARGO_BIN_EXE_dgsg")).args(["models", "check", "--config"]).arg(&file).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    for expected in [
        "perception.onnx.detector.model",
        "output0",
        "float32 [1, 7, 6]",
        "image_embeddings",
        "point_coords",
        "input_ids",
        "int64 [batch, 77]",
        "classes (3): chair, table, lamp",
        "CLIP embedding: 16 dimensions",
        "boxes → 3 observations",
    ] {
        assert!(stdout.contains(expected), "missing `{expected}` in:\n{stdout}");
    }
    let json = Command::new(env!("CARGO_BIN_EXE_dgsg"))
        .args(["models", "check", "--json", "--repeat", "1", "--config"])
        .arg(&file)
        .output()
        .unwrap();
    let report: Value = serde_json::from_slice(&json.stdout).unwrap();
    assert_eq!(report["models"].as_array().unwrap().len(), 5);
    assert_eq!(report["timing"]["observations"], 3);

    // A broken model: the command fails naming the file and the tensor.
    std::fs::write(&file, config_toml(m, "").replace("sam_decoder.onnx", "bad_decoder_inputs.onnx")).unwrap();
    let out =
        Command::new(env!("CARGO_BIN_EXE_dgsg")).args(["models", "check", "--config"]).arg(&file).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("bad_decoder_inputs.onnx") && stderr.contains("point_coords"), "{stderr}");
}

/// The mapping session's frames of the tiny scenario and its camera.
fn tiny_frames(root: &Path) -> (Vec<dgsg_components::Frame>, dgsg_components::Intrinsics) {
    let tiny = common::generate_tiny(root);
    let source = dgsg_components::config::SourceConfig { sessions: vec!["mapping".into()], ..Default::default() };
    let mut sessions = dgsg::sources::open(&tiny, &source).unwrap();
    let mut session = sessions.remove(0);
    let intrinsics = session.source.intrinsics();
    let mut frames = Vec::new();
    while let Some(item) = session.source.next_item() {
        if let dgsg::sources::SourceItem::Frame(frame) = item.unwrap() {
            frames.push(*frame);
        }
    }
    (frames, intrinsics)
}

/// The tiny scenario's mapping session rewritten in the Replica (NICE-SLAM) layout, with its camera.
fn tiny_as_replica(root: &Path) -> (PathBuf, dgsg_components::Intrinsics) {
    let (frames, intrinsics) = tiny_frames(root);
    let replica = root.join("replica");
    let results = replica.join("results");
    let mut trajectory = String::new();
    for (i, frame) in frames.iter().enumerate() {
        common::write_color_jpg(&results.join(format!("frame{i:06}.jpg")), &frame.color);
        common::write_depth_png(
            &results.join(format!("depth{i:06}.png")),
            &frame.depth.pixels,
            frame.depth.width,
            frame.depth.height,
            6553.5,
        );
        trajectory.push_str(&common::row_major(&frame.world_from_camera.unwrap()));
        trajectory.push('\n');
    }
    std::fs::write(replica.join("traj.txt"), trajectory).unwrap();
    (replica, intrinsics)
}

/// The same frames as a ScanNet export (colour, depth in millimetres, a pose file per frame, the depth
/// camera's intrinsics), which carries its own camera.
fn tiny_as_scannet(root: &Path) -> PathBuf {
    let (frames, k) = tiny_frames(root);
    let scannet = root.join("scannet");
    for (i, frame) in frames.iter().enumerate() {
        common::write_color_jpg(&scannet.join("color").join(format!("{i}.jpg")), &frame.color);
        common::write_depth_png(
            &scannet.join("depth").join(format!("{i}.png")),
            &frame.depth.pixels,
            frame.depth.width,
            frame.depth.height,
            1000.0,
        );
        common::write_scannet_pose(&scannet, i, &frame.world_from_camera.unwrap());
    }
    common::write_scannet_intrinsics(&scannet, &k);
    scannet
}

#[test]
fn a_scannet_export_runs_with_the_same_configuration() {
    let Some(m) = models() else { return };
    let dir = tempfile::tempdir().unwrap();
    let scannet = tiny_as_scannet(dir.path());
    let file = dir.path().join("onnx.toml");
    std::fs::write(&file, config_toml(m, "[source]\nmax_frames = 8\n")).unwrap();
    let out = dir.path().join("out");
    let result = Command::new(env!("CARGO_BIN_EXE_dgsg"))
        .args(["run", "--quiet", "--config"])
        .arg(&file)
        .arg(&scannet)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    let instances: Value = serde_json::from_slice(&std::fs::read(out.join("instances.json")).unwrap()).unwrap();
    assert_eq!(instances["text_encoder"], "clip-onnx");
    assert!(!instances["instances"].as_array().unwrap().is_empty(), "no instances");
}

#[test]
fn a_replica_recording_maps_into_deterministic_instances() {
    let Some(m) = models() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (replica, k) = tiny_as_replica(dir.path());
    let intrinsics = format!(
        "[source]\nmax_frames = 12\n[source.intrinsics]\nwidth = {}\nheight = {}\nfx = {}\nfy = {}\ncx = {}\ncy = {}\n",
        k.width, k.height, k.fx, k.fy, k.cx, k.cy
    );
    let file = dir.path().join("onnx.toml");
    std::fs::write(&file, config_toml(m, &intrinsics)).unwrap();
    let run = |out: &Path| {
        let result = Command::new(env!("CARGO_BIN_EXE_dgsg"))
            .args(["run", "--quiet", "--config"])
            .arg(&file)
            .arg(&replica)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap();
        assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    };
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    run(&a);
    run(&b);
    let instances: Value = serde_json::from_slice(&std::fs::read(a.join("instances.json")).unwrap()).unwrap();
    assert_eq!(instances["text_encoder"], "clip-onnx");
    let records = instances["instances"].as_array().unwrap();
    assert!(!records.is_empty(), "no instances");
    assert!(records.iter().all(|r| r["feature"].as_array().unwrap().len() == 16));
    let graph: Value = serde_json::from_slice(&std::fs::read(a.join("graph.json")).unwrap()).unwrap();
    let nodes = graph["nodes"].as_array().unwrap();
    assert!(!nodes.is_empty());
    // The detector's class names become the nodes' categories.
    assert!(nodes.iter().all(|n| ["chair", "table", "lamp"].contains(&n["category"].as_str().unwrap())), "{nodes:?}");
    assert!(a.join("metrics.json").is_file());
    // run.json times each perception model per frame.
    let report: Value = serde_json::from_slice(&std::fs::read(a.join("run.json")).unwrap()).unwrap();
    for model in ["detector", "segmenter_encoder", "segmenter_decoder", "clip_image"] {
        let ms = report["perception_ms"][model].as_f64().unwrap_or(-1.0);
        assert!(ms > 0.0 && ms < 10_000.0, "{model}: {ms}");
    }
    for name in ["instances.json", "graph.json"] {
        assert_eq!(
            std::fs::read(a.join(name)).unwrap(),
            std::fs::read(b.join(name)).unwrap(),
            "{name} differs between runs"
        );
    }
    // A query on the run is encoded by the same CLIP text model, loaded from the configuration.
    // (The stand-in towers share no meaning, so whether a node clears the retrieval threshold is chance: the
    // point is that the query gets encoded and scored, not refused for want of the encoder.)
    let query = Command::new(env!("CARGO_BIN_EXE_dgsg"))
        .arg("query")
        .arg(&a)
        .arg("the chair")
        .arg("--config")
        .arg(&file)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&query.stderr);
    assert!(query.status.success() || stderr.contains("could be answered"), "{stderr}");
    let refused = Command::new(env!("CARGO_BIN_EXE_dgsg")).arg("query").arg(&a).arg("the chair").output().unwrap();
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--config"));
}
