//! Buffered messages between stages. Register with `MessageRegistry::register_message` and run
//! `message_update_system` once per frame (the engine does both).

use bevy_ecs::message::Message;

/// A frame entered the loop.
#[derive(Message, Clone, Copy, Debug)]
pub struct FrameIngested {
    pub index: usize,
}
