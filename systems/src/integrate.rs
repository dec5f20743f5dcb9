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
            // Neighbours more than 5 % of the depth away lie across an occlusion edge: their normal is not
            // the surface's.
            let (x, y, d) = (i % w, i / w, depth[i]);
            let jump = [(x - 1, y), (x + 1, y), (x, y - 1), (x, y + 1)]
                .iter()
                .any(|&(nx, ny)| (depth[ny * w + nx] - d).abs() > 0.05 * d);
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
        .map(|obs| if obs.mask.len() == voxels.len() { mask_voxels(&obs.mask.pixels, &voxels) } else { Vec::new() })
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
