//! The offline query parser: a referring expression → the Target phrase, the Anchor phrases, the spatial
//! relation between them and an optional superlative (paper Sec. III-F's first step, without a VLM).
//!
//! It reads the scenario grammar (docs/SCENARIOS.md: "the largest mug on the coffee table", "the chair
//! between the sofa and the lamp", "the book between the two armchairs") and the free-form variants people
//! type: articles left out or doubled ("mug on table"), a leading "find" / "where is" / "show me", "beside",
//! "by", "close to", "under", "below", "inside", "on top of", "to the left of … / right of …", "the big …" /
//! "the second largest …", plurals after "two". It does not understand negation ("not on the table"),
//! ordinals without a superlative ("the second mug"), counting ("the three books"), colours or materials
//! as relations ("the red one"; they stay in the phrase, which the text encoder scores), or chained
//! relations ("the mug on the table next to the sofa": the first relation wins, the rest is its anchor).

use serde::{Deserialize, Serialize};

/// How the Target relates to its Anchors.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpatialRelation {
    /// No anchor: the Target phrase alone.
    None,
    /// Supported by the anchor (resting on its top).
    On,
    /// Contained in the anchor's box.
    In,
    /// Below the anchor, under its footprint.
    Under,
    /// Box gap of at most 0.3 m (the scenario grammar's "next to").
    NextTo,
    /// Box gap of at most 0.8 m, and the nearest such.
    Near,
    /// Between two anchors (or the two objects of one anchor phrase).
    Between,
    /// To the left / right of the anchor, seen from the anchor's best view.
    LeftOf,
    RightOf,
}

/// An extreme among the Target's candidates.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Superlative {
    /// By box volume.
    Largest,
    Smallest,
    /// By box height.
    Tallest,
}

/// A parsed query.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParsedQuery {
    /// The Target's noun phrase ("coffee table"), articles and the superlative removed.
    pub target: String,
    /// The Anchors' noun phrases, in the order the query names them. "between the two armchairs" gives
    /// one phrase ("armchair") and `two_of_one` set.
    pub anchors: Vec<String>,
    pub relation: SpatialRelation,
    pub superlative: Option<Superlative>,
    /// 1 for "the largest", 2 for "the second largest", …
    pub rank: usize,
    /// "between the two armchairs": both anchors come from the one phrase's candidates.
    pub two_of_one: bool,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParseError {
    #[error("the query `{0}` names nothing to look for")]
    Empty(String),
    #[error("the query `{query}` has no {what} after `{after}`")]
    MissingAnchor { query: String, what: &'static str, after: String },
}

/// Words dropped wherever they stand: articles and politeness.
const FILLER: [&str; 5] = ["the", "a", "an", "please", "some"];
/// Openings dropped at the start: what people put before the expression itself.
const OPENINGS: [&[&str]; 9] = [
    &["find"],
    &["show", "me"],
    &["where", "is"],
    &["where", "s"],
    &["locate"],
    &["select"],
    &["look", "for"],
    &["point", "to"],
    &["i", "am", "looking", "for"],
];
/// Verbs before a relation that add nothing ("the mug sitting on the table").
const POSTURE: [&str; 9] = ["sitting", "standing", "lying", "placed", "resting", "that", "which", "is", "located"];

/// Relation phrases, longest first within each relation so that "on top of" wins over "on".
const RELATIONS: [(&[&str], SpatialRelation); 24] = [
    (&["on", "top", "of"], SpatialRelation::On),
    (&["on"], SpatialRelation::On),
    (&["atop"], SpatialRelation::On),
    (&["inside", "of"], SpatialRelation::In),
    (&["inside"], SpatialRelation::In),
    (&["within"], SpatialRelation::In),
    (&["in"], SpatialRelation::In),
    (&["underneath"], SpatialRelation::Under),
    (&["under"], SpatialRelation::Under),
    (&["below"], SpatialRelation::Under),
    (&["beneath"], SpatialRelation::Under),
    (&["next", "to"], SpatialRelation::NextTo),
    (&["adjacent", "to"], SpatialRelation::NextTo),
    (&["beside"], SpatialRelation::NextTo),
    (&["alongside"], SpatialRelation::NextTo),
    (&["by"], SpatialRelation::NextTo),
    (&["close", "to"], SpatialRelation::Near),
    (&["near", "to"], SpatialRelation::Near),
    (&["near"], SpatialRelation::Near),
    (&["nearby"], SpatialRelation::Near),
    (&["between"], SpatialRelation::Between),
    (&["to", "left", "of"], SpatialRelation::LeftOf),
    (&["left", "of"], SpatialRelation::LeftOf),
    (&["to", "right", "of"], SpatialRelation::RightOf),
];
/// "right of" without "to": after the table above so that "to the right of" matches whole first.
const RIGHT_OF: &[&str] = &["right", "of"];

const SUPERLATIVES: [(&str, Superlative); 12] = [
    ("largest", Superlative::Largest),
    ("biggest", Superlative::Largest),
    ("big", Superlative::Largest),
    ("large", Superlative::Largest),
    ("smallest", Superlative::Smallest),
    ("small", Superlative::Smallest),
    ("little", Superlative::Smallest),
    ("tiny", Superlative::Smallest),
    ("tallest", Superlative::Tallest),
    ("tall", Superlative::Tallest),
    ("highest", Superlative::Tallest),
    ("high", Superlative::Tallest),
];
const ORDINALS: [(&str, usize); 4] = [("second", 2), ("third", 3), ("fourth", 4), ("fifth", 5)];

/// Parses a query (any case, any punctuation).
pub fn parse(query: &str) -> Result<ParsedQuery, ParseError> {
    let lowered = query.to_lowercase();
    let mut words = words_of(&lowered);
    for opening in OPENINGS {
        if words.starts_with(opening) {
            words.drain(..opening.len());
            break;
        }
    }
    let mut rank = 1;
    let mut superlative = None;
    if let Some(&(_, r)) = ORDINALS.iter().find(|(w, _)| words.first() == Some(w)) {
        if let Some(&(_, s)) = words.get(1).and_then(|w| SUPERLATIVES.iter().find(|(x, _)| x == w)) {
            rank = r;
            superlative = Some(s);
            words.drain(..2);
        }
    } else if let Some(&(_, s)) = words.first().and_then(|w| SUPERLATIVES.iter().find(|(x, _)| x == w)) {
        // "the big mug" but not "the tall" alone (then "tall" is the thing asked for).
        if words.len() > 1 {
            superlative = Some(s);
            words.remove(0);
        }
    }
    let relation_at = |at: usize| relation_at(&words, at);
    // A relation before any word of the Target ("on the table"): nothing is named to look for.
    if !words.is_empty() && relation_at(0).is_some() {
        return Err(ParseError::Empty(query.to_string()));
    }
    // The first relation phrase after at least one word of the Target.
    let found = (1..words.len()).find_map(relation_at);
    let Some((at, len, relation)) = found else {
        let target = noun_phrase(&words);
        if target.is_empty() {
            return Err(ParseError::Empty(query.to_string()));
        }
        return Ok(ParsedQuery {
            target,
            anchors: Vec::new(),
            relation: SpatialRelation::None,
            superlative,
            rank,
            two_of_one: false,
        });
    };
    let target = noun_phrase(&words[..at]);
    if target.is_empty() {
        return Err(ParseError::Empty(query.to_string()));
    }
    let rest = &words[at + len..];
    let missing =
        |what| ParseError::MissingAnchor { query: query.to_string(), what, after: words[at..at + len].join(" ") };
    let (anchors, two_of_one) = if relation == SpatialRelation::Between {
        if rest.first() == Some(&"two") || rest.first() == Some(&"both") {
            let phrase = noun_phrase(&rest[1..]);
            if phrase.is_empty() {
                return Err(missing("objects"));
            }
            (vec![singular_phrase(&phrase)], true)
        } else {
            let split = rest.iter().position(|w| *w == "and").ok_or_else(|| missing("`… and …`"))?;
            let (a, b) = (noun_phrase(&rest[..split]), noun_phrase(&rest[split + 1..]));
            if a.is_empty() || b.is_empty() {
                return Err(missing("two anchors"));
            }
            (vec![a, b], false)
        }
    } else {
        let anchor = noun_phrase(rest);
        if anchor.is_empty() {
            return Err(missing("anchor"));
        }
        (vec![anchor], false)
    };
    Ok(ParsedQuery { target, anchors, relation, superlative, rank, two_of_one })
}

/// The relation and the superlative a query's words name, wherever they stand: what a parse that gives
/// only the phrases (the VLM parser's, the paper's prompt) leaves out. The first relation phrase wins, as
/// in [`parse`]; none found is [`SpatialRelation::None`].
pub fn modifiers(query: &str) -> (SpatialRelation, Option<Superlative>, usize) {
    let lowered = query.to_lowercase();
    let words = words_of(&lowered);
    let relation = (0..words.len()).find_map(|at| relation_at(&words, at)).map_or(SpatialRelation::None, |(_, _, r)| r);
    for (i, w) in words.iter().enumerate() {
        if let Some(&(_, s)) = SUPERLATIVES.iter().find(|(x, _)| x == w) {
            let rank =
                i.checked_sub(1).and_then(|j| ORDINALS.iter().find(|(o, _)| *o == words[j])).map_or(1, |&(_, r)| r);
            return (relation, Some(s), rank);
        }
    }
    (relation, None, 1)
}

/// The words of lower-cased text without punctuation and [`FILLER`].
fn words_of(lowered: &str) -> Vec<&str> {
    lowered.split(|c: char| !c.is_alphanumeric()).filter(|w| !w.is_empty() && !FILLER.contains(w)).collect()
}

/// A phrase as the parser's Target and Anchor phrases are: lower case, without punctuation and [`FILLER`].
pub fn clean_phrase(phrase: &str) -> String {
    words_of(&phrase.to_lowercase()).join(" ")
}

/// The relation phrase starting at word `at`, as (at, its length in words, the relation).
fn relation_at(words: &[&str], at: usize) -> Option<(usize, usize, SpatialRelation)> {
    RELATIONS
        .iter()
        .copied()
        .chain(std::iter::once((RIGHT_OF, SpatialRelation::RightOf)))
        .find(|(phrase, _)| words[at..].starts_with(phrase))
        .map(|(phrase, relation)| (at, phrase.len(), relation))
}

/// The words of a phrase without trailing posture verbs ("the mug sitting" before "on").
fn noun_phrase(words: &[&str]) -> String {
    let mut end = words.len();
    while end > 0 && POSTURE.contains(&words[end - 1]) {
        end -= 1;
    }
    words[..end].join(" ")
}

/// The phrase with its last word made singular ("two armchairs" → "armchair"): the inverse of the
/// scenario generator's plural for regular English nouns.
pub fn singular_phrase(phrase: &str) -> String {
    let (head, last) = match phrase.rsplit_once(' ') {
        Some((h, l)) => (format!("{h} "), l),
        None => (String::new(), phrase),
    };
    let one = if let Some(stem) = last.strip_suffix("ies").filter(|s| !s.is_empty()) {
        format!("{stem}y")
    } else if let Some(stem) = last.strip_suffix("ves") {
        // shelves → shelf, knives → knife: the f form is the commoner one.
        if stem.ends_with("ni") || stem.ends_with("wi") || stem.ends_with("li") {
            format!("{stem}fe")
        } else {
            format!("{stem}f")
        }
    } else if ["ses", "xes", "zes", "ches", "shes"].iter().any(|s| last.ends_with(s)) {
        last[..last.len() - 2].to_string()
    } else if let Some(stem) = last.strip_suffix('s').filter(|s| !s.ends_with('s')) {
        stem.to_string()
    } else {
        last.to_string()
    };
    format!("{head}{one}")
}

/// Common names for things that a scenario or a detector vocabulary names otherwise, tried when a phrase
/// retrieves nothing by itself: a CLIP text encoder knows "cup" is near "mug", the scenario oracle's word
/// vectors do not.
pub const SYNONYMS: [(&str, &str); 14] = [
    ("cup", "mug"),
    ("couch", "sofa"),
    ("tv", "television"),
    ("telly", "television"),
    ("screen", "monitor"),
    ("bookcase", "bookshelf"),
    ("plant pot", "plant"),
    ("houseplant", "plant"),
    ("trash can", "bin"),
    ("wastebasket", "bin"),
    ("notebook", "book"),
    ("carpet", "rug"),
    ("bottle of water", "water bottle"),
    ("computer", "laptop"),
];

/// The phrase with a synonym of its last word or of the whole phrase replaced, if the table has one.
pub fn synonym(phrase: &str) -> Option<String> {
    if let Some(&(_, to)) = SYNONYMS.iter().find(|(from, _)| *from == phrase) {
        return Some(to.to_string());
    }
    let (head, last) = phrase.rsplit_once(' ')?;
    SYNONYMS.iter().find(|(from, _)| *from == last).map(|(_, to)| format!("{head} {to}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(q: &str) -> ParsedQuery {
        parse(q).unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn every_kind_of_the_scenario_grammar() {
        let q = p("the coffee table");
        assert_eq!((q.target.as_str(), q.relation, q.anchors.len()), ("coffee table", SpatialRelation::None, 0));
        let q = p("the largest mug");
        assert_eq!((q.target.as_str(), q.superlative, q.rank), ("mug", Some(Superlative::Largest), 1));
        let q = p("the tallest plant");
        assert_eq!(q.superlative, Some(Superlative::Tallest));
        let q = p("the mug on the coffee table");
        assert_eq!(
            (q.target.as_str(), q.relation, q.anchors.clone()),
            ("mug", SpatialRelation::On, vec!["coffee table".to_string()])
        );
        let q = p("the book in the bookshelf");
        assert_eq!((q.relation, q.anchors[0].as_str()), (SpatialRelation::In, "bookshelf"));
        let q = p("the cushion between the sofa and the lamp");
        assert_eq!(
            (q.relation, q.anchors.clone(), q.two_of_one),
            (SpatialRelation::Between, vec!["sofa".into(), "lamp".into()], false)
        );
        let q = p("the side table between the two armchairs");
        assert_eq!((q.target.as_str(), q.anchors.clone(), q.two_of_one), ("side table", vec!["armchair".into()], true));
        let q = p("the chair next to the desk");
        assert_eq!(q.relation, SpatialRelation::NextTo);
        let q = p("the mug near the laptop");
        assert_eq!(q.relation, SpatialRelation::Near);
        let q = p("the smallest bowl on the dining table");
        assert_eq!((q.superlative, q.relation), (Some(Superlative::Smallest), SpatialRelation::On));
    }

    #[test]
    fn free_form_variants() {
        assert_eq!(p("mug on table"), p("the mug on the table"));
        assert_eq!(p("Find the mug on top of the table."), p("the mug on the table"));
        assert_eq!(p("where is the mug sitting on the table?"), p("the mug on the table"));
        assert_eq!(p("the chair beside the desk").relation, SpatialRelation::NextTo);
        assert_eq!(p("the chair by the desk").relation, SpatialRelation::NextTo);
        assert_eq!(p("the bin close to the desk").relation, SpatialRelation::Near);
        assert_eq!(p("the box under the table").relation, SpatialRelation::Under);
        assert_eq!(p("the box below the table").relation, SpatialRelation::Under);
        assert_eq!(p("the book inside the cabinet").relation, SpatialRelation::In);
        assert_eq!(p("the lamp to the left of the sofa").relation, SpatialRelation::LeftOf);
        assert_eq!(p("the lamp right of the sofa").relation, SpatialRelation::RightOf);
        assert_eq!(p("the lamp to the right of the sofa").anchors, vec!["sofa".to_string()]);
        let q = p("the big mug");
        assert_eq!((q.target.as_str(), q.superlative), ("mug", Some(Superlative::Largest)));
        let q = p("the second largest bowl");
        assert_eq!((q.rank, q.superlative), (2, Some(Superlative::Largest)));
        assert_eq!(p("the book between both shelves").anchors, vec!["shelf".to_string()]);
        // "tall" alone is the thing asked for, not a superlative.
        assert_eq!(p("the tall").target, "tall");
    }

    #[test]
    fn what_it_cannot_read_is_an_error_naming_the_query() {
        assert!(matches!(parse("the"), Err(ParseError::Empty(_))));
        assert!(matches!(parse("on the table"), Err(ParseError::Empty(_))));
        let e = parse("the mug on the").unwrap_err();
        assert!(e.to_string().contains("the mug on the") && e.to_string().contains("after `on`"), "{e}");
        assert!(matches!(parse("the cushion between the sofa"), Err(ParseError::MissingAnchor { .. })));
    }

    #[test]
    fn modifiers_are_found_wherever_they_stand() {
        assert_eq!(modifiers("the mug that sits on the table"), (SpatialRelation::On, None, 1));
        assert_eq!(
            modifiers("of the bowls, the second largest one"),
            (SpatialRelation::None, Some(Superlative::Largest), 2)
        );
        assert_eq!(modifiers("the lamp, to the right of the sofa"), (SpatialRelation::RightOf, None, 1));
        assert_eq!(modifiers("the chair"), (SpatialRelation::None, None, 1));
    }

    #[test]
    fn plurals_and_synonyms() {
        for (plural, one) in [
            ("armchairs", "armchair"),
            ("boxes", "box"),
            ("shelves", "shelf"),
            ("glasses", "glass"),
            ("bodies", "body"),
            ("coffee tables", "coffee table"),
            ("knives", "knife"),
        ] {
            assert_eq!(singular_phrase(plural), one);
        }
        assert_eq!(synonym("cup").as_deref(), Some("mug"));
        assert_eq!(synonym("white cup").as_deref(), Some("white mug"));
        assert_eq!(synonym("mug"), None);
    }
}
