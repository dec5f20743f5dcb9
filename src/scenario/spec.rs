//! The scenario file (TOML) as written by people. Every table refuses unknown keys, so a typo is an error
//! that names the key instead of a silent default. Range and cross-reference checks that types cannot
//! express live in `layout::build` and `Trajectory` validation, and name the field they reject.
//!
//! Coordinates: the room spans [0, size.x] × [0, size.y] × [0, size.z] metres, Z up. An object's local frame
//! has its origin at the centre of its footprint on its bottom face; `yaw_deg` turns it about Z
//! (counter-clockwise seen from above). Composites open or face towards local −y (a shelf's opening, the
//! front of a chair or a sofa).

use serde::{Deserialize, Serialize};

use crate::oracle::OracleNoise;

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioSpec {
    /// Names the generated sequence.
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Every random choice (textures, walks, odometry drift, perception noise) derives from this.
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub camera: CameraSpec,
    pub room: RoomSpec,
    #[serde(default)]
    pub lighting: LightingSpec,
    #[serde(default, rename = "object")]
    pub objects: Vec<ObjectSpec>,
    pub mapping: MappingSpec,
    #[serde(default, rename = "revisit")]
    pub revisits: Vec<RevisitSpec>,
    #[serde(default)]
    pub perception: OracleNoise,
    #[serde(default)]
    pub ground_truth: GroundTruthSpec,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSpec {
    pub width: u32,
    pub height: u32,
    /// Vertical field of view, used when `fy` is not given.
    pub fov_y_deg: f32,
    /// Focal lengths and principal point in pixels; by default square pixels and the image centre.
    pub fx: Option<f32>,
    pub fy: Option<f32>,
    pub cx: Option<f32>,
    pub cy: Option<f32>,
    /// Colour samples per pixel along each axis (2 → 2×2). Depth and instance ids use the pixel centre.
    pub supersample: u32,
}

impl Default for CameraSpec {
    fn default() -> Self {
        // 60° vertical is close to common RGB-D sensors (Kinect / RealSense are 43–58°) while keeping
        // enough context in view at 320×240 for the later mapping stages.
        Self { width: 320, height: 240, fov_y_deg: 60.0, fx: None, fy: None, cx: None, cy: None, supersample: 2 }
    }
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoomSpec {
    /// Extent in metres: [x, y, z]; the room spans from the origin to this corner.
    pub size: [f32; 3],
    pub floor: MaterialSpec,
    pub wall: MaterialSpec,
    pub ceiling: MaterialSpec,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LightingSpec {
    /// Light that reaches every surface regardless of its orientation, in [0, 1].
    pub ambient: f32,
    /// Direction towards the key light (need not be unit length).
    pub direction: [f32; 3],
    pub intensity: f32,
    /// A weaker light from the opposite horizontal direction, so that faces turned away from the key
    /// light still show their shape.
    pub fill: f32,
}

impl Default for LightingSpec {
    fn default() -> Self {
        Self { ambient: 0.35, direction: [0.4, 0.25, 1.0], intensity: 0.6, fill: 0.2 }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TextureKind {
    Solid,
    Checker,
    Stripes,
    Noise,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Axis {
    X,
    Y,
    Z,
}

#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct MaterialSpec {
    #[serde(default = "default_texture")]
    pub texture: TextureKind,
    /// sRGB in [0, 1].
    pub color: [f32; 3],
    /// The second colour of checker, stripes and noise; by default a darker shade of `color`.
    #[serde(default)]
    pub color2: Option<[f32; 3]>,
    /// Checker cell, stripe period or noise feature size, metres.
    #[serde(default = "default_texture_scale")]
    pub scale: f32,
    /// Stripes run perpendicular to this local axis.
    #[serde(default = "default_axis")]
    pub axis: Axis,
}

fn default_texture() -> TextureKind {
    TextureKind::Solid
}
fn default_texture_scale() -> f32 {
    0.1
}
fn default_axis() -> Axis {
    Axis::Z
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoleSpec {
    #[serde(alias = "Asset")]
    Asset,
    #[serde(alias = "Standalone")]
    Standalone,
    #[serde(alias = "Ordinary")]
    Ordinary,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShapeKind {
    Box,
    Cylinder,
    /// An ellipsoid when the three sizes differ.
    Sphere,
    /// Top slab and four legs.
    Table,
    /// Seat, four legs and a backrest at local +y.
    Chair,
    /// Seat block, backrest at local +y and two armrests.
    Sofa,
    /// An open bookcase: sides, back, top, bottom and `levels − 1` boards, open towards local −y.
    Shelf,
    /// A shelf whose left half of the front is closed by a door.
    Cabinet,
    /// Base disc, pole and shade.
    Lamp,
}

impl ShapeKind {
    pub fn name(self) -> &'static str {
        match self {
            ShapeKind::Box => "box",
            ShapeKind::Cylinder => "cylinder",
            ShapeKind::Sphere => "sphere",
            ShapeKind::Table => "table",
            ShapeKind::Chair => "chair",
            ShapeKind::Sofa => "sofa",
            ShapeKind::Shelf => "shelf",
            ShapeKind::Cabinet => "cabinet",
            ShapeKind::Lamp => "lamp",
        }
    }
}

/// Where an object stands: on the floor (or at an elevation) at `position`, or on / in a named Asset.
/// Exactly one of `position`, `on` and `in` is given.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlacementSpec {
    /// Footprint centre [x, y] in room coordinates.
    #[serde(default)]
    pub position: Option<[f32; 2]>,
    /// Height of the bottom face above the floor, with `position` (wall shelves, ceiling lights).
    #[serde(default)]
    pub elevation: Option<f32>,
    /// Rotation about Z in degrees; relative to the parent's with `on` / `in`.
    #[serde(default)]
    pub yaw_deg: Option<f32>,
    /// Rest on top of this Asset.
    #[serde(default)]
    pub on: Option<String>,
    /// Rest inside this Asset (a shelf or cabinet), on the board of `level` (0: the bottom).
    #[serde(default, rename = "in")]
    pub inside: Option<String>,
    /// Footprint centre relative to the centre of the parent's supporting surface, in the parent's frame.
    #[serde(default)]
    pub offset: Option<[f32; 2]>,
    #[serde(default)]
    pub level: Option<u32>,
}

/// The placement keys repeat `PlacementSpec`'s on purpose: serde's `flatten` cannot be combined with
/// `deny_unknown_fields`, and a typo in a scenario must stay an error that names the key.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectSpec {
    /// Unique within the scenario; changes and placements refer to objects by name.
    pub name: String,
    /// Lower-case words, e.g. "coffee table"; queries and the oracle's features are built from it.
    pub category: String,
    pub role: RoleSpec,
    pub shape: ShapeKind,
    /// [x, y, z] extent in the object's local frame, metres.
    pub size: [f32; 3],
    #[serde(default)]
    pub position: Option<[f32; 2]>,
    #[serde(default)]
    pub elevation: Option<f32>,
    #[serde(default)]
    pub yaw_deg: Option<f32>,
    #[serde(default)]
    pub on: Option<String>,
    #[serde(default, rename = "in")]
    pub inside: Option<String>,
    #[serde(default)]
    pub offset: Option<[f32; 2]>,
    #[serde(default)]
    pub level: Option<u32>,
    /// Compartments of a shelf or cabinet (shelf: 3, cabinet: 2 by default).
    #[serde(default)]
    pub levels: Option<u32>,
    pub material: MaterialSpec,
    /// Material of secondary parts of composites (legs, lamp pole and base, shelf frame); by default a
    /// darker shade of `material`.
    #[serde(default)]
    pub trim: Option<MaterialSpec>,
}

impl ObjectSpec {
    pub fn placement(&self) -> PlacementSpec {
        PlacementSpec {
            position: self.position,
            elevation: self.elevation,
            yaw_deg: self.yaw_deg,
            on: self.on.clone(),
            inside: self.inside.clone(),
            offset: self.offset,
            level: self.level,
        }
    }
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MappingSpec {
    #[serde(default = "default_mapping_name")]
    pub name: String,
    pub trajectory: TrajectorySpec,
}

fn default_mapping_name() -> String {
    "mapping".to_string()
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RevisitSpec {
    pub name: String,
    pub trajectory: TrajectorySpec,
    #[serde(default)]
    pub odometry: OdometrySpec,
    /// Applied in order to the scene as the previous session left it.
    #[serde(default, rename = "change")]
    pub changes: Vec<ChangeSpec>,
}

/// One change: exactly one of `remove`, `move` (with a new placement) and `add` (a whole object).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChangeSpec {
    #[serde(default)]
    pub remove: Option<String>,
    #[serde(default, rename = "move")]
    pub move_object: Option<String>,
    #[serde(default)]
    pub add: Option<ObjectSpec>,
    #[serde(default)]
    pub position: Option<[f32; 2]>,
    #[serde(default)]
    pub elevation: Option<f32>,
    #[serde(default)]
    pub yaw_deg: Option<f32>,
    #[serde(default)]
    pub on: Option<String>,
    #[serde(default, rename = "in")]
    pub inside: Option<String>,
    #[serde(default)]
    pub offset: Option<[f32; 2]>,
    #[serde(default)]
    pub level: Option<u32>,
}

impl ChangeSpec {
    pub fn placement(&self) -> PlacementSpec {
        PlacementSpec {
            position: self.position,
            elevation: self.elevation,
            yaw_deg: self.yaw_deg,
            on: self.on.clone(),
            inside: self.inside.clone(),
            offset: self.offset,
            level: self.level,
        }
    }

    /// Whether any placement field is set (only `move` may have them).
    pub fn has_placement(&self) -> bool {
        self.position.is_some()
            || self.elevation.is_some()
            || self.yaw_deg.is_some()
            || self.on.is_some()
            || self.inside.is_some()
            || self.offset.is_some()
            || self.level.is_some()
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrajectoryKind {
    /// A circle around `center` at `height`, looking at `look_at`.
    Orbit,
    /// Through `points` at constant speed, looking at `look_at` or at per-point `targets`.
    Waypoints,
    /// A seeded random walk that keeps `margin` from the walls and furniture and looks at objects.
    Walk,
}

/// A camera path. Which fields apply depends on `kind`; a field of another kind is an error.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrajectorySpec {
    pub kind: TrajectoryKind,
    pub frames: u32,
    /// Orbit: circle centre [x, y] (default: the room centre).
    #[serde(default)]
    pub center: Option<[f32; 2]>,
    /// Orbit: circle radius (default: 35 % of the smaller room side).
    #[serde(default)]
    pub radius: Option<f32>,
    /// Orbit and walk: camera height (default 1.4 m).
    #[serde(default)]
    pub height: Option<f32>,
    /// Orbit and waypoints: the point looked at (orbit default: centre of the objects' bounds).
    #[serde(default)]
    pub look_at: Option<[f32; 3]>,
    /// Orbit: full turns over the session (default 1).
    #[serde(default)]
    pub turns: Option<f32>,
    /// Orbit: starting angle, degrees counter-clockwise from +x (default 0).
    #[serde(default)]
    pub start_deg: Option<f32>,
    /// Orbit and walk: vertical swing of the camera, metres (default 0.1), for parallax.
    #[serde(default)]
    pub bob: Option<f32>,
    /// Waypoints: camera positions [x, y, z].
    #[serde(default)]
    pub points: Option<Vec<[f32; 3]>>,
    /// Waypoints: a look-at point per waypoint (instead of `look_at`).
    #[serde(default)]
    pub targets: Option<Vec<[f32; 3]>>,
    /// Walk: its own seed (default: derived from the scenario seed and the session).
    #[serde(default)]
    pub seed: Option<u64>,
    /// Walk: metres per frame (default 0.04).
    #[serde(default)]
    pub step: Option<f32>,
    /// Walk: clearance kept from walls and tall furniture, metres (default 0.5).
    #[serde(default)]
    pub margin: Option<f32>,
    /// Walk: frames between choosing a new object to look at (default 24).
    #[serde(default)]
    pub retarget_every: Option<u32>,
}

/// A drifting odometry prior of a revisit's camera (written to odometry.txt; poses.txt stays true).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct OdometrySpec {
    /// Error of the starting position, metres, in world axes.
    pub offset: [f32; 3],
    /// Error of the starting heading, degrees about Z.
    pub yaw_deg: f32,
    /// Random-walk drift of position: standard deviation per metre travelled.
    pub drift_per_metre: f32,
    /// Systematic heading drift, degrees per metre travelled.
    pub yaw_drift_deg_per_metre: f32,
    /// Odometry's scale error: travelled distance is multiplied by (1 + this).
    pub scale_error: f32,
}

impl Default for OdometrySpec {
    fn default() -> Self {
        // Visual-inertial odometry of a handheld sensor drifts about 1–2 % of the distance travelled.
        Self { offset: [0.0; 3], yaw_deg: 0.0, drift_per_metre: 0.015, yaw_drift_deg_per_metre: 0.5, scale_error: 0.01 }
    }
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct GroundTruthSpec {
    /// Spacing of surface samples on objects, metres.
    pub point_spacing: f32,
    /// Spacing on walls, floor and ceiling. They are excluded from segmentation metrics but present so
    /// that a primitive on a wall matches the wall, not an object nearby; one voxel (3 cm) is enough.
    pub structure_point_spacing: f32,
}

impl Default for GroundTruthSpec {
    fn default() -> Self {
        // 1.5 cm is half a voxel: every 3 cm voxel of an object surface holds several labelled points.
        Self { point_spacing: 0.015, structure_point_spacing: 0.03 }
    }
}
