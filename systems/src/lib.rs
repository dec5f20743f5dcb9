//! Behaviour of the dgsg engine: one module per stage of the frame loop, and the kernels they share.
//!
//! Systems read and write the components and resources of `dgsg-components`; they never know which
//! backend implementation is behind a trait resource.

pub mod ingest;
pub mod perceive;
pub mod timing;

/// Run condition for every stage after Ingest: a frame is in the loop.
pub fn frame_present(current: bevy_ecs::system::Res<dgsg_components::CurrentFrame>) -> bool {
    current.frame.is_some()
}
