//! `dgsg models check`: every configured ONNX model loaded, its tensors listed, its contract checked
//! (docs/MODELS.md), and one frame timed through the perception models.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use dgsg_components::config::Config;
use dgsg_components::image::ColorImage;
use serde::Serialize;

use super::perception::{OnnxModels, resolve};
use super::tensors::{TensorInfo, signature};

/// One model file as the report lists it.
#[derive(Clone, Debug, Serialize)]
pub struct ModelReport {
    /// The config key that names it.
    pub key: String,
    pub path: PathBuf,
    pub bytes: u64,
    pub sha256: String,
    pub inputs: Vec<TensorInfo>,
    pub outputs: Vec<TensorInfo>,
}

/// The perception models' time on the check's frame.
#[derive(Clone, Debug, Serialize)]
pub struct FrameTiming {
    pub width: u32,
    pub height: u32,
    pub boxes: u64,
    pub observations: usize,
    pub detector_ms: f64,
    pub segmenter_encoder_ms: f64,
    pub segmenter_decoder_ms: f64,
    pub clip_image_ms: f64,
    pub clip_text_ms: f64,
    pub total_ms: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct CheckReport {
    pub runtime: Option<PathBuf>,
    pub models: Vec<ModelReport>,
    pub classes: Vec<String>,
    pub embedding_dim: Option<usize>,
    pub timing: Option<FrameTiming>,
}

/// The configured model files, by config key.
fn configured(config: &Config) -> Vec<(String, PathBuf)> {
    let onnx = &config.perception.onnx;
    let mut out: Vec<(String, PathBuf)> = onnx
        .model_files()
        .into_iter()
        .filter_map(|(key, path)| Some((key.to_string(), resolve(onnx, path?))))
        .collect();
    if let Some(model) = &config.reloc.onnx.model {
        out.push(("reloc.onnx.model".to_string(), model.clone()));
    }
    out
}

/// Loads and lists every configured model; with a complete perception set, loads it as the engine would
/// (every contract checked) and times `frame` through it (`repeat` runs, the median kept).
pub fn check_models(config: &Config, frame: Option<&ColorImage>, repeat: usize) -> anyhow::Result<CheckReport> {
    let files = configured(config);
    if files.is_empty() {
        anyhow::bail!(
            "no ONNX model is configured: set the files of [perception.onnx] (docs/MODELS.md) or reloc.onnx.model"
        );
    }
    let onnx = &config.perception.onnx;
    let runtime = onnx.runtime.as_deref().or(config.reloc.onnx.runtime.as_deref());
    // Each file is opened on its own first, so that its tensors are listed even when a contract check of
    // the full load below fails on it (the diagnosis a user needs); the engine's load then opens it again.
    let mut models = Vec::new();
    for (key, path) in &files {
        let session = super::runtime::session_with_threads(path, runtime, onnx.threads)
            .with_context(|| format!("{key} = {}", path.display()))?;
        let (inputs, outputs) = signature(&session);
        let bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
        models.push(ModelReport {
            key: key.clone(),
            path: path.clone(),
            bytes,
            sha256: super::runtime::sha256_of(path)?,
            inputs,
            outputs,
        });
    }
    let perception_keys = files.iter().filter(|(k, _)| k.starts_with("perception.")).count();
    let mut report = CheckReport {
        runtime: super::runtime::loaded_library().map(Path::to_path_buf),
        models,
        classes: Vec::new(),
        embedding_dim: None,
        timing: None,
    };
    if let Some(model) = &config.reloc.onnx.model {
        super::localizer::OnnxLocalizer::load(&config.reloc.onnx)
            .with_context(|| format!("reloc.onnx.model = {}", model.display()))?;
    }
    if perception_keys == 0 {
        return Ok(report);
    }
    if onnx.clip.vocab.is_none() || perception_keys < onnx.model_files().len() {
        anyhow::bail!(
            "the perception model set is incomplete: perception.onnx needs detector.model, segmenter.encoder, segmenter.decoder, \
             clip.image, clip.text and clip.vocab (docs/MODELS.md)"
        );
    }
    let models = OnnxModels::load(onnx)?;
    report.embedding_dim = Some(models.text.dim());
    let (mut perception, text) = super::perception::OnnxPerception::new(models, onnx);
    report.classes = perception.classes().to_vec();
    let pattern;
    let frame = match frame {
        Some(frame) => frame,
        None => {
            pattern = test_pattern(640, 480);
            &pattern
        }
    };
    let mut runs = Vec::new();
    for _ in 0..repeat.max(1) {
        let before = perception.times();
        let started = Instant::now();
        let observations = perception.observe(frame)?;
        let total = started.elapsed();
        let text_started = Instant::now();
        text.embed("the mug on the coffee table")?;
        let text_time = text_started.elapsed();
        let after = perception.times();
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        runs.push(FrameTiming {
            width: frame.width,
            height: frame.height,
            boxes: after.boxes - before.boxes,
            observations: observations.len(),
            detector_ms: ms(after.detector - before.detector),
            segmenter_encoder_ms: ms(after.encoder - before.encoder),
            segmenter_decoder_ms: ms(after.decoder - before.decoder),
            clip_image_ms: ms(after.clip - before.clip),
            clip_text_ms: ms(text_time),
            total_ms: ms(total),
        });
    }
    runs.sort_by(|a, b| a.total_ms.total_cmp(&b.total_ms));
    report.timing = Some(runs.swap_remove(runs.len() / 2));
    Ok(report)
}

/// A frame with something in it: colour bars over a grey floor, with a dark square.
pub fn test_pattern(width: u32, height: u32) -> ColorImage {
    const BARS: [[u8; 3]; 6] =
        [[200, 40, 40], [40, 180, 60], [50, 70, 200], [220, 200, 50], [180, 60, 180], [60, 190, 190]];
    let pixels = (0..height)
        .flat_map(|y| {
            (0..width).map(move |x| {
                if y > height * 2 / 3 {
                    [120, 120, 120]
                } else if (width / 3..width / 2).contains(&x) && (height / 4..height / 2).contains(&y) {
                    [20, 20, 20]
                } else {
                    BARS[(x * 6 / width.max(1)) as usize % 6]
                }
            })
        })
        .collect();
    ColorImage { width, height, pixels }
}

/// The report as the terminal shows it.
pub fn print_report(report: &CheckReport) {
    if let Some(runtime) = &report.runtime {
        println!("ONNX Runtime: {}", runtime.display());
    }
    for model in &report.models {
        println!(
            "{} = {} ({:.1} MB, sha256 {})",
            model.key,
            model.path.display(),
            model.bytes as f64 / 1e6,
            model.sha256
        );
        for (side, tensors) in [("in ", &model.inputs), ("out", &model.outputs)] {
            for t in tensors {
                println!("  {side} {:<24} {}", t.name, t.kind);
            }
        }
    }
    if !report.classes.is_empty() {
        println!("classes ({}): {}", report.classes.len(), report.classes.join(", "));
    }
    if let Some(dim) = report.embedding_dim {
        println!("CLIP embedding: {dim} dimensions (image and text agree)");
    }
    if let Some(t) = &report.timing {
        println!(
            "one {}×{} frame: {} boxes → {} observations in {:.1} ms (detector {:.1}, SAM encoder {:.1}, SAM decoder {:.1}, CLIP image {:.1}; CLIP text {:.1} ms per query)",
            t.width,
            t.height,
            t.boxes,
            t.observations,
            t.total_ms,
            t.detector_ms,
            t.segmenter_encoder_ms,
            t.segmenter_decoder_ms,
            t.clip_image_ms,
            t.clip_text_ms
        );
    }
    println!("all models load and match their contracts (docs/MODELS.md)");
}
