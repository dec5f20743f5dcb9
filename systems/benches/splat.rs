//! CPU rasterizer throughput: forward, and forward + backward, at 320×240 and 640×480 with 10⁴, 10⁵ and 10⁶
//! Gaussians.
//!
//! The synthetic scene (seeded, identical at every resolution): camera at the origin looking down +z with
//! fx = fy = 0.8·width (a 64° horizontal field of view), principal point at the centre. Means uniform in the
//! view frustum between 2 and 6 m depth (the image widened by 10 % on every side); per-axis scales
//! log-uniform in [1 cm, 4 cm]; uniformly random rotations; opacities uniform in [0.2, 0.9]; colours uniform
//! in [0, 1]. Gradient images are fixed pseudo-random colour and depth gradients in [−1, 1] and a zero alpha
//! gradient, like the paper's losses (none of its terms depends on the alpha image), on a black background.
//!
//! `frozen_backward`: the backward pass alone, full and of one row in ten (Refine's frozen map).
//!
//! Run with `cargo bench -p dgsg-systems --bench splat`. Each benchmark prints its work counts (visible
//! Gaussians, tile intersections, Gaussian–pixel evaluations of the forward kernel) once; the throughput
//! criterion reports for `forward` is evaluations per second.

use std::hint::black_box;
use std::time::Duration;

mod common;

use common::{camera, gradient_images, scene};
use criterion::{BenchmarkId, Criterion, SamplingMode, Throughput, criterion_group, criterion_main};
use dgsg_components::splat::RenderOptions;
use dgsg_systems::splat::{backward, backward_free, forward};

fn rasterizer(c: &mut Criterion) {
    let options = RenderOptions::default();
    let mut group = c.benchmark_group("splat_cpu");
    // Flat sampling: every sample runs the same number of iterations, so 10 samples of a 10⁶ render take
    // seconds, not the minutes of criterion's default linear ramp.
    group.sampling_mode(SamplingMode::Flat).sample_size(10).warm_up_time(Duration::from_millis(500));
    for n in [10_000usize, 100_000, 1_000_000] {
        let params = scene(n);
        group.measurement_time(Duration::from_secs(if n >= 1_000_000 { 8 } else { 3 }));
        for (width, height) in [(320u32, 240u32), (640, 480)] {
            let cam = camera(width, height);
            let v = gradient_images(width, height);
            let (_, saved) = forward(&params, None, &cam, &options).unwrap();
            let stats = saved.stats;
            eprintln!(
                "{width}x{height} n={n}: visible {} intersections {} evaluations {}",
                stats.visible, stats.intersections, stats.evaluations
            );
            let id = format!("{width}x{height}/{n}");
            group.throughput(Throughput::Elements(stats.evaluations));
            group.bench_function(BenchmarkId::new("forward", &id), |b| {
                b.iter(|| black_box(forward(black_box(&params), None, &cam, &options).unwrap()))
            });
            group.bench_function(BenchmarkId::new("forward_backward", &id), |b| {
                b.iter(|| {
                    let (_, saved) = forward(black_box(&params), None, &cam, &options).unwrap();
                    black_box(backward(&params, &saved, &v).unwrap())
                })
            });
        }
    }
    group.finish();
}

/// The Associate stage's render: one instance's mask at 320×240, the Gaussians of a 10⁵-Gaussian scene whose
/// means project into a window of about 64×64 pixels (an object seen from a few metres), some 2 % of them.
fn subset_mask(c: &mut Criterion) {
    let options = RenderOptions::default();
    let mut group = c.benchmark_group("splat_cpu");
    group.sampling_mode(SamplingMode::Flat).sample_size(20).warm_up_time(Duration::from_millis(500));
    let params = scene(100_000);
    let cam = camera(320, 240);
    // x/z and y/z within ±0.08: ±26 px about the centre at fx = 256.
    let subset: Vec<u32> = (0..params.len() as u32)
        .filter(|&i| {
            let [x, y, z] = params.means[i as usize];
            (x / z).abs() < 0.08 && (y / z).abs() < 0.08
        })
        .collect();
    eprintln!("instance mask: {} Gaussians", subset.len());
    group.bench_function("subset_alpha/320x240/64px_window_of_100000", |b| {
        b.iter(|| black_box(forward(black_box(&params), Some(&subset), &cam, &options).unwrap().0.alpha))
    });
    group.finish();
}

/// Refine's backward pass: most of the map frozen (here 9 rows in 10, about Refine's share on the living
/// room's revisit), the full backward against the one that computes the free rows' gradients alone, at
/// 320×240 with 10⁵ Gaussians.
fn frozen_backward(c: &mut Criterion) {
    let options = RenderOptions::default();
    let mut group = c.benchmark_group("splat_cpu");
    group.sampling_mode(SamplingMode::Flat).sample_size(10).warm_up_time(Duration::from_millis(500));
    group.measurement_time(Duration::from_secs(3));
    let params = scene(100_000);
    let cam = camera(320, 240);
    let v = gradient_images(320, 240);
    let frozen: Vec<bool> = (0..params.len()).map(|i| i % 10 != 0).collect();
    let (_, saved) = forward(&params, None, &cam, &options).unwrap();
    group.bench_function("backward/320x240/100000", |b| b.iter(|| black_box(backward(&params, &saved, &v).unwrap())));
    group.bench_function("backward_free/320x240/100000_one_in_ten_free", |b| {
        b.iter(|| black_box(backward_free(&params, &saved, &v, &frozen).unwrap()))
    });
    group.finish();
}

criterion_group!(benches, rasterizer, subset_mask, frozen_backward);
criterion_main!(benches);
