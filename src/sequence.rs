//! The native recorded-sequence format (docs/FORMATS.md): what the scenario generator writes and the
//! native reader replays. Types here are the files' schemas; `write_*` helpers write them atomically.

use dgsg_components::SessionMode;
use dgsg_components::frame::Intrinsics;
use glam::{Affine3A, Quat, Vec3};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

use crate::atomic::{write_atomic, write_json_atomic};

pub const FORMAT_NAME: &str = "dgsg-sequence";
pub const FORMAT_VERSION: u32 = 1;
/// Name of the manifest at the root of a sequence folder.
pub const MANIFEST: &str = "sequence.json";

/// `sequence.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SequenceManifest {
    pub format: String,
    pub version: u32,
    pub name: String,
    /// Stored depth units per metre (1000: millimetres).
    pub depth_scale: f32,
    /// In replay order: the mapping session first, then revisits.
    pub sessions: Vec<SessionInfo>,
    /// Ground-truth scene file relative to the sequence root, when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene: Option<String>,
    /// Referring-expression queries relative to the sequence root, when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub queries: Option<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionInfo {
    pub name: String,
    pub mode: SessionMode,
    /// Folder relative to the sequence root.
    pub dir: String,
    pub intrinsics: Intrinsics,
    pub frames: usize,
    /// Whether `instance/` holds ground-truth instance images.
    #[serde(default)]
    pub has_instances: bool,
    /// Whether `odometry.txt` holds a drifting pose prior (revisits).
    #[serde(default)]
    pub has_odometry: bool,
    /// The changes applied to the scene before this session (revisits).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub changes: Vec<SceneChange>,
}

/// One change between sessions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SceneChange {
    Remove { object: u32 },
    Move { object: u32, from: [f32; 3], to: [f32; 3] },
    Add { object: u32 },
}

/// The paper's three roles, as ground truth, and `Structure` for walls, floor and ceiling (which have
/// instance ids but are no scene-graph nodes; metrics exclude them).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum GtRole {
    Asset,
    Standalone,
    Ordinary,
    Structure,
}

/// `scene.json`: every object of the scenario with its ground truth.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneGroundTruth {
    /// Room extent, metres: min and max corner.
    pub room_min: [f32; 3],
    pub room_max: [f32; 3],
    pub objects: Vec<GtObject>,
    /// The sessions in replay order, with their ground-truth point clouds.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sessions: Vec<GtSession>,
}

impl SceneGroundTruth {
    pub fn object(&self, id: u32) -> Option<&GtObject> {
        self.objects.iter().find(|o| o.id == id)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GtSession {
    pub name: String,
    /// Labelled surface points of this session's scene (`gt_points.ply`), relative to the sequence root.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub points: Option<String>,
}

/// Where an object is in one session.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GtObjectState {
    pub session: String,
    pub aabb_min: [f32; 3],
    pub aabb_max: [f32; 3],
    /// Centre of the object's footprint on its bottom face, world.
    pub position: [f32; 3],
    /// Rotation about Z, radians.
    pub yaw: f32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parent: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub relation: Option<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GtObject {
    /// The id written into instance images (never 0).
    pub id: u32,
    pub name: String,
    pub category: String,
    pub role: GtRole,
    pub aabb_min: [f32; 3],
    pub aabb_max: [f32; 3],
    /// The Asset this object rests on or in.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parent: Option<u32>,
    /// "on" (support) or "in" (containment), with `parent`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub relation: Option<String>,
    /// Names of the sessions in which the object exists.
    pub sessions: Vec<String>,
    /// The generator's shape (box, cylinder, table, …), when generated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shape: Option<String>,
    /// Main sRGB colour in [0, 1], when generated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub color: Option<[f32; 3]>,
    /// The second sRGB colour of a checker, stripes or noise texture, when the scenario names one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub color2: Option<[f32; 3]>,
    /// Extent in the object's own frame (before its yaw), metres, when generated. Unlike the world
    /// AABB it does not grow when the object turns, so "largest" and "tallest" compare objects themselves.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub size: Option<[f32; 3]>,
    /// Per session in which it exists: bounds, pose and parent there (the fields above are those of its
    /// first session).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub states: Vec<GtObjectState>,
}

impl GtObject {
    /// The object's state in `session`; `None` when it does not exist there. Objects written without
    /// per-session states exist with their top-level bounds in the sessions they list.
    pub fn state_in(&self, session: &str) -> Option<GtObjectState> {
        if let Some(s) = self.states.iter().find(|s| s.session == session) {
            return Some(s.clone());
        }
        if !self.states.is_empty() || !self.sessions.iter().any(|s| s == session) {
            return None;
        }
        let min = glam::Vec3::from(self.aabb_min);
        let max = glam::Vec3::from(self.aabb_max);
        Some(GtObjectState {
            session: session.to_string(),
            aabb_min: self.aabb_min,
            aabb_max: self.aabb_max,
            position: [(min.x + max.x) * 0.5, (min.y + max.y) * 0.5, min.z],
            yaw: 0.0,
            parent: self.parent,
            relation: self.relation.clone(),
        })
    }
}

/// `queries.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct QuerySet {
    pub queries: Vec<GtQuery>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GtQuery {
    pub id: u32,
    pub text: String,
    /// The session whose scene the query is about.
    pub session: String,
    pub target: u32,
    #[serde(default)]
    pub anchors: Vec<u32>,
    /// category, relation, superlative, between, near.
    pub kind: String,
    /// "unique" when the target's category occurs once in the scene, else "multiple".
    pub difficulty: String,
}

/// The paths of one frame inside a session folder.
pub fn frame_paths(session_dir: &Path, index: usize) -> FramePaths {
    let name = format!("{index:06}.png");
    FramePaths {
        color: session_dir.join("color").join(&name),
        depth: session_dir.join("depth").join(&name),
        instance: session_dir.join("instance").join(&name),
    }
}

pub struct FramePaths {
    pub color: PathBuf,
    pub depth: PathBuf,
    pub instance: PathBuf,
}

/// A pose line: `index timestamp tx ty tz qx qy qz qw` (camera-to-world, Hamilton quaternion).
pub fn pose_line(index: usize, timestamp: f64, world_from_camera: &Affine3A) -> String {
    let (_, rotation, translation) = world_from_camera.to_scale_rotation_translation();
    let q = rotation.normalize();
    format!(
        "{index} {timestamp:.6} {:.7} {:.7} {:.7} {:.8} {:.8} {:.8} {:.8}",
        translation.x, translation.y, translation.z, q.x, q.y, q.z, q.w
    )
}

/// Writes `poses.txt` / `odometry.txt` atomically.
pub fn write_poses(path: &Path, poses: &[(usize, f64, Affine3A)]) -> std::io::Result<()> {
    let mut text = String::from("# index timestamp tx ty tz qx qy qz qw (camera-to-world, metres)\n");
    for (index, t, pose) in poses {
        text.push_str(&pose_line(*index, *t, pose));
        text.push('\n');
    }
    write_atomic(path, text.as_bytes())
}

/// A pose from a translation and a Hamilton quaternion of any norm, or why it is unusable (non-finite
/// values, a zero-length quaternion, a translation beyond the range of `f32`).
pub fn pose_from_parts(t: [f64; 3], q: [f64; 4]) -> Result<Affine3A, String> {
    if !t.iter().chain(q.iter()).all(|v| v.is_finite()) {
        return Err("non-finite pose (inf or NaN)".into());
    }
    let quat = Quat::from_xyzw(q[0] as f32, q[1] as f32, q[2] as f32, q[3] as f32);
    let norm = quat.length();
    let rotation = if norm.is_finite() {
        // 1e-6: recorded quaternions are unit length to a few decimals; one this short holds no rotation.
        if norm <= 1e-6 {
            return Err(format!("zero-length quaternion ({}, {}, {}, {})", q[0], q[1], q[2], q[3]));
        }
        quat / norm
    } else {
        // The squared norm overflows f32 (a component beyond about 1e19): normalized in f64 instead, after
        // dividing by the largest component so that not even f64 overflows.
        let largest = q.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let scaled = q.map(|v| v / largest);
        let scaled_norm = scaled.iter().map(|v| v * v).sum::<f64>().sqrt();
        let [x, y, z, w] = scaled.map(|v| (v / scaled_norm) as f32);
        Quat::from_xyzw(x, y, z, w)
    };
    let translation = Vec3::new(t[0] as f32, t[1] as f32, t[2] as f32);
    if !translation.is_finite() {
        // Debug, not Display: 1e308 as Display is 309 digits.
        return Err(format!("translation ({:?}, {:?}, {:?}) beyond the range of f32 (±3.4e38 m)", t[0], t[1], t[2]));
    }
    Ok(Affine3A::from_rotation_translation(rotation, translation))
}

/// Writes a colour PNG atomically.
pub fn write_color_png(path: &Path, image: &dgsg_components::image::ColorImage) -> Result<(), image::ImageError> {
    let bytes = color_png_bytes(image)?;
    write_atomic(path, &bytes).map_err(image::ImageError::IoError)
}

/// Writes a 16-bit grey PNG atomically (depth in stored units, or instance ids).
pub fn write_u16_png(path: &Path, width: u32, height: u32, values: &[u16]) -> Result<(), image::ImageError> {
    let bytes = u16_png_bytes(width, height, values)?;
    write_atomic(path, &bytes).map_err(image::ImageError::IoError)
}

/// A colour image encoded as PNG, for writers that stage a whole folder and rename it into place (and so
/// need no per-file atomic write).
pub fn color_png_bytes(image: &dgsg_components::image::ColorImage) -> Result<Vec<u8>, image::ImageError> {
    let flat: Vec<u8> = image.pixels.iter().flatten().copied().collect();
    let buffer = image::RgbImage::from_raw(image.width, image.height, flat).expect("buffer sized by the image");
    let mut cursor = std::io::Cursor::new(Vec::new());
    buffer.write_to(&mut cursor, image::ImageFormat::Png)?;
    Ok(cursor.into_inner())
}

/// 16-bit grey values encoded as PNG.
pub fn u16_png_bytes(width: u32, height: u32, values: &[u16]) -> Result<Vec<u8>, image::ImageError> {
    let buffer = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(width, height, values.to_vec())
        .expect("buffer sized by the image");
    let mut cursor = std::io::Cursor::new(Vec::new());
    buffer.write_to(&mut cursor, image::ImageFormat::Png)?;
    Ok(cursor.into_inner())
}

/// Depth in metres to stored units, saturating; invalid (≤ 0 or non-finite) becomes 0.
pub fn depth_to_units(depth: &[f32], depth_scale: f32) -> Vec<u16> {
    depth
        .iter()
        .map(|&d| if d.is_finite() && d > 0.0 { (d * depth_scale).round().clamp(0.0, 65535.0) as u16 } else { 0 })
        .collect()
}

/// Writes the manifest atomically.
pub fn write_manifest(root: &Path, manifest: &SequenceManifest) -> std::io::Result<()> {
    write_json_atomic(&root.join(MANIFEST), manifest)
}
