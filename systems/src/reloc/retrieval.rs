//! The built-in coarse localizer (`reloc.localizer = "retrieval"`): global descriptors of the archived map
//! views and of views of the map rendered at sampled poses ([`super::map_views`]), the top-k nearest of
//! each kind to the frame's, then robust point-to-plane ICP of the frame's depth against those views' depth,
//! starting from each of their poses; the best-fitting alignment wins.
//!
//! The descriptor is a small blurred image, as PTAM's relocalizer uses (Klein & Murray, ECCV 2008): the
//! frame's grey levels and its depth averaged over a 40×30 grid, each zero-mean and unit-length. Two views
//! from nearby poses have nearby small images; the depth half makes it robust to lighting and to
//! textureless walls. Descriptors and clouds of archived views are computed once, when first needed; the
//! map views once per revisit session.

use std::collections::HashMap;

use dgsg_components::frame::{Frame, Intrinsics};
use dgsg_components::image::{ColorImage, DepthImage};
use dgsg_components::keyframe::{ArchivedView, ViewKey};
use dgsg_components::reloc::{CoarseLocalizer, CoarsePose, LocalizeError, LocalizeRequest};
use glam::{Affine3A, Vec3};

use super::icp::{self, Cloud, DEFAULT_SCHEDULE};

/// Cells of the descriptor grid: 40×30, PTAM's small-image size for 640×480, enough to tell the parts of a
/// room apart and coarse enough that a few centimetres of motion barely change it.
pub const GRID_W: u32 = 40;
pub const GRID_H: u32 = 30;

/// A view's global descriptor: 2 × 40 × 30 values, unit length (grey half and depth half, each unit length
/// and weighted 1/√2).
#[derive(Clone, Debug, PartialEq)]
pub struct Descriptor(pub Vec<f32>);

impl Descriptor {
    pub fn similarity(&self, other: &Descriptor) -> f32 {
        self.0.iter().zip(&other.0).map(|(a, b)| a * b).sum()
    }
}

/// Means of `value(x, y)` over the cells of a `GRID_W × GRID_H` grid laid over a `width × height` image;
/// `None` values are left out, and a cell with none takes the mean of the others.
fn grid_means(width: u32, height: u32, value: impl Fn(u32, u32) -> Option<f32>) -> Vec<f32> {
    let mut sum = vec![0.0f32; (GRID_W * GRID_H) as usize];
    let mut count = vec![0u32; sum.len()];
    for y in 0..height {
        let gy = (y * GRID_H / height).min(GRID_H - 1);
        for x in 0..width {
            if let Some(v) = value(x, y) {
                let gx = (x * GRID_W / width).min(GRID_W - 1);
                let i = (gy * GRID_W + gx) as usize;
                sum[i] += v;
                count[i] += 1;
            }
        }
    }
    let valid: Vec<f32> = sum.iter().zip(&count).filter(|(_, c)| **c > 0).map(|(s, c)| s / *c as f32).collect();
    let fill = if valid.is_empty() { 0.0 } else { valid.iter().sum::<f32>() / valid.len() as f32 };
    sum.iter().zip(&count).map(|(s, c)| if *c > 0 { s / *c as f32 } else { fill }).collect()
}

/// 3×3 binomial blur, edges clamped: PTAM's small blurry image, less sensitive to the exact cell borders.
fn blur(values: &[f32]) -> Vec<f32> {
    let (w, h) = (GRID_W as i32, GRID_H as i32);
    let at = |x: i32, y: i32| values[(y.clamp(0, h - 1) * w + x.clamp(0, w - 1)) as usize];
    let mut out = Vec::with_capacity(values.len());
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (dy, wy) in [(-1, 1.0), (0, 2.0), (1, 1.0)] {
                for (dx, wx) in [(-1, 1.0), (0, 2.0), (1, 1.0)] {
                    s += wx * wy * at(x + dx, y + dy);
                }
            }
            out.push(s / 16.0);
        }
    }
    out
}

/// Zero mean, unit length (all zeros when constant).
fn normalized(mut v: Vec<f32>) -> Vec<f32> {
    let mean = v.iter().sum::<f32>() / v.len().max(1) as f32;
    v.iter_mut().for_each(|x| *x -= mean);
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 1e-6 {
        v.iter_mut().for_each(|x| *x /= norm);
    } else {
        v.iter_mut().for_each(|x| *x = 0.0);
    }
    v
}

/// The descriptor of a colour image and a depth image of the same view (any resolutions).
pub fn descriptor(color: &ColorImage, depth: &DepthImage) -> Descriptor {
    let grey = grid_means(color.width, color.height, |x, y| {
        let [r, g, b] = *color.get(x, y);
        Some(super::luma_u8([r, g, b]))
    });
    let depth_means = grid_means(depth.width, depth.height, |x, y| {
        let d = *depth.get(x, y);
        (d > 0.0).then_some(d)
    });
    let half = std::f32::consts::FRAC_1_SQRT_2;
    let mut values: Vec<f32> = normalized(blur(&grey)).into_iter().map(|v| v * half).collect();
    values.extend(normalized(blur(&depth_means)).into_iter().map(|v| v * half));
    Descriptor(values)
}

/// Full-resolution pixel centre of archived depth cell (x, y) (see `graph::archive_view`).
fn archived_pixel(view: &ArchivedView, x: u32, y: u32) -> [f32; 2] {
    let s = view.depth_stride;
    let k = view.intrinsics;
    [((x * s + s / 2).min(k.width - 1)) as f32 + 0.5, ((y * s + s / 2).min(k.height - 1)) as f32 + 0.5]
}

/// What the localizer keeps of an archived view.
struct CachedView {
    world_from_camera: Affine3A,
    intrinsics: Intrinsics,
    descriptor: Descriptor,
    /// The view's depth as a world-frame cloud with normals.
    cloud: Cloud,
    /// Grey levels in [0, 1] at full resolution, and the archived depth grid with its stride.
    grey: Vec<f32>,
    depth: DepthImage,
    depth_stride: u32,
}

/// Two grey levels agree within this (in [0, 1]): JPEG and sensor noise are a few levels, a different
/// surface usually many more.
const GREY_TOLERANCE: f32 = 0.08;
/// A frame point is seen by a view when its depth there agrees within this, metres.
const VISIBLE_DEPTH: f32 = 0.05;

impl CachedView {
    /// Grey level of the view where world point `p` projects, when the view saw `p` itself (not something
    /// in front of it).
    fn grey_at(&self, p: Vec3) -> Option<f32> {
        let q = self.world_from_camera.inverse().transform_point3(p);
        if q.z <= 0.05 {
            return None;
        }
        let [u, v] = self.intrinsics.project(q);
        let (x, y) = (u.floor(), v.floor());
        if x < 0.0 || y < 0.0 || x >= self.intrinsics.width as f32 || y >= self.intrinsics.height as f32 {
            return None;
        }
        let (x, y) = (x as u32, y as u32);
        let s = self.depth_stride.max(1);
        let d = *self.depth.get((x / s).min(self.depth.width - 1), (y / s).min(self.depth.height - 1));
        if !(d > 0.0 && (d - q.z).abs() < VISIBLE_DEPTH) {
            return None;
        }
        Some(self.grey[(y * self.intrinsics.width + x) as usize])
    }
}

use super::MAX_DEPTH;

/// Views whose poses are closer than this to an already chosen candidate are not tried as a start: they
/// would start ICP from the same place.
const DISTINCT_TRANSLATION: f32 = 0.15;
const DISTINCT_ROTATION_RAD: f32 = 0.15;

/// An alignment needs this share of the frame's points as inliers: below, it explains too little of the
/// frame to be trusted (a third of the frame may have changed since the map, not more).
pub const MIN_FITNESS: f32 = 0.35;

/// The product of geometric fitness and photometric agreement an answer needs: a third of the frame
/// explained in both depth and colour.
pub const MIN_SCORE: f32 = 0.25;

/// An alignment whose normal equations are this badly conditioned leaves some motion free (a plane, a
/// corridor): it is refused rather than trusted.
pub const MIN_CONDITIONING: f64 = 1e-4;

/// The retrieval localizer, its cache of archived views and the map views rendered for the current session.
#[derive(Default)]
pub struct RetrievalLocalizer {
    top_k: usize,
    cache: HashMap<ViewKey, CachedView>,
    /// Views of the map rendered at sampled poses (see [`super::map_views`]), and the session they were
    /// rendered for: the map changes when a revisit updates it, so each revisit renders its own.
    rendered: Vec<CachedView>,
    rendered_for: Option<u32>,
}

/// A candidate start: an archived view, or a rendered view of the map (its index).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum ViewId {
    Archived(ViewKey),
    Rendered(usize),
}

impl RetrievalLocalizer {
    pub fn new(top_k: u32) -> Self {
        Self { top_k: top_k.max(1) as usize, ..Self::default() }
    }

    /// How many rendered map views the current session ranks.
    pub fn rendered_views(&self) -> usize {
        self.rendered.len()
    }

    fn view(&self, id: ViewId) -> &CachedView {
        match id {
            ViewId::Archived(key) => &self.cache[&key],
            ViewId::Rendered(i) => &self.rendered[i],
        }
    }

    /// Renders the map views of this session once, when the request carries the map.
    fn refresh_rendered(&mut self, request: &LocalizeRequest) {
        let Some(map) = request.map.as_ref() else { return };
        if self.rendered_for == Some(request.session) {
            return;
        }
        self.rendered_for = Some(request.session);
        let t0 = std::time::Instant::now();
        let cameras: Vec<Affine3A> = self.cache.values().map(|v| v.world_from_camera).collect();
        let poses = super::map_views::sample_poses(map, &cameras);
        let k = request.frame.intrinsics;
        // A quarter of the frame's resolution, and never below the descriptor's grid.
        let small = k.scaled_to((k.width / 4).max(GRID_W), (k.height / 4).max(GRID_H));
        let views = super::map_views::render_views(map, small, &poses);
        self.rendered = views
            .into_iter()
            .map(|v| {
                let grey = v.color.pixels.iter().map(|&c| super::luma_u8(c)).collect();
                let cloud = camera_cloud(&v.depth, &v.intrinsics, 1).transformed(&v.world_from_camera);
                CachedView {
                    world_from_camera: v.world_from_camera,
                    intrinsics: v.intrinsics,
                    descriptor: descriptor(&v.color, &v.depth),
                    cloud,
                    grey,
                    depth: v.depth,
                    depth_stride: 1,
                }
            })
            .collect();
        tracing::debug!(
            "retrieval: {} of {} sampled map views kept for session {} in {:.0} ms",
            self.rendered.len(),
            poses.len(),
            request.session,
            t0.elapsed().as_secs_f64() * 1e3
        );
    }

    /// Caches the archived views of earlier sessions not seen yet (JPEG decoding happens here, once per view).
    fn refresh(&mut self, request: &LocalizeRequest) {
        for (key, view) in request.archive.0.range(..ViewKey { session: request.session, frame: 0 }) {
            if self.cache.contains_key(key) {
                continue;
            }
            let Ok(decoded) = image::load_from_memory_with_format(&view.color_jpeg, image::ImageFormat::Jpeg) else {
                tracing::debug!("view {key:?}: colour not decodable; left out of retrieval");
                continue;
            };
            let rgb = decoded.to_rgb8();
            let color =
                ColorImage { width: rgb.width(), height: rgb.height(), pixels: rgb.pixels().map(|p| p.0).collect() };
            let descriptor = descriptor(&color, &view.depth);
            let grey = color.pixels.iter().map(|&c| super::luma_u8(c)).collect();
            let cloud =
                icp::cloud_from_grid(&view.depth, &view.intrinsics, |x, y| archived_pixel(view, x, y), 1, MAX_DEPTH)
                    .transformed(&view.world_from_camera);
            self.cache.insert(
                *key,
                CachedView {
                    world_from_camera: view.world_from_camera,
                    intrinsics: view.intrinsics,
                    descriptor,
                    cloud,
                    grey,
                    depth: view.depth.clone(),
                    depth_stride: view.depth_stride,
                },
            );
        }
    }

    /// The archived views most similar to the frame, best first, without near-duplicates.
    pub fn candidates(&mut self, request: &LocalizeRequest) -> Vec<(ViewKey, f32)> {
        self.refresh(request);
        let query = descriptor(&request.frame.color, &request.frame.depth);
        let ranked: Vec<(ViewId, f32)> =
            self.cache.iter().map(|(k, v)| (ViewId::Archived(*k), v.descriptor.similarity(&query))).collect();
        self.best_distinct(ranked)
            .into_iter()
            .filter_map(|(id, score)| match id {
                ViewId::Archived(key) => Some((key, score)),
                ViewId::Rendered(_) => None,
            })
            .collect()
    }

    /// The top-k archived views and the top-k rendered map views, each ranked on its own: a render is
    /// smoother than a frame, so the two kinds' similarities are not comparable. The map views are rendered
    /// when the request carries the map; once rendered for this session they are ranked in every later
    /// request of it (they cost nothing more), never in another session's (its map has changed).
    fn all_candidates(&mut self, request: &LocalizeRequest) -> Vec<(ViewId, f32)> {
        let mut chosen: Vec<(ViewId, f32)> =
            self.candidates(request).into_iter().map(|(k, s)| (ViewId::Archived(k), s)).collect();
        self.refresh_rendered(request);
        if self.rendered_for == Some(request.session) && !self.rendered.is_empty() {
            let query = descriptor(&request.frame.color, &request.frame.depth);
            let ranked: Vec<(ViewId, f32)> = self
                .rendered
                .iter()
                .enumerate()
                .map(|(i, v)| (ViewId::Rendered(i), v.descriptor.similarity(&query)))
                .collect();
            chosen.extend(self.best_distinct(ranked));
        }
        chosen
    }

    /// The `top_k` best of `ranked`, without views whose poses nearly coincide.
    fn best_distinct(&self, mut ranked: Vec<(ViewId, f32)>) -> Vec<(ViewId, f32)> {
        let order = |id: &ViewId| match id {
            ViewId::Archived(k) => (0, k.session as usize, k.frame),
            ViewId::Rendered(i) => (1, 0, *i),
        };
        ranked.sort_by(|a, b| b.1.total_cmp(&a.1).then(order(&a.0).cmp(&order(&b.0))));
        let mut chosen: Vec<(ViewId, f32)> = Vec::new();
        for (id, score) in ranked {
            if chosen.len() == self.top_k {
                break;
            }
            let pose = self.view(id).world_from_camera;
            let distinct = chosen.iter().all(|(c, _)| {
                let other = self.view(*c).world_from_camera;
                let d = Vec3::from(pose.translation - other.translation).length();
                let angle = super::rotation_angle(&pose, &other);
                d > DISTINCT_TRANSLATION || angle > DISTINCT_ROTATION_RAD
            });
            if distinct {
                chosen.push((id, score));
            }
        }
        chosen
    }
}

impl RetrievalLocalizer {
    /// Share of the frame's sampled points that, under `pose`, land where a candidate view saw the same
    /// surface with the same grey level. Geometry alone cannot tell a room from its mirror image or its
    /// half-turn (a box room aligns either way); colour can.
    fn photometric_agreement(&self, frame: &Frame, pose: &Affine3A, candidates: &[(ViewId, f32)]) -> f32 {
        let k = frame.intrinsics;
        let (mut agree, mut seen) = (0u32, 0u32);
        for y in (0..frame.depth.height).step_by(4) {
            for x in (0..frame.depth.width).step_by(4) {
                let d = *frame.depth.get(x, y);
                if !(d > 0.0 && d <= MAX_DEPTH) {
                    continue;
                }
                let p = pose.transform_point3(k.unproject(x as f32 + 0.5, y as f32 + 0.5, d));
                let observed = super::luma_u8(*frame.color.get(x, y));
                let mut visible = false;
                let mut matched = false;
                for (id, _) in candidates {
                    if let Some(g) = self.view(*id).grey_at(p) {
                        visible = true;
                        if (g - observed).abs() <= GREY_TOLERANCE {
                            matched = true;
                            break;
                        }
                    }
                }
                seen += visible as u32;
                agree += matched as u32;
            }
        }
        if seen == 0 { 0.0 } else { agree as f32 / seen as f32 }
    }
}

/// The frame's depth as a camera-frame cloud, sampled every 4 pixels (80×60 at 320×240: ICP's finest level
/// needs no more).
pub fn frame_cloud(frame: &Frame) -> Cloud {
    camera_cloud(&frame.depth, &frame.intrinsics, 4)
}

/// A full-resolution depth image as a camera-frame cloud (pixel centres at +0.5), every `step` pixels.
pub fn camera_cloud(depth: &DepthImage, intrinsics: &Intrinsics, step: u32) -> Cloud {
    icp::cloud_from_grid(depth, intrinsics, |x, y| [x as f32 + 0.5, y as f32 + 0.5], step, MAX_DEPTH)
}

impl CoarseLocalizer for RetrievalLocalizer {
    fn name(&self) -> &str {
        "retrieval"
    }

    fn localize(&mut self, request: &LocalizeRequest) -> Result<Option<CoarsePose>, LocalizeError> {
        let candidates = self.all_candidates(request);
        if candidates.is_empty() {
            return Ok(None);
        }
        let mut target = Cloud::default();
        for (id, _) in &candidates {
            target.extend(&self.view(*id).cloud);
        }
        let source = frame_cloud(request.frame);
        // (alignment, geometric fitness × photometric agreement)
        let mut found_poses: Vec<(icp::Alignment, f32)> = Vec::new();
        for (id, _) in &candidates {
            let start = self.view(*id).world_from_camera;
            let Some(found) = icp::align(&source, &target, start, &DEFAULT_SCHEDULE) else { continue };
            if found.conditioning < MIN_CONDITIONING || found.fitness < MIN_FITNESS {
                continue;
            }
            let score =
                found.fitness * self.photometric_agreement(request.frame, &found.world_from_camera, &candidates);
            if score < MIN_SCORE {
                continue;
            }
            // Two starts that converged to the same pose are one answer.
            let same = |a: &icp::Alignment| {
                Vec3::from(a.world_from_camera.translation - found.world_from_camera.translation).length() < 0.05
                    && super::rotation_angle(&a.world_from_camera, &found.world_from_camera) < 0.05
            };
            match found_poses.iter_mut().find(|(a, _)| same(a)) {
                Some(existing) if existing.1 >= score => {}
                Some(existing) => *existing = (found, score),
                None => found_poses.push((found, score)),
            }
        }
        found_poses.sort_by(|a, b| b.1.total_cmp(&a.1));
        let Some(&(best, score)) = found_poses.first() else { return Ok(None) };
        Ok(Some(CoarsePose {
            world_from_camera: best.world_from_camera,
            fitness: score,
            views: candidates
                .iter()
                .filter_map(|(id, _)| match id {
                    ViewId::Archived(key) => Some(*key),
                    ViewId::Rendered(_) => None,
                })
                .collect(),
            alternatives: found_poses[1..].iter().map(|(a, _)| a.world_from_camera).collect(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn descriptors_are_unit_length_and_tell_views_apart() {
        let mut color = ColorImage::filled(80, 60, [0, 0, 0]);
        let depth = DepthImage::filled(80, 60, 2.0);
        for y in 0..60 {
            for x in 0..40 {
                color.pixels[y * 80 + x] = [255, 255, 255];
            }
        }
        let a = descriptor(&color, &depth);
        let norm: f32 = a.0.iter().map(|v| v * v).sum();
        // The depth half is constant (zeros), the grey half unit length weighted 1/√2.
        assert!((norm - 0.5).abs() < 1e-4, "{norm}");
        let mut mirrored = color.clone();
        for y in 0..60 {
            for x in 0..80 {
                mirrored.pixels[y * 80 + x] = color.pixels[y * 80 + 79 - x];
            }
        }
        let b = descriptor(&mirrored, &depth);
        assert!(a.similarity(&a) > b.similarity(&a) + 0.5);
    }
}
