//! Integrate: back-project the frame's valid depth into the sparse voxel grid, activate the blocks it
//! touches, and collect the occupied voxel set V_i^t of every 2D observation.

use bevy_ecs::prelude::*;
use dgsg_components::voxel::{
    BlockCoord, FrameVoxels, ObservedVoxel, VoxelBlock, VoxelIndex, block_and_local, voxel_of,
};
use dgsg_components::{Config, CurrentFrame, Frame};
use glam::IVec3;
use std::collections::HashMap;

/// Voxel of every pixel with valid depth (`None` elsewhere), row-major like the image.
pub fn voxel_per_pixel(frame: &Frame, voxel_size: f32, max_depth: f32) -> Vec<Option<IVec3>> {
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
            p.is_finite().then(|| voxel_of(p, voxel_size))
        })
        .collect()
}

/// The unique voxels of a frame with their mean colour, sorted by coordinate.
pub fn observed_voxels(frame: &Frame, voxels: &[Option<IVec3>]) -> Vec<ObservedVoxel> {
    let mut acc: HashMap<IVec3, ([f32; 3], u32)> = HashMap::new();
    for (voxel, rgb) in voxels.iter().zip(&frame.color.pixels) {
        let Some(voxel) = voxel else { continue };
        let entry = acc.entry(*voxel).or_insert(([0.0; 3], 0));
        for (sum, &channel) in entry.0.iter_mut().zip(rgb) {
            *sum += channel as f32 / 255.0;
        }
        entry.1 += 1;
    }
    let mut out: Vec<ObservedVoxel> = acc
        .into_iter()
        .map(|(voxel, (sum, n))| ObservedVoxel { voxel, rgb: sum.map(|s| s / n as f32), pixels: n })
        .collect();
    out.sort_by_key(|o| (o.voxel.z, o.voxel.y, o.voxel.x));
    out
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
    let voxels = voxel_per_pixel(frame, config.voxel.size, config.voxel.max_depth);
    frame_voxels.observed = observed_voxels(frame, &voxels);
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
