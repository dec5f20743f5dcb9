//! SSIM with an 11-tap Gaussian window (σ = 1.5), C1 = 0.01², C2 = 0.03², per channel, and its gradient.
//!
//! Padding: "same" size with zeros outside the image — the convolution the reference 3DGS training loss uses
//! (`conv2d(..., padding = 5)`), so the loss matches the one the paper's weights were tuned with. The value is
//! the mean of the SSIM map over the counted pixels and the three channels. (Evaluation code that wants the
//! "valid" convention can crop the map; this module is the training loss.)
//!
//! Gradient: with μx = G∗x, Exx = G∗x², Exy = G∗xy, σx² = Exx − μx², σxy = Exy − μxμy and
//! S = (2μxμy + C1)(2σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2)), the mean's gradient is
//! ∂/∂x = G∗(w·∂S/∂μx) + 2x·G∗(w·∂S/∂Exx) + y·G∗(w·∂S/∂Exy), w the per-pixel weight of the mean; the adjoint
//! of a zero-padded convolution with a symmetric kernel is the same convolution.

// Index loops on purpose: the pixel indices address several planes at once.
#![allow(clippy::needless_range_loop)]

use rayon::prelude::*;

use super::{check_len, counts};

pub const WINDOW: usize = 11;
pub const SIGMA: f32 = 1.5;
pub const C1: f32 = 0.01 * 0.01;
pub const C2: f32 = 0.03 * 0.03;
const HALF: usize = WINDOW / 2;

/// The normalized 1D window; the 2D window is its outer product.
pub fn window() -> [f32; WINDOW] {
    let mut w = [0.0f32; WINDOW];
    for (i, v) in w.iter_mut().enumerate() {
        let d = i as f32 - HALF as f32;
        *v = (-d * d / (2.0 * SIGMA * SIGMA)).exp();
    }
    let sum: f32 = w.iter().sum();
    w.map(|v| v / sum)
}

/// Separable zero-padded "same" Gaussian blur of one plane.
pub fn blur(src: &[f32], width: usize, height: usize) -> Vec<f32> {
    let w = window();
    let mut horizontal = vec![0.0f32; src.len()];
    horizontal.par_chunks_mut(width).zip(src.par_chunks(width)).for_each(|(out, row)| {
        for x in 0..width {
            let mut acc = 0.0;
            for (k, wk) in w.iter().enumerate() {
                let xs = x as isize + k as isize - HALF as isize;
                if xs >= 0 && (xs as usize) < width {
                    acc += wk * row[xs as usize];
                }
            }
            out[x] = acc;
        }
    });
    let mut out = vec![0.0f32; src.len()];
    out.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
        for (k, wk) in w.iter().enumerate() {
            let ys = y as isize + k as isize - HALF as isize;
            if ys < 0 || ys as usize >= height {
                continue;
            }
            let src_row = &horizontal[ys as usize * width..(ys as usize + 1) * width];
            for (o, s) in row.iter_mut().zip(src_row) {
                *o += wk * s;
            }
        }
    });
    out
}

/// Mean SSIM (not 1 − SSIM) over counted pixels and channels, and its gradient with respect to `rendered`.
///
/// # Panics
/// When the slices do not all have `width * height` pixels.
pub fn ssim(
    rendered: &[[f32; 3]],
    target: &[[f32; 3]],
    width: u32,
    height: u32,
    mask: Option<&[bool]>,
) -> (f32, Vec<[f32; 3]>) {
    let (w, h) = (width as usize, height as usize);
    let n = w * h;
    check_len("rendered", rendered.len(), n);
    check_len("target", target.len(), n);
    if let Some(m) = mask {
        check_len("mask", m.len(), n);
    }
    let pixels = (0..n).filter(|&p| counts(mask, p)).count();
    let mut grad = vec![[0.0f32; 3]; n];
    if pixels == 0 {
        return (0.0, grad);
    }
    let weight = 1.0 / (3 * pixels) as f32;
    let mut total = 0.0f64;
    for ch in 0..3 {
        let x: Vec<f32> = rendered.iter().map(|c| c[ch]).collect();
        let y: Vec<f32> = target.iter().map(|c| c[ch]).collect();
        let mu_x = blur(&x, w, h);
        let mu_y = blur(&y, w, h);
        let e_xx = blur(&x.iter().map(|v| v * v).collect::<Vec<_>>(), w, h);
        let e_yy = blur(&y.iter().map(|v| v * v).collect::<Vec<_>>(), w, h);
        let e_xy = blur(&x.iter().zip(&y).map(|(a, b)| a * b).collect::<Vec<_>>(), w, h);
        let mut d_mu = vec![0.0f32; n];
        let mut d_xx = vec![0.0f32; n];
        let mut d_xy = vec![0.0f32; n];
        for p in 0..n {
            if !counts(mask, p) {
                continue;
            }
            let (mx, my) = (mu_x[p], mu_y[p]);
            let sxx = e_xx[p] - mx * mx;
            let syy = e_yy[p] - my * my;
            let sxy = e_xy[p] - mx * my;
            let a1 = 2.0 * mx * my + C1;
            let a2 = 2.0 * sxy + C2;
            let b1 = mx * mx + my * my + C1;
            let b2 = sxx + syy + C2;
            let s = a1 * a2 / (b1 * b2);
            total += s as f64;
            let ds_da1 = a2 / (b1 * b2);
            let ds_da2 = a1 / (b1 * b2);
            let ds_db1 = -s / b1;
            let ds_db2 = -s / b2;
            d_mu[p] = weight * (ds_da1 * 2.0 * my - ds_da2 * 2.0 * my + ds_db1 * 2.0 * mx - ds_db2 * 2.0 * mx);
            d_xx[p] = weight * ds_db2;
            d_xy[p] = weight * 2.0 * ds_da2;
        }
        let g_mu = blur(&d_mu, w, h);
        let g_xx = blur(&d_xx, w, h);
        let g_xy = blur(&d_xy, w, h);
        for p in 0..n {
            grad[p][ch] = g_mu[p] + 2.0 * x[p] * g_xx[p] + y[p] * g_xy[p];
        }
    }
    ((total / (3 * pixels) as f64) as f32, grad)
}

/// Mean SSIM over the pixels of `mask` (all three channels), the value only: for scoring, not training.
/// Computed on the mask's box grown by the window's half-width, so its cost is the object's, not the
/// image's; the window sees the same neighbourhood as on the whole image except where the box meets the
/// image border (zero padding there, as in [`ssim`]). 0 for an empty mask.
///
/// # Panics
/// When the slices do not all have `width * height` pixels.
pub fn masked_ssim_value(rendered: &[[f32; 3]], target: &[[f32; 3]], width: u32, height: u32, mask: &[bool]) -> f32 {
    let (w, h) = (width as usize, height as usize);
    check_len("rendered", rendered.len(), w * h);
    check_len("target", target.len(), w * h);
    check_len("mask", mask.len(), w * h);
    let (mut x0, mut y0, mut x1, mut y1) = (w, h, 0, 0);
    for (p, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
        let (x, y) = (p % w, p / w);
        (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x + 1), y1.max(y + 1));
    }
    if x1 <= x0 {
        return 0.0;
    }
    let (x0, y0) = (x0.saturating_sub(HALF), y0.saturating_sub(HALF));
    let (x1, y1) = ((x1 + HALF).min(w), (y1 + HALF).min(h));
    let (cw, ch) = (x1 - x0, y1 - y0);
    let crop = |src: &[[f32; 3]], c: usize| -> Vec<f32> {
        (y0..y1).flat_map(|y| (x0..x1).map(move |x| (y, x))).map(|(y, x)| src[y * w + x][c]).collect()
    };
    let inside: Vec<bool> = (y0..y1).flat_map(|y| (x0..x1).map(move |x| mask[y * w + x])).collect();
    let pixels = inside.iter().filter(|m| **m).count();
    let mut total = 0.0f64;
    for c in 0..3 {
        let x = crop(rendered, c);
        let y = crop(target, c);
        let mu_x = blur(&x, cw, ch);
        let mu_y = blur(&y, cw, ch);
        let e_xx = blur(&x.iter().map(|v| v * v).collect::<Vec<_>>(), cw, ch);
        let e_yy = blur(&y.iter().map(|v| v * v).collect::<Vec<_>>(), cw, ch);
        let e_xy = blur(&x.iter().zip(&y).map(|(a, b)| a * b).collect::<Vec<_>>(), cw, ch);
        for p in (0..cw * ch).filter(|&p| inside[p]) {
            let (mx, my) = (mu_x[p], mu_y[p]);
            let (sxx, syy, sxy) = (e_xx[p] - mx * mx, e_yy[p] - my * my, e_xy[p] - mx * my);
            let s = (2.0 * mx * my + C1) * (2.0 * sxy + C2) / ((mx * mx + my * my + C1) * (sxx + syy + C2));
            total += s as f64;
        }
    }
    (total / (3 * pixels) as f64) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(w: usize, h: usize, seed: u32) -> Vec<[f32; 3]> {
        (0..w * h)
            .map(|i| {
                let v = ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) as f32 / (1u32 << 24) as f32;
                [v, 0.5 * v + 0.2, 1.0 - v]
            })
            .collect()
    }

    #[test]
    fn masked_value_matches_the_full_ssim_and_depends_only_on_the_masks_neighbourhood() {
        let (w, h) = (40usize, 30usize);
        let (a, b) = (image(w, h, 1), image(w, h, 99));
        let all = vec![true; w * h];
        let full = ssim(&a, &b, w as u32, h as u32, Some(&all)).0;
        assert!((masked_ssim_value(&a, &b, w as u32, h as u32, &all) - full).abs() < 1e-5);
        assert!((masked_ssim_value(&a, &a, w as u32, h as u32, &all) - 1.0).abs() < 1e-5);
        // A mask in the middle: the value is the full map's mean over the mask (the crop keeps the window).
        let mut mask = vec![false; w * h];
        for y in 12..18 {
            for x in 15..25 {
                mask[y * w + x] = true;
            }
        }
        let inside = ssim(&a, &b, w as u32, h as u32, Some(&mask)).0;
        assert!((masked_ssim_value(&a, &b, w as u32, h as u32, &mask) - inside).abs() < 1e-5);
        // Changing pixels far from the mask changes nothing.
        let mut far = b.clone();
        far[0] = [0.0; 3];
        far[w * h - 1] = [1.0; 3];
        assert_eq!(
            masked_ssim_value(&a, &b, w as u32, h as u32, &mask),
            masked_ssim_value(&a, &far, w as u32, h as u32, &mask)
        );
        assert_eq!(masked_ssim_value(&a, &b, w as u32, h as u32, &vec![false; w * h]), 0.0);
    }
}
