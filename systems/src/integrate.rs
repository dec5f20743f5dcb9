//! Integrate: back-project the frame's valid depth into the sparse voxel grid, activate the blocks it
//! touches, and collect the occupied voxel set V_i^t of every 2D observation.

use bevy_ecs::prelude::*;
use dgsg_components::voxel::{
    BlockCoord, FrameVoxels, ObservedVoxel, VoxelBlock, VoxelIndex, block_and_local, voxel_of,
};
use dgsg_components::{Config, CurrentFrame, Frame};
use glam::{IVec3, Vec3};
use std::collections::HashMap;

/// World point of every pixel with valid depth (`None` elsewhere), row-major like the image.
pub fn world_point_per_pixel(frame: &Frame, max_depth: f32) -> Vec<Option<Vec3>> {
    let Some(world_from_camera) = frame.world_from_camera else {
        return vec![None; frame.depth.len()];
    };
    let k = frame.intrinsics;
    let w = frame.depth.width as usize;
    frame
        .depth
        .pixels
        .iter()
        .enumerate()
        .map(|(i, &d)| {
            if !(d > 0.0 && d <= max_depth) {
                return None;
            }
            // Pixel centres sit at +0.5 (the rasterizer's convention), so a voxel seeded here renders back
            // onto the pixel it came from.
            let (u, v) = ((i % w) as f32 + 0.5, (i / w) as f32 + 0.5);
            let p = world_from_camera.transform_point3(k.unproject(u, v, d));
            p.is_finite().then_some(p)
        })
        .collect()
}

/// Voxel of every pixel with valid depth (`None` elsewhere), row-major like the image.
pub fn voxel_per_pixel(frame: &Frame, voxel_size: f32, max_depth: f32) -> Vec<Option<IVec3>> {
    voxels_of_points(&world_point_per_pixel(frame, max_depth), voxel_size)
}

/// The voxel of each point.
pub fn voxels_of_points(points: &[Option<Vec3>], voxel_size: f32) -> Vec<Option<IVec3>> {
    points.iter().map(|p| p.map(|p| voxel_of(p, voxel_size))).collect()
}

/// The unique voxels of a frame with their mean colour, the mean of their points and, with `with_normals`,
/// their normal (zero without), sorted by coordinate. `points` and `voxels` are per pixel (see
/// [`world_point_per_pixel`], [`voxels_of_points`]).
pub fn observed_voxels(
    frame: &Frame,
    points: &[Option<Vec3>],
    voxels: &[Option<IVec3>],
    with_normals: bool,
) -> Vec<ObservedVoxel> {
    // The normals cost a pass over the depth image with its neighbours: only when a seed uses them.
    let normals = if with_normals { world_normal_per_pixel(frame) } else { vec![Vec3::ZERO; voxels.len()] };
    // (colour sum, point sum, normal sum, pixels); the point sum in f64, so that thousands of points far from
    // the origin average without losing the millimetres.
    let mut acc: HashMap<IVec3, ([f32; 3], [f64; 3], Vec3, u32)> = HashMap::new();
    for (((voxel, point), rgb), normal) in voxels.iter().zip(points).zip(&frame.color.pixels).zip(&normals) {
        let (Some(voxel), Some(point)) = (voxel, point) else { continue };
        let entry = acc.entry(*voxel).or_insert(([0.0; 3], [0.0; 3], Vec3::ZERO, 0));
        for (sum, &channel) in entry.0.iter_mut().zip(rgb) {
            *sum += channel as f32 / 255.0;
        }
        for (sum, coordinate) in entry.1.iter_mut().zip(point.to_array()) {
            *sum += coordinate as f64;
        }
        entry.2 += *normal;
        entry.3 += 1;
    }
    let mut out: Vec<ObservedVoxel> = acc
        .into_iter()
        .map(|(voxel, (rgb, point, normal, n))| ObservedVoxel {
            voxel,
            rgb: rgb.map(|s| s / n as f32),
            centroid: point.map(|s| (s / n as f64) as f32),
            normal: voxel_normal(normal, n),
            pixels: n,
        })
        .collect();
    out.sort_by_key(|o| (o.voxel.z, o.voxel.y, o.voxel.x));
    out
}

/// Two neighbouring pixels lie across an occlusion edge when their depths differ by more than this share of
/// the depth (for the pixel normals and for a mask's spill): 10 cm at 2 m, where a surface seen at 80° from
/// its normal steps about 4 cm per pixel of a 320-pixel-wide image.
const OCCLUSION_JUMP: f32 = 0.05;

/// Unit world-frame normal of every pixel from the frame's depth (central differences, see
/// `loss::normal`), zero where a neighbour is missing or lies across a depth jump.
fn world_normal_per_pixel(frame: &Frame) -> Vec<Vec3> {
    let Some(world_from_camera) = frame.world_from_camera else {
        return vec![Vec3::ZERO; frame.depth.len()];
    };
    let (w, h) = (frame.depth.width as usize, frame.depth.height as usize);
    let depth = &frame.depth.pixels;
    let camera = crate::loss::normal::normals_from_depth(depth, &frame.intrinsics);
    (0..w * h)
        .map(|i| {
            let n = Vec3::from(camera[i]);
            if n == Vec3::ZERO {
                return Vec3::ZERO;
            }
            // Neighbours across an occlusion edge: their normal is not the surface's.
            let (x, y, d) = (i % w, i / w, depth[i]);
            let jump = [(x - 1, y), (x + 1, y), (x, y - 1), (x, y + 1)]
                .iter()
                .any(|&(nx, ny)| (depth[ny * w + nx] - d).abs() > OCCLUSION_JUMP * d);
            if jump { Vec3::ZERO } else { world_from_camera.transform_vector3(n).normalize_or_zero() }
        })
        .collect()
}

/// Pixels' normals agree when their mean is at least this long (the mean of unit vectors spread by 35° on
/// either side is about 0.8; an edge's two faces at 90° give 0.7).
const NORMAL_AGREEMENT: f32 = 0.8;

/// The unit mean of a voxel's `count` pixel normals summed in `sum`; zero when too few pixels have one or
/// they disagree.
fn voxel_normal(sum: Vec3, count: u32) -> [f32; 3] {
    // Three pixels at least: one noisy normal is not a surface's.
    if count < 3 || sum.length() < NORMAL_AGREEMENT * count as f32 {
        return [0.0; 3];
    }
    sum.normalize_or_zero().to_array()
}

/// The mask without the pixels that spilled past the object's outline onto what lies behind it. Such a
/// pixel sees the wall behind a monitor, or the floor beside a chair's leg; voted for the object in every
/// frame where the outline crosses it (and seen only there, the object hiding it otherwise), its voxel
/// became the object's: half the office's monitor instances were the wall 29 cm behind them. Dropped: a
/// masked pixel with a masked 8-neighbour nearer than it by more than [`OCCLUSION_JUMP`] of its depth (the
/// far side of an occlusion edge), and a masked pixel next to one of those on the same surface (within the
/// jump of its depth), since a detector's outline misses by a pixel or two (the scenario's noise by up to
/// `boundary_px` = 1). Only jumps between neighbours count, so a surface seen at a grazing angle, whose
/// depth climbs steadily, keeps its pixels; pixels without depth stay (they vote nothing).
pub fn mask_without_spill(mask: &[bool], depth: &[f32], width: usize) -> Vec<bool> {
    debug_assert_eq!(mask.len(), depth.len());
    let height = mask.len() / width.max(1);
    let usable = |j: usize| mask[j] && depth[j] > 0.0;
    let neighbours = |i: usize| {
        let (x, y) = (i % width, i / width);
        let (x0, x1) = (x.saturating_sub(1), (x + 1).min(width - 1));
        let (y0, y1) = (y.saturating_sub(1), (y + 1).min(height - 1));
        (y0..=y1).flat_map(move |ny| (x0..=x1).map(move |nx| ny * width + nx)).filter(move |&j| j != i)
    };
    let far_side: Vec<bool> = (0..mask.len())
        .map(|i| usable(i) && neighbours(i).any(|j| usable(j) && depth[i] - depth[j] > OCCLUSION_JUMP * depth[i]))
        .collect();
    (0..mask.len())
        .map(|i| {
            if !mask[i] || far_side[i] {
                return false;
            }
            let d = depth[i];
            let next_to_spill =
                usable(i) && neighbours(i).any(|j| far_side[j] && (depth[j] - d).abs() <= OCCLUSION_JUMP * d);
            !next_to_spill
        })
        .collect()
}

/// The unique voxels under a mask, sorted.
pub fn mask_voxels(mask: &[bool], voxels: &[Option<IVec3>]) -> Vec<IVec3> {
    let mut out: Vec<IVec3> = mask.iter().zip(voxels).filter_map(|(&on, v)| if on { *v } else { None }).collect();
    out.sort_by_key(|v| (v.z, v.y, v.x));
    out.dedup();
    out
}

/// The Integrate stage's system.
pub fn integrate_frame(
    mut commands: Commands,
    config: Res<Config>,
    current: Res<CurrentFrame>,
    mut index: ResMut<VoxelIndex>,
    mut frame_voxels: ResMut<FrameVoxels>,
) {
    frame_voxels.observed.clear();
    frame_voxels.of_observation.clear();
    let Some(frame) = current.frame.as_ref() else { return };
    let points = world_point_per_pixel(frame, config.voxel.max_depth);
    let voxels = voxels_of_points(&points, config.voxel.size);
    // Only disc seeds (`seed_thickness` below 1) read a voxel's normal.
    let with_normals = config.gaussian.seed_thickness < 1.0;
    frame_voxels.observed = observed_voxels(frame, &points, &voxels, with_normals);
    frame_voxels.of_observation = current
        .observations
        .iter()
        .map(|obs| {
            if obs.mask.len() != voxels.len() {
                return Vec::new();
            }
            if !config.voxel.drop_mask_spill {
                return mask_voxels(&obs.mask.pixels, &voxels);
            }
            let kept = mask_without_spill(&obs.mask.pixels, &frame.depth.pixels, frame.depth.width as usize);
            mask_voxels(&kept, &voxels)
        })
        .collect();
    // Activate the blocks the frame touches. Block entities are created through commands; the schedule
    // applies them before the next stage, which is the first to read block components.
    let mut last_block = None;
    for observed in &frame_voxels.observed {
        let (block, _) = block_and_local(observed.voxel);
        if last_block == Some(block) {
            continue;
        }
        last_block = Some(block);
        index.blocks.entry(block).or_insert_with(|| commands.spawn((BlockCoord(block), VoxelBlock::default())).id());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 12 × 8 image: a board 1 m away in columns 4..8 before a wall at 1.3 m, its mask spilled two
    /// pixels onto the wall on the left and one on the right.
    fn board_before_a_wall() -> (Vec<bool>, Vec<f32>, usize) {
        let width = 12;
        let depth: Vec<f32> = (0..width * 8).map(|i| if (4..8).contains(&(i % width)) { 1.0 } else { 1.3 }).collect();
        let mask: Vec<bool> = (0..width * 8).map(|i| (2..9).contains(&(i % width))).collect();
        (mask, depth, width)
    }

    #[test]
    fn spill_onto_the_wall_behind_is_dropped_and_the_object_kept() {
        let (mask, depth, width) = board_before_a_wall();
        let kept = mask_without_spill(&mask, &depth, width);
        for (i, &k) in kept.iter().enumerate() {
            assert_eq!(k, (4..8).contains(&(i % width)), "pixel {i} (column {})", i % width);
        }
    }

    #[test]
    fn a_surface_seen_at_a_grazing_angle_and_a_mask_on_one_surface_keep_every_pixel() {
        // A floor seen steeply: depth climbs 4 % per row, under the 5 % of an occlusion edge.
        let width = 10;
        let depth: Vec<f32> = (0..width * 10).map(|i| 2.0 * 1.04f32.powi((i / width) as i32)).collect();
        let mask = vec![true; depth.len()];
        assert_eq!(mask_without_spill(&mask, &depth, width), mask);
        // A mug standing on a table: where they touch the depths agree, and the table beside the mug's
        // foot is not behind it. Only pixels past a jump go.
        let flat = vec![1.5f32; 100];
        let mut with_holes = mask.clone();
        with_holes[55] = false;
        assert_eq!(mask_without_spill(&with_holes, &flat, 10), with_holes);
        // Pixels without depth stay: they vote for no voxel.
        let mut missing = flat.clone();
        missing[12] = 0.0;
        assert_eq!(mask_without_spill(&mask, &missing, 10), mask);
    }
}
