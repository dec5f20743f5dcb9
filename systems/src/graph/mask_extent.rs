//! A node's box at the resolution of its masks: the surface the instance's masks cover, read back from the
//! archived depth, bounds the object across each view's line of sight.
//!
//! A node's box from its Gaussians ([`super::bounds::extent_box`]) resolves an outline to the voxels the
//! Gaussians were seeded on (3 cm): a 4 cm book on a shelf, seen from its spine, holds one column of voxels
//! across its thickness, and once the Gaussians lie flat on the surface each adds only a fraction of its own
//! width (`graph.box_sigmas`), so the living room's book_3 measured 2.3 cm for 4. A mask resolves the same
//! outline to a pixel (a few millimetres), and the observed depth under it places each mask pixel in the
//! world. Along a view's line of sight such a point is as good as the depth (the sensor's noise, a
//! centimetre at 3 m) and says nothing of the object's far side; across it, it is as good as the mask. So a
//! view bounds only the world axes that lie nearly across its line of sight ([`MAX_AXIS_ALONG_RAY`]), and
//! the box only grows: what the Gaussians reach stays in.

use dgsg_components::instance::ViewObservation;
use dgsg_components::keyframe::{ArchivedView, ViewArchive};
use glam::Vec3;

/// A view bounds world axis a only where |cos| of the angle between its line of sight and a is at most
/// this: the axis within 30° of the image plane, where a depth error moves a point along a by at most half
/// of it. The tabletop's and the office's cameras look down at 30–45°, so their views bound x and y and
/// leave z (a table top's height, a keyboard's thickness) to the Gaussians, whose depth term averages the
/// noise out over many frames where a mask's quantile would take its extreme.
pub const MAX_AXIS_ALONG_RAY: f32 = 0.5;

/// What a mask point must be to bound a box, and which of a view's points bound it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    /// Metres: only points within this of the box count.
    pub margin: f32,
    /// Metres: only points where a pixel of the view spans at most this count.
    pub max_pixel: f32,
    /// Each view's extent spans this quantile of its points to its complement (nearest rank).
    pub quantile: f32,
}

/// `[min, max]` grown on each axis to the median over the `views` (indices into `observations`) that bound
/// that axis of each view's extent of its mask points (see the module summary): the `q` to `1 − q`
/// quantiles of the points within `margin` of `[min, max]`, so a mask that spilled past an occlusion edge
/// onto what lies behind (its depth is the background's), or a depth hole's neighbour, cannot stretch it.
/// The median and not the union: a detector's mask is dilated in some views (the scenario oracle's by a
/// pixel in a third of them) and merged with a neighbour in a few, and a pixel of a dilated mask lands on
/// what the object touches, within the margin: pooled, a desk's mask took the laptop on it into its box
/// (its top 2 cm up, the laptop then resting on that) and the binders on a shelf grew by their neighbours
/// (7 → 9 cm). Views the archive does not hold, or with fewer than [`MIN_VIEW_POINTS`] points, are left
/// out; with no view on an axis it stays as it was.
pub fn grown_to_masks(
    min: Vec3,
    max: Vec3,
    observations: &[ViewObservation],
    views: &[usize],
    archive: &ViewArchive,
    limits: Limits,
) -> (Vec3, Vec3) {
    let Limits { margin, max_pixel, quantile: q } = limits;
    let (lo, hi) = (min - Vec3::splat(margin), max + Vec3::splat(margin));
    let mut lows: [Vec<f32>; 3] = Default::default();
    let mut highs: [Vec<f32>; 3] = Default::default();
    for &i in views {
        let observation = &observations[i];
        let Some(view) = archive.0.get(&observation.view) else {
            continue;
        };
        // The line of sight to the box's centre stands for the whole object: it subtends a few degrees.
        let eye = Vec3::from(view.world_from_camera.translation);
        let Some(sight) = ((min + max) / 2.0 - eye).try_normalize() else {
            continue;
        };
        let bounded: Vec<usize> = (0..3).filter(|&a| sight[a].abs() <= MAX_AXIS_ALONG_RAY).collect();
        if bounded.is_empty() {
            continue;
        }
        // A pixel of this view at depth z spans z / f: the mask bounds the box only where that is at most
        // `max_pixel` (a detector's mask edge is a pixel off either way).
        let max_depth = max_pixel * view.intrinsics.fx.min(view.intrinsics.fy);
        let points: Vec<Vec3> =
            mask_points(observation, view, max_depth).filter(|p| p.cmpge(lo).all() && p.cmple(hi).all()).collect();
        if points.len() < MIN_VIEW_POINTS {
            continue;
        }
        // Nearest-rank quantiles per axis, as the Gaussians' box takes them.
        let Some((low, high)) = super::bounds::robust_box(&points, q) else { continue };
        for &a in &bounded {
            lows[a].push(low[a]);
            highs[a].push(high[a]);
        }
    }
    let (mut min, mut max) = (min, max);
    for a in 0..3 {
        if lows[a].is_empty() {
            continue;
        }
        // Of an even count the middle value that reaches less far, on either side.
        lows[a].iter_mut().for_each(|v| *v = -*v);
        min[a] = min[a].min(-lower_median(&mut lows[a]));
        max[a] = max[a].max(lower_median(&mut highs[a]));
    }
    (min, max)
}

/// A view with fewer mask points than this inside the margin says nothing of the object's extent: its mask
/// caught a sliver of it (the edge of the image, an occluder in front) or lies elsewhere.
pub const MIN_VIEW_POINTS: usize = 16;

/// The median of a non-empty set, the lower of the two middle values of an even one.
fn lower_median(values: &mut [f32]) -> f32 {
    let k = (values.len() - 1) / 2;
    *values.select_nth_unstable_by(k, f32::total_cmp).1
}

/// The world points of `observation`'s mask pixels, each at the archived depth nearest to it that the mask
/// also covers: the archive keeps one depth sample per `depth_stride`² cell (its centre pixel), and at an
/// outline the cell's own sample may lie on what is behind the object. A pixel with no such sample in its
/// cell or the eight around it (a depth hole), or whose depth is beyond `max_depth`, gives no point.
pub fn mask_points<'a>(
    observation: &'a ViewObservation,
    view: &'a ArchivedView,
    max_depth: f32,
) -> impl Iterator<Item = Vec3> + 'a {
    let mask = &observation.mask;
    let stride = view.depth_stride.max(1);
    let (cells_x, cells_y) = (view.depth.width, view.depth.height);
    let k = view.intrinsics;
    let [x0, y0, x1, y1] = mask.bbox;
    // The depth sample of cell (cx, cy) when the mask covers its pixel and it measured something.
    let sample = move |cx: u32, cy: u32| -> Option<(u32, u32, f32)> {
        if cx >= cells_x || cy >= cells_y {
            return None;
        }
        let (sx, sy) = ((cx * stride + stride / 2).min(k.width - 1), (cy * stride + stride / 2).min(k.height - 1));
        let z = *view.depth.get(cx, cy);
        (z > 0.0 && z.is_finite() && mask.contains(sx, sy)).then_some((sx, sy, z))
    };
    (y0..y1).flat_map(move |v| (x0..x1).map(move |u| (u, v))).filter(move |&(u, v)| mask.contains(u, v)).filter_map(
        move |(u, v)| {
            let (cx, cy) = (u / stride, v / stride);
            let z = sample(cx, cy).map(|(_, _, z)| z).or_else(|| {
                let mut nearest: Option<(u32, f32)> = None;
                for ny in cy.saturating_sub(1)..=cy + 1 {
                    for nx in cx.saturating_sub(1)..=cx + 1 {
                        if let Some((sx, sy, z)) = sample(nx, ny) {
                            let d = sx.abs_diff(u).pow(2) + sy.abs_diff(v).pow(2);
                            if nearest.is_none_or(|(best, _)| d < best) {
                                nearest = Some((d, z));
                            }
                        }
                    }
                }
                nearest.map(|(_, z)| z)
            })?;
            if z > max_depth {
                return None;
            }
            // The pixel's centre.
            let camera = k.unproject(u as f32 + 0.5, v as f32 + 0.5, z);
            Some(view.world_from_camera.transform_point3(camera))
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use dgsg_components::frame::Intrinsics;
    use dgsg_components::image::{DepthImage, MaskImage};
    use dgsg_components::instance::MaskCrop;
    use dgsg_components::keyframe::ViewKey;
    use glam::{Affine3A, Mat3};

    const STRIDE: u32 = 4;
    /// A 3 cm margin, 1 cm pixels at most (the camera's are 5 mm at 1 m), the extremes of each view.
    const LIMITS: Limits = Limits { margin: 0.03, max_pixel: 0.01, quantile: 0.0 };

    /// A 200 × 200 camera 1 m over the world's origin looking down −z (camera x = world x, camera y =
    /// world −y): a pixel is 5 mm at the floor. Archived depth 1 m, except 3 m (the floor far below) from
    /// pixel column `far_from` on.
    fn view(far_from: u32) -> ArchivedView {
        let intrinsics = Intrinsics { fx: 200.0, fy: 200.0, cx: 100.0, cy: 100.0, width: 200, height: 200 };
        let rotation = Mat3::from_cols(Vec3::X, -Vec3::Y, -Vec3::Z);
        let world_from_camera = Affine3A::from_mat3_translation(rotation, Vec3::new(0.0, 0.0, 1.0));
        let mut depth = DepthImage::filled(200 / STRIDE, 200 / STRIDE, 1.0);
        for y in 0..depth.height {
            for x in far_from / STRIDE..depth.width {
                let i = depth.index(x, y);
                depth.pixels[i] = 3.0;
            }
        }
        ArchivedView { world_from_camera, intrinsics, depth, depth_stride: STRIDE, color_jpeg: Vec::new() }
    }

    fn observation(view: &ArchivedView, columns: std::ops::Range<u32>, rows: std::ops::Range<u32>) -> ViewObservation {
        observation_in(0, view, columns, rows)
    }

    fn observation_in(
        frame: usize,
        view: &ArchivedView,
        columns: std::ops::Range<u32>,
        rows: std::ops::Range<u32>,
    ) -> ViewObservation {
        let mut mask = MaskImage::filled(200, 200, false);
        for y in rows {
            for x in columns.clone() {
                let i = mask.index(x, y);
                mask.pixels[i] = true;
            }
        }
        ViewObservation {
            view: ViewKey { session: 0, frame },
            world_from_camera: view.world_from_camera,
            mask_pixels: mask.pixels.iter().filter(|&&m| m).count() as u32,
            image_pixels: 200 * 200,
            label: None,
            mask: MaskCrop::from_mask(&mask, [0, 0, 200, 200]),
        }
    }

    /// The object's rows (y 5..−5 cm) in one view whose mask covers `columns`, and the archive holding it.
    fn seen_once(far_from: u32, columns: std::ops::Range<u32>) -> ([ViewObservation; 1], ViewArchive) {
        let view = view(far_from);
        let observations = [observation(&view, columns, 90..110)];
        let mut archive = ViewArchive::default();
        archive.0.insert(observations[0].view, view);
        (observations, archive)
    }

    #[test]
    fn a_box_grows_to_its_masks_across_the_line_of_sight_only() {
        // An object 20 × 10 cm seen from above: mask columns 80..120 (x −10..10 cm), rows 90..110 (y 5..−5 cm);
        // its Gaussians' box 16 × 6 cm, its top 5 mm under the surface the depth sees.
        let (observations, archive) = seen_once(200, 80..120);
        let (min, max) = (Vec3::new(-0.08, -0.03, -0.01), Vec3::new(0.08, 0.03, -0.005));
        let (grown_min, grown_max) = grown_to_masks(min, max, &observations, &[0], &archive, LIMITS);
        // The outermost pixels' centres: (80.5 − 100) / 200 = −9.75 cm, (119.5 − 100) / 200 = 9.75 cm.
        assert!((grown_min.x + 0.0975).abs() < 1e-4 && (grown_max.x - 0.0975).abs() < 1e-4, "{grown_min} {grown_max}");
        assert!((grown_min.y + 0.0475).abs() < 1e-4 && (grown_max.y - 0.0475).abs() < 1e-4, "{grown_min} {grown_max}");
        // z lies along the line of sight: the depth does not move the box's top.
        assert_eq!((grown_min.z, grown_max.z), (min.z, max.z));
    }

    #[test]
    fn a_mask_spilled_onto_the_background_does_not_stretch_the_box() {
        // The same object; its mask spills 6 pixels past its right edge (columns 120..126) onto the floor
        // 2 m below, whose depth the archive holds from column 120 on.
        let (observations, archive) = seen_once(120, 80..126);
        let (min, max) = (Vec3::new(-0.08, -0.03, -0.01), Vec3::new(0.08, 0.03, 0.0));
        let (grown_min, grown_max) = grown_to_masks(min, max, &observations, &[0], &archive, LIMITS);
        // The spill's pixels take the floor's depth and fall outside the margin, except where the nearest
        // sample the mask covers is the object's (an outline pixel's cell sampled the floor): those reach a
        // pixel past the edge, not the spill's 12.75 cm.
        assert!(grown_max.x >= 0.0975 - 1e-4 && grown_max.x <= 0.1025 + 1e-4, "{grown_max}");
        assert!((grown_min.x + 0.0975).abs() < 1e-4, "{grown_min}");
        assert_eq!((grown_min.z, grown_max.z), (min.z, max.z));
    }

    #[test]
    fn a_mask_merged_with_a_neighbour_in_one_view_of_three_is_outvoted() {
        // Three views of the object; in one its mask also covers the neighbour to its right, at the same
        // depth and within the margin (columns 120..130, x 10..15 cm).
        let view = view(200);
        let observations = [
            observation_in(0, &view, 80..120, 90..110),
            observation_in(1, &view, 80..130, 90..110),
            observation_in(2, &view, 80..120, 90..110),
        ];
        let mut archive = ViewArchive::default();
        for o in &observations {
            archive.0.insert(o.view, view.clone());
        }
        let (min, max) = (Vec3::new(-0.08, -0.03, -0.01), Vec3::new(0.08, 0.03, 0.0));
        let (_, grown_max) = grown_to_masks(min, max, &observations, &[0, 1, 2], &archive, LIMITS);
        assert!((grown_max.x - 0.0975).abs() < 1e-4, "{grown_max}");
        // The merged view alone takes the box into the neighbour as far as the margin lets it (8 + 3 cm:
        // the last pixel centre before it, 10.75 cm).
        let (_, merged_max) = grown_to_masks(min, max, &observations, &[1], &archive, LIMITS);
        assert!((merged_max.x - 0.1075).abs() < 1e-4, "{merged_max}");
    }

    #[test]
    fn no_view_no_points_no_change() {
        let (observations, archive) = seen_once(200, 80..120);
        let (min, max) = (Vec3::new(-0.08, -0.03, -0.01), Vec3::new(0.08, 0.03, 0.0));
        // The archive does not hold the view.
        assert_eq!(grown_to_masks(min, max, &observations, &[0], &ViewArchive::default(), LIMITS), (min, max));
        // A box far from what the mask saw (2 m aside): every point is outside the margin.
        let aside = Vec3::new(2.0, 0.0, 0.0);
        let grown = grown_to_masks(min + aside, max + aside, &observations, &[0], &archive, LIMITS);
        assert_eq!(grown, (min + aside, max + aside));
        // Pixels 5 mm wide at the object where at most 4 mm would bound it: the view says nothing.
        let coarse = Limits { max_pixel: 0.004, ..LIMITS };
        assert_eq!(grown_to_masks(min, max, &observations, &[0], &archive, coarse), (min, max));
        assert_ne!(grown_to_masks(min, max, &observations, &[0], &archive, LIMITS), (min, max));
    }
}
