//! The drive: laps of a rounded-rectangle loop along the streets around one block. Session 1
//! drives forward, then forward a lane over, then in reverse, and repeats; session 2 starts
//! half a lap on, in reverse first. Every place is revisited more than 100 frames later.

use super::rng::Rng;
use super::town::BLOCK;
use std::f64::consts::{FRAC_PI_2, PI};

/// A vehicle pose on the ground: position and heading (radians, counter-clockwise from +x).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DrivePose {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
}

const CENTER: [f64; 2] = [2.5 * BLOCK, 2.5 * BLOCK];
const HALF: f64 = BLOCK / 2.0;
const CORNER: f64 = 10.0;

/// Lane offsets to the right of travel, metres.
const INNER_LANE: f64 = 2.0;
const OUTER_LANE: f64 = 5.0;

/// A loop around the block: position and heading on the centreline at arc length `s`.
fn centerline(s: f64) -> DrivePose {
    let straight = 2.0 * (HALF - CORNER);
    let arc = FRAC_PI_2 * CORNER;
    let side = straight + arc;
    let perim = 4.0 * side;
    // start at the middle of the bottom side, heading +x, counter-clockwise
    let mut s = (s + straight / 2.0).rem_euclid(perim);
    let mut k = 0;
    while s >= side {
        s -= side;
        k += 1;
    }
    // side k: a straight then a quarter arc; rotate the bottom side's geometry by k * 90 degrees
    let (lx, ly, h) = if s < straight {
        (-HALF + CORNER + s, -HALF, 0.0)
    } else {
        let a = (s - straight) / CORNER; // 0..pi/2
        let (cx, cy) = (HALF - CORNER, -HALF + CORNER);
        (cx + CORNER * a.sin(), cy - CORNER * a.cos(), a)
    };
    let rot = k as f64 * FRAC_PI_2;
    let (c, sn) = (rot.cos(), rot.sin());
    DrivePose { x: CENTER[0] + c * lx - sn * ly, y: CENTER[1] + sn * lx + c * ly, heading: h + rot }
}

/// Length of one lap.
pub fn lap_length() -> f64 {
    4.0 * (2.0 * (HALF - CORNER) + FRAC_PI_2 * CORNER)
}

/// A planned drive: one pose per frame.
pub struct Drive {
    pub poses: Vec<DrivePose>,
}

impl Drive {
    /// `frames` poses `step` metres apart (with a little speed and lane jitter from `seed`).
    pub fn plan(seed: u64, session: u64, frames: usize, step: f64) -> Drive {
        let mut rng = Rng::new(seed, &[3, session]);
        // (direction, lane offset) per lap
        let laps: &[(f64, f64)] = if session <= 1 {
            &[(1.0, INNER_LANE), (1.0, OUTER_LANE), (-1.0, INNER_LANE), (1.0, INNER_LANE)]
        } else {
            &[(-1.0, INNER_LANE), (1.0, INNER_LANE), (1.0, OUTER_LANE), (-1.0, OUTER_LANE)]
        };
        let start = if session <= 1 { 0.0 } else { lap_length() / 2.0 };
        let lap = lap_length();
        let mut poses = Vec::with_capacity(frames);
        let (mut travelled, mut lap_i) = (0.0, 0usize);
        let mut phase = rng.range(0.0, 6.0);
        for _ in 0..frames {
            let (dir, lane) = laps[lap_i % laps.len()];
            let s = start + dir * travelled;
            let c = centerline(s);
            let heading = if dir > 0.0 { c.heading } else { c.heading + PI };
            let lateral = lane + 0.2 * (phase * 0.7).sin();
            // right of travel: heading - 90 degrees
            let (rx, ry) = ((heading - FRAC_PI_2).cos(), (heading - FRAC_PI_2).sin());
            poses.push(DrivePose {
                x: c.x + lateral * rx,
                y: c.y + lateral * ry,
                heading: heading.rem_euclid(2.0 * PI),
            });
            phase += 0.1;
            travelled += step * (1.0 + 0.08 * (phase * 1.3).sin()) * rng.range(0.97, 1.03);
            if travelled >= lap {
                travelled -= lap;
                lap_i += 1;
            }
        }
        Drive { poses }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centerline_is_continuous_and_closed() {
        let l = lap_length();
        let mut prev = centerline(0.0);
        let mut s = 0.05;
        while s <= l + 1e-9 {
            let p = centerline(s);
            let jump = ((p.x - prev.x).powi(2) + (p.y - prev.y).powi(2)).sqrt();
            assert!(jump < 0.06, "jump {jump} at {s}");
            prev = p;
            s += 0.05;
        }
        let (a, b) = (centerline(0.0), centerline(l));
        assert!((a.x - b.x).abs() < 1e-9 && (a.y - b.y).abs() < 1e-9);
    }

    #[test]
    fn drives_revisit_places() {
        let d = Drive::plan(1, 1, 600, 1.0);
        let (p, q) = (d.poses[10], d.poses[10 + lap_length().round() as usize]);
        assert!(((p.x - q.x).powi(2) + (p.y - q.y).powi(2)).sqrt() < 8.0);
    }
}
