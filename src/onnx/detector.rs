//! The class-prompted box detector of `perception.backend = "onnx"`: YOLO-World exported without NMS, in
//! either of the two forms its exporters write (docs/MODELS.md):
//!
//! - vocabulary baked in: one input `[1, 3, H, W]` float32 RGB in [0, 1], letterboxed (the class names from
//!   `perception.onnx.detector.classes`, else the model's `names` metadata, as Ultralytics writes it);
//! - text embeddings as an input: a second input float32 `[1, C, D]` (or `[C, D]`), the unit CLIP text
//!   embeddings of the C class prompts, which the loader computes with the configured CLIP text encoder.
//!
//! The first output is float32 `[1, 4 + C, N]` (Ultralytics' layout) or `[1, N, 4 + C]`: per candidate box its
//! centre x, y, width and height in input pixels, then C class scores in [0, 1]. Boxes below the score
//! threshold are dropped, the rest suppressed (NMS) and mapped back through the letterbox to frame pixels.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use dgsg_components::config::DetectorConfig;
use dgsg_components::image::ColorImage;
use ort::session::Session;
use ort::value::{Tensor, TensorElementType};

use super::clip::ClipText;
use super::tensors::{describe, dims_of, fixed, names};

/// The input size when the model leaves it dynamic: YOLO-World's (and Ultralytics') export size.
const DEFAULT_INPUT: usize = 640;
/// Letterbox padding, 114/255: the grey Ultralytics pads with, so the model sees what it was trained on.
const PAD_VALUE: f32 = 114.0 / 255.0;

pub const IMAGE_CONTRACT: &str = "float32 [1, 3, H, W] (RGB in [0, 1], letterboxed)";
pub const TEXT_CONTRACT: &str = "float32 [1, C, D] or [C, D] (the classes' unit CLIP text embeddings)";
pub const OUTPUT_CONTRACT: &str =
    "float32 [1, 4 + C, N] or [1, N, 4 + C] (box centre x, y, width, height in input pixels, then C class scores)";

/// One detected box in frame pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct Detection {
    /// [x0, y0, x1, y1] in frame pixels, clipped to the frame.
    pub bbox: [f32; 4],
    pub score: f32,
    pub class: usize,
}

/// How a frame was fitted into the model's input: frame pixel = (input pixel − pad) / scale.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Letterbox {
    pub scale: f32,
    pub pad_x: f32,
    pub pad_y: f32,
}

pub struct Detector {
    session: Session,
    pub model: PathBuf,
    input_name: String,
    width: usize,
    height: usize,
    classes: Vec<String>,
    /// The input name and the classes' unit text embeddings, for a model that takes them: made once, fed by
    /// reference to every frame's run.
    text_input: Option<(String, Tensor<f32>)>,
    config: DetectorConfig,
}

impl Detector {
    /// Loads and checks the model; `text` encodes the class prompts for a model that takes embeddings.
    pub fn load(
        model: &Path,
        config: &DetectorConfig,
        runtime: Option<&Path>,
        threads: usize,
        text: Option<&ClipText>,
    ) -> anyhow::Result<Self> {
        let checksum = (config.sha256.as_deref(), "perception.onnx.detector.sha256");
        let session = super::runtime::open_model(model, "perception.onnx.detector.model", checksum, runtime, threads)?;
        let shown = model.display();
        let inputs = session.inputs();
        if inputs.is_empty() || inputs.len() > 2 {
            bail!(
                "detector {shown}: {} inputs ({}); expected {IMAGE_CONTRACT}, and optionally {TEXT_CONTRACT}",
                inputs.len(),
                names(inputs)
            );
        }
        let image = &inputs[0];
        let dims = dims_of(image, TensorElementType::Float32, 4)
            .filter(|d| matches!(d[0], 1 | -1) && d[1] == 3)
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "detector {shown}: input `{}` is {}; expected {IMAGE_CONTRACT}",
                    image.name(),
                    describe(image.dtype())
                )
            })?;
        let height = fixed(dims[2]).unwrap_or(DEFAULT_INPUT);
        let width = fixed(dims[3]).unwrap_or(DEFAULT_INPUT);
        let Some(output) = session.outputs().first() else {
            bail!("detector {shown}: no output; expected {OUTPUT_CONTRACT}");
        };
        if dims_of(output, TensorElementType::Float32, 3).is_none() {
            bail!(
                "detector {shown}: output `{}` is {}; expected {OUTPUT_CONTRACT}",
                output.name(),
                describe(output.dtype())
            );
        }

        let mut classes = config.classes.clone();
        if classes.is_empty() {
            let metadata = session.metadata().ok().and_then(|m| m.custom("names"));
            classes = match metadata {
                Some(text) => parse_names(&text).with_context(|| {
                    format!("detector {shown}: the `names` metadata is not a {{index: 'name'}} map: {text:.120}")
                })?,
                None => bail!(
                    "detector {shown}: perception.onnx.detector.classes is empty and the model has no `names` metadata; \
                     list the class names (in the model's class order, or the prompts to embed)"
                ),
            };
        }

        // Where the output's dims are fixed, one of them must hold the boxes and the classes' scores.
        if let Some(dims) = dims_of(output, TensorElementType::Float32, 3) {
            let channels = 4 + classes.len() as i64;
            if dims[1] != -1 && dims[2] != -1 && dims[1] != channels && dims[2] != channels {
                bail!(
                    "detector {shown}: output `{}` is {}, and {} classes need an axis of 4 + {} = {channels}: the class names \
                     (perception.onnx.detector.classes or the `names` metadata) are not the model's; expected {OUTPUT_CONTRACT}",
                    output.name(),
                    describe(output.dtype()),
                    classes.len(),
                    classes.len()
                );
            }
        }
        let text_input = match inputs.get(1) {
            None => None,
            Some(outlet) => {
                let dims = dims_of(outlet, TensorElementType::Float32, 3)
                    .or_else(|| dims_of(outlet, TensorElementType::Float32, 2))
                    .ok_or_else(|| {
                        anyhow::anyhow!(
                            "detector {shown}: input `{}` is {}; expected {TEXT_CONTRACT}",
                            outlet.name(),
                            describe(outlet.dtype())
                        )
                    })?;
                let Some(text) = text else {
                    bail!(
                        "detector {shown}: input `{}` takes CLIP text embeddings, and no CLIP text encoder is configured (perception.onnx.clip.text)",
                        outlet.name()
                    );
                };
                let (count_dim, dim_dim) = (dims[dims.len() - 2], dims[dims.len() - 1]);
                if fixed(count_dim).is_some_and(|c| c != classes.len()) {
                    bail!(
                        "detector {shown}: input `{}` is {} for {count_dim} classes, and {} are configured (perception.onnx.detector.classes)",
                        outlet.name(),
                        describe(outlet.dtype()),
                        classes.len()
                    );
                }
                if fixed(dim_dim).is_some_and(|d| d != text.dim()) {
                    bail!(
                        "detector {shown}: input `{}` is {}, and the CLIP text encoder {} gives {}-dimensional embeddings: \
                         the detector was exported with another text model",
                        outlet.name(),
                        describe(outlet.dtype()),
                        text.model.display(),
                        text.dim()
                    );
                }
                let mut embeddings = Vec::with_capacity(classes.len() * text.dim());
                for class in &classes {
                    embeddings.extend(text.embed(class).with_context(|| format!("embedding the class `{class}`"))?);
                }
                let shape = if dims.len() == 3 {
                    vec![1, classes.len() as i64, text.dim() as i64]
                } else {
                    vec![classes.len() as i64, text.dim() as i64]
                };
                let tensor = Tensor::from_array((shape, embeddings))
                    .map_err(|e| anyhow::anyhow!("detector {shown}: input `{}`: {e}", outlet.name()))?;
                Some((outlet.name().to_string(), tensor))
            }
        };

        Ok(Self {
            input_name: image.name().to_string(),
            session,
            model: model.to_path_buf(),
            width,
            height,
            classes,
            text_input,
            config: config.clone(),
        })
    }

    pub fn classes(&self) -> &[String] {
        &self.classes
    }

    /// The frame's boxes, best first, after the threshold and suppression.
    pub fn detect(&mut self, color: &ColorImage) -> anyhow::Result<Vec<Detection>> {
        let (input, letterbox) = letterboxed(color, self.width, self.height);
        let shown = self.model.display();
        let image = Tensor::from_array((vec![1i64, 3, self.height as i64, self.width as i64], input))
            .map_err(|e| anyhow::anyhow!("detector {shown}: input tensor: {e}"))?;
        let mut feed: Vec<(String, ort::session::SessionInputValue)> = vec![(self.input_name.clone(), image.into())];
        if let Some((name, embeddings)) = &self.text_input {
            feed.push((name.clone(), embeddings.into()));
        }
        let outputs = self.session.run(feed).map_err(|e| anyhow::anyhow!("detector {shown}: run: {e}"))?;
        let (shape, values) = outputs[0].try_extract_tensor::<f32>().map_err(|e| {
            anyhow::anyhow!("detector {shown}: the first output is not float32 ({e}); expected {OUTPUT_CONTRACT}")
        })?;
        let candidates = candidates_from_output(shape, values, self.classes.len()).map_err(|m| {
            anyhow::anyhow!("detector {shown}: {m}; expected {OUTPUT_CONTRACT} with C = {} classes", self.classes.len())
        })?;
        Ok(select(candidates, &letterbox, (color.width as f32, color.height as f32), &self.config))
    }
}

/// A candidate box in input pixels: centre, size, best score and its class.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Candidate {
    pub center: [f32; 2],
    pub size: [f32; 2],
    pub score: f32,
    pub class: usize,
}

/// Reads `[1, 4 + C, N]` or `[1, N, 4 + C]`: the best class of each box.
pub fn candidates_from_output(shape: &[i64], values: &[f32], classes: usize) -> Result<Vec<Candidate>, String> {
    let channels = 4 + classes;
    let &[1, a, b] = shape else { return Err(format!("the first output is {shape:?}")) };
    let (a, b) = (a as usize, b as usize);
    if values.len() != a * b {
        return Err(format!("the first output {shape:?} holds {} values", values.len()));
    }
    // Channels first (Ultralytics) unless only the last axis has 4 + C entries.
    let channels_first = if a == channels {
        true
    } else if b == channels {
        false
    } else {
        return Err(format!("the first output is {shape:?}: neither axis has 4 + C = {channels} entries"));
    };
    let count = if channels_first { b } else { a };
    let at = |n: usize, c: usize| if channels_first { values[c * count + n] } else { values[n * channels + c] };
    let mut out = Vec::new();
    for n in 0..count {
        let mut best = (f32::NEG_INFINITY, 0);
        for c in 0..classes {
            let s = at(n, 4 + c);
            // NaN never wins: a broken score is no detection.
            if s > best.0 {
                best = (s, c);
            }
        }
        let candidate =
            Candidate { center: [at(n, 0), at(n, 1)], size: [at(n, 2), at(n, 3)], score: best.0, class: best.1 };
        if candidate.center.iter().chain(&candidate.size).all(|v| v.is_finite()) && best.0.is_finite() {
            out.push(candidate);
        }
    }
    Ok(out)
}

/// The threshold, the letterbox undone, boxes clipped to the frame, then greedy NMS and the cap.
pub fn select(
    candidates: Vec<Candidate>,
    letterbox: &Letterbox,
    (frame_w, frame_h): (f32, f32),
    config: &DetectorConfig,
) -> Vec<Detection> {
    let mut boxes: Vec<Detection> = candidates
        .into_iter()
        .filter(|c| c.score >= config.score_threshold && c.size[0] > 0.0 && c.size[1] > 0.0)
        .filter_map(|c| {
            let to_frame_x = |x: f32| ((x - letterbox.pad_x) / letterbox.scale).clamp(0.0, frame_w);
            let to_frame_y = |y: f32| ((y - letterbox.pad_y) / letterbox.scale).clamp(0.0, frame_h);
            let bbox = [
                to_frame_x(c.center[0] - c.size[0] / 2.0),
                to_frame_y(c.center[1] - c.size[1] / 2.0),
                to_frame_x(c.center[0] + c.size[0] / 2.0),
                to_frame_y(c.center[1] + c.size[1] / 2.0),
            ];
            // A box wholly in the padding has no frame pixel.
            (bbox[2] - bbox[0] >= 1.0 && bbox[3] - bbox[1] >= 1.0).then_some(Detection {
                bbox,
                score: c.score,
                class: c.class,
            })
        })
        .collect();
    // Best first; ties by position so the order never depends on the model's candidate order.
    boxes.sort_by(|a, b| {
        b.score.total_cmp(&a.score).then_with(|| {
            a.bbox.iter().zip(&b.bbox).fold(std::cmp::Ordering::Equal, |o, (x, y)| o.then(x.total_cmp(y)))
        })
    });
    let mut kept: Vec<Detection> = Vec::new();
    for candidate in boxes {
        if kept.len() >= config.max_detections {
            break;
        }
        let suppressed = kept.iter().any(|k| {
            (config.class_agnostic_nms || k.class == candidate.class)
                && iou(&k.bbox, &candidate.bbox) > config.iou_threshold
        });
        if !suppressed {
            kept.push(candidate);
        }
    }
    kept
}

pub fn iou(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter;
    if union > 0.0 { inter / union } else { 0.0 }
}

/// The frame fitted into `width`×`height` keeping its aspect, centred, the rest grey: `[3, H, W]` RGB in
/// [0, 1] (planar), and the mapping back.
pub fn letterboxed(color: &ColorImage, width: usize, height: usize) -> (Vec<f32>, Letterbox) {
    let (fw, fh) = (color.width.max(1) as f32, color.height.max(1) as f32);
    let scale = (width as f32 / fw).min(height as f32 / fh);
    let (inner_w, inner_h) = ((fw * scale).round() as usize, (fh * scale).round() as usize);
    // Ultralytics splits the padding evenly (the odd pixel after the image).
    let pad_x = (width - inner_w.min(width)) / 2;
    let pad_y = (height - inner_h.min(height)) / 2;
    let mut planes = vec![PAD_VALUE; 3 * width * height];
    let plane = width * height;
    for y in 0..inner_h.min(height) {
        for x in 0..inner_w.min(width) {
            let rgb = super::image_ops::sample_bilinear(
                color,
                (x as f32 + 0.5) * fw / inner_w as f32 - 0.5,
                (y as f32 + 0.5) * fh / inner_h as f32 - 0.5,
            );
            let at = (y + pad_y) * width + x + pad_x;
            for c in 0..3 {
                planes[c * plane + at] = rgb[c] / 255.0;
            }
        }
    }
    (planes, Letterbox { scale, pad_x: pad_x as f32, pad_y: pad_y as f32 })
}

/// Ultralytics' `names` metadata, a Python dict literal such as `{0: 'person', 1: "kid's chair"}`, as the
/// names in index order (indices must run 0, 1, … without gaps).
pub fn parse_names(text: &str) -> anyhow::Result<Vec<String>> {
    let inner = text.trim().strip_prefix('{').and_then(|t| t.strip_suffix('}')).context("no braces")?;
    let mut entries: Vec<(usize, String)> = Vec::new();
    let mut rest = inner.trim();
    while !rest.is_empty() {
        let colon = rest.find(':').context("an entry without `:`")?;
        let index: usize = rest[..colon].trim().parse().with_context(|| format!("index `{}`", rest[..colon].trim()))?;
        let after = rest[colon + 1..].trim_start();
        let quote = after.chars().next().filter(|c| *c == '\'' || *c == '"').context("a name without quotes")?;
        let body = &after[1..];
        let mut name = String::new();
        let mut chars = body.char_indices();
        let mut end = None;
        while let Some((i, c)) = chars.next() {
            match c {
                '\\' => {
                    if let Some((_, escaped)) = chars.next() {
                        name.push(escaped);
                    }
                }
                c if c == quote => {
                    end = Some(i + c.len_utf8());
                    break;
                }
                c => name.push(c),
            }
        }
        let end = end.context("an unterminated name")?;
        entries.push((index, name));
        rest = body[end..].trim_start();
        rest = rest.strip_prefix(',').unwrap_or(rest).trim_start();
    }
    entries.sort_by_key(|(i, _)| *i);
    for (expected, (index, _)) in entries.iter().enumerate() {
        if *index != expected {
            bail!("the indices skip {expected}");
        }
    }
    if entries.is_empty() {
        bail!("no names");
    }
    Ok(entries.into_iter().map(|(_, n)| n).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_metadata_as_ultralytics_writes_it() {
        assert_eq!(parse_names("{0: 'chair', 1: \"kid's bed\", 2: 'a\\'b'}").unwrap(), ["chair", "kid's bed", "a'b"]);
        assert_eq!(parse_names("{1: 'b', 0: 'a'}").unwrap(), ["a", "b"]);
        assert!(parse_names("{0: 'a', 2: 'c'}").is_err());
        assert!(parse_names("[0, 1]").is_err());
        assert!(parse_names("{0: 'open").is_err());
        assert!(parse_names("{}").is_err());
    }

    #[test]
    fn letterbox_maps_back_to_frame_pixels() {
        let color = ColorImage::from_pixels(320, 240, vec![[200, 100, 50]; 320 * 240]).unwrap();
        let (planes, lb) = letterboxed(&color, 640, 640);
        assert_eq!(lb, Letterbox { scale: 2.0, pad_x: 0.0, pad_y: 80.0 });
        // Padding grey above the image, the image's colour inside it.
        assert!((planes[10 * 640 + 10] - PAD_VALUE).abs() < 1e-6);
        assert!((planes[300 * 640 + 10] - 200.0 / 255.0).abs() < 1e-5);
        let config = DetectorConfig::default();
        let c = Candidate { center: [320.0, 320.0], size: [100.0, 60.0], score: 0.9, class: 0 };
        let d = select(vec![c], &lb, (320.0, 240.0), &config);
        assert_eq!(d[0].bbox, [135.0, 105.0, 185.0, 135.0]);
    }

    #[test]
    fn suppression_threshold_and_cap() {
        let lb = Letterbox { scale: 1.0, pad_x: 0.0, pad_y: 0.0 };
        let c = |x: f32, score: f32, class: usize| Candidate { center: [x, 50.0], size: [40.0, 40.0], score, class };
        let mut config = DetectorConfig { iou_threshold: 0.5, ..Default::default() };
        // 50 and 55 overlap with IoU 0.78: the weaker goes; 150 stays; 0.1 is under the threshold.
        let picked = select(
            vec![c(55.0, 0.8, 1), c(50.0, 0.9, 0), c(150.0, 0.7, 0), c(250.0, 0.1, 0)],
            &lb,
            (400.0, 100.0),
            &config,
        );
        assert_eq!(picked.iter().map(|d| d.score).collect::<Vec<_>>(), [0.9, 0.7]);
        config.class_agnostic_nms = false;
        let picked = select(vec![c(55.0, 0.8, 1), c(50.0, 0.9, 0)], &lb, (400.0, 100.0), &config);
        assert_eq!(picked.len(), 2);
        config.max_detections = 1;
        assert_eq!(select(vec![c(55.0, 0.8, 1), c(150.0, 0.9, 0)], &lb, (400.0, 100.0), &config).len(), 1);
    }

    #[test]
    fn both_output_layouts_read_the_same() {
        // Two boxes, two classes: channels-first [1, 6, 2] and boxes-first [1, 2, 6].
        let boxes = [[10.0, 20.0, 4.0, 6.0, 0.1, 0.8], [30.0, 40.0, 8.0, 2.0, 0.7, f32::NAN]];
        let first: Vec<f32> = (0..6).flat_map(|c| boxes.iter().map(move |b| b[c])).collect();
        let last: Vec<f32> = boxes.iter().flatten().copied().collect();
        let a = candidates_from_output(&[1, 6, 2], &first, 2).unwrap();
        let b = candidates_from_output(&[1, 2, 6], &last, 2).unwrap();
        assert_eq!(a, b);
        assert_eq!((a[0].class, a[0].score, a[1].class), (1, 0.8, 0));
        assert!(candidates_from_output(&[1, 5, 2], &first[..10], 2).is_err());
        assert!(candidates_from_output(&[1, 6, 2], &first[..5], 2).is_err());
    }
}
