//! The ground-truth ray caster: supersampled colour (Lambert with ambient light and two directional lights,
//! no shadows), z-depth in metres and the instance id of each pixel centre. Deterministic: no random
//! sampling, only fixed sub-pixel positions and solid textures. Rows are rendered in parallel.

use dgsg_components::frame::Intrinsics;
use dgsg_components::image::ColorImage;
use glam::{Affine3A, Vec3};
use rayon::prelude::*;

use super::layout::{CEILING_ID, FLOOR_ID, ObjectDef, PlacedObject, WALL_IDS};
use super::shapes::{Aabb, RAY_EPSILON};
use super::spec::LightingSpec;
use super::texture::{Material, linear_to_srgb};

/// Lights in world space; directions point towards the light.
#[derive(Clone, Debug)]
pub struct Lighting {
    pub ambient: f32,
    pub key_direction: Vec3,
    pub key: f32,
    pub fill_direction: Vec3,
    pub fill: f32,
}

impl Lighting {
    pub fn from_spec(spec: &LightingSpec) -> Self {
        let key_direction = Vec3::from(spec.direction).normalize_or(Vec3::Z);
        // The fill comes from the opposite horizontal side, from a lower elevation.
        let fill_direction =
            Vec3::new(-key_direction.x, -key_direction.y, 0.5 * key_direction.z.abs()).normalize_or(Vec3::X);
        Self { ambient: spec.ambient, key_direction, key: spec.intensity, fill_direction, fill: spec.fill }
    }

    fn shade(&self, albedo: Vec3, normal: Vec3) -> Vec3 {
        let light = self.ambient
            + self.key * normal.dot(self.key_direction).max(0.0)
            + self.fill * normal.dot(self.fill_direction).max(0.0);
        (albedo * light).clamp(Vec3::ZERO, Vec3::ONE)
    }
}

/// The room's surfaces in the order of their faces: floor, ceiling, then the walls at x = 0, x = X,
/// y = 0, y = Y.
pub struct Room {
    pub size: Vec3,
    pub floor: Material,
    pub wall: Material,
    pub ceiling: Material,
}

impl Room {
    fn face_id(face: usize) -> u16 {
        match face {
            0 => FLOOR_ID,
            1 => CEILING_ID,
            f => WALL_IDS[f - 2],
        }
    }

    fn material(&self, face: usize) -> &Material {
        match face {
            0 => &self.floor,
            1 => &self.ceiling,
            _ => &self.wall,
        }
    }
}

struct RenderObject<'a> {
    def: &'a ObjectDef,
    world_from_local: Affine3A,
    local_from_world: Affine3A,
    world_bounds: Aabb,
}

/// One session's scene, ready to trace.
pub struct RenderScene<'a> {
    room: &'a Room,
    lighting: &'a Lighting,
    objects: Vec<RenderObject<'a>>,
}

#[derive(Clone, Copy, Debug)]
enum Surface {
    Object { object: usize, part: usize, local_point: Vec3, local_normal: Vec3 },
    Structure { face: usize, point: Vec3 },
}

#[derive(Clone, Copy, Debug)]
pub struct Hit {
    /// Ray parameter; with camera rays of unit optical-axis component, the z-depth.
    pub t: f32,
    pub id: u16,
    /// Unit normal facing the ray, world frame.
    pub normal: Vec3,
    surface: Surface,
}

/// A session's frames as rendered.
pub struct RenderedFrame {
    pub color: ColorImage,
    /// Metres along the optical axis; 0 where the pixel centre sees nothing.
    pub depth: Vec<f32>,
    pub instances: Vec<u16>,
}

struct RenderedRow {
    colors: Vec<[u8; 3]>,
    depths: Vec<f32>,
    ids: Vec<u16>,
}

/// The pixel rectangle an object can cover in one view, rows and columns inclusive.
#[derive(Clone, Copy)]
struct ScreenRect {
    x0: f32,
    x1: f32,
    y0: f32,
    y1: f32,
}

impl<'a> RenderScene<'a> {
    pub fn new(room: &'a Room, lighting: &'a Lighting, defs: &'a [ObjectDef], placed: &[PlacedObject]) -> Self {
        let objects = placed
            .iter()
            .map(|p| RenderObject {
                def: &defs[p.object],
                world_from_local: p.world_from_local,
                local_from_world: p.world_from_local.inverse(),
                world_bounds: p.aabb,
            })
            .collect();
        Self { room, lighting, objects }
    }

    /// The nearest surface along `origin + t·direction`.
    pub fn trace(&self, origin: Vec3, direction: Vec3) -> Option<Hit> {
        self.trace_among(origin, direction, None)
    }

    fn trace_among(&self, origin: Vec3, direction: Vec3, candidates: Option<&[usize]>) -> Option<Hit> {
        let mut best = self.trace_room(origin, direction);
        let mut best_t = best.map_or(f32::INFINITY, |h| h.t);
        let mut consider = |index: usize| {
            let object = &self.objects[index];
            let o = object.local_from_world.transform_point3(origin);
            let d = object.local_from_world.transform_vector3(direction);
            if object.def.local_bounds.ray_interval(o, d, best_t).is_none() {
                return;
            }
            for (part_index, part) in object.def.parts.iter().enumerate() {
                if let Some(hit) = part.primitive.intersect(o, d, best_t) {
                    best_t = hit.t;
                    let local_point = o + d * hit.t;
                    best = Some(Hit {
                        t: hit.t,
                        id: object.def.id,
                        normal: object.world_from_local.transform_vector3(hit.normal),
                        surface: Surface::Object {
                            object: index,
                            part: part_index,
                            local_point,
                            local_normal: hit.normal,
                        },
                    });
                }
            }
        };
        match candidates {
            Some(list) => list.iter().for_each(|&i| consider(i)),
            None => (0..self.objects.len()).for_each(consider),
        }
        best.map(|mut h| {
            if h.normal.dot(direction) > 0.0 {
                h.normal = -h.normal;
            }
            h
        })
    }

    /// The room seen from inside: where the ray leaves the room box.
    fn trace_room(&self, origin: Vec3, direction: Vec3) -> Option<Hit> {
        let size = self.room.size;
        let mut best: Option<(f32, usize)> = None;
        for axis in 0..3 {
            let d = direction[axis];
            if d.abs() < 1e-12 {
                continue;
            }
            let bound = if d > 0.0 { size[axis] } else { 0.0 };
            let t = (bound - origin[axis]) / d;
            if t > RAY_EPSILON && best.is_none_or(|(bt, _)| t < bt) {
                // Faces: z → floor (0) / ceiling (1); x → walls 2, 3; y → walls 4, 5.
                let face = match axis {
                    2 => usize::from(d > 0.0),
                    0 => 2 + usize::from(d > 0.0),
                    _ => 4 + usize::from(d > 0.0),
                };
                best = Some((t, face));
            }
        }
        let (t, face) = best?;
        let point = origin + direction * t;
        let mut normal = Vec3::ZERO;
        let axis = match face {
            0 | 1 => 2,
            2 | 3 => 0,
            _ => 1,
        };
        normal[axis] = if face % 2 == 0 { 1.0 } else { -1.0 };
        Some(Hit { t, id: Room::face_id(face), normal, surface: Surface::Structure { face, point } })
    }

    /// Linear radiance of a hit.
    pub fn shade(&self, hit: &Hit) -> Vec3 {
        // Textures are looked up 1 mm inside the surface (see `Material::albedo`).
        let albedo = match hit.surface {
            Surface::Object { object, part, local_point, local_normal } => {
                let def = self.objects[object].def;
                let material = if def.parts[part].trim { &def.trim } else { &def.material };
                material.albedo(local_point - local_normal * 1e-3)
            }
            Surface::Structure { face, point } => self.room.material(face).albedo(point + hit.normal * -1e-3),
        };
        self.lighting.shade(albedo, hit.normal)
    }

    fn screen_rects(&self, intrinsics: &Intrinsics, camera_from_world: &Affine3A) -> Vec<Option<ScreenRect>> {
        let whole = ScreenRect { x0: f32::NEG_INFINITY, x1: f32::INFINITY, y0: f32::NEG_INFINITY, y1: f32::INFINITY };
        self.objects
            .iter()
            .map(|object| {
                let b = object.world_bounds;
                let mut rect =
                    ScreenRect { x0: f32::INFINITY, x1: f32::NEG_INFINITY, y0: f32::INFINITY, y1: f32::NEG_INFINITY };
                let mut behind = 0;
                for i in 0..8 {
                    let corner = Vec3::new(
                        if i & 1 == 0 { b.min.x } else { b.max.x },
                        if i & 2 == 0 { b.min.y } else { b.max.y },
                        if i & 4 == 0 { b.min.z } else { b.max.z },
                    );
                    let c = camera_from_world.transform_point3(corner);
                    if c.z <= 1e-3 {
                        behind += 1;
                        continue;
                    }
                    let [u, v] = intrinsics.project(c);
                    rect =
                        ScreenRect { x0: rect.x0.min(u), x1: rect.x1.max(u), y0: rect.y0.min(v), y1: rect.y1.max(v) };
                }
                if behind == 8 {
                    return None;
                }
                // A box straddling the image plane can project anywhere; keep it for every pixel.
                if behind > 0 {
                    return Some(whole);
                }
                // One pixel of slack for the rounding of the projection.
                let r = ScreenRect { x0: rect.x0 - 1.0, x1: rect.x1 + 1.0, y0: rect.y0 - 1.0, y1: rect.y1 + 1.0 };
                (r.x1 >= 0.0 && r.y1 >= 0.0 && r.x0 <= intrinsics.width as f32 && r.y0 <= intrinsics.height as f32)
                    .then_some(r)
            })
            .collect()
    }

    /// Renders one view. Colour averages `supersample²` sub-pixel samples in linear light; depth and
    /// instance id come from the ray through the pixel centre (u + 0.5, v + 0.5).
    pub fn render(&self, intrinsics: &Intrinsics, world_from_camera: &Affine3A, supersample: u32) -> RenderedFrame {
        let (w, h) = (intrinsics.width as usize, intrinsics.height as usize);
        let s = supersample.max(1);
        let camera_from_world = world_from_camera.inverse();
        let rects = self.screen_rects(intrinsics, &camera_from_world);
        let origin = Vec3::from(world_from_camera.translation);
        let ray = |u: f32, v: f32| {
            world_from_camera.transform_vector3(Vec3::new(
                (u - intrinsics.cx) / intrinsics.fx,
                (v - intrinsics.cy) / intrinsics.fy,
                1.0,
            ))
        };
        let rows: Vec<RenderedRow> = (0..h)
            .into_par_iter()
            .map(|y| {
                let row_objects: Vec<(usize, ScreenRect)> = rects
                    .iter()
                    .enumerate()
                    .filter_map(|(i, r)| r.filter(|r| r.y0 <= (y + 1) as f32 && r.y1 >= y as f32).map(|r| (i, r)))
                    .collect();
                let mut colors = Vec::with_capacity(w);
                let mut depths = Vec::with_capacity(w);
                let mut ids = Vec::with_capacity(w);
                let mut candidates = Vec::with_capacity(row_objects.len());
                for x in 0..w {
                    candidates.clear();
                    candidates.extend(
                        row_objects.iter().filter(|(_, r)| r.x0 <= (x + 1) as f32 && r.x1 >= x as f32).map(|(i, _)| *i),
                    );
                    let (u, v) = (x as f32 + 0.5, y as f32 + 0.5);
                    let centre = self.trace_among(origin, ray(u, v), Some(&candidates));
                    depths.push(centre.map_or(0.0, |hit| hit.t));
                    ids.push(centre.map_or(0, |hit| hit.id));
                    let mut sum = Vec3::ZERO;
                    for j in 0..s {
                        for i in 0..s {
                            let (du, dv) = ((i as f32 + 0.5) / s as f32, (j as f32 + 0.5) / s as f32);
                            // With odd s the middle sample is the pixel centre, already traced.
                            let hit = if 2 * i + 1 == s && 2 * j + 1 == s {
                                centre
                            } else {
                                self.trace_among(origin, ray(x as f32 + du, y as f32 + dv), Some(&candidates))
                            };
                            sum += hit.map_or(Vec3::ZERO, |hit| self.shade(&hit));
                        }
                    }
                    let mean = sum / (s * s) as f32;
                    colors.push([to_u8(mean.x), to_u8(mean.y), to_u8(mean.z)]);
                }
                RenderedRow { colors, depths, ids }
            })
            .collect();
        let mut color = Vec::with_capacity(w * h);
        let mut depth = Vec::with_capacity(w * h);
        let mut instances = Vec::with_capacity(w * h);
        for row in rows {
            color.extend(row.colors);
            depth.extend(row.depths);
            instances.extend(row.ids);
        }
        RenderedFrame {
            color: ColorImage { width: intrinsics.width, height: intrinsics.height, pixels: color },
            depth,
            instances,
        }
    }
}

fn to_u8(linear: f32) -> u8 {
    (linear_to_srgb(linear.clamp(0.0, 1.0)) * 255.0).round() as u8
}
