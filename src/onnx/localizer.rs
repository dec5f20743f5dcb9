//! The `onnx` coarse localizer (`reloc.localizer = "onnx"`): a scene-coordinate regression model (ACE-style)
//! predicts, for each s×s patch of the frame's colour, the world point it sees; PnP-RANSAC turns those 2D–3D
//! correspondences into the camera pose. The model's contract is checked when it is loaded and at each run
//! (docs/ACE.md):
//!
//! - first (and only) input: float32 `[1, 3, H, W]`, RGB in [0, 1] (the stored 8-bit values / 255). Fixed H, W
//!   that differ from the frame's: the frame is resized (bilinear) and the intrinsics scaled; dynamic dims take
//!   the frame's size.
//! - first output: float32 `[1, 3, H/s, W/s]`, world coordinates in metres; the stride s is read from the output
//!   shape and must be an integer ≥ 1 dividing both input dims. Cell (i, j) is the centre of its s×s patch, the
//!   pixel-coordinate point (s·j + s/2, s·i + s/2) (pixel centres at +0.5). Non-finite predictions are ignored;
//!   further outputs (a confidence) are not read.

use std::f64::consts::PI;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use dgsg_components::config::OnnxLocalizerConfig;
use dgsg_components::frame::{Frame, Intrinsics};
use dgsg_components::image::ColorImage;
use dgsg_components::reloc::{CoarseLocalizer, CoarsePose, LocalizeError, LocalizeRequest};
use dgsg_components::rng::{key, mix};
use dgsg_systems::pnp::{Correspondence, PnpPose, RansacSettings, pnp_ransac};
use glam::{Vec2, Vec3};
use ndarray::Array4;
use ort::session::Session;
use ort::value::{Outlet, TensorElementType, TensorRef, ValueType};

use super::runtime::session_from_file;
use super::tensors::describe;

/// What the contract asks of the first input and output, as error messages show it.
pub const INPUT_CONTRACT: &str = "float32 [1, 3, H, W] (RGB in [0, 1])";
pub const OUTPUT_CONTRACT: &str =
    "float32 [1, 3, H/s, W/s] (world coordinates in metres, s an integer ≥ 1 dividing H and W)";

/// The localizer: the model's session and what the contract check learnt about its tensors.
pub struct OnnxLocalizer {
    session: Session,
    model: PathBuf,
    input_name: String,
    output_name: String,
    /// The model's input height and width where they are fixed; `None` takes the frame's.
    input_height: Option<u32>,
    input_width: Option<u32>,
    hypotheses: u32,
    inlier_px: f32,
    /// [`min_inliers`] for the last stride seen (it depends on the stride, which a dynamic model shows only when run).
    min_inliers: Option<(u32, usize)>,
}

/// The model's predictions for one frame, as correspondences in the pixels of the image the model saw.
#[derive(Clone, Debug)]
pub struct SceneCoordinates {
    /// The intrinsics of the model's input image (the frame's, scaled when the frame was resized).
    pub intrinsics: Intrinsics,
    /// Input pixels per output cell along each axis.
    pub stride: u32,
    /// Output cells, finite or not.
    pub cells: usize,
    /// One per finite prediction: the cell's centre and the predicted world point.
    pub correspondences: Vec<Correspondence>,
}

/// The configured `onnx` localizer, as the engine holds it. Loads the model once; a missing file is an error that
/// names `reloc.onnx.model`, a model that breaks the contract one that names the tensor and the expected shape.
pub fn onnx_localizer(config: &OnnxLocalizerConfig) -> anyhow::Result<Box<dyn CoarseLocalizer>> {
    Ok(Box::new(OnnxLocalizer::load(config)?))
}

impl OnnxLocalizer {
    pub fn load(config: &OnnxLocalizerConfig) -> anyhow::Result<Self> {
        let Some(model) = config.model.clone() else {
            bail!(
                "reloc.onnx.model is unset: the .onnx scene-coordinate model is needed when reloc.localizer = \"onnx\""
            );
        };
        if !model.is_file() {
            bail!("reloc.onnx.model: the model file {} does not exist (or is not a file)", model.display());
        }
        let runtime = config.runtime.as_deref();
        let session = session_from_file(&model, runtime).with_context(|| match runtime {
            Some(path) => format!("reloc.onnx.runtime = {}, reloc.onnx.model = {}", path.display(), model.display()),
            None => format!("reloc.onnx.model = {}", model.display()),
        })?;
        let contract = check_contract(&session, &model)?;
        Ok(Self {
            session,
            model,
            input_name: contract.input_name,
            output_name: contract.output_name,
            input_height: contract.input_height,
            input_width: contract.input_width,
            hypotheses: config.ransac_iterations,
            inlier_px: config.inlier_px,
            min_inliers: None,
        })
    }

    pub fn model(&self) -> &Path {
        &self.model
    }

    /// Runs the model on the frame's colour: the finite predictions as 2D–3D correspondences.
    pub fn scene_coordinates(&mut self, frame: &Frame) -> Result<SceneCoordinates, LocalizeError> {
        let color = &frame.color;
        if color.is_empty() || color.len() != color.width as usize * color.height as usize {
            return Err(LocalizeError(format!(
                "frame {}: the colour image is empty or its buffer does not match {}×{}",
                frame.index, color.width, color.height
            )));
        }
        if !frame.intrinsics.is_valid() {
            return Err(LocalizeError(format!("frame {}: invalid intrinsics ({})", frame.index, frame.intrinsics)));
        }
        let width = self.input_width.unwrap_or(color.width);
        let height = self.input_height.unwrap_or(color.height);
        // The intrinsics describe the colour image (a source may give them at another size), then the model's input.
        let intrinsics = frame.intrinsics.scaled_to(color.width, color.height).scaled_to(width, height);
        let input = model_input(color, width, height);
        let (model, input_name, output_name) = (&self.model, &self.input_name, &self.output_name);
        let fault = |what: String| LocalizeError(format!("model {} (input `{input_name}`): {what}", model.display()));
        let tensor = TensorRef::from_array_view(&input).map_err(|e| fault(format!("input tensor: {e}")))?;
        let outputs = self.session.run(ort::inputs![tensor]).map_err(|e| fault(format!("run: {e}")))?;
        let predictions = outputs[0].try_extract_array::<f32>().map_err(|e| {
            fault(format!("output `{output_name}` is not a float32 tensor ({e}); expected {OUTPUT_CONTRACT}"))
        })?;

        let shape = predictions.shape();
        let mismatch = || {
            LocalizeError(format!(
                "model {}: output `{output_name}` is {shape:?} for an input of [1, 3, {height}, {width}]; expected \
                 {OUTPUT_CONTRACT} (docs/ACE.md)",
                model.display()
            ))
        };
        let &[1, 3, rows, columns] = shape else { return Err(mismatch()) };
        if rows == 0
            || columns == 0
            || !(height as usize).is_multiple_of(rows)
            || !(width as usize).is_multiple_of(columns)
        {
            return Err(mismatch());
        }
        let stride = height as usize / rows;
        if width as usize / columns != stride {
            return Err(mismatch());
        }
        let half = stride as f32 / 2.0;
        let mut correspondences = Vec::with_capacity(rows * columns);
        for i in 0..rows {
            for j in 0..columns {
                let world = Vec3::new(predictions[[0, 0, i, j]], predictions[[0, 1, i, j]], predictions[[0, 2, i, j]]);
                if world.is_finite() {
                    let pixel = Vec2::new((stride * j) as f32 + half, (stride * i) as f32 + half);
                    correspondences.push(Correspondence { pixel, world });
                }
            }
        }
        Ok(SceneCoordinates { intrinsics, stride: stride as u32, cells: rows * columns, correspondences })
    }
}

impl CoarseLocalizer for OnnxLocalizer {
    fn name(&self) -> &str {
        "onnx"
    }

    fn localize(&mut self, request: &LocalizeRequest) -> Result<Option<CoarsePose>, LocalizeError> {
        let frame = request.frame;
        let predicted = self.scene_coordinates(frame)?;
        let min_inliers = match self.min_inliers {
            Some((stride, count)) if stride == predicted.stride => count,
            _ => {
                let count = min_inliers(self.inlier_px, predicted.stride, self.hypotheses);
                self.min_inliers = Some((predicted.stride, count));
                count
            }
        };
        let settings = RansacSettings {
            hypotheses: self.hypotheses,
            inlier_px: self.inlier_px,
            min_inliers,
            // A stream per frame: the same frame gives the same pose, run after run.
            seed: mix(&[key("reloc.onnx"), frame.index as u64]),
        };
        let Some(PnpPose { world_from_camera, inliers, .. }) =
            pnp_ransac(&predicted.correspondences, &predicted.intrinsics, &settings)
        else {
            return Ok(None);
        };
        Ok(Some(CoarsePose {
            world_from_camera,
            // Over all cells, so that a model that predicts little (non-finite elsewhere) is not trusted for it.
            fitness: inliers as f32 / predicted.cells.max(1) as f32,
            views: Vec::new(),
            alternatives: Vec::new(),
        }))
    }
}

/// The fewest inliers that make a PnP-RANSAC pose significant: 3 + k, with k the smallest count that a wrong
/// pose reaches by chance in fewer than one frame in a thousand.
///
/// Why: a hypothesis always explains its own three samples. Any other prediction, if unrelated to the
/// hypothesis, lands within `inlier_px` of its cell's centre about as often as a random point of the area the
/// wrong pose projects the scene into falls in a disc of that radius; with one cell per s×s pixels of that area,
/// the expected chance count is λ = π·(inlier_px/s)², whatever the image and area size (4.9 at 10 px and
/// stride 8). Counts are then Poisson(λ), and RANSAC keeps the best of up to 4 poses per sample, so k is the
/// smallest with 4·hypotheses·P(Poisson(λ) ≥ k) ≤ 10⁻³: 23 inliers in all at the defaults (10 px, stride 8,
/// 256 samples), 2 % of a 320×240 frame's 1200 cells — a real match of a trained head has hundreds. It does not
/// guard against a model that is consistently wrong (a look-alike room); the refinement's failure test does.
pub fn min_inliers(inlier_px: f32, stride: u32, hypotheses: u32) -> usize {
    const SAMPLE: usize = 3;
    const FALSE_ALARM: f64 = 1e-3;
    let lambda = PI * (inlier_px as f64 / stride.max(1) as f64).powi(2);
    let trials = 4.0 * hypotheses.max(1) as f64;
    // Beyond λ + 40√λ + 100 the Poisson mass is below 1e-300 (a 40σ excursion; the +100 covers small λ).
    let last = (lambda + 40.0 * lambda.sqrt() + 100.0).ceil() as usize;
    // ln P(X = i) by the recurrence P(i) = P(i − 1)·λ/i, in logs so that a large λ does not underflow e^{−λ}.
    let mut log_pmf = Vec::with_capacity(last + 1);
    let mut current = -lambda;
    for i in 0..=last {
        if i > 0 {
            current += (lambda / i as f64).ln();
        }
        log_pmf.push(current);
    }
    // Walk down from the far tail while the false-alarm rate of "≥ k" stays within bounds.
    let mut k = last + 1;
    let mut tail = 0.0;
    while k > 0 {
        let with_next = tail + log_pmf[k - 1].exp();
        if trials * with_next > FALSE_ALARM {
            break;
        }
        tail = with_next;
        k -= 1;
    }
    SAMPLE + k.max(1)
}

/// The contract's facts about a loaded model.
struct Contract {
    input_name: String,
    output_name: String,
    input_height: Option<u32>,
    input_width: Option<u32>,
}

/// Checks the first input and output against the contract; errors name the model file, the tensor, what it is
/// and what was expected.
fn check_contract(session: &Session, model: &Path) -> anyhow::Result<Contract> {
    let inputs = session.inputs();
    let Some(input) = inputs.first() else {
        bail!("model {}: no input; expected one, {INPUT_CONTRACT} (docs/ACE.md)", model.display());
    };
    if inputs.len() > 1 {
        let names: Vec<&str> = inputs.iter().map(|i| i.name()).collect();
        bail!(
            "model {}: {} inputs ({}); expected one, {INPUT_CONTRACT} (docs/ACE.md)",
            model.display(),
            inputs.len(),
            names.join(", ")
        );
    }
    let Some(output) = session.outputs().first() else {
        bail!("model {}: no output; expected {OUTPUT_CONTRACT} (docs/ACE.md)", model.display());
    };
    let wrong = |kind: &str, outlet: &Outlet, expected: &str| {
        anyhow::anyhow!(
            "model {}: {kind} `{}` is {}; expected {expected} (docs/ACE.md)",
            model.display(),
            outlet.name(),
            describe(outlet.dtype())
        )
    };
    // Dims: batch 1 (or dynamic, fed 1), then channels, then two spatial dims fixed (≥ 1) or dynamic (−1).
    let float_rank4 = |outlet: &Outlet| -> Option<[i64; 4]> {
        match outlet.dtype() {
            ValueType::Tensor { ty: TensorElementType::Float32, shape, .. } => {
                let dims: [i64; 4] = shape.as_ref().try_into().ok()?;
                let spatial_ok = dims[2..].iter().all(|&d| d == -1 || d >= 1);
                (matches!(dims[0], 1 | -1) && dims[1] == 3 && spatial_ok).then_some(dims)
            }
            _ => None,
        }
    };
    let in_dims = float_rank4(input).ok_or_else(|| wrong("input", input, INPUT_CONTRACT))?;
    let out_dims = float_rank4(output).ok_or_else(|| wrong("output", output, OUTPUT_CONTRACT))?;
    let fixed = |d: i64| u32::try_from(d).ok().filter(|&d| d >= 1);
    let (input_height, input_width) = (fixed(in_dims[2]), fixed(in_dims[3]));
    // Where an axis is fixed at both ends its stride is known now; both known must agree.
    let mut strides = Vec::new();
    for (axis, input_dim, output_dim) in [(2, input_height, fixed(out_dims[2])), (3, input_width, fixed(out_dims[3]))] {
        if let (Some(n), Some(m)) = (input_dim, output_dim) {
            if !n.is_multiple_of(m) {
                return Err(wrong("output", output, OUTPUT_CONTRACT)).with_context(|| {
                    format!("dim {axis}: {m} output cells do not divide the input's {n} pixels into whole patches")
                });
            }
            strides.push(n / m);
        }
    }
    if let [a, b] = strides[..]
        && a != b
    {
        bail!("{}: strides {a} (rows) and {b} (columns) differ", wrong("output", output, OUTPUT_CONTRACT));
    }
    Ok(Contract {
        input_name: input.name().to_string(),
        output_name: output.name().to_string(),
        input_height,
        input_width,
    })
}

/// The frame's colour as the model's input: `[1, 3, height, width]`, RGB / 255, resized bilinearly when the
/// size differs. Sample positions keep pixel centres aligned ((x + 0.5)·W/w − 0.5 in the source), which is the
/// mapping `Intrinsics::scaled_to` assumes.
fn model_input(color: &ColorImage, width: u32, height: u32) -> Array4<f32> {
    let (w, h) = (width as usize, height as usize);
    let mut input = Array4::<f32>::zeros((1, 3, h, w));
    // The contract's [0, 1] is the stored 8-bit value over 255 (no linearization: what ACE's training images are).
    let scale = 1.0 / 255.0;
    if color.width == width && color.height == height {
        for y in 0..h {
            for x in 0..w {
                let rgb = color.pixels[y * w + x];
                for c in 0..3 {
                    input[[0, c, y, x]] = rgb[c] as f32 * scale;
                }
            }
        }
        return input;
    }
    let (rx, ry) = (color.width as f32 / w as f32, color.height as f32 / h as f32);
    for y in 0..h {
        for x in 0..w {
            let rgb =
                super::image_ops::sample_bilinear(color, (x as f32 + 0.5) * rx - 0.5, (y as f32 + 0.5) * ry - 0.5);
            for c in 0..3 {
                input[[0, c, y, x]] = rgb[c] * scale;
            }
        }
    }
    input
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_inliers_at_the_defaults_and_limits() {
        assert_eq!(min_inliers(10.0, 8, 256), 23);
        // A tighter threshold expects fewer chance inliers, a looser one more; no size overflows.
        assert!(min_inliers(2.0, 8, 256) < 23 && min_inliers(40.0, 8, 256) > 23);
        assert!(min_inliers(1000.0, 1, 1_000_000) > 3_000_000);
        assert!(min_inliers(0.1, 8, 1) >= 4);
    }

    #[test]
    fn resizing_keeps_pixel_centres_aligned() {
        // A horizontal ramp 0, 2, 4, … 254 over 128 columns, halved: each output pixel averages two neighbours.
        let color = ColorImage::from_pixels(128, 2, (0..256).map(|i| [((i % 128) * 2) as u8; 3]).collect()).unwrap();
        let input = model_input(&color, 64, 1);
        for x in 0..64 {
            let expected = (4 * x + 1) as f32 / 255.0;
            assert!((input[[0, 0, 0, x]] - expected).abs() < 1e-6, "{x}: {}", input[[0, 0, 0, x]]);
        }
    }
}
