//! Exact rescaling by powers of two: `ldexp`, the equilibrated Cholesky of
//! an edge's information and its whitener, and the system-wide scale
//! exponent chosen when the information lies outside
//! [`UNSCALED_INFORMATION`].

use nalgebra::{DMatrix, SMatrix};

/// `x · 2^e`. Exact whenever the result is a normal number (a power of two
/// only changes the exponent); applied in steps so that no intermediate
/// power of two overflows, whatever `e`.
pub fn ldexp(mut x: f64, mut e: i32) -> f64 {
    // 2^k for k in [-1022, 1023], straight from the exponent bits.
    let pow2 = |k: i32| f64::from_bits(((k + 1023) as u64) << 52);
    while e > 1023 {
        x *= pow2(1023);
        e -= 1023;
    }
    while e < -1022 {
        x *= pow2(-1022);
        e += 1022;
    }
    x * pow2(e)
}

/// `⌊log₂ x⌋` for a finite `x > 0`, subnormals included (an off-by-one at
/// exact powers of two would only make an equilibration a factor 2 off).
fn log2_floor(x: f64) -> i32 {
    x.log2().floor() as i32
}

/// Cholesky of a symmetric matrix `M` after equilibration by powers of two:
/// returns `(L̃, e)` with `M = D L̃ L̃ᵀ D`, `D = diag(2^e_i)`, where
/// `D⁻¹ M D⁻¹` has its diagonal in `[1, 4)`. `None` when `M` is not
/// (numerically) positive definite.
///
/// Positive definiteness does not depend on scale, and neither does this
/// test: a matrix whose entries are all around `1e-308` (some subnormal) or
/// `1e300` is judged exactly as the same matrix around 1 would be, because
/// the scaling is exact and the factorization then sees entries of order 1.
/// Without a power-of-two scaling nothing changes either: Cholesky commutes
/// with it, so `D L̃` is bit for bit the unequilibrated factor whenever that
/// one neither underflows nor overflows.
pub fn equilibrated_cholesky(m: &DMatrix<f64>) -> Option<(DMatrix<f64>, Vec<i32>)> {
    let n = m.nrows();
    let mut e = Vec::with_capacity(n);
    for i in 0..n {
        let d = m[(i, i)];
        if !(d.is_finite() && d > 0.0) {
            return None;
        }
        // 2^(2 e_i) <= d < 2^(2 e_i + 2).
        e.push(log2_floor(d).div_euclid(2));
    }
    let scaled = DMatrix::from_fn(n, n, |r, c| ldexp(m[(r, c)], -e[r] - e[c]));
    let chol = scaled.cholesky()?;
    Some((chol.l(), e))
}

/// `2^h Cᵀ` with `Ω = C Cᵀ`: whitens a residual with information `4^h Ω`
/// (`h` is half of [`Linearization::scale_exponent`]). From the
/// equilibrated factor, `C = D L̃`, so `Cᵀ = L̃ᵀ D`: column `j` of `L̃ᵀ`
/// times `2^(e_j + h)`. A column may underflow to zero when this edge's
/// information is more than ~1e300 times weaker than the graph's strongest
/// in that direction; it then constrains nothing numerically, and a
/// keyframe constrained only by it is reported singular.
pub(crate) fn whitener(omega: &DMatrix<f64>, half_exponent: i32) -> DMatrix<f64> {
    match equilibrated_cholesky(omega) {
        Some((l, e)) => {
            let mut w = l.transpose();
            for (j, &ej) in e.iter().enumerate() {
                for x in w.column_mut(j).iter_mut() {
                    *x = ldexp(*x, ej + half_exponent);
                }
            }
            w
        }
        // Validated information passes the same test; keep the factor out
        // rather than fail if it somehow does not.
        None => DMatrix::zeros(omega.nrows(), omega.ncols()),
    }
}

/// [`equilibrated_cholesky`] of a fixed-size `D × D` matrix, on the stack:
/// the same arithmetic (the same Cholesky, over entries scaled by the same
/// powers of two), so the same factor and exponents, bit for bit.
pub(crate) fn equilibrated_cholesky_fixed<const D: usize>(
    m: &SMatrix<f64, D, D>,
) -> Option<(SMatrix<f64, D, D>, [i32; D])> {
    let mut e = [0i32; D];
    for (i, ei) in e.iter_mut().enumerate() {
        let d = m[(i, i)];
        if !(d.is_finite() && d > 0.0) {
            return None;
        }
        *ei = log2_floor(d).div_euclid(2);
    }
    let scaled = SMatrix::<f64, D, D>::from_fn(|r, c| ldexp(m[(r, c)], -e[r] - e[c]));
    let chol = scaled.cholesky()?;
    Some((chol.l(), e))
}

/// [`whitener`] of a fixed-size information matrix, on the stack: the same
/// entries, bit for bit.
pub(crate) fn whitener_fixed<const D: usize>(omega: &SMatrix<f64, D, D>, half_exponent: i32) -> SMatrix<f64, D, D> {
    match equilibrated_cholesky_fixed(omega) {
        Some((l, e)) => {
            let mut w = l.transpose();
            for (j, &ej) in e.iter().enumerate() {
                for x in w.column_mut(j).iter_mut() {
                    *x = ldexp(*x, ej + half_exponent);
                }
            }
            w
        }
        None => SMatrix::zeros(),
    }
}

/// Largest diagonal information (of any edge in the robot's component, in
/// tangent coordinates) for which the system is factored as is: `2^±256`
/// (about `1e±77`). Within it, `Λ` (information times squared Jacobians up
/// to ~1e19 from lever arms of 1e9 m, summed over edges) and the
/// covariances solved from it stay far inside the double range, and results
/// are bit for bit those of an unscaled computation. Beyond it the system is
/// scaled by `2^k` so that its largest diagonal information lies in `[1, 4)`.
pub const UNSCALED_INFORMATION: std::ops::RangeInclusive<f64> = 8.636168555094445e-78..=1.157920892373162e77;

/// The even exponent `k` that brings the largest information `max_diag`
/// into `[1, 4)` when it lies outside [`UNSCALED_INFORMATION`]; else 0.
pub(super) fn scale_exponent(max_diag: f64) -> i32 {
    if !(max_diag.is_finite() && max_diag > 0.0) || UNSCALED_INFORMATION.contains(&max_diag) {
        0
    } else {
        -2 * log2_floor(max_diag).div_euclid(2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ldexp_is_exact_and_never_overflows_an_intermediate() {
        assert_eq!(ldexp(3.0, 4), 48.0);
        assert_eq!(ldexp(3.0, -2), 0.75);
        // 2^-1074 (the smallest subnormal) times 2^2000 = 2^926, in steps.
        assert_eq!(ldexp(f64::from_bits(1), 2000), 2f64.powi(926));
        assert_eq!(ldexp(2f64.powi(1000), -1500), 2f64.powi(-500));
        assert_eq!(ldexp(1.0, 1024), f64::INFINITY);
        assert_eq!(ldexp(1.0, -1075), 0.0);
    }

    #[test]
    fn equilibrated_cholesky_by_hand_at_any_scale() {
        // M = [[4, 2], [2, 5]] = L Lᵀ with L = [[2, 0], [1, 2]]. The diagonal
        // 4 and 5 lies in [4, 16): e = (1, 1), D = diag(2, 2), L̃ = L / 2.
        let m = DMatrix::from_row_slice(2, 2, &[4.0, 2.0, 2.0, 5.0]);
        let (l, e) = equilibrated_cholesky(&m).unwrap();
        assert_eq!(e, [1, 1]);
        assert_eq!(l, DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.5, 1.0]));
        // The same matrix times 2^-1060 (every entry subnormal) and times
        // 2^1020 (5 · 2^1020 ≈ 5.6e307, a third of f64::MAX): the same L̃,
        // exponents shifted by -530 and +510.
        for (k, shift) in [(-1060, -530), (1020, 510)] {
            let scaled = m.map(|x| ldexp(x, k));
            let (ls, es) = equilibrated_cholesky(&scaled).unwrap();
            assert_eq!(ls, l);
            assert_eq!(es, [1 + shift, 1 + shift]);
        }
        // Rows of different magnitude: [[1e300, 2], [2, 1e-300]] has
        // determinant 1 - 4 < 0; with 0.5 off the diagonal, 1 - 0.25 > 0.
        assert!(equilibrated_cholesky(&DMatrix::from_row_slice(2, 2, &[1e300, 2.0, 2.0, 1e-300])).is_none());
        assert!(equilibrated_cholesky(&DMatrix::from_row_slice(2, 2, &[1e300, 0.5, 0.5, 1e-300])).is_some());
        // Indefinite stays rejected at every scale.
        let bad = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]);
        for k in [-1070, 0, 1000] {
            assert!(equilibrated_cholesky(&bad.map(|x| ldexp(x, k))).is_none());
        }
    }

    #[test]
    fn scale_exponent_is_even_and_only_outside_the_band() {
        assert_eq!(scale_exponent(1e-3), 0);
        assert_eq!(scale_exponent(1e70), 0);
        // 1e-300 ≈ 2^-996.6: ⌊−996.6⌋ = −997, halved down to −499, k = 998,
        // and 1e-300 · 2^998 ≈ 2.67 in [1, 4).
        assert_eq!(scale_exponent(1e-300), 998);
        let k = scale_exponent(1e300);
        assert_eq!(k % 2, 0);
        assert!((1.0..4.0).contains(&ldexp(1e300, k)));
    }
}
