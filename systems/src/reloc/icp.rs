//! Robust point-to-plane ICP, coarse to fine: the RGB-D alignment of a frame against the depth of map views.
//!
//! The target is a cloud in world coordinates with normals (the archived views' depth); the source is the
//! frame's depth back-projected in its camera frame. Each iteration pairs every source point with its
//! nearest target point (a hash grid whose cell is the level's correspondence distance), weights the
//! point-to-plane residuals with Tukey's biweight and solves the linearized 6-DoF problem. The levels shrink
//! the correspondence distance and densify the source, so the first levels pull in from far and the last
//! ones are precise.

use std::collections::HashMap;

use dgsg_components::frame::Intrinsics;
use dgsg_components::image::DepthImage;
use glam::{Affine3A, IVec3, Quat, Vec3};

use super::linalg::{Mat6, accumulate, solve_spd, symmetric_eigenvalues, symmetrize};

/// Points with unit normals.
#[derive(Clone, Debug, Default)]
pub struct Cloud {
    pub points: Vec<Vec3>,
    pub normals: Vec<Vec3>,
}

impl Cloud {
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub fn extend(&mut self, other: &Cloud) {
        self.points.extend_from_slice(&other.points);
        self.normals.extend_from_slice(&other.normals);
    }

    pub fn transformed(&self, world_from_camera: &Affine3A) -> Cloud {
        Cloud {
            points: self.points.iter().map(|p| world_from_camera.transform_point3(*p)).collect(),
            normals: self.normals.iter().map(|n| world_from_camera.transform_vector3(*n)).collect(),
        }
    }
}

/// The camera-frame cloud of a depth grid whose cell (x, y) was measured at full-resolution pixel centre
/// `pixel_of(x, y)`, every `step` cells. Normals come from the neighbouring cells (central differences) and
/// face the camera; a cell whose neighbours are missing or lie across a depth jump has no normal and is left
/// out.
pub fn cloud_from_grid(
    depth: &DepthImage,
    intrinsics: &Intrinsics,
    pixel_of: impl Fn(u32, u32) -> [f32; 2],
    step: u32,
    max_depth: f32,
) -> Cloud {
    let (w, h) = (depth.width, depth.height);
    let point = |x: u32, y: u32| -> Option<Vec3> {
        let d = *depth.get(x, y);
        (d > 0.0 && d <= max_depth).then(|| {
            let [u, v] = pixel_of(x, y);
            intrinsics.unproject(u, v, d)
        })
    };
    let mut cloud = Cloud::default();
    let step = step.max(1);
    for y in (1..h.saturating_sub(1)).step_by(step as usize) {
        for x in (1..w.saturating_sub(1)).step_by(step as usize) {
            let Some(p) = point(x, y) else { continue };
            let (Some(l), Some(r), Some(u), Some(d)) =
                (point(x - 1, y), point(x + 1, y), point(x, y - 1), point(x, y + 1))
            else {
                continue;
            };
            // A jump of more than 10 % of the depth between neighbours is an occlusion edge, not a surface.
            let jump = 0.1 * p.z;
            if [l, r, u, d].iter().any(|q| (q.z - p.z).abs() > jump) {
                continue;
            }
            let n = (r - l).cross(d - u);
            let Some(n) = n.try_normalize() else { continue };
            let n = if n.dot(p) > 0.0 { -n } else { n };
            cloud.points.push(p);
            cloud.normals.push(n);
        }
    }
    cloud
}

/// Nearest-neighbour lookup in a uniform hash grid.
struct Grid {
    cell: f32,
    cells: HashMap<IVec3, Vec<u32>>,
}

impl Grid {
    fn new(points: &[Vec3], cell: f32) -> Self {
        let mut cells: HashMap<IVec3, Vec<u32>> = HashMap::new();
        for (i, p) in points.iter().enumerate() {
            cells.entry(Self::key(*p, cell)).or_default().push(i as u32);
        }
        Self { cell, cells }
    }

    fn key(p: Vec3, cell: f32) -> IVec3 {
        (p / cell).floor().as_ivec3()
    }

    /// The nearest point within `cell` of `p` (the 27 cells around it hold every such point).
    fn nearest(&self, points: &[Vec3], p: Vec3) -> Option<(u32, f32)> {
        let k = Self::key(p, self.cell);
        let mut best: Option<(u32, f32)> = None;
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let Some(list) = self.cells.get(&(k + IVec3::new(dx, dy, dz))) else { continue };
                    for &i in list {
                        let d2 = points[i as usize].distance_squared(p);
                        if best.is_none_or(|(_, b)| d2 < b) {
                            best = Some((i, d2));
                        }
                    }
                }
            }
        }
        best.filter(|&(_, d2)| d2 <= self.cell * self.cell).map(|(i, d2)| (i, d2.sqrt()))
    }
}

/// One level of the coarse-to-fine schedule.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IcpLevel {
    /// Correspondences farther apart than this are not paired, metres.
    pub max_distance: f32,
    /// Every this many source points is used.
    pub source_step: usize,
    pub iterations: u32,
}

/// The default schedule: 30 cm → 10 cm → 4 cm. 30 cm pulls in the offsets between a revisit frame and the
/// nearest map view (tens of centimetres); 4 cm is a few times the depth noise of a structured-light or
/// time-of-flight sensor at 2–3 m, so the last level keeps inliers and drops what changed.
pub const DEFAULT_SCHEDULE: [IcpLevel; 3] = [
    IcpLevel { max_distance: 0.30, source_step: 8, iterations: 10 },
    IcpLevel { max_distance: 0.10, source_step: 3, iterations: 8 },
    IcpLevel { max_distance: 0.04, source_step: 1, iterations: 8 },
];

/// What an alignment found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Alignment {
    pub world_from_camera: Affine3A,
    /// Share of the source points with a target point within `inlier_distance` along its normal and within
    /// the last level's correspondence distance.
    pub fitness: f32,
    /// RMS point-to-plane residual of those inliers, metres.
    pub rmse: f32,
    /// Smallest over largest eigenvalue of the last level's normal equations (rotation rows scaled by the
    /// source's mean depth, so both blocks are in metres): near 0, some motion is unconstrained (a plane).
    pub conditioning: f64,
}

/// A point-to-plane residual within this distance counts as an inlier of the final fitness, metres: twice
/// the depth noise of a good RGB-D sensor at 2 m.
pub const INLIER_DISTANCE: f32 = 0.02;

/// Aligns `source` (camera frame) to `target` (world frame) from `start`.
pub fn align(source: &Cloud, target: &Cloud, start: Affine3A, schedule: &[IcpLevel]) -> Option<Alignment> {
    if source.len() < 6 || target.len() < 6 || schedule.is_empty() {
        return None;
    }
    let mean_depth = mean_depth(source);
    let mut pose = start;
    let mut conditioning = 0.0;
    for level in schedule {
        let grid = Grid::new(&target.points, level.max_distance);
        // Tukey's biweight with c at half the correspondence distance: residuals beyond it weigh nothing.
        let c = 0.5 * level.max_distance as f64;
        for _ in 0..level.iterations {
            let mut a: Mat6 = [[0.0; 6]; 6];
            let mut b = [0.0f64; 6];
            let mut pairs = 0usize;
            for p_c in source.points.iter().step_by(level.source_step.max(1)) {
                let p = pose.transform_point3(*p_c);
                let Some((j, _)) = grid.nearest(&target.points, p) else { continue };
                let q = target.points[j as usize];
                let n = target.normals[j as usize];
                let r = n.dot(p - q) as f64;
                if r.abs() >= c {
                    continue;
                }
                let w = (1.0 - (r / c).powi(2)).powi(2);
                let pxn = p.cross(n);
                let jac = [n.x as f64, n.y as f64, n.z as f64, pxn.x as f64, pxn.y as f64, pxn.z as f64];
                accumulate(&mut a, &mut b, &jac, r, w);
                pairs += 1;
            }
            if pairs < 6 {
                return None;
            }
            symmetrize(&mut a);
            conditioning = conditioning_of(&a, mean_depth);
            let neg_b = b.map(|v| -v);
            // A little Levenberg damping: at a coarse level the pairs inside the distance may all lie on one
            // surface (the floor, before the walls come within reach), and the directions they leave free
            // should stay put rather than make the step fail. 1e-6 of the largest diagonal entry does not
            // bias a well-posed step.
            let damping = 1e-6 * (0..6).map(|i| a[i][i]).fold(0.0f64, f64::max);
            let mut damped = a;
            for (i, row) in damped.iter_mut().enumerate() {
                row[i] += damping;
            }
            let x = solve_spd(&damped, &neg_b)?;
            // x = (t, ω) in world axes, applied on the left: p ← exp(ω) p + t.
            let rotation = Quat::from_scaled_axis(Vec3::new(x[3] as f32, x[4] as f32, x[5] as f32));
            let step = Affine3A::from_rotation_translation(rotation, Vec3::new(x[0] as f32, x[1] as f32, x[2] as f32));
            pose = step * pose;
            let moved = (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt()
                + mean_depth * (x[3] * x[3] + x[4] * x[4] + x[5] * x[5]).sqrt();
            // Below 0.1 mm of motion at the scene's depth the level has converged.
            if moved < 1e-4 {
                break;
            }
        }
    }
    let last = schedule.last().expect("checked non-empty");
    let grid = Grid::new(&target.points, last.max_distance);
    let (mut inliers, mut sum2) = (0usize, 0.0f64);
    for p_c in &source.points {
        let p = pose.transform_point3(*p_c);
        if let Some((j, _)) = grid.nearest(&target.points, p) {
            let r = target.normals[j as usize].dot(p - target.points[j as usize]);
            if r.abs() <= INLIER_DISTANCE {
                inliers += 1;
                sum2 += (r as f64).powi(2);
            }
        }
    }
    let fitness = inliers as f32 / source.len() as f32;
    let rmse = if inliers > 0 { (sum2 / inliers as f64).sqrt() as f32 } else { f32::INFINITY };
    Some(Alignment { world_from_camera: super::rigid(pose), fitness, rmse, conditioning })
}

/// Mean distance of a camera-frame cloud's points from the camera (at least 10 cm), metres.
pub fn mean_depth(cloud: &Cloud) -> f64 {
    (cloud.points.iter().map(|p| p.length()).sum::<f32>() / cloud.len().max(1) as f32).max(0.1) as f64
}

/// λ_min / λ_max of the normal equations with the rotation block scaled to metres at `depth`.
pub fn conditioning_of(a: &Mat6, depth: f64) -> f64 {
    let mut scaled = *a;
    let scale = |i: usize| if i < 3 { 1.0 } else { 1.0 / depth };
    for (i, row) in scaled.iter_mut().enumerate() {
        for (k, v) in row.iter_mut().enumerate() {
            *v *= scale(i) * scale(k);
        }
    }
    let e = symmetric_eigenvalues(&scaled);
    if e[5] > 0.0 { (e[0] / e[5]).max(0.0) } else { 0.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three walls of a corner and a box: every motion is constrained.
    fn corner_cloud() -> Cloud {
        let mut cloud = Cloud::default();
        for i in 0..40 {
            for j in 0..40 {
                let (a, b) = (i as f32 * 0.05, j as f32 * 0.05);
                cloud.points.push(Vec3::new(a, b, 0.0));
                cloud.normals.push(Vec3::Z);
                cloud.points.push(Vec3::new(a, 0.0, b));
                cloud.normals.push(Vec3::Y);
                cloud.points.push(Vec3::new(0.0, a, b));
                cloud.normals.push(Vec3::X);
            }
        }
        cloud
    }

    #[test]
    fn aligns_a_corner_moved_by_ten_centimetres_and_five_degrees() {
        let target = corner_cloud();
        let truth = Affine3A::from_rotation_translation(Quat::from_rotation_z(0.3), Vec3::new(1.0, 0.5, 0.2));
        // The source is the target seen from `truth`: camera-frame points.
        let source = target.transformed(&truth.inverse());
        let start = Affine3A::from_rotation_translation(
            Quat::from_rotation_z(0.3 + 5f32.to_radians()) * Quat::from_rotation_x(0.03),
            Vec3::new(1.08, 0.45, 0.25),
        );
        let found = align(&source, &target, start, &DEFAULT_SCHEDULE).unwrap();
        let error = found.world_from_camera.inverse() * truth;
        assert!(Vec3::from(error.translation).length() < 1e-3, "{:?}", error.translation);
        assert!(found.fitness > 0.95, "fitness {}", found.fitness);
        assert!(found.conditioning > 1e-3, "conditioning {}", found.conditioning);
    }

    #[test]
    fn a_plane_alone_is_ill_conditioned() {
        let mut target = Cloud::default();
        for i in 0..40 {
            for j in 0..40 {
                target.points.push(Vec3::new(i as f32 * 0.05, j as f32 * 0.05, 0.0));
                target.normals.push(Vec3::Z);
            }
        }
        let source = target.transformed(&Affine3A::from_translation(Vec3::new(0.0, 0.0, -2.0)));
        // Cholesky refuses the rank-3 system, or the conditioning reports it.
        let found = align(&source, &target, Affine3A::from_translation(Vec3::new(0.0, 0.0, 2.0)), &DEFAULT_SCHEDULE);
        assert!(found.is_none_or(|a| a.conditioning < 1e-6), "{found:?}");
    }
}
