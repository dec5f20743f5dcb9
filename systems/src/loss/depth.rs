//! L1 depth: mean |D̂ − D| over pixels with a valid observation (D > 0 and finite; depth 0 means invalid).

use super::{check_len, counts, sign};

/// Whether an observed depth is a measurement.
#[inline]
pub fn valid_depth(d: f32) -> bool {
    d > 0.0 && d.is_finite()
}

/// The loss and ∂L/∂rendered; pixels without a valid observation (or outside `mask`) do not count.
///
/// # Panics
/// When the slices differ in length.
pub fn l1_depth(rendered: &[f32], observed: &[f32], mask: Option<&[bool]>) -> (f32, Vec<f32>) {
    check_len("observed depth", observed.len(), rendered.len());
    if let Some(m) = mask {
        check_len("mask", m.len(), rendered.len());
    }
    let valid = |p: usize| counts(mask, p) && valid_depth(observed[p]);
    let pixels = (0..rendered.len()).filter(|&p| valid(p)).count();
    let mut grad = vec![0.0f32; rendered.len()];
    if pixels == 0 {
        return (0.0, grad);
    }
    let scale = 1.0 / pixels as f32;
    let mut sum = 0.0f64;
    for p in 0..rendered.len() {
        if valid(p) {
            let d = rendered[p] - observed[p];
            sum += d.abs() as f64;
            grad[p] = sign(d) * scale;
        }
    }
    ((sum / pixels as f64) as f32, grad)
}
