//! Renders a scenario and writes it in the native recorded-sequence format (docs/FORMATS.md). Everything
//! is written into a staging folder beside the target, which is renamed into place at the end, so an
//! interrupted generation never leaves a half-written sequence where a reader would find it.

use dgsg_components::SessionMode;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::layout::{CEILING_ID, FLOOR_ID, WALL_IDS, WALL_NAMES};
use super::render::RenderScene;
use super::{FRAME_RATE, Scenario, ScenarioError, pointcloud, queries};
use crate::atomic::{write_atomic, write_json_atomic};
use crate::sequence::{
    self, FORMAT_NAME, FORMAT_VERSION, GtObject, GtObjectState, GtRole, GtSession, QuerySet, SceneGroundTruth,
    SequenceManifest, SessionInfo,
};

/// Depth is stored in millimetres.
pub const DEPTH_SCALE: f32 = 1000.0;
pub const SCENE_FILE: &str = "scene.json";
pub const QUERIES_FILE: &str = "queries.json";
/// A copy of the scenario file the sequence was generated from.
pub const SOURCE_FILE: &str = "scenario.toml";
pub const POINTS_FILE: &str = "gt_points.ply";

/// What a generation produced.
#[derive(Clone, Debug)]
pub struct GenerateReport {
    pub dir: PathBuf,
    pub sessions: usize,
    pub frames: usize,
    pub objects: usize,
    pub queries: usize,
    pub points: usize,
    pub seconds: f64,
}

fn write_err(path: &Path, e: impl std::fmt::Display) -> ScenarioError {
    ScenarioError::Write { path: path.to_path_buf(), message: e.to_string() }
}

/// The ground truth of every session, structure first.
pub fn scene_ground_truth(scenario: &Scenario) -> SceneGroundTruth {
    let size = scenario.room.size;
    let all_sessions: Vec<String> = scenario.sessions.iter().map(|s| s.name.clone()).collect();
    let mut objects = Vec::new();
    let structure = [
        (FLOOR_ID, "floor", "floor", [0.0, 0.0, 0.0], [size.x, size.y, 0.0]),
        (CEILING_ID, "ceiling", "ceiling", [0.0, 0.0, size.z], [size.x, size.y, size.z]),
        (WALL_IDS[0], WALL_NAMES[0], "wall", [0.0, 0.0, 0.0], [0.0, size.y, size.z]),
        (WALL_IDS[1], WALL_NAMES[1], "wall", [size.x, 0.0, 0.0], [size.x, size.y, size.z]),
        (WALL_IDS[2], WALL_NAMES[2], "wall", [0.0, 0.0, 0.0], [size.x, 0.0, size.z]),
        (WALL_IDS[3], WALL_NAMES[3], "wall", [0.0, size.y, 0.0], [size.x, size.y, size.z]),
    ];
    for (id, name, category, min, max) in structure {
        let states = all_sessions
            .iter()
            .map(|s| GtObjectState {
                session: s.clone(),
                aabb_min: min,
                aabb_max: max,
                position: [(min[0] + max[0]) * 0.5, (min[1] + max[1]) * 0.5, min[2]],
                yaw: 0.0,
                parent: None,
                relation: None,
            })
            .collect();
        objects.push(GtObject {
            id: u32::from(id),
            name: name.to_string(),
            category: category.to_string(),
            role: GtRole::Structure,
            aabb_min: min,
            aabb_max: max,
            parent: None,
            relation: None,
            sessions: all_sessions.clone(),
            shape: None,
            color: None,
            color2: None,
            size: None,
            states,
        });
    }
    for (index, def) in scenario.objects.iter().enumerate() {
        let mut states = Vec::new();
        for session in &scenario.sessions {
            let Some(p) = session.placed.iter().find(|p| p.object == index) else { continue };
            states.push(GtObjectState {
                session: session.name.clone(),
                aabb_min: p.aabb.min.to_array(),
                aabb_max: p.aabb.max.to_array(),
                position: p.world_from_local.translation.to_array(),
                yaw: p.yaw,
                parent: p.parent.map(|(i, _)| u32::from(scenario.objects[i].id)),
                relation: p.parent.map(|(_, r)| r.name().to_string()),
            });
        }
        let Some(first) = states.first().cloned() else { continue };
        objects.push(GtObject {
            id: u32::from(def.id),
            name: def.name.clone(),
            category: def.category.clone(),
            role: def.role,
            aabb_min: first.aabb_min,
            aabb_max: first.aabb_max,
            parent: first.parent,
            relation: first.relation.clone(),
            sessions: states.iter().map(|s| s.session.clone()).collect(),
            shape: Some(def.shape.name().to_string()),
            color: Some(def.color),
            color2: def.color2,
            size: Some(def.size.to_array()),
            states,
        });
    }
    SceneGroundTruth {
        room_min: [0.0; 3],
        room_max: size.to_array(),
        objects,
        sessions: scenario
            .sessions
            .iter()
            .map(|s| GtSession { name: s.name.clone(), points: Some(format!("sessions/{}/{POINTS_FILE}", s.name)) })
            .collect(),
    }
}

/// The referring expressions of every session.
pub fn query_set(scenario: &Scenario, scene: &SceneGroundTruth) -> QuerySet {
    let mut all = Vec::new();
    for session in &scenario.sessions {
        let objects = queries::session_objects(scene, &session.name);
        let generated = queries::generate(&session.name, &objects, all.len() as u32);
        all.extend(generated);
    }
    QuerySet { queries: all }
}

/// Writes the whole sequence into `dir`, which must be new or empty. `source_text` is kept as
/// `scenario.toml` when given.
pub fn write_into(
    scenario: &Scenario,
    dir: &Path,
    source_text: Option<&str>,
    progress: bool,
) -> Result<GenerateReport, ScenarioError> {
    let start = Instant::now();
    std::fs::create_dir_all(dir).map_err(|e| write_err(dir, e))?;
    let total_frames: usize = scenario.sessions.iter().map(|s| s.poses.len()).sum();
    let bar = crate::run::progress_bar(progress, total_frames);
    let mut infos = Vec::new();
    let mut points = 0;
    for session in &scenario.sessions {
        bar.set_message(session.name.clone());
        let rel = format!("sessions/{}", session.name);
        let session_dir = dir.join(&rel);
        let scene = RenderScene::new(&scenario.room, &scenario.lighting, &scenario.objects, &session.placed);
        let k = scenario.intrinsics;
        for sub in ["color", "depth", "instance"] {
            let path = session_dir.join(sub);
            std::fs::create_dir_all(&path).map_err(|e| write_err(&path, e))?;
        }
        session.poses.par_iter().enumerate().try_for_each(|(i, pose)| -> Result<(), ScenarioError> {
            let frame = scene.render(&k, pose, scenario.supersample);
            let paths = sequence::frame_paths(&session_dir, i);
            let depth = sequence::depth_to_units(&frame.depth, DEPTH_SCALE);
            let images = [
                (&paths.color, sequence::color_png_bytes(&frame.color)),
                (&paths.depth, sequence::u16_png_bytes(k.width, k.height, &depth)),
                (&paths.instance, sequence::u16_png_bytes(k.width, k.height, &frame.instances)),
            ];
            for (path, bytes) in images {
                // Plain writes: the staging folder is renamed into place only when complete, so a
                // per-file temp-and-fsync (hundreds of journal commits) would buy nothing.
                let bytes = bytes.map_err(|e| write_err(path, e))?;
                std::fs::write(path, bytes).map_err(|e| write_err(path, e))?;
            }
            bar.inc(1);
            Ok(())
        })?;
        let stamped = |poses: &[glam::Affine3A]| -> Vec<(usize, f64, glam::Affine3A)> {
            poses.iter().enumerate().map(|(i, p)| (i, session.start_time + i as f64 / FRAME_RATE, *p)).collect()
        };
        let poses_path = session_dir.join("poses.txt");
        sequence::write_poses(&poses_path, &stamped(&session.poses)).map_err(|e| write_err(&poses_path, e))?;
        if let Some(odometry) = &session.odometry {
            let path = session_dir.join("odometry.txt");
            sequence::write_poses(&path, &stamped(odometry)).map_err(|e| write_err(&path, e))?;
        }
        let cloud = pointcloud::sample_session(
            &scenario.objects,
            &session.placed,
            scenario.room.size,
            scenario.ground_truth.point_spacing,
            scenario.ground_truth.structure_point_spacing,
        );
        points += cloud.len();
        let cloud_path = session_dir.join(POINTS_FILE);
        pointcloud::write_ply(&cloud_path, &cloud).map_err(|e| write_err(&cloud_path, e))?;
        infos.push(SessionInfo {
            name: session.name.clone(),
            mode: session.mode,
            dir: rel,
            intrinsics: k,
            frames: session.poses.len(),
            has_instances: true,
            has_odometry: session.odometry.is_some() && session.mode == SessionMode::Revisit,
            changes: session.changes.clone(),
        });
    }
    bar.finish_and_clear();
    let scene = scene_ground_truth(scenario);
    let queries = query_set(scenario, &scene);
    write_json(dir, SCENE_FILE, &scene)?;
    write_json(dir, QUERIES_FILE, &queries)?;
    write_json(dir, crate::oracle::PERCEPTION_FILE, &scenario.noise)?;
    if let Some(text) = source_text {
        let path = dir.join(SOURCE_FILE);
        write_atomic(&path, text.as_bytes()).map_err(|e| write_err(&path, e))?;
    }
    let manifest = SequenceManifest {
        format: FORMAT_NAME.into(),
        version: FORMAT_VERSION,
        name: scenario.name.clone(),
        depth_scale: DEPTH_SCALE,
        sessions: infos,
        scene: Some(SCENE_FILE.into()),
        queries: Some(QUERIES_FILE.into()),
    };
    // The manifest last: a folder with sequence.json is complete.
    sequence::write_manifest(dir, &manifest).map_err(|e| write_err(&dir.join(sequence::MANIFEST), e))?;
    Ok(GenerateReport {
        dir: dir.to_path_buf(),
        sessions: scenario.sessions.len(),
        frames: total_frames,
        objects: scenario.objects.len(),
        queries: queries.queries.len(),
        points,
        seconds: start.elapsed().as_secs_f64(),
    })
}

fn write_json<T: serde::Serialize>(dir: &Path, name: &str, value: &T) -> Result<(), ScenarioError> {
    let path = dir.join(name);
    write_json_atomic(&path, value).map_err(|e| write_err(&path, e))
}

pub use crate::atomic::sibling;

/// Top-level entries a generated sequence holds: a folder with anything else is not replaced.
const SEQUENCE_ENTRIES: [&str; 6] =
    [sequence::MANIFEST, SCENE_FILE, QUERIES_FILE, crate::oracle::PERCEPTION_FILE, SOURCE_FILE, "sessions"];

/// Why `out` must not be replaced, or `None` when it may be: it is absent, an empty folder, or a dgsg
/// sequence (its manifest parses with this format's name and a version) holding only what a sequence holds.
fn refuse_replacing(out: &Path) -> Option<String> {
    let meta = std::fs::symlink_metadata(out).ok()?;
    if !meta.is_dir() {
        return Some("exists and is not a folder".into());
    }
    let entries: Vec<String> = match std::fs::read_dir(out) {
        Ok(d) => d.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect(),
        Err(e) => return Some(format!("cannot be listed ({e})")),
    };
    if entries.is_empty() {
        return None;
    }
    #[derive(serde::Deserialize)]
    struct FormatOnly {
        format: String,
        #[allow(dead_code)]
        version: u32,
    }
    let manifest = out.join(sequence::MANIFEST);
    let is_sequence =
        dgsg_components::textfile::read_text_file(&manifest, dgsg_components::textfile::MAX_SETTINGS_BYTES)
            .ok()
            .and_then(|text| serde_json::from_str::<FormatOnly>(&text).ok())
            .is_some_and(|m| m.format == FORMAT_NAME);
    if !is_sequence {
        return Some(format!(
            "is not empty and is not a dgsg sequence (no {} of format \"{FORMAT_NAME}\")",
            sequence::MANIFEST
        ));
    }
    let foreign: Vec<&str> =
        entries.iter().map(String::as_str).filter(|e| !SEQUENCE_ENTRIES.contains(e)).take(4).collect();
    if !foreign.is_empty() {
        return Some(format!("is a dgsg sequence but also holds {}, which would be lost", foreign.join(", ")));
    }
    None
}

/// Generates `scenario` into `out`. An existing `out` is replaced, in one step, only when it is an empty
/// folder or a dgsg sequence holding nothing else; anything else is refused before rendering starts. The
/// sequence is written into a staging sibling and swapped in ([`crate::atomic::replace_dir`]), so a kill at
/// any moment leaves the previous sequence or the new one, whole; what a killed run left beside `out` is
/// cleaned on the next start.
pub fn generate(
    scenario: &Scenario,
    out: &Path,
    source_text: Option<&str>,
    progress: bool,
) -> Result<GenerateReport, ScenarioError> {
    let refuse = |why: String| {
        write_err(out, format!("{why}; refusing to replace it (choose another -o, or empty or remove it)"))
    };
    if let Some(why) = refuse_replacing(out) {
        return Err(refuse(why));
    }
    crate::atomic::clean_leftovers_logged(out);
    // Cleaning may have restored a sequence that a killed replacement had left absent.
    if let Some(why) = refuse_replacing(out) {
        return Err(refuse(why));
    }
    replace_with_generated(scenario, out, source_text, progress)
}

/// Generates `scenario` into a staging sibling of `out` and swaps it in, whatever `out` holds: for folders
/// dgsg owns outright (the scenario cache); [`generate`] checks first.
pub fn replace_with_generated(
    scenario: &Scenario,
    out: &Path,
    source_text: Option<&str>,
    progress: bool,
) -> Result<GenerateReport, ScenarioError> {
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| write_err(parent, e))?;
    }
    let staging = sibling(out, crate::atomic::PARTIAL);
    let mut report = match write_into(scenario, &staging, source_text, progress) {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&staging);
            return Err(e);
        }
    };
    crate::failpoint::hit("generate:before_swap");
    if let Err(e) = crate::atomic::replace_dir(&staging, out) {
        let _ = std::fs::remove_dir_all(&staging);
        return Err(write_err(out, e));
    }
    report.dir = out.to_path_buf();
    Ok(report)
}

/// Loads a scenario file and generates it into `out`, keeping a copy of the file.
pub fn generate_file(toml: &Path, out: &Path, progress: bool) -> Result<GenerateReport, ScenarioError> {
    let text = dgsg_components::textfile::read_text_file(toml, dgsg_components::textfile::MAX_SETTINGS_BYTES)
        .map_err(|error| ScenarioError::Read { path: toml.display().to_string(), error })?;
    let scenario = super::from_toml_str(&text, &toml.display().to_string())?;
    generate(&scenario, out, Some(&text), progress)
}
