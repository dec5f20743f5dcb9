//! End-of-run metrics (`metrics.json`): dotted keys grouped as in the design (`recon.*`, `instances.*`,
//! `map.*`, `runtime.*`, …). A key keeps its name and meaning once it exists.

use dgsg_components::backend::SplatRenderer;
use dgsg_components::instance::{InstanceId, InstanceState};
use dgsg_components::keyframe::{Keyframe, KeyframeImages};
use dgsg_components::splat::{SplatBackend, SplatCamera};
use dgsg_components::voxel::VoxelBlock;
use dgsg_systems::evaluate::{EvalView, HeldOutViews, view_metrics};
use dgsg_systems::pack::pack_gaussians;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::Path;

use crate::engine::Engine;
use crate::run::RunReport;
use crate::sequence::{GtRole, SceneGroundTruth};

/// Bytes per Gaussian in the standard 3DGS PLY layout plus an instance id: 17 f32 properties and a u32.
pub const PLY_BYTES_PER_GAUSSIAN: usize = 17 * 4 + 4;

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Metrics(pub BTreeMap<String, Value>);

impl Metrics {
    pub fn set(&mut self, key: &str, value: impl Into<Value>) {
        self.0.insert(key.to_string(), value.into());
    }

    pub fn get_f64(&self, key: &str) -> Option<f64> {
        self.0.get(key).and_then(Value::as_f64)
    }

    /// Two columns for the terminal.
    pub fn table(&self) -> String {
        let mut out = String::new();
        for (k, v) in &self.0 {
            let shown = match v {
                Value::Number(n) if n.is_f64() => format!("{:.4}", n.as_f64().unwrap_or_default()),
                other => other.to_string(),
            };
            out.push_str(&format!("{k:<28} {shown}\n"));
        }
        out
    }
}

/// Computes every metric the current capabilities support.
pub fn collect(engine: &mut Engine, report: &RunReport, source: &Path, scene: Option<&SceneGroundTruth>) -> Metrics {
    let mut m = Metrics::default();
    let params = pack_gaussians(&mut engine.world);
    let cpu = dgsg_systems::splat::CpuSplat;
    let world = &mut engine.world;

    // Reconstruction: held-out frames, and the training keyframes.
    let held_out = world.get_resource::<HeldOutViews>().map(|v| v.0.clone()).unwrap_or_default();
    let mut keyframes = world.query::<(&Keyframe, &KeyframeImages)>();
    let training: Vec<EvalView> = keyframes
        .iter(world)
        .map(|(k, images)| EvalView {
            frame_index: k.frame_index,
            camera: SplatCamera { intrinsics: k.intrinsics, world_from_camera: k.world_from_camera },
            color: images.color.clone(),
        })
        .collect();
    let renderer: &dyn SplatBackend = match world.get_resource::<SplatRenderer>() {
        Some(r) => r.0.as_ref(),
        None => &cpu,
    };
    if let Some((psnr, ssim)) = view_metrics(&params, &held_out, renderer) {
        m.set("recon.psnr", psnr);
        m.set("recon.ssim", ssim);
    }
    m.set("recon.heldout_frames", held_out.len());
    if let Some((psnr, _)) = view_metrics(&params, &training, renderer) {
        m.set("recon.psnr_train", psnr);
    }

    // Instances.
    let mut instances = world.query::<(&InstanceId, &InstanceState)>();
    let live = instances.iter(world).filter(|(_, s)| **s == InstanceState::Live).count();
    m.set("instances.count", live);
    if let Some(scene) = scene {
        let mapping = report.sessions.first().map(|s| s.name.as_str()).unwrap_or_default();
        let gt = scene
            .objects
            .iter()
            .filter(|o| o.role != GtRole::Structure && o.sessions.iter().any(|s| s == mapping))
            .count();
        m.set("instances.gt_count", gt);
    }

    // Semantic segmentation, against the mapping session's labelled ground-truth cloud.
    if let Some(scene) = scene {
        match semseg_scores(world, report, source, scene) {
            Ok(Some(scores)) => {
                m.set("semseg.macc", scores.macc);
                m.set("semseg.miou", scores.miou);
                m.set("semseg.fmiou", scores.fmiou);
                m.set("semseg.primitives", scores.matched);
            }
            Ok(None) => {}
            Err(e) => tracing::warn!("semantic segmentation metrics skipped: {e}"),
        }
    }

    // Map size.
    let blocks = world.query::<&VoxelBlock>().iter(world).count();
    m.set("map.gaussians", params.len());
    m.set("map.voxel_blocks", blocks);
    m.set("map.bytes", params.len() * PLY_BYTES_PER_GAUSSIAN);

    // Runtime.
    let t = &report.timings;
    m.set("runtime.fps", t.fps);
    m.set("runtime.frames", t.frames);
    for s in &t.stages {
        m.set(&format!("runtime.{}_ms", s.stage), s.mean_ms);
    }
    m
}

pub fn write(out: &Path, metrics: &Metrics) -> anyhow::Result<()> {
    std::fs::create_dir_all(out)?;
    crate::atomic::write_json_atomic(&out.join("metrics.json"), &json!(metrics.0))?;
    Ok(())
}

/// The segmentation scores, or `None` when the sequence has no ground-truth cloud or no text encoder runs.
fn semseg_scores(
    world: &mut bevy_ecs::world::World,
    report: &RunReport,
    source: &Path,
    scene: &SceneGroundTruth,
) -> anyhow::Result<Option<crate::semseg::SegmentationScores>> {
    use crate::semseg::{Confusion, PointGrid, classify};
    use dgsg_components::backend::TextEncoderBackend;
    use dgsg_components::gaussian::{Mean, OfInstance};
    use dgsg_components::instance::FusedFeature;
    let Some(mapping) = report.sessions.first().map(|s| s.name.clone()) else { return Ok(None) };
    let Some(points_file) = scene.sessions.iter().find(|s| s.name == mapping).and_then(|s| s.points.clone()) else {
        return Ok(None);
    };
    let Some(encoder) = world.get_resource::<TextEncoderBackend>() else { return Ok(None) };
    let path = source.join(&points_file);
    let points = crate::scenario::pointcloud::read_ply(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    // Classes: the categories of the session's objects, walls, floor and ceiling excluded.
    let mut classes: Vec<String> = scene
        .objects
        .iter()
        .filter(|o| o.role != GtRole::Structure && o.sessions.contains(&mapping))
        .map(|o| o.category.clone())
        .collect();
    classes.sort();
    classes.dedup();
    let class_features = classes.iter().map(|c| encoder.0.encode(c)).collect::<Result<Vec<_>, _>>()?;
    let class_of_object: std::collections::HashMap<u32, Option<usize>> = scene
        .objects
        .iter()
        .map(|o| (o.id, if o.role == GtRole::Structure { None } else { classes.iter().position(|c| *c == o.category) }))
        .collect();
    let labels: Vec<Option<usize>> = points.iter().map(|p| class_of_object.get(&p.instance).copied().flatten()).collect();
    let grid = PointGrid::new(points.iter().map(|p| glam::Vec3::from(p.position)).collect());
    let mut instances = world.query::<(bevy_ecs::entity::Entity, &FusedFeature)>();
    let predicted: std::collections::HashMap<bevy_ecs::entity::Entity, usize> =
        instances.iter(world).filter_map(|(e, f)| classify(&f.feature, &class_features).map(|c| (e, c))).collect();
    let mut confusion = Confusion::new(classes.len());
    let mut gaussians = world.query::<(&Mean, &OfInstance)>();
    for (mean, of) in gaussians.iter(world) {
        let (Some(&pred), Some(nearest)) = (predicted.get(&of.0), grid.nearest(mean.0)) else { continue };
        if let Some(gt) = labels[nearest] {
            confusion.add(gt, pred);
        }
    }
    Ok(Some(confusion.scores()))
}
