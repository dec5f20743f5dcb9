//! The labelled ground-truth surface point cloud of a session (`gt_points.ply`, docs/FORMATS.md): points on
//! every object's surface and on walls, floor and ceiling, each with its instance id, for the
//! segmentation metrics. Samples hidden inside another solid (a table leg's top inside the table top, the
//! floor under a cabinet) are dropped, so every point lies on a surface a camera could see.

use glam::Vec3;
use rayon::prelude::*;
use std::path::Path;

use super::layout::{CEILING_ID, FLOOR_ID, ObjectDef, PlacedObject, WALL_IDS};
use super::shapes::{Aabb, Primitive};
use crate::atomic::write_atomic;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GtPoint {
    pub position: [f32; 3],
    pub instance: u32,
}

/// A sample closer than this to the inside of another solid counts as hidden: 2 mm covers faces that
/// touch (a mug's bottom on a table top) without eating into visible surfaces.
const CONTACT_MARGIN: f32 = 2e-3;

struct WorldPart {
    owner: usize,
    part: usize,
    primitive: Primitive,
    local_from_world: glam::Affine3A,
    bounds: Aabb,
}

/// Samples the session's surfaces: objects at `spacing`, structure at `structure_spacing`.
pub fn sample_session(
    defs: &[ObjectDef],
    placed: &[PlacedObject],
    room: Vec3,
    spacing: f32,
    structure_spacing: f32,
) -> Vec<GtPoint> {
    let mut parts = Vec::new();
    for (owner, p) in placed.iter().enumerate() {
        let local_from_world = p.world_from_local.inverse();
        for (index, part) in defs[p.object].parts.iter().enumerate() {
            let b = part.primitive.bounds();
            let mut bounds = Aabb::EMPTY;
            for i in 0..8 {
                let corner = Vec3::new(
                    if i & 1 == 0 { b.min.x } else { b.max.x },
                    if i & 2 == 0 { b.min.y } else { b.max.y },
                    if i & 4 == 0 { b.min.z } else { b.max.z },
                );
                bounds = bounds.grow(p.world_from_local.transform_point3(corner));
            }
            parts.push(WorldPart { owner, part: index, primitive: part.primitive, local_from_world, bounds });
        }
    }
    let hidden = |p: Vec3, skip: Option<(usize, usize)>| {
        parts.iter().any(|wp| {
            skip != Some((wp.owner, wp.part))
                && wp.bounds.contains(p, CONTACT_MARGIN)
                && wp.primitive.contains(wp.local_from_world.transform_point3(p), CONTACT_MARGIN)
        })
    };
    // Object surfaces against the floor, a wall or the ceiling (a cabinet's bottom, a painting's back)
    // are as hidden as those against another solid.
    let visible_in_room = |p: Vec3| Aabb { min: Vec3::ZERO, max: room }.contains(p, -CONTACT_MARGIN);
    let per_object: Vec<Vec<GtPoint>> = placed
        .par_iter()
        .enumerate()
        .map(|(owner, p)| {
            let def = &defs[p.object];
            let mut out = Vec::new();
            let mut samples = Vec::new();
            for (index, part) in def.parts.iter().enumerate() {
                samples.clear();
                part.primitive.sample_surface(spacing, &mut samples);
                for &(local, _) in &samples {
                    let world = p.world_from_local.transform_point3(local);
                    if visible_in_room(world) && !hidden(world, Some((owner, index))) {
                        out.push(GtPoint { position: world.to_array(), instance: u32::from(def.id) });
                    }
                }
            }
            out
        })
        .collect();
    // Floor, ceiling and the four walls as planes of the room box, sampled on cell centres.
    let faces: [(u16, usize, f32); 6] = [
        (FLOOR_ID, 2, 0.0),
        (CEILING_ID, 2, room.z),
        (WALL_IDS[0], 0, 0.0),
        (WALL_IDS[1], 0, room.x),
        (WALL_IDS[2], 1, 0.0),
        (WALL_IDS[3], 1, room.y),
    ];
    let structure: Vec<Vec<GtPoint>> = faces
        .par_iter()
        .map(|&(id, axis, value)| {
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            let cells = |len: f32| ((len / structure_spacing).ceil() as usize).max(1);
            let (nu, nv) = (cells(room[u]), cells(room[v]));
            let mut out = Vec::new();
            for a in 0..nu {
                for b in 0..nv {
                    let mut p = Vec3::ZERO;
                    p[axis] = value;
                    p[u] = (a as f32 + 0.5) * room[u] / nu as f32;
                    p[v] = (b as f32 + 0.5) * room[v] / nv as f32;
                    if !hidden(p, None) {
                        out.push(GtPoint { position: p.to_array(), instance: u32::from(id) });
                    }
                }
            }
            out
        })
        .collect();
    per_object.into_iter().chain(structure).flatten().collect()
}

const PLY_HEADER_PREFIX: &str = "ply\nformat binary_little_endian 1.0\ncomment dgsg ground-truth surface points\n";
const PLY_PROPERTIES: &str =
    "property float x\nproperty float y\nproperty float z\nproperty uint instance\nend_header\n";

/// The PLY bytes: a binary little-endian vertex list with `x y z` (f32, metres, world) and `instance`
/// (u32).
pub fn ply_bytes(points: &[GtPoint]) -> Vec<u8> {
    let header = format!("{PLY_HEADER_PREFIX}element vertex {}\n{PLY_PROPERTIES}", points.len());
    let mut bytes = Vec::with_capacity(header.len() + points.len() * 16);
    bytes.extend_from_slice(header.as_bytes());
    for p in points {
        for c in p.position {
            bytes.extend_from_slice(&c.to_le_bytes());
        }
        bytes.extend_from_slice(&p.instance.to_le_bytes());
    }
    bytes
}

pub fn write_ply(path: &Path, points: &[GtPoint]) -> std::io::Result<()> {
    write_atomic(path, &ply_bytes(points))
}

/// Reads a file written by [`write_ply`]; anything else is an error that says what differs.
pub fn read_ply(path: &Path) -> Result<Vec<GtPoint>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let fail = |what: &str| format!("{}: {what}", path.display());
    let end = b"end_header\n";
    let header_len =
        bytes.windows(end.len()).position(|w| w == end).ok_or_else(|| fail("no PLY `end_header`"))? + end.len();
    let header = std::str::from_utf8(&bytes[..header_len]).map_err(|_| fail("PLY header is not text"))?;
    let mut count = None;
    let mut properties = Vec::new();
    for line in header.lines() {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["format", format, _] if *format != "binary_little_endian" => {
                return Err(fail(&format!("format `{format}`, expected binary_little_endian")));
            }
            ["element", "vertex", n] => {
                count = Some(n.parse::<usize>().map_err(|_| fail(&format!("vertex count `{n}` is not a number")))?)
            }
            ["property", ty, name] => properties.push(format!("{ty} {name}")),
            _ => {}
        }
    }
    if properties != ["float x", "float y", "float z", "uint instance"] {
        return Err(fail(&format!("properties {properties:?}, expected float x, float y, float z, uint instance")));
    }
    let count = count.ok_or_else(|| fail("no `element vertex` line"))?;
    let body = &bytes[header_len..];
    if body.len() != count * 16 {
        return Err(fail(&format!("{} bytes of vertex data, expected {} for {count} points", body.len(), count * 16)));
    }
    let f = |chunk: &[u8], i: usize| f32::from_le_bytes(chunk[i..i + 4].try_into().expect("4 bytes"));
    Ok(body
        .chunks_exact(16)
        .map(|c| GtPoint {
            position: [f(c, 0), f(c, 4), f(c, 8)],
            instance: u32::from_le_bytes(c[12..16].try_into().expect("4 bytes")),
        })
        .collect())
}
