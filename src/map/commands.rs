//! `dgsg render`, `dgsg export` and `dgsg import` on map folders.

use anyhow::{Context, bail};
use dgsg_components::Intrinsics;
use dgsg_components::backend::SplatRenderer;
use dgsg_components::gaussian::Gaussian;
use dgsg_components::image::ColorImage;
use dgsg_components::keyframe::{Keyframe, ViewArchive};
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{SplatCamera, Subset};
use glam::Affine3A;
use std::path::Path;

use super::{MapHistory, SaveReport, SessionRecord};
use dgsg_components::reloc::RelocRecord;

/// A camera pose file: 16 numbers (a row-major 4×4 camera-to-world) or 7 (`tx ty tz qx qy qz qw`, TUM's
/// order), whitespace- or comma-separated; `#` starts a comment.
pub fn read_pose(path: &Path) -> anyhow::Result<Affine3A> {
    let text = dgsg_components::textfile::read_text_file(path, dgsg_components::textfile::MAX_DOCUMENT_BYTES)
        .with_context(|| format!("reading {}", path.display()))?;
    let mut numbers = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("");
        for word in line.split(|c: char| c.is_whitespace() || c == ',').filter(|w| !w.is_empty()) {
            let v: f64 =
                word.parse().map_err(|_| anyhow::anyhow!("{}:{}: `{word}` is not a number", path.display(), i + 1))?;
            numbers.push(v);
        }
    }
    match numbers.len() {
        16 => {
            crate::sources::read::pose_from_row_major(&numbers).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
        }
        7 => {
            let q = glam::DQuat::from_xyzw(numbers[3], numbers[4], numbers[5], numbers[6]);
            if (q.length() - 1.0).abs() >= 1e-3 {
                bail!("{}: the quaternion (qx qy qz qw) has length {:.4}, expected 1", path.display(), q.length());
            }
            Ok(Affine3A::from_rotation_translation(
                q.normalize().as_quat(),
                glam::Vec3::new(numbers[0] as f32, numbers[1] as f32, numbers[2] as f32),
            ))
        }
        n => bail!(
            "{}: {n} numbers, expected 16 (a row-major 4×4 camera-to-world pose) or 7 (tx ty tz qx qy qz qw)",
            path.display()
        ),
    }
}

fn parse_intrinsics(text: &str) -> anyhow::Result<Intrinsics> {
    let v: Vec<f64> = text
        .split(',')
        .map(|w| w.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| anyhow::anyhow!("--intrinsics {text}: expected W,H,FX,FY,CX,CY (numbers)"))?;
    let [w, h, fx, fy, cx, cy] = v[..] else {
        bail!("--intrinsics {text}: expected six numbers W,H,FX,FY,CX,CY, found {}", v.len());
    };
    let intrinsics =
        Intrinsics { width: w as u32, height: h as u32, fx: fx as f32, fy: fy as f32, cx: cx as f32, cy: cy as f32 };
    if !intrinsics.is_valid() || w.fract() != 0.0 || h.fract() != 0.0 || w > 16384.0 || h > 16384.0 {
        bail!("--intrinsics {text}: not a usable camera (whole sizes up to 16384, positive focal lengths)");
    }
    Ok(intrinsics)
}

/// Renders the map in `dir` and writes the colour as a PNG.
pub fn render(
    dir: &Path,
    pose: Option<&Path>,
    frame: Option<usize>,
    session: Option<u32>,
    intrinsics: Option<&str>,
    out: &Path,
) -> anyhow::Result<()> {
    let config = super::map_config(dir)?;
    let mut engine = crate::engine::Engine::bare(config);
    super::load(&mut engine.world, dir)?;
    let world = &mut engine.world;
    let views: Vec<(u32, usize, Affine3A, Intrinsics)> = {
        let mut v: Vec<_> = world
            .resource::<ViewArchive>()
            .0
            .iter()
            .map(|(k, a)| (k.session, k.frame, a.world_from_camera, a.intrinsics))
            .collect();
        // Keyframes carry no session: they are found by frame index only when no archived view has it.
        let mut keyframes = world.query::<&Keyframe>();
        v.extend(keyframes.iter(world).map(|k| (u32::MAX, k.frame_index, k.world_from_camera, k.intrinsics)));
        v
    };
    let (pose, default_intrinsics) = match (pose, frame) {
        (Some(_), Some(_)) => bail!("give --pose or --frame, not both"),
        (None, None) => bail!("give the camera: --pose FILE or --frame N"),
        (Some(file), None) => (read_pose(file)?, views.first().map(|v| v.3)),
        (None, Some(n)) => {
            let found = views
                .iter()
                .filter(|v| v.1 == n && session.is_none_or(|s| v.0 == s))
                .max_by_key(|v| if v.0 == u32::MAX { 0 } else { v.0 as u64 + 1 })
                .ok_or_else(|| {
                    anyhow::anyhow!(
                        "{}: no archived view or keyframe of frame {n}{}",
                        dir.display(),
                        session.map_or(String::new(), |s| format!(" in session {s}"))
                    )
                })?;
            (found.2, Some(found.3))
        }
    };
    let intrinsics = match intrinsics {
        Some(text) => parse_intrinsics(text)?,
        None => default_intrinsics.ok_or_else(|| {
            anyhow::anyhow!(
                "{}: the map has no views to take a camera from; give --intrinsics W,H,FX,FY,CX,CY",
                dir.display()
            )
        })?,
    };
    let options = world.resource::<dgsg_components::Config>().raster.options();
    let camera = SplatCamera { intrinsics, world_from_camera: pose };
    let rendered = world
        .resource::<SplatRenderer>()
        .0
        .render(world.resource::<SplatScene>(), Subset::All, &camera, &options)
        .map_err(|e| anyhow::anyhow!("rendering {}: {e}", dir.display()))?;
    let image = ColorImage { width: intrinsics.width, height: intrinsics.height, pixels: rendered.images.color_u8() };
    crate::atomic::write_atomic(out, &super::images::encode_color_png(&image))
        .with_context(|| format!("writing {}", out.display()))
}

/// Copies the map's Gaussians (checked against the generation's contents list) to `ply`.
pub fn export(dir: &Path, ply: &Path) -> anyhow::Result<usize> {
    let (path, bytes) = super::verified_ply(dir)?;
    let n = super::ply::read(&path, &bytes)?.rows.len();
    crate::atomic::write_atomic(ply, &bytes).with_context(|| format!("writing {}", ply.display()))?;
    Ok(n)
}

/// A new map from a 3DGS PLY: its Gaussians, uninstanced (instance ids in the file are kept only as the
/// PLY's; no instance exists to own them), with the default configuration.
pub fn import(ply: &Path, dir: &Path) -> anyhow::Result<SaveReport> {
    if super::check_map_target(dir)?.is_some() {
        bail!("--map {}: already a map; import into a new folder (nothing was written)", dir.display());
    }
    let gaussians = super::ply::read_file(ply)?;
    if gaussians.dropped_sh_rest > 0 {
        tracing::warn!(
            "{}: {} higher-band SH properties (f_rest_*) dropped: dgsg renders the degree-0 colour",
            ply.display(),
            gaussians.dropped_sh_rest
        );
    }
    let mut engine = crate::engine::Engine::new(dgsg_components::Config::default());
    let world = &mut engine.world;
    for row in &gaussians.rows {
        world.spawn(Gaussian::from_row(row));
    }
    world.insert_resource(MapHistory {
        sessions: vec![SessionRecord {
            name: "import".into(),
            mode: dgsg_components::SessionMode::Mapping,
            source: ply.display().to_string(),
            frames: 0,
            complete: true,
            origin: Some("import".into()),
        }],
    });
    // The save mirrors the new Gaussians into the scene before it reads it.
    super::save(world, dir)
}

/// `dgsg bench map`: load and save times of a map folder (the save goes to a scratch folder beside the
/// map's parent, removed afterwards), with the size of each part.
pub fn bench(dir: &Path, repeat: u32) -> anyhow::Result<String> {
    let config = super::map_config(dir)?;
    let mut loads = Vec::new();
    let mut saves = Vec::new();
    let mut last = None;
    let scratch = tempfile::Builder::new().prefix(".dgsg-bench-").tempdir_in(std::env::temp_dir())?;
    for i in 0..repeat {
        let mut engine = crate::engine::Engine::new(config.clone());
        let t = std::time::Instant::now();
        let loaded = super::load(&mut engine.world, dir)?;
        loads.push(t.elapsed().as_secs_f64());
        let target = scratch.path().join(format!("map{i}"));
        let report = super::save(&mut engine.world, &target)?;
        saves.push(report.seconds);
        last = Some((loaded, report));
    }
    let (loaded, report) = last.expect("repeat ≥ 1");
    let stats = |v: &[f64]| {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        format!("mean {:.3} s, min {:.3} s, max {:.3} s", s.iter().sum::<f64>() / s.len() as f64, s[0], s[s.len() - 1])
    };
    let mut out = format!(
        "{}: {} Gaussians, {} instances, {} voxel blocks, {} keyframes, {} views\nload  ({repeat}×): {}\nsave  ({repeat}×): {}\n\
         size: {:.2} MB\n",
        dir.display(),
        loaded.counts.gaussians,
        loaded.counts.instances,
        loaded.counts.voxel_blocks,
        loaded.counts.keyframes,
        loaded.counts.views,
        stats(&loads),
        stats(&saves),
        report.bytes() as f64 / 1e6
    );
    for (part, bytes) in &report.bytes_by_part {
        out.push_str(&format!("  {part:<16} {:>9.3} MB\n", *bytes as f64 / 1e6));
    }
    Ok(out)
}

/// `dgsg bench reloc`: the Relocalize stage alone on a saved map. Each repeat loads the map afresh and
/// replays the recording's revisit sessions (`sessions`, default all) through Ingest and Relocalize only,
/// so that every repeat localizes against the same frozen map (a full `dgsg update` would change it
/// between frames). A frame's time is its fastest repeat: the figure least disturbed by the other load of a
/// shared machine. Prints the time per frame split into the coarse pose, the geometric alignment and the
/// masked iterations, and the errors the run reached.
pub fn bench_reloc(
    dir: &Path,
    recording: &Path,
    sessions: &[String],
    repeat: u32,
    config: Option<&Path>,
) -> anyhow::Result<RelocBench> {
    use dgsg_components::reloc::Relocalization;
    let config = match config {
        Some(path) => dgsg_components::Config::load(path)?,
        None => super::map_config(dir)?,
    };
    let mut source_config = config.source.clone();
    if !sessions.is_empty() {
        source_config.sessions = sessions.to_vec();
    }
    let mut runs: Vec<Vec<RelocRecord>> = Vec::new();
    let mut gaussians = 0;
    for _ in 0..repeat.max(1) {
        let mut engine = crate::engine::Engine::new(config.clone());
        crate::render::install_renderer(&mut engine)?;
        crate::onnx::install_localizer(&mut engine)?;
        for name in engine.default_system_names() {
            if name != "ingest" && name != "relocalize" {
                engine.remove_default_system(&name)?;
            }
        }
        let loaded = super::load(&mut engine.world, dir)?;
        gaussians = loaded.counts.gaussians;
        let mut opened = crate::sources::open(recording, &source_config)?;
        opened.retain(|s| s.mode == dgsg_components::SessionMode::Revisit);
        if opened.is_empty() {
            bail!("{}: no revisit session to relocalize", recording.display());
        }
        let never = std::sync::atomic::AtomicBool::new(false);
        for session in opened {
            crate::run::replay_session(&mut engine, session.source, session.mode, &source_config, &never, |_| {})
                .with_context(|| format!("session {} of {}", session.name, recording.display()))?;
        }
        runs.push(engine.world.resource::<Relocalization>().records.clone());
    }
    let first = &runs[0];
    if first.is_empty() {
        bail!("{}: its revisit sessions have no frame", recording.display());
    }
    // Per frame, the fastest repeat's record.
    let fastest: Vec<RelocRecord> = (0..first.len())
        .map(|i| {
            runs.iter()
                .filter_map(|run| run.get(i))
                .min_by(|a, b| (a.coarse_s + a.refine_s).total_cmp(&(b.coarse_s + b.refine_s)))
                .expect("one repeat at least")
                .clone()
        })
        .collect();
    // The figures of metrics.json's `reloc.*`: times of the fastest repeats, poses of the first.
    let times = crate::metrics::relocalization(&fastest);
    let poses = crate::metrics::relocalization(first);
    let get = |m: &crate::metrics::Metrics, key: &str| m.get_f64(key).unwrap_or(f64::NAN);
    let row = |key: &str| {
        let [mean, median, p95] = ["mean", "median", "p95"].map(|s| get(&times, &format!("reloc.{key}.{s}")));
        format!("mean {mean:>6.0}  median {median:>6.0}  p95 {p95:>6.0}")
    };
    // The masked iterations are the refinement less its alignment, a figure metrics.json leaves derived.
    let mut masked: Vec<f64> = fastest.iter().map(|r| (r.refine_s - r.align_s) * 1e3).collect();
    masked.sort_by(f64::total_cmp);
    let percentile = |q: f64| dgsg_components::timing::percentile(&masked, q);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut out = format!(
        "{} on {}: {} Gaussians, {} revisit frames, fastest of {} repeats, {threads} threads, ms per frame:\n",
        recording.display(),
        dir.display(),
        gaussians,
        first.len(),
        runs.len()
    );
    out.push_str(&format!("  total        {}\n", row("total_ms")));
    out.push_str(&format!("  coarse pose  {}\n", row("coarse_ms")));
    out.push_str(&format!("  alignment    {}\n", row("align_ms")));
    out.push_str(&format!(
        "  masked       mean {:>6.0}  median {:>6.0}  p95 {:>6.0}\n",
        masked.iter().sum::<f64>() / masked.len() as f64,
        percentile(0.5),
        percentile(0.95)
    ));
    out.push_str(&format!(
        "  iterations {:.1} per frame; refined median {:.2} cm / {:.2}°, success {:.0} %, lost {}\n",
        get(&times, "reloc.iterations.mean"),
        get(&poses, "reloc.t_err_cm.median"),
        get(&poses, "reloc.r_err_deg.median"),
        100.0 * get(&poses, "reloc.success"),
        get(&poses, "reloc.lost")
    ));
    let first = runs.swap_remove(0);
    Ok(RelocBench { report: out, fastest, first })
}

/// What `dgsg bench reloc` measured.
pub struct RelocBench {
    /// The printed table.
    pub report: String,
    /// Per revisit frame, in replay order: the record of its fastest repeat.
    pub fastest: Vec<RelocRecord>,
    /// The first repeat's records (the poses the table's errors describe).
    pub first: Vec<RelocRecord>,
}
