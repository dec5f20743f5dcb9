// One Adam step per scene row, on the rows and moments the device holds: the CPU's dgsg_systems::optim::adam
// step for step — the same rule for which rows step, each row's own step count for the bias correction, the
// same operations in the same order — so the two agree to rounding. A row that steps is also written to
// `entries` (row, step count, parameters, moments) for the host's copy of the scene; its slot comes from an
// atomic counter, so the entries' order varies from run to run, but the host applies them by row and the
// result does not.

struct AdamUniforms {
    // Learning rates of the mean, log-scale, rotation and sh0 groups.
    lr: vec4<f32>,
    // The opacity logit's learning rate, β1, β2, ε.
    lr_opacity_betas: vec4<f32>,
    // Rows; flags (ADAM_SCALE_GRADS: `extras` starts with three log-scale gradients per row, ADAM_FROZEN:
    // `extras` holds one frozen bit per row from word `frozen_at`); frozen_at; 0.
    counts: vec4<u32>,
}

@group(0) @binding(0) var<uniform> step_config: AdamUniforms;
@group(0) @binding(1) var<storage, read_write> rows: array<GaussianRow>;
@group(0) @binding(2) var<storage, read> v_rows: array<GaussianRow>;
@group(0) @binding(3) var<storage, read> extras: array<u32>;
// Row r's first moment at 2r, its second at 2r + 1, in the rows' layout.
@group(0) @binding(4) var<storage, read_write> moments: array<GaussianRow>;
@group(0) @binding(5) var<storage, read_write> steps: array<u32>;
@group(0) @binding(6) var<storage, read_write> entry_count: atomic<u32>;
@group(0) @binding(7) var<storage, read_write> entries: array<u32>;

// b^t by squaring, as Rust's f32::powi (compiler-builtins' __powisf2): the same products in the same order,
// so the bias corrections are the host's bit for bit.
fn powi(base: f32, exponent: u32) -> f32 {
    var a = base;
    var b = exponent;
    var r = 1.0f;
    loop {
        if (b & 1u) != 0u {
            r = r * a;
        }
        b = b >> 1u;
        if b == 0u {
            break;
        }
        a = a * a;
    }
    return r;
}

fn nonzero4(v: vec4<f32>) -> bool {
    return any(v != vec4<f32>(0.0));
}

// One group's values after a step.
struct Stepped {
    p: vec4<f32>,
    m: vec4<f32>,
    v: vec4<f32>,
}

// One group's update: m ← β1·m + (1 − β1)·g, v ← β2·v + (1 − β2)·g², p ← p − lr·m̂ / (√v̂ + ε).
fn step4(p: vec4<f32>, m: vec4<f32>, v: vec4<f32>, g: vec4<f32>, lr: vec4<f32>, c1: f32, c2: f32) -> Stepped {
    let b1 = step_config.lr_opacity_betas.y;
    let b2 = step_config.lr_opacity_betas.z;
    let eps = step_config.lr_opacity_betas.w;
    let m_next = b1 * m + (1.0 - b1) * g;
    let v_next = b2 * v + (1.0 - b2) * g * g;
    let m_hat = m_next / c1;
    let v_hat = v_next / c2;
    return Stepped(p - lr * m_hat / (sqrt(v_hat) + eps), m_next, v_next);
}

fn write4(at: u32, v: vec4<f32>) {
    entries[at] = bitcast<u32>(v.x);
    entries[at + 1u] = bitcast<u32>(v.y);
    entries[at + 2u] = bitcast<u32>(v.z);
    entries[at + 3u] = bitcast<u32>(v.w);
}

fn write_row(at: u32, row: GaussianRow) {
    write4(at, row.mean_logit);
    write4(at + 4u, row.log_scale);
    write4(at + 8u, row.rotation);
    write4(at + 12u, row.sh0);
}

@compute @workgroup_size(BLOCK)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let row = flat_index(gid, groups);
    if row >= step_config.counts.x {
        return;
    }
    var g = v_rows[row];
    // The padding lanes carry nothing.
    g.log_scale.w = 0.0;
    g.sh0.w = 0.0;
    if (step_config.counts.y & ADAM_SCALE_GRADS) != 0u {
        let at = 3u * row;
        g.log_scale += vec4<f32>(bitcast<f32>(extras[at]), bitcast<f32>(extras[at + 1u]), bitcast<f32>(extras[at + 2u]), 0.0);
    }
    if (step_config.counts.y & ADAM_FROZEN) != 0u && ((extras[step_config.counts.z + row / 32u] >> (row % 32u)) & 1u) != 0u {
        return;
    }
    // The host's rule: every gradient finite and not all zero (a row outside the view keeps still instead
    // of coasting on old momentum; a non-finite gradient cannot poison the moments).
    let finite = finite4(g.mean_logit) && finite4(g.log_scale) && finite4(g.rotation) && finite4(g.sh0);
    let nonzero = nonzero4(g.mean_logit) || nonzero4(g.log_scale) || nonzero4(g.rotation) || nonzero4(g.sh0);
    if !finite || !nonzero {
        return;
    }
    let t = steps[row] + 1u;
    steps[row] = t;
    let c1 = 1.0 - powi(step_config.lr_opacity_betas.y, t);
    let c2 = 1.0 - powi(step_config.lr_opacity_betas.z, t);

    let p = rows[row];
    let m = moments[2u * row];
    let v = moments[2u * row + 1u];
    let lr_mean_logit = vec4<f32>(step_config.lr.xxx, step_config.lr_opacity_betas.x);
    // The padding lanes' learning rate is 0, so they stay as uploaded.
    let lr_log_scale = vec4<f32>(step_config.lr.yyy, 0.0);
    let lr_sh0 = vec4<f32>(step_config.lr.www, 0.0);
    let a = step4(p.mean_logit, m.mean_logit, v.mean_logit, g.mean_logit, lr_mean_logit, c1, c2);
    let b = step4(p.log_scale, m.log_scale, v.log_scale, g.log_scale, lr_log_scale, c1, c2);
    let c = step4(p.rotation, m.rotation, v.rotation, g.rotation, vec4<f32>(step_config.lr.z), c1, c2);
    let d = step4(p.sh0, m.sh0, v.sh0, g.sh0, lr_sh0, c1, c2);
    let p_next = GaussianRow(a.p, b.p, c.p, d.p);
    let m_next = GaussianRow(a.m, b.m, c.m, d.m);
    let v_next = GaussianRow(a.v, b.v, c.v, d.v);
    rows[row] = p_next;
    moments[2u * row] = m_next;
    moments[2u * row + 1u] = v_next;

    let at = atomicAdd(&entry_count, 1u) * ADAM_ENTRY_WORDS;
    entries[at] = row;
    entries[at + 1u] = t;
    write_row(at + 2u, p_next);
    write_row(at + 18u, m_next);
    write_row(at + 34u, v_next);
}
