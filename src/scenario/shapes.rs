//! The primitives objects are built from, in an object's local frame (Z up): axis-aligned cuboids,
//! Z-aligned elliptic cylinders and ellipsoids. Ray intersection (for the renderer), containment (to drop
//! hidden ground-truth samples) and surface sampling (for the ground-truth point cloud).
//!
//! Rays are `origin + t·direction` with a direction that need not be unit length: the renderer passes
//! camera rays whose optical-axis component is 1, so `t` is directly the z-depth.

use glam::{Vec2, Vec3};

/// Hits closer than this are ignored, so a ray leaving a surface does not hit it again.
pub const RAY_EPSILON: f32 = 1e-5;

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Primitive {
    Cuboid {
        min: Vec3,
        max: Vec3,
    },
    /// Elliptic cylinder along Z: centre of its footprint, radii along x and y, bottom and top.
    Cylinder {
        center: Vec2,
        radii: Vec2,
        z0: f32,
        z1: f32,
    },
    Ellipsoid {
        center: Vec3,
        radii: Vec3,
    },
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RayHit {
    pub t: f32,
    /// Outward unit normal at the hit, local frame.
    pub normal: Vec3,
}

/// An axis-aligned box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    pub min: Vec3,
    pub max: Vec3,
}

impl Aabb {
    pub const EMPTY: Aabb = Aabb { min: Vec3::splat(f32::INFINITY), max: Vec3::splat(f32::NEG_INFINITY) };

    pub fn union(self, other: Aabb) -> Aabb {
        Aabb { min: self.min.min(other.min), max: self.max.max(other.max) }
    }

    pub fn grow(self, p: Vec3) -> Aabb {
        Aabb { min: self.min.min(p), max: self.max.max(p) }
    }

    pub fn center(&self) -> Vec3 {
        (self.min + self.max) * 0.5
    }

    pub fn size(&self) -> Vec3 {
        self.max - self.min
    }

    pub fn contains(&self, p: Vec3, margin: f32) -> bool {
        p.cmpge(self.min - margin).all() && p.cmple(self.max + margin).all()
    }

    /// Entry and exit parameters of the ray through the box, when it crosses it in front of the origin.
    pub fn ray_interval(&self, origin: Vec3, direction: Vec3, t_max: f32) -> Option<(f32, f32)> {
        let ((near, _), (far, _)) = slab_interval(self.min, self.max, origin, direction)?;
        let (t0, t1) = (near.max(RAY_EPSILON), far.min(t_max));
        (t0 <= t1).then_some((t0, t1))
    }
}

/// The slab test: the ray's parameter interval inside the box, unclamped, each end with the axis of the
/// face it crosses. `None` when the ray misses the box's line.
fn slab_interval(min: Vec3, max: Vec3, origin: Vec3, direction: Vec3) -> Option<((f32, usize), (f32, usize))> {
    let mut near = (f32::NEG_INFINITY, 0);
    let mut far = (f32::INFINITY, 0);
    for axis in 0..3 {
        let (o, d, lo, hi) = (origin[axis], direction[axis], min[axis], max[axis]);
        // A ray parallel to a slab is inside it everywhere or nowhere.
        if d.abs() < 1e-12 {
            if o < lo || o > hi {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d;
        let (mut a, mut b) = ((lo - o) * inv, (hi - o) * inv);
        if a > b {
            std::mem::swap(&mut a, &mut b);
        }
        if a > near.0 {
            near = (a, axis);
        }
        if b < far.0 {
            far = (b, axis);
        }
        if near.0 > far.0 {
            return None;
        }
    }
    Some((near, far))
}

impl Primitive {
    pub fn bounds(&self) -> Aabb {
        match *self {
            Primitive::Cuboid { min, max } => Aabb { min, max },
            Primitive::Cylinder { center, radii, z0, z1 } => Aabb {
                min: Vec3::new(center.x - radii.x, center.y - radii.y, z0),
                max: Vec3::new(center.x + radii.x, center.y + radii.y, z1),
            },
            Primitive::Ellipsoid { center, radii } => Aabb { min: center - radii, max: center + radii },
        }
    }

    /// The nearest hit with `RAY_EPSILON < t < t_max`.
    pub fn intersect(&self, origin: Vec3, direction: Vec3, t_max: f32) -> Option<RayHit> {
        match *self {
            Primitive::Cuboid { min, max } => intersect_cuboid(min, max, origin, direction, t_max),
            Primitive::Cylinder { center, radii, z0, z1 } => {
                intersect_cylinder(center, radii, z0, z1, origin, direction, t_max)
            }
            Primitive::Ellipsoid { center, radii } => intersect_ellipsoid(center, radii, origin, direction, t_max),
        }
    }

    /// Whether `p` lies inside the primitive grown by `margin` (negative shrinks).
    pub fn contains(&self, p: Vec3, margin: f32) -> bool {
        match *self {
            Primitive::Cuboid { min, max } => p.cmpge(min - margin).all() && p.cmple(max + margin).all(),
            Primitive::Cylinder { center, radii, z0, z1 } => {
                if p.z < z0 - margin || p.z > z1 + margin {
                    return false;
                }
                let r = radii + margin;
                if r.x <= 0.0 || r.y <= 0.0 {
                    return false;
                }
                let q = (Vec2::new(p.x, p.y) - center) / r;
                q.length_squared() <= 1.0
            }
            Primitive::Ellipsoid { center, radii } => {
                let r = radii + margin;
                if r.min_element() <= 0.0 {
                    return false;
                }
                ((p - center) / r).length_squared() <= 1.0
            }
        }
    }

    /// Points on the surface, about `spacing` apart, with their outward normals.
    pub fn sample_surface(&self, spacing: f32, out: &mut Vec<(Vec3, Vec3)>) {
        match *self {
            Primitive::Cuboid { min, max } => sample_cuboid(min, max, spacing, out),
            Primitive::Cylinder { center, radii, z0, z1 } => sample_cylinder(center, radii, z0, z1, spacing, out),
            Primitive::Ellipsoid { center, radii } => sample_ellipsoid(center, radii, spacing, out),
        }
    }
}

fn intersect_cuboid(min: Vec3, max: Vec3, origin: Vec3, direction: Vec3, t_max: f32) -> Option<RayHit> {
    let ((t_near, near_axis), (t_far, far_axis)) = slab_interval(min, max, origin, direction)?;
    let (t, axis, sign) = if t_near > RAY_EPSILON {
        (t_near, near_axis, -direction[near_axis].signum())
    } else if t_far > RAY_EPSILON {
        // The origin is inside: the exit face, its normal still pointing out of the box.
        (t_far, far_axis, direction[far_axis].signum())
    } else {
        return None;
    };
    if t >= t_max {
        return None;
    }
    let mut normal = Vec3::ZERO;
    normal[axis] = sign;
    Some(RayHit { t, normal })
}

/// Smallest root above `RAY_EPSILON` of a·t² + 2·b·t + c = 0, tried in increasing order.
fn quadratic_roots(a: f32, b: f32, c: f32) -> Option<[f32; 2]> {
    if a.abs() < 1e-20 {
        return None;
    }
    let disc = b * b - a * c;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    // The numerically stable pair: q = −(b + sign(b)·√disc), roots q/a and c/q.
    let q = -(b + b.signum() * s);
    let (r0, r1) = if q.abs() > 1e-30 { (q / a, c / q) } else { (-b / a, -b / a) };
    Some(if r0 <= r1 { [r0, r1] } else { [r1, r0] })
}

fn intersect_cylinder(
    center: Vec2,
    radii: Vec2,
    z0: f32,
    z1: f32,
    origin: Vec3,
    direction: Vec3,
    t_max: f32,
) -> Option<RayHit> {
    let mut best: Option<RayHit> = None;
    let mut consider = |t: f32, normal: Vec3| {
        if t > RAY_EPSILON && t < t_max && best.is_none_or(|b| t < b.t) {
            best = Some(RayHit { t, normal });
        }
    };
    // Side: in coordinates scaled to the unit circle.
    let ox = (origin.x - center.x) / radii.x;
    let oy = (origin.y - center.y) / radii.y;
    let dx = direction.x / radii.x;
    let dy = direction.y / radii.y;
    if let Some(roots) = quadratic_roots(dx * dx + dy * dy, ox * dx + oy * dy, ox * ox + oy * oy - 1.0) {
        for t in roots {
            let p = origin + direction * t;
            if p.z >= z0 && p.z <= z1 {
                let n = Vec3::new((p.x - center.x) / (radii.x * radii.x), (p.y - center.y) / (radii.y * radii.y), 0.0);
                consider(t, n.normalize_or_zero());
            }
        }
    }
    if direction.z.abs() > 1e-12 {
        for (z, nz) in [(z0, -1.0), (z1, 1.0)] {
            let t = (z - origin.z) / direction.z;
            let p = origin + direction * t;
            let q = (Vec2::new(p.x, p.y) - center) / radii;
            if q.length_squared() <= 1.0 {
                consider(t, Vec3::new(0.0, 0.0, nz));
            }
        }
    }
    best
}

fn intersect_ellipsoid(center: Vec3, radii: Vec3, origin: Vec3, direction: Vec3, t_max: f32) -> Option<RayHit> {
    let o = (origin - center) / radii;
    let d = direction / radii;
    let roots = quadratic_roots(d.dot(d), o.dot(d), o.dot(o) - 1.0)?;
    let t = roots.into_iter().find(|&t| t > RAY_EPSILON)?;
    if t >= t_max {
        return None;
    }
    let p = origin + direction * t;
    Some(RayHit { t, normal: ((p - center) / (radii * radii)).normalize_or_zero() })
}

/// Sample positions along [lo, hi]: cell centres of `ceil(len / spacing)` equal cells, so both ends keep
/// half a spacing of margin and neighbouring faces do not duplicate their shared edge.
fn steps(lo: f32, hi: f32, spacing: f32) -> impl Iterator<Item = f32> {
    let len = (hi - lo).max(0.0);
    // The small allowance keeps 0.3 / 0.01 = 30.000002 at 30 cells.
    let n = ((len / spacing - 1e-3).ceil() as usize).max(1);
    let step = len / n as f32;
    (0..n).map(move |i| lo + (i as f32 + 0.5) * step)
}

fn sample_cuboid(min: Vec3, max: Vec3, spacing: f32, out: &mut Vec<(Vec3, Vec3)>) {
    for axis in 0..3 {
        let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
        for (value, sign) in [(min[axis], -1.0), (max[axis], 1.0)] {
            let mut normal = Vec3::ZERO;
            normal[axis] = sign;
            for a in steps(min[u], max[u], spacing) {
                for b in steps(min[v], max[v], spacing) {
                    let mut p = Vec3::ZERO;
                    p[axis] = value;
                    p[u] = a;
                    p[v] = b;
                    out.push((p, normal));
                }
            }
        }
    }
}

/// Ramanujan's approximation of an ellipse's perimeter; exact for circles, within 0.04 % otherwise.
fn ellipse_perimeter(a: f32, b: f32) -> f32 {
    let h = ((a - b) / (a + b)).powi(2);
    std::f32::consts::PI * (a + b) * (1.0 + 3.0 * h / (10.0 + (4.0 - 3.0 * h).sqrt()))
}

fn sample_disc(center: Vec2, radii: Vec2, z: f32, normal: Vec3, spacing: f32, out: &mut Vec<(Vec3, Vec3)>) {
    for x in steps(center.x - radii.x, center.x + radii.x, spacing) {
        for y in steps(center.y - radii.y, center.y + radii.y, spacing) {
            let q = (Vec2::new(x, y) - center) / radii;
            if q.length_squared() <= 1.0 {
                out.push((Vec3::new(x, y, z), normal));
            }
        }
    }
}

fn sample_cylinder(center: Vec2, radii: Vec2, z0: f32, z1: f32, spacing: f32, out: &mut Vec<(Vec3, Vec3)>) {
    let around = ((ellipse_perimeter(radii.x, radii.y) / spacing).ceil() as usize).max(8);
    for z in steps(z0, z1, spacing) {
        for i in 0..around {
            let phi = std::f32::consts::TAU * i as f32 / around as f32;
            let (s, c) = phi.sin_cos();
            let p = Vec3::new(center.x + radii.x * c, center.y + radii.y * s, z);
            let n = Vec3::new(c / radii.x, s / radii.y, 0.0).normalize_or_zero();
            out.push((p, n));
        }
    }
    sample_disc(center, radii, z0, Vec3::NEG_Z, spacing, out);
    sample_disc(center, radii, z1, Vec3::Z, spacing, out);
}

fn sample_ellipsoid(center: Vec3, radii: Vec3, spacing: f32, out: &mut Vec<(Vec3, Vec3)>) {
    // Rings of constant polar angle, each with as many points as its circumference needs; the polar
    // step uses the largest radius so no meridian is sparser than `spacing`.
    let rings = ((std::f32::consts::PI * radii.max_element() / spacing).ceil() as usize).max(2);
    for k in 0..rings {
        let theta = std::f32::consts::PI * (k as f32 + 0.5) / rings as f32;
        let (st, ct) = theta.sin_cos();
        let around = ((ellipse_perimeter(radii.x * st, radii.y * st) / spacing).ceil() as usize).max(3);
        for i in 0..around {
            let phi = std::f32::consts::TAU * i as f32 / around as f32;
            let (sp, cp) = phi.sin_cos();
            let unit = Vec3::new(st * cp, st * sp, ct);
            let p = center + radii * unit;
            out.push((p, (unit / radii).normalize_or_zero()));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cuboid_hit_from_outside_and_inside() {
        let b = Primitive::Cuboid { min: Vec3::splat(-1.0), max: Vec3::splat(1.0) };
        let hit = b.intersect(Vec3::new(-5.0, 0.2, 0.1), Vec3::X, 100.0).unwrap();
        assert!((hit.t - 4.0).abs() < 1e-6 && hit.normal == Vec3::NEG_X);
        let hit = b.intersect(Vec3::ZERO, Vec3::Y * 2.0, 100.0).unwrap();
        assert!((hit.t - 0.5).abs() < 1e-6 && hit.normal == Vec3::Y);
        assert!(b.intersect(Vec3::new(-5.0, 3.0, 0.0), Vec3::X, 100.0).is_none());
        assert!(b.intersect(Vec3::new(-5.0, 0.0, 0.0), Vec3::X, 3.0).is_none());
    }

    #[test]
    fn cylinder_side_and_caps() {
        let c = Primitive::Cylinder { center: Vec2::new(1.0, 0.0), radii: Vec2::new(0.5, 0.25), z0: 0.0, z1: 1.0 };
        let hit = c.intersect(Vec3::new(-2.0, 0.0, 0.5), Vec3::X, 100.0).unwrap();
        assert!((hit.t - 2.5).abs() < 1e-5 && (hit.normal - Vec3::NEG_X).length() < 1e-5, "{hit:?}");
        let hit = c.intersect(Vec3::new(1.0, -2.0, 0.5), Vec3::Y, 100.0).unwrap();
        assert!((hit.t - 1.75).abs() < 1e-5, "{hit:?}");
        let hit = c.intersect(Vec3::new(1.1, 0.0, 3.0), Vec3::NEG_Z, 100.0).unwrap();
        assert!((hit.t - 2.0).abs() < 1e-5 && hit.normal == Vec3::Z);
        assert!(c.intersect(Vec3::new(-2.0, 0.0, 1.5), Vec3::X, 100.0).is_none());
    }

    #[test]
    fn ellipsoid_hit() {
        let e = Primitive::Ellipsoid { center: Vec3::new(0.0, 0.0, 2.0), radii: Vec3::new(1.0, 2.0, 0.5) };
        let hit = e.intersect(Vec3::ZERO, Vec3::Z, 100.0).unwrap();
        assert!((hit.t - 1.5).abs() < 1e-5 && (hit.normal - Vec3::NEG_Z).length() < 1e-5);
        let hit = e.intersect(Vec3::new(0.0, -5.0, 2.0), Vec3::Y, 100.0).unwrap();
        assert!((hit.t - 3.0).abs() < 1e-5);
    }

    #[test]
    fn samples_lie_on_the_surface_at_the_spacing() {
        let shapes = [
            Primitive::Cuboid { min: Vec3::ZERO, max: Vec3::new(0.3, 0.2, 0.1) },
            Primitive::Cylinder { center: Vec2::ZERO, radii: Vec2::splat(0.1), z0: 0.0, z1: 0.2 },
            Primitive::Ellipsoid { center: Vec3::ZERO, radii: Vec3::splat(0.1) },
        ];
        for s in shapes {
            let mut pts = Vec::new();
            s.sample_surface(0.01, &mut pts);
            assert!(!pts.is_empty());
            for (p, n) in &pts {
                assert!(s.contains(*p, 1e-4) && !s.contains(*p + *n * 2e-3, 0.0), "{s:?} {p} {n}");
            }
        }
        let mut pts = Vec::new();
        shapes[0].sample_surface(0.01, &mut pts);
        // Surface 2·(0.06 + 0.03 + 0.02) = 0.22 m² at 1 cm → 2200 points.
        assert_eq!(pts.len(), 2200);
    }
}
