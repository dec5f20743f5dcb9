// Backward of stage 1, one invocation per candidate Gaussian: its 2D gradients summed over its intersections
// (in intersection order, through the inverse of the tile sort), then the chain rule to its parameters and
// its share of the camera gradient (dgsg_systems::splat::project_backward, formula for formula):
//   conic Q = Σ₂⁻¹: ∂L/∂Σ₂ = −Q (∂L/∂Q) Q;  Σ₂ = T Σ₃ Tᵀ + blur;  Σ₃ = M Mᵀ, M = R S;  T = J W;  p_c = W μ + t;
//   the depth plane's slope s = Q c with c = T Σ₃ w_z (w_z the third row of W), and ∂z(p)/∂xy = −s.
// A Gaussian whose gradients overflow contributes nothing, to the optimizer or to the pose.

@group(0) @binding(0) var<uniform> u: Uniforms;
@group(0) @binding(1) var<storage, read> gaussians: array<GaussianRow>;
@group(0) @binding(2) var<storage, read> candidates: array<u32>;
@group(0) @binding(3) var<storage, read> rank_from_candidate: array<u32>;
@group(0) @binding(4) var<storage, read> offsets: array<u32>;
@group(0) @binding(5) var<storage, read> sorted_from_index: array<u32>;
@group(0) @binding(6) var<storage, read> isect_grads: array<f32>;
// Per scene row, laid out like GaussianRow: ∂L/∂(mean, opacity logit), ∂L/∂log-scale, ∂L/∂rotation, ∂L/∂sh0.
@group(0) @binding(7) var<storage, read_write> v_rows: array<GaussianRow>;
// Per candidate: ∂L/∂W (three columns, xyz) and ∂L/∂t (xyz) of camera_from_world.
@group(0) @binding(8) var<storage, read_write> camera_partials: array<vec4<f32>>;

fn outer(a: vec3<f32>, b: vec3<f32>) -> mat3x3<f32> {
    return mat3x3<f32>(a * b.x, a * b.y, a * b.z);
}

fn finite_mat(m: mat3x3<f32>) -> bool {
    return finite3(m[0]) && finite3(m[1]) && finite3(m[2]);
}

// ∂L/∂q (stored, unnormalized) from ∂L/∂R, R the rotation of q̂ = q/|q| (the CPU's quat_backward).
fn quat_backward(q: vec4<f32>, norm: f32, v_r: mat3x3<f32>) -> vec4<f32> {
    let w = q.x;
    let x = q.y;
    let y = q.z;
    let z = q.w;
    // g(i, j) = ∂L/∂R[i][j] = v_r[j][i] (column-major).
    let g00 = v_r[0][0];
    let g01 = v_r[1][0];
    let g02 = v_r[2][0];
    let g10 = v_r[0][1];
    let g11 = v_r[1][1];
    let g12 = v_r[2][1];
    let g20 = v_r[0][2];
    let g21 = v_r[1][2];
    let g22 = v_r[2][2];
    let dw = 2.0f * (-z * g01 + y * g02 + z * g10 - x * g12 - y * g20 + x * g21);
    let dx = 2.0f * (y * g01 + z * g02 + y * g10 - 2.0f * x * g11 - w * g12 + z * g20 + w * g21 - 2.0f * x * g22);
    let dy = 2.0f * (-2.0f * y * g00 + x * g01 + w * g02 + x * g10 + z * g12 - w * g20 + z * g21 - 2.0f * y * g22);
    let dz = 2.0f * (-2.0f * z * g00 - w * g01 + x * g02 + w * g10 - 2.0f * z * g11 + y * g12 + x * g20 + y * g21);
    let v = vec4<f32>(dw, dx, dy, dz);
    // Through the normalization: remove the radial part and divide by the norm.
    let radial = q.x * v.x + q.y * v.y + q.z * v.z + q.w * v.w;
    return (v - q * radial) / norm;
}

fn write_camera(i: u32, v_w: mat3x3<f32>, v_t: vec3<f32>) {
    camera_partials[4u * i] = vec4<f32>(v_w[0], 0.0f);
    camera_partials[4u * i + 1u] = vec4<f32>(v_w[1], 0.0f);
    camera_partials[4u * i + 2u] = vec4<f32>(v_w[2], 0.0f);
    camera_partials[4u * i + 3u] = vec4<f32>(v_t, 0.0f);
}

@compute @workgroup_size(BLOCK)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = flat_index(gid, groups);
    if (i >= u.counts.x) {
        return;
    }
    write_camera(i, mat3x3<f32>(), vec3<f32>(0.0f));
    let rank = rank_from_candidate[i];
    var v2d = array<f32, ISECT_GRAD_WIDTH>();
    var any_gradient = false;
    for (var at = offsets[rank]; at < offsets[rank + 1u]; at++) {
        let base = sorted_from_index[at] * ISECT_GRAD_WIDTH;
        for (var q = 0u; q < ISECT_GRAD_WIDTH; q++) {
            v2d[q] += isect_grads[base + q];
        }
    }
    for (var q = 0u; q < ISECT_GRAD_WIDTH; q++) {
        any_gradient = any_gradient || v2d[q] != 0.0f;
    }
    if (!any_gradient) {
        return;
    }
    let row = select(i, candidates[i], u.counts.y != 0u);
    let gaussian = gaussians[row];
    let e = ewa_terms(gaussian);
    if (!e.ok) {
        return;
    }
    let conic = conic_from_cov2d(e.cov2d);
    if (conic.w == 0.0f) {
        return;
    }
    let qa = conic.x;
    let qb = conic.y;
    let qc = conic.z;
    // The depth plane's slope s = Q c: s₀ = a c₀ + b c₁, s₁ = b c₀ + c c₁ (b the scalar used twice).
    // Without depth planes the slope is the constant 0, and no gradient flows through it.
    var slope = vec2<f32>(0.0f);
    var v_s = vec2<f32>(0.0f);
    if (u.counts.z != 0u) {
        slope = depth_slope(conic.xyz, e.depth_cross);
        v_s = vec2<f32>(v2d[10], v2d[11]);
    }
    let cross = e.depth_cross;
    let v_qa = v2d[2] + v_s.x * cross.x;
    let v_qb = v2d[3] + v_s.x * cross.y + v_s.y * cross.x;
    let v_qc = v2d[4] + v_s.y * cross.y;
    let v_cross = vec2<f32>(qa * v_s.x + qb * v_s.y, qb * v_s.x + qc * v_s.y);
    // ∂L/∂Q as a symmetric matrix (b appears twice in the power), then ∂L/∂Σ₂ = −Q G Q.
    let ga = v_qa;
    let gb = 0.5f * v_qb;
    let gc = v_qc;
    let m00 = ga * qa + gb * qb;
    let m01 = ga * qb + gb * qc;
    let m10 = gb * qa + gc * qb;
    let m11 = gb * qb + gc * qc;
    let s00 = -(qa * m00 + qb * m10);
    let s01 = -(qa * m01 + qb * m11);
    let s11 = -(qb * m01 + qc * m11);

    let c0 = e.cov3d * e.t0;
    let c1 = e.cov3d * e.t1;
    // cᵢ = Tᵢ·Σ₃w_z.
    let v_t0 = 2.0f * (s00 * c0 + s01 * c1) + v_cross.x * e.cov_depth;
    let v_t1 = 2.0f * (s01 * c0 + s11 * c1) + v_cross.y * e.cov_depth;
    let v_cov_depth = v_cross.x * e.t0 + v_cross.y * e.t1;
    // T rows are Wᵀ Jᵢ; w_z is W's third row.
    let w = camera_rotation();
    let v_j0 = w * v_t0;
    let v_j1 = w * v_t1;
    let v_w_cov = outer(e.j0, v_t0) + outer(e.j1, v_t1) + outer(vec3<f32>(0.0f, 0.0f, 1.0f), e.cov3d * v_cov_depth);

    let x = e.p_cam.x;
    let y = e.p_cam.y;
    let z = e.p_cam.z;
    let fx = u.intrinsics.x;
    let fy = u.intrinsics.y;
    let iz = 1.0f / z;
    let iz2 = 1.0f / (z * z);
    var v_p = vec3<f32>(0.0f);
    // J = [[fx/z, 0, −fx·u/z], [0, fy/z, −fy·v/z]].
    v_p.z += -fx * iz2 * v_j0.x - fy * iz2 * v_j1.y + fx * e.uv.x * iz2 * v_j0.z + fy * e.uv.y * iz2 * v_j1.z;
    let v_u = -fx * iz * v_j0.z;
    let v_v = -fy * iz * v_j1.z;
    // A clamped tangent is a constant: no gradient flows through it.
    if (!e.u_clamped) {
        v_p.x += v_u * iz;
        v_p.z -= v_u * e.uv.x * iz;
    }
    if (!e.v_clamped) {
        v_p.y += v_v * iz;
        v_p.z -= v_v * e.uv.y * iz;
    }
    // Moved by alpha and by the depth plane (∂z(p)/∂xy = −s).
    let v_z = v2d[9];
    let v_mx = v2d[0] - slope.x * v_z;
    let v_my = v2d[1] - slope.y * v_z;
    v_p.x += v_mx * fx * iz;
    v_p.y += v_my * fy * iz;
    v_p.z -= (v_mx * fx * x + v_my * fy * y) * iz2;
    v_p.z += v_z;

    let mean = gaussian.mean_logit.xyz;
    let v_w = v_w_cov + outer(v_p, mean);
    if (!(finite_mat(v_w) && finite3(v_p))) {
        return;
    }
    if ((u.counts.w & FLAG_PARAM_GRADS) == 0u) {
        write_camera(i, v_w, v_p);
        return;
    }
    let v_mean = transpose(w) * v_p;
    let t0 = e.t0;
    let t1 = e.t1;
    let axis = depth_axis();
    let v_cov3d = s00 * outer(t0, t0) + s01 * (outer(t0, t1) + outer(t1, t0)) + s11 * outer(t1, t1)
        + 0.5f * (outer(v_cov_depth, axis) + outer(axis, v_cov_depth));
    let v_rs = 2.0f * (v_cov3d * e.rs);
    let v_rotation_matrix = mat3x3<f32>(v_rs[0] * e.scale.x, v_rs[1] * e.scale.y, v_rs[2] * e.scale.z);
    let v_scale = vec3<f32>(dot(v_rs[0], e.rotation[0]), dot(v_rs[1], e.rotation[1]), dot(v_rs[2], e.rotation[2]));
    let v_log_scale = v_scale * e.scale;
    let v_rotation = quat_backward(e.quat, e.quat_norm, v_rotation_matrix);
    let opacity = sigmoid(gaussian.mean_logit.w);
    let v_logit = v2d[8] * opacity * (1.0f - opacity);
    let v_sh0 = SH_C0 * vec3<f32>(v2d[5], v2d[6], v2d[7]);
    if (!(finite3(v_mean) && finite3(v_log_scale) && finite4(v_rotation) && finite3(v_sh0) && finite1(v_logit))) {
        return;
    }
    var out: GaussianRow;
    out.mean_logit = vec4<f32>(v_mean, v_logit);
    out.log_scale = vec4<f32>(v_log_scale, 0.0f);
    out.rotation = v_rotation;
    out.sh0 = vec4<f32>(v_sh0, 0.0f);
    v_rows[row] = out;
    write_camera(i, v_w, v_p);
}
