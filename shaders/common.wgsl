// Shared by every rasterizer kernel: the per-render uniforms, the projected-splat record, the exponential and
// the EWA projection terms. The host prepends this file (and a header of constants generated from the Rust
// code, so TILE_SIZE and the like are stated once) to each kernel's source.
//
// Conventions are the CPU reference's (dgsg_components::splat): OpenCV camera, pixel centres at +0.5, poses
// camera-to-world, the same formulas in the same order so that the two backends agree to rounding.

struct Uniforms {
    // Columns of W, the rotation part of camera_from_world, and its translation t (xyz).
    w0: vec4<f32>,
    w1: vec4<f32>,
    w2: vec4<f32>,
    t: vec4<f32>,
    // fx, fy, cx, cy.
    intrinsics: vec4<f32>,
    // The EWA Jacobian's tangent clamp: x low, x high, y low, y high.
    tan_clamp: vec4<f32>,
    // near, blur, alpha_min, alpha_max.
    settings: vec4<f32>,
    // transmittance_min, background r, g, b.
    settings2: vec4<f32>,
    // width, height, tiles_x, tiles_y.
    dims: vec4<u32>,
    // candidates, whether `candidates` lists rows (else candidate i is row i), whether depth planes are on
    // (RasterSettings::depth_planes), flags
    // (FLAG_PARAM_GRADS: the backward pass writes per-Gaussian gradients; FLAG_ALPHA_TERMS: background or
    // alpha-image gradient present).
    counts: vec4<u32>,
}

// One projected Gaussian, 64 bytes.
struct Splat {
    // Mean in pixels (x, y), camera-space depth, opacity.
    xy_depth_opacity: vec4<f32>,
    // Conic (a, b, c) = upper triangle of the inverse 2D covariance; w the depth plane's slope along x.
    conic: vec4<f32>,
    // Colour (not clamped); w the depth plane's slope along y (a pixel p sees depth z + s·(p − xy)).
    color: vec4<f32>,
    // Pixel rectangle [x0, y0, x1, y1), the Gaussian's support; empty (x0 = x1) for a culled Gaussian.
    rect: vec4<u32>,
}

// The CPU's exp (dgsg_systems::splat::fast_exp): e^r·2^k, k = round(x/ln2), |r| ≤ ln2/2, Cody–Waite split of
// ln2 and the Cephes degree-5 polynomial, for x in [−87, 88].
fn exp_in_range(x: f32) -> f32 {
    let k = round(x * 1.442695040888963f);
    let r = x - k * 0.693359375f - k * -2.12194440e-4f;
    var p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 0.5f;
    let er = p * (r * r) + r + 1.0f;
    return er * bitcast<f32>(u32(i32(k) + 127) << 23u);
}

// e^x for x ≤ 0; 0 below −87 (far under alpha_min) and for NaN.
fn exp_nonpositive(x: f32) -> f32 {
    if (!finite1(x) || x < -87.0f) {
        return 0.0f;
    }
    return exp_in_range(min(x, 0.0f));
}

// e^x for any finite x: 0 below −87, +inf above 88.
fn exp_fast(x: f32) -> f32 {
    if (x > 88.0f) {
        return bitcast<f32>(0x7f800000u);
    }
    if (x < -87.0f) {
        return 0.0f;
    }
    return exp_in_range(x);
}

fn sigmoid(x: f32) -> f32 {
    return 1.0f / (1.0f + exp_fast(-x));
}

fn camera_rotation() -> mat3x3<f32> {
    return mat3x3<f32>(u.w0.xyz, u.w1.xyz, u.w2.xyz);
}

// The third row of W: the world direction whose dot product with an offset is its camera-space depth.
fn depth_axis() -> vec3<f32> {
    return vec3<f32>(u.w0.z, u.w1.z, u.w2.z);
}

// Rotation matrix of a unit quaternion [w, x, y, z], columns of the usual row-major formula.
fn rotation_from_quat(q: vec4<f32>) -> mat3x3<f32> {
    let w = q.x;
    let x = q.y;
    let y = q.z;
    let z = q.w;
    return mat3x3<f32>(
        vec3<f32>(1.0f - 2.0f * (y * y + z * z), 2.0f * (x * y + w * z), 2.0f * (x * z - w * y)),
        vec3<f32>(2.0f * (x * y - w * z), 1.0f - 2.0f * (x * x + z * z), 2.0f * (y * z + w * x)),
        vec3<f32>(2.0f * (x * z + w * y), 2.0f * (y * z - w * x), 1.0f - 2.0f * (x * x + y * y)),
    );
}

// The EWA projection of one Gaussian, shared by the forward and backward kernels (the backward recomputes
// them rather than storing 40 floats per Gaussian). `ok` is false when the Gaussian is culled.
struct Ewa {
    ok: bool,
    quat: vec4<f32>,
    quat_norm: f32,
    rotation: mat3x3<f32>,
    scale: vec3<f32>,
    rs: mat3x3<f32>,
    cov3d: mat3x3<f32>,
    p_cam: vec3<f32>,
    uv: vec2<f32>,
    u_clamped: bool,
    v_clamped: bool,
    j0: vec3<f32>,
    j1: vec3<f32>,
    t0: vec3<f32>,
    t1: vec3<f32>,
    cov2d: vec3<f32>,
    // Σ₃ w_z and c = (T₀·Σ₃w_z, T₁·Σ₃w_z): the covariance of the pixel offset with the depth offset.
    cov_depth: vec3<f32>,
    depth_cross: vec2<f32>,
}

fn ewa_terms(g: GaussianRow) -> Ewa {
    var e: Ewa;
    e.ok = false;
    let mean = g.mean_logit.xyz;
    let log_scale = g.log_scale.xyz;
    let q_raw = g.rotation;
    if (!(finite3(mean) && finite3(log_scale) && finite4(q_raw))) {
        return e;
    }
    let w = camera_rotation();
    let p_cam = u.w0.xyz * mean.x + u.w1.xyz * mean.y + u.w2.xyz * mean.z + u.t.xyz;
    if (!finite3(p_cam) || !(p_cam.z >= u.settings.x)) {
        return e;
    }
    let quat_norm = sqrt(dot(q_raw, q_raw));
    if (!finite1(quat_norm) || !(quat_norm >= MIN_QUAT_NORM)) {
        return e;
    }
    let quat = q_raw / quat_norm;
    let rotation = rotation_from_quat(quat);
    let scale = vec3<f32>(exp_fast(log_scale.x), exp_fast(log_scale.y), exp_fast(log_scale.z));
    let rs = mat3x3<f32>(rotation[0] * scale.x, rotation[1] * scale.y, rotation[2] * scale.z);
    let cov3d = rs * transpose(rs);
    let z = p_cam.z;
    let u_raw = p_cam.x / z;
    let v_raw = p_cam.y / z;
    let uu = clamp(u_raw, u.tan_clamp.x, u.tan_clamp.y);
    let vv = clamp(v_raw, u.tan_clamp.z, u.tan_clamp.w);
    let fx = u.intrinsics.x;
    let fy = u.intrinsics.y;
    let j0 = vec3<f32>(fx / z, 0.0f, -fx * uu / z);
    let j1 = vec3<f32>(0.0f, fy / z, -fy * vv / z);
    // Row i of T = J W is Wᵀ Jᵢ.
    let t0 = transpose(w) * j0;
    let t1 = transpose(w) * j1;
    let c0 = cov3d * t0;
    let c1 = cov3d * t1;
    let blur = u.settings.y;
    let cov2d = vec3<f32>(dot(t0, c0) + blur, dot(t0, c1), dot(t1, c1) + blur);
    if (!finite3(cov2d)) {
        return e;
    }
    e.ok = true;
    e.quat = quat;
    e.quat_norm = quat_norm;
    e.rotation = rotation;
    e.scale = scale;
    e.rs = rs;
    e.cov3d = cov3d;
    e.p_cam = p_cam;
    e.uv = vec2<f32>(uu, vv);
    e.u_clamped = uu != u_raw;
    e.v_clamped = vv != v_raw;
    e.j0 = j0;
    e.j1 = j1;
    e.t0 = t0;
    e.t1 = t1;
    e.cov2d = cov2d;
    e.cov_depth = cov3d * depth_axis();
    e.depth_cross = vec2<f32>(dot(t0, e.cov_depth), dot(t1, e.cov_depth));
    return e;
}

// The depth plane's slope s = Σ₂⁻¹ c (the CPU's project::depth_slope), from the conic (a, b, c).
fn depth_slope(conic: vec3<f32>, cross: vec2<f32>) -> vec2<f32> {
    return vec2<f32>(conic.x * cross.x + conic.y * cross.y, conic.y * cross.x + conic.z * cross.y);
}

// The depth plane at an offset (dx, dy) from the mean, in the CPU's order (rasterize::RowDepth).
fn plane_depth(depth: f32, slope: vec2<f32>, dx: f32, dy: f32) -> f32 {
    return (depth + slope.y * dy) + slope.x * dx;
}

// Inverse of the symmetric 2×2 (a, b, c); w = 0 when it is not positive definite in f32.
fn conic_from_cov2d(cov: vec3<f32>) -> vec4<f32> {
    let det = cov.x * cov.z - cov.y * cov.y;
    if (!finite1(det) || !(det > 0.0f)) {
        return vec4<f32>(0.0f);
    }
    let inv = 1.0f / det;
    let conic = vec3<f32>(cov.z * inv, -cov.y * inv, cov.x * inv);
    if (!finite3(conic)) {
        return vec4<f32>(0.0f);
    }
    return vec4<f32>(conic, 1.0f);
}

// The Gaussian's power at an offset (dx, dy) from its mean, in the CPU's operation order
// (rasterize::RowPower): (−½a·dx − b·dy)·dx − ½c·dy².
fn gaussian_power(conic: vec3<f32>, dx: f32, dy: f32) -> f32 {
    let half_neg_a = -0.5f * conic.x;
    let b_dy = conic.y * dy;
    let c_term = -0.5f * conic.z * dy * dy;
    return (half_neg_a * dx - b_dy) * dx + c_term;
}

// Tiles [tx0, ty0, tx1, ty1) covered by a pixel rectangle [x0, y0, x1, y1) (empty for an empty rectangle).
fn tiles_of_rect(rect: vec4<u32>) -> vec4<u32> {
    if (rect.x >= rect.z) {
        return vec4<u32>(0u);
    }
    return vec4<u32>(rect.x / TILE_SIZE, rect.y / TILE_SIZE, (rect.z + TILE_SIZE - 1u) / TILE_SIZE,
        (rect.w + TILE_SIZE - 1u) / TILE_SIZE);
}
