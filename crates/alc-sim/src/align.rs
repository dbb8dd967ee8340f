//! Trajectory alignment and the absolute trajectory error (ATE).
//!
//! An estimated trajectory lives in its own frame (its gauge: the first pose
//! the optimizer held fixed), so before comparing it with the ground truth it
//! is moved by the rigid transform that fits it best. In 2D the least-squares
//! rotation has a closed form (Horn, "Closed-form solution of absolute
//! orientation using unit quaternions", JOSA A 1987; Umeyama, "Least-squares
//! estimation of transformation parameters between two point patterns",
//! IEEE TPAMI 1991, without the scale): with centroids `ē`, `t̄` and centred
//! points `e'_i = e_i − ē`, `t'_i = t_i − t̄`,
//!
//! ```text
//! minimize Σ |R(θ) e_i + p − t_i|²
//!   ⇒ p = t̄ − R(θ) ē,
//!     θ = atan2(Σ e'_i × t'_i, Σ e'_i · t'_i)
//!       = atan2(Σ (e'_x t'_y − e'_y t'_x), Σ (e'_x t'_x + e'_y t'_y)),
//! ```
//!
//! because `Σ |R e'_i − t'_i|² = const − 2 Σ t'_iᵀ R e'_i` and
//! `Σ t'ᵀ R(θ) e' = C cos θ + S sin θ` with `C = Σ e'·t'`, `S = Σ e'×t'`,
//! maximized at `θ = atan2(S, C)`. This is the 2D case of the SVD solution
//! (`R = V diag(1, det(V Uᵀ)) Uᵀ` of `Σ e' t'ᵀ = U Σ Vᵀ`) and never yields a
//! reflection.
//!
//! The ATE (Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM
//! Systems", IROS 2012, Eq. 2 with positions only) is the RMSE after that
//! alignment: `ATE = sqrt((1/n) Σ |T e_i − t_i|²)`.

use nalgebra::{Isometry2, Point2, Vector2};

/// The rigid transform `T` (rotation + translation, no scale) minimizing
/// `Σ |T·estimate_i − truth_i|²` (2D Horn/Umeyama, closed form; module
/// docs). `None` when there are fewer than 2 points, the lengths differ or a
/// coordinate is not finite. When the rotation is undetermined (all estimate
/// points equal, or all truth points equal) the rotation is the identity
/// and `T` matches the centroids.
pub fn align_rigid(estimate: &[Point2<f64>], truth: &[Point2<f64>]) -> Option<Isometry2<f64>> {
    if estimate.len() < 2 || estimate.len() != truth.len() {
        return None;
    }
    if estimate.iter().chain(truth).any(|p| !p.x.is_finite() || !p.y.is_finite()) {
        return None;
    }
    let n = estimate.len() as f64;
    let centroid = |points: &[Point2<f64>]| points.iter().fold(Vector2::zeros(), |acc, p| acc + p.coords) / n;
    let (ce, ct) = (centroid(estimate), centroid(truth));
    let (mut c, mut s) = (0.0, 0.0);
    for (e, t) in estimate.iter().zip(truth) {
        let (e, t) = (e.coords - ce, t.coords - ct);
        c += e.x * t.x + e.y * t.y;
        s += e.x * t.y - e.y * t.x;
    }
    // atan2(0, 0) = 0: the identity when the rotation is undetermined.
    let theta = s.atan2(c);
    let rotation = nalgebra::UnitComplex::new(theta);
    let translation = ct - rotation * ce;
    Some(Isometry2::from_parts(translation.into(), rotation))
}

/// ATE: the RMSE of keyframe positions after [`align_rigid`], metres.
/// `None` when there are fewer than 2 points (or as [`align_rigid`]).
pub fn ate_rmse(estimate: &[Point2<f64>], truth: &[Point2<f64>]) -> Option<f64> {
    let t = align_rigid(estimate, truth)?;
    let sum: f64 = estimate.iter().zip(truth).map(|(e, p)| (t * e - p).norm_squared()).sum();
    Some((sum / estimate.len() as f64).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pts(v: &[(f64, f64)]) -> Vec<Point2<f64>> {
        v.iter().map(|&(x, y)| Point2::new(x, y)).collect()
    }

    #[test]
    fn a_known_rigid_motion_is_recovered_exactly() {
        let truth = pts(&[(0.0, 0.0), (3.0, 1.0), (-2.0, 4.5), (1.5, -2.0), (7.0, 7.0)]);
        // estimate = M⁻¹ · truth, so the aligning transform is M.
        for (angle, tx, ty) in [(0.7, 2.0, -3.0), (-2.9, -10.0, 0.5), (std::f64::consts::PI, 0.0, 0.0)] {
            let m = Isometry2::new(Vector2::new(tx, ty), angle);
            let estimate: Vec<_> = truth.iter().map(|p| m.inverse() * p).collect();
            let t = align_rigid(&estimate, &truth).unwrap();
            let d = (t.rotation.angle() - angle + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
            assert!(d.abs() < 1e-12, "angle {} vs {angle}", t.rotation.angle());
            assert!((t.translation.vector - m.translation.vector).abs().max() < 1e-12, "{t}");
            let ate = ate_rmse(&estimate, &truth).unwrap();
            assert!(ate < 1e-12, "{ate}");
        }
    }

    #[test]
    fn hand_worked_rmse_with_one_point_displaced() {
        // truth (−1, 0), (0, 0), (1, 0); the estimate moves the middle point
        // up by h = 0.3: (0, 0.3).
        // Centroids: t̄ = (0, 0), ē = (0, h/3) = (0, 0.1).
        // Centred estimate: (−1, −0.1), (0, 0.2), (1, −0.1); centred truth:
        // (−1, 0), (0, 0), (1, 0).
        // S = Σ e'×t' = [(−1)(0) − (−0.1)(−1)] + 0 + [(1)(0) − (−0.1)(1)]
        //   = −0.1 + 0.1 = 0, C = 1 + 0 + 1 = 2 ⇒ θ = 0, p = t̄ − ē = (0, −0.1).
        // Aligned estimate: (−1, −0.1), (0, 0.2), (1, −0.1): errors 0.1, 0.2,
        // 0.1 ⇒ RMSE = sqrt((0.01 + 0.04 + 0.01)/3) = sqrt(0.02) = h√2/3
        //   ≈ 0.1414214.
        let truth = pts(&[(-1.0, 0.0), (0.0, 0.0), (1.0, 0.0)]);
        let estimate = pts(&[(-1.0, 0.0), (0.0, 0.3), (1.0, 0.0)]);
        let t = align_rigid(&estimate, &truth).unwrap();
        assert!(t.rotation.angle().abs() < 1e-15);
        assert!((t.translation.vector - Vector2::new(0.0, -0.1)).abs().max() < 1e-15);
        let ate = ate_rmse(&estimate, &truth).unwrap();
        assert!((ate - 0.02f64.sqrt()).abs() < 1e-15, "{ate}");
        assert!((ate - 0.1414214).abs() < 1e-7);
    }

    #[test]
    fn alignment_is_optimal_against_perturbations() {
        // No nearby rigid transform does better than the closed form.
        let truth = pts(&[(0.0, 0.0), (4.0, 0.5), (4.2, 3.9), (-0.3, 4.1), (2.0, 2.0)]);
        let estimate = pts(&[(1.0, 1.1), (1.2, 5.0), (-2.8, 5.4), (-3.1, 0.9), (-1.0, 3.2)]);
        let t = align_rigid(&estimate, &truth).unwrap();
        let cost = |t: &Isometry2<f64>| estimate.iter().zip(&truth).map(|(e, p)| (t * e - p).norm_squared()).sum::<f64>();
        let best = cost(&t);
        for d in [(1e-3, 0.0, 0.0), (0.0, 1e-3, 0.0), (0.0, 0.0, 1e-3), (-1e-3, 1e-3, -1e-3)] {
            let moved = Isometry2::new(Vector2::new(d.0, d.1), d.2) * t;
            assert!(cost(&moved) > best, "{d:?}");
        }
    }

    #[test]
    fn degenerate_inputs_do_not_panic() {
        let empty: Vec<Point2<f64>> = Vec::new();
        assert_eq!(align_rigid(&empty, &empty), None);
        assert_eq!(ate_rmse(&empty, &empty), None);
        let one = pts(&[(1.0, 2.0)]);
        assert_eq!(ate_rmse(&one, &one), None);
        let two = pts(&[(1.0, 2.0), (3.0, 4.0)]);
        let three = pts(&[(1.0, 2.0), (3.0, 4.0), (5.0, 6.0)]);
        assert_eq!(align_rigid(&two, &three), None);
        assert_eq!(ate_rmse(&three, &two), None);
        let nan = pts(&[(1.0, f64::NAN), (3.0, 4.0)]);
        assert_eq!(ate_rmse(&nan, &two), None);

        // All estimate points equal: no rotation information; the centroids
        // are matched, so the ATE is the truth's spread about its centroid:
        // (1, 2), (3, 4) → deviations √2 each ⇒ RMSE √2.
        let same = pts(&[(5.0, 5.0), (5.0, 5.0)]);
        let t = align_rigid(&same, &two).unwrap();
        assert_eq!(t.rotation.angle(), 0.0);
        let ate = ate_rmse(&same, &two).unwrap();
        assert!((ate - 2f64.sqrt()).abs() < 1e-12, "{ate}");
        // Both all-equal: ATE 0.
        assert_eq!(ate_rmse(&same, &pts(&[(0.0, 1.0), (0.0, 1.0)])), Some(0.0));
    }
}
