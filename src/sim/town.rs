//! The town: sloped ground, a grid of blocks with buildings and walls, poles and trees along the
//! streets, and parked cars (which change between sessions): one block circled in three lanes.
//! Kept for the tests that need its fixed revisits (`overlapd simulate --world town`).

use super::rng::Rng;
use super::scene::{Object, Scene, Shape};

/// Block pitch (street centreline to centreline), metres.
pub const BLOCK: f64 = 60.0;
/// Blocks per side.
pub const BLOCKS: usize = 5;
/// Half the street width, from centreline to the building line.
pub const HALF_STREET: f64 = 8.0;

/// The town of `seed`; parked cars depend on `session` too.
pub fn generate(seed: u64, session: u64) -> Scene {
    let mut rng = Rng::new(seed, &[1]);
    let ground = [rng.range(-0.015, 0.015), rng.range(-0.015, 0.015), 0.0];
    let gz = |x: f64, y: f64| ground[0] * x + ground[1] * y + ground[2];
    let mut objects = Vec::new();
    let bx = |min: [f64; 2], max: [f64; 2], h: f64, i: f32| {
        let z = gz((min[0] + max[0]) / 2.0, (min[1] + max[1]) / 2.0);
        Object { shape: Shape::Box { min: [min[0], min[1], z - 1.0], max: [max[0], max[1], z + h] }, intensity: i }
    };
    for ix in 0..BLOCKS {
        for iy in 0..BLOCKS {
            let (x0, y0) = (ix as f64 * BLOCK + HALF_STREET, iy as f64 * BLOCK + HALF_STREET);
            let side = BLOCK - 2.0 * HALF_STREET;
            // buildings: split the block into a 2 x 2 lot grid, fill some lots
            for lx in 0..2 {
                for ly in 0..2 {
                    if rng.f64() < 0.2 {
                        continue;
                    }
                    let lot = side / 2.0;
                    let (ax, ay) = (x0 + lx as f64 * lot, y0 + ly as f64 * lot);
                    let inset = [rng.range(0.5, 4.0), rng.range(0.5, 4.0), rng.range(0.5, 4.0), rng.range(0.5, 4.0)];
                    let h = rng.range(5.0, 24.0);
                    objects.push(bx(
                        [ax + inset[0], ay + inset[1]],
                        [ax + lot - inset[2], ay + lot - inset[3]],
                        h,
                        0.3,
                    ));
                }
            }
            // a wall along one edge of some blocks
            if rng.f64() < 0.5 {
                let t = 0.4;
                let (a, b) = (x0 + rng.range(0.0, 8.0), x0 + side - rng.range(0.0, 8.0));
                objects.push(bx([a, y0 - 1.0], [b, y0 - 1.0 + t], rng.range(1.2, 2.5), 0.35));
            }
        }
    }
    // poles and trees along every street, on both sides
    for line in 0..=BLOCKS {
        let c = line as f64 * BLOCK;
        let mut s = -10.0;
        while s < BLOCKS as f64 * BLOCK + 10.0 {
            for side in [-1.0, 1.0] {
                for horizontal in [false, true] {
                    let off = side * (HALF_STREET - 1.0) + rng.range(-0.3, 0.3);
                    let (x, y) = if horizontal { (s, c + off) } else { (c + off, s) };
                    let near_crossing = ((if horizontal { x } else { y }) / BLOCK).fract();
                    if !(0.15..=0.85).contains(&near_crossing) {
                        continue;
                    }
                    let r = rng.f64();
                    let z = gz(x, y);
                    if r < 0.25 {
                        objects.push(Object {
                            shape: Shape::Cylinder { c: [x, y], r: 0.15, z0: z - 1.0, z1: z + 6.5 },
                            intensity: 0.6,
                        });
                    } else if r < 0.45 {
                        objects.push(Object {
                            shape: Shape::Cylinder { c: [x, y], r: 0.3, z0: z - 1.0, z1: z + 3.5 },
                            intensity: 0.2,
                        });
                        let cr = rng.range(1.5, 3.0);
                        objects
                            .push(Object { shape: Shape::Sphere { c: [x, y, z + 3.0 + cr], r: cr }, intensity: 0.25 });
                    }
                }
            }
            s += rng.range(6.0, 14.0);
        }
    }
    // parked cars: a session's own
    let mut cars = Rng::new(seed, &[2, session]);
    for line in 0..=BLOCKS {
        let c = line as f64 * BLOCK;
        for horizontal in [false, true] {
            for side in [-1.0, 1.0] {
                let mut s = cars.range(0.0, 10.0);
                while s < BLOCKS as f64 * BLOCK {
                    let frac = (s / BLOCK).fract();
                    if (0.2..=0.8).contains(&frac) && cars.f64() < 0.35 {
                        let off = side * 6.6;
                        let (l, w) = (cars.range(3.8, 4.8), cars.range(1.7, 1.9));
                        let (cx, cy) = if horizontal { (s, c + off) } else { (c + off, s) };
                        let (hx, hy) = if horizontal { (l / 2.0, w / 2.0) } else { (w / 2.0, l / 2.0) };
                        objects.push(bx([cx - hx, cy - hy], [cx + hx, cy + hy], cars.range(1.4, 1.7), 0.5));
                    }
                    s += cars.range(5.5, 9.0);
                }
            }
        }
    }
    let extent = BLOCKS as f64 * BLOCK;
    Scene::new(objects, ground, [0.0, 0.0], [extent, extent])
}
