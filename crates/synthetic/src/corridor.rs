//! The second synthetic scene: a furnished corridor walked end to end (see
//! [`crate::Geometry::Corridor`]).

use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::shapes::{Object, Room, Shape};
use crate::{Layout, SyntheticOptions, cuboid, look_at};

pub(crate) fn layout(options: &SyntheticOptions) -> Layout {
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed ^ 0xc0_7717);
    let mut j = |scale: f64| (rng.random::<f64>() - 0.5) * 2.0 * scale;
    let room = Room {
        size: DVec3::new(12.0, 3.0, 2.7),
        floor_label: 0,
        wall_label: 1,
        ceiling_label: 2,
    };
    let cylinder = |x: f64, y: f64, radius: f64, height: f64, label: u32| Object {
        shape: Shape::Cylinder {
            centre_xy: [x, y],
            radius,
            z0: 0.0,
            z1: height,
        },
        label,
    };
    let (cabinet_x, table_x) = (7.0 + j(0.3), 8.6 + j(0.3));
    let table_h = 0.72 + j(0.04);
    let mut objects = vec![
        // Along the south wall (y = 0): cabinets, a lamp, bins.
        cuboid([1.2 + j(0.2), 0.05, 0.0], [2.2, 0.5, 1.2 + j(0.1)], 4),
        cuboid(
            [cabinet_x - 0.5, 0.05, 0.0],
            [cabinet_x + 0.5, 0.55, 1.6],
            4,
        ),
        cylinder(3.2 + j(0.2), 0.25, 0.1, 1.6, 6),
        cylinder(5.4 + j(0.3), 0.3, 0.18, 0.5, 7),
        // Along the north wall (y = 3): sofas, a lamp, a bin.
        cuboid([3.6 + j(0.2), 2.2, 0.0], [5.6, 2.95, 0.85], 5),
        cuboid([10.0 + j(0.2), 2.25, 0.0], [11.6, 2.95, 0.8], 5),
        cylinder(9.4 + j(0.2), 2.75, 0.1, 1.7, 6),
        cylinder(1.0 + j(0.2), 2.7, 0.17, 0.45, 7),
        // A table off the middle with a mug and a book; a ball on the floor.
        cuboid([table_x - 0.5, 1.8, 0.0], [table_x + 0.5, 2.4, table_h], 3),
        Object {
            shape: Shape::Cylinder {
                centre_xy: [table_x - 0.2, 2.1],
                radius: 0.05,
                z0: table_h,
                z1: table_h + 0.11,
            },
            label: 9,
        },
        cuboid(
            [table_x + 0.1, 1.9, table_h],
            [table_x + 0.35, 2.1, table_h + 0.05],
            10,
        ),
        Object {
            shape: Shape::Sphere {
                centre: DVec3::new(6.3 + j(0.4), 1.9, 0.22),
                radius: 0.22,
            },
            label: 8,
        },
    ];
    // A globe on the tall cabinet.
    objects.push(Object {
        shape: Shape::Sphere {
            centre: DVec3::new(cabinet_x, 0.3, 1.75),
            radius: 0.15,
        },
        label: 11,
    });
    // The walk: down the middle from x = 0.8 to 11.2 and back, the camera held at chest
    // height; most frames look ahead along the walk, every third at a side wall.
    let mut cameras = Vec::with_capacity(options.frames);
    let n = options.frames.max(1);
    for f in 0..n {
        let s = f as f64 / n as f64 * 2.0;
        let (along, ahead) = if s < 1.0 { (s, 1.0) } else { (2.0 - s, -1.0) };
        let position = DVec3::new(0.8 + 10.4 * along, 1.5 + j(0.3), 1.5 + j(0.15));
        let target = if f % 3 == 2 {
            let side = if (f / 3) % 2 == 0 { 0.0 } else { 3.0 };
            DVec3::new(position.x + ahead * 0.8 + j(0.4), side, 0.8 + j(0.3))
        } else {
            position + DVec3::new(ahead * 3.0, j(0.8), -0.6 + j(0.3))
        };
        cameras.push(look_at(position, target));
    }
    Layout {
        room,
        objects,
        cameras,
    }
}
