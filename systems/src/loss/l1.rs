//! L1 colour: mean |Ĉ − C| over the counted pixels and the three channels.

use super::{check_len, counts, sign};

/// The loss and ∂L/∂rendered. `mask`: only pixels where it is true count (the mean is over those).
///
/// # Panics
/// When the slices differ in length.
pub fn l1_color(rendered: &[[f32; 3]], target: &[[f32; 3]], mask: Option<&[bool]>) -> (f32, Vec<[f32; 3]>) {
    check_len("target", target.len(), rendered.len());
    if let Some(m) = mask {
        check_len("mask", m.len(), rendered.len());
    }
    let pixels = (0..rendered.len()).filter(|&p| counts(mask, p)).count();
    let mut grad = vec![[0.0f32; 3]; rendered.len()];
    if pixels == 0 {
        return (0.0, grad);
    }
    let scale = 1.0 / (3 * pixels) as f32;
    // f64 sum: hundreds of thousands of small terms.
    let mut sum = 0.0f64;
    for p in 0..rendered.len() {
        if !counts(mask, p) {
            continue;
        }
        for ch in 0..3 {
            let d = rendered[p][ch] - target[p][ch];
            sum += d.abs() as f64;
            grad[p][ch] = sign(d) * scale;
        }
    }
    ((sum / (3 * pixels) as f64) as f32, grad)
}
