// Backward of stage 6: per-intersection gradients of the 2D splat quantities, walking each tile's list back
// to front (dgsg_systems::splat::rasterize_backward for the formulas). Each pixel recovers its forward state
// on the way: Tᵢ = Tᵢ₊₁ / (1 − αᵢ), the colour and depth blended behind i (R ← αc + (1 − α)R) and the
// background's share B = T_N / Tᵢ₊₁.
//
// One workgroup per 16×16 tile, one invocation per tile row, each holding its 16 pixels' state: an
// intersection's gradient is a sum over the tile's pixels, and with a row per invocation each row's share is
// summed in registers, so only the 16 row sums meet in workgroup memory. Gaussians go BACKWARD_CHUNK at a time:
// every row writes its sums for the chunk, one barrier, then invocation i adds the 16 rows of the chunk's
// Gaussian i in row order and writes the intersection's own slot. Three barriers per chunk instead of a tree
// reduction per Gaussian, no float atomics (WGSL has none), and a fixed order of every sum: the gradients are
// the same on every run.

@group(0) @binding(0) var<uniform> u: Uniforms;
@group(0) @binding(1) var<storage, read> splats: array<Splat>;
@group(0) @binding(2) var<storage, read> candidate_from_sorted: array<u32>;
@group(0) @binding(3) var<storage, read> ranges: array<u32>;
@group(0) @binding(4) var<storage, read> pixel_state: array<vec4<u32>>;
// Per pixel: ∂L/∂(colour r, g, b, depth).
@group(0) @binding(5) var<storage, read> v_pixels: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> v_alpha_image: array<f32>;
// Per tile-sorted intersection, ISECT_GRAD_WIDTH floats: ∂L/∂(mean x, y, conic a, b, c, colour r, g, b,
// opacity, depth, depth slope x, y), the CPU's IsectGrad layout (the mean's gradient through alpha only: the
// depth plane's −s·∂L/∂z is added per Gaussian in project_backward).
@group(0) @binding(7) var<storage, read_write> isect_grads: array<f32>;

var<workgroup> chunk: array<Splat, BACKWARD_CHUNK>;
// Row sums of the chunk's Gaussians: [Gaussian][row][quantity].
var<workgroup> row_sums: array<array<array<f32, ISECT_GRAD_WIDTH>, TILE_SIZE>, BACKWARD_CHUNK>;
var<workgroup> tile_end: atomic<u32>;

@compute @workgroup_size(TILE_SIZE)
fn main(@builtin(local_invocation_index) row: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let tile = wid.y * u.dims.z + wid.x;
    let ox = wid.x * TILE_SIZE;
    let py = wid.y * TILE_SIZE + row;
    let start = ranges[2u * tile];
    let alpha_min = u.settings.z;
    let alpha_max = u.settings.w;
    let background = u.settings2.yzw;
    let alpha_terms = (u.counts.w & FLAG_ALPHA_TERMS) != 0u;

    // This row's pixels; those outside the image keep contrib_end = 0 and take part in nothing.
    var t: array<f32, TILE_SIZE>;
    var contrib_end: array<u32, TILE_SIZE>;
    var v_color: array<vec3<f32>, TILE_SIZE>;
    var v_depth: array<f32, TILE_SIZE>;
    var v_alpha_px: array<f32, TILE_SIZE>;
    var behind_color: array<vec3<f32>, TILE_SIZE>;
    var behind_depth: array<f32, TILE_SIZE>;
    var share: array<f32, TILE_SIZE>;
    var row_end = 0u;
    for (var l = 0u; l < TILE_SIZE; l++) {
        t[l] = 1.0f;
        contrib_end[l] = 0u;
        v_color[l] = vec3<f32>(0.0f);
        v_depth[l] = 0.0f;
        v_alpha_px[l] = 0.0f;
        behind_color[l] = vec3<f32>(0.0f);
        behind_depth[l] = 0.0f;
        share[l] = 1.0f;
        let px = ox + l;
        if (px < u.dims.x && py < u.dims.y) {
            let p = py * u.dims.x + px;
            let state = pixel_state[p];
            t[l] = bitcast<f32>(state.x);
            contrib_end[l] = state.y;
            v_color[l] = v_pixels[p].xyz;
            v_depth[l] = v_pixels[p].w;
            v_alpha_px[l] = v_alpha_image[p];
            row_end = max(row_end, state.y);
        }
    }
    if (row == 0u) {
        atomicStore(&tile_end, 0u);
    }
    workgroupBarrier();
    atomicMax(&tile_end, row_end);
    // Positions at or past every pixel's last contributor keep a zero gradient (the buffer is cleared).
    let live = workgroupUniformLoad(&tile_end);
    let dy = f32(py) + 0.5f;

    var chunk_end = live;
    while (chunk_end > 0u) {
        let chunk_start = select(0u, chunk_end - BACKWARD_CHUNK, chunk_end > BACKWARD_CHUNK);
        let count = chunk_end - chunk_start;
        if (row < count) {
            chunk[row] = splats[candidate_from_sorted[start + chunk_start + row]];
        }
        workgroupBarrier();
        for (var j = count; j > 0u; j--) {
            let position = chunk_start + j - 1u;
            var g = array<f32, ISECT_GRAD_WIDTH>();
            let rect = chunk[j - 1u].rect;
            if (py >= rect.y && py < rect.w && position < row_end) {
                let s = chunk[j - 1u].xy_depth_opacity;
                let conic = chunk[j - 1u].conic.xyz;
                let col = chunk[j - 1u].color.xyz;
                let slope = vec2<f32>(chunk[j - 1u].conic.w, chunk[j - 1u].color.w);
                let dy_g = dy - s.y;
                let x0 = max(rect.x, ox) - ox;
                let x1 = min(rect.z, ox + TILE_SIZE) - ox;
                for (var l = x0; l < x1; l++) {
                    let dx = f32(ox + l) + 0.5f - s.x;
                    let power = gaussian_power(conic, dx, dy_g);
                    let gauss = exp_nonpositive(power);
                    let og = s.w * gauss;
                    let alpha = min(og, alpha_max);
                    // Exactly the forward's condition for this Gaussian having contributed here.
                    if (!(position < contrib_end[l] && power <= 0.0f && alpha >= alpha_min)) {
                        continue;
                    }
                    let one_minus = 1.0f - alpha;
                    let t_i = t[l] / one_minus;
                    let vc = v_color[l];
                    let z = plane_depth(s.z, slope, dx, dy_g);
                    var v_alpha_sum = dot(vc, col - behind_color[l]) + v_depth[l] * (z - behind_depth[l]);
                    if (alpha_terms) {
                        v_alpha_sum = v_alpha_sum - share[l] * dot(vc, background) + v_alpha_px[l] * share[l];
                        share[l] = share[l] * one_minus;
                    }
                    let v_alpha = t_i * v_alpha_sum;
                    let w = alpha * t_i;
                    // Where the clamp at alpha_max is active, α does not move with opacity or position.
                    var v_og = 0.0f;
                    if (og < alpha_max) {
                        v_og = v_alpha;
                    }
                    let v_power = v_og * og;
                    // power = −½a·dx² − b·dx·dy − ½c·dy², dx = pixel − mean.
                    g[0] += v_power * (conic.x * dx + conic.y * dy_g);
                    g[1] += v_power * (conic.y * dx + conic.z * dy_g);
                    g[2] += -0.5f * dx * dx * v_power;
                    g[3] += -dx * dy_g * v_power;
                    g[4] += -0.5f * dy_g * dy_g * v_power;
                    g[5] += w * vc.x;
                    g[6] += w * vc.y;
                    g[7] += w * vc.z;
                    g[8] += v_og * gauss;
                    let w_vd = w * v_depth[l];
                    g[9] += w_vd;
                    g[10] += w_vd * dx;
                    g[11] += w_vd * dy_g;
                    behind_color[l] = behind_color[l] + alpha * (col - behind_color[l]);
                    behind_depth[l] = behind_depth[l] + alpha * (z - behind_depth[l]);
                    t[l] = t_i;
                }
            }
            for (var q = 0u; q < ISECT_GRAD_WIDTH; q++) {
                row_sums[j - 1u][row][q] = g[q];
            }
        }
        workgroupBarrier();
        // Invocation i sums the rows of the chunk's Gaussian i, top to bottom.
        if (row < count) {
            var sum = array<f32, ISECT_GRAD_WIDTH>();
            for (var r = 0u; r < TILE_SIZE; r++) {
                for (var q = 0u; q < ISECT_GRAD_WIDTH; q++) {
                    sum[q] += row_sums[row][r][q];
                }
            }
            let base = (start + chunk_start + row) * ISECT_GRAD_WIDTH;
            for (var q = 0u; q < ISECT_GRAD_WIDTH; q++) {
                isect_grads[base + q] = sum[q];
            }
        }
        workgroupBarrier();
        chunk_end = chunk_start;
    }
}
