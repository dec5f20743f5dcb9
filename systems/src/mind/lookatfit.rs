//! LookAtFit (paper Algorithm S1): one relation-aware view per Target candidate, framing the Target and the
//! retrieved Anchors. The look-at point leans towards the Target (0.7 of it, 0.3 the anchors' mean); the
//! camera starts at the Target's best view raised by max(0.2, 0.35 ρ) (ρ the region's radius) and backs
//! off from the look-at point by ×1.15 up to 8 times, until every box vertex projects inside an 8 % margin
//! with positive depth, never leaving the mapped scene's XY bounds.

use dgsg_components::frame::Intrinsics;
use glam::{Affine3A, Mat3A, Vec2, Vec3, Vec3A};

use super::MindNode;

/// Weight of the Target in the look-at point (the anchors share the rest).
pub const TARGET_WEIGHT: f32 = 0.7;
/// The first eye is raised by max(MIN_RAISE, RAISE_PER_RADIUS · ρ) metres along the scene's up.
pub const MIN_RAISE: f32 = 0.2;
pub const RAISE_PER_RADIUS: f32 = 0.35;
/// Each back-off step scales the eye's offset from the look-at point by this.
pub const BACK_OFF: f32 = 1.15;
/// At most this many back-off steps (the eye of step 8 is used when none fits).
pub const MAX_STEPS: u32 = 8;
/// Projections must stay this share of the width / height inside the image border.
pub const MARGIN: f32 = 0.08;

/// A relation-aware view of one Target candidate.
#[derive(Clone, Debug, PartialEq)]
pub struct RoiView {
    pub target: u32,
    /// The anchors framed with it (every retrieved anchor but the target itself).
    pub anchors: Vec<u32>,
    pub world_from_camera: Affine3A,
    pub look_at: Vec3,
    /// The step whose eye was kept (k* of the algorithm).
    pub step: u32,
    /// Whether every vertex fits inside the margin.
    pub fits: bool,
}

/// The views of Algorithm S1: one per Target candidate, each framing all distinct anchors of every anchor
/// set. `bounds_xy` is the mapped scene's extent (min, max); `fallback_eye` stands in for a Target without
/// a best view (the room's middle at camera height, say).
pub fn roi_views(
    targets: &[u32],
    anchor_sets: &[Vec<u32>],
    nodes: &[MindNode],
    intrinsics: &Intrinsics,
    bounds_xy: (Vec2, Vec2),
    fallback_eye: Vec3,
) -> Vec<RoiView> {
    let node = |id: u32| nodes.iter().find(|n| n.id == id);
    let mut anchors: Vec<u32> = anchor_sets.iter().flatten().copied().collect();
    anchors.sort_unstable();
    anchors.dedup();
    targets
        .iter()
        .filter_map(|&t| {
            let target = node(t)?;
            let framed: Vec<&MindNode> = anchors.iter().filter(|&&a| a != t).filter_map(|&a| node(a)).collect();
            Some(look_at_fit(
                target,
                &framed,
                intrinsics,
                bounds_xy,
                Vec3::Z,
                target.view_position().unwrap_or(fallback_eye),
            ))
        })
        .collect()
}

/// Algorithm S1 for one Target: `reference_eye` is its best view's camera centre.
pub fn look_at_fit(
    target: &MindNode,
    anchors: &[&MindNode],
    intrinsics: &Intrinsics,
    bounds_xy: (Vec2, Vec2),
    up: Vec3,
    reference_eye: Vec3,
) -> RoiView {
    let look_at = if anchors.is_empty() {
        target.center
    } else {
        let mean = anchors.iter().map(|a| a.center).sum::<Vec3>() / anchors.len() as f32;
        TARGET_WEIGHT * target.center + (1.0 - TARGET_WEIGHT) * mean
    };
    let vertices: Vec<Vec3> = std::iter::once(target).chain(anchors.iter().copied()).flat_map(box_vertices).collect();
    let mu = vertices.iter().sum::<Vec3>() / vertices.len() as f32;
    let rho = vertices.iter().map(|v| v.distance(mu)).fold(0.0, f32::max);
    let mut eye = reference_eye + MIN_RAISE.max(RAISE_PER_RADIUS * rho) * up;
    let inside = |p: Vec3| p.x >= bounds_xy.0.x && p.x <= bounds_xy.1.x && p.y >= bounds_xy.0.y && p.y <= bounds_xy.1.y;
    let mut chosen = None;
    for k in 0..MAX_STEPS {
        let pose = look_at_pose(eye, look_at, up);
        if fit_in_image(&vertices, &pose, intrinsics, MARGIN) {
            chosen = Some((k, pose, true));
            break;
        }
        let next = look_at + BACK_OFF * (eye - look_at);
        if inside(next) {
            eye = next;
        } else {
            chosen = Some((k, pose, false));
            break;
        }
    }
    let (step, world_from_camera, fits) = chosen.unwrap_or_else(|| {
        let pose = look_at_pose(eye, look_at, up);
        (MAX_STEPS, pose, fit_in_image(&vertices, &pose, intrinsics, MARGIN))
    });
    RoiView {
        target: target.id,
        anchors: anchors.iter().map(|a| a.id).collect(),
        world_from_camera,
        look_at,
        step,
        fits,
    }
}

/// The camera at `eye` looking at `center` with `up` up, camera-to-world in the OpenCV convention (x
/// right, y down, z forward). Looking straight along `up`, the image's up falls back to the world's y.
pub fn look_at_pose(eye: Vec3, center: Vec3, up: Vec3) -> Affine3A {
    let forward = (center - eye).normalize_or(Vec3::X);
    let mut right = forward.cross(up);
    if right.length_squared() < 1e-8 {
        right = forward.cross(Vec3::Y);
    }
    let right = right.normalize();
    let down = forward.cross(right);
    Affine3A { matrix3: Mat3A::from_cols(right.into(), down.into(), forward.into()), translation: Vec3A::from(eye) }
}

/// Whether every vertex is in front of the camera and projects inside the image shrunk by `margin` of
/// its width and height on each side.
pub fn fit_in_image(vertices: &[Vec3], world_from_camera: &Affine3A, k: &Intrinsics, margin: f32) -> bool {
    let camera_from_world = world_from_camera.inverse();
    let (w, h) = (k.width as f32, k.height as f32);
    vertices.iter().all(|v| {
        let q = camera_from_world.transform_point3(*v);
        if q.z <= 1e-3 {
            return false;
        }
        let [u, v] = k.project(q);
        u >= margin * w && u <= (1.0 - margin) * w && v >= margin * h && v <= (1.0 - margin) * h
    })
}

/// The eight corners of a node's box.
pub fn box_vertices(node: &MindNode) -> [Vec3; 8] {
    let (lo, hi) = node.bounds();
    crate::graph::bounds::box_corners(lo, hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k() -> Intrinsics {
        Intrinsics { width: 320, height: 240, fx: 277.0, fy: 277.0, cx: 160.0, cy: 120.0 }
    }

    fn node(id: u32, center: [f32; 3], size: [f32; 3], view: Option<[f32; 3]>) -> MindNode {
        MindNode {
            view: view.map(|p| Affine3A::from_translation(Vec3::from(p))),
            ..MindNode::at(id, "x", center.into(), size.into())
        }
    }

    const ROOM: (Vec2, Vec2) = (Vec2::new(0.0, 0.0), Vec2::new(6.0, 5.0));

    #[test]
    fn it_backs_off_until_target_and_anchors_fit_inside_the_margin() {
        // A mug on a coffee table seen from a best view half a metre away: the table's corners do not fit
        // at first.
        let mug = node(1, [3.0, 2.5, 0.47], [0.09, 0.09, 0.11], Some([3.0, 2.0, 0.9]));
        let table = node(2, [3.0, 2.5, 0.21], [1.1, 0.6, 0.42], None);
        let view = look_at_fit(&mug, &[&table], &k(), ROOM, Vec3::Z, mug.view_position().unwrap());
        assert!(view.fits, "{view:?}");
        assert!(view.step > 0, "the first eye already fit; the test does not exercise the back-off");
        let vertices: Vec<Vec3> = box_vertices(&mug).into_iter().chain(box_vertices(&table)).collect();
        assert!(fit_in_image(&vertices, &view.world_from_camera, &k(), MARGIN));
        // The look-at point: 0.7 of the mug, 0.3 of the table.
        assert!((view.look_at - (0.7 * mug.center + 0.3 * table.center)).length() < 1e-5);
        // The camera looks at it.
        let forward = view.world_from_camera.transform_vector3(Vec3::Z);
        let to_point = (view.look_at - Vec3::from(view.world_from_camera.translation)).normalize();
        assert!(forward.dot(to_point) > 0.9999);
    }

    #[test]
    fn the_eye_never_leaves_the_scene_bounds() {
        // A 5.6 m sofa along the wall of a 6 m room, its best view 2 m in front: backing off far enough to
        // fit it would leave the room.
        let sofa = node(1, [3.0, 4.5, 0.4], [5.6, 0.9, 0.8], Some([3.0, 2.5, 1.4]));
        let view = look_at_fit(&sofa, &[], &k(), ROOM, Vec3::Z, sofa.view_position().unwrap());
        let eye = Vec3::from(view.world_from_camera.translation);
        assert!(eye.x >= ROOM.0.x && eye.x <= ROOM.1.x && eye.y >= ROOM.0.y && eye.y <= ROOM.1.y, "{eye}");
        // The first eye is the best view raised by max(0.2, 0.35 ρ).
        let rho = box_vertices(&sofa).iter().map(|v| v.distance(sofa.center)).fold(0.0, f32::max);
        assert!(!view.fits && view.step > 0 && view.step < MAX_STEPS, "{view:?}");
        let first = Vec3::new(3.0, 2.5, 1.4) + (0.35 * rho).max(0.2) * Vec3::Z;
        let expected = sofa.center + BACK_OFF.powi(view.step as i32) * (first - sofa.center);
        assert!((eye - expected).length() < 1e-4, "{eye} {expected}");
    }

    #[test]
    fn exactly_one_view_per_target_candidate_framing_every_other_anchor() {
        let nodes = vec![
            node(1, [2.0, 2.0, 0.5], [0.1, 0.1, 0.1], Some([2.0, 1.0, 1.4])),
            node(2, [3.0, 2.0, 0.5], [0.1, 0.1, 0.1], Some([3.0, 1.0, 1.4])),
            node(3, [2.5, 2.5, 0.3], [1.0, 0.6, 0.6], None),
            node(4, [4.0, 3.0, 0.4], [0.5, 0.5, 0.8], None),
        ];
        let views = roi_views(&[1, 2], &[vec![3, 2], vec![4]], &nodes, &k(), ROOM, Vec3::new(3.0, 2.5, 1.5));
        assert_eq!(views.iter().map(|v| v.target).collect::<Vec<_>>(), vec![1, 2]);
        // Node 2 is both a target candidate and an anchor: it is framed as an anchor of target 1 only.
        assert_eq!(views[0].anchors, vec![2, 3, 4]);
        assert_eq!(views[1].anchors, vec![3, 4]);
    }
}
