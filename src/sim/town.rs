//! The town: sloped ground, a grid of blocks with buildings and walls, poles and trees along the
//! streets, and parked cars (which change between sessions). Objects live in a uniform 2-D grid
//! so a ray visits only the cells it crosses.

use super::rng::Rng;

/// Block pitch (street centreline to centreline), metres.
pub const BLOCK: f64 = 60.0;
/// Blocks per side.
pub const BLOCKS: usize = 5;
/// Half the street width, from centreline to the building line.
pub const HALF_STREET: f64 = 8.0;
const CELL: f64 = 4.0;

/// A solid the LiDAR can hit.
#[derive(Clone, Copy, Debug)]
pub enum Shape {
    /// Axis-aligned box.
    Box {
        min: [f64; 3],
        max: [f64; 3],
    },
    /// Vertical cylinder.
    Cylinder {
        c: [f64; 2],
        r: f64,
        z0: f64,
        z1: f64,
    },
    Sphere {
        c: [f64; 3],
        r: f64,
    },
}

/// A shape and the intensity it returns.
#[derive(Clone, Copy, Debug)]
pub struct Object {
    pub shape: Shape,
    pub intensity: f32,
}

impl Object {
    fn xy_bounds(&self) -> ([f64; 2], [f64; 2]) {
        match self.shape {
            Shape::Box { min, max } => ([min[0], min[1]], [max[0], max[1]]),
            Shape::Cylinder { c, r, .. } => ([c[0] - r, c[1] - r], [c[0] + r, c[1] + r]),
            Shape::Sphere { c, r } => ([c[0] - r, c[1] - r], [c[0] + r, c[1] + r]),
        }
    }

    fn top(&self) -> f64 {
        match self.shape {
            Shape::Box { max, .. } => max[2],
            Shape::Cylinder { z1, .. } => z1,
            Shape::Sphere { c, r } => c[2] + r,
        }
    }

    /// Smallest `t > eps` with `o + t d` on the surface.
    #[inline]
    pub fn hit(&self, o: [f64; 3], d: [f64; 3]) -> Option<f64> {
        const EPS: f64 = 1e-6;
        match self.shape {
            Shape::Box { min, max } => {
                let (mut t0, mut t1) = (EPS, f64::INFINITY);
                for a in 0..3 {
                    let inv = 1.0 / d[a];
                    let (mut ta, mut tb) = ((min[a] - o[a]) * inv, (max[a] - o[a]) * inv);
                    if ta > tb {
                        std::mem::swap(&mut ta, &mut tb);
                    }
                    t0 = t0.max(ta);
                    t1 = t1.min(tb);
                    if t0 > t1 {
                        return None;
                    }
                }
                Some(t0)
            }
            Shape::Cylinder { c, r, z0, z1 } => {
                let (ox, oy) = (o[0] - c[0], o[1] - c[1]);
                let a = d[0] * d[0] + d[1] * d[1];
                if a < 1e-12 {
                    return None;
                }
                let b = ox * d[0] + oy * d[1];
                let cc = ox * ox + oy * oy - r * r;
                let disc = b * b - a * cc;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                let z = o[2] + t * d[2];
                (t > EPS && z >= z0 && z <= z1).then_some(t)
            }
            Shape::Sphere { c, r } => {
                let oc = [o[0] - c[0], o[1] - c[1], o[2] - c[2]];
                let b = oc[0] * d[0] + oc[1] * d[1] + oc[2] * d[2];
                let cc = oc[0] * oc[0] + oc[1] * oc[1] + oc[2] * oc[2] - r * r;
                let disc = b * b - cc;
                if disc < 0.0 {
                    return None;
                }
                let t = -b - disc.sqrt();
                (t > EPS).then_some(t)
            }
        }
    }
}

/// The static town plus one session's parked cars, indexed by a 2-D grid.
pub struct Town {
    pub objects: Vec<Object>,
    /// Ground plane `z = g[0] x + g[1] y + g[2]`.
    pub ground: [f64; 3],
    origin: [f64; 2],
    dims: [usize; 2],
    cells: Vec<Vec<u32>>,
    /// Highest point of any object.
    pub max_top: f64,
}

impl Town {
    /// Height of the ground at (x, y).
    pub fn ground_z(&self, x: f64, y: f64) -> f64 {
        self.ground[0] * x + self.ground[1] * y + self.ground[2]
    }

    /// The town of `seed`; parked cars depend on `session` too.
    pub fn generate(seed: u64, session: u64) -> Town {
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
                        let inset =
                            [rng.range(0.5, 4.0), rng.range(0.5, 4.0), rng.range(0.5, 4.0), rng.range(0.5, 4.0)];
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
                            objects.push(Object {
                                shape: Shape::Sphere { c: [x, y, z + 3.0 + cr], r: cr },
                                intensity: 0.25,
                            });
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
        Town::index(objects, ground)
    }

    fn index(objects: Vec<Object>, ground: [f64; 3]) -> Town {
        let origin = [-40.0, -40.0];
        let extent = BLOCKS as f64 * BLOCK + 80.0;
        let n = (extent / CELL).ceil() as usize;
        let mut cells = vec![Vec::new(); n * n];
        let mut max_top = 0f64;
        for (i, o) in objects.iter().enumerate() {
            let (lo, hi) = o.xy_bounds();
            max_top = max_top.max(o.top());
            let c0 = [
                ((lo[0] - origin[0]) / CELL).floor().max(0.0) as usize,
                ((lo[1] - origin[1]) / CELL).floor().max(0.0) as usize,
            ];
            let c1 = [
                (((hi[0] - origin[0]) / CELL).floor() as usize).min(n - 1),
                (((hi[1] - origin[1]) / CELL).floor() as usize).min(n - 1),
            ];
            for cy in c0[1]..=c1[1] {
                for cx in c0[0]..=c1[0] {
                    cells[cy * n + cx].push(i as u32);
                }
            }
        }
        Town { objects, ground, origin, dims: [n, n], cells, max_top }
    }

    /// The nearest hit along `o + t d` (`d` unit) up to `max_t`: distance and intensity.
    pub fn cast(&self, o: [f64; 3], d: [f64; 3], max_t: f64) -> Option<(f64, f32)> {
        let mut best: Option<(f64, f32)> = None;
        let denom = d[2] - self.ground[0] * d[0] - self.ground[1] * d[1];
        if denom.abs() > 1e-12 {
            let t = (self.ground_z(o[0], o[1]) - o[2]) / denom;
            if t > 0.0 && t < max_t {
                best = Some((t, 0.15));
            }
        }
        // 2-D DDA over the grid cells the ray crosses
        let (n0, n1) = (self.dims[0] as i64, self.dims[1] as i64);
        let p = [(o[0] - self.origin[0]) / CELL, (o[1] - self.origin[1]) / CELL];
        let mut cell = [p[0].floor() as i64, p[1].floor() as i64];
        let step = [if d[0] >= 0.0 { 1 } else { -1 }, if d[1] >= 0.0 { 1 } else { -1 }];
        let inv = [
            if d[0].abs() > 1e-12 { CELL / d[0].abs() } else { f64::INFINITY },
            if d[1].abs() > 1e-12 { CELL / d[1].abs() } else { f64::INFINITY },
        ];
        let mut next = [0.0; 2];
        for a in 0..2 {
            let frac = p[a] - p[a].floor();
            next[a] = if d[a] >= 0.0 { (1.0 - frac) * inv[a] } else { frac * inv[a] };
        }
        let mut t_enter = 0.0;
        loop {
            let limit = best.map_or(max_t, |b| b.0);
            if t_enter > limit {
                break;
            }
            if d[2] > 0.0 && o[2] + t_enter * d[2] > self.max_top {
                break;
            }
            if cell[0] >= 0 && cell[1] >= 0 && cell[0] < n0 && cell[1] < n1 {
                for &i in &self.cells[(cell[1] * n0 + cell[0]) as usize] {
                    let obj = &self.objects[i as usize];
                    if let Some(t) = obj.hit(o, d) {
                        if t < best.map_or(max_t, |b| b.0) {
                            best = Some((t, obj.intensity));
                        }
                    }
                }
            } else if (cell[0] < 0 && step[0] < 0)
                || (cell[1] < 0 && step[1] < 0)
                || (cell[0] >= n0 && step[0] > 0)
                || (cell[1] >= n1 && step[1] > 0)
            {
                break; // leaving the grid for good
            }
            let a = if next[0] < next[1] { 0 } else { 1 };
            t_enter = next[a];
            next[a] += inv[a];
            cell[a] += step[a];
        }
        best
    }
}
