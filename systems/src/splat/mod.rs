//! The differentiable Gaussian rasterizer, CPU reference backend ([`CpuSplat`]).
//!
//! Stages, each a module testable alone (the GPU backend keeps the same boundaries):
//! 1. [`project`]: cull, EWA 2D covariance → conic, depth, colour, opacity, pixel rectangle;
//! 2. [`sort::depth`]: front-to-back order;
//! 3. [`sort::tiles::tile_intersections`]: (tile, Gaussian) pairs in depth order;
//! 4. [`sort::tiles::sort_by_tile`]: stable sort by tile, so each tile's list stays depth-ordered;
//! 5. [`sort::tiles::tile_ranges`]: each tile's slice of the sorted list;
//! 6. [`rasterize`]: blend 16×16 tiles front to back, in parallel, in SIMD rows;
//!
//! and backward: [`rasterize_backward`] (per-intersection 2D gradients, per tile) → [`project_backward`]
//! (per-Gaussian sum in a fixed order, chain to parameters, camera gradient) → [`camera::pose_gradient`].
//! [`reference`] holds a plain per-pixel renderer the tiled one is compared against.
//!
//! Decisions that hold throughout:
//! - colours are not clamped (`project::Splat2d::color`), so images may leave [0, 1] slightly; clamp for display;
//! - a Gaussian's screen extent is where its alpha can reach `alpha_min`, so images do not depend on tiling;
//! - the pose gradient follows `camera`'s convention: `world_from_camera ← world_from_camera · exp(δ)`;
//! - a Gaussian's pixel rectangle is its support: the kernels never let it touch a pixel outside, whatever
//!   the lane width of the vectors that cover it;
//! - everything is deterministic: fixed chunking and ordered reductions, so repeated renders are bit-identical
//!   whatever the thread count, and whatever the SIMD level ([`lanes`]: portable, SSE2, AVX2, AVX-512F, the
//!   widest chosen at run time) — every lane computes the scalar IEEE operations in the scalar order;
//! - gradients accumulate without atomics: each tile writes its own slice of a per-intersection buffer, and
//!   each Gaussian then sums its own intersections.

pub mod camera;
pub mod fast_exp;
pub mod lanes;
pub mod project;
pub mod project_backward;
pub mod rasterize;
pub mod rasterize_backward;
pub mod reference;
pub mod sort;
pub mod workspace;

use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{
    GaussianGrads, GaussianParams, ImageGrads, NO_GAUSSIAN, RasterSettings, RenderOptions, RenderOutput, Rendered,
    SavedForward, SplatBackend, SplatCamera, SplatError, SplatGrads, Subset, TileMask, check_tile_mask,
};

use camera::CameraModel;
pub use lanes::SimdLevel;
use project::Projected;
use project_backward::IsectLookup;
use sort::tiles::{Intersections, TileGrid, TileSorted};

/// The CPU (rayon) backend.
#[derive(Clone, Copy, Debug, Default)]
pub struct CpuSplat;

/// Work counts of one forward pass.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RenderStats {
    /// Gaussians that survived culling.
    pub visible: usize,
    /// (tile, Gaussian) pairs.
    pub intersections: usize,
    /// Gaussian–pixel pairs the forward kernel evaluated (footprint pixels in rows not yet saturated).
    pub evaluations: u64,
}

/// What the CPU forward pass keeps for its backward pass. Its buffers go back to the backend's pool
/// ([`workspace`]) when it is dropped.
#[derive(Clone, Debug)]
pub struct CpuForward {
    pub camera: SplatCamera,
    pub options: RenderOptions,
    pub model: CameraModel,
    pub grid: TileGrid,
    pub gaussian_count: usize,
    pub projected: Projected,
    pub rank_of_compact: Vec<u32>,
    /// Per depth rank, its range of intersections in emission order.
    pub isect_offsets: Vec<usize>,
    pub sorted: TileSorted,
    pub ranges: Vec<[u32; 2]>,
    pub final_transmittance: Vec<f32>,
    pub contrib_end: Vec<u32>,
    pub stats: RenderStats,
    pub simd: SimdLevel,
    /// The forward pass's scratch buffers, kept to return them to the pool with the rest.
    spare: Spare,
}

/// The buffers of a [`workspace::Workspace`] that the saved state does not read.
#[derive(Clone, Debug, Default)]
struct Spare {
    chunks: Vec<Projected>,
    candidates: Vec<u32>,
    depth_keys: Vec<u64>,
    compact_from_rank: Vec<u32>,
    tiles_by_rank: Vec<[u32; 4]>,
    isect_tiles: Vec<u32>,
    isect_compact: Vec<u32>,
    tile_cursor: Vec<u32>,
}

impl Drop for CpuForward {
    fn drop(&mut self) {
        let spare = std::mem::take(&mut self.spare);
        workspace::give(workspace::Workspace {
            chunks: spare.chunks,
            projected: std::mem::take(&mut self.projected),
            candidates: spare.candidates,
            depth_keys: spare.depth_keys,
            compact_from_rank: spare.compact_from_rank,
            rank_of_compact: std::mem::take(&mut self.rank_of_compact),
            tiles_by_rank: spare.tiles_by_rank,
            isects: Intersections {
                tile_of_isect: spare.isect_tiles,
                compact_of_isect: spare.isect_compact,
                offsets: std::mem::take(&mut self.isect_offsets),
            },
            tile_cursor: spare.tile_cursor,
            sorted: std::mem::take(&mut self.sorted),
            ranges: std::mem::take(&mut self.ranges),
        });
    }
}

/// Raster settings every backend refuses the same way.
pub fn check_settings(s: &RasterSettings) -> Result<(), SplatError> {
    let ok = s.near > 0.0
        && s.blur >= 0.0
        && s.alpha_min > 0.0
        && s.alpha_min <= s.alpha_max
        && s.alpha_max < 1.0
        && s.transmittance_min >= 0.0
        && s.frustum_clamp > 0.0
        && [s.near, s.blur, s.alpha_min, s.alpha_max, s.transmittance_min, s.frustum_clamp]
            .iter()
            .all(|v| v.is_finite());
    // alpha_max < 1 keeps T / (1 − α) finite in the backward pass; alpha_min > 0 keeps footprints finite.
    if ok {
        Ok(())
    } else {
        Err(SplatError::Settings(format!(
            "{s:?}: need near > 0, blur ≥ 0, 0 < alpha_min ≤ alpha_max < 1, transmittance_min ≥ 0, frustum_clamp > 0"
        )))
    }
}

/// Parameter arrays of equal length, as every backend requires.
pub fn check_params(params: &GaussianParams) -> Result<(), SplatError> {
    let n = params.len();
    let lengths = [
        ("log_scales", params.log_scales.len()),
        ("rotations", params.rotations.len()),
        ("sh0", params.sh0.len()),
        ("opacity_logits", params.opacity_logits.len()),
    ];
    for (what, got) in lengths {
        if got != n {
            return Err(SplatError::Length { what, got, expected: n });
        }
    }
    Ok(())
}

/// What every backend checks before a forward pass: equal parameter arrays, valid settings and intrinsics.
pub fn check_forward_inputs(
    params: &GaussianParams,
    camera: &SplatCamera,
    options: &RenderOptions,
) -> Result<(), SplatError> {
    check_params(params)?;
    check_settings(&options.settings)?;
    if !camera.intrinsics.is_valid() {
        return Err(SplatError::Intrinsics(camera.intrinsics));
    }
    Ok(())
}

/// A subset's rows as every backend draws them: sorted and unique, so the candidate order is ascending row
/// order (depth ties break by it, and the CPU's backward pass relies on it) and a row listed twice renders
/// once; a row past the `len` rows of the scene is an error.
pub fn subset_candidates_into(list: &[u32], len: usize, out: &mut Vec<u32>) -> Result<(), SplatError> {
    out.clear();
    out.extend_from_slice(list);
    out.sort_unstable();
    out.dedup();
    match out.last() {
        Some(&last) if last as usize >= len => Err(SplatError::SubsetIndex { index: last, len }),
        _ => Ok(()),
    }
}

/// The forward pass: images, and the state its backward pass needs. Uses the widest SIMD this machine has.
pub fn forward(
    params: &GaussianParams,
    subset: Option<&[u32]>,
    camera: &SplatCamera,
    options: &RenderOptions,
) -> Result<(RenderOutput, CpuForward), SplatError> {
    forward_with(params, subset, camera, options, SimdLevel::detect())
}

/// [`forward`] with a chosen instruction set (its backward pass uses the same). Every level gives
/// bit-identical results; an unavailable level falls back to portable lanes.
pub fn forward_with(
    params: &GaussianParams,
    subset: Option<&[u32]>,
    camera: &SplatCamera,
    options: &RenderOptions,
    simd: SimdLevel,
) -> Result<(RenderOutput, CpuForward), SplatError> {
    forward_tiles_with(params, subset, camera, options, None, simd)
}

/// [`forward`] drawing only the tiles `tiles` marks (all with `None`): the others keep the empty tile's
/// images (background, T = 1, no contributor) and an empty intersection range, so the backward pass has
/// nothing to do there. A drawn tile is bit-identical to the full render's, since a tile reads only its own
/// intersections.
pub fn forward_tiles_with(
    params: &GaussianParams,
    subset: Option<&[u32]>,
    camera: &SplatCamera,
    options: &RenderOptions,
    tiles: Option<&TileMask>,
    simd: SimdLevel,
) -> Result<(RenderOutput, CpuForward), SplatError> {
    check_forward_inputs(params, camera, options)?;
    if let Some(tiles) = tiles {
        check_tile_mask(tiles, camera)?;
    }
    let workspace::Workspace {
        mut chunks,
        mut projected,
        mut candidates,
        mut depth_keys,
        mut compact_from_rank,
        mut rank_of_compact,
        mut tiles_by_rank,
        mut isects,
        mut tile_cursor,
        mut sorted,
        mut ranges,
    } = workspace::take();
    if let Some(list) = subset {
        subset_candidates_into(list, params.len(), &mut candidates)?;
    }
    let settings = &options.settings;
    let model = CameraModel::new(camera, settings);
    let grid = TileGrid::new(camera.intrinsics.width, camera.intrinsics.height);

    project::project_into(params, subset.map(|_| &candidates[..]), &model, settings, &mut chunks, &mut projected);
    sort::depth::depth_order_into(&projected.depth, &mut depth_keys, &mut compact_from_rank);
    sort::depth::invert_order_into(&compact_from_rank, &mut rank_of_compact);
    sort::tiles::tile_intersections_into(
        |c| projected.rect[c],
        &compact_from_rank,
        &grid,
        &mut tiles_by_rank,
        &mut isects,
    );
    // Positions in the sorted list are u32 (half the memory of usize, for lists of millions).
    if isects.tile_of_isect.len() > u32::MAX as usize {
        return Err(SplatError::TooManyIntersections(isects.tile_of_isect.len()));
    }
    sort::tiles::sort_by_tile_into(&isects, grid.count(), &mut tile_cursor, &mut sorted);
    sort::tiles::tile_ranges_into(&sorted.tile_of_isect, grid.count(), &mut ranges);
    if let Some(tiles) = tiles {
        // The skipped tiles' intersections stay in the sorted list (their gradients stay zero), unread.
        for (range, _) in ranges.iter_mut().zip(&tiles.needed).filter(|(_, needed)| !**needed) {
            range[1] = range[0];
        }
    }
    let mut images = rasterize::rasterize(&projected, &sorted, &ranges, &grid, options.background, settings, simd);

    let dominant = images
        .dominant
        .iter()
        .map(|&c| if c == NO_GAUSSIAN { NO_GAUSSIAN } else { projected.global_from_compact[c as usize] })
        .collect();
    let output = RenderOutput {
        width: grid.width,
        height: grid.height,
        color: std::mem::take(&mut images.color),
        depth: std::mem::take(&mut images.depth),
        alpha: images.final_transmittance.iter().map(|t| 1.0 - t).collect(),
        dominant,
    };
    let stats = RenderStats {
        visible: projected.len(),
        intersections: sorted.compact_of_isect.len(),
        evaluations: images.evaluations,
    };
    let Intersections { tile_of_isect: isect_tiles, compact_of_isect: isect_compact, offsets: isect_offsets } = isects;
    let saved = CpuForward {
        camera: *camera,
        options: *options,
        model,
        grid,
        gaussian_count: params.len(),
        projected,
        rank_of_compact,
        isect_offsets,
        sorted,
        ranges,
        final_transmittance: images.final_transmittance,
        contrib_end: images.contrib_end,
        stats,
        simd,
        spare: Spare {
            chunks,
            candidates,
            depth_keys,
            compact_from_rank,
            tiles_by_rank,
            isect_tiles,
            isect_compact,
            tile_cursor,
        },
    };
    Ok((output, saved))
}

/// Image gradients with one entry per pixel of the forward pass's `pixels`, as every backend requires.
pub fn check_image_grads(v_images: &ImageGrads, pixels: usize) -> Result<(), SplatError> {
    for (what, got) in
        [("v_color", v_images.v_color.len()), ("v_depth", v_images.v_depth.len()), ("v_alpha", v_images.v_alpha.len())]
    {
        if got != pixels {
            return Err(SplatError::Length { what, got, expected: pixels });
        }
    }
    Ok(())
}

/// What both backward passes check and compute first: the per-intersection 2D gradients.
fn isect_backward(
    params: &GaussianParams,
    saved: &CpuForward,
    v_images: &ImageGrads,
    wanted: Option<&[bool]>,
) -> Result<Vec<rasterize_backward::IsectGrad>, SplatError> {
    check_params(params)?;
    if params.len() != saved.gaussian_count {
        return Err(SplatError::Length {
            what: "Gaussians (vs the forward pass)",
            got: params.len(),
            expected: saved.gaussian_count,
        });
    }
    check_image_grads(v_images, saved.grid.width as usize * saved.grid.height as usize)?;
    Ok(rasterize_backward::rasterize_backward(
        &saved.projected,
        &saved.sorted,
        &saved.ranges,
        &saved.grid,
        &saved.final_transmittance,
        &saved.contrib_end,
        v_images,
        saved.options.background,
        &saved.options.settings,
        saved.simd,
        wanted,
    ))
}

/// The backward pass of [`forward`] for the same `params`.
pub fn backward(params: &GaussianParams, saved: &CpuForward, v_images: &ImageGrads) -> Result<SplatGrads, SplatError> {
    let isect_grads = isect_backward(params, saved, v_images, None)?;
    let settings = &saved.options.settings;
    let lookup = IsectLookup {
        rank_of_compact: &saved.rank_of_compact,
        offsets: &saved.isect_offsets,
        sorted_from_unsorted: &saved.sorted.sorted_from_unsorted,
        isect_grads: &isect_grads,
    };
    let (gaussians, camera_grad) =
        project_backward::project_backward(params, &saved.model, settings, &saved.projected, &lookup, None);
    workspace::give_isect_grads(isect_grads);
    let v_pose = camera::pose_gradient(&camera_grad, &saved.model);
    Ok(SplatGrads { gaussians, v_pose })
}

/// The parameter gradients of [`backward`] for the rows `frozen` does not mark, bit-identical to its; the
/// frozen rows' are zero and not computed (neither their share of the tile kernel's sums nor their chain to
/// the parameters). A refinement with most of the map frozen then pays the backward pass of its free part,
/// and the walk through the frozen Gaussians that the state behind the free ones needs.
pub fn backward_free(
    params: &GaussianParams,
    saved: &CpuForward,
    v_images: &ImageGrads,
    frozen: &[bool],
) -> Result<GaussianGrads, SplatError> {
    if frozen.len() != params.len() {
        return Err(SplatError::Length { what: "frozen", got: frozen.len(), expected: params.len() });
    }
    let projected = &saved.projected;
    // A row past `frozen` (a forward pass of another scene, which `isect_backward` refuses) is not wanted.
    let wanted_compact: Vec<bool> =
        projected.global_from_compact.iter().map(|&g| frozen.get(g as usize).is_some_and(|f| !f)).collect();
    let isect_grads = isect_backward(params, saved, v_images, Some(&wanted_compact))?;
    let mut wanted_by_rank = vec![false; wanted_compact.len()];
    for (&rank, &wanted) in saved.rank_of_compact.iter().zip(&wanted_compact) {
        wanted_by_rank[rank as usize] = wanted;
    }
    let lookup = IsectLookup {
        rank_of_compact: &saved.rank_of_compact,
        offsets: &saved.isect_offsets,
        sorted_from_unsorted: &saved.sorted.sorted_from_unsorted,
        isect_grads: &isect_grads,
    };
    let (gaussians, _) = project_backward::project_backward(
        params,
        &saved.model,
        &saved.options.settings,
        projected,
        &lookup,
        Some(&wanted_by_rank),
    );
    workspace::give_isect_grads(isect_grads);
    Ok(gaussians)
}

/// The camera-pose gradient alone of [`forward`]'s images: equal to [`backward`]'s `v_pose`, without the
/// per-Gaussian gradients (pose refinement against a frozen map).
pub fn backward_pose(
    params: &GaussianParams,
    saved: &CpuForward,
    v_images: &ImageGrads,
) -> Result<[f32; 6], SplatError> {
    let isect_grads = isect_backward(params, saved, v_images, None)?;
    let lookup = IsectLookup {
        rank_of_compact: &saved.rank_of_compact,
        offsets: &saved.isect_offsets,
        sorted_from_unsorted: &saved.sorted.sorted_from_unsorted,
        isect_grads: &isect_grads,
    };
    let camera_grad = project_backward::project_backward_pose(
        params,
        &saved.model,
        &saved.options.settings,
        &saved.projected,
        &lookup,
    );
    workspace::give_isect_grads(isect_grads);
    Ok(camera::pose_gradient(&camera_grad, &saved.model))
}

/// [`SplatBackend::render`] and [`SplatBackend::render_tiles`] of [`CpuSplat`]: the forward pass, its
/// saved state boxed for the backward.
fn render_cpu(
    scene: &SplatScene,
    subset: Subset,
    camera: &SplatCamera,
    options: &RenderOptions,
    tiles: Option<&TileMask>,
) -> Result<Rendered, SplatError> {
    let rows = subset.rows(scene);
    let (images, saved) = forward_tiles_with(scene.params(), rows, camera, options, tiles, SimdLevel::detect())?;
    Ok(Rendered { images, saved: SavedForward(Box::new(saved)) })
}

impl SplatBackend for CpuSplat {
    fn name(&self) -> &str {
        "cpu"
    }

    fn render(
        &self,
        scene: &SplatScene,
        subset: Subset,
        camera: &SplatCamera,
        options: &RenderOptions,
    ) -> Result<Rendered, SplatError> {
        render_cpu(scene, subset, camera, options, None)
    }

    fn render_tiles(
        &self,
        scene: &SplatScene,
        subset: Subset,
        camera: &SplatCamera,
        options: &RenderOptions,
        tiles: &TileMask,
    ) -> Result<Rendered, SplatError> {
        render_cpu(scene, subset, camera, options, Some(tiles))
    }

    fn backward(
        &self,
        scene: &SplatScene,
        rendered: &Rendered,
        v_images: &ImageGrads,
    ) -> Result<SplatGrads, SplatError> {
        backward(scene.params(), rendered.saved.downcast::<CpuForward>(self.name())?, v_images)
    }

    fn backward_pose(
        &self,
        scene: &SplatScene,
        rendered: &Rendered,
        v_images: &ImageGrads,
    ) -> Result<[f32; 6], SplatError> {
        backward_pose(scene.params(), rendered.saved.downcast::<CpuForward>(self.name())?, v_images)
    }

    fn backward_free(
        &self,
        scene: &SplatScene,
        rendered: &Rendered,
        v_images: &ImageGrads,
        frozen: &[bool],
    ) -> Result<GaussianGrads, SplatError> {
        backward_free(scene.params(), rendered.saved.downcast::<CpuForward>(self.name())?, v_images, frozen)
    }
}
