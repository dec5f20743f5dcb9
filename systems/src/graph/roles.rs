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

/// The height of the mapped floor: the 1st percentile of the Gaussian centres' heights, which is the floor
/// wherever the scan saw any of it, robust to the few Gaussians depth noise puts below it. `None` for an
/// empty map.
pub fn floor_height(heights: impl Iterator<Item = f32>) -> Option<f32> {
    let mut z: Vec<f32> = heights.filter(|h| h.is_finite()).collect();
    if z.is_empty() {
        return None;
    }
    let at = z.len() / 100;
    Some(*z.select_nth_unstable_by(at, f32::total_cmp).1)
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
    fn the_floor_is_the_low_percentile_of_the_map() {
        let mut heights: Vec<f32> = (0..1000).map(|i| (i % 100) as f32 / 100.0 * 2.0).collect();
        heights.push(-0.5); // one stray Gaussian below the floor
        heights.push(f32::NAN);
        let floor = floor_height(heights.into_iter()).unwrap();
        assert!((0.0..0.05).contains(&floor), "{floor}");
        assert_eq!(floor_height(std::iter::empty()), None);
    }
}
