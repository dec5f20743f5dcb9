//! The hierarchy rule (paper Sec. III-D): an Asset → Ordinary edge when the Ordinary node's centre lies
//! horizontally inside the Asset's box and vertically inside it (containment) or above it (support). A node
//! that rises above the Asset's top with its centre less than a spill below it rests on the top too (see
//! [`relation`]).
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
///
/// Support also when the child's centre is at most `spill` under the asset's top and its box rises above
/// it: the masks of a thin thing lying on a surface spill onto the surface around it, and a voxel's votes
/// carry that a voxel deep, so the box of a plate, a book or a banana on a table reached 4–5 cm into the
/// table and its centre sat under the table's top (the tabletop's plates, book and banana were "contained"
/// by the table, and kept the dip, since only supported boxes are lifted, [`rest_on_support`]). A thing in
/// a shelf or a cabinet has its centre well under the top (a shelf board and half its height), and one
/// sticking out of an open container keeps containment as long as its centre is deeper than a spill.
pub fn relation(asset: &HierarchyNode, child: &HierarchyNode, spill: f32) -> Option<Relation> {
    let c = child.center;
    let inside_xy = c.x >= asset.min.x && c.x <= asset.max.x && c.y >= asset.min.y && c.y <= asset.max.y;
    if !inside_xy || c.z < asset.min.z {
        return None;
    }
    let rests_on_top = child.max.z > asset.max.z && c.z >= asset.max.z - spill;
    Some(if c.z <= asset.max.z && !rests_on_top { Relation::Contained } else { Relation::Supported })
}

/// The parent of every node (an index into `nodes`, with the relation), or `None` for the root.
/// `surface(asset, child)` is the height of the asset's highest surface under the child's footprint
/// (`None`: nothing of the asset lies under it); when it is `None` the asset's top stands in for a
/// supported child and its bottom for a contained one. `spill`: see [`relation`].
pub fn assign_parents(
    nodes: &[HierarchyNode],
    spill: f32,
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
                let Some(relation) = relation(asset, child, spill) else {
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

/// Puts the bottom of a supported node's box (`min.z`) on the surface it rests on, at `surface` metres (its
/// parent's box top): a thing standing on a table neither reaches into it nor floats over it.
///
/// Lifted: masks spill a few pixels past an object's outline onto what it stands on, so the Gaussians of
/// the table top around a mug's base vote for the mug, and its box reached 2–5 cm into the table (the
/// tabletop's mugs, plates and books: IoU with their true boxes 0.3–0.5, most of it the bottom). The box
/// keeps at least [`THINNEST_RESTING`] under its top, which is measured (the top quantile of the node's
/// Gaussians) where the bottom is the spill: a thing whose top is barely above the surface lies flat on it.
///
/// Lowered, by at most `reach`: the underside of a round thing is hidden under its own bulge from a camera
/// above it, so its box stopped short of the table (the tabletop's apples 2 cm over it, a third of their
/// height). A box further over its surface than `reach` is left where it is: a lamp hanging over a table
/// is over it, not on it. Returns whether the box moved.
pub fn rest_on_support(min: &mut Vec3, max: Vec3, surface: f32, reach: f32) -> bool {
    let lifted = surface.min(max.z - THINNEST_RESTING);
    if lifted > min.z || (min.z > surface && min.z - surface <= reach) {
        min.z = lifted;
        return true;
    }
    false
}

/// The least height [`rest_on_support`] leaves a box: a sheet of paper or a phone lying on a table is
/// thinner, but a box that thin is within the depth noise of its own top (about a centimetre at a metre
/// and a half), so a thinner one would be a guess.
pub const THINNEST_RESTING: f32 = 0.01;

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
        assert!(rest_on_support(&mut min, max, 0.75, 0.03));
        assert_eq!(min, Vec3::new(0.4, 0.4, 0.75));
        // An apple whose box stops 2 cm over the table: lowered onto it.
        let (mut apple, apple_top) = (Vec3::new(0.0, 0.0, 0.77), Vec3::new(0.1, 0.1, 0.83));
        assert!(rest_on_support(&mut apple, apple_top, 0.75, 0.03));
        assert_eq!(apple.z, 0.75);
        // A lamp shade 40 cm over the table: unchanged.
        let (mut shade, shade_top) = (Vec3::new(0.0, 0.0, 1.15), Vec3::new(0.3, 0.3, 1.4));
        assert!(!rest_on_support(&mut shade, shade_top, 0.75, 0.03));
        assert_eq!(shade.z, 1.15);
        // A plate whose top is measured 2 cm over the table: lifted to the table, 2 cm thick.
        let (mut plate, plate_top) = (Vec3::new(0.0, 0.0, 0.71), Vec3::new(0.3, 0.3, 0.77));
        assert!(rest_on_support(&mut plate, plate_top, 0.75, 0.03));
        assert_eq!(plate.z, 0.75);
        // A sheet whose top is barely above it keeps the thinnest resting box under its top.
        let (mut sheet, sheet_top) = (Vec3::new(0.0, 0.0, 0.71), Vec3::new(0.3, 0.3, 0.754));
        assert!(rest_on_support(&mut sheet, sheet_top, 0.75, 0.03));
        assert!((sheet.z - (0.754 - THINNEST_RESTING)).abs() < 1e-6);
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
        let parents = assign_parents(&nodes, 0.03, |_, _| None);
        assert_eq!(
            parents,
            vec![None, Some((0, Relation::Supported)), None, Some((2, Relation::Contained)), None, None]
        );
    }

    #[test]
    fn a_thin_thing_whose_box_dips_into_the_top_rests_on_it() {
        let table = node(Role::Asset, [0.0, 0.0, 0.0], [1.0, 1.0, 0.75]);
        let shelf = node(Role::Asset, [3.0, 0.0, 0.0], [3.4, 1.0, 1.8]);
        // A plate 2 cm thick whose spilled box reaches 4 cm into the table: centre 1 cm under the top.
        let plate = node(Role::Ordinary, [0.3, 0.3, 0.71], [0.55, 0.55, 0.77]);
        assert_eq!(relation(&table, &plate, 0.03), Some(Relation::Supported));
        // Its centre deeper than the spill: it is in the asset, even though it sticks out.
        let vase = node(Role::Ordinary, [0.3, 0.3, 0.6], [0.4, 0.4, 0.8]);
        assert_eq!(relation(&table, &vase, 0.03), Some(Relation::Contained));
        // A book on a shelf inside the bookcase: its top under the bookcase's.
        let book = node(Role::Ordinary, [3.1, 0.4, 1.55], [3.2, 0.6, 1.78]);
        assert_eq!(relation(&shelf, &book, 0.03), Some(Relation::Contained));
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
        let by_box = assign_parents(&nodes, 0.03, |_, _| None);
        assert_eq!(by_box[2], Some((1, Relation::Supported)));
        // But if the cabinet has a shelf just under the cup, the cabinet wins.
        let by_surface = assign_parents(&nodes, 0.03, |a, _| if a == 0 { Some(0.44) } else { Some(0.40) });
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
