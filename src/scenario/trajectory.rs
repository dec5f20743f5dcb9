//! Camera paths (orbit, waypoints, seeded walk) and the drifting odometry prior of revisits. Poses are
//! camera-to-world in the OpenCV camera convention (x right, y down, z forward), world Z up.

use glam::{Affine3A, Mat3, Quat, Vec3};

use super::ScenarioError;
use super::rng::{SplitMix64, key};
use super::shapes::Aabb;
use super::spec::{OdometrySpec, TrajectoryKind, TrajectorySpec};

/// What a path must respect and may look at.
pub struct PathContext<'a> {
    pub origin: &'a str,
    pub field: &'a str,
    pub room: Vec3,
    /// Bounds of every object in the session's scene, with its name.
    pub objects: &'a [(String, Aabb)],
    pub seed: u64,
}

impl PathContext<'_> {
    fn err(&self, field: &str, message: impl Into<String>) -> ScenarioError {
        ScenarioError::Invalid {
            path: self.origin.to_string(),
            field: format!("{}.{field}", self.field),
            message: message.into(),
        }
    }

    /// An error about the path as a whole.
    fn err_path(&self, message: impl Into<String>) -> ScenarioError {
        ScenarioError::Invalid { path: self.origin.to_string(), field: self.field.to_string(), message: message.into() }
    }

    fn content(&self) -> Aabb {
        let b = self.objects.iter().fold(Aabb::EMPTY, |b, (_, o)| b.union(*o));
        if b.min.x.is_finite() { b } else { Aabb { min: Vec3::ZERO, max: self.room } }
    }
}

/// Camera-to-world pose of a camera at `eye` looking at `target`, with world Z as up. Looking straight up
/// or down, world Y serves as up instead.
pub fn look_at(eye: Vec3, target: Vec3) -> Affine3A {
    let forward = (target - eye).normalize_or(Vec3::Y);
    let up = if forward.cross(Vec3::Z).length_squared() < 1e-8 { Vec3::Y } else { Vec3::Z };
    let right = forward.cross(up).normalize();
    let down = forward.cross(right);
    Affine3A::from_mat3_translation(Mat3::from_cols(right, down, forward), eye)
}

/// Orbit and walk defaults, metres: eye height of a handheld sensor, a gentle vertical swing.
const DEFAULT_HEIGHT: f32 = 1.4;
const DEFAULT_BOB: f32 = 0.1;

fn check_fields(ctx: &PathContext, spec: &TrajectorySpec) -> Result<(), ScenarioError> {
    let kind = spec.kind;
    let fields: [(&str, bool, &[TrajectoryKind]); 13] = [
        ("center", spec.center.is_some(), &[TrajectoryKind::Orbit]),
        ("radius", spec.radius.is_some(), &[TrajectoryKind::Orbit]),
        ("height", spec.height.is_some(), &[TrajectoryKind::Orbit, TrajectoryKind::Walk]),
        ("look_at", spec.look_at.is_some(), &[TrajectoryKind::Orbit, TrajectoryKind::Waypoints]),
        ("turns", spec.turns.is_some(), &[TrajectoryKind::Orbit]),
        ("start_deg", spec.start_deg.is_some(), &[TrajectoryKind::Orbit]),
        ("bob", spec.bob.is_some(), &[TrajectoryKind::Orbit, TrajectoryKind::Walk]),
        ("points", spec.points.is_some(), &[TrajectoryKind::Waypoints]),
        ("targets", spec.targets.is_some(), &[TrajectoryKind::Waypoints]),
        ("seed", spec.seed.is_some(), &[TrajectoryKind::Walk]),
        ("step", spec.step.is_some(), &[TrajectoryKind::Walk]),
        ("margin", spec.margin.is_some(), &[TrajectoryKind::Walk]),
        ("retarget_every", spec.retarget_every.is_some(), &[TrajectoryKind::Walk]),
    ];
    for (name, given, kinds) in fields {
        if given && !kinds.contains(&kind) {
            return Err(ctx.err(name, format!("does not apply to kind = \"{}\"", kind_name(kind))));
        }
    }
    if spec.frames == 0 || spec.frames > 100_000 {
        return Err(ctx.err("frames", format!("is {}, expected 1 to 100000", spec.frames)));
    }
    let positive = [("radius", spec.radius), ("height", spec.height), ("step", spec.step), ("margin", spec.margin)];
    for (name, v) in positive {
        if let Some(v) = v
            && !(v.is_finite() && v > 0.0)
        {
            return Err(ctx.err(name, format!("is {v}, expected a length > 0 in metres")));
        }
    }
    for (name, v) in [("turns", spec.turns), ("start_deg", spec.start_deg), ("bob", spec.bob)] {
        if let Some(v) = v
            && !v.is_finite()
        {
            return Err(ctx.err(name, "is not a finite number"));
        }
    }
    if spec.retarget_every == Some(0) {
        return Err(ctx.err("retarget_every", "is 0, expected at least 1 frame"));
    }
    Ok(())
}

fn kind_name(kind: TrajectoryKind) -> &'static str {
    match kind {
        TrajectoryKind::Orbit => "orbit",
        TrajectoryKind::Waypoints => "waypoints",
        TrajectoryKind::Walk => "walk",
    }
}

/// The camera poses of a session, checked to stay inside the room and out of the furniture.
pub fn camera_path(spec: &TrajectorySpec, ctx: &PathContext) -> Result<Vec<Affine3A>, ScenarioError> {
    check_fields(ctx, spec)?;
    let poses = match spec.kind {
        TrajectoryKind::Orbit => orbit(spec, ctx),
        TrajectoryKind::Waypoints => waypoints(spec, ctx)?,
        TrajectoryKind::Walk => walk(spec, ctx)?,
    };
    for (i, pose) in poses.iter().enumerate() {
        let eye = Vec3::from(pose.translation);
        // 5 cm from any surface: closer, the near field fills the image with one texture cell.
        let room = Aabb { min: Vec3::ZERO, max: ctx.room };
        if !room.contains(eye, -0.05) {
            return Err(ctx.err_path(format!(
                "frame {i} puts the camera at {:.3?}, outside the room (0 – {:.3?}, 5 cm clearance)",
                eye.to_array(),
                ctx.room.to_array()
            )));
        }
        if let Some((name, _)) = ctx.objects.iter().find(|(_, b)| b.contains(eye, 0.02)) {
            return Err(ctx.err_path(format!("frame {i} puts the camera at {:.3?}, inside `{name}`", eye.to_array())));
        }
    }
    Ok(poses)
}

fn orbit(spec: &TrajectorySpec, ctx: &PathContext) -> Vec<Affine3A> {
    let content = ctx.content();
    let center = spec.center.unwrap_or([ctx.room.x * 0.5, ctx.room.y * 0.5]);
    // 35 % of the shorter side leaves room to the walls and a view across the room.
    let radius = spec.radius.unwrap_or(0.35 * ctx.room.x.min(ctx.room.y));
    let height = spec.height.unwrap_or(DEFAULT_HEIGHT);
    let look = spec.look_at.map(Vec3::from).unwrap_or(Vec3::new(center[0], center[1], content.center().z));
    let turns = spec.turns.unwrap_or(1.0);
    let start = spec.start_deg.unwrap_or(0.0).to_radians();
    let bob = spec.bob.unwrap_or(DEFAULT_BOB);
    let n = spec.frames as usize;
    (0..n)
        .map(|k| {
            let s = k as f32 / n as f32;
            let theta = start + std::f32::consts::TAU * turns * s;
            // Two swings per session: vertical parallax without a fast up-and-down.
            let z = height + bob * (2.0 * std::f32::consts::TAU * s).sin();
            let eye = Vec3::new(center[0] + radius * theta.cos(), center[1] + radius * theta.sin(), z);
            look_at(eye, look)
        })
        .collect()
}

fn waypoints(spec: &TrajectorySpec, ctx: &PathContext) -> Result<Vec<Affine3A>, ScenarioError> {
    let points: Vec<Vec3> = spec
        .points
        .as_ref()
        .ok_or_else(|| ctx.err("points", "is required for kind = \"waypoints\""))?
        .iter()
        .map(|&p| Vec3::from(p))
        .collect();
    if points.len() < 2 || points.iter().any(|p| !p.is_finite()) {
        return Err(ctx.err("points", "needs at least two finite [x, y, z] positions"));
    }
    let targets: Vec<Vec3> = match (&spec.targets, spec.look_at) {
        (Some(_), Some(_)) => return Err(ctx.err("targets", "and `look_at` exclude each other; give one")),
        (Some(t), None) if t.len() == points.len() => t.iter().map(|&p| Vec3::from(p)).collect(),
        (Some(t), None) => {
            return Err(ctx.err("targets", format!("has {} entries for {} points", t.len(), points.len())));
        }
        (None, Some(l)) => vec![Vec3::from(l); points.len()],
        (None, None) => vec![ctx.content().center(); points.len()],
    };
    let lengths: Vec<f32> = points.windows(2).map(|w| w[0].distance(w[1])).collect();
    let total: f32 = lengths.iter().sum();
    if total <= 1e-6 {
        return Err(ctx.err("points", "are all the same position"));
    }
    let n = spec.frames as usize;
    let mut poses = Vec::with_capacity(n);
    for k in 0..n {
        // Constant speed along the polyline, first and last frames on the end points.
        let mut s = if n > 1 { total * k as f32 / (n - 1) as f32 } else { 0.0 };
        let mut segment = 0;
        while segment + 1 < lengths.len() && s > lengths[segment] {
            s -= lengths[segment];
            segment += 1;
        }
        let f = if lengths[segment] > 0.0 { (s / lengths[segment]).clamp(0.0, 1.0) } else { 0.0 };
        let eye = points[segment].lerp(points[segment + 1], f);
        let target = targets[segment].lerp(targets[segment + 1], f);
        if eye.distance(target) < 1e-3 {
            return Err(ctx.err("targets", format!("frame {k} looks at its own position {:.3?}", eye.to_array())));
        }
        poses.push(look_at(eye, target));
    }
    Ok(poses)
}

fn walk(spec: &TrajectorySpec, ctx: &PathContext) -> Result<Vec<Affine3A>, ScenarioError> {
    let mut rng = SplitMix64::keyed(&[spec.seed.unwrap_or(ctx.seed), key("walk"), key(ctx.field)]);
    let margin = spec.margin.unwrap_or(0.5);
    let step = spec.step.unwrap_or(0.04);
    let height = spec.height.unwrap_or(DEFAULT_HEIGHT);
    let bob = spec.bob.unwrap_or(DEFAULT_BOB);
    let retarget = spec.retarget_every.unwrap_or(24) as usize;
    if ctx.objects.is_empty() {
        return Err(ctx.err("kind", "a walk looks at objects, and the scene has none"));
    }
    // Anything taller than 30 cm blocks the walker (half the margin around it); lower things (rugs,
    // low tables) may pass beneath the camera.
    let blockers: Vec<Aabb> = ctx.objects.iter().map(|(_, b)| *b).filter(|b| b.max.z > 0.3).collect();
    let free = |p: Vec3| {
        p.x > margin
            && p.y > margin
            && p.x < ctx.room.x - margin
            && p.y < ctx.room.y - margin
            && !blockers.iter().any(|b| {
                p.x > b.min.x - margin * 0.5
                    && p.x < b.max.x + margin * 0.5
                    && p.y > b.min.y - margin * 0.5
                    && p.y < b.max.y + margin * 0.5
            })
    };
    let mut position = None;
    for _ in 0..4096 {
        let p = Vec3::new(rng.range_f32(0.0, ctx.room.x), rng.range_f32(0.0, ctx.room.y), height);
        if free(p) {
            position = Some(p);
            break;
        }
    }
    let Some(mut position) = position else {
        return Err(ctx.err("margin", format!("{margin} m leaves no free floor to walk on")));
    };
    let mut heading = rng.range_f32(0.0, std::f32::consts::TAU);
    let mut target = ctx.objects[rng.index(ctx.objects.len())].1.center();
    let mut forward = (target - position).normalize_or(Vec3::X);
    // At most 4° of turn per frame, so consecutive frames overlap for tracking and mapping.
    let max_turn = 4f32.to_radians();
    let n = spec.frames as usize;
    let mut poses = Vec::with_capacity(n);
    for k in 0..n {
        if k > 0 {
            heading += rng.gaussian() * 0.15;
            for attempt in 0..64 {
                let candidate = position + step * Vec3::new(heading.cos(), heading.sin(), 0.0);
                if free(candidate) {
                    position = candidate;
                    break;
                }
                // Turn away by a random obtuse angle and retry; after many misses stand still this frame.
                heading += std::f32::consts::FRAC_PI_2 + rng.range_f32(0.0, std::f32::consts::PI);
                if attempt == 63 {
                    break;
                }
            }
            if k % retarget == 0 {
                target = ctx.objects[rng.index(ctx.objects.len())].1.center();
            }
        }
        let z = height + bob * (std::f32::consts::TAU * k as f32 / 90.0).sin();
        let eye = Vec3::new(position.x, position.y, z);
        let desired = (target - eye).normalize_or(forward);
        forward = rotate_towards(forward, desired, max_turn);
        poses.push(look_at(eye, eye + forward));
    }
    Ok(poses)
}

/// `from` turned towards `to` by at most `max_angle` radians (both unit vectors).
fn rotate_towards(from: Vec3, to: Vec3, max_angle: f32) -> Vec3 {
    let angle = from.dot(to).clamp(-1.0, 1.0).acos();
    if angle <= max_angle {
        return to;
    }
    let axis = from.cross(to);
    let axis = if axis.length_squared() < 1e-12 { Vec3::Z } else { axis.normalize() };
    (Quat::from_axis_angle(axis, max_angle) * from).normalize()
}

/// A drifting odometry estimate of `truth`: wrong at the start by the configured offset and yaw, then
/// integrating the true relative motions with a scale error, random translation noise and a systematic
/// heading drift about gravity (the direction visual-inertial odometry cannot observe).
pub fn odometry(truth: &[Affine3A], spec: &OdometrySpec, seed: u64) -> Vec<Affine3A> {
    let Some(first) = truth.first() else { return Vec::new() };
    let mut rng = SplitMix64::keyed(&[seed, key("odometry")]);
    let p0 = Vec3::from(first.translation);
    let start_error = Affine3A::from_translation(p0 + Vec3::from(spec.offset))
        * Affine3A::from_rotation_z(spec.yaw_deg.to_radians())
        * Affine3A::from_translation(-p0);
    let mut estimate = start_error * *first;
    let mut out = vec![estimate];
    for pair in truth.windows(2) {
        let relative = pair[0].inverse() * pair[1];
        let t = Vec3::from(relative.translation);
        let distance = t.length();
        let noise = Vec3::new(rng.gaussian(), rng.gaussian(), rng.gaussian()) * (spec.drift_per_metre * distance);
        let drifted_t = t * (1.0 + spec.scale_error) + noise;
        // Gravity seen from the estimate's camera frame; heading drift turns about it.
        let up_in_camera = estimate.matrix3.transpose() * glam::Vec3A::Z;
        let yaw_drift = Quat::from_axis_angle(
            Vec3::from(up_in_camera).normalize_or(Vec3::Z),
            (spec.yaw_drift_deg_per_metre * distance).to_radians(),
        );
        let drifted =
            Affine3A::from_quat(yaw_drift) * Affine3A::from_mat3_translation(Mat3::from(relative.matrix3), drifted_t);
        estimate *= drifted;
        out.push(orthonormalized(estimate));
    }
    out
}

/// Re-orthonormalizes the rotation so that products over long sessions stay rigid.
fn orthonormalized(pose: Affine3A) -> Affine3A {
    let (_, rotation, translation) = pose.to_scale_rotation_translation();
    Affine3A::from_rotation_translation(rotation.normalize(), translation)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_at_is_opencv() {
        let pose = look_at(Vec3::ZERO, Vec3::X);
        // Camera z forward → world +x; camera x right → world −y; camera y down → world −z.
        assert!((pose.transform_vector3(Vec3::Z) - Vec3::X).length() < 1e-6);
        assert!((pose.transform_vector3(Vec3::X) - Vec3::NEG_Y).length() < 1e-6);
        assert!((pose.transform_vector3(Vec3::Y) - Vec3::NEG_Z).length() < 1e-6);
        let down = look_at(Vec3::Z, Vec3::ZERO);
        assert!((down.transform_vector3(Vec3::Z) - Vec3::NEG_Z).length() < 1e-6);
    }

    #[test]
    fn odometry_without_drift_is_the_truth_moved_by_the_start_error() {
        let truth: Vec<Affine3A> =
            (0..20).map(|k| look_at(Vec3::new(k as f32 * 0.1, 1.0, 1.4), Vec3::new(5.0, 5.0, 0.5))).collect();
        let exact = OdometrySpec {
            offset: [0.0; 3],
            yaw_deg: 0.0,
            drift_per_metre: 0.0,
            yaw_drift_deg_per_metre: 0.0,
            scale_error: 0.0,
        };
        for (a, b) in odometry(&truth, &exact, 1).iter().zip(&truth) {
            assert!((Vec3::from(a.translation) - Vec3::from(b.translation)).length() < 1e-4);
        }
        let shifted = OdometrySpec { offset: [0.3, 0.0, 0.0], ..exact.clone() };
        let odo = odometry(&truth, &shifted, 1);
        for (a, b) in odo.iter().zip(&truth) {
            assert!((Vec3::from(a.translation) - Vec3::from(b.translation) - Vec3::new(0.3, 0.0, 0.0)).length() < 1e-4);
        }
        let drifting = OdometrySpec { yaw_drift_deg_per_metre: 5.0, ..exact };
        let odo = odometry(&truth, &drifting, 1);
        let end_error = (Vec3::from(odo[19].translation) - Vec3::from(truth[19].translation)).length();
        assert!(end_error > 0.01, "{end_error}");
    }
}
