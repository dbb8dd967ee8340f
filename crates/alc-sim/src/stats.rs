//! Statistics for paired strategy comparisons: the median, a percentile
//! bootstrap interval of the median of paired differences, and the
//! Wilcoxon signed-rank test.
//!
//! Everything is deterministic: the bootstrap draws from a ChaCha8 stream
//! with a fixed seed ([`BOOTSTRAP_SEED`]), so a report made twice from the
//! same runs reads the same.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Resamples of the bootstrap.
pub const BOOTSTRAP_RESAMPLES: usize = 10_000;
/// Seed of the bootstrap's ChaCha8 stream.
pub const BOOTSTRAP_SEED: u64 = 0x0a1c_5eed;
/// Up to this many non-zero differences the Wilcoxon p-value is exact;
/// above, the normal approximation.
pub const WILCOXON_EXACT_MAX: usize = 25;
/// Fewer pairs than this get no verdict ([`Verdict::TooFewPairs`]): with
/// `n` pairs the smallest two-sided exact Wilcoxon p is `2/2ⁿ`, above 5 %
/// for `n ≤ 5`, and the percentile bootstrap of so few values excludes zero
/// whenever they all have one sign (one pair is its own interval).
pub const MIN_PAIRS: usize = 6;

/// The median of the finite values of `v` (NaN when there is none).
pub fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return f64::NAN;
    }
    s.sort_by(f64::total_cmp);
    sorted_median(&s)
}

/// The median of sorted, non-empty `s`.
fn sorted_median(s: &[f64]) -> f64 {
    let n = s.len();
    if n % 2 == 1 { s[n / 2] } else { (s[n / 2 - 1] + s[n / 2]) / 2.0 }
}

/// The median of non-empty `s`, reordering it (selection, not a sort).
fn select_median(s: &mut [f64]) -> f64 {
    let n = s.len();
    let (below, &mut upper, _) = s.select_nth_unstable_by(n / 2, f64::total_cmp);
    if n % 2 == 1 {
        upper
    } else {
        let lower = below.iter().copied().max_by(f64::total_cmp).expect("n ≥ 2");
        (lower + upper) / 2.0
    }
}

/// The `p`-quantile of sorted, non-empty `s`, linear between the order
/// statistics at `(n − 1) p` (numpy's default).
fn quantile(s: &[f64], p: f64) -> f64 {
    let h = (s.len() - 1) as f64 * p.clamp(0.0, 1.0);
    let k = h.floor() as usize;
    let f = h - k as f64;
    if k + 1 >= s.len() || f == 0.0 { s[k] } else { s[k] + f * (s[k + 1] - s[k]) }
}

/// Percentile bootstrap interval at `level` (e.g. 0.95) of the median of
/// the finite values of `diffs`: `resamples` resamples with replacement of
/// the same size, drawn from ChaCha8 seeded with `seed`; the interval is the
/// `(1 − level)/2` and `(1 + level)/2` quantiles of the resampled medians
/// (linear interpolation). `None` when there is no finite value.
pub fn bootstrap_median_ci(diffs: &[f64], resamples: usize, seed: u64, level: f64) -> Option<(f64, f64)> {
    let d: Vec<f64> = diffs.iter().copied().filter(|x| x.is_finite()).collect();
    if d.is_empty() {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut sample = vec![0.0; d.len()];
    let mut medians = Vec::with_capacity(resamples.max(1));
    for _ in 0..resamples.max(1) {
        for x in &mut sample {
            *x = d[rng.random_range(0..d.len())];
        }
        medians.push(select_median(&mut sample));
    }
    medians.sort_by(f64::total_cmp);
    let tail = (1.0 - level.clamp(0.0, 1.0)) / 2.0;
    Some((quantile(&medians, tail), quantile(&medians, 1.0 - tail)))
}

/// [`bootstrap_median_ci`] at 95 % with [`BOOTSTRAP_RESAMPLES`] and
/// [`BOOTSTRAP_SEED`].
pub fn median_ci95(diffs: &[f64]) -> Option<(f64, f64)> {
    bootstrap_median_ci(diffs, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, 0.95)
}

/// A Wilcoxon signed-rank test.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Wilcoxon {
    /// Non-zero differences ranked (zeros are dropped, Wilcoxon's rule).
    pub n: usize,
    /// Sum of the ranks of the positive differences (mid-ranks for ties).
    pub w_plus: f64,
    /// Sum of the ranks of the negative differences.
    pub w_minus: f64,
    /// Two-sided p-value.
    pub p: f64,
    /// Whether `p` is exact (`n ≤` [`WILCOXON_EXACT_MAX`]) rather than the
    /// normal approximation.
    pub exact: bool,
}

/// The Wilcoxon signed-rank test of `diffs` against a median of zero,
/// two-sided. NaNs and zeros are dropped; `±∞` is allowed and ranks above
/// every finite difference (ties with the other infinities): a difference
/// whose sign is known but whose size is not.
///
/// Ranks of `|d|`, mid-ranks for ties. For `n ≤ 25` the p-value is exact:
/// the null distribution of `W+` (each rank's sign a fair coin) is
/// enumerated by counting subsets of the (doubled, hence integer)
/// mid-ranks, and `p = min(1, 2 min(P(W+ ≤ w), P(W+ ≥ w)))`; with ties this
/// is the exact conditional (permutation) distribution given the ranks.
/// Above, the normal approximation with the tie correction of the variance
/// (`n(n+1)(2n+1)/24 − Σ(t³ − t)/48`) and a continuity correction of ½
/// (scipy's `wilcoxon(method="approx", correction=True)`). `None` when no
/// difference is left.
pub fn wilcoxon(diffs: &[f64]) -> Option<Wilcoxon> {
    let mut d: Vec<f64> = diffs.iter().copied().filter(|x| !x.is_nan() && *x != 0.0).collect();
    let n = d.len();
    if n == 0 {
        return None;
    }
    d.sort_by(|a, b| a.abs().total_cmp(&b.abs()));
    // Doubled mid-ranks: a tie group over positions i..=j (0-based) holds
    // ranks i + 1 ..= j + 1, mid-rank (i + j + 2) / 2, doubled i + j + 2.
    let mut ranks2 = vec![0u64; n];
    let mut ties = Vec::new();
    let mut i = 0;
    while i < n {
        let mut j = i;
        while j + 1 < n && d[j + 1].abs() == d[i].abs() {
            j += 1;
        }
        for r in &mut ranks2[i..=j] {
            *r = (i + j + 2) as u64;
        }
        ties.push((j - i + 1) as f64);
        i = j + 1;
    }
    let w_plus2: u64 = d.iter().zip(&ranks2).filter(|(x, _)| **x > 0.0).map(|(_, r)| r).sum();
    let total2: u64 = ranks2.iter().sum();
    let (w_plus, w_minus) = (w_plus2 as f64 / 2.0, (total2 - w_plus2) as f64 / 2.0);
    let exact = n <= WILCOXON_EXACT_MAX;
    let p = if exact {
        // counts[s]: subsets of the ranks whose doubled sum is s.
        let mut counts = vec![0f64; total2 as usize + 1];
        counts[0] = 1.0;
        for &r in &ranks2 {
            let r = r as usize;
            for s in (r..counts.len()).rev() {
                counts[s] += counts[s - r];
            }
        }
        let all = 2f64.powi(n as i32);
        let w = w_plus2 as usize;
        let below: f64 = counts[..=w].iter().sum();
        let above: f64 = counts[w..].iter().sum();
        (2.0 * below.min(above) / all).min(1.0)
    } else {
        let nf = n as f64;
        let mean = nf * (nf + 1.0) / 4.0;
        let var = nf * (nf + 1.0) * (2.0 * nf + 1.0) / 24.0 - ties.iter().map(|t| t * t * t - t).sum::<f64>() / 48.0;
        if var <= 0.0 {
            1.0
        } else {
            let z = ((w_plus - mean).abs() - 0.5).max(0.0) / var.sqrt();
            (2.0 * normal_sf(z)).min(1.0)
        }
    };
    Some(Wilcoxon { n, w_plus, w_minus, p, exact })
}

/// The standard normal's upper tail `P(Z > z)`.
pub fn normal_sf(z: f64) -> f64 {
    0.5 * erfc(z / std::f64::consts::SQRT_2)
}

/// The complementary error function: the Chebyshev fit of Numerical
/// Recipes (`erfcc`), relative error below 1.2e-7 everywhere.
fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07 + t * (-1.135_203_98 + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let r = t * poly.exp();
    if x >= 0.0 { r } else { 2.0 - r }
}

/// Which sign of the paired difference `A − B` a claim says.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Claim {
    /// `A − B < 0` (e.g. A reaches 90 % sooner, A's ATE is lower).
    Negative,
    /// `A − B > 0`.
    Positive,
    /// No claim is made: the verdict only says which sign was shown.
    None,
}

/// What a paired comparison shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// The 95 % interval excludes zero on the claimed side.
    Holds,
    /// The 95 % interval excludes zero on the other side.
    Reversed,
    /// No claim; the interval lies below zero.
    Negative,
    /// No claim; the interval lies above zero.
    Positive,
    /// The interval includes zero.
    NoDifference,
    /// Fewer than [`MIN_PAIRS`] pairs (none, possibly).
    TooFewPairs,
}

impl Verdict {
    /// The verdict of interval `ci` of `pairs` pairs against `claim`:
    /// "holds" when the whole interval lies on the claimed side of zero
    /// (excluding zero), "reversed" when it lies on the other side; "too
    /// few pairs" below [`MIN_PAIRS`] or without an interval.
    pub fn of(pairs: usize, ci: Option<(f64, f64)>, claim: Claim) -> Self {
        let Some((lo, hi)) = ci.filter(|_| pairs >= MIN_PAIRS) else { return Verdict::TooFewPairs };
        let shown = if hi < 0.0 {
            Claim::Negative
        } else if lo > 0.0 {
            Claim::Positive
        } else {
            return Verdict::NoDifference;
        };
        match (claim, shown) {
            (Claim::None, Claim::Negative) => Verdict::Negative,
            (Claim::None, _) => Verdict::Positive,
            (c, s) if c == s => Verdict::Holds,
            _ => Verdict::Reversed,
        }
    }

    /// In words, as the tables write it.
    pub fn words(self) -> &'static str {
        match self {
            Verdict::Holds => "holds",
            Verdict::Reversed => "reversed",
            Verdict::Negative => "lower (no claim)",
            Verdict::Positive => "higher (no claim)",
            Verdict::NoDifference => "no difference shown",
            Verdict::TooFewPairs => "too few pairs",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_of_odd_and_even_samples() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&[]).is_nan());
        assert_eq!(median(&[f64::NAN, 5.0, f64::INFINITY]), 5.0);
    }

    #[test]
    fn wilcoxon_exact_by_hand_and_as_scipy() {
        // |d| ranks: 0.5→1, 1.0→2, 1.5→3, 2.0→4, 2.5→5, 3.5→6, 4.0→7; the
        // negatives hold ranks 1 and 2: W− = 3, W+ = 25. Subsets of
        // {1..7} with sum ≤ 3: {}, {1}, {2}, {3}, {1,2} — 5 of 128, so
        // p = 2 · 5/128 = 0.078125 (scipy.stats.wilcoxon(d,
        // method="exact") gives 0.078125, statistic 3).
        let d = [1.5, -0.5, 2.0, 3.5, -1.0, 4.0, 2.5];
        let w = wilcoxon(&d).unwrap();
        assert_eq!((w.n, w.w_plus, w.w_minus, w.exact), (7, 25.0, 3.0, true));
        assert!((w.p - 0.078125).abs() < 1e-15, "{w:?}");
        // A zero is dropped.
        let mut with_zero = d.to_vec();
        with_zero.push(0.0);
        assert_eq!(wilcoxon(&with_zero), Some(w));
        // The mirror image has the same p.
        let mirror: Vec<f64> = d.iter().map(|x| -x).collect();
        assert!((wilcoxon(&mirror).unwrap().p - 0.078125).abs() < 1e-15);
    }

    #[test]
    fn wilcoxon_exact_with_ties_by_hand() {
        // d = 1, 1, −2, 3: mid-ranks 1.5, 1.5, 3, 4, W+ = 7. Doubled ranks
        // 3, 3, 6, 8; of the 16 sign patterns the doubled W+ is ≥ 14 for
        // {6,8}, {3,3,8}, {3,6,8} twice and all: 5, and ≤ 14 for 13, so
        // p = 2 · 5/16 = 0.625 (scipy's exact also gives 0.625 here).
        let w = wilcoxon(&[1.0, 1.0, -2.0, 3.0]).unwrap();
        assert_eq!((w.w_plus, w.w_minus), (7.0, 3.0));
        assert!((w.p - 0.625).abs() < 1e-15);
        // One value: p = 1 (both tails are 1/2 and 1).
        assert_eq!(wilcoxon(&[2.0]).unwrap().p, 1.0);
        assert_eq!(wilcoxon(&[0.0, f64::NAN]), None);
    }

    #[test]
    fn wilcoxon_exact_at_25_as_scipy() {
        // 25 distinct |d|; scipy.stats.wilcoxon(z, method="exact").
        let z: Vec<f64> = (0..25)
            .map(|k: i32| f64::from((k + 1) * if (k * 7) % 5 != 0 { 1 } else { -1 }) + 0.01 * f64::from(k) * f64::from(k))
            .collect();
        let w = wilcoxon(&z).unwrap();
        assert!(w.exact);
        assert!((w.p - 0.001_154_839_992_523_193_4).abs() < 1e-15, "{w:?}");
        let mut z2 = z.clone();
        for k in [3, 8, 12, 14, 19] {
            z2[k] = -z2[k];
        }
        let w2 = wilcoxon(&z2).unwrap();
        assert!((w2.p - 0.172_958_552_837_371_83).abs() < 1e-14, "{w2:?}");
    }

    #[test]
    fn wilcoxon_normal_approximation_as_scipy() {
        // 32 differences, 2 zeros (dropped: n = 30), many ties;
        // scipy.stats.wilcoxon(x, method="approx", correction=True):
        // statistic 88, p = 0.0030417507272175195.
        let x: Vec<f64> = (0..32).map(|k: i32| f64::from((k * 37) % 23 - 7) + 0.5 * f64::from((k * 11) % 3)).collect();
        let w = wilcoxon(&x).unwrap();
        assert_eq!((w.n, w.w_minus, w.exact), (30, 88.0, false));
        assert!((w.p - 0.003_041_750_727_217_519_5).abs() / 0.003_041_75 < 1e-6, "{w:?}");
    }

    #[test]
    fn infinite_differences_rank_highest() {
        // 5 finite positives and 2 +∞: the ∞ share mid-rank 6.5, W+ = 28.
        // Doubled ranks 2, 4, 6, 8, 10, 13, 13 sum to 56, reached only when
        // every sign is positive: p = 2 · 1/128.
        let d = [1.0, 2.0, 3.0, 4.0, 5.0, f64::INFINITY, f64::INFINITY];
        let w = wilcoxon(&d).unwrap();
        assert_eq!(w.w_plus, 28.0);
        assert!((w.p - 2.0 / 128.0).abs() < 1e-15);
        // A −∞ among small positives is the largest rank, negative.
        let w = wilcoxon(&[1.0, 2.0, f64::NEG_INFINITY]).unwrap();
        assert_eq!((w.w_plus, w.w_minus), (3.0, 3.0));
    }

    #[test]
    fn normal_tail_as_scipy() {
        // scipy.stats.norm.sf / cdf.
        for (z, sf) in [(1.96, 1.0 - 0.975_002_104_851_779_5), (3.0, 0.001_349_898_031_630_093_3), (0.5, 0.308_537_538_725_986_9), (0.0, 0.5)] {
            assert!((normal_sf(z) - sf).abs() / sf < 2e-7, "{z}: {} vs {sf}", normal_sf(z));
        }
        assert!((normal_sf(-0.5) - (1.0 - 0.308_537_538_725_986_9)).abs() < 2e-7);
    }

    #[test]
    fn bootstrap_intervals() {
        // One value: every resample is it.
        assert_eq!(median_ci95(&[2.5]), Some((2.5, 2.5)));
        // Two values a < b: a resample's median is a (1/4), (a+b)/2 (1/2)
        // or b (1/4), so the 2.5 % and 97.5 % quantiles are a and b.
        assert_eq!(median_ci95(&[1.0, 3.0]), Some((1.0, 3.0)));
        // Three values 1, 2, 3: the median is 1 with probability 7/27
        // (two or three draws of 1), so the interval is [1, 3].
        assert_eq!(median_ci95(&[3.0, 1.0, 2.0]), Some((1.0, 3.0)));
        assert_eq!(median_ci95(&[f64::NAN]), None);
        // Reproducible, and inside the sample's range around its median.
        let d: Vec<f64> = (0..40).map(|k| f64::from(k % 9) - 2.0 + 0.1 * f64::from(k)).collect();
        let ci = median_ci95(&d).unwrap();
        assert_eq!(median_ci95(&d), Some(ci));
        let m = median(&d);
        assert!(ci.0 <= m && m <= ci.1 && ci.0 > -2.0 && ci.1 < 10.0, "{ci:?} {m}");
        // A different seed gives a (slightly) different interval, both
        // around the median.
        let other = bootstrap_median_ci(&d, BOOTSTRAP_RESAMPLES, 1, 0.95).unwrap();
        assert!(other.0 <= m && m <= other.1);
        // All differences positive: the interval excludes zero.
        let pos: Vec<f64> = (1..=12).map(f64::from).collect();
        let ci = median_ci95(&pos).unwrap();
        assert!(ci.0 > 0.0);
        assert_eq!(Verdict::of(12, Some(ci), Claim::Positive), Verdict::Holds);
        assert_eq!(Verdict::of(12, Some(ci), Claim::Negative), Verdict::Reversed);
        assert_eq!(Verdict::of(12, Some(ci), Claim::None), Verdict::Positive);
        assert_eq!(Verdict::of(12, Some((-1.0, 0.0)), Claim::Negative), Verdict::NoDifference);
        assert_eq!(Verdict::of(0, None, Claim::Negative), Verdict::TooFewPairs);
        // One pair is its own interval: no verdict.
        assert_eq!(Verdict::of(1, median_ci95(&[-3.0]), Claim::Negative), Verdict::TooFewPairs);
        assert_eq!(Verdict::of(MIN_PAIRS, Some(ci), Claim::Positive), Verdict::Holds);
    }
}
