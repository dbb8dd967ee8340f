//! SE(2)/SE(3) Lie algebra of the linearization: tangent coordinates
//! `(ρ, φ)` with right perturbations, the Jacobians of between and prior
//! residuals, of the relative pose `X_r⁻¹ X_v`, and the information matrix
//! over these coordinates.

use crate::graph::{Information, Pose};
use nalgebra::{DMatrix, Isometry2, Isometry3, Matrix2, Matrix3, Matrix6, SMatrix, UnitQuaternion, Vector3};

/// Dimension of the tangent space of a pose kind.
pub(super) fn tangent_dim(pose: &Pose) -> usize {
    match pose {
        Pose::Planar(_) => 3,
        Pose::Spatial(_) => 6,
    }
}

/// `[v]×`, the cross-product matrix.
fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Inverse right Jacobian of SO(3) at `θ`:
/// `J_r⁻¹(θ) = I + ½[θ]× + (1/|θ|² − (1 + cos|θ|)/(2|θ| sin|θ|)) [θ]×²`.
pub fn so3_right_jacobian_inverse(theta: &Vector3<f64>) -> Matrix3<f64> {
    let a = theta.norm();
    let k = skew(theta);
    let c = if a < 1e-5 {
        // Series: 1/12 + a²/720 + …
        1.0 / 12.0 + a * a / 720.0
    } else {
        1.0 / (a * a) - (1.0 + a.cos()) / (2.0 * a * a.sin())
    };
    Matrix3::identity() + 0.5 * k + c * k * k
}

/// A linearized relative-pose residual: `∂e/∂δ_i` and `∂e/∂δ_j`.
#[derive(Clone, Debug, PartialEq)]
pub struct BetweenJacobians {
    /// `∂e/∂δ_i`.
    pub from: DMatrix<f64>,
    /// `∂e/∂δ_j`.
    pub to: DMatrix<f64>,
}

/// [`BetweenJacobians`] as fixed-size `D × D` matrices (`D` = 3 in 2D, 6 in
/// 3D), on the stack.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct FixedJacobians<const D: usize> {
    /// `∂e/∂δ_i`.
    pub(crate) from: SMatrix<f64, D, D>,
    /// `∂e/∂δ_j`.
    pub(crate) to: SMatrix<f64, D, D>,
}

fn heap<const D: usize>(m: &SMatrix<f64, D, D>) -> DMatrix<f64> {
    DMatrix::from_column_slice(D, D, m.as_slice())
}

/// Jacobians of the between-factor residual `e = split(Z⁻¹ X_i⁻¹ X_j)` with
/// respect to right perturbations of `X_i` and `X_j`, at the current
/// estimate. `measurement = None` means `Z = X_i⁻¹ X_j` (zero residual).
///
/// The entries are those of [`between_jacobians_planar`] and
/// [`between_jacobians_spatial`], bit for bit, copied to the heap.
pub fn between_jacobians(xi: &Pose, xj: &Pose, measurement: Option<&Pose>) -> BetweenJacobians {
    match (xi, xj) {
        (Pose::Planar(a), Pose::Planar(b)) => {
            let z = match measurement {
                Some(Pose::Planar(z)) => Some(z),
                _ => None,
            };
            let j = between_jacobians_planar(a, b, z);
            BetweenJacobians { from: heap(&j.from), to: heap(&j.to) }
        }
        (Pose::Spatial(a), Pose::Spatial(b)) => {
            let z = match measurement {
                Some(Pose::Spatial(z)) => Some(z),
                _ => None,
            };
            let j = between_jacobians_spatial(a, b, z);
            BetweenJacobians { from: heap(&j.from), to: heap(&j.to) }
        }
        // Validated graphs never mix kinds; answer something harmless.
        _ => BetweenJacobians { from: DMatrix::zeros(3, 3), to: DMatrix::zeros(3, 3) },
    }
}

/// [`between_jacobians`] for planar poses, as fixed-size matrices.
pub(crate) fn between_jacobians_planar(a: &Isometry2<f64>, b: &Isometry2<f64>, measurement: Option<&Isometry2<f64>>) -> FixedJacobians<3> {
    let ri = a.rotation.to_rotation_matrix().into_inner();
    let rj = b.rotation.to_rotation_matrix().into_inner();
    let dt = ri.transpose() * (b.translation.vector - a.translation.vector);
    let rz = match measurement {
        Some(z) => z.rotation.to_rotation_matrix().into_inner(),
        None => ri.transpose() * rj,
    };
    let rzt = rz.transpose();
    // J = [[0, -1], [1, 0]]: ∂(R(φ)ᵀ v)/∂φ = -J v.
    let jdt = Matrix2::new(0.0, -1.0, 1.0, 0.0) * dt;
    let mut from = Matrix3::zeros();
    from.fixed_view_mut::<2, 2>(0, 0).copy_from(&(-rzt));
    from.fixed_view_mut::<2, 1>(0, 2).copy_from(&(-rzt * jdt));
    from[(2, 2)] = -1.0;
    let mut to = Matrix3::zeros();
    to.fixed_view_mut::<2, 2>(0, 0).copy_from(&(rzt * ri.transpose() * rj));
    to[(2, 2)] = 1.0;
    FixedJacobians { from, to }
}

/// [`between_jacobians`] for spatial poses, as fixed-size matrices.
pub(crate) fn between_jacobians_spatial(a: &Isometry3<f64>, b: &Isometry3<f64>, measurement: Option<&Isometry3<f64>>) -> FixedJacobians<6> {
    let ri = a.rotation.to_rotation_matrix().into_inner();
    let rj = b.rotation.to_rotation_matrix().into_inner();
    let dt = ri.transpose() * (b.translation.vector - a.translation.vector);
    let qz = match measurement {
        Some(z) => z.rotation,
        None => a.rotation.inverse() * b.rotation,
    };
    let rzt = qz.to_rotation_matrix().into_inner().transpose();
    let re: UnitQuaternion<f64> = qz.inverse() * a.rotation.inverse() * b.rotation;
    let jinv = so3_right_jacobian_inverse(&re.scaled_axis());
    let mut from = Matrix6::zeros();
    from.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-rzt));
    from.fixed_view_mut::<3, 3>(0, 3).copy_from(&(rzt * skew(&dt)));
    from.fixed_view_mut::<3, 3>(3, 3).copy_from(&(-jinv * rj.transpose() * ri));
    let mut to = Matrix6::zeros();
    to.fixed_view_mut::<3, 3>(0, 0).copy_from(&(rzt * ri.transpose() * rj));
    to.fixed_view_mut::<3, 3>(3, 3).copy_from(&jinv);
    FixedJacobians { from, to }
}

/// Jacobian of a prior's residual `e = split(Z⁻¹ X_i)` with respect to a
/// right perturbation of `X_i`: [`prior_jacobian_planar`] or
/// [`prior_jacobian_spatial`], copied to the heap.
pub fn prior_jacobian(xi: &Pose, measurement: Option<&Pose>) -> DMatrix<f64> {
    match xi {
        Pose::Planar(a) => {
            let z = match measurement {
                Some(Pose::Planar(z)) => Some(z),
                _ => None,
            };
            heap(&prior_jacobian_planar(a, z))
        }
        Pose::Spatial(a) => {
            let z = match measurement {
                Some(Pose::Spatial(z)) => Some(z),
                _ => None,
            };
            heap(&prior_jacobian_spatial(a, z))
        }
    }
}

/// [`prior_jacobian`] for a planar pose, as a fixed-size matrix.
pub(crate) fn prior_jacobian_planar(a: &Isometry2<f64>, measurement: Option<&Isometry2<f64>>) -> Matrix3<f64> {
    let ri = a.rotation.to_rotation_matrix().into_inner();
    let rz = match measurement {
        Some(z) => z.rotation.to_rotation_matrix().into_inner(),
        None => ri,
    };
    let mut j = Matrix3::zeros();
    j.fixed_view_mut::<2, 2>(0, 0).copy_from(&(rz.transpose() * ri));
    j[(2, 2)] = 1.0;
    j
}

/// [`prior_jacobian`] for a spatial pose, as a fixed-size matrix.
pub(crate) fn prior_jacobian_spatial(a: &Isometry3<f64>, measurement: Option<&Isometry3<f64>>) -> Matrix6<f64> {
    let qz = match measurement {
        Some(z) => z.rotation,
        None => a.rotation,
    };
    let ri = a.rotation.to_rotation_matrix().into_inner();
    let re = qz.inverse() * a.rotation;
    let mut j = Matrix6::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(qz.to_rotation_matrix().into_inner().transpose() * ri));
    j.fixed_view_mut::<3, 3>(3, 3).copy_from(&so3_right_jacobian_inverse(&re.scaled_axis()));
    j
}

/// The information matrix over this module's tangent coordinates: as is in
/// 2D; in 3D the g2o quaternion-vector rows and columns are halved.
pub fn tangent_information(info: &Information) -> DMatrix<f64> {
    match info {
        Information::Planar(m) => heap(m),
        Information::Spatial(m) => heap(&tangent_information_spatial(m)),
    }
}

/// [`tangent_information`] of a 3D edge, as a fixed-size matrix.
pub(crate) fn tangent_information_spatial(m: &Matrix6<f64>) -> Matrix6<f64> {
    let mut d = *m;
    for k in 3..6 {
        d.row_mut(k).scale_mut(0.5);
        d.column_mut(k).scale_mut(0.5);
    }
    d
}

/// `J` of the relative pose `T = X_r⁻¹ X_v` with respect to `δ_r`
/// (`∂T/∂δ_v = I`): `-Ad(T⁻¹)` in `(ρ, φ)` coordinates,
/// `[[-R_Tᵀ, R_Tᵀ [t_T]×], [0, -R_Tᵀ]]` (2D: `[t]×φ` becomes `-φ J t`).
pub fn relative_jacobian(xr: &Pose, xv: &Pose) -> DMatrix<f64> {
    match (xr, xv) {
        (Pose::Planar(a), Pose::Planar(b)) => {
            let j = relative_jacobian_planar(a, b);
            DMatrix::from_column_slice(3, 3, j.as_slice())
        }
        (Pose::Spatial(a), Pose::Spatial(b)) => {
            let j = relative_jacobian_spatial(a, b);
            DMatrix::from_column_slice(6, 6, j.as_slice())
        }
        _ => DMatrix::zeros(3, 3),
    }
}

/// [`relative_jacobian`] for planar poses, as a fixed-size matrix.
pub fn relative_jacobian_planar(a: &Isometry2<f64>, b: &Isometry2<f64>) -> Matrix3<f64> {
    let t = a.inverse() * b;
    let rt = t.rotation.to_rotation_matrix().into_inner().transpose();
    let jt = Matrix2::new(0.0, -1.0, 1.0, 0.0) * t.translation.vector;
    let mut j = Matrix3::zeros();
    j.fixed_view_mut::<2, 2>(0, 0).copy_from(&(-rt));
    j.fixed_view_mut::<2, 1>(0, 2).copy_from(&(-rt * jt));
    j[(2, 2)] = -1.0;
    j
}

/// [`relative_jacobian`] for spatial poses, as a fixed-size matrix.
pub fn relative_jacobian_spatial(a: &Isometry3<f64>, b: &Isometry3<f64>) -> Matrix6<f64> {
    let t = a.inverse() * b;
    let rt = t.rotation.to_rotation_matrix().into_inner().transpose();
    let mut j = Matrix6::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-rt));
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(rt * skew(&t.translation.vector)));
    j.fixed_view_mut::<3, 3>(3, 3).copy_from(&(-rt));
    j
}

#[cfg(test)]
mod tests {
    use super::*;
    use super::super::test_support::{planar, spatial};
    use nalgebra::{Translation3, Vector2};
    /// The split residual of `Z⁻¹ X_i⁻¹ X_j`, for finite differences.
    fn residual(xi: &Pose, xj: &Pose, z: &Pose) -> Vec<f64> {
        match (xi, xj, z) {
            (Pose::Planar(a), Pose::Planar(b), Pose::Planar(z)) => {
                let e = z.inverse() * a.inverse() * b;
                vec![e.translation.x, e.translation.y, e.rotation.angle()]
            }
            (Pose::Spatial(a), Pose::Spatial(b), Pose::Spatial(z)) => {
                let e = z.inverse() * a.inverse() * b;
                let r = e.rotation.scaled_axis();
                vec![e.translation.x, e.translation.y, e.translation.z, r.x, r.y, r.z]
            }
            _ => unreachable!(),
        }
    }

    fn perturb(x: &Pose, delta: &[f64]) -> Pose {
        match x {
            Pose::Planar(p) => {
                let d = Isometry2::new(Vector2::new(delta[0], delta[1]), delta[2]);
                // (R Exp(φ), t + R ρ) = X · (Exp(φ), ρ).
                Pose::Planar(p * d)
            }
            Pose::Spatial(p) => {
                let d = Isometry3::from_parts(
                    Translation3::new(delta[0], delta[1], delta[2]),
                    UnitQuaternion::from_scaled_axis(Vector3::new(delta[3], delta[4], delta[5])),
                );
                Pose::Spatial(p * d)
            }
        }
    }

    fn numeric_jacobian(f: impl Fn(&[f64]) -> Vec<f64>, dim: usize) -> DMatrix<f64> {
        let h = 1e-6;
        let mut j = DMatrix::zeros(dim, dim);
        for c in 0..dim {
            let mut plus = vec![0.0; dim];
            let mut minus = vec![0.0; dim];
            plus[c] = h;
            minus[c] = -h;
            let (fp, fm) = (f(&plus), f(&minus));
            for r in 0..dim {
                j[(r, c)] = (fp[r] - fm[r]) / (2.0 * h);
            }
        }
        j
    }

    #[test]
    fn between_jacobians_match_finite_differences_in_2d_and_3d() {
        let cases = [
            (planar(0, 1.0, 2.0, 0.3).pose, planar(1, 2.5, 1.0, -1.2).pose, planar(9, 1.4, -1.3, -1.4).pose),
            (
                spatial(0, [1.0, 2.0, 0.5], [0.1, -0.2, 0.3]).pose,
                spatial(1, [2.0, 0.0, 1.0], [-0.3, 0.2, 1.1]).pose,
                spatial(9, [0.9, -2.1, 0.4], [-0.35, 0.5, 0.7]).pose,
            ),
        ];
        for (xi, xj, z) in cases {
            let dim = tangent_dim(&xi);
            let jac = between_jacobians(&xi, &xj, Some(&z));
            let ni = numeric_jacobian(|d| residual(&perturb(&xi, d), &xj, &z), dim);
            let nj = numeric_jacobian(|d| residual(&xi, &perturb(&xj, d), &z), dim);
            assert!((&jac.from - &ni).abs().max() < 1e-6, "∂e/∂δ_i\n{}\n{}", jac.from, ni);
            assert!((&jac.to - &nj).abs().max() < 1e-6, "∂e/∂δ_j\n{}\n{}", jac.to, nj);
            let jp = prior_jacobian(&xi, Some(&z));
            let np = numeric_jacobian(
                |d| {
                    let identity = match &xi {
                        Pose::Planar(_) => Pose::Planar(Isometry2::identity()),
                        Pose::Spatial(_) => Pose::Spatial(Isometry3::identity()),
                    };
                    residual(&identity, &perturb(&xi, d), &z)
                },
                dim,
            );
            assert!((&jp - &np).abs().max() < 1e-6, "prior\n{jp}\n{np}");
        }
    }

    #[test]
    fn relative_jacobian_matches_finite_differences() {
        for (xr, xv) in [
            (planar(0, 1.0, 2.0, 0.3).pose, planar(1, -2.5, 1.0, 2.2).pose),
            (spatial(0, [1.0, 2.0, 0.5], [0.1, -0.2, 0.3]).pose, spatial(1, [-2.0, 0.0, 1.0], [-0.3, 0.2, 2.1]).pose),
        ] {
            let dim = tangent_dim(&xr);
            let identity = match &xr {
                Pose::Planar(_) => Pose::Planar(Isometry2::identity()),
                Pose::Spatial(_) => Pose::Spatial(Isometry3::identity()),
            };
            // The relative pose's perturbation: split(T₀⁻¹ T(δ_r)), with
            // T = X_r⁻¹ X_v.
            let rel = |a: &Pose, b: &Pose| match (a, b) {
                (Pose::Planar(a), Pose::Planar(b)) => Pose::Planar(a.inverse() * b),
                (Pose::Spatial(a), Pose::Spatial(b)) => Pose::Spatial(a.inverse() * b),
                _ => unreachable!(),
            };
            let t0 = rel(&xr, &xv);
            let n = numeric_jacobian(|d| residual(&identity, &rel(&perturb(&xr, d), &xv), &t0), dim);
            let j = relative_jacobian(&xr, &xv);
            assert!((&j - &n).abs().max() < 1e-6, "\n{j}\n{n}");
        }
    }

    #[test]
    fn so3_right_jacobian_inverse_small_and_large_angles() {
        // At zero it is the identity; it inverts the right Jacobian
        // J_r(θ) = I - (1 - cos a)/a² [θ]× + (a - sin a)/a³ [θ]×².
        assert!((so3_right_jacobian_inverse(&Vector3::zeros()) - Matrix3::identity()).norm() < 1e-15);
        for theta in [Vector3::new(1e-7, 0.0, 2e-7), Vector3::new(0.3, -1.2, 0.8), Vector3::new(0.0, 0.0, 3.0)] {
            let a = theta.norm();
            let k = skew(&theta);
            let jr = Matrix3::identity() - (1.0 - a.cos()) / (a * a) * k + (a - a.sin()) / (a * a * a) * k * k;
            let prod = so3_right_jacobian_inverse(&theta) * jr;
            assert!((prod - Matrix3::identity()).norm() < 1e-8, "{theta}");
        }
    }

    #[test]
    fn spatial_information_is_mapped_to_rotation_vectors() {
        let m = Matrix6::from_diagonal(&nalgebra::Vector6::new(1.0, 2.0, 3.0, 400.0, 400.0, 100.0));
        let t = tangent_information(&Information::Spatial(Box::new(m)));
        assert_eq!(t.diagonal().as_slice(), [1.0, 2.0, 3.0, 100.0, 100.0, 25.0]);
    }
}
