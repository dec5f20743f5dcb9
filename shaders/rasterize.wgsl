// Stage 6, rasterize: front-to-back alpha blending of each 16×16 tile's depth-ordered Gaussians, with the
// CPU's rules (dgsg_systems::splat::rasterize): a Gaussian reaches only the pixels of its rectangle;
// α = min(alpha_max, o·exp(power)), skipped below alpha_min or for power > 0; blending stops before the
// Gaussian that would take T under transmittance_min; the dominant Gaussian is the first of largest weight.
//
// One workgroup of 64 invocations per tile, each blending a strip of PIXELS_PER_INVOCATION pixels of one row:
// a Gaussian is read from workgroup memory once per strip rather than once per pixel, and a strip outside its
// rectangle is skipped with one test (on Mesa's lavapipe, a CPU driver, this cut the kernel's time by more
// than half against one invocation per pixel), while 64 invocations still fill two 32-wide hardware warps.
// Splats are gathered RASTER_BATCH at a time.

@group(0) @binding(0) var<uniform> u: Uniforms;
@group(0) @binding(1) var<storage, read> splats: array<Splat>;
@group(0) @binding(2) var<storage, read> candidate_from_sorted: array<u32>;
@group(0) @binding(3) var<storage, read> ranges: array<u32>;
@group(0) @binding(4) var<storage, read> candidates: array<u32>;
// Per pixel: colour (background composited) and depth.
@group(0) @binding(5) var<storage, read_write> out_pixels: array<vec4<f32>>;
// Per pixel: final transmittance's bits, 1 + the last contributor's position in the tile list (0: none), the
// dominant Gaussian's scene row (NO_GAUSSIAN: none), and 0.
@group(0) @binding(6) var<storage, read_write> out_state: array<vec4<u32>>;

const STRIPS_PER_ROW: u32 = TILE_SIZE / PIXELS_PER_INVOCATION;

var<workgroup> batch: array<Splat, RASTER_BATCH>;
var<workgroup> batch_candidate: array<u32, RASTER_BATCH>;
var<workgroup> done_count: atomic<u32>;
var<workgroup> done_seen: u32;

@compute @workgroup_size(TILE_SIZE * STRIPS_PER_ROW)
fn main(@builtin(local_invocation_index) lindex: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let tile = wid.y * u.dims.z + wid.x;
    let py = wid.y * TILE_SIZE + lindex / STRIPS_PER_ROW;
    let px0 = wid.x * TILE_SIZE + (lindex % STRIPS_PER_ROW) * PIXELS_PER_INVOCATION;
    let start = ranges[2u * tile];
    let end = max(ranges[2u * tile + 1u], start);
    let alpha_min = u.settings.z;
    let alpha_max = u.settings.w;
    let t_min = u.settings2.x;
    let cy = f32(py) + 0.5f;

    var t: array<f32, PIXELS_PER_INVOCATION>;
    var color: array<vec3<f32>, PIXELS_PER_INVOCATION>;
    var depth: array<f32, PIXELS_PER_INVOCATION>;
    var best: array<f32, PIXELS_PER_INVOCATION>;
    var dominant: array<u32, PIXELS_PER_INVOCATION>;
    var contrib_end: array<u32, PIXELS_PER_INVOCATION>;
    var done: array<bool, PIXELS_PER_INVOCATION>;
    var done_here = 0u;
    for (var l = 0u; l < PIXELS_PER_INVOCATION; l++) {
        t[l] = 1.0f;
        color[l] = vec3<f32>(0.0f);
        depth[l] = 0.0f;
        best[l] = 0.0f;
        dominant[l] = NO_GAUSSIAN;
        contrib_end[l] = 0u;
        // Pixels beyond the image edge in partial tiles start done.
        done[l] = px0 + l >= u.dims.x || py >= u.dims.y;
        done_here += select(0u, 1u, done[l]);
    }
    if (lindex == 0u) {
        atomicStore(&done_count, 0u);
    }
    workgroupBarrier();
    atomicAdd(&done_count, done_here);

    for (var batch_start = start; batch_start < end; batch_start += RASTER_BATCH) {
        // Early exit once every pixel has saturated: the rest of the list cannot show.
        workgroupBarrier();
        if (lindex == 0u) {
            done_seen = atomicLoad(&done_count);
        }
        if (workgroupUniformLoad(&done_seen) == TILE_SIZE * TILE_SIZE) {
            break;
        }
        let at = batch_start + lindex;
        if (lindex < RASTER_BATCH && at < end) {
            let c = candidate_from_sorted[at];
            batch[lindex] = splats[c];
            batch_candidate[lindex] = c;
        }
        workgroupBarrier();
        let count = min(RASTER_BATCH, end - batch_start);
        for (var j = 0u; j < count; j++) {
            if (done_here == PIXELS_PER_INVOCATION) {
                break;
            }
            let rect = batch[j].rect;
            if (py < rect.y || py >= rect.w || px0 + PIXELS_PER_INVOCATION <= rect.x || px0 >= rect.z) {
                continue;
            }
            let s = batch[j].xy_depth_opacity;
            let conic = batch[j].conic.xyz;
            let slope = vec2<f32>(batch[j].conic.w, batch[j].color.w);
            let dy = cy - s.y;
            for (var l = 0u; l < PIXELS_PER_INVOCATION; l++) {
                let px = px0 + l;
                if (done[l] || px < rect.x || px >= rect.z) {
                    continue;
                }
                let dx = f32(px) + 0.5f - s.x;
                let power = gaussian_power(conic, dx, dy);
                let alpha = min(s.w * exp_nonpositive(power), alpha_max);
                if (power > 0.0f || alpha < alpha_min) {
                    continue;
                }
                let next_t = t[l] * (1.0f - alpha);
                if (next_t < t_min) {
                    done[l] = true;
                    done_here += 1u;
                    atomicAdd(&done_count, 1u);
                    continue;
                }
                let w = alpha * t[l];
                color[l] += w * batch[j].color.xyz;
                depth[l] += w * plane_depth(s.z, slope, dx, dy);
                if (w > best[l]) {
                    best[l] = w;
                    dominant[l] = batch_candidate[j];
                }
                t[l] = next_t;
                contrib_end[l] = batch_start - start + j + 1u;
            }
        }
    }
    let background = u.settings2.yzw;
    for (var l = 0u; l < PIXELS_PER_INVOCATION; l++) {
        let px = px0 + l;
        if (px >= u.dims.x || py >= u.dims.y) {
            continue;
        }
        let p = py * u.dims.x + px;
        out_pixels[p] = vec4<f32>(color[l] + t[l] * background, depth[l]);
        var row = NO_GAUSSIAN;
        if (dominant[l] != NO_GAUSSIAN) {
            row = select(dominant[l], candidates[dominant[l]], u.counts.y != 0u);
        }
        out_state[p] = vec4<u32>(bitcast<u32>(t[l]), contrib_end[l], row, 0u);
    }
}
