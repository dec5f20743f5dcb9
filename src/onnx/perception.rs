//! `perception.backend = "onnx"`: per frame, the detector's class-prompted boxes, one SAM mask per box (the
//! image embedded once), and the CLIP image feature of each masked crop — the observations that Associate
//! fuses into instances. The same CLIP pair becomes the engine's text encoder and image-crop encoder, so that
//! association, change detection and grounding compare features of one space.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use dgsg_components::backend::{
    BackendError, ImageCrop, ImageEncoder, ImageEncoderBackend, Perception, PerceptionBackend, TextEncoderBackend,
};
use dgsg_components::config::{OnnxPerceptionConfig, PerceptionKind};
use dgsg_components::frame::{Frame, Observation};
use dgsg_components::image::{ColorImage, MaskImage};
use dgsg_systems::change::consistency::crop;

use super::clip::{ClipImage, ClipText};
use super::detector::{Detection, Detector};
use super::image_ops::RgbView;
use super::segmenter::Segmenter;

/// The loaded model set.
pub struct OnnxModels {
    pub detector: Detector,
    pub segmenter: Segmenter,
    pub image: Arc<ClipImage>,
    pub text: ClipText,
}

/// A configured path, under `perception.onnx.dir` when relative and a folder is set.
pub fn resolve(config: &OnnxPerceptionConfig, path: &Path) -> PathBuf {
    match &config.dir {
        Some(dir) if path.is_relative() => dir.join(path),
        _ => path.to_path_buf(),
    }
}

/// The file a `[perception.onnx]` key names, resolved (see [`resolve`]); an error naming `field` when it is
/// unset or not a file.
pub fn model_path(config: &OnnxPerceptionConfig, value: Option<&Path>, field: &str) -> anyhow::Result<PathBuf> {
    let value =
        value.with_context(|| format!("{field} is unset: perception.backend = \"onnx\" needs it (docs/MODELS.md)"))?;
    let path = resolve(config, value);
    if !path.is_file() {
        anyhow::bail!("{field}: the model file {} does not exist (or is not a file)", path.display());
    }
    Ok(path)
}

impl OnnxModels {
    /// Loads every model of `[perception.onnx]`; each error names the key, the file and the tensor.
    pub fn load(config: &OnnxPerceptionConfig) -> anyhow::Result<Self> {
        let runtime = config.runtime.as_deref();
        let threads = config.threads;
        let path = |value: &Option<PathBuf>, field: &str| model_path(config, value.as_deref(), field);
        let text = ClipText::configured(config)?;
        let text_model = text.model.clone();
        let image_model = path(&config.clip.image, "perception.onnx.clip.image")?;
        let image = ClipImage::load(&image_model, &config.clip, runtime, threads)?;
        if image.dim() != text.dim() {
            anyhow::bail!(
                "CLIP: the image encoder {} gives {}-dimensional embeddings and the text encoder {} {}: they must be the two \
                 towers of one CLIP model",
                image_model.display(),
                image.dim(),
                text_model.display(),
                text.dim()
            );
        }
        let detector_model = path(&config.detector.model, "perception.onnx.detector.model")?;
        let detector = Detector::load(&detector_model, &config.detector, runtime, threads, Some(&text))?;
        let encoder = path(&config.segmenter.encoder, "perception.onnx.segmenter.encoder")?;
        let decoder = path(&config.segmenter.decoder, "perception.onnx.segmenter.decoder")?;
        let segmenter = Segmenter::load(&encoder, &decoder, &config.segmenter, runtime, threads)?;
        Ok(Self { detector, segmenter, image: Arc::new(image), text })
    }
}

/// Time spent in each model, summed over the frames perceived.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct PerceptionTimes {
    pub frames: u64,
    pub boxes: u64,
    pub detector: Duration,
    pub encoder: Duration,
    pub decoder: Duration,
    pub clip: Duration,
}

/// The Perceive stage's backend on the loaded models.
pub struct OnnxPerception {
    detector: Detector,
    segmenter: Segmenter,
    image: Arc<ClipImage>,
    min_mask_px: u32,
    crop_margin: f32,
    times: PerceptionTimes,
}

impl OnnxPerception {
    pub fn new(models: OnnxModels, config: &OnnxPerceptionConfig) -> (Self, ClipText) {
        let perception = Self {
            detector: models.detector,
            segmenter: models.segmenter,
            image: models.image,
            min_mask_px: config.segmenter.min_mask_px,
            crop_margin: config.clip.crop_margin,
            times: PerceptionTimes::default(),
        };
        (perception, models.text)
    }

    pub fn image_encoder(&self) -> SharedClipImage {
        SharedClipImage(self.image.clone())
    }

    pub fn times(&self) -> PerceptionTimes {
        self.times
    }

    pub fn classes(&self) -> &[String] {
        self.detector.classes()
    }

    /// The observations of one colour image.
    pub fn observe(&mut self, color: &ColorImage) -> anyhow::Result<Vec<Observation>> {
        let n = color.width as usize * color.height as usize;
        if n == 0 || color.pixels.len() != n {
            anyhow::bail!("a {}×{} colour image with {} pixels", color.width, color.height, color.pixels.len());
        }
        let started = Instant::now();
        let detections = self.detector.detect(color)?;
        let detected = Instant::now();
        self.times.detector += detected - started;
        self.times.frames += 1;
        self.times.boxes += detections.len() as u64;
        if detections.is_empty() {
            return Ok(Vec::new());
        }
        // The frame in float once: SAM's input and the CLIP crops are both made from it.
        let rgb: Vec<[f32; 3]> = color.pixels.iter().map(|p| [p[0] as f32, p[1] as f32, p[2] as f32]).collect();
        let frame = RgbView { width: color.width as usize, height: color.height as usize, rgb: &rgb, mask: None };
        let embedding = self.segmenter.embed(&frame)?;
        let embedded = Instant::now();
        self.times.encoder += embedded - detected;
        let mut masked: Vec<(Detection, MaskImage, [u32; 4], u32)> = Vec::new();
        for detection in detections {
            let mask = self.segmenter.segment(&embedding, detection.bbox)?;
            if let Some((bbox, area)) = mask.extent()
                && area >= self.min_mask_px
            {
                masked.push((detection, mask, bbox, area));
            }
        }
        let segmented = Instant::now();
        self.times.decoder += segmented - embedded;
        let crops: Vec<Vec<f32>> = masked
            .iter()
            .map(|(_, mask, bbox, _)| {
                let [x0, y0, x1, y1] = grown(*bbox, self.crop_margin, color.width, color.height);
                let crop_rgb = crop(&rgb, color.width, [x0, y0, x1, y1]);
                let crop_mask = crop(&mask.pixels, color.width, [x0, y0, x1, y1]);
                let (width, height) = ((x1 - x0) as usize, (y1 - y0) as usize);
                self.image.planes(&RgbView { width, height, rgb: &crop_rgb, mask: Some(&crop_mask) })
            })
            .collect();
        let features = self.image.embed_planes(&crops)?;
        self.times.clip += segmented.elapsed();
        let classes = self.detector.classes();
        Ok(masked
            .into_iter()
            .zip(features)
            .filter_map(|((detection, mask, bbox, area), feature)| {
                Some(Observation {
                    bbox,
                    mask,
                    area,
                    feature: feature?,
                    score: detection.score,
                    label: classes.get(detection.class).cloned(),
                })
            })
            .collect())
    }
}

impl Perception for OnnxPerception {
    fn name(&self) -> &str {
        "onnx"
    }

    fn model_times(&self) -> Option<(u64, Vec<(String, f64)>)> {
        let t = &self.times;
        let models = [
            ("detector", t.detector),
            ("segmenter_encoder", t.encoder),
            ("segmenter_decoder", t.decoder),
            ("clip_image", t.clip),
        ];
        Some((t.frames, models.iter().map(|(name, d)| (name.to_string(), d.as_secs_f64())).collect()))
    }

    fn detect(&mut self, frame: &Frame) -> Result<Vec<Observation>, BackendError> {
        self.observe(&frame.color).map_err(|e| BackendError::Failed {
            backend: "onnx".into(),
            message: format!("frame {}: {e:#}", frame.index),
        })
    }
}

/// The image encoder shared by perception and change detection.
pub struct SharedClipImage(pub Arc<ClipImage>);

impl ImageEncoder for SharedClipImage {
    fn name(&self) -> &str {
        self.0.name()
    }

    fn encode_crop(&self, crop: &ImageCrop) -> Result<Option<Vec<f32>>, BackendError> {
        self.0.encode_crop(crop)
    }
}

/// The box grown by `margin` of its size on each side, clipped to the frame.
fn grown(bbox: [u32; 4], margin: f32, width: u32, height: u32) -> [u32; 4] {
    let grow = |lo: u32, hi: u32, limit: u32| {
        let pad = ((hi - lo) as f32 * margin).round() as u32;
        (lo.saturating_sub(pad), (hi + pad).min(limit))
    };
    let (x0, x1) = grow(bbox[0], bbox[2], width);
    let (y0, y1) = grow(bbox[1], bbox[3], height);
    [x0, y0, x1, y1]
}

/// Installs the ONNX perception, its CLIP text encoder and image-crop encoder when the configuration asks
/// for them; `Ok(false)` otherwise.
pub fn install_perception(engine: &mut crate::engine::Engine) -> anyhow::Result<bool> {
    let config = engine.config().perception.clone();
    if config.backend != PerceptionKind::Onnx {
        return Ok(false);
    }
    let models = OnnxModels::load(&config.onnx).context("loading the perception models ([perception.onnx])")?;
    let (perception, text) = OnnxPerception::new(models, &config.onnx);
    engine.insert_resource(ImageEncoderBackend(Box::new(perception.image_encoder())));
    engine.insert_resource(TextEncoderBackend(Box::new(text)));
    engine.insert_resource(PerceptionBackend(Box::new(perception)));
    Ok(true)
}
