// Stage 1, project: cull each candidate Gaussian and give the survivors a 2D mean, conic, depth and its
// plane's slope, colour, opacity and the pixel rectangle of their footprint (dgsg_systems::splat::project, formula for formula).
// Also writes the depth-sort keys: the depth's bits for a visible Gaussian (positive floats order like their
// bits), all ones for a culled one, so the culled sort after every visible Gaussian.

@group(0) @binding(0) var<uniform> u: Uniforms;
@group(0) @binding(1) var<storage, read> gaussians: array<GaussianRow>;
@group(0) @binding(2) var<storage, read> candidates: array<u32>;
@group(0) @binding(3) var<storage, read_write> splats: array<Splat>;
@group(0) @binding(4) var<storage, read_write> depth_keys: array<u32>;
@group(0) @binding(5) var<storage, read_write> depth_values: array<u32>;
@group(0) @binding(6) var<storage, read_write> visible_count: atomic<u32>;

fn row_from_candidate(i: u32) -> u32 {
    if (u.counts.y != 0u) {
        return candidates[i];
    }
    return i;
}

// ceil / floor of x first clamped to [−1, size + 1], as the CPU's ceil_within / floor_within.
fn span(centre: f32, half: f32, size: u32) -> vec2<u32> {
    let s = f32(size);
    let lo = i32(ceil(clamp(centre - half - 0.5f, -1.0f, s + 1.0f)));
    let hi = i32(floor(clamp(centre + half - 0.5f, -1.0f, s + 1.0f))) + 1;
    return vec2<u32>(u32(clamp(lo, 0, i32(size))), u32(clamp(hi, 0, i32(size))));
}

fn project_row(g: GaussianRow) -> Splat {
    var s: Splat;
    s.rect = vec4<u32>(0u);
    let sh0 = g.sh0.xyz;
    let logit = g.mean_logit.w;
    if (!finite3(sh0) || !finite1(logit)) {
        return s;
    }
    let opacity = sigmoid(logit);
    let alpha_min = u.settings.z;
    // α = opacity·G ≤ opacity, so below alpha_min it can reach no pixel.
    if (!(opacity >= alpha_min)) {
        return s;
    }
    let e = ewa_terms(g);
    if (!e.ok) {
        return s;
    }
    let conic = conic_from_cov2d(e.cov2d);
    if (conic.w == 0.0f) {
        return s;
    }
    let fx = u.intrinsics.x;
    let fy = u.intrinsics.y;
    let xy = vec2<f32>(fx * e.p_cam.x / e.p_cam.z + u.intrinsics.z, fy * e.p_cam.y / e.p_cam.z + u.intrinsics.w);
    // The exact ellipse where opacity·G = alpha_min (see the CPU's project_gaussian).
    let k = 2.0f * log(opacity / alpha_min);
    let ext = vec2<f32>(sqrt(k * e.cov2d.x), sqrt(k * e.cov2d.z));
    // Without depth planes the slope is 0: every pixel gets the mean's depth.
    var slope = vec2<f32>(0.0f);
    if (u.counts.z != 0u) {
        slope = depth_slope(conic.xyz, e.depth_cross);
    }
    if (!(finite1(xy.x) && finite1(xy.y) && finite1(ext.x) && finite1(ext.y) && finite1(slope.x)
        && finite1(slope.y))) {
        return s;
    }
    let xs = span(xy.x, ext.x, u.dims.x);
    let ys = span(xy.y, ext.y, u.dims.y);
    if (xs.x >= xs.y || ys.x >= ys.y) {
        return s;
    }
    s.xy_depth_opacity = vec4<f32>(xy, e.p_cam.z, opacity);
    s.conic = vec4<f32>(conic.xyz, slope.x);
    s.color = vec4<f32>(0.5f + SH_C0 * sh0, slope.y);
    s.rect = vec4<u32>(xs.x, ys.x, xs.y, ys.y);
    return s;
}

@compute @workgroup_size(BLOCK)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = flat_index(gid, groups);
    if (i >= u.counts.x) {
        return;
    }
    let s = project_row(gaussians[row_from_candidate(i)]);
    splats[i] = s;
    depth_values[i] = i;
    if (s.rect.x < s.rect.z) {
        depth_keys[i] = bitcast<u32>(s.xy_depth_opacity.z);
        atomicAdd(&visible_count, 1u);
    } else {
        depth_keys[i] = 0xffffffffu;
    }
}
