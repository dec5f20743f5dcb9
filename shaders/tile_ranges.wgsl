// Stage 5: each tile's slice [start, end) of the tile-sorted intersection list, from the boundaries between
// neighbours; and, per sorted position, its Gaussian (candidate) and the inverse permutation the backward
// pass sums each Gaussian's intersections through.

@group(0) @binding(0) var<storage, read> sorted_tiles: array<u32>;
@group(0) @binding(1) var<storage, read> sorted_index: array<u32>;
@group(0) @binding(2) var<storage, read> isect_candidate: array<u32>;
@group(0) @binding(3) var<storage, read> total: array<u32>;
@group(0) @binding(4) var<storage, read_write> ranges: array<u32>;
@group(0) @binding(5) var<storage, read_write> candidate_from_sorted: array<u32>;
@group(0) @binding(6) var<storage, read_write> sorted_from_index: array<u32>;

@compute @workgroup_size(BLOCK)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let s = flat_index(gid, groups);
    let n = total[0];
    if (s >= n) {
        return;
    }
    let index = sorted_index[s];
    candidate_from_sorted[s] = isect_candidate[index];
    sorted_from_index[index] = s;
    let tile = sorted_tiles[s];
    if (s == 0u || sorted_tiles[s - 1u] != tile) {
        ranges[2u * tile] = s;
    }
    if (s + 1u == n || sorted_tiles[s + 1u] != tile) {
        ranges[2u * tile + 1u] = s + 1u;
    }
}
