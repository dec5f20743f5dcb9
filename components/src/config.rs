//! Every parameter of the paper, with its default, loadable from TOML. Unknown keys are errors that name
//! the key, so a typo never silently falls back to a default.

use bevy_ecs::resource::Resource;
use serde::{Deserialize, Serialize};
use std::path::Path;

use crate::frame::Intrinsics;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("invalid config {path}: {message}")]
    Parse { path: String, message: String },
    #[error("invalid config {path}: `{field}` is {value}, expected {expected}")]
    Value { path: String, field: String, value: String, expected: String },
}

/// The whole configuration. Sections follow the paper's sections.
#[derive(Resource, Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub voxel: VoxelConfig,
    pub association: AssociationConfig,
    pub gaussian: GaussianInitConfig,
    pub loss: LossConfig,
    pub keyframe: KeyframeConfig,
    pub optim: OptimConfig,
    pub relocalization: RelocalizationConfig,
    pub change: ChangeConfig,
    pub refine: RefineConfig,
    pub graph: GraphConfig,
    pub vlm: VlmConfig,
    pub retrieval: RetrievalConfig,
    pub lookat: LookAtConfig,
    pub source: SourceConfig,
    pub perception: PerceptionConfig,
    pub log: LogConfig,
}

/// Sparse probabilistic voxel grid (Sec. III-B).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VoxelConfig {
    /// Edge of a voxel in metres.
    pub size: f32,
    /// Depth beyond which measurements are not integrated, metres.
    pub max_depth: f32,
}
impl Default for VoxelConfig {
    fn default() -> Self {
        Self { size: 0.03, max_depth: 10.0 }
    }
}

/// Cross-modal instance association (Sec. III-B): S = λ1·S_geo + λ2·S_iou + λ3·S_sem, fused above τ.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AssociationConfig {
    pub lambda_geo: f32,
    pub lambda_iou: f32,
    pub lambda_sem: f32,
    /// τ: 0.4 for Replica-like data, 0.3 for ScanNet and real sensors.
    pub tau: f32,
    /// Observations with fewer mask pixels are ignored.
    pub min_mask_pixels: u32,
}
impl Default for AssociationConfig {
    fn default() -> Self {
        Self { lambda_geo: 0.4, lambda_iou: 0.4, lambda_sem: 0.2, tau: 0.4, min_mask_pixels: 50 }
    }
}

/// Gaussian initialization from voxels (Sec. III-C).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GaussianInitConfig {
    /// Initial log-scale s0. The paper leaves it open; half a voxel (ln 0.015) makes neighbouring seeds
    /// overlap at about one standard deviation, so a fresh surface has no holes.
    pub log_scale: f32,
    /// Initial opacity, stored through the inverse sigmoid.
    pub opacity: f32,
}
impl Default for GaussianInitConfig {
    fn default() -> Self {
        Self { log_scale: (0.015f32).ln(), opacity: 0.5 }
    }
}

/// The mapping loss (Sec. III-C).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossConfig {
    /// λ4: L_rgb = (1 − λ4)·L1 + λ4·(1 − SSIM).
    pub lambda_ssim: f32,
    /// λ5
    pub lambda_depth: f32,
    /// λ6
    pub lambda_normal: f32,
    /// λ7
    pub lambda_scale: f32,
    /// Allowed ratio of largest to smallest scale before L_scale penalizes.
    pub r_allow: f32,
}
impl Default for LossConfig {
    fn default() -> Self {
        Self { lambda_ssim: 0.2, lambda_depth: 0.1, lambda_normal: 0.1, lambda_scale: 1.0, r_allow: 10.0 }
    }
}

/// Keyframe policy and multi-view optimization (Sec. III-C, supplementary).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KeyframeConfig {
    /// δn: a keyframe every this many frames.
    pub every_frames: u32,
    /// Or when the camera moved more than this, metres.
    pub translation: f32,
    /// Or turned more than this, radians.
    pub rotation: f32,
    /// δm: earlier keyframes sampled into each multi-view optimization.
    pub window: u32,
    /// Iterations per keyframe update.
    pub iterations: u32,
    /// Every n-th frame of a mapping session (the 10th, 20th, …) is held out for evaluation: never
    /// integrated, densified or optimized on. 0 holds out none.
    pub holdout_every: u32,
}
impl Default for KeyframeConfig {
    fn default() -> Self {
        Self { every_frames: 5, translation: 0.1, rotation: 0.1, window: 10, iterations: 10, holdout_every: 10 }
    }
}

impl KeyframeConfig {
    /// Whether frame `index` of a mapping session is held out for evaluation.
    pub fn is_held_out(&self, index: usize) -> bool {
        self.holdout_every > 0 && (index + 1).is_multiple_of(self.holdout_every as usize)
    }
}

/// Adam and pruning. The paper does not list these; the defaults follow common 3DGS practice.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    pub lr_mean: f32,
    pub lr_log_scale: f32,
    pub lr_rotation: f32,
    pub lr_sh0: f32,
    pub lr_opacity: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub epsilon: f32,
    /// Prune Gaussians whose opacity fell below this.
    pub prune_opacity: f32,
    /// Prune Gaussians whose largest scale grew beyond this, metres.
    pub prune_max_scale: f32,
}
impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            lr_mean: 1e-3,
            lr_log_scale: 5e-3,
            lr_rotation: 1e-3,
            lr_sh0: 2.5e-3,
            lr_opacity: 5e-2,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-15,
            prune_opacity: 0.005,
            prune_max_scale: 0.5,
        }
    }
}

/// Gaussian-based camera relocalization (Sec. III-E).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RelocalizationConfig {
    pub iterations: u32,
    /// λ8: pixels with rendered alpha above this enter the loss.
    pub silhouette: f32,
    /// λ9: weight of the depth term.
    pub lambda_depth: f32,
    pub lr_translation: f32,
    pub lr_rotation: f32,
}
impl Default for RelocalizationConfig {
    fn default() -> Self {
        Self { iterations: 200, silhouette: 0.98, lambda_depth: 0.5, lr_translation: 2e-3, lr_rotation: 2e-3 }
    }
}

/// Dynamic change detection (Sec. III-E).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChangeConfig {
    /// An instance is judged only when more than this fraction of its Gaussians is in the frustum.
    pub visible_fraction: f32,
    /// τ_d: depth agreement threshold, metres.
    pub tau_depth: f32,
    /// λ10
    pub w_geo: f32,
    /// λ11
    pub w_app: f32,
    /// λ12
    pub w_sem: f32,
    /// δ_change: below this similarity the instance is removed.
    pub threshold: f32,
}
impl Default for ChangeConfig {
    fn default() -> Self {
        Self { visible_fraction: 0.5, tau_depth: 0.05, w_geo: 0.2, w_app: 0.4, w_sem: 0.4, threshold: 0.35 }
    }
}

/// Localized masked refinement after changes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RefineConfig {
    pub iterations: u32,
}
impl Default for RefineConfig {
    fn default() -> Self {
        Self { iterations: 200 }
    }
}

/// Hierarchical scene graph (Sec. III-D).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GraphConfig {
    /// Views nearest the centroid of observing camera centres, among which the best view is chosen.
    pub top_k_views: u32,
    /// Rebuild the graph every this many frames (and always at the end of a session); 0: only at the end.
    pub every_frames: u32,
    /// Who writes captions, categories and roles: "offline" (perception's category, the role lexicon) or
    /// "vlm" (the OpenAI-compatible endpoint of `[vlm]`, falling back to offline per node on failure).
    pub captioner: String,
    /// Nodes the configured captioner describes at once (requests in flight to a VLM server).
    pub caption_concurrency: u32,
    /// Seconds the configured captioner gets for all nodes of one session end; nodes it has not described
    /// by then keep their offline description (marked as a fallback), so a stalled server cannot hold a run
    /// for `retries` × `timeout_s` per node. 300 s: a healthy 7B VLM answers a request in a few seconds, so
    /// `caption_concurrency` = 4 describes about a hundred nodes (two requests each) well within it, while a
    /// stalled server costs five minutes per session end instead of about six per node.
    pub caption_deadline_s: f32,
    /// Instances fused from fewer detections get no node: a one-off false positive or fragment of a noisy
    /// detector is not an object yet (ConceptGraphs filters its objects the same way).
    pub min_detections: u32,
    /// A node's geometry (box, centre, best view, supporting surfaces) uses the instance's Gaussians whose
    /// voxel was inside the instance's masks in at least this share of the frames that saw it, and at least
    /// `min_voxel_votes` times: voxels a spilled mask or a one-off false positive caught stay out.
    pub min_vote_share: f32,
    pub min_voxel_votes: u32,
    /// Node boxes span this quantile to its complement of the instance's Gaussian centres per axis, so a
    /// few stray Gaussians do not inflate them (0: the full extent).
    pub box_quantile: f32,
    /// Category → role ("asset", "standalone" or "ordinary"), added to (and overriding) the built-in
    /// lexicon of the offline captioner. A category not in the lexicon is looked up by its last word
    /// ("coffee table" → "table"), else it is Ordinary.
    pub roles: std::collections::BTreeMap<String, String>,
}
impl Default for GraphConfig {
    fn default() -> Self {
        Self {
            top_k_views: 5,
            every_frames: 10,
            captioner: "offline".into(),
            caption_concurrency: 4,
            caption_deadline_s: 300.0,
            min_detections: 3,
            min_vote_share: 0.5,
            min_voxel_votes: 2,
            box_quantile: 0.02,
            roles: Default::default(),
        }
    }
}

/// An OpenAI-compatible chat-completions endpoint (vLLM, Ollama, llama.cpp server, a hosted API), shared by
/// the captioner and the reasoner.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VlmConfig {
    /// Base URL up to and including the API version, e.g. "http://127.0.0.1:8000/v1"; requests go to
    /// `{base_url}/chat/completions`.
    pub base_url: String,
    /// The model name the server expects.
    pub model: String,
    /// Name of the environment variable holding the API key (sent as a bearer token; never logged). An
    /// unset variable sends no Authorization header, as local servers expect.
    pub api_key_env: String,
    /// Seconds for the whole request (connect, send, wait for and read the answer).
    pub timeout_s: f32,
    /// Further attempts after a failed request (timeouts, connection errors, HTTP 429 and 5xx).
    pub retries: u32,
    /// Wait before the first retry, doubled for each further one, in milliseconds.
    pub backoff_ms: u32,
    /// Largest encoded image (bytes of the PNG before base64) a request may carry.
    pub max_image_bytes: u32,
    /// Further attempts when an answer that must be JSON is not, before falling back.
    pub json_retries: u32,
}
impl Default for VlmConfig {
    fn default() -> Self {
        Self {
            base_url: "http://127.0.0.1:8000/v1".into(),
            model: String::new(),
            api_key_env: "DGSG_VLM_API_KEY".into(),
            timeout_s: 60.0,
            retries: 2,
            backoff_ms: 500,
            max_image_bytes: 4 << 20,
            json_retries: 2,
        }
    }
}

/// Candidate retrieval of the 3D Gaussian Mind: up to `max_candidates` nodes with
/// s ≥ max(min_score, s_max − margin).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RetrievalConfig {
    pub max_candidates: u32,
    pub min_score: f32,
    pub margin: f32,
}
impl Default for RetrievalConfig {
    fn default() -> Self {
        Self { max_candidates: 5, min_score: 0.2, margin: 0.1 }
    }
}

/// LookAtFit, the relation-aware RoI view (supplementary algorithm).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LookAtConfig {
    /// Look-at point = w·p_T + (1 − w)·mean(anchors).
    pub target_weight: f32,
    /// Start above the best view by max(min_lift, lift_per_radius·ρ).
    pub min_lift: f32,
    pub lift_per_radius: f32,
    pub max_steps: u32,
    /// Each step moves back by this factor.
    pub step_back: f32,
    /// Image margin the projected region must stay inside.
    pub fit_margin: f32,
}
impl Default for LookAtConfig {
    fn default() -> Self {
        Self {
            target_weight: 0.7,
            min_lift: 0.2,
            lift_per_radius: 0.35,
            max_steps: 8,
            step_back: 1.15,
            fit_margin: 0.08,
        }
    }
}

/// How frames are read.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SourceConfig {
    /// Frames read ahead of the loop on the worker thread.
    pub read_ahead: u32,
    /// Use every n-th frame.
    pub stride: u32,
    /// Stop after this many frames (0: all).
    pub max_frames: u32,
    /// Override the intrinsics of a source (Replica and TUM recordings carry none).
    pub intrinsics: Option<Intrinsics>,
    /// Override the depth scale (stored units per metre).
    pub depth_scale: Option<f32>,
    /// TUM: largest colour–depth timestamp gap accepted, seconds.
    pub tum_max_dt: f64,
    /// Replay only these sessions, by name, in their recorded order (empty: all of them).
    pub sessions: Vec<String>,
}
impl Default for SourceConfig {
    fn default() -> Self {
        Self {
            read_ahead: 8,
            stride: 1,
            max_frames: 0,
            intrinsics: None,
            depth_scale: None,
            tum_max_dt: 0.08,
            sessions: Vec::new(),
        }
    }
}

/// Which perception backend runs in the Perceive stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerceptionConfig {
    /// "auto" (the oracle where the source has ground-truth instances, else none), "oracle", "none", "onnx".
    pub backend: String,
}
impl Default for PerceptionConfig {
    fn default() -> Self {
        Self { backend: "auto".to_string() }
    }
}

/// What the Log stage sends to Rerun besides the frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// Log the map (Gaussians, instance boxes, the rendered view) every this many frames; 0 never.
    pub map_every: u32,
    /// "points" (one coloured point per Gaussian) or "ellipsoids" (their 1σ shapes).
    pub gaussians: String,
    /// "rgb" (the Gaussians' colours) or "instance" (a colour per instance).
    pub color_by: String,
    /// Render the map at the camera and log it beside the input image.
    pub render_view: bool,
}
impl Default for LogConfig {
    fn default() -> Self {
        Self { map_every: 5, gaussians: "points".into(), color_by: "rgb".into(), render_view: true }
    }
}

impl Config {
    /// Parses TOML text; `origin` names the file in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let config: Config = toml::from_str(text)
            .map_err(|e| ConfigError::Parse { path: origin.to_string(), message: e.to_string() })?;
        config.validate(origin)?;
        Ok(config)
    }

    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let origin = path.display().to_string();
        let text =
            std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: origin.clone(), source })?;
        Self::from_toml_str(&text, &origin)
    }

    /// The effective configuration as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("the config always serializes")
    }

    /// FNV-1a 64 of the effective TOML: stable across runs and platforms, identifies a configuration.
    pub fn hash_hex(&self) -> String {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in self.to_toml().bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        format!("{h:016x}")
    }

    /// Checks ranges the TOML types cannot express.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let err = |field: &str, value: String, expected: &str| ConfigError::Value {
            path: origin.to_string(),
            field: field.to_string(),
            value,
            expected: expected.to_string(),
        };
        let positive = [
            ("voxel.size", self.voxel.size),
            ("voxel.max_depth", self.voxel.max_depth),
            ("loss.r_allow", self.loss.r_allow),
            ("keyframe.translation", self.keyframe.translation),
            ("keyframe.rotation", self.keyframe.rotation),
            ("lookat.step_back", self.lookat.step_back),
            ("optim.epsilon", self.optim.epsilon),
            ("optim.prune_max_scale", self.optim.prune_max_scale),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(err(field, v.to_string(), "a finite number > 0"));
            }
        }
        let non_negative = [
            ("association.lambda_geo", self.association.lambda_geo),
            ("association.lambda_iou", self.association.lambda_iou),
            ("association.lambda_sem", self.association.lambda_sem),
            ("loss.lambda_depth", self.loss.lambda_depth),
            ("loss.lambda_normal", self.loss.lambda_normal),
            ("loss.lambda_scale", self.loss.lambda_scale),
            ("change.w_geo", self.change.w_geo),
            ("change.w_app", self.change.w_app),
            ("change.w_sem", self.change.w_sem),
            ("optim.lr_mean", self.optim.lr_mean),
            ("optim.lr_log_scale", self.optim.lr_log_scale),
            ("optim.lr_rotation", self.optim.lr_rotation),
            ("optim.lr_sh0", self.optim.lr_sh0),
            ("optim.lr_opacity", self.optim.lr_opacity),
            ("change.tau_depth", self.change.tau_depth),
            ("retrieval.margin", self.retrieval.margin),
            ("lookat.min_lift", self.lookat.min_lift),
            ("lookat.lift_per_radius", self.lookat.lift_per_radius),
        ];
        for (field, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(err(field, v.to_string(), "a finite number ≥ 0"));
            }
        }
        let unit = [
            ("association.tau", self.association.tau),
            ("loss.lambda_ssim", self.loss.lambda_ssim),
            ("gaussian.opacity", self.gaussian.opacity),
            ("relocalization.silhouette", self.relocalization.silhouette),
            ("change.visible_fraction", self.change.visible_fraction),
            ("change.threshold", self.change.threshold),
            ("retrieval.min_score", self.retrieval.min_score),
            ("lookat.target_weight", self.lookat.target_weight),
            ("lookat.fit_margin", self.lookat.fit_margin),
            ("optim.beta1", self.optim.beta1),
            ("optim.beta2", self.optim.beta2),
            ("optim.prune_opacity", self.optim.prune_opacity),
        ];
        for (field, v) in unit {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(err(field, v.to_string(), "a number in [0, 1]"));
            }
        }
        if !(self.gaussian.opacity > 0.0 && self.gaussian.opacity < 1.0) {
            return Err(err("gaussian.opacity", self.gaussian.opacity.to_string(), "a number in (0, 1)"));
        }
        if !self.gaussian.log_scale.is_finite() {
            return Err(err("gaussian.log_scale", self.gaussian.log_scale.to_string(), "a finite number"));
        }
        for (field, v) in [("keyframe.every_frames", self.keyframe.every_frames), ("source.stride", self.source.stride)]
        {
            if v == 0 {
                return Err(err(field, v.to_string(), "an integer ≥ 1"));
            }
        }
        if self.source.read_ahead == 0 {
            return Err(err("source.read_ahead", "0".into(), "an integer ≥ 1"));
        }
        if let Some(k) = &self.source.intrinsics
            && !k.is_valid()
        {
            return Err(err("source.intrinsics", format!("{k:?}"), "positive size and focal lengths, finite centre"));
        }
        if let Some(s) = self.source.depth_scale
            && !(s.is_finite() && s > 0.0)
        {
            return Err(err("source.depth_scale", s.to_string(), "a finite number > 0"));
        }
        if !(self.source.tum_max_dt.is_finite() && self.source.tum_max_dt > 0.0) {
            return Err(err("source.tum_max_dt", self.source.tum_max_dt.to_string(), "a finite number > 0"));
        }
        if !["points", "ellipsoids"].contains(&self.log.gaussians.as_str()) {
            return Err(err("log.gaussians", format!("\"{}\"", self.log.gaussians), "\"points\" or \"ellipsoids\""));
        }
        if !["rgb", "instance"].contains(&self.log.color_by.as_str()) {
            return Err(err("log.color_by", format!("\"{}\"", self.log.color_by), "\"rgb\" or \"instance\""));
        }
        if !["offline", "vlm"].contains(&self.graph.captioner.as_str()) {
            return Err(err("graph.captioner", format!("\"{}\"", self.graph.captioner), "\"offline\" or \"vlm\""));
        }
        if !(self.graph.box_quantile.is_finite() && (0.0..0.5).contains(&self.graph.box_quantile)) {
            return Err(err("graph.box_quantile", self.graph.box_quantile.to_string(), "a number in [0, 0.5)"));
        }
        if !(self.graph.min_vote_share.is_finite() && (0.0..=1.0).contains(&self.graph.min_vote_share)) {
            return Err(err("graph.min_vote_share", self.graph.min_vote_share.to_string(), "a number in [0, 1]"));
        }
        if self.graph.caption_concurrency == 0 {
            return Err(err("graph.caption_concurrency", "0".into(), "an integer ≥ 1"));
        }
        if !(self.graph.caption_deadline_s.is_finite() && self.graph.caption_deadline_s > 0.0) {
            return Err(err(
                "graph.caption_deadline_s",
                self.graph.caption_deadline_s.to_string(),
                "a finite number of seconds > 0",
            ));
        }
        if self.graph.top_k_views == 0 {
            return Err(err("graph.top_k_views", "0".into(), "an integer ≥ 1"));
        }
        for (category, role) in &self.graph.roles {
            if crate::graph::Role::from_name(role).is_none() {
                return Err(err(
                    &format!("graph.roles.\"{category}\""),
                    format!("\"{role}\""),
                    "\"asset\", \"standalone\" or \"ordinary\"",
                ));
            }
        }
        if self.graph.captioner == "vlm" && self.vlm.model.is_empty() {
            return Err(err(
                "vlm.model",
                "\"\"".into(),
                "the model name the endpoint serves (graph.captioner = \"vlm\" needs it)",
            ));
        }
        if !(self.vlm.base_url.starts_with("http://") || self.vlm.base_url.starts_with("https://")) {
            return Err(err("vlm.base_url", format!("\"{}\"", self.vlm.base_url), "an http:// or https:// URL"));
        }
        if !(self.vlm.timeout_s.is_finite() && self.vlm.timeout_s > 0.0) {
            return Err(err("vlm.timeout_s", self.vlm.timeout_s.to_string(), "a finite number > 0"));
        }
        if self.vlm.max_image_bytes == 0 {
            return Err(err("vlm.max_image_bytes", "0".into(), "an integer ≥ 1"));
        }
        let backends = ["auto", "oracle", "none", "onnx"];
        if !backends.contains(&self.perception.backend.as_str()) {
            return Err(err(
                "perception.backend",
                format!("\"{}\"", self.perception.backend),
                "one of auto, oracle, none, onnx",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers() {
        let c = Config::default();
        assert_eq!(c.voxel.size, 0.03);
        assert_eq!((c.association.lambda_geo, c.association.lambda_iou, c.association.lambda_sem), (0.4, 0.4, 0.2));
        assert_eq!(c.association.tau, 0.4);
        assert_eq!(
            (c.loss.lambda_ssim, c.loss.lambda_depth, c.loss.lambda_normal, c.loss.lambda_scale),
            (0.2, 0.1, 0.1, 1.0)
        );
        assert_eq!((c.keyframe.every_frames, c.keyframe.window, c.keyframe.iterations), (5, 10, 10));
        assert_eq!(
            (c.relocalization.iterations, c.relocalization.silhouette, c.relocalization.lambda_depth),
            (200, 0.98, 0.5)
        );
        assert_eq!((c.change.w_geo, c.change.w_app, c.change.w_sem, c.change.threshold), (0.2, 0.4, 0.4, 0.35));
        assert_eq!(c.change.tau_depth, 0.05);
        assert_eq!(c.refine.iterations, 200);
        assert_eq!(c.graph.top_k_views, 5);
        assert_eq!((c.retrieval.max_candidates, c.retrieval.min_score, c.retrieval.margin), (5, 0.2, 0.1));
        assert_eq!(
            (c.lookat.target_weight, c.lookat.step_back, c.lookat.fit_margin, c.lookat.max_steps),
            (0.7, 1.15, 0.08, 8)
        );
        c.validate("defaults").unwrap();
    }

    #[test]
    fn round_trips_through_toml() {
        let mut c = Config::default();
        c.association.tau = 0.3;
        c.source.intrinsics = Some(Intrinsics { width: 640, height: 480, fx: 500.0, fy: 500.0, cx: 320.0, cy: 240.0 });
        let back = Config::from_toml_str(&c.to_toml(), "t").unwrap();
        assert_eq!(back, c);
        assert_ne!(back.hash_hex(), Config::default().hash_hex());
    }

    #[test]
    fn partial_files_keep_other_defaults() {
        let c = Config::from_toml_str("[association]\ntau = 0.3\n", "t.toml").unwrap();
        assert_eq!(c.association.tau, 0.3);
        assert_eq!(c.association.lambda_geo, 0.4);
        assert_eq!(c.voxel.size, 0.03);
    }

    #[test]
    fn unknown_keys_are_named() {
        let e = Config::from_toml_str("[association]\ntua = 0.3\n", "my.toml").unwrap_err().to_string();
        assert!(e.contains("my.toml") && e.contains("tua"), "{e}");
        let e = Config::from_toml_str("[assocation]\ntau = 0.3\n", "my.toml").unwrap_err().to_string();
        assert!(e.contains("assocation"), "{e}");
    }

    #[test]
    fn out_of_range_values_are_named() {
        let e = Config::from_toml_str("[voxel]\nsize = -1.0\n", "v.toml").unwrap_err().to_string();
        assert!(e.contains("voxel.size") && e.contains("v.toml"), "{e}");
        let e = Config::from_toml_str("[perception]\nbackend = \"yolo\"\n", "p.toml").unwrap_err().to_string();
        assert!(e.contains("perception.backend"), "{e}");
        let e = Config::from_toml_str("[association]\ntau = \"high\"\n", "p.toml").unwrap_err().to_string();
        assert!(e.contains("tau"), "{e}");
    }
}
