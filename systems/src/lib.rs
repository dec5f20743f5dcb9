//! Behaviour of the dgsg engine: one module per stage of the frame loop, and the kernels they share.
//!
//! Systems read and write the components and resources of `dgsg-components`; they never know which
//! backend implementation is behind a trait resource. The [`engine::Engine`] schedules them, and the default
//! pipeline is a set of plug-ins ([`plugins`]).

pub mod associate;
pub mod change;
pub mod densify;
pub mod engine;
pub mod evaluate;
pub mod graph;
pub mod ingest;
pub mod instances;
pub mod integrate;
pub mod loss;
pub mod mind;
pub mod optim;
pub mod optimize;
pub mod perceive;
pub mod plugins;
pub mod pnp;
pub mod reloc;
pub mod scene;
pub mod splat;
pub mod timing;

/// Run condition of the mapping stages: the frame is not held out for evaluation.
pub fn frame_not_held_out(
    current: bevy_ecs::system::Res<dgsg_components::CurrentFrame>,
    config: bevy_ecs::system::Res<dgsg_components::Config>,
) -> bool {
    current.frame.as_ref().is_some_and(|f| !config.keyframe.is_held_out(f.index))
}

/// Run condition of a revisit's updating stages: no frame (a session's end, for the stages that run then),
/// or a frame that is not held out for evaluation.
pub fn frame_absent_or_not_held_out(
    current: bevy_ecs::system::Res<dgsg_components::CurrentFrame>,
    config: bevy_ecs::system::Res<dgsg_components::Config>,
) -> bool {
    current.frame.as_ref().is_none_or(|f| !config.keyframe.is_held_out(f.index))
}

/// Run condition of the stages that update the map from a frame: the frame has a pose (a revisit frame that
/// relocalization lost has none, and must not be integrated).
pub fn frame_posed(current: bevy_ecs::system::Res<dgsg_components::CurrentFrame>) -> bool {
    current.frame.as_ref().is_some_and(|f| f.world_from_camera.is_some())
}

/// Run condition: the session's feed ended without an error (the session-end steps run).
pub fn session_ended(status: bevy_ecs::system::Res<dgsg_components::frame::FeedStatus>) -> bool {
    status.ended && status.error.is_none()
}

/// Run condition for every stage after Ingest: a frame is in the loop.
pub fn frame_present(current: bevy_ecs::system::Res<dgsg_components::CurrentFrame>) -> bool {
    current.frame.is_some()
}

/// Run condition of the Graph and Log stages: a frame is in the loop, or the session's feed just ended
/// (without an error), which is when the session's final scene graph is built and logged.
pub fn frame_present_or_session_end(
    current: bevy_ecs::system::Res<dgsg_components::CurrentFrame>,
    status: bevy_ecs::system::Res<dgsg_components::frame::FeedStatus>,
) -> bool {
    current.frame.is_some() || session_ended(status)
}
