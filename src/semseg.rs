//! Open-vocabulary semantic segmentation metrics (the design's definition): every foreground primitive (an
//! instanced Gaussian) takes the class whose text feature is most similar to its instance's fused feature,
//! is matched to its nearest ground-truth surface point, and counts in a confusion matrix over the classes
//! present in the scene; walls, floor and ceiling are excluded. mAcc is the mean per-class recall, mIoU the
//! mean of TP/(TP+FP+FN), F-mIoU the IoU weighted by each class's ground-truth frequency.

use glam::{IVec3, Vec3};
use std::collections::HashMap;

/// A primitive farther than this from every ground-truth point matches nothing and is left out: it is
/// floating noise, not a mislabelled surface.
pub const MAX_MATCH_DISTANCE: f32 = 0.10;
/// Cell of the nearest-neighbour grid; with MAX_MATCH_DISTANCE it bounds the search to a 5×5×5 block.
const CELL: f32 = 0.05;

/// Ground-truth points bucketed in a uniform grid for nearest-neighbour queries.
pub struct PointGrid {
    cells: HashMap<IVec3, Vec<u32>>,
    points: Vec<Vec3>,
}

impl PointGrid {
    pub fn new(points: Vec<Vec3>) -> Self {
        let mut cells: HashMap<IVec3, Vec<u32>> = HashMap::new();
        for (i, p) in points.iter().enumerate() {
            cells.entry(cell_of(*p)).or_default().push(i as u32);
        }
        Self { cells, points }
    }

    /// Index of the nearest point within `MAX_MATCH_DISTANCE`.
    pub fn nearest(&self, q: Vec3) -> Option<usize> {
        let c = cell_of(q);
        let reach = (MAX_MATCH_DISTANCE / CELL).ceil() as i32;
        let mut best: Option<(f32, usize)> = None;
        for dz in -reach..=reach {
            for dy in -reach..=reach {
                for dx in -reach..=reach {
                    let Some(list) = self.cells.get(&(c + IVec3::new(dx, dy, dz))) else { continue };
                    for &i in list {
                        let d = self.points[i as usize].distance_squared(q);
                        if best.is_none_or(|(bd, _)| d < bd) {
                            best = Some((d, i as usize));
                        }
                    }
                }
            }
        }
        best.filter(|(d, _)| *d <= MAX_MATCH_DISTANCE * MAX_MATCH_DISTANCE).map(|(_, i)| i)
    }
}

fn cell_of(p: Vec3) -> IVec3 {
    (p / CELL).floor().as_ivec3()
}

/// Confusion counts over `classes.len()` classes: `counts[gt][predicted]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Confusion {
    pub counts: Vec<Vec<u64>>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SegmentationScores {
    pub macc: f64,
    pub miou: f64,
    pub fmiou: f64,
    /// Primitives counted.
    pub matched: u64,
}

impl Confusion {
    pub fn new(classes: usize) -> Self {
        Self { counts: vec![vec![0; classes]; classes] }
    }

    pub fn add(&mut self, gt: usize, predicted: usize) {
        self.counts[gt][predicted] += 1;
    }

    /// Scores over the classes with ground-truth support (a class no primitive matched carries no
    /// recall to average).
    pub fn scores(&self) -> SegmentationScores {
        let n = self.counts.len();
        let total: u64 = self.counts.iter().flatten().sum();
        let (mut acc_sum, mut iou_sum, mut fiou, mut supported) = (0.0, 0.0, 0.0, 0usize);
        for c in 0..n {
            let tp = self.counts[c][c] as f64;
            let gt: u64 = self.counts[c].iter().sum();
            let predicted: u64 = (0..n).map(|r| self.counts[r][c]).sum();
            if gt == 0 {
                continue;
            }
            supported += 1;
            let fn_ = gt as f64 - tp;
            let fp = predicted as f64 - tp;
            let iou = tp / (tp + fp + fn_);
            acc_sum += tp / gt as f64;
            iou_sum += iou;
            fiou += gt as f64 / total as f64 * iou;
        }
        let k = supported.max(1) as f64;
        SegmentationScores { macc: acc_sum / k, miou: iou_sum / k, fmiou: fiou, matched: total }
    }
}

/// The class of the most similar text feature (`None` when there are no classes).
pub fn classify(feature: &[f32], class_features: &[Vec<f32>]) -> Option<usize> {
    class_features
        .iter()
        .enumerate()
        .map(|(i, t)| (i, dgsg_systems::associate::cosine(feature, t)))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scores_follow_the_definitions() {
        // Two classes: class 0 has 3 points, 2 right; class 1 has 1 point, right; one 0 predicted as 1.
        let mut c = Confusion::new(2);
        c.add(0, 0);
        c.add(0, 0);
        c.add(0, 1);
        c.add(1, 1);
        let s = c.scores();
        assert!((s.macc - (2.0 / 3.0 + 1.0) / 2.0).abs() < 1e-12);
        let (iou0, iou1) = (2.0 / 3.0, 1.0 / 2.0);
        assert!((s.miou - (iou0 + iou1) / 2.0).abs() < 1e-12);
        assert!((s.fmiou - (0.75 * iou0 + 0.25 * iou1)).abs() < 1e-12);
        assert_eq!(s.matched, 4);
    }

    #[test]
    fn nearest_point_within_reach() {
        let grid = PointGrid::new(vec![Vec3::ZERO, Vec3::new(0.3, 0.0, 0.0), Vec3::new(0.06, 0.0, 0.0)]);
        assert_eq!(grid.nearest(Vec3::new(0.04, 0.0, 0.0)), Some(2));
        assert_eq!(grid.nearest(Vec3::new(0.01, 0.0, 0.0)), Some(0));
        assert_eq!(grid.nearest(Vec3::new(0.0, 0.5, 0.0)), None);
    }
}
