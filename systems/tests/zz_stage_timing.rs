fn cpu_ns() -> u64 { std::fs::read_dir("/proc/self/task").unwrap().map(|e| { let p = e.unwrap().path().join("schedstat"); std::fs::read_to_string(p).unwrap().split_whitespace().next().unwrap().parse::<u64>().unwrap() }).sum() }
struct Instant(u64);
impl Instant { fn now() -> Self { Instant(cpu_ns()) } fn elapsed(&self) -> std::time::Duration { std::time::Duration::from_nanos(cpu_ns() - self.0) } }
use dgsg_components::frame::Intrinsics;
use dgsg_components::splat::*;
use dgsg_systems::splat::*;
use glam::{Affine3A, Quat, Vec3};
struct SplitMix(u64);
impl SplitMix { fn next(&mut self) -> f32 { self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15); let mut z = self.0; z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9); z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB); ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32 }
 fn range(&mut self, lo: f32, hi: f32) -> f32 { lo + (hi - lo) * self.next() } }
fn scene(n: usize) -> GaussianParams { let mut rng = SplitMix(0x5eed); let mut p = GaussianParams::with_capacity(n);
  for _ in 0..n { let z = rng.range(2.0, 6.0); let x = rng.range(-0.6, 0.6) / 0.8 * z; let y = rng.range(-0.6, 0.6) * 0.75 / 0.8 * z;
   let ls = Vec3::new(rng.range(0.01f32.ln(), 0.04f32.ln()), rng.range(0.01f32.ln(), 0.04f32.ln()), rng.range(0.01f32.ln(), 0.04f32.ln()));
   let q = Quat::from_euler(glam::EulerRot::XYZ, rng.range(0.0, 6.0), rng.range(0.0, 6.0), rng.range(0.0, 6.0));
   p.push(Vec3::new(x, y, z), ls, [q.w, q.x, q.y, q.z], Vec3::new(rng.next(), rng.next(), rng.next()), rng.range(0.2, 0.9)); } p }
fn simd_level() -> SimdLevel { SimdLevel::detect() }
#[test]
fn stage_timing() {
  let n: usize = std::env::var("N").ok().and_then(|s| s.parse().ok()).unwrap_or(100_000);
  let w: u32 = std::env::var("W").ok().and_then(|s| s.parse().ok()).unwrap_or(320);
  let h = w * 3 / 4;
  let params = scene(n);
  let cam = SplatCamera { intrinsics: Intrinsics { width: w, height: h, fx: 0.8 * w as f32, fy: 0.8 * w as f32, cx: w as f32 / 2.0, cy: h as f32 / 2.0 }, world_from_camera: Affine3A::IDENTITY };
  let opts = RenderOptions::default();
  let st = &opts.settings;
  let v = ImageGrads::zeros(w, h);
  let v = ImageGrads { v_color: v.v_color.iter().enumerate().map(|(i, _)| [((i * 7) % 13) as f32 / 13.0 - 0.5, 0.3, -0.2]).collect(), ..v };
  let mut best = [f64::MAX; 10];
  for _ in 0..7 {
    let mut t = Instant::now();
    let mut lap = |k: usize, best: &mut [f64; 10]| { let e = t.elapsed().as_secs_f64() * 1e3; best[k] = best[k].min(e); t = Instant::now(); };
    let model = camera::CameraModel::new(&cam, st);
    let grid = sort::tiles::TileGrid::new(w, h);
    let projected = project::project(&params, None, &model, st); lap(0, &mut best);
    let order = sort::depth::depth_order(&projected.depth); let rank = sort::depth::invert_order(&order); lap(1, &mut best);
    let isects = sort::tiles::tile_intersections(|c| projected.rect[c], &order, &grid); lap(2, &mut best);
    let sorted = sort::tiles::sort_by_tile(&isects, grid.count()); let ranges = sort::tiles::tile_ranges(&sorted.tile_of_isect, grid.count()); lap(3, &mut best);
    let simd = SimdLevel::detect(); let images = rasterize::rasterize(&projected, &sorted, &ranges, &grid, [0.0; 3], st, simd); lap(4, &mut best);
    let ig = rasterize_backward::rasterize_backward(&projected, &sorted, &ranges, &grid, &images.final_transmittance, &images.contrib_end, &v, [0.0;3], st, simd); lap(5, &mut best);
    let lookup = project_backward::IsectLookup { rank_of_compact: &rank, offsets: &isects.offsets, sorted_from_unsorted: &sorted.sorted_from_unsorted, isect_grads: &ig };
    std::hint::black_box(lookup.sum_by_rank()); lap(9, &mut best);
    let v2d = lookup.sum_by_rank();
    let tt = Instant::now(); let mut acc = 0.0f32;
    for c in 0..projected.len() { let gl = projected.global_from_compact[c] as usize; let v = v2d[rank[c] as usize]; if let Some((pg, _, _)) = project_backward::gaussian_backward(&params, gl, &model, st, &v) { acc += pg.v_mean[0]; } }
    std::hint::black_box(acc); let gb = tt.elapsed().as_secs_f64()*1e3;
    let tt = Instant::now(); let mut acc = 0.0f32;
    for c in 0..projected.len() { let gl = projected.global_from_compact[c] as usize; if let Some(e) = project::ewa_terms(&params, gl, &model, st) { acc += e.cov2d[0]; } }
    std::hint::black_box(acc); let ew = tt.elapsed().as_secs_f64()*1e3;
    if best[9] < 1e9 { eprintln!("gaussian_backward loop {gb:.1} ms, ewa_terms loop {ew:.1} ms"); }
    lap(9, &mut best);
    let (g, cg) = project_backward::project_backward(&params, &model, st, &projected, &lookup); lap(6, &mut best);
    std::hint::black_box((g, cg));
    let (_, saved) = forward(&params, None, &cam, &opts).unwrap(); lap(7, &mut best);
    std::hint::black_box(backward(&params, &saved, &v).unwrap()); lap(8, &mut best);
  }
  let (_, saved) = forward(&params, None, &cam, &opts).unwrap(); eprintln!("stats {:?} simd {:?}", saved.stats, simd_level());
  eprintln!("n {n} {w}x{h}: project {:.1} depth_sort {:.1} isects {:.1} tile_sort {:.1} raster {:.1} raster_bwd {:.1} proj_bwd {:.1} | forward {:.1} backward {:.1} ms sum_by_rank {:.1}", best[0], best[1], best[2], best[3], best[4], best[5], best[6], best[7], best[8], best[9]);
}
