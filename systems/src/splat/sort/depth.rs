//! Stage 2, sort by depth: the front-to-back order of the projected Gaussians.

use rayon::prelude::*;

/// Compact indices in front-to-back order (`compact_from_rank`): ascending depth, ties by compact index, i.e.
/// the result of a stable sort.
///
/// Depths are positive finite (projection culls the rest), and positive f32 values order like their bit
/// patterns, so one 64-bit key (depth bits, index) sorts them with a parallel unstable sort — the index in the
/// low bits makes it stable and deterministic.
pub fn depth_order(depths: &[f32]) -> Vec<u32> {
    let mut out = Vec::new();
    depth_order_into(depths, &mut Vec::new(), &mut out);
    out
}

/// [`depth_order`] into `out`, with `keys` as the sort buffer; both keep their memory.
pub fn depth_order_into(depths: &[f32], keys: &mut Vec<u64>, out: &mut Vec<u32>) {
    keys.clear();
    keys.par_extend(depths.par_iter().enumerate().map(|(i, d)| (u64::from(d.to_bits()) << 32) | i as u64));
    keys.par_sort_unstable();
    out.clear();
    out.par_extend(keys.par_iter().map(|&k| k as u32));
}

/// The plain reference: a stable comparison sort.
pub fn depth_order_reference(depths: &[f32]) -> Vec<u32> {
    let mut order: Vec<u32> = (0..depths.len() as u32).collect();
    order.sort_by(|&a, &b| depths[a as usize].total_cmp(&depths[b as usize]));
    order
}

/// `rank_of_compact[compact_from_rank[r]] = r`.
pub fn invert_order(compact_from_rank: &[u32]) -> Vec<u32> {
    let mut out = Vec::new();
    invert_order_into(compact_from_rank, &mut out);
    out
}

/// [`invert_order`] into `rank_of_compact`, keeping its memory.
pub fn invert_order_into(compact_from_rank: &[u32], rank_of_compact: &mut Vec<u32>) {
    rank_of_compact.clear();
    rank_of_compact.resize(compact_from_rank.len(), 0);
    for (rank, &c) in compact_from_rank.iter().enumerate() {
        rank_of_compact[c as usize] = rank as u32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_stable_reference_with_ties() {
        let mut depths = Vec::new();
        let mut state = 12345u32;
        for _ in 0..20_000 {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            // Few distinct values, so many ties must keep index order.
            depths.push(0.01 + (state >> 24) as f32 * 0.05);
        }
        let order = depth_order(&depths);
        assert_eq!(order, depth_order_reference(&depths));
        let rank = invert_order(&order);
        assert!(order.iter().enumerate().all(|(r, &c)| rank[c as usize] == r as u32));
    }
}
