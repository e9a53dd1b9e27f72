//! SO(3) and SE(3) on nalgebra: exponential and logarithm maps, interpolation.
//!
//! A pose is an [`Isometry3<f64>`] named by the frames it maps between (`world_from_camera`). Tangent vectors of
//! SE(3) are `[ρ; ω]` (translation part first, then rotation), with `exp([ρ; ω]) = (exp(ω), V(ω) ρ)`.

use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3, Vector6};

/// A rigid transform (rotation + translation), `a_from_b` by name.
pub type Pose = Isometry3<f64>;

/// The skew-symmetric matrix `[v]×` with `[v]× w = v × w`.
pub fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// SO(3) exponential: the rotation by angle `|ω|` about `ω / |ω|`.
pub fn so3_exp(omega: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*omega)
}

/// SO(3) logarithm: the rotation vector with angle in `[0, π]`.
pub fn so3_log(rotation: &UnitQuaternion<f64>) -> Vector3<f64> {
    rotation.scaled_axis()
}

/// The left Jacobian `V(ω)` of SO(3), which maps `ρ` to the translation of `exp([ρ; ω])`.
fn left_jacobian(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = omega.norm_squared();
    let w = hat(omega);
    let (a, b) = if theta2 < 1e-10 {
        // Taylor series of (1 - cos θ)/θ² and (θ - sin θ)/θ³.
        (0.5 - theta2 / 24.0, 1.0 / 6.0 - theta2 / 120.0)
    } else {
        let theta = theta2.sqrt();
        ((1.0 - theta.cos()) / theta2, (theta - theta.sin()) / (theta2 * theta))
    };
    Matrix3::identity() + w * a + w * w * b
}

/// The inverse of [`left_jacobian`], in closed form.
fn left_jacobian_inverse(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = omega.norm_squared();
    let w = hat(omega);
    let c = if theta2 < 1e-10 {
        1.0 / 12.0 + theta2 / 720.0
    } else {
        let theta = theta2.sqrt();
        1.0 / theta2 - (1.0 + theta.cos()) / (2.0 * theta * theta.sin())
    };
    Matrix3::identity() - w * 0.5 + w * w * c
}

/// SE(3) exponential of `xi = [ρ; ω]`.
pub fn se3_exp(xi: &Vector6<f64>) -> Pose {
    let rho = xi.fixed_rows::<3>(0).into_owned();
    let omega = xi.fixed_rows::<3>(3).into_owned();
    Isometry3::from_parts(Translation3::from(left_jacobian(&omega) * rho), so3_exp(&omega))
}

/// SE(3) logarithm, the inverse of [`se3_exp`] for rotation angles below π.
pub fn se3_log(pose: &Pose) -> Vector6<f64> {
    let omega = so3_log(&pose.rotation);
    let rho = left_jacobian_inverse(&omega) * pose.translation.vector;
    let mut xi = Vector6::zeros();
    xi.fixed_rows_mut::<3>(0).copy_from(&rho);
    xi.fixed_rows_mut::<3>(3).copy_from(&omega);
    xi
}

/// Interpolates between two poses at `s ∈ [0, 1]`: linear in translation, spherical-linear in rotation (the
/// convention of TUM's and evo's tools for ground truth between motion-capture samples).
pub fn interpolate(a: &Pose, b: &Pose, s: f64) -> Pose {
    let translation = a.translation.vector.lerp(&b.translation.vector, s);
    // slerp fails only for antipodal quaternions; pick the shorter arc by sign first.
    let qb = if a.rotation.coords.dot(&b.rotation.coords) < 0.0 {
        UnitQuaternion::new_unchecked(-b.rotation.into_inner())
    } else {
        b.rotation
    };
    let rotation = a.rotation.try_slerp(&qb, s, 1e-12).unwrap_or(a.rotation);
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

/// Rotation angle of a pose's rotation, radians in `[0, π]`.
pub fn rotation_angle(pose: &Pose) -> f64 {
    pose.rotation.angle()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn vec6() -> impl Strategy<Value = Vector6<f64>> {
        (prop::array::uniform3(-3.0f64..3.0), prop::array::uniform3(-1.7f64..1.7))
            .prop_map(|(r, w)| Vector6::new(r[0], r[1], r[2], w[0], w[1], w[2]))
    }

    proptest! {
        #[test]
        fn se3_log_exp_round_trip(xi in vec6()) {
            let back = se3_log(&se3_exp(&xi));
            prop_assert!((back - xi).norm() < 1e-9, "{xi} -> {back}");
        }

        #[test]
        fn se3_exp_log_round_trip(xi in vec6()) {
            let pose = se3_exp(&xi);
            let again = se3_exp(&se3_log(&pose));
            prop_assert!((again.to_homogeneous() - pose.to_homogeneous()).norm() < 1e-9);
        }

        #[test]
        fn exp_of_small_vectors_is_smooth(scale in 1e-9f64..1e-4) {
            let xi = Vector6::new(0.3, -0.2, 0.1, 0.5, -0.4, 0.2) * scale;
            let back = se3_log(&se3_exp(&xi));
            prop_assert!((back - xi).norm() < 1e-12 + 1e-9 * scale);
        }

        #[test]
        fn composition_is_group_action(a in vec6(), b in vec6(), p in prop::array::uniform3(-2.0f64..2.0)) {
            let (ta, tb) = (se3_exp(&a), se3_exp(&b));
            let p = nalgebra::Point3::from(p);
            let lhs = (ta * tb) * p;
            let rhs = ta * (tb * p);
            prop_assert!((lhs - rhs).norm() < 1e-9);
            let identity = ta * ta.inverse();
            prop_assert!(se3_log(&identity).norm() < 1e-9);
        }
    }

    #[test]
    fn exp_matches_matrix_exponential_series() {
        let xi = Vector6::new(0.4, -0.1, 0.7, 0.3, 0.9, -0.5);
        // Truncated power series of the 4×4 twist matrix.
        let mut twist = nalgebra::Matrix4::zeros();
        twist.fixed_view_mut::<3, 3>(0, 0).copy_from(&hat(&Vector3::new(xi[3], xi[4], xi[5])));
        twist.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::new(xi[0], xi[1], xi[2]));
        let mut term = nalgebra::Matrix4::identity();
        let mut sum = nalgebra::Matrix4::identity();
        for k in 1..30 {
            term = term * twist / k as f64;
            sum += term;
        }
        assert!((se3_exp(&xi).to_homogeneous() - sum).norm() < 1e-12);
    }

    #[test]
    fn interpolation_hits_endpoints_and_midpoint() {
        let a = se3_exp(&Vector6::new(0.0, 0.0, 0.0, 0.0, 0.0, 0.0));
        let b = Pose::from_parts(Translation3::new(2.0, 0.0, 0.0), so3_exp(&Vector3::new(0.0, 0.0, 1.0)));
        let mid = interpolate(&a, &b, 0.5);
        assert!((mid.translation.vector - nalgebra::Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
        assert!((mid.rotation.angle() - 0.5).abs() < 1e-12);
        assert!((interpolate(&a, &b, 1.0).to_homogeneous() - b.to_homogeneous()).norm() < 1e-12);
    }
}
