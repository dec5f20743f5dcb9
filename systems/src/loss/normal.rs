//! Normal consistency: L_normal = mean over valid pixels of 1 − ⟨N̂, N⟩, N̂ the normals of the rendered depth
//! and N those of the input depth (the pseudo ground truth), both unit length.
//!
//! Normals from depth: back-project the four neighbours of a pixel (pixel centres at +0.5) and take
//! n = (P(x+1, y) − P(x−1, y)) × (P(x, y+1) − P(x, y−1)), normalized. Central differences, so a pixel's normal
//! does not depend on its own depth and is centred on it; border pixels have no normal. In the OpenCV camera
//! n points away from the camera for a surface facing it; both maps use the same rule, so the sign cancels.

use dgsg_components::frame::Intrinsics;
use glam::Vec3;

use super::depth::valid_depth;
use super::{check_len, counts};

#[inline]
fn ray(intrinsics: &Intrinsics, x: usize, y: usize) -> Vec3 {
    Vec3::new((x as f32 + 0.5 - intrinsics.cx) / intrinsics.fx, (y as f32 + 0.5 - intrinsics.cy) / intrinsics.fy, 1.0)
}

/// The unnormalized normal at (x, y) and its two tangents, when all four neighbours are usable.
#[inline]
fn raw_normal(
    depth: &[f32],
    intrinsics: &Intrinsics,
    x: usize,
    y: usize,
    usable: impl Fn(f32) -> bool,
) -> Option<(Vec3, Vec3, Vec3)> {
    let w = intrinsics.width as usize;
    let h = intrinsics.height as usize;
    if x == 0 || y == 0 || x + 1 >= w || y + 1 >= h {
        return None;
    }
    let at = |x: usize, y: usize| depth[y * w + x];
    let (l, r, u, d) = (at(x - 1, y), at(x + 1, y), at(x, y - 1), at(x, y + 1));
    if !(usable(l) && usable(r) && usable(u) && usable(d)) {
        return None;
    }
    let a = ray(intrinsics, x + 1, y) * r - ray(intrinsics, x - 1, y) * l;
    let b = ray(intrinsics, x, y + 1) * d - ray(intrinsics, x, y - 1) * u;
    Some((a.cross(b), a, b))
}

/// Smallest squared length of a raw normal that is normalized: below it, the four points are (numerically)
/// collinear and the direction is noise.
const MIN_NORMAL_SQ: f32 = 1e-20;

/// Unit normals of a depth map (zero where there is none): neighbours must have valid depth.
pub fn normals_from_depth(depth: &[f32], intrinsics: &Intrinsics) -> Vec<[f32; 3]> {
    let (w, h) = (intrinsics.width as usize, intrinsics.height as usize);
    check_len("depth", depth.len(), w * h);
    let mut out = vec![[0.0f32; 3]; w * h];
    for y in 0..h {
        for x in 0..w {
            if let Some((n, _, _)) = raw_normal(depth, intrinsics, x, y, valid_depth)
                && n.length_squared() > MIN_NORMAL_SQ
            {
                out[y * w + x] = n.normalize().to_array();
            }
        }
    }
    out
}

/// L_normal and ∂L/∂(rendered depth). A pixel counts when it is in `mask`, the observed depth is valid at the
/// pixel and gives it a normal, and the rendered depth is positive at its four neighbours.
///
/// # Panics
/// When the slices do not have `width * height` pixels.
pub fn normal_consistency(
    rendered_depth: &[f32],
    observed_depth: &[f32],
    intrinsics: &Intrinsics,
    mask: Option<&[bool]>,
) -> (f32, Vec<f32>) {
    let (w, h) = (intrinsics.width as usize, intrinsics.height as usize);
    let n = w * h;
    check_len("rendered depth", rendered_depth.len(), n);
    if let Some(m) = mask {
        check_len("mask", m.len(), n);
    }
    let observed = normals_from_depth(observed_depth, intrinsics);
    // (pixel, unit rendered normal, raw length, tangents) of every counted pixel.
    let mut terms = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let p = y * w + x;
            if !counts(mask, p) || !valid_depth(observed_depth[p]) || observed[p] == [0.0; 3] {
                continue;
            }
            let positive = |d: f32| d > 0.0 && d.is_finite();
            let Some((raw, a, b)) = raw_normal(rendered_depth, intrinsics, x, y, positive) else { continue };
            if raw.length_squared() <= MIN_NORMAL_SQ {
                continue;
            }
            terms.push((x, y, raw, a, b));
        }
    }
    let mut grad = vec![0.0f32; n];
    if terms.is_empty() {
        return (0.0, grad);
    }
    let weight = 1.0 / terms.len() as f32;
    let mut sum = 0.0f64;
    for &(x, y, raw, a, b) in &terms {
        let p = y * w + x;
        let len = raw.length();
        let unit = raw / len;
        let target = Vec3::from_array(observed[p]);
        sum += (1.0 - unit.dot(target)) as f64;
        // ∂(1 − n̂·N)/∂n̂ = −N; through the normalization, the cross product and the back-projection.
        let v_unit = -target * weight;
        let v_raw = (v_unit - unit * unit.dot(v_unit)) / len;
        let v_a = b.cross(v_raw);
        let v_b = v_raw.cross(a);
        grad[p + 1] += ray(intrinsics, x + 1, y).dot(v_a);
        grad[p - 1] -= ray(intrinsics, x - 1, y).dot(v_a);
        grad[p + w] += ray(intrinsics, x, y + 1).dot(v_b);
        grad[p - w] -= ray(intrinsics, x, y - 1).dot(v_b);
    }
    ((sum / terms.len() as f64) as f32, grad)
}
