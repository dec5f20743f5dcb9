//! The wgpu backend's throughput on the CPU bench's scenes (`systems/benches/splat.rs`, the same seeded
//! Gaussians, cameras and gradient images): forward, and forward + backward, at 320×240 and 640×480 with
//! 10⁴, 10⁵ and 10⁶ Gaussians, on the best adapter the machine has (a hardware GPU before lavapipe).
//! Each figure includes the upload of the gradient images and the read-back of the images and gradients,
//! as the engine's stages pay them; one optimizer iteration is measured with Adam on the host and on the
//! device. The scene is uploaded once (`prepare`), as the engine does between
//! optimizer steps that change few rows.
//!
//! Run with `cargo bench -p dgsg-wgpu --bench splat_gpu`; `DGSG_BENCH_MAX_GAUSSIANS=100000` leaves out the
//! larger scenes (lavapipe, a CPU driver, takes seconds per 10⁶-Gaussian render).

#[path = "../../systems/benches/common/mod.rs"]
mod common;

use std::hint::black_box;
use std::time::Duration;

use common::{camera, gradient_images, scene};
use criterion::{BenchmarkId, Criterion, SamplingMode, criterion_group, criterion_main};
use dgsg_components::config::OptimConfig;
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{DeviceAdam, RenderOptions, SplatBackend, Subset};
use dgsg_systems::optimize::backward_then_adam;
use dgsg_wgpu::{AdapterChoice, GpuSplat};

fn rasterizer(c: &mut Criterion) {
    let gpu = match GpuSplat::new(AdapterChoice::Any) {
        Ok(gpu) => gpu,
        Err(e) => {
            eprintln!("splat_gpu: no GPU adapter, nothing to measure ({e})");
            return;
        }
    };
    eprintln!("adapter: {}", dgsg_wgpu::context::describe(&gpu.context().info));
    let max: usize = std::env::var("DGSG_BENCH_MAX_GAUSSIANS").ok().and_then(|v| v.parse().ok()).unwrap_or(usize::MAX);
    let options = RenderOptions::default();
    let mut group = c.benchmark_group("splat_gpu");
    group.sampling_mode(SamplingMode::Flat).sample_size(10).warm_up_time(Duration::from_millis(500));
    for n in [10_000usize, 100_000, 1_000_000].into_iter().filter(|&n| n <= max) {
        let scene_params = scene(n);
        let scene = SplatScene::from_params(scene_params.clone());
        gpu.prepare(&scene).unwrap();
        group.measurement_time(Duration::from_secs(if n >= 1_000_000 { 8 } else { 3 }));
        for (width, height) in [(320u32, 240u32), (640, 480), (1200, 680)] {
            let cam = camera(width, height);
            let v = gradient_images(width, height);
            let (_, saved) = gpu.forward(&scene, Subset::All, &cam, &options).unwrap();
            eprintln!("{width}x{height} n={n}: visible {} intersections {}", saved.visible, saved.intersections);
            let id = format!("{width}x{height}/{n}");
            group.bench_function(BenchmarkId::new("forward", &id), |b| {
                b.iter(|| black_box(gpu.render(&scene, Subset::All, &cam, &options).unwrap()))
            });
            group.bench_function(BenchmarkId::new("forward_backward", &id), |b| {
                b.iter(|| {
                    let rendered = gpu.render(&scene, Subset::All, &cam, &options).unwrap();
                    black_box(gpu.backward(&scene, &rendered, &v).unwrap())
                })
            });
        }
        // One optimizer iteration as `optimize_views` runs it, without the loss: at the mapping resolution,
        // Adam on the host (gradients read back, the rows that moved uploaded by `prepare`) against Adam on the
        // device (only the rows that moved read back).
        let (cam, v) = (camera(320, 240), gradient_images(320, 240));
        let config = OptimConfig::default();
        let id = format!("320x240/{n}");
        let mut on_host = SplatScene::from_params(scene_params.clone());
        group.bench_function(BenchmarkId::new("step_host_adam", &id), |b| {
            b.iter(|| {
                let rendered = gpu.render(&on_host, Subset::All, &cam, &options).unwrap();
                black_box(backward_then_adam(&mut on_host, &rendered, &v, &[], &gpu, &config, None).unwrap());
                gpu.prepare(&on_host).unwrap();
            })
        });
        let mut on_device = SplatScene::from_params(scene_params);
        group.bench_function(BenchmarkId::new("step_device_adam", &id), |b| {
            b.iter(|| {
                let rendered = gpu.render(&on_device, Subset::All, &cam, &options).unwrap();
                black_box(gpu.backward_adam(&mut on_device, &rendered, &v, &[], &config, None).unwrap());
                gpu.prepare(&on_device).unwrap();
            })
        });
    }
    group.finish();
}

criterion_group!(benches, rasterizer);
criterion_main!(benches);
