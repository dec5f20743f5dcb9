//! Views of the map rendered at poses no session took, as extra retrieval candidates (beyond the paper).
//!
//! Retrieval from archived views alone can only start ICP where a mapping camera stood. A revisit that
//! looks at the room from elsewhere (the office's revisit starts 0.7 m and 37° from the nearest mapping view)
//! retrieves views its alignment cannot reach, and every frame until the trajectory comes near a mapping
//! view is lost. The map itself can be rendered from anywhere: a grid of positions over the mapped floor at
//! the mapping camera's height, each looking around in 30° steps at the mapping camera's pitch and at a
//! steeper one, gives views within 15° of yaw and a quarter of the spacing of any pose a walking or driving
//! camera takes. They are rendered once per revisit session, small (a quarter of the frame's resolution:
//! the descriptor has 40×30 cells), and ranked beside the archived views.

use dgsg_components::frame::Intrinsics;
use dgsg_components::image::{ColorImage, DepthImage};
use dgsg_components::reloc::MapAccess;
use dgsg_components::splat::{SplatCamera, Subset};
use glam::{Affine3A, Mat3A, Vec3, Vec3A};
use rayon::prelude::*;

/// A rendered view of the map.
pub struct RenderedView {
    pub world_from_camera: Affine3A,
    pub intrinsics: Intrinsics,
    pub color: ColorImage,
    /// Depth over alpha where the render is opaque enough (0 elsewhere).
    pub depth: DepthImage,
}

/// Grid spacing of the positions, metres: a pose is then within 0.35 m of a grid position in the plane
/// (half the diagonal), inside ICP's first correspondence distance (0.30 m) for most of its points once
/// the rotation is close.
const SPACING: f32 = 0.5;
/// At most this many positions: a larger floor gets a coarser grid rather than a longer wait (150 positions
/// × 24 orientations is about 3 600 small renders).
const MAX_POSITIONS: usize = 150;
/// Yaw step: views 30° apart leave any heading within 15° of one, which ICP closes.
const YAW_STEP_DEG: f32 = 30.0;
/// The second pitch, below the mapping camera's: a revisit looking down at a table from further away
/// (the office's revisit looks 8–24° lower than its mapping session).
const STEEPER_DEG: f32 = 20.0;
/// Positions keep this distance from the map's outer extent (its walls), metres.
const WALL_MARGIN: f32 = 0.4;
/// A rendered view is kept when this share of its pixels has depth…
const MIN_VALID_SHARE: f32 = 0.6;
/// …and its median depth is at least this, metres: a camera inside furniture or against a wall sees
/// nothing a frame would.
const MIN_MEDIAN_DEPTH: f32 = 0.5;

/// The poses to render: see the module documentation. `cameras` are the archived views' poses (their
/// median height and pitch); the extent comes from the map's Gaussians.
pub fn sample_poses(map: &MapAccess, cameras: &[Affine3A]) -> Vec<Affine3A> {
    let means = &map.scene.params().means;
    if means.is_empty() || cameras.is_empty() {
        return Vec::new();
    }
    // The 2nd and 98th percentiles of the Gaussians' x and y: the mapped extent without stray floaters.
    let step = (means.len() / 20_000).max(1);
    let mut xs: Vec<f32> = means.iter().step_by(step).map(|m| m[0]).collect();
    let mut ys: Vec<f32> = means.iter().step_by(step).map(|m| m[1]).collect();
    let (x0, x1) = percentile_range(&mut xs);
    let (y0, y1) = percentile_range(&mut ys);
    let (x0, x1, y0, y1) = (x0 + WALL_MARGIN, x1 - WALL_MARGIN, y0 + WALL_MARGIN, y1 - WALL_MARGIN);
    if x1 < x0 || y1 < y0 {
        return Vec::new();
    }
    let mut heights: Vec<f32> = cameras.iter().map(|c| c.translation.z).collect();
    let mut pitches: Vec<f32> = cameras.iter().map(pitch_of).collect();
    let height = median(&mut heights);
    let pitch = median(&mut pitches);
    let pitches = [pitch, (pitch - STEEPER_DEG.to_radians()).max(-80f32.to_radians())];

    let mut spacing = SPACING;
    let count = |s: f32| (((x1 - x0) / s).floor() as usize + 1) * (((y1 - y0) / s).floor() as usize + 1);
    while count(spacing) > MAX_POSITIONS {
        spacing *= 1.25;
    }
    let (nx, ny) = (((x1 - x0) / spacing).floor() as usize + 1, ((y1 - y0) / spacing).floor() as usize + 1);
    // Centred in the extent: the leftover is shared on both sides.
    let (ox, oy) = (x0 + 0.5 * (x1 - x0 - (nx - 1) as f32 * spacing), y0 + 0.5 * (y1 - y0 - (ny - 1) as f32 * spacing));
    let yaws = (360.0 / YAW_STEP_DEG).round() as usize;
    let mut poses = Vec::with_capacity(nx * ny * yaws * pitches.len());
    for j in 0..ny {
        for i in 0..nx {
            let eye = Vec3::new(ox + i as f32 * spacing, oy + j as f32 * spacing, height);
            for k in 0..yaws {
                let yaw = (k as f32 * YAW_STEP_DEG).to_radians();
                for &pitch in &pitches {
                    poses.push(looking(eye, yaw, pitch));
                }
            }
        }
    }
    poses
}

/// Renders the map at `poses` with `intrinsics` and keeps the views that see the room (see
/// [`MIN_VALID_SHARE`], [`MIN_MEDIAN_DEPTH`]).
pub fn render_views(map: &MapAccess, intrinsics: Intrinsics, poses: &[Affine3A]) -> Vec<RenderedView> {
    poses
        .par_iter()
        .filter_map(|pose| {
            let rows = super::refine::rows_in_view(map.scene, &intrinsics, pose, 0.0);
            let camera = SplatCamera { intrinsics, world_from_camera: *pose };
            let images = map.renderer.render(map.scene, Subset::Rows(&rows), &camera, &map.options).ok()?.images;
            let depth = super::depth_over_alpha(&images);
            let mut valid: Vec<f32> = depth.iter().copied().filter(|&d| d > 0.0).collect();
            if (valid.len() as f32) < MIN_VALID_SHARE * depth.len() as f32 || median(&mut valid) < MIN_MEDIAN_DEPTH {
                return None;
            }
            let color = images.color_u8();
            let (width, height) = (intrinsics.width, intrinsics.height);
            Some(RenderedView {
                world_from_camera: *pose,
                intrinsics,
                color: ColorImage { width, height, pixels: color },
                depth: DepthImage { width, height, pixels: depth },
            })
        })
        .collect()
}

/// The camera at `eye` looking along heading `yaw` (from +x towards +y) tilted by `pitch` (negative: down),
/// in the OpenCV convention (x right, y down, z forward) with the world's z up.
pub fn looking(eye: Vec3, yaw: f32, pitch: f32) -> Affine3A {
    let forward = Vec3::new(pitch.cos() * yaw.cos(), pitch.cos() * yaw.sin(), pitch.sin());
    let right = forward.cross(Vec3::Z).normalize();
    let down = forward.cross(right);
    Affine3A { matrix3: Mat3A::from_cols(right.into(), down.into(), forward.into()), translation: Vec3A::from(eye) }
}

/// The pitch of a camera's viewing direction (its z axis) above the horizontal, radians.
fn pitch_of(pose: &Affine3A) -> f32 {
    let forward = pose.transform_vector3(Vec3::Z).normalize_or_zero();
    forward.z.clamp(-1.0, 1.0).asin()
}

fn median(values: &mut [f32]) -> f32 {
    if values.is_empty() {
        return 0.0;
    }
    let mid = values.len() / 2;
    *values.select_nth_unstable_by(mid, f32::total_cmp).1
}

/// The 2nd and 98th percentiles.
fn percentile_range(values: &mut [f32]) -> (f32, f32) {
    values.sort_by(f32::total_cmp);
    let at = |q: f32| values[((values.len() - 1) as f32 * q).round() as usize];
    (at(0.02), at(0.98))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_looking_camera_is_rigid_and_points_where_asked() {
        let pose = looking(Vec3::new(1.0, 2.0, 1.5), 90f32.to_radians(), -30f32.to_radians());
        let forward = pose.transform_vector3(Vec3::Z);
        assert!((forward - Vec3::new(0.0, 30f32.to_radians().cos(), -0.5)).length() < 1e-5, "{forward}");
        // Image down points below the horizon, image right to the right of the heading (+x, east, when
        // facing +y, north).
        assert!(pose.transform_vector3(Vec3::Y).z < 0.0);
        assert!(pose.transform_vector3(Vec3::X).x > 0.99);
        assert!((pose.matrix3.determinant() - 1.0).abs() < 1e-5);
        assert!((pitch_of(&pose) + 30f32.to_radians()).abs() < 1e-5);
    }
}
