//! Robust boxes of point sets: per-axis quantiles instead of the extremes, so that a few stray Gaussians
//! (a mislabelled voxel, a floater the optimizer left behind) do not stretch a node's box across the room.

use glam::Vec3;

/// The box spanning the `q` to `1 − q` quantiles of `points` on each axis (`q` = 0: the full extent).
/// `None` for an empty set.
pub fn robust_box(points: &[Vec3], q: f32) -> Option<(Vec3, Vec3)> {
    if points.is_empty() {
        return None;
    }
    let n = points.len();
    // Nearest-rank quantiles: the bounds are actual coordinates of the set, and q = 0 gives min and max.
    let lo = ((q.clamp(0.0, 0.5) * n as f32).floor() as usize).min(n - 1);
    let hi = (n - 1 - lo).max(lo);
    let mut min = Vec3::ZERO;
    let mut max = Vec3::ZERO;
    let mut axis = Vec::with_capacity(n);
    for a in 0..3 {
        axis.clear();
        axis.extend(points.iter().map(|p| p[a]));
        let (_, &mut low, _) = axis.select_nth_unstable_by(lo, f32::total_cmp);
        min[a] = low;
        let (_, &mut high, _) = axis.select_nth_unstable_by(hi, f32::total_cmp);
        max[a] = high;
    }
    Some((min, max))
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
pub fn consistently_voted(points: &[(Vec3, VoxelSupport)], min_share: f32, min_votes: u32) -> Vec<Vec3> {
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
        assert!(consistently_voted(&[], 0.3, 2).is_empty());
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
}
