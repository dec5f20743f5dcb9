//! A plug-in for an experiment: a new stage right after Integrate that measures the mean valid depth of
//! every frame, and prints the record at the end.
//!
//! ```text
//! cargo run --release --example depth_probe_plugin -- <recording folder>
//! ```

use bevy_ecs::prelude::*;
use dgsg::engine::{Engine, Plugin};
use dgsg::run::{RunOptions, replay};
use dgsg_components::{Config, CurrentFrame, Stage};

/// The stage the plug-in adds.
pub const DEPTH_PROBE: Stage = Stage::Custom("depth_probe");

/// What the probe measured: (frame index, mean valid depth in metres, valid fraction).
#[derive(Resource, Default, Debug)]
pub struct DepthProbeLog {
    pub frames: Vec<(usize, f32, f32)>,
}

pub struct DepthProbePlugin;

impl Plugin for DepthProbePlugin {
    fn build(&self, engine: &mut Engine) {
        engine.insert_resource(DepthProbeLog::default());
        engine.add_stage_after(None, DEPTH_PROBE, Stage::Integrate).expect("every mode has an Integrate stage");
        engine.add_systems(DEPTH_PROBE, probe_depth);
    }
}

pub fn probe_depth(current: Res<CurrentFrame>, mut log: ResMut<DepthProbeLog>) {
    let Some(frame) = current.frame.as_ref() else {
        return;
    };
    let (sum, valid) =
        frame.depth.pixels.iter().filter(|d| **d > 0.0).fold((0.0f64, 0usize), |(s, n), &d| (s + d as f64, n + 1));
    let mean = if valid > 0 { (sum / valid as f64) as f32 } else { 0.0 };
    log.frames.push((frame.index, mean, valid as f32 / frame.depth.len().max(1) as f32));
}

#[allow(dead_code)]
fn main() -> anyhow::Result<()> {
    let source =
        std::env::args().nth(1).ok_or_else(|| anyhow::anyhow!("usage: depth_probe_plugin <recording folder>"))?;
    let mut engine = Engine::new(Config::default());
    engine.add_plugin(DepthProbePlugin);
    let options = RunOptions { progress: true, ..RunOptions::new(source) };
    let report = replay(&mut engine, &options)?;
    for (index, mean, valid) in &engine.world.resource::<DepthProbeLog>().frames {
        println!("frame {index:5}: mean depth {mean:.3} m over {:.1} % valid pixels", valid * 100.0);
    }
    println!("{}", report.timings.table());
    Ok(())
}
