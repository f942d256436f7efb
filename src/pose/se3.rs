//! Rigid transforms: nalgebra's `Isometry3<f64>` and the row-major 4 x 4 arrays of the API, the
//! exponential map of a twist, and the errors between two transforms.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};

pub type Iso = Isometry3<f64>;

/// A row-major 4 x 4 rigid transform as an isometry (the rotation re-orthonormalized).
pub fn from_rows(m: &[f64; 16]) -> Iso {
    let r = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
    let rot = Rotation3::from_matrix(&r);
    Iso::from_parts(Translation3::new(m[3], m[7], m[11]), UnitQuaternion::from_rotation_matrix(&rot))
}

/// An isometry as a row-major 4 x 4 array.
pub fn to_rows(t: &Iso) -> [f64; 16] {
    let h = t.to_homogeneous();
    let mut out = [0f64; 16];
    for r in 0..4 {
        for c in 0..4 {
            out[r * 4 + c] = h[(r, c)];
        }
    }
    out
}

/// A rotation about z by `yaw` radians.
pub fn yaw(yaw: f64) -> Iso {
    Iso::from_parts(Translation3::identity(), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw))
}

/// A translation by `(x, y, z)` metres.
pub fn translation(x: f64, y: f64, z: f64) -> Iso {
    Iso::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
}

/// `exp` of a twist `(w, v)`: rotation by the axis-angle `w`, then translation `v` (a
/// first-order split, exact in the limit of the small steps the solver takes).
pub fn exp(xi: &Vector6<f64>) -> Iso {
    let w = Vector3::new(xi[0], xi[1], xi[2]);
    let v = Vector3::new(xi[3], xi[4], xi[5]);
    Iso::from_parts(Translation3::from(v), UnitQuaternion::from_scaled_axis(w))
}

/// Translation (metres) and rotation (degrees) of `a⁻¹ b`.
pub fn errors(a: &Iso, b: &Iso) -> (f64, f64) {
    let d = a.inverse() * b;
    (d.translation.vector.norm(), d.rotation.angle().to_degrees())
}

/// The yaw (rotation about z) of a transform, radians.
pub fn yaw_of(t: &Iso) -> f64 {
    let m = t.rotation.to_rotation_matrix();
    m[(1, 0)].atan2(m[(0, 0)])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_round_trip() {
        let t = Iso::from_parts(Translation3::new(1.0, -2.0, 0.5), UnitQuaternion::from_euler_angles(0.1, -0.05, 2.5));
        let back = from_rows(&to_rows(&t));
        let (dt, dr) = errors(&t, &back);
        assert!(dt < 1e-12 && dr < 1e-9);
        assert!((yaw_of(&yaw(-3.0)) + 3.0).abs() < 1e-12);
    }
}
