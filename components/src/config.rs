//! The configuration: one typed section per stage, each parameter with its default (the paper's where it
//! gives one), loadable from TOML. Unknown keys, unknown choices and out-of-range values are errors that
//! name the key, so a typo never silently falls back to a default. A section appears with the feature that
//! reads it: nothing here configures code that does not exist.

use bevy_ecs::resource::Resource;
use serde::{Deserialize, Serialize};
use std::path::Path;

use crate::frame::Intrinsics;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    // Not `source`: thiserror would make it the error's source and `{:#}` would print it twice.
    #[error("cannot read config {path}: {error}")]
    Read { path: String, error: std::io::Error },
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
    /// The rasterizer's numerical constants, for every stage that renders (the reference 3DGS values).
    pub raster: crate::splat::RasterSettings,
    /// Which rasterizer backend every stage renders with (`dgsg run --backend`).
    pub render: RenderConfig,
    pub graph: GraphConfig,
    /// Relocalization of revisit frames against the map (Sec. III-E).
    pub reloc: RelocConfig,
    /// Change detection on revisits (Sec. III-E, "Dynamic Detection and Refinement").
    pub change: ChangeConfig,
    pub vlm: VlmConfig,
    /// The 3D Gaussian Mind's parser and reasoner for the scenario queries a run scores (Sec. III-F).
    pub mind: MindConfig,
    pub source: SourceConfig,
    pub perception: PerceptionConfig,
    pub log: LogConfig,
    /// What a saved map folder keeps (`dgsg map`, `dgsg update`, `dgsg run --map`).
    pub map: MapConfig,
}

/// Sparse probabilistic voxel grid (Sec. III-B).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VoxelConfig {
    /// Edge of a voxel in metres.
    pub size: f32,
    /// Depth beyond which measurements are not integrated, metres.
    pub max_depth: f32,
    /// Beyond the paper: a mask's pixels on the far side of an occlusion edge (what the outline spilled onto
    /// behind the object) vote for no voxel (`integrate::mask_without_spill`).
    pub drop_mask_spill: bool,
}
impl Default for VoxelConfig {
    fn default() -> Self {
        Self { size: 0.03, max_depth: 10.0, drop_mask_spill: true }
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
    /// Beyond the paper: an observation that no instance explains above τ alone may join unconfirmed
    /// fragments of one object scored together (their votes add; `associate::fragment_group`), so a
    /// small object seen in few frames becomes one instance and not one per detection. false: the paper.
    pub group_fragments: bool,
}
impl Default for AssociationConfig {
    fn default() -> Self {
        Self { lambda_geo: 0.4, lambda_iou: 0.4, lambda_sem: 0.2, tau: 0.4, min_mask_pixels: 50, group_fragments: true }
    }
}

/// Change detection on revisit frames (Sec. III-E): an instance in view is scored
/// S_change = λ10·S_geo + λ11·S_app + λ12·S_sem and is inconsistent below δ; it is removed once it was
/// inconsistent in `remove_after` of the last `evidence_frames` frames that saw it unoccluded.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChangeConfig {
    /// τd, metres: a rendered depth within this of the observed one agrees (S_geo).
    pub tau_depth: f32,
    /// λ10, λ11, λ12: weights of the geometric (depth agreement), appearance (SSIM) and semantic (crop
    /// feature cosine) consistency.
    pub lambda_geo: f32,
    pub lambda_app: f32,
    pub lambda_sem: f32,
    /// δ: an instance scoring below this is inconsistent in the frame.
    pub delta: f32,
    /// Only instances with more than this share of their Gaussians in the frustum are checked.
    pub min_in_view: f32,
    /// An instance more than this share of whose rendered mask is hidden (the observed depth in front of
    /// it) is occluded: it gets no verdict in that frame.
    pub max_occluded: f32,
    /// Instances whose rendered mask has fewer pixels are not checked (too small to judge).
    pub min_mask_pixels: u32,
    /// k of n: removal needs `remove_after` inconsistent verdicts among the last `evidence_frames`.
    pub remove_after: u32,
    pub evidence_frames: u32,
    /// Adam steps of the localized refinement when a revisit ends (the paper's 200), over its keyframes,
    /// the loss inside the update region only; 0 skips it.
    pub refine_iterations: u32,
    /// Whether Refine also moves the Gaussians Densify seeded on surfaces the revisit saw first (beyond the
    /// paper, whose M_new is the changed objects'): they are new to the map as an addition is, and seeded
    /// from one frame's depth they were never fitted. Frozen, the living room's revisit held-out PSNR after
    /// the update was 28.0 dB; free, 29.4 (mapping 32.1; docs/BENCHMARKS.md).
    pub refine_first_seen: bool,
    /// Whether Refine also moves the map's own Gaussians inside what a removal uncovered (the removed or
    /// moved object's box grown by two voxels): beyond the paper, whose frozen set is everything but the
    /// changed objects'. The surface beneath a removed object was fitted with the object in front of it.
    pub refine_uncovered_map: bool,
    /// Beyond the paper: Refine's steps are cut into this many + 1 parts, and after each part but the last
    /// the free Gaussians whose position gradient stays high are split (`optim.split_gradient`,
    /// `crate::optim::split` in dgsg-systems); 0: no splitting, the paper's Refine. One round, at the half
    /// of the steps: worth 0.10–0.35 dB of the revisits' held-out PSNR on the three committed rooms, where
    /// two rounds made twice the children for the same or less (docs/BENCHMARKS.md, Change detection,
    /// "ninth session").
    pub refine_split_rounds: u32,
}
impl Default for ChangeConfig {
    fn default() -> Self {
        Self {
            // The paper's values.
            tau_depth: 0.05,
            lambda_geo: 0.2,
            lambda_app: 0.4,
            lambda_sem: 0.4,
            delta: 0.35,
            min_in_view: 0.5,
            // Half: an instance mostly behind something new says nothing about itself.
            max_occluded: 0.5,
            // The association's minimum mask: below it a detection is not trusted either.
            min_mask_pixels: 50,
            remove_after: 3,
            evidence_frames: 5,
            refine_iterations: 200,
            refine_first_seen: true,
            refine_uncovered_map: true,
            refine_split_rounds: 1,
        }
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
    /// Where a new voxel's Gaussian starts (see [`SeedPosition`]).
    pub seed: SeedPosition,
    /// A new Gaussian's extent along the surface normal the frame measured in its voxel, as a share of s0
    /// (beyond the paper): 1 gives the paper's spheres; below 1, discs across the normal (spheres where the
    /// voxel's pixels disagree on one: edges, corners). The default 0.2 (a fifth keeps the disc within
    /// `loss.r_allow`) with `seed = "centroid"` rendered the office's floor within 0.3 cm of itself instead
    /// of 1.0–1.5 cm above, and its revisit relocalized with no frame lost instead of 16 (docs/BENCHMARKS.md).
    pub seed_thickness: f32,
}
impl Default for GaussianInitConfig {
    fn default() -> Self {
        Self { log_scale: (0.015f32).ln(), opacity: 0.5, seed: SeedPosition::Centroid, seed_thickness: 0.2 }
    }
}

/// Where a newly observed voxel's Gaussian is seeded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SeedPosition {
    /// The mean of the frame's points that fell into the voxel (beyond the paper, and the default): on the
    /// surface the frame measured. The mapping loss weighs depth lightly (λ5 = 0.1), so a seed's offset
    /// outlives the optimization where few views see it: on the office, centre seeds left the floor
    /// 1.0–1.5 cm high in the parts mapped last, and pose refinement against that map 1–4 cm off (see
    /// `seed_thickness`).
    #[default]
    Centroid,
    /// The voxel's centre (the paper, Sec. III-C): up to half a voxel off the surface.
    VoxelCenter,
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
    /// Beyond the paper, on by default: the depth and normal terms compare the frame with the rendered depth
    /// divided by the accumulated alpha, D/A, where A exceeds one half (pixels under it have no rendered
    /// depth to compare), instead of the sum D = Σ wᵢzᵢ(p). The sum falls short of the surface by (1 − A)·z,
    /// so fitting it to the frame pushes the Gaussians behind the surface wherever A is short of 1 (an
    /// object's outline, a thin or sparsely covered part); relocalization (`reloc.depth_over_alpha`) and
    /// DetectChange read D/A. Measured with `lambda_flat` (docs/BENCHMARKS.md, "The mapping loss on the
    /// surface"): held-out PSNR +0.1 to +0.9 dB, relocalization 0.8 → 0.5 cm (living room).
    pub depth_over_alpha: bool,
    /// Beyond the paper: the weight of the mean smallest scale (metres) of the Gaussians,
    /// L_flat = (1/N) Σ min(s) (`dgsg_systems::loss::scale::flatness`), which flattens them onto their
    /// surfaces; without it they grow round (the maps' smallest scales had their median at 1.1–1.4 cm), which
    /// thickens thin objects' boxes and blurs new views. 1 keeps the tabletop's floor Gaussians at a median
    /// smallest scale of 0.6 cm (1.3 without); 10 gave the same boxes at a lower PSNR. 0: off (the paper).
    pub lambda_flat: f32,
}
impl Default for LossConfig {
    fn default() -> Self {
        Self {
            lambda_ssim: 0.2,
            lambda_depth: 0.1,
            lambda_normal: 0.1,
            lambda_scale: 1.0,
            r_allow: 10.0,
            depth_over_alpha: true,
            // See the field: the smallest weight measured that flattens (1 and 10 measured).
            lambda_flat: 1.0,
        }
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
    /// Split a Gaussian whose mean image-space position gradient of the pixel-summed loss reached this
    /// (where splitting runs: `change.refine_split_rounds`).
    pub split_gradient: f32,
    /// Split only a Gaussian whose smaller in-plane standard deviation is at least this, metres.
    pub split_min_scale: f32,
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
            // The top 3.6–6.2 % of the free Gaussians in a revisit's first round on the three committed
            // rooms (the statistic's median is 0.03–0.04, its 99th percentile 0.36–0.46): 3DGS too splits a
            // few per cent of its Gaussians per densification step.
            split_gradient: 0.25,
            // The children are half as wide: 1.5 mm at the least, under half a pixel of a 320-pixel-wide
            // camera (f ≈ 208) at 0.7 m, where a close-up view sees an object on a table.
            split_min_scale: 0.003,
        }
    }
}

/// Who writes nodes' captions, categories and roles.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum CaptionerKind {
    /// Perception's category and the role lexicon.
    #[default]
    Offline,
    /// The OpenAI-compatible endpoint of `[vlm]`, falling back to offline per node on failure.
    Vlm,
}

/// Who does one step of the 3D Gaussian Mind: the built-in offline code or the `[vlm]` endpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum MindStepKind {
    #[default]
    Offline,
    /// The paper's prompt to the `[vlm]` endpoint; the offline step's result when it gives no usable answer.
    Vlm,
}

/// What the VLM reasoner is shown besides the query, the graph and the candidates (the paper's input
/// ablation, Table III).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum VlmInputsKind {
    /// No image.
    Text,
    /// Each Target candidate's best view, rendered from the map and labelled.
    #[serde(rename = "bestview", alias = "best_view")]
    BestView,
    /// Algorithm S1's relation-aware view of each Target candidate.
    #[default]
    Roi,
}

/// The 3D Gaussian Mind in a run: how the scenario's queries are parsed and answered when the metrics are
/// taken (`grounding.*`). `dgsg query` has its own flags.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MindConfig {
    /// Who reads a query into Target and Anchor phrases: "offline" or "vlm".
    pub parser: MindStepKind,
    /// Who chooses among the Target candidates: "offline" (the spatial reasoner) or "vlm".
    pub reasoner: MindStepKind,
    /// What the VLM reasoner is shown: "text", "bestview" or "roi" (the paper's full method).
    pub vlm_inputs: VlmInputsKind,
}
impl Default for MindConfig {
    fn default() -> Self {
        Self { parser: MindStepKind::Offline, reasoner: MindStepKind::Offline, vlm_inputs: VlmInputsKind::Roi }
    }
}

/// Where a revisit frame's coarse pose comes from, before the Gaussian pose refinement.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LocalizerKind {
    /// The recording's prior: a revisit's odometry (`odometry.txt`), otherwise the frame's recorded pose.
    Prior,
    /// Global descriptors of the archived map views, the top-k nearest, then RGB-D ICP against them.
    #[default]
    Retrieval,
    /// A scene-coordinate regression model (ACE-style) run through ONNX Runtime, then PnP-RANSAC.
    Onnx,
}

/// Relocalization of revisit frames (Sec. III-E): a coarse pose, then only the camera pose optimized against
/// the frozen Gaussian map with the masked RGB-D loss.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RelocConfig {
    /// "retrieval", "prior" or "onnx": the coarse pose of the first frame and of frames after a failure.
    pub localizer: LocalizerKind,
    /// Archived views, nearest by global descriptor, that the frame is aligned against.
    pub top_k: u32,
    /// Beyond the paper: retrieval also ranks views of the map rendered at poses sampled over the mapped
    /// floor (`reloc::map_views`), `top_k` of them beside the archived ones, rendered once per revisit when
    /// the archived views have failed. It places a revisit that starts where no mapping view stood (the
    /// office's first 16 frames) on maps seeded on the surface (`gaussian.seed = "centroid"`, the default);
    /// on the paper's seeds the office's map-view start drifted to 5 cm and more: turn it off with them.
    pub map_views: bool,
    /// Refinement iterations (the paper's 200), over all pyramid levels together.
    pub iterations: u32,
    /// λ8: pixels count only where the map's accumulated alpha exceeds this (the silhouette mask).
    pub silhouette: f32,
    /// λ9: weight of the depth L1 term beside the colour L1 term.
    pub lambda_depth: f32,
    /// Adam learning rates of the pose: metres and radians per step, at the coarsest level.
    pub lr_translation: f32,
    pub lr_rotation: f32,
    /// Image pyramid levels, each half the resolution of the next; 1 refines at full resolution only.
    pub pyramid_levels: u32,
    /// Stop a level once the loss has not improved by `early_stop_tolerance` (relative) for this many
    /// iterations; 0 runs every iteration.
    pub early_stop_patience: u32,
    pub early_stop_tolerance: f32,
    /// Beyond the paper: rounds of point-to-plane ICP of the frame's depth against the map's rendered depth
    /// before the photometric refinement (each round renders the map at the current pose); 0 leaves the
    /// refinement to the masked loss alone.
    pub geometric_rounds: u32,
    /// Pixels whose depth residual exceeds this multiple of the median residual are left out of the loss
    /// (what changed since the map was made); 0 keeps every masked pixel.
    pub outlier_factor: f32,
    /// Beyond the paper, on by default: the depth term compares the frame with the rendered depth divided by
    /// the accumulated alpha (the weighted mean depth of the Gaussians a ray meets) instead of the sum Σ wᵢzᵢ,
    /// which is short by the missing (1 − alpha) share: up to 2 % at the mask's alpha of 0.98. It matches
    /// maps made with `loss.depth_over_alpha` (the default), whose Gaussians sit on the measured surface; on
    /// maps fitted with the sum (`loss.depth_over_alpha = false`) the sum is the better match: from the
    /// recorded poses the refinement ended 0.55 cm (living room) and 1.16 cm (office) off with the sum, 0.72
    /// and 1.38 cm with the division (docs/BENCHMARKS.md), so turn both off together.
    pub depth_over_alpha: bool,
    /// Failure test: the mask must cover at least this share of the frame's pixels...
    pub min_mask_share: f32,
    /// ...the refined loss must stay at or below this...
    pub max_loss: f32,
    /// ...and at or below this share of the frame's own contrast in the mask (the loss against the mask's
    /// mean colour and depth). A render at an unrelated pose scores about one contrast or more, whatever the
    /// room's texture; at the right pose the render explains most of the frame's variation. An absolute
    /// loss cannot tell the two apart across rooms: a finely textured room's right pose can score higher
    /// than a plain room's wrong one.
    pub max_relative_loss: f32,
    /// Beyond the paper: a localizer's answers (its pose and its alternatives, ranked by the map's coarse
    /// loss at each) refined, up to this many, and the one that passes the failure test with the lowest
    /// loss relative to the frame's contrast kept. A room seen from its far side can look like itself
    /// turned round: one answer refined alone can settle in that alias and pass the test (the office's
    /// revisit on one map: 2 m and 179° off, relative loss 0.24 against the test's 0.35). 1 refines the
    /// best-ranked answer alone. Only the frames the localizer places (a revisit's first, and those after
    /// a lost one) pay for it.
    pub localizer_refinements: u32,
    /// The ONNX scene-coordinate localizer (`localizer = "onnx"`).
    pub onnx: OnnxLocalizerConfig,
}
impl Default for RelocConfig {
    fn default() -> Self {
        Self {
            localizer: LocalizerKind::Retrieval,
            top_k: 8,
            map_views: true,
            iterations: 200,
            silhouette: 0.98,
            lambda_depth: 0.5,
            lr_translation: 0.01,
            lr_rotation: 0.01,
            pyramid_levels: 3,
            early_stop_patience: 3,
            early_stop_tolerance: 1e-3,
            geometric_rounds: 2,
            outlier_factor: 10.0,
            depth_over_alpha: true,
            min_mask_share: 0.15,
            max_loss: 0.25,
            // A third of the contrast: the render must explain two thirds of the frame's variation.
            max_relative_loss: 0.35,
            // The answer and two alternatives: retrieval's answers beyond the third are rarely the right one.
            localizer_refinements: 3,
            onnx: OnnxLocalizerConfig::default(),
        }
    }
}

/// The scene-coordinate regressor of `reloc.localizer = "onnx"` (the model's contract: docs/ACE.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnnxLocalizerConfig {
    /// The .onnx model file.
    pub model: Option<std::path::PathBuf>,
    /// The ONNX Runtime library (`libonnxruntime.so.1.31.1`); the env var ORT_DYLIB_PATH when unset.
    pub runtime: Option<std::path::PathBuf>,
    /// RANSAC minimal samples drawn (three correspondences each, giving up to four P3P poses).
    pub ransac_iterations: u32,
    /// A correspondence is an inlier when it reprojects within this many pixels of the model's input image.
    pub inlier_px: f32,
}
impl Default for OnnxLocalizerConfig {
    fn default() -> Self {
        // 10 px: ACE's (and DSAC*'s) inlier threshold. 256 samples, where ACE's test_ace.py draws 64: at 30 %
        // inliers a sample of three is all inliers with probability 0.3³ = 0.027, and 256 samples hold one with
        // probability 1 − 0.973²⁵⁶ ≈ 0.999 (64: 0.83).
        Self { model: None, runtime: None, ransac_iterations: 256, inlier_px: 10.0 }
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
    pub captioner: CaptionerKind,
    /// Nodes the configured captioner describes at once (requests in flight to a VLM server).
    pub caption_concurrency: u32,
    /// Seconds the configured captioner gets for all nodes of one session end; nodes it has not described
    /// by then keep their offline description (marked as a fallback), so a stalled server cannot hold a run
    /// for `retries` × `timeout_s` per node. 300 s: a healthy 7B VLM answers a request in a few seconds, so
    /// `caption_concurrency` = 4 describes about a hundred nodes (two requests each) well within it, while a
    /// stalled server costs five minutes per session end instead of about six per node.
    pub caption_deadline_s: f64,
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
    /// Each Gaussian reaches this many standard deviations from its centre in a node's box (see
    /// `graph::bounds::extent_box`): the centres alone fall short of an object's outline. 0: the box of the
    /// centres. 0.5 from a sweep of 0, 0.5 and 1 (docs/BENCHMARKS.md): at 1 thin things (a rug, a laptop)
    /// grow as thick as their Gaussians are wide.
    pub box_sigmas: f32,
    /// A node's box also spans, across each view's line of sight, the surface its masks cover (the mask
    /// pixels placed by the archived depth, `graph/mask_extent.rs`), within a voxel of the Gaussians' box:
    /// the Gaussians resolve an outline to their 3 cm voxels, a mask to a pixel. false: the Gaussians' box.
    pub box_from_masks: bool,
    /// A node's geometry also takes the Gaussians of voxels that voted for the instance consistently but
    /// whose Gaussian is labelled with another instance (a voxel holds one Gaussian, and a small object
    /// shares its voxels with what it stands on). false: the instance's own Gaussians only.
    pub share_voxels: bool,
    /// A node's geometry also takes the unlabelled Gaussians reached from its own through unlabelled ones
    /// within a voxel, each where the instance's masks cover it in the views that see it
    /// (`graph/adopt.rs`): a surface a later session saw first is seeded in voxels no mask may have voted
    /// for. false: labelled Gaussians only.
    pub adopt_unlabelled: bool,
    /// A node's geometry also leaves out the Gaussians that the instance's own masks do not cover in at
    /// least this share of the views that saw them (`graph/silhouette.rs`): a voxel votes as a whole, so a
    /// border voxel brings the table top around a mug's base into the mug. 0.5: a majority of the views;
    /// 0: off.
    pub mask_share: f32,
    /// At most this many views of each session since the instance stands where it is are checked (evenly
    /// spaced over the session). 16: the check costs centres × views projections per build, and 16 views
    /// from along a trajectory are enough for a majority that a detector's occasional bad mask does not
    /// decide.
    pub mask_views: u32,
    /// Category → role ("asset", "standalone" or "ordinary"), added to (and overriding) the built-in
    /// lexicon of the offline captioner. A category not in the lexicon is looked up by its last word
    /// ("coffee table" → "table"), else its role comes from the map's geometry (see `graph/roles.rs`).
    pub roles: std::collections::BTreeMap<String, crate::graph::Role>,
    /// Categories whose footprint is round (matched by the whole phrase or its last word, singular or
    /// plural): a node's box of one grows its shorter horizontal axis to the longer one's extent on the side
    /// no view faced (`graph/round.rs`). The default is [`crate::graph::ROUND_CATEGORIES`]; `[]`: off.
    pub round_categories: Vec<String>,
}
impl Default for GraphConfig {
    fn default() -> Self {
        Self {
            top_k_views: 5,
            every_frames: 10,
            captioner: CaptionerKind::Offline,
            caption_concurrency: 4,
            caption_deadline_s: 300.0,
            min_detections: 3,
            min_vote_share: 0.5,
            min_voxel_votes: 2,
            box_quantile: 0.02,
            box_sigmas: 0.5,
            box_from_masks: true,
            share_voxels: true,
            adopt_unlabelled: true,
            mask_share: 0.5,
            mask_views: 16,
            roles: Default::default(),
            round_categories: crate::graph::ROUND_CATEGORIES.iter().map(|c| c.to_string()).collect(),
        }
    }
}

/// An OpenAI-compatible chat-completions endpoint (vLLM, Ollama, llama.cpp server, a hosted API), shared by
/// the captioner and the reasoner.
#[derive(Clone, PartialEq, Serialize, Deserialize)]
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
    /// Seconds for the whole request (connect, send, wait for and read the answer). f64, so that a value
    /// too large is reported as written rather than as `inf`.
    pub timeout_s: f64,
    /// Further attempts after a failed request (timeouts, connection errors, HTTP 429 and 5xx).
    pub retries: u32,
    /// Wait before the first retry, doubled for each further one, in milliseconds.
    pub backoff_ms: u32,
    /// Largest encoded image (bytes of the PNG before base64) a request may carry.
    pub max_image_bytes: u32,
    /// Further attempts when an answer that must be JSON is not, before falling back.
    pub json_retries: u32,
}
/// Written by hand: credentials in `base_url` (`http://user:password@host/v1`) never reach a log line.
impl std::fmt::Debug for VlmConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VlmConfig")
            .field("base_url", &url_without_credentials(&self.base_url))
            .field("model", &self.model)
            .field("api_key_env", &self.api_key_env)
            .field("timeout_s", &self.timeout_s)
            .field("retries", &self.retries)
            .field("backoff_ms", &self.backoff_ms)
            .field("max_image_bytes", &self.max_image_bytes)
            .field("json_retries", &self.json_retries)
            .finish()
    }
}

/// The `user:password` of an `http://user:password@host/…` URL.
pub fn url_credentials(url: &str) -> Option<&str> {
    let after_scheme = url.split_once("://")?.1;
    let authority = after_scheme.split(['/', '?', '#']).next()?;
    authority.rsplit_once('@').map(|(userinfo, _)| userinfo)
}

/// `url` with the credentials of its authority replaced: `http://<redacted>@host/v1`.
pub fn url_without_credentials(url: &str) -> String {
    match url_credentials(url) {
        Some(userinfo) => url.replacen(&format!("{userinfo}@"), "<redacted>@", 1),
        None => url.to_owned(),
    }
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
    /// Pass over this many frames at the start of each session (with `max_frames`, a recording can be
    /// mapped in parts: `dgsg map` on the first part, then again with `first_frame` on the rest).
    pub first_frame: u32,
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
            first_frame: 0,
            intrinsics: None,
            depth_scale: None,
            tum_max_dt: 0.08,
            sessions: Vec::new(),
        }
    }
}

/// Which rasterizer backend renders: the CPU reference or the wgpu backend.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum RenderBackendKind {
    /// The wgpu backend on a hardware GPU when the machine has one, else the CPU.
    #[default]
    Auto,
    /// The CPU reference (rayon, SIMD).
    Cpu,
    /// The wgpu backend on any Vulkan adapter, a CPU one such as Mesa's lavapipe included; an error when
    /// there is none.
    Gpu,
}

impl std::str::FromStr for RenderBackendKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "cpu" => Ok(Self::Cpu),
            "gpu" => Ok(Self::Gpu),
            other => Err(format!("unknown render backend {other:?}: expected cpu, gpu or auto")),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct RenderConfig {
    pub backend: RenderBackendKind,
}

/// Which perception backend runs in the Perceive stage.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PerceptionKind {
    /// The scenario oracle where the source has ground-truth instance images, else none.
    #[default]
    Auto,
    /// The scenario oracle (an error for sources without ground-truth instance images).
    Oracle,
    /// ONNX models through ONNX Runtime: an open-vocabulary detector (YOLO-World), a box-prompted segmenter
    /// (SAM) and CLIP's image and text encoders, configured in `[perception.onnx]` (docs/MODELS.md).
    Onnx,
    /// No perception: an uninstanced map.
    None,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct PerceptionConfig {
    pub backend: PerceptionKind,
    pub onnx: OnnxPerceptionConfig,
}

impl OnnxPerceptionConfig {
    /// The model files of the set, by config key (the vocabulary is not a model).
    pub fn model_files(&self) -> [(&'static str, Option<&std::path::Path>); 5] {
        [
            ("perception.onnx.detector.model", self.detector.model.as_deref()),
            ("perception.onnx.segmenter.encoder", self.segmenter.encoder.as_deref()),
            ("perception.onnx.segmenter.decoder", self.segmenter.decoder.as_deref()),
            ("perception.onnx.clip.image", self.clip.image.as_deref()),
            ("perception.onnx.clip.text", self.clip.text.as_deref()),
        ]
    }
}

impl PerceptionConfig {
    fn validate_onnx(&self, err: &dyn Fn(&str, String, &str) -> ConfigError) -> Result<(), ConfigError> {
        let onnx = &self.onnx;
        for (field, v, lo, hi) in [
            ("perception.onnx.detector.score_threshold", onnx.detector.score_threshold, 0.0, 1.0),
            ("perception.onnx.detector.iou_threshold", onnx.detector.iou_threshold, 0.0, 1.0),
            // Beyond half the box's size on each side the crop is mostly the neighbours.
            ("perception.onnx.clip.crop_margin", onnx.clip.crop_margin, 0.0, 0.5),
        ] {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(err(field, v.to_string(), &format!("a number from {lo} to {hi}")));
            }
        }
        for (field, v, lo, hi) in [
            ("perception.onnx.threads", onnx.threads, 0, 256),
            ("perception.onnx.detector.max_detections", onnx.detector.max_detections, 1, 10_000),
            ("perception.onnx.clip.batch", onnx.clip.batch, 1, 1024),
        ] {
            if !(lo..=hi).contains(&v) {
                return Err(err(field, v.to_string(), &format!("an integer from {lo} to {hi}")));
            }
        }
        for (field, hash) in [
            ("perception.onnx.detector.sha256", &onnx.detector.sha256),
            ("perception.onnx.segmenter.encoder_sha256", &onnx.segmenter.encoder_sha256),
            ("perception.onnx.segmenter.decoder_sha256", &onnx.segmenter.decoder_sha256),
            ("perception.onnx.clip.image_sha256", &onnx.clip.image_sha256),
            ("perception.onnx.clip.text_sha256", &onnx.clip.text_sha256),
        ] {
            if let Some(hash) = hash
                && !(hash.len() == 64 && hash.bytes().all(|b| b.is_ascii_hexdigit()))
            {
                return Err(err(field, format!("{hash:?}"), "64 hexadecimal digits (a SHA-256)"));
            }
        }
        if let Some((i, _)) = onnx.detector.classes.iter().enumerate().find(|(_, c)| c.trim().is_empty()) {
            return Err(err(&format!("perception.onnx.detector.classes[{i}]"), "\"\"".into(), "a class name"));
        }
        if self.backend == PerceptionKind::Onnx {
            let vocab = ("perception.onnx.clip.vocab", onnx.clip.vocab.as_deref());
            for (field, value) in onnx.model_files().into_iter().chain([vocab]) {
                if value.is_none() {
                    return Err(err(field, "unset".into(), "a model file when perception.backend = \"onnx\""));
                }
            }
        }
        Ok(())
    }
}

/// The model set of `perception.backend = "onnx"` (each model's contract: docs/MODELS.md). Relative model
/// paths are taken from `dir` when it is set, else from the working directory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct OnnxPerceptionConfig {
    /// The folder relative model paths are in.
    pub dir: Option<std::path::PathBuf>,
    /// The ONNX Runtime library (`libonnxruntime.so.1.31.1`); the env var ORT_DYLIB_PATH when unset.
    pub runtime: Option<std::path::PathBuf>,
    /// Intra-op threads of each model's session; 0 leaves ONNX Runtime's default (one per core).
    pub threads: usize,
    pub detector: DetectorConfig,
    pub segmenter: SegmenterConfig,
    pub clip: ClipConfig,
}

/// The class-prompted box detector (YOLO-World exported without NMS).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorConfig {
    pub model: Option<std::path::PathBuf>,
    /// The hex SHA-256 of the model file, checked on load when set.
    pub sha256: Option<String>,
    /// The class names: in the model's class order for a model with its vocabulary baked in (empty: the
    /// model's `names` metadata, which Ultralytics exports write), or the prompts whose CLIP text embeddings
    /// are fed to a model that takes them as an input.
    pub classes: Vec<String>,
    /// Boxes whose best class score is below this are dropped.
    pub score_threshold: f32,
    /// Non-maximum suppression: a box overlapping a higher-scored kept box by more IoU than this is dropped.
    pub iou_threshold: f32,
    /// Suppression across classes: one object given two names is one observation, not two.
    pub class_agnostic_nms: bool,
    /// The most boxes kept per frame, best first.
    pub max_detections: usize,
}
impl Default for DetectorConfig {
    fn default() -> Self {
        // 0.25 and 0.7: Ultralytics' predict defaults, the scores YOLO-World's exported heads are calibrated
        // for; 0.7 keeps neighbouring objects whose boxes overlap (a mug in front of a book), where class-
        // agnostic suppression at 0.5 would merge them. 100: more than a frame of a room shows.
        Self {
            model: None,
            sha256: None,
            classes: Vec::new(),
            score_threshold: 0.25,
            iou_threshold: 0.7,
            class_agnostic_nms: true,
            max_detections: 100,
        }
    }
}

/// The box-prompted segmenter: SAM's (or a SAM-family model's) image encoder and prompt decoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SegmenterConfig {
    pub encoder: Option<std::path::PathBuf>,
    pub decoder: Option<std::path::PathBuf>,
    pub encoder_sha256: Option<String>,
    pub decoder_sha256: Option<String>,
    /// Masks smaller than this many pixels are dropped (a sliver at a box's edge is no object).
    pub min_mask_px: u32,
}
impl Default for SegmenterConfig {
    fn default() -> Self {
        // 64 px: an 8×8 patch, the smallest the mapping's voxels (5 cm at 2 m, about 10 px) can hold.
        Self { encoder: None, decoder: None, encoder_sha256: None, decoder_sha256: None, min_mask_px: 64 }
    }
}

/// CLIP's image and text towers and its BPE vocabulary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClipConfig {
    pub image: Option<std::path::PathBuf>,
    pub text: Option<std::path::PathBuf>,
    /// The BPE merges: `bpe_simple_vocab_16e6.txt.gz` (OpenAI CLIP, open_clip) or Hugging Face's merges.txt.
    pub vocab: Option<std::path::PathBuf>,
    pub image_sha256: Option<String>,
    pub text_sha256: Option<String>,
    /// Crops encoded per image-encoder run, for a model whose batch dimension is dynamic.
    pub batch: usize,
    /// The box around a mask grows by this share of its size on each side before it is cropped.
    pub crop_margin: f32,
    /// Pixels outside the mask are set to CLIP's mean colour (zero after normalization), so that the feature
    /// is the object's and a render's crop reads like a frame's.
    pub mask_background: bool,
}
impl Default for ClipConfig {
    fn default() -> Self {
        // 16 crops: about as many objects as a frame of a room shows, one run each; a 10 % margin gives CLIP
        // the object's outline without its neighbours (ConceptGraphs pads by a few pixels, OpenMask3D by more).
        Self {
            image: None,
            text: None,
            vocab: None,
            image_sha256: None,
            text_sha256: None,
            batch: 16,
            crop_margin: 0.1,
            mask_background: true,
        }
    }
}

/// How the Log stage draws Gaussians.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum GaussianGlyph {
    /// One coloured point per Gaussian.
    #[default]
    Points,
    /// Their 1σ ellipsoids.
    Ellipsoids,
}

/// What colours the logged Gaussians.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ColorBy {
    /// The Gaussians' own colours.
    #[default]
    Rgb,
    /// A colour per instance.
    Instance,
}

/// What a saved map keeps besides the map itself (docs/FORMATS.md, "The map folder").
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapConfig {
    /// The session's keyframes with their lossless images, for tools outside dgsg (an offline 3DGS trainer,
    /// an inspection). dgsg itself never reads them back: each session optimizes over its own keyframes
    /// (`optimize::start_session_optimization`). Off by default: they are a quarter of a folder.
    pub keyframes: bool,
    /// `optimizer_state`, which maps saved before 2026-12-20 carry in their config.toml: read so that they
    /// load, never written, and without effect (a session starts its optimizer afresh).
    #[serde(rename = "optimizer_state", skip_serializing)]
    pub legacy_optimizer_state: Option<bool>,
}

/// What the Log stage sends to Rerun besides the frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// Log the map (Gaussians, instance boxes, the rendered view) every this many frames; 0 never.
    pub map_every: u32,
    /// "points" (one coloured point per Gaussian) or "ellipsoids" (their 1σ shapes).
    pub gaussians: GaussianGlyph,
    /// "rgb" (the Gaussians' colours) or "instance" (a colour per instance).
    pub color_by: ColorBy,
    /// Render the map at the camera and log it beside the input image.
    pub render_view: bool,
}
impl Default for LogConfig {
    fn default() -> Self {
        Self { map_every: 5, gaussians: GaussianGlyph::Points, color_by: ColorBy::Rgb, render_view: true }
    }
}

impl Config {
    /// Parses TOML text; `origin` names the file in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let mut config: Config = toml::from_str(text)
            .map_err(|e| ConfigError::Parse { path: origin.to_string(), message: e.to_string() })?;
        config.validate(origin)?;
        // Read and dropped: an older map's key, with no effect now (`MapConfig::legacy_optimizer_state`).
        config.map.legacy_optimizer_state = None;
        Ok(config)
    }

    /// Reads a TOML file; a FIFO, a device or a huge file is refused rather than read.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let origin = path.display().to_string();
        let text = crate::textfile::read_text_file(path, crate::textfile::MAX_SETTINGS_BYTES)
            .map_err(|error| ConfigError::Read { path: origin.clone(), error })?;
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

    /// Checks ranges the TOML types cannot express. Numbers are shown as written where Rust would expand
    /// them (`1e300`, not 301 digits).
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let err = |field: &str, value: String, expected: &str| ConfigError::Value {
            path: origin.to_string(),
            field: field.to_string(),
            value,
            expected: expected.to_string(),
        };
        // (field, value, lowest, highest, why the bounds): a value outside is refused with its field.
        let ranges: [(&str, f32, f32, f32); 20] = [
            // Finer than 5 mm is below any depth sensor's noise and multiplies the map 200×; coarser than
            // 50 cm cannot hold a chair.
            ("voxel.size", self.voxel.size, 0.005, 0.5),
            // Beyond 100 m no indoor sensor measures.
            ("voxel.max_depth", self.voxel.max_depth, 0.1, 100.0),
            // A Gaussian between 0.1 mm and 1 m at birth.
            ("gaussian.log_scale", self.gaussian.log_scale, (1e-4f32).ln(), 0.0),
            ("gaussian.seed_thickness", self.gaussian.seed_thickness, 0.01, 1.0),
            ("loss.r_allow", self.loss.r_allow, 1.0, 1e6),
            ("keyframe.translation", self.keyframe.translation, 1e-4, 100.0),
            ("keyframe.rotation", self.keyframe.rotation, 1e-4, std::f32::consts::PI),
            // Adam's step is about lr per iteration in the parameter's units (metres, log-metres, logits):
            // above 1 every step overshoots the whole room.
            ("optim.lr_mean", self.optim.lr_mean, 0.0, 1.0),
            ("optim.lr_log_scale", self.optim.lr_log_scale, 0.0, 1.0),
            ("optim.lr_rotation", self.optim.lr_rotation, 0.0, 1.0),
            ("optim.lr_sh0", self.optim.lr_sh0, 0.0, 1.0),
            ("optim.lr_opacity", self.optim.lr_opacity, 0.0, 1.0),
            // ε only keeps the division finite; above 1e-3 it would dominate the second moment.
            ("optim.epsilon", self.optim.epsilon, f32::MIN_POSITIVE, 1e-3),
            ("optim.prune_max_scale", self.optim.prune_max_scale, 1e-3, 100.0),
            ("optim.prune_opacity", self.optim.prune_opacity, 0.0, 1.0),
            // A gradient is never negative; 0 splits every free Gaussian each round.
            ("optim.split_gradient", self.optim.split_gradient, 0.0, 1e9),
            // Below 0.1 mm no camera resolves a child; above 1 m nothing is that fine.
            ("optim.split_min_scale", self.optim.split_min_scale, 1e-4, 1.0),
            ("raster.near", self.raster.near, 1e-4, 10.0),
            ("raster.blur", self.raster.blur, 0.0, 10.0),
            ("raster.frustum_clamp", self.raster.frustum_clamp, 1.0, 10.0),
        ];
        for (field, v, lo, hi) in ranges {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(err(field, shown(v), &format!("a number from {} to {}", shown(lo), shown(hi))));
            }
        }
        let non_negative = [
            ("association.lambda_geo", self.association.lambda_geo),
            ("association.lambda_iou", self.association.lambda_iou),
            ("association.lambda_sem", self.association.lambda_sem),
            ("loss.lambda_depth", self.loss.lambda_depth),
            ("loss.lambda_normal", self.loss.lambda_normal),
            ("loss.lambda_scale", self.loss.lambda_scale),
            ("loss.lambda_flat", self.loss.lambda_flat),
        ];
        for (field, v) in non_negative {
            if !(v.is_finite() && (0.0..=1e3).contains(&v)) {
                return Err(err(field, shown(v), "a number from 0 to 1000"));
            }
        }
        let unit = [
            ("association.tau", self.association.tau),
            ("loss.lambda_ssim", self.loss.lambda_ssim),
            ("graph.min_vote_share", self.graph.min_vote_share),
            ("graph.mask_share", self.graph.mask_share),
        ];
        for (field, v) in unit {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(err(field, shown(v), "a number in [0, 1]"));
            }
        }
        // Open intervals: a moment decay of 1 never forgets (the bias correction divides by 1 − β^t = 0),
        // an opacity of 0 or 1 has no logit, an alpha clamp of 1 makes transmittance non-invertible.
        let open_unit = [
            ("optim.beta1", self.optim.beta1, "a number in [0, 1)", 0.0, false),
            ("optim.beta2", self.optim.beta2, "a number in [0, 1)", 0.0, false),
            ("gaussian.opacity", self.gaussian.opacity, "a number in (0, 1)", f32::MIN_POSITIVE, false),
            ("raster.alpha_max", self.raster.alpha_max, "a number in (0, 1)", f32::MIN_POSITIVE, false),
            ("raster.alpha_min", self.raster.alpha_min, "a number in (0, raster.alpha_max]", f32::MIN_POSITIVE, true),
            ("raster.transmittance_min", self.raster.transmittance_min, "a number in [0, 1)", 0.0, false),
        ];
        for (field, v, expected, lo, up_to_alpha_max) in open_unit {
            let hi_ok = if up_to_alpha_max { v <= self.raster.alpha_max } else { v < 1.0 };
            if !(v.is_finite() && v >= lo && hi_ok) {
                return Err(err(field, shown(v), expected));
            }
        }
        for (field, v) in [("keyframe.every_frames", self.keyframe.every_frames), ("source.stride", self.source.stride)]
        {
            if v == 0 {
                return Err(err(field, v.to_string(), "an integer ≥ 1"));
            }
        }
        // The read-ahead channel holds decoded frames (about 1 MB each at 320×240, 6 MB at 1200×680).
        if !(1..=256).contains(&self.source.read_ahead) {
            return Err(err("source.read_ahead", self.source.read_ahead.to_string(), "an integer from 1 to 256"));
        }
        if let Some(k) = &self.source.intrinsics
            && !k.is_valid()
        {
            return Err(err("source.intrinsics", k.to_string(), "positive size and focal lengths, finite centre"));
        }
        if let Some(s) = self.source.depth_scale
            && !(s.is_finite() && s > 0.0)
        {
            return Err(err("source.depth_scale", shown(s), "a finite number > 0"));
        }
        if !(self.source.tum_max_dt.is_finite() && self.source.tum_max_dt > 0.0 && self.source.tum_max_dt <= 10.0) {
            return Err(err("source.tum_max_dt", shown(self.source.tum_max_dt), "seconds, more than 0 and at most 10"));
        }
        if !(self.graph.box_quantile.is_finite() && (0.0..0.5).contains(&self.graph.box_quantile)) {
            return Err(err("graph.box_quantile", shown(self.graph.box_quantile), "a number in [0, 0.5)"));
        }
        if !(self.graph.box_sigmas.is_finite() && (0.0..=3.0).contains(&self.graph.box_sigmas)) {
            return Err(err("graph.box_sigmas", shown(self.graph.box_sigmas), "a number from 0 to 3"));
        }
        if self.graph.caption_concurrency == 0 || self.graph.caption_concurrency > 64 {
            return Err(err(
                "graph.caption_concurrency",
                self.graph.caption_concurrency.to_string(),
                "an integer from 1 to 64",
            ));
        }
        if !(self.graph.caption_deadline_s.is_finite() && self.graph.caption_deadline_s > 0.0) {
            return Err(err(
                "graph.caption_deadline_s",
                shown(self.graph.caption_deadline_s),
                "a finite number of seconds > 0",
            ));
        }
        let (reloc, change) = (&self.reloc, &self.change);
        // (field, value, lowest, highest): a pose step above 0.5 m or 0.5 rad leaves the room's basin at once.
        let stage_ranges: [(&str, f32, f32, f32); 17] = [
            ("reloc.silhouette", reloc.silhouette, 0.0, 0.999),
            ("reloc.lambda_depth", reloc.lambda_depth, 0.0, 100.0),
            ("reloc.lr_translation", reloc.lr_translation, 0.0, 0.5),
            ("reloc.lr_rotation", reloc.lr_rotation, 0.0, 0.5),
            ("reloc.early_stop_tolerance", reloc.early_stop_tolerance, 0.0, 1.0),
            ("reloc.outlier_factor", reloc.outlier_factor, 0.0, 1e3),
            ("reloc.min_mask_share", reloc.min_mask_share, 0.0, 1.0),
            ("reloc.max_loss", reloc.max_loss, 0.0, 1e3),
            ("reloc.max_relative_loss", reloc.max_relative_loss, 0.0, 1e3),
            ("reloc.onnx.inlier_px", reloc.onnx.inlier_px, 0.1, 1e3),
            // Below 1 mm is sensor noise; beyond 1 m no object's removal would show.
            ("change.tau_depth", change.tau_depth, 0.001, 1.0),
            ("change.lambda_geo", change.lambda_geo, 0.0, 1.0),
            ("change.lambda_app", change.lambda_app, 0.0, 1.0),
            ("change.lambda_sem", change.lambda_sem, 0.0, 1.0),
            ("change.delta", change.delta, 0.0, 1.0),
            ("change.min_in_view", change.min_in_view, 0.0, 1.0),
            ("change.max_occluded", change.max_occluded, 0.0, 1.0),
        ];
        for (field, v, lo, hi) in stage_ranges {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(err(field, shown(v), &format!("a number from {} to {}", shown(lo), shown(hi))));
            }
        }
        if !(1..=64).contains(&change.evidence_frames) {
            return Err(err("change.evidence_frames", change.evidence_frames.to_string(), "an integer from 1 to 64"));
        }
        if change.remove_after == 0 || change.remove_after > change.evidence_frames {
            return Err(err(
                "change.remove_after",
                change.remove_after.to_string(),
                "an integer from 1 to change.evidence_frames",
            ));
        }
        for (field, v, lo, hi) in [
            ("reloc.top_k", reloc.top_k, 1, 64),
            ("reloc.iterations", reloc.iterations, 0, 10_000),
            // Below 1/8 the living room's 320×240 is 40×30 pixels, too few for a pose.
            ("reloc.pyramid_levels", reloc.pyramid_levels, 1, 4),
            ("reloc.geometric_rounds", reloc.geometric_rounds, 0, 20),
            ("reloc.onnx.ransac_iterations", reloc.onnx.ransac_iterations, 1, 1_000_000),
        ] {
            if !(lo..=hi).contains(&v) {
                return Err(err(field, v.to_string(), &format!("an integer from {lo} to {hi}")));
            }
        }
        self.perception.validate_onnx(&err)?;
        if reloc.localizer == LocalizerKind::Onnx && reloc.onnx.model.is_none() {
            return Err(err(
                "reloc.onnx.model",
                "unset".into(),
                "the .onnx model file when reloc.localizer = \"onnx\"",
            ));
        }
        if self.graph.top_k_views == 0 {
            return Err(err("graph.top_k_views", "0".into(), "an integer ≥ 1"));
        }
        if self.graph.mask_views == 0 {
            return Err(err("graph.mask_views", "0".into(), "an integer ≥ 1"));
        }
        if let Some(blank) = self.graph.round_categories.iter().find(|c| c.trim().is_empty()) {
            return Err(err("graph.round_categories", format!("{blank:?}"), "category names, none blank"));
        }
        if (self.mind.parser == MindStepKind::Vlm || self.mind.reasoner == MindStepKind::Vlm)
            && self.vlm.model.is_empty()
        {
            return Err(err(
                "vlm.model",
                "\"\"".into(),
                "the model name the endpoint serves (mind.parser or mind.reasoner = \"vlm\" needs it)",
            ));
        }
        if self.graph.captioner == CaptionerKind::Vlm && self.vlm.model.is_empty() {
            return Err(err(
                "vlm.model",
                "\"\"".into(),
                "the model name the endpoint serves (graph.captioner = \"vlm\" needs it)",
            ));
        }
        if !(self.vlm.base_url.starts_with("http://") || self.vlm.base_url.starts_with("https://")) {
            return Err(err("vlm.base_url", format!("\"{}\"", self.vlm.base_url), "an http:// or https:// URL"));
        }
        // A day: longer than any model takes to answer, short enough that a stalled server is noticed.
        if !(self.vlm.timeout_s.is_finite() && self.vlm.timeout_s > 0.0 && self.vlm.timeout_s <= 86_400.0) {
            return Err(err("vlm.timeout_s", shown(self.vlm.timeout_s), "seconds, more than 0 and at most 86400"));
        }
        if self.vlm.retries > 100 {
            return Err(err("vlm.retries", self.vlm.retries.to_string(), "at most 100"));
        }
        if self.vlm.max_image_bytes == 0 {
            return Err(err("vlm.max_image_bytes", "0".into(), "an integer ≥ 1"));
        }
        Ok(())
    }
}

/// A number as a person wrote it: plain for ordinary magnitudes, in exponent form for very large or small
/// ones.
fn shown<T: Into<f64> + std::fmt::Display + std::fmt::LowerExp + Copy>(v: T) -> String {
    let x: f64 = v.into();
    if x.is_finite() && x != 0.0 && !(1e-4..1e6).contains(&x.abs()) { format!("{v:e}") } else { v.to_string() }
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
        assert_eq!(c.graph.top_k_views, 5);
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
    fn older_maps_configurations_still_load() {
        let c = Config::from_toml_str("[map]\noptimizer_state = true\nkeyframes = false\n", "config.toml").unwrap();
        assert_eq!(c, Config::default());
        assert!(!c.to_toml().contains("optimizer_state"));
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
        assert!(e.contains("backend") && e.contains("yolo") && e.contains("oracle"), "{e}");
        let e = Config::from_toml_str("[association]\ntau = \"high\"\n", "p.toml").unwrap_err().to_string();
        assert!(e.contains("tau"), "{e}");
    }

    #[test]
    fn onnx_perception_names_the_missing_model_and_the_bad_value() {
        let e = Config::from_toml_str("[perception]\nbackend = \"onnx\"\n", "p.toml").unwrap_err().to_string();
        assert!(e.contains("perception.onnx.detector.model") && e.contains("p.toml"), "{e}");
        let full = "[perception]\nbackend = \"onnx\"\n[perception.onnx.detector]\nmodel = \"d.onnx\"\n\
                    [perception.onnx.segmenter]\nencoder = \"e.onnx\"\ndecoder = \"m.onnx\"\n\
                    [perception.onnx.clip]\nimage = \"i.onnx\"\ntext = \"t.onnx\"\nvocab = \"v.txt.gz\"\n";
        let c = Config::from_toml_str(full, "p.toml").unwrap();
        assert_eq!(c.perception.onnx.detector.iou_threshold, 0.7);
        for (extra, field) in [
            ("[perception.onnx.detector]\nsha256 = \"abc\"\n", "perception.onnx.detector.sha256"),
            ("[perception.onnx.detector]\nscore_threshold = 1.5\n", "perception.onnx.detector.score_threshold"),
            ("[perception.onnx.detector]\nclasses = [\"chair\", \" \"]\n", "perception.onnx.detector.classes[1]"),
            ("[perception.onnx.clip]\nbatch = 0\n", "perception.onnx.clip.batch"),
            ("[perception.onnx.clip]\ncrop_margin = 0.9\n", "perception.onnx.clip.crop_margin"),
        ] {
            let e = Config::from_toml_str(extra, "p.toml").unwrap_err().to_string();
            assert!(e.contains(field), "{extra}: {e}");
        }
        let e = Config::from_toml_str("[perception.onnx]\nmodel = \"x\"\n", "p.toml").unwrap_err().to_string();
        assert!(e.contains("model"), "{e}");
    }

    #[test]
    fn meaningless_values_are_refused_with_their_field() {
        for (toml, field) in [
            ("[optim]\nbeta1 = 1.0", "optim.beta1"),
            ("[optim]\nbeta2 = 1.0", "optim.beta2"),
            ("[voxel]\nsize = 1e9", "voxel.size"),
            ("[voxel]\nsize = 0.0001", "voxel.size"),
            ("[optim]\nlr_mean = 1e30", "optim.lr_mean"),
            ("[optim]\nlr_opacity = nan", "optim.lr_opacity"),
            ("[raster]\nalpha_max = 1.0", "raster.alpha_max"),
            ("[raster]\nalpha_min = 0.995", "raster.alpha_min"),
            ("[source]\nread_ahead = 100000", "source.read_ahead"),
            ("[graph]\nmask_share = 1.5", "graph.mask_share"),
            ("[graph]\nmask_views = 0", "graph.mask_views"),
            ("[graph]\nround_categories = [\"mug\", \" \"]", "graph.round_categories"),
        ] {
            let e = Config::from_toml_str(toml, "m.toml").unwrap_err().to_string();
            assert!(e.contains(field) && e.contains("m.toml"), "{toml}: {e}");
        }
        // Too large for f32 (it would read as inf): reported as written.
        let e = Config::from_toml_str("[vlm]\ntimeout_s = 1e300", "t.toml").unwrap_err().to_string();
        assert!(e.contains("vlm.timeout_s") && e.contains("1e300") && !e.contains("inf"), "{e}");
    }

    #[test]
    fn features_that_do_not_exist_have_no_section() {
        for section in ["relocalization", "changes", "refine", "retrieval", "lookat"] {
            let e = Config::from_toml_str(&format!("[{section}]\n"), "f.toml").unwrap_err().to_string();
            assert!(e.contains(section), "{e}");
        }
    }

    #[test]
    fn credentials_in_the_vlm_url_never_show_in_debug_output() {
        let mut c = Config::default();
        c.vlm.base_url = "https://alice:s3cret@llm.example.org:8443/v1".into();
        let shown = format!("{c:?}");
        assert!(!shown.contains("s3cret") && !shown.contains("alice"), "{shown}");
        assert!(shown.contains("https://<redacted>@llm.example.org:8443/v1"), "{shown}");
        assert_eq!(url_without_credentials("http://127.0.0.1:8000/v1"), "http://127.0.0.1:8000/v1");
    }

    #[test]
    fn a_device_or_fifo_is_not_read() {
        let e = Config::load(Path::new("/dev/zero")).unwrap_err().to_string();
        assert!(e.contains("/dev/zero") && e.contains("not a regular file"), "{e}");
    }
}
