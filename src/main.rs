//! The `dgsg` command line.

use anyhow::Context;
use clap::{Parser, Subcommand};
use dgsg::engine::Engine;
use dgsg::run::{RerunSink, RunOptions, replay};
use dgsg_components::Config;
use std::path::PathBuf;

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
        /// A dgsg sequence folder, a Replica (NICE-SLAM layout) folder, a ScanNet export or a TUM RGB-D folder.
        source: PathBuf,
        /// TOML file overriding parameters (see `dgsg config`).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Log to Rerun: save:FILE.rrd, spawn, connect or connect:URL.
        #[arg(long)]
        rerun: Option<RerunSink>,
        /// Write run.json (and later metrics, map and graph) into this folder.
        #[arg(long)]
        out: Option<PathBuf>,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Print the effective configuration as TOML.
    Config {
        #[arg(long)]
        config: Option<PathBuf>,
    },
}

fn load_config(path: Option<&PathBuf>) -> anyhow::Result<Config> {
    Ok(match path {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    })
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match run_cli(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run_cli(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Config { config } => {
            print!("{}", load_config(config.as_ref())?.to_toml());
            Ok(())
        }
        Command::Run { source, config, rerun, out, quiet } => {
            let config = load_config(config.as_ref())?;
            let mut engine = Engine::new(config.clone());
            let options = RunOptions { source: source.clone(), config, rerun, out: out.clone(), progress: !quiet };
            let report = replay(&mut engine, &options).with_context(|| format!("replaying {}", source.display()))?;
            println!("{}", report.timings.table());
            if report.skipped > 0 {
                println!("{} frames skipped (see run.json for reasons)", report.skipped);
            }
            if let Some(out) = out {
                println!("wrote {}", out.join("run.json").display());
            }
            Ok(())
        }
    }
}
