use super::*;
use crate::CellBox;

#[test]
fn marked_cells_become_exactly_their_corners_in_morton_order() {
    // Cells scattered over brick edges and negative coordinates, some repeated.
    let cells = crate::test_util::random_lattice(3000, 7, 23, -9);
    // Marks in the map alone, and dense over a box holding some of them (the rest,
    // and the corners past it, in the map): the same corners either way.
    let map = TsdfGrid::new(DVec3::ZERO, 1.0, 3.0);
    let dense = TsdfGrid::new(DVec3::ZERO, 1.0, 3.0)
        .with_dense_marks(DVec3::new(-5.0, -9.0, 0.0), DVec3::new(9.0, 7.0, 11.0));
    assert!(dense.marks.dense().is_some());
    for mut grid in [map, dense] {
        for c in &cells {
            let key = morton(c);
            grid.marks.or_brick(key >> 6, 1 << (key & 63));
        }
        grid.marked_changed = true;
        grid.prepare();
        assert_eq!(grid.corners(), corners_of(&cells).as_slice());
    }
}

/// The corners of `cells`, sorted by Morton key.
fn corners_of(cells: &[Corner]) -> Vec<Corner> {
    sorted_unique(
        cells
            .iter()
            .flat_map(|c| {
                (0..8).map(move |d| [c[0] + (d & 1), c[1] + ((d >> 1) & 1), c[2] + ((d >> 2) & 1)])
            })
            .collect(),
    )
}

#[test]
fn brick_masks_permute_both_ways() {
    for (bit, &linear) in MORTON_TO_LINEAR.iter().enumerate() {
        assert_eq!(to_linear(1 << bit), 1 << linear);
        assert_eq!(to_morton(to_linear(1 << bit)), 1 << bit);
    }
    // Many bits at once move as each does alone.
    let mut mask = 0x9e37_79b9_7f4a_7c15u64;
    for _ in 0..1000 {
        mask = mask.rotate_left(7).wrapping_mul(0x2545_f491_4f6c_dd1d) ^ (mask >> 3);
        let by_bits = (0..64)
            .filter(|b| mask >> b & 1 == 1)
            .fold(0u64, |out, b| out | 1 << MORTON_TO_LINEAR[b]);
        assert_eq!(to_linear(mask), by_bits);
        assert_eq!(to_morton(to_linear(mask)), mask);
    }
    // Morton index 7 = low bits of x, y, z: local (1, 1, 1), linear 1 + 4 + 16.
    assert_eq!(to_linear(1 << 7), 1 << 21);
    // Morton index 16 = the high bit of y: local (0, 2, 0), linear 8.
    assert_eq!(to_linear(1 << 16), 1 << 8);
    // Morton index 8 = the high bit of x: linear 2.
    assert_eq!(to_linear(1 << 8), 1 << 2);
}

#[test]
fn corner_blocks_give_the_brute_force_set_in_morton_order() {
    // Overlapping 3^3 blocks across brick edges and negative coordinates, in no order.
    let bases: Vec<Corner> = (0..5_000)
        .map(|i: i32| [(i * 7) % 23 - 6, (i * 13) % 19 - 9, (i * 5) % 17 * 2 - 3])
        .collect();
    let mut want: Vec<Corner> = bases
        .iter()
        .flat_map(|b| (0..27).map(move |d| [b[0] + d % 3, b[1] + d / 3 % 3, b[2] + d / 9]))
        .collect();
    sort_dedup_corners(&mut want);
    assert_eq!(corner_blocks(&bases, 3), want);
    assert!(corner_blocks(&[], 3).is_empty());
}

#[test]
fn morton_keys_round_trip_and_order_without_collisions() {
    let corners: Vec<Corner> = vec![
        [0, 0, 0],
        [-3, 5, 7],
        [-1, -1, -1],
        [262_144, 1, 2],
        [5, -40, 9],
        [5, -40, 9],
    ];
    for c in &corners {
        assert_eq!(unmorton(morton(c)), *c);
    }
    let unique = sorted_unique(corners.clone());
    assert_eq!(
        unique.len(),
        5,
        "one duplicate removed, negatives kept apart"
    );
    let keys: Vec<u64> = unique.iter().map(morton).collect();
    assert!(keys.windows(2).all(|w| w[0] < w[1]));
}

#[test]
fn a_tile_marked_from_the_marked_scene_equals_the_tile_marked_from_the_views() {
    // Two views of a bumpy depth field (with holes), cells of 4 cm.
    let views = bumpy_views(&[DVec3::new(1.2, 1.7, 2.5), DVec3::new(0.4, 0.9, 2.2)]);
    let (origin, size, truncation) = (DVec3::new(-0.3, -0.2, -0.1), 0.04, 0.12);
    let limit = (DVec3::new(-1.0, -1.0, -1.0), DVec3::new(3.0, 3.0, 1.0));
    let mut scene = TsdfGrid::new(origin, size, truncation).with_region(CellBox::ALL, Some(limit));
    for (frame, depth) in &views {
        scene.allocate(frame, depth);
    }
    // Tiles that split space with sides through bricks, with the limits fusion
    // gives them.
    let (far, lo) = (1000, [13, 22, 15]);
    let tiles = [
        ([-far, -far, -far], [lo[0], far, far]),
        ([lo[0], -far, -far], [far, lo[1], far]),
        ([lo[0], lo[1], -far], [far, far, lo[2]]),
        ([lo[0], lo[1], lo[2]], [far, far, far]),
    ];
    let mut union = Vec::new();
    for (lo, hi) in tiles {
        let region = CellBox { lo, hi };
        let (box_lo, box_hi) = region.metres(origin, size);
        let tile_limit = Some((box_lo.max(limit.0), box_hi.min(limit.1)));
        let mut direct = TsdfGrid::new(origin, size, truncation).with_region(region, tile_limit);
        for (frame, depth) in &views {
            direct.allocate(frame, depth);
        }
        let mut part = TsdfGrid::new(origin, size, truncation).with_region(region, tile_limit);
        part.mark_from(&scene);
        direct.prepare();
        part.prepare();
        assert!(direct.len() > 200, "{} corners", direct.len());
        assert_eq!(part.corners(), direct.corners());
        union.extend_from_slice(part.corners());
    }
    scene.prepare();
    sort_dedup_corners(&mut union);
    assert_eq!(union, scene.corners(), "the tiles hold the scene's cells");
}

/// Views from `eyes` looking down at a bumpy depth field 2 m below (with holes).
fn bumpy_views(eyes: &[DVec3]) -> Vec<(Frame, DepthMap)> {
    eyes.iter()
        .enumerate()
        .map(|(v, &eye)| {
            let (w, h) = (64u32, 48u32);
            let data = (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as f32, (i / w) as f32);
                    if (i + v as u32).is_multiple_of(37) {
                        f32::NAN
                    } else {
                        2.0 + 0.3 * (x / 7.0 + v as f32).sin() * (y / 5.0).cos()
                    }
                })
                .collect();
            let frame = Frame::looking_down_for_tests(eye, w, h, 50.0);
            (
                frame,
                DepthMap {
                    width: w,
                    height: h,
                    data,
                },
            )
        })
        .collect()
}

#[test]
fn views_marked_and_integrated_together_give_the_bits_of_one_view_at_a_time() {
    let eyes: Vec<DVec3> = (0..7)
        .map(|i| DVec3::new(0.2 * i as f64, 1.0 + 0.1 * i as f64, 2.2 + 0.05 * i as f64))
        .collect();
    let views = bumpy_views(&eyes);
    let (origin, truncation) = (DVec3::new(-0.3, -0.2, -0.1), 0.12);
    // Three levels, some cells dense and the rest in the map.
    let levels = || -> Vec<TsdfGrid> {
        (0..3)
            .map(|l| {
                let size = 0.03 * f64::from(1 << l);
                TsdfGrid::new(origin, size, truncation * f64::from(1 << l))
                    .with_dense_marks(DVec3::new(0.0, 0.0, -1.0), DVec3::new(1.0, 2.0, 1.0))
            })
            .collect()
    };
    let mut one_at_a_time = levels();
    for level in &mut one_at_a_time {
        for (frame, depth) in &views {
            level.allocate(frame, depth);
        }
    }
    for (frame, depth) in &views {
        for level in &mut one_at_a_time {
            level.integrate(frame, depth);
        }
    }
    // Groups of unequal sizes, as fusion's last group may be.
    let mut together = levels();
    for group in views.chunks(3) {
        let marked: Vec<_> = group
            .iter()
            .map(|(f, d)| (f, d, median_depth(d).expect("valid depth")))
            .collect();
        mark_views(&mut together, &marked);
    }
    together.iter_mut().for_each(TsdfGrid::prepare);
    for group in views.chunks(3) {
        let group: Vec<_> = group.iter().map(|(f, d)| (f, d)).collect();
        integrate_views(&mut together, &group);
    }
    for (a, b) in one_at_a_time.iter().zip(&together) {
        let ((ca, pa, wa), (cb, pb, wb)) = (a.parts(), b.parts());
        assert!(ca.len() > 500, "{} corners", ca.len());
        assert_eq!(ca, cb);
        assert!(wa.iter().filter(|&&w| w >= 2.0).count() > ca.len() / 4);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(pa), bits(pb));
        assert_eq!(bits(wa), bits(wb));
    }
}
