//! Backend traits. Systems call these through resources; the shell decides which implementation runs
//! (the scenario oracle, ONNX models, a VLM endpoint). Later issues add the Captioner, Reasoner,
//! CoarseLocalizer and SplatBackend traits here.

use bevy_ecs::resource::Resource;

use crate::frame::{Frame, Observation};

#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error("{backend}: {message}")]
    Failed { backend: String, message: String },
}

/// Boxes, masks and semantic features of one frame.
pub trait Perception: Send + Sync {
    fn name(&self) -> &str;
    fn detect(&mut self, frame: &Frame) -> Result<Vec<Observation>, BackendError>;
}

/// Text to a unit feature in the same space as `Observation::feature`.
pub trait TextEncoder: Send + Sync {
    fn name(&self) -> &str;
    fn dim(&self) -> usize;
    fn encode(&self, text: &str) -> Result<Vec<f32>, BackendError>;
}

/// The Perceive stage's backend. Absent: frames carry no observations and the map is uninstanced.
#[derive(Resource)]
pub struct PerceptionBackend(pub Box<dyn Perception>);

#[derive(Resource)]
pub struct TextEncoderBackend(pub Box<dyn TextEncoder>);

/// The differentiable rasterizer every stage renders with (the CPU reference unless a plug-in swaps it).
#[derive(Resource)]
pub struct SplatRenderer(pub Box<dyn crate::splat::SplatBackend>);
