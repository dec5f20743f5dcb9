//! Integrate and Densify on fixtures: the voxels of back-projected depth, block activation, and one
//! Gaussian per newly observed voxel, linked both ways.

mod common;

use common::*;
use dgsg::engine::Engine;
use dgsg::run::{RunOptions, replay};
use dgsg_components::gaussian::{Gaussian, SeededBy, rgb_from_sh0};
use dgsg_components::voxel::{BlockCoord, VoxelBlock, VoxelIndex, block_and_local, voxel_of};
use dgsg_components::{Frame, Image, Intrinsics};
use dgsg_systems::integrate::{mask_voxels, observed_voxels, voxel_per_pixel, voxels_of_points, world_point_per_pixel};
use glam::{Affine3A, IVec3, Vec3};
use std::collections::HashSet;

fn plane_frame(depth_m: f32, pose: Affine3A) -> Frame {
    let k = Intrinsics { width: 40, height: 30, fx: 40.0, fy: 40.0, cx: 20.0, cy: 15.0 };
    Frame {
        index: 0,
        timestamp: 0.0,
        intrinsics: k,
        color: Image::filled(k.width, k.height, [255, 128, 0]),
        depth: Image::filled(k.width, k.height, depth_m),
        world_from_camera: Some(pose),
        odometry_world_from_camera: None,
        gt_instances: None,
    }
}

#[test]
fn back_projection_lands_in_the_analytic_voxels() {
    // Camera at the origin looking along +z at a plane z = 2 m: every voxel has z index ⌊2 / 0.03⌋, and
    // pixel (u, v) lands at x = (u + 0.5 − cx) / fx · 2.
    let frame = plane_frame(2.0, Affine3A::IDENTITY);
    let voxels = voxel_per_pixel(&frame, 0.03, 10.0);
    for (i, v) in voxels.iter().enumerate() {
        let (u, v_px) = ((i % 40) as f32 + 0.5, (i / 40) as f32 + 0.5);
        let want = voxel_of(Vec3::new((u - 20.0) / 40.0 * 2.0, (v_px - 15.0) / 40.0 * 2.0, 2.0), 0.03);
        assert_eq!(v.unwrap(), want);
        assert_eq!(want.z, (2.0f32 / 0.03).floor() as i32);
    }
    // Depth beyond the limit or invalid is not integrated.
    assert!(voxel_per_pixel(&frame, 0.03, 1.5).iter().all(Option::is_none));
    let mut holes = frame.clone();
    holes.depth.pixels[5] = 0.0;
    holes.depth.pixels[6] = f32::NAN;
    let v = voxel_per_pixel(&holes, 0.03, 10.0);
    assert!(v[5].is_none() && v[6].is_none() && v[7].is_some());
    // A mask's voxels are the unique voxels under it.
    let mask: Vec<bool> = (0..1200).map(|i| i % 40 < 10).collect();
    let under = mask_voxels(&mask, &voxels);
    let want: HashSet<IVec3> = voxels.iter().zip(&mask).filter(|(_, m)| **m).map(|(v, _)| v.unwrap()).collect();
    assert_eq!(under.len(), want.len());
    assert!(under.iter().all(|v| want.contains(v)));
}

fn run(engine: &mut Engine, dir: &std::path::Path) {
    replay(engine, &RunOptions::new(dir)).unwrap();
}

#[test]
fn every_observed_voxel_seeds_exactly_one_gaussian() {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 3, 0);
    // Without optimization Gaussians stay where they were seeded; the paper's seeds, at voxel centres, make
    // that place exact (the default centroid seeds are checked on a plane below).
    let mut config = fixture_config();
    config.keyframe.iterations = 0;
    config.gaussian.seed = dgsg_components::config::SeedPosition::VoxelCenter;
    let mut engine = Engine::new(config);
    run(&mut engine, dir.path());

    // The voxels the fixture's depth falls into, computed independently of the stage.
    let voxel_size = engine.config().voxel.size;
    let mut expected: HashSet<IVec3> = HashSet::new();
    for i in 0..3 {
        let frame = Frame {
            index: i,
            timestamp: 0.0,
            intrinsics: intrinsics(),
            color: color(i, W, H),
            // As stored: millimetres.
            depth: Image::from_pixels(W, H, depth(i, W, H).iter().map(|d| (d * 1000.0).round() / 1000.0).collect())
                .unwrap(),
            world_from_camera: Some(pose(i)),
            odometry_world_from_camera: None,
            gt_instances: None,
        };
        expected.extend(voxel_per_pixel(&frame, voxel_size, 10.0).into_iter().flatten());
    }
    let world = &mut engine.world;
    let mut means = world.query::<(bevy_ecs::entity::Entity, &Gaussian, &SeededBy)>();
    let gaussians: Vec<_> = means.iter(world).map(|(e, g, s)| (e, g.mean, *s, g.sh0)).collect();
    assert_eq!(gaussians.len(), expected.len(), "one Gaussian per voxel");
    let mut blocks = world.query::<(&BlockCoord, &VoxelBlock)>();
    let index = world.resource::<VoxelIndex>();
    let expected_blocks: HashSet<IVec3> = expected.iter().map(|v| block_and_local(*v).0).collect();
    assert_eq!(index.blocks.len(), expected_blocks.len());
    for (entity, mean, seeded, sh0) in &gaussians {
        let voxel = voxel_of(*mean, voxel_size);
        assert!(expected.contains(&voxel));
        // The Gaussian sits at its voxel's centre and is the one its voxel records.
        assert!((*mean - dgsg_components::voxel::voxel_center(voxel, voxel_size)).length() < 1e-5);
        let (_, block) = blocks.get(world, seeded.block).map(|(c, b)| (c.0, b)).unwrap();
        assert_eq!(block.voxels[seeded.voxel as usize].gaussian, Some(*entity));
        let rgb = rgb_from_sh0(*sh0);
        assert!(rgb.min_element() >= -1e-4 && rgb.max_element() <= 1.0 + 1e-4);
    }
}

#[test]
fn revisiting_the_same_surface_adds_no_gaussians() {
    let dir = tempfile::tempdir().unwrap();
    write_native(dir.path(), 3, 0);
    let mut engine = Engine::new(fixture_config());
    run(&mut engine, dir.path());
    let count = |engine: &mut Engine| engine.world.query::<&Gaussian>().iter(&engine.world).count();
    let first = count(&mut engine);
    run(&mut engine, dir.path());
    assert_eq!(count(&mut engine), first);
}

#[test]
fn a_voxel_seen_on_a_tilted_plane_records_its_points_centroid_and_the_plane_normal() {
    // The plane n·X = 2 m seen from the origin, tilted 50° about the camera's x axis (a floor seen obliquely).
    let normal = Vec3::new(0.0, -(50f32.to_radians().sin()), -(50f32.to_radians().cos()));
    let offset = -2.0f32;
    // 2 cm pixels at 3 m: a 5 cm voxel holds several, enough for a normal.
    let k = Intrinsics { width: 80, height: 60, fx: 160.0, fy: 160.0, cx: 40.0, cy: 30.0 };
    let mut frame = Frame {
        intrinsics: k,
        color: Image::filled(k.width, k.height, [255, 128, 0]),
        depth: Image::filled(k.width, k.height, 0.0),
        ..plane_frame(1.0, Affine3A::IDENTITY)
    };
    for (i, d) in frame.depth.pixels.iter_mut().enumerate() {
        let (x, y) = ((i % 80) as f32 + 0.5, (i / 80) as f32 + 0.5);
        let ray = Vec3::new((x - k.cx) / k.fx, (y - k.cy) / k.fy, 1.0);
        // X = z·ray on the plane: z = offset / (n·ray).
        *d = offset / normal.dot(ray);
    }
    let points = world_point_per_pixel(&frame, 10.0);
    let voxels = voxels_of_points(&points, 0.05);
    let observed = observed_voxels(&frame, &points, &voxels, true);
    assert!(observed.len() > 20, "{} voxels", observed.len());
    let (mut with_normal, mut well_seen, mut well_seen_with_normal) = (0, 0, 0);
    for v in &observed {
        let centroid = Vec3::from(v.centroid);
        // On the surface (a voxel centre would be up to 4 cm off it), and inside its own voxel.
        assert!((normal.dot(centroid) - offset).abs() < 1e-3, "{v:?}");
        assert_eq!(voxel_of(centroid, 0.05), v.voxel);
        let n = Vec3::from(v.normal);
        if v.pixels >= 6 {
            well_seen += 1;
            well_seen_with_normal += usize::from(n != Vec3::ZERO);
        }
        if n != Vec3::ZERO {
            with_normal += 1;
            // Facing the camera: the measured normal is ±n, oriented towards the viewer.
            assert!(n.dot(normal).abs() > 2f32.to_radians().cos(), "{v:?} vs {normal}");
        }
    }
    // Voxels with fewer than three pixels (the far part of the plane) or at the image border get none; a
    // voxel seen by six pixels or more almost always does.
    assert!(with_normal > 100, "{with_normal} of {} voxels have a normal", observed.len());
    assert!(well_seen > 50 && well_seen_with_normal * 10 >= well_seen * 8, "{well_seen_with_normal} of {well_seen}");
}
