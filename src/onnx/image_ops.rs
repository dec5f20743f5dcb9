//! The pixel work the perception models share: bilinear sampling and the "fit into a square, pad the rest"
//! resize that SAM's encoder and the CLIP crops use.

use dgsg_components::image::ColorImage;

/// The colour at a continuous pixel position (pixel centres at integers), clamped at the borders; 0–255.
pub fn sample_bilinear(color: &ColorImage, x: f32, y: f32) -> [f32; 3] {
    let (w, h) = (color.width as usize, color.height as usize);
    if w == 0 || h == 0 {
        return [0.0; 3];
    }
    let x = x.clamp(0.0, (w - 1) as f32);
    let y = y.clamp(0.0, (h - 1) as f32);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let at = |xx: usize, yy: usize| color.pixels[yy * w + xx];
    let mut out = [0.0; 3];
    for (c, value) in out.iter_mut().enumerate() {
        let top = at(x0, y0)[c] as f32 * (1.0 - fx) + at(x1, y0)[c] as f32 * fx;
        let bottom = at(x0, y1)[c] as f32 * (1.0 - fx) + at(x1, y1)[c] as f32 * fx;
        *value = top * (1.0 - fy) + bottom * fy;
    }
    out
}

/// A float RGB image (0–255) with a mask, row-major: a crop, or a whole frame.
pub struct RgbView<'a> {
    pub width: usize,
    pub height: usize,
    pub rgb: &'a [[f32; 3]],
    /// `None`: every pixel counts.
    pub mask: Option<&'a [bool]>,
}

/// `view` resized (bilinear) so that its longer side is `side`, placed at the top-left (`centred = false`,
/// SAM) or centred (CLIP crops) in a `side`×`side` square; each pixel becomes (value − mean) / std per channel
/// (value in 0–255), and pixels outside the image or the mask become `fill` (before normalization). Planar
/// `[3, side, side]`. Returns the scale from view pixels to square pixels and the offset.
pub fn fit_square(
    view: &RgbView,
    side: usize,
    centred: bool,
    mean: [f32; 3],
    std: [f32; 3],
    fill: [f32; 3],
) -> (Vec<f32>, f32, [f32; 2]) {
    let plane = side * side;
    let mut out = vec![0.0; 3 * plane];
    for c in 0..3 {
        out[c * plane..(c + 1) * plane].fill((fill[c] - mean[c]) / std[c]);
    }
    let (w, h) = (view.width.max(1), view.height.max(1));
    if view.width == 0 || view.height == 0 || view.rgb.len() != view.width * view.height {
        return (out, 1.0, [0.0; 2]);
    }
    let scale = side as f32 / w.max(h) as f32;
    let (inner_w, inner_h) =
        (((w as f32 * scale).round() as usize).clamp(1, side), ((h as f32 * scale).round() as usize).clamp(1, side));
    let offset = if centred { [((side - inner_w) / 2) as f32, ((side - inner_h) / 2) as f32] } else { [0.0; 2] };
    for y in 0..inner_h {
        let sy = ((y as f32 + 0.5) / scale - 0.5).clamp(0.0, (h - 1) as f32);
        let (y0, y1, fy) = (sy.floor() as usize, (sy.floor() as usize + 1).min(h - 1), sy - sy.floor());
        for x in 0..inner_w {
            let sx = ((x as f32 + 0.5) / scale - 0.5).clamp(0.0, (w - 1) as f32);
            let (x0, x1, fx) = (sx.floor() as usize, (sx.floor() as usize + 1).min(w - 1), sx - sx.floor());
            let pixel = |xx: usize, yy: usize| {
                let i = yy * w + xx;
                if view.mask.is_some_and(|m| !m[i]) { fill } else { view.rgb[i] }
            };
            let (a, b, cc, d) = (pixel(x0, y0), pixel(x1, y0), pixel(x0, y1), pixel(x1, y1));
            let at = (y + offset[1] as usize) * side + x + offset[0] as usize;
            for c in 0..3 {
                let value = (a[c] * (1.0 - fx) + b[c] * fx) * (1.0 - fy) + (cc[c] * (1.0 - fx) + d[c] * fx) * fy;
                out[c * plane + at] = (value - mean[c]) / std[c];
            }
        }
    }
    (out, scale, offset)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_square_scales_the_long_side_and_fills_the_rest() {
        // A 4×2 image, left half red, right half blue, into 8×8: 8×4 at the top, the bottom filled.
        let rgb: Vec<[f32; 3]> =
            (0..8).map(|i| if i % 4 < 2 { [255.0, 0.0, 0.0] } else { [0.0, 0.0, 255.0] }).collect();
        let view = RgbView { width: 4, height: 2, rgb: &rgb, mask: None };
        let (out, scale, offset) = fit_square(&view, 8, false, [0.0; 3], [1.0; 3], [7.0; 3]);
        assert_eq!((scale, offset), (2.0, [0.0, 0.0]));
        assert_eq!(out[0], 255.0);
        assert_eq!(out[2 * 64 + 7], 255.0);
        assert_eq!(out[6 * 8 + 3], 7.0);
        let (_, _, offset) = fit_square(&view, 8, true, [0.0; 3], [1.0; 3], [0.0; 3]);
        assert_eq!(offset, [0.0, 2.0]);
        // Masked pixels take the fill.
        let mask = [false; 8];
        let view = RgbView { mask: Some(&mask), ..view };
        let (out, ..) = fit_square(&view, 8, false, [1.0; 3], [2.0; 3], [5.0; 3]);
        assert!(out.iter().all(|&v| v == 2.0));
    }
}
