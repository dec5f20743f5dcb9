//! The `dgsg` command line.

use anyhow::Context;
use clap::{Parser, Subcommand};
use dgsg::engine::Engine;
use dgsg::run::{IncompleteRun, RerunSink, RunOptions, replay};
use dgsg_components::Config;
use dgsg_components::config::PerceptionKind;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

#[derive(Parser)]
#[command(name = "dgsg", version, about = "Dynamic 3D Gaussian scene graphs from RGB-D streams (DGSG-Mind)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Replay a recording through the frame loop and print per-stage timings.
    Run {
        /// A dgsg sequence folder, a scenario file (.toml, generated once into the cache), a Replica (NICE-SLAM
        /// layout) folder, a ScanNet export or a TUM RGB-D folder.
        source: PathBuf,
        #[command(flatten)]
        replay: ReplayArgs,
        /// The paper's ablation: association without the rendered-mask IoU term (λ2 = 0).
        #[arg(long)]
        ablate_mask_iou: bool,
        /// With --out: write the held-out views (ground truth | render | error ×4) to OUT/renders/ (a
        /// revisit's, after its update, to OUT/renders/<session>/).
        #[arg(long)]
        renders: bool,
        /// Save the map into this map folder at the end (a new generation when it holds one).
        #[arg(long)]
        map: Option<PathBuf>,
    },
    /// The mapping session(s) of a recording, then save the map (continues the map when DIR holds one).
    Map {
        /// A recording, as for `dgsg run`; only its mapping sessions are replayed.
        recording: PathBuf,
        /// The map folder.
        #[arg(long)]
        map: PathBuf,
        #[command(flatten)]
        replay: ReplayArgs,
    },
    /// Apply a revisit to a saved map (relocalization, change detection, refinement), then save a new generation.
    Update {
        /// The map folder.
        map: PathBuf,
        /// A recording with revisit sessions (a dgsg sequence or scenario).
        recording: PathBuf,
        /// Only this revisit session (default: every revisit session of the recording, in order).
        #[arg(long)]
        session: Vec<String>,
        #[command(flatten)]
        replay: ReplayArgs,
    },
    /// Render a saved map from a pose or from one of its views.
    Render {
        /// The map folder.
        map: PathBuf,
        /// A file holding a camera-to-world pose: 16 numbers (a row-major 4×4) or 7 (tx ty tz qx qy qz qw, a
        /// line of poses.txt without its index and timestamp), OpenCV camera.
        #[arg(long, value_name = "FILE")]
        pose: Option<PathBuf>,
        /// The pose and camera of this frame of the map's keyframes or archived views.
        #[arg(long)]
        frame: Option<usize>,
        /// With --frame: the session (its ordinal in the map, 0 the first; default: the latest that has the frame).
        #[arg(long)]
        session: Option<u32>,
        /// The camera as `W,H,FX,FY,CX,CY` (default: the map's first view's).
        #[arg(long)]
        intrinsics: Option<String>,
        /// The PNG to write.
        #[arg(short = 'o', long = "out")]
        out: PathBuf,
    },
    /// Write a saved map's Gaussians as a 3DGS PLY (INRIA layout + instance_id).
    Export {
        map: PathBuf,
        #[arg(long)]
        ply: PathBuf,
    },
    /// Make an (uninstanced) map from another tool's 3DGS PLY.
    Import {
        ply: PathBuf,
        /// The new map folder (absent or empty).
        #[arg(long)]
        map: PathBuf,
    },
    /// Print the scene graph of a run (its graph.json) as an indented tree.
    Graph {
        /// A run folder (`dgsg run ... --out DIR`) or a graph.json.
        run: PathBuf,
        /// Print the JSON instead of the tree.
        #[arg(long)]
        json: bool,
    },
    /// Answer a language query on a run's or a map's scene graph (its graph.json and instances.json).
    Query {
        /// A run folder (`dgsg run ... --out DIR`) or a map folder.
        run: PathBuf,
        /// The query, e.g. "the mug on the coffee table".
        query: Option<String>,
        /// A file of queries, one per line (or a scenario's queries.json), answered in turn.
        #[arg(long)]
        queries: Option<PathBuf>,
        /// Print the answers as JSON.
        #[arg(long)]
        json: bool,
        /// Let the VLM of the configuration's `[vlm]` choose among the candidates, shown `text` (the graph
        /// and the candidates), `bestview` (each Target candidate rendered at its best view) or `roi`
        /// (Algorithm S1's views); the last two render the map's Gaussians, so they need a map folder.
        /// Without it the offline reasoner answers.
        #[arg(long, value_name = "INPUTS")]
        vlm_inputs: Option<String>,
        /// Write each answer's annotated RoI views (Target candidates in red, Anchors in blue) as PNGs into
        /// this folder (a map folder only: they are rendered from its Gaussians).
        #[arg(long)]
        views: Option<PathBuf>,
        /// Who reads the query into Target and Anchor phrases: `offline` (the built-in parser) or `vlm`
        /// (the paper's parse prompt to the configuration's `[vlm]`; the offline parse when it fails).
        /// Without it, the configuration's `mind.parser` (offline by default).
        #[arg(long, value_name = "PARSER")]
        parser: Option<String>,
        /// The configuration whose `[vlm]` the VLM parser and reasoner use; its `[mind]` chooses them when
        /// the flags do not (its reasoner is then shown text).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Benchmarks of what no criterion bench can set up (a saved map of a committed scenario).
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// ONNX models: `dgsg models check` loads each configured model and checks it against its contract.
    Models {
        #[command(subcommand)]
        command: ModelsCommand,
    },
    /// Print the effective configuration as TOML.
    Config {
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Synthetic scenarios (scenarios/*.toml).
    Scenario {
        #[command(subcommand)]
        command: ScenarioCommand,
    },
}

/// What every replaying command takes (`run`, `map`, `update`).
#[derive(clap::Args)]
struct ReplayArgs {
    /// TOML file overriding parameters (see `dgsg config`); on a saved map, by default the map's own.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Log to Rerun: save:FILE.rrd, spawn, connect or connect:URL.
    #[arg(long)]
    rerun: Option<RerunSink>,
    /// Write the run's outputs (run.json, metrics.json, graph.json, …) into this folder.
    #[arg(long)]
    out: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// The rasterizer every stage renders with: cpu, gpu (any Vulkan adapter, lavapipe included) or auto (a
    /// hardware GPU when there is one, else the CPU); overrides `[render] backend`.
    #[arg(long, value_name = "cpu|gpu|auto")]
    backend: Option<dgsg::components::config::RenderBackendKind>,
}

impl ReplayArgs {
    /// The flags that override the configuration.
    fn apply(&self, config: &mut Config) {
        if let Some(backend) = self.backend {
            config.render.backend = backend;
        }
    }

    /// The replay of `source` these arguments ask for, stopped cleanly by Ctrl-C.
    fn options(&self, source: PathBuf) -> RunOptions {
        RunOptions {
            source,
            rerun: self.rerun.clone(),
            out: self.out.clone(),
            progress: !self.quiet,
            stop: Some(stop_on_interrupt()),
            ..Default::default()
        }
    }
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Load a map folder and save it into a scratch folder, `--repeat` times each; print the times and the
    /// size of each part.
    Map {
        map: PathBuf,
        #[arg(long, default_value_t = 5)]
        repeat: u32,
    },
    /// Relocalize a recording's revisit frames against a saved map (Ingest and Relocalize alone, the map
    /// frozen), `--repeat` times; print the time per frame (the fastest repeat of each), split into the
    /// coarse pose, the geometric alignment and the masked refinement, and the errors reached.
    Reloc {
        map: PathBuf,
        /// A recording with revisit sessions (a dgsg sequence or scenario).
        recording: PathBuf,
        /// Only this revisit session (default: every revisit session of the recording).
        #[arg(long)]
        session: Vec<String>,
        #[arg(long, default_value_t = 3)]
        repeat: u32,
        /// A TOML file whose parameters replace the map's own (as `dgsg update --config`): to time a variant
        /// of `[reloc]` on the same frozen map.
        #[arg(long)]
        config: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum ModelsCommand {
    /// Load each model the configuration names ([perception.onnx], reloc.onnx.model), print its input and
    /// output tensors, check them against the contracts of docs/MODELS.md, and time one frame through the
    /// perception models.
    Check {
        /// The configuration that names the models.
        #[arg(long)]
        config: PathBuf,
        /// A colour image (PNG or JPEG) to time; default a 640×480 test pattern.
        #[arg(long)]
        frame: Option<PathBuf>,
        /// Runs of the frame (the median is printed).
        #[arg(long, default_value_t = 3)]
        repeat: usize,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum ScenarioCommand {
    /// Render a scenario file into a dgsg sequence folder with full ground truth.
    Generate {
        /// The scenario file (TOML).
        file: PathBuf,
        /// Output folder; an existing dgsg sequence there is replaced.
        #[arg(short = 'o', long = "out")]
        out: PathBuf,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
}

fn load_config(path: Option<&PathBuf>) -> anyhow::Result<Config> {
    Ok(match path {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    })
}

/// Exit status of a run stopped by Ctrl-C or SIGTERM (128 + SIGINT, the shell's convention).
const EXIT_INTERRUPTED: u8 = 130;

/// Keeps freed blocks of a few megabytes in the heap for reuse. glibc serves a block over its mmap threshold
/// (dynamic, from 128 KiB) with a fresh mapping and unmaps it on free, and gives the top of the heap back to
/// the kernel past its trim threshold; an optimization step allocates and frees several such buffers (the
/// per-Gaussian gradients, the loss's images), so each step paid again for page faults and for the kernel
/// clearing the pages. The most glibc allows for the mmap threshold (32 MiB) and a 1 GiB trim threshold
/// keep them; what is larger is rare (the rasterizer's workspaces are pooled). Measured: a revisit's
/// Refine on the living room, 14.2 → 11.6 s (docs/BENCHMARKS.md).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn keep_freed_memory() {
    // SAFETY: mallopt only sets allocator parameters; called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn keep_freed_memory() {}

fn main() -> std::process::ExitCode {
    keep_freed_memory();
    // Vulkan drivers probe the Wayland display while wgpu lists adapters, and without XDG_RUNTIME_DIR
    // libwayland prints "error: XDG_RUNTIME_DIR is invalid or not set" on every run of a headless machine,
    // for a display dgsg never uses. A private empty folder makes the probe fail quietly.
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        // SAFETY: getuid has no preconditions.
        let quiet = std::env::temp_dir().join(format!("dgsg-runtime-{}", unsafe { libc::getuid() }));
        if std::fs::create_dir_all(&quiet).is_ok() {
            // SAFETY: at the start of main, before any thread is started.
            unsafe { std::env::set_var("XDG_RUNTIME_DIR", &quiet) };
        }
    }
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match run_cli(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            match e.downcast_ref::<IncompleteRun>() {
                Some(incomplete) if incomplete.interrupted => std::process::ExitCode::from(EXIT_INTERRUPTED),
                _ => std::process::ExitCode::FAILURE,
            }
        }
    }
}

/// A flag that the first Ctrl-C (or SIGTERM) sets, so the run ends after its current frame and writes
/// what it computed; a second one ends the process at once.
fn stop_on_interrupt() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let installed = ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::SeqCst) {
            eprintln!("interrupted again: stopping now, the outputs of this run are not written");
            std::process::exit(i32::from(EXIT_INTERRUPTED));
        }
        eprintln!(
            "interrupted: finishing the current frame, then writing what was computed (interrupt again to stop now)"
        );
    });
    if let Err(e) = installed {
        tracing::warn!("Ctrl-C will stop the run without writing its outputs: {e}");
    }
    stop
}

fn run_cli(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Graph { run, json } => {
            let doc = dgsg::graph::GraphDocument::read(&run)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&doc)?);
            } else {
                dgsg::graph::print_tree(&doc, &run)?;
            }
            Ok(())
        }
        Command::Query { run, query, queries, json, vlm_inputs, parser, config, views } => {
            // A map folder is loaded (its Gaussians render the views); a run folder has the graph only.
            let mut map_engine = match dgsg::map::is_map(&run) {
                true => {
                    let mut engine = Engine::new(dgsg::map::map_config(&run)?);
                    dgsg::render::install_renderer(&mut engine)?;
                    dgsg::map::load(&mut engine.world, &run)?;
                    Some(engine)
                }
                false => None,
            };
            if views.is_some() && map_engine.is_none() {
                anyhow::bail!(
                    "--views renders the map's Gaussians: give a map folder (`dgsg map … --map DIR`), not a run folder"
                );
            }
            let run = if map_engine.is_some() { dgsg::map::current_generation(&run)? } else { run };
            use dgsg::components::config::MindStepKind;
            // Flags win; without them a --config's [mind] decides (its views are not available on a run
            // folder, so its reasoner is shown text).
            let loaded = config.as_ref().map(|c| load_config(Some(c))).transpose()?;
            let mind = loaded.as_ref().map(|c| c.mind.clone()).unwrap_or_default();
            let use_vlm_parser = match parser.as_deref() {
                None => mind.parser == MindStepKind::Vlm,
                Some("offline") => false,
                Some("vlm") => true,
                Some(other) => anyhow::bail!("--parser {other}: expected `offline` or `vlm`"),
            };
            let (use_vlm_reasoner, inputs) = match vlm_inputs.as_deref() {
                // A --config's reasoner sees what its [mind] says where the map can render it, else text.
                None => {
                    let inputs = if map_engine.is_some() { vlm_inputs_of(&mind) } else { dgsg::vlm::VlmInputs::Text };
                    (mind.reasoner == MindStepKind::Vlm, inputs)
                }
                Some(name) => {
                    let inputs = dgsg::vlm::VlmInputs::from_name(name)
                        .ok_or_else(|| anyhow::anyhow!("--vlm-inputs {name}: expected `text`, `bestview` or `roi`"))?;
                    if inputs != dgsg::vlm::VlmInputs::Text && map_engine.is_none() {
                        anyhow::bail!(
                            "--vlm-inputs {name}: the views are rendered from the map's Gaussians, which a run folder \
                             does not hold; give a map folder or use `text`"
                        );
                    }
                    (true, inputs)
                }
            };
            let vlm = loaded.as_ref().map(|c| c.vlm.clone()).unwrap_or_default();
            let loaded_config = loaded;
            let client = || dgsg::vlm::VlmClient::new(&vlm);
            let vlm_parser = match use_vlm_parser {
                true => Some(dgsg::vlm::VlmParser::new(client()?, vlm.json_retries)),
                false => None,
            };
            let reasoner = match use_vlm_reasoner {
                true => Some(dgsg::vlm::VlmReasoner::new(client()?, vlm.json_retries)),
                false => None,
            };
            // The text encoder's models: a --config's, else the map's own configuration.
            let encoder_config = loaded_config.or_else(|| map_engine.as_ref().map(|e| e.config().clone()));
            let map = map_engine.as_mut().map(|e| &mut e.world);
            let shown = QueryViews { world: map, inputs, views: views.as_deref() };
            let request =
                QueryRequest { query, file: queries.as_deref(), json, encoder_config: encoder_config.as_ref() };
            query_command(&run, request, vlm_parser.as_ref(), reasoner.as_ref(), shown)
        }
        Command::Bench { command: BenchCommand::Map { map, repeat } } => {
            let bench = dgsg::map::commands::bench(&map, repeat.max(1))?;
            println!("{bench}");
            Ok(())
        }
        Command::Bench { command: BenchCommand::Reloc { map, recording, session, repeat, config } } => {
            let recording = resolve_recording(recording)?;
            println!(
                "{}",
                dgsg::map::commands::bench_reloc(&map, &recording, &session, repeat.max(1), config.as_deref())?.report
            );
            Ok(())
        }
        Command::Models { command: ModelsCommand::Check { config, frame, repeat, json } } => {
            let config = load_config(Some(&config))?;
            let frame = frame.map(|path| dgsg::sources::read::read_color_as_is(&path)).transpose()?;
            let report = dgsg::onnx::check::check_models(&config, frame.as_ref(), repeat)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                dgsg::onnx::check::print_report(&report);
            }
            Ok(())
        }
        Command::Config { config } => {
            print!("{}", load_config(config.as_ref())?.to_toml());
            Ok(())
        }
        Command::Scenario { command: ScenarioCommand::Generate { file, out, quiet } } => {
            let report = dgsg::scenario::write::generate_file(&file, &out, !quiet)?;
            println!(
                "wrote {}: {} sessions, {} frames, {} objects, {} queries, {} ground-truth points in {:.1} s",
                report.dir.display(),
                report.sessions,
                report.frames,
                report.objects,
                report.queries,
                report.points,
                report.seconds
            );
            Ok(())
        }
        Command::Map { recording, map, replay } => {
            replay_into_map(&map, recording, &replay, dgsg::components::SessionMode::Mapping, Vec::new())
        }
        Command::Update { map, recording, session, replay } => {
            if !dgsg::map::is_map(&map) {
                anyhow::bail!(
                    "{}: not a map folder (no {}); make one with `dgsg map`",
                    map.display(),
                    dgsg::map::MANIFEST_FILE
                );
            }
            replay_into_map(&map, recording, &replay, dgsg::components::SessionMode::Revisit, session)
        }
        Command::Render { map, pose, frame, session, intrinsics, out } => {
            dgsg::map::commands::render(&map, pose.as_deref(), frame, session, intrinsics.as_deref(), &out)?;
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::Export { map, ply } => {
            let n = dgsg::map::commands::export(&map, &ply)?;
            println!("wrote {} ({n} Gaussians)", ply.display());
            Ok(())
        }
        Command::Import { ply, map } => {
            let report = dgsg::map::commands::import(&ply, &map)?;
            println!(
                "wrote the map {} ({} Gaussians, {} bytes)",
                map.display(),
                report.counts.gaussians,
                report.bytes()
            );
            Ok(())
        }
        Command::Run { source, replay, ablate_mask_iou, renders, map } => {
            if renders && replay.out.is_none() {
                anyhow::bail!("--renders writes into the output folder: give --out DIR too");
            }
            let mut config = load_config(replay.config.as_ref())?;
            replay.apply(&mut config);
            if ablate_mask_iou {
                config.association.lambda_iou = 0.0;
            }
            // A scenario file replays its generated sequence, rendered once per file content.
            let source = resolve_recording(source)?;
            let mut engine = engine_for(&config, &source)?;
            let options = RunOptions { renders, map: map.clone(), ..replay.options(source) };
            finish_replay(&mut engine, &options, replay.out.as_deref(), map.as_deref())
        }
    }
}

/// `dgsg map` and `dgsg update`: the sessions of `mode` (those named, when any are) replayed into the map in
/// `map` (loaded when it holds one, with its own configuration unless `--config` names another), then saved
/// as its next generation.
fn replay_into_map(
    map: &std::path::Path,
    recording: PathBuf,
    replay: &ReplayArgs,
    mode: dgsg::components::SessionMode,
    sessions: Vec<String>,
) -> anyhow::Result<()> {
    let continued = dgsg::map::is_map(map);
    let mut config = match (&replay.config, continued) {
        (Some(path), _) => load_config(Some(path))?,
        (None, true) => dgsg::map::map_config(map)?,
        (None, false) => Config::default(),
    };
    replay.apply(&mut config);
    let source = resolve_recording(recording)?;
    let mut engine = engine_for(&config, &source)?;
    if continued {
        let loaded = dgsg::map::load(&mut engine.world, map)?;
        let shown = source.display().to_string();
        let seen = &loaded.history.sessions;
        if mode == dgsg::components::SessionMode::Mapping {
            if !seen.iter().any(|s| s.source == shown) {
                tracing::warn!(
                    "the map in {} was made from other recordings ({}); mapping {shown} into it assumes the same room \
                     in the same world frame",
                    map.display(),
                    seen.iter().map(|s| s.source.as_str()).collect::<Vec<_>>().join(", ")
                );
            }
            eprintln!(
                "continuing the map in {} ({} Gaussians, {} instances)",
                map.display(),
                loaded.counts.gaussians,
                loaded.counts.instances
            );
        }
        for name in sessions.iter().filter(|n| seen.iter().any(|s| &s.name == *n && s.source == shown)) {
            tracing::warn!("the map has already seen session {name} of {shown}; applying it again");
        }
    }
    let options = RunOptions {
        map: Some(map.to_path_buf()),
        only_mode: Some(mode),
        only_sessions: sessions,
        ..replay.options(source)
    };
    finish_replay(&mut engine, &options, replay.out.as_deref(), Some(map))
}

/// A scenario file replays its generated sequence, rendered once per file content.
fn resolve_recording(source: PathBuf) -> anyhow::Result<PathBuf> {
    if source.extension().is_some_and(|e| e == "toml") { dgsg::scenario::ensure_generated(&source) } else { Ok(source) }
}

/// The engine with the configured perception (the scenario oracle where the recording has one), captioner
/// and coarse localizer.
fn engine_for(config: &Config, source: &std::path::Path) -> anyhow::Result<Engine> {
    let mut engine = Engine::new(config.clone());
    dgsg::render::install_renderer(&mut engine)?;
    let backend = config.perception.backend;
    let oracle = matches!(backend, PerceptionKind::Auto | PerceptionKind::Oracle)
        && dgsg::oracle::install_oracle(&mut engine, source)?;
    dgsg::onnx::install_perception(&mut engine)?;
    if backend == PerceptionKind::Oracle && !oracle {
        anyhow::bail!(
            "perception.backend = \"oracle\" needs a dgsg sequence with ground-truth instance images; {} has none",
            source.display()
        );
    }
    dgsg::vlm::install_captioner(&mut engine).context("setting up the VLM captioner (see [vlm] in the config)")?;
    dgsg::onnx::install_localizer(&mut engine)?;
    Ok(engine)
}

/// Replays, then prints the timings and metrics (also of a run that stopped early).
fn finish_replay(
    engine: &mut Engine,
    options: &RunOptions,
    out: Option<&std::path::Path>,
    map: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    let report = match replay(engine, options) {
        Ok(report) => report,
        Err(e) => {
            if let Some(incomplete) = e.downcast_ref::<IncompleteRun>() {
                print_report(&incomplete.report, out);
                if let Some(out) = out {
                    println!("the outputs in {} hold what was computed, marked incomplete", out.display());
                }
            }
            return Err(e).with_context(|| format!("replaying {}", options.source.display()));
        }
    };
    print_report(&report, out);
    if let Some(map) = map {
        println!("saved the map in {}", map.display());
    }
    Ok(())
}

/// What `dgsg query` renders on a map folder: the reasoner's images and the `--views` folder.
struct QueryViews<'a> {
    world: Option<&'a mut bevy_ecs::world::World>,
    inputs: dgsg::vlm::VlmInputs,
    views: Option<&'a std::path::Path>,
}

fn vlm_inputs_of(mind: &dgsg::components::config::MindConfig) -> dgsg::vlm::VlmInputs {
    use dgsg::components::config::VlmInputsKind;
    match mind.vlm_inputs {
        VlmInputsKind::Text => dgsg::vlm::VlmInputs::Text,
        VlmInputsKind::BestView => dgsg::vlm::VlmInputs::BestView,
        VlmInputsKind::Roi => dgsg::vlm::VlmInputs::Roi,
    }
}

/// Writes `answer`'s RoI views as `DIR/qNN-target-ID.png`.
fn write_roi_views(
    world: &mut bevy_ecs::world::World,
    nodes: &[dgsg::systems::mind::MindNode],
    answer: &dgsg::systems::mind::Answer,
    dir: &std::path::Path,
    query_index: usize,
) -> anyhow::Result<Vec<std::path::PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut written = Vec::new();
    for (view, image) in dgsg::grounding::roi_images(world, nodes, answer)? {
        let path = dir.join(format!("q{query_index:02}-target-{}.png", view.target));
        let color =
            dgsg::components::image::ColorImage { width: image.width, height: image.height, pixels: image.pixels };
        dgsg::atomic::write_atomic(&path, &dgsg::map::images::encode_color_png(&color))
            .with_context(|| format!("writing {}", path.display()))?;
        written.push(path);
    }
    Ok(written)
}

/// `dgsg query`: each answer as a line (node, category, caption, box, score and the reason), or JSON.
/// What `dgsg query` was asked: the queries, the output form and the configuration of the text encoder.
struct QueryRequest<'a> {
    query: Option<String>,
    file: Option<&'a std::path::Path>,
    json: bool,
    encoder_config: Option<&'a Config>,
}

fn query_command(
    run: &std::path::Path,
    request: QueryRequest,
    parser: Option<&dgsg::vlm::VlmParser>,
    reasoner: Option<&dgsg::vlm::VlmReasoner>,
    mut shown: QueryViews,
) -> anyhow::Result<()> {
    use anyhow::Context;
    let (nodes, encoder_name, dim) = dgsg::grounding::nodes_from_run(run)?;
    let graph_json = match reasoner {
        Some(_) => serde_json::to_string(&dgsg::graph::GraphDocument::read(run)?)?,
        None => String::new(),
    };
    let QueryRequest { query, file, json, encoder_config } = request;
    let encoder = dgsg::grounding::text_encoder_named(&encoder_name, dim, encoder_config)?;
    let mut texts: Vec<String> = query.into_iter().collect();
    if let Some(file) = file {
        let text = dgsg::components::textfile::read_text_file(file, dgsg::components::textfile::MAX_DOCUMENT_BYTES)
            .with_context(|| format!("reading {}", file.display()))?;
        if text.trim_start().starts_with('{') {
            let set: dgsg::sequence::QuerySet =
                serde_json::from_str(&text).with_context(|| format!("parsing {}", file.display()))?;
            texts.extend(set.queries.into_iter().map(|q| q.text));
        } else {
            texts
                .extend(text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).map(String::from));
        }
    }
    if texts.is_empty() {
        anyhow::bail!("no query: give one as an argument or a file with --queries");
    }
    let mut answers = Vec::new();
    let mut failed = 0;
    for (query_index, text) in texts.iter().enumerate() {
        let grounded = match parser {
            None => dgsg::systems::mind::ground(text, &nodes, encoder.as_ref()),
            Some(parser) => match parser.parse(text) {
                Ok(p) => dgsg::systems::mind::ground_parsed(text, p.parsed, &nodes, encoder.as_ref()),
                Err(e) => Err(dgsg::systems::mind::GroundError::Unparsed(e.to_string())),
            },
        };
        match grounded {
            Ok(mut a) => {
                if let Some(reasoner) = reasoner {
                    let images = match shown.world.as_deref_mut() {
                        Some(world) => dgsg::grounding::vlm_images(world, &nodes, &a, shown.inputs)?,
                        None => Vec::new(),
                    };
                    let r = reasoner.reason(&nodes, &graph_json, &a, &images);
                    if let Some(node) = nodes.iter().find(|n| n.id == r.node) {
                        a.choose(node, r.reason, r.source);
                    }
                }
                let written = match (shown.world.as_deref_mut(), shown.views) {
                    (Some(world), Some(dir)) => write_roi_views(world, &nodes, &a, dir, query_index)?,
                    _ => Vec::new(),
                };
                if !json {
                    println!(
                        "{text}\n  → #{} {} ({}) at [{:.2}, {:.2}, {:.2}], {:.0} × {:.0} × {:.0} cm, score {:.2}: {}",
                        a.node,
                        a.category,
                        a.caption,
                        a.center[0],
                        a.center[1],
                        a.center[2],
                        100.0 * a.size[0],
                        100.0 * a.size[1],
                        100.0 * a.size[2],
                        a.score,
                        a.reason
                    );
                    for path in &written {
                        println!("  view: {}", path.display());
                    }
                }
                let mut value = serde_json::to_value(&a)?;
                if !written.is_empty() {
                    value["views"] =
                        serde_json::json!(written.iter().map(|p| p.display().to_string()).collect::<Vec<_>>());
                }
                answers.push(value);
            }
            Err(e) => {
                failed += 1;
                if json {
                    answers.push(serde_json::json!({ "query": text, "error": e.to_string() }));
                } else {
                    println!("{text}\n  → no answer: {e}");
                }
            }
        }
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "answers": answers }))?);
    }
    if failed == texts.len() {
        anyhow::bail!("none of the {} queries could be answered", texts.len());
    }
    Ok(())
}

fn print_report(report: &dgsg::run::RunReport, out: Option<&std::path::Path>) {
    println!("{}", report.timings.table());
    println!("{}", report.metrics.table());
    if report.skipped > 0 {
        println!("{} frames skipped (see run.json for reasons)", report.skipped);
    }
    if let Some(recording) = &report.recording {
        println!("wrote {recording}");
    }
    if let Some(out) = out {
        println!("wrote {}", out.join(dgsg::outputs::RUN_FILE).display());
    }
}
