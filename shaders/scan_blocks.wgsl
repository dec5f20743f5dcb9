// Exclusive prefix sum, level 1 of 2: each block of BLOCK values is scanned in place in workgroup memory
// (Hillis–Steele), and the block's total goes to `block_sums`, which the host scans the same way (recursively)
// before scan_add adds each block's offset. Integer sums, so the result does not depend on the order.

@group(0) @binding(0) var<uniform> pass_: Pass;
@group(0) @binding(1) var<storage, read_write> values: array<u32>;
@group(0) @binding(2) var<storage, read_write> block_sums: array<u32>;

var<workgroup> partial: array<u32, BLOCK>;

@compute @workgroup_size(BLOCK)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
        @builtin(num_workgroups) groups: vec3<u32>) {
    let block = wid.x + wid.y * groups.x;
    let i = block * BLOCK + lid;
    var v = 0u;
    if (i < pass_.n) {
        v = values[i];
    }
    partial[lid] = v;
    workgroupBarrier();
    for (var stride = 1u; stride < BLOCK; stride *= 2u) {
        var add = 0u;
        if (lid >= stride) {
            add = partial[lid - stride];
        }
        workgroupBarrier();
        partial[lid] += add;
        workgroupBarrier();
    }
    // partial holds the inclusive scan; the exclusive one is it minus the value itself.
    if (i < pass_.n) {
        values[i] = partial[lid] - v;
    }
    if (lid == BLOCK - 1u && block * BLOCK < pass_.n) {
        block_sums[block] = partial[lid];
    }
}
