//! Replaying a recording through the frame loop: sessions in order, progress, the timing summary and
//! `run.json`.

use anyhow::Context;
use dgsg_components::SessionMode;
use dgsg_components::frame::FeedStatus;
use dgsg_components::timing::{StageTimings, TimingSummary};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use crate::engine::{Engine, FeedEnd};
use crate::outputs::RunOutputs;
use crate::sources::{self, spawn_reader};

/// Where the Log stage sends its recording.
#[derive(Clone, Debug, PartialEq)]
pub enum RerunSink {
    /// `save:FILE.rrd`
    Save(PathBuf),
    /// `spawn`: start a viewer.
    Spawn,
    /// `connect` or `connect:URL`: a running viewer or server.
    Connect(Option<String>),
}

impl std::str::FromStr for RerunSink {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if let Some(path) = s.strip_prefix("save:") {
            if path.is_empty() {
                return Err("`save:` needs a file, as in save:out/run.rrd".into());
            }
            return Ok(RerunSink::Save(PathBuf::from(path)));
        }
        match s {
            "spawn" => Ok(RerunSink::Spawn),
            "connect" => Ok(RerunSink::Connect(None)),
            _ => match s.strip_prefix("connect:") {
                Some(url) if !url.is_empty() => Ok(RerunSink::Connect(Some(url.to_string()))),
                _ => Err(format!("unknown Rerun sink `{s}`: expected save:FILE.rrd, spawn, connect or connect:URL")),
            },
        }
    }
}

/// What `dgsg run` replays and where its outputs go. The configuration is the engine's
/// ([`Engine::config`]): one source of truth.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    pub source: PathBuf,
    pub rerun: Option<RerunSink>,
    /// The output folder: run.json, metrics.json, graph.json (and renders/), written as one unit.
    pub out: Option<PathBuf>,
    pub progress: bool,
    /// Write the held-out views (ground truth | render | error) as PNGs into `out/renders/` (a revisit's into
    /// `out/renders/<session>/`).
    pub renders: bool,
    /// Set (by a Ctrl-C handler, say) to stop after the current frame and write what was computed.
    pub stop: Option<Arc<AtomicBool>>,
    /// Save the map into this map folder when the replay ends (`crate::map`).
    pub map: Option<PathBuf>,
    /// Replay only the sessions of this mode (`dgsg map`: mapping, `dgsg update`: revisits).
    pub only_mode: Option<SessionMode>,
    /// Replay only the sessions of these names, as `source.sessions` would (empty: the configuration's).
    pub only_sessions: Vec<String>,
}

impl RunOptions {
    /// Replays `source` with no outputs, no Rerun and no progress bar.
    pub fn new(source: impl Into<PathBuf>) -> Self {
        Self { source: source.into(), ..Default::default() }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct SessionReport {
    pub name: String,
    pub mode: SessionMode,
    pub source: String,
    pub frames: usize,
    pub skipped: usize,
    pub skip_reasons: Vec<String>,
    /// Whether the session's feed ran to its end.
    pub complete: bool,
}

/// What `run.json` holds.
#[derive(Clone, Debug, Serialize)]
pub struct RunReport {
    pub format: &'static str,
    pub version: u32,
    pub source: String,
    /// Every session ran to its end. When not, `error` says why, and the other outputs hold what was
    /// computed up to there.
    pub complete: bool,
    pub error: Option<String>,
    pub frames: usize,
    pub skipped: usize,
    pub sessions: Vec<SessionReport>,
    pub timings: TimingSummary,
    pub config_hash: String,
    pub plugins: Vec<String>,
    pub dgsg_version: &'static str,
    /// Where the Rerun recording was saved, when it was.
    pub recording: Option<String>,
    /// Renders that failed, by the stage that asked (each went on without that render, with a warning).
    pub render_failures: std::collections::BTreeMap<String, u64>,
    /// Milliseconds per perceived frame in each model of the perception backend (the ONNX models), within
    /// the Perceive stage's time; absent for a backend without models.
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub perception_ms: std::collections::BTreeMap<String, f64>,
    /// The rasterizer backend every stage rendered with ("cpu", or "gpu (ADAPTER)").
    pub renderer: String,
    /// Written to `metrics.json`, not to `run.json`.
    #[serde(skip)]
    pub metrics: crate::metrics::Metrics,
    /// Each session's scored queries, written to `grounding.json`, not to `run.json`.
    #[serde(skip)]
    pub grounding: Vec<crate::grounding::SessionGrounding>,
}

/// Each perception model's mean time per perceived frame, in milliseconds.
fn perception_ms(engine: &Engine) -> std::collections::BTreeMap<String, f64> {
    let Some(backend) = engine.world.get_resource::<dgsg_components::backend::PerceptionBackend>() else {
        return Default::default();
    };
    match backend.0.model_times() {
        Some((frames, models)) if frames > 0 => {
            models.into_iter().map(|(name, seconds)| (name, seconds * 1e3 / frames as f64)).collect()
        }
        _ => Default::default(),
    }
}

/// `run.json`'s version.
pub const RUN_VERSION: u32 = 1;

/// A run that stopped before its end (a source error, an interrupt). Its outputs were written, marked
/// incomplete; `report` is what they hold.
#[derive(Debug, thiserror::Error)]
#[error("{error}")]
pub struct IncompleteRun {
    pub error: String,
    pub report: Box<RunReport>,
    /// Whether the run was stopped on request (`RunOptions::stop`) rather than by an error.
    pub interrupted: bool,
}

/// Why a replay stopped early.
enum Stop {
    Failed(String),
    Interrupted,
}

impl Stop {
    fn message(&self) -> String {
        match self {
            Stop::Failed(e) => e.clone(),
            Stop::Interrupted => "interrupted: stopped on request before the end of the recording".into(),
        }
    }
}

/// Replays every session of `options.source` through `engine`, which the caller has set up (plug-ins,
/// backends). Sessions run in their recorded order, each in its own mode's schedule.
///
/// Bad input is refused before the replay (the source, the output folder, the recording path). A source
/// error or a stop request mid-run ends the replay; what was computed up to there is still written, marked
/// incomplete in run.json, and the call returns an [`IncompleteRun`] error.
/// Feeds one session's frames to `engine` in `mode` until they end or `stop` is set, reading them on a
/// worker thread (see `sources::spawn_reader`).
pub fn replay_session(
    engine: &mut Engine,
    source: Box<dyn sources::FrameSource>,
    mode: SessionMode,
    config: &dgsg_components::config::SourceConfig,
    stop: &AtomicBool,
    on_frame: impl FnMut(&Engine),
) -> Result<FeedEnd, crate::engine::EngineError> {
    let reader = spawn_reader(source, config);
    engine.set_mode(mode);
    engine.attach_feed(reader.feed);
    let result = engine.run_feed_until(stop, on_frame);
    // Dropping the feed first lets a reader blocked on a full channel see the hang-up and exit.
    engine.world.remove_resource::<dgsg_components::FrameFeed>();
    let _ = reader.handle.join();
    result
}

pub fn replay(engine: &mut Engine, options: &RunOptions) -> anyhow::Result<RunReport> {
    let config = engine.config().clone();
    // `only_sessions` stands for `source.sessions` in this replay alone: a saved map's configuration must
    // not keep one command's choice of sessions.
    let mut source_config = config.source.clone();
    if !options.only_sessions.is_empty() {
        source_config.sessions = options.only_sessions.clone();
    }
    let mut sessions = sources::open(&options.source, &source_config)?;
    if let Some(mode) = options.only_mode {
        sessions.retain(|s| s.mode == mode);
    }
    if sessions.is_empty() {
        anyhow::bail!(
            "{}: no {}session to replay",
            options.source.display(),
            options.only_mode.map_or(String::new(), |m| format!("{} ", m.name()))
        );
    }
    if let Some(map) = &options.map {
        crate::map::check_map_target(map)?;
    }
    if options.renders && options.out.is_none() {
        anyhow::bail!("--renders writes into the output folder: give --out DIR too");
    }
    let outputs = options.out.as_deref().map(RunOutputs::prepare).transpose()?;
    let recording = match &options.rerun {
        Some(RerunSink::Save(path)) => Some(recording_path(path, outputs.as_ref())?),
        _ => None,
    };
    #[cfg(feature = "rerun")]
    if let Some(sink) = &options.rerun {
        let name = options.source.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        crate::logging::install(engine, sink, &name, recording.as_deref())?;
    }
    #[cfg(not(feature = "rerun"))]
    if options.rerun.is_some() {
        anyhow::bail!("this dgsg was built without the `rerun` feature; rebuild with default features to log to Rerun");
    }
    engine.finalize()?;
    if !engine.world.contains_resource::<dgsg_components::backend::PerceptionBackend>()
        && !engine.is_replaced("perceive")
    {
        tracing::warn!(
            "no perception backend for {}: mapping without observations gives an uninstanced Gaussian map",
            options.source.display()
        );
    }
    let scene = load_scene(&options.source)?;
    let queries = match crate::grounding::load_queries(&options.source) {
        Ok(q) => q,
        Err(e) => {
            tracing::warn!("grounding metrics skipped: {e:#}");
            Vec::new()
        }
    };
    let renders = outputs.as_ref().filter(|_| options.renders).map(|o| o.dir().join(crate::outputs::RENDERS_DIR));

    let mut reports = Vec::new();
    // Reconstruction, segmentation and instance metrics describe the map the mapping session built,
    // against that session's ground truth, so they are taken when it ends: a later session changes the
    // scene (and, before change detection, the map) and would be scored against the wrong truth.
    let mut session_metrics = None;
    // Each finished session's node → object match, and the revisits' change scores.
    let mut matches: Vec<crate::dynamic::SessionMatch> = Vec::new();
    let mut dynamic = crate::dynamic::DynamicScores::default();
    let mut revisit_metrics = crate::metrics::Metrics::default();
    let mut grounding_metrics = crate::metrics::Metrics::default();
    let mut grounding_records: Vec<crate::grounding::SessionGrounding> = Vec::new();
    // All sessions' queries pooled: the scenario's `queries.json` as one set (`grounding_all.*`).
    let mut grounding_total = crate::grounding::GroundingScores::default();
    // A map loaded from a map folder: its last session's node → object match is the baseline of the first
    // revisit here, as the match taken at that session's end is in a replay of the whole recording.
    engine.world.init_resource::<crate::map::MapHistory>();
    if let Some(scene) = scene.as_ref()
        && let Some(last) = engine.world.resource::<crate::map::MapHistory>().sessions.last().map(|s| s.name.clone())
        && let Some(cloud) = crate::metrics::load_cloud_logged(Some(scene), &last, &options.source)
    {
        matches.push(crate::dynamic::session_match(&mut engine.world, &cloud, &last));
    }
    let mut stop = None;
    let never = AtomicBool::new(false);
    let stop_flag = options.stop.as_deref().unwrap_or(&never);
    let total: usize = sessions.iter().map(|s| s.source.len()).sum();
    let bar = progress_bar(options.progress, total);
    for session in sessions {
        let describe = session.source.describe();
        tracing::info!("session {} ({}): {describe}", session.name, session.mode.name());
        bar.set_message(session.name.clone());
        let before = engine.world.resource::<FeedStatus>().clone();
        let result = replay_session(engine, session.source, session.mode, &config.source, stop_flag, |_| bar.inc(1));
        let after = engine.world.resource::<FeedStatus>().clone();
        let ended = matches!(result, Ok(FeedEnd::Ended));
        engine.world.resource_mut::<crate::map::MapHistory>().sessions.push(crate::map::SessionRecord {
            name: session.name.clone(),
            mode: session.mode,
            source: options.source.display().to_string(),
            frames: after.frames - before.frames,
            complete: ended,
            origin: None,
        });
        reports.push(SessionReport {
            name: session.name.clone(),
            mode: session.mode,
            source: describe,
            frames: after.frames - before.frames,
            skipped: after.skipped - before.skipped,
            skip_reasons: after.skip_reasons[before.skip_reasons.len()..].to_vec(),
            complete: ended,
        });
        match result {
            Ok(FeedEnd::Ended) => {}
            Ok(FeedEnd::Stopped) => stop = Some(Stop::Interrupted),
            Err(e) => {
                stop = Some(Stop::Failed(format!("session {} of {}: {e}", session.name, options.source.display())))
            }
        }
        // The mapping metrics are taken when the mapping session ends, or, when it stops early, of what
        // it mapped.
        // The session's labelled cloud, read once for the mapping metrics and the change metrics.
        let mapping_metrics_due =
            session_metrics.is_none() && reports.len() == 1 && reports[0].mode == SessionMode::Mapping;
        let cloud = (mapping_metrics_due || ended)
            .then(|| crate::metrics::load_cloud_logged(scene.as_ref(), &session.name, &options.source))
            .flatten();
        if mapping_metrics_due {
            match crate::metrics::collect_mapping_with(
                engine,
                &session.name,
                scene.as_ref(),
                cloud.as_ref(),
                renders.as_deref(),
            ) {
                Ok(m) => session_metrics = Some(m),
                Err(e) => stop = stop.or(Some(Stop::Failed(format!("mapping metrics: {e:#}")))),
            }
        }
        // Grounding: the session's queries on the map as the session left it (the mapping session's when its
        // metrics are taken, a revisit's when it ends).
        if let Some(scene) = scene.as_ref()
            && (mapping_metrics_due || (session.mode == SessionMode::Revisit && ended))
            && let Some(scores) = crate::grounding::collect(&mut engine.world, scene, &queries, &session.name)
        {
            let prefix = if session.mode == SessionMode::Revisit {
                format!("revisit.{}.grounding", session.name)
            } else {
                "grounding".to_string()
            };
            scores.write(&mut grounding_metrics, &prefix);
            grounding_total.merge(&scores);
            grounding_records
                .push(crate::grounding::SessionGrounding { session: session.name.clone(), queries: scores.records });
        }
        // The revisit's ground-truth changes (none for a layout without them), for its metrics.
        let changes = if session.mode == SessionMode::Revisit && ended {
            crate::dynamic::session_changes(&options.source, &session.name)
        } else {
            Vec::new()
        };
        if session.mode == SessionMode::Revisit && ended {
            match crate::metrics::collect_revisit(
                engine,
                &session.name,
                scene.as_ref(),
                cloud.as_ref(),
                &changes,
                renders.as_deref(),
            ) {
                Ok(m) => revisit_metrics.extend(m),
                Err(e) => stop = stop.or(Some(Stop::Failed(format!("session {} metrics: {e:#}", session.name)))),
            }
            // What this session's Refine did (none when nothing changed), beside its metrics.
            let refined = engine.world.get_resource::<dgsg_systems::change::local_refine::RevisitRefinement>();
            if let Some(r) = refined.and_then(|r| r.last.as_ref()).filter(|r| r.session == after.session()) {
                let prefix = format!("revisit.{}.refine", session.name);
                revisit_metrics.set(&format!("{prefix}.keyframes"), r.keyframes);
                revisit_metrics.set(&format!("{prefix}.free_gaussians"), r.free_gaussians);
                revisit_metrics.set(&format!("{prefix}.split_children"), r.split_children);
                revisit_metrics.set(&format!("{prefix}.iterations"), r.iterations);
                revisit_metrics.set(&format!("{prefix}.time_s"), r.seconds);
            }
        }
        if let (Some(scene), Some(cloud)) = (scene.as_ref().filter(|_| ended), cloud.as_ref()) {
            let now = crate::dynamic::session_match(&mut engine.world, cloud, &session.name);
            if session.mode == SessionMode::Revisit
                && let Some(before) = matches.last()
            {
                let scores = crate::dynamic::score_revisit(scene, before, &now, &changes);
                scores.write(&mut revisit_metrics, &format!("revisit.{}.dynamic", session.name));
                dynamic.add(&scores);
            }
            matches.push(now);
        }
        if stop.is_some() {
            break;
        }
    }
    bar.finish_and_clear();
    if let Some(stop) = &stop {
        tracing::warn!("the run stopped early ({}); writing what was computed, marked incomplete", stop.message());
    }
    let mut report = RunReport {
        format: crate::outputs::RUN_FORMAT,
        version: RUN_VERSION,
        source: options.source.display().to_string(),
        complete: stop.is_none(),
        error: stop.as_ref().map(Stop::message),
        frames: reports.iter().map(|r| r.frames).sum(),
        skipped: reports.iter().map(|r| r.skipped).sum(),
        sessions: reports,
        timings: engine.world.resource::<StageTimings>().summary(),
        config_hash: config.hash_hex(),
        plugins: engine.plugins().to_vec(),
        dgsg_version: env!("CARGO_PKG_VERSION"),
        recording: None,
        render_failures: engine
            .world
            .get_resource::<dgsg_components::backend::RenderFailures>()
            .map(|f| f.by_stage.clone())
            .unwrap_or_default(),
        perception_ms: perception_ms(engine),
        renderer: crate::render::renderer_name(engine),
        metrics: Default::default(),
        grounding: grounding_records,
    };
    let mut metrics = session_metrics.unwrap_or_default();
    if dynamic.total() > 0 || dynamic.unmapped > 0 {
        dynamic.write(&mut metrics, "dynamic");
    }
    metrics.extend(revisit_metrics);
    if report.grounding.len() > 1 {
        grounding_total.write(&mut grounding_metrics, "grounding_all");
    }
    metrics.extend(grounding_metrics);
    metrics.extend(crate::metrics::collect_run(engine, &report));
    if dynamic.total() > 0 {
        // The update: DetectChange in every revisit frame, then Refine and the graph's sync when each
        // session ended, over the ground truth's changes.
        let t = &report.timings;
        let per_frame = |name: &str| t.stages.iter().find(|s| s.stage == name).map_or(0.0, |s| s.total_s);
        let at_end = |name: &str| t.session_end.iter().find(|s| s.stage == name).map_or(0.0, |s| s.total_s);
        let update = per_frame("detect_change") + at_end("refine") + at_end("graph");
        metrics.set("dynamic.update_s", update);
        metrics.set("dynamic.update_s_per_change", update / dynamic.total() as f64);
    }
    // The map: saved into its folder, or measured as the folder it would be.
    if let Some(map) = options.map.as_ref().filter(|_| !matches!(stop, Some(Stop::Failed(_)))) {
        let saved = crate::map::save(&mut engine.world, map)?;
        tracing::info!("saved the map as {} in {} ({:.2} s)", saved.generation, map.display(), saved.seconds);
        metrics.set("map.bytes", saved.bytes());
        for (part, bytes) in &saved.bytes_by_part {
            metrics.set(&format!("map.part_bytes.{part}"), *bytes);
        }
        metrics.set("map.save_s", saved.seconds);
    } else if let Ok((bytes, parts)) = crate::map::snapshot_bytes(&mut engine.world) {
        metrics.set("map.bytes", bytes);
        for (part, bytes) in &parts {
            metrics.set(&format!("map.part_bytes.{part}"), *bytes);
        }
    }
    report.metrics = metrics;
    // An interrupt is a deliberate stop: its recording replaces an earlier one, as a finished run's does.
    // After an error the earlier recording stays and this one is kept beside it.
    let recording_whole = !matches!(stop, Some(Stop::Failed(_)));
    report.recording = recording.as_ref().map(|r| {
        let shown = outputs.as_ref().and_then(|o| unstaged(o, r)).unwrap_or_else(|| r.clone());
        let shown = if recording_whole { shown } else { crate::outputs::incomplete_recording_path(&shown) };
        shown.display().to_string()
    });
    if let Some(outputs) = &outputs {
        write_outputs(engine, outputs.dir(), &report)?;
    }
    // The outputs first, then the recording: a viewer that does not take the stream must not cost them.
    // A recording saved inside the output folder is part of the unit, so it is closed before the swap.
    let recording_inside = recording.as_ref().is_some_and(|r| outputs.as_ref().is_some_and(|o| r.starts_with(o.dir())));
    if recording_inside {
        finish_logging(engine, recording_whole)?;
    }
    if let Some(outputs) = outputs {
        outputs.commit()?;
    }
    if !recording_inside {
        finish_logging(engine, recording_whole)?;
    }
    match stop {
        None => Ok(report),
        Some(stop) => {
            let interrupted = matches!(stop, Stop::Interrupted);
            Err(IncompleteRun { error: stop.message(), report: Box::new(report), interrupted }.into())
        }
    }
}

#[cfg_attr(not(feature = "rerun"), allow(unused_variables))]
fn finish_logging(engine: &mut Engine, whole: bool) -> anyhow::Result<()> {
    #[cfg(feature = "rerun")]
    crate::logging::finish(engine, whole)?;
    Ok(())
}

/// Where a `save:` recording is written: inside the output folder it goes into the staged unit (and must
/// not take the name of another output), elsewhere where the user said.
fn recording_path(path: &Path, outputs: Option<&RunOutputs>) -> anyhow::Result<PathBuf> {
    let Some(outputs) = outputs else { return Ok(path.to_path_buf()) };
    let Some(staged) = outputs.staged_path(path) else { return Ok(path.to_path_buf()) };
    let inside = staged.strip_prefix(outputs.dir()).unwrap_or(&staged);
    let clashes = inside.components().next().is_some_and(|first| {
        crate::outputs::RUN_ENTRIES.iter().any(|entry| first.as_os_str() == std::ffi::OsStr::new(entry))
    });
    if clashes {
        anyhow::bail!(
            "--rerun save:{} would overwrite the run output {} in --out {}; save the recording under another name",
            path.display(),
            inside.display(),
            outputs.target().display()
        );
    }
    Ok(staged)
}

/// A staged path as it will be named once the outputs are committed.
fn unstaged(outputs: &RunOutputs, path: &Path) -> Option<PathBuf> {
    path.strip_prefix(outputs.dir()).ok().map(|inside| outputs.target().join(inside))
}

/// run.json, graph.json, instances.json, metrics.json, (with queries) grounding.json and (after a revisit)
/// reloc.json and changes.json into `dir`.
fn write_outputs(engine: &mut Engine, dir: &Path, report: &RunReport) -> anyhow::Result<()> {
    write_run_json(dir, report)?;
    let graph = crate::graph::GraphDocument::from_world(&mut engine.world);
    graph.write(&dir.join(crate::graph::GRAPH_FILE))?;
    let instances = crate::grounding::InstancesDocument::from_world(&mut engine.world, &graph);
    let path = dir.join(crate::grounding::INSTANCES_FILE);
    crate::atomic::write_json_atomic(&path, &instances).with_context(|| format!("writing {}", path.display()))?;
    if let Some(reloc) = engine.world.get_resource::<dgsg_components::reloc::Relocalization>()
        && !reloc.records.is_empty()
    {
        let path = dir.join(crate::outputs::RELOC_FILE);
        let document = crate::metrics::reloc_document(&reloc.records);
        crate::atomic::write_json_atomic(&path, &document).with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(log) = engine.world.get_resource::<dgsg_components::change::ChangeLog>()
        && (!log.records.is_empty() || !log.checks.is_empty())
    {
        let path = dir.join(crate::outputs::CHANGES_FILE);
        let document = ChangesDocument {
            format: "dgsg-changes",
            changes: &log.records,
            checks: log.checks.iter().map(|(instance, check)| InstanceCheck { instance: *instance, check }).collect(),
        };
        crate::atomic::write_json_atomic(&path, &document).with_context(|| format!("writing {}", path.display()))?;
    }
    if !report.grounding.is_empty() {
        let path = dir.join(crate::grounding::GROUNDING_FILE);
        let document = crate::grounding::GroundingDocument::new(report.grounding.clone());
        crate::atomic::write_json_atomic(&path, &document).with_context(|| format!("writing {}", path.display()))?;
    }
    crate::metrics::write(dir, &report.metrics)
        .with_context(|| format!("writing {}", dir.join(crate::outputs::METRICS_FILE).display()))
}

/// `changes.json`.
#[derive(serde::Serialize)]
struct ChangesDocument<'a> {
    format: &'static str,
    changes: &'a [dgsg_components::change::ChangeRecord],
    checks: Vec<InstanceCheck<'a>>,
}

#[derive(serde::Serialize)]
struct InstanceCheck<'a> {
    instance: u32,
    #[serde(flatten)]
    check: &'a dgsg_components::change::ConsistencyCheck,
}

/// The ground truth of a native sequence, when it has one.
pub fn load_scene(source: &Path) -> anyhow::Result<Option<crate::sequence::SceneGroundTruth>> {
    if !source.join(crate::sequence::MANIFEST).is_file() {
        return Ok(None);
    }
    let manifest = crate::sources::native::read_manifest(source)?;
    let Some(scene) = manifest.scene else {
        return Ok(None);
    };
    let path = source.join(scene);
    let text = dgsg_components::textfile::read_text_file(&path, dgsg_components::textfile::MAX_DOCUMENT_BYTES)
        .with_context(|| format!("reading {}", path.display()))?;
    let scene = serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    Ok(Some(scene))
}

pub fn write_run_json(out: &Path, report: &RunReport) -> anyhow::Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating output folder {}", out.display()))?;
    let path = out.join(crate::outputs::RUN_FILE);
    crate::atomic::write_json_atomic(&path, report).with_context(|| format!("writing {}", path.display()))
}

/// The frame progress bar of `dgsg run` and `dgsg scenario generate` (hidden when not `enabled`).
pub(crate) fn progress_bar(enabled: bool, total: usize) -> indicatif::ProgressBar {
    if !enabled {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(total as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} {msg:>10} [{bar:40}] {pos}/{len} frames {per_sec} eta {eta}",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    bar
}
