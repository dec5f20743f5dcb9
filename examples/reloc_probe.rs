//! Pose refinement probe: maps a recording's first session once, then refines revisit frames from their
//! recorded poses moved by CM centimetres and DEG degrees, for each of several `[reloc]` variants, and prints
//! the errors and the time per frame. The figures of docs/BENCHMARKS.md ("Relocalization") come from it.
//!
//! ```sh
//! cargo build --release --example reloc_probe
//! VARIANTS="base;geo=0;geo=0,lv=1,pat=0" CM=20 DEG=10 FRAMES=0,15,30,45 \
//!     target/release/examples/reloc_probe ~/.cache/dgsg/scenarios/living_room-<hash>
//! ```
//! Variant keys: lr (both rates), lrt, lrr, it (iterations), lv (pyramid levels), pat (early-stop patience,
//! 0 off), tol, out (outlier factor), ld (λ9), da (depth over alpha, 0 the sum Σ wᵢzᵢ), geo (dense-alignment rounds, 0 = the paper's refinement alone).
//! NEAR=1 starts as tracking does (no wide ICP). MAP=DIR loads a saved map of the mapping session (`dgsg map`)
//! instead of mapping it; SESSION=N takes the frames of session N (default 1, the first revisit; 0 the mapping
//! session); the map's own `[raster]` and `[reloc]` then apply. Instead of refining, DIAG=1 prints how the map
//! rendered at each frame's recorded pose agrees with it, SCAN=1 the masked loss along each camera axis through
//! the recorded pose, STATS=1 the work counts and times of one polish iteration there (TMIN=t renders it with
//! transmittance_min t).
use dgsg::engine::Engine;
use dgsg::metrics::{perturbed_pose, pose_error};
use dgsg::sources::SourceItem;
use dgsg_components::backend::SplatRenderer;
use dgsg_components::scene::SplatScene;
use dgsg_components::{Config, Frame};
use dgsg_systems::reloc::refine::{self, RefineSettings};

fn main() {
    let Some(seq) = std::env::args().nth(1).map(std::path::PathBuf::from) else {
        eprintln!("usage: reloc_probe <dgsg sequence folder with a revisit session>");
        std::process::exit(2);
    };
    let mut config = Config::default();
    config.source.sessions = vec!["mapping".into()];
    let mut engine = Engine::new(config.clone());
    assert!(dgsg::oracle::install_oracle(&mut engine, &seq).unwrap());
    let t = std::time::Instant::now();
    match std::env::var_os("MAP") {
        // A saved map of the recording's mapping session (`dgsg map`): no mapping run.
        Some(dir) => {
            dgsg::map::load(&mut engine.world, std::path::Path::new(&dir)).unwrap();
            eprintln!("loaded in {:.1}s", t.elapsed().as_secs_f64());
        }
        None => {
            dgsg::run::replay(&mut engine, &dgsg::run::RunOptions::new(&seq)).unwrap();
            eprintln!("mapped in {:.1}s", t.elapsed().as_secs_f64());
        }
    }
    let sessions = dgsg::sources::open(&seq, &Config::default().source).unwrap();
    let session: usize = std::env::var("SESSION").map(|v| v.parse().unwrap()).unwrap_or(1);
    let mut revisit = sessions.into_iter().nth(session).unwrap();
    let mut frames: Vec<Frame> = Vec::new();
    while let Some(item) = revisit.source.next_item() {
        if let SourceItem::Frame(f) = item.unwrap() {
            frames.push(*f);
        }
    }
    let scene = engine.world.resource::<SplatScene>();
    let renderer = engine.world.resource::<SplatRenderer>();
    // The map's own configuration when it is a saved one (its rasterizer options and `[reloc]`), so the
    // probe measures what `dgsg update` does on it.
    let map_config = match std::env::var_os("MAP") {
        Some(dir) => dgsg::map::map_config(std::path::Path::new(&dir)).unwrap(),
        None => Config::default(),
    };
    let base = RefineSettings::from(&map_config.reloc);
    let raster = map_config.raster;
    let variants: Vec<(String, RefineSettings)> = std::env::var("VARIANTS")
        .unwrap_or("base".into())
        .split(';')
        .map(|v| {
            let mut s = base;
            for kv in v.split(',').filter(|x| x.contains('=')) {
                let (k, val) = kv.split_once('=').unwrap();
                let f: f32 = val.parse().unwrap();
                match k {
                    "lr" => {
                        s.lr_translation = f;
                        s.lr_rotation = f;
                    }
                    "lrt" => s.lr_translation = f,
                    "lrr" => s.lr_rotation = f,
                    "it" => s.iterations = f as u32,
                    "lv" => s.pyramid_levels = f as u32,
                    "pat" => s.early_stop_patience = f as u32,
                    "tol" => s.early_stop_tolerance = f,
                    "out" => s.outlier_factor = f,
                    "ld" => s.lambda_depth = f,
                    "da" => s.depth_over_alpha = f != 0.0,
                    "geo" => s.geometric_rounds = f as u32,
                    _ => panic!("{k}"),
                }
            }
            (v.to_string(), s)
        })
        .collect();
    let cm: f32 = std::env::var("CM").map(|v| v.parse().unwrap()).unwrap_or(20.0);
    let deg: f32 = std::env::var("DEG").map(|v| v.parse().unwrap()).unwrap_or(10.0);
    let which: Vec<usize> =
        std::env::var("FRAMES").unwrap_or("0,15,30,45".into()).split(',').map(|x| x.parse().unwrap()).collect();
    if std::env::var_os("DIAG").is_some() {
        for &i in &which {
            print_agreement(i, &frames[i.min(frames.len() - 1)], scene, renderer, &raster);
        }
        return;
    }
    if std::env::var_os("STATS").is_some() {
        // Work counts and times of one polish iteration (render + pose-only backward) at the recorded pose.
        for &i in &which {
            let frame = &frames[i.min(frames.len() - 1)];
            let truth = frame.world_from_camera.unwrap();
            let level = &refine::pyramid(frame.intrinsics, &frame.color, &frame.depth, 1)[0];
            let rows =
                refine::rows_in_view(scene, &frame.intrinsics, &truth, dgsg_systems::reloc::TRACKING_VIEW_MARGIN);
            let camera = dgsg_components::splat::SplatCamera { intrinsics: level.intrinsics, world_from_camera: truth };
            let mut options = raster.options();
            if let Ok(t) = std::env::var("TMIN") {
                options.settings.transmittance_min = t.parse().unwrap();
            }
            let (mut tf, mut tb) = (f64::INFINITY, f64::INFINITY);
            let mut stats = None;
            for _ in 0..5 {
                let t0 = std::time::Instant::now();
                let (out, saved) =
                    dgsg_systems::splat::forward(scene.params(), Some(&rows), &camera, &options).unwrap();
                tf = tf.min(t0.elapsed().as_secs_f64());
                let l = refine::masked_loss(&out.color, &out.depth, &out.alpha, level, &base);
                let t1 = std::time::Instant::now();
                dgsg_systems::splat::backward_pose(scene.params(), &saved, &l.grads).unwrap();
                tb = tb.min(t1.elapsed().as_secs_f64());
                stats = Some(saved.stats);
            }
            println!(
                "frame {i}: rows {} {:?} forward {:.1} ms backward_pose {:.1} ms",
                rows.len(),
                stats.unwrap(),
                tf * 1e3,
                tb * 1e3
            );
        }
        return;
    }
    if std::env::var_os("SCAN").is_some() {
        // The masked loss along each camera axis through the recorded pose: where its minimum lies.
        let offsets = [-3.0f32, -2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0, 3.0];
        for &i in &which {
            let frame = &frames[i.min(frames.len() - 1)];
            let truth = frame.world_from_camera.unwrap();
            let level = &refine::pyramid(frame.intrinsics, &frame.color, &frame.depth, 1)[0];
            let rows = refine::rows_in_view(scene, &frame.intrinsics, &truth, 0.35);
            for axis in 0..6 {
                let cells: Vec<String> = offsets
                    .iter()
                    .map(|&o| {
                        let mut delta = [0.0f32; 6];
                        // Centimetres along a translation axis, tenths of a degree about a rotation axis.
                        delta[axis] = if axis < 3 { o / 100.0 } else { (o * 0.1).to_radians() };
                        let pose = dgsg_systems::splat::camera::apply_pose_delta(&truth, delta);
                        let camera = dgsg_components::splat::SplatCamera {
                            intrinsics: level.intrinsics,
                            world_from_camera: pose,
                        };
                        let r = renderer
                            .0
                            .render(scene, dgsg_components::splat::Subset::Rows(&rows), &camera, &raster.options())
                            .unwrap();
                        let l = refine::masked_loss(&r.images.color, &r.images.depth, &r.images.alpha, level, &base);
                        format!("{:.4}", l.loss)
                    })
                    .collect();
                println!("frame {i} {} {}", ["tx", "ty", "tz", "rx", "ry", "rz"][axis], cells.join(" "));
            }
        }
        return;
    }
    for (name, s) in &variants {
        let mut errs = Vec::new();
        let t = std::time::Instant::now();
        let mut its = 0;
        for (k, &i) in which.iter().enumerate() {
            let frame = &frames[i.min(frames.len() - 1)];
            let truth = frame.world_from_camera.unwrap();
            let start = perturbed_pose(&truth, cm, deg, k);
            let rows = refine::rows_in_view(scene, &frame.intrinsics, &start, 0.35);
            let levels = refine::pyramid(frame.intrinsics, &frame.color, &frame.depth, s.pyramid_levels);
            let far = std::env::var_os("NEAR").is_none();
            let r =
                refine::refine_pose(renderer.0.as_ref(), scene, Some(&rows), &levels, start, far, s, &raster).unwrap();
            its += r.iterations;
            let (t, d) = pose_error(&r.world_from_camera, &truth);
            errs.push((t, d, r.loss / r.contrast.max(1e-6)));
        }
        let dt = t.elapsed().as_secs_f64() / which.len() as f64;
        let e: Vec<String> = errs.iter().map(|(t, r, q)| format!("{t:.2}cm/{r:.2}° (rel {q:.2})")).collect();
        println!("{name:40} {:.0} ms/frame {:.0} it  {}", dt * 1e3, its as f64 / which.len() as f64, e.join(" "));
    }
}

/// DIAG=1: how the map rendered at the frame's recorded pose agrees with the frame, at the medians: the
/// share of pixels above the silhouette (alpha > 0.98), the rendered depth Σ wᵢzᵢ against the frame's there
/// (signed and absolute), the same over alpha (alpha > 0.5), the grey level, and the world height of the
/// rendered and the observed floor (pixels whose observed point lies within 3 cm of z = 0).
fn print_agreement(
    index: usize,
    frame: &Frame,
    scene: &SplatScene,
    renderer: &SplatRenderer,
    raster: &dgsg_components::splat::RasterSettings,
) {
    let truth = frame.world_from_camera.unwrap();
    let k = frame.intrinsics;
    let camera = dgsg_components::splat::SplatCamera { intrinsics: k, world_from_camera: truth };
    let rendered = renderer.0.render(scene, dgsg_components::splat::Subset::All, &camera, &raster.options()).unwrap();
    let images = &rendered.images;
    let (mut raw, mut over_alpha, mut grey, mut floor_rendered, mut floor_observed) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut silhouette = 0;
    for p in 0..images.depth.len() {
        let d = frame.depth.pixels[p];
        if d <= 0.0 {
            continue;
        }
        let alpha = images.alpha[p];
        if alpha > 0.98 {
            silhouette += 1;
            raw.push(images.depth[p] - d);
            let observed = dgsg_systems::reloc::luma_u8(frame.color.pixels[p]);
            grey.push(dgsg_systems::reloc::luma(images.color[p]) - observed);
        }
        if alpha > 0.5 {
            over_alpha.push(images.depth[p] / alpha - d);
            let (x, y) = ((p as u32 % k.width) as f32 + 0.5, (p as u32 / k.width) as f32 + 0.5);
            let observed = truth.transform_point3(k.unproject(x, y, d));
            if observed.z.abs() < 0.03 {
                floor_rendered.push(truth.transform_point3(k.unproject(x, y, images.depth[p] / alpha)).z);
                floor_observed.push(observed.z);
            }
        }
    }
    // (median, median of the absolute values), centimetres.
    let medians = |mut v: Vec<f32>| {
        if v.is_empty() {
            return (f32::NAN, f32::NAN);
        }
        v.sort_by(f32::total_cmp);
        let signed = v[v.len() / 2];
        let mut magnitudes: Vec<f32> = v.iter().map(|x| x.abs()).collect();
        magnitudes.sort_by(f32::total_cmp);
        (100.0 * signed, 100.0 * magnitudes[magnitudes.len() / 2])
    };
    let (raw, raw_abs) = medians(raw);
    let (norm, norm_abs) = medians(over_alpha);
    let (grey, grey_abs) = medians(grey);
    let pixels = floor_rendered.len();
    let (floor, _) = medians(floor_rendered);
    let (floor_truth, _) = medians(floor_observed);
    println!(
        "frame {index}: alpha > 0.98 on {:.2}; depth − frame {raw:+.2} cm (|·| {raw_abs:.2}), over alpha {norm:+.2} cm \
         (|·| {norm_abs:.2}); grey {:+.3} (|·| {:.3}); floor ({pixels} px) rendered at {floor:+.2} cm, observed at \
         {floor_truth:+.2} cm",
        silhouette as f32 / images.depth.len() as f32,
        grey / 100.0,
        grey_abs / 100.0,
    );
}
