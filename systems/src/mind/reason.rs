//! The offline spatial reasoner: evaluates the parsed relation over the candidates' graph boxes and parents
//! and picks one Target node. Thresholds are the scenario grammar's (`src/scenario/queries.rs`), so that an
//! expression the generator emitted is read with the meaning it was emitted with.

use glam::{Vec2, Vec3};

use super::parse::{ParsedQuery, SpatialRelation, Superlative};
use super::retrieve::Candidates;
use super::{MindNode, Relation};

/// "next to": box gap of at most this, metres.
pub const NEXT_TO_GAP: f32 = 0.3;
/// "near": at most this.
pub const NEAR_GAP: f32 = 0.8;
/// "between A and B": the target's centre projects onto AB within this range of its parameter…
pub const BETWEEN_RANGE: (f32, f32) = (0.15, 0.85);
/// …at most this share of |AB| away from the segment.
pub const BETWEEN_OFFSET: f32 = 0.35;
/// "on" by geometry when the graph has no parent edge: the target's bottom within this of the anchor's top…
const ON_GAP: f32 = 0.08;
/// …and this share of the target's footprint over the anchor's.
const MIN_OVERLAP: f32 = 0.5;
/// "left of" / "right of": within this gap of the anchor, metres (beyond, it is elsewhere in the room).
const SIDE_GAP: f32 = 1.5;
/// Retrieval scores this close are the same to the reasoner (half the retrieval's own margin).
const SCORE_TIE: f32 = 0.05;

/// The size a superlative compares. "largest" / "smallest": the area of the box's two largest extents, not
/// its volume: a node's thinnest extent is mostly the spread of its Gaussians about the surface (a book's
/// 4 cm came out 3 and 5 cm on the living room's shelf, which flipped the volume order of two books whose
/// faces differ by half); "tallest": the height.
pub fn size_measure(size: Vec3, superlative: Superlative) -> f32 {
    match superlative {
        Superlative::Largest | Superlative::Smallest => {
            let mut e = size.to_array();
            e.sort_by(f32::total_cmp);
            e[1] * e[2]
        }
        Superlative::Tallest => size.z,
    }
}

/// The reasoner's pick and why.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    pub node: u32,
    /// The anchors the relation was evaluated against, when any.
    pub anchors: Vec<u32>,
    /// The Target's retrieval score times the anchors' (1 without anchors).
    pub score: f32,
    /// Whether the relation held for the pick (false: no candidate satisfied it and the nearest miss won).
    pub satisfied: bool,
    pub reason: String,
}

/// Picks the Target among `targets` given the anchors' candidate sets (one per anchor phrase).
pub fn decide(
    parsed: &ParsedQuery,
    nodes: &[MindNode],
    targets: &Candidates,
    anchors: &[Candidates],
) -> Option<Decision> {
    let node = |id: u32| nodes.iter().find(|n| n.id == id);
    // (target, anchors, retrieval score, satisfied, cost: lower is better among the satisfied, reason)
    let mut options: Vec<(u32, Vec<u32>, f32, bool, f32, String)> = Vec::new();
    match parsed.relation {
        SpatialRelation::None => {
            for &(t, s) in targets {
                options.push((t, Vec::new(), s, true, 0.0, format!("the node most like `{}`", parsed.target)));
            }
        }
        SpatialRelation::Between => {
            let pairs: Vec<(u32, u32, f32)> = if parsed.two_of_one || anchors.len() == 1 {
                let set = anchors.first().cloned().unwrap_or_default();
                let mut p = Vec::new();
                for (i, &(a, sa)) in set.iter().enumerate() {
                    for &(b, sb) in &set[i + 1..] {
                        p.push((a, b, sa * sb));
                    }
                }
                p
            } else {
                let (sa, sb) = (&anchors[0], anchors.get(1).cloned().unwrap_or_default());
                sa.iter()
                    .flat_map(|&(a, x)| sb.iter().filter(move |(b, _)| *b != a).map(move |&(b, y)| (a, b, x * y)))
                    .collect()
            };
            for &(t, st) in targets {
                let Some(tn) = node(t) else { continue };
                for &(a, b, sab) in &pairs {
                    if a == t || b == t {
                        continue;
                    }
                    let (Some(an), Some(bn)) = (node(a), node(b)) else { continue };
                    let Some((u, off)) = between_coordinates(tn.center, an.center, bn.center) else { continue };
                    let inside = u >= BETWEEN_RANGE.0 && u <= BETWEEN_RANGE.1 && off <= BETWEEN_OFFSET;
                    let cost = off + (0.5 - u).abs();
                    let why = format!(
                        "between #{a} ({}) and #{b} ({}): at {:.0} % of the way, {:.2} of its length off",
                        an.category,
                        bn.category,
                        100.0 * u,
                        off
                    );
                    options.push((t, vec![a, b], st * sab, inside, cost, why));
                }
            }
        }
        relation => {
            let set = anchors.first().cloned().unwrap_or_default();
            for &(t, st) in targets {
                let Some(tn) = node(t) else { continue };
                for &(a, sa) in &set {
                    if a == t {
                        continue;
                    }
                    let Some(an) = node(a) else { continue };
                    let (holds, cost, why) = relation_holds(relation, tn, an, nodes);
                    options.push((t, vec![a], st * sa, holds, cost, why));
                }
            }
        }
    }
    if options.is_empty() {
        return None;
    }
    let satisfied = options.iter().any(|o| o.3);
    if satisfied {
        options.retain(|o| o.3);
    }
    // A superlative ranks the targets that satisfy the relation by size, then takes the rank-th.
    if let Some(superlative) = parsed.superlative {
        let measure = |id: u32| node(id).map_or(0.0, |n| size_measure(n.size, superlative));
        let mut ids: Vec<u32> = options.iter().map(|o| o.0).collect();
        ids.sort_unstable();
        ids.dedup();
        ids.sort_by(|&a, &b| {
            let (ma, mb) = (measure(a), measure(b));
            let order = if superlative == Superlative::Smallest { ma.total_cmp(&mb) } else { mb.total_cmp(&ma) };
            order.then(a.cmp(&b))
        });
        let pick = *ids.get(parsed.rank.saturating_sub(1)).or(ids.last())?;
        let best = options.iter().filter(|o| o.0 == pick).max_by(|a, b| a.2.total_cmp(&b.2))?.clone();
        let word = match superlative {
            Superlative::Largest => "largest",
            Superlative::Smallest => "smallest",
            Superlative::Tallest => "tallest",
        };
        let rank = if parsed.rank > 1 { format!("number {} by ", parsed.rank) } else { String::new() };
        return Some(Decision {
            node: pick,
            anchors: best.1,
            score: best.2,
            satisfied,
            reason: format!("the {rank}{word} of {} candidates; {}", ids.len(), best.5),
        });
    }
    // Among the options whose retrieval score is within SCORE_TIE of the best, the best fit of the relation
    // (lowest cost) wins: two mugs score 0.999 and 0.998 for "mug", a difference that says nothing, while
    // which of them is nearer the vase is what the query asks.
    let best_score = options.iter().map(|o| o.2).fold(f32::MIN, f32::max);
    options.retain(|o| o.2 >= best_score - SCORE_TIE);
    options.sort_by(|a, b| a.4.total_cmp(&b.4).then(b.2.total_cmp(&a.2)).then(a.0.cmp(&b.0)));
    let (node, anchors, score, _, _, why) = options.swap_remove(0);
    let reason = if satisfied { why } else { format!("no candidate satisfies the relation; nearest: {why}") };
    Some(Decision { node, anchors, score, satisfied, reason })
}

/// Whether `relation` holds between target `t` and anchor `a`, a cost (lower: a better fit) and why.
fn relation_holds(relation: SpatialRelation, t: &MindNode, a: &MindNode, nodes: &[MindNode]) -> (bool, f32, String) {
    let gap = box_gap(t, a);
    match relation {
        SpatialRelation::On | SpatialRelation::In => {
            let wanted = if relation == SpatialRelation::On { Relation::Supported } else { Relation::Contained };
            if t.parent == Some(a.id) && t.relation == Some(wanted) {
                let word = if relation == SpatialRelation::On { "on" } else { "in" };
                return (true, 0.0, format!("its graph parent is #{} ({}), {word} it", a.id, a.category));
            }
            // Without the edge (a parent the graph chose otherwise): the geometry of the boxes.
            let (t_lo, t_hi) = t.bounds();
            let (a_lo, a_hi) = a.bounds();
            let overlap = footprint_overlap(t, a);
            if relation == SpatialRelation::On {
                let step = (t_lo.z - a_hi.z).abs();
                let holds = step <= ON_GAP && overlap >= MIN_OVERLAP;
                (
                    holds,
                    step + (1.0 - overlap),
                    format!(
                        "its bottom {:.0} cm from the top of #{} ({}), {:.0} % over it",
                        100.0 * step,
                        a.id,
                        a.category,
                        100.0 * overlap
                    ),
                )
            } else {
                let inside = t.center.cmpge(a_lo).all() && t.center.cmple(a_hi).all();
                let _ = t_hi;
                (
                    inside,
                    if inside { 0.0 } else { gap + 1.0 },
                    format!(
                        "its centre {} the box of #{} ({})",
                        if inside { "inside" } else { "outside" },
                        a.id,
                        a.category
                    ),
                )
            }
        }
        SpatialRelation::Under => {
            // Below the anchor and under its footprint, or the anchor resting on it.
            if a.parent == Some(t.id) && a.relation == Some(Relation::Supported) {
                return (true, 0.0, format!("#{} ({}) rests on it", a.id, a.category));
            }
            let (_, t_hi) = t.bounds();
            let (a_lo, _) = a.bounds();
            let overlap = footprint_overlap(t, a);
            let below = t_hi.z <= a_lo.z + ON_GAP;
            (
                below && overlap >= MIN_OVERLAP,
                (t_hi.z - a_lo.z).max(0.0) + (1.0 - overlap),
                format!("below #{} ({}), {:.0} % under its footprint", a.id, a.category, 100.0 * overlap),
            )
        }
        SpatialRelation::NextTo | SpatialRelation::Near => {
            let limit = if relation == SpatialRelation::NextTo { NEXT_TO_GAP } else { NEAR_GAP };
            (gap <= limit, gap, format!("{:.0} cm from #{} ({})", 100.0 * gap, a.id, a.category))
        }
        SpatialRelation::LeftOf | SpatialRelation::RightOf => {
            // Seen from the anchor's best view, or from the middle of the mapped nodes.
            let eye = a.view_position().unwrap_or_else(|| centroid(nodes));
            let forward = (a.center - eye).truncate().normalize_or_zero();
            let right = Vec2::new(forward.y, -forward.x);
            let lateral = (t.center - a.center).truncate().dot(right);
            let wanted = if relation == SpatialRelation::RightOf { lateral } else { -lateral };
            let side = if relation == SpatialRelation::RightOf { "right" } else { "left" };
            (
                wanted > 0.0 && gap <= SIDE_GAP,
                gap - wanted.min(1.0),
                format!(
                    "{:.0} cm to the {side} of #{} ({}) as seen from its best view",
                    100.0 * wanted,
                    a.id,
                    a.category
                ),
            )
        }
        SpatialRelation::None | SpatialRelation::Between => (true, 0.0, String::new()),
    }
}

/// Gap between two boxes, metres (0 when they touch or overlap).
pub fn box_gap(a: &MindNode, b: &MindNode) -> f32 {
    let (a_lo, a_hi) = a.bounds();
    let (b_lo, b_hi) = b.bounds();
    let d = (b_lo - a_hi).max(a_lo - b_hi).max(Vec3::ZERO);
    d.length()
}

/// Share of `t`'s footprint (XY) that lies over `a`'s.
fn footprint_overlap(t: &MindNode, a: &MindNode) -> f32 {
    let (t_lo, t_hi) = t.bounds();
    let (a_lo, a_hi) = a.bounds();
    let w = (t_hi.x.min(a_hi.x) - t_lo.x.max(a_lo.x)).max(0.0);
    let h = (t_hi.y.min(a_hi.y) - t_lo.y.max(a_lo.y)).max(0.0);
    let area = ((t_hi.x - t_lo.x) * (t_hi.y - t_lo.y)).max(1e-6);
    (w * h / area).min(1.0)
}

/// Where `p` projects onto AB in the horizontal plane: (parameter along AB, distance from the line over
/// |AB|); `None` when A and B are closer than 30 cm (no room between them).
pub fn between_coordinates(p: Vec3, a: Vec3, b: Vec3) -> Option<(f32, f32)> {
    let (p, a, b) = (p.truncate(), a.truncate(), b.truncate());
    let ab = b - a;
    let len2 = ab.length_squared();
    if len2 < 0.09 {
        return None;
    }
    let u = (p - a).dot(ab) / len2;
    let off = (p - (a + u * ab)).length() / len2.sqrt();
    Some((u, off))
}

fn centroid(nodes: &[MindNode]) -> Vec3 {
    if nodes.is_empty() {
        return Vec3::ZERO;
    }
    nodes.iter().map(|n| n.center).sum::<Vec3>() / nodes.len() as f32
}
