// Radix sort, pass 1 of 2 per digit: each block of BLOCK keys counts its keys per RADIX_BITS-bit digit. The
// counts are laid out digit-major (count[digit · blocks + block]), so one exclusive scan over them gives every
// (digit, block) pair the first output position of its keys: a stable least-significant-digit sort.

@group(0) @binding(0) var<uniform> pass_: Pass;
@group(0) @binding(1) var<storage, read> keys: array<u32>;
@group(0) @binding(2) var<storage, read_write> counts: array<u32>;

var<workgroup> histogram: array<atomic<u32>, RADIX>;

@compute @workgroup_size(BLOCK)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
        @builtin(num_workgroups) groups: vec3<u32>) {
    let block = wid.x + wid.y * groups.x;
    if (lid < RADIX) {
        atomicStore(&histogram[lid], 0u);
    }
    workgroupBarrier();
    let i = block * BLOCK + lid;
    if (i < pass_.n) {
        atomicAdd(&histogram[(keys[i] >> pass_.shift) & (RADIX - 1u)], 1u);
    }
    workgroupBarrier();
    if (lid < RADIX && block < pass_.blocks) {
        counts[lid * pass_.blocks + block] = atomicLoad(&histogram[lid]);
    }
}
