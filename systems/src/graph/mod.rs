//! The Graph stage (paper Sec. III-D): scene-graph nodes built from the live instances, their best views,
//! captions and roles, and the Asset → Ordinary hierarchy. The graph is rebuilt every `graph.every_frames`
//! frames and at the end of every session; the configured captioner (a VLM, say) runs at session ends, the
//! offline one for the nodes a periodic build sees first.

pub mod adopt;
pub mod best_view;
pub mod bounds;
pub mod hierarchy;
pub mod mask_extent;
pub mod masked_view;
pub mod offline;
pub mod roles;
pub mod round;
pub mod silhouette;

use bevy_ecs::prelude::*;
use dgsg_components::backend::{CaptionRequest, Captioner, CaptionerBackend, Description};
use dgsg_components::frame::FeedStatus;
use dgsg_components::gaussian::rgb_from_sh0;
use dgsg_components::graph::{BestView, GraphNode, GraphParent, NodeOf, ParentRelation, Relation};
use dgsg_components::instance::{Born, DetectionCount, InstanceId, Observations};
use dgsg_components::keyframe::{ArchivedView, ViewArchive, ViewKey};
use dgsg_components::scene::SplatScene;
use dgsg_components::voxel::{VoxelBlock, VoxelIndex};
use dgsg_components::{Config, CurrentFrame};
use glam::Vec3;
use std::collections::HashMap;

use hierarchy::{HierarchyNode, assign_parents, rest_on_support, surface_under};

/// How far over the mapped floor a box that rests on nothing else may start and still stand on the floor:
/// furniture legs and a pot's foot leave 5–15 cm of a floor-standing thing's bottom unmapped, and nothing
/// fixed to a wall hangs that low (sockets and skirting are part of the wall).
const FLOOR_REACH: f32 = 0.15;

/// Archived depth keeps every 4th pixel in x and y: enough to tell which Gaussians a view saw, at 1/16 of
/// the memory.
const ARCHIVE_DEPTH_STRIDE: u32 = 4;
/// Below this share of its masks covered by its box (in the best of the views near the centroid), an
/// instance is a fragment and gets no node; see `build_scene_graph`.
const FRAGMENT_COVERAGE: f32 = 0.25;

/// JPEG quality of archived colour images: high enough that a captioner sees what the camera saw.
const ARCHIVE_JPEG_QUALITY: u8 = 90;

/// An archived view's colour as baseline JPEG: quality [`ARCHIVE_JPEG_QUALITY`], chroma at half resolution
/// in x and y (4:2:0, averaged: colour names, masks' mean colours and grey-level descriptors barely see it,
/// and it halves the chroma's bytes) and the standard Huffman tables. Tables fitted to the image would save
/// another 5 %, but the `image` crate's decoder (zune-jpeg 0.5) misreads this encoder's optimized tables
/// with 4:2:0 (PSNR 7 dB where libjpeg reads 36 dB), and every reader of a saved map decodes through it.
/// The archive is most of a saved map after the Gaussians (docs/BENCHMARKS.md, "Saved maps").
pub fn archive_jpeg(color: &dgsg_components::image::ColorImage) -> Result<Vec<u8>, String> {
    let (Ok(width), Ok(height)) = (u16::try_from(color.width), u16::try_from(color.height)) else {
        return Err(format!("{}×{} is beyond JPEG's 65535 pixels a side", color.width, color.height));
    };
    let mut jpeg = Vec::new();
    let mut encoder = jpeg_encoder::Encoder::new(&mut jpeg, ARCHIVE_JPEG_QUALITY);
    encoder.set_sampling_factor(jpeg_encoder::SamplingFactor::R_4_2_0);
    encoder.set_chroma_subsampling_method(jpeg_encoder::ChromaSubsamplingMethod::Average);
    encoder.set_optimized_huffman_tables(false);
    encoder
        .encode(color.pixels.as_flattened(), width, height, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| e.to_string())?;
    Ok(jpeg)
}

/// A description and what it was made from, so a node is described again only when that changes.
#[derive(Clone, Debug)]
struct CachedDescription {
    best_frame: Option<ViewKey>,
    by_configured: bool,
    description: Description,
}

/// The Graph stage's memory.
#[derive(Resource, Default, Debug)]
pub struct GraphState {
    /// Builds so far (the Log stage logs the graph when this changes).
    pub builds: u32,
    descriptions: HashMap<u32, CachedDescription>,
    /// The colour each instance's mask showed in a view (`None`: too few pixels), kept across builds: a
    /// node keeps its best view for many builds, and decoding the view's JPEG each time is the cost.
    observed_colors: HashMap<(u32, ViewKey), Option<[f32; 3]>>,
}

/// A node's cached description as a saved map keeps it: the configured captioner (a VLM, say) is not asked
/// again after a load for a node whose best view did not change.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SavedDescription {
    pub id: u32,
    pub best_frame: Option<ViewKey>,
    pub by_configured: bool,
    #[serde(flatten)]
    pub description: Description,
}

impl GraphState {
    /// The cached descriptions, in id order.
    pub fn saved_descriptions(&self) -> Vec<SavedDescription> {
        let mut out: Vec<SavedDescription> = self
            .descriptions
            .iter()
            .map(|(&id, c)| SavedDescription {
                id,
                best_frame: c.best_frame,
                by_configured: c.by_configured,
                description: c.description.clone(),
            })
            .collect();
        out.sort_by_key(|d| d.id);
        out
    }

    /// The state of a loaded map: its build count and cached descriptions (observed colours are recomputed).
    pub fn restored(builds: u32, descriptions: Vec<SavedDescription>) -> Self {
        Self {
            builds,
            descriptions: descriptions
                .into_iter()
                .map(|d| {
                    let cached = CachedDescription {
                        best_frame: d.best_frame,
                        by_configured: d.by_configured,
                        description: d.description,
                    };
                    (d.id, cached)
                })
                .collect(),
            observed_colors: HashMap::new(),
        }
    }
}

/// Run condition of the graph build: every `graph.every_frames` ingested frames, and at a session's end.
pub fn graph_build_due(config: Res<Config>, current: Res<CurrentFrame>, status: Res<FeedStatus>) -> bool {
    if status.ended {
        return status.error.is_none();
    }
    let every = config.graph.every_frames as usize;
    current.frame.is_some() && every > 0 && status.frames.is_multiple_of(every)
}

/// Keeps the current frame's pose, reduced depth and compressed colour for best views. Only frames with
/// observations are kept: no instance can have its best view elsewhere.
pub fn archive_view(current: Res<CurrentFrame>, status: Res<FeedStatus>, mut archive: ResMut<ViewArchive>) {
    let Some(frame) = current.frame.as_ref() else {
        return;
    };
    let Some(world_from_camera) = frame.world_from_camera else {
        return;
    };
    if current.observations.is_empty() {
        return;
    }
    let stride = ARCHIVE_DEPTH_STRIDE;
    let (w, h) = (frame.depth.width.div_ceil(stride), frame.depth.height.div_ceil(stride));
    let mut depth = dgsg_components::image::DepthImage::filled(w, h, 0.0);
    for y in 0..h {
        for x in 0..w {
            // The cell's centre pixel (clamped at the ragged right and bottom edges).
            let (sx, sy) = (
                (x * stride + stride / 2).min(frame.depth.width - 1),
                (y * stride + stride / 2).min(frame.depth.height - 1),
            );
            let i = depth.index(x, y);
            depth.pixels[i] = *frame.depth.get(sx, sy);
        }
    }
    let color_jpeg = archive_jpeg(&frame.color).unwrap_or_else(|e| {
        tracing::warn!("frame {}: colour image not archived: {e}", frame.index);
        Vec::new()
    });
    archive.0.insert(
        status.view_key(frame.index),
        ArchivedView { world_from_camera, intrinsics: frame.intrinsics, depth, depth_stride: stride, color_jpeg },
    );
}

/// An instance's Gaussians as the graph sees them: centres and half extents (`graph.box_sigmas`), with the
/// votes their voxel gave the instance.
#[derive(Default)]
struct InstanceGaussians {
    voted: Vec<((Vec3, Vec3), bounds::VoxelSupport)>,
    /// Gaussians of larger instances in voxels that also voted for this one (see `instance_gaussians`).
    borrowed: Vec<((Vec3, Vec3), bounds::VoxelSupport)>,
    color_sum: Vec3,
}

/// The Gaussians of an instance that its node's geometry uses (see [`bounds::consistently_voted`]).
struct Supported {
    centers: Vec<Vec3>,
    half_extents: Vec<Vec3>,
}

/// What [`Supported::within_masks`] keeps where the masks say nothing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum MaskFilter {
    /// Only what the masks cover: nothing when the check is off (Gaussians borrowed from other instances
    /// need the masks' word).
    Strict,
    /// The instance's own Gaussians: all when the check is off or would leave none.
    Lenient,
}

impl Supported {
    fn of(owned: &InstanceGaussians, config: &dgsg_components::config::GraphConfig) -> Self {
        Self::consistent(&owned.voted, config)
    }

    /// The borrowed Gaussians (see `instance_gaussians`) that pass the same test.
    fn borrowed(owned: &InstanceGaussians, config: &dgsg_components::config::GraphConfig) -> Self {
        Self::consistent(&owned.borrowed, config)
    }

    fn consistent(
        voted: &[((Vec3, Vec3), bounds::VoxelSupport)],
        config: &dgsg_components::config::GraphConfig,
    ) -> Self {
        let kept = bounds::consistently_voted(voted, config.min_vote_share, config.min_voxel_votes);
        let (centers, half_extents) = kept.into_iter().unzip();
        Self { centers, half_extents }
    }

    /// Only the Gaussians the instance's masks cover (see [`silhouette`]) in its checked `sessions`' views
    /// (see [`silhouette::checked_views`]). With [`MaskFilter::Strict`], none when the check is off; with
    /// [`MaskFilter::Lenient`], all as they were when the check is off (`graph.mask_share` = 0) or would
    /// leave nothing (masks and map that disagree everywhere, as a pose far off would make them: the votes
    /// stand).
    fn within_masks(
        self,
        filter: MaskFilter,
        observations: &[dgsg_components::instance::ViewObservation],
        sessions: &[Vec<usize>],
        archive: &ViewArchive,
        config: &dgsg_components::config::GraphConfig,
    ) -> Self {
        match (self.mask_verdicts(filter, observations, sessions, archive, config), filter) {
            (Some(keep), MaskFilter::Strict) => self.keep(&keep),
            (Some(keep), MaskFilter::Lenient) if keep.contains(&true) => self.keep(&keep),
            (None, MaskFilter::Strict) => Self { centers: Vec::new(), half_extents: Vec::new() },
            (_, MaskFilter::Lenient) => self,
        }
    }

    /// Per Gaussian, whether the masks cover it; `None` when the check is off. [`MaskFilter::Strict`], for
    /// another instance's Gaussians, asks views that saw it on their measured surface, inside the mask a
    /// pixel off its outline ([`silhouette::seen_inside_by_sessions`] with
    /// [`silhouette::Inside::OffOutline`]). With the own Gaussians' test (unseen kept, a pixel of outline
    /// reach) the living room's mug took the side table's top in front of it (its box 4.1 cm too far forward
    /// on a recording along another path, 0.5 cm short with this test); with the mask's outline pixel, where
    /// a dilated mask takes what an occlusion edge puts beside the object in the image, a book took the
    /// shelf's back panel 10 cm behind it (11.4 cm too deep, 1.4 cm).
    fn mask_verdicts(
        &self,
        filter: MaskFilter,
        observations: &[dgsg_components::instance::ViewObservation],
        sessions: &[Vec<usize>],
        archive: &ViewArchive,
        config: &dgsg_components::config::GraphConfig,
    ) -> Option<Vec<bool>> {
        let share = config.mask_share;
        (share > 0.0).then(|| match filter {
            MaskFilter::Lenient => {
                silhouette::covered_by_sessions(&self.centers, observations, sessions, archive, share)
            }
            MaskFilter::Strict => {
                let inside = silhouette::Inside::OffOutline;
                silhouette::seen_inside_by_sessions(&self.centers, observations, sessions, archive, share, 1, inside)
            }
        })
    }

    fn keep(self, keep: &[bool]) -> Self {
        let (centers, half_extents) =
            self.centers.into_iter().zip(self.half_extents).zip(keep).filter(|(_, k)| **k).map(|(g, _)| g).unzip();
        Self { centers, half_extents }
    }

    fn node_box(&self, config: &dgsg_components::config::GraphConfig) -> Option<(Vec3, Vec3)> {
        bounds::extent_box(&self.centers, &self.half_extents, config.box_quantile)
    }
}

/// A node before it is written to the world.
struct Draft {
    instance: Entity,
    id: u32,
    min: Vec3,
    max: Vec3,
    center: Vec3,
    best_view: Option<BestView>,
    description: Description,
}

/// The most frequent detector label of an instance's views (ties: the one seen first).
pub(crate) fn perceived_category(observations: &Observations) -> Option<String> {
    let mut counts: Vec<(&str, u32)> = Vec::new();
    for label in observations.0.iter().filter_map(|o| o.label.as_deref()) {
        match counts.iter_mut().find(|(l, _)| *l == label) {
            Some((_, n)) => *n += 1,
            None => counts.push((label, 1)),
        }
    }
    let max = counts.iter().map(|c| c.1).max()?;
    counts.into_iter().find(|c| c.1 == max).map(|c| c.0.to_string())
}

/// `Description::source` of a description the offline captioner made because the configured one failed.
pub const FALLBACK_SOURCE: &str = "offline (fallback)";

/// One node to describe with the configured captioner.
struct CaptionJob {
    draft: usize,
    id: u32,
    best_frame: Option<ViewKey>,
    perceived: Option<String>,
    color: [f32; 3],
    size: [f32; 3],
    masked: Option<dgsg_components::image::ColorImage>,
}

impl CaptionJob {
    fn request(&self) -> CaptionRequest<'_> {
        CaptionRequest {
            instance_id: self.id,
            perceived_category: self.perceived.as_deref(),
            color: self.color,
            size: self.size,
            masked_view: self.masked.as_ref(),
        }
    }
}

/// Describes the nodes of `requests` with `captioner` on up to `concurrency` threads (a VLM server answers
/// several requests at once, and each takes seconds), within `deadline` for the whole pass. A failed or
/// panicking request gets the offline description, marked as a fallback, with a warning; nodes not
/// described by the deadline get it too, with one warning naming how many. The results keep the order of
/// `requests`.
///
/// The deadline is kept by not starting a node after it and by handing it to
/// [`Captioner::describe_until`], which bounds each request by the time left. The threads are scoped, not
/// detached: the captioner is borrowed from the world, which a detached thread stuck in a request could
/// outlive, and a bounded request leaves nothing running against the server once the pass returns.
pub fn describe_concurrently(
    captioner: &dyn Captioner,
    offline: &offline::OfflineCaptioner,
    requests: &[CaptionRequest],
    concurrency: usize,
    deadline: std::time::Duration,
) -> Vec<Description> {
    let started = std::time::Instant::now();
    // A deadline beyond what an `Instant` can hold is no deadline; a year stands in for it.
    let deadline = started.checked_add(deadline).unwrap_or(started + std::time::Duration::from_secs(365 * 86_400));
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<std::sync::Mutex<Option<Description>>> = requests.iter().map(|_| Default::default()).collect();
    std::thread::scope(|scope| {
        for _ in 0..concurrency.clamp(1, requests.len().max(1)) {
            scope.spawn(|| {
                while std::time::Instant::now() < deadline {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(request) = requests.get(i) else { break };
                    let Some(description) = describe_one(captioner, offline, request, deadline) else { continue };
                    if let Ok(mut slot) = results[i].lock() {
                        *slot = Some(description);
                    }
                }
            });
        }
    });
    let mut late = 0;
    let described: Vec<Description> = results
        .into_iter()
        .zip(requests)
        .map(|(slot, request)| {
            slot.into_inner().ok().flatten().unwrap_or_else(|| {
                late += 1;
                fallback(offline, request)
            })
        })
        .collect();
    if late > 0 {
        tracing::warn!(
            "captioner {}: the pass's deadline (graph.caption_deadline_s) passed after {:.1} s with {late} of {} nodes not described; they keep their offline description",
            captioner.name(),
            started.elapsed().as_secs_f64(),
            requests.len()
        );
    }
    described
}

/// One node's description; `None` when the captioner failed because the deadline passed (the pass counts
/// those and warns once).
fn describe_one(
    captioner: &dyn Captioner,
    offline: &offline::OfflineCaptioner,
    request: &CaptionRequest,
    deadline: std::time::Instant,
) -> Option<Description> {
    let outcome =
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| captioner.describe_until(request, deadline)));
    let id = request.instance_id;
    match outcome {
        Ok(Ok(d)) => Some(d),
        Ok(Err(_)) if std::time::Instant::now() >= deadline => None,
        Ok(Err(e)) => {
            tracing::warn!("instance {id}: captioner {} failed ({e}); using the offline description", captioner.name());
            Some(fallback(offline, request))
        }
        Err(_) => {
            tracing::warn!("instance {id}: captioner {} panicked; using the offline description", captioner.name());
            Some(fallback(offline, request))
        }
    }
}

fn fallback(offline: &offline::OfflineCaptioner, request: &CaptionRequest) -> Description {
    let mut d = offline.description(request);
    d.source = FALLBACK_SOURCE.into();
    d
}

/// How `instance_gaussians` reads an instance's Gaussians.
#[derive(Clone, Copy)]
struct Selection {
    /// `graph.box_sigmas`.
    box_sigmas: f32,
    /// The instance's detections, which cap each voxel's `seen`; `None`: uncapped.
    detections: Option<u32>,
    /// Whether larger instances' Gaussians in the voxels are borrowed (`graph.share_voxels`).
    borrow_shared: bool,
}

type InstanceItem<'a> = (Entity, &'a InstanceId, &'a DetectionCount, &'a Observations);

/// An instance's Gaussians from the scene, each with the votes its seeding voxel gave the instance. Only the
/// blocks the instance voted in are walked (a Gaussian of the instance was seeded, or re-labelled, by a voxel
/// that voted for it).
fn instance_gaussians(
    instance: Entity,
    id: u32,
    scene: &SplatScene,
    voxel_index: &VoxelIndex,
    blocks: &Query<&VoxelBlock>,
    selection: Selection,
) -> InstanceGaussians {
    let Selection { box_sigmas, detections, borrow_shared } = selection;
    let rows = scene.rows_of(instance);
    let mut support: bevy_ecs::entity::EntityHashMap<bounds::VoxelSupport> = Default::default();
    let mut borrowed: Vec<(u32, bounds::VoxelSupport)> = Vec::new();
    for block in voxel_index.blocks_of(id) {
        let Ok(block) = blocks.get(block) else { continue };
        for voxel in block.voxels.iter() {
            let Some(g) = voxel.gaussian else { continue };
            let slot = voxel.candidate_ids.iter().position(|&c| c == id);
            let votes = slot.map_or(0, |k| voxel.candidate_hits[k]);
            // With `detections` (the instance's detection count) a voxel's `seen` counts at most the frames
            // that could have voted for the instance: an instance that arrived after the first session (a
            // laptop put on a table that the mapping session saw 40 times) was not there in the frames before,
            // and an object that a detector sees only from close by (the living room's mug on its side table,
            // 30–80 pixels, detected in 5 frames of the 80 that saw its voxels) was not detected in the others:
            // without the cap, neither had a voxel voted in half the frames that saw it, and got no node.
            let seen = detections.map_or(voxel.seen, |detections| voxel.seen.min(detections));
            let row = scene.row(g);
            let owner = row.and_then(|r| scene.instance(r));
            if owner != Some(instance) {
                // A voxel holds one Gaussian, labelled with the instance that voted most for it; a small
                // object's voxels are shared with what it stands on or beside (the living room's mug on its
                // side table: 18 of the Gaussians in its box were the table's, 15 its own, and its box was
                // 4 × 3 cm for 9 × 9). A larger instance's Gaussian is borrowed for this one's box when the
                // voxel voted for it consistently (the same test as for its own). Never a smaller one's: a
                // desk that borrowed its keyboard's and laptop's Gaussians grew its top, and they rested
                // on it above their true place.
                if borrow_shared
                    && votes > 0
                    && let (Some(row), Some(owner)) = (row, owner)
                    && scene.rows_of(owner).len() > rows.len()
                {
                    borrowed.push((row, bounds::VoxelSupport { votes, seen }));
                }
                continue;
            }
            support.insert(g, bounds::VoxelSupport { votes, seen });
        }
    }
    let params = scene.params();
    let mut out = InstanceGaussians::default();
    for &row in rows {
        let mean = Vec3::from(params.means[row as usize]);
        if !mean.is_finite() {
            continue;
        }
        let s = support.get(&scene.entity(row)).copied().unwrap_or(bounds::VoxelSupport { votes: 0, seen: 0 });
        let row = row as usize;
        let half = half_extent_of_row(params, row, box_sigmas);
        out.voted.push(((mean, half), s));
        out.color_sum += rgb_from_sh0(Vec3::from(params.sh0[row])).clamp(Vec3::ZERO, Vec3::ONE);
    }
    for (row, s) in borrowed {
        let row = row as usize;
        let mean = Vec3::from(params.means[row]);
        if mean.is_finite() {
            let half = half_extent_of_row(params, row, box_sigmas);
            out.borrowed.push(((mean, half), s));
        }
    }
    out
}

/// The half extent a node's box reaches from the Gaussian in scene row `row` (see [`bounds::half_extent`]).
fn half_extent_of_row(params: &dgsg_components::splat::GaussianParams, row: usize, box_sigmas: f32) -> Vec3 {
    bounds::half_extent(params.log_scales[row], params.rotations[row], box_sigmas)
}

/// The map's Gaussians without an instance, hashed by `cell` (see [`adopt::Unlabelled`]).
fn unlabelled_gaussians(scene: &SplatScene, cell: f32) -> adopt::Unlabelled {
    let means = &scene.params().means;
    let (rows, centers) = scene
        .instances_of_rows()
        .iter()
        .enumerate()
        .filter(|(_, instance)| instance.is_none())
        .map(|(row, _)| (row as u32, Vec3::from(means[row])))
        .filter(|(_, mean)| mean.is_finite())
        .unzip();
    adopt::Unlabelled::new(rows, centers, cell)
}

/// The unlabelled Gaussians `instance`'s masks cover, grown from its own `seeds` (see [`adopt`]), with the
/// half extents a node's box reaches (`box_sigmas`).
fn adopted_gaussians(
    unlabelled: &adopt::Unlabelled,
    seeds: &[Vec3],
    observations: &[dgsg_components::instance::ViewObservation],
    sessions: &[Vec<usize>],
    archive: &ViewArchive,
    scene: &SplatScene,
    box_sigmas: f32,
) -> Supported {
    let taken = unlabelled.grow(seeds, adopt::MAX_ROUNDS, |centers| {
        let inside = silhouette::Inside::Mask;
        silhouette::seen_inside_by_sessions(
            centers,
            observations,
            sessions,
            archive,
            adopt::SHARE,
            adopt::MIN_VIEWS,
            inside,
        )
    });
    let params = scene.params();
    let centers = taken.iter().map(|&i| unlabelled.centers[i as usize]).collect();
    let half_extents = taken
        .iter()
        .map(|&i| {
            let row = unlabelled.rows[i as usize] as usize;
            half_extent_of_row(params, row, box_sigmas)
        })
        .collect();
    Supported { centers, half_extents }
}

/// An instance's box from its Gaussians whose voxels consistently voted for it (see
/// [`bounds::consistently_voted`]), their ends (`graph.box_sigmas`) between the `graph.box_quantile`
/// quantiles per axis (see [`bounds::extent_box`]). `None` when none is consistently voted. Its graph node's
/// box starts from the same, then also leaves out what the instance's masks do not cover and rests on its
/// support (see `build_scene_graph`), which need the observations and the hierarchy.
pub fn instance_box(
    instance: Entity,
    id: u32,
    scene: &SplatScene,
    voxel_index: &VoxelIndex,
    blocks: &Query<&VoxelBlock>,
    config: &dgsg_components::config::GraphConfig,
) -> Option<(Vec3, Vec3)> {
    // With `seen` uncapped (its graph node caps it by the detections, see `build_scene_graph`): DetectChange
    // and removals read this box of earlier sessions' instances, and the move check of an addition reads its
    // size from it as before; capping there too is not measured yet.
    let selection = Selection { box_sigmas: config.box_sigmas, detections: None, borrow_shared: false };
    let owned = instance_gaussians(instance, id, scene, voxel_index, blocks, selection);
    Supported::of(&owned, config).node_box(config)
}

/// The Graph stage's build: nodes for the live instances that own Gaussians and were detected at least
/// `graph.min_detections` times, their best views and
/// descriptions, and the hierarchy; nodes of instances that are gone are despawned.
#[allow(clippy::too_many_arguments)]
pub fn build_scene_graph(
    mut commands: Commands,
    config: Res<Config>,
    status: Res<FeedStatus>,
    mut state: ResMut<GraphState>,
    archive: Res<ViewArchive>,
    captioner: Option<Res<CaptionerBackend>>,
    scene: Res<SplatScene>,
    voxel_index: Res<VoxelIndex>,
    instances: Query<InstanceItem>,
    nodes: Query<(Entity, &NodeOf)>,
    blocks: Query<&VoxelBlock>,
    born: Query<&Born>,
) {
    let final_build = status.ended;
    let offline = offline::OfflineCaptioner::new(&config.graph);
    // The configured captioner runs at session ends; periodic builds describe new nodes offline and keep
    // every other description, so a slow model is asked once per node and session.
    let configured: Option<&dyn Captioner> = captioner.as_deref().map(|c| c.0.as_ref());

    let confirmed: Vec<_> =
        instances.iter().filter(|(_, _, detections, _)| detections.confirmed(config.graph.min_detections)).collect();
    let by_instance: HashMap<Entity, InstanceGaussians> = confirmed
        .iter()
        .map(|&(entity, id, detections, _)| {
            let selection = Selection {
                box_sigmas: config.graph.box_sigmas,
                detections: Some(detections.0),
                borrow_shared: config.graph.share_voxels,
            };
            let owned = instance_gaussians(entity, id.0, &scene, &voxel_index, &blocks, selection);
            (entity, owned)
        })
        .filter(|(_, g)| !g.voted.is_empty())
        .collect();
    // The views each instance's geometry is checked against, per session since it stands where it is (its
    // `Born` session on): the mask check, the borrowed Gaussians' and the growth to the masks read them.
    let checked: HashMap<Entity, Vec<Vec<usize>>> = confirmed
        .iter()
        .filter(|(entity, ..)| by_instance.contains_key(entity))
        .map(|&(entity, _, _, observations)| {
            let placed_in = born.get(entity).map_or(0, |b| b.session);
            (entity, silhouette::checked_views(&observations.0, placed_in, config.graph.mask_views as usize))
        })
        .collect();
    let supported: HashMap<Entity, Supported> = confirmed
        .iter()
        .filter_map(|&(entity, _, _, observations)| {
            let kept = Supported::of(by_instance.get(&entity)?, &config.graph);
            Some((
                entity,
                kept.within_masks(MaskFilter::Lenient, &observations.0, checked.get(&entity)?, &archive, &config.graph),
            ))
        })
        .collect();
    // Used only where the instance's own Gaussians already make a node (below): a fragment that owns none
    // of its voxels' Gaussians stays without one, or the graph would hold its object twice (the living
    // room's revisit: one duplicate when borrowing could make a node).
    let borrowed: HashMap<Entity, Supported> = confirmed
        .iter()
        .filter_map(|&(entity, _, _, observations)| {
            let owned = by_instance.get(&entity).filter(|o| !o.borrowed.is_empty())?;
            let sessions = checked.get(&entity)?;
            // A borrowed Gaussian needs the instance's masks to show it: it is another object's too.
            let kept = Supported::borrowed(owned, &config.graph).within_masks(
                MaskFilter::Strict,
                &observations.0,
                sessions,
                &archive,
                &config.graph,
            );
            (!kept.centers.is_empty()).then_some((entity, kept))
        })
        .collect();

    // The unlabelled Gaussians, for the instances that make a node to adopt from (see `adopt`).
    let unlabelled =
        config.graph.adopt_unlabelled.then(|| unlabelled_gaussians(&scene, adopt::STEP_VOXELS * config.voxel.size));

    let round_categories = round::categories(&config.graph.round_categories);
    let k = config.graph.top_k_views as usize;
    // Best views decoded at most once per build (several nodes often share one), and only for colours not
    // kept from an earlier build.
    let mut decoded_views: HashMap<ViewKey, Option<image::RgbImage>> = HashMap::new();
    let mut drafts: Vec<Draft> = Vec::new();
    let mut jobs: Vec<CaptionJob> = Vec::new();
    for &(entity, id, _, observations) in &confirmed {
        let (Some(owned), Some(kept)) = (by_instance.get(&entity), supported.get(&entity)) else {
            continue;
        };
        let centers = &kept.centers;
        // No consistently voted Gaussian: the instance is an accumulation of one-off detections.
        let Some((min, max)) = kept.node_box(&config.graph) else {
            continue;
        };
        let (min, max) = if config.graph.box_from_masks {
            // The mask check's views, all sessions since the instance stands where it is.
            let views: Vec<usize> = checked.get(&entity).into_iter().flatten().flatten().copied().collect();
            // A voxel of margin: the Gaussians' box falls short of the outline by at most about one.
            let margin = config.voxel.size;
            // A quarter of a voxel: a mask a pixel off then moves the box by a quarter of what the Gaussians
            // resolve.
            let max_pixel = config.voxel.size / 4.0;
            let limits = mask_extent::Limits { margin, max_pixel, quantile: config.graph.box_quantile };
            mask_extent::grown_to_masks(min, max, &observations.0, &views, &archive, limits)
        } else {
            (min, max)
        };
        if bounds::is_degenerate(max - min) {
            continue;
        }
        let best = best_view::best_view(&observations.0, centers, k, |frame| {
            archive.0.get(&frame).map(|view| best_view::visible_count(centers, view))
        });
        // A box that accounts for under a quarter of the mask in every view that saw the instance holds a
        // fragment of what the masks saw (the rest of the object's Gaussians went to another instance): no
        // node, or the graph holds the object twice. A quarter leaves room for masks that spill past an
        // object (a noisy detector's dilation); the best of all views decides, so spilled masks, and the
        // views from before a move (whose masks are where the object was), do not drop a real object.
        let coverage = observations
            .0
            .iter()
            .filter_map(|v| {
                archive.0.get(&v.view).and_then(|a| best_view::box_mask_coverage(min, max, a, v.mask_pixels))
            })
            .reduce(f32::max);
        if coverage.is_some_and(|c| c < FRAGMENT_COVERAGE) {
            tracing::debug!(instance = id.0, ?coverage, "no node: the box accounts for little of the masks");
            continue;
        }
        // The Gaussians borrowed from larger instances' voxels (see `instance_gaussians`) take part in the
        // box's quantiles with the instance's own; the box only grows by them.
        // And by the unlabelled ones its masks cover, grown from its own (see `adopt`): like the borrowed
        // ones, only once its own Gaussians make a node.
        let adopted = unlabelled.as_ref().zip(checked.get(&entity)).map(|(unlabelled, sessions)| {
            adopted_gaussians(
                unlabelled,
                &kept.centers,
                &observations.0,
                sessions,
                &archive,
                &scene,
                config.graph.box_sigmas,
            )
        });
        let adopted = adopted.filter(|a| !a.centers.is_empty());
        let extra: Vec<&Supported> = borrowed.get(&entity).into_iter().chain(adopted.as_ref()).collect();
        let (min, max) = if extra.is_empty() {
            (min, max)
        } else {
            let all_centers: Vec<Vec3> =
                kept.centers.iter().chain(extra.iter().flat_map(|e| &e.centers)).copied().collect();
            let all_halves: Vec<Vec3> =
                kept.half_extents.iter().chain(extra.iter().flat_map(|e| &e.half_extents)).copied().collect();
            match bounds::extent_box(&all_centers, &all_halves, config.graph.box_quantile) {
                Some((lo, hi)) => (min.min(lo), max.max(hi)),
                None => (min, max),
            }
        };
        // A round thing's side no view faced (see `round`), by the detector's category: the configured
        // captioner names it only after the box is made.
        let perceived = perceived_category(observations);
        let (min, max) = match perceived.as_deref() {
            Some(category) if round::is_round(category, &round_categories) => {
                let placed_in = born.get(entity).map_or(0, |b| b.session);
                round::completed_footprint(min, max, round::eyes_since(&observations.0, placed_in))
            }
            _ => (min, max),
        };
        if final_build && tracing::enabled!(tracing::Level::DEBUG) {
            let candidates: Vec<String> = best_view::nearest_to_centroid(&observations.0, k)
                .into_iter()
                .map(|i| {
                    let v = &observations.0[i];
                    let seen = archive.0.get(&v.view).map(|a| best_view::visible_count(centers, a));
                    format!("frame {} mask {} seen {seen:?}", v.view.frame, v.mask_pixels)
                })
                .collect();
            tracing::debug!(
                instance = id.0,
                gaussians = centers.len(),
                ?best,
                "best-view candidates: {}",
                candidates.join("; ")
            );
        }
        let best_view = best.map(|(i, quality)| {
            let view = &observations.0[i];
            BestView { view: view.view, world_from_camera: view.world_from_camera, quality }
        });
        let best_frame = best_view.map(|b| b.view);
        let use_configured = final_build && configured.is_some();
        let reuse = state.descriptions.get(&id.0).filter(|c| match configured {
            // Offline descriptions are cheap: always redone, so they follow the votes of new detections.
            None => false,
            // A periodic build with a slow captioner keeps whatever a node has.
            Some(_) if !final_build => true,
            // A session end redoes what the configured captioner did not make from this very best view.
            Some(_) => c.by_configured && c.best_frame == best_frame,
        });
        let description = match reuse {
            Some(c) => c.description.clone(),
            None => {
                let masked = match (use_configured, best) {
                    (true, Some((i, _))) if configured.is_some_and(|c| c.uses_images()) => {
                        let view = &observations.0[i];
                        archive.0.get(&view.view).and_then(|a| masked_view::masked_view(a, &view.mask))
                    }
                    _ => None,
                };
                let job = CaptionJob {
                    draft: drafts.len(),
                    id: id.0,
                    best_frame,
                    perceived,
                    color: best
                        .and_then(|(i, _)| {
                            let view = &observations.0[i];
                            *state.observed_colors.entry((id.0, view.view)).or_insert_with(|| {
                                let decoded = decoded_views
                                    .entry(view.view)
                                    .or_insert_with(|| archive.0.get(&view.view).and_then(masked_view::decode_view));
                                decoded.as_ref().and_then(|image| masked_view::observed_color(image, &view.mask))
                            })
                        })
                        .unwrap_or_else(|| (owned.color_sum / owned.voted.len().max(1) as f32).to_array()),
                    size: (max - min).to_array(),
                    masked,
                };
                let description = offline.description(&job.request());
                if use_configured {
                    // Described below, all at once; the offline description stands in if that fails.
                    jobs.push(job);
                } else {
                    let cached =
                        CachedDescription { best_frame, by_configured: false, description: description.clone() };
                    state.descriptions.insert(id.0, cached);
                }
                description
            }
        };
        drafts.push(Draft { instance: entity, id: id.0, min, max, center: (min + max) / 2.0, best_view, description });
    }
    if let Some(captioner) = configured.filter(|_| !jobs.is_empty()) {
        let requests: Vec<CaptionRequest> = jobs.iter().map(CaptionJob::request).collect();
        // Validated finite and > 0; a value too large for a `Duration` is as good as none.
        let deadline =
            std::time::Duration::try_from_secs_f64(config.graph.caption_deadline_s).unwrap_or(std::time::Duration::MAX);
        let concurrency = config.graph.caption_concurrency as usize;
        let described = describe_concurrently(captioner, &offline, &requests, concurrency, deadline);
        for (job, description) in jobs.iter().zip(described) {
            let by_configured = description.source != FALLBACK_SOURCE;
            let cached =
                CachedDescription { best_frame: job.best_frame, by_configured, description: description.clone() };
            state.descriptions.insert(job.id, cached);
            drafts[job.draft].description = description;
        }
    }
    // Stable node order (by instance id), so that ties in the hierarchy resolve the same way every run.
    drafts.sort_by_key(|d| d.id);

    let mut hierarchy: Vec<HierarchyNode> = drafts
        .iter()
        .map(|d| HierarchyNode { role: d.description.role, min: d.min, max: d.max, center: d.center })
        .collect();
    // An offline description of a category the lexicon does not list takes its role from the geometry.
    let unknown: Vec<usize> = (0..drafts.len())
        .filter(|&i| drafts[i].description.source == "offline" && !offline.knows(&drafts[i].description.category))
        .collect();
    let floor_z = roles::floor_height(scene.params().means.iter().map(|m| m[2]));
    if !unknown.is_empty()
        && let Some(floor_z) = floor_z
    {
        for i in unknown {
            let role = roles::geometric_role(&hierarchy, i, floor_z);
            drafts[i].description.role = role;
            hierarchy[i].role = role;
        }
    }
    let margin = config.voxel.size;
    // A mask's spill reaches a voxel into what an object rests on (see `hierarchy::relation`).
    let parents = assign_parents(&hierarchy, margin, |asset, child| {
        let points = &supported.get(&drafts[asset].instance)?.centers;
        let c = &hierarchy[child];
        surface_under(points, c.min, c.max, c.center.z, margin)
    });
    // A supported node's box starts at the top of its parent's box (see `rest_on_support`); the hierarchy
    // above was decided on the boxes as measured. The top of the box, a quantile, and not the highest
    // parent Gaussian under the node, which one stray Gaussian decides: that lifted the living room's
    // upright book 6 cm off its table. Nor the median or the densest height of the parent's Gaussians
    // near its top (both tried): they put the office's desks and the tabletop's table 1–2 cm under their
    // true tops, where the box's top is 0.2–1.1 cm over them.
    for (child, parent) in parents.iter().enumerate() {
        if let Some((asset, Relation::Supported)) = *parent {
            let surface = hierarchy[asset].max.z;
            let draft = &mut drafts[child];
            if rest_on_support(&mut draft.min, draft.max, surface, margin) {
                draft.center = (draft.min + draft.max) / 2.0;
            }
        }
    }
    // What rests on nothing else and starts near the floor stands on the floor, and its box starts there:
    // the rug's reached 2.7 cm under it (the floor's noise), the living room's tables stopped 8–9 cm over
    // it (the quantile box drops the few Gaussians of thin legs), the plants 6–7 cm (the pot's foot, under
    // its own bulge from every view).
    if let Some(floor_z) = floor_z {
        for (draft, parent) in drafts.iter_mut().zip(&parents) {
            if parent.is_none() && rest_on_support(&mut draft.min, draft.max, floor_z, FLOOR_REACH) {
                draft.center = (draft.min + draft.max) / 2.0;
            }
        }
    }

    // Write the nodes: update the existing ones, spawn the new ones, despawn those of vanished instances.
    let mut node_of_instance: HashMap<Entity, Entity> = nodes.iter().map(|(n, of)| (of.0, n)).collect();
    let mut node_entities = Vec::with_capacity(drafts.len());
    for draft in &drafts {
        let node = GraphNode {
            center: draft.center,
            aabb_min: draft.min,
            aabb_max: draft.max,
            category: draft.description.category.clone(),
            caption: draft.description.caption.clone(),
            role: draft.description.role,
            best_view: draft.best_view,
        };
        let entity = match node_of_instance.remove(&draft.instance) {
            Some(entity) => {
                commands.entity(entity).insert(node);
                entity
            }
            None => commands.spawn((node, NodeOf(draft.instance))).id(),
        };
        node_entities.push(entity);
    }
    for (entity, parent) in node_entities.iter().zip(&parents) {
        match parent {
            Some((p, relation)) => {
                commands.entity(*entity).insert((GraphParent(node_entities[*p]), ParentRelation(*relation)));
            }
            None => {
                commands.entity(*entity).remove::<(GraphParent, ParentRelation)>();
            }
        }
    }
    for stale in node_of_instance.into_values() {
        commands.entity(stale).despawn();
    }
    let live: std::collections::HashSet<u32> = drafts.iter().map(|d| d.id).collect();
    state.descriptions.retain(|id, _| live.contains(id));
    state.builds += 1;
}

#[cfg(test)]
mod tests {
    use super::*;
    use dgsg_components::backend::BackendError;
    use dgsg_components::config::GraphConfig;
    use dgsg_components::graph::Role;

    /// The archive's JPEG goes back through the decoder every reader uses (`image`) close to what was
    /// encoded: a room-like frame (smooth shading, coloured boxes with hard edges, sensor noise) at 640×480,
    /// whose chroma is subsampled. 30 dB is well under what quality 90 gives (about 36 dB on rendered rooms)
    /// and far above a misdecoded file (7 dB with this encoder's optimized tables).
    #[test]
    fn archived_jpeg_decodes_through_image_close_to_the_frame() {
        let (width, height) = (640u32, 480u32);
        let mut noise = 0x9e37_79b9_u32;
        let mut pixels = Vec::with_capacity((width * height) as usize);
        for y in 0..height {
            for x in 0..width {
                noise ^= noise << 13;
                noise ^= noise >> 17;
                noise ^= noise << 5;
                let shade = 90.0 + 80.0 * (x as f32 / width as f32) + 40.0 * (y as f32 / height as f32);
                let mut rgb = [shade, shade * 0.9, shade * 0.8];
                if (200..360).contains(&x) && (150..300).contains(&y) {
                    rgb = [200.0, 40.0, 30.0];
                } else if (420..560).contains(&x) && (260..420).contains(&y) {
                    rgb = [30.0, 60.0, 190.0];
                }
                let jitter = (noise % 7) as f32 - 3.0;
                pixels.push(rgb.map(|c| (c + jitter).clamp(0.0, 255.0) as u8));
            }
        }
        let color = dgsg_components::image::ColorImage::from_pixels(width, height, pixels).unwrap();
        let jpeg = archive_jpeg(&color).unwrap();
        let decoded = image::load_from_memory_with_format(&jpeg, image::ImageFormat::Jpeg).unwrap().to_rgb8();
        assert_eq!((decoded.width(), decoded.height()), (width, height));
        let squared: f64 = decoded
            .pixels()
            .zip(&color.pixels)
            .flat_map(|(got, want)| (0..3).map(move |c| (got[c] as f64 - want[c] as f64).powi(2)))
            .sum();
        let mse = squared / (width * height * 3) as f64;
        let psnr = 10.0 * (255.0f64 * 255.0 / mse).log10();
        assert!(psnr > 30.0, "archived JPEG decodes at {psnr:.1} dB");
    }

    /// Answers instance 2 with an error and panics on instance 3; sleeps a little so that requests overlap.
    struct Flaky {
        in_flight: std::sync::atomic::AtomicUsize,
        most_in_flight: std::sync::atomic::AtomicUsize,
    }

    impl Captioner for Flaky {
        fn name(&self) -> &str {
            "flaky"
        }
        fn describe(&self, request: &CaptionRequest) -> Result<Description, BackendError> {
            use std::sync::atomic::Ordering::SeqCst;
            let now = self.in_flight.fetch_add(1, SeqCst) + 1;
            self.most_in_flight.fetch_max(now, SeqCst);
            std::thread::sleep(std::time::Duration::from_millis(20));
            self.in_flight.fetch_sub(1, SeqCst);
            match request.instance_id {
                2 => Err(BackendError::Failed { backend: "flaky".into(), message: "HTTP 500".into() }),
                3 => panic!("a captioner bug"),
                id => Ok(Description {
                    caption: format!("node {id}"),
                    category: "thing".into(),
                    role: Role::Asset,
                    source: "flaky".into(),
                }),
            }
        }
    }

    /// Takes 200 ms a node, and stops waiting at the deadline as a captioner of a slow server does.
    struct Slow;

    impl Captioner for Slow {
        fn name(&self) -> &str {
            "slow"
        }
        fn describe(&self, request: &CaptionRequest) -> Result<Description, BackendError> {
            self.describe_until(request, std::time::Instant::now() + std::time::Duration::from_secs(3600))
        }
        fn describe_until(
            &self,
            request: &CaptionRequest,
            deadline: std::time::Instant,
        ) -> Result<Description, BackendError> {
            let answered = std::time::Instant::now() + std::time::Duration::from_millis(200);
            std::thread::sleep(answered.min(deadline).saturating_duration_since(std::time::Instant::now()));
            if std::time::Instant::now() >= deadline {
                return Err(BackendError::Failed { backend: "slow".into(), message: "deadline".into() });
            }
            Ok(Description {
                caption: format!("node {}", request.instance_id),
                category: "thing".into(),
                role: Role::Asset,
                source: "slow".into(),
            })
        }
    }

    #[test]
    fn nodes_not_described_by_the_deadline_keep_the_offline_description() {
        let requests: Vec<CaptionRequest> = (1..=10)
            .map(|id| CaptionRequest {
                instance_id: id,
                perceived_category: Some("mug"),
                color: [0.5; 3],
                size: [0.1; 3],
                masked_view: None,
            })
            .collect();
        let offline = offline::OfflineCaptioner::new(&GraphConfig::default());
        let start = std::time::Instant::now();
        let out = describe_concurrently(&Slow, &offline, &requests, 2, std::time::Duration::from_millis(500));
        let elapsed = start.elapsed();
        assert_eq!(out.len(), 10);
        // Two rounds of two fit in 500 ms; the third round is cut, the rest never start.
        let described = out.iter().filter(|d| d.source == "slow").count();
        assert!((2..=4).contains(&described), "{described} described");
        assert!(out[described..].iter().all(|d| d.source == FALLBACK_SOURCE && d.category == "mug"));
        assert!(elapsed < std::time::Duration::from_millis(1500), "{elapsed:?}");
    }

    #[test]
    fn concurrent_descriptions_keep_their_order_and_failures_fall_back() {
        let jobs: Vec<CaptionJob> = (1..=8)
            .map(|id| CaptionJob {
                draft: id as usize - 1,
                id,
                best_frame: None,
                perceived: Some("mug".into()),
                color: [0.8, 0.1, 0.1],
                size: [0.1, 0.1, 0.1],
                masked: None,
            })
            .collect();
        let captioner = Flaky { in_flight: Default::default(), most_in_flight: Default::default() };
        let offline = offline::OfflineCaptioner::new(&GraphConfig::default());
        let requests: Vec<CaptionRequest> = jobs.iter().map(CaptionJob::request).collect();
        let out = describe_concurrently(&captioner, &offline, &requests, 4, std::time::Duration::from_secs(60));
        assert_eq!(out.len(), 8);
        for (job, d) in jobs.iter().zip(&out) {
            match job.id {
                2 | 3 => assert_eq!(
                    (d.source.as_str(), d.category.as_str(), d.role),
                    (FALLBACK_SOURCE, "mug", Role::Ordinary)
                ),
                id => assert_eq!(d.caption, format!("node {id}")),
            }
        }
        let most = captioner.most_in_flight.load(std::sync::atomic::Ordering::SeqCst);
        assert!((2..=4).contains(&most), "{most} requests were in flight at once");
    }
}
