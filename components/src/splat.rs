//! The differentiable Gaussian rasterizer's data and backend trait.
//!
//! Everything a backend (the CPU reference in `dgsg-systems::splat`, a wgpu backend later) reads or writes is
//! plain structure-of-arrays data defined here, so both implement [`SplatBackend`] with the same stage
//! boundaries: project (cull, 2D conic, depth, tile extent) → sort by depth → tile intersections → stable sort by
//! tile → tile ranges → rasterize 16×16 tiles front to back; and the backward pass in reverse.
//!
//! Conventions: OpenCV camera (x right, y down, z forward), pixel centres at +0.5, poses camera-to-world
//! (`world_from_camera`). Gradients are named `v_x` for ∂L/∂x.
//!
//! Camera-pose gradients are with respect to the SE(3) tangent δ = (ρ, φ) (translation first, then rotation,
//! both expressed in the camera frame) of the right perturbation
//! `world_from_camera ← world_from_camera · exp(δ)`, evaluated at δ = 0.

use std::any::Any;

use bevy_ecs::entity::Entity;
use glam::{Affine3A, Vec3};

use crate::config::OptimConfig;
use crate::frame::Intrinsics;
use crate::gaussian::{logit, sh0_from_rgb};
use crate::scene::SplatScene;

/// Side of the square screen tiles every backend rasterizes, in pixels.
pub const TILE_SIZE: u32 = 16;

/// `RenderOutput::dominant` where no Gaussian contributed to a pixel.
pub const NO_GAUSSIAN: u32 = u32::MAX;

/// Gaussian parameters as contiguous arrays (structure of arrays), index = Gaussian.
///
/// Parameters are stored before activation: `log_scales` (natural log of the per-axis standard deviation,
/// metres), `rotations` as `[w, x, y, z]` (renderers normalize, so the norm is free), `sh0` with
/// rgb = 0.5 + SH_C0·sh0, `opacity_logits` before the sigmoid.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GaussianParams {
    pub means: Vec<[f32; 3]>,
    pub log_scales: Vec<[f32; 3]>,
    pub rotations: Vec<[f32; 4]>,
    pub sh0: Vec<[f32; 3]>,
    pub opacity_logits: Vec<f32>,
}

impl GaussianParams {
    pub fn with_capacity(n: usize) -> Self {
        Self {
            means: Vec::with_capacity(n),
            log_scales: Vec::with_capacity(n),
            rotations: Vec::with_capacity(n),
            sh0: Vec::with_capacity(n),
            opacity_logits: Vec::with_capacity(n),
        }
    }

    /// Number of Gaussians (the length of `means`; see [`GaussianParams::consistent`]).
    pub fn len(&self) -> usize {
        self.means.len()
    }

    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }

    /// All arrays have the same length.
    pub fn consistent(&self) -> bool {
        let n = self.means.len();
        self.log_scales.len() == n && self.rotations.len() == n && self.sh0.len() == n && self.opacity_logits.len() == n
    }

    /// Appends one Gaussian given its activated colour (rgb) and opacity in (0, 1).
    pub fn push(&mut self, mean: Vec3, log_scale: Vec3, rotation_wxyz: [f32; 4], rgb: Vec3, opacity: f32) {
        self.means.push(mean.to_array());
        self.log_scales.push(log_scale.to_array());
        self.rotations.push(rotation_wxyz);
        self.sh0.push(sh0_from_rgb(rgb).to_array());
        self.opacity_logits.push(logit(opacity));
    }

    /// Removes Gaussian `i`; the last one takes its place.
    pub fn swap_remove(&mut self, i: usize) {
        self.means.swap_remove(i);
        self.log_scales.swap_remove(i);
        self.rotations.swap_remove(i);
        self.sh0.swap_remove(i);
        self.opacity_logits.swap_remove(i);
    }

    /// The Gaussians listed in `indices`, in that order (e.g. a subset, or the kept ones after pruning).
    pub fn gather(&self, indices: &[u32]) -> Self {
        let pick = |i: &u32| *i as usize;
        Self {
            means: indices.iter().map(|i| self.means[pick(i)]).collect(),
            log_scales: indices.iter().map(|i| self.log_scales[pick(i)]).collect(),
            rotations: indices.iter().map(|i| self.rotations[pick(i)]).collect(),
            sh0: indices.iter().map(|i| self.sh0[pick(i)]).collect(),
            opacity_logits: indices.iter().map(|i| self.opacity_logits[pick(i)]).collect(),
        }
    }

    /// Appends all Gaussians of `other`.
    pub fn extend_from(&mut self, other: &GaussianParams) {
        self.means.extend_from_slice(&other.means);
        self.log_scales.extend_from_slice(&other.log_scales);
        self.rotations.extend_from_slice(&other.rotations);
        self.sh0.extend_from_slice(&other.sh0);
        self.opacity_logits.extend_from_slice(&other.opacity_logits);
    }
}

/// Values per Gaussian of the parameter groups mean, log-scale, rotation, sh0 and opacity.
pub const GROUP_WIDTHS: [usize; 5] = [3, 3, 4, 3, 1];

impl GaussianParams {
    /// The five parameter groups as flat slices, in the order of [`GROUP_WIDTHS`].
    pub fn groups(&self) -> [&[f32]; 5] {
        [
            self.means.as_flattened(),
            self.log_scales.as_flattened(),
            self.rotations.as_flattened(),
            self.sh0.as_flattened(),
            &self.opacity_logits,
        ]
    }

    /// The groups of [`Self::groups`], to change in place.
    pub fn groups_mut(&mut self) -> [&mut [f32]; 5] {
        [
            self.means.as_flattened_mut(),
            self.log_scales.as_flattened_mut(),
            self.rotations.as_flattened_mut(),
            self.sh0.as_flattened_mut(),
            &mut self.opacity_logits,
        ]
    }
}

/// Adam moments of every Gaussian (first and second, laid out like the gradients) and per-Gaussian step
/// counts for the bias correction, so a Gaussian added late is not treated as if optimized since the start.
/// The update itself is `dgsg_systems::optim::adam`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GaussianMoments {
    pub first: GaussianGrads,
    pub second: GaussianGrads,
    pub steps: Vec<u32>,
}

impl GaussianMoments {
    pub fn new(n: usize) -> Self {
        Self { first: GaussianGrads::zeros(n), second: GaussianGrads::zeros(n), steps: vec![0; n] }
    }

    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// State for `count` new Gaussians appended after the existing ones (densification).
    pub fn append_zeroed(&mut self, count: usize) {
        self.first.extend_zeroed(count);
        self.second.extend_zeroed(count);
        self.steps.extend(std::iter::repeat_n(0, count));
    }

    /// Keeps the state of the Gaussians listed in `old_from_new`, in that order (pruning, reordering).
    pub fn gather(&mut self, old_from_new: &[u32]) {
        self.first = self.first.gather(old_from_new);
        self.second = self.second.gather(old_from_new);
        self.steps = old_from_new.iter().map(|&i| self.steps[i as usize]).collect();
    }

    /// Removes Gaussian `i`'s state; the last one takes its place.
    pub fn swap_remove(&mut self, i: usize) {
        self.first.swap_remove(i);
        self.second.swap_remove(i);
        self.steps.swap_remove(i);
    }
}

/// ∂L/∂(Gaussian parameters), laid out like [`GaussianParams`]. Culled Gaussians have exactly zero gradients.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GaussianGrads {
    pub v_means: Vec<[f32; 3]>,
    pub v_log_scales: Vec<[f32; 3]>,
    /// With respect to the stored (unnormalized) `[w, x, y, z]`.
    pub v_rotations: Vec<[f32; 4]>,
    pub v_sh0: Vec<[f32; 3]>,
    pub v_opacity_logits: Vec<f32>,
}

impl GaussianGrads {
    /// Adds a loss's own gradients of the log-scales (one entry per Gaussian, or none) to the rasterizer's.
    pub fn add_log_scales(&mut self, v_log_scales: &[[f32; 3]]) {
        for (g, s) in self.v_log_scales.iter_mut().zip(v_log_scales) {
            for c in 0..3 {
                g[c] += s[c];
            }
        }
    }

    fn extend_zeroed(&mut self, count: usize) {
        self.v_means.extend(std::iter::repeat_n([0.0; 3], count));
        self.v_log_scales.extend(std::iter::repeat_n([0.0; 3], count));
        self.v_rotations.extend(std::iter::repeat_n([0.0; 4], count));
        self.v_sh0.extend(std::iter::repeat_n([0.0; 3], count));
        self.v_opacity_logits.extend(std::iter::repeat_n(0.0, count));
    }

    fn gather(&self, indices: &[u32]) -> Self {
        let pick = |i: &u32| *i as usize;
        Self {
            v_means: indices.iter().map(|i| self.v_means[pick(i)]).collect(),
            v_log_scales: indices.iter().map(|i| self.v_log_scales[pick(i)]).collect(),
            v_rotations: indices.iter().map(|i| self.v_rotations[pick(i)]).collect(),
            v_sh0: indices.iter().map(|i| self.v_sh0[pick(i)]).collect(),
            v_opacity_logits: indices.iter().map(|i| self.v_opacity_logits[pick(i)]).collect(),
        }
    }

    fn swap_remove(&mut self, i: usize) {
        self.v_means.swap_remove(i);
        self.v_log_scales.swap_remove(i);
        self.v_rotations.swap_remove(i);
        self.v_sh0.swap_remove(i);
        self.v_opacity_logits.swap_remove(i);
    }

    /// The five parameter groups as flat slices, in the order mean, log-scale, rotation, sh0, opacity, with
    /// the values per Gaussian of each ([`GROUP_WIDTHS`]).
    pub fn groups(&self) -> [&[f32]; 5] {
        [
            self.v_means.as_flattened(),
            self.v_log_scales.as_flattened(),
            self.v_rotations.as_flattened(),
            self.v_sh0.as_flattened(),
            &self.v_opacity_logits,
        ]
    }

    pub fn groups_mut(&mut self) -> [&mut [f32]; 5] {
        [
            self.v_means.as_flattened_mut(),
            self.v_log_scales.as_flattened_mut(),
            self.v_rotations.as_flattened_mut(),
            self.v_sh0.as_flattened_mut(),
            &mut self.v_opacity_logits,
        ]
    }

    pub fn zeros(n: usize) -> Self {
        Self {
            v_means: vec![[0.0; 3]; n],
            v_log_scales: vec![[0.0; 3]; n],
            v_rotations: vec![[0.0; 4]; n],
            v_sh0: vec![[0.0; 3]; n],
            v_opacity_logits: vec![0.0; n],
        }
    }

    pub fn len(&self) -> usize {
        self.v_means.len()
    }

    pub fn is_empty(&self) -> bool {
        self.v_means.is_empty()
    }
}

/// A pinhole camera: intrinsics (with the image size) and the camera-to-world pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SplatCamera {
    pub intrinsics: Intrinsics,
    pub world_from_camera: Affine3A,
}

/// The numerical constants of the rasterizer (the configuration's `[raster]`). The defaults are the reference
/// 3DGS values.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RasterSettings {
    /// Gaussians whose camera-space depth is below this are culled, metres.
    pub near: f32,
    /// Added to the diagonal of every 2D covariance, px²: a pixel-sized low-pass filter that keeps conics of
    /// sub-pixel Gaussians bounded.
    pub blur: f32,
    /// A Gaussian is skipped at pixels where its alpha is below this. Also sets each Gaussian's screen extent
    /// (the ellipse where opacity·G = alpha_min), so the image does not depend on the tiling.
    pub alpha_min: f32,
    /// Alpha is clamped to this so that transmittance stays invertible in the backward pass.
    pub alpha_max: f32,
    /// A pixel stops blending once its transmittance would fall below this.
    pub transmittance_min: f32,
    /// Screen-space tangent clamp of the EWA Jacobian, as a multiple of the field of view's half-tangent on
    /// each side: keeps the affine approximation sane for Gaussians far outside the frustum.
    pub frustum_clamp: f32,
    /// Beyond the reference (on by default): each Gaussian's depth at a pixel is its depth plane there
    /// (`dgsg_systems::splat::project`) instead of the depth of its mean over the whole footprint. With the
    /// paper's voxel-centre seeds it is best left off (docs/ARCHITECTURE.md).
    pub depth_planes: bool,
}

impl Default for RasterSettings {
    fn default() -> Self {
        Self {
            near: 0.01,
            blur: 0.3,
            alpha_min: 1.0 / 255.0,
            alpha_max: 0.99,
            transmittance_min: 1e-4,
            frustum_clamp: 1.3,
            depth_planes: true,
        }
    }
}

impl RasterSettings {
    /// Render options with these settings and a black background (the losses compare against images whose
    /// unobserved pixels carry no colour).
    pub fn options(&self) -> RenderOptions {
        RenderOptions { background: [0.0; 3], settings: *self }
    }
}

/// What to render besides the Gaussians.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenderOptions {
    /// Colour behind the Gaussians, composited with the final transmittance. Depth has background 0.
    pub background: [f32; 3],
    pub settings: RasterSettings,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self { background: [0.0; 3], settings: RasterSettings::default() }
    }
}

/// Row-major render images, `pixels[y * width + x]`.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct RenderOutput {
    pub width: u32,
    pub height: u32,
    /// C = Σ wᵢ cᵢ + T·background with wᵢ = αᵢ Tᵢ. Not clamped (see `dgsg_systems::splat`).
    pub color: Vec<[f32; 3]>,
    /// D = Σ wᵢ zᵢ(p): zᵢ(p) the camera-space depth of Gaussian i's mean, or with `depth_planes` of its plane
    /// at the pixel (see `dgsg_systems::splat::project`); not normalized by alpha.
    pub depth: Vec<f32>,
    /// 1 − T, T the final transmittance.
    pub alpha: Vec<f32>,
    /// Index (into the `GaussianParams` rendered) of the Gaussian with the largest weight wᵢ at each pixel,
    /// the front-most on ties; [`NO_GAUSSIAN`] where none contributed.
    pub dominant: Vec<u32>,
}

impl RenderOutput {
    /// Per-pixel label of the dominant Gaussian: `label_of_gaussian[dominant]`, or `no_label` where no Gaussian
    /// contributed or the dominant index is outside `label_of_gaussian`.
    pub fn label_image(&self, label_of_gaussian: &[u32], no_label: u32) -> Vec<u32> {
        self.dominant.iter().map(|&g| label_of_gaussian.get(g as usize).copied().unwrap_or(no_label)).collect()
    }

    /// The colour as 8-bit sRGB, clamped to [0, 1] first (the render is not clamped).
    pub fn color_u8(&self) -> Vec<[u8; 3]> {
        self.color.iter().map(|c| c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)).collect()
    }
}

/// ∂L/∂(render images), one entry per pixel, laid out like [`RenderOutput`].
#[derive(Clone, Debug, PartialEq, Default)]
pub struct ImageGrads {
    pub v_color: Vec<[f32; 3]>,
    pub v_depth: Vec<f32>,
    pub v_alpha: Vec<f32>,
}

impl ImageGrads {
    pub fn zeros(width: u32, height: u32) -> Self {
        let n = width as usize * height as usize;
        Self { v_color: vec![[0.0; 3]; n], v_depth: vec![0.0; n], v_alpha: vec![0.0; n] }
    }
}

/// The backward pass's result.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct SplatGrads {
    pub gaussians: GaussianGrads,
    /// ∂L/∂δ for `world_from_camera · exp(δ)`, δ = (ρx, ρy, ρz, φx, φy, φz) in the camera frame.
    pub v_pose: [f32; 6],
}

/// What a backend keeps from a forward pass for its backward pass (projected splats, tile lists, per-pixel
/// transmittance...). Opaque to callers; each backend downcasts its own type.
pub struct SavedForward(pub Box<dyn Any + Send + Sync>);

impl SavedForward {
    /// The saved state as the type `backend` made it, or `ForeignSavedState` when another backend made it.
    pub fn downcast<T: Any>(&self, backend: &str) -> Result<&T, SplatError> {
        self.0.downcast_ref::<T>().ok_or_else(|| SplatError::ForeignSavedState(backend.to_string()))
    }
}

impl std::fmt::Debug for SavedForward {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SavedForward(..)")
    }
}

/// A forward pass: its images and what its backward pass needs.
#[derive(Debug)]
pub struct Rendered {
    pub images: RenderOutput,
    pub saved: SavedForward,
}

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SplatError {
    #[error("splat: {what} has {got} entries, expected {expected}")]
    Length { what: &'static str, got: usize, expected: usize },
    #[error("splat: invalid intrinsics {0:?} (positive size and focal lengths, finite centre)")]
    Intrinsics(Intrinsics),
    #[error("splat: subset index {index} is out of range for {len} Gaussians")]
    SubsetIndex { index: u32, len: usize },
    #[error("splat: {0} tile intersections exceed the 2³² the backend indexes")]
    TooManyIntersections(usize),
    #[error("splat: invalid raster settings: {0}")]
    Settings(String),
    #[error("splat: the saved forward pass was made by another backend than {0}")]
    ForeignSavedState(String),
    /// A GPU backend's device failed (validation, out of memory, device lost) or its results could not be read.
    #[error("splat: GPU device: {0}")]
    Device(String),
    /// The backward pass was given a forward pass of a scene other than the one it was called with, or of the
    /// same scene changed since.
    #[error("splat: the saved forward pass is of another scene, or of this scene before it changed")]
    StaleSavedState,
}

/// The screen tiles a render must draw (row-major over the [`TILE_SIZE`] grid of the image): a loss that
/// counts only some pixels needs only the tiles its counted pixels can reach.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TileMask {
    pub tiles_x: u32,
    pub tiles_y: u32,
    pub needed: Vec<bool>,
}

impl TileMask {
    /// The tiles within `reach` pixels (along each axis) of a pixel `mask` sets, for a `width` × `height`
    /// image: `reach` is how far the loss looks around a counted pixel (the SSIM window's half-width).
    ///
    /// # Panics
    /// When `mask` does not hold `width · height` pixels.
    pub fn around(mask: &[bool], width: u32, height: u32, reach: u32) -> Self {
        assert_eq!(mask.len(), width as usize * height as usize, "mask size");
        let (tiles_x, tiles_y) = (width.div_ceil(TILE_SIZE), height.div_ceil(TILE_SIZE));
        let mut needed = vec![false; tiles_x as usize * tiles_y as usize];
        for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
            let (x, y) = (i as u32 % width, i as u32 / width);
            // Every tile the square of side 2·reach + 1 touches (more than 2 × 2 when reach ≥ TILE_SIZE).
            let (tx0, tx1) = (x.saturating_sub(reach) / TILE_SIZE, (x + reach).min(width - 1) / TILE_SIZE);
            let (ty0, ty1) = (y.saturating_sub(reach) / TILE_SIZE, (y + reach).min(height - 1) / TILE_SIZE);
            for ty in ty0..=ty1 {
                for tx in tx0..=tx1 {
                    needed[(ty * tiles_x + tx) as usize] = true;
                }
            }
        }
        Self { tiles_x, tiles_y, needed }
    }

    /// Share of the tiles needed.
    pub fn share(&self) -> f32 {
        self.needed.iter().filter(|n| **n).count() as f32 / self.needed.len().max(1) as f32
    }
}

/// A tile mask of the grid of `camera`'s image, as every backend requires.
pub fn check_tile_mask(tiles: &TileMask, camera: &SplatCamera) -> Result<(), SplatError> {
    let (w, h) = (camera.intrinsics.width, camera.intrinsics.height);
    let (tiles_x, tiles_y) = (w.div_ceil(TILE_SIZE), h.div_ceil(TILE_SIZE));
    let expected = tiles_x as usize * tiles_y as usize;
    if tiles.tiles_x != tiles_x || tiles.tiles_y != tiles_y || tiles.needed.len() != expected {
        return Err(SplatError::Length { what: "tile mask (tiles of the image)", got: tiles.needed.len(), expected });
    }
    Ok(())
}

/// Which Gaussians of a scene a render draws.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Subset<'a> {
    All,
    /// Rows of the scene; duplicates render once and the order does not matter.
    Rows(&'a [u32]),
    /// The Gaussians of one instance alone (its rendered mask, say).
    Instance(Entity),
}

impl<'a> Subset<'a> {
    /// The rows to draw, `None` for all of them.
    pub fn rows(self, scene: &'a SplatScene) -> Option<&'a [u32]> {
        match self {
            Subset::All => None,
            Subset::Rows(rows) => Some(rows),
            Subset::Instance(instance) => Some(scene.rows_of(instance)),
        }
    }
}

/// A differentiable Gaussian rasterizer working on the [`SplatScene`]. Implementations must be deterministic:
/// the same inputs give bit-identical images and gradients.
///
/// A backend may hold its own copy of the scene (a GPU backend keeps it in device buffers): [`prepare`]
/// brings that copy up to date, uploading only the rows changed since the generation it holds; the CPU
/// backend reads the scene's arrays directly and has nothing to prepare. `render` and `backward` are called
/// with the scene last prepared.
///
/// [`prepare`]: SplatBackend::prepare
pub trait SplatBackend: Send + Sync {
    fn name(&self) -> &str;

    /// Brings the backend's copy of `scene` up to date.
    fn prepare(&self, scene: &SplatScene) -> Result<(), SplatError> {
        let _ = scene;
        Ok(())
    }

    /// Renders the Gaussians of `subset`; only those are projected.
    fn render(
        &self,
        scene: &SplatScene,
        subset: Subset,
        camera: &SplatCamera,
        options: &RenderOptions,
    ) -> Result<Rendered, SplatError>;

    /// [`render`](SplatBackend::render) where only the tiles `tiles` marks matter: those come out exactly as
    /// `render` draws them, and a backend may leave the others empty (background colour, alpha 0, no
    /// Gaussian), so a backward pass through them gives zero gradient. For losses that count only part of
    /// the image (a revisit's refinement); the default draws everything. A mask of another grid size is an
    /// error.
    fn render_tiles(
        &self,
        scene: &SplatScene,
        subset: Subset,
        camera: &SplatCamera,
        options: &RenderOptions,
        tiles: &TileMask,
    ) -> Result<Rendered, SplatError> {
        check_tile_mask(tiles, camera)?;
        self.render(scene, subset, camera, options)
    }

    /// Gradients of a scalar loss given its gradients with respect to the images of `rendered`, which must
    /// come from this backend's `render` of the same scene; one entry per row of the scene.
    fn backward(
        &self,
        scene: &SplatScene,
        rendered: &Rendered,
        v_images: &ImageGrads,
    ) -> Result<SplatGrads, SplatError>;

    /// The per-Gaussian gradients of [`Self::backward`] where only the rows `frozen` does not mark are
    /// needed (a refinement that moves part of the map): theirs must equal `backward`'s bit for bit; a frozen
    /// row's may be left zero, and a backend may skip its work (the CPU's does). No pose gradient. The
    /// default computes every row's. A `frozen` of another length than the scene is an error.
    fn backward_free(
        &self,
        scene: &SplatScene,
        rendered: &Rendered,
        v_images: &ImageGrads,
        frozen: &[bool],
    ) -> Result<GaussianGrads, SplatError> {
        if frozen.len() != scene.len() {
            return Err(SplatError::Length { what: "frozen", got: frozen.len(), expected: scene.len() });
        }
        Ok(self.backward(scene, rendered, v_images)?.gaussians)
    }

    /// The camera-pose gradient alone (`SplatGrads::v_pose`), for refining a pose against a frozen map. A
    /// backend should skip the per-Gaussian gradients; the default computes them and keeps only the pose's.
    fn backward_pose(
        &self,
        scene: &SplatScene,
        rendered: &Rendered,
        v_images: &ImageGrads,
    ) -> Result<[f32; 6], SplatError> {
        Ok(self.backward(scene, rendered, v_images)?.v_pose)
    }

    /// Alpha (1 − T) of the subset alone: an instance's rendered mask.
    fn render_alpha(
        &self,
        scene: &SplatScene,
        subset: Subset,
        camera: &SplatCamera,
        options: &RenderOptions,
    ) -> Result<Vec<f32>, SplatError> {
        Ok(self.render(scene, subset, camera, options)?.images.alpha)
    }

    /// Per-pixel label (`label_of_row[row]`, e.g. an instance id) of the Gaussian with the largest weight wᵢ
    /// at that pixel; `no_label` where none contributed.
    fn render_labels(
        &self,
        scene: &SplatScene,
        label_of_row: &[u32],
        no_label: u32,
        camera: &SplatCamera,
        options: &RenderOptions,
    ) -> Result<Vec<u32>, SplatError> {
        if label_of_row.len() != scene.len() {
            return Err(SplatError::Length { what: "label_of_row", got: label_of_row.len(), expected: scene.len() });
        }
        Ok(self.render(scene, Subset::All, camera, options)?.images.label_image(label_of_row, no_label))
    }

    /// The backend's own backward-and-Adam step, when it has one; `None` (the default) has the caller read
    /// the gradients back and run Adam on the host.
    fn device_adam(&self) -> Option<&dyn DeviceAdam> {
        None
    }
}

/// Backward and one Adam step where the backend keeps its copy of the scene: the per-Gaussian gradients never
/// leave the device and the optimizer's moments stay resident beside the parameters (uploaded, like the
/// parameters, only for the rows changed since the generation the backend holds).
///
/// The contract is the host path's, to rounding: the gradients of `rendered` plus `v_log_scales` (the loss's
/// own gradient of the log-scales, one entry per row, or empty for none), then
/// `dgsg_systems::optim::adam::step` with `optim` and `frozen` on the scene's parameters and moments, written
/// back into `scene`, and the rows that moved stamped with [`SplatScene::mark_changed`] in ascending order.
/// Returns those rows. On an error the scene is unchanged.
pub trait DeviceAdam: Send + Sync {
    fn backward_adam(
        &self,
        scene: &mut SplatScene,
        rendered: &Rendered,
        v_images: &ImageGrads,
        v_log_scales: &[[f32; 3]],
        optim: &OptimConfig,
        frozen: Option<&[bool]>,
    ) -> Result<Vec<u32>, SplatError>;
}
