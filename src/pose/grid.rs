//! A voxel hash of points for the bounded nearest-neighbour searches of registration: the points
//! grouped by a cubic cell, the occupied cells in an open-addressing table. The nearest point
//! within `d` of a query lies in the cells that the cube of half-edge `d` around it touches: up to
//! 8 when `d` is at most half the cell edge, up to 27 when it is at most the edge (the
//! registration's longest searches). A search looks in the query's own cell first and skips every
//! other cell farther away than the nearest point found so far, so that most searches that find
//! a near neighbour look in a few cells. The answer is exact (the distance a k-d tree finds),
//! only bounded.

/// Cell coordinates are kept within this magnitude (a key holds 21 bits an axis); a query whose
/// cube leaves it finds nothing there.
const COORD_LIMIT: i64 = (1 << 20) - 2;
const EMPTY: u64 = u64::MAX;
/// Cells an axis a pruned search handles (a wider cube is searched whole).
const SPAN: usize = 8;

#[derive(Clone, Debug)]
pub struct VoxelGrid {
    cell: f32,
    inv: f32,
    /// Open-addressing table: key per slot (EMPTY when free) and the cell's index.
    keys: Vec<u64>,
    cells: Vec<u32>,
    shift: u32,
    /// `starts[c]..starts[c + 1]` are cell c's entries in `points` / `ids`.
    starts: Vec<u32>,
    points: Vec<[f32; 3]>,
    ids: Vec<u32>,
}

fn key(c: [i64; 3]) -> u64 {
    let k = |v: i64| ((v + (1 << 20)) as u64) & 0x1f_ffff;
    (k(c[0]) << 42) | (k(c[1]) << 21) | k(c[2])
}

impl VoxelGrid {
    /// Groups `points` (finite, within about a million cells of the origin) by cells of edge
    /// `cell` metres.
    pub fn new(points: &[[f32; 3]], cell: f32) -> VoxelGrid {
        assert!(cell > 0.0 && cell.is_finite(), "cell edge {cell}");
        let inv = 1.0 / cell;
        let mut keyed: Vec<(u64, u32)> = points
            .iter()
            .enumerate()
            .filter_map(|(i, p)| {
                let c = Self::coords(inv, p)?;
                Some((key(c), i as u32))
            })
            .collect();
        keyed.sort_unstable();
        let mut starts = Vec::new();
        let mut cell_keys = Vec::new();
        for (j, &(k, _)) in keyed.iter().enumerate() {
            if cell_keys.last() != Some(&k) {
                cell_keys.push(k);
                starts.push(j as u32);
            }
        }
        starts.push(keyed.len() as u32);
        let slots = (cell_keys.len() * 2).next_power_of_two().max(16);
        let shift = 64 - slots.trailing_zeros();
        let (mut keys, mut cells) = (vec![EMPTY; slots], vec![0u32; slots]);
        for (c, &k) in cell_keys.iter().enumerate() {
            let mut s = Self::slot(k, shift);
            while keys[s] != EMPTY {
                s = (s + 1) & (slots - 1);
            }
            keys[s] = k;
            cells[s] = c as u32;
        }
        VoxelGrid {
            cell,
            inv,
            keys,
            cells,
            shift,
            starts,
            points: keyed.iter().map(|&(_, i)| points[i as usize]).collect(),
            ids: keyed.iter().map(|&(_, i)| i).collect(),
        }
    }

    #[inline]
    fn slot(k: u64, shift: u32) -> usize {
        (k.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> shift) as usize
    }

    #[inline]
    fn coords(inv: f32, p: &[f32; 3]) -> Option<[i64; 3]> {
        let mut c = [0i64; 3];
        for a in 0..3 {
            let v = p[a] * inv;
            if v.is_nan() || v.abs() > COORD_LIMIT as f32 {
                return None;
            }
            // floor without a libm call (this crate is not built for SSE4.1's round)
            let t = v as i64;
            c[a] = t - (v < t as f32) as i64;
        }
        Some(c)
    }

    /// The cell's entries, if it is occupied.
    #[inline]
    fn lookup(&self, c: [i64; 3]) -> Option<std::ops::Range<usize>> {
        let k = key(c);
        let mask = self.keys.len() - 1;
        let mut s = Self::slot(k, self.shift);
        loop {
            let here = self.keys[s];
            if here == k {
                let cell = self.cells[s] as usize;
                return Some(self.starts[cell] as usize..self.starts[cell + 1] as usize);
            }
            if here == EMPTY {
                return None;
            }
            s = (s + 1) & mask;
        }
    }

    /// The cell edge, metres.
    pub fn cell(&self) -> f32 {
        self.cell
    }

    /// The squared distance from `p` to each cell `a[k]..=b[k]` along each axis `k` (0 for the
    /// cell `p` is in), or None when the cube spans more than [`SPAN`] cells on an axis. A little
    /// short, so that f32 rounding never prunes a cell that holds a point within the bound.
    #[inline]
    fn slabs(&self, p: &[f32; 3], a: &[i64; 3], b: &[i64; 3], home: &[i64; 3]) -> Option<[[f32; SPAN]; 3]> {
        let mut out = [[0f32; SPAN]; 3];
        for k in 0..3 {
            if b[k] - a[k] >= SPAN as i64 {
                return None;
            }
            let slack = 1e-5 * (p[k].abs() + self.cell);
            for (j, c) in (a[k]..=b[k]).enumerate() {
                let f = if c < home[k] {
                    p[k] - (c + 1) as f32 * self.cell
                } else if c > home[k] {
                    c as f32 * self.cell - p[k]
                } else {
                    0.0
                };
                let f = (f - slack).max(0.0);
                out[k][j] = f * f;
            }
        }
        Some(out)
    }

    /// The cells the cube of half-edge `d` around `p` touches (corners `a`, `b`) and the cell of
    /// `p`, or None when the cube leaves the key range or `p` is not finite.
    #[inline]
    fn span(&self, p: &[f32; 3], d: f32) -> Option<([i64; 3], [i64; 3], [i64; 3])> {
        // widened by a little so that f32 rounding never leaves a point at distance d outside
        let e = d * (1.0 + 1e-5) + 1e-6;
        let a = Self::coords(self.inv, &[p[0] - e, p[1] - e, p[2] - e])?;
        let b = Self::coords(self.inv, &[p[0] + e, p[1] + e, p[2] + e])?;
        let home = Self::coords(self.inv, p)?;
        Some((a, b, home))
    }

    /// The nearest point within `d` of `p`: (its index in the points given to `new`, squared
    /// distance). The cell of `p` is searched first, then each other cell the cube of half-edge
    /// `d` touches unless it lies farther from `p` than the nearest point found so far. Of equal
    /// distances the one found first is kept.
    #[inline]
    pub fn nearest(&self, p: &[f32; 3], d: f32) -> Option<(usize, f32)> {
        let (a, b, home) = self.span(p, d)?;
        let mut best = (u32::MAX, d * d);
        let scan = |r: std::ops::Range<usize>, best: &mut (u32, f32)| {
            for j in r {
                let q = &self.points[j];
                let d2 = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2);
                if d2 < best.1 || (d2 == best.1 && best.0 == u32::MAX) {
                    *best = (self.ids[j], d2);
                }
            }
        };
        let Some(slab) = self.slabs(p, &a, &b, &home) else {
            self.visit(p, d, |i, q| {
                let d2 = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2);
                if d2 < best.1 || (d2 == best.1 && best.0 == u32::MAX) {
                    best = (i, d2);
                }
            });
            return (best.0 != u32::MAX).then_some((best.0 as usize, best.1));
        };
        if let Some(r) = self.lookup(home) {
            scan(r, &mut best);
        }
        for (i, x) in (a[0]..=b[0]).enumerate() {
            for (j, y) in (a[1]..=b[1]).enumerate() {
                let sxy = slab[0][i] + slab[1][j];
                if sxy > best.1 {
                    continue;
                }
                for (k, z) in (a[2]..=b[2]).enumerate() {
                    if sxy + slab[2][k] > best.1 || [x, y, z] == home {
                        continue;
                    }
                    if let Some(r) = self.lookup([x, y, z]) {
                        scan(r, &mut best);
                    }
                }
            }
        }
        (best.0 != u32::MAX).then_some((best.0 as usize, best.1))
    }

    /// Whether some point lies within `d` of `p` (the cell of `p` first, then the other cells
    /// within `d`; stops at the first).
    #[inline]
    pub fn any_within(&self, p: &[f32; 3], d: f32) -> bool {
        let Some((a, b, home)) = self.span(p, d) else {
            return false;
        };
        let d2 = d * d;
        let near = |r: std::ops::Range<usize>| {
            self.points[r].iter().any(|q| (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2) <= d2)
        };
        if self.lookup(home).is_some_and(near) {
            return true;
        }
        let slab = self.slabs(p, &a, &b, &home);
        for (i, x) in (a[0]..=b[0]).enumerate() {
            for (j, y) in (a[1]..=b[1]).enumerate() {
                for (k, z) in (a[2]..=b[2]).enumerate() {
                    let far = slab.is_some_and(|s| s[0][i] + s[1][j] + s[2][k] > d2);
                    if far || [x, y, z] == home {
                        continue;
                    }
                    if self.lookup([x, y, z]).is_some_and(near) {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// The `k` nearest points within `r` of `p` (every one within `r` when `k` is `usize::MAX`)
    /// into `out` as (squared distance, point), nearest first; of equal distances the smaller
    /// point (x, then y, then z) first, so that the answer is the same whatever the grid's layout
    /// or the order of the points. Exact: the cells are searched in shells around the cell of `p`
    /// (Chebyshev distance 0, 1, ... in cells), a cell skipped when it lies farther than the k-th
    /// nearest found so far, and the search ends when every later shell does.
    pub fn k_nearest(&self, p: &[f32; 3], k: usize, r: f32, out: &mut Vec<(f32, [f32; 3])>) {
        out.clear();
        if k == 0 {
            return;
        }
        let Some((a, b, home)) = self.span(p, r) else { return };
        let r2 = r * r;
        let Some(slab) = self.slabs(p, &a, &b, &home) else {
            // a cube wider than SPAN cells: every cell it touches
            self.visit(p, r, |_, q| {
                let d = Self::dist2(p, q);
                if d <= r2 {
                    out.push((d, *q));
                }
            });
            out.sort_unstable_by(nearer);
            out.truncate(k);
            return;
        };
        // the k-th nearest's squared distance once there are k, else r^2
        let bound = |out: &Vec<(f32, [f32; 3])>| if out.len() >= k { out[k - 1].0 } else { r2 };
        let add = |out: &mut Vec<(f32, [f32; 3])>, e: (f32, [f32; 3])| {
            if out.len() < k {
                out.push(e);
                if out.len() == k {
                    out.sort_unstable_by(nearer);
                }
            } else if nearer(&e, &out[k - 1]).is_lt() {
                let at = out.partition_point(|x| nearer(x, &e).is_lt());
                out.pop();
                out.insert(at, e);
            }
        };
        let shells = (0..3).map(|i| (home[i] - a[i]).max(b[i] - home[i])).max().unwrap_or(0);
        for s in 0..=shells {
            let lo: [i64; 3] = std::array::from_fn(|i| a[i].max(home[i] - s));
            let hi: [i64; 3] = std::array::from_fn(|i| b[i].min(home[i] + s));
            for x in lo[0]..=hi[0] {
                for y in lo[1]..=hi[1] {
                    let sxy = slab[0][(x - a[0]) as usize] + slab[1][(y - a[1]) as usize];
                    if sxy > bound(out) {
                        continue;
                    }
                    // inside the shell in x and y: only its two z faces are on it
                    let inner = (x - home[0]).abs() < s && (y - home[1]).abs() < s;
                    let step = if inner { (2 * s).max(1) } else { 1 };
                    let mut z = if inner { home[2] - s } else { lo[2] };
                    while z <= hi[2] {
                        if z >= lo[2] && sxy + slab[2][(z - a[2]) as usize] <= bound(out) {
                            if let Some(range) = self.lookup([x, y, z]) {
                                for q in &self.points[range] {
                                    let d = Self::dist2(p, q);
                                    if d <= bound(out) && d <= r2 {
                                        add(out, (d, *q));
                                    }
                                }
                            }
                        }
                        z += step;
                    }
                }
            }
            if out.len() >= k {
                // every cell of a later shell lies beyond a face of this shell's block (a little
                // nearer, as the slabs are, against f32 rounding)
                let face = (0..3)
                    .map(|i| {
                        let below = p[i] - (home[i] - s) as f32 * self.cell;
                        let above = (home[i] + s + 1) as f32 * self.cell - p[i];
                        below.min(above) - 1e-5 * (p[i].abs() + self.cell)
                    })
                    .fold(f32::INFINITY, f32::min)
                    .max(0.0);
                if face * face > out[k - 1].0 {
                    break;
                }
            }
        }
        if out.len() < k {
            out.sort_unstable_by(nearer);
        }
    }

    #[inline]
    fn dist2(p: &[f32; 3], q: &[f32; 3]) -> f32 {
        (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2)
    }

    /// Calls `f(index, point)` for every point in the cells the cube of half-edge `d` around `p`
    /// touches (a superset of the points within `d`).
    #[inline]
    pub fn visit(&self, p: &[f32; 3], d: f32, mut f: impl FnMut(u32, &[f32; 3])) {
        // widened by a little so that f32 rounding never leaves a point at distance d outside
        let e = d * (1.0 + 1e-5) + 1e-6;
        let lo = [p[0] - e, p[1] - e, p[2] - e];
        let hi = [p[0] + e, p[1] + e, p[2] + e];
        let (Some(a), Some(b)) = (Self::coords(self.inv, &lo), Self::coords(self.inv, &hi)) else {
            return;
        };
        for x in a[0]..=b[0] {
            for y in a[1]..=b[1] {
                for z in a[2]..=b[2] {
                    if let Some(r) = self.lookup([x, y, z]) {
                        for j in r {
                            f(self.ids[j], &self.points[j]);
                        }
                    }
                }
            }
        }
    }

    /// Bytes held.
    pub fn heap_bytes(&self) -> usize {
        self.keys.len() * 12 + self.starts.len() * 4 + self.points.len() * 16
    }
}

/// Nearer first; of equal distances the smaller point (x, then y, then z).
fn nearer(a: &(f32, [f32; 3]), b: &(f32, [f32; 3])) -> std::cmp::Ordering {
    a.0.total_cmp(&b.0)
        .then_with(|| a.1[0].total_cmp(&b.1[0]).then(a.1[1].total_cmp(&b.1[1])).then(a.1[2].total_cmp(&b.1[2])))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(n: usize, seed: u64, scale: f32) -> Vec<[f32; 3]> {
        let mut s = seed | 1;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        };
        (0..n).map(|_| [next() * scale, next() * scale, next() * scale * 0.2]).collect()
    }

    fn brute(points: &[[f32; 3]], p: &[f32; 3], d: f32) -> Option<f32> {
        points
            .iter()
            .map(|q| (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2))
            .filter(|&d2| d2 <= d * d)
            .min_by(f32::total_cmp)
    }

    #[test]
    fn nearest_within_equals_brute_force_for_radii_below_and_above_the_cell() {
        for (seed, cell) in [(1u64, 0.8f32), (2, 0.3), (3, 3.0)] {
            let pts = cloud(3000, seed, 20.0);
            let grid = VoxelGrid::new(&pts, cell);
            for (i, q) in cloud(500, seed ^ 77, 22.0).iter().enumerate() {
                let d = [0.2f32, 0.5, 0.8, 1.7, 3.0][i % 5];
                let got = grid.nearest(q, d);
                let want = brute(&pts, q, d);
                assert_eq!(grid.any_within(q, d), want.is_some());
                assert_eq!(got.map(|g| g.1), want, "query {q:?} within {d} (cell {cell})");
                if let Some((j, d2)) = got {
                    assert_eq!(brute(&pts[j..j + 1], q, d), Some(d2));
                }
            }
        }
    }

    fn brute_k(points: &[[f32; 3]], p: &[f32; 3], k: usize, r: f32) -> Vec<(f32, [f32; 3])> {
        let mut all: Vec<(f32, [f32; 3])> =
            points.iter().map(|q| (VoxelGrid::dist2(p, q), *q)).filter(|e| e.0 <= r * r).collect();
        all.sort_by(nearer);
        all.truncate(k);
        all
    }

    #[test]
    fn k_nearest_equals_brute_force_with_ties_in_order() {
        for (seed, cell) in [(11u64, 0.8f32), (12, 0.3), (13, 1.7)] {
            let mut pts = cloud(2000, seed, 8.0);
            // a lattice of equal distances: ties broken by the points, not the layout
            for i in 0..6 {
                for j in 0..6 {
                    pts.push([i as f32 * 0.5, j as f32 * 0.5, 0.0]);
                }
            }
            let grid = VoxelGrid::new(&pts, cell);
            let mut got = Vec::new();
            let queries = cloud(300, seed ^ 5, 9.0).into_iter().chain([[1.25f32, 1.25, 0.0], [1.0, 1.0, 0.0]]);
            for (i, q) in queries.enumerate() {
                let (k, r) = [(10, 2.0f32), (1, 0.7), (25, 1.1), (usize::MAX, 1.2), (4, 0.2), (10, 9.0)][i % 6];
                grid.k_nearest(&q, k, r, &mut got);
                assert_eq!(got, brute_k(&pts, &q, k, r), "{k} nearest of {q:?} within {r} (cell {cell})");
            }
        }
        let mut got = vec![(0.0, [0.0; 3])];
        VoxelGrid::new(&cloud(50, 3, 2.0), 0.8).k_nearest(&[0.0; 3], 0, 1.0, &mut got);
        assert!(got.is_empty());
        VoxelGrid::new(&cloud(50, 3, 2.0), 0.8).k_nearest(&[f32::NAN, 0.0, 0.0], 3, 1.0, &mut got);
        assert!(got.is_empty());
    }

    #[test]
    fn far_and_non_finite_queries_find_nothing() {
        let grid = VoxelGrid::new(&cloud(100, 5, 5.0), 0.8);
        assert!(grid.nearest(&[1e9, 0.0, 0.0], 0.5).is_none());
        assert!(grid.nearest(&[f32::NAN, 0.0, 0.0], 0.5).is_none());
        assert!(grid.nearest(&[f32::INFINITY, 0.0, 0.0], 0.5).is_none());
        assert!(VoxelGrid::new(&[], 0.8).nearest(&[0.0; 3], 1.0).is_none());
        // points beyond the key range are left out, not wrapped onto others
        let g = VoxelGrid::new(&[[1e8, 0.0, 0.0], [0.1, 0.1, 0.1]], 0.8);
        assert_eq!(g.nearest(&[0.0, 0.0, 0.0], 0.5).map(|h| h.0), Some(1));
    }
}
