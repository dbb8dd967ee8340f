//! SE(2): `(x, y, θ)` errors `t2v(Z⁻¹ X_i⁻¹ X_j)` (see the [parent
//! module](super) for the conventions and the algorithm).
//!
//! Written out, with `R_k = R(θ_k)`:
//! `e_xy = R_Zᵀ (R_iᵀ (t_j − t_i) − t_Z)`, `e_θ = wrap(θ_j − θ_i − θ_Z)` —
//! the translation and the angle of the error pose taken separately (not the
//! SE(2) logarithm, whose translation part is `V(θ)⁻¹ t`), `θ` wrapped to
//! `(−π, π]`. `Ω` is over `(x, y, θ)` of the error, i.e. in `from`'s frame
//! rotated by the measurement.
//!
//! The update `X ⊕ (ρ, φ) = (R Exp(φ), t + R ρ)` is exactly
//! `X · v2t(ρ, φ)` ([`retract`]). With `Δt = R_iᵀ (t_j − t_i)`,
//! `J = [[0, −1], [1, 0]]` (the generator of SO(2)):
//! ```text
//! ∂e/∂δ_i = [ −R_Zᵀ   −R_Zᵀ J Δt ]      ∂e/∂δ_j = [ R_Zᵀ R_iᵀ R_j   0 ]
//!           [  0 0       −1      ]                [  0 0           1 ]
//! ```
//! (`R_Zᵀ R_iᵀ R_j = R(θ_j − θ_i − θ_Z)`, identity at a zero error.)
//!
//! # Cost
//!
//! On 2,000 poses and 2,533 constraints (the ignored test
//! `timing_2000_poses`, release), one iteration is ≈ 4.5 ms: linearization
//! 0.8 ms, factorization 3.4 ms (of which ≈ 2 ms was the symbolic AMD
//! analysis, which is now made once per solve and reused by every later
//! factorization), solve and `χ²` the rest. A warm re-solve takes
//! 1 iteration (≈ 5 ms), adding 100 odometry-chained poses with their
//! closures 4 (≈ 19 ms).

pub use super::{OptimizeError, OptimizeOptions, OptimizeReport};
use super::PoseGroup;
use alc_core::Cancel;
use alc_core::covariance::between_jacobians;
use alc_core::Pose;
use nalgebra::{Isometry2, Matrix3, Vector2, Vector3};
use std::f64::consts::PI;

/// A planar relative-pose constraint, `Ω` over `(x, y, θ)`.
pub type Constraint = super::Constraint<Isometry2<f64>, 3>;

/// Wraps an angle to `(−π, π]`.
pub fn wrap_angle(theta: f64) -> f64 {
    let mut a = theta.sin().atan2(theta.cos());
    if a <= -PI {
        a += 2.0 * PI;
    }
    a
}

/// `t2v`: `(x, y, θ)` of a pose, `θ` in `(−π, π]`.
pub fn t2v(pose: &Isometry2<f64>) -> Vector3<f64> {
    Vector3::new(pose.translation.x, pose.translation.y, wrap_angle(pose.rotation.angle()))
}

/// `X ⊕ δ = X · v2t(δ) = (R Exp(φ), t + R ρ)` for `δ = (ρ_x, ρ_y, φ)`: the
/// right (body-frame) update the Jacobians are taken against.
pub fn retract(pose: &Isometry2<f64>, delta: &Vector3<f64>) -> Isometry2<f64> {
    pose * Isometry2::new(Vector2::new(delta.x, delta.y), delta.z)
}

/// The error `e = t2v(Z⁻¹ X_i⁻¹ X_j)` of a constraint `Z` between `X_i`
/// (`from`) and `X_j` (`to`).
pub fn residual(from: &Isometry2<f64>, to: &Isometry2<f64>, measurement: &Isometry2<f64>) -> Vector3<f64> {
    t2v(&(measurement.inverse() * (from.inverse() * to)))
}

/// `(∂e/∂δ_i, ∂e/∂δ_j)` of [`residual`] for right perturbations
/// `X ⊕ δ` ([`retract`]); see the module docs for the closed form. Computed
/// by the service's [`between_jacobians`], whose planar conventions are
/// these.
pub fn jacobians(from: &Isometry2<f64>, to: &Isometry2<f64>, measurement: &Isometry2<f64>) -> (Matrix3<f64>, Matrix3<f64>) {
    let j = between_jacobians(&Pose::Planar(*from), &Pose::Planar(*to), Some(&Pose::Planar(*measurement)));
    (Matrix3::from_column_slice(j.from.as_slice()), Matrix3::from_column_slice(j.to.as_slice()))
}

impl PoseGroup<3> for Isometry2<f64> {
    fn residual(from: &Self, to: &Self, measurement: &Self) -> Vector3<f64> {
        residual(from, to, measurement)
    }
    fn jacobians(from: &Self, to: &Self, measurement: &Self) -> (Matrix3<f64>, Matrix3<f64>) {
        jacobians(from, to, measurement)
    }
    fn retract(&self, delta: &Vector3<f64>) -> Self {
        retract(self, delta)
    }
    fn is_finite(&self) -> bool {
        let q = self.rotation.complex();
        self.translation.x.is_finite() && self.translation.y.is_finite() && q.re.is_finite() && q.im.is_finite()
    }
}

/// `χ² = Σ eᵀ Ω e` with `e = t2v(measurement⁻¹ · poses[from]⁻¹ · poses[to])`
/// as `(x, y, θ)`, `θ` wrapped to `(−π, π]`. NaN if a constraint refers to a
/// pose out of range.
pub fn chi2(poses: &[Isometry2<f64>], constraints: &[Constraint]) -> f64 {
    super::chi2(poses, constraints)
}

/// Optimizes `poses` in place by Levenberg–Marquardt ([parent module](super));
/// `poses[fixed]` stays where it is (gauge). On error the poses are not
/// modified.
pub fn optimize(
    poses: &mut [Isometry2<f64>],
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
    use std::f64::consts::FRAC_PI_2;

    fn pose(x: f64, y: f64, theta: f64) -> Isometry2<f64> {
        Isometry2::new(Vector2::new(x, y), theta)
    }

    /// One standard normal sample by Box–Muller.
    fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
        let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
        let u2: f64 = rng.random();
        (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
    }

    #[test]
    fn hand_worked_error_and_chi2() {
        // X_i = (1, 0, π/2), X_j = (1, 2, π), Z = (1.5, 0.5, π/3).
        // X_i⁻¹ X_j: translation R(π/2)ᵀ (t_j − t_i) = R(π/2)ᵀ (0, 2) = (2, 0),
        //            angle π − π/2 = π/2.
        // Z⁻¹ (X_i⁻¹ X_j): translation R(π/3)ᵀ ((2, 0) − (1.5, 0.5))
        //   = [[½, √3/2], [−√3/2, ½]] (0.5, −0.5)
        //   = (¼ − √3/4, −√3/4 − ¼) = ((1 − √3)/4, −(1 + √3)/4)
        //   ≈ (−0.1830127, −0.6830127); angle π/2 − π/3 = π/6.
        let xi = pose(1.0, 0.0, FRAC_PI_2);
        let xj = pose(1.0, 2.0, PI);
        let z = pose(1.5, 0.5, PI / 3.0);
        let s3 = 3f64.sqrt();
        let e = residual(&xi, &xj, &z);
        let expected = Vector3::new((1.0 - s3) / 4.0, -(1.0 + s3) / 4.0, PI / 6.0);
        assert!((e - expected).abs().max() < 1e-15, "{e} vs {expected}");
        // Ω = [[4, 1, 0], [1, 1, 0], [0, 0, 9]]:
        // eᵀΩe = 4 e_x² + 2 e_x e_y + e_y² + 9 e_θ²
        //   4 e_x²    = 4 (4 − 2√3)/16 = 1 − √3/2
        //   2 e_x e_y = −2 (1 − √3)(1 + √3)/16 = −2 (−2)/16 = ¼
        //   e_y²      = (4 + 2√3)/16 = (2 + √3)/8
        //   9 e_θ²    = 9 π²/36 = π²/4
        // χ² = 1.5 − 3√3/8 + π²/4 ≈ 0.8504809 + 2.4674011 = 3.3178820.
        let omega = Matrix3::new(4.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 9.0);
        let c = Constraint { from: 0, to: 1, measurement: z, information: omega };
        let poses = [xi, xj];
        let x2 = chi2(&poses, std::slice::from_ref(&c));
        assert!((x2 - (1.5 - 3.0 * s3 / 8.0 + PI * PI / 4.0)).abs() < 1e-14, "{x2}");
        assert!((x2 - 3.3178820).abs() < 1e-7);

        // Optimizing with pose 0 fixed puts X_j at X_i Z exactly:
        // X_i Z = (t_i + R(π/2)(1.5, 0.5), π/2 + π/3) = ((1 − 0.5, 0 + 1.5), 5π/6)
        //       = (0.5, 1.5, 5π/6), and χ² = 0.
        let mut poses = [xi, xj];
        let report = optimize(&mut poses, &[c], 0, &OptimizeOptions::default()).unwrap();
        assert_eq!(poses[0], xi, "the fixed pose does not move");
        assert!((t2v(&poses[1]) - Vector3::new(0.5, 1.5, 5.0 * PI / 6.0)).abs().max() < 1e-9, "{}", t2v(&poses[1]));
        assert!(report.converged && report.final_chi2 < 1e-18, "{report:?}");
        assert_eq!(report.initial_chi2, x2);
    }

    #[test]
    fn the_angle_error_is_wrapped() {
        // Relative angle 3, measured −3: 3 − (−3) = 6 → 6 − 2π ≈ −0.2832.
        let e = residual(&pose(0.0, 0.0, 0.0), &pose(0.0, 0.0, 3.0), &pose(0.0, 0.0, -3.0));
        assert!((e.z - (6.0 - 2.0 * PI)).abs() < 1e-12, "{e}");
        assert_eq!(wrap_angle(-PI), PI);
        assert_eq!(wrap_angle(PI), PI);
        assert!((wrap_angle(7.0) - (7.0 - 2.0 * PI)).abs() < 1e-15);
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let h = 1e-6;
        let cases = [
            (pose(1.0, 2.0, 0.3), pose(2.5, 1.0, -1.2), pose(1.4, -1.3, -1.4)),
            (pose(-3.0, 0.5, 2.9), pose(4.0, -2.0, -2.9), pose(7.0, -1.0, 0.4)),
            (pose(0.0, 0.0, 0.0), pose(1.0, 0.0, 0.0), pose(1.0, 0.0, 0.0)),
        ];
        for (xi, xj, z) in cases {
            let (ja, jb) = jacobians(&xi, &xj, &z);
            let mut na = Matrix3::zeros();
            let mut nb = Matrix3::zeros();
            for k in 0..3 {
                let mut d = Vector3::zeros();
                d[k] = h;
                let diff = |a: Vector3<f64>, b: Vector3<f64>| {
                    let mut v = a - b;
                    v.z = wrap_angle(v.z);
                    v / (2.0 * h)
                };
                na.set_column(k, &diff(residual(&retract(&xi, &d), &xj, &z), residual(&retract(&xi, &-d), &xj, &z)));
                nb.set_column(k, &diff(residual(&xi, &retract(&xj, &d), &z), residual(&xi, &retract(&xj, &-d), &z)));
            }
            assert!((ja - na).abs().max() < 1e-8, "∂e/∂δ_i\n{ja}\n{na}");
            assert!((jb - nb).abs().max() < 1e-8, "∂e/∂δ_j\n{jb}\n{nb}");
        }
    }

    /// A 40-pose square loop (10 m sides, 1 m steps, left turns at the
    /// corners): ground truth, noisy odometry, and a drifted initial guess.
    fn drifted_square(seed: u64) -> (Vec<Isometry2<f64>>, Vec<Isometry2<f64>>, Vec<Constraint>) {
        let mut truth = Vec::new();
        let mut p = Isometry2::identity();
        for side in 0..4 {
            for step in 0..10 {
                truth.push(p);
                let turn = if step == 9 && side < 3 { FRAC_PI_2 } else { 0.0 };
                p *= pose(1.0, 0.0, turn);
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (sigma_xy, sigma_theta) = (0.002, 0.0005);
        let info = Matrix3::from_diagonal(&Vector3::new(
            1.0 / (sigma_xy * sigma_xy),
            1.0 / (sigma_xy * sigma_xy),
            1.0 / (sigma_theta * sigma_theta),
        ));
        let mut constraints = Vec::new();
        let mut guess = vec![truth[0]];
        for i in 0..truth.len() - 1 {
            let rel = truth[i].inverse() * truth[i + 1];
            let noise = Vector3::new(sigma_xy * gaussian(&mut rng), sigma_xy * gaussian(&mut rng), sigma_theta * gaussian(&mut rng));
            let z = retract(&rel, &noise);
            constraints.push(Constraint { from: i, to: i + 1, measurement: z, information: info });
            // A heading bias of 0.03 rad per step: 1.2 rad after the loop.
            let drifted = z * pose(0.0, 0.0, 0.03);
            let last = *guess.last().unwrap();
            guess.push(last * drifted);
        }
        // The loop closure, with the true relative pose: seen from pose 39 (at
        // (0, 1), heading −π/2), pose 0 is 1 m straight ahead, turned by +π/2.
        let last = truth.len() - 1;
        constraints.push(Constraint { from: last, to: 0, measurement: truth[last].inverse() * truth[0], information: info });
        (truth, guess, constraints)
    }

    #[test]
    fn optimizing_a_drifted_loop_recovers_the_true_poses() {
        let (truth, mut poses, constraints) = drifted_square(7);
        let error = |poses: &[Isometry2<f64>]| {
            poses.iter().zip(&truth).map(|(p, t)| (p.translation.vector - t.translation.vector).norm()).fold(0.0, f64::max)
        };
        let before = error(&poses);
        assert!(before > 5.0, "the initial guess drifts far: {before}");
        let report = optimize(&mut poses, &constraints, 0, &OptimizeOptions::default()).unwrap();
        let after = error(&poses);
        assert!(report.converged, "{report:?}");
        assert!(report.final_chi2 < 1e-3 * report.initial_chi2, "{report:?}");
        // χ² at the optimum is that of the noise, about 3 (40 constraints × 3
        // residuals − 39 poses × 3 variables); allow generously.
        assert!(report.final_chi2 < 50.0, "{report:?}");
        assert!(after < 0.05, "max position error {after} m (before {before} m)");
        assert!(after < before / 100.0);
        for (p, t) in poses.iter().zip(&truth) {
            assert!(wrap_angle(p.rotation.angle() - t.rotation.angle()).abs() < 0.01);
        }
        assert_eq!(poses[0], truth[0]);
    }

    #[test]
    fn optimum_is_not_moved_and_chi2_never_increases() {
        let (truth, _, constraints) = drifted_square(3);
        // Starting from the truth, χ² only decreases, and a second run from the
        // optimum converges at once and leaves it in place.
        let mut poses = truth.clone();
        let first = optimize(&mut poses, &constraints, 0, &OptimizeOptions::default()).unwrap();
        assert!(first.final_chi2 <= first.initial_chi2);
        let optimum = poses.clone();
        let second = optimize(&mut poses, &constraints, 0, &OptimizeOptions::default()).unwrap();
        assert!(second.converged && second.iterations <= 2, "{second:?}");
        assert!(second.final_chi2 <= first.final_chi2 * (1.0 + 1e-9));
        for (a, b) in poses.iter().zip(&optimum) {
            assert!((t2v(a) - t2v(b)).abs().max() < 1e-9);
        }
    }

    #[test]
    fn another_fixed_pose_is_the_gauge() {
        let (truth, mut poses, constraints) = drifted_square(11);
        let fixed = 20;
        let before = poses[fixed];
        optimize(&mut poses, &constraints, fixed, &OptimizeOptions::default()).unwrap();
        assert_eq!(poses[fixed], before);
        // Up to the gauge, relative poses are recovered.
        for i in 0..truth.len() - 1 {
            let est = poses[i].inverse() * poses[i + 1];
            let tru = truth[i].inverse() * truth[i + 1];
            assert!((t2v(&est) - t2v(&tru)).abs().max() < 0.01);
        }
    }

    #[test]
    fn bad_input_is_an_error_not_a_panic() {
        let (_, poses, constraints) = drifted_square(1);
        let o = OptimizeOptions::default();
        let run = |poses: &[Isometry2<f64>], constraints: &[Constraint], fixed: usize| {
            let mut p = poses.to_vec();
            let r = optimize(&mut p, constraints, fixed, &o);
            if r.is_err() {
                // Compared by their printing: NaN ≠ NaN.
                assert_eq!(format!("{p:?}"), format!("{poses:?}"), "poses untouched on error");
            }
            r
        };
        let len = poses.len();
        assert_eq!(run(&poses, &constraints, len), Err(OptimizeError::FixedOutOfRange { fixed: len, len }));
        assert_eq!(run(&[], &[], 0), Err(OptimizeError::FixedOutOfRange { fixed: 0, len: 0 }));

        let mut bad = constraints.clone();
        bad[5].to = 99;
        assert_eq!(run(&poses, &bad, 0), Err(OptimizeError::IndexOutOfRange { constraint: 5, index: 99, len }));
        assert!(chi2(&poses, &bad).is_nan());

        let mut bad = constraints.clone();
        bad[3].information[(2, 2)] = f64::NAN;
        assert_eq!(run(&poses, &bad, 0), Err(OptimizeError::NonFiniteConstraint { constraint: 3 }));
        let mut bad = constraints.clone();
        bad[4].measurement.translation.x = f64::INFINITY;
        assert_eq!(run(&poses, &bad, 0), Err(OptimizeError::NonFiniteConstraint { constraint: 4 }));

        let mut nan_poses = poses.clone();
        nan_poses[7].translation.y = f64::NAN;
        assert_eq!(run(&nan_poses, &constraints, 0), Err(OptimizeError::NonFinitePose { index: 7 }));

        // Removing odometry 9 → 10 and the loop closure cuts poses 10..39 off
        // from pose 0.
        let cut: Vec<Constraint> = constraints.iter().filter(|c| c.from != 9 && c.to != 0).cloned().collect();
        assert_eq!(run(&poses, &cut, 0), Err(OptimizeError::Disconnected { pose: 10, fixed: 0 }));
        // A pose with no constraint at all.
        let mut extra = poses.clone();
        extra.push(pose(0.0, 0.0, 0.0));
        assert_eq!(run(&extra, &constraints, 0), Err(OptimizeError::Disconnected { pose: len, fixed: 0 }));

        // A connected pose whose only constraint carries no information.
        let mut zero = constraints.clone();
        zero.push(Constraint { from: 3, to: len, measurement: pose(1.0, 0.0, 0.0), information: Matrix3::zeros() });
        assert_eq!(run(&extra, &zero, 0), Err(OptimizeError::NotPositiveDefinite { pose: len }));
        // Indefinite information.
        let mut neg = constraints.clone();
        neg[10].information = -neg[10].information;
        assert!(matches!(run(&poses, &neg, 0), Err(OptimizeError::NotPositiveDefinite { .. })));

        // Degenerate but valid: one pose, or no constraints error-free.
        let mut single = [pose(1.0, 2.0, 3.0)];
        let r = optimize(&mut single, &[], 0, &o).unwrap();
        assert!(r.converged && r.iterations == 0 && r.final_chi2 == 0.0);
        // A self-loop constraint is a constant error and changes nothing.
        let mut two = [pose(0.0, 0.0, 0.0), pose(1.0, 0.0, 0.0)];
        let cs = [
            Constraint { from: 0, to: 1, measurement: pose(1.0, 0.0, 0.0), information: Matrix3::identity() },
            Constraint { from: 1, to: 1, measurement: pose(0.5, 0.0, 0.0), information: Matrix3::identity() },
        ];
        let r = optimize(&mut two, &cs, 0, &o).unwrap();
        assert!((r.final_chi2 - 0.25).abs() < 1e-12, "{r:?}");
    }

    /// Timing on a graph the size of a long simulation run: 2,000 poses on
    /// five laps of a 400-pose circle, odometry plus 534 loop closures to the
    /// previous lap (2,533 constraints), from a drifted guess, warm, and
    /// incrementally. Prints; asserts no time.
    /// `cargo test --release --lib sim::optimize::tests::timing -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn timing_2000_poses() {
        let (n, lap) = (2000usize, 400usize);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let radius = 20.0;
        let step = 2.0 * PI / lap as f64;
        let truth: Vec<_> = (0..n)
            .map(|k| {
                let a = step * k as f64;
                let r = radius + 0.5 * (k / lap) as f64;
                pose(r * a.cos(), r * a.sin(), a + FRAC_PI_2)
            })
            .collect();
        let info = Matrix3::from_diagonal(&Vector3::new(1e4, 1e4, 1e5));
        let noisy = |rng: &mut ChaCha8Rng, rel: Isometry2<f64>| {
            retract(&rel, &Vector3::new(0.01 * gaussian(rng), 0.01 * gaussian(rng), 0.003 * gaussian(rng)))
        };
        let mut constraints = Vec::new();
        let mut guess = vec![truth[0]];
        for i in 0..n - 1 {
            let z = noisy(&mut rng, truth[i].inverse() * truth[i + 1]);
            constraints.push(Constraint { from: i, to: i + 1, measurement: z, information: info });
            let last = *guess.last().unwrap();
            guess.push(last * z * pose(0.0, 0.0, 0.002));
        }
        // A closure every third pose from the second lap on: 534.
        for i in (lap..n).step_by(3) {
            let j = i - lap + (i % 3);
            let z = noisy(&mut rng, truth[j].inverse() * truth[i]);
            constraints.push(Constraint { from: j, to: i, measurement: z, information: info });
        }
        println!("{} poses, {} constraints", n, constraints.len());
        let runs = 5;
        let mut best = std::time::Duration::MAX;
        for _ in 0..runs {
            let mut poses = guess.clone();
            let t = std::time::Instant::now();
            let report = optimize(&mut poses, &constraints, 0, &OptimizeOptions::default()).unwrap();
            best = best.min(t.elapsed());
            let err = poses.iter().zip(&truth).map(|(p, t)| (p.translation.vector - t.translation.vector).norm()).fold(0.0, f64::max);
            println!("cold: {:?}, {report:?}, max error {err:.3} m", t.elapsed());
        }
        println!("cold (4 rad of heading drift): best of {runs}: {best:?}");
        // Warm start (the simulator's case: re-optimizing after one more
        // closure from the previous optimum).
        let mut poses = guess.clone();
        optimize(&mut poses, &constraints, 0, &OptimizeOptions::default()).unwrap();
        let t = std::time::Instant::now();
        let report = optimize(&mut poses, &constraints, 0, &OptimizeOptions::default()).unwrap();
        println!("warm: {:?}, {report:?}", t.elapsed());
        // Incremental (the simulator's case): the optimum of the first 1,900
        // poses, then 100 more poses chained from biased odometry and their
        // loop closures.
        let head = 1900;
        let inside: Vec<_> = constraints.iter().filter(|c| c.from < head && c.to < head).cloned().collect();
        let mut poses = guess[..head].to_vec();
        optimize(&mut poses, &inside, 0, &OptimizeOptions::default()).unwrap();
        for c in constraints.iter().filter(|c| c.to == c.from + 1 && c.to >= head) {
            let last = *poses.last().unwrap();
            poses.push(last * c.measurement * pose(0.0, 0.0, 0.002));
        }
        let mut best = std::time::Duration::MAX;
        for _ in 0..runs {
            let mut p = poses.clone();
            let t = std::time::Instant::now();
            let report = optimize(&mut p, &constraints, 0, &OptimizeOptions::default()).unwrap();
            best = best.min(t.elapsed());
            println!("incremental (+100 poses): {:?}, {report:?}", t.elapsed());
        }
        println!("incremental: best of {runs}: {best:?}");
        let mut system = super::super::NormalEquations::<3>::new(n, 0, &constraints);
        let t = std::time::Instant::now();
        system.linearize(&poses, &constraints);
        let lin = t.elapsed();
        let t = std::time::Instant::now();
        let _f = system.factor_damped(1e-4).unwrap();
        println!("one linearization {lin:?}, one factorization {:?}", t.elapsed());
    }
}
