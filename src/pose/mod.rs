//! Where am I: the 6-DoF pose of a query scan against a candidate place's stored geometry.
//!
//! The descriptor is yaw-invariant, so it says nothing about heading, and nothing in it rejects a
//! look-alike place. For each candidate this module:
//!
//! 1. guesses the relative yaw from polar height grids ([`yaw`]: the few best column shifts),
//! 2. registers the query onto the place's geometry by coarse-to-fine point-to-plane ICP
//!    ([`icp`], correspondences from voxel hashes, [`grid`]): each guess in turn through the
//!    coarsest stage on a small subset of the query's points until one fits, then
//!    the one that fits best through every stage on a larger subset and, when that settles and
//!    fits ([`PoseParams::min_coarse_fitness`]), the last stage on a larger one still,
//! 3. verifies the result ([`Rules`]): converged, enough correspondences, the fraction of query
//!    points with a place point within [`Rules::fitness_distance`] after alignment, the
//!    point-to-plane RMSE, and a constraint in every horizontal and vertical direction (a
//!    corridor or an open field constrains one direction not at all and is not verified).
//!
//! The thresholds are measured on simulated cities (`overlapd eval --pose`); docs/pose.md has
//! the figures and the commands.

pub mod geometry;
pub mod grid;
pub mod icp;
pub mod se3;
pub mod support;
pub mod yaw;

pub use geometry::{Geometry, GeometryParams};
pub use icp::{IcpParams, Target};
pub use se3::Iso;

use nalgebra::{Matrix3, Matrix6};

/// What verification asks of a registration.
#[derive(Clone, Debug, PartialEq)]
pub struct Rules {
    /// A query point fits when a place point lies within this after alignment, metres.
    pub fitness_distance: f32,
    /// The fraction of query points that must fit.
    pub min_fitness: f64,
    /// The point-to-plane RMSE of the correspondences at most, metres.
    pub max_rmse: f64,
    /// Correspondences at least.
    pub min_inliers: usize,
    /// The weakest translation direction's share of the constraint (the smallest eigenvalue of
    /// `sum n n^T / count` over the correspondences' normals: 1/3 at best, 0 in a perfect
    /// corridor) at least.
    pub min_constraint: f64,
    /// Points a query or place needs to be registered at all.
    pub min_points: usize,
}

impl Default for Rules {
    fn default() -> Self {
        Rules {
            fitness_distance: 0.5,
            min_fitness: 0.62,
            max_rmse: 0.10,
            min_inliers: 300,
            min_constraint: 0.03,
            min_points: 200,
        }
    }
}

/// Everything the pose stage is set up with.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseParams {
    pub geometry: GeometryParams,
    pub icp: IcpParams,
    pub rules: Rules,
    /// Yaw guesses registered per candidate.
    pub yaw_hypotheses: usize,
    /// Query points each guess is tried with (an even subset), and iterations at most.
    pub guess_points: usize,
    pub guess_iterations: u32,
    /// A guess whose trial ends with at least this fitness (within 1 m, on the guess points) is
    /// taken without trying the rest (converged or not: the coarse stages go on from it).
    pub accept_guess: f64,
    /// Query points the coarse stages use (an even subset).
    pub coarse_points: usize,
    /// Query points the final stage uses (an even subset; fitness counts all of them).
    pub fine_points: usize,
    /// A registration whose coarse stages end with less than this fitness (within
    /// [`Rules::fitness_distance`], on the coarse subset) is not refined: it is refused without
    /// the final stage. Right registrations end the coarse stages at 0.6 or more (docs/pose.md).
    pub min_coarse_fitness: f64,
    /// When no candidate of a query verifies: offsets along each place's heading (metres) its
    /// yaw guesses are tried from once more, nearest first. A query some metres ahead of or
    /// behind its place (a revisit in the other direction and lane meets the places where the
    /// first drive passed them) starts outside the coarsest stage's reach from the place's
    /// origin, within it from one of these. Empty (the default): one pass; [`RETRY_OFFSETS_M`]
    /// is the measured choice for `--pose-retry` (docs/pose.md: it costs a query that verifies
    /// nowhere some three times the first pass).
    pub retry_offsets_m: Vec<f64>,
}

/// The second pass's offsets along the place's heading with `--pose-retry`, metres: the
/// coarsest stage reaches some 3 m, so a query up to about 12 m ahead or behind.
pub const RETRY_OFFSETS_M: [f64; 4] = [-5.0, 5.0, -10.0, 10.0];

impl PoseParams {
    /// With or without the second pass ([`PoseParams::retry_offsets_m`]).
    pub fn with_retry(mut self, retry: bool) -> Self {
        self.retry_offsets_m = if retry { RETRY_OFFSETS_M.to_vec() } else { Vec::new() };
        self
    }
}

impl Default for PoseParams {
    fn default() -> Self {
        PoseParams {
            geometry: GeometryParams::default(),
            icp: IcpParams::default(),
            rules: Rules::default(),
            yaw_hypotheses: 3,
            guess_points: 400,
            guess_iterations: 10,
            accept_guess: 0.75,
            coarse_points: 1000,
            fine_points: 4000,
            min_coarse_fitness: 0.5,
            retry_offsets_m: Vec::new(),
        }
    }
}

/// A query prepared for registration.
pub struct Query {
    pub points: Vec<[f32; 3]>,
    guess: Vec<[f32; 3]>,
    coarse: Vec<[f32; 3]>,
    fine: Vec<[f32; 3]>,
    grid: yaw::PolarGrid,
}

/// An even subset of at most `n` points (all of them when there are fewer).
fn subset(points: &[[f32; 3]], n: usize) -> Vec<[f32; 3]> {
    if points.len() <= n || n == 0 {
        return points.to_vec();
    }
    let stride = points.len() as f64 / n as f64;
    (0..n).map(|j| points[(j as f64 * stride) as usize]).collect()
}

impl Query {
    pub fn new(g: &Geometry, p: &PoseParams) -> Query {
        let points = g.points.clone();
        Query {
            grid: yaw::PolarGrid::new(&points),
            guess: subset(&points, p.guess_points),
            coarse: subset(&points, p.coarse_points),
            fine: subset(&points, p.fine_points),
            points,
        }
    }
}

/// A place prepared for registration (what the engine caches).
pub struct Place {
    pub target: Target,
    grid: yaw::PolarGrid,
}

impl Place {
    pub fn new(g: &Geometry) -> Place {
        // a stored geometry holds its normals; one made from a scan here has them fitted
        let target = if g.has_normals() {
            Target::with_normals(g.points.clone(), g.normals.clone())
        } else {
            Target::new(g.points.clone())
        };
        Place { grid: yaw::PolarGrid::new(&g.points), target }
    }

    /// Approximate bytes in memory.
    pub fn heap_bytes(&self) -> usize {
        self.target.heap_bytes() + yaw::RINGS * yaw::SECTORS * 4
    }
}

/// The registration of a query onto one place, and its verdict.
#[derive(Clone, Debug)]
pub struct Registration {
    /// The query's sensor pose in the place's sensor frame (query -> place).
    pub relative: Iso,
    /// The yaw guess the kept registration started from, degrees.
    pub yaw_guess_deg: f64,
    /// That guess's trial fitness (within a third of the first stage's distance, on the guess
    /// points).
    pub guess_fitness: f64,
    /// That guess's translation along the place's heading (x), metres: 0 for the yaw stage's
    /// guesses, the offset for the second pass's ([`PoseParams::retry_offsets_m`]).
    pub guess_offset_m: f64,
    /// The fitness (within [`Rules::fitness_distance`]) on the coarse subset after the coarse
    /// stages, when they settled (what [`PoseParams::min_coarse_fitness`] gates).
    pub coarse_fitness: Option<f64>,
    pub fitness: f64,
    pub rmse: f64,
    pub converged: bool,
    pub iterations: u32,
    pub inliers: usize,
    /// The weakest translation direction's share of the constraint (see [`Rules::min_constraint`]).
    pub constraint: f64,
    /// 6 x 6 information matrix of `relative`, row-major, in g2o's order (x, y, z, then the
    /// rotation vector's x, y, z), for a right perturbation `relative * exp(delta)`.
    pub information: [f64; 36],
    pub verified: bool,
    /// Why it is not verified (None when it is).
    pub reason: Option<String>,
}

/// Why a candidate could not be registered at all.
pub fn unregistrable(query: &Query, place: Option<&Place>, rules: &Rules) -> Option<String> {
    let Some(place) = place else {
        return Some(
            "the place has no stored geometry (uploaded as a descriptor without a cloud, or its map keeps none)".into(),
        );
    };
    if query.points.len() < rules.min_points {
        return Some(format!(
            "the query has {} points after downsampling (at least {} needed)",
            query.points.len(),
            rules.min_points
        ));
    }
    if place.target.points().len() < rules.min_points {
        return Some(format!(
            "the place's geometry has {} points (at least {} needed)",
            place.target.points().len(),
            rules.min_points
        ));
    }
    None
}

/// The yaw guesses for a query and a place, best first: rotations about z (radians).
pub fn yaw_guesses(query: &Query, place: &Place, n: usize) -> Vec<f64> {
    yaw::hypotheses(&query.grid, &place.grid, n).into_iter().map(|(y, _)| y).collect()
}

/// Registers `query` onto each candidate place in parallel (an `Err` says why one could not be
/// registered at all). When none verifies, each registered one is tried once more from its yaw
/// guesses at [`PoseParams::retry_offsets_m`] along the place's heading, and a second
/// registration that verifies replaces the first. The engine and `eval --pose` both register so.
pub fn register_candidates(
    query: &Query,
    places: &[Option<&Place>],
    p: &PoseParams,
) -> Vec<std::result::Result<Registration, String>> {
    use rayon::prelude::*;
    let first: Vec<std::result::Result<Registration, String>> = places
        .par_iter()
        .map(|pl| match unregistrable(query, *pl, &p.rules) {
            Some(why) => Err(why),
            None => Ok(register(query, pl.expect("registrable"), p)),
        })
        .collect();
    if p.retry_offsets_m.is_empty() || first.iter().any(|r| r.as_ref().is_ok_and(|r| r.verified)) {
        return first;
    }
    places
        .par_iter()
        .zip(first)
        .map(|(pl, r)| match (r, pl) {
            (Ok(r), Some(place)) => {
                let yaws = yaw_guesses(query, place, p.yaw_hypotheses);
                let guesses: Vec<Iso> = p
                    .retry_offsets_m
                    .iter()
                    .flat_map(|&x| yaws.iter().map(move |&y| se3::translation(x, 0.0, 0.0) * se3::yaw(y)))
                    .collect();
                let again = register_from(query, place, &guesses, p);
                Ok(if again.verified { again } else { r })
            }
            (r, _) => r,
        })
        .collect()
}

/// Registers `query` onto `place` (see the module documentation) and verifies the result.
pub fn register(query: &Query, place: &Place, p: &PoseParams) -> Registration {
    let guesses: Vec<Iso> = yaw_guesses(query, place, p.yaw_hypotheses).into_iter().map(se3::yaw).collect();
    register_from(query, place, &guesses, p)
}

/// [`register`] from given initial guesses (query -> place) instead of the yaw stage's: each
/// through the coarsest stage on a small subset, in order, until one fits; the one
/// that fits best goes on.
pub fn register_from(query: &Query, place: &Place, guesses: &[Iso], p: &PoseParams) -> Registration {
    assert!(!guesses.is_empty(), "at least one initial guess");
    let rules = &p.rules;
    // each guess through the coarsest stage on the small subset; the one that fits best (within
    // a third of that stage's distance) goes on through every stage on the coarse subset, then
    // the last stage once more on the fine one
    let first = p.icp.stages.first().copied().unwrap_or(3.0);
    let stage = |stages: Vec<f32>| IcpParams { stages, ..p.icp.clone() };
    let trial = IcpParams { stages: vec![first], max_iterations: p.guess_iterations, ..p.icp.clone() };
    let mut best: Option<(Iso, f64, icp::IcpResult)> = None;
    for &init in guesses {
        let r = icp::align(&query.guess, &place.target, init, &trial);
        let f = icp::fitness(&query.guess, &place.target, &r.transform, rules.fitness_distance.max(first / 3.0));
        let done = f >= p.accept_guess;
        if best.as_ref().is_none_or(|b| f > b.1) {
            best = Some((init, f, r));
        }
        if done {
            break;
        }
    }
    let (init, guess_fitness, mut coarse) = best.expect("at least one guess");
    let yaw = init.rotation.euler_angles().2;
    let guess_offset_m = init.translation.vector.x;
    let iterations = coarse.iterations;
    coarse = icp::align(&query.coarse, &place.target, coarse.transform, &stage(p.icp.stages.clone()));
    coarse.iterations += iterations;
    // a registration that did not settle on the coarse subset, or fits too little there, is not
    // refined (not verified)
    let settled = coarse.converged;
    let coarse_fitness =
        settled.then(|| icp::fitness(&query.coarse, &place.target, &coarse.transform, rules.fitness_distance));
    let refined = coarse_fitness.is_some_and(|f| f >= p.min_coarse_fitness);
    let r = if refined {
        let fine = stage(vec![*p.icp.stages.last().unwrap_or(&0.4)]);
        icp::align(&query.fine, &place.target, coarse.transform, &fine)
    } else {
        coarse.clone()
    };
    // (a registration that was not refined is refused whatever it fits: its fitness, which only
    // ranks it among the refused, is the coarse subset's, the one its stages ran on)
    let fitness = match coarse_fitness {
        _ if refined => icp::fitness(&query.points, &place.target, &r.transform, rules.fitness_distance),
        Some(f) => f,
        None => icp::fitness(&query.coarse, &place.target, &r.transform, rules.fitness_distance),
    };
    let constraint = weakest_translation(&r.hessian, r.inliers);
    let sigma2 = r.rmse.max(0.02).powi(2);
    let information = g2o_order(&(r.hessian / sigma2));
    // a degenerate scene first: it is why such a registration slides and does not settle
    let reason = if r.inliers < rules.min_inliers {
        Some(format!("{} correspondences (at least {} needed)", r.inliers, rules.min_inliers))
    } else if constraint < rules.min_constraint {
        Some(format!(
            "degenerate: the weakest direction holds {:.4} of the constraint (at least {}; a corridor or open ground)",
            constraint, rules.min_constraint
        ))
    } else if !settled {
        Some(format!("ICP did not converge in {} iterations on the coarse subset", coarse.iterations))
    } else if !refined {
        Some(format!(
            "fitness {fitness:.3} on the coarse subset after the coarse stages, below {} (within {} m): not refined",
            p.min_coarse_fitness, rules.fitness_distance
        ))
    } else if !r.converged {
        Some(format!("ICP did not converge in {} iterations", r.iterations))
    } else if fitness < rules.min_fitness {
        Some(format!("fitness {fitness:.3} below {} (within {} m)", rules.min_fitness, rules.fitness_distance))
    } else if r.rmse > rules.max_rmse {
        Some(format!("RMSE {:.3} m above {} m", r.rmse, rules.max_rmse))
    } else {
        None
    };
    Registration {
        relative: r.transform,
        yaw_guess_deg: yaw.to_degrees(),
        guess_fitness,
        guess_offset_m,
        coarse_fitness,
        fitness,
        rmse: r.rmse,
        converged: r.converged,
        iterations: if refined { coarse.iterations + r.iterations } else { coarse.iterations },
        inliers: r.inliers,
        constraint,
        information,
        verified: reason.is_none(),
        reason,
    }
}

/// The smallest eigenvalue of the translation block of `sum J^T J` per correspondence.
fn weakest_translation(h: &Matrix6<f64>, n: usize) -> f64 {
    if n == 0 {
        return 0.0;
    }
    let t: Matrix3<f64> = h.fixed_view::<3, 3>(3, 3).into_owned() / n as f64;
    t.symmetric_eigenvalues().iter().copied().fold(f64::INFINITY, f64::min).max(0.0)
}

/// A (rotation, translation)-ordered 6 x 6 matrix in (translation, rotation) order, row-major.
fn g2o_order(h: &Matrix6<f64>) -> [f64; 36] {
    let perm = [3, 4, 5, 0, 1, 2];
    let mut out = [0f64; 36];
    for r in 0..6 {
        for c in 0..6 {
            out[r * 6 + c] = h[(perm[r], perm[c])];
        }
    }
    out
}

/// The query's sensor pose in the map frame: the place's pose times the relative pose.
pub fn map_pose(place_pose: &[f64; 16], relative: &Iso) -> [f64; 16] {
    se3::to_rows(&(se3::from_rows(place_pose) * relative))
}

/// The estimate among registered candidates in rank order: the first verified one, else the one
/// that fits best (None when none was registered). The engine and `eval --pose` both answer so.
pub fn choose(regs: &[Option<&Registration>]) -> Option<usize> {
    regs.iter().position(|r| r.is_some_and(|r| r.verified)).or_else(|| {
        regs.iter()
            .enumerate()
            .filter_map(|(i, r)| Some((i, (*r)?.fitness)))
            .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)))
            .map(|(i, _)| i)
    })
}

/// A seeded stream of numbers in [-0.5, 0.5) for the pose module's tests (Knuth's MMIX LCG,
/// its top 31 bits).
#[cfg(test)]
pub(crate) fn test_uniform(seed: u64) -> impl FnMut() -> f64 {
    let mut s = seed;
    move || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (s >> 33) as f64 / (1u64 << 31) as f64 - 0.5
    }
}
