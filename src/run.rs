//! Replaying a recording through the frame loop: sessions in order, progress, the timing summary and
//! `run.json`.

use anyhow::Context;
use dgsg_components::frame::FeedStatus;
use dgsg_components::timing::{StageTimings, TimingSummary};
use dgsg_components::{Config, SessionMode};
use serde::Serialize;
use std::path::{Path, PathBuf};

use crate::engine::Engine;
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

pub struct RunOptions {
    pub source: PathBuf,
    pub config: Config,
    pub rerun: Option<RerunSink>,
    pub out: Option<PathBuf>,
    pub progress: bool,
    /// Write the held-out views (ground truth | render | error) as PNGs into `out/renders/`.
    pub renders: bool,
}

#[derive(Clone, Debug, Serialize)]
pub struct SessionReport {
    pub name: String,
    pub mode: SessionMode,
    pub source: String,
    pub frames: usize,
    pub skipped: usize,
    pub skip_reasons: Vec<String>,
}

/// What `run.json` holds.
#[derive(Clone, Debug, Serialize)]
pub struct RunReport {
    pub source: String,
    pub frames: usize,
    pub skipped: usize,
    pub sessions: Vec<SessionReport>,
    pub timings: TimingSummary,
    pub config_hash: String,
    pub plugins: Vec<String>,
    pub dgsg_version: &'static str,
    /// Written to `metrics.json`, not to `run.json`.
    #[serde(skip)]
    pub metrics: crate::metrics::Metrics,
}

/// Replays every session of `options.source` through `engine`, which the caller has set up (plug-ins,
/// backends). Sessions run in their recorded order, each in its own mode's schedule.
pub fn replay(engine: &mut Engine, options: &RunOptions) -> anyhow::Result<RunReport> {
    let config = engine.config().clone();
    let sessions = sources::open(&options.source, &config.source)?;
    #[cfg(feature = "rerun")]
    if let Some(sink) = &options.rerun {
        let name = options.source.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        crate::logging::install(engine, sink, &name)?;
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
    let mut reports = Vec::new();
    let scene = load_scene(&options.source)?;
    // Reconstruction, segmentation and instance metrics describe the map the mapping session built,
    // against that session's ground truth, so they are taken when it ends: a later session changes the
    // scene (and, before change detection, the map) and would be scored against the wrong truth.
    let mut session_metrics = None;
    let total: usize = sessions.iter().map(|s| s.source.len()).sum();
    let bar = progress_bar(options.progress, total);
    for session in sessions {
        let describe = session.source.describe();
        tracing::info!("session {} ({}): {describe}", session.name, session.mode.name());
        bar.set_message(session.name.clone());
        let before = engine.world.resource::<FeedStatus>().clone();
        let reader = spawn_reader(session.source, &config.source);
        engine.set_mode(session.mode);
        engine.attach_feed(reader.feed);
        let result = engine.run_feed(|_| bar.inc(1));
        // Dropping the feed first lets a reader blocked on a full channel see the hang-up and exit.
        engine.world.remove_resource::<dgsg_components::FrameFeed>();
        let _ = reader.handle.join();
        result.with_context(|| format!("session {} of {}", session.name, options.source.display()))?;
        let after = engine.world.resource::<FeedStatus>().clone();
        reports.push(SessionReport {
            name: session.name,
            mode: session.mode,
            source: describe,
            frames: after.frames - before.frames,
            skipped: after.skipped - before.skipped,
            skip_reasons: after.skip_reasons[before.skip_reasons.len()..].to_vec(),
        });
        if session_metrics.is_none() && reports.len() == 1 && reports[0].mode == SessionMode::Mapping {
            let renders = options.out.as_ref().filter(|_| options.renders).map(|o| o.join("renders"));
            let name = reports[0].name.clone();
            session_metrics = Some(crate::metrics::collect_mapping(
                engine,
                &name,
                &options.source,
                scene.as_ref(),
                renders.as_deref(),
            )?);
        }
    }
    bar.finish_and_clear();
    #[cfg(feature = "rerun")]
    crate::logging::finish(engine)?;
    let mut report = RunReport {
        source: options.source.display().to_string(),
        frames: reports.iter().map(|r| r.frames).sum(),
        skipped: reports.iter().map(|r| r.skipped).sum(),
        sessions: reports,
        timings: engine.world.resource::<StageTimings>().summary(),
        config_hash: config.hash_hex(),
        plugins: engine.plugins().to_vec(),
        dgsg_version: env!("CARGO_PKG_VERSION"),
        metrics: Default::default(),
    };
    let mut metrics = session_metrics.unwrap_or_default();
    metrics.extend(crate::metrics::collect_run(engine, &report));
    report.metrics = metrics;
    if let Some(out) = &options.out {
        write_run_json(out, &report)?;
        crate::graph::GraphDocument::from_world(&mut engine.world).write(&out.join(crate::graph::GRAPH_FILE))?;
        crate::metrics::write(out, &report.metrics)
            .with_context(|| format!("writing {}", out.join("metrics.json").display()))?;
    }
    Ok(report)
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
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let scene = serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    Ok(Some(scene))
}

pub fn write_run_json(out: &Path, report: &RunReport) -> anyhow::Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating output folder {}", out.display()))?;
    let path = out.join("run.json");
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
