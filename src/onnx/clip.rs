//! CLIP's two towers through ONNX Runtime: the text encoder (the engine's [`TextEncoder`], so that queries,
//! the detector's class prompts and the grounding all live in one space) and the image encoder (the masked
//! crops of perception's detections, and change detection's [`ImageEncoder`]). Contracts (docs/MODELS.md):
//!
//! - text: input `input_ids` int64 or int32 `[B, L]` (L fixed is the context length, else 77), optionally
//!   `attention_mask` of the same type (1 up to and with the end-of-text token); the first rank-2 float32
//!   output `[B, D]` is the projected embedding.
//! - image: input float32 `[B, 3, S, S]` (S fixed), CLIP-normalized; the first rank-2 float32 output `[B, D]`.
//!
//! Both embeddings are L2-normalized here, whatever the export did.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::{Context, bail};
use dgsg_components::backend::{BackendError, ImageCrop, ImageEncoder, TextEncoder};
use ort::session::{Session, SessionInputValue};
use ort::value::{Tensor, TensorElementType};

use super::image_ops::{RgbView, fit_square};
use super::runtime::open_model;
use super::tensors::{describe, dims_of, element_type, fixed, input_named, names};
use super::tokenizer::ClipTokenizer;

/// CLIP's image normalization (OpenAI's preprocess), in 0–255 units.
const CLIP_MEAN: [f32; 3] = [0.481_454_66 * 255.0, 0.457_827_5 * 255.0, 0.408_210_73 * 255.0];
const CLIP_STD: [f32; 3] = [0.268_629_54 * 255.0, 0.261_302_6 * 255.0, 0.275_777_1 * 255.0];
/// OpenAI CLIP's context length, for a text model whose sequence axis is dynamic.
const DEFAULT_CONTEXT: usize = 77;

pub const TEXT_CONTRACT: &str =
    "input `input_ids` int64 or int32 [B, L] (optionally `attention_mask`), output float32 [B, D]";
pub const IMAGE_CONTRACT: &str = "input float32 [B, 3, S, S] (CLIP-normalized, S fixed), output float32 [B, D]";

/// The name `instances.json` records for features of this encoder pair; `dgsg query` reloads it from
/// `[perception.onnx.clip]`.
pub const ENCODER_NAME: &str = "clip-onnx";

fn first_embedding_output(session: &Session) -> Option<(usize, String)> {
    session
        .outputs()
        .iter()
        .enumerate()
        .find(|(_, o)| dims_of(o, TensorElementType::Float32, 2).is_some())
        .map(|(i, o)| (i, o.name().to_string()))
}

/// Runs either tower: its `[B, D]` output `output` as B rows, checked against the `batch` fed.
fn run_embeddings(
    session: &Mutex<Session>,
    feed: Vec<(String, SessionInputValue)>,
    output: usize,
    batch: usize,
) -> anyhow::Result<Vec<Vec<f32>>> {
    let mut session = session.lock().unwrap_or_else(|p| p.into_inner());
    let outputs = session.run(feed).map_err(|e| anyhow::anyhow!("run: {e}"))?;
    let (shape, values) = outputs[output].try_extract_tensor::<f32>()?;
    let &[b, d] = &shape[..] else { bail!("output is {:?}, expected [B, D]", &shape[..]) };
    if b as usize != batch || d < 1 || values.len() != batch * d as usize {
        bail!("output is {:?} for a batch of {batch}", &shape[..]);
    }
    Ok(values.chunks(d as usize).map(<[f32]>::to_vec).collect())
}

fn unit(mut v: Vec<f32>) -> Option<Vec<f32>> {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if !(n.is_finite() && n > 0.0) {
        return None;
    }
    v.iter_mut().for_each(|x| *x /= n);
    Some(v)
}

pub struct ClipText {
    session: Mutex<Session>,
    pub model: PathBuf,
    tokenizer: ClipTokenizer,
    pub vocab: PathBuf,
    ids_name: String,
    ids_int32: bool,
    mask_name: Option<String>,
    context: usize,
    output: usize,
    dim: usize,
}

impl ClipText {
    pub fn load(
        model: &Path,
        vocab: &Path,
        config: &dgsg_components::config::ClipConfig,
        runtime: Option<&Path>,
        threads: usize,
    ) -> anyhow::Result<Self> {
        let tokenizer = ClipTokenizer::from_file(vocab)
            .with_context(|| format!("perception.onnx.clip.vocab = {}", vocab.display()))?;
        let checksum = (config.text_sha256.as_deref(), "perception.onnx.clip.text_sha256");
        let session = open_model(model, "perception.onnx.clip.text", checksum, runtime, threads)?;
        let shown = model.display();
        let ids = input_named(&session, "input_ids")
            .or_else(|| session.inputs().first())
            .ok_or_else(|| anyhow::anyhow!("CLIP text encoder {shown}: no input; expected {TEXT_CONTRACT}"))?;
        let ids_int32 = match element_type(ids) {
            Some(TensorElementType::Int64) => false,
            Some(TensorElementType::Int32) => true,
            _ => bail!(
                "CLIP text encoder {shown}: input `{}` is {}; expected {TEXT_CONTRACT}",
                ids.name(),
                describe(ids.dtype())
            ),
        };
        let dims = dims_of(ids, element_type(ids).expect("checked"), 2).ok_or_else(|| {
            anyhow::anyhow!(
                "CLIP text encoder {shown}: input `{}` is {}; expected {TEXT_CONTRACT}",
                ids.name(),
                describe(ids.dtype())
            )
        })?;
        let context = fixed(dims[1]).unwrap_or(DEFAULT_CONTEXT);
        let mut mask_name = None;
        for other in session.inputs().iter().filter(|o| o.name() != ids.name()) {
            if other.name() != "attention_mask" || element_type(other) != element_type(ids) {
                bail!(
                    "CLIP text encoder {shown}: input `{}` ({}) is neither `input_ids` nor an `attention_mask` of its type (inputs: {})",
                    other.name(),
                    describe(other.dtype()),
                    names(session.inputs())
                );
            }
            mask_name = Some(other.name().to_string());
        }
        let Some((output, _)) = first_embedding_output(&session) else {
            bail!(
                "CLIP text encoder {shown}: no float32 [B, D] output (outputs: {}); expected {TEXT_CONTRACT}",
                names(session.outputs())
            );
        };
        let mut text = Self {
            ids_name: ids.name().to_string(),
            session: Mutex::new(session),
            model: model.to_path_buf(),
            tokenizer,
            vocab: vocab.to_path_buf(),
            ids_int32,
            mask_name,
            context,
            output,
            dim: 0,
        };
        // The probe: a prompt, and the vocabulary's highest id (end-of-text), which a text model with a
        // smaller token table cannot look up — the tokenizer and the model must be the same CLIP's.
        let probe = text.run_ids(&[text.tokenizer.tokenize("a photo of a chair", context)]).map_err(|e| {
            anyhow::anyhow!(
                "CLIP text encoder {shown}, input `{}`: {e} — the tokenizer {} ({} ids) does not match the model",
                text.ids_name,
                vocab.display(),
                text.tokenizer.vocab_size()
            )
        })?;
        let mut highest = vec![0u32; context];
        highest[0] = text.tokenizer.start_of_text();
        highest[1] = (text.tokenizer.vocab_size() - 1) as u32;
        text.run_ids(&[highest]).map_err(|e| {
            anyhow::anyhow!(
                "CLIP text encoder {shown}, input `{}`: the id {} of the tokenizer {} is out of the model's token table ({e}): \
                 the tokenizer and the text model are not the same CLIP's",
                text.ids_name,
                text.tokenizer.vocab_size() - 1,
                vocab.display()
            )
        })?;
        text.dim = probe[0].len();
        Ok(text)
    }

    /// The text tower and vocabulary that `[perception.onnx.clip]` names (relative paths under
    /// `perception.onnx.dir`).
    pub fn configured(onnx: &dgsg_components::config::OnnxPerceptionConfig) -> anyhow::Result<Self> {
        let model = super::perception::model_path(onnx, onnx.clip.text.as_deref(), "perception.onnx.clip.text")?;
        let vocab = super::perception::model_path(onnx, onnx.clip.vocab.as_deref(), "perception.onnx.clip.vocab")?;
        Self::load(&model, &vocab, &onnx.clip, onnx.runtime.as_deref(), onnx.threads)
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The embedding of each row of token ids (not normalized).
    fn run_ids(&self, rows: &[Vec<u32>]) -> anyhow::Result<Vec<Vec<f32>>> {
        let (batch, context) = (rows.len(), self.context);
        let flat: Vec<u32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        let shape = vec![batch as i64, context as i64];
        // Up to and with the end-of-text token (the first occurrence: the prompt's own).
        let eot = self.tokenizer.end_of_text();
        let tensor = |values: &[u32]| -> anyhow::Result<SessionInputValue<'static>> {
            Ok(if self.ids_int32 {
                Tensor::from_array((shape.clone(), values.iter().map(|&v| v as i32).collect::<Vec<_>>()))?.into()
            } else {
                Tensor::from_array((shape.clone(), values.iter().map(|&v| v as i64).collect::<Vec<_>>()))?.into()
            })
        };
        let mut feed: Vec<(String, SessionInputValue)> = vec![(self.ids_name.clone(), tensor(&flat)?)];
        if let Some(name) = &self.mask_name {
            let mask: Vec<u32> = rows
                .iter()
                .flat_map(|r| {
                    let end = r.iter().position(|&t| t == eot).map_or(r.len(), |p| p + 1);
                    (0..r.len()).map(move |i| u32::from(i < end))
                })
                .collect();
            feed.push((name.clone(), tensor(&mask)?));
        }
        run_embeddings(&self.session, feed, self.output, batch)
    }

    /// The unit embedding of `text`.
    pub fn embed(&self, text: &str) -> anyhow::Result<Vec<f32>> {
        let ids = self.tokenizer.tokenize(text, self.context);
        let raw = self.run_ids(&[ids]).with_context(|| format!("CLIP text encoder {}", self.model.display()))?;
        unit(raw.into_iter().next().unwrap_or_default()).with_context(|| {
            format!("CLIP text encoder {}: a zero or non-finite embedding of `{text}`", self.model.display())
        })
    }
}

impl TextEncoder for ClipText {
    fn name(&self) -> &str {
        ENCODER_NAME
    }

    fn dim(&self) -> usize {
        self.dim
    }

    fn encode(&self, text: &str) -> Result<Vec<f32>, BackendError> {
        if text.trim().is_empty() {
            return Err(BackendError::Failed { backend: ENCODER_NAME.into(), message: "no text to embed".into() });
        }
        self.embed(text).map_err(|e| BackendError::Failed { backend: ENCODER_NAME.into(), message: format!("{e:#}") })
    }
}

pub struct ClipImage {
    session: Mutex<Session>,
    pub model: PathBuf,
    input_name: String,
    side: usize,
    /// Crops per run: 1 for a model with a fixed batch of one.
    batch: usize,
    output: usize,
    dim: usize,
    mask_background: bool,
}

impl ClipImage {
    pub fn load(
        model: &Path,
        config: &dgsg_components::config::ClipConfig,
        runtime: Option<&Path>,
        threads: usize,
    ) -> anyhow::Result<Self> {
        let checksum = (config.image_sha256.as_deref(), "perception.onnx.clip.image_sha256");
        let session = open_model(model, "perception.onnx.clip.image", checksum, runtime, threads)?;
        let shown = model.display();
        let [input] = session.inputs() else {
            bail!(
                "CLIP image encoder {shown}: {} inputs ({}); expected {IMAGE_CONTRACT}",
                session.inputs().len(),
                names(session.inputs())
            );
        };
        let dims = dims_of(input, TensorElementType::Float32, 4)
            .filter(|d| d[1] == 3 && d[2] == d[3] && fixed(d[2]).is_some() && (d[0] == -1 || d[0] >= 1))
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "CLIP image encoder {shown}: input `{}` is {}; expected {IMAGE_CONTRACT}",
                    input.name(),
                    describe(input.dtype())
                )
            })?;
        let batch = match fixed(dims[0]) {
            Some(1) => 1,
            Some(n) => bail!(
                "CLIP image encoder {shown}: input `{}` has a fixed batch of {n}; export it with a batch of 1 or dynamic",
                input.name()
            ),
            None => config.batch,
        };
        let Some((output, _)) = first_embedding_output(&session) else {
            bail!(
                "CLIP image encoder {shown}: no float32 [B, D] output (outputs: {}); expected {IMAGE_CONTRACT}",
                names(session.outputs())
            );
        };
        let mut image = Self {
            input_name: input.name().to_string(),
            side: fixed(dims[2]).expect("checked"),
            session: Mutex::new(session),
            model: model.to_path_buf(),
            batch,
            output,
            dim: 0,
            mask_background: config.mask_background,
        };
        let grey = vec![[128.0f32; 3]; 4];
        let probe = image
            .run(&[image.planes(&RgbView { width: 2, height: 2, rgb: &grey, mask: None })])
            .with_context(|| format!("CLIP image encoder {shown}: a probe run"))?;
        image.dim = probe[0].len();
        Ok(image)
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The crop as the model's input: fitted into the square, centred, the rest (and, when configured, what
    /// the mask leaves out) the mean colour.
    pub fn planes(&self, view: &RgbView) -> Vec<f32> {
        let view = RgbView { mask: if self.mask_background { view.mask } else { None }, ..*view };
        fit_square(&view, self.side, true, CLIP_MEAN, CLIP_STD, CLIP_MEAN).0
    }

    fn run(&self, crops: &[Vec<f32>]) -> anyhow::Result<Vec<Vec<f32>>> {
        let side = self.side as i64;
        let flat: Vec<f32> = crops.iter().flatten().copied().collect();
        let tensor = Tensor::from_array((vec![crops.len() as i64, 3, side, side], flat))?;
        let feed: Vec<(String, SessionInputValue)> = vec![(self.input_name.clone(), tensor.into())];
        run_embeddings(&self.session, feed, self.output, crops.len())
    }

    /// The unit embeddings of prepared crops ([`planes`](Self::planes)), batched as the model allows; `None`
    /// for a crop whose embedding is zero or not finite.
    pub fn embed_planes(&self, crops: &[Vec<f32>]) -> anyhow::Result<Vec<Option<Vec<f32>>>> {
        let mut out = Vec::with_capacity(crops.len());
        for chunk in crops.chunks(self.batch.max(1)) {
            let raw = self.run(chunk).with_context(|| format!("CLIP image encoder {}", self.model.display()))?;
            out.extend(raw.into_iter().map(unit));
        }
        Ok(out)
    }
}

impl ImageEncoder for ClipImage {
    fn name(&self) -> &str {
        "clip-onnx-image"
    }

    fn encode_crop(&self, crop: &ImageCrop) -> Result<Option<Vec<f32>>, BackendError> {
        let fail = |message: String| BackendError::Failed { backend: "clip-onnx-image".into(), message };
        let n = crop.width as usize * crop.height as usize;
        if crop.rgb.len() != n || crop.mask.len() != n || n == 0 {
            return Err(fail(format!(
                "a {}×{} crop with {} pixels and {} mask values",
                crop.width,
                crop.height,
                crop.rgb.len(),
                crop.mask.len()
            )));
        }
        // The crop is sRGB in [0, 1]; the model's input is in 0–255 before normalization.
        let rgb: Vec<[f32; 3]> = crop.rgb.iter().map(|p| [p[0] * 255.0, p[1] * 255.0, p[2] * 255.0]).collect();
        let view =
            RgbView { width: crop.width as usize, height: crop.height as usize, rgb: &rgb, mask: Some(crop.mask) };
        let planes = self.planes(&view);
        let mut features = self.embed_planes(&[planes]).map_err(|e| fail(format!("{e:#}")))?;
        Ok(features.pop().flatten())
    }
}
