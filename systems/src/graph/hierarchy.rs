//! The hierarchy rule (paper Sec. III-D): an Asset → Ordinary edge when the Ordinary node's centre lies
//! horizontally inside the Asset's box and vertically inside it (containment) or above it (support).
//! Asset and Standalone nodes hang from the root, and so does an Ordinary node no Asset qualifies for.
//! When several Assets qualify, the one whose supporting surface is nearest below the node wins.

use dgsg_components::graph::{Relation, Role};
use glam::Vec3;

/// What the rule needs of a node.
#[derive(Clone, Debug)]
pub struct HierarchyNode {
    pub role: Role,
    pub min: Vec3,
    pub max: Vec3,
    pub center: Vec3,
}

/// The relation of `child` to `asset` when the rule links them, else `None`.
pub fn relation(asset: &HierarchyNode, child: &HierarchyNode) -> Option<Relation> {
    let c = child.center;
    let inside_xy = c.x >= asset.min.x && c.x <= asset.max.x && c.y >= asset.min.y && c.y <= asset.max.y;
    if !inside_xy || c.z < asset.min.z {
        return None;
    }
    Some(if c.z <= asset.max.z { Relation::Contained } else { Relation::Supported })
}

/// The parent of every node (an index into `nodes`, with the relation), or `None` for the root.
/// `surface(asset, child)` is the height of the asset's highest surface under the child's footprint
/// (`None`: nothing of the asset lies under it); when it is `None` the asset's top stands in for a
/// supported child and its bottom for a contained one.
pub fn assign_parents(
    nodes: &[HierarchyNode],
    surface: impl Fn(usize, usize) -> Option<f32>,
) -> Vec<Option<(usize, Relation)>> {
    nodes
        .iter()
        .enumerate()
        .map(|(i, child)| {
            if child.role != Role::Ordinary {
                return None;
            }
            let mut best: Option<(usize, Relation, f32)> = None;
            for (a, asset) in nodes.iter().enumerate() {
                if a == i || asset.role != Role::Asset {
                    continue;
                }
                let Some(relation) = relation(asset, child) else {
                    continue;
                };
                let height = surface(a, i).unwrap_or(match relation {
                    Relation::Supported => asset.max.z,
                    Relation::Contained => asset.min.z,
                });
                let gap = (child.min.z - height).abs();
                if best.is_none_or(|(_, _, g)| gap < g) {
                    best = Some((a, relation, gap));
                }
            }
            best.map(|(a, r, _)| (a, r))
        })
        .collect()
}

/// Lifts the bottom of a supported node's box (`min.z`) to the surface it rests on, at `surface` metres (its
/// parent's top):
/// a thing standing on a table does not reach into it. Masks spill a few pixels past an object's outline
/// onto what it stands on, so the Gaussians of the table top around a mug's base vote for the mug, and its
/// box reached 2–5 cm into the table (the tabletop's mugs, plates and books: IoU with their true boxes
/// 0.3–0.5, most of it the bottom). Leaves the box as it is when the surface is not inside it with at least
/// `MIN_NODE_EXTENT` of the box above (a box wholly above its support is already right, and one that would
/// be flattened is better kept). Returns whether it moved.
pub fn rest_on_support(min: &mut Vec3, max: Vec3, surface: f32) -> bool {
    if surface > min.z && surface < max.z - super::bounds::MIN_NODE_EXTENT {
        min.z = surface;
        return true;
    }
    false
}

/// The height of the highest of `asset_points` under the footprint of the box `[min, max]` (grown by
/// `margin` on each side) and not above the child's centre height `center_z`.
pub fn surface_under(asset_points: &[Vec3], min: Vec3, max: Vec3, center_z: f32, margin: f32) -> Option<f32> {
    asset_points
        .iter()
        .filter(|p| {
            p.x >= min.x - margin
                && p.x <= max.x + margin
                && p.y >= min.y - margin
                && p.y <= max.y + margin
                && p.z <= center_z
        })
        .map(|p| p.z)
        .max_by(f32::total_cmp)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node(role: Role, min: [f32; 3], max: [f32; 3]) -> HierarchyNode {
        let (min, max) = (Vec3::from(min), Vec3::from(max));
        HierarchyNode { role, min, max, center: (min + max) / 2.0 }
    }

    #[test]
    fn a_supported_box_starts_at_its_surface() {
        // A mug whose box reaches 4 cm into the table top at 0.75.
        let (mut min, max) = (Vec3::new(0.4, 0.4, 0.71), Vec3::new(0.5, 0.5, 0.86));
        assert!(rest_on_support(&mut min, max, 0.75));
        assert_eq!(min, Vec3::new(0.4, 0.4, 0.75));
        // Already above its surface, or so flat that lifting would flatten it: unchanged.
        let (mut above, top) = (Vec3::new(0.0, 0.0, 0.76), Vec3::new(0.1, 0.1, 0.9));
        assert!(!rest_on_support(&mut above, top, 0.75));
        assert_eq!(above.z, 0.76);
        let (mut flat, flat_top) = (Vec3::new(0.0, 0.0, 0.74), Vec3::new(0.3, 0.3, 0.76));
        assert!(!rest_on_support(&mut flat, flat_top, 0.75));
        assert_eq!(flat.z, 0.74);
    }

    #[test]
    fn support_containment_and_root() {
        let nodes = [
            node(Role::Asset, [0.0, 0.0, 0.0], [1.0, 1.0, 0.75]),      // table
            node(Role::Ordinary, [0.4, 0.4, 0.75], [0.5, 0.5, 0.87]),  // mug on it
            node(Role::Asset, [3.0, 0.0, 0.0], [3.4, 1.0, 1.8]),       // shelf
            node(Role::Ordinary, [3.1, 0.4, 0.9], [3.2, 0.6, 1.2]),    // book in it
            node(Role::Ordinary, [5.0, 5.0, 0.0], [5.3, 5.3, 0.4]),    // bag on the floor
            node(Role::Standalone, [0.2, 0.2, 0.75], [0.3, 0.3, 0.9]), // a standalone never gets a parent
        ];
        let parents = assign_parents(&nodes, |_, _| None);
        assert_eq!(
            parents,
            vec![None, Some((0, Relation::Supported)), None, Some((2, Relation::Contained)), None, None]
        );
    }

    #[test]
    fn nearest_supporting_surface_wins() {
        // A low table inside the footprint of a tall cabinet's box (an L-shaped unit): a cup on the table
        // is horizontally inside both and vertically inside the cabinet, above the table.
        let nodes = [
            node(Role::Asset, [0.0, 0.0, 0.0], [2.0, 2.0, 1.8]),
            node(Role::Asset, [0.5, 0.5, 0.0], [1.5, 1.5, 0.45]),
            node(Role::Ordinary, [0.9, 0.9, 0.45], [1.0, 1.0, 0.55]),
        ];
        // The cabinet's nearest surface under the cup is the floor of its box, 0.45 m below.
        let by_box = assign_parents(&nodes, |_, _| None);
        assert_eq!(by_box[2], Some((1, Relation::Supported)));
        // But if the cabinet has a shelf just under the cup, the cabinet wins.
        let by_surface = assign_parents(&nodes, |a, _| if a == 0 { Some(0.44) } else { Some(0.40) });
        assert_eq!(by_surface[2], Some((0, Relation::Contained)));
    }

    #[test]
    fn surface_is_the_highest_point_under_the_footprint() {
        let points =
            [Vec3::new(0.5, 0.5, 0.7), Vec3::new(0.5, 0.5, 0.3), Vec3::new(3.0, 0.5, 0.8), Vec3::new(0.5, 0.5, 1.5)];
        let s = surface_under(&points, Vec3::new(0.4, 0.4, 0.75), Vec3::new(0.6, 0.6, 0.9), 0.82, 0.03);
        assert_eq!(s, Some(0.7));
        assert_eq!(surface_under(&points, Vec3::new(9.0, 9.0, 0.0), Vec3::new(9.5, 9.5, 0.2), 0.1, 0.03), None);
    }
}
