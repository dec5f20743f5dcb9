//! The systems at each stage's edges that measure its wall time.

use bevy_ecs::system::ResMut;
use dgsg_components::Stage;
use dgsg_components::timing::StageTimings;

/// A system for `StageEdge::Enter(stage)`.
pub fn enter_stage(stage: Stage) -> impl FnMut(ResMut<StageTimings>) + Clone + Send + Sync + 'static {
    move |mut timings: ResMut<StageTimings>| timings.enter(stage)
}

/// A system for `StageEdge::Exit(stage)`.
pub fn exit_stage(stage: Stage) -> impl FnMut(ResMut<StageTimings>) + Clone + Send + Sync + 'static {
    move |mut timings: ResMut<StageTimings>| timings.exit(stage)
}
