// Prepended to every kernel, after the constants the host generates from the Rust values: what kernels with
// and without the rasterizer helpers (common.wgsl) share.

// The uniform of the multi-pass kernels (scan, radix sort, pose reduction): the element count, and the radix
// sort's digit shift and block count (unused by the others).
struct Pass {
    n: u32,
    shift: u32,
    blocks: u32,
    pad: u32,
}

// The global invocation index of a 1D kernel dispatched as a 2D grid of BLOCK-wide workgroups (one dimension
// holds at most 65 535 workgroups, fewer than a scene of millions needs).
fn flat_index(gid: vec3<u32>, groups: vec3<u32>) -> u32 {
    return gid.x + gid.y * groups.x * BLOCK;
}

// A row of the scene: mean and opacity logit, log-scales, rotation [w, x, y, z], sh0.
struct GaussianRow {
    mean_logit: vec4<f32>,
    log_scale: vec4<f32>,
    rotation: vec4<f32>,
    sh0: vec4<f32>,
}

// Exact finiteness tests on the bits: WGSL lets an implementation assume that no NaN or infinity occurs in
// float arithmetic and comparisons, so `x == x` and `abs(x) < inf` may be folded away; the bits may not.
fn finite1(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn finite3(v: vec3<f32>) -> bool {
    return finite1(v.x) && finite1(v.y) && finite1(v.z);
}

fn finite4(v: vec4<f32>) -> bool {
    return finite3(v.xyz) && finite1(v.w);
}
