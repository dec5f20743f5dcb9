//! The wgpu backend against the CPU reference, stage by stage: projection, depth order, tile lists and
//! ranges, images, per-intersection contributor ends, gradients and the pose gradient; broken Gaussians
//! ignored as on the CPU; incremental uploads; determinism. Runs on any Vulkan adapter (Mesa's lavapipe in
//! CI, which scripts/setup.sh installs); skips, saying so, when there is none.

#[path = "../../systems/tests/common/mod.rs"]
mod common;

use common::{Rng, camera, culled_gaussians, random_scene, smooth_options, world_point};
use dgsg_components::config::OptimConfig;
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{
    DeviceAdam, GaussianGrads, GaussianParams, ImageGrads, RenderOptions, SplatBackend, SplatCamera, SplatError, Subset,
};
use dgsg_systems::optim::adam;
use dgsg_systems::splat::{CpuForward, CpuSplat, backward, forward};
use dgsg_wgpu::{AdapterChoice, ContextError, GpuSplat};
use glam::Vec3;

/// The backend on any adapter, or `None` (with a message on stderr) where the machine has none.
fn gpu() -> Option<GpuSplat> {
    match GpuSplat::new(AdapterChoice::Any) {
        Ok(gpu) => Some(gpu),
        Err(e @ ContextError::NoAdapter { .. }) => {
            eprintln!("SKIPPED: no GPU adapter to test the wgpu backend on ({e})");
            None
        }
        // A device that opens but whose kernels fail to build is a failure, not a skip.
        Err(e) => panic!("{e}"),
    }
}

fn options() -> RenderOptions {
    RenderOptions { background: [0.1, 0.2, 0.3], ..Default::default() }
}

fn max_abs_diff(a: impl IntoIterator<Item = f32>, b: impl IntoIterator<Item = f32>) -> f32 {
    a.into_iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// Images within 1e-4 of the CPU's, the dominant Gaussian the same almost everywhere (a tie of two weights
/// within rounding may go either way).
fn assert_images_match(
    gpu: &GpuSplat,
    params: &GaussianParams,
    subset: Option<&[u32]>,
    cam: &SplatCamera,
    opts: &RenderOptions,
    what: &str,
) {
    let scene = SplatScene::from_params(params.clone());
    let (cpu, _) = forward(params, subset, cam, opts).unwrap();
    let subset = subset.map_or(Subset::All, Subset::Rows);
    let out = gpu.render(&scene, subset, cam, opts).unwrap().images;
    let colour = max_abs_diff(out.color.iter().flatten().copied(), cpu.color.iter().flatten().copied());
    let depth = max_abs_diff(out.depth.iter().copied(), cpu.depth.iter().copied());
    let alpha = max_abs_diff(out.alpha.iter().copied(), cpu.alpha.iter().copied());
    assert!(
        colour <= 1e-4 && depth <= 1e-4 && alpha <= 1e-4,
        "{what}: colour {colour:e}, depth {depth:e}, alpha {alpha:e}"
    );
    let differ = out.dominant.iter().zip(&cpu.dominant).filter(|(a, b)| a != b).count();
    assert!(
        differ * 1000 <= out.dominant.len(),
        "{what}: dominant differs at {differ} of {} pixels",
        out.dominant.len()
    );
}

#[test]
fn images_match_the_cpu_backend() {
    let Some(gpu) = gpu() else { return };
    // 100×70 has partial tiles on two sides; the dense scene saturates pixels (early termination, the alpha
    // clamp and the tile early exit all act), the sparse one leaves background showing.
    let cam = camera(100, 70);
    for (seed, n, opacity_boost) in [(10u64, 150usize, 0.0f32), (11, 600, 4.0), (12, 3000, 1.0)] {
        let mut rng = Rng::new(seed);
        let mut params = random_scene(&mut rng, &cam, n, [1.0, 4.0], [0.02, 0.2]);
        for o in &mut params.opacity_logits {
            *o += opacity_boost;
        }
        assert_images_match(&gpu, &params, None, &cam, &options(), &format!("seed {seed}"));
        // A subset (listed out of order, with a duplicate): only those Gaussians, as on the CPU.
        let rows: Vec<u32> = (0..n as u32).rev().step_by(3).chain([0, 0]).collect();
        assert_images_match(&gpu, &params, Some(&rows), &cam, &options(), &format!("seed {seed}, subset"));
    }
    // The smooth settings of the gradient tests (no early termination, a tiny alpha_min) and a black background.
    let mut rng = Rng::new(13);
    let params = random_scene(&mut rng, &cam, 400, [1.0, 3.0], [0.03, 0.15]);
    assert_images_match(&gpu, &params, None, &cam, &smooth_options([0.0; 3]), "smooth settings");
    // Nothing to draw: the background.
    assert_images_match(&gpu, &GaussianParams::default(), None, &cam, &options(), "empty scene");
}

#[test]
fn a_large_scene_exercises_every_level_of_the_scan_and_sort() {
    let Some(gpu) = gpu() else { return };
    // 70 000 Gaussians: the depth sort's scans run three levels deep (256² < 16 · 70 000 / 256 · 256), and
    // the intersection list is longer than one dispatch dimension of workgroups.
    let cam = camera(160, 120);
    let mut rng = Rng::new(30);
    let params = random_scene(&mut rng, &cam, 70_000, [1.0, 6.0], [0.005, 0.03]);
    assert_images_match(&gpu, &params, None, &cam, &options(), "70 000 Gaussians");
}

/// The CPU's stage outputs as scene rows, to compare with the GPU's by candidate.
struct CpuStages {
    /// Scene row of each depth rank.
    row_of_rank: Vec<u32>,
    /// Per tile, the scene rows of its list.
    tile_lists: Vec<Vec<u32>>,
}

fn cpu_stages(saved: &CpuForward) -> CpuStages {
    let compact_from_rank: Vec<u32> = {
        let mut order = vec![0u32; saved.rank_of_compact.len()];
        for (c, &r) in saved.rank_of_compact.iter().enumerate() {
            order[r as usize] = c as u32;
        }
        order
    };
    let global = &saved.projected.global_from_compact;
    CpuStages {
        row_of_rank: compact_from_rank.iter().map(|&c| global[c as usize]).collect(),
        tile_lists: saved
            .ranges
            .iter()
            .map(|r| {
                saved.sorted.compact_of_isect[r[0] as usize..r[1] as usize]
                    .iter()
                    .map(|&c| global[c as usize])
                    .collect()
            })
            .collect(),
    }
}

#[test]
fn each_forward_stage_matches_the_cpu_stage() {
    let Some(gpu) = gpu() else { return };
    let cam = camera(100, 70);
    let mut rng = Rng::new(40);
    let mut params = random_scene(&mut rng, &cam, 500, [1.0, 4.0], [0.02, 0.2]);
    // Some behind the camera and outside the image, so culling shows in every stage.
    for i in (0..500).step_by(7) {
        params.means[i] = world_point(&cam, -400.0, 30.0, 2.0).to_array();
    }
    for i in (3..500).step_by(11) {
        params.means[i] = cam.world_from_camera.transform_point3(Vec3::new(0.0, 0.0, -1.0)).to_array();
    }
    let opts = options();
    let (_, cpu) = forward(&params, None, &cam, &opts).unwrap();
    let scene = SplatScene::from_params(params.clone());
    let (_, saved) = gpu.forward(&scene, Subset::All, &cam, &opts).unwrap();
    let stages = saved.read_stages(&gpu).unwrap();

    // Project: the same Gaussians survive, with the same rectangles and values to rounding.
    let visible: Vec<u32> =
        (0..500u32).filter(|&i| stages.splats[i as usize].rect[0] < stages.splats[i as usize].rect[2]).collect();
    assert_eq!(visible, cpu.projected.global_from_compact, "the culled Gaussians");
    assert_eq!(saved.visible as usize, visible.len());
    for (c, &row) in visible.iter().enumerate() {
        let (g, s) = (&stages.splats[row as usize], &cpu.projected.splats[c]);
        assert_eq!(g.rect, s.rect, "row {row}'s rectangle");
        let rel = |a: f32, b: f32| (a - b).abs() / b.abs().max(1.0);
        for (a, b) in [(g.xy[0], s.xy[0]), (g.xy[1], s.xy[1]), (g.depth, s.depth), (g.opacity, s.opacity)]
            .into_iter()
            .chain(g.conic.iter().copied().zip(s.conic))
            .chain(g.color.iter().copied().zip(s.color))
            .chain(g.depth_slope.iter().copied().zip(s.depth_slope))
        {
            assert!(rel(a, b) < 1e-5, "row {row}: {g:?} vs {s:?}");
        }
    }
    // Depth order: the same ranks (ties would break by row on both).
    let reference = cpu_stages(&cpu);
    let mut row_of_rank = vec![u32::MAX; visible.len()];
    for &row in &visible {
        row_of_rank[stages.rank_from_candidate[row as usize] as usize] = row;
    }
    assert_eq!(row_of_rank, reference.row_of_rank, "depth order");
    // Tile lists and ranges: each tile's list, in depth order.
    assert_eq!(stages.ranges.len(), reference.tile_lists.len());
    for (tile, list) in reference.tile_lists.iter().enumerate() {
        let [start, end] = stages.ranges[tile];
        let got: Vec<u32> =
            if end > start { stages.candidate_from_sorted[start as usize..end as usize].to_vec() } else { vec![] };
        assert_eq!(&got, list, "tile {tile}'s list");
    }
    assert_eq!(*stages.offsets.last().unwrap() as usize, cpu.sorted.compact_of_isect.len(), "intersections");
    // Rasterize's per-pixel contributor end, which the backward pass walks from.
    let differ = stages.contrib_end.iter().zip(&cpu.contrib_end).filter(|(a, b)| a != b).count();
    assert!(differ * 1000 <= cpu.contrib_end.len(), "contributor ends differ at {differ} pixels");
}

fn random_weights(n: usize, rng: &mut Rng, alpha: bool) -> ImageGrads {
    ImageGrads {
        v_color: (0..n).map(|_| [rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)]).collect(),
        v_depth: (0..n).map(|_| rng.uniform(-1.0, 1.0)).collect(),
        v_alpha: (0..n).map(|_| if alpha { rng.uniform(-1.0, 1.0) } else { 0.0 }).collect(),
    }
}

/// max |gpu − cpu| over a group, relative to the largest CPU gradient of the group.
fn group_error(gpu: &[f32], cpu: &[f32]) -> f32 {
    let scale = cpu.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    max_abs_diff(gpu.iter().copied(), cpu.iter().copied()) / scale.max(1e-12)
}

#[test]
fn gradients_match_the_cpu_backend() {
    let Some(gpu) = gpu() else { return };
    let cam = camera(96, 72);
    // The second with depth planes: their slope's gradient on both backends.
    for (seed, background, alpha_terms, n, depth_planes) in
        [(50u64, [0.0; 3], false, 200usize, false), (51, [0.2, 0.4, 0.6], true, 600, true)]
    {
        let mut rng = Rng::new(seed);
        let params = random_scene(&mut rng, &cam, n, [1.0, 4.0], [0.02, 0.2]);
        let settings = dgsg_components::splat::RasterSettings { depth_planes, ..Default::default() };
        let opts = RenderOptions { background, settings };
        let v = random_weights(96 * 72, &mut rng, alpha_terms);
        let (_, saved) = forward(&params, None, &cam, &opts).unwrap();
        let cpu = backward(&params, &saved, &v).unwrap();
        let scene = SplatScene::from_params(params.clone());
        let rendered = gpu.render(&scene, Subset::All, &cam, &opts).unwrap();
        let got = gpu.backward(&scene, &rendered, &v).unwrap();
        let names = ["means", "log-scales", "rotations", "sh0", "opacity logits"];
        for ((name, g), c) in names.iter().zip(got.gaussians.groups()).zip(cpu.gaussians.groups()) {
            let e = group_error(g, c);
            assert!(e < 1e-4, "seed {seed}: {name} off by {e:e} of the largest gradient");
        }
        let e = group_error(&got.v_pose, &cpu.v_pose);
        assert!(e < 1e-4, "seed {seed}: pose gradient {:?} vs {:?}", got.v_pose, cpu.v_pose);
        // The pose-only pass gives the same pose gradient.
        let pose_only = gpu.backward_pose(&scene, &rendered, &v).unwrap();
        assert_eq!(pose_only, got.v_pose);
    }
}

#[test]
fn subset_gradients_land_on_the_subset_rows() {
    let Some(gpu) = gpu() else { return };
    let cam = camera(64, 48);
    let mut rng = Rng::new(60);
    let params = random_scene(&mut rng, &cam, 300, [1.0, 3.0], [0.02, 0.15]);
    let rows: Vec<u32> = (0..300).filter(|i| i % 4 == 1).collect();
    let opts = options();
    let v = random_weights(64 * 48, &mut rng, true);
    let (_, saved) = forward(&params, Some(&rows), &cam, &opts).unwrap();
    let cpu = backward(&params, &saved, &v).unwrap();
    let scene = SplatScene::from_params(params);
    let rendered = gpu.render(&scene, Subset::Rows(&rows), &cam, &opts).unwrap();
    let got = gpu.backward(&scene, &rendered, &v).unwrap();
    for (g, c) in got.gaussians.groups().iter().zip(cpu.gaussians.groups()) {
        assert!(group_error(g, c) < 1e-4);
    }
    assert!(got.gaussians.v_means.iter().enumerate().all(|(i, g)| i % 4 == 1 || *g == [0.0; 3]));
}

#[test]
fn broken_gaussians_are_ignored_as_on_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let cam = camera(48, 40);
    let mut rng = Rng::new(70);
    let mut params = random_scene(&mut rng, &cam, 40, [1.5, 3.0], [0.03, 0.2]);
    let good = params.len();
    let broken = culled_gaussians(&cam);
    for (_, g) in &broken {
        params.extend_from(g);
    }
    let opts = options();
    let clean = SplatScene::from_params(params.gather(&(0..good as u32).collect::<Vec<_>>()));
    let mixed = SplatScene::from_params(params.clone());
    let v = random_weights(48 * 40, &mut rng, true);
    let clean_render = gpu.render(&clean, Subset::All, &cam, &opts).unwrap();
    let mixed_render = gpu.render(&mixed, Subset::All, &cam, &opts).unwrap();
    assert_eq!(clean_render.images, mixed_render.images, "broken Gaussians changed the image");
    let clean_grads = gpu.backward(&clean, &clean_render, &v).unwrap();
    let mixed_grads = gpu.backward(&mixed, &mixed_render, &v).unwrap();
    assert_eq!(clean_grads.v_pose, mixed_grads.v_pose);
    assert_eq!(&mixed_grads.gaussians.v_means[..good], &clean_grads.gaussians.v_means[..]);
    for (i, (what, _)) in broken.iter().enumerate() {
        let g = good + i;
        let all = [
            &mixed_grads.gaussians.v_means[g][..],
            &mixed_grads.gaussians.v_log_scales[g][..],
            &mixed_grads.gaussians.v_rotations[g][..],
            &mixed_grads.gaussians.v_sh0[g][..],
            &[mixed_grads.gaussians.v_opacity_logits[g]][..],
        ];
        assert!(all.iter().all(|s| s.iter().all(|&v| v == 0.0)), "{what} got a gradient");
    }
    // And the CPU agrees on the image of the mixed scene.
    let (cpu, _) = forward(&params, None, &cam, &opts).unwrap();
    assert!(
        max_abs_diff(cpu.color.iter().flatten().copied(), mixed_render.images.color.iter().flatten().copied()) <= 1e-4
    );
}

#[test]
fn renders_and_gradients_are_deterministic() {
    let Some(gpu) = gpu() else { return };
    let cam = camera(80, 60);
    let mut rng = Rng::new(80);
    let scene = SplatScene::from_params(random_scene(&mut rng, &cam, 800, [1.0, 4.0], [0.02, 0.2]));
    let v = random_weights(80 * 60, &mut rng, true);
    let a = gpu.render(&scene, Subset::All, &cam, &options()).unwrap();
    let b = gpu.render(&scene, Subset::All, &cam, &options()).unwrap();
    assert_eq!(a.images, b.images);
    assert_eq!(gpu.backward(&scene, &a, &v).unwrap(), gpu.backward(&scene, &b, &v).unwrap());
}

#[test]
fn changed_rows_are_uploaded_and_a_stale_forward_is_refused() {
    let Some(gpu) = gpu() else { return };
    let cam = camera(64, 48);
    let mut rng = Rng::new(90);
    let mut scene = SplatScene::from_params(random_scene(&mut rng, &cam, 200, [1.0, 3.0], [0.02, 0.15]));
    let before = gpu.render(&scene, Subset::All, &cam, &options()).unwrap();
    // An optimizer's in-place change to a few rows, stamped: the next render must see it.
    {
        let (params, _) = scene.params_and_moments_mut();
        for i in [3usize, 4, 5, 150] {
            params.sh0[i] = [2.0, -1.0, 0.5];
            params.means[i][2] += 0.05;
        }
    }
    scene.mark_changed([3, 4, 5, 150]);
    let v = random_weights(64 * 48, &mut rng, false);
    assert_eq!(gpu.backward(&scene, &before, &v), Err(SplatError::StaleSavedState));
    let after = gpu.render(&scene, Subset::All, &cam, &options()).unwrap();
    let (cpu, _) = forward(scene.params(), None, &cam, &options()).unwrap();
    assert!(max_abs_diff(cpu.color.iter().flatten().copied(), after.images.color.iter().flatten().copied()) <= 1e-4);
    assert_ne!(before.images.color, after.images.color);
}

#[test]
fn bad_input_is_refused_as_on_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let cam = camera(32, 24);
    let mut rng = Rng::new(100);
    let scene = SplatScene::from_params(random_scene(&mut rng, &cam, 10, [1.0, 3.0], [0.02, 0.15]));
    assert!(matches!(
        gpu.render(&scene, Subset::Rows(&[10]), &cam, &options()),
        Err(SplatError::SubsetIndex { index: 10, .. })
    ));
    let mut bad_cam = cam;
    bad_cam.intrinsics.fx = 0.0;
    assert!(matches!(gpu.render(&scene, Subset::All, &bad_cam, &options()), Err(SplatError::Intrinsics(_))));
    let mut bad = options();
    bad.settings.alpha_max = 1.0;
    assert!(matches!(gpu.render(&scene, Subset::All, &cam, &bad), Err(SplatError::Settings(_))));
    let rendered = gpu.render(&scene, Subset::All, &cam, &options()).unwrap();
    assert!(matches!(gpu.backward(&scene, &rendered, &ImageGrads::zeros(8, 8)), Err(SplatError::Length { .. })));
    let cpu_rendered = CpuSplat.render(&scene, Subset::All, &cam, &options()).unwrap();
    assert!(matches!(
        gpu.backward(&scene, &cpu_rendered, &ImageGrads::zeros(32, 24)),
        Err(SplatError::ForeignSavedState(_))
    ));
}

/// Gradients of every scale, with rows that must not step: all zero (every 7th), one NaN (every 11th), one
/// infinity (every 13th).
fn random_row_grads(n: usize, rng: &mut Rng) -> GaussianGrads {
    let mut g = GaussianGrads::zeros(n);
    for i in 0..n {
        if i % 7 == 0 {
            continue;
        }
        // Magnitudes from 1e-6 to 1, so that ε and the bias correction both matter somewhere.
        let scale = 10f32.powf(rng.uniform(-6.0, 0.0));
        let mut draw = || scale * rng.uniform(-1.0, 1.0);
        g.v_means[i] = [draw(), draw(), draw()];
        g.v_log_scales[i] = [draw(), draw(), draw()];
        g.v_rotations[i] = [draw(), draw(), draw(), draw()];
        g.v_sh0[i] = [draw(), draw(), draw()];
        g.v_opacity_logits[i] = draw();
        if i % 11 == 3 {
            g.v_sh0[i][1] = f32::NAN;
        }
        if i % 13 == 5 {
            g.v_rotations[i][2] = f32::INFINITY;
        }
    }
    g
}

/// Parameters and moments of two scenes within rounding of each other (`exact`: bit for bit), step counts equal.
fn assert_same_state(gpu: &SplatScene, cpu: &SplatScene, exact: bool, what: &str) {
    let close = |a: f32, b: f32, tol: f32| if exact { a.to_bits() == b.to_bits() } else { (a - b).abs() <= tol };
    for (group, (g, c)) in gpu.params().groups().into_iter().zip(cpu.params().groups()).enumerate() {
        for (i, (&a, &b)) in g.iter().zip(c).enumerate() {
            // A step moves a parameter by about its learning rate; a few ulps of it and of the value itself.
            assert!(close(a, b, 1e-6 * b.abs().max(1.0)), "{what}: parameter group {group}, value {i}: {a} vs {b}");
        }
    }
    let (gm, cm) = (gpu.moments(), cpu.moments());
    assert_eq!(gm.steps, cm.steps, "{what}: step counts");
    for (moment, (g, c)) in [(&gm.first, &cm.first), (&gm.second, &cm.second)].into_iter().enumerate() {
        for (group, (g, c)) in g.groups().into_iter().zip(c.groups()).enumerate() {
            for (i, (&a, &b)) in g.iter().zip(c).enumerate() {
                assert!(close(a, b, 1e-5 * b.abs()), "{what}: moment {moment}, group {group}, value {i}: {a} vs {b}");
            }
        }
    }
}

#[test]
fn the_adam_kernel_matches_the_host_adam() {
    let Some(gpu) = gpu() else { return };
    let cam = camera(64, 48);
    let mut rng = Rng::new(110);
    let n = 2500;
    let params = random_scene(&mut rng, &cam, n, [1.0, 4.0], [0.02, 0.2]);
    let (mut on_gpu, mut on_cpu) = (SplatScene::from_params(params.clone()), SplatScene::from_params(params));
    let config = OptimConfig::default();
    for it in 0..5 {
        let grads = random_row_grads(n, &mut rng);
        // Later steps freeze every 5th row, so rows come to differ in step count.
        let frozen: Option<Vec<bool>> = (it >= 2).then(|| (0..n).map(|i| i % 5 == 1).collect());
        if it == 3 {
            // A host-side change of a few rows' moments between steps (what a densify or a load does) must
            // reach the device's copy.
            for scene in [&mut on_gpu, &mut on_cpu] {
                let (_, moments) = scene.params_and_moments_mut();
                for r in [8usize, 9, 400] {
                    moments.first.v_means[r] = [0.5, -0.5, 0.25];
                    moments.steps[r] = 100;
                }
                scene.mark_changed([8, 9, 400]);
            }
        }
        let moved_gpu = gpu.adam_step(&mut on_gpu, &grads, &config, frozen.as_deref()).unwrap();
        let moved_cpu = {
            let (params, moments) = on_cpu.params_and_moments_mut();
            adam::step(moments, params, &grads, &config, frozen.as_deref())
        };
        let moved_cpu: Vec<u32> = (0..n as u32).filter(|&r| moved_cpu[r as usize]).collect();
        assert_eq!(moved_gpu, moved_cpu, "step {it}: the rows that stepped");
        assert!(moved_gpu.len() > n / 2 && moved_gpu.len() < n, "step {it}: {} rows stepped", moved_gpu.len());
        assert_same_state(&on_gpu, &on_cpu, false, &format!("step {it}"));
        // The device's rows are the host's: a render of the stepped scene is the CPU's of the host's rows.
        let got = gpu.render(&on_gpu, Subset::All, &cam, &options()).unwrap().images;
        let (cpu, _) = forward(on_gpu.params(), None, &cam, &options()).unwrap();
        assert!(max_abs_diff(got.color.iter().flatten().copied(), cpu.color.iter().flatten().copied()) <= 1e-4);
    }
}

#[test]
fn backward_and_adam_on_the_device_equal_backward_then_adam() {
    let Some(gpu) = gpu() else { return };
    let cam = camera(80, 60);
    let mut rng = Rng::new(120);
    let n = 900;
    let params = random_scene(&mut rng, &cam, n, [1.0, 4.0], [0.02, 0.2]);
    let (mut fused, mut split) = (SplatScene::from_params(params.clone()), SplatScene::from_params(params));
    let config = OptimConfig::default();
    for it in 0..3 {
        let v = random_weights(80 * 60, &mut rng, it == 1);
        // The loss's own log-scale gradient on a few rows, some of them out of view.
        let v_log_scales: Vec<[f32; 3]> =
            (0..n).map(|i| if i % 9 == 0 { [0.01, -0.01, 0.0] } else { [0.0; 3] }).collect();
        let frozen: Vec<bool> = (0..n).map(|i| i % 4 == 2).collect();
        let before = fused.params().clone();

        let rendered = gpu.render(&fused, Subset::All, &cam, &options()).unwrap();
        let moved_fused = gpu.backward_adam(&mut fused, &rendered, &v, &v_log_scales, &config, Some(&frozen)).unwrap();

        let rendered = gpu.render(&split, Subset::All, &cam, &options()).unwrap();
        let mut grads = gpu.backward(&split, &rendered, &v).unwrap().gaussians;
        grads.add_log_scales(&v_log_scales);
        let moved_split = gpu.adam_step(&mut split, &grads, &config, Some(&frozen)).unwrap();
        assert_eq!(moved_fused, moved_split, "step {it}");
        assert!(!moved_fused.is_empty());
        assert_same_state(&fused, &split, true, &format!("step {it}"));
        for (group, (a, b)) in fused.params().groups().into_iter().zip(before.groups()).enumerate() {
            let width = a.len() / n;
            for r in (0..n).filter(|&r| frozen[r]) {
                assert_eq!(
                    a[r * width..(r + 1) * width],
                    b[r * width..(r + 1) * width],
                    "frozen row {r}, group {group}"
                );
            }
        }
    }
    // A forward pass of another generation is refused, and the scene is left as it was.
    let rendered = gpu.render(&fused, Subset::All, &cam, &options()).unwrap();
    fused.mark_changed([0]);
    let state = fused.params().clone();
    let v = random_weights(80 * 60, &mut rng, false);
    assert_eq!(gpu.backward_adam(&mut fused, &rendered, &v, &[], &config, None), Err(SplatError::StaleSavedState));
    assert_eq!(*fused.params(), state);
}
