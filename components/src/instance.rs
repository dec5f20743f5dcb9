//! Components of an instance entity: an object hypothesis fused over views.

use bevy_ecs::component::Component;
use glam::Affine3A;

/// Stable instance id, as stored in voxel candidate slots (0 is never used).
#[derive(Component, Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct InstanceId(pub u32);

/// Fused semantic feature F with its accumulated weight W: F ← (F·W + f·w) / (W + w).
#[derive(Component, Clone, Debug, Default, PartialEq)]
pub struct FusedFeature {
    pub feature: Vec<f32>,
    pub weight: f32,
}

/// Number of voxels voting for this instance, V̂.
#[derive(Component, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct VoxelCount(pub u32);

/// When the instance was first observed: the session (its index in the run) and frame. Change detection
/// tells the instances a revisit found from those of the map it came back to.
#[derive(Component, Clone, Copy, Debug, PartialEq, Eq)]
pub struct Born {
    pub session: u32,
    pub frame: usize,
}

/// How many 2D detections were fused into it.
#[derive(Component, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DetectionCount(pub u32);

impl DetectionCount {
    /// Whether the instance has the evidence the scene graph asks of a node (`graph.min_detections`), which
    /// is also what makes a revisit's instance an addition.
    pub fn confirmed(self, min_detections: u32) -> bool {
        self.0 >= min_detections
    }
}

/// One view that observed the instance, kept for best-view selection and for captioning.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewObservation {
    pub view: crate::keyframe::ViewKey,
    pub world_from_camera: Affine3A,
    pub mask_pixels: u32,
    pub image_pixels: u32,
    /// The detector's class name for this detection, when it gave one.
    pub label: Option<String>,
    /// The detection's mask, cropped to its box.
    pub mask: MaskCrop,
}

/// A binary mask stored as its box and one bit per pixel of the box, row-major: a full-image `bool` mask
/// per observation would cost 77 kB at 320×240, the crop of a small object a few hundred bytes.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MaskCrop {
    /// Inclusive min and exclusive max: [x0, y0, x1, y1].
    pub bbox: [u32; 4],
    pub bits: Vec<u64>,
}

impl MaskCrop {
    /// The crop of `mask` to `bbox` (clamped to the image).
    pub fn from_mask(mask: &crate::image::MaskImage, bbox: [u32; 4]) -> Self {
        let [x0, y0] = [bbox[0].min(mask.width), bbox[1].min(mask.height)];
        let [x1, y1] = [bbox[2].clamp(x0, mask.width), bbox[3].clamp(y0, mask.height)];
        let (w, h) = (x1 - x0, y1 - y0);
        let mut bits = vec![0u64; ((w * h) as usize).div_ceil(64)];
        for y in 0..h {
            for x in 0..w {
                if *mask.get(x0 + x, y0 + y) {
                    let i = (y * w + x) as usize;
                    bits[i / 64] |= 1 << (i % 64);
                }
            }
        }
        Self { bbox: [x0, y0, x1, y1], bits }
    }

    /// Whether image pixel (x, y) is in the mask.
    pub fn contains(&self, x: u32, y: u32) -> bool {
        let [x0, y0, x1, y1] = self.bbox;
        if x < x0 || y < y0 || x >= x1 || y >= y1 {
            return false;
        }
        let i = ((y - y0) * (x1 - x0) + (x - x0)) as usize;
        self.bits.get(i / 64).is_some_and(|word| word >> (i % 64) & 1 == 1)
    }

    pub fn area(&self) -> u32 {
        self.bits.iter().map(|w| w.count_ones()).sum()
    }
}

#[derive(Component, Clone, Debug, Default)]
pub struct Observations(pub Vec<ViewObservation>);

/// Instance id → instance entity, and the next id to hand out.
#[derive(bevy_ecs::resource::Resource, Debug)]
pub struct InstanceIndex {
    pub entities: std::collections::HashMap<u32, bevy_ecs::entity::Entity>,
    pub next_id: u32,
}

impl Default for InstanceIndex {
    fn default() -> Self {
        // Id 0 marks a free voxel slot, so ids start at 1.
        Self { entities: Default::default(), next_id: 1 }
    }
}
