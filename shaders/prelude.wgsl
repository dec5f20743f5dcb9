// Prepended to every kernel, after the constants the host generates from the Rust values.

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
