// Stage 3b: every (tile, Gaussian) pair, Gaussian by Gaussian in depth order and each Gaussian's tiles in
// row-major order (the CPU's tile_intersections): the tile is the sort key, the intersection's own index the
// value that follows it through the stable sort by tile.

@group(0) @binding(0) var<uniform> u: Uniforms;
@group(0) @binding(1) var<storage, read> splats: array<Splat>;
@group(0) @binding(2) var<storage, read> candidate_from_rank: array<u32>;
@group(0) @binding(3) var<storage, read> offsets: array<u32>;
@group(0) @binding(4) var<storage, read_write> isect_tiles: array<u32>;
@group(0) @binding(5) var<storage, read_write> isect_index: array<u32>;
@group(0) @binding(6) var<storage, read_write> isect_candidate: array<u32>;

@compute @workgroup_size(BLOCK)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let r = flat_index(gid, groups);
    if (r >= u.counts.x) {
        return;
    }
    let c = candidate_from_rank[r];
    let t = tiles_of_rect(splats[c].rect);
    var at = offsets[r];
    for (var ty = t.y; ty < t.w; ty++) {
        for (var tx = t.x; tx < t.z; tx++) {
            isect_tiles[at] = ty * u.dims.z + tx;
            isect_index[at] = at;
            isect_candidate[at] = c;
            at++;
        }
    }
}
