//! Least-squares alignment of two point sets (Umeyama 1991, the closed form evo and TUM's tools use).

use nalgebra::{Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::Pose;

/// A similarity transform `x ↦ s R x + t` that maps the source set onto the target set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    /// Rotation and translation.
    pub target_from_source: Pose,
    /// Scale (1 for a rigid alignment).
    pub scale: f64,
}

impl Alignment {
    /// Applies the alignment to a point.
    pub fn apply(&self, p: &Point3<f64>) -> Point3<f64> {
        let rotated = self.target_from_source.rotation * (p.coords * self.scale);
        Point3::from(rotated + self.target_from_source.translation.vector)
    }
}

/// The rotation, translation (and, with `with_scale`, scale) minimising `Σ |target_i − (s R source_i + t)|²`.
/// `None` for fewer than 3 pairs or a degenerate (collinear) source set.
pub fn umeyama(source: &[Point3<f64>], target: &[Point3<f64>], with_scale: bool) -> Option<Alignment> {
    let n = source.len();
    if n < 3 || target.len() != n {
        return None;
    }
    let mean = |pts: &[Point3<f64>]| pts.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n as f64;
    let (mu_s, mu_t) = (mean(source), mean(target));
    let mut covariance = Matrix3::zeros();
    let mut source_variance = 0.0;
    for (s, t) in source.iter().zip(target) {
        let (ds, dt) = (s.coords - mu_s, t.coords - mu_t);
        covariance += dt * ds.transpose();
        source_variance += ds.norm_squared();
    }
    covariance /= n as f64;
    source_variance /= n as f64;
    let svd = covariance.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut signs = Vector3::new(1.0, 1.0, 1.0);
    if u.determinant() * v_t.determinant() < 0.0 {
        signs.z = -1.0;
    }
    // The rotation is unique only if at most one singular value vanishes.
    let mut singular = svd.singular_values;
    let order_tol = singular.max() * 1e-12;
    if singular.iter().filter(|&&s| s <= order_tol).count() > 1 {
        return None;
    }
    let r = u * Matrix3::from_diagonal(&signs) * v_t;
    let scale = if with_scale {
        singular.component_mul_assign(&signs);
        singular.sum() / source_variance
    } else {
        1.0
    };
    let t = mu_t - r * mu_s * scale;
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Some(Alignment { target_from_source: Pose::from_parts(Translation3::from(t), rotation), scale })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::se3::se3_exp;
    use nalgebra::Vector6;
    use proptest::prelude::*;

    fn cloud(seed: u64, n: usize) -> Vec<Point3<f64>> {
        // A small deterministic generator keeps the test free of extra dependencies.
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let mut next = move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) * 4.0 - 2.0
        };
        (0..n).map(|_| Point3::new(next(), next(), next())).collect()
    }

    proptest! {
        #[test]
        fn recovers_a_random_rigid_transform_exactly(
            seed in 0u64..8999,
            xi in prop::array::uniform6(-2.5f64..2.5),
        ) {
            let truth = se3_exp(&Vector6::from_row_slice(&xi));
            let source = cloud(seed, 50);
            let target: Vec<_> = source.iter().map(|p| truth * p).collect();
            let found = umeyama(&source, &target, false).unwrap();
            prop_assert!((found.target_from_source.to_homogeneous() - truth.to_homogeneous()).norm() < 1e-9);
            prop_assert_eq!(found.scale, 1.0);
        }

        #[test]
        fn recovers_scale_when_asked(seed in 0u64..8999, s in 0.2f64..5.0) {
            let truth = se3_exp(&Vector6::new(0.3, -1.0, 2.0, 0.4, -0.2, 1.1));
            let source = cloud(seed, 20);
            let target: Vec<_> = source.iter().map(|p| truth * Point3::from(p.coords * s)).collect();
            let found = umeyama(&source, &target, true).unwrap();
            prop_assert!((found.scale - s).abs() < 1e-9);
            for (p, q) in source.iter().zip(&target) {
                prop_assert!((found.apply(p) - q).norm() < 1e-9);
            }
        }
    }

    #[test]
    fn reflection_is_never_returned_and_degenerate_sets_are_refused() {
        let source = cloud(7, 10);
        // A mirrored copy: the best proper rotation cannot map it exactly, but must stay a rotation.
        let mirrored: Vec<_> = source.iter().map(|p| Point3::new(-p.x, p.y, p.z)).collect();
        let found = umeyama(&source, &mirrored, false).unwrap();
        assert!((found.target_from_source.rotation.to_rotation_matrix().matrix().determinant() - 1.0).abs() < 1e-9);
        let line: Vec<_> = (0..5).map(|i| Point3::new(i as f64, 0.0, 0.0)).collect();
        assert!(umeyama(&line, &line, false).is_none());
        assert!(umeyama(&source[..2], &source[..2], false).is_none());
    }
}
