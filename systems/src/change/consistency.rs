//! The three consistency terms of one instance in one frame, each a plain function of images and masks so
//! that it can be tested alone (paper Sec. III-E):
//!
//! - the instance's rendered mask m: its Gaussians rendered alone, alpha above [`SILHOUETTE_ALPHA`], where
//!   it is the front surface of the whole map's render (its depth within τd of the map's);
//! - S_geo: over Ω, the pixels of m with valid observed depth, the share whose rendered depth is within τd;
//! - S_app: SSIM of the rendered and the observed colour inside m;
//! - S_sem: cosine of the image features of the rendered and the observed crops.
//!
//! Occlusion (beyond the paper's check of rendered against observed depth): a pixel of Ω whose observed
//! depth is more than τd in front of the instance shows something between the camera and the instance; an
//! instance with more than `change.max_occluded` of Ω such is occluded and gets no verdict, and its
//! occluded pixels never count against it.

use dgsg_components::config::ChangeConfig;
use dgsg_components::frame::Intrinsics;
use glam::{Affine3A, Vec3A};

use crate::associate::SILHOUETTE_ALPHA;

/// Share of an instance's Gaussians (their means) in front of the camera and inside the image.
pub fn in_view_share(
    means: impl Iterator<Item = [f32; 3]>,
    intrinsics: &Intrinsics,
    world_from_camera: &Affine3A,
    near: f32,
) -> f32 {
    let camera_from_world = world_from_camera.inverse();
    let (mut inside, mut total) = (0u32, 0u32);
    for mean in means {
        total += 1;
        let p = camera_from_world.transform_point3a(Vec3A::from_array(mean));
        if p.z <= near {
            continue;
        }
        let [u, v] = intrinsics.project(p.into());
        if u >= 0.0 && v >= 0.0 && u < intrinsics.width as f32 && v < intrinsics.height as f32 {
            inside += 1;
        }
    }
    if total == 0 { 0.0 } else { inside as f32 / total as f32 }
}

/// The instance's visible mask and the pixel sets the terms are taken over.
#[derive(Clone, Debug, PartialEq)]
pub struct InstanceMask {
    /// m: the instance rendered alone covers the pixel and is the map's front surface there.
    pub mask: Vec<bool>,
    /// Pixels of the instance's own silhouette (before the map's occlusion).
    pub silhouette_pixels: u32,
    pub mask_pixels: u32,
    /// Ω without the occluded pixels: valid observed depth, not in front of the instance.
    pub omega: Vec<bool>,
    pub omega_pixels: u32,
    /// Pixels of m with valid observed depth more than τd in front of the instance.
    pub occluded_pixels: u32,
}

impl InstanceMask {
    /// Share of m's valid-depth pixels hidden by something in front of the instance.
    pub fn occluded_share(&self) -> f32 {
        let valid = self.omega_pixels + self.occluded_pixels;
        if valid == 0 { 0.0 } else { self.occluded_pixels as f32 / valid as f32 }
    }

    /// Share of the instance's silhouette that the map itself leaves visible.
    pub fn unhidden_share(&self) -> f32 {
        if self.silhouette_pixels == 0 { 0.0 } else { self.mask_pixels as f32 / self.silhouette_pixels as f32 }
    }
}

/// The masks of one instance: `alone_alpha`, `alone_depth` of its Gaussians rendered alone (depth divided by
/// alpha), `map_depth` of the whole map's render (the same), `observed` the frame's depth (0 invalid).
pub fn instance_mask(
    alone_alpha: &[f32],
    alone_depth: &[f32],
    map_depth: &[f32],
    observed: &[f32],
    tau: f32,
) -> InstanceMask {
    let n = alone_alpha.len();
    let mut out = InstanceMask {
        mask: vec![false; n],
        silhouette_pixels: 0,
        mask_pixels: 0,
        omega: vec![false; n],
        omega_pixels: 0,
        occluded_pixels: 0,
    };
    for i in 0..n {
        if alone_alpha[i] <= SILHOUETTE_ALPHA || alone_depth[i] <= 0.0 {
            continue;
        }
        out.silhouette_pixels += 1;
        // Behind another part of the map: the map's render shows something else there.
        if !(map_depth[i] > 0.0 && (map_depth[i] - alone_depth[i]).abs() < tau) {
            continue;
        }
        out.mask[i] = true;
        out.mask_pixels += 1;
        let d = observed[i];
        if !(d > 0.0 && d.is_finite()) {
            continue;
        }
        if d < alone_depth[i] - tau {
            out.occluded_pixels += 1;
        } else {
            out.omega[i] = true;
            out.omega_pixels += 1;
        }
    }
    out
}

/// S_geo: the share of Ω whose rendered depth is within τd of the observed depth.
pub fn geometric_consistency(map_depth: &[f32], observed: &[f32], omega: &[bool], tau: f32) -> f32 {
    let (mut agree, mut total) = (0u32, 0u32);
    for i in (0..omega.len()).filter(|&i| omega[i]) {
        total += 1;
        if (map_depth[i] - observed[i]).abs() < tau {
            agree += 1;
        }
    }
    if total == 0 { 0.0 } else { agree as f32 / total as f32 }
}

/// S_change over the terms available: Σ λ·S / Σ λ. With the paper's weights (they sum to 1) this is its
/// λ10·S_geo + λ11·S_app + λ12·S_sem; without an image encoder, or in an ablation that zeroes a weight, the
/// score stays on the same [0, 1] scale as δ (unnormalized, an ablation without appearance and semantics
/// would score every instance 0.2·S_geo < δ and remove everything).
pub fn change_score(geo: f32, app: f32, sem: Option<f32>, config: &ChangeConfig) -> f32 {
    let mut weighted = config.lambda_geo * geo + config.lambda_app * app;
    let mut weights = config.lambda_geo + config.lambda_app;
    if let Some(sem) = sem {
        weighted += config.lambda_sem * sem;
        weights += config.lambda_sem;
    }
    if weights <= 0.0 { 0.0 } else { weighted / weights }
}

/// The box [x0, y0, x1, y1) of a full-image mask, or `None` when empty.
pub fn mask_box(mask: &[bool], width: u32) -> Option<[u32; 4]> {
    let mut b = [u32::MAX, u32::MAX, 0, 0];
    for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
        let (x, y) = (i as u32 % width, i as u32 / width);
        b = [b[0].min(x), b[1].min(y), b[2].max(x + 1), b[3].max(y + 1)];
    }
    (b[2] > b[0]).then_some(b)
}

/// The crop of a full image to `bbox`, row-major.
pub fn crop<T: Copy>(pixels: &[T], width: u32, bbox: [u32; 4]) -> Vec<T> {
    let [x0, y0, x1, y1] = bbox;
    (y0..y1).flat_map(|y| (x0..x1).map(move |x| pixels[(y * width + x) as usize])).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> ChangeConfig {
        ChangeConfig::default()
    }

    #[test]
    fn masks_follow_the_front_surface_and_split_occluders_from_changes() {
        // Four pixels of an instance at 2 m: 0 unchanged, 1 hidden behind the map (map at 1 m), 2 with
        // something new in front (observed 1.5 m), 3 removed (observed the wall at 3 m). Pixel 4 is outside.
        let alpha = [0.9, 0.9, 0.9, 0.9, 0.1];
        let alone = [2.0, 2.0, 2.0, 2.0, 2.0];
        let map = [2.0, 1.0, 2.0, 2.0, 3.0];
        let observed = [2.01, 1.0, 1.5, 3.0, 3.0];
        let m = instance_mask(&alpha, &alone, &map, &observed, 0.05);
        assert_eq!(m.mask, vec![true, false, true, true, false]);
        assert_eq!((m.silhouette_pixels, m.mask_pixels, m.occluded_pixels, m.omega_pixels), (4, 3, 1, 2));
        assert_eq!(m.omega, vec![true, false, false, true, false]);
        assert!((m.occluded_share() - 1.0 / 3.0).abs() < 1e-6);
        assert!((m.unhidden_share() - 0.75).abs() < 1e-6);
        // Of Ω, pixel 0 agrees and pixel 3 (the wall behind a removed object) does not.
        assert!((geometric_consistency(&map, &observed, &m.omega, 0.05) - 0.5).abs() < 1e-6);
    }

    #[test]
    fn the_score_is_the_papers_weighted_sum_and_renormalizes_missing_terms() {
        let c = config();
        assert!((change_score(1.0, 0.5, Some(0.0), &c) - (0.2 + 0.2)).abs() < 1e-6);
        // Without semantics, geo and app share the whole weight: (0.2·1 + 0.4·0.5) / 0.6.
        assert!((change_score(1.0, 0.5, None, &c) - 0.4 / 0.6).abs() < 1e-6);
        let ablation = ChangeConfig { lambda_app: 0.0, lambda_sem: 0.0, ..c };
        assert!((change_score(0.8, 0.1, Some(0.1), &ablation) - 0.8).abs() < 1e-6);
    }

    #[test]
    fn view_share_counts_means_in_front_and_inside() {
        let k = Intrinsics { width: 100, height: 100, fx: 50.0, fy: 50.0, cx: 50.0, cy: 50.0 };
        let pose = Affine3A::IDENTITY;
        let means = [[0.0, 0.0, 2.0], [0.1, 0.0, 1.0], [0.0, 0.0, -1.0], [5.0, 0.0, 1.0]];
        assert!((in_view_share(means.into_iter(), &k, &pose, 0.01) - 0.5).abs() < 1e-6);
    }

    #[test]
    fn boxes_and_crops() {
        let mut mask = vec![false; 12];
        mask[5] = true;
        mask[10] = true;
        assert_eq!(mask_box(&mask, 4), Some([1, 1, 3, 3]));
        let pixels: Vec<u32> = (0..12).collect();
        assert_eq!(crop(&pixels, 4, [1, 1, 3, 3]), vec![5, 6, 9, 10]);
        assert_eq!(mask_box(&[false; 4], 2), None);
    }
}
