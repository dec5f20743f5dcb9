//! One RGB-D frame as it moves through the loop, its 2D observations, and the feed it arrives on.

use bevy_ecs::resource::Resource;
use crossbeam_channel::Receiver;
use glam::{Affine3A, Vec3};
use serde::{Deserialize, Serialize};

use crate::image::{ColorImage, DepthImage, LabelImage, MaskImage};

/// Pinhole intrinsics in pixels, for the image size given. Pixel centres sit at +0.5.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl Intrinsics {
    /// Camera-space point of pixel (u, v) at depth z (OpenCV: x right, y down, z forward).
    #[inline]
    pub fn unproject(&self, u: f32, v: f32, z: f32) -> Vec3 {
        Vec3::new((u - self.cx) / self.fx * z, (v - self.cy) / self.fy * z, z)
    }

    /// Pixel coordinates of a camera-space point with z > 0.
    #[inline]
    pub fn project(&self, p: Vec3) -> [f32; 2] {
        [self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy]
    }

    /// Intrinsics for the same camera at another resolution.
    pub fn scaled_to(&self, width: u32, height: u32) -> Intrinsics {
        let sx = width as f32 / self.width as f32;
        let sy = height as f32 / self.height as f32;
        Intrinsics { width, height, fx: self.fx * sx, fy: self.fy * sy, cx: self.cx * sx, cy: self.cy * sy }
    }

    /// Finite, positive focal lengths and a non-empty image.
    pub fn is_valid(&self) -> bool {
        self.width > 0
            && self.height > 0
            && [self.fx, self.fy, self.cx, self.cy].iter().all(|v| v.is_finite())
            && self.fx > 0.0
            && self.fy > 0.0
    }
}

/// `640×480, fx 525, fy 525, cx 319.5, cy 239.5`: what error messages show.
impl std::fmt::Display for Intrinsics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}×{}, fx {}, fy {}, cx {}, cy {}", self.width, self.height, self.fx, self.fy, self.cx, self.cy)
    }
}

/// A posed RGB-D frame.
#[derive(Clone, Debug)]
pub struct Frame {
    /// Index in the source, counting frames that were skipped.
    pub index: usize,
    /// Seconds; sources without timestamps use the index at 30 Hz.
    pub timestamp: f64,
    pub intrinsics: Intrinsics,
    pub color: ColorImage,
    /// Metres; 0 means invalid.
    pub depth: DepthImage,
    /// Camera-to-world pose; `None` when the source has none (to be estimated).
    pub world_from_camera: Option<Affine3A>,
    /// A prior of the pose from odometry, when the source has one (revisit sessions).
    pub odometry_world_from_camera: Option<Affine3A>,
    /// Ground-truth instance ids (0 = none), when the source carries them.
    pub gt_instances: Option<LabelImage>,
}

/// One open-vocabulary 2D detection: box, mask and semantic feature.
#[derive(Clone, Debug)]
pub struct Observation {
    /// Pixel box, inclusive min and exclusive max: [x0, y0, x1, y1].
    pub bbox: [u32; 4],
    pub mask: MaskImage,
    /// Pixels set in `mask`.
    pub area: u32,
    /// Unit-length semantic feature in the text encoder's space.
    pub feature: Vec<f32>,
    pub score: f32,
    /// The detector's class name, when it has one.
    pub label: Option<String>,
}

/// What the reader thread sends to the Ingest stage.
#[derive(Debug)]
pub enum FeedItem {
    Frame(Box<Frame>),
    /// A frame the reader dropped (for example a non-finite pose), counted and reported.
    Skipped {
        index: usize,
        reason: String,
    },
    /// The source failed; the run stops with this message (it names the file and what was wrong).
    Failed(String),
}

/// The bounded channel that frames arrive on, read ahead on a worker thread.
#[derive(Resource)]
pub struct FrameFeed {
    pub receiver: Receiver<FeedItem>,
}

/// The frame being processed and its 2D observations.
#[derive(Resource, Default)]
pub struct CurrentFrame {
    pub frame: Option<Frame>,
    pub observations: Vec<Observation>,
}

/// How the feed has gone so far.
#[derive(Resource, Default, Debug, Clone)]
pub struct FeedStatus {
    /// Frames ingested.
    pub frames: usize,
    /// Frames skipped by the reader, with the reason of the first few.
    pub skipped: usize,
    pub skip_reasons: Vec<String>,
    /// The feed is exhausted; no frame was ingested this run of the schedule.
    pub ended: bool,
    /// Set when the source failed.
    pub error: Option<String>,
    /// Feeds attached so far: the current session's ordinal is one less ([`FeedStatus::session`]).
    pub feeds: u32,
}

impl FeedStatus {
    /// The ordinal of the session being replayed, 0 for the first.
    pub fn session(&self) -> u32 {
        self.feeds.saturating_sub(1)
    }

    /// The key of frame `index` of the current session.
    pub fn view_key(&self, index: usize) -> crate::keyframe::ViewKey {
        crate::keyframe::ViewKey { session: self.session(), frame: index }
    }
}
