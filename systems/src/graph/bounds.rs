//! Robust boxes of point sets: per-axis quantiles instead of the extremes, so that a few stray Gaussians
//! (a mislabelled voxel, a floater the optimizer left behind) do not stretch a node's box across the room.

use glam::Vec3;

/// The box spanning the `q` to `1 − q` quantiles of `points` on each axis (`q` = 0: the full extent).
/// `None` for an empty set.
pub fn robust_box(points: &[Vec3], q: f32) -> Option<(Vec3, Vec3)> {
    quantile_box(points.len(), q, |i| (points[i], points[i]))
}

/// The box spanning, on each axis, the `q` quantile of the Gaussians' lower ends (centre − half extent) to
/// the `1 − q` quantile of their upper ends: a node's box. The centres alone fall short of the object's
/// outline by about a Gaussian's own size on every side (they sit on voxel centres, half a voxel inside the
/// surface's edge, and on a round object's visible side), where the ends reach it; along a surface's normal
/// a fitted Gaussian is thin, so a flat object stays flat. `None` for an empty set.
pub fn extent_box(centers: &[Vec3], half_extents: &[Vec3], q: f32) -> Option<(Vec3, Vec3)> {
    debug_assert_eq!(centers.len(), half_extents.len());
    let n = centers.len().min(half_extents.len());
    quantile_box(n, q, |i| (centers[i] - half_extents[i], centers[i] + half_extents[i]))
}

/// Per axis, the `q` quantile of the lower ends and the `1 − q` quantile of the upper ends of `n` intervals.
fn quantile_box(n: usize, q: f32, ends: impl Fn(usize) -> (Vec3, Vec3)) -> Option<(Vec3, Vec3)> {
    if n == 0 {
        return None;
    }
    // Nearest-rank quantiles: the bounds are actual ends of the set, and q = 0 gives min and max.
    let lo = ((q.clamp(0.0, 0.5) * n as f32).floor() as usize).min(n - 1);
    let hi = (n - 1 - lo).max(lo);
    let mut min = Vec3::ZERO;
    let mut max = Vec3::ZERO;
    let mut axis = Vec::with_capacity(n);
    for a in 0..3 {
        axis.clear();
        axis.extend((0..n).map(|i| ends(i).0[a]));
        let (_, &mut low, _) = axis.select_nth_unstable_by(lo, f32::total_cmp);
        min[a] = low;
        axis.clear();
        axis.extend((0..n).map(|i| ends(i).1[a]));
        let (_, &mut high, _) = axis.select_nth_unstable_by(hi, f32::total_cmp);
        max[a] = high;
    }
    Some((min, max))
}

/// Half the world-axis-aligned extent of the ellipsoid at `sigmas` standard deviations of a Gaussian with
/// `log_scale` and rotation `[w, x, y, z]` (any norm): `sigmas`·√(Σⱼ (R_aj·sⱼ)²) on axis a. Zero for a
/// Gaussian whose parameters are not finite, or whose rotation has no direction.
pub fn half_extent(log_scale: [f32; 3], rotation_wxyz: [f32; 4], sigmas: f32) -> Vec3 {
    let [w, x, y, z] = rotation_wxyz;
    let q = glam::Quat::from_xyzw(x, y, z, w);
    let norm = q.length();
    let scale = Vec3::from(log_scale).exp();
    if !(norm > 1e-12 && norm.is_finite() && scale.is_finite()) {
        return Vec3::ZERO;
    }
    let r = glam::Mat3::from_quat(q / norm);
    // Column j of R·S is axis j of the ellipsoid; row a of it gives that axis' reach along world axis a.
    let rs = [r.x_axis * scale.x, r.y_axis * scale.y, r.z_axis * scale.z];
    let reach = Vec3::new(
        rs.iter().map(|c| c.x * c.x).sum::<f32>().sqrt(),
        rs.iter().map(|c| c.y * c.y).sum::<f32>().sqrt(),
        rs.iter().map(|c| c.z * c.z).sum::<f32>().sqrt(),
    );
    reach * sigmas
}

/// The eight corners of the box `[min, max]`: bit 0 of the index picks x, bit 1 y, bit 2 z (0 min, 1 max).
pub fn box_corners(min: Vec3, max: Vec3) -> [Vec3; 8] {
    std::array::from_fn(|i| {
        Vec3::new(
            if i & 1 == 0 { min.x } else { max.x },
            if i & 2 == 0 { min.y } else { max.y },
            if i & 4 == 0 { min.z } else { max.z },
        )
    })
}

/// A node box with two extents under this is a point or a line, not an object (a floor patch that became
/// a 12 × 1 × 1 cm "sofa" on the living room): no node. Flat objects (a rug, a sheet of paper) keep one thin
/// extent and stay.
pub const MIN_NODE_EXTENT: f32 = 0.02;

/// Whether a box of extent `size` is degenerate (see [`MIN_NODE_EXTENT`]).
// `!(e >= min)` and not `e < min`: a NaN extent is degenerate too.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
pub fn is_degenerate(size: Vec3) -> bool {
    size.to_array().iter().filter(|&&e| !(e >= MIN_NODE_EXTENT)).count() >= 2
}

/// The votes a voxel gave an instance, and the frames that saw the voxel.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VoxelSupport {
    pub votes: u32,
    pub seen: u32,
}

/// The points whose voxel was inside the instance's mask in at least `min_share` of the frames that saw it
/// (and at least `min_votes` times). An object's own voxels are in its mask in nearly every view of them;
/// the floor behind a chair's legs, caught by a mask that spilled a pixel past the outline, or a patch a
/// detector's false positive covered once, are in it in a few.
pub fn consistently_voted<T: Copy>(points: &[(T, VoxelSupport)], min_share: f32, min_votes: u32) -> Vec<T> {
    points
        .iter()
        .filter(|(_, s)| s.votes >= min_votes && s.votes as f32 >= min_share * s.seen as f32)
        .map(|(p, _)| *p)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_outside_the_mask_in_most_views_are_dropped() {
        let support = |votes, seen| VoxelSupport { votes, seen };
        // A table in its mask in 18 of 20 views; floor behind it in its mask in 3 of 40 views; a patch a
        // false positive voted for once.
        let mut points: Vec<(Vec3, VoxelSupport)> =
            (0..50).map(|i| (Vec3::new(i as f32 * 0.02, 0.0, 0.7), support(18, 20))).collect();
        points.extend((0..10).map(|i| (Vec3::new(i as f32 * 0.3, 3.0, 0.0), support(3, 40))));
        points.push((Vec3::new(5.0, 5.0, 0.0), support(1, 1)));
        let kept = consistently_voted(&points, 0.3, 2);
        assert_eq!(kept.len(), 50);
        assert!(kept.iter().all(|p| p.z == 0.7));
        assert!(consistently_voted::<Vec3>(&[], 0.3, 2).is_empty());
    }

    #[test]
    fn points_and_lines_are_degenerate_flat_objects_are_not() {
        assert!(is_degenerate(Vec3::new(0.12, 0.01, 0.01)));
        assert!(is_degenerate(Vec3::ZERO));
        assert!(is_degenerate(Vec3::new(f32::NAN, 0.5, 0.001)));
        assert!(!is_degenerate(Vec3::new(2.3, 1.5, 0.01)));
        assert!(!is_degenerate(Vec3::new(0.1, 0.1, 0.1)));
    }

    #[test]
    fn full_extent_at_zero_and_outliers_ignored_above() {
        let mut points: Vec<Vec3> = (0..100).map(|i| Vec3::new(i as f32 / 99.0, 0.0, 1.0)).collect();
        assert_eq!(robust_box(&points, 0.0), Some((Vec3::new(0.0, 0.0, 1.0), Vec3::new(1.0, 0.0, 1.0))));
        points.push(Vec3::new(50.0, -30.0, 9.0));
        let (min, max) = robust_box(&points, 0.02).unwrap();
        assert!(max.x <= 1.0 && min.y == 0.0 && max.z == 1.0, "{min} {max}");
        assert!(robust_box(&[], 0.02).is_none());
        let one = [Vec3::ONE];
        assert_eq!(robust_box(&one, 0.4), Some((Vec3::ONE, Vec3::ONE)));
    }

    #[test]
    fn half_extents_follow_the_rotation_and_boxes_reach_the_gaussians_ends() {
        let log = |s: [f32; 3]| s.map(f32::ln);
        let identity = [1.0, 0.0, 0.0, 0.0];
        let h = half_extent(log([0.03, 0.01, 0.002]), identity, 2.0);
        assert!((h - Vec3::new(0.06, 0.02, 0.004)).abs().max_element() < 1e-6, "{h}");
        // A quarter turn about z swaps x and y, whatever the quaternion's norm.
        let (c, s) = (std::f32::consts::FRAC_PI_4.cos(), std::f32::consts::FRAC_PI_4.sin());
        let h = half_extent(log([0.03, 0.01, 0.002]), [3.0 * c, 0.0, 0.0, 3.0 * s], 1.0);
        assert!((h - Vec3::new(0.01, 0.03, 0.002)).abs().max_element() < 1e-6, "{h}");
        // An eighth of a turn: each of x and y reaches √((0.03² + 0.01²) / 2).
        let e = std::f32::consts::PI / 8.0;
        let h = half_extent(log([0.03, 0.01, 0.002]), [e.cos(), 0.0, 0.0, e.sin()], 1.0);
        let expected = ((0.03f32.powi(2) + 0.01f32.powi(2)) / 2.0).sqrt();
        assert!((h.x - expected).abs() < 1e-6 && (h.y - expected).abs() < 1e-6, "{h}");
        assert_eq!(half_extent([f32::NAN; 3], identity, 1.0), Vec3::ZERO);
        assert_eq!(half_extent(log([0.01; 3]), [0.0; 4], 1.0), Vec3::ZERO);

        // A rug of flat Gaussians on a 3 cm grid: the box reaches past the outer centres by a Gaussian's
        // in-plane size, and stays as thin as the Gaussians.
        let centers: Vec<Vec3> =
            (0..10).flat_map(|i| (0..5).map(move |j| Vec3::new(i as f32 * 0.03, j as f32 * 0.03, 0.0))).collect();
        let halves = vec![Vec3::new(0.015, 0.015, 0.002); centers.len()];
        let (min, max) = extent_box(&centers, &halves, 0.0).unwrap();
        assert!((min - Vec3::new(-0.015, -0.015, -0.002)).abs().max_element() < 1e-6, "{min}");
        assert!((max - Vec3::new(0.285, 0.135, 0.002)).abs().max_element() < 1e-6, "{max}");
        assert_eq!(extent_box(&centers, &vec![Vec3::ZERO; centers.len()], 0.02), robust_box(&centers, 0.02));
        assert!(extent_box(&[], &[], 0.02).is_none());
    }
}
