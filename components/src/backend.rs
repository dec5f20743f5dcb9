//! Backend traits. Systems call these through resources; the shell decides which implementation runs
//! (the scenario oracle, ONNX models, a VLM endpoint). Later issues add the Reasoner and CoarseLocalizer
//! traits here.

use bevy_ecs::resource::Resource;

use crate::frame::{Frame, Observation};

#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error("{backend}: {message}")]
    Failed { backend: String, message: String },
}

/// Boxes, masks and semantic features of one frame.
pub trait Perception: Send + Sync {
    fn name(&self) -> &str;
    fn detect(&mut self, frame: &Frame) -> Result<Vec<Observation>, BackendError>;
    /// The frames perceived so far and the seconds spent in each of the backend's models over them, for
    /// `run.json`; `None` for a backend without models.
    fn model_times(&self) -> Option<(u64, Vec<(String, f64)>)> {
        None
    }
}

/// Text to a unit feature in the same space as `Observation::feature`.
pub trait TextEncoder: Send + Sync {
    fn name(&self) -> &str;
    fn dim(&self) -> usize;
    fn encode(&self, text: &str) -> Result<Vec<f32>, BackendError>;
}

/// The pixels of one masked image crop for an [`ImageEncoder`]: the crop's box of a frame or of a render,
/// sRGB in [0, 1], and the mask inside it.
pub struct ImageCrop<'a> {
    pub width: u32,
    pub height: u32,
    /// Row-major, `width * height`.
    pub rgb: &'a [[f32; 3]],
    pub mask: &'a [bool],
    /// The recorded frame's ground-truth instance ids under the crop, when the crop is of a frame that has
    /// them (only the scenario oracle reads these; a real encoder reads the pixels).
    pub labels: Option<&'a [u16]>,
}

/// An image crop to a unit feature in the [`TextEncoder`]'s space (CLIP's image tower; the scenario oracle's
/// ground-truth reader). `Ok(None)` when the encoder cannot read this crop (the oracle, given a render).
pub trait ImageEncoder: Send + Sync {
    fn name(&self) -> &str;
    fn encode_crop(&self, crop: &ImageCrop) -> Result<Option<Vec<f32>>, BackendError>;
}

#[derive(Resource)]
pub struct ImageEncoderBackend(pub Box<dyn ImageEncoder>);

/// What a captioner knows about the node it describes.
pub struct CaptionRequest<'a> {
    pub instance_id: u32,
    /// The category perception gave most often to the instance's detections, when it gave any.
    pub perceived_category: Option<&'a str>,
    /// The instance's colour, sRGB in [0, 1]: what the best view observed inside its mask (the mean's hue,
    /// the upper quartile's brightness), else the mean colour of its Gaussians.
    pub color: [f32; 3],
    /// Box size (x, y, z) in metres.
    pub size: [f32; 3],
    /// The best view's captured colour image with everything outside the instance's mask blacked out,
    /// cropped to the mask's box with a margin; `None` when no view was kept.
    pub masked_view: Option<&'a crate::image::ColorImage>,
}

/// A node's caption, category and role.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Description {
    pub caption: String,
    pub category: String,
    pub role: crate::graph::Role,
    /// Who wrote it (the captioner's name, or "offline (fallback)").
    pub source: String,
}

/// Caption, category and role of a scene-graph node (paper Sec. III-D). Implementations must not fail
/// for an ill-behaved model: a malformed answer falls back to an offline description.
pub trait Captioner: Send + Sync {
    fn name(&self) -> &str;
    /// Whether `describe` looks at `masked_view`; when not, the graph does not decode and mask best views.
    fn uses_images(&self) -> bool {
        true
    }
    fn describe(&self, request: &CaptionRequest) -> Result<Description, BackendError>;
    /// As [`describe`](Self::describe), answering by `deadline` (the end of the Graph stage's captioning
    /// pass): a captioner that waits on something slow, such as a server, bounds its waits by it and fails
    /// once it has passed, so the pass can end on time. The default ignores it, which suits captioners that
    /// answer at once.
    fn describe_until(
        &self,
        request: &CaptionRequest,
        deadline: std::time::Instant,
    ) -> Result<Description, BackendError> {
        let _ = deadline;
        self.describe(request)
    }
}

#[derive(Resource)]
pub struct CaptionerBackend(pub Box<dyn Captioner>);

/// The Perceive stage's backend. Absent: frames carry no observations and the map is uninstanced.
#[derive(Resource)]
pub struct PerceptionBackend(pub Box<dyn Perception>);

#[derive(Resource)]
pub struct TextEncoderBackend(pub Box<dyn TextEncoder>);

/// The differentiable rasterizer every stage renders with: the engine always holds one (the CPU reference
/// unless a plug-in, or later `--backend`, inserts another), and no system makes its own.
#[derive(Resource)]
pub struct SplatRenderer(pub Box<dyn crate::splat::SplatBackend>);

/// Renders that failed, by the stage that asked: each stage goes on without that render (an IoU of 0, a
/// skipped optimization step), warns once, and the counts go to run.json.
#[derive(Resource, Clone, Debug, Default, PartialEq, Eq)]
pub struct RenderFailures {
    pub by_stage: std::collections::BTreeMap<String, u64>,
}

impl RenderFailures {
    pub fn record(&mut self, stage: &str, renderer: &str, error: &crate::splat::SplatError) {
        let count = self.by_stage.entry(stage.to_string()).or_default();
        if *count == 0 {
            tracing::warn!(
                "{stage}: renderer {renderer} failed ({error}); the stage goes on without that render (further failures are counted in run.json)"
            );
        }
        *count += 1;
    }

    pub fn total(&self) -> u64 {
        self.by_stage.values().sum()
    }
}
