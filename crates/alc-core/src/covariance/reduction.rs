//! The uncertainty reduction `ΔU` of a hypothetical loop closure
//! (Eqs. 4-6): its noise `Σ_{r,v}(l)` and `log ΔU` from `Σ_-`, at any scale.

use super::scale::ldexp;
use nalgebra::{DMatrix, SMatrix};

/// The noise `Σ_{r,v}(l)` of a hypothetical loop closure reached after a
/// travel of `l` metres (Eq. 4): the closure's own measurement noise plus
/// odometry drift growing linearly with `l`, diagonal over `(ρ, φ)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClosureNoise {
    /// Translation variance of the closure itself, m² per axis.
    pub translation_variance: f64,
    /// Rotation variance of the closure itself, rad² per axis.
    pub rotation_variance: f64,
    /// Translation variance added per metre travelled, m²/m per axis.
    pub translation_variance_per_metre: f64,
    /// Rotation variance added per metre travelled, rad²/m per axis.
    pub rotation_variance_per_metre: f64,
}

impl Default for ClosureNoise {
    fn default() -> Self {
        // σ = 5 cm and ≈1.1° for the closure; odometry drifting by σ = 5 cm
        // and ≈1° per √metre.
        Self {
            translation_variance: 0.0025,
            rotation_variance: 4e-4,
            translation_variance_per_metre: 0.0025,
            rotation_variance_per_metre: 3e-4,
        }
    }
}

impl ClosureNoise {
    /// Smallest accepted variance of the loop closure itself (m² or rad²):
    /// σ = 1 nm or 1 nrad, far below any sensor. `ΔU` grows as `Σ_l`
    /// shrinks (`ΔU ≈ det Σ_- / det Σ_l`), so with this bound a `ΔU` beyond
    /// the double range needs `Σ_-` above ~1e33 per axis in 3D (1e85 in 2D):
    /// a graph whose information leaves the relative pose unconstrained, not
    /// an overconfident closure.
    pub const MIN_VARIANCE: f64 = 1e-18;

    /// Largest accepted variance and variance per metre: with travel up to
    /// [`PlannerParams::MAX_DISTANCE`](crate::PlannerParams::MAX_DISTANCE)
    /// (1e30 m), `base + per_metre · l <= 1e270 + 1e300` is finite.
    pub const MAX_VARIANCE: f64 = 1e270;

    /// The diagonal of `Σ_{r,v}(l)` for tangent dimension `dim` (3 or 6).
    pub fn diagonal(&self, dim: usize, travel: f64) -> Vec<f64> {
        let t = self.translation_variance + self.translation_variance_per_metre * travel;
        let r = self.rotation_variance + self.rotation_variance_per_metre * travel;
        let translation_axes = if dim == 3 { 2 } else { 3 };
        (0..dim).map(|k| if k < translation_axes { t } else { r }).collect()
    }

    /// [`Self::diagonal`] for `D = dim` as a fixed-size array (no
    /// allocation).
    pub fn diagonal_fixed<const D: usize>(&self, travel: f64) -> [f64; D] {
        let t = self.translation_variance + self.translation_variance_per_metre * travel;
        let r = self.rotation_variance + self.rotation_variance_per_metre * travel;
        let translation_axes = if D == 3 { 2 } else { 3 };
        std::array::from_fn(|k| if k < translation_axes { t } else { r })
    }
}

/// `log ΔU` for Neighbor D-optimality (Eqs. 5-6):
/// `ΔU = det Σ_- / det Σ_+` with `Σ_+⁻¹ = Σ_-⁻¹ + Σ_{r,v}(l)⁻¹`, so
/// `ΔU = det Σ_- · det(Σ_-⁻¹ + Σ_l⁻¹) = det(Σ_- + Σ_l) / det Σ_l`,
/// which needs no inverse of `Σ_-` (it may be singular, e.g. for an
/// anchored keyframe) and is computed from two log-determinants.
///
/// [`log_reduction_scaled`] with no scale; `0` where it has no answer
/// (non-finite input), as always.
pub fn log_reduction(sigma_minus: &DMatrix<f64>, noise: &[f64]) -> f64 {
    let l = log_reduction_scaled(sigma_minus, 0, noise);
    if l.is_nan() { 0.0 } else { l }
}

/// `log ΔU` (Eqs. 5-6) for `Σ_- = 2^e S`, given `S`, without forming
/// `Σ_-`: `ΔU = det(2^e S + Σ_l) / det Σ_l`.
///
/// Both are multiplied by the same `2^f`, chosen so that the largest entry
/// of `2^f (2^e S + Σ_l)` is about 1 (`f = 0` when everything is within
/// `2^±500`, where this is exactly the unscaled formula):
/// `log ΔU = log det(2^(e+f) S + 2^f Σ_l) − Σ_k log(2^f σ_k)`, each
/// log-determinant from a Cholesky factor (`2 Σ log L_kk`). A ratio of
/// determinants is unchanged by a common factor, and the scaling is exact.
///
/// Returns `+∞` when `ΔU` certainly exceeds the largest double: for
/// positive semidefinite `Σ_-`,
/// `ΔU ≥ 1 + λ_max(Σ_l^{-½} Σ_- Σ_l^{-½}) ≥ 1 + max|Σ_-ij| / max σ_k`, so
/// once `log₂(max|Σ_-ij| / max σ_k) > 1025` no factorization is needed.
/// NaN when `S` or the noise is not finite (the caller reports it);
/// `0` (no reduction) where the factorization fails, which for a positive
/// semidefinite `Σ_-` plus a positive definite `Σ_l` only rounding on a
/// vanishing `Σ_-` can cause.
pub fn log_reduction_scaled(s: &DMatrix<f64>, e: i32, noise: &[f64]) -> f64 {
    if s.iter().any(|x| !x.is_finite()) || noise.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
        return f64::NAN;
    }
    let s_max = s.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let noise_max = noise.iter().fold(0.0f64, |m, &x| m.max(x));
    // log₂ of the largest entry of Σ_- and of Σ_l.
    let s_log2 = if s_max > 0.0 { f64::from(e) + s_max.log2() } else { f64::NEG_INFINITY };
    let noise_log2 = noise_max.log2();
    if s_log2 - noise_log2 > 1025.0 {
        return f64::INFINITY;
    }
    let top = s_log2.max(noise_log2);
    let f = if (-500.0..=500.0).contains(&top) { 0 } else { -(top.round() as i32) };
    let mut sum = DMatrix::from_fn(s.nrows(), s.ncols(), |r, c| ldexp(s[(r, c)], e + f));
    let mut log_det_noise = 0.0;
    for (k, &sigma) in noise.iter().enumerate() {
        let scaled = ldexp(sigma, f);
        sum[(k, k)] += scaled;
        // 2^f σ_k may be subnormal when σ is tiny next to Σ_-; its log is
        // then taken unscaled.
        log_det_noise += if scaled >= f64::MIN_POSITIVE { scaled.ln() } else { sigma.ln() + f64::from(f) * std::f64::consts::LN_2 };
    }
    let log_det_sum = match sum.cholesky() {
        Some(c) => 2.0 * c.l().diagonal().iter().map(|x| x.ln()).sum::<f64>(),
        // Σ_- is PSD and Σ_l PD, so this only happens through rounding on
        // a vanishing Σ_-: no reduction.
        None => return 0.0,
    };
    (log_det_sum - log_det_noise).max(0.0)
}

/// [`log_reduction`] with a fixed-size `Σ_-`, without allocation and
/// with one logarithm instead of `2D`: the pivots of Gaussian elimination
/// on the symmetric `Σ_- + Σ_l` are the squared diagonal of its Cholesky
/// factor, so `log ΔU = log Π_k (pivot_k / σ_k)`; equal to
/// [`log_reduction`] up to rounding, and `0` where a pivot is not positive
/// (where that one's Cholesky fails).
pub fn log_reduction_fixed<const D: usize>(sigma_minus: &SMatrix<f64, D, D>, noise: &[f64; D]) -> f64 {
    let mut a = *sigma_minus;
    for (k, &s) in noise.iter().enumerate() {
        a[(k, k)] += s;
    }
    // Each factor is about 1 + σ_-kk/σ_k: no overflow or underflow.
    let mut ratio = 1.0;
    for k in 0..D {
        let pivot = a[(k, k)];
        if pivot.is_nan() || pivot <= 0.0 {
            return 0.0;
        }
        ratio *= pivot / noise[k];
        // Lower triangle of the trailing block.
        for i in k + 1..D {
            let f = a[(i, k)] / pivot;
            for j in k + 1..=i {
                a[(i, j)] -= f * a[(j, k)];
            }
        }
    }
    ratio.ln().max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eq5_eq6_reduction_by_hand() {
        // Σ_- = diag(4, 1, 0.25), Σ_l = diag(1, 1, 0.25):
        // ΔU = det(Σ_- + Σ_l) / det Σ_l = (5 · 2 · 0.5) / (1 · 1 · 0.25) = 20.
        // Cross-check with Eq. 5: Σ_+ = (Σ_-⁻¹ + Σ_l⁻¹)⁻¹ = diag(0.8, 0.5, 0.125),
        // det Σ_- / det Σ_+ = 1 / 0.05 = 20.
        let s = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![4.0, 1.0, 0.25]));
        let lr = log_reduction(&s, &[1.0, 1.0, 0.25]);
        assert!((lr.exp() - 20.0).abs() < 1e-12);
        // A vanishing Σ_- removes nothing.
        assert_eq!(log_reduction(&DMatrix::zeros(3, 3), &[1.0, 1.0, 1.0]), 0.0);
    }

    #[test]
    fn eq6_scaled_by_hand() {
        // Eq. 6 as eq5_eq6_reduction_by_hand, Σ_- = diag(4, 1, 0.25),
        // Σ_l = diag(1, 1, 0.25): ΔU = 20. Given as S = 2^-1000 Σ_- with
        // e = 1000, and with both Σ_- and Σ_l times 2^600 (the ratio of
        // determinants is unchanged; this takes the f ≠ 0 branch).
        let s = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![4.0, 1.0, 0.25]));
        let tiny = s.map(|x| ldexp(x, -1000));
        assert!((log_reduction_scaled(&tiny, 1000, &[1.0, 1.0, 0.25]) - 20f64.ln()).abs() < 1e-14);
        let big = s.map(|x| ldexp(x, -600));
        let noise = [1.0, 1.0, 0.25].map(|x| ldexp(x, 600));
        assert!((log_reduction_scaled(&big, 1200, &noise) - 20f64.ln()).abs() < 1e-12);
        // Σ_- = 2^300 I, Σ_l = I: ΔU = (1 + 2^300)³, log ΔU = 900 ln 2 to
        // double precision (2^-300 is lost next to 1), a double (< 709.78)
        // although Σ_- need not be formed.
        let i3 = DMatrix::<f64>::identity(3, 3);
        let l = log_reduction_scaled(&i3, 300, &[1.0; 3]);
        assert!((l - 900.0 * std::f64::consts::LN_2).abs() < 1e-12, "{l}");
        // Σ_- = 2^-1100 I: ΔU = (1 + 2^-1100)³ = 1 in doubles.
        assert_eq!(log_reduction_scaled(&i3, -1100, &[1.0; 3]), 0.0);
        // Σ_- = 2^1100 I next to Σ_l = I: ΔU ≥ 1 + 2^1100 > f64::MAX.
        assert_eq!(log_reduction_scaled(&i3, 1100, &[1.0; 3]), f64::INFINITY);
        // Non-finite input has no answer.
        assert!(log_reduction_scaled(&i3.map(|_| f64::INFINITY), 0, &[1.0; 3]).is_nan());
        // With no scale it is the unscaled formula, bit for bit.
        let noise = ClosureNoise::default().diagonal(3, 2.5);
        assert_eq!(log_reduction_scaled(&s, 0, &noise).to_bits(), log_reduction(&s, &noise).to_bits());
    }

    #[test]
    fn closure_noise_grows_linearly() {
        // 0.25 + 0.5 · 2 = 1.25 m²; 0.125 + 0.0625 · 2 = 0.25 rad².
        let n = ClosureNoise { translation_variance: 0.25, rotation_variance: 0.125, translation_variance_per_metre: 0.5, rotation_variance_per_metre: 0.0625 };
        assert_eq!(n.diagonal(3, 2.0), [1.25, 1.25, 0.25]);
        assert_eq!(n.diagonal(6, 0.0), [0.25, 0.25, 0.25, 0.125, 0.125, 0.125]);
    }
}
