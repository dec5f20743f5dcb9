//! Forward properties of the CPU rasterizer: it agrees with the plain per-pixel reference, culled Gaussians
//! change nothing, subset masks, labels, determinism, and robustness to broken input.

mod common;

use common::{Rng, camera, culled_gaussians, random_scene, world_point};
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{
    GaussianParams, ImageGrads, NO_GAUSSIAN, RenderOptions, Rendered, SavedForward, SplatBackend, SplatError, Subset,
};
use dgsg_systems::splat::camera::CameraModel;
use dgsg_systems::splat::reference::render_reference;
use dgsg_systems::splat::{CpuSplat, SimdLevel, backward, forward, forward_with, project};
use glam::{Quat, Vec3};

fn options() -> RenderOptions {
    RenderOptions { background: [0.1, 0.2, 0.3], ..Default::default() }
}

#[test]
fn tiled_rasterizer_equals_the_per_pixel_reference() {
    // 100×70 has partial tiles on two sides. The dense scene saturates pixels (early termination, alpha clamp
    // and the tile early exit all act); the sparse one leaves background showing.
    let cam = camera(100, 70);
    for (seed, n, opacity_boost) in [(10u64, 150usize, 0.0f32), (11, 600, 4.0)] {
        let mut rng = Rng::new(seed);
        let mut params = random_scene(&mut rng, &cam, n, [1.0, 4.0], [0.02, 0.2]);
        for o in &mut params.opacity_logits {
            *o += opacity_boost;
        }
        let opts = options();
        let (out, saved) = forward(&params, None, &cam, &opts).unwrap();
        let reference = render_reference(&saved.projected, 100, 70, opts.background, &opts.settings);
        // Same alpha function, same order per pixel: the tiling may not change a single bit.
        assert_eq!(out.color, reference.color, "seed {seed}");
        assert_eq!(out.depth, reference.depth);
        assert_eq!(saved.final_transmittance, reference.transmittance);
        let dominant: Vec<u32> = reference
            .dominant
            .iter()
            .map(|&c| if c == NO_GAUSSIAN { NO_GAUSSIAN } else { saved.projected.global_from_compact[c as usize] })
            .collect();
        assert_eq!(out.dominant, dominant);
        if opacity_boost > 0.0 {
            assert!(out.alpha.iter().filter(|&&a| a > 0.999).count() > 1000, "the dense scene must saturate pixels");
        }
    }
}

#[test]
fn empty_scene_renders_the_background() {
    let cam = camera(33, 17);
    let (out, _) = forward(&GaussianParams::default(), None, &cam, &options()).unwrap();
    assert!(out.color.iter().all(|c| *c == [0.1, 0.2, 0.3]));
    assert!(out.alpha.iter().all(|&a| a == 0.0) && out.depth.iter().all(|&d| d == 0.0));
    assert!(out.dominant.iter().all(|&d| d == NO_GAUSSIAN));
}

fn random_weights(n: usize, rng: &mut Rng) -> ImageGrads {
    ImageGrads {
        v_color: (0..n).map(|_| [rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)]).collect(),
        v_depth: (0..n).map(|_| rng.uniform(-1.0, 1.0)).collect(),
        v_alpha: (0..n).map(|_| rng.uniform(-1.0, 1.0)).collect(),
    }
}

#[test]
fn culled_and_broken_gaussians_change_nothing_and_get_zero_gradients() {
    let mut rng = Rng::new(20);
    let cam = camera(48, 40);
    let base = random_scene(&mut rng, &cam, 40, [1.5, 3.0], [0.03, 0.2]);
    let opts = options();
    let v = random_weights(48 * 40, &mut rng);
    let (base_out, base_saved) = forward(&base, None, &cam, &opts).unwrap();
    let base_grads = backward(&base, &base_saved, &v).unwrap();

    // Interleave the bad Gaussians with the good ones (bad at every third index).
    let bad = culled_gaussians(&cam);
    let mut mixed = GaussianParams::default();
    let mut good_at = Vec::new();
    let mut bad_at = Vec::new();
    let mut bad_iter = bad.iter();
    for i in 0..base.len() {
        if i % 3 == 0
            && let Some((_, g)) = bad_iter.next()
        {
            bad_at.push(mixed.len());
            mixed.extend_from(g);
        }
        good_at.push(mixed.len() as u32);
        mixed.extend_from(&base.gather(&[i as u32]));
    }
    for (_, g) in bad_iter {
        bad_at.push(mixed.len());
        mixed.extend_from(g);
    }
    assert_eq!(bad_at.len(), bad.len());

    let (out, saved) = forward(&mixed, None, &cam, &opts).unwrap();
    assert_eq!(saved.stats.visible, base_saved.stats.visible, "every bad Gaussian must be culled");
    assert_eq!(out.color, base_out.color);
    assert_eq!(out.depth, base_out.depth);
    assert_eq!(out.alpha, base_out.alpha);
    let remapped: Vec<u32> =
        base_out.dominant.iter().map(|&d| if d == NO_GAUSSIAN { d } else { good_at[d as usize] }).collect();
    assert_eq!(out.dominant, remapped);

    let grads = backward(&mixed, &saved, &v).unwrap();
    assert_eq!(grads.v_pose, base_grads.v_pose);
    let g = &grads.gaussians;
    for (k, &i) in bad_at.iter().enumerate() {
        let all_zero = g.v_means[i] == [0.0; 3]
            && g.v_log_scales[i] == [0.0; 3]
            && g.v_rotations[i] == [0.0; 4]
            && g.v_sh0[i] == [0.0; 3]
            && g.v_opacity_logits[i] == 0.0;
        assert!(all_zero, "{} got a gradient", bad[k].0);
    }
    for (b, &i) in good_at.iter().enumerate() {
        let i = i as usize;
        assert_eq!(g.v_means[i], base_grads.gaussians.v_means[b]);
        assert_eq!(g.v_rotations[i], base_grads.gaussians.v_rotations[b]);
        assert_eq!(g.v_opacity_logits[i], base_grads.gaussians.v_opacity_logits[b]);
    }
}

#[test]
fn huge_finite_and_tiny_scales_render_finite_images_and_gradients() {
    // Not culled (their covariance is finite), but extreme: a 3 km Gaussian covering everything and a
    // sub-nanometre one that is all blur. Nothing may turn into NaN or infinity.
    let mut rng = Rng::new(21);
    let cam = camera(48, 40);
    let mut params = random_scene(&mut rng, &cam, 10, [1.5, 3.0], [0.05, 0.2]);
    let centre = world_point(&cam, 20.0, 18.0, 2.0);
    params.push(centre, Vec3::splat(8.0), [1.0, 0.0, 0.0, 0.0], Vec3::splat(0.5), 0.3);
    params.push(centre, Vec3::splat(-25.0), [0.3, 0.1, 0.0, 0.9], Vec3::splat(0.5), 0.3);
    let (out, saved) = forward(&params, None, &cam, &options()).unwrap();
    assert!(out.color.iter().flatten().chain(&out.depth).chain(&out.alpha).all(|v| v.is_finite()));
    let v = random_weights(48 * 40, &mut rng);
    let g = backward(&params, &saved, &v).unwrap();
    let gs = &g.gaussians;
    let all =
        gs.v_means.iter().flatten().chain(gs.v_log_scales.iter().flatten()).chain(gs.v_rotations.iter().flatten());
    assert!(all.chain(gs.v_sh0.iter().flatten()).chain(&gs.v_opacity_logits).chain(&g.v_pose).all(|v| v.is_finite()));
}

#[test]
fn subset_mask_equals_the_alpha_of_the_subset_rendered_alone() {
    let mut rng = Rng::new(30);
    let cam = camera(64, 48);
    let params = random_scene(&mut rng, &cam, 200, [1.0, 4.0], [0.02, 0.15]);
    // Unsorted with a duplicate: the list's order and repeats must not matter.
    let subset: Vec<u32> = vec![17, 3, 150, 42, 3, 99, 120, 121, 7];
    let mut unique = subset.clone();
    unique.sort_unstable();
    unique.dedup();
    let backend = CpuSplat;
    let scene = SplatScene::from_params(params.clone());
    let mask = backend.render_alpha(&scene, Subset::Rows(&subset), &cam, &options()).unwrap();
    let alone_scene = SplatScene::from_params(params.gather(&unique));
    let alone = backend.render(&alone_scene, Subset::All, &cam, &options()).unwrap();
    assert_eq!(mask, alone.images.alpha);
    assert!(mask.iter().any(|&a| a > 0.3), "the subset must be visible for the test to mean anything");
    // Only the subset was projected.
    let (_, saved) = forward(&params, Some(&subset), &cam, &options()).unwrap();
    assert!(saved.projected.global_from_compact.iter().all(|g| unique.contains(g)));
    // Its masks differ from the whole scene's alpha.
    let (all, _) = forward(&params, None, &cam, &options()).unwrap();
    assert_ne!(mask, all.alpha);
}

#[test]
fn label_image_carries_the_label_of_the_largest_weight() {
    let cam = camera(64, 48);
    let mut params = GaussianParams::default();
    let unit = [1.0, 0.0, 0.0, 0.0];
    // Left: one near opaque Gaussian (label 7) in front of a wide faint one (label 9) spanning both halves.
    params.push(world_point(&cam, 16.0, 24.0, 2.0), Vec3::splat(0.08f32.ln()), unit, Vec3::ONE, 0.9);
    params.push(
        world_point(&cam, 32.0, 24.0, 3.0),
        Vec3::new(0.8f32.ln(), 0.3f32.ln(), 0.1f32.ln()),
        unit,
        Vec3::ZERO,
        0.3,
    );
    let labels = [7u32, 9];
    let scene = SplatScene::from_params(params);
    let image = CpuSplat.render_labels(&scene, &labels, 0, &cam, &options()).unwrap();
    assert_eq!(image[24 * 64 + 16], 7);
    assert_eq!(image[24 * 64 + 50], 9);
    assert_eq!(image[2 * 64 + 2], 0, "nothing reaches the corner");
    assert!(matches!(CpuSplat.render_labels(&scene, &[1], 0, &cam, &options()), Err(SplatError::Length { .. })));
}

#[test]
fn repeated_renders_and_gradients_are_bit_identical_whatever_the_thread_count() {
    let mut rng = Rng::new(40);
    let cam = camera(80, 64);
    let params = random_scene(&mut rng, &cam, 3000, [1.0, 5.0], [0.01, 0.1]);
    let v = random_weights(80 * 64, &mut rng);
    let run = || {
        let (out, saved) = forward(&params, None, &cam, &options()).unwrap();
        let grads = backward(&params, &saved, &v).unwrap();
        (out, grads)
    };
    let first = run();
    assert_eq!(run(), first);
    let single = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(run);
    assert_eq!(single, first);
    let three = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap().install(run);
    assert_eq!(three, first);
}

#[test]
fn bad_calls_are_errors_not_panics() {
    let mut rng = Rng::new(50);
    let cam = camera(32, 32);
    let params = random_scene(&mut rng, &cam, 5, [1.0, 2.0], [0.05, 0.1]);
    assert!(matches!(forward(&params, Some(&[5]), &cam, &options()), Err(SplatError::SubsetIndex { index: 5, .. })));
    let mut short = params.clone();
    short.sh0.pop();
    assert!(matches!(forward(&short, None, &cam, &options()), Err(SplatError::Length { what: "sh0", .. })));
    let mut bad_cam = cam;
    bad_cam.intrinsics.fx = f32::NAN;
    assert!(matches!(forward(&params, None, &bad_cam, &options()), Err(SplatError::Intrinsics(_))));
    let mut bad_settings = options();
    bad_settings.settings.alpha_max = 1.0;
    assert!(matches!(forward(&params, None, &cam, &bad_settings), Err(SplatError::Settings(_))));
    let scene = SplatScene::from_params(params.clone());
    let rendered = CpuSplat.render(&scene, Subset::All, &cam, &options()).unwrap();
    assert!(matches!(CpuSplat.backward(&scene, &rendered, &ImageGrads::zeros(8, 8)), Err(SplatError::Length { .. })));
    let foreign = Rendered { images: rendered.images.clone(), saved: SavedForward(Box::new(3u8)) };
    assert!(matches!(
        CpuSplat.backward(&scene, &foreign, &ImageGrads::zeros(32, 32)),
        Err(SplatError::ForeignSavedState(_))
    ));
}

#[test]
fn projection_alone_culls_what_the_full_pipeline_culls() {
    // Stage-level check: project() keeps exactly the Gaussians that reach the image.
    let cam = camera(48, 40);
    let bad = culled_gaussians(&cam);
    let mut all = GaussianParams::default();
    for (_, g) in &bad {
        all.extend_from(g);
    }
    let settings = options().settings;
    let projected = project::project(&all, None, &CameraModel::new(&cam, &settings), &settings);
    assert!(
        projected.is_empty(),
        "kept {:?}",
        projected.global_from_compact.iter().map(|&g| bad[g as usize].0).collect::<Vec<_>>()
    );
}

#[test]
fn every_simd_level_gives_bit_identical_images_and_gradients() {
    let mut rng = Rng::new(60);
    let cam = camera(72, 40);
    let params = random_scene(&mut rng, &cam, 800, [1.0, 4.0], [0.01, 0.2]);
    let levels = SimdLevel::available();
    assert!(levels.contains(&SimdLevel::Portable));
    // With a background and an alpha gradient, and without (the kernel that skips those terms).
    for (background, with_alpha) in [([0.1, 0.2, 0.3], true), ([0.0; 3], false)] {
        let opts = RenderOptions { background, ..Default::default() };
        let mut v = random_weights(72 * 40, &mut rng);
        if !with_alpha {
            v.v_alpha.iter_mut().for_each(|a| *a = 0.0);
        }
        let run = |level| {
            let (out, saved) = forward_with(&params, None, &cam, &opts, level).unwrap();
            let grads = backward(&params, &saved, &v).unwrap();
            (out, grads)
        };
        let reference = run(SimdLevel::Portable);
        for &level in &levels {
            assert!(run(level) == reference, "{level:?} differs from the portable lanes");
        }
    }
}

#[test]
fn reused_buffers_change_nothing() {
    // The backend's buffers keep the size of the largest render they served: a small render after a large
    // one (and its backward pass) must see none of the large one's data.
    let mut rng = Rng::new(60);
    let cam = camera(64, 48);
    let small = random_scene(&mut rng, &cam, 50, [1.0, 3.0], [0.05, 0.2]);
    let large = random_scene(&mut rng, &cam, 5000, [0.5, 6.0], [0.01, 0.3]);
    let v = random_weights(64 * 48, &mut rng);
    let run = |params: &GaussianParams, subset: Option<&[u32]>| {
        let (out, saved) = forward(params, subset, &cam, &options()).unwrap();
        let grads = backward(params, &saved, &v).unwrap();
        (out, grads)
    };
    let first = run(&small, None);
    let first_subset = run(&small, Some(&[3, 1, 40]));
    run(&large, None);
    run(&large, Some(&(0..4000).collect::<Vec<u32>>()));
    assert_eq!(run(&small, None), first);
    assert_eq!(run(&small, Some(&[3, 1, 40])), first_subset);
}

#[test]
fn a_flat_gaussian_renders_the_depth_of_its_plane_at_every_pixel() {
    // A disc 30 cm across and 1 mm thick, 2 m ahead, tilted 60° away from the view like a floor seen obliquely:
    // each pixel must see the depth where its ray meets the disc's plane, not the depth of the disc's centre.
    let cam = camera(96, 72);
    let k = cam.intrinsics;
    let centre = world_point(&cam, k.cx, k.cy, 2.0);
    let view = cam.world_from_camera.transform_vector3(Vec3::Z);
    let right = cam.world_from_camera.transform_vector3(Vec3::X);
    let normal = (Quat::from_axis_angle(right, 60f32.to_radians()) * -view).normalize();
    let rotation = Quat::from_rotation_arc(Vec3::Z, normal);
    let mut params = GaussianParams::default();
    params.push(
        centre,
        Vec3::new(0.15f32.ln(), 0.15f32.ln(), 0.001f32.ln()),
        [rotation.w, rotation.x, rotation.y, rotation.z],
        Vec3::splat(0.5),
        0.9,
    );
    let settings = dgsg_components::splat::RasterSettings { depth_planes: true, ..Default::default() };
    let opts = RenderOptions { background: [0.0; 3], settings };
    let (out, _) = forward(&params, None, &cam, &opts).unwrap();
    // Without depth planes, every pixel of the disc gets its centre's depth.
    let without = dgsg_components::splat::RasterSettings { depth_planes: false, ..Default::default() };
    let (flat, _) = forward(&params, None, &cam, &RenderOptions { background: [0.0; 3], settings: without }).unwrap();
    assert!(flat.depth.iter().zip(&flat.alpha).filter(|(_, a)| **a > 0.3).all(|(d, a)| (d / a - 2.0).abs() < 1e-4));
    let origin = Vec3::from(cam.world_from_camera.translation);
    let (mut errors, mut spread) = (Vec::new(), 0.0f32);
    for y in 0..k.height {
        for x in 0..k.width {
            let p = (y * k.width + x) as usize;
            // Where the disc is opaque enough that its weight, not rounding, sets the pixel.
            if out.alpha[p] < 0.3 {
                continue;
            }
            let ray = world_point(&cam, x as f32 + 0.5, y as f32 + 0.5, 1.0) - origin;
            // The ray point at camera depth t is origin + t·ray; on the plane n·(X − centre) = 0.
            let plane_depth = normal.dot(centre - origin) / normal.dot(ray);
            let rendered = out.depth[p] / out.alpha[p];
            // Against the depth of the mean, which the depth of every pixel would be without the plane.
            errors.push(((rendered - plane_depth).abs(), (plane_depth - 2.0).abs()));
            spread = spread.max((plane_depth - 2.0).abs());
        }
    }
    assert!(errors.len() > 200, "the disc covers {} pixels", errors.len());
    assert!(spread > 0.1, "the plane's depth varies by only {spread} m");
    // What remains is second order: on a plane 1/z, not z, is linear in the pixel, and the projection is
    // linearized at the mean (on this disc about a tenth of the offset at its edges, 17 cm away). Near the
    // mean that is millimetres; the blur (0.3 px²) tempers the slope by a percent or so.
    for &(error, from_mean) in &errors {
        assert!(error <= 0.12 * from_mean + 0.001, "{error} m from the plane where the mean is {from_mean} m off");
        if from_mean < 0.05 {
            assert!(error < 0.002, "{error} m from the plane {from_mean} m from the mean's depth");
        }
    }
}
