// Stage 3a: per depth rank, the number of tiles its Gaussian's rectangle touches (0 for a culled one), to be
// scanned into each rank's offset in the intersection list; and the inverse of the depth order.

@group(0) @binding(0) var<uniform> u: Uniforms;
@group(0) @binding(1) var<storage, read> splats: array<Splat>;
@group(0) @binding(2) var<storage, read> candidate_from_rank: array<u32>;
@group(0) @binding(3) var<storage, read_write> tile_counts: array<u32>;
@group(0) @binding(4) var<storage, read_write> rank_from_candidate: array<u32>;

@compute @workgroup_size(BLOCK)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let r = flat_index(gid, groups);
    let n = u.counts.x;
    if (r > n) {
        return;
    }
    // One entry past the last rank, so that the exclusive scan leaves the total there.
    if (r == n) {
        tile_counts[r] = 0u;
        return;
    }
    let c = candidate_from_rank[r];
    rank_from_candidate[c] = r;
    let t = tiles_of_rect(splats[c].rect);
    tile_counts[r] = (t.z - t.x) * (t.w - t.y);
}
