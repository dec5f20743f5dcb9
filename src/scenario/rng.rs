//! The deterministic random source and hash of the generator: [`dgsg_components::rng`].
pub use dgsg_components::rng::*;
