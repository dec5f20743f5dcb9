//! The paper's losses (Sec. III-C) and their gradients with respect to the rendered images (and, for
//! L_scale, the log-scales). Images are row-major slices, `pixels[y * width + x]`; an optional per-pixel mask
//! restricts a term to the pixels where it is `true`. Every term is a mean over the pixels it counts, and
//! is 0 with a zero gradient when it counts none.

pub mod depth;
pub mod l1;
pub mod normal;
pub mod scale;
pub mod ssim;
pub mod total;

/// Whether pixel `p` counts under an optional mask.
#[inline]
pub(crate) fn counts(mask: Option<&[bool]>, p: usize) -> bool {
    mask.is_none_or(|m| m[p])
}

pub(crate) fn check_len(what: &str, got: usize, expected: usize) {
    assert_eq!(got, expected, "loss: {what} has {got} pixels, expected {expected}");
}

/// d|x|/dx, with 0 at 0 (the subgradient that leaves exact matches alone).
#[inline]
pub(crate) fn sign(x: f32) -> f32 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}
