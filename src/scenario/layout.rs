//! From the scenario file to a checked scene: objects built from primitives (composites included), their
//! placements resolved ("on" / "in" an Asset, or on the floor), and the scene of every session after its
//! changes. Every rejection names the file and the field.

use dgsg_components::SessionMode;
use glam::{Affine3A, Quat, Vec2, Vec3};
use std::collections::{BTreeMap, HashMap};

use super::ScenarioError;
use super::rng::{key, mix};
use super::shapes::{Aabb, Primitive};
use super::spec::{ChangeSpec, MaterialSpec, ObjectSpec, PlacementSpec, RoleSpec, ScenarioSpec, ShapeKind};
use super::texture::Material;
use crate::sequence::{GtRole, SceneChange};

/// Ids of walls, floor and ceiling in instance images. They sit at the top of the u16 range so that object
/// ids (1, 2, … in declaration order) do not depend on how many structure surfaces there are.
pub const FLOOR_ID: u16 = 65001;
pub const CEILING_ID: u16 = 65002;
/// x = 0, x = size.x, y = 0, y = size.y.
pub const WALL_IDS: [u16; 4] = [65003, 65004, 65005, 65006];
pub const WALL_NAMES: [&str; 4] = ["wall_west", "wall_east", "wall_south", "wall_north"];

/// Words the query grammar uses; a category containing one would make expressions ambiguous to parse.
pub const RESERVED_WORDS: [&str; 15] = [
    "the", "a", "an", "on", "in", "between", "and", "next", "to", "near", "two", "largest", "smallest", "tallest", "of",
];

/// Whether an instance id belongs to a wall, the floor or the ceiling.
pub fn is_structure_id(id: u16) -> bool {
    id == FLOOR_ID || id == CEILING_ID || WALL_IDS.contains(&id)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Relation {
    On,
    In,
}

impl Relation {
    pub fn name(self) -> &'static str {
        match self {
            Relation::On => "on",
            Relation::In => "in",
        }
    }
}

/// One primitive of an object, with which of the object's two materials it wears.
#[derive(Clone, Debug, PartialEq)]
pub struct Part {
    pub primitive: Primitive,
    pub trim: bool,
}

/// A surface other objects can rest on (`On`, the top) or in (`In`, a compartment of a shelf or cabinet),
/// in the object's local frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Support {
    pub relation: Relation,
    pub level: u32,
    pub z: f32,
    pub center: Vec2,
    pub half: Vec2,
    /// Free height above the surface (infinite on top).
    pub clearance: f32,
}

/// An object of the scenario, in any session.
#[derive(Clone, Debug)]
pub struct ObjectDef {
    /// Its id in instance images and scene.json.
    pub id: u16,
    pub name: String,
    pub category: String,
    pub role: GtRole,
    pub shape: ShapeKind,
    pub size: Vec3,
    pub levels: u32,
    pub material: Material,
    pub trim: Material,
    /// sRGB colour of the main material, for scene.json.
    pub color: [f32; 3],
    /// The second colour of a textured main material, when the scenario names one (scene.json).
    pub color2: Option<[f32; 3]>,
    pub parts: Vec<Part>,
    pub local_bounds: Aabb,
    pub supports: Vec<Support>,
}

/// An object in one session's scene.
#[derive(Clone, Debug, PartialEq)]
pub struct PlacedObject {
    /// Index into `Scenario::objects`.
    pub object: usize,
    pub world_from_local: Affine3A,
    pub yaw: f32,
    /// Index of the parent object and how this one rests on it.
    pub parent: Option<(usize, Relation)>,
    /// World-space axis-aligned bounds of the object's surface.
    pub aabb: Aabb,
}

/// How an object is anchored: on the floor, or relative to its parent (so it follows the parent's moves).
#[derive(Clone, Debug, PartialEq)]
enum Anchor {
    World { world_from_local: Affine3A, yaw: f32 },
    Parent { parent: usize, relation: Relation, parent_from_local: Affine3A, relative_yaw: f32 },
}

/// Which objects exist and how they are anchored, in one session.
#[derive(Clone, Debug, Default)]
struct SceneState {
    anchors: BTreeMap<usize, Anchor>,
}

pub struct Layout {
    pub objects: Vec<ObjectDef>,
    /// Per session in order (mapping first): the scene and the changes applied before it.
    pub sessions: Vec<SessionLayout>,
}

pub struct SessionLayout {
    pub name: String,
    pub mode: SessionMode,
    pub placed: Vec<PlacedObject>,
    pub changes: Vec<SceneChange>,
}

struct Ctx<'a> {
    origin: &'a str,
}

impl Ctx<'_> {
    fn err(&self, field: impl Into<String>, message: impl Into<String>) -> ScenarioError {
        ScenarioError::Invalid { path: self.origin.to_string(), field: field.into(), message: message.into() }
    }
}

pub fn check_material(origin: &str, field: &str, m: &MaterialSpec) -> Result<(), ScenarioError> {
    let ctx = Ctx { origin };
    for (name, c) in [("color", Some(m.color)), ("color2", m.color2)] {
        if let Some(c) = c
            && !c.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v))
        {
            return Err(
                ctx.err(format!("{field}.{name}"), format!("is {c:?}, expected three numbers in [0, 1] (sRGB)"))
            );
        }
    }
    if !(m.scale.is_finite() && m.scale > 0.0) {
        return Err(ctx.err(format!("{field}.scale"), format!("is {}, expected a length > 0 in metres", m.scale)));
    }
    Ok(())
}

/// Checks a category: lower-case words of letters, none of them a word of the query grammar.
fn check_category(ctx: &Ctx, field: &str, category: &str) -> Result<(), ScenarioError> {
    let words: Vec<&str> = category.split(' ').collect();
    if category.is_empty() || words.iter().any(|w| w.is_empty() || !w.chars().all(|c| c.is_ascii_lowercase())) {
        return Err(ctx.err(
            field,
            format!("is \"{category}\", expected lower-case words of letters a–z separated by single spaces"),
        ));
    }
    if let Some(w) = words.iter().find(|w| RESERVED_WORDS.contains(w)) {
        return Err(ctx.err(
            field,
            format!("\"{category}\" contains \"{w}\", a word of the query grammar ({})", RESERVED_WORDS.join(", ")),
        ));
    }
    Ok(())
}

fn yaw_pose(position: Vec3, yaw: f32) -> Affine3A {
    Affine3A::from_rotation_translation(Quat::from_rotation_z(yaw), position)
}

/// Panel thickness of shelves and cabinets: 2.5 cm, thinner for doll-house sizes.
fn panel_thickness(size: Vec3) -> f32 {
    (0.025f32).min(0.1 * size.min_element())
}

/// The primitives and supporting surfaces of a shape of the given size (local frame, origin at the centre
/// of the bottom face, fronts towards −y). Proportions are those of common furniture.
pub fn build_shape(shape: ShapeKind, size: Vec3, levels: u32) -> (Vec<Part>, Vec<Support>) {
    let (hx, hy, h) = (size.x * 0.5, size.y * 0.5, size.z);
    let cuboid = |min: Vec3, max: Vec3, trim: bool| Part { primitive: Primitive::Cuboid { min, max }, trim };
    let top = |z: f32, center: Vec2, half: Vec2| Support {
        relation: Relation::On,
        level: 0,
        z,
        center,
        half,
        clearance: f32::INFINITY,
    };
    match shape {
        ShapeKind::Box => (
            vec![cuboid(Vec3::new(-hx, -hy, 0.0), Vec3::new(hx, hy, h), false)],
            vec![top(h, Vec2::ZERO, Vec2::new(hx, hy))],
        ),
        ShapeKind::Cylinder => (
            vec![Part {
                primitive: Primitive::Cylinder { center: Vec2::ZERO, radii: Vec2::new(hx, hy), z0: 0.0, z1: h },
                trim: false,
            }],
            // The square inscribed in the top ellipse.
            vec![top(h, Vec2::ZERO, Vec2::new(hx, hy) * std::f32::consts::FRAC_1_SQRT_2)],
        ),
        ShapeKind::Sphere => (
            vec![Part {
                primitive: Primitive::Ellipsoid { center: Vec3::new(0.0, 0.0, h * 0.5), radii: size * 0.5 },
                trim: false,
            }],
            Vec::new(),
        ),
        ShapeKind::Table => {
            // A 2–5 cm top and legs about 6 % of the shorter side, inset by half a leg.
            let t = (0.06 * h).clamp(0.02, 0.05).min(h * 0.5);
            let leg = (0.06 * size.x.min(size.y)).clamp(0.03, 0.07);
            let mut parts = vec![cuboid(Vec3::new(-hx, -hy, h - t), Vec3::new(hx, hy, h), false)];
            let (lx, ly) = (hx - 1.5 * leg, hy - 1.5 * leg);
            for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
                let c = Vec2::new(sx * lx, sy * ly);
                parts.push(cuboid(
                    Vec3::new(c.x - leg * 0.5, c.y - leg * 0.5, 0.0),
                    Vec3::new(c.x + leg * 0.5, c.y + leg * 0.5, h - t),
                    true,
                ));
            }
            (parts, vec![top(h, Vec2::ZERO, Vec2::new(hx, hy))])
        }
        ShapeKind::Chair => {
            // Seat at half the height, a backrest 8 % of the depth thick along +y.
            let seat = 0.5 * h;
            let ts = (0.05 * h).clamp(0.02, 0.06);
            let back = 0.08 * size.y;
            let leg = (0.08 * size.x.min(size.y)).clamp(0.02, 0.05);
            let mut parts = vec![
                cuboid(Vec3::new(-hx, -hy, seat - ts), Vec3::new(hx, hy, seat), false),
                cuboid(Vec3::new(-hx, hy - back, seat), Vec3::new(hx, hy, h), false),
            ];
            for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
                let c = Vec2::new(sx * (hx - leg * 0.5), sy * (hy - leg * 0.5));
                parts.push(cuboid(
                    Vec3::new(c.x - leg * 0.5, c.y - leg * 0.5, 0.0),
                    Vec3::new(c.x + leg * 0.5, c.y + leg * 0.5, seat - ts),
                    true,
                ));
            }
            let support = top(seat, Vec2::new(0.0, -back * 0.5), Vec2::new(hx, hy - back * 0.5));
            (parts, vec![support])
        }
        ShapeKind::Sofa => {
            // Seat block at 45 % of the height, backrest a quarter of the depth, armrests 12 % of the
            // width at 65 % of the height.
            let seat = 0.45 * h;
            let back = 0.25 * size.y;
            let arm = 0.12 * size.x;
            let arm_h = 0.65 * h;
            let parts = vec![
                cuboid(Vec3::new(-hx + arm, -hy, 0.0), Vec3::new(hx - arm, hy - back, seat), false),
                cuboid(Vec3::new(-hx, hy - back, 0.0), Vec3::new(hx, hy, h), false),
                cuboid(Vec3::new(-hx, -hy, 0.0), Vec3::new(-hx + arm, hy - back, arm_h), true),
                cuboid(Vec3::new(hx - arm, -hy, 0.0), Vec3::new(hx, hy - back, arm_h), true),
            ];
            let support = top(seat, Vec2::new(0.0, -back * 0.5), Vec2::new(hx - arm, hy - back * 0.5));
            (parts, vec![support])
        }
        ShapeKind::Shelf | ShapeKind::Cabinet => {
            let p = panel_thickness(size);
            let n = levels.max(1);
            let mut parts = vec![
                cuboid(Vec3::new(-hx, -hy, 0.0), Vec3::new(-hx + p, hy, h), true),
                cuboid(Vec3::new(hx - p, -hy, 0.0), Vec3::new(hx, hy, h), true),
                cuboid(Vec3::new(-hx + p, hy - p, 0.0), Vec3::new(hx - p, hy, h), true),
                cuboid(Vec3::new(-hx + p, -hy, 0.0), Vec3::new(hx - p, hy - p, p), false),
                cuboid(Vec3::new(-hx + p, -hy, h - p), Vec3::new(hx - p, hy - p, h), false),
            ];
            // n compartments of equal clear height between bottom and top boards, n − 1 boards between.
            let clear = (h - 2.0 * p - (n - 1) as f32 * p) / n as f32;
            let mut supports = vec![top(h, Vec2::ZERO, Vec2::new(hx, hy))];
            for k in 0..n {
                let floor = p + k as f32 * (clear + p);
                if k > 0 {
                    parts.push(cuboid(Vec3::new(-hx + p, -hy, floor - p), Vec3::new(hx - p, hy - p, floor), false));
                }
                supports.push(Support {
                    relation: Relation::In,
                    level: k,
                    z: floor,
                    center: Vec2::new(0.0, -p * 0.5),
                    half: Vec2::new(hx - p, hy - p * 0.5),
                    clearance: clear,
                });
            }
            if shape == ShapeKind::Cabinet {
                // A door over the left half of the front, flush with the front edge.
                parts.push(cuboid(Vec3::new(-hx, -hy - p, 0.0), Vec3::new(0.0, -hy, h), true));
            }
            (parts, supports)
        }
        ShapeKind::Lamp => {
            // A base disc half as wide as the shade, a 2 cm pole, a shade over the top 35 %.
            let base_h = (0.03 * h).max(0.01);
            let shade_z0 = 0.65 * h;
            let pole_r = (0.03 * size.x.min(size.y)).clamp(0.005, 0.02);
            let parts = vec![
                Part {
                    primitive: Primitive::Cylinder {
                        center: Vec2::ZERO,
                        radii: Vec2::new(hx, hy) * 0.5,
                        z0: 0.0,
                        z1: base_h,
                    },
                    trim: true,
                },
                Part {
                    primitive: Primitive::Cylinder {
                        center: Vec2::ZERO,
                        radii: Vec2::splat(pole_r),
                        z0: base_h,
                        z1: shade_z0,
                    },
                    trim: true,
                },
                Part {
                    primitive: Primitive::Cylinder {
                        center: Vec2::ZERO,
                        radii: Vec2::new(hx, hy),
                        z0: shade_z0,
                        z1: h,
                    },
                    trim: false,
                },
            ];
            (parts, Vec::new())
        }
    }
}

/// World-space bounds of a primitive under a yaw-and-translation pose; exact for every primitive kind.
fn world_bounds(primitive: &Primitive, pose: &Affine3A, yaw: f32) -> Aabb {
    let (s, c) = yaw.sin_cos();
    let (s, c) = (s.abs(), c.abs());
    let rotated_half = |r: Vec2| Vec2::new((r.x * c).hypot(r.y * s), (r.x * s).hypot(r.y * c));
    match *primitive {
        Primitive::Cuboid { min, max } => {
            let mut b = Aabb::EMPTY;
            for i in 0..8 {
                let corner = Vec3::new(
                    if i & 1 == 0 { min.x } else { max.x },
                    if i & 2 == 0 { min.y } else { max.y },
                    if i & 4 == 0 { min.z } else { max.z },
                );
                b = b.grow(pose.transform_point3(corner));
            }
            b
        }
        Primitive::Cylinder { center, radii, z0, z1 } => {
            let c0 = pose.transform_point3(Vec3::new(center.x, center.y, z0));
            let half = rotated_half(radii);
            Aabb {
                min: Vec3::new(c0.x - half.x, c0.y - half.y, c0.z),
                max: Vec3::new(c0.x + half.x, c0.y + half.y, c0.z + (z1 - z0)),
            }
        }
        Primitive::Ellipsoid { center, radii } => {
            let c0 = pose.transform_point3(center);
            let half = rotated_half(Vec2::new(radii.x, radii.y));
            let half = Vec3::new(half.x, half.y, radii.z);
            Aabb { min: c0 - half, max: c0 + half }
        }
    }
}

pub fn object_world_bounds(def: &ObjectDef, pose: &Affine3A, yaw: f32) -> Aabb {
    def.parts.iter().fold(Aabb::EMPTY, |b, p| b.union(world_bounds(&p.primitive, pose, yaw)))
}

fn build_object(ctx: &Ctx, field: &str, spec: &ObjectSpec, id: u16, seed: u64) -> Result<ObjectDef, ScenarioError> {
    let size = Vec3::from(spec.size);
    if spec.name.is_empty() {
        return Err(ctx.err(format!("{field}.name"), "is empty"));
    }
    check_category(ctx, &format!("{field}.category"), &spec.category)?;
    if !size.is_finite() || size.min_element() <= 0.0 {
        return Err(
            ctx.err(format!("{field}.size"), format!("is {:?}, expected three lengths > 0 in metres", spec.size))
        );
    }
    check_material(ctx.origin, &format!("{field}.material"), &spec.material)?;
    if let Some(trim) = &spec.trim {
        check_material(ctx.origin, &format!("{field}.trim"), trim)?;
    }
    let container = matches!(spec.shape, ShapeKind::Shelf | ShapeKind::Cabinet);
    if spec.levels.is_some() && !container {
        return Err(ctx.err(
            format!("{field}.levels"),
            format!("applies to shelf and cabinet shapes, not {}", spec.shape.name()),
        ));
    }
    let levels = spec.levels.unwrap_or(if spec.shape == ShapeKind::Cabinet { 2 } else { 3 });
    if container && !(1..=8).contains(&levels) {
        return Err(ctx.err(format!("{field}.levels"), format!("is {levels}, expected 1 to 8")));
    }
    if container {
        let p = panel_thickness(size);
        let clear = (size.z - 2.0 * p - (levels - 1) as f32 * p) / levels as f32;
        if clear < 0.02 {
            return Err(ctx.err(
                format!("{field}.levels"),
                format!("{levels} compartments do not fit in a height of {} m", size.z),
            ));
        }
    }
    let role = match spec.role {
        RoleSpec::Asset => GtRole::Asset,
        RoleSpec::Standalone => GtRole::Standalone,
        RoleSpec::Ordinary => GtRole::Ordinary,
    };
    let noise_seed = mix(&[seed, key(&spec.name)]);
    let material = Material::from_spec(&spec.material, noise_seed);
    // Trims are 60 % as bright by default: legs and frames read as a different part of the same object.
    let trim = match &spec.trim {
        Some(t) => Material::from_spec(t, noise_seed ^ 1),
        None => material.darker(0.6),
    };
    let (parts, supports) = build_shape(spec.shape, size, levels);
    let local_bounds = parts.iter().fold(Aabb::EMPTY, |b, p| b.union(p.primitive.bounds()));
    Ok(ObjectDef {
        id,
        name: spec.name.clone(),
        category: spec.category.clone(),
        role,
        shape: spec.shape,
        size,
        levels,
        material,
        trim,
        color: spec.material.color,
        color2: spec.material.color2.filter(|_| spec.material.texture != super::spec::TextureKind::Solid),
        parts,
        local_bounds,
        supports,
    })
}

struct Builder<'a> {
    ctx: Ctx<'a>,
    room: Vec3,
    objects: Vec<ObjectDef>,
    by_name: HashMap<String, usize>,
}

impl Builder<'_> {
    fn world_pose(&self, state: &SceneState, index: usize) -> (Affine3A, f32) {
        match &state.anchors[&index] {
            Anchor::World { world_from_local, yaw } => (*world_from_local, *yaw),
            Anchor::Parent { parent, parent_from_local, relative_yaw, .. } => {
                let (parent_pose, parent_yaw) = self.world_pose(state, *parent);
                (parent_pose * *parent_from_local, parent_yaw + relative_yaw)
            }
        }
    }

    fn placed(&self, state: &SceneState) -> Vec<PlacedObject> {
        state
            .anchors
            .iter()
            .map(|(&index, anchor)| {
                let (pose, yaw) = self.world_pose(state, index);
                let parent = match anchor {
                    Anchor::Parent { parent, relation, .. } => Some((*parent, *relation)),
                    Anchor::World { .. } => None,
                };
                PlacedObject {
                    object: index,
                    world_from_local: pose,
                    yaw,
                    parent,
                    aabb: object_world_bounds(&self.objects[index], &pose, yaw),
                }
            })
            .collect()
    }

    /// Resolves a placement of object `index` into an anchor, checking it against the current scene.
    /// `current_yaw` is the object's world yaw before a move (kept when the move gives none).
    fn anchor(
        &self,
        field: &str,
        state: &SceneState,
        index: usize,
        placement: &PlacementSpec,
        current_yaw: Option<f32>,
    ) -> Result<Anchor, ScenarioError> {
        let ctx = &self.ctx;
        let object = &self.objects[index];
        let given = [placement.position.is_some(), placement.on.is_some(), placement.inside.is_some()];
        match given.iter().filter(|&&g| g).count() {
            1 => {}
            0 => return Err(ctx.err(field, "needs a placement: one of `position`, `on` or `in`")),
            _ => return Err(ctx.err(field, "has more than one of `position`, `on` and `in`; give exactly one")),
        }
        let yaw_deg = placement.yaw_deg.unwrap_or(0.0);
        if !yaw_deg.is_finite() {
            return Err(ctx.err(format!("{field}.yaw_deg"), "is not a finite number of degrees"));
        }
        if let Some(position) = placement.position {
            if placement.offset.is_some() || placement.level.is_some() {
                return Err(ctx.err(field, "`offset` and `level` apply to `on` / `in` placements, not `position`"));
            }
            let elevation = placement.elevation.unwrap_or(0.0);
            if !(position.iter().all(|v| v.is_finite()) && elevation.is_finite() && elevation >= 0.0) {
                return Err(ctx.err(
                    format!("{field}.position"),
                    format!("{position:?} at elevation {elevation}: expected finite coordinates and an elevation ≥ 0"),
                ));
            }
            let yaw = placement.yaw_deg.map(f32::to_radians).or(current_yaw).unwrap_or(0.0);
            let pose = yaw_pose(Vec3::new(position[0], position[1], elevation), yaw);
            let bounds = object_world_bounds(object, &pose, yaw);
            // One millimetre of tolerance for objects flush with a wall.
            if bounds.min.cmplt(Vec3::splat(-1e-3)).any() || bounds.max.cmpgt(self.room + 1e-3).any() {
                return Err(ctx.err(
                    format!("{field}.position"),
                    format!(
                        "puts `{}` (bounds {:.3?} – {:.3?}) outside the room (0 – {:.3?})",
                        object.name,
                        bounds.min.to_array(),
                        bounds.max.to_array(),
                        self.room.to_array()
                    ),
                ));
            }
            return Ok(Anchor::World { world_from_local: pose, yaw });
        }
        if placement.elevation.is_some() {
            return Err(ctx.err(format!("{field}.elevation"), "applies to `position` placements only"));
        }
        let (relation, parent_name, key_name) = match (&placement.on, &placement.inside) {
            (Some(p), None) => (Relation::On, p, "on"),
            (None, Some(p)) => (Relation::In, p, "in"),
            _ => unreachable!("exactly one placement was checked above"),
        };
        if placement.level.is_some() && relation == Relation::On {
            return Err(ctx.err(format!("{field}.level"), "applies to `in` placements only"));
        }
        if object.role != GtRole::Ordinary {
            return Err(ctx.err(
                format!("{field}.{key_name}"),
                format!("`{}` is {:?}; only ordinary objects rest on or in assets (assets and standalone objects are rooted in the room)", object.name, object.role),
            ));
        }
        let Some(&parent) = self.by_name.get(parent_name.as_str()) else {
            return Err(ctx.err(
                format!("{field}.{key_name}"),
                format!("names `{parent_name}`, which is no object of the scenario"),
            ));
        };
        let parent_def = &self.objects[parent];
        if parent_def.role != GtRole::Asset {
            return Err(ctx.err(
                format!("{field}.{key_name}"),
                format!("names `{parent_name}`, which is {:?}; a parent must be an asset", parent_def.role),
            ));
        }
        if !state.anchors.contains_key(&parent) {
            return Err(ctx.err(
                format!("{field}.{key_name}"),
                format!("names `{parent_name}`, which is not in the scene at this point (removed, or added later)"),
            ));
        }
        let level = placement.level.unwrap_or(0);
        let Some(support) = parent_def.supports.iter().find(|s| s.relation == relation && s.level == level) else {
            let what = match relation {
                Relation::On => format!("a {} has no top to rest on", parent_def.shape.name()),
                Relation::In if matches!(parent_def.shape, ShapeKind::Shelf | ShapeKind::Cabinet) => {
                    format!("`level` is {level} but `{parent_name}` has levels 0 to {}", parent_def.levels - 1)
                }
                Relation::In => format!("a {} has no compartment; use a shelf or cabinet", parent_def.shape.name()),
            };
            return Err(ctx.err(format!("{field}.{key_name}"), what));
        };
        let offset = Vec2::from(placement.offset.unwrap_or([0.0, 0.0]));
        if !offset.is_finite() {
            return Err(ctx.err(format!("{field}.offset"), "is not finite"));
        }
        let parent_yaw = self.world_pose(state, parent).1;
        let relative_yaw = match (placement.yaw_deg, current_yaw) {
            (Some(d), _) => d.to_radians(),
            (None, Some(world_yaw)) => world_yaw - parent_yaw,
            (None, None) => 0.0,
        };
        let center = support.center + offset;
        let parent_from_local = yaw_pose(Vec3::new(center.x, center.y, support.z), relative_yaw);
        // The child's footprint in the parent's frame.
        let footprint = object_world_bounds(object, &parent_from_local, relative_yaw);
        let lo = support.center - support.half;
        let hi = support.center + support.half;
        let inside = |margin: f32| {
            footprint.min.x >= lo.x - margin
                && footprint.min.y >= lo.y - margin
                && footprint.max.x <= hi.x + margin
                && footprint.max.y <= hi.y + margin
        };
        match relation {
            Relation::On if center.x < lo.x || center.x > hi.x || center.y < lo.y || center.y > hi.y => {
                return Err(ctx.err(
                    format!("{field}.offset"),
                    format!(
                        "{:?} puts the centre of `{}` off the top of `{parent_name}` (offsets within ±{:.3?})",
                        offset.to_array(),
                        object.name,
                        support.half.to_array()
                    ),
                ));
            }
            Relation::In if !inside(1e-3) => {
                return Err(ctx.err(
                    format!("{field}.offset"),
                    format!("`{}` at offset {:?} does not fit in the compartment of `{parent_name}` (inner half size {:.3?})", object.name, offset.to_array(), support.half.to_array()),
                ));
            }
            _ => {}
        }
        if object.size.z > support.clearance + 1e-4 {
            return Err(ctx.err(
                format!("{field}.level"),
                format!(
                    "`{}` is {} m tall but level {level} of `{parent_name}` is {:.3} m high",
                    object.name, object.size.z, support.clearance
                ),
            ));
        }
        Ok(Anchor::Parent { parent, relation, parent_from_local, relative_yaw })
    }

    fn children_of(&self, state: &SceneState, parent: usize) -> Vec<usize> {
        state
            .anchors
            .iter()
            .filter(|(_, a)| matches!(a, Anchor::Parent { parent: p, .. } if *p == parent))
            .map(|(&i, _)| i)
            .collect()
    }

    fn check_in_room(&self, field: &str, state: &SceneState) -> Result<(), ScenarioError> {
        for placed in self.placed(state) {
            let b = placed.aabb;
            if b.min.cmplt(Vec3::splat(-1e-3)).any() || b.max.cmpgt(self.room + 1e-3).any() {
                return Err(self.ctx.err(
                    field,
                    format!(
                        "`{}` ends up outside the room (bounds {:.3?} – {:.3?})",
                        self.objects[placed.object].name,
                        b.min.to_array(),
                        b.max.to_array()
                    ),
                ));
            }
        }
        Ok(())
    }

    fn apply_change(
        &mut self,
        field: &str,
        state: &mut SceneState,
        change: &ChangeSpec,
        seed: u64,
        changes: &mut Vec<SceneChange>,
    ) -> Result<(), ScenarioError> {
        let kinds = [change.remove.is_some(), change.move_object.is_some(), change.add.is_some()];
        if kinds.iter().filter(|&&k| k).count() != 1 {
            return Err(self.ctx.err(field, "needs exactly one of `remove = \"name\"`, `move = \"name\"` (with a new placement) or `add` (an object table)"));
        }
        if change.move_object.is_none() && change.has_placement() {
            return Err(self.ctx.err(field, "placement fields (position, on, in, offset, level, yaw_deg, elevation) belong to `move` changes; an added object carries its own"));
        }
        let lookup = |name: &str, key_name: &str| -> Result<usize, ScenarioError> {
            let Some(&index) = self.by_name.get(name) else {
                return Err(self.ctx.err(
                    format!("{field}.{key_name}"),
                    format!("names `{name}`, which is no object of the scenario"),
                ));
            };
            if !state.anchors.contains_key(&index) {
                return Err(self.ctx.err(
                    format!("{field}.{key_name}"),
                    format!("names `{name}`, which is not in the scene at this point"),
                ));
            }
            Ok(index)
        };
        if let Some(name) = &change.remove {
            let index = lookup(name, "remove")?;
            // An asset goes with what rests on or in it, as in the paper's graph update.
            let mut doomed = vec![index];
            doomed.extend(self.children_of(state, index));
            for i in doomed {
                state.anchors.remove(&i);
                changes.push(SceneChange::Remove { object: u32::from(self.objects[i].id) });
            }
        } else if let Some(name) = &change.move_object {
            let index = lookup(name, "move")?;
            let before: BTreeMap<usize, PlacedObject> = self.placed(state).into_iter().map(|p| (p.object, p)).collect();
            let current_yaw = before[&index].yaw;
            let anchor = self.anchor(field, state, index, &change.placement(), Some(current_yaw))?;
            state.anchors.insert(index, anchor);
            let after: BTreeMap<usize, PlacedObject> = self.placed(state).into_iter().map(|p| (p.object, p)).collect();
            let mut moved = vec![index];
            moved.extend(self.children_of(state, index));
            for i in moved {
                changes.push(SceneChange::Move {
                    object: u32::from(self.objects[i].id),
                    from: before[&i].aabb.center().to_array(),
                    to: after[&i].aabb.center().to_array(),
                });
            }
        } else if let Some(spec) = &change.add {
            let index = self.declare(&format!("{field}.add"), spec, seed)?;
            let anchor = self.anchor(&format!("{field}.add"), state, index, &spec.placement(), None)?;
            state.anchors.insert(index, anchor);
            changes.push(SceneChange::Add { object: u32::from(self.objects[index].id) });
        }
        Ok(())
    }

    fn declare(&mut self, field: &str, spec: &ObjectSpec, seed: u64) -> Result<usize, ScenarioError> {
        if self.by_name.contains_key(&spec.name) {
            return Err(self
                .ctx
                .err(format!("{field}.name"), format!("`{}` is already used by another object", spec.name)));
        }
        let id = self.objects.len() + 1;
        if id >= usize::from(FLOOR_ID) {
            return Err(self.ctx.err(field, format!("too many objects (at most {})", FLOOR_ID - 1)));
        }
        let def = build_object(&self.ctx, field, spec, id as u16, seed)?;
        self.by_name.insert(spec.name.clone(), self.objects.len());
        self.objects.push(def);
        Ok(self.objects.len() - 1)
    }
}

/// Checks the scene of the scenario file and builds every session's layout.
pub fn build(spec: &ScenarioSpec, origin: &str, room: Vec3) -> Result<Layout, ScenarioError> {
    let mut builder = Builder { ctx: Ctx { origin }, room, objects: Vec::new(), by_name: HashMap::new() };
    for (i, object) in spec.objects.iter().enumerate() {
        builder.declare(&format!("object[{i}] ({})", object.name), object, spec.seed)?;
    }
    // Floor-standing objects first, so that every parent is in the scene before its children.
    let mut state = SceneState::default();
    let mut order: Vec<usize> = (0..spec.objects.len()).collect();
    order.sort_by_key(|&i| spec.objects[i].on.is_some() || spec.objects[i].inside.is_some());
    for i in order {
        let field = format!("object[{i}] ({})", spec.objects[i].name);
        let anchor = builder.anchor(&field, &state, i, &spec.objects[i].placement(), None)?;
        state.anchors.insert(i, anchor);
    }
    builder.check_in_room("object", &state)?;
    let mut sessions = vec![SessionLayout {
        name: spec.mapping.name.clone(),
        mode: SessionMode::Mapping,
        placed: builder.placed(&state),
        changes: Vec::new(),
    }];
    let mut names = vec![spec.mapping.name.clone()];
    for (r, revisit) in spec.revisits.iter().enumerate() {
        let field = format!("revisit[{r}] ({})", revisit.name);
        check_session_name(&builder.ctx, &format!("{field}.name"), &revisit.name)?;
        if names.contains(&revisit.name) {
            return Err(builder
                .ctx
                .err(format!("{field}.name"), format!("`{}` is already the name of another session", revisit.name)));
        }
        names.push(revisit.name.clone());
        let mut changes = Vec::new();
        for (c, change) in revisit.changes.iter().enumerate() {
            builder.apply_change(&format!("{field}.change[{c}]"), &mut state, change, spec.seed, &mut changes)?;
        }
        builder.check_in_room(&field, &state)?;
        sessions.push(SessionLayout {
            name: revisit.name.clone(),
            mode: SessionMode::Revisit,
            placed: builder.placed(&state),
            changes,
        });
    }
    warn_overlaps(&builder.objects, &sessions);
    Ok(Layout { objects: builder.objects, sessions })
}

/// Session and scenario names become folder names.
fn check_session_name(ctx: &Ctx, field: &str, name: &str) -> Result<(), ScenarioError> {
    if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
        return Err(ctx.err(field, format!("is \"{name}\", expected letters, digits, `_` or `-` (it names a folder)")));
    }
    Ok(())
}

pub(super) fn check_name(origin: &str, field: &str, name: &str) -> Result<(), ScenarioError> {
    check_session_name(&Ctx { origin }, field, name)
}

/// Objects that interpenetrate are legal but usually a typo in a position; say so.
fn warn_overlaps(objects: &[ObjectDef], sessions: &[SessionLayout]) {
    for session in sessions {
        for (i, a) in session.placed.iter().enumerate() {
            for b in &session.placed[i + 1..] {
                let related =
                    a.parent.is_some_and(|(p, _)| p == b.object) || b.parent.is_some_and(|(p, _)| p == a.object);
                if related {
                    continue;
                }
                let overlap = a.aabb.max.min(b.aabb.max) - a.aabb.min.max(b.aabb.min);
                // More than 2 cm of penetration along every axis is not a contact.
                if overlap.min_element() > 0.02 && parts_overlap(&objects[a.object], a, &objects[b.object], b) {
                    tracing::warn!(
                        "session {}: `{}` and `{}` intersect",
                        session.name,
                        objects[a.object].name,
                        objects[b.object].name
                    );
                }
            }
        }
    }
}

fn parts_overlap(da: &ObjectDef, a: &PlacedObject, db: &ObjectDef, b: &PlacedObject) -> bool {
    da.parts.iter().any(|pa| {
        let ba = world_bounds(&pa.primitive, &a.world_from_local, a.yaw);
        db.parts.iter().any(|pb| {
            let bb = world_bounds(&pb.primitive, &b.world_from_local, b.yaw);
            (ba.max.min(bb.max) - ba.min.max(bb.min)).min_element() > 0.02
        })
    })
}
