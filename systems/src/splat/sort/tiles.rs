//! Stages 3–5: tile intersections of the depth-sorted Gaussians, their stable sort by tile, and the range of
//! each tile in the sorted list.

use dgsg_components::splat::TILE_SIZE;
use rayon::prelude::*;

/// The 16×16 tiles covering an image, row-major.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TileGrid {
    pub width: u32,
    pub height: u32,
    pub tiles_x: u32,
    pub tiles_y: u32,
}

impl TileGrid {
    pub fn new(width: u32, height: u32) -> Self {
        Self { width, height, tiles_x: width.div_ceil(TILE_SIZE), tiles_y: height.div_ceil(TILE_SIZE) }
    }

    pub fn count(&self) -> usize {
        self.tiles_x as usize * self.tiles_y as usize
    }

    /// Tiles [tx0, ty0, tx1, ty1) covered by a pixel rectangle [x0, y0, x1, y1).
    #[inline]
    pub fn tiles_of_rect(&self, rect: [u32; 4]) -> [u32; 4] {
        [rect[0] / TILE_SIZE, rect[1] / TILE_SIZE, rect[2].div_ceil(TILE_SIZE), rect[3].div_ceil(TILE_SIZE)]
    }

    /// Pixel origin of a tile.
    #[inline]
    pub fn origin(&self, tile: usize) -> [u32; 2] {
        [(tile as u32 % self.tiles_x) * TILE_SIZE, (tile as u32 / self.tiles_x) * TILE_SIZE]
    }
}

/// Every (tile, Gaussian) pair whose pixel rectangle touches the tile, emitted Gaussian by Gaussian in depth
/// order, each Gaussian's tiles in row-major order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Intersections {
    pub tile_of_isect: Vec<u32>,
    pub compact_of_isect: Vec<u32>,
    /// The intersections of the Gaussian of depth rank r are `offsets[r]..offsets[r + 1]`.
    pub offsets: Vec<usize>,
}

/// Ranks per parallel task when emitting intersections.
const EMIT_CHUNK: usize = 2048;

/// Stage 3: the intersection list in depth order; `rect_of(compact)` is a Gaussian's pixel rectangle.
pub fn tile_intersections(
    rect_of: impl Fn(usize) -> [u32; 4] + Sync,
    compact_from_rank: &[u32],
    grid: &TileGrid,
) -> Intersections {
    let mut out = Intersections::default();
    tile_intersections_into(rect_of, compact_from_rank, grid, &mut Vec::new(), &mut out);
    out
}

/// [`tile_intersections`] into `out`, with `tiles_by_rank` as scratch; both keep their memory.
pub fn tile_intersections_into(
    rect_of: impl Fn(usize) -> [u32; 4] + Sync,
    compact_from_rank: &[u32],
    grid: &TileGrid,
    tiles_by_rank: &mut Vec<[u32; 4]>,
    out: &mut Intersections,
) {
    let n = compact_from_rank.len();
    // The tile rectangles in depth order, gathered once in parallel: the reads are random (compact order is
    // not depth order) but independent, and everything after reads them in sequence.
    tiles_by_rank.clear();
    tiles_by_rank
        .par_extend(compact_from_rank.par_iter().with_min_len(4096).map(|&c| grid.tiles_of_rect(rect_of(c as usize))));
    let offsets = &mut out.offsets;
    offsets.clear();
    offsets.reserve(n + 1);
    let mut total = 0usize;
    offsets.push(0);
    for &[tx0, ty0, tx1, ty1] in tiles_by_rank.iter() {
        total += (tx1 - tx0) as usize * (ty1 - ty0) as usize;
        offsets.push(total);
    }
    out.tile_of_isect.clear();
    out.tile_of_isect.resize(total, 0);
    out.compact_of_isect.clear();
    out.compact_of_isect.resize(total, 0);
    // Each chunk of ranks owns the contiguous slice its intersections go to, so the fill is parallel and safe.
    let mut jobs = Vec::with_capacity(n.div_ceil(EMIT_CHUNK));
    let (mut tiles_rest, mut compact_rest) = (&mut out.tile_of_isect[..], &mut out.compact_of_isect[..]);
    for start in (0..n).step_by(EMIT_CHUNK) {
        let end = (start + EMIT_CHUNK).min(n);
        let len = out.offsets[end] - out.offsets[start];
        let (t, tr) = std::mem::take(&mut tiles_rest).split_at_mut(len);
        let (c, cr) = std::mem::take(&mut compact_rest).split_at_mut(len);
        tiles_rest = tr;
        compact_rest = cr;
        jobs.push((start..end, t, c));
    }
    let tiles_by_rank = &tiles_by_rank[..];
    jobs.into_par_iter().for_each(|(ranks, tiles, compacts)| {
        let mut at = 0;
        for r in ranks {
            let c = compact_from_rank[r];
            let [tx0, ty0, tx1, ty1] = tiles_by_rank[r];
            for ty in ty0..ty1 {
                for tx in tx0..tx1 {
                    tiles[at] = ty * grid.tiles_x + tx;
                    compacts[at] = c;
                    at += 1;
                }
            }
        }
    });
}

/// Intersections grouped by tile, depth order kept inside each tile.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TileSorted {
    pub tile_of_isect: Vec<u32>,
    pub compact_of_isect: Vec<u32>,
    /// Where each intersection of [`Intersections`] went: the backward pass gathers a Gaussian's gradients
    /// from its own intersections through this map instead of scattering into shared memory.
    pub sorted_from_unsorted: Vec<u32>,
}

/// Stage 4: stable sort by tile. A counting sort: tile ids are dense and few (hundreds to thousands), so it is
/// one histogram and one scatter, O(n), and stable by construction.
pub fn sort_by_tile(isects: &Intersections, tile_count: usize) -> TileSorted {
    let mut out = TileSorted::default();
    sort_by_tile_into(isects, tile_count, &mut Vec::new(), &mut out);
    out
}

/// [`sort_by_tile`] into `out`, with `cursor` as scratch; both keep their memory.
pub fn sort_by_tile_into(isects: &Intersections, tile_count: usize, cursor: &mut Vec<u32>, out: &mut TileSorted) {
    let n = isects.tile_of_isect.len();
    cursor.clear();
    cursor.resize(tile_count + 1, 0);
    for &t in &isects.tile_of_isect {
        cursor[t as usize + 1] += 1;
    }
    for i in 1..cursor.len() {
        cursor[i] += cursor[i - 1];
    }
    for buffer in [&mut out.tile_of_isect, &mut out.compact_of_isect, &mut out.sorted_from_unsorted] {
        buffer.clear();
        buffer.resize(n, 0);
    }
    for (u, (&t, &c)) in isects.tile_of_isect.iter().zip(&isects.compact_of_isect).enumerate() {
        let s = cursor[t as usize];
        cursor[t as usize] = s + 1;
        out.tile_of_isect[s as usize] = t;
        out.compact_of_isect[s as usize] = c;
        out.sorted_from_unsorted[u] = s;
    }
}

/// The plain reference: a stable comparison sort of (tile, position) pairs.
pub fn sort_by_tile_reference(isects: &Intersections) -> TileSorted {
    let n = isects.tile_of_isect.len();
    let mut order: Vec<u32> = (0..n as u32).collect();
    order.sort_by_key(|&u| isects.tile_of_isect[u as usize]);
    let mut sorted_from_unsorted = vec![0u32; n];
    for (s, &u) in order.iter().enumerate() {
        sorted_from_unsorted[u as usize] = s as u32;
    }
    TileSorted {
        tile_of_isect: order.iter().map(|&u| isects.tile_of_isect[u as usize]).collect(),
        compact_of_isect: order.iter().map(|&u| isects.compact_of_isect[u as usize]).collect(),
        sorted_from_unsorted,
    }
}

/// Stage 5: `ranges[tile] = [start, end)` in the tile-sorted list; empty tiles get an empty range.
pub fn tile_ranges(sorted_tiles: &[u32], tile_count: usize) -> Vec<[u32; 2]> {
    let mut ranges = Vec::new();
    tile_ranges_into(sorted_tiles, tile_count, &mut ranges);
    ranges
}

/// [`tile_ranges`] into `ranges`, keeping its memory.
pub fn tile_ranges_into(sorted_tiles: &[u32], tile_count: usize, ranges: &mut Vec<[u32; 2]>) {
    ranges.clear();
    ranges.resize(tile_count, [0u32; 2]);
    // A tile starts where the previous intersection has another tile and ends where the next one does.
    for (i, &t) in sorted_tiles.iter().enumerate() {
        if i == 0 || sorted_tiles[i - 1] != t {
            ranges[t as usize][0] = i as u32;
        }
        if i + 1 == sorted_tiles.len() || sorted_tiles[i + 1] != t {
            ranges[t as usize][1] = i as u32 + 1;
        }
    }
}

/// The plain reference: binary search for each tile.
pub fn tile_ranges_reference(sorted_tiles: &[u32], tile_count: usize) -> Vec<[u32; 2]> {
    (0..tile_count as u32)
        .map(|t| {
            let start = sorted_tiles.partition_point(|&x| x < t) as u32;
            let end = sorted_tiles.partition_point(|&x| x <= t) as u32;
            if start == end { [0, 0] } else { [start, end] }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_rects(n: usize, grid: &TileGrid) -> Vec<[u32; 4]> {
        let mut state = 7u32;
        let mut next = |m: u32| {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 8) % m
        };
        (0..n)
            .map(|_| {
                let x0 = next(grid.width);
                let y0 = next(grid.height);
                let x1 = (x0 + 1 + next(40)).min(grid.width);
                let y1 = (y0 + 1 + next(40)).min(grid.height);
                [x0, y0, x1, y1]
            })
            .collect()
    }

    #[test]
    fn intersections_cover_exactly_the_touched_tiles() {
        let grid = TileGrid::new(100, 70); // partial tiles on the right and bottom
        assert_eq!((grid.tiles_x, grid.tiles_y), (7, 5));
        let rects = [[0, 0, 1, 1], [15, 15, 17, 17], [99, 69, 100, 70]];
        let isects = tile_intersections(|c| rects[c], &[2, 0, 1], &grid);
        assert_eq!(isects.offsets, vec![0, 1, 2, 6]);
        assert_eq!(isects.tile_of_isect, vec![34, 0, 0, 1, 7, 8]);
        assert_eq!(isects.compact_of_isect, vec![2, 0, 1, 1, 1, 1]);
    }

    #[test]
    fn counting_sort_and_ranges_match_their_references() {
        let grid = TileGrid::new(320, 240);
        let rects = random_rects(5000, &grid);
        let order: Vec<u32> = (0..5000).rev().collect();
        let isects = tile_intersections(|c| rects[c], &order, &grid);
        let sorted = sort_by_tile(&isects, grid.count());
        assert_eq!(sorted, sort_by_tile_reference(&isects));
        let ranges = tile_ranges(&sorted.tile_of_isect, grid.count());
        assert_eq!(ranges, tile_ranges_reference(&sorted.tile_of_isect, grid.count()));
        // Each tile's list keeps the depth order (here: descending compact index).
        for r in &ranges {
            let list = &sorted.compact_of_isect[r[0] as usize..r[1] as usize];
            assert!(list.windows(2).all(|w| w[0] > w[1]));
        }
    }
}
