//! Referring expressions generated from a session's ground-truth layout, and a resolver of their grammar.
//!
//! Grammar (lower case, words separated by single spaces):
//! ```text
//! query      := "the " [superlative " "] category [" " modifier]
//! superlative:= "largest" | "smallest"        (volume of the object's own extent)
//!             | "tallest"                     (its height)
//! modifier   := ("on" | "in") " the " anchor                 (the ground-truth support / containment parent)
//!             | "between the " anchor " and the " anchor     (see `between`)
//!             | "between the two " plural                    (the two objects of a category that occurs twice)
//!             | ("next to" | "near") " the " anchor          (box gap ≤ 0.3 m / ≤ 0.8 m)
//! anchor     := category                                     (a category that occurs once in the scene)
//! ```
//! Meaning: take the objects of `category`, keep those the modifier admits, then the superlative's
//! extreme if it beats the runner-up by its margin. The generator emits an expression only when that
//! leaves exactly its target, with extra clearance on the thresholds so that small reconstruction errors
//! do not flip the answer. [`resolve`] implements the same meaning independently, from the text.

use std::collections::BTreeMap;

use super::layout::{Relation, is_structure_id};
use super::shapes::Aabb;
use crate::sequence::{GtQuery, GtRole, SceneGroundTruth};
use glam::{Vec2, Vec3};

/// "next to": at most this gap between boxes, metres.
pub const NEXT_TO_GAP: f32 = 0.3;
/// "near": at most this gap.
pub const NEAR_GAP: f32 = 0.8;
/// Generated "next to" / "near" expressions keep other candidates this much farther than the threshold.
const GAP_CLEARANCE: f32 = 0.25;
/// "between A and B": the target's centre projects onto the segment AB (horizontal plane) within this
/// range of its parameter, at most `BETWEEN_OFFSET` × |AB| away from it.
pub const BETWEEN_RANGE: (f32, f32) = (0.15, 0.85);
pub const BETWEEN_OFFSET: f32 = 0.35;
/// Generated "between" expressions keep the target well inside: a tighter range and offset.
const BETWEEN_SAFE_RANGE: (f32, f32) = (0.25, 0.75);
const BETWEEN_SAFE_OFFSET: f32 = 0.25;
/// Superlatives hold when the extreme beats the runner-up by this factor (volume 1.3×, height 1.15×).
pub const VOLUME_MARGIN: f32 = 1.3;
pub const HEIGHT_MARGIN: f32 = 1.15;
/// Generated expressions of one kind per session, at most; enough for statistics, few enough to run.
const MAX_PER_KIND: usize = 12;

/// An object as the grammar sees it.
#[derive(Clone, Debug, PartialEq)]
pub struct QueryObject {
    pub id: u32,
    pub category: String,
    pub aabb: Aabb,
    /// The object's own extent (its AABB's when unknown).
    pub size: Vec3,
    pub parent: Option<u32>,
    pub relation: Option<Relation>,
}

/// The non-structure objects of one session of a `scene.json`.
pub fn session_objects(scene: &SceneGroundTruth, session: &str) -> Vec<QueryObject> {
    scene
        .objects
        .iter()
        .filter(|o| o.role != GtRole::Structure && !(o.id <= u32::from(u16::MAX) && is_structure_id(o.id as u16)))
        .filter_map(|o| {
            let state = o.state_in(session)?;
            let aabb = Aabb { min: Vec3::from(state.aabb_min), max: Vec3::from(state.aabb_max) };
            Some(QueryObject {
                id: o.id,
                category: o.category.clone(),
                aabb,
                size: o.size.map(Vec3::from).unwrap_or(aabb.size()),
                parent: state.parent,
                relation: match state.relation.as_deref() {
                    Some("on") => Some(Relation::On),
                    Some("in") => Some(Relation::In),
                    _ => None,
                },
            })
        })
        .collect()
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Superlative {
    Largest,
    Smallest,
    Tallest,
}

impl Superlative {
    pub const ALL: [Superlative; 3] = [Superlative::Largest, Superlative::Smallest, Superlative::Tallest];

    pub fn word(self) -> &'static str {
        match self {
            Superlative::Largest => "largest",
            Superlative::Smallest => "smallest",
            Superlative::Tallest => "tallest",
        }
    }

    /// A value where larger is more extreme, and the factor it must beat the runner-up by.
    fn score(self, s: Vec3) -> (f32, f32) {
        match self {
            Superlative::Largest => (s.x * s.y * s.z, VOLUME_MARGIN),
            Superlative::Smallest => (1.0 / (s.x * s.y * s.z).max(1e-12), VOLUME_MARGIN),
            Superlative::Tallest => (s.z, HEIGHT_MARGIN),
        }
    }
}

/// Shortest distance between two boxes (0 when they touch or overlap).
pub fn box_gap(a: &Aabb, b: &Aabb) -> f32 {
    let d = (a.min - b.max).max(b.min - a.max).max(Vec3::ZERO);
    d.length()
}

/// Parameter along AB and distance from the segment's line, horizontal plane, of `p`'s projection.
fn between_coordinates(p: Vec3, a: Vec3, b: Vec3) -> Option<(f32, f32)> {
    let (p, a, b) = (Vec2::new(p.x, p.y), Vec2::new(a.x, a.y), Vec2::new(b.x, b.y));
    let ab = b - a;
    let len2 = ab.length_squared();
    // Anchors closer than 30 cm have no room between them.
    if len2 < 0.09 {
        return None;
    }
    let s = (p - a).dot(ab) / len2;
    let offset = (p - (a + ab * s)).length() / len2.sqrt();
    Some((s, offset))
}

pub fn is_between(p: Vec3, a: Vec3, b: Vec3) -> bool {
    between_coordinates(p, a, b)
        .is_some_and(|(s, off)| s >= BETWEEN_RANGE.0 && s <= BETWEEN_RANGE.1 && off <= BETWEEN_OFFSET)
}

fn is_safely_between(p: Vec3, a: Vec3, b: Vec3) -> bool {
    between_coordinates(p, a, b)
        .is_some_and(|(s, off)| s >= BETWEEN_SAFE_RANGE.0 && s <= BETWEEN_SAFE_RANGE.1 && off <= BETWEEN_SAFE_OFFSET)
}

/// English plural of a category (its last word).
pub fn plural(category: &str) -> String {
    let (head, last) = match category.rsplit_once(' ') {
        Some((h, l)) => (format!("{h} "), l),
        None => (String::new(), category),
    };
    let vowel = |c: char| "aeiou".contains(c);
    let p = if last.ends_with('s')
        || last.ends_with('x')
        || last.ends_with('z')
        || last.ends_with("ch")
        || last.ends_with("sh")
    {
        format!("{last}es")
    } else if last.ends_with('y') && last.len() > 1 && !vowel(last.chars().rev().nth(1).unwrap_or('a')) {
        format!("{}ies", &last[..last.len() - 1])
    } else if let Some(stem) = last.strip_suffix("fe") {
        format!("{stem}ves")
    } else if last.ends_with('f') && !last.ends_with("ff") {
        format!("{}ves", &last[..last.len() - 1])
    } else {
        format!("{last}s")
    };
    format!("{head}{p}")
}

fn counts(objects: &[QueryObject]) -> BTreeMap<&str, usize> {
    let mut c = BTreeMap::new();
    for o in objects {
        *c.entry(o.category.as_str()).or_insert(0) += 1;
    }
    c
}

/// The extreme of `candidates` under a superlative: one object when it beats the runner-up by the
/// margin, else every object within the margin of the extreme (ambiguous).
fn extreme<'a>(candidates: &[&'a QueryObject], superlative: Superlative) -> Vec<&'a QueryObject> {
    let Some(best) = candidates
        .iter()
        .map(|o| superlative.score(o.size).0)
        .fold(None, |m: Option<f32>, v| Some(m.map_or(v, |m| m.max(v))))
    else {
        return Vec::new();
    };
    let margin = superlative.score(candidates[0].size).1;
    candidates.iter().copied().filter(|o| superlative.score(o.size).0 * margin > best).collect()
}

/// Referring expressions for one session, with query ids from `first_id`.
pub fn generate(session: &str, objects: &[QueryObject], first_id: u32) -> Vec<GtQuery> {
    let count = counts(objects);
    let unique = |c: &str| count.get(c) == Some(&1);
    let by_id: BTreeMap<u32, &QueryObject> = objects.iter().map(|o| (o.id, o)).collect();
    let of_category = |c: &str| objects.iter().filter(|o| o.category == c).collect::<Vec<_>>();
    let mut out: Vec<Candidate> = Vec::new();
    let push = |kind: &'static str, text: String, target: u32, anchors: Vec<u32>, out: &mut Vec<Candidate>| {
        if !out.iter().any(|q| q.text == text) {
            out.push(Candidate { text, kind, target, anchors });
        }
    };

    // Category only, for categories that occur once.
    for o in objects.iter().filter(|o| unique(&o.category)) {
        push("category", format!("the {}", o.category), o.id, vec![], &mut out);
    }

    // Support and containment, with the parent named by its (unique) category; the largest-first order
    // of targets with several siblings comes with superlatives below.
    for o in objects {
        let (Some(parent_id), Some(relation)) = (o.parent, o.relation) else { continue };
        let Some(parent) = by_id.get(&parent_id) else { continue };
        if !unique(&parent.category) {
            continue;
        }
        let siblings: Vec<&QueryObject> = of_category(&o.category)
            .into_iter()
            .filter(|s| s.parent == Some(parent_id) && s.relation == Some(relation))
            .collect();
        if siblings.len() == 1 {
            push(
                "relation",
                format!("the {} {} the {}", o.category, relation.name(), parent.category),
                o.id,
                vec![parent_id],
                &mut out,
            );
        } else {
            for sup in Superlative::ALL {
                if let [winner] = extreme(&siblings, sup)[..]
                    && winner.id == o.id
                {
                    let text = format!("the {} {} {} the {}", sup.word(), o.category, relation.name(), parent.category);
                    push("superlative", text, o.id, vec![parent_id], &mut out);
                }
            }
        }
    }

    // Superlatives over a whole category.
    for (&category, &n) in &count {
        if n < 2 {
            continue;
        }
        let all = of_category(category);
        for sup in Superlative::ALL {
            if let [winner] = extreme(&all, sup)[..] {
                push("superlative", format!("the {} {category}", sup.word()), winner.id, vec![], &mut out);
            }
        }
    }

    // Anchors a phrase can name: objects of unique categories, and the pairs of twice-occurring ones.
    let anchors: Vec<&QueryObject> = objects.iter().filter(|o| unique(&o.category)).collect();
    let mut pairs: Vec<(String, &QueryObject, &QueryObject)> = Vec::new();
    for (i, a) in anchors.iter().enumerate() {
        for b in &anchors[i + 1..] {
            pairs.push((format!("the {} and the {}", a.category, b.category), a, b));
        }
    }
    for (&category, &n) in &count {
        if n == 2 {
            let two = of_category(category);
            pairs.push((format!("the two {}", plural(category)), two[0], two[1]));
        }
    }
    for (&category, &n) in &count {
        if n < 2 {
            continue;
        }
        let all = of_category(category);
        for (phrase, a, b) in &pairs {
            if a.category == category || b.category == category {
                continue;
            }
            let (ca, cb) = (a.aabb.center(), b.aabb.center());
            let inside: Vec<&&QueryObject> = all.iter().filter(|o| is_between(o.aabb.center(), ca, cb)).collect();
            if let [target] = inside[..] {
                // "The cushion between the sofa and the lamp" when it lies on the sofa reads wrong.
                let rests_on_anchor = target.parent == Some(a.id) || target.parent == Some(b.id);
                if is_safely_between(target.aabb.center(), ca, cb) && !rests_on_anchor {
                    push("between", format!("the {category} between {phrase}"), target.id, vec![a.id, b.id], &mut out);
                }
            }
        }
    }

    // "next to" and "near", for categories with several objects, against unique-category anchors that
    // are not the target's parent.
    for (&category, &n) in &count {
        if n < 2 {
            continue;
        }
        let all = of_category(category);
        for anchor in anchors.iter().filter(|a| a.category != category) {
            for (words, threshold) in [("next to", NEXT_TO_GAP), ("near", NEAR_GAP)] {
                let gaps: Vec<f32> = all.iter().map(|o| box_gap(&o.aabb, &anchor.aabb)).collect();
                let within: Vec<usize> = (0..all.len()).filter(|&i| gaps[i] <= threshold).collect();
                let [t] = within[..] else { continue };
                let clear = (0..all.len()).all(|i| i == t || gaps[i] > threshold + GAP_CLEARANCE);
                if clear && all[t].parent != Some(anchor.id) && anchor.parent != Some(all[t].id) {
                    push(
                        "near",
                        format!("the {category} {words} the {}", anchor.category),
                        all[t].id,
                        vec![anchor.id],
                        &mut out,
                    );
                }
            }
        }
    }

    select_diverse(out)
        .into_iter()
        .enumerate()
        .map(|(i, Candidate { text, kind, target, anchors })| {
            let category = &by_id[&target].category;
            GtQuery {
                id: first_id + i as u32,
                text,
                session: session.to_string(),
                target,
                anchors,
                kind: kind.to_string(),
                difficulty: if unique(category) { "unique" } else { "multiple" }.to_string(),
            }
        })
        .collect()
}

struct Candidate {
    text: String,
    kind: &'static str,
    target: u32,
    anchors: Vec<u32>,
}

/// At most `MAX_PER_KIND` expressions per kind, taken round-robin over targets (the first expression of
/// every target, then the second, …) so that one object with many anchors does not fill a kind.
fn select_diverse(candidates: Vec<Candidate>) -> Vec<Candidate> {
    let mut rank = Vec::with_capacity(candidates.len());
    let mut seen: BTreeMap<(&'static str, u32), usize> = BTreeMap::new();
    for c in &candidates {
        let n = seen.entry((c.kind, c.target)).or_insert(0);
        rank.push(*n);
        *n += 1;
    }
    let mut order: Vec<usize> = (0..candidates.len()).collect();
    // Stable: within a rank, the generation order.
    order.sort_by_key(|&i| rank[i]);
    let mut taken: BTreeMap<&'static str, usize> = BTreeMap::new();
    let mut keep = vec![false; candidates.len()];
    for i in order {
        let n = taken.entry(candidates[i].kind).or_insert(0);
        if *n < MAX_PER_KIND {
            *n += 1;
            keep[i] = true;
        }
    }
    candidates.into_iter().zip(keep).filter_map(|(c, k)| k.then_some(c)).collect()
}

/// Why an expression does not resolve.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ResolveError {
    #[error("`{text}`: {message}")]
    Grammar { text: String, message: String },
}

/// The objects an expression refers to under the ground truth (exactly one for a good expression).
pub fn resolve(text: &str, objects: &[QueryObject]) -> Result<Vec<u32>, ResolveError> {
    let fail = |message: String| ResolveError::Grammar { text: text.to_string(), message };
    let words: Vec<&str> = text.split(' ').collect();
    let mut categories: Vec<&str> = objects.iter().map(|o| o.category.as_str()).collect();
    categories.sort_unstable();
    categories.dedup();
    // Longest match first, so "coffee table" wins over "table".
    categories.sort_by_key(|c| std::cmp::Reverse(c.split(' ').count()));
    let match_category = |at: usize| -> Option<(&str, usize)> {
        categories.iter().find_map(|c| {
            let n = c.split(' ').count();
            (words.len() >= at + n && words[at..at + n].join(" ") == *c).then_some((*c, at + n))
        })
    };
    let count = counts(objects);
    let anchor = |at: usize| -> Result<(&QueryObject, usize), ResolveError> {
        if words.get(at) != Some(&"the") {
            return Err(fail(format!("expected `the` at word {}", at + 1)));
        }
        let (category, next) =
            match_category(at + 1).ok_or_else(|| fail(format!("no category of the scene at word {}", at + 2)))?;
        if count[category] != 1 {
            return Err(fail(format!("anchor `{category}` occurs {} times", count[category])));
        }
        let object = objects.iter().find(|o| o.category == category).expect("counted above");
        Ok((object, next))
    };

    if words.first() != Some(&"the") {
        return Err(fail("expected the expression to start with `the`".into()));
    }
    let mut at = 1;
    let superlative = Superlative::ALL.into_iter().find(|s| words.get(at) == Some(&s.word()));
    if superlative.is_some() {
        at += 1;
    }
    let (category, next) =
        match_category(at).ok_or_else(|| fail(format!("no category of the scene at word {}", at + 1)))?;
    at = next;
    let mut candidates: Vec<&QueryObject> = objects.iter().filter(|o| o.category == category).collect();
    let rest = &words[at..];
    match rest {
        [] => {}
        ["on" | "in", ..] => {
            let relation = if rest[0] == "on" { Relation::On } else { Relation::In };
            let (parent, end) = anchor(at + 1)?;
            if end != words.len() {
                return Err(fail(format!("unexpected words after `{}`", parent.category)));
            }
            candidates.retain(|o| o.parent == Some(parent.id) && o.relation == Some(relation));
        }
        ["between", "the", "two", ..] => {
            let phrase = rest[3..].join(" ");
            let (a, b) = {
                let pair_category = categories
                    .iter()
                    .find(|c| plural(c) == phrase)
                    .ok_or_else(|| fail(format!("`{phrase}` is no plural of a category")))?;
                let two: Vec<&QueryObject> = objects.iter().filter(|o| o.category == *pair_category).collect();
                if two.len() != 2 {
                    return Err(fail(format!("`the two {phrase}` but there are {}", two.len())));
                }
                (two[0], two[1])
            };
            candidates.retain(|o| is_between(o.aabb.center(), a.aabb.center(), b.aabb.center()));
        }
        ["between", ..] => {
            let (a, end) = anchor(at + 1)?;
            if words.get(end) != Some(&"and") {
                return Err(fail(format!("expected `and` after `{}`", a.category)));
            }
            let (b, end) = anchor(end + 1)?;
            if end != words.len() {
                return Err(fail(format!("unexpected words after `{}`", b.category)));
            }
            candidates.retain(|o| is_between(o.aabb.center(), a.aabb.center(), b.aabb.center()));
        }
        ["next", "to", ..] | ["near", ..] => {
            let (threshold, skip) = if rest[0] == "near" { (NEAR_GAP, 1) } else { (NEXT_TO_GAP, 2) };
            let (a, end) = anchor(at + skip)?;
            if end != words.len() {
                return Err(fail(format!("unexpected words after `{}`", a.category)));
            }
            candidates.retain(|o| box_gap(&o.aabb, &a.aabb) <= threshold);
        }
        _ => return Err(fail(format!("cannot parse `{}`", rest.join(" ")))),
    }
    if let Some(sup) = superlative {
        candidates = extreme(&candidates, sup);
    }
    Ok(candidates.iter().map(|o| o.id).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obj(id: u32, category: &str, min: [f32; 3], max: [f32; 3], parent: Option<u32>) -> QueryObject {
        let aabb = Aabb { min: Vec3::from(min), max: Vec3::from(max) };
        QueryObject {
            id,
            category: category.into(),
            aabb,
            size: aabb.size(),
            parent,
            relation: parent.map(|_| Relation::On),
        }
    }

    fn scene() -> Vec<QueryObject> {
        vec![
            obj(1, "desk", [0.0, 0.0, 0.0], [1.2, 0.6, 0.75], None),
            obj(2, "mug", [0.1, 0.1, 0.75], [0.18, 0.18, 0.85], Some(1)),
            obj(3, "mug", [3.0, 3.0, 0.45], [3.1, 3.1, 0.57], None),
            obj(4, "sofa", [4.0, 0.0, 0.0], [6.0, 0.9, 0.8], None),
            obj(5, "chair", [2.0, 0.0, 0.0], [2.5, 0.5, 0.9], None),
            obj(6, "chair", [2.6, 2.0, 0.0], [3.0, 2.4, 0.7], None),
            obj(7, "coffee table", [2.4, 0.9, 0.0], [3.0, 1.5, 0.45], None),
        ]
    }

    #[test]
    fn plurals() {
        assert_eq!(plural("chair"), "chairs");
        assert_eq!(plural("box"), "boxes");
        assert_eq!(plural("shelf"), "shelves");
        assert_eq!(plural("coffee table"), "coffee tables");
        assert_eq!(plural("toy"), "toys");
        assert_eq!(plural("candy"), "candies");
        assert_eq!(plural("glass"), "glasses");
    }

    #[test]
    fn resolver_reads_each_form() {
        let s = scene();
        assert_eq!(resolve("the sofa", &s).unwrap(), vec![4]);
        assert_eq!(resolve("the mug", &s).unwrap(), vec![2, 3]);
        assert_eq!(resolve("the mug on the desk", &s).unwrap(), vec![2]);
        assert_eq!(resolve("the tallest chair", &s).unwrap(), vec![5]);
        assert_eq!(resolve("the largest mug", &s).unwrap(), vec![3]);
        assert_eq!(resolve("the mug next to the coffee table", &s).unwrap(), Vec::<u32>::new());
        assert_eq!(resolve("the chair near the coffee table", &s).unwrap(), vec![5, 6]);
        assert_eq!(resolve("the chair between the desk and the sofa", &s).unwrap(), vec![5]);
        assert!(resolve("the mug on the chair", &s).is_err(), "chair is not a unique anchor");
        assert!(resolve("a mug", &s).is_err());
        assert!(resolve("the lamp", &s).is_err());
        assert!(resolve("the mug under the desk", &s).is_err());
    }

    #[test]
    fn generated_queries_resolve_to_their_targets() {
        let s = scene();
        let queries = generate("mapping", &s, 0);
        assert!(queries.iter().any(|q| q.kind == "category"));
        assert!(queries.iter().any(|q| q.kind == "relation"));
        assert!(queries.iter().any(|q| q.kind == "superlative"));
        assert!(queries.iter().any(|q| q.kind == "between"));
        for q in &queries {
            assert_eq!(resolve(&q.text, &s).unwrap(), vec![q.target], "{}", q.text);
        }
    }
}
