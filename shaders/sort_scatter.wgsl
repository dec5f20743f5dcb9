// Radix sort, pass 2 of 2 per digit: each key goes to its (digit, block) pair's first position plus the
// number of keys of the same digit before it in its block, so equal digits keep their order (stable). The
// ranks within the block come from RADIX invocations, one per digit, each walking the block's digits in
// order: BLOCK steps each, where every invocation counting its own predecessors would take BLOCK²/2 in all.

@group(0) @binding(0) var<uniform> pass_: Pass;
@group(0) @binding(1) var<storage, read> keys: array<u32>;
@group(0) @binding(2) var<storage, read> values: array<u32>;
@group(0) @binding(3) var<storage, read> offsets: array<u32>;
@group(0) @binding(4) var<storage, read_write> keys_out: array<u32>;
@group(0) @binding(5) var<storage, read_write> values_out: array<u32>;

var<workgroup> digits: array<u32, BLOCK>;
var<workgroup> ranks: array<u32, BLOCK>;

@compute @workgroup_size(BLOCK)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
        @builtin(num_workgroups) groups: vec3<u32>) {
    let block = wid.x + wid.y * groups.x;
    let i = block * BLOCK + lid;
    let live = i < pass_.n;
    var key = 0u;
    // RADIX is no digit: past the end, a slot that matches no key.
    var digit = RADIX;
    if (live) {
        key = keys[i];
        digit = (key >> pass_.shift) & (RADIX - 1u);
    }
    digits[lid] = digit;
    workgroupBarrier();
    if (lid < RADIX) {
        var seen = 0u;
        for (var j = 0u; j < BLOCK; j++) {
            if (digits[j] == lid) {
                ranks[j] = seen;
                seen++;
            }
        }
    }
    workgroupBarrier();
    if (!live) {
        return;
    }
    let at = offsets[digit * pass_.blocks + block] + ranks[lid];
    keys_out[at] = key;
    values_out[at] = values[i];
}
