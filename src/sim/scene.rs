//! What the LiDAR sees: solids (boxes, rotated boxes, cylinders, spheres) over a sloped ground
//! plane, indexed by a uniform 2-D grid so a ray visits only the cells it crosses. The town and
//! the city generators build one; a few moving objects per frame are passed beside it.

const CELL: f64 = 4.0;

/// A solid the LiDAR can hit.
#[derive(Clone, Copy, Debug)]
pub enum Shape {
    /// Axis-aligned box.
    Box {
        min: [f64; 3],
        max: [f64; 3],
    },
    /// A box rotated by `yaw` about the vertical axis: centre, half extents, (cos, sin) of yaw.
    OBox {
        c: [f64; 3],
        h: [f64; 3],
        cs: [f64; 2],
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

/// A ray `o + t d` and its inverse direction (`1 / d`, per axis: what every box test divides by).
#[derive(Clone, Copy, Debug)]
pub struct Ray {
    pub o: [f64; 3],
    pub d: [f64; 3],
    pub inv: [f64; 3],
}

impl Ray {
    pub fn new(o: [f64; 3], d: [f64; 3]) -> Ray {
        Ray { o, d, inv: [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]] }
    }
}

/// Which objects the current ray has been tested against already (an object spans the grid
/// cells its footprint covers, and a ray crosses many of them): one stamp per object, the ray's
/// number, so no object is tested twice by one ray. Its nearest hit is the same either way.
pub struct Visited {
    stamps: Vec<u32>,
    ray: u32,
}

impl Visited {
    /// For the objects of `scene`.
    pub fn new(scene: &Scene) -> Visited {
        Visited { stamps: vec![0; scene.objects.len()], ray: 0 }
    }

    /// Starts a new ray.
    fn next_ray(&mut self) {
        self.ray = self.ray.wrapping_add(1);
        if self.ray == 0 {
            // after 2^32 rays: forget every stamp rather than take an old one for this ray's
            self.stamps.fill(0);
            self.ray = 1;
        }
    }

    /// True the first time object `i` is asked about for this ray.
    #[inline]
    fn first(&mut self, i: u32) -> bool {
        let s = &mut self.stamps[i as usize];
        let first = *s != self.ray;
        *s = self.ray;
        first
    }
}

/// A shape and the intensity it returns.
#[derive(Clone, Copy, Debug)]
pub struct Object {
    pub shape: Shape,
    pub intensity: f32,
}

impl Object {
    pub fn xy_bounds(&self) -> ([f64; 2], [f64; 2]) {
        match self.shape {
            Shape::Box { min, max } => ([min[0], min[1]], [max[0], max[1]]),
            Shape::OBox { c, h, cs } => {
                let ex = h[0] * cs[0].abs() + h[1] * cs[1].abs();
                let ey = h[0] * cs[1].abs() + h[1] * cs[0].abs();
                ([c[0] - ex, c[1] - ey], [c[0] + ex, c[1] + ey])
            }
            Shape::Cylinder { c, r, .. } => ([c[0] - r, c[1] - r], [c[0] + r, c[1] + r]),
            Shape::Sphere { c, r } => ([c[0] - r, c[1] - r], [c[0] + r, c[1] + r]),
        }
    }

    pub fn top(&self) -> f64 {
        match self.shape {
            Shape::Box { max, .. } => max[2],
            Shape::OBox { c, h, .. } => c[2] + h[2],
            Shape::Cylinder { z1, .. } => z1,
            Shape::Sphere { c, r } => c[2] + r,
        }
    }

    /// Smallest `t > eps` with `ray.o + t ray.d` on the surface.
    #[inline]
    pub fn hit(&self, ray: &Ray) -> Option<f64> {
        const EPS: f64 = 1e-6;
        let (o, d) = (ray.o, ray.d);
        match self.shape {
            Shape::Box { min, max } => {
                let (mut t0, mut t1) = (EPS, f64::INFINITY);
                for a in 0..3 {
                    let inv = ray.inv[a];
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
            Shape::OBox { c, h, cs } => {
                // the ray in the box's frame: rotate by -yaw about the centre
                let (dx, dy) = (o[0] - c[0], o[1] - c[1]);
                let lo = [cs[0] * dx + cs[1] * dy, -cs[1] * dx + cs[0] * dy, o[2] - c[2]];
                let ld = [cs[0] * d[0] + cs[1] * d[1], -cs[1] * d[0] + cs[0] * d[1], d[2]];
                // the vertical component (and so its inverse) is the ray's own
                let local = Ray { o: lo, d: ld, inv: [1.0 / ld[0], 1.0 / ld[1], ray.inv[2]] };
                Object { shape: Shape::Box { min: [-h[0], -h[1], -h[2]], max: h }, intensity: self.intensity }
                    .hit(&local)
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

/// Static solids over a ground plane, indexed by a 2-D grid.
pub struct Scene {
    pub objects: Vec<Object>,
    /// Ground plane `z = g[0] x + g[1] y + g[2]`.
    pub ground: [f64; 3],
    origin: [f64; 2],
    dims: [usize; 2],
    cells: Vec<Vec<u32>>,
    /// Highest point of any object.
    pub max_top: f64,
}

impl Scene {
    /// Height of the ground at (x, y).
    pub fn ground_z(&self, x: f64, y: f64) -> f64 {
        self.ground[0] * x + self.ground[1] * y + self.ground[2]
    }

    /// Indexes `objects` over the rectangle from `lo` to `hi` (plus a margin).
    pub fn new(objects: Vec<Object>, ground: [f64; 3], lo: [f64; 2], hi: [f64; 2]) -> Scene {
        let origin = [lo[0] - 40.0, lo[1] - 40.0];
        let dims = [((hi[0] - lo[0] + 80.0) / CELL).ceil() as usize, ((hi[1] - lo[1] + 80.0) / CELL).ceil() as usize];
        let (nx, ny) = (dims[0], dims[1]);
        let mut cells = vec![Vec::new(); nx * ny];
        let mut max_top = 0f64;
        for (i, o) in objects.iter().enumerate() {
            let (lo, hi) = o.xy_bounds();
            max_top = max_top.max(o.top());
            let cell = |v: f64, a: usize, n: usize| (((v - origin[a]) / CELL).floor().max(0.0) as usize).min(n - 1);
            for cy in cell(lo[1], 1, ny)..=cell(hi[1], 1, ny) {
                for cx in cell(lo[0], 0, nx)..=cell(hi[0], 0, nx) {
                    cells[cy * nx + cx].push(i as u32);
                }
            }
        }
        Scene { objects, ground, origin, dims, cells, max_top }
    }

    /// The nearest hit along `o + t d` (`d` unit) up to `max_t`: distance and intensity;
    /// `moving` are tested by every ray (a few per frame, not indexed).
    /// `visited` is one made for this scene ([`Visited::new`]), reused from ray to ray.
    pub fn cast(
        &self,
        o: [f64; 3],
        d: [f64; 3],
        max_t: f64,
        moving: &[Object],
        visited: &mut Visited,
    ) -> Option<(f64, f32)> {
        assert_eq!(visited.stamps.len(), self.objects.len(), "Scene::cast: a Visited made for another scene");
        visited.next_ray();
        let ray = Ray::new(o, d);
        let mut best: Option<(f64, f32)> = None;
        for obj in moving {
            if let Some(t) = obj.hit(&ray) {
                if t < best.map_or(max_t, |b| b.0) {
                    best = Some((t, obj.intensity));
                }
            }
        }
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
                    if !visited.first(i) {
                        continue;
                    }
                    let obj = &self.objects[i as usize];
                    if let Some(t) = obj.hit(&ray) {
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
