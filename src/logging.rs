//! Live logging to Rerun, as the Log stage. Everything sits on the `frame` timeline; entity paths:
//!
//! | path | what |
//! | --- | --- |
//! | `world` | view coordinates (right-handed, Z up) |
//! | `world/camera` | camera-to-world transform and pinhole |
//! | `world/camera/image/rgb` | colour |
//! | `world/camera/image/depth` | depth in metres |
//! | `world/camera/image/observations` | segmentation image of the 2D observations, with its annotation context |
//! | `world/camera/image/boxes` | observation boxes with labels |
//! | `world/camera/image/render` | the map rendered at the camera, every `log.map_every` frames |
//! | `world/map/gaussians` | the Gaussians, as points or ellipsoids, coloured by colour or instance |
//! | `world/map/instances` | a box per instance, labelled |
//! | `world/grounding/<query>/candidates` | a query's Target candidates (red) and Anchor candidates (blue) |
//! | `world/grounding/<query>/answer` | the answer's box (green), labelled with the query |
//! | `grounding/<query>/roi/<target>` | Algorithm S1's annotated view of each Target candidate |
//! | `grounding` | each query and its answer, as a text log |
//!
//! Glam types are not passed to rerun (it links another glam version): only arrays.

use bevy_ecs::prelude::*;
use dgsg_components::config::{ColorBy, GaussianGlyph};
use dgsg_components::frame::FeedStatus;
use dgsg_components::{CurrentFrame, Frame, Observation, Stage};
use rerun::RecordingStream;

use crate::engine::Engine;
use crate::run::RerunSink;

pub const TIMELINE: &str = "frame";

/// The recording stream the Log stage writes to.
#[derive(Resource, Clone)]
pub struct RerunLog {
    pub stream: RecordingStream,
}

/// Where the stream goes, kept for closing it.
#[derive(Resource, Debug)]
enum RecordingSink {
    /// Written to `temp` beside `path`, renamed over it when the run ends well.
    File { temp: std::path::PathBuf, path: std::path::PathBuf },
    /// A viewer or server, through [`crate::viewer_sink::DetachedViewerSink`].
    Viewer { url: String, dropped: std::sync::Arc<std::sync::atomic::AtomicU64> },
}

/// How long to wait for a viewer to accept a connection before the run starts.
const VIEWER_CONNECT_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(3);

/// Opens the sink and adds the logging systems to the Log stage. A `save:` recording is written to
/// `save_path` (the sink's path, or its place inside the staged output folder) through a temporary file
/// beside it. A viewer that does not answer is an error now, not a hang at the end of the run.
pub fn install(
    engine: &mut Engine,
    sink: &RerunSink,
    recording_name: &str,
    save_path: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    let builder = rerun::RecordingStreamBuilder::new("dgsg").recording_name(recording_name.to_string());
    let (stream, kept) = match sink {
        RerunSink::Save(requested) => {
            let path = save_path.unwrap_or(requested).to_path_buf();
            if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
                std::fs::create_dir_all(parent).map_err(|e| {
                    anyhow::anyhow!("--rerun save:{}: cannot create {}: {e}", requested.display(), parent.display())
                })?;
            }
            if path.is_dir() {
                anyhow::bail!("--rerun save:{}: is a folder; name a .rrd file", requested.display());
            }
            crate::atomic::clean_leftovers_logged(&path);
            let temp = crate::atomic::sibling(&path, crate::atomic::TMP);
            let stream = builder
                .save(&temp)
                .map_err(|e| anyhow::anyhow!("cannot write Rerun recording {}: {e}", temp.display()))?;
            (stream, RecordingSink::File { temp, path })
        }
        RerunSink::Spawn => {
            let options = rerun::SpawnOptions::default();
            rerun::spawn(&options).map_err(|e| anyhow::anyhow!("cannot spawn the Rerun viewer: {e}"))?;
            let url = format!("rerun+http://{}/proxy", options.connect_addr());
            viewer_stream(builder, &url)?
        }
        RerunSink::Connect(url) => {
            let url =
                url.clone().unwrap_or_else(|| format!("rerun+http://127.0.0.1:{}/proxy", rerun::DEFAULT_SERVER_PORT));
            probe_viewer(&url, VIEWER_CONNECT_TIMEOUT)?;
            viewer_stream(builder, &url)?
        }
    };
    stream.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())?;
    engine.insert_resource(RerunLog { stream });
    engine.insert_resource(kept);
    engine.add_default_system("log_frame", Stage::Log, log_frame);
    engine.add_default_system("log_map", Stage::Log, log_map);
    engine.add_default_system("log_graph", Stage::Log, log_graph);
    engine.add_default_system("log_relocalization", Stage::Log, log_relocalization);
    engine.add_default_system("log_changes", Stage::Log, log_changes);
    engine.add_default_system("log_grounding_responses", Stage::Log, log_grounding_responses);
    Ok(())
}

/// A stream to the viewer at `url` that never blocks the run (see [`crate::viewer_sink`]).
fn viewer_stream(
    builder: rerun::RecordingStreamBuilder,
    url: &str,
) -> anyhow::Result<(RecordingStream, RecordingSink)> {
    let sink = crate::viewer_sink::DetachedViewerSink::new(url)?;
    let dropped = sink.dropped_counter();
    let stream = builder.buffered().map_err(|e| anyhow::anyhow!("cannot start a Rerun recording: {e}"))?;
    stream.set_sink(Box::new(sink));
    Ok((stream, RecordingSink::Viewer { url: url.to_string(), dropped }))
}

/// The host and port of a Rerun gRPC URL (`rerun+http://HOST:PORT/proxy`, `rerun+https://…`,
/// `rerun://…`); the port defaults to Rerun's.
pub fn viewer_address(url: &str) -> Option<(String, u16)> {
    let rest = url.split_once("://")?.1;
    let authority = rest.split('/').next()?;
    let authority = authority.rsplit('@').next()?;
    if let Some(v6) = authority.strip_prefix('[') {
        let (host, after) = v6.split_once(']')?;
        let port = after.strip_prefix(':').map(str::parse).transpose().ok()?;
        return Some((host.to_string(), port.unwrap_or(rerun::DEFAULT_SERVER_PORT)));
    }
    match authority.rsplit_once(':') {
        Some((host, port)) => Some((host.to_string(), port.parse().ok()?)),
        None if !authority.is_empty() => Some((authority.to_string(), rerun::DEFAULT_SERVER_PORT)),
        None => None,
    }
}

/// Fails unless something accepts TCP connections at the viewer's address within `timeout`: Rerun's
/// client would otherwise retry forever and block the end of the run.
fn probe_viewer(url: &str, timeout: std::time::Duration) -> anyhow::Result<()> {
    use std::net::ToSocketAddrs;
    let Some((host, port)) = viewer_address(url) else {
        anyhow::bail!("--rerun connect:{url}: expected a URL like rerun+http://127.0.0.1:9876/proxy");
    };
    let addresses: Vec<std::net::SocketAddr> = (host.as_str(), port)
        .to_socket_addrs()
        .map_err(|e| anyhow::anyhow!("--rerun connect:{url}: cannot resolve {host}: {e}"))?
        .collect();
    let mut last = None;
    for address in &addresses {
        match std::net::TcpStream::connect_timeout(address, timeout) {
            Ok(_) => return Ok(()),
            Err(e) => last = Some(e),
        }
    }
    let why = last.map_or_else(|| "no address".to_string(), |e| e.to_string());
    anyhow::bail!(
        "no Rerun viewer answers at {url} ({why}); start one (`rerun`), or save the recording with --rerun save:FILE.rrd"
    )
}

/// Closes the recording. A saved one gets its footer and is renamed over its path when `whole` (the run
/// finished, or was stopped on request); otherwise it is kept beside it as `NAME.incomplete.rrd`, so an
/// earlier good recording is not replaced by a fragment. A viewer gets at most
/// [`crate::viewer_sink::FLUSH_TIMEOUT`].
/// Returns where a saved recording went.
pub fn finish(engine: &mut Engine, whole: bool) -> anyhow::Result<Option<std::path::PathBuf>> {
    if engine.world.contains_resource::<RerunLog>()
        && let Err(e) = log_map_now(&mut engine.world)
    {
        tracing::warn!("Rerun map logging failed at the end of the run: {e}");
    }
    let sink = engine.world.remove_resource::<RecordingSink>();
    let Some(log) = engine.world.remove_resource::<RerunLog>() else {
        return Ok(None);
    };
    match sink {
        Some(RecordingSink::File { temp, path }) => {
            log.stream.flush_blocking().map_err(|e| anyhow::anyhow!("flushing the Rerun recording: {e}"))?;
            // Dropping the file sink writes the footer.
            log.stream.disconnect();
            drop(log);
            let destination = if whole { path } else { crate::outputs::incomplete_recording_path(&path) };
            std::fs::rename(&temp, &destination).map_err(|e| {
                anyhow::anyhow!("moving the Rerun recording {} to {}: {e}", temp.display(), destination.display())
            })?;
            if !whole {
                tracing::warn!("the incomplete run's recording is kept as {}", destination.display());
            }
            Ok(Some(destination))
        }
        Some(RecordingSink::Viewer { url, dropped }) => {
            if let Err(e) = log.stream.flush_with_timeout(crate::viewer_sink::FLUSH_TIMEOUT) {
                tracing::warn!(
                    "the Rerun viewer at {url} did not take the end of the stream ({e}); it may be incomplete"
                );
            }
            let dropped = dropped.load(std::sync::atomic::Ordering::Relaxed);
            if dropped > 0 {
                tracing::warn!("{dropped} Rerun messages were dropped because the viewer at {url} did not keep up");
            }
            // Never blocks: the viewer sink's thread is detached.
            drop(log);
            Ok(None)
        }
        None => Ok(None),
    }
}

/// The `frame` timeline counts frames over all sessions of a run (a revisit's frames follow the mapping
/// session's), so sessions never overlap on it; `session_frame` holds the index inside the session.
/// Rerun keeps the time per thread, so every logging system sets it itself.
fn set_time(rec: &RecordingStream, status: &FeedStatus, frame: Option<&Frame>) {
    rec.set_time_sequence(TIMELINE, status.frames.saturating_sub(1) as i64);
    if let Some(frame) = frame {
        rec.set_time_sequence("session_frame", frame.index as i64);
    }
}

/// Logs a revisit frame's three cameras — the recorded (true) pose, the coarse start of the refinement and
/// the refined pose — under `world/reloc/{true,coarse,refined}`, with each one's trajectory so far as a line
/// strip beside it (`world/reloc/trajectory/…`). A lost frame logs no refined camera.
pub fn log_relocalization(
    log: Res<RerunLog>,
    current: Res<CurrentFrame>,
    status: Res<FeedStatus>,
    reloc: Option<Res<dgsg_components::reloc::Relocalization>>,
) {
    let (Some(frame), Some(reloc)) = (current.frame.as_ref(), reloc) else { return };
    let Some(last) = reloc.records.last().filter(|r| r.session == status.session() && r.frame == frame.index) else {
        return;
    };
    set_time(&log.stream, &status, Some(frame));
    let session: Vec<_> = reloc.records.iter().filter(|r| r.session == last.session).collect();
    let k = frame.intrinsics;
    let result = (|| -> anyhow::Result<()> {
        type Pick = fn(&dgsg_components::reloc::RelocRecord) -> Option<glam::Affine3A>;
        let cameras: [(&str, Pick, [u8; 3]); 3] = [
            ("true", |r| r.truth, [80, 200, 80]),
            ("coarse", |r| r.coarse, [230, 160, 40]),
            ("refined", |r| r.refined, [60, 140, 255]),
        ];
        for (name, pick, color) in cameras {
            let path = format!("world/reloc/{name}");
            match pick(last) {
                Some(pose) => {
                    let cols = glam::Mat3::from(pose.matrix3).to_cols_array_2d();
                    let t = pose.translation;
                    rec_log(&log.stream, &path, &rerun::Transform3D::from_translation_mat3x3([t.x, t.y, t.z], cols))?;
                    rec_log(
                        &log.stream,
                        &path,
                        &rerun::Pinhole::from_focal_length_and_resolution(
                            [k.fx, k.fy],
                            [k.width as f32, k.height as f32],
                        )
                        .with_principal_point([k.cx, k.cy])
                        .with_camera_xyz(rerun::components::ViewCoordinates::RDF)
                        // A short frustum: three cameras a centimetre apart must stay distinguishable.
                        .with_image_plane_distance(0.15),
                    )?;
                }
                None => log.stream.log(path.as_str(), &rerun::Clear::flat())?,
            }
            let strip: Vec<[f32; 3]> =
                session.iter().filter_map(|r| pick(r)).map(|p| p.translation.to_array()).collect();
            if strip.len() >= 2 {
                rec_log(
                    &log.stream,
                    &format!("world/reloc/trajectory/{name}"),
                    &rerun::LineStrips3D::new([strip])
                        .with_colors([rerun::Color::from_rgb(color[0], color[1], color[2])]),
                )?;
            }
        }
        Ok(())
    })();
    if let Err(e) = result {
        tracing::warn!("Rerun logging of the relocalization failed on frame {}: {e}", frame.index);
    }
}

/// Logs each change as it is applied: a removed instance's Gaussians in red
/// (`world/changes/removed/<id>`), an added one's in green (`world/changes/added/<id>`), a move as an
/// arrow from the old centre to the new (`world/changes/moved/<id>`), and every change as a line of the
/// `changes` text log. The instances found inconsistent in the frame are listed there too, at debug level.
#[allow(clippy::too_many_arguments)]
pub fn log_changes(
    log: Res<RerunLog>,
    current: Res<CurrentFrame>,
    status: Res<FeedStatus>,
    changes: Option<Res<dgsg_components::change::ChangeLog>>,
    removed: Option<Res<dgsg_systems::change::identity::RemovedInstances>>,
    scene: Res<dgsg_components::scene::SplatScene>,
    index: Option<Res<dgsg_components::instance::InstanceIndex>>,
    mut logged: bevy_ecs::system::Local<Vec<(u32, dgsg_components::change::ChangeKind)>>,
) {
    use dgsg_components::change::ChangeKind;
    let Some(changes) = changes else { return };
    set_time(&log.stream, &status, current.frame.as_ref());
    let rec = &log.stream;
    let result = (|| -> anyhow::Result<()> {
        for record in &changes.records {
            let key = (record.instance, record.kind);
            if logged.contains(&key) {
                continue;
            }
            logged.push(key);
            let id = record.instance;
            match record.kind {
                ChangeKind::Removed => {
                    let points: Vec<[f32; 3]> = removed
                        .as_ref()
                        .and_then(|r| r.0.iter().rev().find(|r| r.id == id))
                        .map(|r| r.gaussians.means.clone())
                        .unwrap_or_default();
                    log_points(rec, &format!("world/changes/removed/{id}"), points, [230, 40, 40])?;
                }
                ChangeKind::Added => {
                    let points: Vec<[f32; 3]> = index
                        .as_ref()
                        .and_then(|i| i.entities.get(&id))
                        .map(|&e| scene.rows_of(e).iter().map(|&r| scene.params().means[r as usize]).collect())
                        .unwrap_or_default();
                    log_points(rec, &format!("world/changes/added/{id}"), points, [40, 200, 60])?;
                }
                ChangeKind::Moved => {
                    if let (Some(from), Some(to)) = (record.from, record.to) {
                        let vector = [to[0] - from[0], to[1] - from[1], to[2] - from[2]];
                        rec_log(
                            rec,
                            &format!("world/changes/moved/{id}"),
                            &rerun::Arrows3D::from_vectors([vector])
                                .with_origins([from])
                                .with_colors([rerun::Color::from_rgb(250, 200, 40)]),
                        )?;
                    }
                    // The removal it replaced is no longer a removal.
                    rec.log(format!("world/changes/removed/{id}"), &rerun::Clear::flat())?;
                }
            }
            let kind = match record.kind {
                ChangeKind::Removed => "removed",
                ChangeKind::Added => "added",
                ChangeKind::Moved => "moved",
            };
            let what = record.category.as_deref().unwrap_or("instance");
            rec_log(rec, "changes", &rerun::TextLog::new(format!("{kind} {what} {id}: {}", record.reason)))?;
        }
        let frame = current.frame.as_ref().map_or(usize::MAX, |f| f.index);
        let inconsistent: Vec<String> = changes
            .frame_checks(status.session(), frame)
            .filter(|(_, c)| c.inconsistent)
            .map(|(id, c)| format!("{id} ({:.2})", c.scores.total))
            .collect();
        if !inconsistent.is_empty() {
            rec_log(
                rec,
                "changes",
                &rerun::TextLog::new(format!("inconsistent: {}", inconsistent.join(", ")))
                    .with_level(rerun::TextLogLevel::DEBUG),
            )?;
        }
        Ok(())
    })();
    if let Err(e) = result {
        tracing::warn!("Rerun logging of the changes failed: {e}");
    }
}

/// Points of one colour, 1 cm in radius (a Gaussian's means: the instance's shape).
fn log_points(rec: &RecordingStream, path: &str, points: Vec<[f32; 3]>, [r, g, b]: [u8; 3]) -> anyhow::Result<()> {
    rec_log(rec, path, &rerun::Points3D::new(points).with_colors([rerun::Color::from_rgb(r, g, b)]).with_radii([0.01]))
}

fn rec_log(rec: &RecordingStream, path: &str, archetype: &impl rerun::AsComponents) -> anyhow::Result<()> {
    rec.log(path, archetype)?;
    Ok(())
}

/// Logs the current frame: camera, colour, depth and observations.
pub fn log_frame(log: Res<RerunLog>, current: Res<CurrentFrame>, status: Res<FeedStatus>) {
    let Some(frame) = current.frame.as_ref() else {
        return;
    };
    set_time(&log.stream, &status, Some(frame));
    if let Err(e) = log_frame_inner(&log.stream, frame, &current.observations) {
        tracing::warn!("Rerun logging failed on frame {}: {e}", frame.index);
    }
}

fn log_frame_inner(rec: &RecordingStream, frame: &Frame, observations: &[Observation]) -> anyhow::Result<()> {
    let k = frame.intrinsics;
    if let Some(pose) = frame.world_from_camera {
        let rotation = glam::Mat3::from(pose.matrix3);
        let cols = rotation.to_cols_array_2d();
        let t = pose.translation;
        rec.log("world/camera", &rerun::Transform3D::from_translation_mat3x3([t.x, t.y, t.z], cols))?;
    }
    rec.log(
        "world/camera",
        &rerun::Pinhole::from_focal_length_and_resolution([k.fx, k.fy], [k.width as f32, k.height as f32])
            .with_principal_point([k.cx, k.cy])
            .with_camera_xyz(rerun::components::ViewCoordinates::RDF),
    )?;
    let size = [frame.color.width, frame.color.height];
    let rgb: Vec<u8> = frame.color.pixels.iter().flatten().copied().collect();
    rec.log("world/camera/image/rgb", &rerun::Image::from_rgb24(rgb, size))?;
    let depth: Vec<u8> = frame.depth.pixels.iter().flat_map(|d| d.to_le_bytes()).collect();
    rec.log(
        "world/camera/image/depth",
        &rerun::DepthImage::from_data_type_and_bytes(
            depth,
            [frame.depth.width, frame.depth.height],
            rerun::ChannelDatatype::F32,
        )
        .with_meter(1.0),
    )?;
    if !observations.is_empty() {
        log_observations(rec, frame, observations)?;
    }
    Ok(())
}

fn log_observations(rec: &RecordingStream, frame: &Frame, observations: &[Observation]) -> anyhow::Result<()> {
    let (w, h) = (frame.color.width, frame.color.height);
    // Later observations overwrite earlier ones where masks overlap; ids are 1-based, 0 is background.
    let mut segmentation = vec![0u16; (w * h) as usize];
    for (i, obs) in observations.iter().enumerate() {
        if obs.mask.width != w || obs.mask.height != h {
            continue;
        }
        for (dst, &on) in segmentation.iter_mut().zip(&obs.mask.pixels) {
            if on {
                *dst = (i + 1) as u16;
            }
        }
    }
    let label_of = |i: usize, obs: &Observation| obs.label.clone().unwrap_or_else(|| format!("obs {i}"));
    let annotations: Vec<rerun::datatypes::AnnotationInfo> = observations
        .iter()
        .enumerate()
        .map(|(i, obs)| {
            let [r, g, b] = palette_color(i as u32 + 1);
            ((i + 1) as u16, label_of(i, obs).as_str(), rerun::Rgba32::from_rgb(r, g, b)).into()
        })
        .collect();
    rec.log("world/camera/image/observations", &rerun::AnnotationContext::new(annotations))?;
    let bytes: Vec<u8> = segmentation.iter().flat_map(|v| v.to_le_bytes()).collect();
    rec.log(
        "world/camera/image/observations",
        &rerun::SegmentationImage::new(
            bytes,
            rerun::components::ImageFormat::segmentation([w, h], rerun::ChannelDatatype::U16),
        ),
    )?;
    let mins: Vec<[f32; 2]> = observations.iter().map(|o| [o.bbox[0] as f32, o.bbox[1] as f32]).collect();
    let sizes: Vec<[f32; 2]> =
        observations.iter().map(|o| [(o.bbox[2] - o.bbox[0]) as f32, (o.bbox[3] - o.bbox[1]) as f32]).collect();
    let labels: Vec<String> = observations.iter().enumerate().map(|(i, o)| label_of(i, o)).collect();
    let ids: Vec<u16> = (1..=observations.len() as u16).collect();
    rec.log(
        "world/camera/image/boxes",
        &rerun::Boxes2D::from_mins_and_sizes(mins, sizes).with_labels(labels).with_class_ids(ids),
    )?;
    Ok(())
}

/// A distinct, stable colour per id (golden-ratio hue steps), so an instance keeps its colour.
pub fn palette_color(id: u32) -> [u8; 3] {
    let hue = (id as f32 * 0.618_034).fract();
    let (s, v) = (0.65f32, 0.95f32);
    let h6 = hue * 6.0;
    let c = v * s;
    let x = c * (1.0 - ((h6 % 2.0) - 1.0).abs());
    let (r, g, b) = match h6 as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [((r + m) * 255.0) as u8, ((g + m) * 255.0) as u8, ((b + m) * 255.0) as u8]
}

/// Logs the map every `log.map_every` frames: Gaussians, instance boxes and the rendered view.
pub fn log_map(world: &mut World) {
    let every = world.resource::<dgsg_components::Config>().log.map_every;
    let frames = world.resource::<FeedStatus>().frames;
    if every == 0 || !frames.is_multiple_of(every as usize) {
        return;
    }
    if let Err(e) = log_map_now(world) {
        tracing::warn!("Rerun map logging failed: {e}");
    }
}

/// Logs the map as it is now (also called once at the end of a run).
pub fn log_map_now(world: &mut World) -> anyhow::Result<()> {
    use dgsg_components::gaussian::{rgb_from_sh0, sigmoid};
    use dgsg_components::instance::InstanceId;
    use dgsg_components::scene::SplatScene;
    let Some(log) = world.get_resource::<RerunLog>().cloned() else {
        return Ok(());
    };
    let config = world.resource::<dgsg_components::Config>().log.clone();
    let rec = &log.stream;
    set_time(rec, world.resource::<FeedStatus>(), world.resource::<CurrentFrame>().frame.as_ref());
    let mut ids = world.query::<(Entity, &InstanceId)>();
    let id_of: std::collections::HashMap<Entity, u32> = ids.iter(world).map(|(e, id)| (e, id.0)).collect();
    let scene = world.resource::<SplatScene>();
    let mut centers = Vec::new();
    let mut half_sizes = Vec::new();
    let mut quats = Vec::new();
    let mut colors = Vec::new();
    let mut boxes: std::collections::BTreeMap<u32, ([f32; 3], [f32; 3])> = Default::default();
    for row in 0..scene.len() as u32 {
        let g = scene.gaussian(row);
        // Nearly transparent Gaussians would clutter the view without showing anything the render shows.
        if sigmoid(g.opacity_logit) < 0.05 || !glam::Vec3::from(g.mean).is_finite() {
            continue;
        }
        let instance = scene.instance(row).and_then(|o| id_of.get(&o)).copied();
        let color = match (config.color_by, instance) {
            (ColorBy::Instance, Some(id)) => palette_color(id),
            (ColorBy::Instance, None) => [128, 128, 128],
            _ => rgb_from_sh0(g.sh0.into())
                .clamp(glam::Vec3::ZERO, glam::Vec3::ONE)
                .to_array()
                .map(|c| (c * 255.0) as u8),
        };
        let p = g.mean;
        if let Some(id) = instance {
            let (lo, hi) = boxes.entry(id).or_insert((p, p));
            *lo = std::array::from_fn(|c| lo[c].min(p[c]));
            *hi = std::array::from_fn(|c| hi[c].max(p[c]));
        }
        centers.push(p);
        half_sizes.push(g.log_scale.map(f32::exp));
        let [w, x, y, z] = g.rotation;
        let q = glam::Quat::from_xyzw(x, y, z, w).normalize();
        quats.push(rerun::Quaternion::from_xyzw([q.x, q.y, q.z, q.w]));
        colors.push(rerun::Color::from_rgb(color[0], color[1], color[2]));
    }
    if config.gaussians == GaussianGlyph::Ellipsoids {
        rec.log(
            "world/map/gaussians",
            &rerun::Ellipsoids3D::from_centers_and_half_sizes(centers, half_sizes)
                .with_quaternions(quats)
                .with_colors(colors),
        )?;
    } else {
        let radii: Vec<f32> = half_sizes.iter().map(|h| h.iter().copied().fold(0.0, f32::max)).collect();
        rec.log("world/map/gaussians", &rerun::Points3D::new(centers).with_colors(colors).with_radii(radii))?;
    }
    let (box_centers, box_halves): (Vec<[f32; 3]>, Vec<[f32; 3]>) = boxes
        .values()
        .map(|(lo, hi)| ([0, 1, 2].map(|c| 0.5 * (lo[c] + hi[c])), [0, 1, 2].map(|c| 0.5 * (hi[c] - lo[c]))))
        .unzip();
    let labels: Vec<String> = boxes.keys().map(|id| format!("instance {id}")).collect();
    let box_colors: Vec<rerun::Color> = boxes
        .keys()
        .map(|&id| {
            let [r, g, b] = palette_color(id);
            rerun::Color::from_rgb(r, g, b)
        })
        .collect();
    rec.log(
        "world/map/instances",
        &rerun::Boxes3D::from_centers_and_half_sizes(box_centers, box_halves)
            .with_labels(labels)
            .with_colors(box_colors),
    )?;
    if config.render_view {
        log_rendered_view(world, rec)?;
    }
    Ok(())
}

/// The map rendered at the current camera, beside the input image.
fn log_rendered_view(world: &mut World, rec: &RecordingStream) -> anyhow::Result<()> {
    use dgsg_components::splat::{SplatCamera, Subset};
    let Some(frame) = world.resource::<CurrentFrame>().frame.as_ref() else {
        return Ok(());
    };
    let Some(world_from_camera) = frame.world_from_camera else {
        return Ok(());
    };
    let camera = SplatCamera { intrinsics: frame.intrinsics, world_from_camera };
    let options = world.resource::<dgsg_components::Config>().raster.options();
    let scene = world.resource::<dgsg_components::scene::SplatScene>();
    let renderer = world.resource::<dgsg_components::backend::SplatRenderer>();
    let out = renderer.0.render(scene, Subset::All, &camera, &options)?.images;
    let rgb: Vec<u8> = out.color_u8().into_flattened();
    rec.log("world/camera/image/render", &rerun::Image::from_rgb24(rgb, [out.width, out.height]))?;
    Ok(())
}

/// Colour of a node's box by role: Assets blue, Standalone green, Ordinary orange.
fn role_color(role: dgsg_components::graph::Role) -> rerun::Color {
    use dgsg_components::graph::Role;
    match role {
        Role::Asset => rerun::Color::from_rgb(70, 130, 230),
        Role::Standalone => rerun::Color::from_rgb(60, 180, 90),
        Role::Ordinary => rerun::Color::from_rgb(240, 150, 40),
    }
}

/// Logs the scene graph after each build: node boxes with labels and parent edges in 3D
/// (`world/graph/*`), and the hierarchy as a graph under `graph` for Rerun's graph view.
pub fn log_graph(world: &mut World, mut logged_builds: bevy_ecs::system::Local<u32>) {
    let builds = world.resource::<dgsg_systems::graph::GraphState>().builds;
    if builds == *logged_builds {
        return;
    }
    *logged_builds = builds;
    if let Err(e) = log_graph_now(world) {
        tracing::warn!("Rerun graph logging failed: {e}");
    }
}

pub fn log_graph_now(world: &mut World) -> anyhow::Result<()> {
    let Some(log) = world.get_resource::<RerunLog>().cloned() else {
        return Ok(());
    };
    let rec = &log.stream;
    set_time(rec, world.resource::<FeedStatus>(), world.resource::<CurrentFrame>().frame.as_ref());
    let doc = crate::graph::GraphDocument::from_world(world);
    let centers: Vec<[f32; 3]> = doc.nodes.iter().map(|n| n.center).collect();
    let halves: Vec<[f32; 3]> = doc.nodes.iter().map(|n| n.size.map(|s| 0.5 * s)).collect();
    let labels: Vec<String> = doc.nodes.iter().map(|n| format!("#{} {}", n.id, n.category)).collect();
    let colors: Vec<rerun::Color> = doc.nodes.iter().map(|n| role_color(n.role)).collect();
    rec.log(
        "world/graph/nodes",
        &rerun::Boxes3D::from_centers_and_half_sizes(centers, halves)
            .with_labels(labels.clone())
            .with_colors(colors.clone()),
    )?;
    let by_id: std::collections::HashMap<u32, [f32; 3]> = doc.nodes.iter().map(|n| (n.id, n.center)).collect();
    let strips: Vec<Vec<[f32; 3]>> =
        doc.nodes.iter().filter_map(|n| n.parent.and_then(|p| by_id.get(&p)).map(|&p| vec![n.center, p])).collect();
    rec.log(
        "world/graph/edges",
        &rerun::LineStrips3D::new(strips).with_colors([rerun::Color::from_rgb(200, 200, 200)]),
    )?;
    let mut ids: Vec<String> = vec!["root".into()];
    ids.extend(doc.nodes.iter().map(|n| n.id.to_string()));
    let mut node_labels = vec!["root".to_string()];
    node_labels.extend(labels);
    let mut node_colors = vec![rerun::Color::from_rgb(160, 160, 160)];
    node_colors.extend(colors);
    rec.log("graph", &rerun::GraphNodes::new(ids).with_labels(node_labels).with_colors(node_colors))?;
    let edges: Vec<(String, String)> = doc
        .nodes
        .iter()
        .map(|n| (n.parent.map_or_else(|| "root".to_string(), |p| p.to_string()), n.id.to_string()))
        .collect();
    rec.log("graph", &rerun::GraphEdges::new(edges).with_directed_edges())?;
    Ok(())
}

/// Logs the answers of the live queries the Reason stage gave this frame (a plug-in's
/// `GroundingRequest`s), each under `query-<id>`.
pub fn log_grounding_responses(
    world: &mut World,
    mut cursor: bevy_ecs::system::Local<bevy_ecs::message::MessageCursor<dgsg_systems::mind::live::GroundingResponse>>,
) {
    use dgsg_systems::mind::live::GroundingResponse;
    if world.get_resource::<RerunLog>().is_none() {
        return;
    }
    let Some(messages) = world.get_resource::<bevy_ecs::message::Messages<GroundingResponse>>() else { return };
    let responses: Vec<GroundingResponse> = cursor.read(messages).cloned().collect();
    if responses.is_empty() {
        return;
    }
    let nodes = crate::grounding::nodes_from_world(world);
    for response in responses {
        let tag = format!("query-{}", response.id);
        let result = match &response.answer {
            Ok(answer) => log_grounding(world, &tag, answer, &nodes, None),
            Err(why) => world
                .resource::<RerunLog>()
                .stream
                .log(
                    "grounding",
                    &rerun::TextLog::new(format!("{tag}: no answer: {why}")).with_level(rerun::TextLogLevel::WARN),
                )
                .map_err(anyhow::Error::from),
        };
        if let Err(e) = result {
            tracing::warn!("Rerun logging of {tag} failed: {e}");
        }
    }
}

/// Logs one grounded query under `tag`: its candidates' boxes, the answer's box, the annotated RoI view of
/// each Target candidate (`views`, or rendered from the map now when `None`), and a line of the
/// `grounding` text log. Nothing without a Rerun stream.
pub fn log_grounding(
    world: &mut World,
    tag: &str,
    answer: &dgsg_systems::mind::Answer,
    nodes: &[dgsg_systems::mind::MindNode],
    views: Option<Vec<(dgsg_systems::mind::lookatfit::RoiView, dgsg_systems::mind::roi::RoiImage)>>,
) -> anyhow::Result<()> {
    let Some(log) = world.get_resource::<RerunLog>().cloned() else { return Ok(()) };
    let rec = &log.stream;
    set_time(rec, world.resource::<FeedStatus>(), world.resource::<CurrentFrame>().frame.as_ref());
    let node = |id: u32| nodes.iter().find(|n| n.id == id);
    let (mut centers, mut halves, mut colors, mut labels) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut add = |id: u32, color: [u8; 3], role: &str| {
        if let Some(n) = node(id) {
            centers.push(n.center.to_array());
            halves.push((n.size / 2.0).to_array());
            colors.push(rerun::Color::from_rgb(color[0], color[1], color[2]));
            labels.push(format!("{role} #{id} {}", n.category));
        }
    };
    for &(id, _) in &answer.target_candidates {
        add(id, [230, 40, 40], "target");
    }
    for set in &answer.anchor_candidates {
        for &(id, _) in set {
            add(id, [40, 90, 230], "anchor");
        }
    }
    rec.log(
        format!("world/grounding/{tag}/candidates"),
        &rerun::Boxes3D::from_centers_and_half_sizes(centers, halves).with_colors(colors).with_labels(labels),
    )?;
    let half = answer.size.map(|s| s / 2.0);
    rec.log(
        format!("world/grounding/{tag}/answer"),
        &rerun::Boxes3D::from_centers_and_half_sizes([answer.center], [half])
            .with_colors([rerun::Color::from_rgb(40, 200, 60)])
            .with_labels([format!("{} → #{} {}", answer.query, answer.node, answer.category)]),
    )?;
    rec.log(
        "grounding",
        &rerun::TextLog::new(format!(
            "{tag}: {} → #{} {} ({}), score {:.2}: {}",
            answer.query, answer.node, answer.category, answer.caption, answer.score, answer.reason
        )),
    )?;
    let views = match views {
        Some(views) => Ok(views),
        None => crate::grounding::roi_images(world, nodes, answer),
    };
    match views {
        Ok(views) => {
            for (view, image) in views {
                rec.log(
                    format!("grounding/{tag}/roi/{}", view.target),
                    &rerun::Image::from_rgb24(
                        image.pixels.iter().flatten().copied().collect::<Vec<u8>>(),
                        [image.width, image.height],
                    ),
                )?;
            }
        }
        Err(e) => tracing::debug!("no RoI views for {tag}: {e:#}"),
    }
    Ok(())
}
