//! The scenario generator: synthetic rooms described in TOML (`scenarios/*.toml`), rendered by a ray
//! caster into the native recorded-sequence format with full ground truth: instance images, poses,
//! per-session scenes with their changes, a drifting odometry prior for revisits, referring-expression
//! queries and labelled surface point clouds.
//!
//! [`load`] parses and checks a scenario completely (layout, changes, camera paths) before anything is
//! rendered; [`write::generate`] renders and writes it; [`cache::ensure_generated`] does so once per file
//! content for `dgsg run scenario.toml`.

pub mod cache;
pub mod layout;
pub mod pointcloud;
pub mod queries;
pub mod render;
pub mod rng;
pub mod shapes;
pub mod spec;
pub mod texture;
pub mod trajectory;
pub mod write;

use dgsg_components::SessionMode;
use dgsg_components::frame::Intrinsics;
use glam::{Affine3A, Vec3};
use std::path::{Path, PathBuf};

use crate::sequence::SceneChange;
use layout::{ObjectDef, PlacedObject};
use render::{Lighting, Room};
use rng::{key, mix};
use spec::{GroundTruthSpec, ScenarioSpec};

pub use cache::ensure_generated;
pub use write::generate;

/// Bumped whenever the generator's output for the same file changes, so caches of older output are not
/// reused.
pub const GENERATOR_REVISION: u32 = 2;

#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    // Not `source`: thiserror would make it the error's source as well, and `{:#}` would say it twice.
    #[error("cannot read scenario {path}: {error}")]
    Read { path: String, error: std::io::Error },
    #[error("invalid scenario {path}: {message}")]
    Parse { path: String, message: String },
    #[error("invalid scenario {path}: `{field}` {message}")]
    Invalid { path: String, field: String, message: String },
    #[error("writing {path}: {message}")]
    Write { path: PathBuf, message: String },
}

/// A checked scenario: everything needed to render and write it.
pub struct Scenario {
    pub name: String,
    pub description: String,
    pub seed: u64,
    pub intrinsics: Intrinsics,
    pub supersample: u32,
    pub room: Room,
    pub lighting: Lighting,
    /// Every object of any session; index = id − 1.
    pub objects: Vec<ObjectDef>,
    pub sessions: Vec<SessionPlan>,
    pub noise: crate::oracle::OracleNoise,
    pub ground_truth: GroundTruthSpec,
}

/// One session: its scene, the changes before it, the camera path and (revisits) the odometry prior.
pub struct SessionPlan {
    pub name: String,
    pub mode: SessionMode,
    pub placed: Vec<PlacedObject>,
    pub changes: Vec<SceneChange>,
    pub poses: Vec<Affine3A>,
    pub odometry: Option<Vec<Affine3A>>,
    /// Timestamp of the session's first frame, seconds. Sessions are an hour apart, as revisits happen
    /// later; distinct times also keep the oracle's per-frame noise distinct across sessions.
    pub start_time: f64,
}

/// Frame rate of generated sessions.
pub const FRAME_RATE: f64 = 30.0;
const SESSION_GAP_S: f64 = 3600.0;

/// Reads and checks a scenario file. Only a regular file of at most
/// [`MAX_SETTINGS_BYTES`](dgsg_components::textfile::MAX_SETTINGS_BYTES) is read, so a FIFO or a device
/// given by mistake fails at once instead of blocking or reading without end.
pub fn load(path: &Path) -> Result<Scenario, ScenarioError> {
    let origin = path.display().to_string();
    let text = dgsg_components::textfile::read_text_file(path, dgsg_components::textfile::MAX_SETTINGS_BYTES)
        .map_err(|error| ScenarioError::Read { path: origin.clone(), error })?;
    from_toml_str(&text, &origin)
}

/// Parses and checks scenario text; `origin` names the file in errors.
pub fn from_toml_str(text: &str, origin: &str) -> Result<Scenario, ScenarioError> {
    let parse_error = |e: toml::de::Error| ScenarioError::Parse { path: origin.to_string(), message: e.to_string() };
    let spec: ScenarioSpec = toml::from_str(text).map_err(parse_error)?;
    let table: toml::Table = text.parse().map_err(parse_error)?;
    if let Some((field, value)) = first_non_finite(&toml::Value::Table(table), String::new()) {
        return Err(invalid(
            origin,
            &field,
            format!("is {value}, expected a finite number (no length, angle, colour or rate is infinite or NaN)"),
        ));
    }
    build(&spec, origin)
}

/// The first `inf` or `nan` anywhere in the file, with its field path (`mapping.trajectory.look_at[0]`,
/// `object[2] (mug).position[1]`). TOML can write both, the spec's `f32` fields accept them, and none of
/// the generator's numbers has a meaning for them, so one check over the whole file covers every field,
/// including those added later.
fn first_non_finite(value: &toml::Value, path: String) -> Option<(String, f64)> {
    match value {
        toml::Value::Float(f) if !f.is_finite() => Some((path, *f)),
        toml::Value::Array(items) => items.iter().enumerate().find_map(|(i, item)| {
            // Tables of an array are named like the checks name them: `object[3] (mug_1)`.
            let name = item.get("name").and_then(toml::Value::as_str).map(|n| format!(" ({n})")).unwrap_or_default();
            first_non_finite(item, format!("{path}[{i}]{name}"))
        }),
        toml::Value::Table(table) => table.iter().find_map(|(key, item)| {
            let path = if path.is_empty() { key.clone() } else { format!("{path}.{key}") };
            first_non_finite(item, path)
        }),
        _ => None,
    }
}

fn invalid(origin: &str, field: &str, message: impl Into<String>) -> ScenarioError {
    ScenarioError::Invalid { path: origin.to_string(), field: field.to_string(), message: message.into() }
}

fn intrinsics_of(spec: &spec::CameraSpec, origin: &str) -> Result<Intrinsics, ScenarioError> {
    if !(8..=4096).contains(&spec.width) || !(8..=4096).contains(&spec.height) {
        return Err(invalid(
            origin,
            "camera",
            format!("size {}×{}, expected 8 to 4096 pixels each way", spec.width, spec.height),
        ));
    }
    if !(spec.fov_y_deg.is_finite() && spec.fov_y_deg > 5.0 && spec.fov_y_deg < 170.0) {
        return Err(invalid(origin, "camera.fov_y_deg", format!("is {}, expected 5 to 170 degrees", spec.fov_y_deg)));
    }
    if !(1..=8).contains(&spec.supersample) {
        return Err(invalid(origin, "camera.supersample", format!("is {}, expected 1 to 8", spec.supersample)));
    }
    let fy = spec.fy.unwrap_or(0.5 * spec.height as f32 / (0.5 * spec.fov_y_deg.to_radians()).tan());
    let k = Intrinsics {
        width: spec.width,
        height: spec.height,
        fx: spec.fx.unwrap_or(fy),
        fy,
        cx: spec.cx.unwrap_or(0.5 * spec.width as f32),
        cy: spec.cy.unwrap_or(0.5 * spec.height as f32),
    };
    if !k.is_valid() {
        return Err(invalid(origin, "camera", format!("{k} has non-positive or non-finite focal lengths")));
    }
    Ok(k)
}

fn build(spec: &ScenarioSpec, origin: &str) -> Result<Scenario, ScenarioError> {
    layout::check_name(origin, "name", &spec.name)?;
    layout::check_name(origin, "mapping.name", &spec.mapping.name)?;
    let intrinsics = intrinsics_of(&spec.camera, origin)?;
    let room_size = Vec3::from(spec.room.size);
    if !(room_size.is_finite() && room_size.min_element() >= 0.5 && room_size.max_element() <= 60.0) {
        return Err(invalid(
            origin,
            "room.size",
            format!("is {:?}, expected three lengths from 0.5 to 60 m", spec.room.size),
        ));
    }
    for (field, m) in
        [("room.floor", &spec.room.floor), ("room.wall", &spec.room.wall), ("room.ceiling", &spec.room.ceiling)]
    {
        layout::check_material(origin, field, m)?;
    }
    let l = &spec.lighting;
    if !(l.ambient.is_finite() && (0.0..=1.0).contains(&l.ambient)) {
        return Err(invalid(origin, "lighting.ambient", format!("is {}, expected a number in [0, 1]", l.ambient)));
    }
    if !(l.intensity.is_finite() && l.intensity >= 0.0 && l.fill.is_finite() && l.fill >= 0.0) {
        return Err(invalid(origin, "lighting", "`intensity` and `fill` must be finite numbers ≥ 0"));
    }
    if !(Vec3::from(l.direction).is_finite() && Vec3::from(l.direction).length() > 1e-6) {
        return Err(invalid(origin, "lighting.direction", format!("is {:?}, expected a non-zero vector", l.direction)));
    }
    spec.perception.validate("perception").map_err(|m| ScenarioError::Invalid {
        path: origin.to_string(),
        field: "perception".into(),
        message: m,
    })?;
    let gt = &spec.ground_truth;
    for (field, v) in [
        ("ground_truth.point_spacing", gt.point_spacing),
        ("ground_truth.structure_point_spacing", gt.structure_point_spacing),
    ] {
        // Below 2 mm the clouds reach gigabytes; above 20 cm they no longer describe small objects.
        if !(v.is_finite() && (0.002..=0.2).contains(&v)) {
            return Err(invalid(origin, field, format!("is {v}, expected 0.002 to 0.2 m")));
        }
    }
    let layout = layout::build(spec, origin, room_size)?;
    let room = Room {
        size: room_size,
        floor: texture::Material::from_spec(&spec.room.floor, mix(&[spec.seed, key("floor")])),
        wall: texture::Material::from_spec(&spec.room.wall, mix(&[spec.seed, key("wall")])),
        ceiling: texture::Material::from_spec(&spec.room.ceiling, mix(&[spec.seed, key("ceiling")])),
    };
    let mut sessions = Vec::new();
    for (index, session) in layout.sessions.into_iter().enumerate() {
        let (field, trajectory, odometry) = if index == 0 {
            ("mapping.trajectory".to_string(), &spec.mapping.trajectory, None)
        } else {
            let r = &spec.revisits[index - 1];
            (format!("revisit[{}] ({}).trajectory", index - 1, r.name), &r.trajectory, Some(&r.odometry))
        };
        let objects: Vec<(String, shapes::Aabb)> =
            session.placed.iter().map(|p| (layout.objects[p.object].name.clone(), p.aabb)).collect();
        let ctx =
            trajectory::PathContext { origin, field: &field, room: room_size, objects: &objects, seed: spec.seed };
        let poses = trajectory::camera_path(trajectory, &ctx)?;
        let odometry = match odometry {
            Some(o) => {
                let numbers =
                    o.offset.iter().chain([&o.yaw_deg, &o.drift_per_metre, &o.yaw_drift_deg_per_metre, &o.scale_error]);
                if numbers.clone().any(|v| !v.is_finite()) || o.drift_per_metre < 0.0 || o.scale_error <= -1.0 {
                    return Err(invalid(
                        origin,
                        &field.replace(".trajectory", ".odometry"),
                        "needs finite numbers, drift_per_metre ≥ 0 and scale_error > −1",
                    ));
                }
                Some(trajectory::odometry(&poses, o, mix(&[spec.seed, key(&session.name)])))
            }
            None => None,
        };
        sessions.push(SessionPlan {
            name: session.name,
            mode: session.mode,
            placed: session.placed,
            changes: session.changes,
            poses,
            odometry,
            start_time: index as f64 * SESSION_GAP_S,
        });
    }
    let mut noise = spec.perception.clone();
    // 53 bits, so the seed survives JSON readers that parse numbers as doubles.
    noise.seed = Some(noise.seed.unwrap_or(mix(&[spec.seed, key("perception")]) >> 11));
    Ok(Scenario {
        name: spec.name.clone(),
        description: spec.description.clone(),
        seed: spec.seed,
        intrinsics,
        supersample: spec.camera.supersample,
        room,
        lighting: Lighting::from_spec(&spec.lighting),
        objects: layout.objects,
        sessions,
        noise,
        ground_truth: spec.ground_truth.clone(),
    })
}
