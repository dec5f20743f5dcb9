//! The box-prompted segmenter of `perception.backend = "onnx"`: SAM (or a SAM-family model with SAM's
//! interface: MobileSAM, EfficientSAM exports) as an image encoder and a prompt decoder (docs/MODELS.md).
//!
//! - encoder: input float32 `[1, 3, S, S]`, the frame resized so its longer side is S, at the top-left,
//!   normalized with SAM's pixel mean and std (0–255 units), zero elsewhere; first output the image
//!   embedding (any float32 shape, passed to the decoder as it is).
//! - decoder (SAM's `export_onnx_model.py` interface): inputs `image_embeddings`, `point_coords` float32
//!   `[1, N, 2]` in the encoder's input pixels, `point_labels` float32 `[1, N]` (a box is its two corners
//!   with labels 2 and 3), and where present `mask_input` `[1, 1, 4h, 4w]` (zeros), `has_mask_input` `[1]`
//!   (0) and `orig_im_size` `[2]` (the frame's height and width); outputs `masks` float32 `[1, M, H', W']`
//!   mask logits (at the frame's size, or over the encoder's S×S input at any resolution) and, when present,
//!   `iou_predictions` `[1, M]`: the mask of the highest predicted IoU is taken, its logits above 0.

use std::path::{Path, PathBuf};

use anyhow::bail;
use dgsg_components::image::MaskImage;
use ort::session::{Session, SessionInputValue};
use ort::value::{Tensor, TensorElementType};

use super::image_ops::{RgbView, fit_square};
use super::tensors::{describe, dims_of, element_type, fixed, input_named, names, output_named};

/// SAM's pixel normalization (`segment_anything/modeling/sam.py`), in 0–255 units.
const SAM_MEAN: [f32; 3] = [123.675, 116.28, 103.53];
const SAM_STD: [f32; 3] = [58.395, 57.12, 57.375];
/// SAM pads with zeros after normalization, which is the mean before it.
const SAM_FILL: [f32; 3] = SAM_MEAN;
/// Logits above this are inside the mask (SAM's `mask_threshold`).
const MASK_THRESHOLD: f32 = 0.0;
/// Box corner labels of SAM's prompt encoder.
const TOP_LEFT: f32 = 2.0;
const BOTTOM_RIGHT: f32 = 3.0;

pub const ENCODER_CONTRACT: &str =
    "input float32 [1, 3, S, S] (SAM-normalized, S fixed), output float32 image embeddings";
const DECODER_INPUTS: [&str; 6] =
    ["image_embeddings", "point_coords", "point_labels", "mask_input", "has_mask_input", "orig_im_size"];

/// The frame's embedding and how it was fitted into the encoder's square.
pub struct Embedding {
    /// Made once per frame and fed, by reference, to every box's decoder run.
    tensor: Tensor<f32>,
    /// Frame pixels to encoder-input pixels.
    scale: f32,
    frame: (u32, u32),
}

pub struct Segmenter {
    encoder: Session,
    decoder: Session,
    pub encoder_model: PathBuf,
    pub decoder_model: PathBuf,
    encoder_input: String,
    side: usize,
    /// `mask_input`'s fixed shape, when the decoder has that input.
    mask_input: Option<Vec<i64>>,
    has_mask_input: bool,
    orig_im_size: bool,
    masks_output: String,
    iou_output: Option<String>,
}

impl Segmenter {
    pub fn load(
        encoder_model: &Path,
        decoder_model: &Path,
        config: &dgsg_components::config::SegmenterConfig,
        runtime: Option<&Path>,
        threads: usize,
    ) -> anyhow::Result<Self> {
        let open = |path: &Path, key: &str, checksum: (Option<&str>, &str)| {
            super::runtime::open_model(path, key, checksum, runtime, threads)
        };
        let encoder_checksum = (config.encoder_sha256.as_deref(), "perception.onnx.segmenter.encoder_sha256");
        let encoder = open(encoder_model, "perception.onnx.segmenter.encoder", encoder_checksum)?;
        let decoder_checksum = (config.decoder_sha256.as_deref(), "perception.onnx.segmenter.decoder_sha256");
        let decoder = open(decoder_model, "perception.onnx.segmenter.decoder", decoder_checksum)?;
        let (enc, dec) = (encoder_model.display(), decoder_model.display());

        let Some(input) = encoder.inputs().first() else {
            bail!("segmenter encoder {enc}: no input; expected {ENCODER_CONTRACT}")
        };
        let side = dims_of(input, TensorElementType::Float32, 4)
            .filter(|d| matches!(d[0], 1 | -1) && d[1] == 3 && d[2] == d[3])
            .and_then(|d| fixed(d[2]))
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "segmenter encoder {enc}: input `{}` is {}; expected {ENCODER_CONTRACT}",
                    input.name(),
                    describe(input.dtype())
                )
            })?;
        let Some(embedding) = encoder.outputs().first() else {
            bail!("segmenter encoder {enc}: no output; expected {ENCODER_CONTRACT}")
        };
        if element_type(embedding) != Some(TensorElementType::Float32) {
            bail!(
                "segmenter encoder {enc}: output `{}` is {}; expected float32 image embeddings",
                embedding.name(),
                describe(embedding.dtype())
            );
        }

        for outlet in decoder.inputs() {
            if !DECODER_INPUTS.contains(&outlet.name()) {
                bail!(
                    "segmenter decoder {dec}: input `{}` ({}) is not one of SAM's decoder inputs ({}); export the decoder with \
                     segment_anything's scripts/export_onnx_model.py (docs/MODELS.md)",
                    outlet.name(),
                    describe(outlet.dtype()),
                    DECODER_INPUTS.join(", ")
                );
            }
            if element_type(outlet) != Some(TensorElementType::Float32) {
                bail!(
                    "segmenter decoder {dec}: input `{}` is {}; expected float32",
                    outlet.name(),
                    describe(outlet.dtype())
                );
            }
        }
        for required in &DECODER_INPUTS[..3] {
            if input_named(&decoder, required).is_none() {
                bail!("segmenter decoder {dec}: no input `{required}` (it has {})", names(decoder.inputs()));
            }
        }
        let embeddings_in = input_named(&decoder, "image_embeddings").expect("checked above");
        if let (Some(a), Some(b)) = (shape_of(embedding), shape_of(embeddings_in)) {
            let clash = a.len() != b.len() || a.iter().zip(&b).any(|(x, y)| *x != -1 && *y != -1 && x != y);
            if clash {
                bail!(
                    "segmenter: the encoder {enc}'s output `{}` is {}, and the decoder {dec}'s input `image_embeddings` is {}: \
                     the two halves come from different models",
                    embedding.name(),
                    describe(embedding.dtype()),
                    describe(embeddings_in.dtype())
                );
            }
        }
        let checked = |name: &str, rank: usize| -> anyhow::Result<Option<Vec<i64>>> {
            match input_named(&decoder, name) {
                None => Ok(None),
                Some(o) => dims_of(o, TensorElementType::Float32, rank).map(Some).ok_or_else(|| {
                    anyhow::anyhow!(
                        "segmenter decoder {dec}: input `{name}` is {}; expected rank {rank}",
                        describe(o.dtype())
                    )
                }),
            }
        };
        checked("point_coords", 3)?;
        checked("point_labels", 2)?;
        let mask_input = checked("mask_input", 4)?;
        if let Some(d) = &mask_input
            && d.iter().any(|&v| v < 1)
        {
            bail!("segmenter decoder {dec}: input `mask_input` is {d:?}; expected a fixed [1, 1, 4h, 4w]");
        }
        let has_mask_input = checked("has_mask_input", 1)?.is_some();
        let orig_im_size = checked("orig_im_size", 1)?.is_some();
        let masks = output_named(&decoder, "masks").or_else(|| decoder.outputs().first()).ok_or_else(|| {
            anyhow::anyhow!("segmenter decoder {dec}: no output; expected `masks` float32 [1, M, H, W]")
        })?;
        if dims_of(masks, TensorElementType::Float32, 4).is_none() {
            bail!(
                "segmenter decoder {dec}: output `{}` is {}; expected float32 [1, M, H, W] mask logits",
                masks.name(),
                describe(masks.dtype())
            );
        }
        let iou_output = output_named(&decoder, "iou_predictions").map(|o| o.name().to_string());
        Ok(Self {
            encoder_input: input.name().to_string(),
            masks_output: masks.name().to_string(),
            side,
            mask_input,
            has_mask_input,
            orig_im_size,
            iou_output,
            encoder,
            decoder,
            encoder_model: encoder_model.to_path_buf(),
            decoder_model: decoder_model.to_path_buf(),
        })
    }

    /// Runs the encoder on the frame (its pixels in 0–255).
    pub fn embed(&mut self, frame: &RgbView) -> anyhow::Result<Embedding> {
        let (planes, scale, _) = fit_square(frame, self.side, false, SAM_MEAN, SAM_STD, SAM_FILL);
        let enc = self.encoder_model.display();
        let side = self.side as i64;
        let tensor = Tensor::from_array((vec![1i64, 3, side, side], planes))
            .map_err(|e| anyhow::anyhow!("segmenter encoder {enc}: input tensor: {e}"))?;
        let feed: Vec<(String, SessionInputValue)> = vec![(self.encoder_input.clone(), tensor.into())];
        let outputs = self.encoder.run(feed).map_err(|e| anyhow::anyhow!("segmenter encoder {enc}: run: {e}"))?;
        let (shape, values) = outputs[0]
            .try_extract_tensor::<f32>()
            .map_err(|e| anyhow::anyhow!("segmenter encoder {enc}: output is not float32: {e}"))?;
        let tensor = Tensor::from_array((shape.to_vec(), values.to_vec()))
            .map_err(|e| anyhow::anyhow!("segmenter encoder {enc}: the image embedding: {e}"))?;
        Ok(Embedding { tensor, scale, frame: (frame.width as u32, frame.height as u32) })
    }

    /// The mask of the box [x0, y0, x1, y1] (frame pixels), at the frame's size.
    pub fn segment(&mut self, embedding: &Embedding, bbox: [f32; 4]) -> anyhow::Result<MaskImage> {
        let dec = self.decoder_model.display();
        let fault = |what: &str, e: ort::Error| anyhow::anyhow!("segmenter decoder {dec}: {what}: {e}");
        let s = embedding.scale;
        let corners = vec![bbox[0] * s, bbox[1] * s, bbox[2] * s, bbox[3] * s];
        let (fw, fh) = embedding.frame;
        let mut feed: Vec<(String, SessionInputValue)> = vec![
            ("image_embeddings".into(), (&embedding.tensor).into()),
            (
                "point_coords".into(),
                Tensor::from_array((vec![1i64, 2, 2], corners)).map_err(|e| fault("point_coords", e))?.into(),
            ),
            (
                "point_labels".into(),
                Tensor::from_array((vec![1i64, 2], vec![TOP_LEFT, BOTTOM_RIGHT]))
                    .map_err(|e| fault("point_labels", e))?
                    .into(),
            ),
        ];
        if let Some(shape) = &self.mask_input {
            let n = shape.iter().product::<i64>() as usize;
            feed.push((
                "mask_input".into(),
                Tensor::from_array((shape.clone(), vec![0.0f32; n])).map_err(|e| fault("mask_input", e))?.into(),
            ));
        }
        if self.has_mask_input {
            feed.push((
                "has_mask_input".into(),
                Tensor::from_array((vec![1i64], vec![0.0f32])).map_err(|e| fault("has_mask_input", e))?.into(),
            ));
        }
        if self.orig_im_size {
            feed.push((
                "orig_im_size".into(),
                Tensor::from_array((vec![2i64], vec![fh as f32, fw as f32]))
                    .map_err(|e| fault("orig_im_size", e))?
                    .into(),
            ));
        }
        let outputs = self.decoder.run(feed).map_err(|e| fault("run", e))?;
        let (shape, logits) = outputs[self.masks_output.as_str()]
            .try_extract_tensor::<f32>()
            .map_err(|e| fault(&format!("output `{}` is not float32", self.masks_output), e))?;
        let &[1, count, mh, mw] = &shape[..] else {
            bail!("segmenter decoder {dec}: output `{}` is {:?}; expected [1, M, H, W]", self.masks_output, &shape[..]);
        };
        let (count, mh, mw) = (count as usize, mh as usize, mw as usize);
        if count == 0 || mh == 0 || mw == 0 || logits.len() != count * mh * mw {
            bail!(
                "segmenter decoder {dec}: output `{}` is {:?} with {} values",
                self.masks_output,
                &shape[..],
                logits.len()
            );
        }
        let best = match &self.iou_output {
            Some(name) => {
                let (_, scores) = outputs[name.as_str()].try_extract_tensor::<f32>().map_err(|e| fault(name, e))?;
                (0..count.min(scores.len())).max_by(|&a, &b| scores[a].total_cmp(&scores[b])).unwrap_or(0)
            }
            None => 0,
        };
        let logits = &logits[best * mh * mw..(best + 1) * mh * mw];
        Ok(mask_from_logits(logits, (mw, mh), (fw, fh), self.side as f32 / embedding.scale.max(f32::MIN_POSITIVE)))
    }
}

/// The frame-sized mask of `logits` (`mw`×`mh`): at the frame's size they are read as they are; otherwise
/// they cover the encoder's square input, whose side is `square_in_frame` frame pixels, and are sampled
/// bilinearly at each frame pixel's centre.
pub fn mask_from_logits(
    logits: &[f32],
    (mw, mh): (usize, usize),
    (fw, fh): (u32, u32),
    square_in_frame: f32,
) -> MaskImage {
    let mut mask = MaskImage::filled(fw, fh, false);
    if (mw, mh) == (fw as usize, fh as usize) {
        for (m, &l) in mask.pixels.iter_mut().zip(logits) {
            *m = l > MASK_THRESHOLD;
        }
        return mask;
    }
    let (sx, sy) = (mw as f32 / square_in_frame, mh as f32 / square_in_frame);
    for y in 0..fh as usize {
        let gy = ((y as f32 + 0.5) * sy - 0.5).clamp(0.0, (mh - 1) as f32);
        let (y0, fy) = (gy.floor() as usize, gy - gy.floor());
        let y1 = (y0 + 1).min(mh - 1);
        for x in 0..fw as usize {
            let gx = ((x as f32 + 0.5) * sx - 0.5).clamp(0.0, (mw - 1) as f32);
            let (x0, fx) = (gx.floor() as usize, gx - gx.floor());
            let x1 = (x0 + 1).min(mw - 1);
            let at = |xx: usize, yy: usize| logits[yy * mw + xx];
            let v = (at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx) * (1.0 - fy)
                + (at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx) * fy;
            mask.pixels[y * fw as usize + x] = v > MASK_THRESHOLD;
        }
    }
    mask
}

fn shape_of(outlet: &ort::value::Outlet) -> Option<Vec<i64>> {
    match outlet.dtype() {
        ort::value::ValueType::Tensor { shape, .. } => Some(shape.to_vec()),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn low_resolution_logits_cover_the_square() {
        // 4×4 logits over a square of 8 frame pixels; positive in the left half. The frame is 8×6.
        let logits: Vec<f32> = (0..16).map(|i| if i % 4 < 2 { 1.0 } else { -1.0 }).collect();
        let mask = mask_from_logits(&logits, (4, 4), (8, 6), 8.0);
        for y in 0..6 {
            for x in 0..8 {
                assert_eq!(mask.pixels[y * 8 + x], x < 4, "{x},{y}");
            }
        }
        let full: Vec<f32> = (0..48).map(|i| if i == 5 { 1.0 } else { -1.0 }).collect();
        assert_eq!(mask_from_logits(&full, (8, 6), (8, 6), 8.0).pixels.iter().filter(|&&m| m).count(), 1);
    }
}
