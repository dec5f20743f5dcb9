//! Perceive: 2D instances (box, mask, feature) of the current frame from the configured backend.

use bevy_ecs::system::ResMut;
use dgsg_components::CurrentFrame;
use dgsg_components::backend::PerceptionBackend;
use dgsg_components::frame::FeedStatus;

/// Runs the perception backend on the current frame. A backend failure ends the run with its message,
/// rather than silently mapping a frame without observations.
pub fn perceive_frame(
    backend: Option<ResMut<PerceptionBackend>>,
    mut current: ResMut<CurrentFrame>,
    mut status: ResMut<FeedStatus>,
) {
    let Some(mut backend) = backend else { return };
    let CurrentFrame { frame, observations } = &mut *current;
    let Some(frame) = frame.as_ref() else { return };
    match backend.0.detect(frame) {
        Ok(found) => *observations = found,
        Err(e) => {
            status.error = Some(format!("perception failed on frame {}: {e}", frame.index));
            status.ended = true;
        }
    }
}
