//! Analytic primitives and ray casting for the synthetic room.

use glam::DVec3;

/// A ray hit: distance along the (unit) ray, surface normal, and what was hit.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub t: f64,
    pub normal: DVec3,
    pub label: u32,
}

#[derive(Clone, Debug)]
pub enum Shape {
    /// Axis-aligned box.
    Cuboid {
        min: DVec3,
        max: DVec3,
    },
    /// Vertical (z-axis) solid cylinder with caps.
    Cylinder {
        centre_xy: [f64; 2],
        radius: f64,
        z0: f64,
        z1: f64,
    },
    Sphere {
        centre: DVec3,
        radius: f64,
    },
}

#[derive(Clone, Debug)]
pub struct Object {
    pub shape: Shape,
    pub label: u32,
}

impl Shape {
    pub fn intersect(&self, origin: DVec3, dir: DVec3) -> Option<(f64, DVec3)> {
        match *self {
            Shape::Cuboid { min, max } => {
                let inv = dir.recip();
                let (t0, t1) = ((min - origin) * inv, (max - origin) * inv);
                let (lo, hi) = (t0.min(t1), t0.max(t1));
                let (t_near, t_far) = (lo.max_element(), hi.min_element());
                if t_near > t_far || t_far <= 1e-9 || t_near <= 1e-9 {
                    return None;
                }
                let axis = if lo.x >= lo.y && lo.x >= lo.z {
                    0
                } else if lo.y >= lo.z {
                    1
                } else {
                    2
                };
                let mut normal = DVec3::ZERO;
                normal[axis] = -dir[axis].signum();
                Some((t_near, normal))
            }
            Shape::Cylinder {
                centre_xy,
                radius,
                z0,
                z1,
            } => {
                let mut best: Option<(f64, DVec3)> = None;
                let (ox, oy) = (origin.x - centre_xy[0], origin.y - centre_xy[1]);
                let a = dir.x * dir.x + dir.y * dir.y;
                if a > 1e-12 {
                    let b = 2.0 * (ox * dir.x + oy * dir.y);
                    let c = ox * ox + oy * oy - radius * radius;
                    let disc = b * b - 4.0 * a * c;
                    if disc >= 0.0 {
                        let t = (-b - disc.sqrt()) / (2.0 * a);
                        let z = origin.z + t * dir.z;
                        if t > 1e-9 && z >= z0 && z <= z1 {
                            best = Some((
                                t,
                                DVec3::new(ox + t * dir.x, oy + t * dir.y, 0.0).normalize(),
                            ));
                        }
                    }
                }
                for (zc, nz) in [(z0, -1.0), (z1, 1.0)] {
                    if dir.z.abs() > 1e-12 {
                        let t = (zc - origin.z) / dir.z;
                        let (px, py) = (ox + t * dir.x, oy + t * dir.y);
                        if t > 1e-9
                            && px * px + py * py <= radius * radius
                            && best.is_none_or(|b| t < b.0)
                        {
                            best = Some((t, DVec3::new(0.0, 0.0, nz)));
                        }
                    }
                }
                best
            }
            Shape::Sphere { centre, radius } => {
                let oc = origin - centre;
                let b = oc.dot(dir);
                let c = oc.length_squared() - radius * radius;
                let disc = b * b - c;
                if disc < 0.0 {
                    return None;
                }
                let t = -b - disc.sqrt();
                (t > 1e-9).then(|| (t, (oc + t * dir) / radius))
            }
        }
    }

    /// Total surface area (for area-weighted point sampling).
    pub fn area(&self) -> f64 {
        match *self {
            Shape::Cuboid { min, max } => {
                let e = max - min;
                2.0 * (e.x * e.y + e.y * e.z + e.x * e.z)
            }
            Shape::Cylinder { radius, z0, z1, .. } => {
                2.0 * std::f64::consts::PI * radius * (z1 - z0 + radius)
            }
            Shape::Sphere { radius, .. } => 4.0 * std::f64::consts::PI * radius * radius,
        }
    }

    /// A uniformly distributed point on the surface, from three uniform numbers in [0, 1).
    pub fn sample_surface(&self, r: [f64; 3]) -> DVec3 {
        match *self {
            Shape::Cuboid { min, max } => {
                let e = max - min;
                let faces = [
                    e.y * e.z,
                    e.y * e.z,
                    e.x * e.z,
                    e.x * e.z,
                    e.x * e.y,
                    e.x * e.y,
                ];
                let total: f64 = faces.iter().sum();
                let mut pick = r[0] * total;
                let mut face = 5;
                for (i, a) in faces.iter().enumerate() {
                    if pick < *a {
                        face = i;
                        break;
                    }
                    pick -= a;
                }
                let (axis, side) = (face / 2, face % 2);
                let mut p = min;
                // The two free coordinates come from r[1], r[2]; the fixed one is the face.
                let free: [usize; 2] = match axis {
                    0 => [1, 2],
                    1 => [0, 2],
                    _ => [0, 1],
                };
                p[free[0]] = min[free[0]] + r[1] * e[free[0]];
                p[free[1]] = min[free[1]] + r[2] * e[free[1]];
                p[axis] = if side == 0 { min[axis] } else { max[axis] };
                p
            }
            Shape::Cylinder {
                centre_xy,
                radius,
                z0,
                z1,
            } => {
                let side = 2.0 * std::f64::consts::PI * radius * (z1 - z0);
                let cap = std::f64::consts::PI * radius * radius;
                let pick = r[0] * (side + 2.0 * cap);
                let angle = r[1] * std::f64::consts::TAU;
                if pick < side {
                    let z = z0 + (pick / side) * (z1 - z0);
                    DVec3::new(
                        centre_xy[0] + radius * angle.cos(),
                        centre_xy[1] + radius * angle.sin(),
                        z,
                    )
                } else {
                    let rho = radius * r[2].sqrt();
                    let z = if pick < side + cap { z0 } else { z1 };
                    DVec3::new(
                        centre_xy[0] + rho * angle.cos(),
                        centre_xy[1] + rho * angle.sin(),
                        z,
                    )
                }
            }
            Shape::Sphere { centre, radius } => {
                let z = 1.0 - 2.0 * r[0];
                let rho = (1.0 - z * z).max(0.0).sqrt();
                let angle = r[1] * std::f64::consts::TAU;
                centre + radius * DVec3::new(rho * angle.cos(), rho * angle.sin(), z)
            }
        }
    }
}

/// The room's inside: floor (z = 0), ceiling (z = height) and four walls.
#[derive(Clone, Debug)]
pub struct Room {
    pub size: DVec3,
    pub floor_label: u32,
    pub wall_label: u32,
    pub ceiling_label: u32,
}

impl Room {
    /// Where a ray from inside the room leaves it.
    pub fn exit(&self, origin: DVec3, dir: DVec3) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        for axis in 0..3 {
            if dir[axis].abs() < 1e-12 {
                continue;
            }
            let wall = if dir[axis] > 0.0 {
                self.size[axis]
            } else {
                0.0
            };
            let t = (wall - origin[axis]) / dir[axis];
            if t > 1e-9 && best.is_none_or(|b| t < b.t) {
                let mut normal = DVec3::ZERO;
                normal[axis] = -dir[axis].signum();
                let label = match (axis, dir[axis] > 0.0) {
                    (2, false) => self.floor_label,
                    (2, true) => self.ceiling_label,
                    _ => self.wall_label,
                };
                best = Some(Hit { t, normal, label });
            }
        }
        best
    }
}

/// Nearest hit of a ray against the room and every object.
pub fn cast(room: &Room, objects: &[Object], origin: DVec3, dir: DVec3) -> Option<Hit> {
    let mut best = room.exit(origin, dir);
    for object in objects {
        if let Some((t, normal)) = object.shape.intersect(origin, dir)
            && best.is_none_or(|b| t < b.t)
        {
            best = Some(Hit {
                t,
                normal,
                label: object.label,
            });
        }
    }
    best
}
