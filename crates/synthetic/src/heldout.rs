//! The held-out scenes: the room cluttered with small and thin things
//! ([`crate::Geometry::Cluttered`]) and a flat of three rooms
//! ([`crate::Geometry::MultiRoom`]). Both draw their placements from the seed far more
//! freely than the room does, so seeds are different layouts, not jitter of one.

use glam::{DMat4, DVec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::shapes::{Object, Room, Shape};
use crate::{Layout, SyntheticOptions, cuboid, look_at, room_layout};

// Labels of the small-object catalogue (after the room's twelve in ALL_CLASS_NAMES).
const WALL: u32 = 1;
const TABLE: u32 = 3;
const CABINET: u32 = 4;
const SOFA: u32 = 5;
const LAMP: u32 = 6;
const BIN: u32 = 7;
const BALL: u32 = 8;
const MUG: u32 = 9;
const BOOK: u32 = 10;
const GLOBE: u32 = 11;
const CHAIR: u32 = 12;
const PLANT: u32 = 13;
const BOTTLE: u32 = 14;
const MONITOR: u32 = 15;
const RAILING: u32 = 16;
const TOILET: u32 = 17;
const SINK: u32 = 18;

fn cylinder(x: f64, y: f64, radius: f64, z0: f64, z1: f64, label: u32) -> Object {
    Object {
        shape: Shape::Cylinder {
            centre_xy: [x, y],
            radius,
            z0,
            z1,
        },
        label,
    }
}

fn sphere(centre: DVec3, radius: f64, label: u32) -> Object {
    Object {
        shape: Shape::Sphere { centre, radius },
        label,
    }
}

/// A chair at `(x, y)`: four legs 2 cm thick, a seat, and a back on the side facing
/// away from `facing` (a unit axis direction, +-x or +-y).
fn chair(x: f64, y: f64, facing: [f64; 2], out: &mut Vec<Object>) {
    let (half, seat) = (0.22, 0.44);
    for (dx, dy) in [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
        out.push(cylinder(
            x + dx * (half - 0.03),
            y + dy * (half - 0.03),
            0.018,
            0.0,
            seat,
            CHAIR,
        ));
    }
    out.push(cuboid(
        [x - half, y - half, seat],
        [x + half, y + half, seat + 0.04],
        CHAIR,
    ));
    let (bx, by) = (x - facing[0] * (half - 0.02), y - facing[1] * (half - 0.02));
    let (ex, ey) = if facing[0] != 0.0 {
        (0.02, half)
    } else {
        (half, 0.02)
    };
    out.push(cuboid(
        [bx - ex, by - ey, seat + 0.04],
        [bx + ex, by + ey, seat + 0.5],
        CHAIR,
    ));
}

/// A railing along x from `x0` to `x1` at `y`: balusters 3 cm thick every 12 cm under
/// a top rail, 0.9 m high (thin things in front of whatever is behind them).
fn railing_x(x0: f64, x1: f64, y: f64, out: &mut Vec<Object>) {
    let n = ((x1 - x0) / 0.12).floor() as usize;
    for i in 0..=n {
        out.push(cylinder(x0 + i as f64 * 0.12, y, 0.015, 0.0, 0.86, RAILING));
    }
    out.push(cuboid(
        [x0 - 0.03, y - 0.03, 0.86],
        [x1 + 0.03, y + 0.03, 0.92],
        RAILING,
    ));
}

/// A railing along y (see [`railing_x`]).
fn railing_y(y0: f64, y1: f64, x: f64, out: &mut Vec<Object>) {
    let n = ((y1 - y0) / 0.12).floor() as usize;
    for i in 0..=n {
        out.push(cylinder(x, y0 + i as f64 * 0.12, 0.015, 0.0, 0.86, RAILING));
    }
    out.push(cuboid(
        [x - 0.03, y0 - 0.03, 0.86],
        [x + 0.03, y1 + 0.03, 0.92],
        RAILING,
    ));
}

/// A toilet with its tank against a wall at `(x, y)`; `into` is the unit direction away
/// from the wall (+-x or +-y).
fn toilet(x: f64, y: f64, into: [f64; 2], out: &mut Vec<Object>) {
    let along = [into[1].abs(), into[0].abs()];
    let at = |d_into: f64, d_along: f64| {
        [
            x + into[0] * d_into + along[0] * d_along,
            y + into[1] * d_into + along[1] * d_along,
        ]
    };
    let span = |a: [f64; 2], b: [f64; 2], z0: f64, z1: f64| {
        cuboid(
            [a[0].min(b[0]), a[1].min(b[1]), z0],
            [a[0].max(b[0]), a[1].max(b[1]), z1],
            TOILET,
        )
    };
    out.push(span(at(0.02, -0.22), at(0.22, 0.22), 0.0, 0.78));
    out.push(span(at(0.22, -0.19), at(0.62, 0.19), 0.0, 0.42));
}

/// A pedestal sink against a wall at `(x, y)` (see [`toilet`]).
fn sink(x: f64, y: f64, into: [f64; 2], out: &mut Vec<Object>) {
    let (px, py) = (x + into[0] * 0.22, y + into[1] * 0.22);
    out.push(cylinder(px, py, 0.07, 0.0, 0.8, SINK));
    let along = [into[1].abs(), into[0].abs()];
    let (hx, hy) = (
        0.27 * along[0] + 0.22 * into[0].abs(),
        0.27 * along[1] + 0.22 * into[1].abs(),
    );
    out.push(cuboid(
        [px - hx, py - hy, 0.8],
        [px + hx, py + hy, 0.92],
        SINK,
    ));
}

fn plant(x: f64, y: f64, out: &mut Vec<Object>) {
    out.push(cylinder(x, y, 0.14, 0.0, 0.32, PLANT));
    out.push(sphere(DVec3::new(x, y, 0.58), 0.26, PLANT));
}

/// A table with a monitor, a bottle, a mug or a book on it, as `rng` decides.
fn table_with_things(
    centre: [f64; 2],
    half: [f64; 2],
    rng: &mut ChaCha8Rng,
    out: &mut Vec<Object>,
) -> f64 {
    let h = rng.random_range(0.7..0.78);
    let [x, y] = centre;
    out.push(cuboid(
        [x - half[0], y - half[1], 0.0],
        [x + half[0], y + half[1], h],
        TABLE,
    ));
    let spot = |r: &mut ChaCha8Rng| {
        [
            x + r.random_range(-0.7..0.7) * (half[0] - 0.12),
            y + r.random_range(-0.7..0.7) * (half[1] - 0.12),
        ]
    };
    if rng.random::<f64>() < 0.7 {
        let [mx, my] = spot(rng);
        out.push(cylinder(mx, my, 0.025, h, h + 0.08, MONITOR));
        out.push(cuboid(
            [mx - 0.26, my - 0.02, h + 0.08],
            [mx + 0.26, my + 0.02, h + 0.4],
            MONITOR,
        ));
    }
    for _ in 0..rng.random_range(1..3) {
        let [bx, by] = spot(rng);
        out.push(cylinder(bx, by, 0.035, h, h + 0.25, BOTTLE));
    }
    if rng.random::<f64>() < 0.6 {
        let [mx, my] = spot(rng);
        out.push(cylinder(mx, my, 0.045, h, h + 0.1, MUG));
    }
    if rng.random::<f64>() < 0.5 {
        let [bx, by] = spot(rng);
        out.push(cuboid(
            [bx - 0.12, by - 0.09, h],
            [bx + 0.12, by + 0.09, h + 0.05],
            BOOK,
        ));
    }
    h
}

/// Chairs around a table, on the sides `rng` picks (facing the table).
fn chairs_around(centre: [f64; 2], half: [f64; 2], rng: &mut ChaCha8Rng, out: &mut Vec<Object>) {
    let sides = [
        ([-1.0, 0.0], [centre[0] - half[0] - 0.3, centre[1]]),
        ([1.0, 0.0], [centre[0] + half[0] + 0.3, centre[1]]),
        ([0.0, -1.0], [centre[0], centre[1] - half[1] - 0.3]),
        ([0.0, 1.0], [centre[0], centre[1] + half[1] + 0.3]),
    ];
    for (away, at) in sides {
        if rng.random::<f64>() < 0.65 {
            // The chair faces the table: its back is on the far side.
            chair(at[0], at[1], [-away[0], -away[1]], out);
        }
    }
}

/// The room, then small and thin things where the seed puts them: chairs around the
/// table, things on it, a plant, a railing before a wall, a toilet and a sink.
pub(crate) fn cluttered_layout(options: &SyntheticOptions) -> Layout {
    let mut layout = room_layout(options);
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed ^ 0x000c_1077_e2ed);
    let Shape::Cuboid { min, max } = layout.objects[0].shape else {
        unreachable!("the room's first object is its table")
    };
    let centre = [(min.x + max.x) / 2.0, (min.y + max.y) / 2.0];
    let half = [(max.x - min.x) / 2.0, (max.y - min.y) / 2.0];
    let objects = &mut layout.objects;
    chairs_around(centre, half, &mut rng, objects);
    for _ in 0..rng.random_range(1..3) {
        let (x, y) = (
            centre[0] + rng.random_range(-0.8..0.8) * half[0],
            centre[1] + rng.random_range(-0.8..0.8) * half[1],
        );
        objects.push(cylinder(x, y, 0.035, max.z, max.z + 0.25, BOTTLE));
    }
    // The monitor stands on the table's far half from the book.
    let mx = centre[0] - half[0] * rng.random_range(0.2..0.6);
    objects.push(cuboid(
        [mx - 0.24, centre[1] - 0.2, max.z + 0.06],
        [mx + 0.24, centre[1] - 0.16, max.z + 0.38],
        MONITOR,
    ));
    objects.push(cylinder(
        mx,
        centre[1] - 0.18,
        0.025,
        max.z,
        max.z + 0.06,
        MONITOR,
    ));
    // Corners and walls: the room keeps the cabinet (x = 0), sofa (y = 5) and lamp
    // (x = 6, y < 1); the rest goes where they are not.
    let corner = if rng.random::<bool>() { 0.35 } else { 5.65 };
    plant(corner, 0.35, objects);
    let rail_x0 = rng.random_range(1.0..2.4);
    railing_x(rail_x0, rail_x0 + rng.random_range(1.2..1.8), 0.3, objects);
    let bathroom_y = rng.random_range(1.6..3.4);
    toilet(6.0, bathroom_y, [-1.0, 0.0], objects);
    sink(
        6.0,
        bathroom_y + rng.random_range(0.8..1.1),
        [-1.0, 0.0],
        objects,
    );
    layout
}

/// One room of the flat: its floor rectangle.
#[derive(Clone, Copy, Debug)]
struct Rect {
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
}

impl Rect {
    fn centre(&self) -> [f64; 2] {
        [(self.x0 + self.x1) / 2.0, (self.y0 + self.y1) / 2.0]
    }
    fn size(&self) -> [f64; 2] {
        [self.x1 - self.x0, self.y1 - self.y0]
    }
}

const WALL_HALF: f64 = 0.06;
const DOOR_WIDTH: f64 = 0.9;
const DOOR_HEIGHT: f64 = 2.05;

/// An interior wall along y at `x` from `y0` to `y1` with a doorway centred at `door`.
fn wall_along_y(x: f64, y0: f64, y1: f64, door: f64, height: f64, out: &mut Vec<Object>) {
    let (d0, d1) = (door - DOOR_WIDTH / 2.0, door + DOOR_WIDTH / 2.0);
    out.push(cuboid(
        [x - WALL_HALF, y0, 0.0],
        [x + WALL_HALF, d0, height],
        WALL,
    ));
    out.push(cuboid(
        [x - WALL_HALF, d1, 0.0],
        [x + WALL_HALF, y1, height],
        WALL,
    ));
    out.push(cuboid(
        [x - WALL_HALF, d0, DOOR_HEIGHT],
        [x + WALL_HALF, d1, height],
        WALL,
    ));
}

/// An interior wall along x at `y` (see [`wall_along_y`]).
fn wall_along_x(y: f64, x0: f64, x1: f64, door: f64, height: f64, out: &mut Vec<Object>) {
    let (d0, d1) = (door - DOOR_WIDTH / 2.0, door + DOOR_WIDTH / 2.0);
    out.push(cuboid(
        [x0, y - WALL_HALF, 0.0],
        [d0, y + WALL_HALF, height],
        WALL,
    ));
    out.push(cuboid(
        [d1, y - WALL_HALF, 0.0],
        [x1, y + WALL_HALF, height],
        WALL,
    ));
    out.push(cuboid(
        [d0, y - WALL_HALF, DOOR_HEIGHT],
        [d1, y + WALL_HALF, height],
        WALL,
    ));
}

/// Furnishes one room: a table group in the middle or not, and pieces against its walls
/// drawn from the catalogue. `bathroom` puts a toilet and a sink in it.
fn furnish(room: Rect, bathroom: bool, rng: &mut ChaCha8Rng, out: &mut Vec<Object>) {
    let [cx, cy] = room.centre();
    let [w, d] = room.size();
    let inner = 0.08 + WALL_HALF;
    if bathroom {
        let x = room.x0 + inner + rng.random_range(0.3..(w * 0.5).max(0.4));
        toilet(x, room.y0 + inner, [0.0, 1.0], out);
        sink(
            x + rng.random_range(0.8..1.1),
            room.y0 + inner,
            [0.0, 1.0],
            out,
        );
        plant(room.x1 - 0.45, room.y1 - 0.45, out);
        out.push(cylinder(room.x1 - 0.35, room.y0 + 0.4, 0.15, 0.0, 0.4, BIN));
        return;
    }
    if rng.random::<f64>() < 0.8 {
        let centre = [
            cx + rng.random_range(-0.3..0.3),
            cy + rng.random_range(-0.3..0.3),
        ];
        let half = [rng.random_range(0.45..0.7), rng.random_range(0.35..0.5)];
        table_with_things(centre, half, rng, out);
        chairs_around(centre, half, rng, out);
    }
    // One piece against each wall, in a random order of the catalogue.
    let mut pieces = [0u32, 1, 2, 3, 4, 5];
    for i in (1..pieces.len()).rev() {
        pieces.swap(i, rng.random_range(0..=i));
    }
    for (wall, piece) in pieces.iter().take(4).enumerate() {
        // Where along the wall, and the point just inside it.
        let t = rng.random_range(0.25..0.75);
        let (x, y, into) = match wall {
            0 => (room.x0 + t * w, room.y0 + inner, [0.0, 1.0]),
            1 => (room.x0 + t * w, room.y1 - inner, [0.0, -1.0]),
            2 => (room.x0 + inner, room.y0 + t * d, [1.0, 0.0]),
            _ => (room.x1 - inner, room.y0 + t * d, [-1.0, 0.0]),
        };
        let along_x = into[0] == 0.0;
        let extent = |long: f64, deep: f64| {
            let (hx, hy) = if along_x {
                (long / 2.0, deep / 2.0)
            } else {
                (deep / 2.0, long / 2.0)
            };
            let (mx, my) = (x + into[0] * deep / 2.0, y + into[1] * deep / 2.0);
            ([mx - hx, my - hy], [mx + hx, my + hy])
        };
        match piece {
            0 => {
                let (a, b) = extent(1.8, 0.8);
                out.push(cuboid([a[0], a[1], 0.0], [b[0], b[1], 0.85], SOFA));
            }
            1 => {
                let (a, b) = extent(0.9, 0.5);
                let h = rng.random_range(1.2..1.9);
                out.push(cuboid([a[0], a[1], 0.0], [b[0], b[1], h], CABINET));
                let top = DVec3::new((a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0, h);
                if rng.random::<bool>() {
                    out.push(sphere(top + DVec3::new(0.0, 0.0, 0.15), 0.15, GLOBE));
                } else {
                    out.push(cylinder(top.x, top.y, 0.035, h, h + 0.25, BOTTLE));
                }
            }
            2 => {
                let (px, py) = (x + into[0] * 0.25, y + into[1] * 0.25);
                out.push(cylinder(px, py, 0.1, 0.0, 1.6, LAMP));
                out.push(cylinder(
                    px + 0.5 * into[1],
                    py + 0.5 * into[0],
                    0.16,
                    0.0,
                    0.45,
                    BIN,
                ));
            }
            3 => plant(x + into[0] * 0.35, y + into[1] * 0.35, out),
            4 => {
                // A railing 0.35 m before the wall, as long as half of it.
                let (off_x, off_y) = (x + into[0] * 0.35, y + into[1] * 0.35);
                let half = 0.25 * if along_x { w } else { d };
                if along_x {
                    railing_x(off_x - half, off_x + half, off_y, out);
                } else {
                    railing_y(off_y - half, off_y + half, off_x, out);
                }
            }
            _ => {
                let (bx, by) = (x + into[0] * 0.4, y + into[1] * 0.4);
                out.push(sphere(DVec3::new(bx, by, 0.2), 0.2, BALL));
            }
        }
    }
}

/// A ring of cameras in `room`: two of every three look across it at a point near its
/// middle, the third outwards at the wall behind the ring.
fn room_ring(room: Rect, frames: usize, rng: &mut ChaCha8Rng, out: &mut Vec<DMat4>) {
    let [cx, cy] = room.centre();
    let [w, d] = room.size();
    let phase = rng.random_range(0.0..std::f64::consts::TAU);
    for f in 0..frames {
        let angle = phase + f as f64 / frames.max(1) as f64 * std::f64::consts::TAU;
        let radial = DVec3::new(angle.cos(), angle.sin(), 0.0);
        let eye = DVec3::new(
            cx + 0.3 * w * radial.x,
            cy + 0.3 * d * radial.y,
            rng.random_range(1.2..1.9),
        );
        let target = if f % 3 == 2 {
            eye + radial * 2.0 + DVec3::new(0.0, 0.0, rng.random_range(-1.0..-0.4))
        } else {
            DVec3::new(
                cx + rng.random_range(-0.4..0.4) * w,
                cy + rng.random_range(-0.4..0.4) * d,
                rng.random_range(0.2..1.0),
            )
        };
        out.push(look_at(eye, target));
    }
}

/// Three rooms in a 9 x 7 m flat: a living room across the west, a room and a bathroom
/// in the east, split by interior walls with doorways at places the seed draws.
pub(crate) fn multiroom_layout(options: &SyntheticOptions) -> Layout {
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed ^ 0x030f_f1a7);
    let size = DVec3::new(9.0, 7.0, 2.7);
    let room = Room {
        size,
        floor_label: 0,
        wall_label: WALL,
        ceiling_label: 2,
    };
    let split_x = rng.random_range(4.2..5.2);
    let split_y = rng.random_range(2.8..3.6);
    let mut objects = Vec::new();
    let door_west = rng.random_range(0.9..split_y - 0.9);
    let door_east = rng.random_range(split_y + 0.9..size.y - 0.9);
    // The west wall of the east rooms has a door into each; the wall between them one.
    wall_along_y(split_x, 0.0, split_y, door_west, size.z, &mut objects);
    wall_along_y(split_x, split_y, size.y, door_east, size.z, &mut objects);
    let door_between = rng.random_range(split_x + 1.0..size.x - 1.0);
    wall_along_x(split_y, split_x, size.x, door_between, size.z, &mut objects);
    let rooms = [
        Rect {
            x0: 0.0,
            y0: 0.0,
            x1: split_x,
            y1: size.y,
        },
        Rect {
            x0: split_x,
            y0: split_y,
            x1: size.x,
            y1: size.y,
        },
        Rect {
            x0: split_x,
            y0: 0.0,
            x1: size.x,
            y1: split_y,
        },
    ];
    for (r, room) in rooms.iter().enumerate() {
        furnish(*room, r == 2, &mut rng, &mut objects);
    }
    // Frames by floor area, at least a few per room.
    let areas: Vec<f64> = rooms.iter().map(|r| r.size()[0] * r.size()[1]).collect();
    let total: f64 = areas.iter().sum();
    let mut cameras = Vec::with_capacity(options.frames);
    for (r, room) in rooms.iter().enumerate() {
        let n = if r + 1 == rooms.len() {
            options.frames.saturating_sub(cameras.len())
        } else {
            ((options.frames as f64 * areas[r] / total).round() as usize).max(3)
        };
        room_ring(*room, n, &mut rng, &mut cameras);
    }
    Layout {
        room,
        objects,
        cameras,
    }
}

#[cfg(test)]
mod tests {
    use crate::{ALL_CLASS_NAMES, Geometry, SyntheticOptions, layout, render};

    fn seen_classes(geometry: Geometry, seed: u64, frames: usize) -> Vec<usize> {
        let options = SyntheticOptions {
            seed,
            frames,
            width: 96,
            height: 72,
            focal: 75.0,
            geometry,
            ..Default::default()
        };
        let layout = layout(&options);
        assert_eq!(layout.cameras.len(), frames);
        let mut seen = vec![0usize; ALL_CLASS_NAMES.len()];
        for cam in &layout.cameras {
            let eye = cam.w_axis.truncate();
            assert!(
                eye.cmpgt(glam::DVec3::ZERO).all() && eye.cmplt(layout.room.size).all(),
                "{eye}"
            );
            // No camera stands inside furniture: its view is not one surface up close.
            let view = render(&layout, cam, &options);
            let near = view.depth.iter().filter(|d| **d < 0.15).count();
            assert!(near < view.depth.len() / 4, "camera at {eye} is boxed in");
            for &l in &view.labels {
                if let Some(s) = seen.get_mut(l as usize) {
                    *s += 1;
                }
            }
        }
        seen
    }

    #[test]
    fn the_cluttered_room_shows_every_small_thing_and_seeds_move_them() {
        for seed in [1, 2] {
            let seen = seen_classes(Geometry::Cluttered, seed, 32);
            for class in [12, 13, 14, 15, 16, 17, 18] {
                assert!(seen[class] > 0, "{} unseen", ALL_CLASS_NAMES[class]);
            }
        }
        let at = |seed| {
            let l = layout(&SyntheticOptions {
                seed,
                geometry: Geometry::Cluttered,
                ..Default::default()
            });
            format!("{:?}", l.objects.last().unwrap().shape)
        };
        assert_ne!(at(1), at(2));
    }

    #[test]
    fn the_flat_has_three_rooms_whose_cameras_see_walls_and_furniture() {
        for seed in [1, 2, 3] {
            let seen = seen_classes(Geometry::MultiRoom, seed, 48);
            let classes = seen.iter().filter(|&&n| n > 0).count();
            assert!(classes >= 12, "seed {seed}: only {classes} classes seen");
            assert!(seen[super::TOILET as usize] > 0 && seen[super::SINK as usize] > 0);
        }
    }
}
