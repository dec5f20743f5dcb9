//! The image a captioner sees: the best view's captured colour image, cropped to the instance's mask box
//! with a margin, everything outside the mask blacked out (the paper's "masked image from the best view").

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
}
