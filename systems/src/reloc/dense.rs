//! Dense RGB-D alignment of a frame against the map rendered at a reference pose (frame-to-model tracking,
//! as in KinectFusion and ElasticFusion, with the Gaussian map as the model).
//!
//! The map is rendered once per round at the reference pose: its depth (divided by alpha), the vertex and
//! normal maps made from it, and its grey image with its gradient. Each Gauss–Newton iteration then warps the
//! frame's pixels into that render — no new render per iteration — and minimizes
//!   Σ w_g (n·(p − v))² + w_p (I(u) − Î(π(p)))²,
//! p a frame point in world coordinates under the current pose, v and n the render's vertex and normal where
//! p projects, I and Î the frame's and the render's grey levels, with Huber weights on both. The pose is
//! updated on the left in world axes (p ← exp(ω) p + t). Gauss–Newton uses the curvature that Adam on the
//! masked loss does not, so it crosses the flat valleys where a small rotation and a small translation look
//! alike in a few steps.

use dgsg_components::frame::Intrinsics;
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{RasterSettings, SplatBackend, SplatCamera, SplatError, Subset};
use glam::{Affine3A, Quat, Vec3};

use super::linalg::{Mat6, accumulate, solve_spd, symmetrize};
use super::refine::Level;

/// A point pairs with the render's vertex only within this distance, metres: a few times the depth noise
/// at room distances, and what the geometric prealignment leaves at most.
const MAX_PAIR_DISTANCE: f32 = 0.08;
/// Huber thresholds: 1 cm of point-to-plane distance, 0.05 of grey level (13/255). Beyond them a residual
/// counts linearly — what changed since the map, or its edges, must not dominate.
const HUBER_GEOMETRIC: f64 = 0.01;
const HUBER_PHOTOMETRIC: f64 = 0.05;
/// Weight of a squared grey residual against a squared point-to-plane residual in metres: a grey error of
/// 0.05 weighs as much as 5 cm of depth. The map's surfaces were seeded on a 3 cm voxel grid, and its
/// geometry alone pulls the pose a few centimetres off; its colours were optimized against the mapping views
/// and fix the pose to millimetres. But the grey term's minima are as narrow as the texture is fine: on the
/// office (floor noise at 8 cm, a keyboard's 2 cm checks, 5 cm desk stripes) a weight of 10 left frames that
/// started 1 cm off 1.0–5.1 cm off after the alignment (median 1.9), a weight of 1 0.4–2.0 cm (median 1.2),
/// and its tracked revisit ended 0.96 cm off at the median with 1, 1.25 cm with 2. The living room and the
/// tabletop are within a millimetre or two at every weight tried (docs/BENCHMARKS.md, "Fewer polish
/// iterations"); the tiny room's coarse map is the one that wants more of the colour (its hardest frame from
/// tracked starts: 1.8–2.1 cm with 1, 1.6 cm with 10). Geometry still holds textureless regions.
const PHOTOMETRIC_WEIGHT: f64 = 1.0;
/// The photometric weight of the first of several rounds: a grey error of 0.05 then weighs as 1.6 cm of
/// depth, so geometry leads. The grey term's basin is the width of the render's gradient, a pixel or two:
/// from a tracked start 4 cm off (3 px at 1.5 m in a 160-pixel frame) a weight of 10 held the tiny room's
/// frame in a minimum of the colour 5 cm from the truth, where geometry alone comes within a centimetre;
/// the later rounds, at the full weight, then remove what the map's geometry biases.
const GEOMETRY_LED_WEIGHT: f64 = 0.1;

/// The map rendered at a reference pose, as the alignment reads it.
struct Reference {
    camera_from_world: Affine3A,
    intrinsics: Intrinsics,
    vertex: Vec<Option<Vec3>>,
    normal: Vec<Vec3>,
    grey: Vec<f32>,
    grad: Vec<[f32; 2]>,
}

fn reference(
    renderer: &dyn SplatBackend,
    scene: &SplatScene,
    subset: Subset,
    intrinsics: Intrinsics,
    world_from_camera: Affine3A,
    min_alpha: f32,
    raster: &RasterSettings,
) -> Result<Reference, SplatError> {
    let camera = SplatCamera { intrinsics, world_from_camera };
    let images = renderer.render(scene, subset, &camera, &raster.options())?.images;
    let (w, h) = (intrinsics.width as usize, intrinsics.height as usize);
    let depth = super::depth_over_alpha(&images);
    let point = |x: usize, y: usize| -> Option<Vec3> {
        let d = depth[y * w + x];
        (d > 0.0).then(|| world_from_camera.transform_point3(intrinsics.unproject(x as f32 + 0.5, y as f32 + 0.5, d)))
    };
    let mut vertex = vec![None; w * h];
    let mut normal = vec![Vec3::ZERO; w * h];
    let grey_image: Vec<f32> = images.color.iter().map(|&c| super::luma(c)).collect();
    let mut grad = vec![[0.0f32; 2]; w * h];
    let eye = Vec3::from(world_from_camera.translation);
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            let i = y * w + x;
            grad[i] = [0.5 * (grey_image[i + 1] - grey_image[i - 1]), 0.5 * (grey_image[i + w] - grey_image[i - w])];
            // Only where the render's alpha exceeds `min_alpha` (see `align_to_map`).
            if images.alpha[i] <= min_alpha {
                continue;
            }
            let (Some(p), Some(l), Some(r), Some(u), Some(d)) =
                (point(x, y), point(x - 1, y), point(x + 1, y), point(x, y - 1), point(x, y + 1))
            else {
                continue;
            };
            // Across a depth jump of more than 10 % the neighbours are another surface.
            let z = depth[i];
            if [i - 1, i + 1, i - w, i + w].iter().any(|&j| (depth[j] - z).abs() > 0.1 * z) {
                continue;
            }
            let Some(n) = (r - l).cross(d - u).try_normalize() else { continue };
            vertex[i] = Some(p);
            normal[i] = if n.dot(eye - p) < 0.0 { -n } else { n };
        }
    }
    Ok(Reference { camera_from_world: world_from_camera.inverse(), intrinsics, vertex, normal, grey: grey_image, grad })
}

/// What an alignment found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DenseAlignment {
    pub world_from_camera: Affine3A,
    /// Frame pixels paired with the render in the last iteration.
    pub pairs: usize,
}

/// Aligns the frame at `level` to the map from `start`: `rounds` renders, each followed by up to
/// `iterations` Gauss–Newton steps, pairing only pixels where the render's alpha exceeds `min_alpha`.
/// `None` when too few pixels pair or the system is singular.
///
/// Relocalization passes 0.5 ([`super::RENDERED_ALPHA_MIN`]). The silhouette λ8 = 0.98 of the masked loss
/// was measured too: from the true poses of the office revisit's first frames, which see half-mapped space,
/// the alignment moved them 17–23 cm with alpha > 0.5 and 3 cm with alpha > 0.98 (the map's edges, darkened
/// by the black background, pull the pose towards its holes), and the office revisit tracked at 1.66 cm
/// instead of 2.15 cm at the median; but the tiny room's map, from ten 160×120 frames, then left three of
/// six 20 cm starts 7–9 cm off (all under 1.1 cm with 0.5), and its tracked revisit 4.8 cm off at the p95,
/// even with 0.98 used only for tracking. Which pixels to trust depends on how much of the view the map
/// covers; a rule that serves both is open.
#[allow(clippy::too_many_arguments)]
pub fn align_to_map(
    renderer: &dyn SplatBackend,
    scene: &SplatScene,
    subset: Subset,
    level: &Level,
    start: Affine3A,
    rounds: u32,
    iterations: u32,
    min_alpha: f32,
    raster: &RasterSettings,
) -> Result<Option<DenseAlignment>, SplatError> {
    let k = level.intrinsics;
    let (w, h) = (k.width as usize, k.height as usize);
    let frame_grey: Vec<f32> = level.color.iter().map(|&c| super::luma(c)).collect();
    // The frame's points in its camera frame, every pixel with depth.
    let points: Vec<(usize, Vec3)> = (0..w * h)
        .filter(|&i| level.depth[i] > 0.0)
        .map(|i| (i, k.unproject((i % w) as f32 + 0.5, (i / w) as f32 + 0.5, level.depth[i])))
        .collect();
    let mut pose = start;
    let mut last = None;
    for round in 0..rounds {
        let model = reference(renderer, scene, subset, k, pose, min_alpha, raster)?;
        // With more than one round, the first is led by geometry (see `GEOMETRY_LED_WEIGHT`).
        let photometric_weight = if round == 0 && rounds > 1 { GEOMETRY_LED_WEIGHT } else { PHOTOMETRIC_WEIGHT };
        for _ in 0..iterations {
            let Some((step, pairs)) = gauss_newton_step(&model, &points, &frame_grey, &pose, photometric_weight) else {
                return Ok(last);
            };
            pose = super::rigid(step * pose);
            last = Some(DenseAlignment { world_from_camera: pose, pairs });
            let moved = Vec3::from(step.translation).length()
                + 2.0 * Quat::from_mat3a(&step.matrix3).angle_between(Quat::IDENTITY);
            // Below 0.1 mm (and the equivalent rotation at 2 m) the round has converged.
            if moved < 1e-4 {
                break;
            }
        }
    }
    Ok(last)
}

/// One Gauss–Newton step: the left increment in world axes and the number of pairs.
fn gauss_newton_step(
    model: &Reference,
    points: &[(usize, Vec3)],
    frame_grey: &[f32],
    pose: &Affine3A,
    photometric_weight: f64,
) -> Option<(Affine3A, usize)> {
    let k = model.intrinsics;
    let (w, h) = (k.width as i64, k.height as i64);
    let rotation_t = model.camera_from_world.matrix3;
    let mut a: Mat6 = [[0.0; 6]; 6];
    let mut b = [0.0f64; 6];
    let mut pairs = 0usize;
    for &(i, p_c) in points {
        let p = pose.transform_point3(p_c);
        let q = model.camera_from_world.transform_point3(p);
        if q.z <= 1e-3 {
            continue;
        }
        let [u, v] = k.project(q);
        let (x, y) = (u.floor() as i64, v.floor() as i64);
        if x < 1 || y < 1 || x >= w - 1 || y >= h - 1 {
            continue;
        }
        let j = (y * w + x) as usize;
        let Some(vertex) = model.vertex[j] else { continue };
        if vertex.distance(p) > MAX_PAIR_DISTANCE {
            continue;
        }
        let n = model.normal[j];
        // Geometric row: [nᵀ, (p × n)ᵀ].
        let r_g = n.dot(p - vertex) as f64;
        let pxn = p.cross(n);
        let jac_g = [n.x as f64, n.y as f64, n.z as f64, pxn.x as f64, pxn.y as f64, pxn.z as f64];
        accumulate(&mut a, &mut b, &jac_g, r_g, huber(r_g, HUBER_GEOMETRIC));
        // Photometric row: r = I(u_frame) − Î(π(q)); ∂Î/∂δ = ∇Î · ∂π/∂q · Rᵀ · [I, −[p]×].
        let r_p = (frame_grey[i] - model.grey[j]) as f64;
        let [gx, gy] = model.grad[j];
        let (iz, iz2) = (1.0 / q.z, 1.0 / (q.z * q.z));
        let d_q = Vec3::new(gx * k.fx * iz, gy * k.fy * iz, -(gx * k.fx * q.x + gy * k.fy * q.y) * iz2);
        // Through q = R p + t: the gradient with respect to the world point is Rᵀ d_q.
        let d_p = Vec3::from(rotation_t.transpose() * glam::Vec3A::from(d_q));
        let rot = p.cross(d_p);
        let jac_p = [-d_p.x as f64, -d_p.y as f64, -d_p.z as f64, -rot.x as f64, -rot.y as f64, -rot.z as f64];
        accumulate(&mut a, &mut b, &jac_p, r_p, photometric_weight * huber(r_p, HUBER_PHOTOMETRIC));
        pairs += 1;
    }
    // Six unknowns, and each pixel pair is noisy: ask for a few hundred.
    if pairs < 300 {
        return None;
    }
    symmetrize(&mut a);
    let x = solve_spd(&a, &b.map(|v| -v))?;
    let rotation = Quat::from_scaled_axis(Vec3::new(x[3] as f32, x[4] as f32, x[5] as f32));
    Some((Affine3A::from_rotation_translation(rotation, Vec3::new(x[0] as f32, x[1] as f32, x[2] as f32)), pairs))
}

/// The Huber weight of residual r with threshold c.
fn huber(r: f64, c: f64) -> f64 {
    if r.abs() <= c { 1.0 } else { c / r.abs() }
}
