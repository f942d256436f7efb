//! The pose stage against known transforms: real KITTI scans moved by random yaws (within 180
//! degrees) and shifts (within 3 m) with noise, a pure translation and a pure rotation, real
//! pairs of scans against small_gicp's registration of them, and the cases that must not verify
//! (a corridor, too few points, no geometry).

use crate::common;

use nalgebra::{Translation3, UnitQuaternion, Vector3};
use overlapd::pose::{self, se3, Geometry, Iso, Place, PoseParams, Query};
use overlapd::scan::{decode_bin, DecodeLimits};

fn golden_points(frame: &str) -> Vec<[f32; 3]> {
    let bytes = std::fs::read(common::scan_path(frame)).unwrap();
    decode_bin(frame, &bytes, &DecodeLimits::default()).unwrap().xyz
}

/// xorshift in [0, 1), the same on every machine.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn noise(&mut self, sigma: f64) -> f64 {
        // sum of uniforms: close enough to a Gaussian for sensor noise
        (0..4).map(|_| self.next() - 0.5).sum::<f64>() * sigma * (3.0f64).sqrt()
    }
}

/// The query the sensor would see at `truth` (query -> place) in the place's scene, with noise.
fn moved(points: &[[f32; 3]], truth: &Iso, rng: &mut Rng, sigma: f64) -> Vec<[f32; 3]> {
    let inv = truth.inverse();
    points
        .iter()
        .map(|p| {
            let q = inv * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            [(q.x + rng.noise(sigma)) as f32, (q.y + rng.noise(sigma)) as f32, (q.z + rng.noise(sigma)) as f32]
        })
        .collect()
}

fn register(place_pts: &[[f32; 3]], query_pts: &[[f32; 3]]) -> pose::Registration {
    let p = PoseParams::default();
    let place = Place::new(&Geometry::from_points(place_pts, &p.geometry));
    let query = Query::new(&Geometry::from_points(query_pts, &p.geometry), &p);
    assert!(pose::unregistrable(&query, Some(&place), &p.rules).is_none());
    pose::register(&query, &place, &p)
}

fn transform(yaw_deg: f64, x: f64, y: f64) -> Iso {
    Iso::from_parts(
        Translation3::new(x, y, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians()),
    )
}

#[test]
fn random_yaws_and_shifts_on_real_scans_are_recovered_and_verified() {
    let mut rng = Rng(0x9e3779b97f4a7c15);
    for frame in ["000000", "000015"] {
        let pts = golden_points(frame);
        for trial in 0..4 {
            let truth = transform(rng.next() * 360.0 - 180.0, rng.next() * 6.0 - 3.0, rng.next() * 6.0 - 3.0);
            let q = moved(&pts, &truth, &mut rng, 0.02);
            let r = register(&pts, &q);
            let (dt, dr) = se3::errors(&truth, &r.relative);
            assert!(
                dt < 0.10 && dr < 0.3,
                "{frame} trial {trial}: truth yaw {:.1} t {:?}; off by {dt:.3} m {dr:.3} deg (yaw guess {:.1}, fitness {:.3})",
                se3::yaw_of(&truth).to_degrees(),
                truth.translation.vector,
                r.yaw_guess_deg,
                r.fitness
            );
            assert!(r.verified, "{frame} trial {trial}: {:?}", r.reason);
            // the information matrix is symmetric and positive on its diagonal
            for i in 0..6 {
                assert!(r.information[i * 6 + i] > 0.0);
                for j in 0..6 {
                    let (a, b) = (r.information[i * 6 + j], r.information[j * 6 + i]);
                    assert!((a - b).abs() <= 1e-6 * a.abs().max(1.0));
                }
            }
        }
    }
}

#[test]
fn pure_translation_and_pure_rotation() {
    let pts = golden_points("000005");
    let mut rng = Rng(7);
    for truth in [transform(0.0, 2.5, -1.0), transform(-120.0, 0.0, 0.0), transform(179.0, 0.0, 0.0)] {
        let r = register(&pts, &moved(&pts, &truth, &mut rng, 0.0));
        let (dt, dr) = se3::errors(&truth, &r.relative);
        assert!(dt < 0.05 && dr < 0.2, "{truth:?}: {dt} m {dr} deg");
        assert!(r.verified, "{:?}", r.reason);
    }
}

/// small_gicp's GICP (0.25 m voxels, 1 m correspondences, from the identity) on the same real
/// pairs: frame N (source) onto frame 0 (target), T_target_source row-major. Made with
/// `../shared/bench/registration_anchor.py`'s library on this repository's golden scans (the
/// commands are in docs/pose.md). KITTI's own poses put these pairs 17 cm (frame 1) and 72 cm
/// (frame 5) further apart than both registrations do, so the scans are the reference here.
const SMALL_GICP: [(&str, [f64; 16]); 2] = [
    (
        "000001",
        [
            0.999994, -0.00311, -0.00156, 0.68931, 0.003104, 0.99999, -0.003271, 0.00375, 0.001571, 0.003266, 0.999993,
            0.007404, 0.0, 0.0, 0.0, 1.0,
        ],
    ),
    (
        "000005",
        [
            0.99978, -0.020371, -0.004988, 3.576344, 0.020366, 0.999792, -0.000949, 0.059758, 0.005006, 0.000847,
            0.999987, 0.02142, 0.0, 0.0, 0.0, 1.0,
        ],
    ),
];

#[test]
fn consecutive_real_scans_agree_with_small_gicp() {
    for (frame, t) in SMALL_GICP {
        let anchor = se3::from_rows(&t);
        let r = register(&golden_points("000000"), &golden_points(frame));
        let (dt, dr) = se3::errors(&anchor, &r.relative);
        assert!(dt < 0.03 && dr < 0.1, "frame {frame}: {dt:.3} m {dr:.3} deg from small_gicp's GICP");
        assert!(r.verified, "frame {frame}: {:?}", r.reason);
    }
}

/// Two long parallel walls over a flat floor: nothing fixes the position along them.
fn corridor() -> Vec<[f32; 3]> {
    let mut pts = Vec::new();
    for i in 0..800 {
        let x = -40.0 + i as f32 * 0.1;
        for k in 0..12 {
            let z = -1.7 + k as f32 * 0.3;
            pts.push([x, 3.0, z]);
            pts.push([x, -3.0, z]);
        }
        for k in 0..20 {
            pts.push([x, -2.9 + k as f32 * 0.3, -1.7]);
        }
    }
    pts
}

#[test]
fn a_corridor_is_degenerate_and_not_verified() {
    let pts = corridor();
    let truth = transform(0.0, 1.5, 0.0);
    let r = register(&pts, &moved(&pts, &truth, &mut Rng(3), 0.01));
    assert!(!r.verified);
    assert!(r.reason.as_deref().unwrap().contains("degenerate"), "{:?} (constraint {})", r.reason, r.constraint);
}

#[test]
fn too_few_points_or_no_geometry_is_said() {
    let p = PoseParams::default();
    let pts = golden_points("000000");
    let place = Place::new(&Geometry::from_points(&pts, &p.geometry));
    let tiny = Query::new(&Geometry::from_points(&pts[..50], &p.geometry), &p);
    assert!(pose::unregistrable(&tiny, Some(&place), &p.rules).unwrap().contains("points"));
    let full = Query::new(&Geometry::from_points(&pts, &p.geometry), &p);
    assert!(pose::unregistrable(&full, None, &p.rules).unwrap().contains("no stored geometry"));
}

#[test]
fn the_gate_before_the_last_stage_refuses_by_the_coarse_fit() {
    // a real second scan 0.69 m on: verified by default, with a coarse fitness above the gate
    let p = PoseParams::default();
    let place = Place::new(&Geometry::from_points(&golden_points("000000"), &p.geometry));
    let query = Query::new(&Geometry::from_points(&golden_points("000001"), &p.geometry), &p);
    let r = pose::register(&query, &place, &p);
    assert!(r.verified, "{:?}", r.reason);
    let cf = r.coarse_fitness.expect("the coarse stages settled");
    assert!(cf >= p.min_coarse_fitness && cf > 0.6, "coarse fitness {cf}");
    // the same pair with a gate no registration passes: refused without the last stage, its
    // fitness the coarse subset's
    let strict = PoseParams { min_coarse_fitness: 1.01, ..PoseParams::default() };
    let r = pose::register(&query, &place, &strict);
    assert!(!r.verified);
    assert!(r.reason.as_deref().is_some_and(|m| m.contains("not refined")), "{:?}", r.reason);
    assert_eq!(Some(r.fitness), r.coarse_fitness);
}

#[test]
fn a_query_ten_metres_behind_its_place_is_found_by_the_second_pass() {
    // a reverse revisit 9.5 m behind the place and a lane over: beyond the coarsest stage's
    // reach from the place's origin, within it from the guess 10 m behind
    let p = PoseParams::default();
    let pts = golden_points("000000");
    let truth = transform(178.0, -9.5, 1.0);
    let q = moved(&pts, &truth, &mut Rng(3), 0.02);
    let place = Place::new(&Geometry::from_points(&pts, &p.geometry));
    let query = Query::new(&Geometry::from_points(&q, &p.geometry), &p);
    let one = pose::register_candidates(&query, &[Some(&place), None], &p);
    let first = one[0].as_ref().unwrap();
    assert!(!first.verified, "one pass verified it: {:?}", se3::errors(&truth, &first.relative));
    assert!(one[1].as_ref().unwrap_err().contains("no stored geometry"));
    let two = pose::register_candidates(&query, &[Some(&place), None], &p.clone().with_retry(true));
    let r = two[0].as_ref().unwrap();
    assert!(r.verified, "{:?}", r.reason);
    assert!(r.guess_offset_m < 0.0, "from the guess {} m along the heading", r.guess_offset_m);
    let (dt, dr) = se3::errors(&truth, &r.relative);
    assert!(dt < 0.10 && dr < 0.3, "off by {dt:.3} m {dr:.3} deg");
    assert!(two[1].is_err());
}

#[test]
fn a_place_decoded_from_its_record_registers_as_the_points_it_was_made_from() {
    // the store keeps a place at 1 cm with its normals in two bytes each: registering onto the
    // decoded record gives the registration onto the same points with normals fitted in f32
    let p = PoseParams::default();
    let stored = Geometry::from_points(&golden_points("000000"), &p.geometry).with_normals();
    let record = stored.encode();
    assert_eq!((record[0], record.len()), (pose::geometry::GEOMETRY_VERSION, 7 + 8 * stored.points.len()));
    let decoded = Geometry::decode("place", &record).unwrap();
    assert_eq!(decoded, stored);
    let from_record = Place::new(&decoded);
    assert_eq!(from_record.target.fine.normals, decoded.normals, "the record's normals are the ones used");
    let fitted = Place::new(&Geometry { normals: Vec::new(), ..decoded.clone() });
    for frame in ["000001", "000005"] {
        let query = Query::new(&Geometry::from_points(&golden_points(frame), &p.geometry), &p);
        let (a, b) = (pose::register(&query, &from_record, &p), pose::register(&query, &fitted, &p));
        let (dt, dr) = se3::errors(&a.relative, &b.relative);
        assert!(dt < 0.003 && dr < 0.03, "{frame}: the two are {dt:.4} m, {dr:.4} degrees apart");
        assert!(a.verified && b.verified, "{frame}: {:?} / {:?}", a.reason, b.reason);
        assert!((a.fitness - b.fitness).abs() < 0.01, "{frame}: fitness {} / {}", a.fitness, b.fitness);
    }
}
