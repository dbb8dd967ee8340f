//! SE(3): errors `e = (t_E, Log R_E)` of `E = Z⁻¹ X_i⁻¹ X_j`, translation
//! first, then the rotation vector (see the [parent module](super) for the
//! conventions and the algorithm).
//!
//! This is g2o's `EDGE_SE3:QUAT` error up to the rotation's coordinates:
//! g2o takes the vector part `q_v` of the (positive-`w`) error quaternion,
//! `q_v = sin(|φ|/2) φ/|φ| ≈ φ/2`, so its information `Ω_g2o` (over
//! `(x, y, z, qx, qy, qz)`) becomes `Ω = S Ω_g2o S`, `S = diag(1, 1, 1, ½,
//! ½, ½)` over `(x, y, z, φ)` ([`information_from_g2o`], the service's
//! [`tangent_information`](alc_core::covariance::tangent_information)); the two
//! `χ²` agree to second order in the rotation error, and [`g2o_chi2`]
//! computes g2o's exactly, for comparison with published values.
//!
//! With `Δt = R_iᵀ (t_j − t_i)`, `R_E = R_Zᵀ R_iᵀ R_j` and `J_r⁻¹` the inverse
//! right Jacobian of SO(3) at `Log R_E`
//! ([`so3_right_jacobian_inverse`](alc_core::covariance::so3_right_jacobian_inverse)):
//! ```text
//! ∂e/∂δ_i = [ −R_Zᵀ   R_Zᵀ [Δt]×        ]   ∂e/∂δ_j = [ R_Zᵀ R_iᵀ R_j   0     ]
//!           [  0      −J_r⁻¹ R_jᵀ R_i   ]             [  0             J_r⁻¹ ]
//! ```

pub use super::{OptimizeError, OptimizeOptions, OptimizeReport};
use super::PoseGroup;
use alc_core::Cancel;
use alc_core::covariance::between_jacobians;
use alc_core::Pose;
use nalgebra::{Isometry3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};

/// A spatial relative-pose constraint, `Ω` over `(x, y, z, φ)` (the rotation
/// vector; see [`information_from_g2o`]).
pub type Constraint = super::Constraint<Isometry3<f64>, 6>;

/// `X ⊕ δ = (R Exp(φ), t + R ρ) = X · (Exp(φ), ρ)` for `δ = (ρ, φ)`.
pub fn retract(pose: &Isometry3<f64>, delta: &Vector6<f64>) -> Isometry3<f64> {
    let rho = Vector3::new(delta[0], delta[1], delta[2]);
    let phi = Vector3::new(delta[3], delta[4], delta[5]);
    pose * Isometry3::from_parts(Translation3::from(rho), UnitQuaternion::from_scaled_axis(phi))
}

/// `(t, Log R)` of a pose, the rotation vector with angle in `[0, π]`.
pub fn split(pose: &Isometry3<f64>) -> Vector6<f64> {
    let t = pose.translation.vector;
    let phi = pose.rotation.scaled_axis();
    Vector6::new(t.x, t.y, t.z, phi.x, phi.y, phi.z)
}

/// The error `e = (t_E, Log R_E)` of `E = Z⁻¹ X_i⁻¹ X_j`.
pub fn residual(from: &Isometry3<f64>, to: &Isometry3<f64>, measurement: &Isometry3<f64>) -> Vector6<f64> {
    split(&(measurement.inverse() * (from.inverse() * to)))
}

/// `(∂e/∂δ_i, ∂e/∂δ_j)` of [`residual`] for right perturbations
/// ([`retract`]), by the service's [`between_jacobians`].
pub fn jacobians(from: &Isometry3<f64>, to: &Isometry3<f64>, measurement: &Isometry3<f64>) -> (Matrix6<f64>, Matrix6<f64>) {
    let j = between_jacobians(&Pose::Spatial(*from), &Pose::Spatial(*to), Some(&Pose::Spatial(*measurement)));
    (Matrix6::from_column_slice(j.from.as_slice()), Matrix6::from_column_slice(j.to.as_slice()))
}

/// `Ω = S Ω_g2o S`, `S = diag(1, 1, 1, ½, ½, ½)`: g2o's information over
/// `(x, y, z, qx, qy, qz)` as information over `(x, y, z, φ)`.
pub fn information_from_g2o(g2o: &Matrix6<f64>) -> Matrix6<f64> {
    let s = Matrix6::from_diagonal(&Vector6::new(1.0, 1.0, 1.0, 0.5, 0.5, 0.5));
    s * g2o * s
}

impl PoseGroup<6> for Isometry3<f64> {
    fn residual(from: &Self, to: &Self, measurement: &Self) -> Vector6<f64> {
        residual(from, to, measurement)
    }
    fn jacobians(from: &Self, to: &Self, measurement: &Self) -> (Matrix6<f64>, Matrix6<f64>) {
        jacobians(from, to, measurement)
    }
    fn retract(&self, delta: &Vector6<f64>) -> Self {
        retract(self, delta)
    }
    fn is_finite(&self) -> bool {
        let q = self.rotation.quaternion();
        self.translation.vector.iter().all(|v| v.is_finite()) && q.coords.iter().all(|v| v.is_finite())
    }
}

/// `χ² = Σ eᵀ Ω e` over [`residual`]. NaN if a constraint refers to a pose
/// out of range.
pub fn chi2(poses: &[Isometry3<f64>], constraints: &[Constraint]) -> f64 {
    super::chi2(poses, constraints)
}

/// g2o's `χ²` of the same constraints: the error `(t_E, q_v)` with the
/// error quaternion's vector part (`w ≥ 0`) and the information mapped back
/// to g2o's coordinates (`S⁻¹ Ω S⁻¹`, the inverse of
/// [`information_from_g2o`]). NaN if a constraint refers to a pose out of
/// range.
pub fn g2o_chi2(poses: &[Isometry3<f64>], constraints: &[Constraint]) -> f64 {
    let s_inv = Matrix6::from_diagonal(&Vector6::new(1.0, 1.0, 1.0, 2.0, 2.0, 2.0));
    let mut sum = 0.0;
    for c in constraints {
        let (Some(a), Some(b)) = (poses.get(c.from), poses.get(c.to)) else {
            return f64::NAN;
        };
        let e = c.measurement.inverse() * (a.inverse() * b);
        let q = e.rotation.quaternion();
        let sign = if q.w < 0.0 { -1.0 } else { 1.0 };
        let t = e.translation.vector;
        let v = Vector6::new(t.x, t.y, t.z, sign * q.i, sign * q.j, sign * q.k);
        sum += v.dot(&(s_inv * c.information * s_inv * v));
    }
    sum
}

/// Optimizes `poses` in place by Levenberg–Marquardt ([parent module](super));
/// `poses[fixed]` stays where it is (gauge). On error the poses are not
/// modified.
pub fn optimize(
    poses: &mut [Isometry3<f64>],
    constraints: &[Constraint],
    fixed: usize,
    options: &OptimizeOptions,
) -> Result<OptimizeReport, OptimizeError> {
    super::levenberg_marquardt(poses, constraints, fixed, options, &Cancel::new())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn pose(x: f64, y: f64, z: f64, roll: f64, pitch: f64, yaw: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::from_euler_angles(roll, pitch, yaw))
    }

    fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
        let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
        let u2: f64 = rng.random();
        (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
    }

    #[test]
    fn hand_worked_residual_of_a_perturbed_loop_closure() {
        // The unit square walked counter-clockwise, turning left by π/2 at
        // each corner: p3 = (0, 1, 0) with yaw 3π/2, p0 the origin. Seen from
        // p3, p0 is 1 m ahead, turned by +π/2. The closure measures
        // Z = 1.3 m ahead, turned by π/2 + 0.1.
        // E = Z⁻¹ p3⁻¹ p0: t_E = R_Zᵀ ((1, 0, 0) − (1.3, 0, 0)) = R_z(−(π/2 + 0.1)) (−0.3, 0, 0)
        //   = (0.3 sin 0.1, 0.3 cos 0.1, 0); R_E = R_z(−0.1), Log R_E = (0, 0, −0.1).
        let p3 = pose(0.0, 1.0, 0.0, 0.0, 0.0, 3.0 * FRAC_PI_2);
        let p0 = Isometry3::identity();
        let z = pose(1.3, 0.0, 0.0, 0.0, 0.0, FRAC_PI_2 + 0.1);
        let e = residual(&p3, &p0, &z);
        let expected = Vector6::new(0.3 * 0.1f64.sin(), 0.3 * 0.1f64.cos(), 0.0, 0.0, 0.0, -0.1);
        assert!((e - expected).abs().max() < 1e-14, "{e} vs {expected}");
        // Ω = diag(1, 2, 3, 4, 5, 6): χ² = 0.09 sin² 0.1 + 0.18 cos² 0.1 + 6 · 0.01
        //   = 0.09 + 0.09 cos² 0.1 + 0.06 ≈ 0.2391044.
        let omega = Matrix6::from_diagonal(&Vector6::new(1.0, 2.0, 3.0, 4.0, 5.0, 6.0));
        let c = Constraint { from: 0, to: 1, measurement: z, information: omega };
        let x2 = chi2(&[p3, p0], std::slice::from_ref(&c));
        assert!((x2 - (0.15 + 0.09 * 0.1f64.cos().powi(2))).abs() < 1e-14, "{x2}");
        // g2o's χ²: q_v = (0, 0, −sin 0.05), information 4 · 6 = 24 on qz:
        // 0.09 + 0.09 cos² 0.1 + 24 sin² 0.05 — equal to second order.
        let g = g2o_chi2(&[p3, p0], std::slice::from_ref(&c));
        assert!((g - (0.09 + 0.09 * 0.1f64.cos().powi(2) + 24.0 * 0.05f64.sin().powi(2))).abs() < 1e-14, "{g}");
        assert!((g - x2).abs() < 1e-4);
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let h = 1e-6;
        let cases = [
            (pose(1.0, 2.0, 0.5, 0.3, -0.2, 0.1), pose(2.5, 1.0, -1.0, -1.2, 0.4, 2.0), pose(1.4, -1.3, 0.2, 0.1, 0.2, 1.9)),
            (pose(-3.0, 0.5, 2.0, 2.9, 0.1, -2.9), pose(4.0, -2.0, 1.0, -2.9, -0.3, 2.9), pose(7.0, -1.0, 0.0, 0.4, 0.0, 0.2)),
            (Isometry3::identity(), pose(1.0, 0.0, 0.0, 0.0, 0.0, 0.0), pose(1.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
        ];
        for (xi, xj, z) in cases {
            let (ja, jb) = jacobians(&xi, &xj, &z);
            let mut na = Matrix6::zeros();
            let mut nb = Matrix6::zeros();
            for k in 0..6 {
                let mut d = Vector6::zeros();
                d[k] = h;
                // Differences of the error pose taken on the group, so a
                // rotation vector near π does not flip.
                let diff = |a: Isometry3<f64>, b: Isometry3<f64>| {
                    let (ea, eb) = (z.inverse() * a, z.inverse() * b);
                    let dt = (ea.translation.vector - eb.translation.vector) / (2.0 * h);
                    let dr = ((eb.rotation.inverse() * ea.rotation).scaled_axis()) / (2.0 * h);
                    (dt, dr)
                };
                let (dt, dr) = diff(retract(&xi, &d).inverse() * xj, retract(&xi, &-d).inverse() * xj);
                let (dtb, drb) = diff(xi.inverse() * retract(&xj, &d), xi.inverse() * retract(&xj, &-d));
                // d Log R_E = J_r⁻¹ (R_E⁻¹ dR_E) on the rotation rows.
                let e = z.inverse() * xi.inverse() * xj;
                let jinv = alc_core::covariance::so3_right_jacobian_inverse(&e.rotation.scaled_axis());
                na.fixed_view_mut::<3, 1>(0, k).copy_from(&dt);
                na.fixed_view_mut::<3, 1>(3, k).copy_from(&(jinv * dr));
                nb.fixed_view_mut::<3, 1>(0, k).copy_from(&dtb);
                nb.fixed_view_mut::<3, 1>(3, k).copy_from(&(jinv * drb));
            }
            assert!((ja - na).abs().max() < 1e-6, "∂e/∂δ_i\n{ja}\n{na}");
            assert!((jb - nb).abs().max() < 1e-6, "∂e/∂δ_j\n{jb}\n{nb}");
            // And directly on the residual where the rotation vector is far
            // from π (no branch switch): central differences of `residual`.
            let mut direct = Matrix6::zeros();
            for k in 0..6 {
                let mut d = Vector6::zeros();
                d[k] = h;
                direct.set_column(k, &((residual(&xi, &retract(&xj, &d), &z) - residual(&xi, &retract(&xj, &-d), &z)) / (2.0 * h)));
            }
            if residual(&xi, &xj, &z).fixed_rows::<3>(3).norm() < 3.0 {
                assert!((jb - direct).abs().max() < 1e-6, "direct ∂e/∂δ_j\n{jb}\n{direct}");
            }
        }
    }

    /// A 3D helix of 60 poses (3 turns of 20, rising 0.1 m a step), odometry
    /// between consecutive poses and loop closures between turns, with
    /// small noise; the initial guess chains biased odometry.
    fn drifted_helix(seed: u64) -> (Vec<Isometry3<f64>>, Vec<Isometry3<f64>>, Vec<Constraint>) {
        let (n, lap) = (60usize, 20usize);
        let truth: Vec<_> = (0..n)
            .map(|k| {
                let a = 2.0 * PI * k as f64 / lap as f64;
                pose(5.0 * a.cos(), 5.0 * a.sin(), 0.1 * k as f64, 0.05 * a.sin(), 0.02, a + FRAC_PI_2)
            })
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (st, sr) = (0.002, 0.0005);
        let info = Matrix6::from_diagonal(&Vector6::new(
            1.0 / (st * st),
            1.0 / (st * st),
            1.0 / (st * st),
            1.0 / (sr * sr),
            1.0 / (sr * sr),
            1.0 / (sr * sr),
        ));
        let mut noisy = |rel: Isometry3<f64>| {
            let d = Vector6::new(
                st * gaussian(&mut rng),
                st * gaussian(&mut rng),
                st * gaussian(&mut rng),
                sr * gaussian(&mut rng),
                sr * gaussian(&mut rng),
                sr * gaussian(&mut rng),
            );
            retract(&rel, &d)
        };
        let mut constraints = Vec::new();
        let mut guess = vec![truth[0]];
        for i in 0..n - 1 {
            let z = noisy(truth[i].inverse() * truth[i + 1]);
            constraints.push(Constraint { from: i, to: i + 1, measurement: z, information: info });
            // A bias of 0.02 rad of roll and yaw per step.
            let last = *guess.last().unwrap();
            guess.push(last * z * pose(0.0, 0.0, 0.0, 0.02, 0.0, 0.02));
        }
        for i in (lap..n).step_by(2) {
            let j = i - lap;
            let z = noisy(truth[j].inverse() * truth[i]);
            constraints.push(Constraint { from: j, to: i, measurement: z, information: info });
        }
        (truth, guess, constraints)
    }

    #[test]
    fn optimizing_a_drifted_helix_recovers_the_true_poses() {
        let (truth, mut poses, constraints) = drifted_helix(7);
        let error = |poses: &[Isometry3<f64>]| {
            poses.iter().zip(&truth).map(|(p, t)| (p.translation.vector - t.translation.vector).norm()).fold(0.0, f64::max)
        };
        let before = error(&poses);
        assert!(before > 5.0, "the initial guess drifts far: {before}");
        let report = optimize(&mut poses, &constraints, 0, &OptimizeOptions::default()).unwrap();
        let after = error(&poses);
        assert!(report.converged, "{report:?}");
        // χ² at the optimum is that of the noise: about 89 × 6 − 59 × 6 = 180.
        assert!(report.final_chi2 < 400.0 && report.final_chi2 < 1e-4 * report.initial_chi2, "{report:?}");
        assert!(after < 0.05, "max position error {after} m (before {before} m)");
        for (p, t) in poses.iter().zip(&truth) {
            assert!(p.rotation.angle_to(&t.rotation) < 0.01);
        }
        assert_eq!(poses[0], truth[0], "the fixed pose does not move");
        // A second run from the optimum stays there.
        let optimum = poses.clone();
        let again = optimize(&mut poses, &constraints, 0, &OptimizeOptions::default()).unwrap();
        assert!(again.converged && again.iterations <= 2 && again.final_chi2 <= report.final_chi2 * (1.0 + 1e-9), "{again:?}");
        for (a, b) in poses.iter().zip(&optimum) {
            assert!((split(&a.inv_mul(b))).abs().max() < 1e-8);
        }
    }

    #[test]
    fn bad_input_is_an_error_and_cancel_stops() {
        let (_, poses, constraints) = drifted_helix(1);
        let o = OptimizeOptions::default();
        let len = poses.len();
        let mut p = poses.clone();
        assert_eq!(optimize(&mut p, &constraints, len, &o), Err(OptimizeError::FixedOutOfRange { fixed: len, len }));
        let mut bad = constraints.clone();
        bad[2].information[(4, 4)] = f64::NAN;
        assert_eq!(optimize(&mut p, &bad, 0, &o), Err(OptimizeError::NonFiniteConstraint { constraint: 2 }));
        let cut: Vec<Constraint> = constraints.iter().filter(|c| c.from != 29 && c.to != 30).cloned().collect();
        let cut: Vec<Constraint> = cut.into_iter().filter(|c| !(c.from < 30 && c.to >= 30)).collect();
        assert_eq!(optimize(&mut p, &cut, 0, &o), Err(OptimizeError::Disconnected { pose: 30, fixed: 0 }));
        // A pose whose only constraint carries no information.
        let mut extra = poses.clone();
        extra.push(Isometry3::identity());
        let mut zero = constraints.clone();
        zero.push(Constraint { from: 3, to: len, measurement: Isometry3::identity(), information: Matrix6::zeros() });
        assert_eq!(optimize(&mut extra, &zero, 0, &o), Err(OptimizeError::NotPositiveDefinite { pose: len }));
        assert_eq!(format!("{p:?}"), format!("{poses:?}"), "poses untouched on error");
        let cancel = Cancel::new();
        cancel.cancel();
        assert_eq!(super::super::levenberg_marquardt(&mut p, &constraints, 0, &o, &cancel), Err(OptimizeError::Cancelled));
    }
}
