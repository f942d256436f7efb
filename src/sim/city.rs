//! Cities: a street network of at least 16 blocks over at least 500 x 500 m (a jittered grid
//! with blocks of different sizes, a few removed streets, diagonal and curved streets, dead-end
//! spurs), sidewalks with curbs, poles, signs and trees, building footprints of several kinds
//! (boxes, L-shapes, courtyards, towers on a base) set back from the street and turned with it,
//! fences, walls and hedges, a sloped ground; per session its own parked cars and a few moving
//! cars. Each session drives its own random walk over the street graph ([`City::route`]).
//!
//! Everything is deterministic in the seed: `seed` picks the city, `session` the cars and route.

use super::drive::DrivePose;
use super::rng::Rng;
use super::scene::{Object, Scene, Shape};
use std::f64::consts::PI;

/// Centreline to curb, metres (two lanes and a parking lane each way).
pub const ROAD_HALF: f64 = 8.5;
/// Centreline to the building line (the curb plus a 3 m sidewalk and a margin).
pub const BUILDING_LINE: f64 = 12.5;
/// The lanes a vehicle drives in, metres right of the centreline.
pub const LANES: [f64; 2] = [1.8, 5.2];
const PARKING: f64 = 7.3;
const FURNITURE: f64 = 10.0;
/// Street furniture and buildings keep this far from a node (the intersection stays open).
const CLEAR: f64 = 14.0;
/// Routes keep to the nodes within this fraction of the city's width (and height) of its centre.
const CORE: f64 = 0.32;
/// The chance of a U-turn at an intersection.
const UTURN: f64 = 0.05;

/// A street: a polyline from node `a` to node `b`.
#[derive(Clone, Debug)]
pub struct Street {
    pub a: usize,
    pub b: usize,
    pub pts: Vec<[f64; 2]>,
}

impl Street {
    pub fn length(&self) -> f64 {
        self.pts.windows(2).map(|w| dist(w[0], w[1])).sum()
    }
}

/// The street network.
#[derive(Clone, Debug)]
pub struct StreetGraph {
    pub nodes: Vec<[f64; 2]>,
    pub streets: Vec<Street>,
    /// Per node, the streets that meet there.
    pub adj: Vec<Vec<usize>>,
    /// The grid's blocks (before any street was removed).
    pub blocks: usize,
    /// Bounding box of the nodes.
    pub lo: [f64; 2],
    pub hi: [f64; 2],
}

/// A city of one seed, with one session's cars.
pub struct City {
    pub graph: StreetGraph,
    pub scene: Scene,
    seed: u64,
    /// The session whose cars (and, by [`City::route`], drive) these are.
    pub session: u64,
    /// Moving cars: street, lane offset (signed, metres left of the centreline), start, speed.
    traffic: Vec<(usize, f64, f64, f64)>,
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

fn unit(v: [f64; 2]) -> [f64; 2] {
    let n = (v[0] * v[0] + v[1] * v[1]).sqrt().max(1e-12);
    [v[0] / n, v[1] / n]
}

/// Distance from `p` to the segment `a`-`b`.
fn seg_dist(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let ab = sub(b, a);
    let l2 = ab[0] * ab[0] + ab[1] * ab[1];
    let t = if l2 > 0.0 { (((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / l2).clamp(0.0, 1.0) } else { 0.0 };
    dist(p, [a[0] + t * ab[0], a[1] + t * ab[1]])
}

/// A polyline resampled every `step` metres or less (both ends kept).
fn densify(pts: &[[f64; 2]], step: f64) -> Vec<[f64; 2]> {
    let mut out = vec![pts[0]];
    for w in pts.windows(2) {
        let n = (dist(w[0], w[1]) / step).ceil().max(1.0) as usize;
        for k in 1..=n {
            let t = k as f64 / n as f64;
            out.push([w[0][0] + t * (w[1][0] - w[0][0]), w[0][1] + t * (w[1][1] - w[0][1])]);
        }
    }
    out
}

/// Point and unit tangent at arc length `s` of a polyline (clamped to its ends).
fn at(pts: &[[f64; 2]], s: f64) -> ([f64; 2], [f64; 2]) {
    let mut left = s.max(0.0);
    let last = pts.len() - 2;
    for (i, w) in pts.windows(2).enumerate() {
        let l = dist(w[0], w[1]);
        if left <= l || i == last {
            let t = if l > 0.0 { (left / l).min(1.0) } else { 0.0 };
            return ([w[0][0] + t * (w[1][0] - w[0][0]), w[0][1] + t * (w[1][1] - w[0][1])], unit(sub(w[1], w[0])));
        }
        left -= l;
    }
    unreachable!("a polyline has at least two points")
}

/// The polyline moved `off` metres to the left of travel (negative: right).
fn offset(pts: &[[f64; 2]], off: f64) -> Vec<[f64; 2]> {
    (0..pts.len())
        .map(|i| {
            let a = pts[i.saturating_sub(1)];
            let b = pts[(i + 1).min(pts.len() - 1)];
            let t = unit(sub(b, a));
            [pts[i][0] - t[1] * off, pts[i][1] + t[0] * off]
        })
        .collect()
}

/// The polyline without its first `a` and last `b` metres.
fn trim(pts: &[[f64; 2]], a: f64, b: f64) -> Vec<[f64; 2]> {
    let len: f64 = pts.windows(2).map(|w| dist(w[0], w[1])).sum();
    let (s0, s1) = (a.min(len / 2.0), (len - b).max(len / 2.0));
    let mut out = vec![at(pts, s0).0];
    let mut s = 0.0;
    for w in pts.windows(2) {
        s += dist(w[0], w[1]);
        if s > s0 && s < s1 {
            out.push(w[1]);
        }
    }
    out.push(at(pts, s1).0);
    out
}

fn cubic(p0: [f64; 2], p1: [f64; 2], p2: [f64; 2], p3: [f64; 2], n: usize) -> Vec<[f64; 2]> {
    (1..n)
        .map(|k| {
            let t = k as f64 / n as f64;
            let u = 1.0 - t;
            let (a, b, c, d) = (u * u * u, 3.0 * u * u * t, 3.0 * u * t * t, t * t * t);
            [a * p0[0] + b * p1[0] + c * p2[0] + d * p3[0], a * p0[1] + b * p1[1] + c * p2[1] + d * p3[1]]
        })
        .collect()
}

impl StreetGraph {
    /// The street network of `seed`.
    pub fn generate(seed: u64) -> StreetGraph {
        let mut rng = Rng::new(seed, &[10]);
        let nx = 5 + (rng.next_u64() % 2) as usize;
        let ny = 5 + (rng.next_u64() % 2) as usize;
        // block pitches of different sizes, stretched to at least 520 m a side
        let axis = |n: usize, rng: &mut Rng| -> Vec<f64> {
            let p: Vec<f64> = (0..n - 1).map(|_| rng.range(80.0, 150.0)).collect();
            let scale = (520.0 / p.iter().sum::<f64>()).max(1.0);
            let mut c = vec![0.0];
            for v in p {
                c.push(c.last().unwrap() + v * scale);
            }
            c
        };
        let xs = axis(nx, &mut rng);
        let ys = axis(ny, &mut rng);
        let id = |i: usize, j: usize| j * nx + i;
        let mut nodes = Vec::with_capacity(nx * ny);
        for y in &ys {
            for x in &xs {
                nodes.push([x + rng.range(-7.0, 7.0), y + rng.range(-7.0, 7.0)]);
            }
        }
        let mut edges: Vec<(usize, usize)> = Vec::new();
        for j in 0..ny {
            for i in 0..nx {
                if i + 1 < nx {
                    edges.push((id(i, j), id(i + 1, j)));
                }
                if j + 1 < ny {
                    edges.push((id(i, j), id(i, j + 1)));
                }
            }
        }
        // remove a few interior streets, never disconnecting the network
        let interior = |(a, b): (usize, usize)| {
            let on_edge = |n: usize| n.is_multiple_of(nx) || n % nx == nx - 1 || n / nx == 0 || n / nx == ny - 1;
            !(on_edge(a) && on_edge(b))
        };
        for _ in 0..3 {
            let k = (rng.next_u64() % edges.len() as u64) as usize;
            if !interior(edges[k]) {
                continue;
            }
            let removed = edges.remove(k);
            if !connected(nodes.len(), &edges) {
                edges.insert(k, removed);
            }
        }
        let mut curved = Vec::new();
        // diagonals across two blocks
        for _ in 0..2 {
            let (i, j) = ((rng.next_u64() % (nx as u64 - 1)) as usize, (rng.next_u64() % (ny as u64 - 1)) as usize);
            let e = if rng.f64() < 0.5 { (id(i, j), id(i + 1, j + 1)) } else { (id(i + 1, j), id(i, j + 1)) };
            if !edges.contains(&e) {
                edges.push(e);
                curved.push(0.0);
            }
        }
        // dead-end spurs out of the boundary
        for _ in 0..3 {
            let side = rng.next_u64() % 4;
            let (i, j, dir) = match side {
                0 => (1 + (rng.next_u64() % (nx as u64 - 2)) as usize, 0, [0.0, -1.0]),
                1 => (1 + (rng.next_u64() % (nx as u64 - 2)) as usize, ny - 1, [0.0, 1.0]),
                2 => (0, 1 + (rng.next_u64() % (ny as u64 - 2)) as usize, [-1.0, 0.0]),
                _ => (nx - 1, 1 + (rng.next_u64() % (ny as u64 - 2)) as usize, [1.0, 0.0]),
            };
            let from = id(i, j);
            if edges.iter().any(|&(a, b)| (a == from || b == from) && (a >= nx * ny || b >= nx * ny)) {
                continue;
            }
            let l = rng.range(45.0, 75.0);
            nodes.push([nodes[from][0] + dir[0] * l, nodes[from][1] + dir[1] * l]);
            edges.push((from, nodes.len() - 1));
        }
        let mut streets: Vec<Street> =
            edges.iter().map(|&(a, b)| Street { a, b, pts: densify(&[nodes[a], nodes[b]], 5.0) }).collect();
        // two grid streets bend: a quadratic curve through a control point off the straight line
        let grid_edges = streets.len() - curved.len();
        for _ in 0..2 {
            let k = (rng.next_u64() % grid_edges as u64) as usize;
            let s = &mut streets[k];
            let (pa, pb) = (nodes[s.a], nodes[s.b]);
            let t = unit(sub(pb, pa));
            let bulge = rng.range(12.0, 22.0) * if rng.f64() < 0.5 { -1.0 } else { 1.0 };
            let c = [(pa[0] + pb[0]) / 2.0 - t[1] * bulge, (pa[1] + pb[1]) / 2.0 + t[0] * bulge];
            let n = 24;
            s.pts = (0..=n)
                .map(|k| {
                    let u = k as f64 / n as f64;
                    let (w0, w1, w2) = ((1.0 - u).powi(2), 2.0 * u * (1.0 - u), u * u);
                    [w0 * pa[0] + w1 * c[0] + w2 * pb[0], w0 * pa[1] + w1 * c[1] + w2 * pb[1]]
                })
                .collect();
        }
        let mut adj = vec![Vec::new(); nodes.len()];
        for (k, s) in streets.iter().enumerate() {
            adj[s.a].push(k);
            adj[s.b].push(k);
        }
        let lo =
            [nodes.iter().map(|n| n[0]).fold(f64::MAX, f64::min), nodes.iter().map(|n| n[1]).fold(f64::MAX, f64::min)];
        let hi =
            [nodes.iter().map(|n| n[0]).fold(f64::MIN, f64::max), nodes.iter().map(|n| n[1]).fold(f64::MIN, f64::max)];
        StreetGraph { nodes, streets, adj, blocks: (nx - 1) * (ny - 1), lo, hi }
    }

    /// Distance from `p` to the nearest street centreline.
    pub fn street_distance(&self, p: [f64; 2]) -> f64 {
        self.distance_except(p, None)
    }

    /// Distance from `p` to the nearest centreline of a street other than `street`.
    pub fn other_street_distance(&self, p: [f64; 2], street: usize) -> f64 {
        self.distance_except(p, Some(street))
    }

    fn distance_except(&self, p: [f64; 2], except: Option<usize>) -> f64 {
        self.streets
            .iter()
            .enumerate()
            .filter(|&(k, _)| Some(k) != except)
            .flat_map(|(_, s)| s.pts.windows(2).map(move |w| seg_dist(p, w[0], w[1])))
            .fold(f64::INFINITY, f64::min)
    }

    /// Drops the objects of `street` from `objects[from..]` that stand on another street (where
    /// streets meet at a shallow angle, one street's curb or parked cars would be in the other's
    /// lanes).
    fn clear_other_roads(&self, objects: &mut Vec<Object>, from: usize, street: usize) {
        let mut k = from;
        while k < objects.len() {
            let (lo, hi) = objects[k].xy_bounds();
            let c = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
            if self.other_street_distance(c, street) < ROAD_HALF + 0.5 {
                objects.swap_remove(k);
            } else {
                k += 1;
            }
        }
    }

    /// The street's polyline from node `from` to its other end.
    fn oriented(&self, street: usize, from: usize) -> (Vec<[f64; 2]>, usize) {
        let s = &self.streets[street];
        if s.a == from {
            (s.pts.clone(), s.b)
        } else {
            (s.pts.iter().rev().copied().collect(), s.a)
        }
    }
}

fn connected(n: usize, edges: &[(usize, usize)]) -> bool {
    let mut adj = vec![Vec::new(); n];
    for &(a, b) in edges {
        adj[a].push(b);
        adj[b].push(a);
    }
    let mut seen = vec![false; n];
    let mut stack = vec![0];
    seen[0] = true;
    while let Some(v) = stack.pop() {
        for &w in &adj[v] {
            if !seen[w] {
                seen[w] = true;
                stack.push(w);
            }
        }
    }
    seen.iter().all(|&s| s)
}

/// Appends a box of half extents `h` centred at `c` (ground level `z0` at its foot), turned to
/// the tangent `t`.
fn obox(out: &mut Vec<Object>, c: [f64; 2], t: [f64; 2], half: [f64; 2], z0: f64, height: f64, intensity: f32) {
    out.push(Object {
        shape: Shape::OBox {
            c: [c[0], c[1], z0 - 1.0 + (height + 1.0) / 2.0],
            h: [half[0], half[1], (height + 1.0) / 2.0],
            cs: t,
        },
        intensity,
    });
}

impl City {
    /// The city of `seed` with the parked and moving cars of `session`.
    pub fn generate(seed: u64, session: u64) -> City {
        let graph = StreetGraph::generate(seed);
        let mut rng = Rng::new(seed, &[12]);
        let ground = [rng.range(-0.012, 0.012), rng.range(-0.012, 0.012), 0.0];
        let gz = |p: [f64; 2]| ground[0] * p[0] + ground[1] * p[1] + ground[2];
        let mut objects = Vec::new();
        for (si, street) in graph.streets.iter().enumerate() {
            let first = objects.len();
            let len = street.length();
            let dead_end = |n: usize| graph.adj[n].len() == 1;
            let end_clear = |n: usize| if dead_end(n) { 4.0 } else { CLEAR };
            let (c0, c1) = (end_clear(street.a), len - end_clear(street.b));
            for side in [-1.0f64, 1.0] {
                let mut srng = Rng::new(seed, &[13, si as u64, (side > 0.0) as u64]);
                let place = |s: f64, lateral: f64| {
                    let (p, t) = at(&street.pts, s);
                    ([p[0] - t[1] * lateral * side, p[1] + t[0] * lateral * side], t)
                };
                // curb: a low box along the road edge
                let mut s = c0;
                while s < c1 {
                    let l = 5.0f64.min(c1 - s);
                    let (p, t) = place(s + l / 2.0, ROAD_HALF + 0.15);
                    obox(&mut objects, p, t, [l / 2.0, 0.15], gz(p), 0.15, 0.2);
                    s += l;
                }
                // furniture on the sidewalk: poles, trees, signs
                let mut s = c0 + srng.range(0.0, 6.0);
                while s < c1 {
                    let (p, t) = place(s, FURNITURE + srng.range(-0.4, 0.4));
                    let z = gz(p);
                    let r = srng.f64();
                    if r < 0.22 {
                        objects.push(Object {
                            shape: Shape::Cylinder { c: p, r: 0.13, z0: z - 1.0, z1: z + srng.range(5.5, 8.5) },
                            intensity: 0.6,
                        });
                    } else if r < 0.48 {
                        let trunk = srng.range(2.5, 4.0);
                        objects.push(Object {
                            shape: Shape::Cylinder { c: p, r: srng.range(0.18, 0.35), z0: z - 1.0, z1: z + trunk },
                            intensity: 0.2,
                        });
                        let cr = srng.range(1.3, 3.2);
                        objects.push(Object {
                            shape: Shape::Sphere { c: [p[0], p[1], z + trunk + cr * 0.8], r: cr },
                            intensity: 0.25,
                        });
                    } else if r < 0.56 {
                        let h = srng.range(2.2, 3.0);
                        objects.push(Object {
                            shape: Shape::Cylinder { c: p, r: 0.05, z0: z - 1.0, z1: z + h },
                            intensity: 0.6,
                        });
                        obox(&mut objects, p, t, [0.35, 0.03], z + h - 0.7, 0.7, 0.9);
                    }
                    s += srng.range(6.0, 15.0);
                }
                // lots: buildings set back from the building line, or a fence, wall or hedge
                let mut s = c0;
                while s < c1 - 8.0 {
                    let w = srng.range(12.0, 32.0).min(c1 - s);
                    let mid = s + w / 2.0;
                    let setback = srng.range(0.5, 6.0);
                    let depth = srng.range(10.0, 30.0);
                    let height = 4.0 + 26.0 * srng.f64().powi(2);
                    let kind = srng.f64();
                    let (front, t) = place(mid, BUILDING_LINE + setback);
                    // the outward normal of this side
                    let nrm = [-t[1] * side, t[0] * side];
                    let at_depth =
                        |a: f64, d: f64| [front[0] + t[0] * a + nrm[0] * d, front[1] + t[1] * a + nrm[1] * d];
                    let mut parts: Vec<([f64; 2], [f64; 2], f64)> = Vec::new(); // centre, half extents, height
                    if srng.f64() < 0.85 {
                        if kind < 0.45 {
                            parts.push((at_depth(0.0, depth / 2.0), [w / 2.0 - 0.5, depth / 2.0], height));
                        } else if kind < 0.65 {
                            // L: a front wing and a back wing on one side
                            let wing = w * srng.range(0.35, 0.55);
                            parts.push((at_depth(0.0, depth * 0.2), [w / 2.0 - 0.5, depth * 0.2], height));
                            parts.push((
                                at_depth(-w / 2.0 + wing / 2.0, depth * 0.7),
                                [wing / 2.0, depth * 0.3],
                                height,
                            ));
                        } else if kind < 0.78 && depth > 18.0 && w > 18.0 {
                            // courtyard: four wings around an open middle
                            let t_w = 4.0;
                            parts.push((at_depth(0.0, t_w / 2.0), [w / 2.0 - 0.5, t_w / 2.0], height));
                            parts.push((at_depth(0.0, depth - t_w / 2.0), [w / 2.0 - 0.5, t_w / 2.0], height));
                            parts.push((
                                at_depth(-w / 2.0 + t_w / 2.0 + 0.5, depth / 2.0),
                                [t_w / 2.0, depth / 2.0],
                                height,
                            ));
                            parts.push((
                                at_depth(w / 2.0 - t_w / 2.0 - 0.5, depth / 2.0),
                                [t_w / 2.0, depth / 2.0],
                                height,
                            ));
                        } else {
                            // a low base with a tower set back on it
                            parts.push((
                                at_depth(0.0, depth / 2.0),
                                [w / 2.0 - 0.5, depth / 2.0],
                                srng.range(3.5, 7.0),
                            ));
                            parts.push((at_depth(0.0, depth * 0.6), [w * 0.3, depth * 0.3], height + 8.0));
                        }
                    }
                    let fits = !parts.is_empty()
                        && parts.iter().all(|(c, h, _)| {
                            [[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0], [0.0, 0.0]].iter().all(|k| {
                                let p = [
                                    c[0] + t[0] * h[0] * k[0] + nrm[0] * h[1] * k[1],
                                    c[1] + t[1] * h[0] * k[0] + nrm[1] * h[1] * k[1],
                                ];
                                graph.street_distance(p) >= BUILDING_LINE
                            })
                        });
                    if fits {
                        for (c, h, ht) in parts {
                            // the long side of the part along the street: rotate by the tangent
                            obox(&mut objects, c, t, h, gz(c), ht, 0.3);
                        }
                    } else {
                        let (p, t2) = place(mid, BUILDING_LINE - 0.5);
                        let r = srng.f64();
                        let (thick, h, i) = if r < 0.35 {
                            (0.08, srng.range(1.2, 2.2), 0.45) // fence
                        } else if r < 0.6 {
                            (0.4, srng.range(1.5, 3.0), 0.35) // wall
                        } else if r < 0.85 {
                            (0.9, srng.range(0.9, 1.6), 0.22) // hedge
                        } else {
                            (0.0, 0.0, 0.0) // open lot
                        };
                        if thick > 0.0 && graph.street_distance(p) >= BUILDING_LINE - 1.5 {
                            obox(&mut objects, p, t2, [w / 2.0 - 0.5, thick / 2.0], gz(p), h, i);
                        }
                    }
                    s += w;
                }
            }
            graph.clear_other_roads(&mut objects, first, si);
        }
        let mut city = City {
            graph,
            scene: Scene::new(Vec::new(), ground, [0.0; 2], [0.0; 2]),
            seed,
            session,
            traffic: Vec::new(),
        };
        city.add_cars(&mut objects);
        let (lo, hi) = (city.graph.lo, city.graph.hi);
        let margin = 80.0;
        city.scene = Scene::new(objects, ground, [lo[0] - margin, lo[1] - margin], [hi[0] + margin, hi[1] + margin]);
        city
    }

    /// The session's parked cars (into `objects`) and its moving cars.
    fn add_cars(&mut self, objects: &mut Vec<Object>) {
        let g = &self.scene.ground;
        let gz = |p: [f64; 2]| g[0] * p[0] + g[1] * p[1] + g[2];
        let mut rng = Rng::new(self.seed, &[14, self.session]);
        for (si, street) in self.graph.streets.iter().enumerate() {
            let len = street.length();
            let first = objects.len();
            for side in [-1.0f64, 1.0] {
                let mut s = CLEAR + rng.range(0.0, 8.0);
                while s < len - CLEAR {
                    if rng.f64() < 0.35 {
                        let (p, t) = at(&street.pts, s);
                        let lat = PARKING * side + rng.range(-0.2, 0.2);
                        let c = [p[0] - t[1] * lat, p[1] + t[0] * lat];
                        car(objects, c, t, &mut rng, gz(c));
                    }
                    s += rng.range(5.5, 9.0);
                }
            }
            self.graph.clear_other_roads(objects, first, si);
            if rng.f64() < 0.12 {
                let lane = LANES[0] * if rng.f64() < 0.5 { -1.0 } else { 1.0 };
                self.traffic.push((si, lane, rng.range(0.0, len), rng.range(3.0, 9.0)));
            }
        }
    }

    /// The moving cars at `time` seconds, away from the sensor at `ego`.
    pub fn moving_objects(&self, time: f64, ego: [f64; 2]) -> Vec<Object> {
        let g = &self.scene.ground;
        let mut out = Vec::new();
        for (k, &(si, lane, s0, v)) in self.traffic.iter().enumerate() {
            let street = &self.graph.streets[si];
            let len = street.length();
            let s = (s0 + v * time * lane.signum()).rem_euclid(len);
            let (p, t) = at(&street.pts, s);
            let c = [p[0] - t[1] * lane, p[1] + t[0] * lane];
            if dist(c, ego) < 7.0 {
                continue;
            }
            let mut rng = Rng::new(self.seed, &[15, self.session, k as u64]);
            car(&mut out, c, t, &mut rng, g[0] * c[0] + g[1] * c[1] + g[2]);
        }
        out
    }

    /// A session's drive: a random walk over the streets from a random node, in a lane right of
    /// the centreline (changing lanes between streets), turns and U-turns driven as smooth
    /// curves; `frames` poses exactly `step` metres apart (straight-line distance).
    pub fn route(&self, frames: usize, step: f64) -> Vec<DrivePose> {
        let g = &self.graph;
        let mut rng = Rng::new(self.seed, &[16, self.session]);
        let centre = [(g.lo[0] + g.hi[0]) / 2.0, (g.lo[1] + g.hi[1]) / 2.0];
        let need = frames.saturating_sub(1) as f64 * step * 1.2 + 50.0;
        // the walk stays on the streets of the city's core (the middle 64% of each side), so
        // that every session revisits places and shares streets with the others; the rest of
        // the city is what the LiDAR sees around it
        let core = |n: usize| {
            let p = g.nodes[n];
            (p[0] - centre[0]).abs() <= CORE * (g.hi[0] - g.lo[0])
                && (p[1] - centre[1]).abs() <= CORE * (g.hi[1] - g.lo[1])
        };
        let allowed: Vec<bool> = g.streets.iter().map(|s| core(s.a) && core(s.b)).collect();
        let starts: Vec<usize> =
            (0..g.nodes.len()).filter(|&n| core(n) && g.adj[n].iter().filter(|&&s| allowed[s]).count() >= 2).collect();
        let node = starts[(rng.next_u64() % starts.len() as u64) as usize];
        let first: Vec<usize> = g.adj[node].iter().copied().filter(|&s| allowed[s]).collect();
        let street = first[(rng.next_u64() % first.len() as u64) as usize];
        let mut walk = Walk { g, allowed, rng, node, street, tail: None, coarse: Vec::new(), path: Vec::new() };
        while walk.length() < need {
            walk.extend();
        }
        // frames exactly `step` apart in a straight line, along the path
        let mut poses = Vec::with_capacity(frames);
        let mut cur = walk.path[0];
        let mut seg = 0;
        let heading = |path: &[[f64; 2]], seg: usize| {
            let t = unit(sub(path[(seg + 1).min(path.len() - 1)], path[seg]));
            t[1].atan2(t[0]).rem_euclid(2.0 * PI)
        };
        poses.push(DrivePose { x: cur[0], y: cur[1], heading: heading(&walk.path, 0) });
        while poses.len() < frames {
            // the first point past `seg` at distance `step` from `cur` (the walk goes on where
            // curves took more path than planned)
            loop {
                while seg + 1 < walk.path.len() && dist(walk.path[seg + 1], cur) < step {
                    seg += 1;
                }
                if seg + 1 < walk.path.len() {
                    break;
                }
                walk.extend();
            }
            let (a, b) = (walk.path[seg], walk.path[seg + 1]);
            let d = sub(b, a);
            let f = sub(a, cur);
            // |a + t d - cur| = step, the larger root in [0, 1]
            let (qa, qb, qc) =
                (d[0] * d[0] + d[1] * d[1], 2.0 * (f[0] * d[0] + f[1] * d[1]), f[0] * f[0] + f[1] * f[1] - step * step);
            let t = ((-qb + (qb * qb - 4.0 * qa * qc).max(0.0).sqrt()) / (2.0 * qa)).clamp(0.0, 1.0);
            cur = [a[0] + t * d[0], a[1] + t * d[1]];
            poses.push(DrivePose { x: cur[0], y: cur[1], heading: heading(&walk.path, seg) });
        }
        poses
    }
}

/// A random walk over the allowed streets, driven one street at a time.
struct Walk<'a> {
    g: &'a StreetGraph,
    allowed: Vec<bool>,
    rng: Rng,
    /// The node the next street starts from, and that street.
    node: usize,
    street: usize,
    /// The lane line of the last street driven, to connect the next one to.
    tail: Option<Vec<[f64; 2]>>,
    /// The path as planned, and resampled every 0.25 m.
    coarse: Vec<[f64; 2]>,
    path: Vec<[f64; 2]>,
}

impl Walk<'_> {
    fn length(&self) -> f64 {
        self.coarse.windows(2).map(|w| dist(w[0], w[1])).sum()
    }

    /// Drives the next street: its lane line (a lane drawn per street), joined to the previous
    /// one by a cubic curve (a loop for a U-turn), then picks the street after it.
    fn extend(&mut self) {
        let g = self.g;
        let lane = if self.rng.f64() < 0.7 { LANES[0] } else { LANES[1] };
        let (pts, next) = g.oriented(self.street, self.node);
        let lane_pts = offset(&densify(&pts, 1.0), -lane);
        let trimmed = trim(&lane_pts, if self.tail.is_some() { 10.0 } else { 0.0 }, 10.0);
        let k0 = self.coarse.len();
        if let Some(tail) = self.tail.take() {
            let (p0, p3) = (tail[tail.len() - 1], trimmed[0]);
            let d_in = unit(sub(p0, tail[tail.len() - 2]));
            let d_out = unit(sub(trimmed[1], trimmed[0]));
            let uturn = d_in[0] * d_out[0] + d_in[1] * d_out[1] < -0.8;
            let reach = if uturn { 9.0 } else { 0.55 * dist(p0, p3) };
            let p1 = [p0[0] + d_in[0] * reach, p0[1] + d_in[1] * reach];
            let p2 = if uturn {
                [p3[0] + d_in[0] * reach, p3[1] + d_in[1] * reach]
            } else {
                [p3[0] - d_out[0] * reach, p3[1] - d_out[1] * reach]
            };
            self.coarse.extend(cubic(p0, p1, p2, p3, 40));
        }
        self.coarse.extend_from_slice(&trimmed);
        self.tail = Some(trimmed);
        // resample what was added (from the last point before it), as one pass over the whole
        // path would
        match k0 {
            0 => self.path = densify(&self.coarse, 0.25),
            _ => self.path.extend_from_slice(&densify(&self.coarse[k0 - 1..], 0.25)[1..]),
        }
        // the next street: any other allowed street at `next`, now and then a U-turn, and a
        // U-turn where there is no other
        let options: Vec<usize> =
            g.adj[next].iter().copied().filter(|&s| s != self.street && self.allowed[s]).collect();
        if !options.is_empty() && self.rng.f64() >= UTURN {
            self.street = options[(self.rng.next_u64() % options.len() as u64) as usize];
        }
        self.node = next;
    }
}

/// A car: a body and a cabin, turned to `t`.
fn car(out: &mut Vec<Object>, c: [f64; 2], t: [f64; 2], rng: &mut Rng, z: f64) {
    let (l, w) = (rng.range(3.8, 4.9), rng.range(1.7, 1.95));
    obox(out, c, t, [l / 2.0, w / 2.0], z + 0.25, rng.range(0.6, 0.9), 0.5);
    let cabin = rng.range(0.45, 0.65);
    obox(out, c, t, [l * cabin / 2.0, w / 2.0 - 0.1], z + 0.9, rng.range(0.5, 0.75), 0.4);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cities_are_large_networks_of_varied_streets() {
        for seed in [1, 2, 77, 1234] {
            let g = StreetGraph::generate(seed);
            assert!(g.blocks >= 16, "seed {seed}: {} blocks", g.blocks);
            assert!(g.hi[0] - g.lo[0] >= 500.0 && g.hi[1] - g.lo[1] >= 500.0, "seed {seed}: {:?} {:?}", g.lo, g.hi);
            assert!(g.adj.iter().any(|a| a.len() == 1), "seed {seed}: a dead end");
            assert!(g.streets.iter().any(|s| s.pts.len() > 20), "seed {seed}: a curved street");
            let edges: Vec<(usize, usize)> = g.streets.iter().map(|s| (s.a, s.b)).collect();
            assert!(connected(g.nodes.len(), &edges));
        }
    }

    #[test]
    fn nothing_solid_stands_on_the_road() {
        let city = City::generate(3, 1);
        for o in &city.scene.objects {
            let (lo, hi) = o.xy_bounds();
            let c = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
            // curbs sit at the road edge, parked cars in the parking lane; nothing nearer
            assert!(city.graph.street_distance(c) > LANES[1] + 0.5, "{o:?}");
        }
    }

    #[test]
    fn routes_are_continuous_and_exactly_spaced() {
        let city = City::generate(5, 2);
        let r = city.route(600, 2.0);
        assert_eq!(r.len(), 600);
        for w in r.windows(2) {
            let d = ((w[1].x - w[0].x).powi(2) + (w[1].y - w[0].y).powi(2)).sqrt();
            assert!((d - 2.0).abs() < 1e-6, "spacing {d}");
            let mut dh = (w[1].heading - w[0].heading).rem_euclid(2.0 * PI);
            if dh > PI {
                dh -= 2.0 * PI;
            }
            assert!(dh.abs() < 0.9, "heading jump {dh}");
        }
        assert_eq!(city.route(600, 2.0), r, "deterministic");
    }

    #[test]
    fn sessions_revisit_streets_and_share_them_in_both_directions() {
        let (mut same, mut reverse, mut queries) = (0, 0, 0);
        for seed in 1..=6 {
            let r1 = City::generate(seed, 1).route(800, 2.0);
            let r2 = City::generate(seed, 2).route(800, 2.0);
            assert_ne!(r1[..50], r2[..50], "seed {seed}: sessions drive their own routes");
            let d = |a: &DrivePose, b: &DrivePose| ((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt();
            // the eval's protocol: every 10th scan of session 2 against session 1, 10 m
            let mut matched = 0;
            for q in r2.iter().step_by(10) {
                queries += 1;
                if let Some(n) = r1.iter().filter(|p| d(p, q) < 10.0).min_by(|a, b| d(a, q).total_cmp(&d(b, q))) {
                    matched += 1;
                    let dh = (q.heading - n.heading).rem_euclid(2.0 * PI);
                    if dh > PI / 2.0 && dh < 1.5 * PI {
                        reverse += 1;
                    } else {
                        same += 1;
                    }
                }
            }
            assert!(matched >= 24, "seed {seed}: {matched} of 80 queries have a match in session 1");
            // revisits within a session, more than 100 frames later
            let revisits = (100..r1.len()).filter(|&i| r1[..i - 100].iter().any(|p| d(p, &r1[i]) < 10.0)).count();
            assert!(revisits >= 40, "seed {seed}: {revisits} frames of session 1 revisit a place");
        }
        assert!(same >= queries / 10 && reverse >= queries / 10, "{same} same-direction and {reverse} reverse matches");
    }
}
