//! The one number formatter of the CLI's human-readable output: the
//! tables of `alc target`/`alc trigger` ([`crate::table`]) and the panel
//! of `alc render` ([`crate::render`]).
//!
//! Ordinary magnitudes are plain decimals with thousands separators
//! (`6.405`, `1,234.57`); values of a million or more, and values that are
//! not zero but would round to zero at the requested decimals, are written
//! in scientific notation with three significant digits (`3.46e18`,
//! `4.00e-7`), so that a determinant ratio of 10¹⁸ never becomes a
//! 19-digit fixed-point number that runs out of its column or panel. No
//! text is longer than [`MAX_NUMBER_CHARS`].

/// Longest text [`number`] and [`count`] write, characters
/// (`-999,999.999`, three decimals; `-1.23e-300`).
pub const MAX_NUMBER_CHARS: usize = 12;

/// Most decimals [`number`] writes: more would not fit
/// [`MAX_NUMBER_CHARS`].
pub const MAX_DECIMALS: usize = 3;

/// From this magnitude on, [`number`] writes scientific notation.
const SCIENTIFIC_FROM: f64 = 1e6;

/// From this count on, [`count`] writes scientific notation.
const SCIENTIFIC_COUNT_FROM: u64 = 1_000_000_000;

/// `v` with `decimals` decimals (at most [`MAX_DECIMALS`]) and thousands
/// separators while `|v|` rounds below 10⁶; in scientific notation with
/// three significant digits when it is larger, or when it is not zero but
/// would show as zero; `—` when it is not finite.
#[must_use]
pub fn number(v: f64, decimals: usize) -> String {
    let decimals = decimals.min(MAX_DECIMALS);
    if !v.is_finite() {
        return "—".to_owned();
    }
    let fixed = format!("{:.decimals$}", v.abs());
    let a: f64 = fixed.parse().unwrap_or(f64::INFINITY);
    // Rounded to `decimals`, a non-zero value that became 0 has lost
    // every digit; one that reached 10⁶ has too many.
    if a >= SCIENTIFIC_FROM || (a == 0.0 && v != 0.0) {
        return scientific(v);
    }
    let (int, frac) = fixed.split_once('.').unwrap_or((fixed.as_str(), ""));
    let mut out = String::with_capacity(fixed.len() + 4);
    // A value that rounds to zero has no sign (only -0.0 gets here).
    if v < 0.0 && a != 0.0 {
        out.push('-');
    }
    out.push_str(&group_thousands(int));
    if !frac.is_empty() {
        out.push('.');
        out.push_str(frac);
    }
    out
}

/// `v` or `default` when it is unset; see [`number`].
#[must_use]
pub fn optional(v: Option<f64>, decimals: usize, default: &str) -> String {
    v.map_or_else(|| default.to_owned(), |v| number(v, decimals))
}

/// A count with thousands separators (`12,345`), in scientific notation
/// from 10⁹ on (`1.84e19`).
#[must_use]
pub fn count(n: u64) -> String {
    if n >= SCIENTIFIC_COUNT_FROM { scientific(n as f64) } else { group_thousands(&n.to_string()) }
}

/// Three significant digits and a decimal exponent: `1.23e18`, `-4.00e-7`.
fn scientific(v: f64) -> String {
    format!("{v:.2e}")
}

/// Digits with a comma every three from the right.
fn group_thousands(digits: &str) -> String {
    let mut out = String::with_capacity(digits.len() + digits.len() / 3);
    for (k, ch) in digits.chars().enumerate() {
        if k > 0 && (digits.len() - k).is_multiple_of(3) {
            out.push(',');
        }
        out.push(ch);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ordinary_magnitudes_are_plain_decimals() {
        let cases = [
            (0.0, 3, "0.000"),
            (6.4049, 3, "6.405"),
            (-0.006, 2, "-0.01"),
            (-0.0, 1, "0.0"),
            (1234.5678, 2, "1,234.57"),
            (-999_999.4, 1, "-999,999.4"),
            (-999_999.999_4, 3, "-999,999.999"),
            (123.0, 9, "123.000"),
            (42.0, 0, "42"),
            (100_000.0, 0, "100,000"),
        ];
        for (v, decimals, expected) in cases {
            assert_eq!(number(v, decimals), expected, "{v} with {decimals} decimals");
        }
    }

    #[test]
    fn huge_and_tiny_values_are_scientific() {
        let cases = [
            // The ΔU and R of the garage graph.
            (3_459_490_233_593_869_312.0, 3, "3.46e18"),
            (1_565_109_525_729_001_728.0, 3, "1.57e18"),
            (999_999.6, 0, "1.00e6"),
            (999_999.999_6, 3, "1.00e6"),
            (1.0e6, 2, "1.00e6"),
            (-9.87e21, 3, "-9.87e21"),
            (f64::MAX, 3, "1.80e308"),
            (-0.0001, 3, "-1.00e-4"),
            (0.0004, 3, "4.00e-4"),
            (-0.004, 2, "-4.00e-3"),
            (-2.5e-300, 3, "-2.50e-300"),
            (5e-324, 3, "4.94e-324"),
        ];
        for (v, decimals, expected) in cases {
            assert_eq!(number(v, decimals), expected, "{v} with {decimals} decimals");
        }
    }

    #[test]
    fn nothing_is_longer_than_the_bound() {
        let mut v: f64 = 1.0e-320;
        while v.is_finite() {
            for s in [v, -v, v * 0.999_999, -v * 0.999_999] {
                for decimals in 0..=4 {
                    let text = number(s, decimals);
                    assert!(text.chars().count() <= MAX_NUMBER_CHARS, "{s} → {text}");
                    // Never shown as zero, never with the wrong sign.
                    let back: f64 = text.replace(',', "").parse().unwrap();
                    assert!(back != 0.0 && back.signum() == s.signum(), "{s} → {text}");
                }
            }
            v *= 7.3;
        }
        assert_eq!(number(f64::NAN, 2), "—");
        assert_eq!(number(f64::NEG_INFINITY, 2), "—");
        assert_eq!(optional(None, 2, "-"), "-");
        assert_eq!(optional(Some(2.0), 2, "-"), "2.00");
    }

    #[test]
    fn counts_are_grouped_then_scientific() {
        assert_eq!(count(0), "0");
        assert_eq!(count(999), "999");
        assert_eq!(count(1000), "1,000");
        assert_eq!(count(123_456_789), "123,456,789");
        assert_eq!(count(999_999_999), "999,999,999");
        assert_eq!(count(1_000_000_000), "1.00e9");
        assert_eq!(count(u64::MAX), "1.84e19");
        assert!(count(u64::MAX).chars().count() <= MAX_NUMBER_CHARS);
    }

    /// The tables print the garage numbers readably.
    #[test]
    fn the_tables_use_it() {
        use alc_wire::{self as proto, compute_target_response::Outcome};
        let t = proto::Candidate {
            uncertainty_reduction: Some(3_459_490_233_593_869_312.0),
            reward: Some(1_565_109_525_729_001_728.0),
            reward_upper_bound: 2.0e18,
            graph_distance: 13.3,
            status: proto::CandidateStatus::Evaluated as i32,
            ..Default::default()
        };
        let plan = proto::ComputeTargetResponse {
            outcome: Some(Outcome::Target(t.clone())),
            candidates: vec![t],
            statistics: Some(proto::PlanningStatistics { cells_expanded: 12_345_678, ..Default::default() }),
            ..Default::default()
        };
        let r = proto::ShouldTriggerResponse {
            trigger: true,
            threshold: 10.0,
            uncertainty_reduction: Some(3_459_490_233_593_869_312.0),
            plan: Some(plan),
        };
        let text = crate::table::trigger(&r, true);
        assert!(text.starts_with("trigger: YES, go to the target now  (ΔU 3.46e18 vs threshold 10.000)"), "{text}");
        assert!(text.contains("  ΔU    uncertainty reduction    3.46e18\n"), "{text}");
        assert!(text.contains("  R     reward                   1.57e18\n"), "{text}");
        assert!(text.contains("12,345,678 cells expanded"), "{text}");
        let row = text.lines().find(|l| l.ends_with("evaluated")).unwrap();
        assert!(row.contains(" 13.30 ") && row.contains(" 3.46e18 ") && row.contains(" 2.00e18 "), "{row}");
        assert!(!text.contains("3459490233593869312"), "{text}");
    }
}
