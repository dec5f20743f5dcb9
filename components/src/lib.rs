//! Data of the dgsg engine: the components of the scene's entities, the resources and messages that stages
//! share, the configuration with the paper's defaults, and the backend traits that the shell implements.
//!
//! Nothing here has behaviour beyond small accessors: systems live in `dgsg-systems`, adapters in `dgsg`.

pub mod backend;
pub mod change;
pub mod config;
pub mod frame;
pub mod gaussian;
pub mod graph;
pub mod image;
pub mod instance;
pub mod keyframe;
pub mod reloc;
pub mod rng;
pub mod scene;
pub mod splat;
pub mod stage;
pub mod textfile;
pub mod timing;
pub mod voxel;

pub use config::{Config, ConfigError};
pub use frame::{CurrentFrame, FeedItem, Frame, FrameFeed, Intrinsics, Observation};
pub use image::Image;
pub use stage::{SessionMode, Stage, StageEdge};
