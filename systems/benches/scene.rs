//! The extract step of the Gaussian scene (`dgsg_systems::scene::extract_splat_scene`), at 10⁵ and 10⁶
//! Gaussian entities: with nothing changed (the cost every sync point pays), with 1 % of the Gaussians moved
//! (a keyframe's write-back of the visible part is of this order), and with 1 % despawned (pruning).
//!
//! Run with `cargo bench -p dgsg-systems --bench scene`.

use std::hint::black_box;
use std::time::Duration;

use bevy_ecs::prelude::*;
use criterion::{BenchmarkId, Criterion, SamplingMode, criterion_group, criterion_main};
use dgsg_components::gaussian::{Gaussian, OfInstance};
use dgsg_components::rng::SplitMix64;
use dgsg_components::scene::SplatScene;
use dgsg_systems::scene::extract_splat_scene;
use glam::{Quat, Vec3};

fn gaussian(mean: Vec3) -> Gaussian {
    Gaussian { mean, log_scale: Vec3::splat(-4.0), rotation: Quat::IDENTITY, sh0: Vec3::ZERO, opacity_logit: 0.0 }
}

/// A world of `n` Gaussians spread over 100 instances, mirrored once.
fn world_with(n: usize) -> (World, Vec<Entity>) {
    let mut world = World::new();
    world.init_resource::<SplatScene>();
    let instances: Vec<Entity> = (0..100).map(|_| world.spawn_empty().id()).collect();
    let mut rng = SplitMix64::new(7);
    let gaussians: Vec<Entity> = (0..n)
        .map(|i| {
            let mean = Vec3::new(rng.range_f32(0.0, 5.0), rng.range_f32(0.0, 5.0), rng.range_f32(0.0, 3.0));
            world.spawn((gaussian(mean), OfInstance(instances[i % instances.len()]))).id()
        })
        .collect();
    world.run_system_cached(extract_splat_scene).unwrap();
    world.clear_trackers();
    (world, gaussians)
}

fn extract(c: &mut Criterion) {
    let mut group = c.benchmark_group("extract");
    group.sampling_mode(SamplingMode::Flat).sample_size(20).measurement_time(Duration::from_secs(8));
    for n in [100_000usize, 1_000_000] {
        let (mut world, gaussians) = world_with(n);
        group.bench_with_input(BenchmarkId::new("unchanged", n), &n, |b, _| {
            b.iter(|| {
                world.run_system_cached(extract_splat_scene).unwrap();
                world.clear_trackers();
                black_box(world.resource::<SplatScene>().generation())
            })
        });
        let moved: Vec<Entity> = gaussians.iter().step_by(100).copied().collect();
        let mut step = 0.0f32;
        group.bench_with_input(BenchmarkId::new("1%_moved", n), &n, |b, _| {
            b.iter(|| {
                step += 1e-4;
                for &e in &moved {
                    world.get_mut::<Gaussian>(e).unwrap().mean.x += step;
                }
                world.run_system_cached(extract_splat_scene).unwrap();
                world.clear_trackers();
                black_box(world.resource::<SplatScene>().generation())
            })
        });
        // Despawn 1 % and respawn as many, so every iteration sees the same amount of work.
        let mut pool: Vec<Entity> = gaussians.iter().step_by(100).copied().collect();
        group.bench_with_input(BenchmarkId::new("1%_despawned_and_spawned", n), &n, |b, _| {
            b.iter(|| {
                for e in pool.drain(..) {
                    world.despawn(e);
                }
                for i in 0..n / 100 {
                    let e = world.spawn(gaussian(Vec3::splat(i as f32 * 1e-3))).id();
                    pool.push(e);
                }
                world.run_system_cached(extract_splat_scene).unwrap();
                world.clear_trackers();
                black_box(world.resource::<SplatScene>().len())
            })
        });
        assert_eq!(world.resource::<SplatScene>().len(), n);
        world.resource::<SplatScene>().check_consistency().unwrap();
    }
    group.finish();
}

criterion_group!(benches, extract);
criterion_main!(benches);
