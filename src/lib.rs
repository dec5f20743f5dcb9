//! dgsg: a dynamic 3D Gaussian scene graph engine (the DGSG-Mind system) on bevy_ecs.
//!
//! This crate is the shell around the data (`dgsg-components`) and behaviour (`dgsg-systems`): the
//! [`engine::Engine`] with its schedules and plug-ins, frame sources, the native sequence format, Rerun
//! logging and the `dgsg` command line.

pub mod atomic;
pub mod dynamic;
pub use dgsg_systems::engine;
pub mod failpoint;
pub mod fuzz;
pub mod graph;
pub mod grounding;
#[cfg(feature = "rerun")]
pub mod logging;
pub mod map;
pub mod metrics;
pub mod onnx;
pub mod oracle;
pub mod outputs;
pub mod render;
pub mod run;
pub mod scenario;
pub mod semseg;
pub mod sequence;
pub mod sources;
#[cfg(feature = "rerun")]
pub mod viewer_sink;
pub mod vlm;

pub use dgsg_components as components;
pub use dgsg_systems as systems;
pub use engine::{Engine, EngineError, Plugin};
