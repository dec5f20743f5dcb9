//! Stage 6, rasterize: front-to-back alpha blending of each 16×16 tile's depth-ordered Gaussians.
//!
//! For pixel p inside the pixel rectangle of Gaussian i (its support) and the Gaussians of its tile in depth
//! order: αᵢ = min(alpha_max, oᵢ·exp(powerᵢ(p))), skipped when αᵢ < alpha_min; Tᵢ = Π_{j<i} (1 − αⱼ);
//! blending stops before the Gaussian that would take T below transmittance_min (that Gaussian does not
//! contribute, as in the reference). wᵢ = αᵢTᵢ; C = Σ wᵢcᵢ + T·background, D = Σ wᵢzᵢ(p), alpha = 1 − T, with
//! zᵢ(p) = zᵢ + sᵢ·(p − xyᵢ) the Gaussian's depth plane at the pixel (see `project`).
//!
//! The kernel walks Gaussian by Gaussian over the rows of the tile its rectangle covers, with the per-pixel
//! state in arrays and each row cut into vectors of [`Lanes`]: every pixel still sees its Gaussians in the
//! same order, a Gaussian costs only the vectors it touches, and a tile whose pixels have all saturated stops
//! early. Tiles are independent rayon tasks.

// Index loops on purpose: the row and lane indices address several per-pixel arrays at once.
#![allow(clippy::needless_range_loop)]

use dgsg_components::splat::{NO_GAUSSIAN, RasterSettings, TILE_SIZE};
use rayon::prelude::*;

use super::fast_exp::{exp_nonpositive, exp_nonpositive_lanes};
use super::lanes::{LaneInt, LaneKernel, LaneMask, Lanes, SimdLevel};
use super::project::{Projected, Splat2d};
use super::sort::tiles::{TileGrid, TileSorted};

pub(crate) const T: usize = TILE_SIZE as usize;
pub(crate) const TILE_PIXELS: usize = T * T;

/// The per-row factors of the Gaussian's power, shared by forward, backward and the reference renderer so that
/// all three compute bit-identical alphas: power = (−½a·dx − b·dy)·dx − ½c·dy².
#[derive(Clone, Copy, Debug)]
pub(crate) struct RowPower {
    half_neg_a: f32,
    b_dy: f32,
    c_term: f32,
}

impl RowPower {
    #[inline(always)]
    pub(crate) fn new(conic: [f32; 3], dy: f32) -> Self {
        Self { half_neg_a: -0.5 * conic[0], b_dy: conic[1] * dy, c_term: -0.5 * conic[2] * dy * dy }
    }

    #[inline(always)]
    pub(crate) fn at(&self, dx: f32) -> f32 {
        (self.half_neg_a * dx - self.b_dy) * dx + self.c_term
    }

    /// [`RowPower::at`] on a vector of pixels: the same operations, lane by lane.
    #[inline(always)]
    pub(crate) fn at_lanes<L: Lanes>(&self, dx: L) -> L {
        (L::splat(self.half_neg_a) * dx - L::splat(self.b_dy)) * dx + L::splat(self.c_term)
    }
}

/// A Gaussian's depth plane along one row, shared like [`RowPower`]: z(p) = (z + s_y·dy) + s_x·dx, in that
/// order in every kernel.
#[derive(Clone, Copy, Debug)]
pub(crate) struct RowDepth {
    at_column_of_mean: f32,
    slope_x: f32,
}

impl RowDepth {
    #[inline(always)]
    pub(crate) fn new(depth: f32, slope: [f32; 2], dy: f32) -> Self {
        Self { at_column_of_mean: depth + slope[1] * dy, slope_x: slope[0] }
    }

    #[inline(always)]
    pub(crate) fn at(&self, dx: f32) -> f32 {
        self.at_column_of_mean + self.slope_x * dx
    }

    #[inline(always)]
    pub(crate) fn at_lanes<L: Lanes>(&self, dx: L) -> L {
        L::splat(self.at_column_of_mean) + L::splat(self.slope_x) * dx
    }
}

/// One Gaussian's alpha at a pixel before the alpha_min test: (G = exp(power), α = min(alpha_max, o·G)).
#[inline(always)]
pub(crate) fn gaussian_alpha(power: f32, opacity: f32, alpha_max: f32) -> (f32, f32) {
    let g = exp_nonpositive(power);
    (g, (opacity * g).min(alpha_max))
}

/// [`gaussian_alpha`] on a vector.
#[inline(always)]
pub(crate) fn gaussian_alpha_lanes<L: Lanes>(power: L, opacity: L, alpha_max: L) -> (L, L) {
    let g = exp_nonpositive_lanes(power);
    (g, (opacity * g).min(alpha_max))
}

/// Rows [r0, r1) of a tile at pixel row `oy` that a pixel rectangle covers.
#[inline(always)]
pub(crate) fn rows_in_tile(rect: [u32; 4], oy: u32) -> (usize, usize) {
    let r0 = rect[1].max(oy) - oy;
    let r1 = rect[3].min(oy + TILE_SIZE).saturating_sub(oy);
    (r0 as usize, r1.max(r0) as usize)
}

/// Vectors [j0, j1) of `n` lanes of a tile row at pixel column `ox` that a pixel rectangle covers.
#[inline(always)]
pub(crate) fn vectors_in_tile(rect: [u32; 4], ox: u32, n: usize) -> (usize, usize) {
    let x0 = rect[0].max(ox) - ox;
    let x1 = rect[2].min(ox + TILE_SIZE).saturating_sub(ox);
    let j0 = x0 as usize / n;
    let j1 = (x1 as usize).div_ceil(n);
    (j0, j1.max(j0))
}

/// Per-tile constants of the columns: pixel-centre x (`ox + l + 0.5`) and pixel index x (`ox + l`) as f32.
#[inline(always)]
pub(crate) fn tile_columns(ox: u32) -> ([f32; T], [f32; T]) {
    (std::array::from_fn(|l| (ox + l as u32) as f32 + 0.5), std::array::from_fn(|l| (ox + l as u32) as f32))
}

/// Lanes whose column lies in the rectangle's [x0, x1): the support is the rectangle, whatever the width of
/// the vectors that happen to cover it, so every lane width computes the same image.
#[inline(always)]
pub(crate) fn inside_columns<L: Lanes>(columns: L, rect: [u32; 4]) -> L::Mask {
    columns.ge(L::splat(rect[0] as f32)).and(columns.lt(L::splat(rect[2] as f32)))
}

/// What the forward pass produces: the images, and what the backward pass needs (final transmittance and the
/// end of each pixel's contributing list).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ForwardImages {
    pub color: Vec<[f32; 3]>,
    pub depth: Vec<f32>,
    pub final_transmittance: Vec<f32>,
    /// 1 + the position, within the pixel's tile list, of the last Gaussian that contributed (0: none).
    pub contrib_end: Vec<u32>,
    /// Compact index of the Gaussian with the largest wᵢ, or NO_GAUSSIAN.
    pub dominant: Vec<u32>,
    /// Gaussian–pixel pairs the forward kernel evaluated: pixels of each footprint rectangle in rows not yet
    /// saturated (lanes outside a footprint that a vector also covers are not counted, so the figure does not
    /// depend on the lane width), for throughput figures.
    pub evaluations: u64,
}

/// Tile-list entries gathered at a time. A tile's list visits Gaussians in random compact order; reading each
/// record just before its use stalls on a cache miss, so a block of records is gathered first (the reads are
/// independent and overlap) and the kernel then streams through it. Blocks, not the whole list, so
/// a tile that saturates early does not gather what it will never read.
pub(crate) const GATHER_BLOCK: usize = 128;

#[inline]
pub(crate) fn gather_splats(projected: &Projected, list: &[u32], out: &mut Vec<Splat2d>) {
    out.clear();
    out.extend(list.iter().map(|&c| projected.splats[c as usize]));
}

/// A tile's per-pixel state, row-major (`r * 16 + l`).
struct TileOut {
    color: [[f32; TILE_PIXELS]; 3],
    depth: [f32; TILE_PIXELS],
    transmittance: [f32; TILE_PIXELS],
    contrib_end: [u32; TILE_PIXELS],
    dominant: [u32; TILE_PIXELS],
    evaluations: u64,
}

/// Blends every tile with the lanes of `simd`. `ranges[tile]` indexes `sorted.compact_of_isect`.
pub fn rasterize(
    projected: &Projected,
    sorted: &TileSorted,
    ranges: &[[u32; 2]],
    grid: &TileGrid,
    background: [f32; 3],
    settings: &RasterSettings,
    simd: SimdLevel,
) -> ForwardImages {
    // A tile no Gaussian touches keeps the initial images below (background, T = 1, no contributor), exactly
    // what blending nothing gives (0 + 1·background), so it is not blended at all: a subset render (an
    // instance's mask) touches few tiles.
    let tiles: Vec<Option<Box<TileOut>>> = (0..grid.count())
        .into_par_iter()
        .map(|tile| {
            let range = ranges[tile];
            let list = &sorted.compact_of_isect[range[0] as usize..range[1] as usize];
            // Dispatched per tile: the kernel must be compiled inside the function that enables the lanes'
            // instruction set, and a rayon closure would not inherit it.
            (!list.is_empty()).then(|| simd.dispatch(ForwardTile { projected, list, grid, tile, settings }))
        })
        .collect();

    let n = grid.width as usize * grid.height as usize;
    let mut out = ForwardImages {
        color: vec![background; n],
        depth: vec![0.0; n],
        final_transmittance: vec![1.0; n],
        contrib_end: vec![0; n],
        dominant: vec![NO_GAUSSIAN; n],
        evaluations: 0,
    };
    for (tile, t) in tiles.iter().enumerate() {
        let Some(t) = t else { continue };
        let [ox, oy] = grid.origin(tile);
        out.evaluations += t.evaluations;
        for r in 0..T {
            let y = oy as usize + r;
            if y >= grid.height as usize {
                break;
            }
            for l in 0..T {
                let x = ox as usize + l;
                if x >= grid.width as usize {
                    break;
                }
                let p = y * grid.width as usize + x;
                let q = r * T + l;
                let tr = t.transmittance[q];
                out.color[p] = [0, 1, 2].map(|ch| t.color[ch][q] + tr * background[ch]);
                out.depth[p] = t.depth[q];
                out.final_transmittance[p] = tr;
                out.contrib_end[p] = t.contrib_end[q];
                out.dominant[p] = t.dominant[q];
            }
        }
    }
    out
}

struct ForwardTile<'a> {
    projected: &'a Projected,
    list: &'a [u32],
    grid: &'a TileGrid,
    tile: usize,
    settings: &'a RasterSettings,
}

impl LaneKernel for ForwardTile<'_> {
    type Output = Box<TileOut>;

    #[inline(always)]
    fn run<L: Lanes>(self) -> Box<TileOut> {
        rasterize_tile::<L>(self.projected, self.list, self.grid, self.tile, self.settings)
    }
}

#[inline(always)]
fn rasterize_tile<L: Lanes>(
    projected: &Projected,
    list: &[u32],
    grid: &TileGrid,
    tile: usize,
    settings: &RasterSettings,
) -> Box<TileOut> {
    let mut out = Box::new(TileOut {
        color: [[0.0; TILE_PIXELS]; 3],
        depth: [0.0; TILE_PIXELS],
        transmittance: [1.0; TILE_PIXELS],
        contrib_end: [0; TILE_PIXELS],
        dominant: [NO_GAUSSIAN; TILE_PIXELS],
        evaluations: 0,
    });
    let o = &mut *out;
    let n = L::N;
    let [ox, oy] = grid.origin(tile);
    let (centres, columns) = tile_columns(ox);
    // Lane masks of pixels that stopped blending; pixels beyond the image edge in partial tiles start done.
    let mut done = [0u32; TILE_PIXELS];
    let mut best_weight = [0.0f32; TILE_PIXELS];
    let mut row_done = [0u32; T];
    for r in 0..T {
        for l in 0..T {
            if ox + l as u32 >= grid.width || oy + r as u32 >= grid.height {
                done[r * T + l] = u32::MAX;
                row_done[r] += 1;
            }
        }
    }
    let mut all_done: u32 = row_done.iter().sum();
    let zero = L::splat(0.0);
    let one = L::splat(1.0);
    let alpha_min = L::splat(settings.alpha_min);
    let alpha_max = L::splat(settings.alpha_max);
    let t_min = L::splat(settings.transmittance_min);

    let mut block = Vec::with_capacity(GATHER_BLOCK.min(list.len()));
    for (k, &c) in list.iter().enumerate() {
        // Early exit: once every pixel of the tile is saturated, the rest of the list cannot show.
        if all_done == TILE_PIXELS as u32 {
            break;
        }
        if k % GATHER_BLOCK == 0 {
            gather_splats(projected, &list[k..(k + GATHER_BLOCK).min(list.len())], &mut block);
        }
        let splat = &block[k % GATHER_BLOCK];
        let [mx, my] = splat.xy;
        let conic = splat.conic;
        let opacity = L::splat(splat.opacity);
        let [col0, col1, col2] = splat.color.map(L::splat);
        let id = <L::Int as LaneInt>::splat(c);
        let end = <L::Int as LaneInt>::splat(k as u32 + 1);
        let mx = L::splat(mx);
        let rect = splat.rect;
        let (r0, r1) = rows_in_tile(rect, oy);
        let (j0, j1) = vectors_in_tile(rect, ox, n);
        let footprint_columns = (rect[2].min(ox + TILE_SIZE) - rect[0].max(ox)) as u64;
        for r in r0..r1 {
            if row_done[r] == T as u32 {
                continue;
            }
            o.evaluations += footprint_columns;
            let dy = (oy + r as u32) as f32 + 0.5 - my;
            let row = RowPower::new(conic, dy);
            let row_depth = RowDepth::new(splat.depth, splat.depth_slope, dy);
            let mut newly_done = 0u32;
            for j in j0..j1 {
                let q = r * T + j * n;
                let inside = inside_columns(L::load(&columns[j * n..]), rect);
                let dx = L::load(&centres[j * n..]) - mx;
                let power = row.at_lanes(dx);
                let (_, alpha) = gaussian_alpha_lanes(power, opacity, alpha_max);
                let was_done = <L::Int as LaneInt>::load(&done[q..]).to_mask();
                let pass = power.le(zero).and(alpha.ge(alpha_min)).and(inside).and_not(was_done);
                let t = L::load(&o.transmittance[q..]);
                let next_t = t * (one - alpha);
                let terminate = pass.and(next_t.lt(t_min));
                let contributes = pass.and_not(terminate);
                let w = L::select(contributes, alpha * t, zero);
                (L::load(&o.color[0][q..]) + w * col0).store(&mut o.color[0][q..]);
                (L::load(&o.color[1][q..]) + w * col1).store(&mut o.color[1][q..]);
                (L::load(&o.color[2][q..]) + w * col2).store(&mut o.color[2][q..]);
                (L::load(&o.depth[q..]) + w * row_depth.at_lanes(dx)).store(&mut o.depth[q..]);
                let best = L::load(&best_weight[q..]);
                let better = w.gt(best);
                L::select(better, w, best).store(&mut best_weight[q..]);
                <L::Int as LaneInt>::select(better, id, <L::Int as LaneInt>::load(&o.dominant[q..]))
                    .store(&mut o.dominant[q..]);
                L::select(contributes, next_t, t).store(&mut o.transmittance[q..]);
                <L::Int as LaneInt>::select(contributes, end, <L::Int as LaneInt>::load(&o.contrib_end[q..]))
                    .store(&mut o.contrib_end[q..]);
                <L::Int as LaneInt>::from_mask(was_done.or(terminate)).store(&mut done[q..]);
                newly_done += terminate.count();
            }
            row_done[r] += newly_done;
            all_done += newly_done;
        }
    }
    out
}
