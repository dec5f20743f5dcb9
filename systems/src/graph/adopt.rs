//! Unlabelled Gaussians next to an instance that its masks cover join its node's geometry.
//!
//! A Gaussian gets its instance from the votes of its voxel, and a voxel is voted for only by the masks
//! whose pixels landed in it; a voxel that frames saw but no mask reached seeds a Gaussian of nobody's.
//! The office's binder in its filing cabinet, seen along its 28 cm only in the revisit (through the
//! cabinet's opening, at a grazing angle), had the Gaussians of its far 11 cm in such voxels (each seen by
//! one to four frames, no vote): 46 of the 142 Gaussians inside the binder were unlabelled and its node
//! was 18 cm long. Growing from the instance's own Gaussians through the unlabelled ones within a step of
//! them ([`STEP_VOXELS`]), each taken only where it lies on the surface the views measured and inside the
//! instance's masks in them (`silhouette::seen_inside_by_sessions`), gives the node what its masks say is
//! the object; the floor or wall next to it stops the growth, since the views see it outside the masks.
//! Like the borrowed Gaussians of shared voxels, the adopted ones only grow a node's box.

use glam::{IVec3, Vec3};
use std::collections::{HashMap, HashSet};

/// Growth rounds: each reaches one step further from what was taken, so at most this many steps (about
/// 40 cm with 3 cm voxels) past the instance's own Gaussians; a surface that long and seen by nobody's masks
/// but the instance's is the object's, and a bound keeps a run of mislabelled masks from walking across a
/// room.
pub const MAX_ROUNDS: usize = 8;

/// A step, in voxels: Gaussians are seeded one per voxel, at the centroid of its points, so the next
/// Gaussian of a surface sits in a neighbouring voxel, up to √3 ≈ 1.73 voxels away (a diagonal one); a
/// step of 1.8 reaches those and not the voxel beyond (2).
pub const STEP_VOXELS: f32 = 1.8;

/// A Gaussian is taken only when at least this many of the instance's checked views saw it: one view's
/// mask (a detector's dilation by a pixel) is no evidence.
pub const MIN_VIEWS: u32 = 2;

/// ...and every view that saw it had it inside the mask: a point nothing voted for needs all the evidence
/// there is. With half of them (the own Gaussians' test, `graph.mask_share`), the tabletop's 8 cm bottle
/// took three Gaussians of the cabinet top's back edge, 8–13 cm behind it, that half its views had inside
/// its mask, and its box grew 10 cm deep.
pub const SHARE: f32 = 1.0;

/// The map's unlabelled Gaussians (their scene rows and centres), hashed by cell.
#[derive(Debug, Default)]
pub struct Unlabelled {
    pub rows: Vec<u32>,
    pub centers: Vec<Vec3>,
    cell: f32,
    cells: HashMap<IVec3, Vec<u32>>,
}

impl Unlabelled {
    /// `rows[i]` is the scene row of the Gaussian centred at `centers[i]`; `cell`: the growth's step
    /// ([`STEP_VOXELS`] voxels in the graph's use).
    pub fn new(rows: Vec<u32>, centers: Vec<Vec3>, cell: f32) -> Self {
        debug_assert_eq!(rows.len(), centers.len());
        let mut cells: HashMap<IVec3, Vec<u32>> = HashMap::new();
        for (i, c) in centers.iter().enumerate() {
            if c.is_finite() {
                cells.entry((*c / cell).floor().as_ivec3()).or_default().push(i as u32);
            }
        }
        Self { rows, centers, cell, cells }
    }

    /// The unlabelled Gaussians within one cell of `p`, not yet in `visited` (they are added to it).
    fn unvisited_near(&self, p: Vec3, visited: &mut HashSet<u32>, out: &mut Vec<u32>) {
        let at = (p / self.cell).floor().as_ivec3();
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let Some(members) = self.cells.get(&(at + IVec3::new(dx, dy, dz))) else { continue };
                    for &i in members {
                        if self.centers[i as usize].distance(p) <= self.cell && visited.insert(i) {
                            out.push(i);
                        }
                    }
                }
            }
        }
    }

    /// The unlabelled Gaussians reached from `seeds` in at most `max_rounds` steps of one cell through
    /// Gaussians that `accept` takes (it gets a round's candidates' centres and says which to take; each
    /// candidate is asked once). In the order taken.
    pub fn grow(&self, seeds: &[Vec3], max_rounds: usize, mut accept: impl FnMut(&[Vec3]) -> Vec<bool>) -> Vec<u32> {
        let mut visited: HashSet<u32> = HashSet::new();
        let mut taken: Vec<u32> = Vec::new();
        let mut frontier: Vec<Vec3> = seeds.to_vec();
        let mut candidates: Vec<u32> = Vec::new();
        for _ in 0..max_rounds {
            candidates.clear();
            for &p in &frontier {
                self.unvisited_near(p, &mut visited, &mut candidates);
            }
            if candidates.is_empty() {
                break;
            }
            let centers: Vec<Vec3> = candidates.iter().map(|&i| self.centers[i as usize]).collect();
            let verdicts = accept(&centers);
            frontier.clear();
            for ((&i, &c), keep) in candidates.iter().zip(&centers).zip(verdicts) {
                if keep {
                    taken.push(i);
                    frontier.push(c);
                }
            }
            if frontier.is_empty() {
                break;
            }
        }
        taken
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(xs: std::ops::Range<i32>, step: f32) -> Vec<Vec3> {
        xs.map(|i| Vec3::new(i as f32 * step, 0.0, 0.0)).collect()
    }

    #[test]
    fn growth_follows_accepted_gaussians_one_cell_at_a_time_and_stops_at_rejected_ones() {
        // Unlabelled Gaussians every 2 cm along x from 0 to 1 m; the instance's own end at x = −2 cm; the
        // masks cover x < 0.29.
        let centers = grid(0..51, 0.02);
        let unlabelled = Unlabelled::new((0..51).collect(), centers, 0.03);
        let mut asked: Vec<Vec3> = Vec::new();
        let taken = unlabelled.grow(&[Vec3::new(-0.02, 0.0, 0.0)], 100, |c| {
            asked.extend_from_slice(c);
            c.iter().map(|p| p.x < 0.29).collect()
        });
        let xs: Vec<f32> = taken.iter().map(|&i| unlabelled.centers[i as usize].x).collect();
        assert_eq!(xs.len(), 15, "{xs:?}");
        assert!(xs.iter().all(|&x| x < 0.29));
        // Each candidate was asked once; nothing beyond the first rejected one was.
        let mut seen: Vec<i32> = asked.iter().map(|p| (p.x / 0.02).round() as i32).collect();
        let count = seen.len();
        seen.sort();
        seen.dedup();
        assert_eq!(seen.len(), count);
        assert!(asked.iter().all(|p| p.x < 0.34), "{asked:?}");
    }

    #[test]
    fn rounds_bound_the_reach_and_far_gaussians_are_never_candidates() {
        let mut centers = grid(0..51, 0.02);
        centers.push(Vec3::new(0.0, 2.0, 0.0));
        let unlabelled = Unlabelled::new((0..52).collect(), centers, 0.03);
        let taken = unlabelled.grow(&[Vec3::ZERO], 3, |c| vec![true; c.len()]);
        // Three rounds of at most 3 cm from x = 0: up to x = 0.08 (2 cm steps: 0 and 0.02 in the first).
        let max_x = taken.iter().map(|&i| unlabelled.centers[i as usize].x).fold(0.0f32, f32::max);
        assert!((0.05..=0.09).contains(&max_x), "{max_x}");
        assert!(!taken.contains(&51));
        assert!(unlabelled.grow(&[], 8, |c| vec![true; c.len()]).is_empty());
        assert!(Unlabelled::new(Vec::new(), Vec::new(), 0.03).grow(&[Vec3::ZERO], 8, |_| Vec::new()).is_empty());
    }
}
