//! The image a captioner sees: the best view's captured colour image, cropped to the instance's mask box
//! with a margin, everything outside the mask blacked out (the paper's "masked image from the best view"),
//! and the colour that view observed inside the mask, which the offline caption names.

use dgsg_components::image::ColorImage;
use dgsg_components::instance::MaskCrop;
use dgsg_components::keyframe::ArchivedView;

/// Margin around the mask box, as a fraction of the box's larger side: a little context for the shape's
/// outline without showing the neighbours.
const CROP_MARGIN: f32 = 0.1;

/// The masked crop of `view` for `mask`; `None` when the view has no decodable image or the mask is empty.
pub fn masked_view(view: &ArchivedView, mask: &MaskCrop) -> Option<ColorImage> {
    if view.color_jpeg.is_empty() || mask.area() == 0 {
        return None;
    }
    let decoded = image::load_from_memory_with_format(&view.color_jpeg, image::ImageFormat::Jpeg).ok()?.to_rgb8();
    let (w, h) = decoded.dimensions();
    let [x0, y0, x1, y1] = mask.bbox;
    let margin = (CROP_MARGIN * (x1 - x0).max(y1 - y0) as f32).ceil() as u32;
    let (cx0, cy0) = (x0.saturating_sub(margin), y0.saturating_sub(margin));
    let (cx1, cy1) = ((x1 + margin).min(w), (y1 + margin).min(h));
    if cx1 <= cx0 || cy1 <= cy0 {
        return None;
    }
    let mut pixels = Vec::with_capacity(((cx1 - cx0) * (cy1 - cy0)) as usize);
    for y in cy0..cy1 {
        for x in cx0..cx1 {
            pixels.push(if mask.contains(x, y) { decoded.get_pixel(x, y).0 } else { [0, 0, 0] });
        }
    }
    ColorImage::from_pixels(cx1 - cx0, cy1 - cy0, pixels)
}

/// The archived view's colour image, decoded; `None` without a decodable one.
pub fn decode_view(view: &ArchivedView) -> Option<image::RgbImage> {
    if view.color_jpeg.is_empty() {
        return None;
    }
    Some(image::load_from_memory_with_format(&view.color_jpeg, image::ImageFormat::Jpeg).ok()?.to_rgb8())
}

/// The fewest mask pixels whose colour is trusted: below that the mask is a sliver along an edge, where
/// the pixels blend the object with what is behind it.
const MIN_COLOR_PIXELS: usize = 16;

/// The colour `image` observed inside `mask`, sRGB in [0, 1]: the mean colour (its hue and saturation;
/// a textured surface's mean is the mix it reads as) brought to the brightness of the upper quartile of
/// the mask's pixels. Shading only darkens, and the faces turned to the light are the closest to the
/// surface's own colour; a mean alone names most things in the shade "dark". `None` for a mask of fewer
/// than [`MIN_COLOR_PIXELS`] pixels inside the image.
pub fn observed_color(image: &image::RgbImage, mask: &MaskCrop) -> Option<[f32; 3]> {
    let (w, h) = image.dimensions();
    let [x0, y0, x1, y1] = mask.bbox;
    let mut sum = [0.0f64; 3];
    let mut values: Vec<u8> = Vec::new();
    for y in y0..y1.min(h) {
        for x in x0..x1.min(w) {
            if mask.contains(x, y) {
                let p = image.get_pixel(x, y).0;
                for (s, c) in sum.iter_mut().zip(p) {
                    *s += f64::from(c);
                }
                values.push(p[0].max(p[1]).max(p[2]));
            }
        }
    }
    if values.len() < MIN_COLOR_PIXELS {
        return None;
    }
    let n = values.len() as f64;
    let mean = sum.map(|s| (s / n / 255.0) as f32);
    let mean_value = mean[0].max(mean[1]).max(mean[2]);
    let upper = values.len() * 3 / 4;
    let quartile = f32::from(*values.select_nth_unstable(upper).1) / 255.0;
    if mean_value <= 0.0 {
        return Some(mean);
    }
    // Scaling all three channels keeps the hue and the saturation.
    let scale = (quartile / mean_value).max(1.0);
    Some(mean.map(|c| (c * scale).min(1.0)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use dgsg_components::Intrinsics;
    use dgsg_components::image::{DepthImage, MaskImage};

    #[test]
    fn crop_keeps_the_mask_pixels_and_blacks_out_the_rest() {
        let (w, h) = (64u32, 48u32);
        let rgb: Vec<u8> = (0..w * h).flat_map(|_| [200u8, 40, 40]).collect();
        let mut jpeg = Vec::new();
        let encoder = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95);
        image::ImageEncoder::write_image(encoder, &rgb, w, h, image::ExtendedColorType::Rgb8).unwrap();
        let view = ArchivedView {
            world_from_camera: glam::Affine3A::IDENTITY,
            intrinsics: Intrinsics { width: w, height: h, fx: 50.0, fy: 50.0, cx: 32.0, cy: 24.0 },
            depth: DepthImage::filled(1, 1, 0.0),
            depth_stride: 64,
            color_jpeg: jpeg,
        };
        let mut mask = MaskImage::filled(w, h, false);
        for y in 10..20 {
            for x in 20..40 {
                let i = mask.index(x, y);
                mask.pixels[i] = true;
            }
        }
        let crop = MaskCrop::from_mask(&mask, [20, 10, 40, 20]);
        assert_eq!(crop.area(), 200);
        let out = masked_view(&view, &crop).unwrap();
        // 20×10 box, margin ceil(0.1·20) = 2 on each side.
        assert_eq!((out.width, out.height), (24, 14));
        let inside = out.get(12, 7);
        assert!(inside[0] > 150 && inside[1] < 90, "{inside:?}");
        assert_eq!(*out.get(0, 0), [0, 0, 0]);
        let empty = MaskCrop::from_mask(&MaskImage::filled(w, h, false), [0, 0, 4, 4]);
        assert!(masked_view(&view, &empty).is_none());
    }

    #[test]
    fn observed_colour_keeps_the_hue_at_the_lit_brightness() {
        // Half of the mask lit (200, 100, 50), half in the shade at 60 %: the mean's hue, the lit value.
        let mut image = image::RgbImage::new(8, 8);
        let mut mask = MaskImage::filled(8, 8, false);
        for y in 0..8 {
            for x in 0..8 {
                let lit = x < 4;
                image.put_pixel(x, y, image::Rgb(if lit { [200, 100, 50] } else { [120, 60, 30] }));
                let i = mask.index(x, y);
                mask.pixels[i] = y < 6;
            }
        }
        let crop = MaskCrop::from_mask(&mask, [0, 0, 8, 6]);
        let c = observed_color(&image, &crop).unwrap();
        assert!((c[0] - 200.0 / 255.0).abs() < 1e-3, "{c:?}");
        assert!((c[1] / c[0] - 0.5).abs() < 1e-3 && (c[2] / c[0] - 0.25).abs() < 1e-3, "{c:?}");
        let sliver = MaskCrop::from_mask(&mask, [0, 0, 2, 2]);
        assert!(observed_color(&image, &sliver).is_none(), "4 pixels are too few");
    }
}
