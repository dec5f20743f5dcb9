//! The sides no view faced of things with a round footprint. A mug, a vase, a potted plant or a trash bin is
//! as deep as it is wide; standing before a wall or at a table's far edge it is seen from one side only, and
//! the surface those views see (the front half of its round side, a little of its top) reaches only a
//! little past its axis: the living room's side-table mug measured 5.4 cm deep for 9, the plants in its
//! corners 31 and 21 cm for 55 and 35. Visibility alone cannot place such a side (what no view saw is empty
//! as often as it is the object: docs/BENCHMARKS.md, "the sides no view saw"); the category can, for the
//! few categories whose footprint is round whatever the instance.
//!
//! So the horizontal axis of a round thing's box that is shorter than the other, and that the views saw from
//! one side only, grows to the other axis' extent on the side no view faced. An axis seen from both sides
//! keeps its extent (an oval dish), and the box only grows.

use dgsg_components::instance::ViewObservation;
use glam::Vec3;

/// A view faces a side of a box's axis when its line of sight to the box's centre has at least this
/// component along the axis, toward the side (horizontally, of unit length): about 15°. A view from nearly
/// across the axis sees that side edge-on, at the rim of its silhouette, where the surface it samples is
/// the round side's narrowest sliver.
pub const FACING: f32 = 0.25;

/// `graph.round_categories` normalized for [`is_round`] (see [`dgsg_components::graph::ROUND_CATEGORIES`]).
pub fn categories(configured: &[String]) -> Vec<String> {
    configured.iter().map(|c| normalize(c)).collect()
}

/// Whether `category` is one of `round` (see [`categories`]): the whole phrase, else its last word, singular
/// or plural.
pub fn is_round(category: &str, round: &[String]) -> bool {
    let category = normalize(category);
    let head = category.rsplit(' ').next().unwrap_or_default();
    let singular = head.strip_suffix('s').unwrap_or(head);
    round.iter().any(|r| *r == category || r == head || r == singular)
}

fn normalize(category: &str) -> String {
    category.split_whitespace().collect::<Vec<_>>().join(" ").to_lowercase()
}

/// `[min, max]` with its shorter horizontal axis grown to the longer one's extent on the side none of the
/// `eyes` (camera centres) faced ([`FACING`]); unchanged when both sides of it were faced, or neither (no
/// side to grow on), or when the footprint is already square.
pub fn completed_footprint(min: Vec3, max: Vec3, eyes: impl IntoIterator<Item = Vec3>) -> (Vec3, Vec3) {
    let extent = max - min;
    let (short, long) = if extent.x < extent.y { (0, 1) } else { (1, 0) };
    if !extent.is_finite() || extent[short] >= extent[long] {
        return (min, max);
    }
    let center = (min + max) / 2.0;
    let (mut faced_low, mut faced_high) = (false, false);
    for eye in eyes {
        let to_eye = eye - center;
        let horizontal = to_eye.truncate().length();
        if horizontal <= f32::EPSILON {
            continue;
        }
        let along = to_eye[short] / horizontal;
        faced_high |= along >= FACING;
        faced_low |= along <= -FACING;
    }
    let (mut min, mut max) = (min, max);
    match (faced_low, faced_high) {
        (true, false) => max[short] = min[short] + extent[long],
        (false, true) => min[short] = max[short] - extent[long],
        _ => {}
    }
    (min, max)
}

/// The camera centres of `observations` from session `placed_in` on (the views of the instance where it
/// stands now).
pub fn eyes_since(observations: &[ViewObservation], placed_in: u32) -> impl Iterator<Item = Vec3> + '_ {
    observations
        .iter()
        .filter(move |o| o.view.session >= placed_in)
        .map(|o| Vec3::from(o.world_from_camera.translation))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round() -> Vec<String> {
        categories(&dgsg_components::config::GraphConfig::default().round_categories)
    }

    #[test]
    fn round_categories_match_by_phrase_and_head_word() {
        let round = round();
        assert!(is_round("mug", &round));
        assert!(is_round("Water  Bottle", &round));
        assert!(is_round("trash bin", &round));
        assert!(is_round("plants", &round));
        assert!(!is_round("book", &round));
        assert!(!is_round("bottle opener", &round));
        assert!(!is_round("mug", &[]));
        assert!(is_round("coffee Pot", &categories(&["Coffee  pot".to_string()])));
    }

    /// A 9 cm mug at the origin seen from the −y side only: its box reaches 5.4 cm of its depth.
    #[test]
    fn a_side_no_view_faced_grows_to_the_width() {
        let (min, max) = (Vec3::new(-0.045, -0.045, 0.0), Vec3::new(0.045, 0.009, 0.11));
        let eyes = [Vec3::new(-1.0, -3.0, 1.5), Vec3::new(1.5, -2.5, 1.5), Vec3::new(0.0, -3.0, 1.2)];
        let (grown_min, grown_max) = completed_footprint(min, max, eyes);
        assert_eq!(grown_min, min);
        assert!((grown_max.y - 0.045).abs() < 1e-6, "{grown_max}");
        assert_eq!((grown_max.x, grown_max.z), (max.x, max.z));
        // The same seen from the +y side grows toward −y.
        let (min, max) = (Vec3::new(-0.045, -0.009, 0.0), Vec3::new(0.045, 0.045, 0.11));
        let eyes = [Vec3::new(0.5, 3.0, 1.5)];
        let (grown_min, grown_max) = completed_footprint(min, max, eyes);
        assert!((grown_min.y + 0.045).abs() < 1e-6 && grown_max == max, "{grown_min} {grown_max}");
    }

    #[test]
    fn an_axis_seen_from_both_sides_or_edge_on_keeps_its_extent() {
        let (min, max) = (Vec3::new(-0.1, -0.05, 0.0), Vec3::new(0.1, 0.05, 0.05));
        // An oval dish seen from both sides of its short axis.
        let both = [Vec3::new(0.0, -2.0, 1.0), Vec3::new(0.3, 2.0, 1.0)];
        assert_eq!(completed_footprint(min, max, both), (min, max));
        // Seen only from across the short axis (under 15° onto either side): no side to grow on.
        let across = [Vec3::new(2.0, 0.2, 1.0), Vec3::new(-2.0, -0.2, 1.0)];
        assert_eq!(completed_footprint(min, max, across), (min, max));
        // A square footprint stays.
        let square = (Vec3::new(-0.1, -0.1, 0.0), Vec3::new(0.1, 0.1, 0.05));
        assert_eq!(completed_footprint(square.0, square.1, [Vec3::new(0.0, -2.0, 1.0)]), square);
    }

    /// The short axis along x grows the same way.
    #[test]
    fn the_short_axis_may_be_x() {
        let (min, max) = (Vec3::new(0.40, 4.18, 0.0), Vec3::new(0.72, 4.62, 0.75));
        let eyes = [Vec3::new(3.0, 2.0, 1.5), Vec3::new(2.5, 4.0, 1.5)];
        let (grown_min, grown_max) = completed_footprint(min, max, eyes);
        assert!((grown_min.x - (0.72 - 0.44)).abs() < 1e-5 && grown_max == max, "{grown_min}");
    }
}
