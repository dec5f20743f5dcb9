//! Best-view selection (paper Sec. III-D): among the views that observed an instance, the K whose camera
//! centres are nearest the centroid of all of them; of those, the one with the highest quality
//! q = |mask| / |image| · |visible Gaussians of the instance| / |Gaussians of the instance|.

use dgsg_components::instance::ViewObservation;
use dgsg_components::keyframe::{ArchivedView, ViewKey};
use glam::{Affine3A, Vec3};

/// Indices of the (up to) `k` views whose camera centres are nearest the centroid of all camera centres,
/// nearest first; ties keep the earlier view.
pub fn nearest_to_centroid(views: &[ViewObservation], k: usize) -> Vec<usize> {
    if views.is_empty() {
        return Vec::new();
    }
    let centers: Vec<Vec3> = views.iter().map(|v| Vec3::from(v.world_from_camera.translation)).collect();
    let centroid = centers.iter().copied().sum::<Vec3>() / centers.len() as f32;
    let mut order: Vec<usize> = (0..views.len()).collect();
    order.sort_by(|&a, &b| {
        centers[a].distance_squared(centroid).total_cmp(&centers[b].distance_squared(centroid)).then(a.cmp(&b))
    });
    order.truncate(k);
    order
}

/// How far behind the observed surface a Gaussian centre may lie and still count as seen. Gaussians start at
/// the centroid of their voxel's points (`gaussian.seed = "voxel_center"`: up to half a 3 cm voxel's diagonal
/// off the surface), move while they are optimized, and the archived depth is sampled
/// every few pixels, so a fixed 5 cm plus 2 % of the depth for the sensor's depth noise.
fn visibility_tolerance(depth: f32) -> f32 {
    0.05 + 0.02 * depth
}

/// How many of `points` (world) the archived view saw: in front of the camera, inside the image, and not
/// behind the depth the camera measured there.
pub fn visible_count(points: &[Vec3], view: &ArchivedView) -> u32 {
    let camera_from_world: Affine3A = view.world_from_camera.inverse();
    points.iter().filter(|&&p| visible_pixel(p, &camera_from_world, view).is_some()).count() as u32
}

/// The pixel the world point `p` projects to in the archived view, its depth in the camera and the depth
/// the view measured there (0 where it measured nothing), or `None` behind the 1 cm near plane or outside
/// the image.
fn project_to_archive(p: Vec3, camera_from_world: &Affine3A, view: &ArchivedView) -> Option<((u32, u32), f32, f32)> {
    let k = view.intrinsics;
    let stride = view.depth_stride.max(1);
    let c = camera_from_world.transform_point3(p);
    // OpenCV camera: z forward; 1 cm near plane, as the rasterizer's.
    if c.z <= 0.01 {
        return None;
    }
    let [u, v] = k.project(c);
    if !(u >= 0.0 && v >= 0.0 && u < k.width as f32 && v < k.height as f32) {
        return None;
    }
    let (du, dv) = (
        (u as u32 / stride).min(view.depth.width.saturating_sub(1)),
        (v as u32 / stride).min(view.depth.height.saturating_sub(1)),
    );
    let measured = if view.depth.is_empty() { 0.0 } else { *view.depth.get(du, dv) };
    Some(((u as u32, v as u32), c.z, measured))
}

/// The pixel where the archived view saw the world point `p` (`camera_from_world` is the inverse of the
/// view's pose, passed in so that a loop over points inverts it once), or `None` when the view did not
/// see it: behind the 1 cm near plane, outside the image, or behind the depth measured there.
pub fn visible_pixel(p: Vec3, camera_from_world: &Affine3A, view: &ArchivedView) -> Option<(u32, u32)> {
    let (pixel, z, measured) = project_to_archive(p, camera_from_world, view)?;
    // No measurement there (a hole in the depth): trust the frustum test alone.
    (measured <= 0.0 || z <= measured + visibility_tolerance(measured)).then_some(pixel)
}

/// [`visible_pixel`] for a point that must lie on the surface the view measured, within
/// [`visibility_tolerance`] in front of or behind it, where the view measured something: what the view's mask
/// says of the pixel is about that surface, not about a point the surface hides (the wall behind a bin, in
/// the bin's mask from the front).
pub fn surface_pixel(p: Vec3, camera_from_world: &Affine3A, view: &ArchivedView) -> Option<(u32, u32)> {
    let (pixel, z, measured) = project_to_archive(p, camera_from_world, view)?;
    (measured > 0.0 && (z - measured).abs() <= visibility_tolerance(measured)).then_some(pixel)
}

/// How much of a view's mask a box accounts for: the rectangle around the box's eight corners projected
/// into the view, clipped to the image, over the mask's pixels. A box holds its object, so that rectangle
/// covers the object's silhouette and the share is about 1 or more (less only where the mask spills past
/// the object); a box that accounts for a small part of the mask holds a fragment of what the mask saw.
/// `None` when a corner is at or behind the camera (the rectangle is unbounded) or the mask is empty.
pub fn box_mask_coverage(min: Vec3, max: Vec3, view: &ArchivedView, mask_pixels: u32) -> Option<f32> {
    if mask_pixels == 0 {
        return None;
    }
    let camera_from_world = view.world_from_camera.inverse();
    let k = view.intrinsics;
    let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
    for p in super::bounds::box_corners(min, max) {
        let c = camera_from_world.transform_point3(p);
        // The rasterizer's 1 cm near plane.
        if c.z <= 0.01 {
            return None;
        }
        let [u, v] = k.project(c);
        lo = [lo[0].min(u), lo[1].min(v)];
        hi = [hi[0].max(u), hi[1].max(v)];
    }
    let width = (hi[0].min(k.width as f32) - lo[0].max(0.0)).max(0.0);
    let height = (hi[1].min(k.height as f32) - lo[1].max(0.0)).max(0.0);
    Some(width * height / mask_pixels as f32)
}

/// The paper's view quality.
pub fn quality(mask_pixels: u32, image_pixels: u32, visible: u32, total: u32) -> f32 {
    if image_pixels == 0 || total == 0 {
        return 0.0;
    }
    mask_pixels as f32 / image_pixels as f32 * (visible as f32 / total as f32)
}

/// The best view of an instance with Gaussian centres `points`, as (index into `views`, quality).
/// `visible` counts the points a frame saw; `None` (the frame was not archived) counts them all, so such a
/// view is scored by its mask alone.
pub fn best_view(
    views: &[ViewObservation],
    points: &[Vec3],
    k: usize,
    visible: impl Fn(ViewKey) -> Option<u32>,
) -> Option<(usize, f32)> {
    let total = points.len() as u32;
    let mut best: Option<(usize, f32)> = None;
    for i in nearest_to_centroid(views, k) {
        let view = &views[i];
        let seen = visible(view.view).unwrap_or(total);
        let q = quality(view.mask_pixels, view.image_pixels, seen, total);
        if best.is_none_or(|(_, b)| q > b) {
            best = Some((i, q));
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use dgsg_components::Intrinsics;
    use dgsg_components::image::DepthImage;
    use dgsg_components::instance::MaskCrop;

    fn observation(frame: usize, at: Vec3, mask_pixels: u32) -> ViewObservation {
        ViewObservation {
            view: ViewKey { session: 0, frame },
            world_from_camera: Affine3A::from_translation(at),
            mask_pixels,
            image_pixels: 100,
            label: None,
            mask: MaskCrop::default(),
        }
    }

    #[test]
    fn only_the_k_views_nearest_the_centroid_compete() {
        // The far view has the biggest mask but is not among the 2 nearest the centroid (0.8, 0, 0).
        let views = [
            observation(0, Vec3::new(0.0, 0.0, 0.0), 10),
            observation(1, Vec3::new(1.0, 0.0, 0.0), 20),
            observation(2, Vec3::new(0.5, 0.0, 0.0), 30),
            observation(3, Vec3::new(2.5, 0.0, 0.0), 90),
        ];
        assert_eq!(nearest_to_centroid(&views, 2), vec![1, 2]);
        let points = [Vec3::ZERO; 4];
        let (best, q) = best_view(&views, &points, 2, |_| Some(4)).unwrap();
        assert_eq!(best, 2);
        assert!((q - 0.3).abs() < 1e-6);
        // Visibility decides between equal masks.
        let views = [observation(0, Vec3::X, 50), observation(1, -Vec3::X, 50)];
        let (best, q) = best_view(&views, &points, 5, |f| Some(if f.frame == 0 { 1 } else { 3 })).unwrap();
        assert_eq!((best, q), (1, 0.5 * 0.75));
    }

    /// A square camera at the origin looking down +z, `size` pixels wide with a focal length of `size`,
    /// its depth sampled every `stride` pixels at `depth`.
    fn view_at_origin(size: u32, stride: u32, depth: f32) -> ArchivedView {
        let (f, c) = (size as f32, size as f32 / 2.0);
        ArchivedView {
            world_from_camera: Affine3A::IDENTITY,
            intrinsics: Intrinsics { width: size, height: size, fx: f, fy: f, cx: c, cy: c },
            depth: DepthImage::filled(size / stride, size / stride, depth),
            depth_stride: stride,
            color_jpeg: Vec::new(),
        }
    }

    #[test]
    fn occluded_and_out_of_frame_points_are_not_visible() {
        // A wall 2 m in front of the camera, depth sampled every 4 pixels.
        let view = view_at_origin(40, 4, 2.0);
        let points = [
            Vec3::new(0.0, 0.0, 2.0),  // on the wall
            Vec3::new(0.1, 0.0, 1.5),  // in front of it
            Vec3::new(0.0, 0.1, 3.0),  // behind it
            Vec3::new(5.0, 0.0, 2.0),  // outside the image
            Vec3::new(0.0, 0.0, -1.0), // behind the camera
        ];
        assert_eq!(visible_count(&points, &view), 2);
    }

    #[test]
    fn a_box_covers_its_mask_and_a_fragment_does_not() {
        let view = view_at_origin(100, 100, 0.0);
        // A 0.4 m cube 2 m ahead: its front face projects to 20 × 20 pixels, its back one to about 18 × 18.
        let (min, max) = (Vec3::new(-0.2, -0.2, 2.0), Vec3::new(0.2, 0.2, 2.4));
        let whole = box_mask_coverage(min, max, &view, 400).unwrap();
        assert!((whole - 1.0).abs() < 1e-3, "{whole}");
        // A 4 cm sliver of it against the same mask.
        let sliver = box_mask_coverage(Vec3::new(-0.02, -0.02, 2.0), Vec3::new(0.02, 0.02, 2.1), &view, 400).unwrap();
        assert!(sliver < 0.02, "{sliver}");
        // Clipped by the image: only the part inside counts.
        let off = box_mask_coverage(min + Vec3::X, max + Vec3::X, &view, 400).unwrap();
        assert!(off < whole, "{off}");
        assert_eq!(box_mask_coverage(-max, -min, &view, 400), None, "behind the camera");
        assert_eq!(box_mask_coverage(min, max, &view, 0), None);
    }
}
