//! The ray caster against analytic ray–primitive distances: a camera at (1, 3, 1) looking along +x at a
//! box, a sphere or a cylinder. With that pose the camera's optical axis is world +x, image right is
//! world −y and image down is world −z, so the z-depth of a hit is its x − 1.

use dgsg::scenario::render::RenderScene;
use dgsg::scenario::{self, Scenario};
use glam::Vec3;

fn scene_with(object: &str, lighting: &str, supersample: u32) -> Scenario {
    let text = format!(
        r#"
name = "analytic"
[camera]
width = 96
height = 72
fov_y_deg = 50
supersample = {supersample}
[room]
size = [10.0, 6.0, 3.0]
floor = {{ color = [0.5, 0.5, 0.5] }}
wall = {{ color = [0.7, 0.7, 0.7] }}
ceiling = {{ color = [0.9, 0.9, 0.9] }}
{lighting}
[[object]]
{object}
[mapping.trajectory]
kind = "waypoints"
frames = 2
points = [[1.0, 3.0, 1.0], [1.5, 3.0, 1.0]]
look_at = [5.0, 3.0, 1.0]
"#
    );
    scenario::from_toml_str(&text, "analytic.toml").unwrap_or_else(|e| panic!("{e}"))
}

/// World direction of the ray through pixel (u, v) for the camera looking along +x, with forward
/// component 1 (so the ray parameter is the z-depth).
fn ray(s: &Scenario, u: f32, v: f32) -> Vec3 {
    let k = s.intrinsics;
    Vec3::new(1.0, -(u - k.cx) / k.fx, -(v - k.cy) / k.fy)
}

/// Where a ray from inside the room leaves it: the parameter and the id of the surface.
fn room_exit(origin: Vec3, d: Vec3, size: Vec3) -> (f32, u16) {
    use dgsg::scenario::layout::{CEILING_ID, FLOOR_ID, WALL_IDS};
    let mut best = (f32::INFINITY, 0);
    let candidates = [
        (d.x > 0.0, (size.x - origin.x) / d.x, WALL_IDS[1]),
        (d.x < 0.0, -origin.x / d.x, WALL_IDS[0]),
        (d.y > 0.0, (size.y - origin.y) / d.y, WALL_IDS[3]),
        (d.y < 0.0, -origin.y / d.y, WALL_IDS[2]),
        (d.z > 0.0, (size.z - origin.z) / d.z, CEILING_ID),
        (d.z < 0.0, -origin.z / d.z, FLOOR_ID),
    ];
    for (valid, t, id) in candidates {
        if valid && t < best.0 {
            best = (t, id);
        }
    }
    best
}

#[test]
fn box_face_floor_and_walls_have_exact_depths() {
    let s = scene_with(
        "name = \"crate\"\ncategory = \"crate\"\nrole = \"ordinary\"\nshape = \"box\"\nsize = [1.0, 2.0, 2.0]\nposition = [5.0, 3.0]\nmaterial = { color = [0.5, 0.3, 0.2] }",
        "",
        2,
    );
    let k = s.intrinsics;
    let scene = RenderScene::new(&s.room, &s.lighting, &s.objects, &s.sessions[0].placed);
    let frame = scene.render(&k, &s.sessions[0].poses[0], 2);
    let crate_id = s.objects[0].id;
    let origin = Vec3::new(1.0, 3.0, 1.0);
    let (mut on_box, mut on_room) = (0, 0);
    for y in 0..k.height {
        for x in 0..k.width {
            let i = (y * k.width + x) as usize;
            let d = ray(&s, x as f32 + 0.5, y as f32 + 0.5);
            // The camera faces the box's front face x = 4.5 (y in [2, 4], z in [0, 2]); no other face of
            // the box can be seen from (1, 3, 1).
            let at_face = origin + d * 3.5;
            let margin = 1e-3;
            let inside =
                at_face.y > 2.0 + margin && at_face.y < 4.0 - margin && at_face.z > margin && at_face.z < 2.0 - margin;
            let outside = at_face.y < 2.0 - margin || at_face.y > 4.0 + margin || at_face.z > 2.0 + margin;
            let (room_t, room_id) = room_exit(origin, d, s.room.size);
            if inside && room_t > 3.5 {
                assert_eq!(frame.instances[i], crate_id, "pixel {x},{y}");
                assert!((frame.depth[i] - 3.5).abs() < 1e-5, "pixel {x},{y}: {}", frame.depth[i]);
                on_box += 1;
            } else if outside || room_t < 3.5 {
                assert_eq!(frame.instances[i], room_id, "pixel {x},{y}");
                assert!(
                    (frame.depth[i] - room_t).abs() < 1e-4 * room_t,
                    "pixel {x},{y}: {} vs {room_t}",
                    frame.depth[i]
                );
                on_room += 1;
            }
        }
    }
    assert!(on_box > 500 && on_room > 2000, "{on_box} {on_room}");
    // The second frame is 0.5 m closer.
    let closer = scene.render(&k, &s.sessions[0].poses[1], 1);
    let centre = (k.height / 2 * k.width + k.width / 2) as usize;
    assert!((closer.depth[centre] - 3.0).abs() < 1e-5);
}

#[test]
fn sphere_depth_matches_the_quadratic() {
    let s = scene_with(
        "name = \"ball\"\ncategory = \"ball\"\nrole = \"ordinary\"\nshape = \"sphere\"\nsize = [1.0, 1.0, 1.0]\nposition = [5.0, 3.0]\nelevation = 0.5\nmaterial = { color = [0.5, 0.3, 0.2] }",
        "",
        1,
    );
    let k = s.intrinsics;
    let scene = RenderScene::new(&s.room, &s.lighting, &s.objects, &s.sessions[0].placed);
    let frame = scene.render(&k, &s.sessions[0].poses[0], 1);
    let (origin, center, radius) = (Vec3::new(1.0, 3.0, 1.0), Vec3::new(5.0, 3.0, 1.0), 0.5f32);
    let mut hits = 0;
    for y in 0..k.height {
        for x in 0..k.width {
            let i = (y * k.width + x) as usize;
            let d = ray(&s, x as f32 + 0.5, y as f32 + 0.5);
            let oc = origin - center;
            let (a, b, c) = (d.dot(d), oc.dot(d), oc.dot(oc) - radius * radius);
            let disc = b * b - a * c;
            // Rays grazing the silhouette are left out: there f32 rounding decides hit or miss.
            if disc > 1e-3 {
                let t = (-b - disc.sqrt()) / a;
                assert_eq!(frame.instances[i], s.objects[0].id, "pixel {x},{y}");
                assert!((frame.depth[i] - t).abs() < 1e-4, "pixel {x},{y}: {} vs {t}", frame.depth[i]);
                hits += 1;
            } else if disc < -1e-3 {
                assert_ne!(frame.instances[i], s.objects[0].id, "pixel {x},{y}");
            }
        }
    }
    // The sphere subtends about 2·atan(0.5/4) ≈ 14° of a 50° field: a disc ≈ 20 px across.
    assert!(hits > 200, "{hits}");
}

#[test]
fn cylinder_depth_matches_the_circle_and_caps() {
    let s = scene_with(
        "name = \"bin\"\ncategory = \"bin\"\nrole = \"standalone\"\nshape = \"cylinder\"\nsize = [0.8, 0.8, 1.2]\nposition = [5.0, 3.0]\nmaterial = { color = [0.5, 0.3, 0.2] }",
        "",
        1,
    );
    let k = s.intrinsics;
    let scene = RenderScene::new(&s.room, &s.lighting, &s.objects, &s.sessions[0].placed);
    let frame = scene.render(&k, &s.sessions[0].poses[0], 1);
    let origin = Vec3::new(1.0, 3.0, 1.0);
    let mut side_hits = 0;
    let mut top_hits = 0;
    for y in 0..k.height {
        for x in 0..k.width {
            let i = (y * k.width + x) as usize;
            let d = ray(&s, x as f32 + 0.5, y as f32 + 0.5);
            // Side: (1 + t − 5)² + (t·d.y)² = 0.16, the nearer root.
            let (a, b, c) = (1.0 + d.y * d.y, -4.0, 16.0 - 0.16);
            let disc = b * b - a * c;
            let side =
                (disc > 0.0).then(|| (-b - disc.sqrt()) / a).filter(|t| (0.0..=1.2).contains(&(origin.z + t * d.z)));
            // The camera (z = 1) is below the top cap (z = 1.2), so only the side can show.
            if let Some(t) = side {
                let z = origin.z + t * d.z;
                if disc > 1e-2 && (z - 1.2).abs() > 1e-2 && z > 1e-2 {
                    assert_eq!(frame.instances[i], s.objects[0].id, "pixel {x},{y}");
                    assert!((frame.depth[i] - t).abs() < 1e-4, "pixel {x},{y}: {} vs {t}", frame.depth[i]);
                    side_hits += 1;
                }
            } else if disc < -1e-2 {
                assert_ne!(frame.instances[i], s.objects[0].id, "pixel {x},{y}");
            }
            if frame.instances[i] == s.objects[0].id && side.is_none() {
                top_hits += 1;
            }
        }
    }
    assert!(side_hits > 300, "{side_hits}");
    assert_eq!(top_hits, 0, "the top cap is above the camera and must not show");
}

#[test]
fn colour_is_the_albedo_under_ambient_light_and_rendering_is_deterministic() {
    let object = "name = \"crate\"\ncategory = \"crate\"\nrole = \"ordinary\"\nshape = \"box\"\nsize = [1.0, 2.0, 2.0]\nposition = [5.0, 3.0]\nmaterial = { color = [0.5, 0.25, 0.75] }";
    let flat = "[lighting]\nambient = 1.0\nintensity = 0.0\nfill = 0.0";
    let s = scene_with(object, flat, 3);
    let k = s.intrinsics;
    let scene = RenderScene::new(&s.room, &s.lighting, &s.objects, &s.sessions[0].placed);
    let a = scene.render(&k, &s.sessions[0].poses[0], 3);
    let centre = (k.height / 2 * k.width + k.width / 2) as usize;
    // sRGB in, sRGB out: 0.5·255 = 127.5, 0.25·255 = 63.75, 0.75·255 = 191.25.
    let c = a.color.pixels[centre];
    assert!((c[0] as i32 - 128).abs() <= 1 && (c[1] as i32 - 64).abs() <= 1 && (c[2] as i32 - 191).abs() <= 1, "{c:?}");
    let b = scene.render(&k, &s.sessions[0].poses[0], 3);
    assert_eq!(a.color, b.color);
    assert_eq!(a.depth, b.depth);
    assert_eq!(a.instances, b.instances);
    // Supersampling changes colour only: depth and ids come from the pixel centre.
    let single = scene.render(&k, &s.sessions[0].poses[0], 1);
    assert_eq!(single.depth, a.depth);
    assert_eq!(single.instances, a.instances);
    // Directional light makes faces facing it brighter than the ambient-only render.
    let lit =
        scene_with(object, "[lighting]\nambient = 0.3\ndirection = [-1.0, 0.0, 0.0]\nintensity = 0.7\nfill = 0.0", 1);
    let lit_scene = RenderScene::new(&lit.room, &lit.lighting, &lit.objects, &lit.sessions[0].placed);
    let l = lit_scene.render(&k, &lit.sessions[0].poses[0], 1);
    assert_eq!(l.color.pixels[centre], c, "a face turned fully to the light gets ambient + intensity = 1");
}
