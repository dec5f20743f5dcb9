//! End-to-end optimization through the rasterizer: fitting Gaussians with Adam on the paper's total loss,
//! and refining a camera pose against a frozen map.

mod common;

use common::{Rng, camera, psnr, random_scene, textured_wall};
use dgsg_components::Config;
use dgsg_components::config::{LossConfig, OptimConfig};
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{
    DeviceAdam, GaussianParams, ImageGrads, RenderOptions, Rendered, SplatBackend, SplatCamera, SplatError, SplatGrads,
    Subset,
};
use dgsg_systems::loss::depth::l1_depth;
use dgsg_systems::loss::l1::l1_color;
use dgsg_systems::loss::total::{TargetView, total_loss};
use dgsg_systems::optim::adam::{GaussianMoments, PoseAdam};
use dgsg_systems::optimize::{View, backward_then_adam, optimize_views};
use dgsg_systems::splat::camera::se3_exp;
use dgsg_systems::splat::{CpuSplat, backward, forward};
use glam::{Affine3A, Vec3};

#[test]
fn adam_on_the_total_loss_recovers_a_perturbed_scene() {
    let mut rng = Rng::new(100);
    let cam = camera(64, 48);
    let options = RenderOptions::default();
    let target_scene = random_scene(&mut rng, &cam, 150, [1.5, 3.0], [0.03, 0.12]);
    let (target, _) = forward(&target_scene, None, &cam, &options).unwrap();

    // Perturb every parameter group.
    let mut params = target_scene.clone();
    for i in 0..params.len() {
        for k in 0..3 {
            params.means[i][k] += 0.02 * rng.normal();
            params.log_scales[i][k] += 0.3 * rng.normal();
            params.sh0[i][k] += 0.8 * rng.normal();
        }
        for k in 0..4 {
            params.rotations[i][k] += 0.2 * rng.normal();
        }
        params.opacity_logits[i] += 0.8 * rng.normal();
    }
    let view = TargetView { color: &target.color, depth: Some(&target.depth), mask: None, intrinsics: cam.intrinsics };
    let loss_config = LossConfig::default();
    // Faster than the mapping defaults: one view, a few hundred iterations.
    let optim = OptimConfig {
        lr_mean: 1e-3,
        lr_log_scale: 1e-2,
        lr_rotation: 1e-2,
        lr_sh0: 1e-2,
        lr_opacity: 2e-2,
        ..Default::default()
    };
    let mut adam = GaussianMoments::new(params.len());

    let evaluate = |params: &GaussianParams| {
        let (out, saved) = forward(params, None, &cam, &options).unwrap();
        let loss = total_loss(&out, &view, &params.log_scales, &loss_config);
        (out, saved, loss)
    };
    let (start_image, _, start_loss) = evaluate(&params);
    let start_psnr = psnr(&start_image.color, &target.color);
    for _ in 0..400 {
        let (_, saved, loss) = evaluate(&params);
        let mut grads = backward(&params, &saved, &loss.v_images).unwrap().gaussians;
        grads.add_log_scales(&loss.v_log_scales);
        dgsg_systems::optim::adam::step(&mut adam, &mut params, &grads, &optim, None);
    }
    let (end_image, _, end_loss) = evaluate(&params);
    let end_psnr = psnr(&end_image.color, &target.color);
    eprintln!(
        "total loss {:.4} → {:.4}, PSNR {start_psnr:.1} → {end_psnr:.1} dB",
        start_loss.terms.total, end_loss.terms.total
    );
    assert!(start_psnr < 22.0, "the perturbation must be visible ({start_psnr:.1} dB)");
    assert!(end_loss.terms.total < 0.25 * start_loss.terms.total);
    assert!(end_psnr > 40.0, "PSNR {end_psnr:.1} dB");
}

/// Translation (m) and rotation (degrees) between two poses.
fn pose_error(a: &Affine3A, b: &Affine3A) -> (f32, f32) {
    let d = a.inverse() * *b;
    let (_, rotation, translation) = d.to_scale_rotation_translation();
    (translation.length(), rotation.to_axis_angle().1.to_degrees().min(360.0 - rotation.to_axis_angle().1.to_degrees()))
}

#[test]
fn pose_refinement_against_a_frozen_map_converges_from_5_cm_and_3_degrees() {
    let mut rng = Rng::new(200);
    let true_camera = camera(80, 60);
    let mut map = textured_wall(&mut rng, &true_camera, 2.5, 3.0, 0.8);
    // Objects in front of the wall give parallax between translation and rotation.
    map.extend_from(&random_scene(&mut rng, &true_camera, 60, [1.2, 2.0], [0.03, 0.1]));
    let options = RenderOptions::default();
    let (target, _) = forward(&map, None, &true_camera, &options).unwrap();

    let axis_t = Vec3::new(0.6, -0.3, 0.74).normalize() * 0.05;
    let axis_r = Vec3::new(-0.2, 0.9, 0.4).normalize() * 3f32.to_radians();
    let start = true_camera.world_from_camera * se3_exp([axis_t.x, axis_t.y, axis_t.z, axis_r.x, axis_r.y, axis_r.z]);
    let (t0, r0) = pose_error(&true_camera.world_from_camera, &start);
    assert!((t0 - 0.05).abs() < 1e-3 && (r0 - 3.0).abs() < 0.05, "start {t0} m {r0}°");

    // The relocalization loss: L1 colour + 0.5 L1 depth.
    let mut pose = start;
    let mut adam = PoseAdam::new(0.0, 0.0);
    let iterations = 250;
    for it in 0..iterations {
        // Exponential decay from 5e-3 to 1e-4: fast approach, then settling well below the tolerance.
        let lr = 5e-3 * (1e-4f32 / 5e-3).powf(it as f32 / (iterations - 1) as f32);
        adam.lr_translation = lr;
        adam.lr_rotation = lr;
        let cam = SplatCamera { world_from_camera: pose, ..true_camera };
        let (out, saved) = forward(&map, None, &cam, &options).unwrap();
        let (_, v_color) = l1_color(&out.color, &target.color, None);
        let (_, v_depth) = l1_depth(&out.depth, &target.depth, None);
        let v = ImageGrads {
            v_color,
            v_depth: v_depth.iter().map(|g| 0.5 * g).collect(),
            v_alpha: vec![0.0; out.alpha.len()],
        };
        let v_pose = backward(&map, &saved, &v).unwrap().v_pose;
        pose = adam.step(&pose, v_pose);
    }
    let (t, r) = pose_error(&true_camera.world_from_camera, &pose);
    eprintln!("pose error {:.2} mm {:.3}° (from {:.0} mm {:.1}°)", t * 1e3, r, t0 * 1e3, r0);
    assert!(t < 0.005 && r < 0.2, "pose error {:.2} mm {:.3}°", t * 1e3, r);
}

/// The CPU backend offering its own Adam step through `DeviceAdam`, computed as the host path does, counting
/// the calls: what `optimize_views` must hand each iteration to when a backend offers one.
struct CountingDeviceAdam {
    steps: std::sync::atomic::AtomicUsize,
}

impl SplatBackend for CountingDeviceAdam {
    fn name(&self) -> &str {
        CpuSplat.name()
    }

    fn render(
        &self,
        scene: &SplatScene,
        subset: Subset,
        camera: &SplatCamera,
        options: &RenderOptions,
    ) -> Result<Rendered, SplatError> {
        CpuSplat.render(scene, subset, camera, options)
    }

    fn backward(
        &self,
        scene: &SplatScene,
        rendered: &Rendered,
        v_images: &ImageGrads,
    ) -> Result<SplatGrads, SplatError> {
        CpuSplat.backward(scene, rendered, v_images)
    }

    fn device_adam(&self) -> Option<&dyn DeviceAdam> {
        Some(self)
    }
}

impl DeviceAdam for CountingDeviceAdam {
    fn backward_adam(
        &self,
        scene: &mut SplatScene,
        rendered: &Rendered,
        v_images: &ImageGrads,
        v_log_scales: &[[f32; 3]],
        optim: &OptimConfig,
        frozen: Option<&[bool]>,
    ) -> Result<Vec<u32>, SplatError> {
        self.steps.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        backward_then_adam(scene, rendered, v_images, v_log_scales, &CpuSplat, optim, frozen)
    }
}

#[test]
fn optimize_views_hands_each_step_to_a_backend_that_runs_adam_itself() {
    let mut rng = Rng::new(130);
    let cam = camera(48, 36);
    let target = random_scene(&mut rng, &cam, 120, [1.5, 3.0], [0.03, 0.12]);
    let (observed, _) = forward(&target, None, &cam, &RenderOptions::default()).unwrap();
    let mut start = target.clone();
    for m in &mut start.means {
        m[0] += 0.02 * rng.normal();
    }
    let view = View {
        camera: cam,
        color: observed.color.clone(),
        depth: &observed.depth,
        mask: None,
        rows: Some((0..120).filter(|r| r % 3 != 0).collect()),
        tiles: None,
    };
    let config = Config::default();
    let frozen: Vec<bool> = (0..120).map(|r| r % 5 == 0).collect();
    let device = CountingDeviceAdam { steps: Default::default() };
    let mut on_device = SplatScene::from_params(start.clone());
    let mut on_host = SplatScene::from_params(start);
    let a = optimize_views(&mut on_device, std::slice::from_ref(&view), 6, Some(&frozen), &device, &config);
    let b = optimize_views(&mut on_host, std::slice::from_ref(&view), 6, Some(&frozen), &CpuSplat, &config);
    assert_eq!(device.steps.load(std::sync::atomic::Ordering::Relaxed), 6);
    assert!(a.failures.is_empty() && b.failures.is_empty());
    assert_eq!(a.changed, b.changed);
    assert!(a.changed.iter().any(|c| *c) && !a.changed.iter().enumerate().any(|(r, c)| *c && frozen[r]));
    assert_eq!(a.last_loss.to_bits(), b.last_loss.to_bits());
    assert_eq!(on_device.params(), on_host.params());
    assert_eq!(on_device.generation(), on_host.generation());
}

/// A render of only the tiles a masked loss can reach gives that loss the same value and every Gaussian the
/// same gradient as the full render: drawn tiles are bit-identical, and nothing outside them enters the loss.
#[test]
fn a_masked_loss_through_a_tile_render_has_the_full_renders_value_and_gradients() {
    use dgsg_components::splat::{TILE_SIZE, TileMask};
    use dgsg_systems::splat::{SimdLevel, forward_tiles_with};
    let mut rng = Rng::new(7);
    let cam = camera(96, 80);
    let options = RenderOptions::default();
    let target_scene = random_scene(&mut rng, &cam, 200, [1.5, 3.0], [0.02, 0.1]);
    let (target, _) = forward(&target_scene, None, &cam, &options).unwrap();
    let mut params = target_scene.clone();
    for i in 0..params.len() {
        params.sh0[i][0] += 0.3 * rng.normal();
        params.means[i][2] += 0.02 * rng.normal();
    }
    // Two blobs far apart (a moved object's old and new place): most tiles lie beyond the loss's reach.
    let (w, h) = (cam.intrinsics.width, cam.intrinsics.height);
    let mask: Vec<bool> = (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            (x - 20.0).hypot(y - 18.0) < 7.0 || (x - 70.0).hypot(y - 60.0) < 9.0
        })
        .collect();
    let reach = dgsg_systems::loss::ssim::WINDOW as u32 / 2;
    let tiles = TileMask::around(&mask, w, h, reach);
    assert!(tiles.share() < 0.6, "the test needs tiles to skip ({})", tiles.share());
    let view =
        TargetView { color: &target.color, depth: Some(&target.depth), mask: Some(&mask), intrinsics: cam.intrinsics };
    let config = LossConfig::default();

    let (full, full_saved) = forward(&params, None, &cam, &options).unwrap();
    let (part, part_saved) =
        forward_tiles_with(&params, None, &cam, &options, Some(&tiles), SimdLevel::detect()).unwrap();
    for (i, (a, b)) in full.color.iter().zip(&part.color).enumerate() {
        let tile = ((i as u32 / w) / TILE_SIZE) * tiles.tiles_x + (i as u32 % w) / TILE_SIZE;
        if tiles.needed[tile as usize] {
            assert_eq!(a, b, "pixel {i} of a drawn tile");
        } else {
            assert_eq!(*b, options.background, "pixel {i} of a skipped tile");
            assert_eq!(part.alpha[i], 0.0);
        }
    }
    let full_loss = total_loss(&full, &view, &params.log_scales, &config);
    let part_loss = total_loss(&part, &view, &params.log_scales, &config);
    assert_eq!(full_loss.terms, part_loss.terms);
    let full_grads = backward(&params, &full_saved, &full_loss.v_images).unwrap().gaussians;
    let part_grads = backward(&params, &part_saved, &part_loss.v_images).unwrap().gaussians;
    assert!(full_grads.v_means.iter().any(|g| *g != [0.0; 3]), "the loss must reach some Gaussian");
    assert_eq!(full_grads.v_means, part_grads.v_means);
    assert_eq!(full_grads.v_log_scales, part_grads.v_log_scales);
    assert_eq!(full_grads.v_rotations, part_grads.v_rotations);
    assert_eq!(full_grads.v_sh0, part_grads.v_sh0);
    assert_eq!(full_grads.v_opacity_logits, part_grads.v_opacity_logits);
    // A mask of another image's grid is refused.
    let other = TileMask::around(&vec![true; 16 * 16], 16, 16, reach);
    assert!(forward_tiles_with(&params, None, &cam, &options, Some(&other), SimdLevel::detect()).is_err());
}
