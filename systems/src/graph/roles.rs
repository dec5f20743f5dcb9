//! Roles from the map's geometry, for a category the role lexicon does not list (a detector's open
//! vocabulary names many): what stands on the floor and holds other nodes is an Asset, what rests on or in
//! another node is Ordinary, what stands on the floor alone is Standalone when it is tall and Ordinary when
//! it is small, and what neither stands nor rests (a wall or ceiling fixture) is Standalone.
//!
//! The small-floor case departs from a plain "on the floor alone → Standalone": the paper's Ordinary
//! objects are "typically movable", and a box, a bag or a toy left on the floor is one (the tiny scenario's
//! box is labelled so), while the floor-standing things that are rooted (plants, floor lamps, bins) are in
//! the lexicon.

use dgsg_components::graph::Role;

use super::hierarchy::HierarchyNode;

/// How far above the floor a node's box may start and still stand on it: the box is built from Gaussians
/// seeded in 3 cm voxels (at their centres with `gaussian.seed = "voxel_center"`) from depth with the
/// sensor's noise, so three voxels' worth.
const FLOOR_TOLERANCE: f32 = 0.08;
/// How far above another node's top a node's box may start and still rest on it (one voxel and a half).
const REST_TOLERANCE: f32 = 0.05;
/// The shortest floor-standing thing that counts as rooted (Standalone) rather than movable (Ordinary):
/// knee height, above boxes, bags and toys and below plants, floor lamps and coat racks.
const STANDALONE_MIN_HEIGHT: f32 = 0.5;

/// Whether `inner`'s centre lies horizontally inside `outer`'s box.
fn centre_over(inner: &HierarchyNode, outer: &HierarchyNode) -> bool {
    let c = inner.center;
    c.x >= outer.min.x && c.x <= outer.max.x && c.y >= outer.min.y && c.y <= outer.max.y
}

fn footprint(n: &HierarchyNode) -> f32 {
    let d = n.max - n.min;
    d.x * d.y
}

/// Whether `node` rests on or in `other`: its centre over `other`'s box, its bottom above `other`'s bottom
/// and at most [`REST_TOLERANCE`] above `other`'s top, and a smaller footprint.
fn rests_on(node: &HierarchyNode, other: &HierarchyNode) -> bool {
    centre_over(node, other)
        && node.min.z >= other.min.z + FLOOR_TOLERANCE
        && node.min.z <= other.max.z + REST_TOLERANCE
        && footprint(node) < footprint(other)
}

/// The role of `nodes[i]` from the geometry of all `nodes` (their roles are not read); `floor_z` is the
/// height of the mapped floor.
pub fn geometric_role(nodes: &[HierarchyNode], i: usize, floor_z: f32) -> Role {
    let node = &nodes[i];
    let on_floor = node.min.z - floor_z <= FLOOR_TOLERANCE;
    let others = || nodes.iter().enumerate().filter(move |&(j, _)| j != i).map(|(_, o)| o);
    if on_floor && others().any(|o| rests_on(o, node)) {
        return Role::Asset;
    }
    if others().any(|o| rests_on(node, o)) {
        return Role::Ordinary;
    }
    if on_floor {
        return if node.max.z - node.min.z >= STANDALONE_MIN_HEIGHT { Role::Standalone } else { Role::Ordinary };
    }
    Role::Standalone
}

/// The height of the mapped floor: the densest 5 mm band of the Gaussian centres' heights in the 10 cm
/// above their 1st percentile, refined to the median of the heights within 1.5 cm of it. `None` for an
/// empty map.
///
/// The 1st percentile alone is robust to the few Gaussians depth noise puts below the floor, but it is the
/// low tail of the floor's own spread, one to two centimetres under the surface at this sensor's noise; a
/// box that rests on the floor starts at this height, so it must be the surface. The floor is the largest
/// horizontal surface at the bottom of a room, so its band is the densest one there (a rug 1 cm above it
/// covers a fraction of it), and the median within a noise width of the band is its height.
pub fn floor_height(heights: impl Iterator<Item = f32>) -> Option<f32> {
    // The band a floor's Gaussians fill: a few noise widths (about 1 cm each at 2 m).
    const SEARCH: f32 = 0.10;
    const BIN: f32 = 0.005;
    const HALF_WIDTH: f32 = 0.015;
    let mut z: Vec<f32> = heights.filter(|h| h.is_finite()).collect();
    if z.is_empty() {
        return None;
    }
    let at = z.len() / 100;
    let low = *z.select_nth_unstable_by(at, f32::total_cmp).1;
    let bins = (SEARCH / BIN).round() as usize;
    let mut counts = vec![0u32; bins];
    for &h in &z {
        let bin = ((h - low) / BIN).floor();
        if (0.0..bins as f32).contains(&bin) {
            counts[bin as usize] += 1;
        }
    }
    // The first of equal bins: the lowest of two equally dense bands.
    let densest = (0..bins).fold(0, |best, i| if counts[i] > counts[best] { i } else { best });
    let centre = low + (densest as f32 + 0.5) * BIN;
    let mut near: Vec<f32> = z.into_iter().filter(|h| (h - centre).abs() <= HALF_WIDTH).collect();
    // Never empty: the densest band holds at least one height, within half a band of its centre.
    let mid = near.len() / 2;
    Some(*near.select_nth_unstable_by(mid, f32::total_cmp).1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    fn node(min: [f32; 3], max: [f32; 3]) -> HierarchyNode {
        let (min, max) = (Vec3::from(min), Vec3::from(max));
        HierarchyNode { role: Role::Ordinary, min, max, center: (min + max) / 2.0 }
    }

    #[test]
    fn roles_follow_support_and_height() {
        let nodes = [
            node([0.0, 0.0, 0.0], [1.2, 0.8, 0.75]),  // 0: a table-like thing
            node([0.3, 0.3, 0.76], [0.4, 0.4, 0.86]), // 1: on it
            node([2.0, 2.0, 0.01], [2.35, 2.3, 0.3]), // 2: a small box on the floor
            node([3.0, 0.0, 0.0], [3.4, 0.4, 1.6]),   // 3: a tall thing alone on the floor
            node([0.0, 3.9, 1.2], [0.8, 4.0, 1.8]),   // 4: on the wall
            node([4.0, 3.0, 0.02], [4.8, 3.4, 0.9]),  // 5: a cabinet with something inside
            node([4.2, 3.1, 0.12], [4.4, 3.3, 0.3]),  // 6: inside it
        ];
        let role = |i| geometric_role(&nodes, i, 0.0);
        assert_eq!(role(0), Role::Asset);
        assert_eq!(role(1), Role::Ordinary);
        assert_eq!(role(2), Role::Ordinary);
        assert_eq!(role(3), Role::Standalone);
        assert_eq!(role(4), Role::Standalone);
        assert_eq!(role(5), Role::Asset);
        assert_eq!(role(6), Role::Ordinary);
        // The floor is where the map is, not at z = 0.
        let raised: Vec<HierarchyNode> =
            nodes.iter().map(|n| node((n.min + Vec3::Z).to_array(), (n.max + Vec3::Z).to_array())).collect();
        assert_eq!(geometric_role(&raised, 0, 1.0), Role::Asset);
        assert_eq!(
            geometric_role(&raised, 0, 0.0),
            Role::Standalone,
            "a floating table holds a thing but stands on nothing"
        );
    }

    #[test]
    fn the_floor_is_the_surface_of_the_densest_low_band() {
        let mut heights: Vec<f32> = (0..1000).map(|i| (i % 100) as f32 / 100.0 * 2.0).collect();
        heights.push(-0.5); // one stray Gaussian below the floor
        heights.push(f32::NAN);
        let floor = floor_height(heights.into_iter()).unwrap();
        assert!((0.0..0.05).contains(&floor), "{floor}");
        assert_eq!(floor_height(std::iter::empty()), None);
        // A floor at 0.3 m with up to ±2 cm of noise (the sum of two uniform errors, so peaked at the
        // surface), a rug 1 cm over a part of it with the same noise, furniture above: the floor's low
        // tail, and so the 1st percentile, is more than a centimetre under its surface.
        let noise = |i: usize| ((i * 7919 % 41) as f32 - 20.0) / 2000.0 + ((i * 104_729 % 41) as f32 - 20.0) / 2000.0;
        let mut room: Vec<f32> = (0..4000).map(|i| 0.3 + noise(i)).collect();
        room.extend((0..300).map(|i| 0.31 + noise(i + 4000)));
        room.extend((0..3000).map(|i| 0.35 + (i as f32) / 3000.0 * 2.0));
        let mut sorted = room.clone();
        sorted.sort_by(f32::total_cmp);
        assert!(sorted[sorted.len() / 100] < 0.29, "the test's floor is not noisy enough");
        let floor = floor_height(room.into_iter()).unwrap();
        assert!((floor - 0.3).abs() < 0.003, "{floor}");
    }
}
