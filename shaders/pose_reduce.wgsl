// The pose-gradient reduction: each workgroup sums BLOCK candidates' camera partials (∂L/∂W, ∂L/∂t) in a fixed
// tree order; the host adds the workgroups' sums in f64 (a pose gradient is a sum over every visible Gaussian
// with much cancellation) and maps ∂L/∂(W, t) to the SE(3) tangent with the CPU's pose_gradient.

@group(0) @binding(0) var<uniform> pass_: Pass;
@group(0) @binding(1) var<storage, read> camera_partials: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> sums: array<vec4<f32>>;

var<workgroup> partial: array<array<vec4<f32>, BLOCK>, 4>;

@compute @workgroup_size(BLOCK)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
        @builtin(num_workgroups) groups: vec3<u32>) {
    let block = wid.x + wid.y * groups.x;
    let i = block * BLOCK + lid;
    for (var q = 0u; q < 4u; q++) {
        partial[q][lid] = vec4<f32>(0.0f);
        if (i < pass_.n) {
            partial[q][lid] = camera_partials[4u * i + q];
        }
    }
    workgroupBarrier();
    for (var stride = 128u; stride > 0u; stride >>= 1u) {
        if (lid < stride) {
            for (var q = 0u; q < 4u; q++) {
                partial[q][lid] += partial[q][lid + stride];
            }
        }
        workgroupBarrier();
    }
    if (lid < 4u && block * BLOCK < pass_.n) {
        sums[4u * block + lid] = partial[lid][0];
    }
}
