//! The RoI images of Algorithm S1: the Gaussian map rendered at each [`RoiView`], the Target's id drawn in
//! red and the Anchors' in blue at their boxes' projected centres, in a small bitmap font.

use dgsg_components::frame::Intrinsics;
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{RenderOptions, SplatBackend, SplatCamera, SplatError, Subset};
use glam::Vec3;

use super::MindNode;
use super::lookatfit::RoiView;

/// Label colours: the Target red, Anchors blue (the paper's), on a white plate.
pub const TARGET_COLOR: [u8; 3] = [230, 20, 20];
pub const ANCHOR_COLOR: [u8; 3] = [20, 60, 230];
const PLATE: [u8; 3] = [255, 255, 255];

/// 3×5 digit glyphs, one row per element, bit 2 the left column.
const DIGITS: [[u8; 5]; 10] = [
    [0b111, 0b101, 0b101, 0b101, 0b111],
    [0b010, 0b110, 0b010, 0b010, 0b111],
    [0b111, 0b001, 0b111, 0b100, 0b111],
    [0b111, 0b001, 0b111, 0b001, 0b111],
    [0b101, 0b101, 0b111, 0b001, 0b001],
    [0b111, 0b100, 0b111, 0b001, 0b111],
    [0b111, 0b100, 0b111, 0b101, 0b111],
    [0b111, 0b001, 0b010, 0b010, 0b010],
    [0b111, 0b101, 0b111, 0b101, 0b111],
    [0b111, 0b101, 0b111, 0b001, 0b111],
];

/// An RGB image, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct RoiImage {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<[u8; 3]>,
    /// Where each label was drawn: (node id, its plate's top-left pixel, whether it is the Target).
    pub labels: Vec<(u32, [u32; 2], bool)>,
}

/// Pixels per glyph cell: 3×5 glyphs drawn 2× are 6×10 pixels, legible at 320×240; 3× from 640 wide.
fn glyph_scale(width: u32) -> u32 {
    if width >= 640 { 3 } else { 2 }
}

/// Renders the map at `view` and labels its Target and Anchors.
pub fn render_roi(
    view: &RoiView,
    nodes: &[MindNode],
    scene: &SplatScene,
    renderer: &dyn SplatBackend,
    intrinsics: Intrinsics,
    options: &RenderOptions,
) -> Result<RoiImage, SplatError> {
    let camera = SplatCamera { intrinsics, world_from_camera: view.world_from_camera };
    let rendered = renderer.render(scene, Subset::All, &camera, options)?.images;
    let pixels = rendered.color_u8();
    let mut image = RoiImage { width: intrinsics.width, height: intrinsics.height, pixels, labels: Vec::new() };
    let camera_from_world = view.world_from_camera.inverse();
    let project = |p: Vec3| {
        let q = camera_from_world.transform_point3(p);
        (q.z > 1e-3).then(|| intrinsics.project(q))
    };
    // Anchors first, so that the Target's label is drawn over any it overlaps.
    let labelled = view.anchors.iter().map(|&a| (a, false)).chain(std::iter::once((view.target, true)));
    for (id, is_target) in labelled {
        let Some(node) = nodes.iter().find(|n| n.id == id) else { continue };
        let Some([u, v]) = project(node.center) else { continue };
        let color = if is_target { TARGET_COLOR } else { ANCHOR_COLOR };
        if let Some(at) = draw_label(&mut image, id, u, v, color) {
            image.labels.push((id, at, is_target));
        }
    }
    Ok(image)
}

/// Draws `id` centred at (u, v) on a white plate, clamped inside the image; the plate's top-left corner.
fn draw_label(image: &mut RoiImage, id: u32, u: f32, v: f32, color: [u8; 3]) -> Option<[u32; 2]> {
    let s = glyph_scale(image.width);
    let digits: Vec<usize> = id.to_string().bytes().map(|b| (b - b'0') as usize).collect();
    // One cell of padding around the glyphs and between them.
    let (w, h) = ((digits.len() as u32 * 4 + 1) * s, 7 * s);
    if w > image.width || h > image.height || !u.is_finite() || !v.is_finite() {
        return None;
    }
    let x0 = ((u - w as f32 / 2.0).round().max(0.0) as u32).min(image.width - w);
    let y0 = ((v - h as f32 / 2.0).round().max(0.0) as u32).min(image.height - h);
    for y in y0..y0 + h {
        for x in x0..x0 + w {
            image.pixels[(y * image.width + x) as usize] = PLATE;
        }
    }
    for (i, &d) in digits.iter().enumerate() {
        for (row, bits) in DIGITS[d].iter().enumerate() {
            for col in 0..3u32 {
                if bits & (0b100 >> col) == 0 {
                    continue;
                }
                let (cx, cy) = (x0 + (1 + i as u32 * 4 + col) * s, y0 + (1 + row as u32) * s);
                for y in cy..cy + s {
                    for x in cx..cx + s {
                        image.pixels[(y * image.width + x) as usize] = color;
                    }
                }
            }
        }
    }
    Some([x0, y0])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_spell_the_id_in_its_colour_and_stay_inside_the_image() {
        let mut image = RoiImage { width: 320, height: 240, pixels: vec![[0; 3]; 320 * 240], labels: Vec::new() };
        let at = draw_label(&mut image, 17, 160.0, 120.0, TARGET_COLOR).unwrap();
        let s = glyph_scale(320);
        // "1" then "7": the 1's stem (middle column) is lit in every row, the 7's top row fully.
        let px = |x: u32, y: u32| image.pixels[((at[1] + y) * 320 + at[0] + x) as usize];
        for row in 0..5 {
            assert_eq!(px((1 + 1) * s, (1 + row) * s), TARGET_COLOR, "row {row}");
        }
        for col in 0..3 {
            assert_eq!(px((5 + col) * s, s), TARGET_COLOR);
        }
        assert_eq!(px(0, 0), PLATE);
        // Near a corner the plate is moved inside.
        let corner = draw_label(&mut image, 5, 319.0, 239.0, ANCHOR_COLOR).unwrap();
        assert!(corner[0] + 5 * s <= 320 && corner[1] + 7 * s <= 240);
    }
}
