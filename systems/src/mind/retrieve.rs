//! Candidate retrieval (paper Sec. III-F): a phrase's text feature against every node's fused instance
//! feature, s(q, o) = cos; up to [`MAX_CANDIDATES`] nodes with s ≥ max([`MIN_SCORE`], s_max − [`MARGIN`]).
//! Categories and captions do not enter it: the feature space alone decides, as in the paper.

use dgsg_components::backend::TextEncoder;

use super::{MindNode, parse};

/// At most this many candidates per phrase (the paper's 5).
pub const MAX_CANDIDATES: usize = 5;
/// An absolute floor on the cosine: below it a node is unrelated to the phrase.
pub const MIN_SCORE: f32 = 0.2;
/// Candidates within this of the best score: a phrase that fits one node far better than the rest keeps
/// only that node.
pub const MARGIN: f32 = 0.1;

/// A node and its score, best first.
pub type Candidates = Vec<(u32, f32)>;

/// The candidates of `phrase`, and the phrase actually scored (a synonym when the phrase itself retrieved
/// nothing, see [`parse::synonym`]).
pub fn candidates(
    phrase: &str,
    nodes: &[MindNode],
    encoder: &dyn TextEncoder,
) -> Result<(Candidates, String), dgsg_components::backend::BackendError> {
    let found = score(&encoder.encode(phrase)?, nodes);
    if found.is_empty()
        && let Some(other) = parse::synonym(phrase)
    {
        let again = score(&encoder.encode(&other)?, nodes);
        if !again.is_empty() {
            return Ok((again, other));
        }
    }
    Ok((found, phrase.to_string()))
}

/// The paper's rule over the nodes' features, for a phrase feature `query`.
pub fn score(query: &[f32], nodes: &[MindNode]) -> Candidates {
    let mut scored: Candidates = nodes
        .iter()
        .filter(|n| n.feature.len() == query.len())
        .map(|n| (n.id, cosine(query, &n.feature)))
        .filter(|(_, s)| s.is_finite())
        .collect();
    // Ties go to the smaller id, so that the answer does not depend on the nodes' order.
    scored.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    let Some(&(_, best)) = scored.first() else { return scored };
    let floor = MIN_SCORE.max(best - MARGIN);
    scored.retain(|(_, s)| *s >= floor);
    scored.truncate(MAX_CANDIDATES);
    scored
}

fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let (mut dot, mut na, mut nb) = (0.0f32, 0.0f32, 0.0f32);
    for (x, y) in a.iter().zip(b) {
        dot += x * y;
        na += x * x;
        nb += y * y;
    }
    if na <= 0.0 || nb <= 0.0 { f32::NAN } else { dot / (na.sqrt() * nb.sqrt()) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    fn node(id: u32, feature: Vec<f32>) -> MindNode {
        MindNode { id, feature, ..MindNode::at(id, "x", Vec3::ZERO, Vec3::ONE) }
    }

    #[test]
    fn the_papers_rule_keeps_what_is_close_to_the_best_and_above_the_floor() {
        let nodes = vec![
            node(1, vec![1.0, 0.0, 0.0]),
            node(2, vec![0.95, 0.31, 0.0]),
            node(3, vec![0.7, 0.71, 0.0]),
            node(4, vec![0.0, 0.0, 1.0]),
            node(5, vec![0.0, 1.0]),
        ];
        let found = score(&[1.0, 0.0, 0.0], &nodes);
        // s = 1, 0.95, 0.70, 0; the floor is max(0.2, 0.9): nodes 1 and 2. Node 5's feature has another
        // dimension and is left out.
        assert_eq!(found.iter().map(|c| c.0).collect::<Vec<_>>(), vec![1, 2]);
        let weak = score(&[0.15, 0.0, 0.99], &nodes);
        assert_eq!(weak.iter().map(|c| c.0).collect::<Vec<_>>(), vec![4]);
        let nothing = score(&[0.0, -1.0, 0.0], &nodes);
        assert!(nothing.is_empty());
        let many: Vec<MindNode> = (0..9).map(|i| node(i, vec![1.0, 0.0, 0.0])).collect();
        assert_eq!(score(&[1.0, 0.0, 0.0], &many).len(), MAX_CANDIDATES);
    }
}
