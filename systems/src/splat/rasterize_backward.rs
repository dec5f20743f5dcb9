//! Backward of stage 6: per-intersection gradients of the 2D splat quantities, tile by tile, back to front.
//!
//! With Rᵢ = Σ_{j>i} cⱼαⱼTⱼ / Tᵢ₊₁ (the colour blended behind i, as seen through i) and Bᵢ = T_N / Tᵢ₊₁:
//!   ∂C/∂cᵢ = wᵢ,  ∂D/∂zᵢ = wᵢ,  ∂D/∂sᵢ = wᵢ·(p − xyᵢ) (the depth plane zᵢ(p) = zᵢ + sᵢ·(p − xyᵢ)),
//!   ∂C/∂αᵢ = Tᵢ (cᵢ − Rᵢ − Bᵢ·background),  ∂D/∂αᵢ = Tᵢ (zᵢ(p) − Rᵢᶻ),  ∂alpha/∂αᵢ = Tᵢ Bᵢ.
//! The plane's own ∂zᵢ(p)/∂xyᵢ = −sᵢ is the same at every pixel, so `project_backward` applies it to the
//! summed ∂L/∂zᵢ instead of each intersection carrying it.
//! Walking from the last contributor to the first, Tᵢ = Tᵢ₊₁ / (1 − αᵢ) (αᵢ ≤ alpha_max keeps this finite),
//! Rᵢ₋₁ = αᵢcᵢ + (1 − αᵢ)Rᵢ and Bᵢ₋₁ = (1 − αᵢ)Bᵢ recover the forward state without storing it.
//!
//! Each tile writes only its own slice of the intersection-gradient buffer (its range in the tile-sorted
//! list), so tiles run in parallel with no atomics and no shared accumulators; the per-Gaussian sum happens
//! afterwards in `project_backward`, in a fixed order, so results do not depend on the thread count.

// Index loops on purpose: the row and lane indices address several per-pixel arrays at once.
#![allow(clippy::needless_range_loop)]

use dgsg_components::splat::{ImageGrads, RasterSettings};
use rayon::prelude::*;

use super::lanes::{LaneInt, LaneKernel, LaneMask, Lanes, SimdLevel, TILE_COLUMNS, sum_columns};
use super::project::Projected;
use super::rasterize::{
    GATHER_BLOCK, RowDepth, RowPower, T, TILE_PIXELS, gather_splats, gaussian_alpha_lanes, inside_columns,
    rows_in_tile, tile_columns, vectors_in_tile,
};
use super::sort::tiles::{TileGrid, TileSorted};

/// Gradient of one intersection: ∂L/∂(mean x, mean y, conic a, b, c, colour r, g, b, opacity, depth, depth
/// slope x, y). The mean's gradient here is through alpha only (see the module comment).
pub type IsectGrad = [f32; 12];

pub const V_XY: usize = 0;
pub const V_CONIC: usize = 2;
pub const V_COLOR: usize = 5;
pub const V_OPACITY: usize = 8;
pub const V_DEPTH: usize = 9;
pub const V_DEPTH_SLOPE: usize = 10;
/// Entries of an [`IsectGrad`].
pub const ISECT_GRAD_LEN: usize = 12;

/// Whether the backward pass needs the transmittance-share terms: a background colour or an alpha-image
/// gradient is present. Without either (the usual case: black background, no alpha loss) the kernels skip
/// that bookkeeping.
pub fn needs_alpha_terms(background: [f32; 3], v_images: &ImageGrads) -> bool {
    background != [0.0; 3] || v_images.v_alpha.iter().any(|&v| v != 0.0)
}

/// Gradients for every intersection, in the tile-sorted order of `sorted`, given the forward pass's final
/// transmittance and contributor ends per pixel. With `wanted`, only the compact Gaussians it marks need
/// their gradients: theirs are the same bit for bit, the others' intersections keep zero. The walk still
/// steps through every Gaussian (the state behind each one depends on all of them), but skips the gradient
/// arithmetic of the unwanted ones: a refinement with most of the map frozen pays for its free part.
#[allow(clippy::too_many_arguments)]
pub fn rasterize_backward(
    projected: &Projected,
    sorted: &TileSorted,
    ranges: &[[u32; 2]],
    grid: &TileGrid,
    final_transmittance: &[f32],
    contrib_end: &[u32],
    v_images: &ImageGrads,
    background: [f32; 3],
    settings: &RasterSettings,
    simd: SimdLevel,
    wanted: Option<&[bool]>,
) -> Vec<IsectGrad> {
    if let Some(w) = wanted {
        assert_eq!(w.len(), projected.len(), "rasterize_backward: one wanted flag per compact Gaussian");
    }
    // Zeroed, from the backend's pool (see `workspace`); the caller gives it back after the reduction.
    let mut grads = super::workspace::take_isect_grads(sorted.compact_of_isect.len());
    let alpha_terms = needs_alpha_terms(background, v_images);
    // Split the buffer into the tiles' own slices (tiles are in order in the sorted list). A tile the forward
    // pass skipped (`forward_tiles_with`) has an empty range before its intersections: they keep zero.
    let mut jobs = Vec::with_capacity(grid.count());
    let mut rest = &mut grads[..];
    let mut at = 0u32;
    for (tile, r) in ranges.iter().enumerate() {
        let len = (r[1] - r[0]) as usize;
        if len == 0 {
            continue;
        }
        debug_assert!(r[0] >= at, "tile ranges must be in order");
        let (_, from_start) = std::mem::take(&mut rest).split_at_mut((r[0] - at) as usize);
        let (mine, tail) = from_start.split_at_mut(len);
        rest = tail;
        at = r[1];
        jobs.push((tile, mine));
    }
    jobs.into_par_iter().for_each(|(tile, out)| {
        let r = ranges[tile];
        let list = &sorted.compact_of_isect[r[0] as usize..r[1] as usize];
        let inputs = TileInputs {
            projected,
            grid,
            final_transmittance,
            contrib_end,
            v_images,
            background,
            settings,
            alpha_terms,
            wanted,
        };
        simd.dispatch(BackwardTile { inputs: &inputs, list, tile, out });
    });
    grads
}

/// What every tile of the backward pass reads.
struct TileInputs<'a> {
    projected: &'a Projected,
    grid: &'a TileGrid,
    final_transmittance: &'a [f32],
    contrib_end: &'a [u32],
    v_images: &'a ImageGrads,
    background: [f32; 3],
    settings: &'a RasterSettings,
    /// A background colour or an alpha gradient is present: without either, the kernel skips the
    /// transmittance-share bookkeeping they need (the usual case: black background, no alpha loss).
    alpha_terms: bool,
    /// Per compact Gaussian, whether its gradients are needed (all when `None`).
    wanted: Option<&'a [bool]>,
}

struct BackwardTile<'a, 'b> {
    inputs: &'a TileInputs<'a>,
    list: &'a [u32],
    tile: usize,
    out: &'b mut [IsectGrad],
}

impl LaneKernel for BackwardTile<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn run<L: Lanes>(self) {
        if self.inputs.alpha_terms {
            backward_tile::<L, true>(self.inputs, self.list, self.tile, self.out)
        } else {
            backward_tile::<L, false>(self.inputs, self.list, self.tile, self.out)
        }
    }
}

/// Per-pixel state of one tile during the backward walk, row-major (`r * 16 + l`).
struct TileState {
    transmittance: [f32; TILE_PIXELS],
    contrib_end: [u32; TILE_PIXELS],
    v_color: [[f32; TILE_PIXELS]; 3],
    v_depth: [f32; TILE_PIXELS],
    v_alpha: [f32; TILE_PIXELS],
    behind_color: [[f32; TILE_PIXELS]; 3],
    behind_depth: [f32; TILE_PIXELS],
    /// T_N / Tᵢ₊₁.
    background_share: [f32; TILE_PIXELS],
}

#[inline(always)]
fn backward_tile<L: Lanes, const ALPHA_TERMS: bool>(
    inputs: &TileInputs<'_>,
    list: &[u32],
    tile: usize,
    out: &mut [IsectGrad],
) {
    let TileInputs {
        projected, grid, final_transmittance, contrib_end, v_images, background, settings, wanted, ..
    } = *inputs;
    let n = L::N;
    let [ox, oy] = grid.origin(tile);
    let mut s = Box::new(TileState {
        transmittance: [1.0; TILE_PIXELS],
        contrib_end: [0; TILE_PIXELS],
        v_color: [[0.0; TILE_PIXELS]; 3],
        v_depth: [0.0; TILE_PIXELS],
        v_alpha: [0.0; TILE_PIXELS],
        behind_color: [[0.0; TILE_PIXELS]; 3],
        behind_depth: [0.0; TILE_PIXELS],
        background_share: [1.0; TILE_PIXELS],
    });
    let mut row_end = [0u32; T];
    let mut any_gradient = false;
    for r in 0..T {
        let y = oy as usize + r;
        for l in 0..T {
            let x = ox as usize + l;
            // Pixels outside the image keep contrib_end = 0 and take part in nothing.
            if x >= grid.width as usize || y >= grid.height as usize {
                continue;
            }
            let p = y * grid.width as usize + x;
            let q = r * T + l;
            s.transmittance[q] = final_transmittance[p];
            s.contrib_end[q] = contrib_end[p];
            for ch in 0..3 {
                s.v_color[ch][q] = v_images.v_color[p][ch];
            }
            s.v_depth[q] = v_images.v_depth[p];
            s.v_alpha[q] = v_images.v_alpha[p];
            any_gradient |= v_images.v_color[p] != [0.0; 3] || v_images.v_depth[p] != 0.0 || v_images.v_alpha[p] != 0.0;
            row_end[r] = row_end[r].max(contrib_end[p]);
        }
    }
    // A tile whose pixels all have a zero gradient (outside a masked loss's reach: Refine's crops, the
    // relocalizer's masks) gives every intersection a zero gradient, which `out` already holds.
    if !any_gradient {
        return;
    }
    let tile_end = row_end.iter().copied().max().unwrap_or(0) as usize;
    let (centres, columns) = tile_columns(ox);
    let zero = L::splat(0.0);
    let one = L::splat(1.0);
    let minus_half = L::splat(-0.5);
    let alpha_min = L::splat(settings.alpha_min);
    let alpha_max = L::splat(settings.alpha_max);
    let [bg0, bg1, bg2] = background.map(L::splat);
    let st = &mut *s;

    // Positions at or past the last contributor of every pixel keep their zero gradient.
    let live = tile_end.min(list.len());
    let mut block = Vec::with_capacity(GATHER_BLOCK.min(live));
    let mut block_start = live;
    for k in (0..live).rev() {
        // Gather blocks walking backwards: [k + 1 − GATHER_BLOCK, k + 1).
        if k < block_start {
            block_start = (k + 1).saturating_sub(GATHER_BLOCK);
            gather_splats(projected, &list[block_start..k + 1], &mut block);
        }
        let splat = &block[k - block_start];
        // Constant over this Gaussian's whole walk, so the branches on it below are predicted every time.
        let wants = wanted.is_none_or(|w| w[list[k] as usize]);
        let [mx, my] = splat.xy;
        let conic = splat.conic;
        let [ca, cb, cc] = conic.map(L::splat);
        let opacity = L::splat(splat.opacity);
        let [col0, col1, col2] = splat.color.map(L::splat);
        let mx = L::splat(mx);
        let rect = splat.rect;
        let (r0, r1) = rows_in_tile(rect, oy);
        let (j0, j1) = vectors_in_tile(rect, ox, n);
        let position = <L::Int as LaneInt>::splat(k as u32);
        // Per-column partial sums for this Gaussian, reduced over the 16 columns in a fixed order at the end:
        // the same sums whatever the lane width.
        let mut column_sums = [[0.0f32; TILE_COLUMNS]; ISECT_GRAD_LEN];
        // Vector by vector, rows inside: the nine accumulators of a vector then live in registers for the whole
        // column strip. (Each pixel is visited once per Gaussian, so the order does not change any result.)
        for j in j0..j1 {
            let inside = inside_columns(L::load(&columns[j * n..]), rect);
            let dx = L::load(&centres[j * n..]) - mx;
            // Per lane: colour, depth and opacity gradients, and the power gradient's moments over the rows,
            // S₀ = Σ v_power, S₁ = Σ v_power·dy, S₂ = Σ v_power·dy². dx is fixed down a column, so the conic and
            // mean gradients (polynomials in dx and dy) follow from the moments once per column instead of
            // five products per pixel; likewise the depth plane's slope from Σ w·v_depth and Σ w·v_depth·dy.
            let mut acc = [zero; 9];
            for r in r0..r1 {
                if k as u32 >= row_end[r] {
                    continue;
                }
                let dy_scalar = (oy + r as u32) as f32 + 0.5 - my;
                let row = RowPower::new(conic, dy_scalar);
                let q = r * T + j * n;
                let power = row.at_lanes(dx);
                let z = RowDepth::new(splat.depth, splat.depth_slope, dy_scalar).at_lanes(dx);
                let (g, alpha) = gaussian_alpha_lanes(power, opacity, alpha_max);
                // Exactly the forward's condition for this Gaussian having contributed at this pixel: before the
                // pixel's last contributor, every Gaussian passing the alpha test did.
                let active = position
                    .lt(<L::Int as LaneInt>::load(&st.contrib_end[q..]))
                    .and(power.le(zero))
                    .and(alpha.ge(alpha_min))
                    .and(inside);
                if !active.any() {
                    continue;
                }
                let one_minus = one - alpha;
                let t_next = L::load(&st.transmittance[q..]);
                let t_i = t_next / one_minus;
                let [rc0, rc1, rc2] = [0, 1, 2].map(|ch| L::load(&st.behind_color[ch][q..]));
                let rz = L::load(&st.behind_depth[q..]);
                // The background seen through the rest, and the alpha image: both through B = T_N / Tᵢ₊₁.
                let share = if ALPHA_TERMS { L::load(&st.background_share[q..]) } else { one };
                if wants {
                    let [vc0, vc1, vc2] = [0, 1, 2].map(|ch| L::load(&st.v_color[ch][q..]));
                    let vd = L::load(&st.v_depth[q..]);
                    let mut v_alpha_sum = vc0 * (col0 - rc0) + vc1 * (col1 - rc1) + vc2 * (col2 - rc2) + vd * (z - rz);
                    if ALPHA_TERMS {
                        let va = L::load(&st.v_alpha[q..]);
                        v_alpha_sum = v_alpha_sum - share * (vc0 * bg0 + vc1 * bg1 + vc2 * bg2) + va * share;
                    }
                    let v_alpha = t_i * v_alpha_sum;
                    let w = L::select(active, alpha * t_i, zero);
                    acc[0] = acc[0] + w * vc0;
                    acc[1] = acc[1] + w * vc1;
                    acc[2] = acc[2] + w * vc2;
                    let w_vd = w * vd;
                    acc[3] = acc[3] + w_vd;
                    acc[8] = acc[8] + w_vd * L::splat(dy_scalar);
                    // Where the clamp at alpha_max is active, α does not move with opacity or position.
                    let og = opacity * g;
                    let v_og = L::select(active.and(og.lt(alpha_max)), v_alpha, zero);
                    acc[4] = acc[4] + v_og * g;
                    let v_power = v_og * og;
                    let v_power_dy = v_power * L::splat(dy_scalar);
                    acc[5] = acc[5] + v_power;
                    acc[6] = acc[6] + v_power_dy;
                    acc[7] = acc[7] + v_power_dy * L::splat(dy_scalar);
                }
                if ALPHA_TERMS {
                    L::select(active, share * one_minus, share).store(&mut st.background_share[q..]);
                }
                // Step the state from "behind i" to "behind i − 1" where this Gaussian contributed:
                // R ← αc + (1 − α)R, written R + α(c − R).
                L::select(active, rc0 + alpha * (col0 - rc0), rc0).store(&mut st.behind_color[0][q..]);
                L::select(active, rc1 + alpha * (col1 - rc1), rc1).store(&mut st.behind_color[1][q..]);
                L::select(active, rc2 + alpha * (col2 - rc2), rc2).store(&mut st.behind_color[2][q..]);
                L::select(active, rz + alpha * (z - rz), rz).store(&mut st.behind_depth[q..]);
                L::select(active, t_i, t_next).store(&mut st.transmittance[q..]);
            }
            if !wants {
                continue;
            }
            // power = −½a·dx² − b·dx·dy − ½c·dy²;  ∂power/∂(mean x) = a·dx + b·dy, ∂power/∂(mean y) = b·dx + c·dy.
            let [a_c0, a_c1, a_c2, a_depth, a_opacity, s0, s1, s2, a_depth_dy] = acc;
            let column = [
                ca * dx * s0 + cb * s1,
                cb * dx * s0 + cc * s1,
                minus_half * dx * dx * s0,
                zero - dx * s1,
                minus_half * s2,
                a_c0,
                a_c1,
                a_c2,
                a_opacity,
                a_depth,
                dx * a_depth,
                a_depth_dy,
            ];
            debug_assert_eq!((V_XY, V_CONIC, V_COLOR, V_OPACITY, V_DEPTH, V_DEPTH_SLOPE), (0, 2, 5, 8, 9, 10));
            for (quantity, value) in column.iter().enumerate() {
                value.store(&mut column_sums[quantity][j * n..]);
            }
        }
        // Left to right over the rectangle's columns in this tile: the columns outside hold exact zeros, so
        // this is the left-to-right sum over all 16 columns, for every lane width.
        if !wants {
            continue;
        }
        let c0 = (rect[0].max(ox) - ox) as usize;
        let c1 = (rect[2].min(ox + T as u32) - ox) as usize;
        let slot = &mut out[k];
        for (quantity, sums) in column_sums.iter().enumerate() {
            slot[quantity] = sum_columns(&sums[c0..c1]);
        }
    }
}
