//! Pairwise consistency of loop closures: whether a verified closure agrees with its neighbours.
//!
//! A true closure between two drives rarely comes alone: where two drives share a street, the
//! places next to one closure close too, and every two such closures agree with the drives' own
//! motion between them. A look-alike (another street that registers well) is a lone edge, and
//! one wrong edge can fold a pose graph. So each closure counts its *support*: the other closures
//! between the same two drives, with both ends within [`SPAN`] sequence numbers of its own, whose
//! loop through the drives' stored poses closes,
//!
//! `T_e · (P_b,e⁻¹ P_b,f) · T_f⁻¹ · (P_a,f⁻¹ P_a,e) ≈ I`
//!
//! (`T` a closure's relative pose, `P` the stored poses, `a` and `b` the two drives), within
//! [`MAX_TRANSLATION`] plus [`DRIFT`] of the drives' motion, and [`MAX_ROTATION_DEG`]. Only
//! poses of one drive are compared with each other, a few metres apart, where a drive's own
//! poses are good even when its frame in the map is not: the consistency test of pairwise
//! consistency maximization (Mangelson et al., ICRA 2018), counted rather than maximized.
//!
//! A closure within one drive is also held to that drive's own motion between its two places
//! ([`DrivePaths::consistent`]), which odometry drifts from by a few percent of the path driven.

use super::se3::{self, Iso};
use std::collections::HashMap;

/// Closures support each other when both their ends are at most this many sequence numbers
/// apart (at a place every 1-2 m, 10-20 m of each drive).
pub const SPAN: u64 = 10;
/// The loop's translation at most, metres, before the drift allowance.
pub const MAX_TRANSLATION: f64 = 0.5;
/// The drift allowed per metre the two drives move between the two closures.
pub const DRIFT: f64 = 0.02;
/// The loop's rotation at most, degrees.
pub const MAX_ROTATION_DEG: f64 = 2.0;

/// A drive: vehicle and session.
pub type Drive<'a> = (&'a str, &'a str);

/// One end of a closure: its drive, sequence number and stored pose.
#[derive(Clone, Copy, Debug)]
pub struct End<'a> {
    pub drive: Drive<'a>,
    pub sequence: u64,
    pub pose: &'a [f64; 16],
}

/// A closure: `to`'s sensor pose in `from`'s sensor frame is `relative`.
#[derive(Clone, Copy, Debug)]
pub struct Edge<'a> {
    pub from: End<'a>,
    pub to: End<'a>,
    pub relative: &'a [f64; 16],
}

/// An edge oriented from the lesser drive (or, within one drive, the lesser sequence number).
struct Oriented {
    seq_a: u64,
    seq_b: u64,
    pose_a: Iso,
    pose_b: Iso,
    t: Iso,
}

/// The support of every edge (see the module doc), in the edges' order.
pub fn support(edges: &[Edge]) -> Vec<usize> {
    let mut groups: HashMap<(Drive, Drive), Vec<(usize, Oriented)>> = HashMap::new();
    for (i, e) in edges.iter().enumerate() {
        let t = se3::from_rows(e.relative);
        let flip = (e.from.drive, e.from.sequence) > (e.to.drive, e.to.sequence);
        let (a, b, t) = if flip { (e.to, e.from, t.inverse()) } else { (e.from, e.to, t) };
        let o = Oriented {
            seq_a: a.sequence,
            seq_b: b.sequence,
            pose_a: se3::from_rows(a.pose),
            pose_b: se3::from_rows(b.pose),
            t,
        };
        groups.entry((a.drive, b.drive)).or_default().push((i, o));
    }
    let mut out = vec![0; edges.len()];
    for g in groups.values_mut() {
        g.sort_by_key(|(_, o)| o.seq_a);
        for (x, (i, e)) in g.iter().enumerate() {
            // the edges whose `a` end is within SPAN, on both sides of this one in the sorted group
            let lo = g.partition_point(|(_, o)| o.seq_a + SPAN < e.seq_a);
            out[*i] = g[lo..]
                .iter()
                .enumerate()
                .take_while(|(_, (_, f))| f.seq_a <= e.seq_a + SPAN)
                .filter(|&(y, (_, f))| lo + y != x && f.seq_b.abs_diff(e.seq_b) <= SPAN && consistent(e, f))
                .count();
        }
    }
    out
}

/// Whether the loop through `e`, `b`'s motion, `f` backwards and `a`'s motion closes.
fn consistent(e: &Oriented, f: &Oriented) -> bool {
    let (move_a, move_b) = (e.pose_a.inverse() * f.pose_a, e.pose_b.inverse() * f.pose_b);
    let lp = e.t * move_b * f.t.inverse() * move_a.inverse();
    let allowed = MAX_TRANSLATION + DRIFT * (move_a.translation.vector.norm() + move_b.translation.vector.norm());
    lp.translation.vector.norm() <= allowed && lp.rotation.angle().to_degrees() <= MAX_ROTATION_DEG
}

/// The loop through a closure within one drive and the drive's own stored motion, translation
/// at most, metres, before the drift allowance ([`DrivePaths::consistent`]).
pub const SAME_DRIVE_TRANSLATION: f64 = 1.0;
/// The default drift allowed per metre a drive drove between the two places of a closure within
/// it: five times what good LiDAR odometry drifts (KITTI odometry's best are near 0.5-1%).
pub const SAME_DRIVE_DRIFT: f64 = 0.05;

/// Each drive's stored places in sequence order and the path length to each: the distance
/// driven between two places of one drive is the sum of the steps between its places from one
/// to the other (sequence numbers being the drive's order; where places are sparse, the chords
/// are a little shorter than what was driven).
#[derive(Default)]
pub struct DrivePaths<'a> {
    drives: HashMap<Drive<'a>, Vec<(u64, f64)>>,
}

impl<'a> DrivePaths<'a> {
    /// From every place's end (drive, sequence number, stored pose), in any order.
    pub fn new(ends: impl IntoIterator<Item = End<'a>>) -> DrivePaths<'a> {
        let mut by: HashMap<Drive<'a>, Vec<(u64, [f64; 3])>> = HashMap::new();
        for e in ends {
            by.entry(e.drive).or_default().push((e.sequence, [e.pose[3], e.pose[7], e.pose[11]]));
        }
        let drives = by
            .into_iter()
            .map(|(d, mut v)| {
                v.sort_by_key(|x| x.0);
                let mut at = 0.0;
                let path: Vec<(u64, f64)> = v
                    .iter()
                    .enumerate()
                    .map(|(i, (s, t))| {
                        if i > 0 {
                            let p = v[i - 1].1;
                            at += ((t[0] - p[0]).powi(2) + (t[1] - p[1]).powi(2) + (t[2] - p[2]).powi(2)).sqrt();
                        }
                        (*s, at)
                    })
                    .collect();
                (d, path)
            })
            .collect();
        DrivePaths { drives }
    }

    /// The path length between two sequence numbers of a drive, if both are its places.
    pub fn between(&self, drive: Drive, a: u64, b: u64) -> Option<f64> {
        let v = self.drives.get(&drive)?;
        let at = |s: u64| v.binary_search_by_key(&s, |x| x.0).ok().map(|i| v[i].1);
        Some((at(a)? - at(b)?).abs())
    }

    /// Whether a closure agrees with its drive's own motion: for two places of one drive, the
    /// loop `T⁻¹ · (P_from⁻¹ P_to)` translates at most [`SAME_DRIVE_TRANSLATION`] plus
    /// `max_drift` times the path driven between them (a look-alike on a repeated street 100 m
    /// away after 150 m of driving does not fit, where a drive's odometry drifts a few metres);
    /// closures between two drives, whose frames need not be tied, always agree.
    pub fn consistent(&self, e: &Edge, max_drift: f64) -> bool {
        if e.from.drive != e.to.drive || max_drift == f64::INFINITY {
            return true;
        }
        let Some(path) = self.between(e.from.drive, e.from.sequence, e.to.sequence) else { return true };
        let odo = se3::from_rows(e.from.pose).inverse() * se3::from_rows(e.to.pose);
        let lp = se3::from_rows(e.relative).inverse() * odo;
        lp.translation.vector.norm() <= SAME_DRIVE_TRANSLATION + max_drift * path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_closure_within_a_drive_must_fit_the_path_it_drove() {
        // a drive 150 m east along x, then 100 m back north-west past a street like the first
        let poses: Vec<[f64; 16]> = (0..76)
            .map(|i| pose_at(2.0 * i as f64, 0.0, 0.0))
            .chain((1..51).map(|i| pose_at(150.0 - 1.2 * i as f64, 1.6 * i as f64, 2.2)))
            .collect();
        let ends: Vec<End> =
            poses.iter().enumerate().map(|(i, p)| End { drive: ("v", "s1"), sequence: i as u64, pose: p }).collect();
        let paths = DrivePaths::new(ends.iter().rev().copied());
        let path = paths.between(("v", "s1"), 10, 125).unwrap();
        assert!((path - (130.0 + 100.0)).abs() < 1e-9, "{path}");
        assert_eq!(paths.between(("v", "s1"), 10, 200), None);
        assert_eq!(paths.between(("v", "s2"), 1, 2), None);
        fn edge<'a>(ends: &[End<'a>], a: usize, b: usize, relative: &'a [f64; 16]) -> Edge<'a> {
            Edge { from: ends[a], to: ends[b], relative }
        }
        // the stored motion itself, and one 6 m off (within 1 m + 5% of 230 m = 12.5 m)
        let exact = se3::from_rows(&poses[10]).inverse() * se3::from_rows(&poses[125]);
        let off6 = se3::to_rows(&(exact * se3::translation(6.0, 0.0, 0.0)));
        let exact = se3::to_rows(&exact);
        assert!(paths.consistent(&edge(&ends, 10, 125, &exact), SAME_DRIVE_DRIFT));
        assert!(paths.consistent(&edge(&ends, 10, 125, &off6), SAME_DRIVE_DRIFT));
        assert!(!paths.consistent(&edge(&ends, 10, 125, &off6), 0.02), "1 m + 2% of 230 m is 5.6 m");
        // a look-alike: the registration says the two places are 2 m apart, the drive 106 m
        let near = pose_at(2.0, 0.0, 0.0);
        assert!(!paths.consistent(&edge(&ends, 10, 125, &near), SAME_DRIVE_DRIFT));
        assert!(paths.consistent(&edge(&ends, 10, 125, &near), f64::INFINITY), "an infinite drift turns it off");
        // between two drives the frames need not be tied
        let other = End { drive: ("v", "s2"), sequence: 3, pose: &poses[125] };
        assert!(paths.consistent(&Edge { from: ends[10], to: other, relative: &near }, SAME_DRIVE_DRIFT));
    }

    /// A drive along x, a place every 2 m, heading along the road.
    fn pose_at(x: f64, y: f64, yaw: f64) -> [f64; 16] {
        se3::to_rows(&(se3::translation(x, y, 0.0) * se3::yaw(yaw)))
    }

    struct Fixture {
        poses_a: Vec<[f64; 16]>,
        poses_b: Vec<[f64; 16]>,
        edges: Vec<(usize, usize, [f64; 16])>,
    }

    impl Fixture {
        /// Drive b runs the same road as a, 0.5 m to the left, in its own frame shifted by 40 m
        /// and turned 30 degrees (its frame in the map is off; its own motion is right).
        fn new() -> Fixture {
            let off = se3::translation(40.0, -7.0, 0.0) * se3::yaw(0.5);
            let poses_a: Vec<[f64; 16]> = (0..60).map(|i| pose_at(2.0 * i as f64, 0.0, 0.0)).collect();
            let poses_b: Vec<[f64; 16]> = (0..60)
                .map(|i| se3::to_rows(&(off * se3::from_rows(&pose_at(2.0 * i as f64 + 0.3, 0.5, 0.01)))))
                .collect();
            Fixture { poses_a, poses_b, edges: Vec::new() }
        }

        /// The true closure between a's place i and b's place j (b in the frame b's poses would
        /// have without the offset).
        fn truth(&self, i: usize, j: usize) -> [f64; 16] {
            let a = se3::from_rows(&pose_at(2.0 * i as f64, 0.0, 0.0));
            let b = se3::from_rows(&pose_at(2.0 * j as f64 + 0.3, 0.5, 0.01));
            se3::to_rows(&(a.inverse() * b))
        }

        fn support(&self) -> Vec<usize> {
            let edges: Vec<Edge> = self
                .edges
                .iter()
                .map(|(i, j, t)| Edge {
                    from: End { drive: ("", "a"), sequence: *i as u64, pose: &self.poses_a[*i] },
                    to: End { drive: ("", "b"), sequence: *j as u64, pose: &self.poses_b[*j] },
                    relative: t,
                })
                .collect();
            support(&edges)
        }
    }

    #[test]
    fn a_run_of_true_closures_supports_itself_and_a_lone_look_alike_has_none() {
        let mut f = Fixture::new();
        for (i, j) in [(10, 10), (11, 11), (12, 13), (14, 14)] {
            let t = f.truth(i, j);
            f.edges.push((i, j, t));
        }
        // a's place 40 looks like b's place 20: registered 0.2 m from where it "fits"
        let mut wrong = f.truth(40, 40);
        wrong[3] += 0.2;
        f.edges.push((40, 20, wrong));
        assert_eq!(f.support(), vec![3, 3, 3, 3, 0]);
    }

    #[test]
    fn a_wrong_closure_inside_a_run_is_not_supported_and_does_not_support() {
        let mut f = Fixture::new();
        for (i, j) in [(20, 20), (21, 21), (22, 22)] {
            let t = f.truth(i, j);
            f.edges.push((i, j, t));
        }
        // one 1.5 m off along the road (a look-alike one place on), one turned 5 degrees
        let mut off = f.truth(23, 23);
        off[3] += 1.5;
        f.edges.push((23, 23, off));
        let turned = se3::to_rows(&(se3::from_rows(&f.truth(24, 24)) * se3::yaw(5f64.to_radians())));
        f.edges.push((24, 24, turned));
        assert_eq!(f.support(), vec![2, 2, 2, 0, 0]);
    }

    #[test]
    fn closures_beyond_the_span_or_between_other_drives_do_not_count() {
        let mut f = Fixture::new();
        let (t0, t1) = (f.truth(10, 10), f.truth(10 + SPAN as usize + 1, 10));
        f.edges.push((10, 10, t0));
        f.edges.push((10 + SPAN as usize + 1, 10, t1));
        assert_eq!(f.support(), vec![0, 0]);
        // the same two closures with the second between a and another drive c
        let (pa, pb) = (f.poses_a.clone(), f.poses_b.clone());
        let edges = [
            Edge {
                from: End { drive: ("", "a"), sequence: 10, pose: &pa[10] },
                to: End { drive: ("", "b"), sequence: 10, pose: &pb[10] },
                relative: &t0,
            },
            Edge {
                from: End { drive: ("", "a"), sequence: 11, pose: &pa[11] },
                to: End { drive: ("v2", "b"), sequence: 11, pose: &pb[11] },
                relative: &f.truth(11, 11),
            },
        ];
        assert_eq!(support(&edges), vec![0, 0]);
    }

    #[test]
    fn the_orientation_of_an_edge_does_not_matter() {
        // the same closure from b to a (its inverse) supports the others as before
        let f = {
            let mut f = Fixture::new();
            for (i, j) in [(30, 30), (31, 31)] {
                let t = f.truth(i, j);
                f.edges.push((i, j, t));
            }
            f
        };
        let t_back = se3::to_rows(&se3::from_rows(&f.truth(32, 32)).inverse());
        let mut edges: Vec<Edge> = f
            .edges
            .iter()
            .map(|(i, j, t)| Edge {
                from: End { drive: ("", "a"), sequence: *i as u64, pose: &f.poses_a[*i] },
                to: End { drive: ("", "b"), sequence: *j as u64, pose: &f.poses_b[*j] },
                relative: t,
            })
            .collect();
        edges.push(Edge {
            from: End { drive: ("", "b"), sequence: 32, pose: &f.poses_b[32] },
            to: End { drive: ("", "a"), sequence: 32, pose: &f.poses_a[32] },
            relative: &t_back,
        });
        assert_eq!(support(&edges), vec![2, 2, 2]);
    }

    #[test]
    fn closures_within_one_drive_support_each_other() {
        // a drive that comes back along its own road 100 places later, 0.5 m to the side
        let poses: Vec<[f64; 16]> = (0..200)
            .map(
                |i| if i < 100 { pose_at(2.0 * i as f64, 0.0, 0.0) } else { pose_at(2.0 * (i - 100) as f64, 0.5, 0.0) },
            )
            .collect();
        let rel = |i: usize, j: usize| se3::to_rows(&(se3::from_rows(&poses[i]).inverse() * se3::from_rows(&poses[j])));
        let ts: Vec<[f64; 16]> = [(10, 110), (11, 111), (12, 112)].iter().map(|&(i, j)| rel(i, j)).collect();
        let end = |s: usize| End { drive: ("", "a"), sequence: s as u64, pose: &poses[s] };
        let edges: Vec<Edge> = [(10, 110), (11, 111), (112, 12)]
            .iter()
            .zip(&ts)
            .map(|(&(i, j), t)| Edge { from: end(i), to: end(j), relative: t })
            .collect();
        // the third written from the later place: its relative pose is the first's inverse
        let t3 = se3::to_rows(&se3::from_rows(&ts[2]).inverse());
        let mut edges = edges;
        edges[2].relative = &t3;
        assert_eq!(support(&edges), vec![2, 2, 2]);
    }
}
